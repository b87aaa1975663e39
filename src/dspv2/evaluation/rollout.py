"""Policy rollouts in the simulator and the evaluation campaign behind ``dspv2 eval``.

Execution follows the authors by default: predict a chunk, execute it open loop (all
``n_action_steps``), observe, predict again. ``execution="ensemble"`` queries the policy every step
and averages the overlapping predictions for the current step with ACT's exponential weights.

A campaign writes ``eval.json`` (per-episode records + summary, rewritten after every episode so
that an interrupted run resumes), ``eval.md`` (the table), ``success.png`` and a few mp4 videos.
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from dspv2 import geometry
from dspv2.configs import to_dict
from dspv2.evaluation.report import bar_chart, markdown_table, stage_rates, write_json
from dspv2.observation import ObservationProcessor, ObservationSpec
from dspv2.policies.base import Policy


@dataclass
class EvalConfig:
    """An evaluation campaign of one checkpoint on one task (and variant).

    Args:
        checkpoint: a ``pretrained`` folder, a ``checkpoints/<step>`` folder or a run folder (its last).
        seed: first episode seed; episode i uses ``seed + i`` (demonstrations use small seeds, so the
            default keeps evaluation scenes disjoint from training scenes).
        execution: ``open_loop`` chunks (authors) or ``ensemble`` (temporal ensembling every step).
        n_action_steps: override the policy's executed steps per chunk.
        videos: record this many episodes as mp4.
        out: output folder (default ``<run or checkpoint>/eval/<task>[-<variant>]``).
    """

    checkpoint: str = ""
    task: str = "PickAndPlace"
    variant: str | None = None
    episodes: int = 20
    seed: int = 100_000
    max_steps: int | None = None
    execution: Literal["open_loop", "ensemble"] = "open_loop"
    ensemble_decay: float = 0.01
    n_action_steps: int | None = None
    videos: int = 3
    out: str | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.videos < 0 or self.ensemble_decay < 0:
            raise ValueError("videos and ensemble_decay must be >= 0")


# EvalConfig fields that do not change an episode's outcome (a campaign may resume across them)
_NOT_RESULTS = frozenset({"episodes", "videos", "progress", "out", "checkpoint"})


def resolve_checkpoint(path: str | Path) -> Path:
    """Accept a pretrained folder, a checkpoint step folder, or a run folder."""
    p = Path(path)
    if (p / "config.json").is_file() and (p / "model.safetensors").is_file():
        return p
    if (p / "pretrained" / "config.json").is_file():
        return p / "pretrained"
    if (p / "checkpoints" / "last" / "pretrained").is_dir():
        return (p / "checkpoints" / "last" / "pretrained").resolve()
    raise FileNotFoundError(f"{p}: not a pretrained folder, checkpoint folder or run folder")


def default_output_dir(ckpt: Path) -> Path:
    """``<run>/eval`` for ``<run>/checkpoints/<step>/pretrained``, else ``<ckpt>/eval``."""
    if ckpt.name == "pretrained" and ckpt.parent.parent.name == "checkpoints":
        return ckpt.parents[2] / "eval"
    return ckpt / "eval"


class TemporalEnsembler:
    """ACT-style: average every past prediction of the current step, weight exp(-k * age_rank)."""

    def __init__(self, decay: float, horizon: int, quaternion_slices: list[slice] | None = None) -> None:
        self.decay, self.horizon = decay, horizon
        self.quats = list(quaternion_slices or [])
        self.chunks: deque[tuple[int, torch.Tensor]] = deque()

    def reset(self) -> None:
        self.chunks.clear()

    def step(self, t: int, chunk: torch.Tensor) -> torch.Tensor:
        """chunk (T, D) predicted at step t, its row 0 being step t -> the action for step t (D,)."""
        self.chunks.append((t, chunk))
        while self.chunks and t - self.chunks[0][0] >= self.horizon:
            self.chunks.popleft()
        preds = torch.stack([c[t - t0] for t0, c in self.chunks])  # oldest first
        for q in self.quats:  # q and -q are one rotation: average in the newest prediction's hemisphere
            preds[:, q] = geometry.quat_align(preds[:, q], preds[-1, q])
        w = torch.exp(-self.decay * torch.arange(len(preds), dtype=preds.dtype, device=preds.device))
        return (preds * (w / w.sum())[:, None]).sum(0)


def tile_cameras(obs: dict[str, Any]) -> np.ndarray:
    """The RGB views side by side (same height), for videos."""
    views = [np.asarray(v) for v in obs["rgb"].values()]
    h = min(v.shape[0] for v in views)
    return np.concatenate([v[:h] for v in views], axis=1)


@torch.no_grad()
def run_episode(
    env: Any,
    policy: Policy,
    processor: ObservationProcessor,
    seed: int,
    cfg: EvalConfig,
    record: bool = False,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """One rollout; returns its record (stages, success, steps, timings) and video frames."""
    obs, info = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)  # sampling policies (diffusion) draw the same noise whatever the run order
    horizon = policy.config.chunk_size - policy.config.first_executed  # chunk rows from now on
    ensembler = (
        TemporalEnsembler(cfg.ensemble_decay, horizon, policy.embodiment.quaternion_slices())
        if cfg.execution == "ensemble"
        else None
    )
    frames = [tile_cameras(obs)] if record else []
    infer_ms: list[float] = []
    steps, t0 = 0, time.perf_counter()
    limit = cfg.max_steps or getattr(env.spec, "max_episode_steps", None) or 10_000
    stages = dict(info.get("stages", {}))
    while steps < limit:
        batch = processor(obs)
        tic = time.perf_counter()
        if ensembler is None:
            queued = len(policy._queue)
            action = policy.select_action(batch)[0]
            if not queued:
                infer_ms.append(1000 * (time.perf_counter() - tic))
        else:
            batch = policy.observe(batch)
            chunk = policy.predict_action_chunk(batch)[0, policy.config.first_executed :]
            action = policy.embodiment.standardize(ensembler.step(steps, chunk))
            infer_ms.append(1000 * (time.perf_counter() - tic))
        obs, _, terminated, truncated, info = env.step(action.cpu().numpy().astype(np.float64))
        steps += 1
        stages = dict(info.get("stages", stages))
        if record:
            frames.append(tile_cameras(obs))
        if terminated or truncated:
            break
    record_ = {
        "seed": seed,
        "stages": {k: bool(v) for k, v in stages.items()},
        "success": bool(info.get("success", all(stages.values()) if stages else False)),
        "steps": steps,
        "wall_s": time.perf_counter() - t0,
        "inference_ms_mean": float(np.mean(infer_ms)) if infer_ms else None,
    }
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


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run (or resume) an evaluation campaign; returns the summary written to ``eval.json``."""
    import gymnasium as gym

    import dspv2.sim  # noqa: F401  (registers dspv2/<Task>-v0)

    ckpt = resolve_checkpoint(cfg.checkpoint)
    device = torch.device(
        "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    )
    policy = Policy.from_pretrained(ckpt, device=device)
    if cfg.n_action_steps is not None:
        policy.config.n_action_steps = cfg.n_action_steps
        policy.config.__post_init__()
    spec = policy.config.observation
    name = cfg.task + (f"-{cfg.variant}" if cfg.variant else "")
    out = Path(cfg.out) if cfg.out else default_output_dir(ckpt) / name
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"image_size": sim_render_width(spec), **cfg.env_kwargs}
    if cfg.variant:
        env_kwargs["variant"] = cfg.variant
    env = gym.make(f"dspv2/{cfg.task}-v0", **env_kwargs)
    processor = ObservationProcessor(spec, device)

    result_path = out / "eval.json"
    done: dict[int, dict[str, Any]] = {}
    if result_path.is_file():  # resume only a campaign of the same checkpoint and settings
        old = json.loads(result_path.read_text())
        same = {k: v for k, v in to_dict(cfg).items() if k not in _NOT_RESULTS}
        before = {k: v for k, v in old.get("config", {}).items() if k not in _NOT_RESULTS}
        if old.get("checkpoint") == str(ckpt) and same == before:
            done = {r["seed"]: r for r in old.get("episodes", [])}
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    bar = tqdm(seeds, desc=f"eval {name}", unit="ep", disable=not cfg.progress)
    for i, seed in enumerate(bar):
        if seed not in done:
            record, frames = run_episode(env, policy, processor, seed, cfg, record=i < cfg.videos)
            done[seed] = record
            if frames:
                _write_video(
                    frames, out / "videos" / f"episode_{seed}.mp4", fps=env.metadata.get("render_fps", 10)
                )
            summary = _summary(cfg, ckpt, [done[s] for s in seeds if s in done], name)
            write_json(summary, result_path)
        bar.set_postfix(success=f"{np.mean([done[s]['success'] for s in seeds if s in done]):.2f}")
    env.close()
    summary = _summary(cfg, ckpt, [done[s] for s in seeds], name)
    write_json(summary, result_path)
    rates = stage_rates([r["stages"] for r in summary["episodes"]])
    title = f"{policy.name} on {name} ({ckpt})"
    (out / "eval.md").write_text(markdown_table({policy.name: rates}, title=title))
    bar_chart({policy.name: rates}, out / "success.png", title=name)
    summary["out"] = str(out)
    return summary


def _summary(cfg: EvalConfig, ckpt: Path, episodes: list[dict[str, Any]], name: str) -> dict[str, Any]:
    rates = stage_rates([r["stages"] for r in episodes])
    return {
        "checkpoint": str(ckpt),
        "task": cfg.task,
        "variant": cfg.variant,
        "name": name,
        "config": to_dict(cfg),
        "stages": {k: v.to_dict() for k, v in rates.items()},
        "success": {"rate": float(np.mean([r["success"] for r in episodes])) if episodes else None},
        "episodes": episodes,
    }


def _write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1) as w:
        for f in frames:
            w.append_data(f)
