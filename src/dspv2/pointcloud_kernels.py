"""numba kernels behind :mod:`dspv2.pointcloud_jit` (imported on first use: importing numba
takes ~0.6 s, which no command that does not voxelize should pay). See that module for why and
for the equality guarantees; the tests compare these against the numpy and torch paths.
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def kept_points(depth, stride, max_units, z_of, a_u, b_v, t, low, high, voxel_size, out):
    """Unproject and crop: fills out[:, :n] with the kept points' x, y, z (row-major pixel order).

    ``z_of[d]`` is ``float64(d) / depth_scale`` for every valid depth value d (the division made
    once per value instead of once per pixel: the same correctly rounded quotient). Returns n and
    the min / max floor(x / voxel_size) per axis over the kept points (as floats).
    """
    rows = (depth.shape[0] + stride - 1) // stride
    cols = (depth.shape[1] + stride - 1) // stride
    n = 0
    pmin = np.full(3, np.inf)
    pmax = np.full(3, -np.inf)
    cmin = np.full(3, np.inf)
    cmax = np.full(3, -np.inf)
    for r in range(rows):
        b0, b1, b2 = b_v[0, r], b_v[1, r], b_v[2, r]
        for c in range(cols):
            d = depth[r * stride, c * stride]
            if d <= 0 or d > max_units:
                continue
            z = z_of[d]
            x = (a_u[0, c] + b0) * z + t[0]
            if not (x >= low[0] and x <= high[0]):
                continue
            y = (a_u[1, c] + b1) * z + t[1]
            if not (y >= low[1] and y <= high[1]):
                continue
            w = (a_u[2, c] + b2) * z + t[2]
            if not (w >= low[2] and w <= high[2]):
                continue
            out[0, n] = x
            out[1, n] = y
            out[2, n] = w
            pmin[0] = min(pmin[0], x)
            pmax[0] = max(pmax[0], x)
            pmin[1] = min(pmin[1], y)
            pmax[1] = max(pmax[1], y)
            pmin[2] = min(pmin[2], w)
            pmax[2] = max(pmax[2], w)
            n += 1
    # floor(x / s) never decreases as x grows (IEEE division and floor are monotonic), so the
    # extreme cells are those of the extreme coordinates: one division per axis, not per point
    for i in range(3):
        cmin[i] = np.floor(pmin[i] / voxel_size)
        cmax[i] = np.floor(pmax[i] / voxel_size)
    return n, cmin, cmax


@numba.njit(cache=True, nogil=True)
def cell_index(x, voxel_size, inverse):
    """``floor(x / voxel_size)`` exactly, mostly without the division.

    ``x * inverse`` is within ~2 ulp of the correctly rounded quotient, so where it lies further
    than 4 ulp (plus 1e-12) from an integer both have the same floor; only values near a cell
    boundary pay for the division.
    """
    a = x * inverse
    q = np.floor(a)
    f = a - q
    tol = 1e-12 + 8.9e-16 * abs(a)
    if f > tol and f < 1.0 - tol:
        return q
    return np.floor(x / voxel_size)


@numba.njit(cache=True, nogil=True)
def dense_voxels(points, n, voxel_size, lo, extent):
    """Per-cell means over a dense (x, y, z)-lexicographic grid: coords (M, 3) int32, feats (M, 3) f32.

    One pass over the points: a cell gets a row of float64 sums when its first point arrives and
    every later point of that cell is added to it in input order (the order ``bincount`` adds in;
    the first sum is ``0.0 + x``, as bincount's). A pass over the grid's int32 row table then
    writes the occupied cells in lexicographic order.
    """
    num_cells = extent[0] * extent[1] * extent[2]
    row_of = np.full(num_cells, -1, np.int32)
    capacity = min(n, num_cells)
    sums = np.empty((capacity, 3))
    counts = np.empty(capacity, np.int64)
    inverse = 1.0 / voxel_size
    m = 0
    for k in range(n):
        x, y, z = points[0, k], points[1, k], points[2, k]
        cx = np.int64(cell_index(x, voxel_size, inverse)) - lo[0]
        cy = np.int64(cell_index(y, voxel_size, inverse)) - lo[1]
        cz = np.int64(cell_index(z, voxel_size, inverse)) - lo[2]
        key = (cx * extent[1] + cy) * extent[2] + cz
        row = row_of[key]
        if row < 0:
            row = m
            row_of[key] = m
            sums[row, 0] = 0.0 + x
            sums[row, 1] = 0.0 + y
            sums[row, 2] = 0.0 + z
            counts[row] = 1
            m += 1
        else:
            sums[row, 0] += x
            sums[row, 1] += y
            sums[row, 2] += z
            counts[row] += 1
    coords = np.empty((m, 3), np.int32)
    feats = np.empty((m, 3), np.float32)
    j = 0
    for key in range(num_cells):
        row = row_of[key]
        if row >= 0:
            xy = key // extent[2]
            coords[j, 0] = xy // extent[1] + lo[0]
            coords[j, 1] = xy % extent[1] + lo[1]
            coords[j, 2] = key % extent[2] + lo[2]
            c = np.float64(counts[row])
            for i in range(3):
                feats[j, i] = np.float32(sums[row, i] / c)
            j += 1
    return coords, feats


@numba.njit(cache=True, nogil=True)
def farthest_point_order(p, k, first):
    """Farthest point sampling of (N, 3) points from point ``first``: squared distances summed as
    (dx² + dy²) + dz² in the points' own precision (float32 for the sparse encoder's cells, as its
    torch loop; float64 for DP3's points, as :func:`dspv2.pointcloud.farthest_point_sample`), a
    running minimum, the first maximum on ties (``argmax``'s rule). Indices in pick order.

    Distances are kept in float64: a float32 distance converts exactly, so every comparison is the
    one the float32 arithmetic would make."""
    n = p.shape[0]
    chosen = np.empty(k, np.int64)
    dist = np.full(n, np.inf)
    far = first
    for j in range(k):
        chosen[j] = far
        best = -1.0
        nxt = 0
        for i in range(n):
            dx = p[i, 0] - p[far, 0]
            dy = p[i, 1] - p[far, 1]
            dz = p[i, 2] - p[far, 2]
            d = (dx * dx + dy * dy) + dz * dz
            if d < dist[i]:
                dist[i] = d
            if dist[i] > best:
                best = dist[i]
                nxt = i
        far = nxt
    return chosen


@numba.njit(cache=True, nogil=True)
def farthest_point_indices(p, k):
    """The sparse encoder's token selection: :func:`farthest_point_order` of float32 cells from
    cell 0 (unsorted; the caller sorts)."""
    return farthest_point_order(p, k, 0)
