"""Compiled point-cloud kernels (numba): depth -> voxels, bit-identical to the numpy path, and the
sparse encoder's farthest point sampling of tokens, index-identical to its torch loop, and the
farthest point sampling of DP3's / WB-VIMA's points, index-identical to the numpy loop.

Why: a robot's 1280x720 head depth is ~0.9 M pixels, and the numpy pipeline in
:mod:`dspv2.pointcloud` walks them about twenty times (mask, gathers, per-axis arithmetic, crop,
cell keys, one ``bincount`` per channel): 27 ms on a 2-core EPYC before the network starts. Here the
unprojection, the crop and the cell accumulation are two loops over the pixels.

Equality with the numpy path is by construction, and tested: the same float64 operations in the
same order (``x = (a_u[col] + b_v[row]) * z + t`` with the per-column / per-row tables built by
numpy; ``floor(x / voxel_size)``; cell sums added in row-major pixel order, as ``bincount`` adds
them; mean = sum / count), no fast-math, so no fused multiply-adds. Clouds whose bounding grid is
too sparse for a dense accumulator go through :func:`dspv2.pointcloud._voxelize_columns` with the
kept points, exactly as before.

numba is an optional dependency (``pip install dspv2[fast]``); without it, or with
``DSPV2_JIT=0`` in the environment, :func:`dspv2.pointcloud.process_depth_to_voxels` uses numpy.
The first call compiles the kernels (3-5 s; numba then caches them on disk, in `__pycache__`).
"""

from __future__ import annotations

import functools
import importlib.util
import os

import numpy as np

HAVE_NUMBA = importlib.util.find_spec("numba") is not None
# the largest depth value the kernels' per-value depth table covers (32 MB of float64); deeper
# integer depth (e.g. micrometres out to kilometres) goes through numpy
MAX_TABLE_UNITS = 1 << 22


def available() -> bool:
    """True when the compiled path will be used (numba installed and not disabled by DSPV2_JIT=0)."""
    return HAVE_NUMBA and os.environ.get("DSPV2_JIT", "1") != "0"


def kernels():
    """The compiled kernels module (:mod:`dspv2.pointcloud_kernels`), imported on first use."""
    from dspv2 import pointcloud_kernels

    return pointcloud_kernels


def farthest_point_indices(p: np.ndarray, k: int) -> np.ndarray:
    """Compiled farthest point sampling of float32 (N, 3) points (unsorted indices; see the kernel)."""
    return kernels().farthest_point_indices(p, k)


def farthest_point_order(xyz: np.ndarray, k: int, first: int) -> np.ndarray:
    """Compiled :func:`dspv2.pointcloud.farthest_point_sample` order (float64 (N, 3), index-identical)."""
    return kernels().farthest_point_order(xyz, k, first)


@functools.lru_cache(maxsize=8)
def depth_table(max_units: int, depth_scale: float) -> np.ndarray:
    """Read-only float64 ``d / depth_scale`` for d = 0 .. max_units (each quotient correctly rounded,
    as the per-pixel division it replaces)."""
    table = np.arange(max_units + 1, dtype=np.float64) / depth_scale
    table.flags.writeable = False
    return table


def depth_voxels(
    depth: np.ndarray,
    stride: int,
    max_units: int,
    depth_scale: float,
    a_u: np.ndarray,
    b_v: np.ndarray,
    t: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    voxel_size: float,
    dense_cells_per_point: int,
    dense_cells_min: int,
    fallback,
) -> tuple[np.ndarray, np.ndarray]:
    """Integer depth -> (coords (M, 3) int32, feats (M, 3) float32); see the module docstring.

    ``a_u`` (3, W') / ``b_v`` (3, H') are the per-column / per-row tables of
    :func:`dspv2.pointcloud._base_frame_columns`; ``fallback(columns, voxel_size)`` voxelizes kept
    points whose grid is not dense (``_voxelize_columns``).
    """
    rows = (depth.shape[0] + stride - 1) // stride
    cols = (depth.shape[1] + stride - 1) // stride
    out = np.empty((3, rows * cols))
    n, cmin, cmax = kernels().kept_points(
        depth, stride, max_units, depth_table(max_units, float(depth_scale)), a_u, b_v, t, low, high,
        float(voxel_size), out,
    )  # fmt: skip
    if n == 0:
        return np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    limit = np.iinfo(np.int32)
    if cmin.min() < limit.min or cmax.max() > limit.max:
        raise ValueError(f"points are too far out for int32 voxel coordinates at voxel_size {voxel_size}")
    lo = cmin.astype(np.int64)
    extent = cmax.astype(np.int64) - lo + 1
    num_cells = int(extent[0]) * int(extent[1]) * int(extent[2])
    index_bits = max(1, (n - 1).bit_length())
    if num_cells < 2 ** (62 - index_bits) and num_cells <= dense_cells_per_point * n + dense_cells_min:
        return kernels().dense_voxels(out, n, float(voxel_size), lo, extent)
    return fallback([out[0, :n], out[1, :n], out[2, :n]], voxel_size)


def warm_up() -> float:
    """Compile (or load from the disk cache) the kernels for uint16 depth now; returns the seconds.

    A policy server calls this at start-up, so that the robot's first request does not wait for it.
    """
    import time

    if not available():
        return 0.0
    t0 = time.perf_counter()
    depth = np.full((4, 4), 1000, np.uint16)
    tables = np.zeros((3, 4)), np.zeros((3, 4)), np.zeros(3)
    box = np.full(3, -1.0), np.full(3, 1.0)
    # the argument types process_depth_to_voxels passes (Python int stride and max units, floats)
    depth_voxels(depth, 1, 3000, 1000.0, *tables, *box, 0.01, 4, 1 << 16, lambda cols, size: None)
    farthest_point_indices(np.zeros((3, 3), np.float32), 2)
    farthest_point_order(np.zeros((3, 3)), 2, 0)
    return time.perf_counter() - t0
