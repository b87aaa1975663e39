"""Sparse 3D layers with two interchangeable backends: spconv and pure PyTorch.

Each layer owns its weight in spconv's KRSC layout ``(C_out, k, k, k, C_in)`` and dispatches on
the type of its input: a :class:`~dspv2.models.sparse.torch_sparse.SparseTensor` runs the pure
PyTorch operator, a ``spconv.pytorch.SparseConvTensor`` runs spconv's. Both compute the same
operator (see :mod:`.torch_sparse`), so a ``state_dict`` trained with one backend loads into the
other (e.g. spconv on a GPU for training, pure torch on a robot's CPU without spconv).

Importing this module applies :mod:`.spconv_compat` (spconv's CPU bugs) when spconv is installed.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dspv2.models.sparse import spconv_compat
from dspv2.models.sparse.torch_sparse import SparseTensor, down_conv3d, subm_conv3d, sum_pool2

Backend = Literal["spconv", "torch"]
BACKENDS: tuple[str, ...] = ("spconv", "torch")

try:
    SPCONV_AVAILABLE = spconv_compat.apply()
    _SPCONV_PROBLEM = "" if SPCONV_AVAILABLE else "spconv is not installed"
except Exception as err:  # a broken or incompatible spconv must not take the torch backend down with it
    SPCONV_AVAILABLE, _SPCONV_PROBLEM = False, f"spconv failed to load ({type(err).__name__}: {err})"

if SPCONV_AVAILABLE:
    import spconv.pytorch as spconv
    from spconv.cppconstants import CPU_ONLY_BUILD as SPCONV_CPU_ONLY
    from spconv.pytorch.conv import SparseConvolutionBase
else:  # pragma: no cover
    spconv = None
    SparseConvolutionBase = None
    SPCONV_CPU_ONLY = True


def spconv_supports(device: torch.device) -> bool:
    """Whether the installed spconv runs (verified) on ``device``.

    The CPU wheel (``spconv``) runs CPU tensors only, through the Python gather/GEMM/scatter path
    that :mod:`.spconv_compat` fixes. A CUDA wheel (``spconv-cu12x``) runs CUDA tensors; its CPU
    path is a different C++ routine that our tests have not checked, so CPU tensors count as
    unsupported there and callers use the pure-torch operators instead.
    """
    if not SPCONV_AVAILABLE:
        return False
    return (device.type == "cpu") == bool(SPCONV_CPU_ONLY)


def require_backend(backend: str) -> None:
    """Raise a clear error if ``backend`` is unknown or not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "spconv" and not SPCONV_AVAILABLE:
        raise ImportError(
            f"backend 'spconv' is unavailable: {_SPCONV_PROBLEM}. Install it (pip install 'dspv2[sparse]', "
            "or spconv-cu12x on CUDA) or use backend 'torch' (pure PyTorch, slower, same weights)"
        )


def make_sparse_input(
    features: Tensor, indices: Tensor, spatial_shape: tuple[int, int, int], batch_size: int, backend: str
) -> Any:
    """Wrap unique, non-negative ``indices (M, 4) [b, x, y, z]`` sorted by key and their features."""
    require_backend(backend)
    if backend == "torch":
        return SparseTensor(features, indices.long(), tuple(spatial_shape), batch_size)
    return spconv.SparseConvTensor(features, indices.int().contiguous(), list(spatial_shape), batch_size)


def _is_torch_backend(x: Any) -> bool:
    return isinstance(x, SparseTensor)


class _SparseConv(nn.Module):
    """Shared weight handling: KRSC weight, PyTorch's default conv init (kaiming-uniform, a=sqrt(5))."""

    kernel_size: int

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"channels must be >= 1, got in={in_channels}, out={out_channels}")
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        k = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, k, k, k, in_channels))
        bound = 1.0 / math.sqrt(in_channels * kernel_size**3)
        nn.init.uniform_(self.weight, -bound, bound)
        self._spconv: Any = None

    def _check_input(self, x: Any) -> None:
        if x.features.shape[1] != self.in_channels:
            name, got = type(self).__name__, x.features.shape[1]
            raise ValueError(f"{name}: input has {got} channels, expected {self.in_channels}")

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


class SubMConv3d(_SparseConv):
    """Submanifold 3D convolution, odd kernel, no bias: output sites = input sites."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"submanifold kernel_size must be odd, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size)
        if SPCONV_AVAILABLE:
            self._spconv = SparseConvolutionBase(
                3, in_channels, out_channels, kernel_size, subm=True, bias=False
            )

    def forward(self, x: Any) -> Any:
        self._check_input(x)
        if _is_torch_backend(x):
            return subm_conv3d(x, self.weight, owner=self)
        return self._spconv._conv_forward(self.training, x, self.weight, None)


class DownConv3d(_SparseConv):
    """Kernel-2 stride-2 3D convolution, no bias: output sites = unique(floor(c / 2))."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, 2)
        if SPCONV_AVAILABLE:
            self._spconv = SparseConvolutionBase(
                3, in_channels, out_channels, 2, stride=2, padding=0, subm=False, bias=False
            )

    def forward(self, x: Any) -> Any:
        self._check_input(x)
        if _is_torch_backend(x):
            return down_conv3d(x, self.weight, owner=self)
        if any(int(s) % 2 for s in x.spatial_shape):
            # spconv would silently drop the voxels on the far border of an odd-sized grid
            shape = list(x.spatial_shape)
            raise ValueError(f"spatial_shape must be even on every axis for a stride-2 conv, got {shape}")
        return self._spconv._conv_forward(self.training, x, self.weight, None)


def sparse_sum_pool2(x: Any) -> Any:
    """Sum pooling with kernel 2, stride 2 (same coordinate map as :class:`DownConv3d`), either backend."""
    pooled, out_idx, out_shape = sum_pool2(x.features, x.indices, x.spatial_shape)
    if _is_torch_backend(x):
        return SparseTensor(pooled, out_idx, out_shape, x.batch_size)
    return spconv.SparseConvTensor(pooled, out_idx.int().contiguous(), list(out_shape), x.batch_size)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over all active voxels of the batch (as MinkowskiEngine's), on (M, C) features.

    Robust to tiny inputs: 0 rows pass through; with a single row in training (no batch variance)
    the running statistics are used and left unchanged.
    """

    def forward(self, input: Tensor) -> Tensor:
        if input.shape[0] == 0:
            return input
        if self.training and input.shape[0] < 2:
            return F.batch_norm(
                input, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps
            )
        return super().forward(input)
