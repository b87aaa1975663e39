"""``dspv2 compare``: the paper's comparison on your tasks — several methods, each task, original and
generalization settings, one table.

For every task: collect expert demonstrations once (or reuse them), build one training cache per
distinct observation setting the methods need (shared between methods that need the same), train
each method (or reuse a finished run, resume an unfinished one), evaluate it on the original
setting and on the task's generalization variant(s), and write ``comparison.md`` (the paper's
format: ``original → generalized`` per sub-stage) and ``comparison.json`` with the run folders the
numbers came from.

    dspv2 compare --tasks PickAndPlace Sort --policies dspv2 dp dp3 --size small
    dspv2 compare --tasks CartPushing --policies dspv2 wbvima --size paper steps=20000 eval_episodes=20
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dspv2.configs import ConfigError, load_config, to_dict
from dspv2.evaluation.metrics import Rate
from dspv2.evaluation.report import write_json
from dspv2.threads import add_threads_argument, configure_threads

# the paper's generalization test of each task (Table "Generalization Tests")
PAPER_VARIANTS: dict[str, list[str]] = {
    "PickAndPlace": ["spatial", "light"],
    "Deliver": ["color"],
    "Sort": ["shape"],
    "CartPushing": ["scene"],
    "Bowling": [],
}


@dataclass
class FinetuneStage:
    """A method's second training stage (the CPU benchmark recipe's two stages): the first stage
    leaves the ``label_only_tail`` frames out entirely (``drop_tail``), then this stage continues
    from its last checkpoint with those frames as labels only, at its own learning rate.

    Args:
        share: the fraction of the method's steps (or time budget) given to this stage.
        lr / warmup_steps: its optimizer (cosine decay to 0 after the warm-up).
    """

    share: float = 1 / 7
    lr: float = 1e-4
    warmup_steps: int = 50

    def __post_init__(self) -> None:
        if not 0 < self.share < 1:
            raise ValueError(f"finetune share must be in (0, 1), got {self.share}")
        if not 0 < self.lr < 1 or self.warmup_steps < 0:
            raise ValueError(
                f"finetune lr must be in (0, 1) and warmup_steps >= 0, got {self.lr}, {self.warmup_steps}"
            )


@dataclass
class CompareConfig:
    """A comparison campaign.

    Args:
        tasks / policies: what to compare (policy names as in ``--policy``).
        size: ``small`` (CPU presets) or ``paper`` (each method's paper-size preset).
        variants: task -> generalization variants to evaluate (default: the paper's).
        policy_overrides: method -> dotted overrides of its preset, e.g. {"dp": ["n_action_steps=4"]}.
        train_overrides: method -> dotted overrides of its training run (``TrainConfig``), e.g.
            {"dspv2": ["dataset.stats_range_floor=0.02"]}.
        finetune: method -> a second training stage (:class:`FinetuneStage`); the evaluated policy
            is the fine-tuned one.
        demos / steps / batch_size / eval_episodes: campaign sizes (the paper: 100 demos, 20 trials).
        eval_max_steps: cut evaluation episodes short (default: each task's time limit).
        image_size: width of the recorded 16:9 camera frames (default: the smallest that covers
            every policy's input size; each policy resizes down to its own).
        train_minutes: give every method the same training time instead of the same ``steps``: each
            method's step time is measured over ``calibration_steps`` steps on its cache, and its
            run gets ``train_minutes / step time`` steps (saved, so a resumed campaign keeps them).
        execution: how every method's chunks are executed in evaluation (recorded in each result).
        episodes: train on demonstrations recorded before (a folder of episode files, e.g. those of
            the CPU benchmark recipe) instead of collecting ``demos`` into ``out``; the first
            ``demos`` of them are used.
        after_success_steps: record this many frames past each demonstration's success.
        drop_tail / label_only_tail: the dataset's handling of those frames, for every method
            (:class:`dspv2.data.dataset.DatasetConfig`).
        eval_workers: evaluation processes per setting (episodes shared out; one torch thread each).
    """

    tasks: list[str] = field(default_factory=lambda: ["PickAndPlace"])
    policies: list[str] = field(default_factory=lambda: ["dspv2", "dspv2_diffusion", "dp", "dp3", "wbvima"])
    size: Literal["small", "paper"] = "small"
    variants: dict[str, list[str]] | None = None
    policy_overrides: dict[str, list[str]] = field(default_factory=dict)
    train_overrides: dict[str, list[str]] = field(default_factory=dict)
    finetune: dict[str, FinetuneStage] = field(default_factory=dict)
    out: str = "runs/compare"
    demos: int = 50
    image_size: int | None = None
    workers: int = 2
    steps: int = 2000
    batch_size: int = 16
    num_workers: int = 1
    eval_episodes: int = 20
    eval_max_steps: int | None = None
    videos: int = 1
    seed: int = 233
    train_minutes: float | None = None
    calibration_steps: int = 12
    execution: Literal["ensemble", "open_loop", "async"] = "ensemble"
    episodes: str | None = None
    after_success_steps: int = 0
    drop_tail: int = 0
    label_only_tail: int = 0
    eval_workers: int = 1

    def __post_init__(self) -> None:
        for name in ("after_success_steps", "drop_tail", "label_only_tail"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_workers < 1:
            raise ValueError(f"eval_workers must be >= 1, got {self.eval_workers}")
        if self.train_minutes is not None and not self.train_minutes > 0:
            raise ValueError(f"train_minutes must be > 0, got {self.train_minutes}")
        if self.calibration_steps < 4:
            raise ValueError(f"calibration_steps must be >= 4, got {self.calibration_steps}")
        if not self.tasks or not self.policies:
            raise ValueError("compare needs at least one task and one policy")
        from dspv2.policies.base import get_policy_class

        # settings of a method left out of `policies` are kept (a config that states the whole table
        # can run a subset of it: policies=[dp]); a name that is no method is a typo
        for what in ("policies", "policy_overrides", "train_overrides", "finetune"):
            for name in getattr(self, what):
                try:
                    get_policy_class(name)
                except KeyError as err:
                    raise ValueError(f"{what}: {err.args[0]}") from None
        if self.demos < 2 or self.eval_episodes < 1 or self.steps < 1:
            raise ValueError("demos must be >= 2, eval_episodes and steps >= 1")

    def variants_of(self, task: str) -> list[str]:
        return (self.variants or PAPER_VARIANTS).get(task, [])


def policy_preset(name: str, size: str, overrides: list[str]):
    """A method's ``paper_config()`` / ``small_config()`` with dotted overrides applied."""
    from dspv2.policies.base import PolicyConfig, get_policy_class

    get_policy_class(name)  # clear error for unknown methods
    module = importlib.import_module(f"dspv2.policies.{name}.configuration_{name}")
    base = getattr(module, f"{size}_config")()
    if not overrides:
        return base
    return load_config(PolicyConfig, None, overrides, base=base)


def cache_settings(policy_cfg: Any) -> dict[str, Any]:
    """The preprocessing a method needs (methods with equal settings share one cache)."""
    obs = policy_cfg.observation
    return {
        "views": list(obs.views),
        "image_size": list(obs.image_size),
        "pointcloud": to_dict(obs.pointcloud) if obs.pointcloud is not None else None,
        "voxel_colors": bool(obs.voxel_colors),
        # farthest point sampling is too slow to run per sample in the loader: do it once, here
        "fps_points": obs.num_points if obs.num_points and obs.point_sampling == "fps" else None,
    }


def _key(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]


def budget_steps(tcfg: Any, minutes: float, calibration_steps: int, record: Path) -> dict[str, Any]:
    """Steps that fit ``minutes`` of training for this run's method, cache and machine.

    The step time is measured by training ``calibration_steps`` steps in a scratch run (the second
    half timed, after warm-up) and written to ``record``; an existing record is reused, so that the
    campaign's runs keep their length when it is resumed (possibly on another machine).
    """
    import shutil

    from dspv2.training.trainer import train

    if record.is_file():
        return json.loads(record.read_text())
    scratch = record.parent / f".{record.stem}-scratch"
    shutil.rmtree(scratch, ignore_errors=True)
    half = calibration_steps // 2
    probe = dataclasses.replace(
        tcfg,
        output_dir=str(scratch),
        run_name="run",
        steps=calibration_steps,
        log_freq=half,
        save_freq=calibration_steps,
        val_freq=calibration_steps,
        val_batches=0,
        progress=False,
    )
    train(probe)
    rows = [json.loads(line) for line in (scratch / "run" / "train_history.jsonl").read_text().splitlines()]
    sps = [r["samples_per_s"] for r in rows if "samples_per_s" in r][-1]  # the second, warmed-up half
    step_s = tcfg.batch_size / sps
    out = {"step_s": step_s, "steps": max(1, int(minutes * 60 / step_s)), "train_minutes": minutes}
    shutil.rmtree(scratch, ignore_errors=True)
    record.write_text(json.dumps(out, indent=1))
    return out


def method_train_config(cfg: CompareConfig, name: str, pcfg: Any, cache: Path, folder: Path) -> Any:
    """A method's training run in the campaign (before the time budget sets its steps): its preset,
    its recipe (EMA for DP / DP3), the campaign's sizes and dataset, then ``train_overrides``."""
    from dspv2.data.dataset import DatasetConfig
    from dspv2.training.config import EMAConfig, TrainConfig

    ema_decay = getattr(type(pcfg), "recommended_ema_decay", None)  # DP / DP3 train with EMA
    tcfg = TrainConfig(
        policy=pcfg,
        ema=EMAConfig(enabled=ema_decay is not None, decay=ema_decay or 0.999),
        dataset=DatasetConfig(
            cache_dir=str(cache),
            val_fraction=0.1,
            drop_tail=cfg.drop_tail,
            label_only_tail=cfg.label_only_tail,
        ),
        output_dir=str(folder),
        run_name=f"{name}-{cfg.size}",
        seed=cfg.seed,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        save_freq=max(100, cfg.steps // 5),
        val_freq=max(100, cfg.steps // 5),
        val_batches=5,
    )
    if name in cfg.train_overrides:
        tcfg = load_config(TrainConfig, None, cfg.train_overrides[name], base=tcfg)
    return tcfg


def finetune_stages(tcfg: Any, stage: FinetuneStage, folder: Path) -> list[Any]:
    """The two runs of a method with a fine-tune: ``tcfg`` shortened by the fine-tune's share with the
    label-only tail left out entirely (it learns as from demonstrations that end at the release), then
    ``<run>-finetune`` from its last checkpoint with ``tcfg``'s dataset (the tail as labels only)."""
    ft_steps = max(1, round(tcfg.steps * stage.share))
    first_steps = max(1, tcfg.steps - ft_steps)
    ds = tcfg.dataset
    first = dataclasses.replace(
        tcfg,
        steps=first_steps,
        save_freq=max(100, first_steps // 5),
        val_freq=max(100, first_steps // 5),
        dataset=dataclasses.replace(ds, drop_tail=ds.drop_tail + ds.label_only_tail, label_only_tail=0),
    )
    policy = tcfg.policy
    second = dataclasses.replace(
        tcfg,
        run_name=f"{tcfg.run_name}-finetune",
        steps=ft_steps,
        save_freq=max(50, ft_steps // 4),
        val_freq=max(50, ft_steps // 4),
        init_from=str(folder / tcfg.run_name / "checkpoints" / "last"),
        policy=dataclasses.replace(
            policy,
            optimizer=dataclasses.replace(policy.optimizer, lr=stage.lr, warmup_steps=stage.warmup_steps),
        ),
    )
    return [first, second]


def recorded_episodes(source: Path, task: str, demos: int, link: Path) -> Path:
    """The first ``demos`` episode files of ``source`` (recorded before, for ``task``), linked into
    ``link`` so that every cache of the campaign is built from exactly those files."""
    from dspv2.data.episode import EpisodeReader, list_episodes

    files = list_episodes(source)[:demos]
    if len(files) < demos:
        raise ValueError(f"episodes: {source} holds {len(files)} episode files, the campaign needs {demos}")
    for f in files:
        with EpisodeReader(f, validate=False) as ep:
            if ep.task != task:
                raise ValueError(f"episodes: {f} is a {ep.task} demonstration, not {task}")
    link.mkdir(parents=True, exist_ok=True)
    extra = sorted({p.name for p in list_episodes(link)} - {f.name for f in files})
    if extra:
        raise ValueError(f"episodes: {link} already holds other episode files ({extra[:3]} ...)")
    for f in files:
        target = link / f.name
        if not target.exists():
            target.symlink_to(f.resolve())
    print(f"== {task}: {demos} recorded demonstrations from {source} (linked in {link})")
    return link


def run_compare(cfg: CompareConfig) -> dict[str, Any]:
    from dspv2.data.preprocess import PreprocessConfig, preprocess
    from dspv2.evaluation.rollout import EvalConfig, evaluate
    from dspv2.pointcloud import PointCloudConfig
    from dspv2.sim.collect import collect
    from dspv2.sim.robot import width_covering
    from dspv2.training.checkpoint import last_checkpoint
    from dspv2.training.trainer import check_same_run, train

    out = Path(cfg.out)
    presets = {p: policy_preset(p, cfg.size, cfg.policy_overrides.get(p, [])) for p in cfg.policies}
    # one recording for all policies: 16:9 frames that cover every policy's input size (each resizes down)
    sizes = {tuple(c.observation.image_size) for c in presets.values() if c.observation.views}
    image_size = cfg.image_size or max((width_covering(h, w) for h, w in sizes), default=128)
    results: dict[str, Any] = {"config": to_dict(cfg), "tasks": {}}
    for task in cfg.tasks:
        if cfg.episodes is not None:
            episodes = recorded_episodes(Path(cfg.episodes), task, cfg.demos, out / task / "episodes")
        else:
            episodes = out / task / "episodes"
            print(f"== {task}: {cfg.demos} demonstrations -> {episodes}")
            collect(
                task,
                cfg.demos,
                episodes,
                image_size=image_size,
                workers=cfg.workers,
                after_success_steps=cfg.after_success_steps,
            )
        task_result: dict[str, Any] = {}
        # first every method's cache and time budget, so that all step times are measured in the
        # same (quiet) minutes at the campaign's start, not beside another method's evaluation
        planned: dict[str, tuple[Any, Path, dict[str, Any] | None]] = {}
        for name, pcfg in presets.items():
            settings = cache_settings(pcfg)
            cache = out / task / f"cache-{_key(settings)}"
            pc = settings["pointcloud"]
            preprocess(
                PreprocessConfig(
                    episodes=str(episodes),
                    out=str(cache),
                    views=settings["views"] or None,
                    image_size=tuple(settings["image_size"]),
                    pointcloud=PointCloudConfig(**pc) if pc is not None else None,
                    voxel_colors=settings["voxel_colors"],
                    fps_points=settings["fps_points"],
                    workers=cfg.workers,
                )
            )
            run_name = f"{name}-{cfg.size}"
            tcfg = method_train_config(cfg, name, pcfg, cache, out / task)
            budget = None
            if cfg.train_minutes is not None:  # same training time for every method
                budget = budget_steps(
                    tcfg, cfg.train_minutes, cfg.calibration_steps, out / task / f"{run_name}-budget.json"
                )
                steps = budget["steps"]
                tcfg = dataclasses.replace(
                    tcfg, steps=steps, save_freq=max(100, steps // 5), val_freq=max(100, steps // 5)
                )
            planned[name] = (tcfg, cache, budget)
        for name, (tcfg, cache, budget) in planned.items():
            stages = [tcfg]
            if name in cfg.finetune:
                stages = finetune_stages(tcfg, cfg.finetune[name], out / task)
            for stage_cfg in stages:
                run_dir = out / task / stage_cfg.run_name
                ckpt = last_checkpoint(run_dir)
                if ckpt is not None:
                    check_same_run(run_dir, stage_cfg)  # reuse a run only if trained with these settings
                state = ckpt / "training_state" / "state.json" if ckpt is not None else None
                if state is None or json.loads(state.read_text())["step"] < stage_cfg.steps:
                    print(f"== {task}: training {name} ({cfg.size}) for {stage_cfg.steps} steps -> {run_dir}")
                    train(stage_cfg, resume=ckpt is not None)
            evals: dict[str, Any] = {}
            results["tasks"][task] = task_result
            task_result[name] = {
                "run": str(run_dir),
                "cache": str(cache),
                "steps": tcfg.steps,
                "stages": [{"run": str(out / task / c.run_name), "steps": c.steps} for c in stages],
                "budget": budget,
                "execution": cfg.execution,
                "evals": evals,  # filled in as each setting finishes
            }
            for variant in [None, *cfg.variants_of(task)]:
                label = variant or "original"
                summary = evaluate(
                    EvalConfig(
                        checkpoint=str(run_dir),
                        task=task,
                        variant=variant,
                        episodes=cfg.eval_episodes,
                        max_steps=cfg.eval_max_steps,
                        videos=cfg.videos,
                        execution=cfg.execution,
                        workers=cfg.eval_workers,
                        out=str(run_dir / "eval" / label),
                    )
                )
                evals[label] = {"stages": summary["stages"], "out": summary["out"]}
                write_json(results, out / "comparison.json")  # every finished cell is on disk at once
    write_json(results, out / "comparison.json")
    (out / "comparison.md").write_text(comparison_markdown(results))
    return results


def _pct(stage: dict[str, Any]) -> str:
    return f"{100 * stage['rate']:.0f}"


def _pct_ci(stage: dict[str, Any]) -> str:
    """``76 [63-86]``: the rate and its 95 % Wilson interval, in % (as every success table writes it)."""
    if "ci95" not in stage:
        return _pct(stage)
    return Rate(stage["successes"], stage["trials"], *stage["ci95"]).percent()


def comparison_markdown(results: dict[str, Any]) -> str:
    """Two tables in the paper's format: original setting, and original → generalized."""
    tasks = results["tasks"]
    lines = ["# Comparison", "", "## Original setting", ""]
    cols = [(t, s) for t, r in tasks.items() for s in next(iter(r.values()))["evals"]["original"]["stages"]]
    lines.append("| method | " + " | ".join(f"{t} {s} (%)" for t, s in cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    methods = list(next(iter(tasks.values())))
    for m in methods:
        cells = [_pct_ci(tasks[t][m]["evals"]["original"]["stages"][s]) for t, s in cols]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    gen_cols = [
        (t, v, s)
        for t, r in tasks.items()
        for v in next(iter(r.values()))["evals"]
        if v != "original"
        for s in next(iter(r.values()))["evals"][v]["stages"]
    ]
    if gen_cols:
        lines += ["", "## Generalization (original → generalized)", ""]
        lines.append("| method | " + " | ".join(f"{t} {v} {s} (%)" for t, v, s in gen_cols) + " |")
        lines.append("|---|" + "---|" * len(gen_cols))
        for m in methods:
            cells = []
            for t, v, s in gen_cols:
                ev = tasks[t][m]["evals"]
                cells.append(f"{_pct(ev['original']['stages'][s])} → {_pct(ev[v]['stages'][s])}")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
    n = {
        r["stages"][s]["trials"]
        for t in tasks.values()
        for m in t.values()
        for r in m["evals"].values()
        for s in r["stages"]
    }
    lines += [
        "",
        f"Success rates in %, {', '.join(map(str, sorted(n)))} episodes per cell, with 95 % Wilson "
        "intervals in the first table (every cell's interval and run folder are in comparison.json).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 compare", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--tasks", nargs="+")
    p.add_argument("--policies", nargs="+")
    p.add_argument("--size", choices=["small", "paper"])
    p.add_argument("--out")
    p.add_argument("--config", help="YAML with CompareConfig fields")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. steps=500 eval_episodes=10")
    add_threads_argument(p)
    args = p.parse_args(argv)
    data: dict[str, Any] = {
        k: getattr(args, k) for k in ("tasks", "policies", "size", "out") if getattr(args, k)
    }
    try:
        cfg = load_config(
            CompareConfig, args.config, [f"{k}={json.dumps(v)}" for k, v in data.items()] + args.overrides
        )
        configure_threads(args.threads)
        results = run_compare(cfg)
    except (ConfigError, FileNotFoundError, ValueError, KeyError) as err:
        print(f"dspv2 compare: {err}", file=sys.stderr)
        return 2
    from dspv2.evaluation.report_html import write_compare_report

    report = write_compare_report(cfg.out)
    print(comparison_markdown(results))
    print(f"results: {Path(cfg.out) / 'comparison.json'} (page: {report})")
    return 0
