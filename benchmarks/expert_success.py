"""Success rate of a task's scripted expert over many seeds (state-only rollouts), with the
physical fidelity of its demonstrations, as JSON.

    python benchmarks/expert_success.py --task PickAndPlace --seeds 50 [--variants original light spatial]
        [--out benchmarks/results/expert_success_PickAndPlace.json] [--expert stop_spread=[0.08,0.10]]

Every episode uses the expert's default randomization and action noise (what ``dspv2 collect``
records). Rendering is off: the expert does not look at images, and physics does not depend on them.
Per episode and per setting it also reports (:class:`dspv2.sim.metrics.FidelityMonitor`) the deepest
robot-robot and robot-object penetration at any control step, and the command-vs-achieved error of the
torso frame and both tool points where the command is stationary (p50 / p95, position and angle),
and the head's pointing error and largest commanded gaze step.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

os.environ.setdefault("MUJOCO_GL", "egl")

from dspv2.sim.metrics import FidelityMonitor  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def code_commit() -> str | None:
    """The checkout's commit (with ``+dirty`` for uncommitted changes), None outside git."""
    import subprocess

    try:
        here = Path(__file__).parent
        git = {"cwd": here, "capture_output": True, "text": True, "check": True}
        sha = subprocess.run(["git", "rev-parse", "HEAD"], **git).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], **git).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def run_episode(env, seed: int, pooled: FidelityMonitor, expert_kwargs: dict | None = None) -> dict:
    """One expert episode; its stationary-command tracking errors are added to ``pooled``."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    expert = env.make_expert(**(expert_kwargs or {}))
    expert.reset(obs)
    monitor = FidelityMonitor(env.sim)
    first = dict.fromkeys(info["stages"])
    while True:
        action = expert.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        monitor.update(action, obs["state"])
        for s, done in info["stages"].items():
            if done and first[s] is None:
                first[s] = info["step"]
        if terminated or truncated:
            break
    record = {
        "seed": seed,
        "success": info["success"],
        "stages": info["stages"],
        "failure": info["failure"],
        "steps": info["step"],
        "stage_steps": first,
        "robot_robot_mm": round(monitor.robot_robot * 1e3, 2),
        "robot_robot_pair": monitor.robot_robot_pair,
        "robot_object_mm": round(monitor.robot_object * 1e3, 2),
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    for c, rows in monitor.errors.items():
        pooled.errors[c].extend(rows)
    pooled.head_pointing.extend(monitor.head_pointing)
    pooled.head_command_step = max(pooled.head_command_step, monitor.head_command_step)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickAndPlace")
    parser.add_argument("--seeds", type=int, default=50, help="number of seeds")
    parser.add_argument("--seed-start", type=int, default=0, help="first seed")
    parser.add_argument("--variants", nargs="+", default=["original"], help="'original' = no variant")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--expert", action="append", default=[], metavar="KEY=VALUE", help="an expert option, value as YAML"
    )
    args = parser.parse_args(argv)
    from dspv2.configs import ConfigError, parse_overrides

    try:
        expert_kwargs = parse_overrides(args.expert)
    except ConfigError as err:
        parser.error(f"--expert KEY=VALUE: {err}")

    import dspv2.sim  # noqa: F401  (registers tasks)
    from dspv2.sim.env import make_env

    report = {
        "task": args.task,
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version()},
        "code_commit": code_commit(),
        "seeds": args.seeds,
        "seed_start": args.seed_start,
        "expert_kwargs": expert_kwargs,
        "variants": {},
    }
    for variant in args.variants:
        env = make_env(args.task, None if variant == "original" else variant, render=False)
        monitor = FidelityMonitor(env.sim)
        seeds = range(args.seed_start, args.seed_start + args.seeds)
        bar = tqdm(seeds, desc=f"{args.task}/{variant}")
        episodes = [run_episode(env, s, monitor, expert_kwargs) for s in bar]
        env.close()
        fidelity = monitor.summary()
        deepest = max(episodes, key=lambda e: e["robot_robot_mm"])
        n_ok = sum(e["success"] for e in episodes)
        stage_rates = {s: sum(e["stages"][s] for e in episodes) / len(episodes) for s in env.task.stages}
        report["variants"][variant] = {
            "success": f"{n_ok}/{len(episodes)}",
            "success_rate": n_ok / len(episodes),
            "stage_rates": stage_rates,
            "mean_steps": sum(e["steps"] for e in episodes) / len(episodes),
            "mean_wall_s": round(sum(e["wall_s"] for e in episodes) / len(episodes), 3),
            "penetration_mm": {
                "robot_robot_max": deepest["robot_robot_mm"],
                "robot_robot_max_pair": deepest["robot_robot_pair"],
                "robot_robot_over_5mm": sum(e["robot_robot_mm"] > 5.0 for e in episodes),
                "robot_object_max": max(e["robot_object_mm"] for e in episodes),
                "robot_object_p95": round(
                    float(np.percentile([e["robot_object_mm"] for e in episodes], 95)), 2
                ),
            },
            "tracking": fidelity["tracking"],
            "failures": [e for e in episodes if not e["success"]],
            "episodes": episodes,
        }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
