"""DSPv2 w. Diff Head: the DSPv2 encoder with the shared 1-D UNet diffusion head (the paper's ablation)."""

from dspv2.policies.dspv2_diffusion.configuration_dspv2_diffusion import (
    DiffusionHeadConfig,
    DSPv2DiffusionConfig,
    paper_config,
    small_config,
)
from dspv2.policies.dspv2_diffusion.modeling_dspv2_diffusion import DSPv2DiffusionModel, DSPv2DiffusionPolicy

__all__ = [
    "DSPv2DiffusionConfig",
    "DSPv2DiffusionModel",
    "DSPv2DiffusionPolicy",
    "DiffusionHeadConfig",
    "paper_config",
    "small_config",
]
