"""DSPv2 (Su et al. 2025): sparse 3D + DINOv2/LoRA + Q-former fusion + Dense Head."""

from dspv2.policies.dspv2.configuration_dspv2 import DSPv2Config
from dspv2.policies.dspv2.modeling_dspv2 import DSPv2Model, DSPv2Policy

__all__ = ["DSPv2Config", "DSPv2Model", "DSPv2Policy"]
