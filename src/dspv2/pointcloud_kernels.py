"""numba kernels behind :mod:`dspv2.pointcloud_jit` (imported on first use: importing numba
takes ~0.6 s, which no command that does not voxelize should pay). See that module for why and
for the equality guarantees; the tests compare these against the numpy and torch paths.
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def kept_points(depth, stride, max_units, depth_scale, a_u, b_v, t, low, high, voxel_size, out):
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
def dense_voxels(points, n, voxel_size, lo, extent):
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
