"""Small transformer blocks shared by the Q-former, the readout and the Dense Head.

Everything here is plain PyTorch on top of ``F.scaled_dot_product_attention``. Conventions:

- Tensors are batch-first: ``(B, L, D)``.
- ``padding_mask`` is a ``(B, L)`` bool tensor with **True = padding** (the key is ignored), the same
  convention as the sparse 3D encoder's output.
- A query whose keys are *all* padding would make softmax return NaN. :class:`MultiHeadAttention`
  guards this: such a row attends to nothing and its attention output is exactly zero, so the
  residual stream passes through unchanged. (The authors' code produced NaN for empty clouds.)
- Positional embeddings are added to queries and keys but not to values (DETR), which is why the
  layers take ``pos`` / ``query_pos`` / ``memory_pos`` separately from the tokens. Pass ``None``
  where positions are already part of the tokens (BERT-style, as in the Q-former and Dense Head).
- ``norm_first=False`` (default) is post-norm, as in BERT/DETR and the authors' code; every
  sub-block is ``x = norm(x + dropout(sublayer(x)))``. ``norm_first=True`` is pre-norm
  (``x = x + dropout(sublayer(norm(x)))``), which trains more stably for deep stacks; a pre-norm
  stack needs a final LayerNorm, which the modules using these layers add themselves.
- Without autograd (inference) the attention projections whose inputs are the same tensor run as one
  GEMM (q, k, v in the Dense Head and the Q-former's self-attention; q, k in the readout; k, v in
  the Q-former's cross-attention) from a cached stack of their weights, rebuilt when a weight
  changes; on the CPU every projection runs oneDNN's GEMM on a prepacked weight, with the FFN's
  activation fused into it (:mod:`dspv2.models.fast_linear`). Same products: outputs equal the
  training path's up to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dspv2.models.fast_linear import PackedLinear, fused_linear

Activation = Literal["gelu", "relu"]
ACTIVATIONS: tuple[str, ...] = ("gelu", "relu")


@dataclass
class TransformerStackConfig:
    """Settings common to every stack of transformer layers; the width D comes from the policy.

    ``dim_feedforward=None`` means 4·D (2048 at D=512, as in the paper).
    """

    num_layers: int = 2
    num_heads: int = 8
    dim_feedforward: int | None = None
    dropout: float = 0.1
    activation: Activation = "gelu"
    norm_first: bool = False
    layer_norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        if self.num_layers < 0:
            raise ValueError(f"num_layers must be >= 0, got {self.num_layers}")
        if self.num_heads < 1:
            raise ValueError(f"num_heads must be >= 1, got {self.num_heads}")
        if self.dim_feedforward is not None and self.dim_feedforward < 1:
            raise ValueError(
                f"dim_feedforward must be >= 1 or None (= 4 * dim_model), got {self.dim_feedforward}"
            )
        check_probability("dropout", self.dropout)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(ACTIVATIONS)}, got {self.activation!r}")
        if not self.layer_norm_eps > 0:
            raise ValueError(f"layer_norm_eps must be > 0, got {self.layer_norm_eps}")

    def check_dim(self, dim_model: int) -> None:
        """Reject a width that the heads do not divide (D is known only when the module is built)."""
        check_heads(dim_model, self.num_heads)

    def ffn_dim(self, dim_model: int) -> int:
        return self.dim_feedforward if self.dim_feedforward is not None else 4 * dim_model


def check_probability(name: str, value: float) -> None:
    """Dropout-like probabilities live in [0, 1)."""
    if not 0.0 <= value < 1.0:
        raise ValueError(f"{name} must be in [0, 1), got {value}")


def check_heads(dim_model: int, num_heads: int) -> None:
    if dim_model < 1:
        raise ValueError(f"dim_model must be >= 1, got {dim_model}")
    if num_heads < 1 or dim_model % num_heads != 0:
        raise ValueError(f"num_heads={num_heads} must divide dim_model={dim_model}")


def check_tokens(
    name: str, x: Tensor, dim_model: int, batch: int | None = None, length: int | None = None
) -> None:
    """Raise a ValueError naming the expected ``(B, L, D)`` shape when ``x`` does not match it."""
    expected = (
        f"({batch if batch is not None else 'B'}, {length if length is not None else 'L'}, {dim_model})"
    )
    if (
        x.dim() != 3
        or x.shape[-1] != dim_model
        or (batch is not None and x.shape[0] != batch)
        or (length is not None and x.shape[1] != length)
    ):
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(x.shape)}")


def check_padding_mask(name: str, mask: Tensor | None, batch: int, length: int) -> None:
    if mask is None:
        return
    if mask.dtype != torch.bool or tuple(mask.shape) != (batch, length):
        raise ValueError(
            f"{name}: expected a bool tensor of shape ({batch}, {length}) with True = padding, "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )


def valid_prefix(padding_mask: Tensor | None, length: int) -> int:
    """Slots ``[0, n)`` hold every token of every sample; the rest is padding in all of them.

    Inference drops those all-padding slots before the attention layers: as keys they were masked
    out, and their own outputs are discarded (zeroed), so the result does not change. Padding
    comes last in the sparse encoder's output, which makes n the number of tokens of the fullest
    sample (at least 1, so an all-empty batch still has a row).
    """
    if padding_mask is None or torch.is_grad_enabled():
        return length
    used = (~padding_mask).any(0).nonzero()
    return max(1, int(used.max()) + 1) if used.numel() else 1


def init_weights(
    module: nn.Module, scheme: Literal["normal", "xavier"] = "normal", std: float = 0.02
) -> None:
    """Initialise Linear/LayerNorm/Embedding in ``module``: N(0, std) (BERT/GPT) or Xavier-uniform (DETR)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            if scheme == "xavier":
                nn.init.xavier_uniform_(m.weight)
            else:
                nn.init.normal_(m.weight, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=std)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with a key padding mask; fully padded rows return zeros instead of NaN."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        check_heads(dim, num_heads)
        self.num_heads = num_heads
        self.dropout = dropout
        self.q_proj = PackedLinear(dim, dim)
        self.k_proj = PackedLinear(dim, dim)
        self.v_proj = PackedLinear(dim, dim)
        self.o_proj = PackedLinear(dim, dim)

    def forward(
        self, query: Tensor, key: Tensor, value: Tensor, key_padding_mask: Tensor | None = None
    ) -> Tensor:
        """query (B, Lq, D), key/value (B, Lk, D), key_padding_mask (B, Lk) True = ignore → (B, Lq, D)."""
        B, Lq, D = query.shape
        Lk = key.shape[1]
        H = self.num_heads
        q, k, v = self._project(query, key, value)
        q = q.view(B, Lq, H, D // H).transpose(1, 2)  # (B, H, Lq, Dh)
        k = k.view(B, Lk, H, D // H).transpose(1, 2)  # (B, H, Lk, Dh)
        v = v.view(B, Lk, H, D // H).transpose(1, 2)

        attn_mask = None
        empty = None
        if key_padding_mask is not None:
            empty = key_padding_mask.all(dim=1)  # (B,) rows with nothing to attend to
            # SDPA's bool mask is True = "may attend". Let empty rows attend to everything (finite
            # softmax), then zero their output below, so the padded values never leak through.
            attn_mask = (~key_padding_mask | empty[:, None])[:, None, None, :]  # (B, 1, 1, Lk)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        out = self.o_proj(out.transpose(1, 2).reshape(B, Lq, D))
        if empty is not None:
            out = out.masked_fill(empty[:, None, None], 0.0)
        return out

    def _project(self, query: Tensor, key: Tensor, value: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """q, k, v projections; one GEMM for the inputs that are the same tensor (inference)."""
        if not torch.is_grad_enabled():
            if query is key and key is value:
                qkv = fused_linear(self, "qkv", (self.q_proj, self.k_proj, self.v_proj), query)
                q, k, v = qkv.chunk(3, -1)
                return q, k, v
            if query is key:
                q, k = fused_linear(self, "qk", (self.q_proj, self.k_proj), query).chunk(2, -1)
                return q, k, self.v_proj(value)
            if key is value:
                k, v = fused_linear(self, "kv", (self.k_proj, self.v_proj), key).chunk(2, -1)
                return self.q_proj(query), k, v
        return self.q_proj(query), self.k_proj(key), self.v_proj(value)


class FeedForward(nn.Module):
    """Position-wise MLP: Linear(D → F), activation, dropout, Linear(F → D)."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0, activation: Activation = "gelu") -> None:
        super().__init__()
        self.activation = activation
        self.fc1 = PackedLinear(dim, hidden)
        self.act = nn.GELU() if activation == "gelu" else nn.ReLU()
        self.dropout = nn.Dropout(dropout)
        self.fc2 = PackedLinear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        if not torch.is_grad_enabled() and not (self.training and self.dropout.p > 0):
            return self.fc2(fused_linear(self, "fc1", (self.fc1,), x, self.activation))
        return self.fc2(self.dropout(self.act(self.fc1(x))))


def _with_pos(x: Tensor, pos: Tensor | None) -> Tensor:
    return x if pos is None else x + pos


class EncoderLayer(nn.Module):
    """Self-attention + FFN. Queries/keys get ``pos`` added, values do not (DETR)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        dim_feedforward: int,
        dropout: float = 0.1,
        activation: Activation = "gelu",
        norm_first: bool = False,
        layer_norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.ffn = FeedForward(dim, dim_feedforward, dropout, activation)
        self.norm1 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.norm2 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        padding_mask: Tensor | None = None,
        num_outputs: int | None = None,
    ) -> Tensor:
        """x (B, L, D), pos (B or 1, L, D) or None, padding_mask (B, L) True = pad → (B, L, D).

        ``num_outputs=n`` computes only the first n tokens' outputs → (B, n, D): every token is still
        a key and a value, but the other rows' queries, output projection and FFN are skipped (the
        same numbers for those n rows; for a last layer whose other outputs are discarded).
        """
        n = x.shape[1] if num_outputs is None else num_outputs
        if self.norm_first:
            h = self.norm1(x)
            qk = _with_pos(h, pos)
            q = qk if n == x.shape[1] else qk[:, :n]
            x = x[:, :n] + self.dropout1(self.self_attn(q, qk, h, padding_mask))
            x = x + self.dropout2(self.ffn(self.norm2(x)))
        else:
            qk = _with_pos(x, pos)
            q = qk if n == x.shape[1] else qk[:, :n]
            x = self.norm1(x[:, :n] + self.dropout1(self.self_attn(q, qk, x, padding_mask)))
            x = self.norm2(x + self.dropout2(self.ffn(x)))
        return x


class DecoderLayer(nn.Module):
    """Self-attention over the targets, cross-attention to a memory, FFN.

    Cross-attention queries are ``tgt + query_pos``, keys ``memory + memory_pos``, values ``memory``.
    The Q-former passes ``memory = F_I + Pos_I`` with ``memory_pos=None``, so the image positions
    enter both keys and values as in the paper's eq. (2).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        dim_feedforward: int,
        dropout: float = 0.1,
        activation: Activation = "gelu",
        norm_first: bool = False,
        layer_norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.cross_attn = MultiHeadAttention(dim, num_heads, dropout)
        self.ffn = FeedForward(dim, dim_feedforward, dropout, activation)
        self.norm1 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.norm2 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.norm3 = nn.LayerNorm(dim, eps=layer_norm_eps)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(
        self,
        tgt: Tensor,
        memory: Tensor,
        query_pos: Tensor | None = None,
        memory_pos: Tensor | None = None,
        tgt_padding_mask: Tensor | None = None,
        memory_padding_mask: Tensor | None = None,
    ) -> Tensor:
        """tgt (B, Lq, D), memory (B or 1, Lk, D), masks (B, Lq) / (B, Lk) True = pad → (B, Lq, D)."""
        if memory.shape[0] != tgt.shape[0]:
            memory = memory.expand(tgt.shape[0], -1, -1)
        if memory_pos is not None and memory_pos.shape[0] != tgt.shape[0]:
            memory_pos = memory_pos.expand(tgt.shape[0], -1, -1)
        k_mem = _with_pos(memory, memory_pos)
        if self.norm_first:
            h = self.norm1(tgt)
            q = _with_pos(h, query_pos)
            tgt = tgt + self.dropout1(self.self_attn(q, q, h, tgt_padding_mask))
            h = self.norm2(tgt)
            tgt = tgt + self.dropout2(
                self.cross_attn(_with_pos(h, query_pos), k_mem, memory, memory_padding_mask)
            )
            tgt = tgt + self.dropout3(self.ffn(self.norm3(tgt)))
        else:
            q = _with_pos(tgt, query_pos)
            tgt = self.norm1(tgt + self.dropout1(self.self_attn(q, q, tgt, tgt_padding_mask)))
            q = _with_pos(tgt, query_pos)
            tgt = self.norm2(tgt + self.dropout2(self.cross_attn(q, k_mem, memory, memory_padding_mask)))
            tgt = self.norm3(tgt + self.dropout3(self.ffn(tgt)))
        return tgt
