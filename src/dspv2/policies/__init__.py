"""Policies behind one API (DESIGN §4). Importing this package registers the built-in methods."""

from dspv2.policies.base import OptimizerPreset, Policy, PolicyConfig, get_policy_class, make_policy

__all__ = ["OptimizerPreset", "Policy", "PolicyConfig", "get_policy_class", "make_policy"]
