"""Dense Head: coarse-to-fine bidirectional action generation (Dense Policy, as used by DSPv2).

Algorithm (reference §6), for horizon T and P = ceil(log2 T) passes:

    h = start token (B, 1, D)                                   level 0
    for level n = 1 .. P:
        h = linear-upsample h along time to length 2^n          (F.interpolate, align_corners=False)
        h = Transformer([h + slot/level embeddings, cond + cond-slot embeddings])[:, :2^n]
    actions = Linear(D → action_dim)(h[:, :T])

The same transformer (bidirectional, no causal mask) refines every level.

**Which timestep a latent stands for.** Let Tmax = 2^P >= T and s_n = Tmax / 2^n. Latent j of level
n covers the time interval [j·s_n, (j+1)·s_n) of the (padded) horizon; we take its *left edge*
t = j·s_n as the timestep it represents. This is exactly the paper's keyframe set
A^n = {a_{t+i} : i mod (T / 2^n) = 0} when T is a power of two, and it agrees with linear upsampling
(align_corners=False): the even child 2j of latent j starts at the parent's value and keeps the
parent's timestep, the odd child 2j+1 is the new in-between keyframe. Timesteps >= T (T not a power
of two) exist as latents but are never supervised and are truncated at the end.

Differences from the authors' BERT-based head (each documented where it is implemented):

- Action slot embeddings are indexed by that timestep t (a table of Tmax entries), so a slot's
  position means the same time at every level; the authors' BERT used ids 0..2^n-1, whose meaning
  changed between levels.
- Condition tokens have their own learned slot embeddings (ids 0..K-1), so they do not shift between
  levels as the authors' BERT position ids did (they were numbered after the action tokens).
- Optional per-level embedding (``level_embedding``; off by default, as the authors).
- Start token: zeros (authors, default), a learned vector (``start_token="learned"``), or the last
  condition token (``start_token="state"``: DSPv2 puts the state token F_S there), so that every
  latent starts from the robot's current state instead of a constant and the passes refine it.
- Condition tokens may come with a padding mask (all-tokens readout).
- Loss: MSE on the final level (authors, default) or per-level keyframe supervision
  (``loss="per_level"``), both ignoring steps past the episode end (``action_is_pad``).
- Horizon 1 is rejected: it would run zero passes and the action would ignore the observation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dspv2.models.transformer import (
    EncoderLayer,
    TransformerStackConfig,
    check_padding_mask,
    check_tokens,
    init_weights,
)

StartToken = Literal["zeros", "learned", "state"]
HeadLoss = Literal["final", "per_level"]


@dataclass
class DenseHeadConfig(TransformerStackConfig):
    """Paper/authors: 4 layers, D, 8 heads, FFN 4·D, dropout 0.1, GELU, post-norm, final-level MSE."""

    num_layers: int = 4
    start_token: StartToken = "zeros"
    level_embedding: bool = False
    loss: HeadLoss = "final"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {self.num_layers}")
        if self.start_token not in ("zeros", "learned", "state"):
            raise ValueError(f"start_token must be 'zeros', 'learned' or 'state', got {self.start_token!r}")
        if self.loss not in ("final", "per_level"):
            raise ValueError(f"loss must be 'final' or 'per_level', got {self.loss!r}")


def num_passes(horizon: int) -> int:
    """ceil(log2 T): the number of upsample+refine passes needed to reach length >= T."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    return (horizon - 1).bit_length()


def level_timesteps(horizon: int, level: int) -> list[int]:
    """Timestep represented by each latent of ``level`` (length 2^level): j · 2^(P - level), j < 2^level."""
    P = num_passes(horizon)
    if not 0 <= level <= P:
        raise ValueError(f"level must be in [0, {P}] for horizon {horizon}, got {level}")
    stride = 2 ** (P - level)
    return [j * stride for j in range(2**level)]


def keyframe_indices(horizon: int, level: int) -> list[int]:
    """The supervised timesteps of ``level``: the paper's A^n (those < T). Latent j ↔ the j-th entry."""
    return [t for t in level_timesteps(horizon, level) if t < horizon]


def masked_mse(pred: Tensor, target: Tensor, valid: Tensor | None, weights: Tensor | None = None) -> Tensor:
    """Mean squared error over the valid steps: pred/target (B, n, A), valid (B, n) bool (None = all).

    Averaged per sample first, then over the batch, so every sample weighs the same however many of
    its steps are padding; that also makes the loss of a batch split across DDP ranks equal the
    mean of the ranks' losses (and the averaged gradients equal the single-process gradients).
    ``weights`` (A,) scales each action entry's squared error before the mean over entries.
    """
    sq = (pred - target).pow(2)
    err = (sq if weights is None else sq * weights).mean(dim=-1)  # (B, n)
    if valid is None:
        return err.mean()
    w = valid.to(err.dtype)
    per_sample = (err * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)
    return per_sample.mean()


class DenseHead(nn.Module):
    """Condition tokens (B, K, D) [+ padding mask (B, K)] → actions (B, T, action_dim)."""

    num_passes = staticmethod(num_passes)  # DenseHead.num_passes(T) == ceil(log2 T)

    def __init__(
        self,
        dim_model: int,
        action_dim: int,
        horizon: int,
        num_condition_tokens: int,
        cfg: DenseHeadConfig | None = None,
        loss_weights: Sequence[float] | None = None,
    ) -> None:
        """``loss_weights`` (action_dim,): per-entry weights of the training MSE (None: all 1)."""
        super().__init__()
        cfg = cfg or DenseHeadConfig()
        cfg.check_dim(dim_model)
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        if horizon < 2:
            raise ValueError(
                f"horizon must be >= 2, got {horizon}: with T=1 the head runs ceil(log2 1) = 0 passes and "
                "its output would not depend on the observation"
            )
        if num_condition_tokens < 1:
            raise ValueError(f"num_condition_tokens must be >= 1, got {num_condition_tokens}")
        self.cfg = cfg
        self.dim_model = dim_model
        self.action_dim = action_dim
        self.horizon = horizon
        self.num_condition_tokens = num_condition_tokens
        if loss_weights is not None:
            w = torch.as_tensor(loss_weights, dtype=torch.float32)
            if tuple(w.shape) != (action_dim,) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
                raise ValueError(
                    f"loss_weights: expected {action_dim} finite values >= 0, got {list(loss_weights)}"
                )
            self.register_buffer("loss_weights", w, persistent=False)  # rebuilt from the config
        else:
            self.register_buffer("loss_weights", None, persistent=False)
        self.passes = num_passes(horizon)
        self.max_len = 2**self.passes  # Tmax >= T
        self.last_num_passes = 0  # passes run by the latest forward (for tests and logging)

        if cfg.start_token == "learned":
            self.start = nn.Parameter(torch.zeros(1, 1, dim_model))
        else:
            self.register_buffer("start", torch.zeros(1, 1, dim_model), persistent=False)
        self.action_pos = nn.Embedding(self.max_len, dim_model)  # indexed by timestep
        self.cond_pos = nn.Embedding(num_condition_tokens, dim_model)
        self.level_embed = nn.Embedding(self.passes + 1, dim_model) if cfg.level_embedding else None
        self.input_norm = nn.Identity() if cfg.norm_first else nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps)
        self.input_dropout = nn.Dropout(cfg.dropout)
        ffn = cfg.ffn_dim(dim_model)
        self.layers = nn.ModuleList(
            EncoderLayer(
                dim_model, cfg.num_heads, ffn, cfg.dropout, cfg.activation, cfg.norm_first, cfg.layer_norm_eps
            )
            for _ in range(cfg.num_layers)
        )
        self.final_norm = nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps) if cfg.norm_first else nn.Identity()
        self.action_proj = nn.Linear(dim_model, action_dim)
        init_weights(self)

    def _refine(self, h: Tensor, level: int, cond: Tensor, key_padding_mask: Tensor | None) -> Tensor:
        """One pass of the shared transformer over [latents (B, L, D), conditions (B, K, D)] → (B, L, D)."""
        L = h.shape[1]
        stride = self.max_len // L
        t = torch.arange(L, device=h.device) * stride  # the timestep each latent stands for
        x_act = h + self.action_pos(t)
        if self.level_embed is not None:
            x_act = x_act + self.level_embed.weight[level]
        x_cond = cond + self.cond_pos.weight
        x = self.input_dropout(self.input_norm(torch.cat([x_act, x_cond], dim=1)))
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            # the condition tokens' outputs of the last layer are discarded: compute only the latents'
            x = layer(x, padding_mask=key_padding_mask, num_outputs=L if i == last else None)
        return self.final_norm(x)

    def decode_levels(self, cond: Tensor, cond_padding_mask: Tensor | None = None) -> list[Tensor]:
        """Latents after each pass: a list of P tensors, level n (1..P) of shape (B, 2^n, D)."""
        check_tokens("cond", cond, self.dim_model, length=self.num_condition_tokens)
        B, K = cond.shape[:2]
        check_padding_mask("cond_padding_mask", cond_padding_mask, B, K)
        key_padding_mask = None
        if cond_padding_mask is not None:
            action_keys = torch.zeros(B, self.max_len, dtype=torch.bool, device=cond.device)
        if self.cfg.start_token == "state":
            if cond_padding_mask is not None and bool(cond_padding_mask[:, -1].any()):
                raise ValueError(
                    "start_token='state' starts from the last condition token, which is padding here"
                )
            h = cond[:, -1:]
        else:
            h = self.start.to(cond.dtype).expand(B, 1, self.dim_model)
        levels = []
        self.last_num_passes = 0
        for level in range(1, self.passes + 1):
            L = 2 * h.shape[1]
            h = F.interpolate(h.transpose(1, 2), size=L, mode="linear", align_corners=False).transpose(1, 2)
            if cond_padding_mask is not None:
                key_padding_mask = torch.cat([action_keys[:, :L], cond_padding_mask], dim=1)
            h = self._refine(h, level, cond, key_padding_mask)
            levels.append(h)
            self.last_num_passes += 1
        return levels

    def forward(self, cond: Tensor, cond_padding_mask: Tensor | None = None) -> Tensor:
        """cond (B, K, D), cond_padding_mask (B, K) True = pad → normalized actions (B, T, action_dim)."""
        return self.action_proj(self.decode_levels(cond, cond_padding_mask)[-1][:, : self.horizon])

    def compute_loss(
        self,
        cond: Tensor,
        target: Tensor,
        action_is_pad: Tensor | None = None,
        cond_padding_mask: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """target (B, T, action_dim) normalized, action_is_pad (B, T) True = past the episode end.

        ``loss="final"``: MSE of the final level. ``loss="per_level"``: mean over levels 1..P of the MSE
        between each level's decoded latents and the ground truth at that level's keyframes
        (:func:`keyframe_indices`). Padded steps are ignored in both.
        """
        B = cond.shape[0]
        T, A = self.horizon, self.action_dim
        if tuple(target.shape) != (B, T, A):
            raise ValueError(f"target: expected shape ({B}, {T}, {A}), got {tuple(target.shape)}")
        if action_is_pad is not None and (
            action_is_pad.dtype != torch.bool or tuple(action_is_pad.shape) != (B, T)
        ):
            raise ValueError(
                f"action_is_pad: expected a bool tensor of shape ({B}, {T}), got "
                f"{action_is_pad.dtype} {tuple(action_is_pad.shape)}"
            )
        valid = None if action_is_pad is None else ~action_is_pad
        levels = self.decode_levels(cond, cond_padding_mask)
        final = masked_mse(self.action_proj(levels[-1][:, :T]), target, valid, self.loss_weights)
        metrics = {"mse_final": float(final.detach())}
        if self.cfg.loss == "final":
            return final, metrics
        per_level = []
        for level, h in enumerate(levels, start=1):
            idx = keyframe_indices(T, level)
            pred = self.action_proj(h[:, : len(idx)])  # latent j ↔ timestep idx[j]
            idx_t = torch.tensor(idx, device=target.device)
            lv = masked_mse(
                pred, target[:, idx_t], None if valid is None else valid[:, idx_t], self.loss_weights
            )
            metrics[f"mse_level{level}"] = float(lv.detach())
            per_level.append(lv)
        return torch.stack(per_level).mean(), metrics
