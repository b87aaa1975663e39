"""Observation readout: turns the fused voxel tokens F_V into the Dense Head's condition tokens.

The paper does not describe this stage; the authors' code (reference §4.1) uses a DETR-style
transformer (4 encoder layers, 1 decoder layer, one learned readout query) that compresses the whole
observation into one D-dim vector. :class:`DETRReadout` reimplements that and is the default.
:class:`AllTokensReadout` is the alternative that keeps every fused token (plus its padding mask),
so the head can attend to all of them.

Both return ``(cond_tokens (B, K, D), cond_padding_mask (B, K) or None)``. At inference both skip
the slots that are padding in every sample (:func:`~dspv2.models.transformer.valid_prefix`): masked
keys and discarded outputs, so the same result for the work of the tokens there are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from dspv2.models.transformer import (
    DecoderLayer,
    EncoderLayer,
    TransformerStackConfig,
    check_padding_mask,
    check_tokens,
    init_weights,
    valid_prefix,
)

ReadoutMode = Literal["detr", "all_tokens"]
READOUT_MODES: tuple[str, ...] = ("detr", "all_tokens")


@dataclass
class ReadoutConfig(TransformerStackConfig):
    """Authors: d=D, 8 heads, FFN 4·D, dropout 0.1, ReLU, post-norm, 4 encoder + 1 decoder layers, 1 query.

    ``num_layers`` is the number of encoder layers (0 allowed for ``all_tokens``: pass-through).
    ``all_tokens_add_pos`` adds Pos_P to the tokens ``all_tokens`` returns, since the head has no other
    way to know where a voxel token is.
    """

    mode: ReadoutMode = "detr"
    num_layers: int = 4
    num_decoder_layers: int = 1
    num_readout_queries: int = 1
    activation: Literal["gelu", "relu"] = "relu"
    all_tokens_add_pos: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode not in READOUT_MODES:
            raise ValueError(f"mode must be one of {list(READOUT_MODES)}, got {self.mode!r}")
        if self.num_decoder_layers < 1:
            raise ValueError(f"num_decoder_layers must be >= 1, got {self.num_decoder_layers}")
        if self.num_readout_queries < 1:
            raise ValueError(f"num_readout_queries must be >= 1, got {self.num_readout_queries}")

    def num_condition_tokens(self, num_voxel_tokens: int) -> int:
        """K, the number of tokens the readout hands to the head."""
        return self.num_readout_queries if self.mode == "detr" else num_voxel_tokens


def _check_inputs(tokens: Tensor, pos: Tensor, padding_mask: Tensor | None, dim_model: int) -> None:
    check_tokens("tokens", tokens, dim_model)
    B, N = tokens.shape[:2]
    check_tokens("pos", pos, dim_model, batch=B, length=N)
    check_padding_mask("padding_mask", padding_mask, B, N)


def _trim(tokens: Tensor, pos: Tensor, padding_mask: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None]:
    """Drop the trailing slots that are padding in every sample (inference only)."""
    n = valid_prefix(padding_mask, tokens.shape[1])
    if n == tokens.shape[1]:
        return tokens, pos, padding_mask
    return tokens[:, :n], pos[:, :n], padding_mask[:, :n]  # type: ignore[index]


class _Encoder(nn.Module):
    """A stack of EncoderLayers (queries/keys = token + pos, values = token), final norm if pre-norm."""

    def __init__(self, dim_model: int, cfg: ReadoutConfig) -> None:
        super().__init__()
        ffn = cfg.ffn_dim(dim_model)
        self.layers = nn.ModuleList(
            EncoderLayer(
                dim_model, cfg.num_heads, ffn, cfg.dropout, cfg.activation, cfg.norm_first, cfg.layer_norm_eps
            )
            for _ in range(cfg.num_layers)
        )
        use_norm = cfg.norm_first and cfg.num_layers > 0
        self.norm = nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps) if use_norm else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor, padding_mask: Tensor | None) -> Tensor:
        for layer in self.layers:
            x = layer(x, pos, padding_mask)
        return self.norm(x)


class DETRReadout(nn.Module):
    """F_V (B, N, D), Pos_P (B, N, D), padding (B, N) → (readout (B, K, D), None); K = num_readout_queries.

    Encoder over the voxel tokens, then a decoder whose target starts at zero and whose query position
    is a learned embedding; the decoder cross-attends to the memory (keys = memory + Pos_P, values =
    memory). A final LayerNorm follows the decoder. A sample with no voxels at all gets a finite,
    learned output (its cross-attention contributes zero).
    """

    def __init__(self, dim_model: int, cfg: ReadoutConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ReadoutConfig()
        cfg.check_dim(dim_model)
        self.cfg = cfg
        self.dim_model = dim_model
        self.encoder = _Encoder(dim_model, cfg)
        ffn = cfg.ffn_dim(dim_model)
        self.query_embed = nn.Embedding(cfg.num_readout_queries, dim_model)
        self.decoder_layers = nn.ModuleList(
            DecoderLayer(
                dim_model, cfg.num_heads, ffn, cfg.dropout, cfg.activation, cfg.norm_first, cfg.layer_norm_eps
            )
            for _ in range(cfg.num_decoder_layers)
        )
        self.decoder_norm = nn.LayerNorm(dim_model, eps=cfg.layer_norm_eps)
        init_weights(self, scheme="xavier")  # as DETR / the authors
        nn.init.normal_(self.query_embed.weight)  # nn.Embedding's default N(0, 1), as DETR

    def forward(self, tokens: Tensor, pos: Tensor, padding_mask: Tensor | None) -> tuple[Tensor, None]:
        _check_inputs(tokens, pos, padding_mask, self.dim_model)
        B = tokens.shape[0]
        tokens, pos, padding_mask = _trim(tokens, pos, padding_mask)
        memory = self.encoder(tokens, pos, padding_mask)
        query_pos = self.query_embed.weight[None].expand(B, -1, -1)  # (B, K, D)
        tgt = torch.zeros_like(query_pos)
        for layer in self.decoder_layers:
            tgt = layer(tgt, memory, query_pos=query_pos, memory_pos=pos, memory_padding_mask=padding_mask)
        return self.decoder_norm(tgt), None


class AllTokensReadout(nn.Module):
    """F_V (B, N, D), Pos_P, padding (B, N) → (all fused tokens (B, N, D), padding mask (B, N)).

    Optionally runs the encoder layers first (``num_layers``; 0 = pass-through). Padded slots are zero.
    """

    def __init__(self, dim_model: int, cfg: ReadoutConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ReadoutConfig(mode="all_tokens")
        cfg.check_dim(dim_model)
        self.cfg = cfg
        self.dim_model = dim_model
        self.encoder = _Encoder(dim_model, cfg)
        init_weights(self, scheme="xavier")

    def forward(
        self, tokens: Tensor, pos: Tensor, padding_mask: Tensor | None
    ) -> tuple[Tensor, Tensor | None]:
        _check_inputs(tokens, pos, padding_mask, self.dim_model)
        B, N, D = tokens.shape
        full_mask = padding_mask
        tokens, pos, padding_mask = _trim(tokens, pos, padding_mask)
        x = self.encoder(tokens, pos, padding_mask)
        if self.cfg.all_tokens_add_pos:
            x = x + pos
        if padding_mask is not None:
            x = x.masked_fill(padding_mask[..., None], 0.0)
        if x.shape[1] < N:
            x = torch.cat([x, x.new_zeros(B, N - x.shape[1], D)], dim=1)
        return x, full_mask


def build_readout(dim_model: int, cfg: ReadoutConfig | None = None) -> DETRReadout | AllTokensReadout:
    cfg = cfg or ReadoutConfig()
    return DETRReadout(dim_model, cfg) if cfg.mode == "detr" else AllTokensReadout(dim_model, cfg)
