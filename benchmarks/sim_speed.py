"""Simulator speed on this machine, as JSON: where a control step's time goes (expert, whole-body IK,
physics substeps, task checks, rendering and pixel readback, state read-back), real-time factors
with four cameras at a given width, the render cost of the light variant's shadows, the HDF5 write,
and end-to-end demonstration collection with parallel workers.

    python benchmarks/sim_speed.py [--task PickAndPlace] [--image-size 128] [--steps 300]
        [--collect-episodes 100 --workers 2] [--out benchmarks/results/sim_speed.json]

Tiny check (seconds): ``--steps 20 --collect-episodes 2``. Timings mean something only on a quiet
machine: the JSON records the load average at start and end.
Control steps are driven by the task's expert (a realistic mix of driving, reaching and carrying),
10 Hz control with 2 ms physics (50 substeps per control step).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import tempfile
import time
from collections import defaultdict
from pathlib import Path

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
    """Raw mj_step rate of the full scene (robot + furniture + objects), servos holding."""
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
        "nv": int(m.nv),
        "ngeom": int(m.ngeom),
    }


class _Timer:
    """Wraps methods of objects so that their wall time accumulates under a label."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = defaultdict(float)

    def wrap(self, obj, name: str, label: str) -> None:
        fn = getattr(obj, name)

        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ms[label] += (time.perf_counter() - t) * 1e3

        setattr(obj, name, timed)


def step_profile(env, steps: int) -> dict:
    """Expert-driven control steps, with the time of each part per step (ms)."""
    timer = _Timer()
    sim = env.sim
    timer.wrap(sim, "step", "sim_step")  # the IK (set_action) + the physics substeps
    timer.wrap(sim.controller, "set_action", "ik_and_command")
    timer.wrap(env.task, "evaluate", "task_checks")
    timer.wrap(sim.controller, "read_state", "state_readback")
    renderer = env._get_renderer() if env.config.render else None
    if renderer is not None:
        timer.wrap(renderer, "render", "render_and_readback")
    obs, _ = env.reset(seed=1)
    expert = env.make_expert()
    expert.reset(obs)
    timer.wrap(expert, "act", "expert")
    timer.ms.clear()
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset(seed=1 + episodes)
            expert = env.make_expert()
            expert.reset(obs)
            timer.wrap(expert, "act", "expert")
    elapsed = time.perf_counter() - t0
    parts = {k: round(v / steps, 3) for k, v in timer.ms.items()}
    parts["physics_substeps"] = round(parts.pop("sim_step") - parts["ik_and_command"], 3)
    parts["other"] = round(elapsed * 1e3 / steps - sum(parts.values()), 3)
    out = {
        "control_steps_per_s": round(steps / elapsed, 1),
        "realtime_factor": round(steps / env.config.control_hz / elapsed, 2),
        "ms_per_step": parts,
    }
    if renderer is not None:
        out["render_breakdown_ms"] = render_breakdown(renderer, env.sim.data)
    return out


def render_breakdown(renderer, data, repeats: int = 30) -> dict:
    """The four cameras' render passes alone vs with the pixel reads (one RGB-D read per camera)."""
    import mujoco

    r = renderer

    def passes() -> None:
        r._gl.make_current()
        for cam in r.cameras:
            r._cam.fixedcamid = r._cam_ids[cam]
            mujoco.mjv_updateScene(r.model, data, r._opt, None, r._cam, mujoco.mjtCatBit.mjCAT_ALL, r._scene)
            mujoco.mjr_render(r._rect, r._scene, r._ctx)
        mujoco.mjr_finish()

    out = {}
    for label, fn in (("render_passes", passes), ("render_with_readback", lambda: r.render(data))):
        fn()
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        out[label] = round((time.perf_counter() - t) / repeats * 1e3, 2)
    out["readback_and_conversion"] = round(out["render_with_readback"] - out["render_passes"], 2)
    return out


def shadow_cost(task: str, image_size: int, repeats: int = 30) -> dict:
    """Four-camera render time without shadows (the original lights) and with the light variant's lamp."""
    from dspv2.sim.env import make_env

    out = {}
    for label, variant in (("no_shadows", None), ("light_variant_shadows", "light")):
        env = make_env(task, variant, image_size=image_size, render=True)
        obs, _ = env.reset(seed=0)
        renderer = env._get_renderer()
        renderer.render(env.sim.data)
        t = time.perf_counter()
        for _ in range(repeats):
            renderer.render(env.sim.data)
        out[label + "_ms"] = round((time.perf_counter() - t) / repeats * 1e3, 2)
        if variant:
            out["shadow_map_px"] = int(env.sim.model.vis.quality.shadowsize)
        env.close()
    out["factor"] = round(out["light_variant_shadows_ms"] / out["no_shadows_ms"], 2)
    return out


def hdf5_write(task: str, image_size: int) -> dict:
    """Record one episode and time writing its file (what the collector does per demonstration)."""
    from dspv2.data.episode import write_episode
    from dspv2.sim.collect import record_episode
    from dspv2.sim.env import make_env

    env = make_env(task, image_size=image_size, render=True)
    episode = record_episode(env, seed=0)
    env.close()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episode_000000.hdf5"
        t = time.perf_counter()
        write_episode(path, episode)
        elapsed = time.perf_counter() - t
        size = path.stat().st_size
    return {
        "frames": episode.num_frames,
        "write_s": round(elapsed, 3),
        "ms_per_frame": round(elapsed / episode.num_frames * 1e3, 3),
        "file_mb": round(size / 2**20, 2),
    }


def collection(task: str, episodes: int, workers: int, image_size: int) -> dict:
    """``dspv2 collect`` end to end (expert, physics, four cameras, HDF5) into a temporary folder."""
    from dspv2.sim.collect import collect

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        summary = collect(task, episodes, tmp, image_size=image_size, workers=workers, progress=False)
        elapsed = time.perf_counter() - t
    return {
        "episodes": episodes,
        "workers": workers,
        "image_size": image_size,
        "written": summary["written"],
        "wall_s": round(elapsed, 1),
        "demos_per_min": round(episodes / elapsed * 60, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickAndPlace")
    parser.add_argument("--image-size", type=int, default=128, help="camera width (16:9 images)")
    parser.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    parser.add_argument("--collect-episodes", type=int, default=100, help="0 = skip the collection run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)

    import mujoco

    import dspv2.sim  # noqa: F401
    from dspv2.sim.env import EnvConfig, make_env

    report = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "mujoco": mujoco.__version__,
            "gl": os.environ.get("MUJOCO_GL"),
            "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        },
        "task": args.task,
        "physics_dt": EnvConfig().physics_dt,
        "control_hz": EnvConfig().control_hz,
        "image_shape": list(EnvConfig(image_size=args.image_size).image_shape),
    }
    env = make_env(args.task, render=False)
    q = env.sim.model.vis.quality
    report["render_tessellation"] = {"numslices": int(q.numslices), "numstacks": int(q.numstacks)}
    report["physics"] = physics_rate(env)
    report["control_no_render"] = step_profile(env, args.steps)
    env.close()
    env = make_env(args.task, render=True, image_size=args.image_size)
    report[f"control_4_cameras_{args.image_size}px"] = step_profile(env, args.steps)
    env.close()
    report["shadows"] = shadow_cost("PickAndPlace", args.image_size)
    report["hdf5_write"] = hdf5_write(args.task, args.image_size)
    if args.collect_episodes > 0:
        report["collect"] = collection(args.task, args.collect_episodes, args.workers, args.image_size)
    report["machine"]["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
