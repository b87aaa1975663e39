"""Training throughput: the data loader alone vs full training steps, small and paper DSPv2 configs.

Usage::

    python benchmarks/training_throughput.py [--configs small paper] [--workers 0 2] \
        [--out benchmarks/results]

Builds a cache from synthetic episodes (the floor/table head-depth scene of ``common.py`` at the
episode resolution, random RGB), then measures samples/s of (a) iterating the DataLoader with its
collate (and image augmentation) and (b) forward + backward + AdamW steps of the policy. The loader
is not the bottleneck when (a) is well above (b). The paper config's backbone is a random init of
ViT-B/14 (no weight download here); on CPU only a couple of paper steps are timed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, synthetic_head_depth, write_result  # noqa: E402
from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples  # noqa: E402
from dspv2.data.episode import CameraData, Episode, write_episode  # noqa: E402
from dspv2.data.preprocess import PreprocessConfig, preprocess  # noqa: E402
from dspv2.data.synthetic import make_synthetic_episode  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from inference_latency import build  # noqa: E402


def synthetic_cache(root: Path, cfg, episodes: int, frames: int, size: tuple[int, int]) -> Path:
    """Episodes whose head depth is the synthetic room scene, preprocessed with the policy's settings."""
    scene = synthetic_head_depth(width=size[1], height=size[0])
    for i in range(episodes):
        base = make_synthetic_episode(frames, size, seed=i)
        cams = dict(base.cameras)
        head = cams["head"]
        cams["head"] = CameraData(
            rgb=head.rgb,
            intrinsics=scene["intrinsics"],
            T_base_cam=np.repeat(scene["T_base_cam"][None], frames, 0),
            depth=np.repeat(scene["depth"][None], frames, 0),
        )
        ep = Episode(**{**base.__dict__, "cameras": cams})
        write_episode(root / "episodes" / f"episode_{i:06d}.hdf5", ep, compression="lzf")
    obs = cfg.observation
    preprocess(
        PreprocessConfig(
            episodes=str(root / "episodes"),
            out=str(root / "cache"),
            views=list(obs.views),
            image_size=tuple(obs.image_size),
            pointcloud=obs.pointcloud,
            workers=2,
            progress=False,
        )
    )
    return root / "cache"


def loader_throughput(ds, batch_size: int, workers: int, batches: int, augment) -> float:
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        sampler=[(i % len(ds), 0) for i in range(batch_size * (batches + 1))],
        num_workers=workers,
        collate_fn=collate_samples,
        persistent_workers=False,
    )
    it = iter(loader)
    first = next(it)  # worker start-up is not throughput
    if augment is not None:
        augment(first)
    t = time.perf_counter()
    n = 0
    for batch in it:
        if augment is not None:
            batch = augment(batch)
        n += batch["state"].shape[0]
    return n / (time.perf_counter() - t)


def step_throughput(policy, batch, steps: int) -> float:
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    policy.train()

    def step():
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch["state"].shape[0] / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", nargs="+", default=["small", "paper"])
    p.add_argument("--workers", nargs="+", type=int, default=[0, 2])
    p.add_argument("--batch-size", type=int, default=0, help="default: 16 small, 4 paper on CPU, 40 on CUDA")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    runs = []
    for name in args.configs:
        cfg = build(name)
        size = (96, 128) if name == "small" else (360, 640)  # episode resolution before resizing
        bs = args.batch_size or (40 if device.type == "cuda" else (16 if name == "small" else 4))
        with tempfile.TemporaryDirectory() as tmp:
            cache = synthetic_cache(Path(tmp), cfg, episodes=2, frames=24, size=size)
            train_ds, _, stats = build_datasets(
                DatasetConfig(cache_dir=str(cache), val_fraction=0.0), cfg, seed=0
            )
            augment = train_ds.batch_augmentation()
            loader = {
                f"workers_{w}": loader_throughput(
                    train_ds, bs, w, batches=4 if name == "paper" else 8, augment=augment
                )
                for w in args.workers
            }
            policy = DSPv2Policy(cfg, stats).to(device)
            batch = collate_samples([train_ds[(i, 0)] for i in range(bs)])
            batch = {k: v.to(device) for k, v in batch.items()}
            if augment is not None:
                batch = augment.to(device)(batch)
            steps = 2 if (name == "paper" and device.type == "cpu") else 8
            train_sps = step_throughput(policy, batch, steps)
            voxels = float(np.mean([len(train_ds[(i, 0)]["voxel_coords"]) for i in range(4)]))
        runs.append(
            {
                "config": name,
                "device": str(device),
                "batch_size": bs,
                "image_size": list(cfg.observation.image_size),
                "views": len(cfg.observation.views),
                "voxels_per_sample": voxels,
                "loader_samples_per_s": loader,
                "train_step_samples_per_s": train_sps,
                "loader_not_bottleneck": min(loader.values()) > train_sps,
            }
        )
    write_result(
        {"benchmark": "training_throughput", "machine": machine(), "runs": runs},
        "training_throughput",
        args.out,
    )


if __name__ == "__main__":
    main()
