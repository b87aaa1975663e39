"""``dspv2 quickstart``: the whole loop on one CPU machine in under 30 minutes.

1. collect scripted-expert demonstrations of PickAndPlace in the simulator,
2. preprocess them into a training cache (voxels in the base frame, resized images, statistics),
3. train the small CPU configuration of DSPv2,
4. evaluate the checkpoint in the simulator and print the success table.

Every stage is resumable: re-running the command skips finished episodes, reuses the cache,
continues training from the last checkpoint and evaluation from the last finished episode.

    dspv2 quickstart                         # defaults: runs/quickstart
    dspv2 quickstart out=/tmp/qs steps=200 eval_episodes=5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dspv2.configs import ConfigError, load_config, to_dict
from dspv2.data.dataset import DatasetConfig
from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config, small_config
from dspv2.training.config import TrainConfig


def _quickstart_policy() -> DSPv2Config:
    """``small_config()`` tuned for a ~13-minute CPU run (measured on 24 PickAndPlace demos, 1500
    steps): without state masking the held-out loss reached 0.0156 vs 0.0219 with the paper's 30 %
    masking (a regularizer that pays off only in long runs), and lr 1e-3 trains faster than 5e-4."""
    cfg = small_config()
    cfg.state_encoder.mask_prob = 0.0
    cfg.optimizer.lr = 1e-3
    return cfg


@dataclass
class QuickstartConfig:
    """Sizes of the quickstart. Defaults are tuned to finish in < 30 min on 2 CPU cores.

    Args:
        out: working folder (episodes/, cache/, run/ inside).
        task: simulator task to learn.
        episodes: demonstrations to collect (successful ones; seeds 0..episodes-1).
        workers: processes for collection and preprocessing.
        policy: the DSPv2 configuration to train (default: ``small_config()``).
        steps / batch_size: training length.
        eval_episodes: evaluation rollouts (seeds 100000+, disjoint from the demonstrations).
        eval_max_steps: cut evaluation episodes short (default: the task's time limit).
        torch_threads: intra-op threads for training and evaluation (None = torch's default, one
            per core; on a machine shared with other jobs 1 is much faster for these small models).
    """

    out: str = "runs/quickstart"
    task: str = "PickAndPlace"
    episodes: int = 24
    workers: int = 2
    policy: DSPv2Config = field(default_factory=_quickstart_policy)
    steps: int = 1500
    batch_size: int = 16
    num_workers: int = 1
    eval_episodes: int = 10
    eval_max_steps: int | None = None
    videos: int = 2
    torch_threads: int | None = None

    def __post_init__(self) -> None:
        if self.episodes < 2:
            raise ValueError(f"episodes must be >= 2 (one is held out for validation), got {self.episodes}")
        if self.steps < 1 or self.batch_size < 1 or self.eval_episodes < 1 or self.workers < 1:
            raise ValueError("steps, batch_size, eval_episodes and workers must be >= 1")


def run(cfg: QuickstartConfig) -> dict:
    """Run (or resume) every stage; returns timings, frame count and the evaluation summary."""
    import torch

    previous_threads = torch.get_num_threads()
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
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
    from dspv2.training.trainer import check_same_run, train

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    obs = cfg.policy.observation

    t = time.perf_counter()
    print(f"[1/5] collecting {cfg.episodes} {cfg.task} demonstrations -> {out / 'episodes'}")
    width = width_covering(*obs.image_size)  # 16:9 frames that cover the policy's input size
    collect(cfg.task, cfg.episodes, out / "episodes", image_size=width, workers=cfg.workers)
    timings["collect_s"] = time.perf_counter() - t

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
    frames = sum(e["frames"] for e in meta["episodes"].values())

    t = time.perf_counter()
    run_dir = out / "run"
    train_cfg = TrainConfig(
        policy=cfg.policy,
        dataset=DatasetConfig(cache_dir=str(out / "cache"), val_fraction=0.1),
        output_dir=str(out),
        run_name="run",
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        num_workers=cfg.num_workers,
        save_freq=max(50, cfg.steps // 4),
        val_freq=max(50, cfg.steps // 4),
        val_batches=5,
        log_freq=10,
    )
    ckpt = last_checkpoint(run_dir)
    if ckpt is not None:
        check_same_run(run_dir, train_cfg)  # never report a run trained with other settings
    done = (
        ckpt is not None
        and json.loads((ckpt / "training_state" / "state.json").read_text())["step"] >= cfg.steps
    )
    if not done:
        print(f"[3/5] training DSPv2 (small) for {cfg.steps} steps on {frames} frames -> {run_dir}")
        train(train_cfg, resume=ckpt is not None)
    timings["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    print("[4/5] open-loop check on the held-out demonstrations (dspv2 diagnose)")
    diag = diagnose(
        DiagnoseConfig(checkpoint=str(run_dir), episodes=str(out / "episodes"), out=str(out / "diagnose"))
    )
    print(format_report(diag))
    timings["diagnose_s"] = time.perf_counter() - t

    t = time.perf_counter()
    print(f"[5/5] evaluating on {cfg.eval_episodes} unseen {cfg.task} scenes")
    summary = evaluate(
        EvalConfig(
            checkpoint=str(run_dir),
            task=cfg.task,
            episodes=cfg.eval_episodes,
            max_steps=cfg.eval_max_steps,
            videos=cfg.videos,
            out=str(out / "eval"),
        )
    )
    timings["eval_s"] = time.perf_counter() - t
    report = {
        "timings_s": timings,
        "frames": frames,
        "open_loop": {"normalized_mse": diag["normalized_mse"], "flagged": diag["flagged"]},
        "eval": {k: summary[k] for k in ("stages", "success")},
    }
    (out / "quickstart.json").write_text(json.dumps({"config": to_dict(cfg), **report}, indent=2))
    print((Path(summary["out"]) / "eval.md").read_text())
    print("timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    print(f"videos and results: {summary['out']}")
    return report


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 quickstart", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", help="YAML with QuickstartConfig fields")
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. out=/tmp/qs steps=200")
    args = p.parse_args(argv)
    try:
        cfg = load_config(QuickstartConfig, args.config, args.overrides)
    except ConfigError as err:
        print(f"dspv2 quickstart: {err}", file=sys.stderr)
        return 2
    run(cfg)
    return 0
