"""``dspv2 collect``: record scripted-expert demonstrations in the simulator as episode files.

    dspv2 collect --task PickAndPlace --episodes 100 --out data/pick_and_place [--variant light]
        [--image-size 96] [--seed-start 0] [--noise 0.5] [--clean-labels] [--keep-failures]

Each episode is seeded by its index (``seed = seed_start + i``) and written to
``<out>/episode_<seed>.hdf5`` (see :mod:`dspv2.data.episode`), so parallel collectors with
disjoint seed ranges never collide and a run can be resumed: an existing file is reused only if it
was recorded with the same settings (task, variant, image size, expert settings) and reads back
completely. A worker that dies stops the run with an error (the finished files stay valid), a full
disk stops it at the first episode that does not fit, and workers die with the command.
Frame ``t`` holds the observation before action ``t`` and action ``t``; the observation after the
last action is not stored. Head depth is stored as uint16 millimetres (0 = invalid). Per-step stage
flags go to ``extras/stage_<name>`` (the flags as of frame ``t``), and the base-frame pose of each of
the task's ``tracked_objects`` to ``extras/object_pose_<name>`` (N, 7).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dspv2.configs import ConfigError, parse_overrides
from dspv2.data.episode import (
    OBJECT_POSE_PREFIX,
    CameraData,
    Episode,
    EpisodeError,
    episode_filename,
    verify_episode,
    write_episode,
)
from dspv2.geometry import matrix_to_pose
from dspv2.pointcloud import quantize_depth
from dspv2.safe_io import remove_stale_temporaries
from dspv2.sim import robot as R
from dspv2.workers import parallel_map


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float32 metres (0 = invalid) -> uint16 millimetres (0 = invalid, clipped at 65.535 m)."""
    return quantize_depth(depth, 1000.0)


def _check_past_success(to_script_end: bool, after_success_steps: int) -> None:
    if to_script_end and after_success_steps:
        raise ValueError("give either to_script_end or after_success_steps, not both")
    if after_success_steps < 0:
        raise ValueError(f"after_success_steps must be >= 0, got {after_success_steps}")


def record_episode(
    env: Any,
    seed: int,
    expert_kwargs: dict[str, Any] | None = None,
    clean_labels: bool = False,
    to_script_end: bool = False,
    after_success_steps: int = 0,
) -> Episode:
    """Roll out the task's expert for one seed and return the episode (rendering must be on).

    ``clean_labels``: record the expert's noise-free command as the action while the noisy one is
    executed (DART-style recovery data); by default the executed action is recorded.
    ``to_script_end``: go on recording after the task is done until the expert's script ends (the
    environment must be built with ``end_on_success=False``). By default the episode stops at the
    step its last stage is scored, which in PickAndPlace is the moment the opening grippers let go
    of the basket: the demonstrations then hold about three frames of opening and none of the
    withdrawal, and a policy trained on them does not learn to let go. ``after_success_steps``: go
    on recording this many frames after the success is scored, then stop (or earlier, when the
    expert's script ends); PickAndPlace's opening completes 4 frames after it, its wait 3 later.
    Either way an episode in which a failure follows the success counts as unsuccessful.
    """
    _check_past_success(to_script_end, after_success_steps)
    if (to_script_end or after_success_steps) and env.config.end_on_success:
        raise ValueError("recording past the success needs an environment built with end_on_success=False")
    obs, info = env.reset(seed=seed)
    expert = env.make_expert(**(expert_kwargs or {}))
    expert.reset(obs)
    states, actions, chassis, stage_rows = [], [], [], []
    rgb: dict[str, list[np.ndarray]] = {c: [] for c in env.cameras}
    depth: dict[str, list[np.ndarray]] = {c: [] for c in env.depth_cameras}
    extr: dict[str, list[np.ndarray]] = {c: [] for c in env.cameras}
    intrinsics = {c: obs["intrinsics"][c] for c in env.cameras}
    objects: dict[str, list[np.ndarray]] = {o: [] for o in env.task.tracked_objects}
    scored_at = None  # frames recorded when the step that scored the success was taken
    for _ in range(env.max_steps):
        action = expert.act(obs)
        states.append(obs["state"])
        actions.append(expert.clean_action if clean_labels else action)
        chassis.append(obs["chassis_world"])
        stage_rows.append([info["stages"][s] for s in env.task.stages])
        for o in objects:
            objects[o].append(matrix_to_pose(env.sim.to_base(env.sim.body_pose(o))))
        for c in env.cameras:
            rgb[c].append(obs["rgb"][c])
            extr[c].append(obs["T_base_cam"][c])
        for c in env.depth_cameras:
            depth[c].append(depth_to_mm(obs["depth"][c]))
        obs, _, terminated, truncated, info = env.step(action)
        if scored_at is None and info["success"]:
            scored_at = len(states)
        if terminated or truncated:
            break
        if scored_at is not None and (
            expert.done or (not to_script_end and len(states) - scored_at >= after_success_steps)
        ):
            break
    cameras = {
        c: CameraData(
            rgb=np.stack(rgb[c]),
            intrinsics=np.asarray(intrinsics[c], np.float64),
            T_base_cam=np.stack(extr[c]),
            depth=np.stack(depth[c]) if c in depth else None,
        )
        for c in env.cameras
    }
    stages = np.asarray(stage_rows, dtype=bool)
    extras = {f"stage_{s}": stages[:, i] for i, s in enumerate(env.task.stages)}
    final = np.asarray([info["stages"][s] for s in env.task.stages], dtype=bool)
    extras["final_stages"] = final
    extras.update({f"{OBJECT_POSE_PREFIX}{o}": np.stack(v).astype(np.float64) for o, v in objects.items()})
    return Episode(
        embodiment=env.embodiment.name,
        fps=float(env.config.control_hz),
        state=np.stack(states).astype(np.float64),
        action=np.stack(actions).astype(np.float64),
        chassis_world=np.stack(chassis).astype(np.float64),
        cameras=cameras,
        task=env.task.name,
        variant=env.variant or "",
        success=bool(info["success"]) and not info["failure"],
        seed=int(seed),
        source="sim",
        extras=extras,
        metadata={
            "failure": info["failure"] or "",
            "image_size": int(env.config.image_size),
            "camera_model": R.CAMERA_MODEL,
            "expert": type(expert).__name__,
            "expert_kwargs": json.dumps(expert_kwargs or {}),
            "labels": "clean" if clean_labels else "executed",
        },
    )


_WORKER: dict[str, Any] = {}  # this process's environment and settings (one per process)


def _init_worker(base: dict[str, Any]) -> None:
    """Build this process's environment once; every seed it records reuses it."""
    import dspv2.sim  # noqa: F401  (registers tasks, selects EGL)
    from dspv2.sim.env import make_env

    _WORKER.clear()
    _WORKER.update(base)
    _WORKER["env"] = make_env(
        base["task"],
        base["variant"],
        image_size=base["image_size"],
        render=True,
        end_on_success=not (base.get("to_script_end", False) or base.get("after_success_steps", 0)),
    )


def _record_seed(seed: int) -> dict[str, Any]:
    """Record one seed with this process's environment; returns its outcome.

    An existing file is reused only after every byte of it has been read back (a file damaged in
    the middle opens fine and fails only where the damage is); a damaged one is reported, never
    replaced or deleted.
    """
    job = _WORKER
    path = Path(job["out"]) / episode_filename(seed)
    if path.exists() and not job["overwrite"]:
        try:
            verify_episode(path)
        except EpisodeError as err:
            return {"seed": seed, "status": "damaged", "error": str(err)}
        return {"seed": seed, "status": "skipped"}
    episode = record_episode(
        job["env"],
        seed,
        job["expert_kwargs"],
        job["clean_labels"],
        job.get("to_script_end", False),
        job.get("after_success_steps", 0),
    )
    if not episode.success and not job["keep_failures"]:
        return {"seed": seed, "status": "unsuccessful"}
    episode.metadata["collect_settings"] = json.dumps(recorded_settings(job), sort_keys=True)
    write_episode(path, episode, overwrite=job["overwrite"])
    return {"seed": seed, "status": "written" if episode.success else "written_unsuccessful"}


# settings of a collection that do not change what an episode file holds
_NOT_RECORDED = frozenset({"out", "overwrite", "keep_failures"})


def recorded_settings(base: dict[str, Any]) -> dict[str, Any]:
    """Everything that decides an episode's content (stored with it, compared when reusing it),
    as its JSON round trip (tuples become lists) so that it compares equal to what was stored."""
    return json.loads(json.dumps({k: v for k, v in base.items() if k not in _NOT_RECORDED and k != "env"}))


def _check_existing(path: Path, base: dict[str, Any]) -> None:
    """Refuse to reuse ``path`` unless it was recorded with exactly these settings."""
    import h5py

    want = recorded_settings(base)
    try:
        with h5py.File(path, "r") as f:
            meta = f["metadata"].attrs
            stored = meta.get("collect_settings")
            if stored is not None:
                got = json.loads(stored)
            else:  # written before the settings were stored: the attributes that existed then
                got = {
                    "task": f.attrs.get("task"),
                    "variant": f.attrs.get("variant") or None,
                    "image_size": int(meta.get("image_size", -1)),
                    "expert_kwargs": json.loads(meta.get("expert_kwargs", "{}")),
                }
                want = {k: want.get(k) for k in got}
    except (OSError, KeyError, ValueError) as err:
        raise ValueError(
            f"{path} exists but cannot be read ({err}); move it away or pass overwrite"
        ) from None
    if got != want:
        keys = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
        diff = ", ".join(f"{k.replace('_', ' ')}: {got.get(k)!r} there, {want.get(k)!r} now" for k in keys)
        raise ValueError(
            f"{path} was recorded with other settings ({diff}); use another output folder "
            "(existing episodes are never replaced silently)"
        )


def check_expert_kwargs(task: str, variant: str | None, expert_kwargs: dict[str, Any]) -> None:
    """Build the task's expert once with ``expert_kwargs`` (no rendering), so that an unknown or
    out-of-range option is refused before any worker starts or any file is written."""
    from dspv2.sim.env import make_env

    env = make_env(task, variant, render=False)
    try:
        env.reset(seed=0)
        env.make_expert(**expert_kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"expert options {expert_kwargs} for {task}: {err}") from None
    finally:
        env.close()


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    variant: str | None = None,
    seed_start: int = 0,
    image_size: int = 96,
    noise: float | None = None,
    clean_labels: bool = False,
    keep_failures: bool = False,
    overwrite: bool = False,
    workers: int = 1,
    progress: bool = True,
    expert_kwargs: dict[str, Any] | None = None,
    to_script_end: bool = False,
    after_success_steps: int = 0,
) -> dict[str, Any]:
    """Record ``episodes`` seeds (``seed_start + i``) of ``task``'s expert into ``out``.

    ``expert_kwargs`` go to the task's expert (e.g. PickAndPlace's ``stop_spread``); ``noise``
    overrides theirs. Both are recorded in each episode's metadata. ``to_script_end``: record past
    the success until the expert's script ends; ``after_success_steps``: record that many frames
    past it (:func:`record_episode`).

    Existing files are skipped (resumable) unless ``overwrite``; unsuccessful demonstrations are
    dropped unless ``keep_failures``. ``workers`` processes each build one environment and take
    seeds as they become free; each episode depends only on its seed, so the files do not depend on
    the worker count.
    """
    from dspv2.sim.tasks import get_task

    task_cls = get_task(task)
    if variant is not None and variant not in task_cls.variants:
        raise ValueError(f"task {task!r} has no variant {variant!r}; variants: {list(task_cls.variants)}")
    if episodes < 1 or workers < 1:
        raise ValueError("episodes and workers must be >= 1")
    if expert_kwargs:
        check_expert_kwargs(task, variant, expert_kwargs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)  # left by a killed run; a live parallel collector's are kept
    seeds = [seed_start + i for i in range(episodes)]
    base = {
        "task": task,
        "variant": variant,
        "out": str(out),
        "image_size": image_size,
        "expert_kwargs": {**(expert_kwargs or {}), **({} if noise is None else {"noise": noise})},
        "clean_labels": clean_labels,
        "keep_failures": keep_failures,
        "overwrite": overwrite,
    }
    _check_past_success(to_script_end, after_success_steps)
    if to_script_end:  # only when on, so that files recorded before the option still match
        base["to_script_end"] = True
    if after_success_steps:
        base["after_success_steps"] = int(after_success_steps)
    if not overwrite:  # existing files are reused: they must be what this call would have written
        for seed in seeds:
            path = out / episode_filename(seed)
            if path.exists():
                _check_existing(path, base)
    workers = min(workers, episodes)
    outcomes: list[dict[str, Any]] = []
    label = f"collect {task}" + (f" ({workers} workers)" if workers > 1 else "")
    with tqdm(total=episodes, desc=label, disable=not progress) as bar:  # closed on errors too
        if workers == 1:
            _init_worker(base)
            try:
                for seed in seeds:
                    outcomes.append(_record_seed(seed))
                    bar.update(1)
            finally:
                _WORKER.pop("env").close()
        else:
            for _, outcome in parallel_map(_record_seed, seeds, workers, _init_worker, (base,), "episode"):
                outcomes.append(outcome)
                bar.update(1)
    counts = {
        k: sum(o["status"] == k for o in outcomes)
        for k in ("written", "written_unsuccessful", "skipped", "unsuccessful")
    }
    damaged = sorted((o["seed"], o["error"]) for o in outcomes if o["status"] == "damaged")
    if damaged:
        raise EpisodeError(
            f"{len(damaged)} existing episode file(s) in {out} are damaged and were left as they are "
            f"(the other seeds were recorded): {'; '.join(err for _, err in damaged)}. Move them away "
            "and run again to record those seeds anew"
        )
    return {"task": task, "variant": variant, "out": str(out), **counts}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dspv2 collect", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, help="task name, e.g. PickAndPlace")
    parser.add_argument("--variant", default=None, help="generalization variant (default: original)")
    parser.add_argument("--episodes", type=int, default=10, help="number of seeds to run")
    parser.add_argument("--seed-start", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument(
        "--noise", type=float, default=None, help="expert action-noise scale (default: the expert's)"
    )
    parser.add_argument(
        "--clean-labels",
        action="store_true",
        help="record the expert's noise-free command as the action (DART-style recovery data)",
    )
    parser.add_argument(
        "--to-script-end",
        action="store_true",
        help="record past the success until the expert's script ends (the release and withdrawal)",
    )
    parser.add_argument(
        "--after-success-steps",
        type=int,
        default=0,
        metavar="N",
        help="record N more frames after the success is scored (e.g. the grippers' full opening)",
    )
    parser.add_argument("--keep-failures", action="store_true", help="also write unsuccessful episodes")
    parser.add_argument("--overwrite", action="store_true", help="replace existing episode files")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (one environment each)")
    parser.add_argument(
        "--expert",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option of the task's expert, value as YAML (e.g. --expert stop_spread=[0.08,0.10])",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    try:
        expert_kwargs = parse_overrides(args.expert)
    except ConfigError as err:
        parser.error(f"--expert KEY=VALUE: {err}")
    try:
        summary = collect(
            args.task,
            args.episodes,
            args.out,
            variant=args.variant,
            seed_start=args.seed_start,
            image_size=args.image_size,
            noise=args.noise,
            clean_labels=args.clean_labels,
            keep_failures=args.keep_failures,
            overwrite=args.overwrite,
            workers=args.workers,
            expert_kwargs=expert_kwargs or None,
            to_script_end=args.to_script_end,
            after_success_steps=args.after_success_steps,
        )
    except EpisodeError:
        raise  # damaged files found: one line from the command line's error handler, exit 1
    except ValueError as err:
        parser.error(str(err))
    print(json.dumps(summary))
    return 0
