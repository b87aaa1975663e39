"""The training loop: one function, readable top to bottom (nanoGPT style), on CPU, one GPU or DDP.

Launch on many GPUs with ``torchrun --nproc-per-node N $(which dspv2) train ...`` (or
``accelerate launch``): the usual RANK / WORLD_SIZE / LOCAL_RANK variables switch DDP on.

Exact resume: the data order is a pure function of (seed, epoch), every sample's own randomness is
seeded by (seed, epoch, index), and the RNG states of every rank are checkpointed, so a resumed run
reproduces the uninterrupted loss trajectory (on CPU; cuDNN/atomics may differ on GPU).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Sampler
from tqdm.auto import tqdm

from dspv2.configs import ConfigError, load_config, save_config, to_dict
from dspv2.constants import CONFIG_NAME, NORMALIZATION_NAME, WEIGHTS_NAME
from dspv2.data.dataset import build_datasets, collate_samples
from dspv2.errors import UserError
from dspv2.normalization import NormalizationStats
from dspv2.policies.base import get_policy_class, make_policy
from dspv2.training.checkpoint import (
    CheckpointError,
    last_checkpoint,
    load_training_state,
    newest_intact,
    resolve_checkpoint,
    rng_state,
    save_checkpoint,
    set_aside,
)
from dspv2.training.config import TrainConfig
from dspv2.training.ema import EMA

log = logging.getLogger(__name__)


class RunMismatchError(UserError, RuntimeError):
    """The run cannot continue as asked (other data, other process count, no CUDA): fix the call."""


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> DistInfo:
        return cls(
            rank=int(os.environ.get("RANK", 0)),
            world_size=int(os.environ.get("WORLD_SIZE", 1)),
            local_rank=int(os.environ.get("LOCAL_RANK", 0)),
        )


class EpochShardSampler(Sampler):
    """Yields ``(index, epoch)`` keys of one epoch's shard for this rank, starting at batch ``start``.

    The permutation depends only on (seed, epoch); global batch k is ``perm[k*G:(k+1)*G]`` with
    G = batch_size x world_size, and rank r takes its r-th slice. Incomplete batches are dropped.
    """

    def __init__(self, n: int, batch_size: int, dist_info: DistInfo, seed: int, epoch: int, start: int = 0):
        self.n, self.bs, self.d, self.seed, self.epoch, self.start = (
            n,
            batch_size,
            dist_info,
            seed,
            epoch,
            start,
        )

    def batches_per_epoch(self) -> int:
        return self.n // (self.bs * self.d.world_size)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        perm = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        g = self.bs * self.d.world_size
        for k in range(self.start, self.batches_per_epoch()):
            for i in perm[k * g + self.d.rank * self.bs : k * g + (self.d.rank + 1) * self.bs]:
                yield int(i), self.epoch

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch() - self.start) * self.bs


def cosine_with_warmup(warmup: int, total: int, kind: str = "cosine", floor: float = 0.0):
    """LR multiplier: linear warm-up from 0, then half-cosine to ``floor`` (the authors' schedule: 0)."""

    def factor(step: int) -> float:
        if step < warmup:
            return step / max(1, warmup)
        if kind == "constant":
            return 1.0
        progress = (step - warmup) / max(1, total - warmup)
        return floor + (1 - floor) * max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))

    return factor


def _to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()
    }


def _resolve_device(cfg: TrainConfig, d: DistInfo) -> torch.device:
    if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise RunMismatchError("device=cuda requested but CUDA is not available")
        torch.cuda.set_device(d.local_rank)
        return torch.device("cuda", d.local_rank)
    return torch.device("cpu")


def _seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _all_reduce_mean(value: float, d: DistInfo, device: torch.device) -> float:
    if not d.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / d.world_size


def prepare_run_dir(cfg: TrainConfig, resume: bool) -> Path:
    run_dir = Path(cfg.output_dir) / cfg.run_name
    if not resume and last_checkpoint(run_dir) is not None:
        raise FileExistsError(
            f"{run_dir} already holds checkpoints; use --resume {run_dir} to continue it, "
            "or choose another run_name / output_dir"
        )
    return run_dir


def load_resume_config(run_dir: str | Path, overrides: list[str]) -> TrainConfig:
    """The saved config of a run; only logging knobs and ``stop_at_step`` may change (changing
    ``steps`` would change the learning-rate schedule, so the resumed run would not be exact).

    ``stop_at_step`` belongs to one invocation: a plain resume continues to ``steps`` (runs saved
    by older versions kept it in their config.yaml; it is dropped here unless given again).
    """
    run_dir = Path(run_dir)
    cfg_file = run_dir / "config.yaml"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"--resume {run_dir}: no config.yaml (not a run folder)")
    where = [f"output_dir={run_dir.parent}", f"run_name={run_dir.name}"]  # the folder may have moved
    cfg = load_config(TrainConfig, cfg_file, [*where, "stop_at_step=null", *overrides])
    check_same_run(run_dir, cfg)
    return cfg


# settings that may differ when a run is resumed (they do not change what is computed)
RESUMABLE_CHANGES = frozenset(
    {
        "stop_at_step",
        "log_freq",
        "save_freq",
        "val_freq",
        "val_batches",
        "progress",
        "num_workers",
        "keep_last",
    }
)


def check_same_run(run_dir: Path, cfg: TrainConfig) -> None:
    """Refuse to continue a run with other settings than it was started with (its results would mix)."""
    cfg_file = Path(run_dir) / "config.yaml"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{run_dir}: no config.yaml (not a run folder)")
    where = [f"output_dir={Path(run_dir).parent}", f"run_name={Path(run_dir).name}"]
    a, b = to_dict(load_config(TrainConfig, cfg_file, where)), to_dict(cfg)
    changed = sorted(k for k in a if a[k] != b[k] and k not in RESUMABLE_CHANGES)
    if changed:
        raise ConfigError(
            f"{run_dir} was started with other {changed}; resume it with its own settings "
            f"(only {sorted(RESUMABLE_CHANGES)} may change) or start a new run_name"
        )


def resolve_init_from(path: str | Path) -> Path:
    """The pretrained folder that ``init_from`` names (itself, a checkpoint's or a run's last)."""
    try:
        return resolve_checkpoint(path)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"init_from: {err}") from None


def load_init_weights(
    policy: torch.nn.Module, pretrained: Path, new_channels: bool = False, fresh: Sequence[str] = ()
) -> list[str]:
    """Load ``pretrained``'s weights into ``policy``; a network that differs is named, not half-loaded.

    ``fresh``: parameter-name prefixes that keep ``policy``'s own (fresh) values; the checkpoint's
    tensors under them, whatever their shapes, are ignored, and a prefix that names no parameter of
    ``policy`` is an error (a typo would otherwise load everything).

    ``new_channels``: a weight larger than the checkpoint's only in its last (input) dimension (a
    layer that now reads more input channels, e.g. the sparse stem with ``observation.voxel_colors``
    on; linear and sparse-conv weights keep their inputs last) takes the checkpoint's values for the
    old inputs and zeros for the new ones, so the network computes what the checkpoint did whatever
    the new channels hold. Returns the names of the widened tensors.
    """
    from safetensors.torch import load_file

    config_path = pretrained / CONFIG_NAME
    if config_path.is_file():  # the state input's layout, not only its width, depends on this
        was = bool(json.loads(config_path.read_text()).get("observation", {}).get("odometry", False))
        now = bool(policy.config.observation.odometry)
        if was != now:
            raise ConfigError(
                f"init_from {pretrained}: trained with policy.observation.odometry={str(was).lower()}, "
                f"this run has {str(now).lower()}; the odometry entries sit inside every observation "
                "step's state input, so those weights cannot be widened or cut: keep the checkpoint's "
                "setting or train from scratch"
            )
    path = pretrained / WEIGHTS_NAME
    saved = load_file(str(path))
    own = policy.state_dict()
    for prefix in fresh:
        if not any(k.startswith(prefix) for k in own):
            near = sorted({".".join(k.split(".")[:2]) + "." for k in own})
            raise ConfigError(
                f"init_from_fresh {prefix!r} names no parameter of the policy (its modules: {near[:12]})"
            )
    kept = [k for k in own if any(k.startswith(p) for p in fresh)]
    saved = {k: v for k, v in saved.items() if not any(k.startswith(p) for p in fresh)}
    saved.update({k: own[k] for k in kept})
    other = [k for k in own if k in saved and tuple(own[k].shape) != tuple(saved[k].shape)]
    widened = [k for k in other if new_channels and _widens(tuple(saved[k].shape), tuple(own[k].shape))]
    other = [k for k in other if k not in widened]
    unexpected = sorted(set(saved) - set(own))
    if other or unexpected:
        parts = [
            f"{label} {names[:3]}{' ...' if len(names) > 3 else ''}"
            for label, names in (("other shapes", other), ("unexpected", unexpected))
            if names
        ]
        raise ConfigError(
            f"init_from {pretrained}: its network differs from this run's policy ({'; '.join(parts)}); "
            "give the policy settings it was trained with (its config.json)"
            + ("" if new_channels else ", or init_from_new_channels=true if a layer only gained inputs")
        )
    for k in widened:
        grown = torch.zeros_like(own[k])
        grown[..., : saved[k].shape[-1]] = saved[k]
        saved[k] = grown
    policy.load_state_dict(saved, strict=False)
    loaded = {own[k].data_ptr() for k in saved}
    missing = [k for k in own if k not in saved and own[k].data_ptr() not in loaded]
    if missing:  # tied weights are stored once; a key absent for another reason is an error
        raise ConfigError(f"init_from {pretrained}: weights missing for {sorted(missing)[:3]}")
    return widened


def _widens(old: tuple[int, ...], new: tuple[int, ...]) -> bool:
    """``new`` is ``old`` with more inputs: equal but in the last dimension, which is larger."""
    return len(old) == len(new) >= 2 and old[:-1] == new[:-1] and new[-1] > old[-1]


def train(cfg: TrainConfig, resume: bool = False) -> Path:
    """Train ``cfg.policy`` on ``cfg.dataset``; returns the run folder."""
    d = DistInfo.from_env()
    if d.enabled and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() and cfg.device != "cpu" else "gloo")
    device = _resolve_device(cfg, d)
    run_dir = prepare_run_dir(cfg, resume)
    if resume:
        check_same_run(run_dir, cfg)
    _seed_everything(cfg.seed + d.rank)

    train_ds, val_ds, stats = build_datasets(cfg.dataset, cfg.policy, seed=cfg.seed)
    split = {"train_episodes": train_ds.episodes, "val_episodes": val_ds.episodes if val_ds else []}
    if d.is_main:  # only now: a missing or unusable cache leaves no run folder behind
        run_dir.mkdir(parents=True, exist_ok=True)
        _remove_stale_checkpoint_temporaries(run_dir)
        save_config(dataclasses.replace(cfg, stop_at_step=None), run_dir / "config.yaml")
    ckpt = _resume_checkpoint(run_dir, d) if resume else None
    if resume:
        saved = json.loads((ckpt / "training_state" / "state.json").read_text())
        for key, names in split.items():
            if key in saved and saved[key] != names:
                raise RunMismatchError(
                    f"{ckpt}: the cache's {key.split('_')[0]} episodes changed since this run started "
                    f"({len(saved[key])} then, {len(names)} now); resuming would train on other data"
                )
        # the statistics the weights were trained with, not ones recomputed from a changed cache
        stats = NormalizationStats.load(ckpt / "pretrained" / NORMALIZATION_NAME)
    init = resolve_init_from(cfg.init_from) if cfg.init_from and not resume else None
    if init is None:
        policy = make_policy(cfg.policy, stats)
    else:  # fine-tuning: the weights' own statistics (as on resume); no backbone fetched from the hub
        stats = NormalizationStats.load(init / NORMALIZATION_NAME)
        policy = get_policy_class(cfg.policy.type_name).build_for_loading(cfg.policy, stats)
        widened = load_init_weights(policy, init, cfg.init_from_new_channels, cfg.init_from_fresh)
        if d.is_main:
            grown = f" (new input channels at zero: {widened})" if widened else ""
            kept = f" (left fresh: {cfg.init_from_fresh})" if cfg.init_from_fresh else ""
            log.info("initialized from %s%s%s", init, grown, kept)
    policy = policy.to(device)
    if train_ds.source_size is not None:  # recorded in the checkpoint: evaluation renders at it
        policy.config.observation.render_size = tuple(train_ds.source_size)
    model: torch.nn.Module = policy
    if d.enabled:
        model = DistributedDataParallel(
            policy,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters,
        )
    opt_cfg = cfg.optimizer_settings
    optimizer = torch.optim.AdamW(
        policy.optim_param_groups(),
        lr=opt_cfg.lr,
        betas=opt_cfg.betas,
        weight_decay=opt_cfg.weight_decay,
        fused=True,  # one kernel for all parameters (CPU and CUDA): several times faster steps
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(opt_cfg.warmup_steps, cfg.steps, opt_cfg.schedule, opt_cfg.min_lr_ratio)
    )
    ema = EMA(policy, cfg.ema.decay, cfg.ema.power) if cfg.ema.enabled else None
    use_bf16 = cfg.mixed_precision == "bf16" or (cfg.mixed_precision == "auto" and device.type == "cuda")
    autocast = (
        (lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)) if use_bf16 else nullcontext
    )

    step = 0
    if ckpt is not None:
        info = load_training_state(ckpt, policy, optimizer, scheduler, ema, d.rank)
        if info.get("world_size", 1) != d.world_size:
            raise RunMismatchError(
                f"{ckpt} was written by {info['world_size']} processes; resuming with {d.world_size} "
                "would change the data order and batch size"
            )
        step = int(info["step"])
        if d.is_main:
            log.info("resumed %s at step %d", run_dir, step)

    writer = None
    if d.is_main:
        from torch.utils.tensorboard import SummaryWriter

        if ckpt is not None:  # what was logged after the checkpoint is redone: drop it, once
            _truncate_history(run_dir / "train_history.jsonl", step)
        else:
            _set_aside_previous_logs(run_dir)
        # purge_step hides events the interrupted attempt logged after the checkpoint
        writer = SummaryWriter(str(run_dir / "logs"), purge_step=step + 1 if ckpt is not None else None)

    probe = EpochShardSampler(len(train_ds), cfg.batch_size, d, cfg.seed, 0)
    per_epoch = probe.batches_per_epoch()
    if per_epoch < 1:
        raise ValueError(
            f"training set has {len(train_ds)} samples, fewer than one global batch "
            f"({cfg.batch_size} x {d.world_size}); lower batch_size"
        )

    def batches_from(start_step: int) -> Iterator[dict[str, Any]]:
        epoch, offset = divmod(start_step, per_epoch)
        while True:
            sampler = EpochShardSampler(len(train_ds), cfg.batch_size, d, cfg.seed, epoch, offset)
            loader = DataLoader(
                train_ds,
                batch_size=cfg.batch_size,
                sampler=sampler,
                num_workers=cfg.num_workers,
                collate_fn=collate_samples,
                pin_memory=device.type == "cuda",
                drop_last=True,
                persistent_workers=False,
                # its own generator: creating a loader must not draw from the global RNG (exact resume)
                generator=torch.Generator().manual_seed(cfg.seed * 1000 + epoch),
            )
            yield from loader
            epoch, offset = epoch + 1, 0

    augment = train_ds.batch_augmentation()
    if augment is not None:
        augment = augment.to(device)
    data_iter = batches_from(step)
    bar = tqdm(
        total=cfg.steps,
        initial=step,
        desc=f"train {cfg.policy.type_name}",
        disable=not (d.is_main and cfg.progress),
    )
    t_log, samples_since = time.perf_counter(), 0

    def record(row: dict[str, float]) -> None:
        if d.is_main:  # appended as it happens: a crash keeps the history up to that point
            with (run_dir / "train_history.jsonl").open("a") as f:
                f.write(json.dumps(row) + "\n")

    policy.train()
    end = min(cfg.steps, cfg.stop_at_step or cfg.steps)
    if step >= end and d.is_main:
        log.info("%s is already at step %d (of %d): nothing to train", run_dir, step, cfg.steps)
    while step < end:
        batch = _to_device(next(data_iter), device)
        if augment is not None:
            batch = augment(batch)
        with autocast():
            loss, metrics = model(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"step {step}: loss is {loss.item()} (metrics {metrics})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = None
        if opt_cfg.grad_clip_norm is not None:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), opt_cfg.grad_clip_norm))
        optimizer.step()
        scheduler.step()
        if ema is not None:
            ema.update(policy)
        step += 1
        samples_since += cfg.batch_size * d.world_size
        loss_value = _all_reduce_mean(float(loss.detach()), d, device)
        bar.update(1)

        if step % cfg.log_freq == 0 or step == cfg.steps:
            dt = time.perf_counter() - t_log
            row = {
                "step": step,
                "loss": loss_value,
                "lr": scheduler.get_last_lr()[0],
                "samples_per_s": samples_since / dt,
            }
            row.update({f"train/{k}": float(v) for k, v in metrics.items() if k != "loss"})
            if grad_norm is not None:
                row["grad_norm"] = grad_norm
            record(row)
            if writer is not None:
                for k, v in row.items():
                    if k != "step":
                        writer.add_scalar(k if "/" in k else f"train/{k}", v, step)
            bar.set_postfix(loss=f"{loss_value:.4f}", sps=f"{row['samples_per_s']:.1f}")
            t_log, samples_since = time.perf_counter(), 0

        if val_ds is not None and cfg.val_batches > 0 and (step % cfg.val_freq == 0 or step == cfg.steps):
            val_loss = evaluate_loss(ema.averaged if ema else policy, val_ds, cfg, device, d, autocast)
            if writer is not None:
                writer.add_scalar("val/loss", val_loss, step)
            record({"step": step, "val_loss": val_loss})
            bar.set_postfix(loss=f"{loss_value:.4f}", val=f"{val_loss:.4f}")

        if step % cfg.save_freq == 0 or step == end:
            states = _gather_rng(d)
            if d.is_main:
                save_checkpoint(
                    run_dir,
                    step,
                    policy,
                    ema.averaged if ema else policy,
                    optimizer,
                    scheduler,
                    ema,
                    states,
                    extra=split,
                    keep_last=cfg.keep_last,
                )
            if d.enabled:
                dist.barrier()
    bar.close()
    if writer is not None:
        writer.close()
    return run_dir


def _resume_checkpoint(run_dir: Path, d: DistInfo) -> Path:
    """The newest intact checkpoint; newer damaged ones are set aside (renamed), saying so."""
    ckpt, damaged = newest_intact(run_dir) if d.is_main else (None, [])
    if d.enabled:  # every rank must resume from the same one: rank 0 decides
        choice = [str(ckpt) if ckpt else None, [(str(p), why) for p, why in damaged]]
        dist.broadcast_object_list(choice, src=0)
        ckpt = Path(choice[0]) if choice[0] else None
        damaged = [(Path(p), why) for p, why in choice[1]]
    for bad, why in damaged:
        if d.is_main:
            aside = set_aside(bad) if bad.exists() else bad
            log.warning("checkpoint %s is damaged (%s); set aside as %s", bad, why, aside.name)
    if ckpt is None:
        reasons = "; ".join(f"{p.name}: {why}" for p, why in damaged) or "none was written"
        raise CheckpointError(f"--resume {run_dir}: no intact checkpoint ({reasons})")
    if damaged and d.is_main:
        log.warning("resuming from %s, the newest intact checkpoint", ckpt.name)
    return ckpt


def _remove_stale_checkpoint_temporaries(run_dir: Path) -> None:
    """Temporary checkpoint folders of a killed run (only one trainer writes a run folder)."""
    for tmp in (run_dir / "checkpoints").glob(".tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _truncate_history(path: Path, step: int) -> None:
    """Keep the history rows up to the checkpoint's step; the resumed run logs the rest again."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by the kill
            continue
        if int(row.get("step", 0)) <= step:
            keep.append(line)
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(f"{line}\n" for line in keep))
    tmp.replace(path)


def _set_aside_previous_logs(run_dir: Path) -> None:
    """A fresh run in the folder of an attempt that wrote no checkpoint starts its own history:
    the attempt's history and tensorboard events move to ``abandoned/<n>/`` (kept, not mixed in)."""
    old = [p for p in (run_dir / "train_history.jsonl", run_dir / "logs") if p.exists()]
    if not old:
        return
    n = 1
    while (run_dir / "abandoned" / str(n)).exists():
        n += 1
    target = run_dir / "abandoned" / str(n)
    target.mkdir(parents=True)
    for p in old:
        p.rename(target / p.name)
    log.info("moved the logs of an earlier attempt without checkpoints to %s", target)


def _gather_rng(d: DistInfo) -> list[dict[str, Any]]:
    state = rng_state()
    if not d.enabled:
        return [state]
    out: list[Any] = [None] * d.world_size
    dist.all_gather_object(out, state)
    return out


@torch.no_grad()
def evaluate_loss(policy, val_ds, cfg: TrainConfig, device, d: DistInfo, autocast) -> float:
    """Mean loss over the first ``val_batches`` batches of the held-out episodes (fixed order)."""
    was_training = policy.training
    policy.eval()
    n = min(len(val_ds), cfg.batch_size * cfg.val_batches)
    spread = np.linspace(0, len(val_ds) - 1, n).round().astype(int)  # every phase of every episode
    loader = DataLoader(
        val_ds,
        batch_size=cfg.batch_size,
        sampler=[(int(i), 0) for i in spread],
        num_workers=0,
        collate_fn=collate_samples,
        generator=torch.Generator().manual_seed(0),  # must not draw from the global RNG (exact resume)
    )
    total, count = 0.0, 0
    for batch in loader:
        batch = _to_device(batch, device)
        with autocast():
            loss, _ = policy(batch)
        n = batch["state"].shape[0]
        total += float(loss) * n
        count += n
    policy.train(was_training)
    return _all_reduce_mean(total / max(count, 1), d, device)
