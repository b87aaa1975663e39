"""dspv2: DSPv2 whole-body mobile manipulation policies, baselines, simulator, training and serving."""

__version__ = "0.1.0"
