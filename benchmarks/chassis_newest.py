"""Probes of the chassis step's execution: temporal ensembling for every component but the chassis
step, which comes from the newest prediction only (``newest``: is ensembling's lag what makes the
base stop off?), or the ensembled chassis step zeroed when it is smaller than a deadband
(``deadband``, once the base has driven faster than 2 cm per step: is the policy's
never-quite-zero creep what carries the base past the stance?).

    python benchmarks/chassis_newest.py eval --checkpoint CKPT --out DIR [--episodes 20] [--threads 1]
    python benchmarks/chassis_newest.py grasp_alignment --checkpoint CKPT --seeds 100000 ... --out F
    CHASSIS_PROBE=deadband python benchmarks/chassis_newest.py eval ...   (1 cm / 0.01 rad)
    CHASSIS_PROBE=newest+deadband ...                                      (both)

It patches ``ActionScheduler`` in this process (not a library option) and then runs the
evaluation or ``grasp_alignment.py`` unchanged.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

import dspv2.execution as execution

_planned = execution.ActionScheduler._planned
PROBE = os.environ.get("CHASSIS_PROBE", "newest")
DEADBAND_M, DEADBAND_RAD = 0.01, 0.01
if PROBE not in ("newest", "deadband", "newest+deadband"):
    raise SystemExit(f"CHASSIS_PROBE must be newest, deadband or newest+deadband, got {PROBE!r}")


def _chassis_from_newest(self, t):
    out = _planned(self, t)
    if out is None or self.mode != "ensemble" or self.layout.chassis is None:
        return out
    out = out.copy()
    if PROBE.startswith("newest"):
        preds = [r for r in (self._row(c, t) for c in self.chunks) if r is not None]
        if preds:
            out[self.layout.chassis] = preds[-1][self.layout.chassis]
    if PROBE.endswith("deadband"):  # only once the base has driven (> 2 cm per step): a start is slow too
        step = out[self.layout.chassis]
        if np.hypot(step[0], step[1]) > 0.02:
            self._has_driven = True
        small = np.hypot(step[0], step[1]) < DEADBAND_M and abs(step[2]) < DEADBAND_RAD
        if small and getattr(self, "_has_driven", False):
            out[self.layout.chassis] = 0.0
    return out


execution.ActionScheduler._planned = _chassis_from_newest


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in ("eval", "grasp_alignment"):
        raise SystemExit(__doc__)
    what, rest = sys.argv[1], sys.argv[2:]
    if what == "grasp_alignment":
        sys.path.insert(0, str(Path(__file__).parent))
        import grasp_alignment

        sys.argv = ["grasp_alignment.py", *rest]
        grasp_alignment.main()
        return
    import argparse

    import torch

    from dspv2.evaluation.rollout import EvalConfig, evaluate

    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100000)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(rest)
    torch.set_num_threads(args.threads)
    evaluate(
        EvalConfig(
            checkpoint=args.checkpoint,
            task="PickAndPlace",
            episodes=args.episodes,
            seed=args.seed,
            execution="ensemble",
            ensemble_decay=0.01,
            videos=1,
            out=args.out,
        )
    )


if __name__ == "__main__":
    main()
