"""The shared diffusion machinery: ConditionalUnet1D structure, scheduler plumbing, losses, counting."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from dspv2.models.diffusion import (
    ConditionalUnet1D,
    DiffusionConfig,
    DiffusionHead,
    UNetConfig,
    hold_padded,
    masked_loss,
)

TINY = UNetConfig(down_dims=(16, 32), diffusion_step_embed_dim=16)


pytestmark = pytest.mark.usefixtures("single_thread")  # tiny ops: far faster on 1 thread


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_unet_sizes_match_the_reference():
    # reference §0.3: DP real-robot UNet (256-512-1024, k 5, cond 578) has 71 M parameters; one
    # WB-VIMA part head (64-128, T = 8) 1.6-1.8 M
    dp = ConditionalUnet1D(33, 578, UNetConfig(down_dims=(256, 512, 1024)))
    assert 70.5e6 < n_params(dp) < 72e6
    wb = ConditionalUnet1D(3, 256, UNetConfig(down_dims=(64, 128)))
    assert 1.6e6 < n_params(wb) < 1.8e6
    x = torch.randn(2, 16, 33)
    assert dp(x, torch.tensor([3, 7]), torch.randn(2, 578)).shape == (2, 16, 33)


def test_unet_blocks_per_level_and_horizon_check():
    simple = ConditionalUnet1D(5, 8, UNetConfig(down_dims=(16, 32, 48), blocks_per_level=1, mid_blocks=1))
    assert [len(level["blocks"]) for level in simple.down] == [1, 1, 1] and len(simple.mid) == 1
    assert len(simple.up) == 2  # every level but the first
    with pytest.raises(ValueError, match=r"multiple of 2\^\(len\(down_dims\) - 1\) = 4"):
        simple(torch.randn(1, 6, 5), 0, torch.randn(1, 8))
    with pytest.raises(ValueError, match="global_cond must be"):
        simple(torch.randn(1, 8, 5), 0, torch.randn(1, 7))
    with pytest.raises(ValueError, match="multiple of 2"):
        DiffusionHead(5, 10, 8, UNetConfig(down_dims=(16, 32, 48)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(down_dims=(12, 24)), "multiples of n_groups"),
        (dict(kernel_size=4), "odd"),
        (dict(down_dims=()), "at least one level"),
        (dict(diffusion_step_embed_dim=15), "even"),
    ],
)
def test_unet_config_rejects_nonsense(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UNetConfig(**kwargs)


def test_diffusion_config_rejects_nonsense():
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionConfig(num_inference_steps=200)
    with pytest.raises(ValueError, match="prediction_type"):
        DiffusionConfig(prediction_type="v_prediction")
    assert DiffusionConfig(num_inference_steps=None).inference_steps == 100


def test_film_condition_changes_the_output():
    for scale in (True, False):
        unet = ConditionalUnet1D(4, 6, UNetConfig(down_dims=(16, 32), film_scale=scale)).eval()
        x = torch.randn(1, 8, 4)
        a = unet(x, 5, torch.zeros(1, 6))
        b = unet(x, 5, torch.ones(1, 6))
        c = unet(x, 50, torch.zeros(1, 6))
        assert not torch.allclose(a, b) and not torch.allclose(a, c)


class Recorder(nn.Module):
    """Stands in for the UNet: records the timesteps it is called with, returns zeros."""

    def __init__(self) -> None:
        super().__init__()
        self.timesteps: list[int] = []

    def forward(self, x, t, cond):
        self.timesteps.append(int(t) if not torch.is_tensor(t) else int(t.reshape(-1)[0]))
        return torch.zeros_like(x)


@pytest.mark.parametrize(
    "cfg, expected",
    [
        (DiffusionConfig(num_inference_steps=16), list(range(90, -1, -6))),  # reference: 90, 84, ..., 0
        (DiffusionConfig(num_inference_steps=10, prediction_type="sample"), list(range(90, -1, -10))),
        (
            DiffusionConfig(sampler="ddpm", num_inference_steps=None, num_train_timesteps=20),
            list(range(19, -1, -1)),
        ),
    ],
)
def test_sampling_calls_the_denoiser_once_per_inference_step(cfg, expected):
    head = DiffusionHead(3, 8, 4, TINY, cfg)
    head.unet = Recorder()
    head.sample(torch.zeros(2, 4))
    assert head.unet.timesteps == expected
    assert head.num_denoiser_calls == len(expected)


def _oracle(head: DiffusionHead, x0: torch.Tensor) -> nn.Module:
    """A perfect denoiser for a known clean chunk x0, in the head's prediction type."""
    abar = head.train_scheduler.alphas_cumprod

    class Oracle(nn.Module):
        def forward(self, x, t, cond):
            t = torch.as_tensor(t).reshape(-1)[:1].long()
            a = abar[t].reshape(-1, 1, 1)
            if head.cfg.prediction_type == "sample":
                return x0.expand_as(x)
            return (x - a.sqrt() * x0) / (1 - a).sqrt()

    return Oracle()


@pytest.mark.parametrize(
    "cfg",
    [
        DiffusionConfig(num_inference_steps=16),
        DiffusionConfig(num_inference_steps=10, prediction_type="sample"),
        DiffusionConfig(sampler="ddpm", num_inference_steps=None),
    ],
    ids=["ddim-eps", "ddim-sample", "ddpm-eps"],
)
def test_a_perfect_denoiser_recovers_the_clean_chunk(cfg):
    """Catches wrong timesteps, alphas or target types in the scheduler plumbing."""
    head = DiffusionHead(3, 8, 4, TINY, cfg)
    x0 = torch.rand(1, 8, 3) * 1.6 - 0.8
    head.unet = _oracle(head, x0)
    out = head.sample(torch.zeros(1, 4), generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(out, x0, atol=2e-3, rtol=0)
    # and its training loss is zero: the regression target matches the prediction type
    assert float(head.compute_loss(x0, torch.zeros(1, 4))) < 1e-8


def test_sampling_is_reproducible_and_clipped():
    head = DiffusionHead(3, 8, 4, TINY, DiffusionConfig(num_inference_steps=5)).eval()
    cond = torch.randn(2, 4)
    a = head.sample(cond, generator=torch.Generator().manual_seed(0))
    b = head.sample(cond, generator=torch.Generator().manual_seed(0))
    c = head.sample(cond, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert a.abs().max() <= 1.0 + 1e-6  # clip_sample: the final DDIM step returns the clipped x0
    torch.manual_seed(7)
    d = head.sample(cond)
    torch.manual_seed(7)
    assert torch.equal(d, head.sample(cond))


def test_padded_steps_do_not_change_the_loss():
    head = DiffusionHead(3, 8, 4, TINY, DiffusionConfig())
    target, cond = torch.rand(2, 8, 3), torch.randn(2, 4)
    valid = torch.ones(2, 8, dtype=torch.bool)
    valid[0, 5:] = False
    garbage = target.clone()
    garbage[0, 5:] = 100.0
    losses = []
    for t in (target, garbage):
        torch.manual_seed(0)
        losses.append(head.compute_loss(t, cond, valid))
    assert torch.equal(losses[0], losses[1])
    changed = target.clone()
    changed[0, 2] += 1.0
    torch.manual_seed(0)
    assert not torch.equal(head.compute_loss(changed, cond, valid), losses[0])


def test_hold_padded_and_reductions():
    x = torch.arange(6.0).reshape(1, 6, 1)
    valid = torch.tensor([[False, True, True, False, True, False]])
    assert hold_padded(x, valid).flatten().tolist() == [1.0, 1.0, 2.0, 2.0, 4.0, 4.0]
    err = torch.rand(2, 4, 3)
    ok = torch.tensor([[True, True, False, False], [True, True, True, True]])
    w = ok.float()[..., None]
    torch.testing.assert_close(masked_loss(err, ok, "mean"), (err * w).sum() / (w.sum() * 3))
    # BRS: sum over dims, mean over valid steps, times the horizon
    torch.testing.assert_close(masked_loss(err, ok, "sum_dims"), (err * w).sum() / w.sum() * 4)
