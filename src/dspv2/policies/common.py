"""Small helpers shared by the baseline policies (input checks that name the key and the shape)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch


def check_input(
    policy: str, key: str, x: Any, dims: Sequence[tuple[str, int | None]], dtypes: str = ""
) -> None:
    """Raise ValueError unless ``x`` is a tensor of shape ``dims`` ((name, size); None = any size).

    The message reads e.g. ``dp: batch['images'] must be (B=2, To=2, V=4, 3, H=180, W=320), got (2, 4, ...)``.
    """
    want = ", ".join(
        name if size is None else (f"{name}={size}" if name else str(size)) for name, size in dims
    )
    ok = isinstance(x, torch.Tensor) and x.ndim == len(dims)
    if ok:
        ok = all(size is None or x.shape[i] == size for i, (_, size) in enumerate(dims))
    if not ok:
        got = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
        raise ValueError(f"{policy}: batch['{key}'] must be ({want}){dtypes}, got {got}")
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise ValueError(f"{policy}: batch['{key}'] contains NaN/inf")


def obs_dims(batch: int, n_obs_steps: int) -> list[tuple[str, int | None]]:
    """Leading dims of an observation tensor: (B,) for To = 1, (B, To) otherwise."""
    return [("B", batch)] if n_obs_steps == 1 else [("B", batch), ("To", n_obs_steps)]
