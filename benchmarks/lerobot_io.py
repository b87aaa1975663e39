"""LeRobot export / import speed on this machine, as JSON: frames per second of ``dspv2 export
lerobot`` (AV1 or H.264 colour, lossless depth) and ``dspv2 import lerobot``, and the dataset size.

    python benchmarks/lerobot_io.py [--episodes 4] [--frames 100] [--size 224] [--codec libsvtav1]
        [--out benchmarks/results/lerobot_io.json]

The episodes are synthetic (``dspv2.data.synthetic``, four cameras, head depth) with smooth moving
gradients instead of noise, so the video encoder works on content like a camera's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from common import machine, write_result
from dspv2.data.episode import write_episode
from dspv2.data.exporters.lerobot import LeRobotExportConfig, export_lerobot
from dspv2.data.importers.lerobot import import_lerobot
from dspv2.data.synthetic import make_synthetic_episode


def _folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--codec", default="libsvtav1", choices=["libsvtav1", "h264"])
    p.add_argument("--out", default=None)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        yy, xx = np.mgrid[0 : args.size, 0 : args.size]
        for i in range(args.episodes):
            ep = make_synthetic_episode(num_frames=args.frames, image_size=(args.size, args.size), seed=i)
            for cam in ep.cameras.values():
                t = np.arange(args.frames)[:, None, None]
                cam.rgb = np.stack([(xx + 3 * t) % 256, (yy + 2 * t) % 256, (xx + yy + t) % 256], -1).astype(
                    np.uint8
                )
            write_episode(root / "eps" / f"episode_{i:06d}.hdf5", ep, compression="lzf")
        frames = args.episodes * args.frames
        t0 = time.perf_counter()
        export_lerobot(root / "eps", root / "v3", LeRobotExportConfig(codec=args.codec, progress=False))
        export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        report = import_lerobot(root / "v3", root / "back", progress=False)
        import_s = time.perf_counter() - t0
        assert report.ok, report.summary()
        result = {
            "benchmark": "lerobot_io",
            "machine": machine(),
            "settings": vars(args),
            "frames": frames,
            "export_frames_per_s": frames / export_s,
            "import_frames_per_s": frames / import_s,
            "dataset_mb": _folder_mb(root / "v3"),
            "episodes_mb": _folder_mb(root / "eps"),
        }
    write_result(result, "lerobot_io", args.out)


if __name__ == "__main__":
    main()
