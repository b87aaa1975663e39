"""Run folders and checkpoints (DESIGN §5).

```
<run>/config.yaml                       the resolved TrainConfig
<run>/logs/                             tensorboard events
<run>/checkpoints/<step:06d>/pretrained/{config.json, model.safetensors, normalization.json}
<run>/checkpoints/<step:06d>/training_state/{model.safetensors, optimizer.pt, scheduler.pt,
                                             ema.pt, rng_rank<r>.pt, state.json}
<run>/checkpoints/last -> <step:06d>
```

``pretrained/`` is what evaluation and serving load (the EMA weights when EMA is on);
``training_state/`` is what ``--resume`` needs to continue exactly. A checkpoint is written into a
temporary folder and renamed, so a crash never leaves a half-written ``last``.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_model, save_model

CHECKPOINTS = "checkpoints"
LAST = "last"
PRETRAINED = "pretrained"
TRAINING_STATE = "training_state"


def checkpoint_dir(run_dir: Path, step: int) -> Path:
    return run_dir / CHECKPOINTS / f"{step:06d}"


def last_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run, or None."""
    root = Path(run_dir) / CHECKPOINTS
    link = root / LAST
    if link.is_symlink() or link.is_dir():
        target = link.resolve()
        if (target / TRAINING_STATE / "state.json").is_file():
            return target
    candidates = sorted(p for p in root.glob("[0-9]" * 6) if (p / TRAINING_STATE / "state.json").is_file())
    return candidates[-1] if candidates else None


def rng_state() -> dict[str, Any]:
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    run_dir: Path,
    step: int,
    policy: Any,
    export_policy: Any,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    ema: Any | None,
    rng_states: list[dict[str, Any]],
    extra: dict[str, Any] | None = None,
    keep_last: int | None = None,
) -> Path:
    """Write checkpoint ``step`` atomically and point ``last`` at it (call on rank 0 only)."""
    final = checkpoint_dir(run_dir, step)
    tmp = final.with_name(f".tmp-{final.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / TRAINING_STATE).mkdir(parents=True)
    export_policy.save_pretrained(tmp / PRETRAINED)
    state_dir = tmp / TRAINING_STATE
    save_model(policy, str(state_dir / "model.safetensors"))
    torch.save(optimizer.state_dict(), state_dir / "optimizer.pt")
    torch.save(scheduler.state_dict(), state_dir / "scheduler.pt")
    if ema is not None:
        torch.save(ema.state_dict(), state_dir / "ema.pt")
    for rank, rs in enumerate(rng_states):
        torch.save(rs, state_dir / f"rng_rank{rank}.pt")
    (state_dir / "state.json").write_text(
        json.dumps({"step": step, "world_size": len(rng_states), **(extra or {})})
    )
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    link = run_dir / CHECKPOINTS / LAST
    tmp_link = link.with_name(".last-tmp")
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    os.symlink(final.name, tmp_link)
    os.replace(tmp_link, link)
    if keep_last is not None:
        done = sorted(p for p in (run_dir / CHECKPOINTS).glob("[0-9]" * 6) if p != final)
        for old in done[: max(0, len(done) - (keep_last - 1))]:
            shutil.rmtree(old)
    return final


def load_training_state(
    ckpt: Path, policy: Any, optimizer: torch.optim.Optimizer, scheduler: Any, ema: Any | None, rank: int
) -> dict[str, Any]:
    """Restore everything saved by :func:`save_checkpoint`; returns ``state.json``'s content."""
    state_dir = ckpt / TRAINING_STATE
    info = json.loads((state_dir / "state.json").read_text())
    load_model(policy, str(state_dir / "model.safetensors"), strict=True)
    optimizer.load_state_dict(torch.load(state_dir / "optimizer.pt", map_location="cpu", weights_only=True))
    scheduler.load_state_dict(torch.load(state_dir / "scheduler.pt", weights_only=True))
    if ema is not None:
        ema_file = state_dir / "ema.pt"
        if not ema_file.is_file():
            raise FileNotFoundError(f"{ckpt}: run has EMA enabled but the checkpoint has no ema.pt")
        ema.load_state_dict(torch.load(ema_file, map_location="cpu", weights_only=True))
    rng_file = state_dir / f"rng_rank{rank}.pt"
    if not rng_file.is_file():
        raise FileNotFoundError(f"{ckpt}: no {rng_file.name}; resuming without it would not be exact")
    set_rng_state(torch.load(rng_file, weights_only=False))
    return info
