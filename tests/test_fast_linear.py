"""The packed oneDNN linear for CPU inference: the same products as ``F.linear``, only without autograd,
and always following the weights it was packed from."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from dspv2.models import fast_linear
from dspv2.models.dense_head import DenseHead, DenseHeadConfig
from dspv2.models.fast_linear import (
    PackedLinear,
    can_pack,
    fused_linear,
    pack_linears,
    packed_linear,
    packed_linear_enabled,
)
from dspv2.models.qformer import QFormer, QFormerConfig
from dspv2.policies import DSPv2Policy
from tests_helpers import tiny_dspv2_config

pytestmark = pytest.mark.skipif(not packed_linear_enabled(), reason="this torch build has no oneDNN linear")


def _packed_entries(module: nn.Module) -> list[str]:
    return [k for k in module.__dict__.get("_inference_weights", {}) if k.endswith(":packed")]


def test_packed_linear_equals_f_linear_and_only_without_autograd():
    torch.manual_seed(0)
    lin = PackedLinear(512, 1024)
    for shape in [(4, 512), (2, 9, 512), (1, 300, 512)]:
        x = torch.randn(*shape)
        with torch.no_grad():
            got = lin(x)
        torch.testing.assert_close(got, F.linear(x, lin.weight, lin.bias), rtol=1e-5, atol=1e-5)
    assert _packed_entries(lin) == ["weight:packed"]
    # with autograd: F.linear itself, bit for bit, and the gradient flows
    x = torch.randn(3, 512, requires_grad=True)
    y = lin(x)
    assert torch.equal(y, F.linear(x, lin.weight, lin.bias))
    y.sum().backward()
    assert x.grad is not None and lin.weight.grad is not None
    # switched off: F.linear without autograd too
    with packed_linear(False), torch.no_grad():
        assert not can_pack(x, lin.weight)
        assert torch.equal(lin(x), F.linear(x, lin.weight, lin.bias))


def test_small_products_and_other_dtypes_stay_on_f_linear():
    lin = PackedLinear(16, 16)
    with torch.no_grad():
        x = torch.randn(2, 16)
        assert torch.equal(lin(x), F.linear(x, lin.weight, lin.bias))
        assert not _packed_entries(lin)  # below MIN_PACKED_MACS: the fixed cost would dominate
        big = PackedLinear(512, 1024).double()
        xd = torch.randn(8, 512, dtype=torch.float64)
        assert torch.equal(big(xd), F.linear(xd, big.weight, big.bias))
        assert not _packed_entries(big)


def test_the_packed_copy_follows_weight_updates():
    torch.manual_seed(0)
    lin = PackedLinear(512, 1024)
    x = torch.randn(6, 512)
    with torch.no_grad():
        before = lin(x)
        lin.weight.mul_(2.0)  # an optimizer step: in place, the version counter moves
        lin.bias.add_(1.0)
        after = lin(x)
    torch.testing.assert_close(after, F.linear(x, lin.weight, lin.bias), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(after, before)
    lin.load_state_dict({"weight": torch.zeros(1024, 512), "bias": torch.ones(1024)})
    with torch.no_grad():
        assert torch.equal(lin(x), torch.ones(6, 1024))
    clone = copy.deepcopy(lin)  # the cache is not copied (the clone packs its own weights)
    assert not clone.__dict__.get("_inference_weights")


def test_a_fused_optimizer_step_is_followed_once_marked():
    """AdamW(fused=True) updates the weights without moving their version counters (torch 2.13 on
    the CPU); the optimizer hook's ``mark_weights_changed`` makes every cache rebuild all the same."""
    from dspv2.policies.precision import weights_signature

    torch.manual_seed(0)
    lin = PackedLinear(512, 1024)
    x = torch.randn(6, 512)
    optimizer = torch.optim.AdamW(lin.parameters(), lr=0.1, fused=True)
    with torch.no_grad():
        lin(x)
    signature = weights_signature(lin)
    lin(x).square().mean().backward()
    optimizer.step()  # the versions stay; the global optimizer hook marks the weights changed
    assert weights_signature(lin) != signature  # the bf16 copy is rebuilt too
    with torch.no_grad():
        torch.testing.assert_close(lin(x), F.linear(x, lin.weight, lin.bias), rtol=1e-5, atol=1e-5)


def test_fused_linear_stacks_projections_and_fuses_the_activation():
    torch.manual_seed(0)
    owner = nn.Module()
    a, b = nn.Linear(512, 512), nn.Linear(512, 1536)
    x = torch.randn(1, 20, 512)
    with torch.no_grad():
        ref = torch.cat([a(x), b(x)], -1)
        for act, fn in (("none", lambda t: t), ("gelu", F.gelu), ("relu", F.relu)):
            got = fused_linear(owner, f"ab_{act}", (a, b), x, act)
            torch.testing.assert_close(got, fn(ref), rtol=1e-5, atol=1e-5)
    assert len(_packed_entries(owner)) == 3
    with pytest.raises(ValueError, match="activation must be one of"), torch.no_grad():
        fused_linear(owner, "ab", (a, b), x, "tanh")
    with pytest.raises(RuntimeError, match="without autograd"):
        fused_linear(owner, "ab", (a, b), x)


def test_pack_linears_swaps_plain_linears_only_and_keeps_the_state():
    class Sub(nn.Linear):
        pass

    model = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), Sub(8, 8), nn.Sequential(nn.Linear(8, 2)))
    keys = list(model.state_dict())
    assert pack_linears(model) == 2
    assert type(model[0]) is PackedLinear and type(model[2]) is Sub and type(model[3][0]) is PackedLinear
    assert list(model.state_dict()) == keys


@pytest.mark.parametrize("min_macs", [0, 1 << 40])
def test_transformer_modules_are_the_same_on_the_packed_path(monkeypatch, min_macs):
    """Q-former and Dense Head at a small width, every product packed (threshold 0) or none."""
    monkeypatch.setattr(fast_linear, "MIN_PACKED_MACS", min_macs)
    torch.manual_seed(0)
    D = 64
    head = DenseHead(D, 33, 16, 3, DenseHeadConfig(num_layers=2, num_heads=4)).eval()
    qformer = QFormer(D, QFormerConfig(num_layers=2, num_heads=4, num_queries=20)).eval()
    cond = torch.randn(2, 3, D)
    tokens, pos, image = torch.randn(2, 20, D), torch.randn(2, 20, D), torch.randn(2, 30, D)
    with torch.no_grad():
        fast = head(cond), qformer(tokens, pos, None, image)
        with packed_linear(False):
            default = head(cond), qformer(tokens, pos, None, image)
    for got, want in zip(fast, default):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    packed = sum(len(_packed_entries(m)) for m in [*head.modules(), *qformer.modules()])
    assert (packed > 0) == (min_macs == 0)


def test_a_policy_packs_its_linears_on_the_first_prediction(monkeypatch):
    monkeypatch.setattr(fast_linear, "MIN_PACKED_MACS", 0)
    torch.manual_seed(0)
    policy = DSPv2Policy(tiny_dspv2_config(28)).eval()
    plain = sum(type(m) is nn.Linear for m in policy.modules())
    assert plain > 0
    spec = policy.config.observation
    g = torch.Generator().manual_seed(1)
    coords = torch.cat(
        [torch.zeros(40, 1, dtype=torch.int32), torch.randint(0, 20, (40, 3), generator=g).int()], 1
    )
    obs = {
        "state": torch.randn(1, policy.embodiment.dim, generator=g),
        "images": torch.randint(0, 256, (1, len(spec.views), 3, 28, 28), dtype=torch.uint8, generator=g),
        "voxel_coords": coords,
        "voxel_feats": coords[:, 1:].float() * 0.02,
    }
    with packed_linear(False):
        want = policy.predict_action_chunk(obs)
    got = policy.predict_action_chunk(obs)
    assert sum(type(m) is nn.Linear for m in policy.modules()) == 0
    assert sum(type(m) is PackedLinear for m in policy.modules()) >= plain
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_sparse_gather_gemm_on_a_packed_kernel(monkeypatch):
    """The sparse convolutions' inference GEMM on the conv module's packed kernel: the same output
    as on the plain kernel, and it follows the kernel's updates."""
    from dspv2.models.sparse.torch_sparse import gather_gemm

    monkeypatch.setattr(fast_linear, "MIN_PACKED_MACS", 0)
    torch.manual_seed(0)
    owner = nn.Module()
    features, weight = torch.randn(50, 16), torch.randn(32, 3, 3, 3, 16)
    table = torch.randint(0, 51, (40, 27))  # index 50 = a missing neighbour (reads zeros)
    with torch.no_grad():
        want = gather_gemm(features, table, weight)
        got = gather_gemm(features, table, weight, owner)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        assert _packed_entries(owner) == ["gather_gemm:packed"]
        weight.mul_(-1.0)
        torch.testing.assert_close(gather_gemm(features, table, weight, owner), -want, rtol=1e-5, atol=1e-5)
