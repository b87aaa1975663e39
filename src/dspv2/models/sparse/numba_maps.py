"""Coordinate maps of :mod:`.torch_sparse` compiled with numba, for CPU tensors.

Why: at batch 1 on a CPU, building a level's maps from ~25 small torch ops cost more than the
convolutions' own GEMMs (the stride-2 map ~1 ms and the 3x3x3 neighbour table ~0.8 ms per level
at 14 k voxels, loaded 2-core EPYC). These are single loops over the sites. They return exactly
the tensors of the torch code (same values, same dtypes); ``tests/test_sparse_encoder.py``
compares them. Used when :func:`dspv2.pointcloud_jit.available` (numba installed, DSPV2_JIT != 0).
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def down_map(idx, sx, sy, sz, max_span):
    """Stride-2 map of sorted sites ``idx (M, 4) int64`` [b, x, y, z] on an output grid whose
    padded extents are (sx, sy, sz): output sites (M', 4) sorted by key, the output row of each
    input row (M,), and the ``children (M', 8)`` table (input row per slot 4 kx + 2 ky + kz, M
    for none). A dense key table while the key range is at most ``max_span``, else a sort."""
    m = idx.shape[0]
    keys = np.empty(m, np.int64)
    for i in range(m):
        keys[i] = ((idx[i, 0] * sx + ((idx[i, 1] >> 1) + 1)) * sy + ((idx[i, 2] >> 1) + 1)) * sz + (
            (idx[i, 3] >> 1) + 1
        )
    lo = keys.min()
    span = keys.max() - lo + 1
    inverse = np.empty(m, np.int64)
    if span <= max_span:
        table = np.full(span, -1, np.int64)
        for i in range(m):
            table[keys[i] - lo] = 0
        n = 0
        for j in range(span):
            if table[j] == 0:
                table[j] = n
                n += 1
        for i in range(m):
            inverse[i] = table[keys[i] - lo]
    else:
        unique = np.unique(keys)
        n = unique.shape[0]
        inverse[:] = np.searchsorted(unique, keys)
    out = np.empty((n, 4), np.int64)
    children = np.full((n, 8), m, np.int64)
    for i in range(m):
        r = inverse[i]
        out[r, 0] = idx[i, 0]
        out[r, 1] = idx[i, 1] >> 1
        out[r, 2] = idx[i, 2] >> 1
        out[r, 3] = idx[i, 3] >> 1
        children[r, (idx[i, 1] & 1) * 4 + (idx[i, 2] & 1) * 2 + (idx[i, 3] & 1)] = i
    return out, inverse, children


@numba.njit(cache=True, nogil=True)
def neighbour_table(keys, deltas, margin):
    """(M, K) int32: the row of ``keys[i] + deltas[j]`` among the sorted unique ``keys`` (M where
    there is none), through a dense table over the key range widened by ``margin``."""
    m = keys.shape[0]
    lo = keys[0] - margin
    span = keys[m - 1] + margin - lo + 1
    table = np.full(span, m, np.int32)
    for i in range(m):
        table[keys[i] - lo] = i
    k = deltas.shape[0]
    out = np.empty((m, k), np.int32)
    for i in range(m):
        base = keys[i] - lo
        for j in range(k):
            out[i, j] = table[base + deltas[j]]
    return out
