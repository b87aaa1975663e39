"""Simulator speed on this machine, as JSON: physics steps/s, control steps/s (no rendering, and
four cameras at the default size and at 224 px), whole-body IK time per control step.

    python benchmarks/sim_speed.py [--task PickAndPlace] [--out benchmarks/results/sim_speed.json]

Control steps are driven by the task's expert (a realistic mix of driving, reaching and carrying),
10 Hz control with 2 ms physics (50 substeps per control step).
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

os.environ.setdefault("MUJOCO_GL", "egl")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def physics_rate(env, seconds: float = 3.0) -> dict:
    """Raw mj_step rate of the full scene (robot + furniture + basket), servos holding."""
    import mujoco

    env.reset(seed=0)
    m, d = env.sim.model, env.sim.data
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(500):
            mujoco.mj_step(m, d)
        n += 500
    elapsed = time.perf_counter() - t0
    return {
        "steps_per_s": round(n / elapsed),
        "realtime_factor": round(n * m.opt.timestep / elapsed, 1),
        "nq": int(m.nq),
        "nv": int(m.nv),
        "ngeom": int(m.ngeom),
    }


def control_rate(env, steps: int) -> dict:
    """Expert-driven ``env.step`` rate (including the env's own rendering when it is on)."""
    obs, _ = env.reset(seed=1)
    expert = env.make_expert()
    expert.reset(obs)
    env.sim.controller.ik_time_ms.clear()
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset(seed=1 + episodes)
            expert = env.make_expert()
            expert.reset(obs)
    elapsed = time.perf_counter() - t0
    ik = np.array(env.sim.controller.ik_time_ms)
    out = {
        "control_steps_per_s": round(steps / elapsed, 1),
        "realtime_factor": round(steps / env.config.control_hz / elapsed, 2),
        "ik_ms_mean": round(float(ik.mean()), 3),
        "ik_ms_p95": round(float(np.percentile(ik, 95)), 3),
        "ik_iterations_per_step": env.config.controller.ik_iterations,
    }
    if env.config.render:  # the four cameras alone, RGB + head depth in one pass each
        renderer = env._get_renderer()
        times = []
        for _ in range(30):
            t = time.perf_counter()
            renderer.render(env.sim.data)
            times.append((time.perf_counter() - t) * 1e3)
        out["render_4_cameras_ms_mean"] = round(float(np.mean(times)), 2)
        out["render_4_cameras_ms_p95"] = round(float(np.percentile(times, 95)), 2)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickAndPlace")
    parser.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    import mujoco

    import dspv2.sim  # noqa: F401
    from dspv2.sim.env import EnvConfig, make_env

    default_size = EnvConfig().image_size
    report = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "mujoco": mujoco.__version__,
            "gl": os.environ.get("MUJOCO_GL"),
            "note": "shared 2-core development machine; other jobs may load the cores",
            "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        },
        "task": args.task,
        "physics_dt": EnvConfig().physics_dt,
        "control_hz": EnvConfig().control_hz,
    }
    env = make_env(args.task, render=False)
    report["physics"] = physics_rate(env)
    report["control_no_render"] = control_rate(env, args.steps)
    env.close()
    for size in (default_size, 224):
        env = make_env(args.task, render=True, image_size=size)
        report[f"control_render_{size}px"] = control_rate(env, max(60, args.steps // 3))
        env.close()
    report["machine"]["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
