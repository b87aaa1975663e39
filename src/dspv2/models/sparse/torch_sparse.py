"""Pure-PyTorch sparse 3D convolution: the fallback backend and the tests' reference.

A sparse tensor is a set of active voxels ``indices (M, 4) = [b, x, y, z]`` (non-negative, in the
current level's units) with features ``(M, C)``. Rows are kept **sorted by a linear key and
unique**, so a neighbour lookup is one ``torch.searchsorted``. Each operator is
gather -> GEMM -> ``index_add_`` per kernel offset; autograd provides the backward pass.

The operators, with exactly the semantics of the spconv layers that :mod:`.layers` uses:

- :func:`subm_conv3d` — submanifold convolution, odd kernel k: outputs at the input sites,
  ``out[o] = sum_d W[d] x[o + d]`` for d in {-k//2 .. k//2}^3 (cross-correlation, like
  ``torch.nn.functional.conv3d`` with padding k//2 evaluated at the active sites; spconv's
  ``SubMConv3d``).
- :func:`down_conv3d` — kernel-2, stride-2 convolution: outputs at ``unique(floor(c / 2))``,
  ``out[o] = sum_{k in {0,1}^3} W[k] x[2 o + k]`` (spconv's ``SparseConv3d(k=2, s=2, p=0)``).
  Each input feeds exactly one output, so the output set is MinkowskiEngine's "sparse, not
  generative" strided coordinate set.
- :func:`sum_pool2` — the same coordinate map with an identity kernel: sums of the <= 8 children.

Weights use spconv's KRSC layout ``(C_out, k, k, k, C_in)``, kernel axes in (x, y, z) order, so
the two backends share one ``state_dict``.

Two formulations of the same operators:

- with autograd on (training): per kernel offset, gather the input rows that have a neighbour there,
  GEMM, scatter-add into the outputs (``index_add_``); memory stays O(M·C).
- without autograd (inference, any dtype, bf16 included): *output-stationary* gather-GEMM. Each
  level gets a neighbour table ``(M_out, K)`` (row of the input voxel at each kernel offset, or M_in
  for "none", which reads an appended zero row); a chunk of output rows gathers its ``K·C_in``
  inputs and runs one GEMM against the flattened weight. No scatter, no atomics, one large GEMM per
  chunk (what AMX / tensor cores want). Site lookups use a dense table over the level's key range
  when that range is small (a few times the voxel count; always true for one cropped camera cloud)
  and binary search otherwise; both give the same rows. Same sums as the autograd path up to the
  order of floating-point additions.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dspv2 import pointcloud_jit
from dspv2.models.fast_linear import can_pack, linear_packed, packed_matrix


@dataclass
class SparseTensor:
    """Active voxels, rows sorted by :func:`linear_key` and unique (mirrors spconv's attribute names).

    features (M, C); indices (M, 4) int64 [b, x, y, z] with 0 <= x < spatial_shape[0] etc.
    """

    features: Tensor
    indices: Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int
    pair_cache: dict = field(default_factory=dict)  # kernel size -> neighbour pairs (subm_pairs)

    def replace_feature(self, features: Tensor) -> SparseTensor:
        """Same sites (and cached neighbour pairs), new features."""
        if features.shape[0] != self.features.shape[0]:
            raise ValueError(f"features must keep {self.features.shape[0]} rows, got {features.shape[0]}")
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.pair_cache)

    @staticmethod
    def from_unsorted(
        features: Tensor, indices: Tensor, spatial_shape: tuple[int, int, int], batch_size: int
    ) -> SparseTensor:
        """Sort rows by key; duplicate coordinates are an error (merge them before)."""
        indices = indices.long()
        key = linear_key(indices, spatial_shape)
        key, order = torch.sort(key)
        if key.numel() > 1 and bool((key[1:] == key[:-1]).any()):
            raise ValueError("indices contain duplicate coordinates; merge duplicates first")
        return SparseTensor(features[order], indices[order], tuple(spatial_shape), batch_size)


def linear_key(indices: Tensor, spatial_shape: tuple[int, int, int]) -> Tensor:
    """int64 key per row, monotone in lexicographic (b, x, y, z) order.

    Each axis gets one cell of margin on both sides (extent S + 2, coordinate + 1), so keys of
    neighbours just outside the grid (-1 or S) never alias a real voxel.
    """
    sx, sy, sz = (int(s) + 2 for s in spatial_shape)
    i = indices.long()
    return ((i[:, 0] * sx + (i[:, 1] + 1)) * sy + (i[:, 2] + 1)) * sz + (i[:, 3] + 1)


def kernel_offsets(kernel_size: int) -> Tensor:
    """(k^3, 3) int64 offsets in the order of the KRSC weight's flattened kernel axes (x, y, z)."""
    r = range(-(kernel_size // 2), kernel_size // 2 + 1)
    return torch.tensor(list(itertools.product(r, r, r)), dtype=torch.int64)


def downsample_indices(
    indices: Tensor, spatial_shape: tuple[int, int, int]
) -> tuple[Tensor, Tensor, tuple[int, int, int]]:
    """Coordinate map of a stride-2 level: ``unique(floor(c / 2))`` (sorted by key).

    Returns out_indices (M', 4) int64, inverse (M,) int64 (the output row of each input row) and
    the output spatial shape ceil(S / 2).
    """
    m = _down_map(indices, spatial_shape)
    return m.out_indices, m.inverse, m.out_shape


# ----------------------------------------------------------------------------- site lookup

# A dense key table is used while it has at most max(_DENSE_MIN, _DENSE_PER_SITE * M) entries (and
# never more than _DENSE_MAX): its fill costs O(range), a binary search O(M log M) random reads.
_DENSE_MIN, _DENSE_PER_SITE, _DENSE_MAX = 1 << 22, 256, 1 << 25
_GATHER_CHUNK = 1 << 20  # elements of one gathered (rows, K * C_in) block of the gather-GEMM


def _dense_span_limit(num_sites: int) -> int:
    """The largest key range a dense table is built for, for ``num_sites`` keys."""
    return min(_DENSE_MAX, max(_DENSE_MIN, _DENSE_PER_SITE * num_sites))


def _dense_range_ok(span: int, num_sites: int) -> bool:
    return span <= _dense_span_limit(num_sites)


class KeyIndex:
    """Row of a key among sorted unique ``keys`` (``len(keys)`` where absent).

    ``margin``: queries may lie up to this far outside [keys[0], keys[-1]] (the dense table covers it).
    Rows come back as int32 from the dense table (int64 from the search); both index ``index_select``.
    """

    def __init__(self, keys: Tensor, margin: int = 0) -> None:
        self.keys, self.n = keys, keys.numel()
        self.table: Tensor | None = None
        self.lo = int(keys[0]) - margin if self.n else 0
        if self.n == 0:
            return
        span = int(keys[-1]) + margin - self.lo + 1
        if _dense_range_ok(span, self.n):
            self.table = torch.full((span,), self.n, dtype=torch.int32, device=keys.device)
            self.table[keys - self.lo] = torch.arange(self.n, dtype=torch.int32, device=keys.device)

    def rows(self, queries: Tensor) -> Tensor:
        """Rows of ``queries`` (any shape, each within ``margin`` of the key range), ``n`` where absent."""
        if self.n == 0:
            return torch.zeros_like(queries)
        if self.table is not None:
            q = (queries - self.lo).to(torch.int32)
            return self.table.index_select(0, q.reshape(-1)).view(queries.shape)
        flat = queries.reshape(-1)
        pos = torch.searchsorted(self.keys, flat).clamp_max(self.n - 1)
        return torch.where(self.keys[pos] == flat, pos, self.n).reshape(queries.shape)

    def neighbours(self, deltas: Tensor) -> Tensor:
        """(n, len(deltas)): the row of ``keys[i] + deltas[j]`` (deltas within ``margin``)."""
        if self.table is None or self.n == 0:
            return self.rows(self.keys[:, None] + deltas[None, :])
        q = (self.keys - self.lo).to(torch.int32)[:, None] + deltas.to(torch.int32)[None, :]
        return self.table.index_select(0, q.view(-1)).view(q.shape)


def _unique_sorted(keys: Tensor) -> Tensor:
    """Sorted unique values of an int64 tensor: an occupancy table over the range when it is small."""
    if keys.numel() == 0:
        return keys
    lo, hi = int(keys.min()), int(keys.max())
    if _dense_range_ok(hi - lo + 1, keys.numel()):
        occupied = torch.zeros(hi - lo + 1, dtype=torch.bool, device=keys.device)
        occupied[keys - lo] = True
        return occupied.nonzero().squeeze(1) + lo
    return torch.unique(keys, sorted=True)


@dataclass
class DownMap:
    """A stride-2 coordinate map: output sites, the output row of each input row, and the
    ``children (M', 8)`` table (input row at kernel slot 4 kx + 2 ky + kz, or M for none)."""

    out_indices: Tensor
    inverse: Tensor
    children: Tensor
    out_shape: tuple[int, int, int]


def _down_map(indices: Tensor, spatial_shape: tuple[int, int, int]) -> DownMap:
    i = indices.long()
    out_shape = tuple((int(s) + 1) // 2 for s in spatial_shape)
    if i.device.type == "cpu" and i.shape[0] and pointcloud_jit.available():
        from dspv2.models.sparse import numba_maps

        sx, sy, sz = (s + 2 for s in out_shape)
        out, inverse, children = numba_maps.down_map(
            i.contiguous().numpy(), sx, sy, sz, _dense_span_limit(i.shape[0])
        )
        return DownMap(
            torch.from_numpy(out), torch.from_numpy(inverse), torch.from_numpy(children), out_shape
        )  # type: ignore[arg-type]
    half = torch.cat([i[:, :1], i[:, 1:] >> 1], dim=1)  # floor(c / 2), also for c < 0
    half_key = linear_key(half, out_shape)  # type: ignore[arg-type]
    keys = _unique_sorted(half_key)
    inverse = KeyIndex(keys).rows(half_key).long()
    out = torch.empty((keys.shape[0], 4), dtype=torch.int64, device=i.device)
    out[inverse] = half
    parity = i[:, 1:] & 1
    slot = parity[:, 0] * 4 + parity[:, 1] * 2 + parity[:, 2]
    children = torch.full((keys.shape[0] * 8,), i.shape[0], dtype=torch.int64, device=i.device)
    children[inverse * 8 + slot] = torch.arange(i.shape[0], device=i.device)
    return DownMap(out, inverse, children.view(-1, 8), out_shape)  # type: ignore[arg-type]


def down_map(x: SparseTensor) -> DownMap:
    """The stride-2 map of ``x`` (cached on it)."""
    cached = x.pair_cache.get("down")
    if cached is None:
        cached = x.pair_cache["down"] = _down_map(x.indices, x.spatial_shape)
    return cached


def subm_neighbors(x: SparseTensor, kernel_size: int) -> Tensor:
    """(M, k^3) int64: the row of the site at each kernel offset (KRSC order), M where there is none."""
    name = ("neighbors", kernel_size)
    cached = x.pair_cache.get(name)
    if cached is not None:
        return cached
    keys = linear_key(x.indices, x.spatial_shape)
    sy, sz = int(x.spatial_shape[1]) + 2, int(x.spatial_shape[2]) + 2
    off = kernel_offsets(kernel_size).to(keys.device)
    deltas = (off[:, 0] * sy + off[:, 1]) * sz + off[:, 2]
    margin = int(deltas.abs().max())
    n = keys.numel()
    if (
        keys.device.type == "cpu"
        and n
        and _dense_range_ok(int(keys[-1]) - int(keys[0]) + 2 * margin + 1, n)
        and pointcloud_jit.available()
    ):
        from dspv2.models.sparse import numba_maps

        table = torch.from_numpy(
            numba_maps.neighbour_table(keys.contiguous().numpy(), deltas.numpy(), margin)
        )
    else:
        table = KeyIndex(keys, margin=margin).neighbours(deltas)
    x.pair_cache[name] = table
    return table


def gather_gemm(features: Tensor, table: Tensor, weight: Tensor, owner: nn.Module | None = None) -> Tensor:
    """``out[o] = sum_j W_j · features[table[o, j]]`` (rows equal to M read zeros).

    features (M, C_in); table (M_out, K) int64; weight (C_out, K, C_in) or its KRSC form. One GEMM
    per chunk of output rows against the flattened weight; works in any floating dtype. With an
    ``owner`` (the conv module) the CPU's GEMMs run on a packed copy of the weight cached there
    (:mod:`dspv2.models.fast_linear`; same products, float rounding aside).
    """
    m, c = features.shape
    k = table.shape[1]
    packed = None
    if owner is not None and can_pack(features, weight, weight.shape[0] * k):
        packed = packed_matrix(owner, "gather_gemm:packed", weight)
    w = weight.reshape(weight.shape[0], k * c).t()
    padded = torch.cat([features, features.new_zeros((1, c))])
    out = features.new_empty((table.shape[0], weight.shape[0]))
    step = max(1, _GATHER_CHUNK // (k * c))
    for start in range(0, table.shape[0], step):
        rows = table[start : start + step]
        cols = padded.index_select(0, rows.reshape(-1)).view(rows.shape[0], k * c)
        if packed is not None:
            out[start : start + step] = linear_packed(cols, packed)
        else:
            torch.mm(cols, w, out=out[start : start + step])
    return out


def _check_weight(x: SparseTensor, weight: Tensor, kernel_size: int) -> None:
    expect = (kernel_size,) * 3 + (x.features.shape[1],)
    if weight.ndim != 5 or tuple(weight.shape[1:]) != expect:
        raise ValueError(
            f"weight must have shape (C_out, {', '.join(map(str, expect))}), got {tuple(weight.shape)}"
        )


def subm_pairs(x: SparseTensor, kernel_size: int) -> list[tuple[Tensor, Tensor] | None]:
    """Per kernel offset, the (in_rows, out_rows) pairs with ``indices[in] = indices[out] + d``.

    The centre offset is ``None`` (identity). Cached on the tensor (shared by ``replace_feature``)
    so several submanifold convs at one resolution look neighbours up once.
    """
    cached = x.pair_cache.get(kernel_size)
    if cached is not None:
        return cached
    keys = linear_key(x.indices, x.spatial_shape)
    sy, sz = int(x.spatial_shape[1]) + 2, int(x.spatial_shape[2]) + 2
    pairs: list[tuple[Tensor, Tensor] | None] = []
    centre = kernel_size**3 // 2
    for j, (dx, dy, dz) in enumerate(kernel_offsets(kernel_size).tolist()):
        if j == centre or keys.numel() == 0:
            pairs.append(None)
            continue
        # the key is linear in the coordinates (one cell of margin per side), so key(c + d) = key(c) + delta
        qkey = keys + ((dx * sy + dy) * sz + dz)
        pos = torch.searchsorted(keys, qkey).clamp_max(keys.shape[0] - 1)
        out_rows = (keys[pos] == qkey).nonzero().squeeze(1)
        pairs.append((pos[out_rows], out_rows))
    x.pair_cache[kernel_size] = pairs
    return pairs


def subm_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None = None, owner: nn.Module | None = None
) -> SparseTensor:
    """Submanifold convolution; weight (C_out, k, k, k, C_in) with k odd. Output sites = input sites.
    ``owner``: the module to cache the inference GEMM's packed weight on (see :func:`gather_gemm`)."""
    k = weight.shape[1]
    if k % 2 != 1:
        raise ValueError(f"submanifold kernel size must be odd, got {k}")
    _check_weight(x, weight, k)
    feats = x.features
    if not torch.is_grad_enabled():
        out = gather_gemm(feats, subm_neighbors(x, k), weight, owner)
        return x.replace_feature(out if bias is None else out + bias)
    w = weight.reshape(weight.shape[0], k**3, weight.shape[-1])  # (C_out, K, C_in)
    out = feats @ w[:, k**3 // 2].t()
    for j, pair in enumerate(subm_pairs(x, k)):
        if pair is not None and pair[1].numel():
            in_rows, out_rows = pair
            out.index_add_(0, out_rows, feats.index_select(0, in_rows) @ w[:, j].t())
    if bias is not None:
        out = out + bias
    return x.replace_feature(out)


def down_conv3d(
    x: SparseTensor, weight: Tensor, bias: Tensor | None = None, owner: nn.Module | None = None
) -> SparseTensor:
    """Kernel-2 stride-2 convolution; weight (C_out, 2, 2, 2, C_in). Output sites unique(floor(c / 2)).
    ``owner``: as in :func:`subm_conv3d`."""
    _check_weight(x, weight, 2)
    feats, idx = x.features, x.indices
    m = down_map(x)
    out_idx, inverse, out_shape = m.out_indices, m.inverse, m.out_shape
    if not torch.is_grad_enabled():
        out = gather_gemm(feats, m.children, weight, owner)
        out = out if bias is None else out + bias
        return SparseTensor(out, out_idx, out_shape, x.batch_size)
    w = weight.reshape(weight.shape[0], 8, weight.shape[-1])  # kernel index = 4 kx + 2 ky + kz
    parity = idx[:, 1:] - 2 * torch.div(idx[:, 1:], 2, rounding_mode="floor")
    kidx = parity[:, 0] * 4 + parity[:, 1] * 2 + parity[:, 2]
    order = torch.argsort(kidx, stable=True)
    counts = torch.bincount(kidx, minlength=8).tolist()
    out = feats.new_zeros((out_idx.shape[0], weight.shape[0]))
    for j, rows in enumerate(torch.split(order, counts)):
        if rows.numel():
            out.index_add_(0, inverse[rows], feats.index_select(0, rows) @ w[:, j].t())
    if bias is not None:
        out = out + bias
    return SparseTensor(out, out_idx, out_shape, x.batch_size)


def sum_pool2(features: Tensor, indices: Tensor, spatial_shape: tuple[int, int, int]):
    """Sum pooling, kernel 2 stride 2 (ME's ``MinkowskiSumPooling``): backend-independent.

    Returns (pooled features (M', C), out_indices (M', 4) int64 sorted by key, out spatial shape).
    """
    m = _down_map(indices, spatial_shape)
    out_idx, inverse, out_shape = m.out_indices, m.inverse, m.out_shape
    pooled = features.new_zeros((out_idx.shape[0], features.shape[1])).index_add(0, inverse, features)
    return pooled, out_idx, out_shape
