"""How well a DSPv2 checkpoint trained with ``object_aux`` knows where the task object is, open loop.

    python benchmarks/object_estimate.py --checkpoint RUN/checkpoints/last/pretrained \
        --episodes data/pnp/episodes [--object basket] [--stride 4] [--out result.json]

For every ``--stride``-th frame of the run's held-out episodes (the live observation path, as the
robot sends it) the auxiliary head's estimate of the object's base-frame position and yaw is
compared with the recorded ground truth (``extras/object_pose_<name>``), binned by the object's
distance from the base. Frames after the object is picked (``extras/stage_pick``) are left out: the
object then sits in the hands.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402

BINS = ((0.0, 1.0), (1.0, 2.0), (2.0, 9.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--episodes", required=True, type=Path)
    p.add_argument("--object", default="basket")
    p.add_argument("--stride", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from dspv2.data.episode import EpisodeReader
    from dspv2.evaluation.diagnose import _frames, _split
    from dspv2.geometry import quat_to_yaw
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    policy = Policy.from_pretrained(args.checkpoint, device=torch.device("cpu")).eval()
    k = list(policy.config.object_aux.names).index(args.object)
    sym = policy.config.object_aux.yaw_symmetry
    spec = policy.config.observation
    processor = ObservationProcessor(spec, torch.device("cpu"))
    _, held_out = _split(args.checkpoint)
    if not held_out:
        raise SystemExit(f"{args.checkpoint}: no held-out episodes recorded next to the checkpoint")
    rows = []
    for name in held_out:
        with EpisodeReader(args.episodes / f"{name}.hdf5") as reader:
            truth = np.asarray(reader.extra(f"object_pose_{args.object}"))
            picked = np.asarray(reader.extra("stage_pick")) if "stage_pick" in reader.extra_names else None
            for t in range(0, reader.num_frames, args.stride):
                if picked is not None and picked[t]:
                    break
                est = policy.predict_object_poses(processor(_frames(reader, spec, t)))[0, k].double().numpy()
                yaw = float(quat_to_yaw(truth[t, 3:]))
                dyaw = (sym * (est[3] - yaw) + math.pi) % (2 * math.pi) - math.pi
                rows.append(
                    {
                        "episode": name,
                        "t": t,
                        "distance": float(np.hypot(*truth[t, :2])),
                        "xy_error_cm": float(np.hypot(*(est[:2] - truth[t, :2]))) * 100,
                        "lateral_error_cm": float(est[1] - truth[t, 1]) * 100,
                        "yaw_error_deg": math.degrees(dyaw / sym),
                    }
                )
    bins = {}
    for lo, hi in BINS:
        sel = [r for r in rows if lo <= r["distance"] < hi]
        if sel:
            xy = np.array([r["xy_error_cm"] for r in sel])
            yaw = np.abs([r["yaw_error_deg"] for r in sel])
            bins[f"{lo:g}-{hi:g} m"] = {
                "frames": len(sel),
                "xy_error_cm_median": round(float(np.median(xy)), 2),
                "xy_error_cm_p90": round(float(np.percentile(xy, 90)), 2),
                "yaw_error_deg_median": round(float(np.median(yaw)), 2),
            }
    result = {
        "benchmark": "object_estimate",
        "machine": machine(),
        "checkpoint": str(args.checkpoint),
        "object": args.object,
        "held_out": held_out,
        "by_distance": bins,
    }
    write_result(result, "object_estimate", args.out and str(args.out))


if __name__ == "__main__":
    main()
