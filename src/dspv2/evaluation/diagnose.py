"""``dspv2 diagnose``: open-loop action error of a checkpoint on held-out episodes, in robot units.

    dspv2 diagnose --checkpoint runs/quickstart/run --episodes runs/quickstart/episodes

For every evaluated frame t of an episode the policy predicts its chunk from that frame's recorded
observation, through the same live path as evaluation and serving (``ObservationProcessor``), and
each predicted step is compared with the recorded action of the same step:

- poses (torso, arms, head): position error in cm and rotation error in degrees;
- the chassis: the predicted per-step deltas are integrated over the chunk and compared with the
  recorded ones integrated the same way (cm, degrees);
- grippers: absolute error of the opening (0 = closed, 1 = open).

The normalized MSE is taken on the policy's features before they are decoded (the training loss's
space, rotations as 6-D vectors), so it matches the validation loss. Errors are reported over all
frames and over the **grasp window** (from 2 s before to 0.5 s after
each recorded gripper closing), where a few cm decide success, each for the whole chunk and for its
first step alone (``all_next``, ``grasp_next``: the action executed next; the whole chunk's error
also contains how uncertain the demonstrations' timing is over the horizon). The last
``dataset.label_only_tail`` frames of a run trained with one are not scored: they were labels only,
never inputs (nor the ``dataset.drop_tail`` frames, which the run never saw). Two references sit
beside the policy:

- ``hold``: predict the current state for every step (the chassis stands still), which a policy
  that has learned nothing but "stay near where you are" matches;
- ``blind``: a state-only MLP (no camera) fitted on the run's training episodes found in
  ``--episodes``; it knows the demonstrations' average motion from each posture but not where the
  objects are. A checkpoint whose normalized error is not below it has not learned to use its
  cameras, and is flagged.

The **scene effect** asks the same question directly: each frame is predicted once more with the
cameras of another held-out episode and this frame's state, and the mean squared change of the
chunk (normalized features) is compared with the policy's own error. A policy whose chunk barely
moves when the scene changes acts from its state alone, and is flagged too.

Outputs ``diagnose.json`` and ``diagnose.png`` in ``--out`` (default ``<run>/diagnose``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

GRASP_BEFORE_S, GRASP_AFTER_S = 2.0, 0.5


@dataclass
class DiagnoseConfig:
    """What ``dspv2 diagnose`` evaluates.

    Args:
        checkpoint: a run folder, checkpoint folder or pretrained folder.
        episodes: folder of episode files; the run's validation episodes are used when they are in
            it (else every file), its training episodes fit the blind baseline.
        out: output folder (default ``<run>/diagnose`` or ``<checkpoint>/diagnose``).
        max_episodes: evaluate at most this many held-out episodes.
        frame_stride: evaluate every k-th frame (the grasp window is always evaluated densely).
        blind_steps: optimizer steps of the blind baseline (0 = no blind baseline).
        label_only_tail: skip the last N frames of each episode, as training did with
            ``dataset.label_only_tail`` (those frames were never inputs, only later rows of earlier
            chunks); None = the run's own setting, its ``drop_tail`` added (0 when the run's config
            is not found).
        device: ``auto``, ``cpu`` or ``cuda``.
    """

    checkpoint: str = ""
    episodes: str = ""
    out: str | None = None
    max_episodes: int = 10
    frame_stride: int = 4
    blind_steps: int = 1500
    label_only_tail: int | None = None
    device: str = "auto"
    progress: bool = True

    def __post_init__(self) -> None:
        if self.max_episodes < 1 or self.frame_stride < 1 or self.blind_steps < 0:
            raise ValueError("max_episodes and frame_stride must be >= 1, blind_steps >= 0")
        if self.label_only_tail is not None and self.label_only_tail < 0:
            raise ValueError(f"label_only_tail must be >= 0, got {self.label_only_tail}")


# ----------------------------------------------------------------------------- errors in robot units
def _chassis_path(deltas: np.ndarray) -> np.ndarray:
    """(T, 3) per-step body-frame deltas -> (T, 3) poses relative to the start."""
    from dspv2 import geometry

    return geometry.se2_integrate(np.zeros(3), deltas)


def component_errors(embodiment: Any, pred: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """Per-component errors of one chunk (T, D) against the recorded actions (T, D), each (T,).

    Keys: ``<pose>.pos_cm``, ``<pose>.rot_deg``, ``chassis.pos_cm``, ``chassis.yaw_deg``, ``<scalar>``.
    """
    from dspv2 import geometry

    out: dict[str, np.ndarray] = {}
    for comp in embodiment.components:
        s = embodiment.slice(comp.name)
        p, t = pred[:, s], target[:, s]
        if comp.kind == "pose":
            out[f"{comp.name}.pos_cm"] = 100 * np.linalg.norm(p[:, :3] - t[:, :3], axis=1)
            out[f"{comp.name}.rot_deg"] = np.degrees(geometry.quat_angle(p[:, 3:7], t[:, 3:7]))
        elif comp.kind == "se2_delta":
            pp, tp = _chassis_path(p), _chassis_path(t)
            out[f"{comp.name}.pos_cm"] = 100 * np.linalg.norm(pp[:, :2] - tp[:, :2], axis=1)
            out[f"{comp.name}.yaw_deg"] = np.degrees(np.abs(geometry.wrap_angle(pp[:, 2] - tp[:, 2])))
        else:
            out[comp.name] = np.abs(p[:, 0] - t[:, 0])
    return out


def grasp_frames(action: np.ndarray, embodiment: Any, fps: float) -> np.ndarray:
    """(N,) bool: frames within [-2 s, +0.5 s] of a recorded gripper closing (opening crosses 0.5)."""
    n = len(action)
    window = np.zeros(n, bool)
    before, after = round(GRASP_BEFORE_S * fps), round(GRASP_AFTER_S * fps)
    for comp in embodiment.components:
        if comp.kind != "scalar" or "gripper" not in comp.name:
            continue
        g = action[:, embodiment.slice(comp.name).start]
        for t in np.flatnonzero((g[:-1] >= 0.5) & (g[1:] < 0.5)) + 1:
            window[max(0, t - before) : min(n, t + after + 1)] = True
    return window


def hold_chunk(embodiment: Any, state: np.ndarray, horizon: int) -> np.ndarray:
    """The 'stay where you are' prediction: the current state for every step, chassis still."""
    chunk = np.repeat(state[None].astype(np.float64), horizon, 0)
    if embodiment.chassis is not None:
        chunk[:, embodiment.slice(embodiment.chassis)] = 0.0
    return chunk


def target_chunk(action: np.ndarray, t: int, horizon: int, embodiment: Any) -> tuple[np.ndarray, np.ndarray]:
    """Recorded actions t .. t + horizon - 1 (padded like the dataset pads) and their validity."""
    n = len(action)
    idx = np.arange(t, t + horizon)
    valid = idx < n
    chunk = action[np.clip(idx, 0, n - 1)].astype(np.float64).copy()
    if embodiment.chassis is not None:
        chunk[~valid, embodiment.slice(embodiment.chassis)] = 0.0
    return chunk, valid


# ----------------------------------------------------------------------------- the blind baseline
def fit_blind_baseline(
    policy: Any, episodes: list[tuple[np.ndarray, np.ndarray]], steps: int, label_only_tail: int = 0
) -> Any:
    """A state-only MLP: normalized state features (no chassis) -> the normalized action chunk.

    Trained with the policy's own normalization on the given (state, action) episodes, anchored on
    the same frames as the policy (not the last ``label_only_tail``); returns a function
    state (D,) -> (chunk (T, D) in robot units, its normalized features (T, F)).
    """
    import torch
    from torch import nn

    cfg = policy.config
    horizon = cfg.chunk_size - cfg.first_executed
    emb = policy.embodiment
    xs, ys = [], []
    for state, action in episodes:
        for t in range(len(state) - label_only_tail):
            xs.append(state[t])
            ys.append(target_chunk(action, t, horizon, emb)[0])
    x = policy.policy_state(policy.normalize("state", torch.as_tensor(np.stack(xs))))
    y = policy.normalize(
        "action", torch.as_tensor(np.stack(ys)), state=torch.as_tensor(np.stack(xs))
    ).flatten(1)
    g = torch.Generator().manual_seed(0)
    net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU())
    net.append(nn.Linear(256, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(steps, 1))
    for _ in range(steps):
        idx = torch.randint(0, len(x), (256,), generator=g)
        loss = ((net(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()

    @torch.no_grad()
    def predict(state: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
        s = policy.policy_state(policy.normalize("state", torch.as_tensor(state[None])))
        feats = net(s).view(1, horizon, -1)
        return policy.unnormalize_actions(feats, torch.as_tensor(state[None]))[0].double().numpy(), feats[0]

    return predict


# ----------------------------------------------------------------------------- the campaign
def _frames(reader: Any, spec: Any, t: int) -> dict[str, Any]:
    """The live observation of frame t of an episode (what the robot client would send)."""
    depth = [spec.depth_camera] if spec.needs_depth else []
    return reader.observation(t, list(dict.fromkeys([*spec.views, *depth])), depth_cameras=depth)


def _run_dir(ckpt: Path) -> Path | None:
    if ckpt.name == "pretrained" and ckpt.parent.parent.name == "checkpoints":
        return ckpt.parents[2]
    return None


def _trained_label_only_tail(run: Path | None) -> int:
    """The frames at each episode's end that the run never used as inputs: its ``dataset.label_only_tail``
    plus its ``dataset.drop_tail`` (0 if unknown)."""
    import yaml

    path = run / "config.yaml" if run is not None else None
    if path is None or not path.is_file():
        return 0
    data = yaml.safe_load(path.read_text()) or {}
    dataset = data.get("dataset") or {}
    return int(dataset.get("label_only_tail") or 0) + int(dataset.get("drop_tail") or 0)


def _split(ckpt: Path) -> tuple[list[str], list[str]]:
    state = ckpt.parent / "training_state" / "state.json"
    if not state.is_file():
        return [], []
    data = json.loads(state.read_text())
    return list(data.get("train_episodes", [])), list(data.get("val_episodes", []))


def _summarize(errors: dict[str, list[np.ndarray]]) -> dict[str, dict[str, float]]:
    out = {}
    for key, parts in errors.items():
        v = np.concatenate(parts) if parts else np.zeros(0)
        out[key] = {
            "mean": float(v.mean()) if v.size else math.nan,
            "p90": float(np.percentile(v, 90)) if v.size else math.nan,
        }
    return out


# below this share of its own error, a policy's chunk does not depend on what it sees (measured on
# PickAndPlace: 0.8 with the DETR readout, 3.9 with the all-tokens one; a state-only policy has 0)
SCENE_EFFECT_FLOOR = 0.1


@contextmanager
def _maybe_reader(files: dict[str, Path], name: str | None) -> Iterator[Any]:
    from dspv2.data.episode import EpisodeReader

    if name is None:
        yield None
        return
    with EpisodeReader(files[name]) as reader:
        yield reader


def diagnose(cfg: DiagnoseConfig) -> dict[str, Any]:
    """Run the open-loop diagnosis; writes and returns the report (see the module docstring)."""
    import torch
    from tqdm.auto import tqdm

    from dspv2.data.episode import EpisodeReader, list_episodes
    from dspv2.evaluation.rollout import resolve_checkpoint
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    ckpt = resolve_checkpoint(cfg.checkpoint)
    run = _run_dir(ckpt)
    out = Path(cfg.out) if cfg.out else (run or ckpt) / "diagnose"
    device = torch.device(
        "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    )
    policy = Policy.from_pretrained(ckpt, device=device)
    if policy.config.n_obs_steps != 1:
        raise ValueError(
            f"diagnose supports single-frame policies (n_obs_steps = 1); {policy.name} has "
            f"{policy.config.n_obs_steps}"
        )
    emb, spec = policy.embodiment, policy.config.observation
    files = {p.stem: p for p in list_episodes(cfg.episodes)}
    if not files:
        raise FileNotFoundError(f"{cfg.episodes}: no episode files")
    train_names, val_names = _split(ckpt)
    held_out = [n for n in val_names if n in files]
    which = "the run's validation episodes" if held_out else "all episodes in the folder (no split found)"
    held_out = (held_out or sorted(files))[: cfg.max_episodes]
    horizon = policy.config.chunk_size - policy.config.first_executed
    processor = ObservationProcessor(spec, device)
    # the run's label-only tail: those frames were never inputs, only later rows of earlier chunks
    tail = cfg.label_only_tail if cfg.label_only_tail is not None else _trained_label_only_tail(run)

    blind = None
    fit_names = [n for n in train_names if n in files]
    t0 = time.perf_counter()
    if cfg.blind_steps and fit_names:
        data = []
        for n in fit_names:
            with EpisodeReader(files[n]) as r:
                data.append((np.asarray(r.state), np.asarray(r.action)))
        blind = fit_blind_baseline(policy.cpu(), data, cfg.blind_steps, tail)
        policy.to(device)
    blind_s = time.perf_counter() - t0

    methods = ["policy", "hold"] + (["blind"] if blind else [])
    errors: dict[str, dict[str, dict[str, list[np.ndarray]]]] = {
        m: {g: {} for g in ("all", "grasp", "all_next", "grasp_next")} for m in methods
    }
    norm_mse: dict[str, list[float]] = {m: [] for m in methods}
    frames_done = 0
    scene_effect: list[float] = []
    bar = tqdm(held_out, desc="diagnose", unit="ep", disable=not cfg.progress)
    for i, name in enumerate(bar):
        other_name = held_out[(i + 1) % len(held_out)] if len(held_out) > 1 else None
        with EpisodeReader(files[name]) as reader, _maybe_reader(files, other_name) as other:
            state, action = np.asarray(reader.state), np.asarray(reader.action)
            grasp = grasp_frames(action, emb, float(reader.fps))
            for t in range(len(state) - tail):
                if t % cfg.frame_stride and not grasp[t]:
                    continue
                target, valid = target_chunk(action, t, horizon, emb)
                frame = _frames(reader, spec, t)
                batch = processor(frame)
                feats = policy.predict_action_features(batch)[0, policy.config.first_executed :].cpu()
                hold = hold_chunk(emb, state[t], horizon)
                current = torch.as_tensor(state[t])
                # (robot units, normalized features): the features are the training loss's space
                preds = {
                    "policy": (policy.unnormalize_actions(feats, current).double().numpy(), feats),
                    "hold": (hold, policy.normalize("action", torch.as_tensor(hold), state=current)),
                }
                if blind:
                    preds["blind"] = blind(state[t])
                if other is not None:  # the same state in another episode's scene
                    swapped = _frames(other, spec, min(t, len(other.state) - 1))
                    swapped["state"] = state[t]  # and the robot's own motion: only the scene differs
                    swapped["odometry"] = frame["odometry"]
                    f_other = policy.predict_action_features(processor(swapped))[
                        0, policy.config.first_executed :
                    ]
                    scene_effect.append(float(((f_other.cpu() - feats)[valid] ** 2).mean()))
                tgt_n = policy.normalize("action", torch.as_tensor(target[valid]), state=current)
                for m, (p, p_n) in preds.items():
                    errs = component_errors(emb, p, target)
                    for key, v in errs.items():
                        for group in ("all", "grasp") if grasp[t] else ("all",):
                            errors[m][group].setdefault(key, []).append(v[valid])
                            errors[m][f"{group}_next"].setdefault(key, []).append(v[:1])
                    norm_mse[m].append(float(((p_n[valid] - tgt_n) ** 2).mean()))
                frames_done += 1
    report: dict[str, Any] = {
        "checkpoint": str(ckpt),
        "episodes": held_out,
        "which_episodes": which,
        "frames": frames_done,
        "frame_stride": cfg.frame_stride,
        "label_only_tail": tail,
        "blind_fit_episodes": len(fit_names) if blind else 0,
        "blind_fit_s": blind_s,
        "normalized_mse": {m: float(np.mean(v)) for m, v in norm_mse.items()},
        "errors": {m: {g: _summarize(e) for g, e in groups.items()} for m, groups in errors.items()},
    }
    ref = "blind" if blind else "hold"
    report["flagged"] = report["normalized_mse"]["policy"] >= report["normalized_mse"][ref]
    report["flag_reference"] = ref
    # how much the chunk moves when only the scene changes, relative to the policy's own error
    effect = float(np.mean(scene_effect)) if scene_effect else None
    report["scene_effect"] = effect
    report["scene_effect_ratio"] = effect / report["normalized_mse"]["policy"] if effect is not None else None
    report["ignores_scene"] = bool(effect is not None and report["scene_effect_ratio"] < SCENE_EFFECT_FLOOR)
    report["flagged"] = bool(report["flagged"] or report["ignores_scene"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "diagnose.json").write_text(json.dumps(report, indent=1))
    plot_diagnosis(report, out / "diagnose.png")
    report["out"] = str(out)
    return report


def plot_diagnosis(report: dict[str, Any], path: Path) -> Path:
    """Bars per component (policy vs references), all frames and the grasp window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(report["errors"])
    keys = list(report["errors"]["policy"]["all"])
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.7 * len(keys)), 7), sharex=True)
    width = 0.8 / len(methods)
    colours = {"policy": "#1f77b4", "hold": "#aaaaaa", "blind": "#ff7f0e"}
    for ax, group in zip(axes, ("all", "grasp")):
        for i, m in enumerate(methods):
            vals = [report["errors"][m][group].get(k, {}).get("mean", np.nan) for k in keys]
            ax.bar(np.arange(len(keys)) + i * width, vals, width, label=m, color=colours.get(m))
        ax.set_ylabel("mean error")
        ax.set_title(f"{'all frames' if group == 'all' else 'grasp window'} (cm | deg | opening)")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend()
    axes[1].set_xticks(np.arange(len(keys)) + 0.4 - width / 2, keys, rotation=60, ha="right", fontsize=8)
    mse = report["normalized_mse"]
    flag = "  FLAGGED: no better than the no-camera baseline" if report["flagged"] else ""
    fig.suptitle(
        "open-loop error on held-out episodes; normalized MSE "
        + ", ".join(f"{m} {v:.4f}" for m, v in mse.items())
        + flag,
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_report(report: dict[str, Any]) -> str:
    """A short text table: per component, policy vs references (all frames / grasp window)."""
    methods = list(report["errors"])
    lines = [
        f"open-loop error on {len(report['episodes'])} episodes ({report['which_episodes']}), "
        f"{report['frames']} frames"
    ]
    lines.append(f"{'component':22s}" + "".join(f"{m + ' all':>12s}{m + ' grasp':>13s}" for m in methods))
    for key in report["errors"]["policy"]["all"]:
        row = f"{key:22s}"
        for m in methods:
            a = report["errors"][m]["all"][key]["mean"]
            g = report["errors"][m]["grasp"].get(key, {}).get("mean", math.nan)
            row += f"{a:12.2f}{g:13.2f}"
        lines.append(row)
    lines.append("normalized MSE: " + ", ".join(f"{m} {v:.4f}" for m, v in report["normalized_mse"].items()))
    if report.get("scene_effect") is not None:
        lines.append(
            f"scene effect: swapping in another episode's cameras (same state) moves the chunk by "
            f"{report['scene_effect']:.4f} (normalized MSE), {report['scene_effect_ratio']:.2f} of the error"
        )
    if report["normalized_mse"]["policy"] >= report["normalized_mse"][report["flag_reference"]]:
        lines.append(
            f"WARNING: the policy's error is not below the {report['flag_reference']} baseline's: "
            "it does not use its cameras (train longer, on more demonstrations, or check the inputs)"
        )
    if report.get("ignores_scene"):
        lines.append(
            "WARNING: the policy's actions barely change with the scene: it acts from its state alone "
            "(see docs/dspv2.md, 'The CPU configuration')"
        )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from dspv2.configs import ConfigError, load_config

    p = argparse.ArgumentParser(prog="dspv2 diagnose", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="run folder, checkpoint folder or pretrained folder")
    p.add_argument("--episodes", required=True, help="episode folder (held-out episodes are taken from it)")
    p.add_argument("--out", help="output folder (default <run>/diagnose)")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. max_episodes=5 frame_stride=2")
    args = p.parse_args(argv)
    overrides = [f"checkpoint={args.checkpoint}", f"episodes={args.episodes}", *args.overrides]
    if args.out:
        overrides.append(f"out={args.out}")
    try:
        report = diagnose(load_config(DiagnoseConfig, None, overrides))
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"dspv2 diagnose: {err}", file=sys.stderr)
        return 2
    print(format_report(report))
    print(f"written: {report['out']}/diagnose.json, diagnose.png")
    return 0
