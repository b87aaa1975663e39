"""Q-former that aligns the sparse 3D voxel tokens with the multi-view 2D patch features (paper eq. 1-2).

    Q   = Q_learn + Pos_P                                   (one learned query per voxel slot)
    F_V = QFormer(Q; keys = values = F_I + Pos_I) + F_P

Each layer is [query self-attention, cross-attention to the image tokens, FFN] (post-norm by default,
with an input LayerNorm + dropout on Q as BERT's embedding layer does). Differences from the authors:

- Query self-attention is **bidirectional with the voxel padding mask** as key padding mask. The
  authors used a causal BERT decoder, which only hid padded slots because they happen to come last.
- No extra learned absolute position ids on the queries: the voxel order is arbitrary, so slot ids
  carry no meaning beyond what Q_learn already gives each slot.
- Outputs at padded slots are set to zero, so nothing downstream can pick up values that were computed
  from padding. Inference skips the slots that are padding in every sample (:func:`valid_prefix`):
  the same outputs, for the work of the tokens there are (a scene rarely fills all 300).
- Q_learn is initialised N(0, query_init_std²) with std 1 as the authors: the same scale as the
  sine-cosine Pos_P (RMS ≈ 0.7), so neither term drowns the other in the input LayerNorm.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dspv2.models.transformer import (
    DecoderLayer,
    TransformerStackConfig,
    check_padding_mask,
    check_tokens,
    init_weights,
    valid_prefix,
)


@dataclass
class QFormerConfig(TransformerStackConfig):
    """Paper: 2 layers, 8 heads, FFN 4·D, dropout 0.1, 300 queries (= the sparse encoder's max_tokens)."""

    num_layers: int = 2
    num_queries: int = 300
    query_init_std: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {self.num_layers}")
        if self.num_queries < 1:
            raise ValueError(f"num_queries must be >= 1, got {self.num_queries}")
        if not self.query_init_std >= 0:
            raise ValueError(f"query_init_std must be >= 0, got {self.query_init_std}")


class QFormer(nn.Module):
    """Voxel tokens/positions (B, N, D) + image features/positions (·, M, D) → fused tokens F_V (B, N, D)."""

    def __init__(self, dim_model: int, cfg: QFormerConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or QFormerConfig()
        cfg.check_dim(dim_model)
        self.cfg = cfg
        self.dim_model = dim_model
        self.queries = nn.Parameter(torch.empty(1, cfg.num_queries, dim_model))
        self.input_norm = nn.Identity() if cfg.norm_first else nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps)
        self.input_dropout = nn.Dropout(cfg.dropout)
        ffn = cfg.ffn_dim(dim_model)
        self.layers = nn.ModuleList(
            DecoderLayer(
                dim_model, cfg.num_heads, ffn, cfg.dropout, cfg.activation, cfg.norm_first, cfg.layer_norm_eps
            )
            for _ in range(cfg.num_layers)
        )
        self.final_norm = nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps) if cfg.norm_first else nn.Identity()
        init_weights(self)
        nn.init.normal_(self.queries, std=cfg.query_init_std)

    def forward(
        self,
        voxel_tokens: Tensor,
        voxel_pos: Tensor,
        voxel_padding_mask: Tensor | None,
        image_features: Tensor,
        image_pos: Tensor | None = None,
    ) -> Tensor:
        """voxel_tokens F_P, voxel_pos Pos_P (B, N, D); voxel_padding_mask (B, N) True = pad;
        image_features F_I (B, M, D); image_pos Pos_I (1 or B, M, D) → F_V (B, N, D), zero at padding."""
        B, N = voxel_tokens.shape[:2]
        D = self.dim_model
        check_tokens("voxel_tokens", voxel_tokens, D, length=self.cfg.num_queries)
        check_tokens("voxel_pos", voxel_pos, D, batch=B, length=N)
        check_padding_mask("voxel_padding_mask", voxel_padding_mask, B, N)
        check_tokens("image_features", image_features, D, batch=B)
        memory = image_features
        if image_pos is not None:
            if (
                image_pos.dim() != 3
                or image_pos.shape[0] not in (1, B)
                or image_pos.shape[1:] != memory.shape[1:]
            ):
                raise ValueError(
                    f"image_pos: expected shape (1 or {B}, {memory.shape[1]}, {D}), "
                    f"got {tuple(image_pos.shape)}"
                )
            memory = memory + image_pos  # keys and values are both F_I + Pos_I (paper eq. 2)

        n = valid_prefix(voxel_padding_mask, N)
        mask = None if voxel_padding_mask is None else voxel_padding_mask[:, :n]
        q = self.input_dropout(self.input_norm(self.queries[:, :n] + voxel_pos[:, :n]))  # Q = Q_learn + Pos_P
        for layer in self.layers:
            q = layer(q, memory, tgt_padding_mask=mask)
        fused = self.final_norm(q) + voxel_tokens[:, :n]  # F_V = QFormer(Q) + F_P
        if mask is not None:
            fused = fused.masked_fill(mask[..., None], 0.0)
        if n < N:
            fused = torch.cat([fused, fused.new_zeros(B, N - n, D)], dim=1)
        return fused


@contextmanager
def capture_cross_attention(qformer: QFormer) -> Iterator[list[Tensor]]:
    """Record the Q-former's cross-attention weights while the context is open (viewer, analysis).

    Yields a list that receives, for every forward pass and layer, the weights (B, heads, N voxel
    queries, M image tokens), each row summing to 1 (zero for the trailing slots that are padding in
    every sample, which inference skips). They are recomputed in a forward hook from the
    inputs each cross-attention layer received, so the default forward pass (fused
    scaled-dot-product attention) is the same computation at the same speed with or without it.
    """
    weights: list[Tensor] = []

    def hook(module: nn.Module, args: tuple[Tensor, ...], output: Tensor) -> None:
        query, key = args[0], args[1]
        mask = args[3] if len(args) > 3 else None
        heads = module.num_heads
        B, Lq, D = query.shape
        q = module.q_proj(query).view(B, Lq, heads, D // heads).transpose(1, 2)
        k = module.k_proj(key).view(B, key.shape[1], heads, D // heads).transpose(1, 2)
        logits = (q @ k.transpose(-1, -2)) / math.sqrt(D // heads)
        if mask is not None:
            logits = logits.masked_fill(mask[:, None, None, :], float("-inf"))
        w = logits.softmax(-1).detach()
        skipped = qformer.cfg.num_queries - Lq  # trailing all-padding slots that inference skips
        weights.append(torch.cat([w, w.new_zeros(B, heads, skipped, w.shape[-1])], 2) if skipped > 0 else w)

    handles = [layer.cross_attn.register_forward_hook(hook) for layer in qformer.layers]
    try:
        yield weights
    finally:
        for handle in handles:
            handle.remove()
