"""Policies behind one API (:mod:`dspv2.policies.base`); importing this registers the built-in methods."""

from dspv2.policies.base import OptimizerPreset, Policy, PolicyConfig, get_policy_class, make_policy
from dspv2.policies.dp import DPConfig, DPPolicy
from dspv2.policies.dp3 import DP3Config, DP3Policy
from dspv2.policies.dspv2 import DSPv2Config, DSPv2Policy
from dspv2.policies.dspv2_diffusion import DSPv2DiffusionConfig, DSPv2DiffusionPolicy
from dspv2.policies.wbvima import WBVIMAConfig, WBVIMAPolicy

__all__ = [
    "DP3Config",
    "DP3Policy",
    "DPConfig",
    "DPPolicy",
    "DSPv2Config",
    "DSPv2DiffusionConfig",
    "DSPv2DiffusionPolicy",
    "DSPv2Policy",
    "OptimizerPreset",
    "Policy",
    "PolicyConfig",
    "WBVIMAConfig",
    "WBVIMAPolicy",
    "get_policy_class",
    "make_policy",
]
