"""DSPv2 w. Diff Head (the paper's action-head ablation): DSPv2's config with a diffusion head.

One source of truth: the encoder fields (vision, sparse, Q-former, readout, state encoder, width,
observation) are inherited from :class:`DSPv2Config` with their defaults and validation; only
``head`` changes type, and the normalization moves to [-1, 1] because the sampler clips to it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

from dspv2.models.diffusion import DiffusionConfig, UNetConfig
from dspv2.models.readout import ReadoutConfig
from dspv2.normalization import NormMode
from dspv2.policies.base import PolicyConfig
from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config
from dspv2.policies.dspv2.configuration_dspv2 import small_config as dspv2_small_config


@dataclass
class DiffusionHeadConfig:
    """The diffusion head that replaces the Dense Head: a 1-D UNet on the flattened condition.

    The paper names no scheduler, step count or denoiser for this ablation (reference §7). The
    1-D UNet with FiLM is what every diffusion baseline in the comparison uses, so the ablation
    differs from them only in the encoder; sizes, schedule and sampler follow DP's real-robot
    setting (256-512-1024, 100 training steps, epsilon, DDIM 16).
    """

    unet: UNetConfig = field(default_factory=UNetConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def check_dim(self, dim_model: int) -> None:
        """Any width works: the [readout, state] tokens are flattened into the UNet's FiLM condition."""


@PolicyConfig.register("dspv2_diffusion")
@dataclass
class DSPv2DiffusionConfig(DSPv2Config):
    """DSPv2's encoder -> [readout, F_S] tokens (B, 2, D) -> flattened (B, 2 D) -> diffusion head.

    Inputs and outputs as :class:`DSPv2Config` (one frame, T = 16, all 16 actions executed).

    Args:
        head: the diffusion head (UNet + scheduler) in place of the Dense Head.
        normalization: ``min_max_11`` with the full data range: ``clip_sample`` clamps every
            predicted clean chunk to [-1, 1], which 5-95 % bounds would cut at both tails.

    Training recipe: DSPv2's (AdamW 3e-4, betas (0.95, 0.999), 2000 warm-up steps, no EMA), so that
    the head is the only difference from ``dspv2``.
    """

    recommended_ema_decay: ClassVar[float | None] = None

    normalization: NormMode = "min_max_11"
    normalization_quantiles: tuple[float, float] = (0.0, 100.0)
    head: DiffusionHeadConfig = field(default_factory=DiffusionHeadConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.readout.mode != "detr":
            raise ValueError(
                "dspv2_diffusion conditions the UNet on the flattened [readout, state] tokens; "
                f"readout.mode must be 'detr' (a fixed number of tokens), got {self.readout.mode!r}"
            )
        if self.normalization != "min_max_11" and self.head.diffusion.clip_sample:
            raise ValueError(
                "dspv2_diffusion: head.diffusion.clip_sample clamps to [-1, 1]; use normalization=min_max_11"
            )
        self.head.unet.check_horizon(self.chunk_size)
        if self.object_aux.enabled:
            raise ValueError("dspv2_diffusion has no auxiliary object-pose head; set object_aux.weight=0")
        if self.action_loss_weights:
            raise ValueError(
                "dspv2_diffusion's noise-prediction loss is not weighted per entry; "
                f"action_loss_weights must be empty, got {self.action_loss_weights}"
            )

    @property
    def num_condition_tokens(self) -> int:
        return self.readout.num_readout_queries + 1  # readout queries + the state token


def paper_config(**overrides) -> DSPv2DiffusionConfig:
    """DSPv2's paper encoder (ViT-B/14 DINOv2 + LoRA, width 512, 300 tokens) + UNet 256-512-1024 (DDIM 16)."""
    return DSPv2DiffusionConfig(**overrides)


def small_config(**overrides) -> DSPv2DiffusionConfig:
    """DSPv2's small encoder (from ``dspv2.small_config``) + UNet 64-128-256 with dsed 64 (baselines §4).

    The readout stays the DETR one (one layer, one query): the UNet's FiLM condition needs a fixed
    number of tokens, which the small DSPv2's all-tokens readout does not give.
    """
    base = dspv2_small_config()
    keep = {
        f.name: getattr(base, f.name)
        for f in dataclasses.fields(base)
        if f.init and f.name not in ("head", "readout", "normalization", "normalization_quantiles")
    }
    head = DiffusionHeadConfig(unet=UNetConfig(down_dims=(64, 128, 256), diffusion_step_embed_dim=64))
    readout = ReadoutConfig(num_layers=1, num_heads=4)
    return DSPv2DiffusionConfig(**{**keep, "head": head, "readout": readout, **overrides})
