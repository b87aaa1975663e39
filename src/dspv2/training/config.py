"""The training run's typed config: everything a run needs, saved as ``config.yaml`` in the run folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from dspv2.data.dataset import DatasetConfig
from dspv2.policies.base import OptimizerPreset, PolicyConfig


def _default_policy() -> PolicyConfig:
    from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config

    return DSPv2Config()


@dataclass
class EMAConfig:
    """Exponential moving average of the weights; the saved ``pretrained`` folder holds the EMA weights.

    DP and DP3 are meant to be trained with it (``ema.enabled=true ema.decay=0.9999``; see each
    method's ``recommended_ema_decay``).
    """

    enabled: bool = False
    decay: float = 0.999
    power: float = 0.75

    def __post_init__(self) -> None:
        if not 0.0 < self.decay < 1.0:
            raise ValueError(f"ema.decay must be in (0, 1), got {self.decay}")
        if self.power <= 0:
            raise ValueError(f"ema.power must be > 0, got {self.power}")


@dataclass
class TrainConfig:
    """A training run.

    Args:
        policy: the method and its architecture (``policy.type`` picks the method).
        dataset: the training cache and the data pipeline.
        output_dir: where run folders are created; the run folder is ``output_dir/run_name``.
        steps: optimizer steps in total.
        batch_size: samples per process per step (effective batch = batch_size x world size).
        optimizer: overrides the method's preset (``policy.optimizer``) when given.
        mixed_precision: ``auto`` = bf16 autocast on CUDA, fp32 on CPU.
        val_freq / val_batches: validation loss on held-out episodes every ``val_freq`` steps.
        save_freq: checkpoint every ``save_freq`` steps (and always at the end).
        keep_last: keep only the newest N checkpoints (None = all).
        stop_at_step: end this invocation (with a checkpoint) once this step is reached, e.g. to fit
            a job's time slot; ``--resume`` continues to ``steps`` on the same schedule.
        init_from: fine-tune: a pretrained policy folder (or a checkpoint or run folder) whose
            weights and normalization statistics start this run; the optimizer, the learning-rate
            schedule and the step count start afresh. ``policy`` must describe the same network.
        init_from_new_channels: with ``init_from``, a layer that now reads more inputs than the
            checkpoint's (the sparse stem once ``observation.voxel_colors`` is on) keeps its weights
            for the old ones and starts the new ones at zero: training begins from the
            checkpoint's behaviour and learns to use the new channels. (Not for
            ``observation.odometry``: a checkpoint trained with another setting is refused.)
        init_from_fresh: with ``init_from``, parameter-name prefixes left at this run's fresh
            initialization instead of loaded (e.g. ``[model.object_head.]`` to learn the
            training-only object head again for other objects); each must name a parameter.
    """

    policy: PolicyConfig = field(default_factory=_default_policy)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    output_dir: str = "runs"
    run_name: str = "train"
    seed: int = 233
    steps: int = 100_000
    batch_size: int = 40
    num_workers: int = 4
    optimizer: OptimizerPreset | None = None
    ema: EMAConfig = field(default_factory=EMAConfig)
    mixed_precision: Literal["auto", "no", "bf16"] = "auto"
    device: Literal["auto", "cpu", "cuda"] = "auto"
    log_freq: int = 20
    save_freq: int = 5_000
    val_freq: int = 1_000
    val_batches: int = 20
    keep_last: int | None = 3
    find_unused_parameters: bool = False
    stop_at_step: int | None = None
    init_from: str | None = None
    init_from_new_channels: bool = False
    init_from_fresh: list[str] = field(default_factory=list)
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_freq", "save_freq", "val_freq"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0 or self.val_batches < 0:
            raise ValueError("num_workers and val_batches must be >= 0")
        if self.keep_last is not None and self.keep_last < 1:
            raise ValueError(f"keep_last must be >= 1 or null, got {self.keep_last}")
        self.init_from_fresh = [str(p) for p in self.init_from_fresh]
        if self.init_from_fresh and not self.init_from:
            raise ValueError(
                f"init_from_fresh {self.init_from_fresh} needs init_from (the weights to start from)"
            )
        if any(not p for p in self.init_from_fresh):
            raise ValueError("init_from_fresh has an empty prefix (it would keep every parameter fresh)")
        if not self.run_name or "/" in self.run_name:
            raise ValueError(f"run_name must be a plain folder name, got {self.run_name!r}")

    @property
    def optimizer_settings(self) -> OptimizerPreset:
        return self.optimizer if self.optimizer is not None else self.policy.optimizer
