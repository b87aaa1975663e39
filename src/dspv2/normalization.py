"""Per-dimension normalization statistics and the torch module that applies them.

The DSPv2 authors map each state/action dimension with its 5th-95th percentile bounds to [0, 1]
(no clipping). Diffusion heads prefer [-1, 1]. Statistics are computed by a tool from the same
transformed data the loader produces (chassis entries as body-frame deltas), saved as JSON next
to the weights, and carried inside the policy so that a checkpoint can never be used with the
wrong statistics.

A floor on the range (default 1e-3 in robot units) keeps near-constant dimensions (e.g. torso y)
from amplifying noise by 1e5 as the authors' hand-edited bounds do.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

NormMode = Literal["min_max_01", "min_max_11", "identity"]


@dataclass
class FeatureStats:
    """Statistics of one feature (e.g. ``state`` or ``action``), each a list of length D."""

    low: list[float]
    high: list[float]
    mean: list[float] = field(default_factory=list)
    std: list[float] = field(default_factory=list)
    min: list[float] = field(default_factory=list)
    max: list[float] = field(default_factory=list)
    count: int = 0

    def __post_init__(self) -> None:
        dim = len(self.low)
        for name in ("high", "mean", "std", "min", "max"):
            values = getattr(self, name)
            if values and len(values) != dim:
                raise ValueError(f"stats.{name}: length {len(values)} != len(low) {dim}")
        if not all(math.isfinite(v) for v in [*self.low, *self.high]):
            raise ValueError("stats: low/high contain NaN or inf")
        if any(h < lo for lo, h in zip(self.low, self.high)):
            raise ValueError("stats: some high < low")

    @property
    def dim(self) -> int:
        return len(self.low)


def compute_stats(
    values: np.ndarray, low_q: float = 5.0, high_q: float = 95.0, range_floor: float = 1e-3
) -> FeatureStats:
    """Percentile bounds of (N, D) data; ranges narrower than ``range_floor`` are widened symmetrically."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0:
        raise ValueError(f"compute_stats: expected (N, D) with N > 0, got {values.shape}")
    if not np.isfinite(values).all():
        rows = np.unique(np.argwhere(~np.isfinite(values))[:, 0])[:5].tolist()
        raise ValueError(f"compute_stats: non-finite values in rows {rows}")
    low = np.percentile(values, low_q, axis=0)
    high = np.percentile(values, high_q, axis=0)
    width = high - low
    pad = np.maximum(range_floor - width, 0.0) / 2
    return FeatureStats(
        low=(low - pad).tolist(),
        high=(high + pad).tolist(),
        mean=values.mean(0).tolist(),
        std=values.std(0).tolist(),
        min=values.min(0).tolist(),
        max=values.max(0).tolist(),
        count=int(values.shape[0]),
    )


def feature_stats(
    features: Any,
    states: np.ndarray,
    actions: np.ndarray,
    low_q: float = 5.0,
    high_q: float = 95.0,
    range_floor: float = 1e-3,
) -> NormalizationStats:
    """Statistics of a policy's state and action features from robot vectors (..., D).

    ``features`` is the policy's :class:`~dspv2.embodiment.FeatureLayout`: what the policy
    normalizes is ``features.encode(vector)`` (rotations in its representation), not the vector.
    """
    q = {"low_q": low_q, "high_q": high_q, "range_floor": range_floor}
    flat = [
        features.encode(np.asarray(v, np.float64).reshape(-1, np.shape(v)[-1])) for v in (states, actions)
    ]
    return NormalizationStats({"state": compute_stats(flat[0], **q), "action": compute_stats(flat[1], **q)})


@dataclass
class NormalizationStats:
    """Statistics for every normalized feature, keyed by batch key (``state``, ``action``)."""

    features: dict[str, FeatureStats]

    def save(self, path: str | Path) -> None:
        from dspv2.configs import to_dict

        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(to_dict(self), indent=1))
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> NormalizationStats:
        from dspv2.configs import ConfigError, from_dict

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"normalization statistics not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path}: not valid JSON: {err}") from err
        return from_dict(cls, data, where=str(path))

    @classmethod
    def identity(cls, dims: dict[str, int]) -> NormalizationStats:
        """Stats that map [0, 1] to itself: for tests and untrained models."""
        return cls({k: FeatureStats(low=[0.0] * d, high=[1.0] * d) for k, d in dims.items()})


class Normalizer(nn.Module):
    """Maps one feature to/from its normalized range. Stats are buffers, so they follow ``.to()``."""

    def __init__(self, stats: FeatureStats, mode: NormMode = "min_max_01", eps: float = 1e-8) -> None:
        super().__init__()
        if mode not in ("min_max_01", "min_max_11", "identity"):
            raise ValueError(f"normalization mode {mode!r} not in ['min_max_01', 'min_max_11', 'identity']")
        self.mode = mode
        low = torch.tensor(stats.low, dtype=torch.float32)
        high = torch.tensor(stats.high, dtype=torch.float32)
        self.register_buffer("low", low, persistent=False)
        self.register_buffer("scale", (high - low).clamp_min(eps), persistent=False)

    @property
    def dim(self) -> int:
        return int(self.low.numel())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "identity":
            return x
        if x.shape[-1] != self.dim:
            raise ValueError(f"normalizer: expected last dimension {self.dim}, got shape {tuple(x.shape)}")
        y = (x - self.low.to(x.dtype)) / self.scale.to(x.dtype)
        return y * 2 - 1 if self.mode == "min_max_11" else y

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        if self.mode == "identity":
            return y
        if y.shape[-1] != self.dim:
            raise ValueError(f"normalizer: expected last dimension {self.dim}, got shape {tuple(y.shape)}")
        if self.mode == "min_max_11":
            y = (y + 1) / 2
        return y * self.scale.to(y.dtype) + self.low.to(y.dtype)
