"""Sparse 3D convolution for the voxel encoder: spconv (fast) or pure PyTorch (fallback, reference).

- :mod:`.spconv_compat` — fixes for spconv 2.3.x's CPU bugs, applied when :mod:`.layers` is imported;
- :mod:`.torch_sparse` — the pure-PyTorch operators and sparse tensor;
- :mod:`.layers` — backend-dispatching modules sharing one weight layout.
"""
