"""Intra-op threads vs speed of the small CPU configuration (training step and inference).

Usage::

    python benchmarks/threads.py [--threads 1 2] [--rounds 5] [--steps 3] [--out benchmarks/results]

Builds a synthetic cache (as ``training_throughput.py``) for the small DSPv2 config, then times, in
alternating rounds so that every thread count sees the same background load, (a) training steps
(forward + backward + AdamW, batch 16) and (b) one chunk prediction (batch 1, what evaluation and
serving do). Reports the median over rounds and the machine's load average before and after: on a
machine shared with other jobs, compare thread counts only within one run of this script.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402
from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from inference_latency import build  # noqa: E402
from training_throughput import synthetic_cache  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=3, help="training steps timed per round")
    p.add_argument("--infer", type=int, default=5, help="inference calls timed per round")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    load_before = os.getloadavg()
    cfg = build("small")
    with tempfile.TemporaryDirectory() as tmp:
        cache = synthetic_cache(Path(tmp), cfg, episodes=2, frames=24, size=(96, 128))
        train_ds, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), cfg, 0)
        batch = collate_samples([train_ds[(i, 0)] for i in range(args.batch_size)])
        augment = train_ds.batch_augmentation()
        if augment is not None:
            batch = augment(batch)
        one = {k: v[:1] for k, v in batch.items()}
    policy = DSPv2Policy(cfg, stats)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=True)

    def train_step() -> None:
        policy.train()
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    @torch.no_grad()
    def infer() -> None:
        policy.eval()
        policy.predict_action_chunk(one)

    train_s: dict[int, list[float]] = {n: [] for n in args.threads}
    infer_ms: dict[int, list[float]] = {n: [] for n in args.threads}
    for n in args.threads:  # warm-up at every count (first calls allocate)
        torch.set_num_threads(n)
        train_step()
        infer()
    for _ in range(args.rounds):
        for n in args.threads:
            torch.set_num_threads(n)
            t = time.perf_counter()
            for _ in range(args.steps):
                train_step()
            train_s[n].append((time.perf_counter() - t) / args.steps)
            t = time.perf_counter()
            for _ in range(args.infer):
                infer()
            infer_ms[n].append(1000 * (time.perf_counter() - t) / args.infer)
            print(
                f"threads {n}: step {train_s[n][-1]:.2f} s, inference {infer_ms[n][-1]:.0f} ms",
                file=sys.stderr,
            )
    runs = [
        {
            "threads": n,
            "train_step_s_median": statistics.median(train_s[n]),
            "train_step_s_rounds": train_s[n],
            "inference_ms_median": statistics.median(infer_ms[n]),
            "inference_ms_rounds": infer_ms[n],
        }
        for n in args.threads
    ]
    result = {
        "benchmark": "threads",
        "config": f"dspv2 small (configs/train/small_cpu.yaml sizes), batch {args.batch_size}",
        "machine": machine(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "runs": runs,
    }
    write_result(result, "threads", args.out)


if __name__ == "__main__":
    main()
