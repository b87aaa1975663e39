"""3D Diffusion Policy (Ze et al. 2024): LayerNorm PointNet on an FPS xyz cloud + state MLP, 1-D UNet."""

from dspv2.policies.dp3.configuration_dp3 import DP3Config, paper_config, small_config
from dspv2.policies.dp3.modeling_dp3 import DP3Encoder, DP3Model, DP3Policy

__all__ = ["DP3Config", "DP3Encoder", "DP3Model", "DP3Policy", "paper_config", "small_config"]
