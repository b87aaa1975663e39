"""Dense Head: pass counts, upsampling semantics, keyframe supervision, padding, and that it can learn."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from dspv2.configs import from_dict, to_dict
from dspv2.models.dense_head import (
    DenseHead,
    DenseHeadConfig,
    keyframe_indices,
    level_timesteps,
    masked_mse,
    num_passes,
)

pytestmark = pytest.mark.usefixtures("single_thread")  # tiny tensors: one thread is faster


D = 32
A = 5  # action dim
K = 2  # condition tokens (readout + state)


def make_head(horizon: int = 16, k: int = K, **kw) -> DenseHead:
    cfg = DenseHeadConfig(num_layers=2, num_heads=4, dropout=0.0, **kw)
    return DenseHead(D, A, horizon, k, cfg)


@pytest.mark.parametrize(("horizon", "passes"), [(1, 0), (2, 1), (5, 3), (8, 3), (16, 4)])
def test_number_of_passes_is_ceil_log2_horizon(horizon, passes):
    assert num_passes(horizon) == DenseHead.num_passes(horizon) == passes == math.ceil(math.log2(horizon))
    if horizon == 1:  # zero passes would make the action independent of the observation
        with pytest.raises(ValueError, match="horizon must be >= 2"):
            make_head(horizon)
        return
    head = make_head(horizon)
    out = head(torch.randn(3, K, D))
    assert out.shape == (3, horizon, A)
    assert head.last_num_passes == passes
    levels = head.decode_levels(torch.randn(3, K, D))
    assert [h.shape[1] for h in levels] == [2**n for n in range(1, passes + 1)]


def test_each_pass_refines_the_linear_upsampling_of_the_previous_level(monkeypatch):
    head = make_head(8, start_token="learned").eval()
    with torch.no_grad():
        head.start.normal_()
    inputs: list[torch.Tensor] = []
    original = head._refine

    def spy(h, level, cond, mask):
        inputs.append(h.detach().clone())
        return original(h, level, cond, mask)

    monkeypatch.setattr(head, "_refine", spy)
    levels = head.decode_levels(torch.randn(2, K, D))
    assert torch.equal(inputs[0], head.start.detach().expand(2, 2, D))  # length 1 → two copies
    for prev, nxt in zip(levels[:-1], inputs[1:]):
        expected = F.interpolate(prev.transpose(1, 2), scale_factor=2, mode="linear", align_corners=False)
        torch.testing.assert_close(nxt, expected.transpose(1, 2))
        # half-pixel linear interpolation: out[1] = 0.75 in[0] + 0.25 in[1], out[0] = in[0] (edge clamp)
        torch.testing.assert_close(nxt[:, 1], 0.75 * prev[:, 0] + 0.25 * prev[:, 1])
        torch.testing.assert_close(nxt[:, 0], prev[:, 0])


def test_keyframe_sets_are_the_papers():
    T = 16
    for n in range(num_passes(T) + 1):
        assert keyframe_indices(T, n) == [i for i in range(T) if i % (T // 2**n) == 0]  # A^n
    # T = 5 → Tmax = 8; latents standing for t >= 5 are never supervised
    assert level_timesteps(5, 2) == [0, 2, 4, 6]
    assert [keyframe_indices(5, n) for n in range(4)] == [[0], [0, 4], [0, 2, 4], [0, 1, 2, 3, 4]]


@pytest.mark.parametrize("horizon", [16, 5])
def test_per_level_loss_uses_the_keyframe_indices(horizon):
    head = make_head(horizon, loss="per_level").eval()
    cond = torch.randn(4, K, D)
    target = torch.randn(4, horizon, A)
    pad = torch.zeros(4, horizon, dtype=torch.bool)
    pad[1, 3:] = True
    loss, metrics = head.compute_loss(cond, target, pad)

    # independent recomputation from the paper's definition, with Tmax = 2^P in place of T
    P = num_passes(horizon)
    levels = head.decode_levels(cond)
    expected = []
    for n, h in enumerate(levels, start=1):
        step = 2**P // 2**n
        frames = [i for i in range(horizon) if i % step == 0]  # latent j ↔ timestep j·step
        pred = head.action_proj(h[:, [i // step for i in frames]])
        err = (pred - target[:, frames]).pow(2).mean(-1)
        w = (~pad[:, frames]).float()
        expected.append(((err * w).sum(1) / w.sum(1).clamp_min(1)).mean())  # per sample, then batch
        assert metrics[f"mse_level{n}"] == pytest.approx(expected[-1].item(), rel=1e-5)
    torch.testing.assert_close(loss, torch.stack(expected).mean())
    assert metrics["mse_final"] == pytest.approx(expected[-1].item(), rel=1e-5)

    # changing the target off the level-1 keyframes {0, Tmax/2} leaves the level-1 loss unchanged
    off = torch.ones(horizon, dtype=torch.bool)
    off[keyframe_indices(horizon, 1)] = False
    target2 = target.clone()
    target2[:, off] += 10.0
    _, metrics2 = head.compute_loss(cond, target2, pad)
    assert metrics2["mse_level1"] == pytest.approx(metrics["mse_level1"], rel=1e-6)
    assert metrics2[f"mse_level{P}"] > metrics[f"mse_level{P}"] + 1.0


@pytest.mark.parametrize("loss_mode", ["final", "per_level"])
def test_loss_ignores_padded_steps(loss_mode):
    head = make_head(8, loss=loss_mode).eval()
    cond = torch.randn(3, K, D)
    target = torch.randn(3, 8, A)
    pad = torch.zeros(3, 8, dtype=torch.bool)
    pad[0, 5:] = True
    pad[2, 1:] = True
    loss, _ = head.compute_loss(cond, target, pad)
    target2 = target.clone()
    target2[pad] = 1e3
    loss2, _ = head.compute_loss(cond, target2, pad)
    torch.testing.assert_close(loss, loss2)
    if loss_mode == "final":  # no padding = the authors' plain MSE
        plain, _ = head.compute_loss(cond, target)
        torch.testing.assert_close(plain, F.mse_loss(head(cond), target))
    all_pad, _ = head.compute_loss(cond, target, torch.ones(3, 8, dtype=torch.bool))
    all_pad.backward()
    assert all_pad.item() == 0.0
    assert all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)


def test_padded_condition_tokens_cannot_change_the_actions():
    head = make_head(8, k=6).eval()
    cond = torch.randn(3, 6, D)
    pad = torch.zeros(3, 6, dtype=torch.bool)
    pad[0, 2:] = True
    pad[2] = True  # no condition at all
    out = head(cond, pad)
    cond2 = torch.where(pad[..., None], 50 * torch.randn_like(cond), cond)
    torch.testing.assert_close(head(cond2, pad), out)
    assert torch.isfinite(out).all()
    cond3 = cond.clone()
    cond3[0, 0] += torch.randn(D)  # a valid condition token does matter
    assert not torch.allclose(head(cond3, pad)[0], out[0])


def test_state_start_token_is_the_last_condition_token(monkeypatch):
    """``start_token="state"``: level 1 refines two copies of the last condition token (DSPv2's state
    token), so the latents start from the robot's state; a padded last token is refused."""
    head = make_head(8, k=3, start_token="state").eval()
    assert "start" not in head.state_dict()
    first_inputs: list[torch.Tensor] = []
    original = head._refine

    def spy(h, level, cond, mask):
        if level == 1:
            first_inputs.append(h.detach().clone())
        return original(h, level, cond, mask)

    monkeypatch.setattr(head, "_refine", spy)
    cond = torch.randn(2, 3, D)
    out = head(cond)
    torch.testing.assert_close(first_inputs[0], cond[:, -1:].expand(2, 2, D))
    cond2 = cond.clone()
    cond2[:, -1] += torch.randn(D)  # the start token feeds every latent: the output moves with it
    assert not torch.allclose(head(cond2), out)
    pad = torch.zeros(2, 3, dtype=torch.bool)
    pad[1, -1] = True
    with pytest.raises(ValueError, match="last condition token"):
        head(cond, pad)


@pytest.mark.parametrize(
    "options",
    [{}, {"start_token": "learned", "level_embedding": True, "norm_first": True}, {"start_token": "state"}],
)
def test_head_can_overfit_fixed_targets(options):
    torch.manual_seed(0)
    head = make_head(8, **options)
    cond = torch.randn(4, K, D)
    target = torch.rand(4, 8, A)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    first = None
    for _ in range(600):  # 400 was on the edge of a plateau: float rounding decided the outcome
        loss, _ = head.compute_loss(cond, target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 2e-3 and loss.item() < first / 20


def test_options_and_state_dict():
    assert "start" not in make_head().state_dict()  # zeros start token is not a parameter
    learned = make_head(start_token="learned", level_embedding=True)
    assert "start" in learned.state_dict() and learned.level_embed.num_embeddings == 5
    assert learned.action_pos.num_embeddings == 16
    default = DenseHead(64, A, 16, K)
    assert len(default.layers) == 4 and default.layers[0].ffn.fc1.out_features == 256  # 4 layers, FFN 4·D


def test_bad_inputs_name_the_expected_shape():
    head = make_head(8)
    with pytest.raises(ValueError, match=rf"cond: expected shape \(B, {K}, {D}\)"):
        head(torch.randn(2, K + 1, D))
    with pytest.raises(ValueError, match=rf"target: expected shape \(2, 8, {A}\)"):
        head.compute_loss(torch.randn(2, K, D), torch.randn(2, 7, A))
    with pytest.raises(ValueError, match=r"action_is_pad: expected a bool tensor of shape \(2, 8\)"):
        head.compute_loss(torch.randn(2, K, D), torch.randn(2, 8, A), torch.zeros(2, 8))
    with pytest.raises(ValueError, match="cond_padding_mask"):
        head(torch.randn(2, K, D), torch.zeros(2, K + 1, dtype=torch.bool))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"start_token": "ones"}, "start_token"), ({"loss": "l1"}, "loss"), ({"num_layers": 0}, "num_layers")],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DenseHeadConfig(**kwargs)
    with pytest.raises(ValueError, match="num_heads"):
        DenseHead(30, A, 16, K, DenseHeadConfig(num_heads=8))
    cfg = DenseHeadConfig(loss="per_level")
    assert from_dict(DenseHeadConfig, to_dict(cfg)) == cfg


def test_masked_mse_matches_plain_mse_without_padding():
    a, b = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    torch.testing.assert_close(masked_mse(a, b, None), F.mse_loss(a, b))
    torch.testing.assert_close(masked_mse(a, b, torch.ones(2, 4, dtype=torch.bool)), F.mse_loss(a, b))


@pytest.mark.parametrize("loss", ["final", "per_level"])
def test_loss_weights_scale_each_entrys_error_and_gradient(loss):
    """Weight w_i multiplies entry i's squared error, so the gradient reaching its output bias is
    w_i times the unweighted one, and a zero weight leaves the entry untrained."""
    torch.manual_seed(0)
    weights = [4.0, 1.0, 0.0, 0.5, 1.0]
    plain = make_head(8, loss=loss)
    weighted = DenseHead(
        D, A, 8, K, DenseHeadConfig(num_layers=2, num_heads=4, dropout=0.0, loss=loss), weights
    )
    weighted.load_state_dict(plain.state_dict())  # the weights are config, not state
    assert "loss_weights" not in weighted.state_dict()
    cond, target = torch.randn(3, K, D), torch.randn(3, 8, A)
    grads = []
    for head in (plain, weighted):
        head.zero_grad()
        head.compute_loss(cond, target)[0].backward()
        grads.append(head.action_proj.bias.grad.clone())
    torch.testing.assert_close(grads[1], grads[0] * torch.tensor(weights))
    pred = weighted(cond)
    manual = ((pred - target).pow(2) * torch.tensor(weights)).mean()
    if loss == "final":
        torch.testing.assert_close(weighted.compute_loss(cond, target)[0], manual)
    with pytest.raises(ValueError, match="loss_weights: expected 5 finite values >= 0"):
        DenseHead(D, A, 8, K, DenseHeadConfig(num_layers=2, num_heads=4), [1.0, 2.0])
    with pytest.raises(ValueError, match="loss_weights"):
        DenseHead(D, A, 8, K, DenseHeadConfig(num_layers=2, num_heads=4), [1.0, 1.0, -1.0, 1.0, 1.0])


@pytest.mark.parametrize("norm_first", [False, True])
def test_last_layer_computes_only_the_latents_and_changes_nothing(norm_first):
    """The last layer skips the condition tokens' queries and FFN (their outputs are discarded):
    actions and gradients equal those of running every row through every layer."""
    torch.manual_seed(0)
    k = 7
    head = make_head(8, k=k, norm_first=norm_first)
    cond = torch.randn(3, k, D, requires_grad=True)
    mask = torch.zeros(3, k, dtype=torch.bool)
    mask[1, 2:5] = True

    def full_rows(self, h, level, c, key_padding_mask):  # the pre-change _refine
        L = h.shape[1]
        t = torch.arange(L) * (self.max_len // L)
        x = self.input_norm(torch.cat([h + self.action_pos(t), c + self.cond_pos.weight], 1))
        for layer in self.layers:
            x = layer(x, padding_mask=key_padding_mask)
        assert x.shape[1] == L + k
        return self.final_norm(x)[:, :L]

    out = head(cond, mask)
    (grad,) = torch.autograd.grad(out.square().sum(), cond)
    head._refine = full_rows.__get__(head)
    ref = head(cond, mask)
    (ref_grad,) = torch.autograd.grad(ref.square().sum(), cond)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
    torch.testing.assert_close(grad, ref_grad, rtol=0, atol=1e-5)
    assert out.abs().max() > 0.1
