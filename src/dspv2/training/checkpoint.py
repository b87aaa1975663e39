"""Run folders and checkpoints.

```
<run>/config.yaml                       the resolved TrainConfig
<run>/logs/                             tensorboard events
<run>/train_history.jsonl               one JSON row per logged step (and per validation)
<run>/checkpoints/<step:06d>/pretrained/{config.json, model.safetensors, normalization.json}
<run>/checkpoints/<step:06d>/training_state/{model.safetensors, optimizer.pt, scheduler.pt,
                                             ema.pt, rng_rank<r>.pt, state.json}
<run>/checkpoints/<step:06d>/manifest.json   size and sha256 of every file above
<run>/checkpoints/last -> <step:06d>
```

``pretrained/`` is what evaluation and serving load (the EMA weights when EMA is on);
``training_state/`` is what ``--resume`` needs to continue exactly. A checkpoint is written into a
temporary folder and renamed, so a crash never leaves a half-written ``last``. Its manifest lets
``--resume`` (and evaluation) tell an intact checkpoint from one damaged afterwards (a truncated
copy, a bad disk): resume verifies it and falls back to the newest intact checkpoint, saying so.
Checkpoints written before manifests existed are checked as far as their formats allow (JSON
parses, safetensors headers match the file size, the zip CRCs of ``.pt`` files).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_model, save_model

from dspv2.errors import UserError
from dspv2.safe_io import disk_full, ensure_free_space, is_disk_full

CHECKPOINTS = "checkpoints"
LAST = "last"
PRETRAINED = "pretrained"
TRAINING_STATE = "training_state"
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "dspv2-checkpoint-manifest"


class CheckpointError(UserError, RuntimeError):
    """A checkpoint is damaged or missing; the message names the file."""


def resolve_checkpoint(path: str | Path) -> Path:
    """Accept a pretrained folder, a checkpoint step folder, or a run folder; the real path."""
    p = Path(path)
    if (p / "config.json").is_file() and (p / "model.safetensors").is_file():
        return p.resolve()
    if (p / "pretrained" / "config.json").is_file():
        return (p / "pretrained").resolve()
    if (p / "checkpoints" / "last" / "pretrained").is_dir():
        return (p / "checkpoints" / "last" / "pretrained").resolve()
    hint = ""
    if (p / "run" / "checkpoints").is_dir():
        hint = f" (a quickstart folder? its run is {p / 'run'})"
    raise FileNotFoundError(f"{p}: not a pretrained folder, checkpoint folder or run folder{hint}")


def checkpoint_dir(run_dir: Path, step: int) -> Path:
    return run_dir / CHECKPOINTS / f"{step:06d}"


def last_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint of a run, or None (not verified: see :func:`newest_intact`)."""
    root = Path(run_dir) / CHECKPOINTS
    link = root / LAST
    if link.is_symlink() or link.is_dir():
        target = link.resolve()
        if (target / TRAINING_STATE / "state.json").is_file():
            return target
    candidates = sorted(p for p in root.glob("[0-9]" * 6) if (p / TRAINING_STATE / "state.json").is_file())
    return candidates[-1] if candidates else None


def checkpoint_step(ckpt: Path) -> int:
    """The step a checkpoint was written at (from its state.json)."""
    path = ckpt / TRAINING_STATE / "state.json"
    try:
        return int(json.loads(path.read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: unreadable ({type(err).__name__}: {err})") from None


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def write_manifest(folder: Path) -> dict[str, Any]:
    """Record size and sha256 of every file under ``folder`` in ``folder/manifest.json``."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)
    data = {
        "format": MANIFEST_FORMAT,
        "files": {
            p.relative_to(folder).as_posix(): {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
            for p in files
        },
    }
    (folder / MANIFEST).write_text(json.dumps(data, indent=1))
    return data


def _legacy_problem(path: Path, rel: str) -> str | None:
    """What can be checked in a file of a checkpoint without a manifest, without loading it."""
    try:
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".safetensors":
            with open(path, "rb") as f:
                n = int.from_bytes(f.read(8), "little")
                header = json.loads(f.read(n))
            end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
            size, expected = path.stat().st_size, 8 + n + end
            if size != expected:
                return f"{rel} has {size} bytes, its header describes {expected} (truncated?)"
        elif path.suffix == ".pt":
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
            if bad is not None:
                return f"{rel}: member {bad} fails its CRC (damaged)"
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, UnicodeDecodeError) as err:
        return f"{rel} is unreadable ({type(err).__name__}: {err})"
    return None


def checkpoint_problem(ckpt: Path, under: str = "") -> str | None:
    """Why ``ckpt`` (or only its files under the subfolder ``under``) is not intact; None if it is."""
    manifest = ckpt / MANIFEST
    if manifest.is_file():
        try:
            files = json.loads(manifest.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            return f"{MANIFEST} is unreadable ({type(err).__name__}: {err})"
        for rel, info in files.items():
            if under and not rel.startswith(under + "/"):
                continue
            path = ckpt / rel
            if not path.is_file():
                return f"{rel} is missing"
            size = path.stat().st_size
            if size != info["bytes"]:
                return f"{rel} has {size} bytes, {info['bytes']} were written (truncated or replaced)"
            if sha256_file(path) != info["sha256"]:
                return f"{rel} does not match its checksum (damaged)"
        return None
    required = [f"{TRAINING_STATE}/state.json", f"{TRAINING_STATE}/model.safetensors"]
    required += [f"{PRETRAINED}/{n}" for n in ("config.json", "model.safetensors", "normalization.json")]
    for rel in required:
        if under and not rel.startswith(under + "/"):
            continue
        if not (ckpt / rel).is_file():
            return f"{rel} is missing"
    for path in sorted((ckpt / under).rglob("*") if under else ckpt.rglob("*")):
        if path.is_file():
            problem = _legacy_problem(path, path.relative_to(ckpt).as_posix())
            if problem:
                return problem
    return None


def newest_intact(run_dir: str | Path) -> tuple[Path | None, list[tuple[Path, str]]]:
    """The newest intact checkpoint of a run and the newer ones found damaged (with the reason)."""
    root = Path(run_dir) / CHECKPOINTS
    candidates = sorted((p for p in root.glob("[0-9]" * 6) if p.is_dir()), reverse=True)
    damaged = []
    for ckpt in candidates:
        problem = checkpoint_problem(ckpt)
        if problem is None:
            return ckpt, damaged
        damaged.append((ckpt, problem))
    return None, damaged


def set_aside(ckpt: Path) -> Path:
    """Rename a damaged checkpoint to ``<step>.damaged`` (kept for inspection, never loaded again)."""
    target = ckpt.with_name(ckpt.name + ".damaged")
    k = 1
    while target.exists():
        target = ckpt.with_name(f"{ckpt.name}.damaged{k}")
        k += 1
    ckpt.rename(target)
    return target


def pretrained_fingerprint(pretrained: Path) -> str:
    """sha256 over the files of a ``pretrained`` folder: what an evaluation's results belong to.

    Verifies them against the checkpoint's manifest when there is one (a damaged checkpoint is an
    error naming the file, never evaluated).
    """
    pretrained = Path(pretrained)
    if pretrained.name == PRETRAINED and (pretrained.parent / MANIFEST).is_file():
        problem = checkpoint_problem(pretrained.parent, under=PRETRAINED)
        if problem:
            raise CheckpointError(f"{pretrained.parent}: {problem}")
    digest = hashlib.sha256()
    for path in sorted(p for p in pretrained.iterdir() if p.is_file()):
        digest.update(f"{path.name}:{sha256_file(path)}\n".encode())
    return digest.hexdigest()


def _tensor_bytes(obj: Any) -> int:
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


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
    """Write checkpoint ``step`` atomically and point ``last`` at it (call on rank 0 only).

    A full disk raises :class:`~dspv2.safe_io.DiskFullError` naming the checkpoint before anything
    is replaced: the partial temporary folder is removed and the previous checkpoints stay intact.
    """
    final = checkpoint_dir(run_dir, step)
    tmp = final.with_name(f".tmp-{final.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    optimizer_state = optimizer.state_dict()
    ema_state = ema.state_dict() if ema is not None else None
    need = 2 * _tensor_bytes(policy.state_dict()) + _tensor_bytes(optimizer_state) + _tensor_bytes(ema_state)
    ensure_free_space(final, need)
    try:
        (tmp / TRAINING_STATE).mkdir(parents=True)
        export_policy.save_pretrained(tmp / PRETRAINED)
        state_dir = tmp / TRAINING_STATE
        save_model(policy, str(state_dir / "model.safetensors"))
        torch.save(optimizer_state, state_dir / "optimizer.pt")
        torch.save(scheduler.state_dict(), state_dir / "scheduler.pt")
        if ema_state is not None:
            torch.save(ema_state, state_dir / "ema.pt")
        for rank, rs in enumerate(rng_states):
            torch.save(rs, state_dir / f"rng_rank{rank}.pt")
        (state_dir / "state.json").write_text(
            json.dumps({"step": step, "world_size": len(rng_states), **(extra or {})})
        )
        write_manifest(tmp)
    except (OSError, RuntimeError) as err:
        full = is_disk_full(err) or shutil.disk_usage(tmp.parent).free < need
        shutil.rmtree(tmp, ignore_errors=True)
        if full:
            raise disk_full(final, err) from None
        raise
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
    info = {"step": checkpoint_step(ckpt), **json.loads((state_dir / "state.json").read_text())}
    current = state_dir / "model.safetensors"
    try:
        load_model(policy, str(current), strict=True)
        current = state_dir / "optimizer.pt"
        optimizer.load_state_dict(torch.load(current, map_location="cpu", weights_only=True))
        current = state_dir / "scheduler.pt"
        scheduler.load_state_dict(torch.load(current, weights_only=True))
        if ema is not None:
            current = state_dir / "ema.pt"
            if not current.is_file():
                raise FileNotFoundError(f"{ckpt}: run has EMA enabled but the checkpoint has no ema.pt")
            ema.load_state_dict(torch.load(current, map_location="cpu", weights_only=True))
        current = state_dir / f"rng_rank{rank}.pt"
        if not current.is_file():
            raise FileNotFoundError(f"{ckpt}: no {current.name}; resuming without it would not be exact")
        set_rng_state(torch.load(current, weights_only=False))
    except FileNotFoundError:
        raise
    except Exception as err:  # torch/safetensors raise many types for a damaged file
        raise CheckpointError(f"{current}: cannot be loaded ({type(err).__name__}: {err})") from None
    return info
