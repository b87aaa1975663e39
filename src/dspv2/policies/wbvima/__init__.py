"""WB-VIMA (BRS, Jiang et al. 2025): coloured-cloud PointNet + proprio tokens, causal transformer with
read-out tokens, autoregressive whole-body diffusion decoding (base -> torso + head -> arms)."""

from dspv2.policies.wbvima.configuration_wbvima import BodyPart, WBVIMAConfig, paper_config, small_config
from dspv2.policies.wbvima.modeling_wbvima import VisuomotorTransformer, WBVIMAModel, WBVIMAPolicy

__all__ = [
    "BodyPart",
    "VisuomotorTransformer",
    "WBVIMAConfig",
    "WBVIMAModel",
    "WBVIMAPolicy",
    "paper_config",
    "small_config",
]
