"""Policy rollouts in the simulator and the evaluation campaign behind ``dspv2 eval``.

Chunks are turned into actions by :class:`dspv2.execution.ActionScheduler`, the executor the
robot client runs too: ``open_loop`` (the authors': predict, execute ``n_action_steps``, predict
again), ``ensemble`` (ACT's temporal ensembling, a prediction every step) or ``async`` (the next
chunk is requested while the current one executes and blended in). ``latency_ms`` simulates the
inference delay: a chunk requested at step t arrives ``round(latency_ms * control_hz / 1000)``
steps later, and the robot holds or keeps executing meanwhile as it would on the real robot. Each
episode records the largest action jump at chunk seams per component (cm, degrees).

A campaign writes ``eval.json`` (per-episode records + summary, rewritten after every episode so
that an interrupted run resumes), ``eval.md`` (the table), ``success.png`` and a few mp4 videos
(every camera tiled at a readable size, with the step, the stage flags and, at the end, the
outcome and failure reason burned in).

Results belong to one checkpoint: ``eval.json`` records the checkpoint's resolved path and the
sha256 of its files. Running again into the same folder resumes only the same checkpoint (named by
any path) with the same settings; another checkpoint or other settings are refused, never mixed in
or written over.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from dspv2.configs import ConfigError, to_dict
from dspv2.evaluation.report import bar_chart, markdown_table, stage_rates, write_json
from dspv2.execution import (
    ActionLayout,
    ActionScheduler,
    SimulatedLatency,
    check_ensemble_decay,
    latency_steps,
    seam_jumps,
)
from dspv2.observation import ObservationProcessor, ObservationSpec
from dspv2.policies.base import Policy
from dspv2.training.checkpoint import resolve_checkpoint


@dataclass
class EvalConfig:
    """An evaluation campaign of one checkpoint on one task (and variant).

    Args:
        checkpoint: a ``pretrained`` folder, a ``checkpoints/<step>`` folder or a run folder (its last).
        seed: first episode seed; episode i uses ``seed + i`` (demonstrations use small seeds, so the
            default keeps evaluation scenes disjoint from training scenes).
        execution: the executor (``dspv2 eval --executor``): ``open_loop`` chunks (authors),
            ``ensemble`` (temporal ensembling) or ``async`` (next chunk requested while executing).
        latency_ms: simulated inference latency (0 = the chunk is there at the step it is asked for).
        request_at: ``async``: ask for the next chunk when this many actions remain (None = the
            latency in steps plus ``blend_steps``).
        blend_steps: ``async``: steps over which the old chunk is blended into the new one.
        n_action_steps: override the policy's executed steps per chunk.
        videos: record this many episodes as mp4.
        out: output folder (default ``<run or checkpoint>/eval/<task>[-<variant>]``).
        precision: ``fp32`` (reference) or ``bf16`` inference (see :mod:`dspv2.policies.precision`).
        workers: run the episodes in this many processes (each loads the policy and builds one
            environment, with an equal share of this process's torch threads); an episode depends
            only on its seed, so the results do not depend on the worker count.
    """

    checkpoint: str = ""
    task: str = "PickAndPlace"
    variant: str | None = None
    episodes: int = 20
    seed: int = 100_000
    max_steps: int | None = None
    execution: Literal["open_loop", "ensemble", "async"] = "ensemble"
    ensemble_decay: float = 0.01
    latency_ms: float = 0.0
    request_at: int | None = None
    blend_steps: int = 3
    n_action_steps: int | None = None
    videos: int = 3
    out: str | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["fp32", "bf16"] = "fp32"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    workers: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.videos < 0:
            raise ValueError(f"videos must be >= 0, got {self.videos}")
        check_ensemble_decay(self.ensemble_decay)
        if (
            self.latency_ms < 0
            or self.blend_steps < 0
            or (self.request_at is not None and self.request_at < 1)
        ):
            raise ValueError("latency_ms and blend_steps must be >= 0, request_at >= 1")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


# EvalConfig fields that do not change an episode's outcome (a campaign may resume across them)
_NOT_RESULTS = frozenset({"episodes", "videos", "progress", "out", "checkpoint", "workers"})


def default_output_dir(ckpt: Path) -> Path:
    """``<run>/eval`` for ``<run>/checkpoints/<step>/pretrained``, else ``<ckpt>/eval``."""
    if ckpt.name == "pretrained" and ckpt.parent.parent.name == "checkpoints":
        return ckpt.parents[2] / "eval"
    return ckpt / "eval"


def make_scheduler(policy: Policy, cfg: EvalConfig) -> ActionScheduler:
    """The executor of ``cfg`` for ``policy``'s chunks (rows from the current step on)."""
    pc = policy.config
    return ActionScheduler(
        ActionLayout.from_embodiment(policy.embodiment),
        horizon=pc.chunk_size - pc.first_executed,
        n_action_steps=pc.n_action_steps,
        mode=cfg.execution,
        ensemble_decay=cfg.ensemble_decay,
        request_at=cfg.request_at,
        blend_steps=cfg.blend_steps,
    )


def control_hz(env: Any) -> float:
    """The environment's action rate (the simulator's ``control_hz``)."""
    config = getattr(env.unwrapped, "config", None)
    return float(getattr(config, "control_hz", None) or env.metadata.get("render_fps", 10.0))


VIDEO_VIEW_PX = 256  # each camera is upscaled to at least this height in videos, so text is legible


def video_frame(rgb: dict[str, np.ndarray], lines: list[str]) -> np.ndarray:
    """The cameras tiled in a grid, upscaled to a readable size, with ``lines`` burned in."""
    from dspv2.sim.render import annotate, tile_frame

    views = {k: np.asarray(v) for k, v in rgb.items()}
    h = min(v.shape[0] for v in views.values())
    views = {k: v[:h, : v.shape[1]] for k, v in views.items()}
    scale = max(1, math.ceil(VIDEO_VIEW_PX / max(h, 1)))
    frame = annotate(tile_frame(views), lines, scale, font_size=max(14, h * scale // 14))
    pad_h, pad_w = (-frame.shape[0]) % 16, (-frame.shape[1]) % 16  # H.264 macro blocks
    return np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0))) if pad_h or pad_w else frame


def _flags(stages: dict[str, bool]) -> str:
    return "  ".join(f"{k}: {'yes' if v else 'no'}" for k, v in stages.items())


@torch.no_grad()
def run_episode(
    env: Any,
    policy: Policy,
    processor: ObservationProcessor,
    seed: int,
    cfg: EvalConfig,
    record: bool = False,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One rollout; returns its record (stages, success, steps, timings, seam jumps) and video frames."""
    obs, info = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)  # sampling policies (diffusion) draw the same noise whatever the run order
    first = policy.config.first_executed
    history = policy.config.n_obs_steps > 1  # every frame must enter the policy's history
    driver = SimulatedLatency(make_scheduler(policy, cfg), latency_steps(cfg.latency_ms, control_hz(env)))
    frames: list[tuple[dict[str, np.ndarray], dict[str, bool]]] = []  # (cameras, stage flags) per step
    infer_ms: list[float] = []
    actions: list[np.ndarray] = []  # from the first action that came from a chunk (not the first wait)
    seams: list[bool] = []
    steps, t0, truncated = 0, time.perf_counter(), False
    limit = cfg.max_steps or getattr(env.spec, "max_episode_steps", None) or 10_000
    stages = dict(info.get("stages", {}))
    if record:
        frames.append(({k: np.array(v) for k, v in obs["rgb"].items()}, dict(stages)))
    while steps < limit:
        batch = policy.observe(processor(obs)) if history else None

        def infer(obs: Any = obs, batch: Any = batch) -> np.ndarray:
            batch = batch if batch is not None else processor(obs)  # To = 1: only when asked
            tic = time.perf_counter()
            chunk = policy.predict_action_chunk(batch)[0, first:]
            infer_ms.append(1000 * (time.perf_counter() - tic))
            return chunk.float().cpu().numpy()

        action = driver.step(infer, state=obs["state"])
        if actions or not driver.scheduler.held:
            actions.append(action)
            seams.append(driver.scheduler.seam)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        stages = dict(info.get("stages", stages))
        if record:
            frames.append(({k: np.array(v) for k, v in obs["rgb"].items()}, dict(stages)))
        if terminated or truncated:
            break
    success = bool(info.get("success", all(stages.values()) if stages else False))
    timed_out = steps >= limit or bool(truncated)  # the campaign's limit or the task's own
    failure = "" if success else str(info.get("failure") or ("time limit" if timed_out else ""))
    record_ = {
        "seed": seed,
        "stages": {k: bool(v) for k, v in stages.items()},
        "success": success,
        "failure": failure,
        "steps": steps,
        "wall_s": time.perf_counter() - t0,
        "inference_ms_mean": float(np.mean(infer_ms)) if infer_ms else None,
        "requests": driver.requests,
        "hold_steps": driver.scheduler.holds,
        "jumps": seam_jumps(np.stack(actions), seams, driver.scheduler.layout) if actions else {},
    }
    task = getattr(env.unwrapped, "task", None)
    if task is not None and hasattr(task, "outcome"):  # where the objects ended up (sim tasks)
        record_["outcome"] = task.outcome(env.unwrapped.sim)
    return record_, frames


def sim_render_width(spec: ObservationSpec) -> int:
    """The simulator camera width to evaluate a policy at: the size of its training frames
    (``render_size``) when recorded, else the smallest 16:9 frame that covers its input size."""
    from dspv2.sim.robot import image_shape, width_covering

    if spec.render_size is None:
        return width_covering(*spec.image_size)
    h, w = (int(v) for v in spec.render_size)
    if image_shape(w) != (h, w):
        raise ValueError(
            f"the policy was trained on {h}x{w} frames, which the simulator's 16:9 cameras do not render "
            f"(at width {w} they give {image_shape(w)[0]}x{w}); frames from the simulator's old square "
            "cameras cannot be reproduced: train on episodes recorded with the current cameras"
        )
    return w


def _open_campaign(cfg: EvalConfig) -> tuple[Path, str, Policy, Any, ObservationProcessor]:
    """The checked checkpoint, its fingerprint, the loaded policy, the environment and the
    observation processor of a campaign (in the campaign's process and in each worker)."""
    import gymnasium as gym

    import dspv2.sim  # noqa: F401  (registers dspv2/<Task>-v0)
    from dspv2.sim.tasks import get_task
    from dspv2.training.checkpoint import CheckpointError, pretrained_fingerprint

    try:
        task_cls = get_task(cfg.task)
    except ValueError as err:
        raise ConfigError(f"task: {err}") from None
    if cfg.variant is not None and cfg.variant not in task_cls.variants:
        raise ConfigError(
            f"variant: {cfg.task} has no variant {cfg.variant!r}; variants: {list(task_cls.variants)}"
        )
    ckpt = resolve_checkpoint(cfg.checkpoint)
    fingerprint = pretrained_fingerprint(ckpt)  # verifies the files against the checkpoint's manifest
    device = torch.device(
        "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    )
    try:
        policy = Policy.from_pretrained(ckpt, device=device, precision=cfg.precision)
    except (ConfigError, FileNotFoundError):
        raise
    except Exception as err:  # safetensors/torch raise many types for a damaged file
        raise CheckpointError(f"{ckpt}: cannot be loaded ({type(err).__name__}: {err})") from err
    if cfg.n_action_steps is not None:
        policy.config.n_action_steps = cfg.n_action_steps
        policy.config.__post_init__()
    spec = policy.config.observation
    env_kwargs = {"image_size": sim_render_width(spec), **cfg.env_kwargs}
    if cfg.variant:
        env_kwargs["variant"] = cfg.variant
    env = gym.make(f"dspv2/{cfg.task}-v0", **env_kwargs)
    processor = ObservationProcessor(spec, device)  # the simulator is trusted: no robot limits
    return ckpt, fingerprint, policy, env, processor


def _episode_with_video(
    env: Any,
    policy: Policy,
    processor: ObservationProcessor,
    seed: int,
    cfg: EvalConfig,
    out: Path,
    video: bool,
) -> dict[str, Any]:
    record, frames = run_episode(env, policy, processor, seed, cfg, record=video)
    if frames:
        path = out / "videos" / f"episode_{seed}.mp4"
        write_episode_video(frames, record, path, fps=env.metadata.get("render_fps", 10))
    return record


_WORKER: dict[str, Any] = {}  # an evaluation worker's campaign (policy, environment, settings)


def _init_eval_worker(cfg: EvalConfig, out: str, threads: int) -> None:
    torch.set_num_threads(threads)
    _, _, policy, env, processor = _open_campaign(cfg)
    _WORKER.update(cfg=cfg, out=Path(out), policy=policy, env=env, processor=processor)


def _eval_worker_episode(job: tuple[int, bool]) -> dict[str, Any]:
    seed, video = job
    w = _WORKER
    return _episode_with_video(w["env"], w["policy"], w["processor"], seed, w["cfg"], w["out"], video)


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run (or resume) an evaluation campaign; returns the summary written to ``eval.json``."""
    from dspv2.workers import parallel_map

    ckpt, fingerprint, policy, env, processor = _open_campaign(cfg)
    name = cfg.task + (f"-{cfg.variant}" if cfg.variant else "")
    out = Path(cfg.out) if cfg.out else default_output_dir(ckpt) / name
    out.mkdir(parents=True, exist_ok=True)
    result_path = out / "eval.json"
    done = _resumable_results(result_path, cfg, ckpt, fingerprint)
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    jobs = [(seed, i < cfg.videos) for i, seed in enumerate(seeds) if seed not in done]
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(jobs), desc=f"eval {name}", unit="ep",
               disable=not cfg.progress)  # fmt: skip
    if cfg.workers > 1 and len(jobs) > 1:
        env.close()  # the workers build their own
        threads = max(1, torch.get_num_threads() // cfg.workers)
        finished = (
            (seed, record)
            for (seed, _), record in parallel_map(
                _eval_worker_episode,
                jobs,
                cfg.workers,
                initializer=_init_eval_worker,
                initargs=(cfg, str(out), threads),
                what="episode",
            )  # fmt: skip
        )
    else:
        finished = ((s, _episode_with_video(env, policy, processor, s, cfg, out, v)) for s, v in jobs)
    for seed, record in finished:
        done[seed] = record  # every finished episode is on disk at once (the campaign resumes)
        summary = _summary(cfg, ckpt, fingerprint, [done[s] for s in seeds if s in done], name)
        write_json(summary, result_path)
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([done[s]['success'] for s in seeds if s in done]):.2f}")
    bar.close()
    env.close()
    summary = _summary(cfg, ckpt, fingerprint, [done[s] for s in seeds], name)
    write_json(summary, result_path)
    rates = stage_rates([r["stages"] for r in summary["episodes"]])
    title = f"{policy.name} on {name} ({ckpt})"
    (out / "eval.md").write_text(markdown_table({policy.name: rates}, title=title))
    bar_chart({policy.name: rates}, out / "success.png", title=name)
    summary["out"] = str(out)
    return summary


def _resumable_results(
    result_path: Path, cfg: EvalConfig, ckpt: Path, fingerprint: str
) -> dict[int, dict[str, Any]]:
    """Finished episodes of an earlier campaign in the same folder, keyed by seed; refuses to mix
    results of another checkpoint (by content, whatever path named it) or of other settings."""
    if not result_path.is_file():
        return {}
    try:
        old = json.loads(result_path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(
            f"{result_path}: unreadable ({err}); move it away or choose another --out"
        ) from None
    old_fp = old.get("checkpoint_sha256")
    same_checkpoint = old_fp == fingerprint if old_fp else old.get("checkpoint") == str(ckpt)
    if not same_checkpoint:
        raise ConfigError(
            f"{result_path} holds results of another checkpoint ({old.get('checkpoint')}, sha256 "
            f"{str(old_fp)[:12]}; now {ckpt}, sha256 {fingerprint[:12]}); choose another --out "
            "(results of two checkpoints are never mixed or overwritten)"
        )
    now = {k: v for k, v in to_dict(cfg).items() if k not in _NOT_RESULTS}
    before = {k: v for k, v in old.get("config", {}).items() if k not in _NOT_RESULTS}
    changed = sorted(k for k in set(now) | set(before) if now.get(k) != before.get(k))
    if changed:
        diff = ", ".join(f"{k}: {before.get(k)!r} there, {now.get(k)!r} now" for k in changed)
        raise ConfigError(f"{result_path} was made with other settings ({diff}); choose another --out")
    return {r["seed"]: r for r in old.get("episodes", [])}


def _summary(
    cfg: EvalConfig, ckpt: Path, fingerprint: str, episodes: list[dict[str, Any]], name: str
) -> dict[str, Any]:
    rates = stage_rates([r["stages"] for r in episodes])
    return {
        "checkpoint": str(ckpt),
        "checkpoint_sha256": fingerprint,
        "task": cfg.task,
        "variant": cfg.variant,
        "name": name,
        "config": to_dict(cfg),
        "stages": {k: v.to_dict() for k, v in rates.items()},
        "success": {"rate": float(np.mean([r["success"] for r in episodes])) if episodes else None},
        "jumps": largest_jumps(episodes),
        "episodes": episodes,
    }


def largest_jumps(episodes: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """The largest per-episode jump of every component and unit, at seams and within chunks."""
    out: dict[str, dict[str, dict[str, float]]] = {"seam": {}, "within": {}}
    for ep in episodes:
        for where, comps in ep.get("jumps", {}).items():
            for comp, units in comps.items():
                slot = out.setdefault(where, {}).setdefault(comp, {})
                for unit, value in units.items():
                    slot[unit] = max(slot.get(unit, 0.0), value)
    return out


def write_episode_video(
    frames: list[tuple[dict[str, np.ndarray], dict[str, bool]]],
    record: dict[str, Any],
    path: Path,
    fps: float,
) -> Path:
    """mp4 of a rollout: per step the tiled cameras with seed, step and stage flags burned in; the
    last frame, held for a second, adds the outcome (SUCCESS, or FAILED and the reason)."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    outcome = "SUCCESS" if record["success"] else f"FAILED: {record.get('failure') or 'stages not reached'}"
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=16) as w:
        for t, (rgb, flags) in enumerate(frames):
            lines = [f"seed {record['seed']}  step {t}/{record['steps']}", _flags(flags)]
            last = t == len(frames) - 1
            frame = video_frame(rgb, [*lines, outcome] if last else lines)
            for _ in range(max(1, round(fps)) if last else 1):
                w.append_data(frame)
    return path
