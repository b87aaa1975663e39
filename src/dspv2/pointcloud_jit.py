"""Compiled point-cloud kernels (numba): depth -> voxels, bit-identical to the numpy path, and the
sparse encoder's farthest point sampling of tokens, index-identical to its torch loop.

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
The first call compiles the kernels (a few seconds, then cached on disk next to this file).
"""

from __future__ import annotations

import os

import numpy as np

try:  # optional: the numpy path is the reference and the fallback
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None


def available() -> bool:
    """True when the compiled path will be used (numba importable and not disabled by DSPV2_JIT=0)."""
    return numba is not None and os.environ.get("DSPV2_JIT", "1") != "0"


if numba is not None:

    @numba.njit(cache=True, nogil=True)
    def _kept_points(depth, stride, max_units, depth_scale, a_u, b_v, t, low, high, voxel_size, out):
        """Unproject and crop: fills out[:, :n] with the kept points' x, y, z (row-major pixel order).

        Returns n and the min / max floor(x / voxel_size) per axis over the kept points (as floats).
        """
        rows = (depth.shape[0] + stride - 1) // stride
        cols = (depth.shape[1] + stride - 1) // stride
        n = 0
        pmin = np.full(3, np.inf)
        pmax = np.full(3, -np.inf)
        cmin = np.full(3, np.inf)
        cmax = np.full(3, -np.inf)
        p = np.empty(3)
        for r in range(rows):
            for c in range(cols):
                d = depth[r * stride, c * stride]
                if d <= 0 or d > max_units:
                    continue
                z = np.float64(d) / depth_scale
                inside = True
                for i in range(3):
                    v = (a_u[i, c] + b_v[i, r]) * z + t[i]
                    if not (v >= low[i] and v <= high[i]):
                        inside = False
                        break
                    p[i] = v
                if not inside:
                    continue
                for i in range(3):
                    out[i, n] = p[i]
                    if p[i] < pmin[i]:
                        pmin[i] = p[i]
                    if p[i] > pmax[i]:
                        pmax[i] = p[i]
                n += 1
        # floor(x / s) never decreases as x grows (IEEE division and floor are monotonic), so the
        # extreme cells are those of the extreme coordinates: one division per axis, not per point
        for i in range(3):
            cmin[i] = np.floor(pmin[i] / voxel_size)
            cmax[i] = np.floor(pmax[i] / voxel_size)
        return n, cmin, cmax

    @numba.njit(cache=True, nogil=True)
    def _dense_voxels(points, n, voxel_size, lo, extent):
        """Per-cell means over a dense (x, y, z)-lexicographic grid: coords (M, 3) int32, feats (M, 3) f32.

        Only an int32 count per grid cell is touched across the whole grid; the float64 sums live
        in one row per occupied cell, filled in input order (the order ``bincount`` adds in).
        """
        num_cells = extent[0] * extent[1] * extent[2]
        counts = np.zeros(num_cells, np.int32)
        keys = np.empty(n, np.int64)
        for k in range(n):
            cx = np.int64(np.floor(points[0, k] / voxel_size)) - lo[0]
            cy = np.int64(np.floor(points[1, k] / voxel_size)) - lo[1]
            cz = np.int64(np.floor(points[2, k] / voxel_size)) - lo[2]
            key = (cx * extent[1] + cy) * extent[2] + cz
            keys[k] = key
            counts[key] += 1
        m = 0
        for key in range(num_cells):
            if counts[key] > 0:
                m += 1
        coords = np.empty((m, 3), np.int32)
        row_counts = np.empty(m, np.float64)
        slot = np.empty(num_cells, np.int32)  # the output row of each occupied cell
        j = 0
        for key in range(num_cells):
            if counts[key] > 0:
                slot[key] = j
                row_counts[j] = counts[key]
                xy = key // extent[2]
                coords[j, 0] = xy // extent[1] + lo[0]
                coords[j, 1] = xy % extent[1] + lo[1]
                coords[j, 2] = key % extent[2] + lo[2]
                j += 1
        sums = np.zeros((m, 3))
        for k in range(n):
            row = slot[keys[k]]
            for i in range(3):
                sums[row, i] += points[i, k]
        feats = np.empty((m, 3), np.float32)
        for row in range(m):
            for i in range(3):
                feats[row, i] = np.float32(sums[row, i] / row_counts[row])
        return coords, feats

    @numba.njit(cache=True, nogil=True)
    def farthest_point_indices(p, k):
        """Farthest point sampling on float32 (N, 3) points from point 0: float32 squared distances
        summed as (dx² + dy²) + dz², first maximum on ties (``torch.argmax``'s rule). Unsorted."""
        n = p.shape[0]
        chosen = np.empty(k, np.int64)
        dist = np.full(n, np.inf, np.float32)
        last = 0
        for j in range(k):
            chosen[j] = last
            best = np.float32(-1.0)
            nxt = 0
            for i in range(n):
                dx = p[i, 0] - p[last, 0]
                dy = p[i, 1] - p[last, 1]
                dz = p[i, 2] - p[last, 2]
                d = (dx * dx + dy * dy) + dz * dz
                if d < dist[i]:
                    dist[i] = d
                if dist[i] > best:
                    best = dist[i]
                    nxt = i
            last = nxt
        return chosen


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
    n, cmin, cmax = _kept_points(
        depth, stride, max_units, float(depth_scale), a_u, b_v, t, low, high, float(voxel_size), out
    )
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
        return _dense_voxels(out, n, float(voxel_size), lo, extent)
    return fallback([out[0, :n], out[1, :n], out[2, :n]], voxel_size)
