"""Diffusion action heads: the conditional 1-D UNet with FiLM and the scheduler plumbing (diffusers).

One implementation for every diffusion method in the comparison (DP, DP3, WB-VIMA's per-part heads,
DSPv2 w. Diff Head), written from the baseline notes (reference §0.3-§0.4), not from their code.

UNet (``ConditionalUnet1D``), for an action chunk ``x (B, T, Da)`` treated as Da channels over T::

    t      -> sinusoidal(dsed) -> Linear(dsed, 4 dsed) -> Mish -> Linear(4 dsed, dsed)
    c      =  concat(time embedding, global_cond)                       (B, dsed + C)
    down   :  per width w_i: n residual blocks (FiLM by c), skip saved, stride-2 conv (not after the last)
    mid    :  m residual blocks at the last width
    up     :  per width in reverse (except the first): concat skip, n residual blocks, transposed conv x2
    final  :  Conv1d block at w_0 -> 1x1 conv to Da                     (B, T, Da)

    residual block: Conv(k)-GroupNorm-Mish -> FiLM (gamma * h + beta from Mish-Linear(c)) ->
                    Conv(k)-GroupNorm-Mish, plus a 1x1-conv skip when the widths differ.

The time axis is halved at every level but the last, so T must be divisible by 2^(levels - 1).

Schedulers (``DiffusionHead``): training noises the clean chunk with a DDPM schedule (100 steps,
``squaredcos_cap_v2``) at a uniformly drawn timestep per sample and regresses the noise
(``epsilon``) or the clean chunk (``sample``); sampling starts from Gaussian noise and runs a DDIM
(or DDPM) loop of ``num_inference_steps`` denoiser calls, clipping predicted clean chunks to [-1, 1].
Steps past the episode end (``valid`` False) are excluded from the loss; their input values are
replaced by the last valid step so that padding cannot leak into the loss through the convolutions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

PredictionType = Literal["epsilon", "sample"]
SamplerType = Literal["ddim", "ddpm"]
LossReduction = Literal["mean", "sum_dims"]


@dataclass
class UNetConfig:
    """ConditionalUnet1D sizes (reference §0.3).

    Args:
        down_dims: channel width per level (DP real-robot: 256, 512, 1024; DP sim / DP3: 512, 1024,
            2048; Simple-DP3: 128, 256, 384; each WB-VIMA part: 64, 128).
        kernel_size: temporal kernel of every conv block (5 in all three baselines).
        n_groups: GroupNorm groups (8); every width must be divisible by it.
        diffusion_step_embed_dim: width ``dsed`` of the timestep embedding (128).
        blocks_per_level: residual blocks per encoder/decoder level (2; Simple-DP3: 1).
        mid_blocks: residual blocks at the bottleneck (2; Simple-DP3: 1).
        film_scale: FiLM predicts scale and bias (True, the baselines' ``cond_predict_scale``) or
            bias only (False).
    """

    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    blocks_per_level: int = 2
    mid_blocks: int = 2
    film_scale: bool = True

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
        if not self.down_dims:
            raise ValueError("unet.down_dims must name at least one level")
        if self.n_groups < 1 or any(d < 1 or d % self.n_groups for d in self.down_dims):
            raise ValueError(
                f"unet.down_dims {list(self.down_dims)} must be positive multiples of "
                f"n_groups={self.n_groups}"
            )
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(
                f"unet.kernel_size must be odd and >= 1 ('same' padding), got {self.kernel_size}"
            )
        dsed = self.diffusion_step_embed_dim
        if dsed < 2 or dsed % 2:
            raise ValueError(f"unet.diffusion_step_embed_dim must be even and >= 2, got {dsed}")
        if self.blocks_per_level < 1 or self.mid_blocks < 0:
            raise ValueError("unet.blocks_per_level must be >= 1 and mid_blocks >= 0")

    @property
    def temporal_factor(self) -> int:
        """The chunk length must be a multiple of this: 2^(levels - 1)."""
        return 2 ** (len(self.down_dims) - 1)

    def check_horizon(self, horizon: int) -> None:
        f = self.temporal_factor
        if horizon < 1 or horizon % f:
            raise ValueError(
                f"chunk length {horizon} must be a positive multiple of 2^(len(down_dims) - 1) = {f} "
                f"(the UNet halves the time axis at each of its {len(self.down_dims) - 1} downsamplings)"
            )


@dataclass
class DiffusionConfig:
    """Noise schedule, training target and sampler (diffusers semantics, reference §0.4).

    Args:
        num_train_timesteps: diffusion steps of the training schedule (100 in all baselines).
        beta_schedule: ``squaredcos_cap_v2`` (cosine); ``beta_start`` / ``beta_end`` only matter
            for the linear schedules.
        clip_sample: clamp every predicted clean chunk to [-clip_sample_range, clip_sample_range].
        prediction_type: the network predicts the noise (``epsilon``: DP, WB-VIMA) or the clean
            chunk (``sample``: DP3).
        sampler: ``ddim`` (DP real, DP3, WB-VIMA) or ``ddpm`` (DP sim configs, 100 steps).
        num_inference_steps: denoiser calls per chunk; None = ``num_train_timesteps``.
        ddim_eta: DDIM stochasticity (0 = deterministic given the initial noise).
        set_alpha_to_one / steps_offset / timestep_spacing: DDIM options; reference values
            True / 0 / ``leading`` (K = 16 of 100 -> t = 90, 84, ..., 0).
        variance_type: DDPM sampling variance (``fixed_small``).
    """

    num_train_timesteps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 0.02
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: PredictionType = "epsilon"
    sampler: SamplerType = "ddim"
    num_inference_steps: int | None = 16
    ddim_eta: float = 0.0
    set_alpha_to_one: bool = True
    steps_offset: int = 0
    timestep_spacing: Literal["leading", "trailing", "linspace"] = "leading"
    variance_type: Literal["fixed_small", "fixed_large"] = "fixed_small"

    def __post_init__(self) -> None:
        if self.num_train_timesteps < 1:
            raise ValueError(f"diffusion.num_train_timesteps must be >= 1, got {self.num_train_timesteps}")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError(
                f"diffusion: need 0 < beta_start < beta_end < 1, got {self.beta_start}, {self.beta_end}"
            )
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(
                f"diffusion.prediction_type must be epsilon or sample, got {self.prediction_type!r}"
            )
        if self.sampler not in ("ddim", "ddpm"):
            raise ValueError(f"diffusion.sampler must be ddim or ddpm, got {self.sampler!r}")
        k = self.num_inference_steps
        if k is not None and not 1 <= k <= self.num_train_timesteps:
            raise ValueError(
                f"diffusion.num_inference_steps must be in "
                f"[1, num_train_timesteps={self.num_train_timesteps}] "
                f"or null, got {k}"
            )
        if not self.clip_sample_range > 0:
            raise ValueError(f"diffusion.clip_sample_range must be > 0, got {self.clip_sample_range}")
        if not 0.0 <= self.ddim_eta <= 1.0:
            raise ValueError(f"diffusion.ddim_eta must be in [0, 1], got {self.ddim_eta}")
        if self.steps_offset < 0:
            raise ValueError(f"diffusion.steps_offset must be >= 0, got {self.steps_offset}")

    @property
    def inference_steps(self) -> int:
        return self.num_inference_steps or self.num_train_timesteps


def _require_diffusers() -> Any:
    try:
        import diffusers
    except ImportError as err:  # pragma: no cover - diffusers is part of the train extra
        raise ImportError(
            "diffusion heads need `diffusers` (pip install 'dspv2[train]' or pip install diffusers)"
        ) from err
    return diffusers


def make_train_scheduler(cfg: DiffusionConfig) -> Any:
    """The DDPM forward process used to noise training targets."""
    diffusers = _require_diffusers()
    return diffusers.DDPMScheduler(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_schedule=cfg.beta_schedule,
        variance_type=cfg.variance_type,
        clip_sample=cfg.clip_sample,
        clip_sample_range=cfg.clip_sample_range,
        prediction_type=cfg.prediction_type,
    )


def make_sampler(cfg: DiffusionConfig) -> Any:
    """The reverse-process scheduler used at inference (DDIM or DDPM)."""
    diffusers = _require_diffusers()
    common = dict(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        clip_sample_range=cfg.clip_sample_range,
        prediction_type=cfg.prediction_type,
        timestep_spacing=cfg.timestep_spacing,
        steps_offset=cfg.steps_offset,
    )
    if cfg.sampler == "ddim":
        return diffusers.DDIMScheduler(set_alpha_to_one=cfg.set_alpha_to_one, **common)
    return diffusers.DDPMScheduler(variance_type=cfg.variance_type, **common)


# ---------------------------------------------------------------------------------------------- UNet
class SinusoidalTimeEmbedding(nn.Module):
    """Diffusion timestep (B,) -> (B, dim): [sin(t w_i), cos(t w_i)], w_i geometric from 1 to 1/10000."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(1, half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        angles = t.float()[:, None] * self.freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock1d(nn.Module):
    """Conv1d (kernel k, 'same' padding) -> GroupNorm -> Mish on (B, C, T)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(n_groups, out_ch)
        self.act = nn.Mish()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(x)))


class FiLMResidualBlock1d(nn.Module):
    """Two conv blocks with FiLM from the condition in between, plus a (1x1-conv) skip."""

    def __init__(
        self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int, film_scale: bool
    ) -> None:
        super().__init__()
        self.out_ch = out_ch
        self.film_scale = film_scale
        self.block1 = ConvBlock1d(in_ch, out_ch, kernel_size, n_groups)
        self.block2 = ConvBlock1d(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_ch * (2 if film_scale else 1)))
        self.skip = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x (B, C_in, T), cond (B, cond_dim) -> (B, C_out, T)."""
        h = self.block1(x)
        film = self.film(cond)[:, :, None]  # (B, 2 C_out | C_out, 1), broadcast over time
        if self.film_scale:
            gamma, beta = film.chunk(2, dim=1)
            h = gamma * h + beta
        else:
            h = h + film
        return self.block2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noisy chunk (B, T, Da), timestep (B,) and global condition (B, C) -> prediction (B, T, Da)."""

    def __init__(self, action_dim: int, global_cond_dim: int, cfg: UNetConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or UNetConfig()
        if action_dim < 1 or global_cond_dim < 0:
            raise ValueError(
                f"action_dim must be >= 1 and global_cond_dim >= 0, got {action_dim}, {global_cond_dim}"
            )
        self.cfg = cfg
        self.action_dim = action_dim
        self.global_cond_dim = global_cond_dim
        dsed, k, g = cfg.diffusion_step_embed_dim, cfg.kernel_size, cfg.n_groups
        self.time_embed = nn.Sequential(
            SinusoidalTimeEmbedding(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        cond_dim = dsed + global_cond_dim
        dims = [action_dim, *cfg.down_dims]
        levels = list(zip(dims[:-1], dims[1:]))

        def block(i: int, o: int) -> FiLMResidualBlock1d:
            return FiLMResidualBlock1d(i, o, cond_dim, k, g, cfg.film_scale)

        self.down = nn.ModuleList()
        for idx, (din, dout) in enumerate(levels):
            blocks = [block(din, dout)] + [block(dout, dout) for _ in range(cfg.blocks_per_level - 1)]
            last = idx == len(levels) - 1
            sample = nn.Identity() if last else nn.Conv1d(dout, dout, 3, stride=2, padding=1)
            self.down.append(nn.ModuleDict({"blocks": nn.ModuleList(blocks), "sample": sample}))
        width = cfg.down_dims[-1]
        self.mid = nn.ModuleList(block(width, width) for _ in range(cfg.mid_blocks))
        self.up = nn.ModuleList()
        for din, dout in reversed(levels[1:]):
            blocks = [block(2 * dout, din)] + [block(din, din) for _ in range(cfg.blocks_per_level - 1)]
            sample = nn.ConvTranspose1d(din, din, 4, stride=2, padding=1)
            self.up.append(nn.ModuleDict({"blocks": nn.ModuleList(blocks), "sample": sample}))
        self.final = nn.Sequential(
            ConvBlock1d(cfg.down_dims[0], cfg.down_dims[0], k, g), nn.Conv1d(cfg.down_dims[0], action_dim, 1)
        )

    def forward(self, sample: Tensor, timestep: Tensor | int, global_cond: Tensor | None = None) -> Tensor:
        B, T, Da = sample.shape
        if Da != self.action_dim:
            raise ValueError(f"unet: sample must be (B, T, {self.action_dim}), got {tuple(sample.shape)}")
        self.cfg.check_horizon(T)
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=sample.device)
        timestep = timestep.to(sample.device).reshape(-1).expand(B)
        cond = self.time_embed(timestep)
        if self.global_cond_dim:
            if global_cond is None or tuple(global_cond.shape) != (B, self.global_cond_dim):
                got = None if global_cond is None else tuple(global_cond.shape)
                raise ValueError(f"unet: global_cond must be ({B}, {self.global_cond_dim}), got {got}")
            cond = torch.cat([cond, global_cond.to(cond.dtype)], dim=-1)
        x = sample.transpose(1, 2)  # (B, Da, T)
        skips = []
        for level in self.down:
            for blk in level["blocks"]:
                x = blk(x, cond)
            skips.append(x)
            x = level["sample"](x)
        for blk in self.mid:
            x = blk(x, cond)
        for level in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            for blk in level["blocks"]:
                x = blk(x, cond)
            x = level["sample"](x)
        return self.final(x).transpose(1, 2)


# ------------------------------------------------------------------------------------------- losses
def hold_padded(x: Tensor, valid: Tensor) -> Tensor:
    """Replace invalid steps of ``x (B, T, D)`` by the nearest earlier valid step (else the first valid)."""
    B, T = valid.shape
    steps = torch.arange(T, device=x.device).expand(B, T)
    last = torch.where(valid, steps, -1).cummax(dim=1).values  # latest valid index <= t, or -1
    first = torch.where(valid, steps, T).min(dim=1, keepdim=True).values.clamp_max(T - 1)
    idx = torch.where(last >= 0, last, first)
    return x.gather(1, idx[..., None].expand_as(x))


def masked_loss(err: Tensor, valid: Tensor | None, reduction: LossReduction = "mean") -> Tensor:
    """Reduce squared errors ``err (B, T, D)`` over valid steps.

    ``mean``: mean over valid (b, t) and all dims (DP, DP3). ``sum_dims``: sum over dims, mean over
    valid (b, t), times T (WB-VIMA's per-part loss: sum over dims and horizon, mean over samples).
    """
    B, T, D = err.shape
    w = torch.ones(B, T, device=err.device, dtype=err.dtype) if valid is None else valid.to(err.dtype)
    per_step = err.sum(-1) if reduction == "sum_dims" else err.mean(-1)
    loss = (per_step * w).sum() / w.sum().clamp_min(1.0)
    return loss * T if reduction == "sum_dims" else loss


# --------------------------------------------------------------------------------------------- head
class DiffusionHead(nn.Module):
    """A diffusion action head: global condition (B, C) -> normalized action chunk (B, T, Da).

    ``num_denoiser_calls`` counts every UNet evaluation (training and sampling); tests and the
    latency benchmark reset it and read it. Sampling is reproducible given ``generator`` (or the
    global torch seed when None); the initial noise is drawn on the generator's device.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        cond_dim: int,
        unet: UNetConfig | None = None,
        diffusion: DiffusionConfig | None = None,
    ) -> None:
        super().__init__()
        self.unet_cfg = unet or UNetConfig()
        self.cfg = diffusion or DiffusionConfig()
        self.unet_cfg.check_horizon(horizon)
        self.action_dim, self.horizon, self.cond_dim = action_dim, horizon, cond_dim
        self.unet = ConditionalUnet1D(action_dim, cond_dim, self.unet_cfg)
        self.train_scheduler = make_train_scheduler(self.cfg)
        self.sampler = make_sampler(self.cfg)
        self.num_denoiser_calls = 0

    def denoise(self, x: Tensor, t: Tensor | int, cond: Tensor) -> Tensor:
        self.num_denoiser_calls += 1
        return self.unet(x, t, cond)

    def _check(self, name: str, x: Tensor, shape: tuple[int, ...]) -> None:
        if tuple(x.shape) != shape:
            raise ValueError(f"diffusion head: {name} must be {shape}, got {tuple(x.shape)}")

    def compute_loss(
        self,
        target: Tensor,
        cond: Tensor,
        valid: Tensor | None = None,
        reduction: LossReduction = "mean",
    ) -> Tensor:
        """target (B, T, Da) normalized clean chunk, cond (B, C), valid (B, T) bool -> scalar loss."""
        B = target.shape[0]
        self._check("target", target, (B, self.horizon, self.action_dim))
        self._check("cond", cond, (B, self.cond_dim))
        if valid is not None:
            self._check("valid", valid, (B, self.horizon))
            target = hold_padded(target, valid)
        noise = torch.randn_like(target)
        t = torch.randint(0, self.cfg.num_train_timesteps, (B,), device=target.device)
        noisy = self.train_scheduler.add_noise(target, noise, t)
        pred = self.denoise(noisy, t, cond)
        goal = noise if self.cfg.prediction_type == "epsilon" else target
        return masked_loss(F.mse_loss(pred, goal, reduction="none"), valid, reduction)

    @torch.no_grad()
    def sample(
        self, cond: Tensor, generator: torch.Generator | None = None, num_inference_steps: int | None = None
    ) -> Tensor:
        """cond (B, C) -> (B, T, Da): K denoiser calls, K = ``num_inference_steps`` or the config's."""
        B = cond.shape[0]
        self._check("cond", cond, (B, self.cond_dim))
        steps = num_inference_steps or self.cfg.inference_steps
        device = generator.device if generator is not None else cond.device
        x = torch.randn(
            (B, self.horizon, self.action_dim), generator=generator, device=device, dtype=torch.float32
        ).to(cond.device)
        self.sampler.set_timesteps(steps)
        extra = {"eta": self.cfg.ddim_eta} if self.cfg.sampler == "ddim" else {}
        for t in self.sampler.timesteps:
            out = self.denoise(x, int(t), cond)
            x = self.sampler.step(out, int(t), x, generator=generator, **extra).prev_sample
        return x
