"""Diffusion Policy (Chi et al. 2023), CNN variant: per-view ResNet-18 + spatial softmax, 1-D UNet."""

from dspv2.policies.dp.configuration_dp import DPConfig, paper_config, small_config
from dspv2.policies.dp.modeling_dp import DPModel, DPPolicy

__all__ = ["DPConfig", "DPModel", "DPPolicy", "paper_config", "small_config"]
