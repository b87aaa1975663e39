"""``dspv2 quickstart``: the whole loop on one CPU machine in under 30 minutes.

1. collect scripted-expert demonstrations of PickAndPlace in the simulator,
2. preprocess them into a training cache (voxels in the base frame, resized images, statistics),
3. train the small CPU configuration of DSPv2,
4. evaluate the checkpoint in the simulator and print the success table.

Everything goes to ``out`` (default ``runs/quickstart``): ``episodes/`` (demonstrations),
``cache/`` (training cache), ``run/`` (the training run: checkpoints, logs, history), ``eval/``
(results, videos) and ``quickstart.json`` (timings, held-out loss, success rates). Every stage is
resumable: re-running the command skips finished episodes, reuses the cache, continues training
from the last checkpoint and evaluation from the last finished episode; the timings of stages
that had nothing left to do are kept from the run that did them.

    dspv2 quickstart                         # defaults: runs/quickstart
    dspv2 quickstart out=/tmp/qs steps=200 eval_episodes=5
    dspv2 eval --checkpoint runs/quickstart/run --episodes 20     # evaluate the trained policy more
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from dspv2.configs import ConfigError, load_config, to_dict
from dspv2.data.dataset import DatasetConfig, ImageAugmentationConfig
from dspv2.models.object_head import ObjectPoseConfig
from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config, small_config
from dspv2.threads import add_threads_argument
from dspv2.training.config import TrainConfig

# PickAndPlace demonstrations for the CPU recipe: the expert stops 0.45-0.57 m from the basket and up
# to 8 cm / 0.1 rad off its centre line, so that where the hands go at grasp time varies with where
# the basket is seen (from centred stops a policy can place its hands from the task phase alone)
PICK_AND_PLACE_EXPERT: dict[str, Any] = {"stop_spread": [0.08, 0.10], "standoff": [0.45, 0.57]}


def cpu_dataset(
    cache_dir: str, image_augmentation: bool = True, label_only_tail: int = 0, drop_tail: int = 0
) -> DatasetConfig:
    """The dataset side of the CPU configuration: a 2 cm floor on every normalization range (a
    dimension that barely moves in the demos is not blown up to full scale) and no hue jitter (a tenth
    of a CPU step in kornia's HSV round trip, for no measured gain); the quickstart also turns the
    image augmentation off (``image_augmentation=False``: better picks with the conv encoder)."""
    return DatasetConfig(
        cache_dir=cache_dir,
        val_fraction=0.1,
        stats_range_floor=0.02,
        image_augmentation=ImageAugmentationConfig(hue=0.0, enabled=image_augmentation),
        label_only_tail=label_only_tail,
        drop_tail=drop_tail,
    )


def cpu_policy() -> DSPv2Config:
    """The quickstart's policy: :func:`small_config` with the two changes of the PickAndPlace cell that
    picked most often (docs/dspv2.md "The CPU configuration"; 16/40 once, 0/21 when trained again):
    a small convolutional patch encoder instead of the random-init ViT, and the auxiliary
    basket-pose loss (training only; the policy's inputs and outputs are unchanged)."""
    base = small_config()
    return small_config(
        vision=replace(base.vision, backbone="conv"),
        object_aux=ObjectPoseConfig(names=("basket",), weight=1.0, yaw_symmetry=2),
    )


@dataclass
class QuickstartConfig:
    """Sizes of the quickstart. With the defaults it took about 45 min on 2 CPU cores (README).

    Args:
        out: working folder (episodes/, cache/, run/ inside).
        task: simulator task to learn.
        episodes: demonstrations to collect (successful ones; seeds 0..episodes-1).
        workers: processes for collection and preprocessing.
        clean_labels: record the expert's noise-free command as the action while its noisy one is
            executed (DART-style; every cell of the CPU study was trained on such data).
        expert_kwargs: options of the task's scripted expert (default: PickAndPlace's off-centre
            stops, :data:`PICK_AND_PLACE_EXPERT`; ``{}`` for other tasks).
        after_success_steps: frames recorded past the scored success (``dspv2 collect
            --after-success-steps``): a demonstration that ends as the grippers start to open
            teaches a policy that never lets go (docs/simulator.md).
        label_only_tail: the last N frames of every demonstration are training labels only
            (``dataset.label_only_tail``): with ``after_success_steps`` the same N, the policy learns
            the release from the chunks that run into it, while it acts from the same frames as on
            the default data (docs/training.md).
        finetune_steps: 0 = one training. N > 0 = the two-stage recipe: the first training (``steps``)
            leaves the ``label_only_tail`` frames out entirely (``dataset.drop_tail``: it learns as
            from demonstrations that end at the release), then ``finetune_steps`` more start from its
            weights and statistics (``init_from``) in ``<out>/finetune`` with those frames as the
            label-only tail, at learning rate ``finetune_lr`` after ``finetune_warmup_steps``.
            Diagnosis and evaluation use the fine-tuned policy.
        finetune_lr / finetune_warmup_steps: the fine-tune's optimizer (cosine decay to 0 after the
            warm-up, as in every training).
        policy: the DSPv2 configuration to train (default: :func:`cpu_policy`, whose auxiliary loss
            regresses PickAndPlace's basket: for another task set ``policy.object_aux.names`` to its
            tracked objects, or ``policy.object_aux.weight=0``).
        image_augmentation: colour/crop augmentation of the training images.
        steps / batch_size: training length.
        seed: training seed (None = ``TrainConfig``'s default); the learning-curve cells used 0.
        eval_episodes: evaluation rollouts (seeds 100000+, disjoint from the demonstrations).
        eval_variants: generalization variants of the task to evaluate on as well, each with
            ``eval_episodes`` rollouts into ``eval-<variant>/`` (e.g. ``[light, spatial]``).
        eval_max_steps: cut evaluation episodes short (default: the task's time limit).
        torch_threads: intra-op threads for training and evaluation (None = dspv2's default: 1 on
            CPU, which cannot collapse on a busy machine; ``--threads N`` sets it too).
    """

    out: str = "runs/quickstart"
    task: str = "PickAndPlace"
    episodes: int = 100
    workers: int = 2
    clean_labels: bool = True
    expert_kwargs: dict[str, Any] = field(default_factory=lambda: dict(PICK_AND_PLACE_EXPERT))
    after_success_steps: int = 0
    label_only_tail: int = 0
    finetune_steps: int = 0
    finetune_lr: float = 1e-4
    finetune_warmup_steps: int = 50
    policy: DSPv2Config = field(default_factory=cpu_policy)
    image_augmentation: bool = False
    steps: int = 1500
    batch_size: int = 16
    seed: int | None = None
    num_workers: int = 1
    eval_episodes: int = 20
    eval_variants: list[str] = field(default_factory=list)
    eval_max_steps: int | None = None
    videos: int = 2
    torch_threads: int | None = None

    def __post_init__(self) -> None:
        if self.episodes < 2:
            raise ValueError(f"episodes must be >= 2 (one is held out for validation), got {self.episodes}")
        if self.steps < 1 or self.batch_size < 1 or self.eval_episodes < 1 or self.workers < 1:
            raise ValueError("steps, batch_size, eval_episodes and workers must be >= 1")
        if self.after_success_steps < 0:
            raise ValueError(f"after_success_steps must be >= 0, got {self.after_success_steps}")
        if self.label_only_tail < 0:
            raise ValueError(f"label_only_tail must be >= 0, got {self.label_only_tail}")
        if self.label_only_tail > self.after_success_steps:
            raise ValueError(
                f"label_only_tail={self.label_only_tail} exceeds after_success_steps="
                f"{self.after_success_steps}: the label-only frames would be the demonstration's own "
                "frames before its success"
            )
        if self.finetune_steps < 0 or self.finetune_warmup_steps < 0:
            raise ValueError("finetune_steps and finetune_warmup_steps must be >= 0")
        if self.finetune_steps and not (0 < self.finetune_lr < 1):
            raise ValueError(f"finetune_lr must be in (0, 1), got {self.finetune_lr}")
        if self.finetune_warmup_steps > self.finetune_steps > 0:
            raise ValueError(
                f"finetune_warmup_steps={self.finetune_warmup_steps} exceeds "
                f"finetune_steps={self.finetune_steps}"
            )
        from dspv2.sim.tasks import get_task

        self.eval_variants = list(self.eval_variants)
        known = get_task(self.task).variants
        unknown = [v for v in self.eval_variants if v not in known]
        if unknown or len(set(self.eval_variants)) != len(self.eval_variants):
            what = f"unknown {unknown}" if unknown else "listed twice"
            raise ValueError(
                f"eval_variants {self.eval_variants}: {what} "
                f"(task {self.task!r} has the variants {list(known)})"
            )
        if self.policy.object_aux.enabled:
            tracked = get_task(self.task).tracked_objects
            unknown = [n for n in self.policy.object_aux.names if n not in tracked]
            if unknown:
                raise ValueError(
                    f"policy.object_aux.names {unknown} are not tracked by task {self.task!r} (it tracks "
                    f"{list(tracked)}): set policy.object_aux.names to those, or policy.object_aux.weight=0"
                )


def train_config(cfg: QuickstartConfig) -> TrainConfig:
    """The (first) training run of the quickstart: ``<out>/run`` on ``<out>/cache``. Before a fine-tune
    (``finetune_steps``) it leaves the label-only tail out instead (``drop_tail``)."""
    out = Path(cfg.out)
    tail = cfg.label_only_tail
    return TrainConfig(
        policy=cfg.policy,
        dataset=cpu_dataset(
            str(out / "cache"),
            image_augmentation=cfg.image_augmentation,
            label_only_tail=0 if cfg.finetune_steps else tail,
            drop_tail=tail if cfg.finetune_steps else 0,
        ),
        output_dir=str(out),
        run_name="run",
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        save_freq=max(50, cfg.steps // 4),
        val_freq=max(50, cfg.steps // 4),
        val_batches=5,
        log_freq=10,
        **({} if cfg.seed is None else {"seed": cfg.seed}),
    )


def finetune_config(cfg: QuickstartConfig, init_from: str) -> TrainConfig:
    """The second stage of the two-stage recipe: ``<out>/finetune`` from ``init_from`` (the first run's
    final checkpoint) with the label-only tail and the fine-tune's learning rate."""
    base = train_config(cfg)
    steps = cfg.finetune_steps
    schedule = {"lr": cfg.finetune_lr, "warmup_steps": cfg.finetune_warmup_steps}
    return replace(
        base,
        dataset=replace(base.dataset, label_only_tail=cfg.label_only_tail, drop_tail=0),
        run_name="finetune",
        steps=steps,
        policy=replace(  # the policy's own preset, as benchmarks/learning_curve.py's fine-tune cells set it
            cfg.policy,
            optimizer=replace(cfg.policy.optimizer, **schedule),
        ),
        save_freq=max(50, steps // 4),
        val_freq=max(50, steps // 4),
        init_from=init_from,
    )


def run(cfg: QuickstartConfig) -> dict:
    """Run (or resume) every stage; returns timings, frame count and the evaluation summary."""
    import torch

    from dspv2.threads import configure_threads

    previous_threads = torch.get_num_threads()
    configure_threads(cfg.torch_threads, "auto")
    try:
        return _run(cfg)
    finally:
        torch.set_num_threads(previous_threads)


def _run(cfg: QuickstartConfig) -> dict:
    from dspv2.data.preprocess import PreprocessConfig, preprocess
    from dspv2.evaluation.diagnose import DiagnoseConfig, diagnose, format_report
    from dspv2.evaluation.rollout import EvalConfig, evaluate
    from dspv2.sim.collect import collect
    from dspv2.sim.robot import width_covering
    from dspv2.training.checkpoint import last_checkpoint

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    worked: dict[str, bool] = {}  # stages that had work left (the others' timings are kept)
    obs = cfg.policy.observation

    t = time.perf_counter()
    print(f"[1/5] collecting {cfg.episodes} {cfg.task} demonstrations -> {out / 'episodes'}")
    width = width_covering(*obs.image_size)  # 16:9 frames that cover the policy's input size
    got = collect(
        cfg.task,
        cfg.episodes,
        out / "episodes",
        image_size=width,
        workers=cfg.workers,
        clean_labels=cfg.clean_labels,
        expert_kwargs=cfg.expert_kwargs,
        after_success_steps=cfg.after_success_steps,
    )
    timings["collect_s"] = time.perf_counter() - t
    worked["collect_s"] = got["skipped"] < cfg.episodes

    t = time.perf_counter()
    print(f"[2/5] preprocessing -> {out / 'cache'}")
    meta = preprocess(
        PreprocessConfig(
            episodes=str(out / "episodes"),
            out=str(out / "cache"),
            views=list(obs.views),
            image_size=tuple(obs.image_size),
            pointcloud=obs.pointcloud,
            workers=cfg.workers,
        )
    )
    timings["preprocess_s"] = time.perf_counter() - t
    worked["preprocess_s"] = meta["counts"]["written"] > 0
    frames = sum(e["frames"] for e in meta["episodes"].values())

    t = time.perf_counter()
    run_dir = out / "run"
    done = _train_stage(train_config(cfg), f"training DSPv2 (small) for {cfg.steps} steps on {frames} frames")
    timings["train_s"] = time.perf_counter() - t
    worked["train_s"] = not done
    if cfg.finetune_steps:
        t = time.perf_counter()
        first = last_checkpoint(run_dir)
        done = _train_stage(
            finetune_config(cfg, str(first)),
            f"fine-tuning it for {cfg.finetune_steps} steps, the last {cfg.label_only_tail} frames "
            "as labels only",
        )
        timings["finetune_s"] = time.perf_counter() - t
        worked["finetune_s"] = not done
        run_dir = out / "finetune"
    val = _last_val_loss(run_dir)

    t = time.perf_counter()
    print("[4/5] open-loop check on the held-out demonstrations (dspv2 diagnose)")
    diag = diagnose(
        DiagnoseConfig(checkpoint=str(run_dir), episodes=str(out / "episodes"), out=str(out / "diagnose"))
    )
    print(format_report(diag))
    timings["diagnose_s"] = time.perf_counter() - t
    worked["diagnose_s"] = True  # computed afresh every time

    t = time.perf_counter()
    worked["eval_s"] = False
    summaries = {}
    for variant in [None, *cfg.eval_variants]:
        folder = out / ("eval" if variant is None else f"eval-{variant}")
        setting = f"{cfg.task} ({variant})" if variant else cfg.task
        print(f"[5/5] evaluating on {cfg.eval_episodes} unseen {setting} scenes -> {folder}")
        evaluated_before = _episodes_evaluated(folder / "eval.json")
        summaries[variant] = evaluate(
            EvalConfig(
                checkpoint=str(run_dir),
                task=cfg.task,
                variant=variant,
                episodes=cfg.eval_episodes,
                max_steps=cfg.eval_max_steps,
                videos=cfg.videos,
                out=str(folder),
            )
        )
        worked["eval_s"] |= len(summaries[variant]["episodes"]) > evaluated_before
    summary = summaries[None]
    timings["eval_s"] = time.perf_counter() - t
    previous = _previous_timings(out / "quickstart.json")
    reused = [k for k in timings if not worked[k] and k in previous]
    timings.update({k: previous[k] for k in reused})  # a skipped stage keeps its real timing
    report = {
        "timings_s": timings,
        "timings_reused": reused,
        "frames": frames,
        "val_loss": val,
        "open_loop": {"normalized_mse": diag["normalized_mse"], "flagged": diag["flagged"]},
        "eval": {k: summary[k] for k in ("stages", "success")},
        "eval_variants": {v: {k: summaries[v][k] for k in ("stages", "success")} for v in cfg.eval_variants},
    }
    (out / "quickstart.json").write_text(json.dumps({"config": to_dict(cfg), **report}, indent=2))
    for done in summaries.values():
        print((Path(done["out"]) / "eval.md").read_text())
    note = f" ({', '.join(reused)} from the run that did them)" if reused else ""
    print("timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()) + note)
    if val is not None:
        print(f"held-out loss (action MSE in normalized units) at step {val['step']}: {val['val_loss']:.4f}")
    print(f"everything is in {out}: episodes/, cache/, run/ (checkpoints, logs), eval/ (results, videos)")
    return report


def _train_stage(train_cfg: TrainConfig, what: str) -> bool:
    """Train (or resume) one run to its ``steps``; True if it had finished before."""
    from dspv2.training.checkpoint import checkpoint_step, last_checkpoint
    from dspv2.training.trainer import check_same_run, train

    run_dir = Path(train_cfg.output_dir) / train_cfg.run_name
    ckpt = last_checkpoint(run_dir)
    if ckpt is not None:
        check_same_run(run_dir, train_cfg)  # never report a run trained with other settings
    done = ckpt is not None and checkpoint_step(ckpt) >= train_cfg.steps
    if not done:
        print(f"[3/5] {what} -> {run_dir}")
        train(train_cfg, resume=ckpt is not None)
    return done


def _last_val_loss(run_dir: Path) -> dict | None:
    """The last validation row of the run's history: {"step", "val_loss"}."""
    path = run_dir / "train_history.jsonl"
    if not path.is_file():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if '"val_loss"' in line]
    return {"step": rows[-1]["step"], "val_loss": rows[-1]["val_loss"]} if rows else None


def _episodes_evaluated(path: Path) -> int:
    try:
        return len(json.loads(path.read_text()).get("episodes", []))
    except (OSError, ValueError):
        return 0


def _previous_timings(path: Path) -> dict[str, float]:
    try:
        return dict(json.loads(path.read_text()).get("timings_s", {}))
    except (OSError, ValueError):
        return {}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 quickstart", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", help="YAML with QuickstartConfig fields")
    add_threads_argument(p)
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. out=/tmp/qs steps=200")
    args = p.parse_args(argv)
    overrides = list(args.overrides)
    if args.threads is not None:
        overrides.append(f"torch_threads={args.threads}")
    try:
        cfg = load_config(QuickstartConfig, args.config, overrides)
    except ConfigError as err:
        print(f"dspv2 quickstart: {err}", file=sys.stderr)
        return 2
    run(cfg)
    return 0
