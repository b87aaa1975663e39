"""The authors' Dense Head, Q-former and DETR readout, rebuilt from the reference notes for timing.

Not the authors' code (it is CC BY-NC-SA, and not used here): plain PyTorch written from the
structure the notes describe, so our modules can be timed beside theirs at equal width.

- BERT (:class:`Bert`), as the authors configured Hugging Face's ``BertModel`` (post-norm, GELU, LayerNorm eps
  1e-12, learned absolute positions and token-type embeddings, an unused word-embedding table and
  the pooler, which ``BertModel`` computes on every call), with SDPA attention as ``BertModel`` uses
  by default. Parameter names follow ``BertModel``'s, so :func:`check_against_transformers` can load
  a ``transformers.BertModel`` state dict into it and compare outputs. ``transformers_bert=True``
  uses ``transformers.BertModel`` itself instead (what the authors' code instantiates; the library's
  per-call overhead, e.g. mask preparation, included).
- Dense Head: zeros (B, 1, D); repeat {linear upsample x2; BERT([latents, condition]); keep the
  latents} until length T; Linear(D -> action_dim). The condition is (readout, state token).
- Q-former: BERT with ``is_decoder`` (causal self-attention over the queries) and cross-attention to
  the image tokens; inputs_embeds = learned queries + Pos_P; keys/values F_I + Pos_I; + F_P after.
- DETR readout: DETR's post-norm encoder (4) / decoder (1) layers on ``nn.MultiheadAttention``
  (sequence-first, ``need_weights`` left at its default as DETR does), ReLU FFN, one learned query,
  final decoder LayerNorm.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ----------------------------------------------------------------------------- BERT


class BertEmbeddings(nn.Module):
    def __init__(self, d: int, vocab: int = 30522, max_pos: int = 512, eps: float = 1e-12, p: float = 0.1):
        super().__init__()
        self.word_embeddings = nn.Embedding(vocab, d)  # unused with inputs_embeds, as in the authors' model
        self.position_embeddings = nn.Embedding(max_pos, d)
        self.token_type_embeddings = nn.Embedding(2, d)
        self.LayerNorm = nn.LayerNorm(d, eps=eps)
        self.dropout = nn.Dropout(p)
        self.register_buffer("position_ids", torch.arange(max_pos)[None], persistent=False)

    def forward(self, inputs_embeds: Tensor) -> Tensor:
        L = inputs_embeds.shape[1]
        ids = self.position_ids[:, :L]
        x = inputs_embeds + self.token_type_embeddings(torch.zeros_like(ids)) + self.position_embeddings(ids)
        return self.dropout(self.LayerNorm(x))


class BertSelfAttention(nn.Module):
    def __init__(self, d: int, heads: int, p: float = 0.1):
        super().__init__()
        self.heads, self.p = heads, p
        self.query, self.key, self.value = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)

    def forward(self, x: Tensor, context: Tensor | None = None, causal: bool = False) -> Tensor:
        B, L, D = x.shape
        kv = x if context is None else context
        h = self.heads

        def split(t: Tensor) -> Tensor:
            return t.view(B, -1, h, D // h).transpose(1, 2)

        out = F.scaled_dot_product_attention(
            split(self.query(x)),
            split(self.key(kv)),
            split(self.value(kv)),
            dropout_p=self.p if self.training else 0.0,
            is_causal=causal and context is None and L > 1,
        )
        return out.transpose(1, 2).reshape(B, L, D)


class BertSelfOutput(nn.Module):
    def __init__(self, d_in: int, d: int, eps: float = 1e-12, p: float = 0.1):
        super().__init__()
        self.dense, self.LayerNorm, self.dropout = nn.Linear(d_in, d), nn.LayerNorm(d, eps=eps), nn.Dropout(p)

    def forward(self, x: Tensor, residual: Tensor) -> Tensor:
        return self.LayerNorm(self.dropout(self.dense(x)) + residual)


class BertAttention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.self, self.output = BertSelfAttention(d, heads), BertSelfOutput(d, d)

    def forward(self, x: Tensor, context: Tensor | None = None, causal: bool = False) -> Tensor:
        return self.output(self.self(x, context, causal), x)


class BertIntermediate(nn.Module):
    def __init__(self, d: int, ffn: int):
        super().__init__()
        self.dense = nn.Linear(d, ffn)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.dense(x))


class BertLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, cross: bool):
        super().__init__()
        self.attention = BertAttention(d, heads)
        self.crossattention = BertAttention(d, heads) if cross else None
        self.intermediate = BertIntermediate(d, ffn)
        self.output = BertSelfOutput(ffn, d)

    def forward(self, x: Tensor, context: Tensor | None, causal: bool) -> Tensor:
        x = self.attention(x, causal=causal)
        if self.crossattention is not None:
            x = self.crossattention(x, context)
        return self.output(self.intermediate(x), x)


class BertEncoder(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, layers: int, cross: bool):
        super().__init__()
        self.layer = nn.ModuleList(BertLayer(d, heads, ffn, cross) for _ in range(layers))


class BertPooler(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.dense = nn.Linear(d, d)

    def forward(self, x: Tensor) -> Tensor:
        return torch.tanh(self.dense(x[:, 0]))


class Bert(nn.Module):
    """``BertModel(inputs_embeds=..., encoder_hidden_states=...)`` -> (last_hidden_state, pooled)."""

    def __init__(self, d: int, layers: int, heads: int = 8, ffn: int | None = None, decoder: bool = False):
        super().__init__()
        self.decoder = decoder
        self.embeddings = BertEmbeddings(d)
        self.encoder = BertEncoder(d, heads, ffn or 4 * d, layers, cross=decoder)
        self.pooler = BertPooler(d)

    def forward(
        self, inputs_embeds: Tensor, encoder_hidden_states: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        x = self.embeddings(inputs_embeds)
        for layer in self.encoder.layer:
            x = layer(x, encoder_hidden_states, causal=self.decoder)
        return x, self.pooler(x)


class TransformersBert(nn.Module):
    """``transformers.BertModel`` itself, configured as the authors did, behind :class:`Bert`'s call."""

    def __init__(self, d: int, layers: int, heads: int = 8, ffn: int | None = None, decoder: bool = False):
        super().__init__()
        from transformers import BertConfig, BertModel

        cfg = BertConfig(
            hidden_size=d, num_hidden_layers=layers, num_attention_heads=heads,
            intermediate_size=ffn or 4 * d, is_decoder=decoder, add_cross_attention=decoder,
        )  # fmt: skip
        self.bert = BertModel(cfg)

    def forward(
        self, inputs_embeds: Tensor, encoder_hidden_states: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        out = self.bert(inputs_embeds=inputs_embeds, encoder_hidden_states=encoder_hidden_states)
        return out.last_hidden_state, out.pooler_output


def make_bert(d: int, layers: int, heads: int, decoder: bool, library: bool) -> nn.Module:
    return (TransformersBert if library else Bert)(d, layers, heads, decoder=decoder)


# ----------------------------------------------------------------------------- the three modules


class AuthorsDenseHead(nn.Module):
    """condition (B, K, D) -> actions (B, T, action_dim): shared 4-layer BERT, x2 linear upsampling."""

    def __init__(
        self, d: int = 512, action_dim: int = 33, horizon: int = 16, layers: int = 4, heads: int = 8,
        transformers_bert: bool = False,
    ):  # fmt: skip
        super().__init__()
        self.horizon = horizon
        # the authors' name for it; a plain (bidirectional) encoder
        self.cross_attention = make_bert(d, layers, heads, decoder=False, library=transformers_bert)
        self.upsample = nn.Upsample(scale_factor=2, mode="linear")
        self.action_projection = nn.Linear(d, action_dim)

    def forward(self, cond: Tensor) -> Tensor:
        h = cond.new_zeros(cond.shape[0], 1, cond.shape[2])
        while h.shape[1] < self.horizon:
            h = self.upsample(h.transpose(1, 2)).transpose(1, 2)
            L = h.shape[1]
            h = self.cross_attention(torch.cat([h, cond], 1))[0][:, :L]
        return self.action_projection(h[:, : self.horizon])


class AuthorsQFormer(nn.Module):
    """(F_P, Pos_P, F_I, Pos_I) -> F_V = BERT-decoder(Q_learn + Pos_P; F_I + Pos_I) + F_P."""

    def __init__(
        self,
        d: int = 512,
        queries: int = 300,
        layers: int = 2,
        heads: int = 8,
        transformers_bert: bool = False,
    ):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(1, queries, d))
        self.bert = make_bert(d, layers, heads, decoder=True, library=transformers_bert)

    def forward(
        self, voxel_tokens: Tensor, voxel_pos: Tensor, image_features: Tensor, image_pos: Tensor
    ) -> Tensor:
        q = self.queries.expand(voxel_tokens.shape[0], -1, -1) + voxel_pos
        return self.bert(q, image_features + image_pos)[0] + voxel_tokens


class DETREncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, p: float = 0.1):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout, self.dropout1, self.dropout2 = nn.Dropout(p), nn.Dropout(p), nn.Dropout(p)

    def forward(self, src: Tensor, mask: Tensor | None, pos: Tensor) -> Tensor:
        q = k = src + pos
        src = self.norm1(src + self.dropout1(self.self_attn(q, k, value=src, key_padding_mask=mask)[0]))
        return self.norm2(src + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(src))))))


class DETRDecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int, p: float = 0.1):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=p)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout = nn.Dropout(p)
        self.dropout1, self.dropout2, self.dropout3 = nn.Dropout(p), nn.Dropout(p), nn.Dropout(p)

    def forward(
        self, tgt: Tensor, memory: Tensor, mask: Tensor | None, pos: Tensor, query_pos: Tensor
    ) -> Tensor:
        q = k = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout1(self.self_attn(q, k, value=tgt)[0]))
        attended = self.multihead_attn(
            query=tgt + query_pos, key=memory + pos, value=memory, key_padding_mask=mask
        )
        tgt = self.norm2(tgt + self.dropout2(attended[0]))
        return self.norm3(tgt + self.dropout3(self.linear2(self.dropout(F.relu(self.linear1(tgt))))))


class AuthorsDETRReadout(nn.Module):
    """(F_V (B, N, D), Pos_P, padding mask) -> readout (B, 1, D)."""

    def __init__(self, d: int = 512, heads: int = 8, encoder_layers: int = 4, decoder_layers: int = 1):
        super().__init__()
        self.encoder = nn.ModuleList(DETREncoderLayer(d, heads, 4 * d) for _ in range(encoder_layers))
        self.decoder = nn.ModuleList(DETRDecoderLayer(d, heads, 4 * d) for _ in range(decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.query_embed = nn.Embedding(1, d)

    def forward(self, tokens: Tensor, pos: Tensor, mask: Tensor | None) -> Tensor:
        B = tokens.shape[0]
        src, pos = tokens.permute(1, 0, 2), pos.permute(1, 0, 2)  # DETR is sequence-first
        query_pos = self.query_embed.weight[:, None].repeat(1, B, 1)
        tgt = torch.zeros_like(query_pos)
        for layer in self.encoder:
            src = layer(src, mask, pos)
        for layer in self.decoder:
            tgt = layer(tgt, src, mask, pos, query_pos)
        return self.decoder_norm(tgt).transpose(0, 1)


def check_against_transformers(seed: int = 0) -> dict[str, float]:
    """Max |difference| between :class:`Bert` and ``transformers.BertModel`` holding the same weights
    (encoder as in the Dense Head, causal decoder with cross-attention as in the Q-former)."""
    from transformers import BertConfig, BertModel

    out = {}
    g = torch.Generator().manual_seed(seed)
    for name, decoder in (("dense_head_bert", False), ("qformer_bert", True)):
        cfg = BertConfig(
            hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=256,
            is_decoder=decoder, add_cross_attention=decoder,
        )  # fmt: skip
        ref = BertModel(cfg).eval()
        ours = Bert(64, 2, 4, 256, decoder=decoder).eval()
        ours.load_state_dict(ref.state_dict())
        x = torch.randn(2, 12, 64, generator=g)
        ctx = torch.randn(2, 20, 64, generator=g) if decoder else None
        with torch.no_grad():
            a = ref(inputs_embeds=x, encoder_hidden_states=ctx)
            b = ours(x, ctx)
        out[name] = max(
            float((a.last_hidden_state - b[0]).abs().max()), float((a.pooler_output - b[1]).abs().max())
        )
    return out
