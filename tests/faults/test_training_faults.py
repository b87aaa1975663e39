"""Faults of training and evaluation: resumes, damaged checkpoints, full disks, mixed results."""

from __future__ import annotations

import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from fault_helpers import assert_one_line_error, listing, on_small_disk

from dspv2.configs import ConfigError, save_config
from dspv2.data.dataset import DatasetConfig
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.policies.base import PolicyConfig
from dspv2.training.checkpoint import last_checkpoint
from dspv2.training.config import TrainConfig
from dspv2.training.trainer import load_resume_config, train
from test_pipeline import PC, ToyConfig, ToyPolicy, _write_episodes

IMG = (16, 16)


@PolicyConfig.register("toy_fault")
@dataclass
class ToyFaultConfig(ToyConfig):
    """The pipeline tests' toy policy, reporting its loss as ``loss`` like the real methods do."""


class ToyFaultPolicy(ToyPolicy):
    name = "toy_fault"
    config_class = ToyFaultConfig

    def compute_loss(self, batch):
        loss, metrics = super().compute_loss(batch)
        return loss, {"loss": float(loss.detach()), **metrics}


@pytest.fixture()
def cache(tmp_path):
    _write_episodes(tmp_path / "episodes", 3)
    preprocess(
        PreprocessConfig(
            episodes=str(tmp_path / "episodes"),
            out=str(tmp_path / "cache"),
            image_size=IMG,
            pointcloud=PC,
            workers=1,
            progress=False,
        )
    )
    return tmp_path / "cache"


def _cfg(cache: Path, out: Path, steps: int = 6, run: str = "run", **kw) -> TrainConfig:
    base = dict(
        policy=ToyFaultConfig(),
        dataset=DatasetConfig(cache_dir=str(cache), val_fraction=0.34),
        output_dir=str(out),
        run_name=run,
        steps=steps,
        batch_size=4,
        num_workers=0,
        log_freq=1,
        save_freq=3,
        val_freq=3,
        val_batches=1,
        keep_last=None,
        progress=False,
    )
    return TrainConfig(**{**base, **kw})


def _history(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "train_history.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------------------ item 12


@pytest.mark.fault(
    area="training",
    item=12,
    fault="a run stopped with `stop_at_step=4` (of 6) is continued with a plain `--resume`",
    expected="training continues to `steps` (6)",
)
def test_plain_resume_continues_past_stop_at_step(cache, tmp_path, fault_observed):
    run = train(_cfg(cache, tmp_path / "runs", stop_at_step=4))
    assert last_checkpoint(run).name == "000004"
    resumed = train(load_resume_config(run, []), resume=True)
    assert last_checkpoint(resumed).name == "000006"
    fault_observed("resumed from step 4 and trained to step 6")


# ------------------------------------------------------------------------------------ item 13


@pytest.mark.fault(
    area="training",
    item=13,
    fault="the latest checkpoint's `model.safetensors`, `optimizer.pt` or `state.json` is truncated; "
    "`--resume`",
    expected="the damaged checkpoint is detected (checksums), set aside, and training resumes from the "
    "newest intact one, saying so",
)
@pytest.mark.parametrize("damaged", ["model.safetensors", "optimizer.pt", "state.json"])
def test_resume_falls_back_from_a_damaged_checkpoint(cache, tmp_path, damaged, caplog, fault_observed):
    full = train(_cfg(cache, tmp_path / "runs", run="full"))
    run = train(_cfg(cache, tmp_path / "runs", stop_at_step=5))  # checkpoints 3 and 5
    target = run / "checkpoints" / "000005" / "training_state" / damaged
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING, logger="dspv2.training.trainer"):
        train(load_resume_config(run, []), resume=True)
    warning = next(r.getMessage() for r in caplog.records if "damaged" in r.getMessage())
    assert "000005" in warning and damaged in warning
    assert (run / "checkpoints" / "000005.damaged" / "training_state" / damaged).is_file()
    assert last_checkpoint(run).name == "000006"
    losses = [r["loss"] for r in _history(run) if "loss" in r]
    assert losses == [r["loss"] for r in _history(full) if "loss" in r]  # resumed exactly from step 3
    fault_observed(f"warning `{warning}`; resumed from 000003, losses identical to an unbroken run")


@pytest.mark.fault(
    area="training",
    item=13,
    fault="the disk fills up between two checkpoints",
    expected="stops with one line 'disk full' naming the checkpoint; no temporary left; the earlier "
    "checkpoint intact and resumable",
)
def test_disk_full_during_a_checkpoint(cache, tmp_path, fault_observed):
    try:
        from dspv2.safe_io import SPACE_RESERVE
    except ImportError:  # a dspv2 from before the fix: no reserve
        SPACE_RESERVE = 8 << 20

    disk = tmp_path / "disk"
    cfg = _cfg(cache, disk, policy=ToyFaultConfig(hidden=8192))  # checkpoints larger than the reserve
    params = sum(p.numel() for p in ToyFaultPolicy(cfg.policy).parameters())
    ckpt_kib = 4 * params * 4 // 1024  # two copies of the weights + two Adam moments, float32
    save_config(cfg, tmp_path / "train.yaml")
    script = (
        f"import sys; sys.path[:0] = {[str(Path(__file__).parent), str(Path(__file__).parents[1])]!r}; "
        "import test_training_faults; from dspv2.cli import main; "
        f"sys.exit(main(['train', '--config', {str(tmp_path / 'train.yaml')!r}]))"
    )
    size_kib = SPACE_RESERVE // 1024 + ckpt_kib * 3 // 2  # the first checkpoint fits, the second not
    proc = on_small_disk(disk, size_kib, [sys.executable, "-c", script], timeout=180)
    line = assert_one_line_error(proc, "disk full", "000006")
    files = listing(proc)
    assert not [f for f in files if ".tmp" in f], files
    assert any(f.startswith("run/checkpoints/000003/") for f in files), files
    fault_observed(f"exit {proc.returncode}: `{line}`", "none (checkpoint 000003 complete)")


# ------------------------------------------------------------------------------------ item 14


def _eval_cfg(ckpt: Path, out: Path, **kw):
    from dspv2.evaluation.rollout import EvalConfig

    return EvalConfig(
        checkpoint=str(ckpt), episodes=1, max_steps=4, videos=0, out=str(out), progress=False, **kw
    )


@pytest.mark.fault(
    area="training",
    item=14,
    fault="`eval` of another checkpoint into an `--out` that holds results; then the first checkpoint "
    "named by another path",
    expected="the other checkpoint is refused (results never mixed or replaced); the same checkpoint by "
    "another path resumes instead of re-running",
)
def test_eval_results_belong_to_one_checkpoint(tmp_path, fault_observed):
    from dspv2.evaluation.rollout import evaluate
    from tests_helpers import tiny_dspv2_policy

    for seed in (0, 1):
        import torch

        torch.manual_seed(seed)
        tiny_dspv2_policy(image=28).save_pretrained(tmp_path / f"ckpt{seed}" / "pretrained")
    out = tmp_path / "eval"
    first = evaluate(_eval_cfg(tmp_path / "ckpt0", out))
    before = (out / "eval.json").read_text()
    with pytest.raises(ConfigError, match="another checkpoint") as err:
        evaluate(_eval_cfg(tmp_path / "ckpt1", out))
    assert (out / "eval.json").read_text() == before
    (tmp_path / "link").symlink_to(tmp_path / "ckpt0")
    again = evaluate(_eval_cfg(tmp_path / "link" / "pretrained", out))
    assert again["episodes"][0]["wall_s"] == first["episodes"][0]["wall_s"]  # not re-run
    with pytest.raises(ConfigError, match="other settings"):
        evaluate(_eval_cfg(tmp_path / "ckpt0", out, n_action_steps=2))
    fault_observed(f"ConfigError: `{str(err.value)}`; same checkpoint by another path resumed")


# ------------------------------------------------------------------------------------ item 15


def _tensorboard_steps(run: Path, tag: str) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "logs"))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


@pytest.mark.fault(
    area="training",
    item=15,
    fault="a run killed after logging step 5 but before checkpointing it is resumed (from step 3); "
    "a fresh run is started in the folder of a run that died before its first checkpoint",
    expected="every step appears once in train_history.jsonl and in tensorboard (`train/loss` once per "
    "step); the fresh run's history holds only its own steps",
)
def test_history_has_each_step_once(cache, tmp_path, fault_observed):
    run = train(_cfg(cache, tmp_path / "runs", stop_at_step=5))
    shutil.rmtree(run / "checkpoints" / "000005")  # the kill came before this checkpoint
    (run / "checkpoints" / "last").unlink()
    train(load_resume_config(run, []), resume=True)
    steps = [r["step"] for r in _history(run) if "loss" in r]
    assert steps == [1, 2, 3, 4, 5, 6], steps
    assert _tensorboard_steps(run, "train/loss") == [1, 2, 3, 4, 5, 6]

    fresh = train(_cfg(cache, tmp_path / "runs", run="fresh", steps=3))
    shutil.rmtree(fresh / "checkpoints")  # died before its first checkpoint
    train(_cfg(cache, tmp_path / "runs", run="fresh", steps=3))
    steps = [r["step"] for r in _history(fresh) if "loss" in r]
    assert steps == [1, 2, 3], steps
    assert (fresh / "abandoned" / "1" / "train_history.jsonl").is_file()  # kept, not mixed in
    fault_observed(
        "steps 1-6 once each in the history and in tensorboard; the abandoned attempt's logs kept apart"
    )
