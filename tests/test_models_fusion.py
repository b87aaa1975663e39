"""Transformer blocks, Q-former, readouts and the state encoder, at tiny sizes."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from dspv2.configs import ConfigError, from_dict, to_dict
from dspv2.models.qformer import QFormer, QFormerConfig
from dspv2.models.readout import AllTokensReadout, DETRReadout, ReadoutConfig, build_readout
from dspv2.models.state_encoder import StateEncoder, StateEncoderConfig
from dspv2.models.transformer import DecoderLayer, EncoderLayer, MultiHeadAttention

pytestmark = pytest.mark.usefixtures("single_thread")  # tiny tensors: one thread is faster


D = 32  # model width
N = 12  # voxel slots (max_tokens)
M = 10  # image tokens
B = 3


def voxel_batch(b: int = B, n: int = N, valid: tuple[int, ...] = (7, 12, 0)):
    """Tokens/pos (b, n, D) and a padding mask with ``valid[i]`` valid slots first (row 2 fully padded)."""
    tokens = torch.randn(b, n, D)
    pos = torch.randn(b, n, D)
    pad = torch.arange(n)[None, :] >= torch.tensor(valid)[:, None]
    return tokens, pos, pad


def scramble_padding(x: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """Replace the values at padded slots by large random numbers."""
    return torch.where(pad[..., None], 100 * torch.randn_like(x), x)


# --- attention and layers ---------------------------------------------------------------------------


def test_attention_matches_torch_reference():
    attn = MultiHeadAttention(D, 4).eval()
    ref = nn.MultiheadAttention(D, 4, batch_first=True).eval()
    with torch.no_grad():
        ref.in_proj_weight.copy_(torch.cat([attn.q_proj.weight, attn.k_proj.weight, attn.v_proj.weight]))
        ref.in_proj_bias.copy_(torch.cat([attn.q_proj.bias, attn.k_proj.bias, attn.v_proj.bias]))
        ref.out_proj.weight.copy_(attn.o_proj.weight)
        ref.out_proj.bias.copy_(attn.o_proj.bias)
    q, k, v = torch.randn(2, 5, D), torch.randn(2, 7, D), torch.randn(2, 7, D)
    pad = torch.zeros(2, 7, dtype=torch.bool)
    pad[0, 4:] = True
    expected, _ = ref(q, k, v, key_padding_mask=pad, need_weights=False)
    torch.testing.assert_close(attn(q, k, v, pad), expected, atol=1e-5, rtol=1e-5)


def test_attention_fully_masked_row_is_zero_not_nan():
    attn = MultiHeadAttention(D, 4)
    pad = torch.zeros(2, 6, dtype=torch.bool)
    pad[1] = True
    x = torch.randn(2, 6, D, requires_grad=True)
    out = attn(x, x, x, pad)
    assert torch.isfinite(out).all()
    assert torch.equal(out[1], torch.zeros_like(out[1]))
    out.sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("norm_first", [False, True])
def test_layers_ignore_padded_keys(norm_first):
    enc = EncoderLayer(D, 4, 2 * D, dropout=0.0, norm_first=norm_first).eval()
    dec = DecoderLayer(D, 4, 2 * D, dropout=0.0, norm_first=norm_first).eval()
    tokens, pos, pad = voxel_batch()
    valid = ~pad
    out = enc(tokens, pos, pad)
    out2 = enc(scramble_padding(tokens, pad), scramble_padding(pos, pad), pad)
    torch.testing.assert_close(out[valid], out2[valid])
    assert torch.isfinite(out2).all()
    tgt = torch.randn(B, 2, D)
    y = dec(tgt, tokens, memory_pos=pos, memory_padding_mask=pad)
    y2 = dec(
        tgt, scramble_padding(tokens, pad), memory_pos=scramble_padding(pos, pad), memory_padding_mask=pad
    )
    torch.testing.assert_close(y, y2)
    assert torch.isfinite(y2).all()


# --- Q-former ---------------------------------------------------------------------------------------


def make_qformer(**kw) -> QFormer:
    return QFormer(D, QFormerConfig(num_queries=N, num_heads=4, **kw)).eval()


def test_qformer_shapes_and_padding_invariance():
    qf = make_qformer()
    tokens, pos, pad = voxel_batch()
    img, img_pos = torch.randn(B, M, D), torch.randn(1, M, D)
    out = qf(tokens, pos, pad, img, img_pos)
    assert out.shape == (B, N, D)
    assert torch.isfinite(out).all()
    assert torch.equal(out[pad], torch.zeros_like(out[pad]))  # padded slots are zeroed
    out2 = qf(scramble_padding(tokens, pad), scramble_padding(pos, pad), pad, img, img_pos)
    torch.testing.assert_close(out, out2)


def test_qformer_is_bidirectional_and_uses_the_images():
    qf = make_qformer()
    tokens, pos, pad = voxel_batch(valid=(N, N, N))
    img, img_pos = torch.randn(B, M, D), torch.randn(1, M, D)
    out = qf(tokens, pos, pad, img, img_pos)
    pos_late = pos.clone()
    pos_late[:, -1] += torch.randn(B, D)  # change the LAST query: a causal mask would leave slot 0 unchanged
    assert not torch.allclose(qf(tokens, pos_late, pad, img, img_pos)[:, 0], out[:, 0])
    assert not torch.allclose(qf(tokens, pos, pad, img + torch.randn_like(img), img_pos), out)
    assert not torch.allclose(qf(tokens, pos, pad, img, img_pos + torch.randn_like(img_pos)), out)
    # F_V = QFormer(Q) + F_P: shifting F_P shifts the output by exactly that amount
    torch.testing.assert_close(qf(tokens + 1.0, pos, pad, img, img_pos), out + 1.0)


def test_qformer_grads_and_pre_norm():
    qf = QFormer(D, QFormerConfig(num_queries=N, num_heads=4, norm_first=True))
    tokens, pos, pad = voxel_batch()
    out = qf(tokens, pos, pad, torch.randn(B, M, D), torch.randn(1, M, D))
    out.sum().backward()
    assert torch.isfinite(out).all()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in qf.parameters())


def test_qformer_bad_shapes_name_the_expected_shape():
    qf = make_qformer()
    tokens, pos, pad = voxel_batch()
    img = torch.randn(B, M, D)
    with pytest.raises(ValueError, match=rf"voxel_tokens: expected shape \(B, {N}, {D}\)"):
        qf(tokens[:, :5], pos[:, :5], pad[:, :5], img)
    with pytest.raises(ValueError, match="image_features: expected shape"):
        qf(tokens, pos, pad, torch.randn(B, M, D + 1))
    with pytest.raises(ValueError, match="image_pos: expected shape"):
        qf(tokens, pos, pad, img, torch.randn(1, M + 1, D))
    with pytest.raises(ValueError, match="voxel_padding_mask"):
        qf(tokens, pos, pad.float(), img)


# --- readouts ---------------------------------------------------------------------------------------


def test_detr_readout_shape_padding_invariance_and_empty_rows():
    ro = DETRReadout(D, ReadoutConfig(num_heads=4, num_layers=2)).eval()
    tokens, pos, pad = voxel_batch()
    out, mask = ro(tokens, pos, pad)
    assert out.shape == (B, 1, D) and mask is None
    assert torch.isfinite(out).all()  # row 2 has no voxels at all
    out2, _ = ro(scramble_padding(tokens, pad), scramble_padding(pos, pad), pad)
    torch.testing.assert_close(out, out2)


def test_detr_readout_is_a_set_function_of_the_valid_tokens():
    ro = DETRReadout(D, ReadoutConfig(num_heads=4, num_layers=2)).eval()
    tokens, pos, pad = voxel_batch(valid=(7, 12, 3))
    out, _ = ro(tokens, pos, pad)
    perm = torch.cat([torch.randperm(7), torch.arange(7, N)])  # shuffle row 0's valid tokens
    t2, p2 = tokens.clone(), pos.clone()
    t2[0], p2[0] = tokens[0, perm], pos[0, perm]
    out2, _ = ro(t2, p2, pad)
    torch.testing.assert_close(out2, out, atol=1e-5, rtol=1e-5)
    t3 = tokens.clone()
    t3[0, 0] += torch.randn(D)  # a valid token does matter
    assert not torch.allclose(ro(t3, pos, pad)[0][0], out[0])


def test_detr_readout_several_queries_and_default_sizes():
    ro = build_readout(D, ReadoutConfig(num_heads=4, num_readout_queries=3))
    assert isinstance(ro, DETRReadout)
    assert len(ro.encoder.layers) == 4 and len(ro.decoder_layers) == 1  # the authors' 4 + 1
    out, _ = ro(*voxel_batch())
    assert out.shape == (B, 3, D)


@pytest.mark.parametrize("num_layers", [0, 2])
def test_all_tokens_readout(num_layers):
    cfg = ReadoutConfig(mode="all_tokens", num_heads=4, num_layers=num_layers)
    ro = build_readout(D, cfg).eval()
    assert isinstance(ro, AllTokensReadout)
    tokens, pos, pad = voxel_batch()
    out, mask = ro(tokens, pos, pad)
    assert out.shape == (B, N, D) and torch.equal(mask, pad)
    assert torch.equal(out[pad], torch.zeros_like(out[pad]))
    assert cfg.num_condition_tokens(N) == N
    out2, _ = ro(scramble_padding(tokens, pad), scramble_padding(pos, pad), pad)
    torch.testing.assert_close(out, out2)
    if num_layers == 0:
        torch.testing.assert_close(out[~pad], (tokens + pos)[~pad])


def test_readout_bad_shapes():
    ro = DETRReadout(D, ReadoutConfig(num_heads=4, num_layers=1))
    tokens, pos, pad = voxel_batch()
    with pytest.raises(ValueError, match=rf"pos: expected shape \({B}, {N}, {D}\)"):
        ro(tokens, pos[:, :4], pad)
    with pytest.raises(ValueError, match=rf"padding_mask: expected a bool tensor of shape \({B}, {N}\)"):
        ro(tokens, pos, pad[:, :4])


# --- state encoder ----------------------------------------------------------------------------------


def capture_mlp_input(enc: StateEncoder) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    enc.mlp.register_forward_pre_hook(lambda _m, args: seen.append(args[0].detach().clone()))
    return seen


def test_state_encoder_masks_only_in_training_with_learned_values():
    S = 8
    enc = StateEncoder(S, D, StateEncoderConfig(mask_prob=0.3))
    with torch.no_grad():
        enc.mask_value.copy_(torch.linspace(10, 17, S))  # distinct, far from the state values in [0, 1]
    seen = capture_mlp_input(enc)
    state = torch.rand(256, S)

    enc.eval()
    a, b = enc(state), enc(state)
    assert a.shape == (256, 1, D)
    assert torch.equal(a, b)
    assert torch.equal(seen[-1], state)  # nothing masked at inference

    enc.train()
    c, d = enc(state), enc(state)
    assert not torch.equal(c, d) and not torch.equal(c, a)
    x = seen[-1]
    masked = x != state
    assert torch.equal(x[masked], enc.mask_value.detach().expand_as(x)[masked])  # masked = learned value
    assert 0.25 < masked.float().mean().item() < 0.35  # ~30 % of the entries, per entry
    assert masked.any(dim=0).all()  # every entry gets masked somewhere

    enc(state).sum().backward()
    assert enc.mask_value.grad is not None and enc.mask_value.grad.abs().sum() > 0


def test_state_encoder_drops_whole_states_in_training_only():
    S = 6
    enc = StateEncoder(S, D, StateEncoderConfig(mask_prob=0.0, dropout_prob=0.5))
    with torch.no_grad():
        enc.mask_value.copy_(torch.full((S,), 9.0))
    seen = capture_mlp_input(enc)
    state = torch.rand(400, S)
    enc.train()
    enc(state)
    dropped = (seen[-1] == 9.0).all(1)
    kept = (seen[-1] == state).all(1)
    assert torch.equal(dropped | kept, torch.ones(400, dtype=torch.bool))  # whole rows, never partial
    assert 0.4 < dropped.float().mean().item() < 0.6
    enc.eval()
    enc(state)
    assert torch.equal(seen[-1], state)
    with pytest.raises(ValueError, match="dropout_prob"):
        StateEncoderConfig(dropout_prob=1.0)


def test_state_encoder_explicit_mask_hidden_layers_and_errors():
    enc = StateEncoder(3, D, StateEncoderConfig(hidden_dims=(16,)), entry_names=["torso.x", "arm.y", "grip"])
    assert len([m for m in enc.mlp if isinstance(m, nn.Linear)]) == 2
    state = torch.rand(2, 3)
    mask = torch.tensor([[True, False, False], [False, False, False]])
    seen = capture_mlp_input(enc.eval())
    enc(state, mask=mask)
    assert seen[-1][0, 0] == enc.mask_value[0] and torch.equal(seen[-1][1], state[1])
    bad = state.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"NaN in entries \['grip'\]"):
        enc(bad)
    with pytest.raises(ValueError, match=r"expected shape \(B, 3\)"):
        enc(torch.rand(2, 4))
    assert len(StateEncoder(3, D).mlp) == 1  # default: a single Linear (authors)


# --- configs ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: QFormer(30, QFormerConfig(num_heads=8)), "num_heads"),
        (lambda: QFormerConfig(dropout=-0.1), "dropout"),
        (lambda: QFormerConfig(num_queries=0), "num_queries"),
        (lambda: QFormerConfig(activation="swish"), "activation"),
        (lambda: ReadoutConfig(mode="mean"), "mode"),
        (lambda: ReadoutConfig(num_decoder_layers=0), "num_decoder_layers"),
        (lambda: DETRReadout(30, ReadoutConfig()), "num_heads"),
        (lambda: StateEncoderConfig(mask_prob=1.5), "mask_prob"),
        (lambda: StateEncoderConfig(hidden_dims=(0,)), "hidden_dims"),
        (lambda: StateEncoder(0, D), "state_dim"),
    ],
)
def test_configs_reject_nonsense_naming_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_configs_round_trip_through_the_config_system():
    for cls in (QFormerConfig, ReadoutConfig, StateEncoderConfig):
        cfg = cls()
        assert from_dict(cls, to_dict(cfg)) == cfg
    assert from_dict(StateEncoderConfig, {"hidden_dims": [64, 64]}).hidden_dims == (64, 64)
    with pytest.raises(ConfigError, match="mode"):
        from_dict(ReadoutConfig, {"mode": "mean"})
