"""Robot state → one condition token F_S, with training-time random masking of state entries.

Paper: the chassis is excluded from the state (the policy drops those entries before calling this
module) and the remaining entries are randomly masked with probability 0.3 during training, then
encoded with an MLP. Differences from the authors (reference §5):

- Masking happens **only in training mode** (the authors also masked at inference, a bug).
- A masked entry is replaced by a **learned value per entry** (initialised 0) instead of a literal 0,
  which in the authors' [0, 1] normalization meant "at the 5th percentile", not "unknown".
- ``hidden_dims=()`` (default) is a single Linear(S → D) as in the authors' code; give hidden sizes to
  get the MLP the paper describes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn


@dataclass
class StateEncoderConfig:
    """``mask_prob``: each entry masked independently in training (the paper's 30 %);
    ``dropout_prob``: in training, the whole state of a sample is masked with this probability, so
    that on those samples the policy must act from its cameras alone (proprioception is otherwise a
    shortcut: it predicts the next action well without saying *where* the objects are)."""

    mask_prob: float = 0.3
    dropout_prob: float = 0.0
    hidden_dims: tuple[int, ...] = ()
    activation: Literal["gelu", "relu"] = "gelu"

    def __post_init__(self) -> None:
        if not 0.0 <= self.mask_prob < 1.0:
            raise ValueError(f"mask_prob must be in [0, 1), got {self.mask_prob}")
        if not 0.0 <= self.dropout_prob < 1.0:
            raise ValueError(f"dropout_prob must be in [0, 1), got {self.dropout_prob}")
        self.hidden_dims = tuple(self.hidden_dims)
        if any(h < 1 for h in self.hidden_dims):
            raise ValueError(f"hidden_dims must all be >= 1, got {list(self.hidden_dims)}")
        if self.activation not in ("gelu", "relu"):
            raise ValueError(f"activation must be 'gelu' or 'relu', got {self.activation!r}")


class StateEncoder(nn.Module):
    """state (B, S) → F_S (B, 1, D): the normalized state features without the chassis, and with
    ``observation.odometry`` the base's pose since the episode start after them
    (``Policy.network_state``)."""

    def __init__(
        self,
        state_dim: int,
        dim_model: int,
        cfg: StateEncoderConfig | None = None,
        entry_names: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        cfg = cfg or StateEncoderConfig()
        if state_dim < 1:
            raise ValueError(f"state_dim must be >= 1, got {state_dim}")
        if entry_names is not None and len(entry_names) != state_dim:
            raise ValueError(f"entry_names: expected {state_dim} names, got {len(entry_names)}")
        self.cfg = cfg
        self.state_dim = state_dim
        self.entry_names = list(entry_names) if entry_names is not None else None
        # what a masked entry reads as; frozen when masking is off, so DDP sees no unused parameter
        masking = cfg.mask_prob > 0 or cfg.dropout_prob > 0
        self.mask_value = nn.Parameter(torch.zeros(state_dim), requires_grad=masking)
        layers: list[nn.Module] = []
        width = state_dim
        for hidden in cfg.hidden_dims:
            layers += [nn.Linear(width, hidden), nn.GELU() if cfg.activation == "gelu" else nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, dim_model))
        self.mlp = nn.Sequential(*layers)

    def forward(self, state: Tensor, mask: Tensor | None = None) -> Tensor:
        """state (B, S); ``mask`` (B, S) bool True = replace by the learned value (overrides sampling).

        In training mode without ``mask``, each entry is masked independently with ``mask_prob`` and
        each sample's whole state with ``dropout_prob``.
        """
        if state.dim() != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state: expected shape (B, {self.state_dim}), got {tuple(state.shape)}")
        nan = torch.isnan(state).any(dim=0)
        if bool(nan.any()):
            bad = nan.nonzero().flatten().tolist()
            names = [self.entry_names[i] for i in bad] if self.entry_names else bad
            raise ValueError(f"state contains NaN in entries {names}")
        if mask is None and self.training and (self.cfg.mask_prob > 0 or self.cfg.dropout_prob > 0):
            mask = torch.rand_like(state, dtype=torch.float32) < self.cfg.mask_prob
            dropped = torch.rand(state.shape[0], 1, device=state.device) < self.cfg.dropout_prob
            mask = mask | dropped
        if mask is not None:
            if mask.shape != state.shape or mask.dtype != torch.bool:
                raise ValueError(
                    f"mask: expected a bool tensor of shape {tuple(state.shape)}, got {tuple(mask.shape)}"
                )
            state = torch.where(mask, self.mask_value.to(state.dtype).expand_as(state), state)
        return self.mlp(state)[:, None, :]
