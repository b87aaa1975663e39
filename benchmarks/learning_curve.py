"""Closed-loop learning curves and ablations of a policy on one simulator task.

Each *cell* is (variant, demonstrations, training steps): it trains the variant on the first N
episodes of a cache (``dataset.max_episodes``; 10 % of them held out), diagnoses the checkpoint
open loop on the held-out episodes (``dspv2 diagnose``), and evaluates it closed loop on unseen seeds
(``dspv2 eval``, temporal ensembling unless the variant says otherwise). Every stage resumes: a
killed campaign continues where it stopped, and a finished cell is not run again. One JSON line per
finished cell goes to ``<out>/results.jsonl`` (success per stage with Wilson intervals, open-loop
errors, timings, the machine and its load) and ``<out>/summary.md`` is rewritten.

    python benchmarks/learning_curve.py --cache data/pnp/cache --episodes data/pnp/episodes \\
        --out benchmarks/runs/pnp --cells base:24:1500 base:100:3000 base:200:3000 --eval-episodes 20

Variants are named lists of dotted training overrides (``VARIANTS`` below, or ``--variant
name=override,override``); ``base`` is the CPU configuration the quickstart trains.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

# Dotted overrides of the training config (policy.* = the policy), each an ablation of "base" (dspv2
# small_config + quickstart.cpu_dataset, the quickstart's configuration until 2026-12-18; the
# quickstart now trains conv_noaug_objaux on off-centre-stop demonstrations). The cells of the
# study are in docs/dspv2.md, "The CPU configuration".
VARIANTS: dict[str, list[str]] = {
    "base": [],
    # the authors' readout: one learned query through a DETR encoder-decoder
    "detr": ["policy.readout.mode=detr", "policy.readout.num_layers=1"],
    # the paper's state masking (30 % of the entries) instead of whole-state dropout
    "mask30": ["policy.state_encoder.dropout_prob=0.0", "policy.state_encoder.mask_prob=0.3"],
    "no_state_dropout": ["policy.state_encoder.dropout_prob=0.0"],
    # the authors' crop box (2 m ahead), which hides far targets
    "crop2": [
        "policy.observation.pointcloud.crop_low=[0.0,-0.8,-0.2]",
        "policy.observation.pointcloud.crop_high=[2.0,0.8,1.5]",
        "policy.observation.pointcloud.max_depth=3.0",
    ],
    # mean voxel colour as input features besides xyz (needs a cache built with voxel_colors=true)
    "rgb": ["policy.observation.voxel_colors=true", "policy.sparse.in_channels=6"],
    # the 5/95 % normalization quantiles of the paper configuration
    "q595": ["policy.normalization_quantiles=[5,95]"],
    # a convolutional patch encoder instead of the random-init ViT
    "conv": ["policy.vision.backbone=conv"],
    # each token also embeds where its voxels lie inside its 32 cm cell (mean, spread, count)
    "conv_geom": ["policy.vision.backbone=conv", "policy.sparse.token_geometry=true"],
    "conv_noaug": ["policy.vision.backbone=conv", "dataset.image_augmentation.enabled=false"],
    # the same with the whole state hidden in 20 % of the samples instead of 50 %
    "conv_noaug_sd02": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.state_encoder.dropout_prob=0.2",
    ],
    # the same with the state always visible (absolute positions)
    "conv_noaug_sd0": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.state_encoder.dropout_prob=0.0",
    ],
    # the same with the auxiliary basket-pose loss (models/object_head.py): the condition tokens must
    # also regress the basket's base-frame position and yaw (needs a cache with objects/basket)
    "conv_noaug_objaux": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.object_aux.names=[basket]",
        "policy.object_aux.weight=1.0",
        "policy.object_aux.yaw_symmetry=2",
    ],
    # objaux whose object token is also a condition token of the Dense Head
    "conv_noaug_objcond": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.object_aux.names=[basket]",
        "policy.object_aux.weight=1.0",
        "policy.object_aux.yaw_symmetry=2",
        "policy.object_aux.as_condition=true",
    ],
    # the same with pose positions learned relative to the current state (action_positions)
    "conv_noaug_rel": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.action_positions=relative",
    ],
    # relative positions with the state always visible (whole-state dropout off) or hidden in 20 %
    "conv_noaug_rel_sd0": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.action_positions=relative",
        "policy.state_encoder.dropout_prob=0.0",
    ],
    "conv_noaug_rel_sd02": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.action_positions=relative",
        "policy.state_encoder.dropout_prob=0.2",
    ],
    # conv_noaug with the scene moved relative to the base by a random planar motion per sample (the
    # cloud and the hands' pose labels alike; torso, head, chassis and images stay): at grasp time the
    # hands' targets in the base frame vary by 2.5 mm laterally across 100 demonstrations, so the
    # policy can place its hands there without reading the cloud
    "conv_noaug_pcaug": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "dataset.pointcloud_augmentation.enabled=true",
        "dataset.pointcloud_augmentation.translation=0.04",
        "dataset.pointcloud_augmentation.yaw_degrees=5",
        "dataset.pointcloud_augmentation.poses=[left_arm,right_arm]",
    ],
    # conv_noaug with the Dense Head's latents starting from the state token instead of zeros
    "conv_noaug_start": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.head.start_token=state",
    ],
    # rel_sd0 with the Dense Head's latents starting from the state token instead of zeros
    "conv_noaug_rel_sd0_start": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.action_positions=relative",
        "policy.state_encoder.dropout_prob=0.0",
        "policy.head.start_token=state",
    ],
    # the same with the head camera only (no wrist or torso views): 1.6x faster steps
    "conv_noaug_head": [
        "policy.vision.backbone=conv",
        "dataset.image_augmentation.enabled=false",
        "policy.observation.views=[head]",
    ],
    # finer token cells: two sparse stages (16 cm cells, ~100-160 per frame) or one (8 cm, ~300-500)
    "cells16": ["policy.sparse.planes=[16,32]", "policy.sparse.blocks=[1,1]", "policy.sparse.max_tokens=192"],
    "cells8": ["policy.sparse.planes=[32]", "policy.sparse.blocks=[2]", "policy.sparse.max_tokens=512"],
}


def split_overrides(body: str) -> list[str]:
    """``a=1,b=[2,3]`` -> ``["a=1", "b=[2,3]"]``: commas inside brackets belong to a list value."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(body):
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(body[start:i])
            start = i + 1
    parts.append(body[start:])
    return [o.strip() for o in parts if o.strip()]


def parse_cell(text: str) -> tuple[str, int, int]:
    try:
        name, demos, steps = text.split(":")
        return name, int(demos), int(steps)
    except ValueError:
        raise argparse.ArgumentTypeError(f"cell {text!r} must be variant:demos:steps") from None


def train_config(variant: list[str], cache: str, demos: int, steps: int, run_dir: Path) -> Any:
    """The quickstart's training settings on ``demos`` episodes of ``cache``, then the variant's overrides."""
    from dspv2.configs import load_config, to_dict
    from dspv2.policies.dspv2.configuration_dspv2 import small_config
    from dspv2.quickstart import QuickstartConfig, cpu_dataset
    from dspv2.training.config import TrainConfig

    base = QuickstartConfig()
    data = {
        "policy": to_dict(small_config()),
        "dataset": {**to_dict(cpu_dataset(cache)), "max_episodes": demos},
        "output_dir": str(run_dir.parent),
        "run_name": run_dir.name,
        "steps": steps,
        "batch_size": base.batch_size,
        "num_workers": base.num_workers,
        "save_freq": max(250, steps // 4),
        "val_freq": max(250, steps // 4),
        "val_batches": 5,
        "log_freq": 50,
        "progress": False,
    }
    return load_config(TrainConfig, None, variant, base=data)


def run_cell(
    args: argparse.Namespace, name: str, demos: int, steps: int, overrides: list[str]
) -> dict[str, Any]:
    from dspv2.evaluation.diagnose import DiagnoseConfig, diagnose
    from dspv2.evaluation.rollout import EvalConfig, evaluate
    from dspv2.training.checkpoint import last_checkpoint
    from dspv2.training.trainer import check_same_run, train

    cell = Path(args.out) / f"{name}-d{demos}-s{steps}"
    run_dir = cell / "run"
    timings: dict[str, float] = {}
    cfg = train_config(overrides, args.cache, demos, steps, run_dir)
    t = time.perf_counter()
    ckpt = last_checkpoint(run_dir)
    if ckpt is not None:
        check_same_run(run_dir, cfg)
    done = (
        ckpt is not None and json.loads((ckpt / "training_state" / "state.json").read_text())["step"] >= steps
    )
    if not done:
        train(cfg, resume=ckpt is not None)
    timings["train_s"] = time.perf_counter() - t
    t = time.perf_counter()
    diag_path = cell / "diagnose" / "diagnose.json"
    if diag_path.is_file():
        diag = json.loads(diag_path.read_text())
    else:
        diag = diagnose(
            DiagnoseConfig(
                checkpoint=str(run_dir),
                episodes=args.episodes,
                out=str(cell / "diagnose"),
                max_episodes=args.diagnose_episodes,
                progress=False,
            )
        )
    timings["diagnose_s"] = time.perf_counter() - t
    t = time.perf_counter()
    results = {}
    for setting in args.settings:
        variant = None if setting == "original" else setting
        ev = EvalConfig(
            checkpoint=str(run_dir),
            task=args.task,
            variant=variant,
            episodes=args.eval_episodes,
            execution=args.execution,
            ensemble_decay=args.ensemble_decay,
            videos=args.videos,
            max_steps=args.max_steps,
            out=str(cell / "eval" / setting),
            progress=False,
        )
        summary = evaluate(ev)
        results[setting] = {"stages": summary["stages"], "success": summary["success"]}
    timings["eval_s"] = time.perf_counter() - t
    return {
        "cell": cell.name,
        "variant": name,
        "overrides": overrides,
        "demos": demos,
        "steps": steps,
        "task": args.task,
        "execution": args.execution,
        "ensemble_decay": args.ensemble_decay,
        "eval_episodes": args.eval_episodes,
        "results": results,
        "open_loop": {
            "normalized_mse": diag["normalized_mse"],
            "flagged": diag["flagged"],
            "grasp_window": {
                m: {k: v["mean"] for k, v in g["grasp"].items()} for m, g in diag["errors"].items()
            },
            # the first step alone (older diagnose reports lack it)
            "grasp_window_next": {
                m: {k: v["mean"] for k, v in g.get("grasp_next", {}).items()}
                for m, g in diag["errors"].items()
            },
        },
        "timings": timings,
        "machine": machine(),
    }


def write_summary(out: Path) -> None:
    """``summary.md``: one row per cell and setting (stage success with 95 % Wilson intervals)."""
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]
    lines = [
        "| cell | setting | success per stage (%, 95 % CI) | open-loop nMSE policy / blind | train min |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        mse = r["open_loop"]["normalized_mse"]
        nmse = f"{mse['policy']:.4f} / {mse.get('blind', float('nan')):.4f}"
        for setting, res in r["results"].items():
            stages = ", ".join(
                f"{k} {100 * v['rate']:.0f} [{100 * v['ci95'][0]:.0f}, {100 * v['ci95'][1]:.0f}]"
                for k, v in res["stages"].items()
            )
            train_min = r["timings"]["train_s"] / 60
            lines.append(f"| {r['cell']} | {setting} | {stages} | {nmse} | {train_min:.1f} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", required=True)
    p.add_argument(
        "--episodes", required=True, help="the cache's episode folder (for the open-loop diagnosis)"
    )
    p.add_argument("--out", required=True)
    p.add_argument("--cells", nargs="+", type=parse_cell, required=True, help="variant:demos:steps")
    p.add_argument("--variant", action="append", default=[], help="name=override,override (adds a variant)")
    p.add_argument("--task", default="PickAndPlace")
    p.add_argument("--settings", nargs="+", default=["original"], help="original and/or variants, e.g. light")
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--diagnose-episodes", type=int, default=5)
    p.add_argument("--execution", default="ensemble", choices=["ensemble", "open_loop"])
    p.add_argument(
        "--ensemble-decay", type=float, default=0.01, help="ensembling weight exp(-k i), i = 0 oldest"
    )
    p.add_argument("--videos", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=None, help="cut evaluation episodes short (smoke tests)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    variants = dict(VARIANTS)
    for spec in args.variant:
        name, _, body = spec.partition("=")
        variants[name] = split_overrides(body)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    finished = set()
    if results.is_file():
        finished = {json.loads(line)["cell"] for line in results.read_text().splitlines() if line.strip()}
    for name, demos, steps in args.cells:
        if name not in variants:
            raise SystemExit(f"unknown variant {name!r}; known: {sorted(variants)}")
        cell = f"{name}-d{demos}-s{steps}"
        if cell in finished:
            print(f"{cell}: done, skipped")
            continue
        print(f"{cell}: {variants[name]}", flush=True)
        record = run_cell(args, name, demos, steps, variants[name])
        with results.open("a") as f:
            f.write(json.dumps(record) + "\n")
        write_summary(out)
        print(json.dumps({k: record[k] for k in ("cell", "results", "open_loop", "timings")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
