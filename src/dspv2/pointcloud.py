"""Depth images to point clouds, crops, voxels and point sampling (reference §1.2).

DSPv2 turns the head camera's depth into points in the robot **base** frame, crops them to a box,
and quantizes them into 5 mm voxels whose features are the mean xyz (metres) of their points.
:func:`process_depth_to_voxels` is that whole chain; offline preprocessing and live evaluation both
call it, so a policy sees exactly the same kind of input in training and on the robot.

Differences from the authors' pipeline (all deliberate):

- One pass: unique ``floor(xyz / voxel_size)`` cells with the **mean** xyz per cell. The authors ran
  Open3D ``voxel_down_sample`` (means on a grid anchored at the cloud's minimum), then floored the
  means onto a grid anchored at 0 and kept the first of any duplicates; at evaluation they skipped
  the downsampling. Ours is one grid, in training and at evaluation.
- The crop happens before voxelization (cheaper; the box edges are multiples of the voxel size, so
  whole voxels are kept or dropped).
- Output order is deterministic: voxels sorted lexicographically by (x, y, z).

Also here: point sampling for the point-based baselines (DP3, WB-VIMA) and :func:`collate_voxels`,
which batches per-sample voxels into the sparse batch the encoder consumes **without ever dropping
an empty sample** (the authors' collate dropped them and shifted every later sample's batch index).

Conventions: camera frame is OpenCV (+z forward, +y down, +x right); ``T_base_cam`` maps camera
coordinates to base coordinates (``p_base = T_base_cam @ p_cam``); intrinsics are (fx, fy, cx, cy).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from dspv2 import pointcloud_jit

# ----------------------------------------------------------------------------- validation helpers


def _as_intrinsics(intrinsics: Any) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) from a length-4 sequence or a 3x3 camera matrix."""
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    if k.shape != (4,):
        raise ValueError(f"intrinsics must be (fx, fy, cx, cy) of shape (4,) or a 3x3 matrix, got {k.shape}")
    if not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {k.tolist()}")
    return float(k[0]), float(k[1]), float(k[2]), float(k[3])


def _as_transform(T: Any, name: str) -> np.ndarray:
    """A rigid (4, 4) transform, checked for shape, finiteness and a proper rotation."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) rigid transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation part is not a proper rotation (R R^T != I or det < 0)")
    return T


def _as_points(points: Any, name: str = "points") -> np.ndarray:
    """A (N, C >= 3) numeric array (not copied when already an ndarray)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"{name} must have shape (N, 3) or (N, C >= 3), got {points.shape}")
    if not (np.issubdtype(points.dtype, np.floating) or np.issubdtype(points.dtype, np.integer)):
        raise ValueError(f"{name} must be numeric, got dtype {points.dtype}")
    return points


def _as_vec3(value: Any, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"{name} must be 3 values (x, y, z), got shape {v.shape}")
    return v


def _as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


# ----------------------------------------------------------------------------- depth -> points


def _check_depth_args(
    depth: Any, max_depth: float, depth_scale: float, stride: int, rgb: Any
) -> tuple[np.ndarray, np.ndarray | None]:
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a single (H, W) image, got shape {depth.shape}")
    if depth.dtype == np.bool_ or not (
        np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)
    ):
        raise ValueError(f"depth must be integer (e.g. uint16 mm) or float metres, got dtype {depth.dtype}")
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0 metres, got {max_depth}")
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != depth.shape or rgb.ndim != 3:
            raise ValueError(f"rgb must have shape (H, W, C) = {depth.shape} + (C,), got {rgb.shape}")
    return depth, rgb


def depth_to_points(
    depth: np.ndarray,
    intrinsics: Any,
    max_depth: float = 3.0,
    depth_scale: float = 1000.0,
    stride: int = 1,
    rgb: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Unproject a depth image into camera-frame points (OpenCV pinhole model).

    Args:
        depth: (H, W) integer depth in ``1 / depth_scale`` metres (uint16 millimetres; 0 = invalid)
            or floating depth in metres (NaN / inf / <= 0 = invalid; ``depth_scale`` is ignored).
        intrinsics: (fx, fy, cx, cy) in pixels at the depth image's resolution (or a 3x3 matrix).
        max_depth: pixels deeper than this (metres) are dropped (Open3D's depth truncation).
        depth_scale: integer depth units per metre.
        stride: keep every ``stride``-th row and column (pixel coordinates stay those of the full
            image, so the geometry is unchanged; only the density drops).
        rgb: optional (H, W, C) image aligned with ``depth``; its values at the kept pixels are
            returned too.

    Returns:
        points (N, 3) float64 with X = (u - cx) Z / fx, Y = (v - cy) Z / fy, Z = depth, in row-major
        pixel order; and, if ``rgb`` is given, the (N, C) colours of those pixels.
    """
    depth, rgb = _check_depth_args(depth, max_depth, depth_scale, stride, rgb)
    fx, fy, cx, cy = _as_intrinsics(intrinsics)

    sub = depth[::stride, ::stride]
    rows, cols, z = _valid_pixels(sub, max_depth, depth_scale)
    v = rows.astype(np.float64) * stride
    u = cols.astype(np.float64) * stride
    points = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    if rgb is None:
        return points
    return points, rgb[::stride, ::stride][rows, cols]


def _max_depth_units(max_depth: float, depth_scale: float, dtype: np.dtype) -> int:
    """The largest integer depth d with d / depth_scale <= max_depth (clipped to ``dtype``)."""
    d = int(np.floor(max_depth * depth_scale))
    while (d + 1) / depth_scale <= max_depth:
        d += 1
    while d > 0 and d / depth_scale > max_depth:
        d -= 1
    return min(d, int(np.iinfo(dtype).max))


def _valid_pixels(depth: np.ndarray, max_depth: float, depth_scale: float) -> tuple[np.ndarray, ...]:
    """Rows, columns (row-major order) and z in metres (float64) of the pixels with 0 < z <= max_depth.

    Integer depth is tested before any conversion: d / scale <= max_depth exactly when d is at most
    :func:`_max_depth_units`, so only the kept pixels are converted to metres.
    """
    if np.issubdtype(depth.dtype, np.integer):
        valid = (depth > 0) & (depth <= _max_depth_units(max_depth, depth_scale, depth.dtype))
        z = depth[valid].astype(np.float64) / depth_scale
    else:
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
        z = depth[valid].astype(np.float64)
    rows, cols = np.nonzero(valid)
    return rows, cols, z


def _base_frame_columns(
    depth: np.ndarray,
    intrinsics: Any,
    T_base_cam: np.ndarray,
    max_depth: float,
    depth_scale: float,
    stride: int,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Base-frame x, y, z (three float64 arrays) of the valid pixels, and their rows and columns.

    ``p_base = z · (R · ray(u, v)) + t`` with ``R · ray = R[:, 0] (u - cx) / fx + R[:, 1] (v - cy) / fy
    + R[:, 2]`` split into a per-column and a per-row table, so each point costs two table look-ups
    and three flops per axis. Equal to :func:`depth_to_points` followed by the rigid transform up to
    the last bits of float64 rounding; no (N, 3) array is built.
    """
    sub = depth[::stride, ::stride]
    a_u, b_v, t = _ray_tables(sub.shape, stride, intrinsics, T_base_cam)
    rows, cols, z = _valid_pixels(sub, max_depth, depth_scale)
    xyz = []
    for i in range(3):
        along = a_u[i][cols]
        along += b_v[i][rows]
        along *= z
        along += t[i]
        xyz.append(along)
    return xyz, rows, cols


def _ray_tables(
    shape: tuple[int, ...], stride: int, intrinsics: Any, T_base_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column (3, W) and per-row (3, H) parts of ``R · ray(u, v)``, and t (3,), for a strided image.

    A pixel (row r, column c) with depth z lies at ``(a_u[:, c] + b_v[:, r]) * z + t`` in the base frame.
    """
    fx, fy, cx, cy = _as_intrinsics(intrinsics)
    T = _as_transform(T_base_cam, "T_base_cam")
    ray_u = (np.arange(shape[1], dtype=np.float64) * stride - cx) / fx
    ray_v = (np.arange(shape[0], dtype=np.float64) * stride - cy) / fy
    R, t = T[:3, :3], T[:3, 3]
    a_u = np.stack([R[i, 0] * ray_u for i in range(3)])
    b_v = np.stack([R[i, 1] * ray_v + R[i, 2] for i in range(3)])
    return a_u, b_v, np.ascontiguousarray(t)


def quantize_depth(depth: np.ndarray, depth_scale: float = 1000.0) -> np.ndarray:
    """Floating depth in metres (NaN / inf / <= 0 = invalid) -> uint16 in ``1 / depth_scale`` metres
    (0 = invalid, clipped at 65535 units); integer depth is returned unchanged.

    Episode files store depth this way (uint16 millimetres), so live inference quantizes a float
    depth image to the same grid before unprojecting it: the cache and the robot then produce the
    same voxels from the same scene (unquantized metres moved 2-4 % of the voxels across a cell
    boundary).
    """
    depth = np.asarray(depth)
    if not np.issubdtype(depth.dtype, np.floating):
        return depth
    units = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * depth_scale)
    return np.clip(units, 0, 65535).astype(np.uint16)


def depth_to_base_points(
    depth: np.ndarray,
    intrinsics: Any,
    T_base_cam: np.ndarray,
    max_depth: float = 3.0,
    depth_scale: float = 1000.0,
    stride: int = 1,
    rgb: np.ndarray | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """:func:`depth_to_points`, then mapped into the base frame by the (4, 4) ``T_base_cam``.

    Returns (N, 3) float64 base-frame points (and the (N, C) colours if ``rgb`` is given).
    """
    depth, rgb = _check_depth_args(depth, max_depth, depth_scale, stride, rgb)
    columns, rows, cols = _base_frame_columns(depth, intrinsics, T_base_cam, max_depth, depth_scale, stride)
    points = np.stack(columns, axis=1)
    if rgb is None:
        return points
    return points, rgb[::stride, ::stride][rows, cols]


# ----------------------------------------------------------------------------- crop / voxels


def crop_mask(points: np.ndarray, low: Any, high: Any) -> np.ndarray:
    """(N,) bool: True where ``low <= xyz <= high`` on every axis (inclusive, like Open3D's crop)."""
    points = _as_points(points)
    low, high = _as_vec3(low, "low"), _as_vec3(high, "high")
    if np.any(low > high):
        raise ValueError(f"crop box low {low.tolist()} must be <= high {high.tolist()} on every axis")
    return _box_mask([points[:, i] for i in range(3)], low, high)


def _box_mask(xyz: Sequence[np.ndarray], low: np.ndarray, high: np.ndarray) -> np.ndarray:
    keep = (xyz[0] >= low[0]) & (xyz[0] <= high[0])
    for i in (1, 2):
        keep &= (xyz[i] >= low[i]) & (xyz[i] <= high[i])
    return keep


def crop_box(points: np.ndarray, low: Any, high: Any) -> np.ndarray:
    """Keep the rows of (N, C >= 3) ``points`` whose xyz (first 3 columns) lie in the box.

    Extra columns (e.g. rgb) travel with their points, so ``crop_box(np.hstack([xyz, rgb]), ...)``
    keeps colours aligned. Use :func:`crop_mask` to crop several aligned arrays.
    """
    return np.asarray(points)[crop_mask(points, low, high)]


def voxelize(points: np.ndarray, voxel_size: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """Quantize points into voxels: unique cells and the mean of each cell's points.

    Args:
        points: (N, C >= 3); the first 3 columns are xyz in metres, further columns (rgb...) are
            averaged too.
        voxel_size: cell edge in metres.

    Returns:
        coords (M, 3) int32 = unique ``floor(xyz / voxel_size)`` (floor, so -0.1 mm is cell -1),
        sorted lexicographically by (x, y, z); feats (M, C) float32 = per-cell mean of the
        points' columns (xyz in metres first). Empty input gives (0, 3) and (0, C).
    """
    points = _as_points(points)
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
    n, c = points.shape
    if n == 0:
        return np.zeros((0, 3), np.int32), np.zeros((0, c), np.float32)
    pts = points.astype(np.float64, copy=False)
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or inf; drop them before voxelize (depth_to_points does)")
    return _voxelize_columns([pts[:, j] for j in range(c)], voxel_size)


# dense-grid voxelization (no sort) while the cloud's bounding grid has at most this many cells per
# point (plus a floor for small clouds): its bincount arrays then stay a small multiple of the input
DENSE_CELLS_PER_POINT = 4
DENSE_CELLS_MIN = 1 << 16


def _voxelize_columns(columns: Sequence[np.ndarray], voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`voxelize` on per-channel float64 arrays (x, y, z first; finite, at least one point).

    The cell key is lexicographic in (x, y, z) over the cloud's bounding grid. When that grid has
    at most ~4 cells per point (a 2 cm grid over a workspace crop), the cells are bins of one
    ``bincount`` per channel, with no sort (about 2x faster on a 1280x720 depth); otherwise one
    sort of an int64 per point that packs the key above the point's index. Either way the per-cell
    means are ``bincount`` sums over the points in input order: the same additions in the same
    order as a ``np.unique``-based voxelization (identical bits, same output order).
    """
    n = len(columns[0])
    cells = [np.floor(col / voxel_size) for col in columns[:3]]
    limit = np.iinfo(np.int32)
    if min(v.min() for v in cells) < limit.min or max(v.max() for v in cells) > limit.max:
        raise ValueError(f"points are too far out for int32 voxel coordinates at voxel_size {voxel_size}")
    cells = [v.astype(np.int64) for v in cells]
    lo = [int(v.min()) for v in cells]
    extent = [int(v.max()) - low + 1 for v, low in zip(cells, lo)]
    num_cells = extent[0] * extent[1] * extent[2]
    index_bits = max(1, (n - 1).bit_length())
    if num_cells < 2 ** (62 - index_bits):  # lexicographic cell key in one int64
        key = ((cells[0] - lo[0]) * extent[1] + (cells[1] - lo[1])) * extent[2] + (cells[2] - lo[2])
    if num_cells <= DENSE_CELLS_PER_POINT * n + DENSE_CELLS_MIN:
        counts = np.bincount(key, minlength=num_cells)
        occupied = np.flatnonzero(counts)
        feats = np.empty((len(occupied), len(columns)), np.float64)
        for j, col in enumerate(columns):
            feats[:, j] = np.bincount(key, weights=col, minlength=num_cells)[occupied]
        feats /= counts[occupied][:, None]
        xy, z = np.divmod(occupied, extent[2])
        x, y = np.divmod(xy, extent[1])
        coords = np.stack([x + lo[0], y + lo[1], z + lo[2]], axis=1)
        return coords.astype(np.int32), feats.astype(np.float32)
    if num_cells < 2 ** (62 - index_bits):
        packed = np.sort((key << index_bits) | np.arange(n, dtype=np.int64))
        order = packed & ((1 << index_bits) - 1)
        key = packed >> index_bits
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(key[1:], key[:-1], out=first[1:])
        xy, z = np.divmod(key[first], extent[2])
        x, y = np.divmod(xy, extent[1])
        coords = np.stack([x + lo[0], y + lo[1], z + lo[2]], axis=1)
    else:  # absurdly spread clouds: a stable lexicographic argsort of the cells
        order = np.lexsort((cells[2], cells[1], cells[0]))
        stacked = np.stack([v[order] for v in cells], axis=1)
        first = np.concatenate([[True], np.any(stacked[1:] != stacked[:-1], axis=1)])
        coords = stacked[first]
    starts = np.flatnonzero(first)
    m = len(starts)
    inverse = np.empty(n, dtype=np.int64)  # the cell of every point, in input order
    inverse[order] = np.cumsum(first) - 1
    feats = np.empty((m, len(columns)), np.float64)
    for j, col in enumerate(columns):  # a loop over channels, not points
        feats[:, j] = np.bincount(inverse, weights=col, minlength=m)
    feats /= np.diff(starts, append=n)[:, None]
    return coords.astype(np.int32), feats.astype(np.float32)


# ----------------------------------------------------------------------------- point sampling (baselines)


def random_sample(
    points: np.ndarray,
    n: int,
    rng: np.random.Generator | int | None = None,
    return_indices: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """``n`` random rows of (N, C) ``points``: without replacement when N >= n; otherwise every
    point once plus ``n - N`` repeats drawn with replacement (in shuffled order).

    Returns (n, C) points (and the (n,) int64 indices if ``return_indices``).
    """
    points = _as_points(points)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    num = len(points)
    if num == 0:
        raise ValueError(f"cannot sample {n} points from an empty cloud (points has shape {points.shape})")
    rng = _as_rng(rng)
    if num >= n:
        idx = rng.choice(num, size=n, replace=False)
    else:
        idx = rng.permutation(np.concatenate([np.arange(num), rng.integers(0, num, size=n - num)]))
    idx = idx.astype(np.int64)
    return (points[idx], idx) if return_indices else points[idx]


def farthest_point_sample(
    points: np.ndarray,
    n: int,
    start: int | np.random.Generator = 0,
    return_indices: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Farthest point sampling on xyz (the first 3 columns): each pick maximizes its distance to
    the points already picked. O(N n); each of the n iterations is one vectorized pass.

    Args:
        points: (N, C >= 3).
        n: number of samples. If n >= N, all N points are returned in FPS order and the order is
            repeated cyclically up to n rows (so the output always has n rows).
        start: index of the first pick, or a Generator to pick it at random.

    Returns (n, C) points (and the (n,) int64 indices if ``return_indices``).
    """
    points = _as_points(points)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    num = len(points)
    if num == 0:
        raise ValueError(f"cannot sample {n} points from an empty cloud (points has shape {points.shape})")
    if isinstance(start, np.random.Generator):
        first = int(start.integers(0, num))
    elif isinstance(start, (int, np.integer)) and 0 <= start < num:
        first = int(start)
    else:
        raise ValueError(f"start must be an index in [0, {num}) or a numpy Generator, got {start!r}")
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    k = min(n, num)
    from dspv2 import pointcloud_jit

    if pointcloud_jit.available():  # the same indices, ~10x faster (preprocessing DP3's cache)
        idx = pointcloud_jit.farthest_point_order(xyz, k, first)
    else:
        idx = np.empty(k, np.int64)
        min_dist = np.full(num, np.inf)
        far = first
        for i in range(k):
            idx[i] = far
            min_dist = np.minimum(min_dist, np.sum((xyz - xyz[far]) ** 2, axis=1))
            far = int(np.argmax(min_dist))
    if n > k:
        idx = np.resize(idx, n)
    return (points[idx], idx) if return_indices else points[idx]


# ----------------------------------------------------------------------------- the DSPv2 chain


@dataclass
class PointCloudConfig:
    """Depth-to-voxel settings (voxel size and depth scale: the authors' values, reference §1.2 / §12).

    ``crop_low`` / ``crop_high`` bound the kept region in the base frame (metres, inclusive).
    The box is the simulator's workspace, not the authors' (x <= 2 m, |y| <= 0.8 m, depth <= 3 m):
    the scenes put their targets up to 2.7 m ahead (a basket 1.5-2.5 m, a counter 1.8-2.4 m), and the
    authors' box hid the PickAndPlace basket on frame 0 in 1 episode in 6 and cut it in 4 of 6, so a
    policy could not see how far to drive. Set it to your own workspace for real data.
    ``pixel_stride`` > 1 subsamples the depth image before unprojection (faster, sparser).
    """

    crop_low: tuple[float, float, float] = (0.0, -1.0, -0.2)
    crop_high: tuple[float, float, float] = (3.0, 1.0, 1.5)
    voxel_size: float = 0.005
    max_depth: float = 3.5
    depth_scale: float = 1000.0
    pixel_stride: int = 1

    def __post_init__(self) -> None:
        self.crop_low = tuple(float(v) for v in self.crop_low)  # type: ignore[assignment]
        self.crop_high = tuple(float(v) for v in self.crop_high)  # type: ignore[assignment]
        if len(self.crop_low) != 3 or len(self.crop_high) != 3:
            raise ValueError(f"crop_low / crop_high need 3 values, got {self.crop_low} / {self.crop_high}")
        if not all(np.isfinite(self.crop_low + self.crop_high)):
            raise ValueError(f"crop box must be finite, got {self.crop_low} .. {self.crop_high}")
        if any(lo >= hi for lo, hi in zip(self.crop_low, self.crop_high)):
            raise ValueError(f"crop_low {self.crop_low} must be < crop_high {self.crop_high} on every axis")
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"voxel_size must be > 0 metres, got {self.voxel_size}")
        if not (np.isfinite(self.max_depth) and self.max_depth > 0):
            raise ValueError(f"max_depth must be > 0 metres, got {self.max_depth}")
        if not (np.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise ValueError(f"depth_scale must be > 0 (units per metre), got {self.depth_scale}")
        stride = self.pixel_stride
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"pixel_stride must be an integer >= 1, got {self.pixel_stride!r}")


def process_depth_to_voxels(
    depth: np.ndarray,
    intrinsics: Any,
    T_base_cam: np.ndarray,
    cfg: PointCloudConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth image -> base-frame points -> crop -> 5 mm voxels: DSPv2's 3D input, train and test.

    Returns coords (M, 3) int32 voxel indices and feats (M, 3) float32 mean xyz in metres (see
    :func:`voxelize`); M may be 0 (an empty crop), which the encoder handles. Integer depth goes
    through the compiled kernels of :mod:`dspv2.pointcloud_jit` when numba is installed (the same
    bits; 24 -> 7 ms for a 1280x720 image at 2 cm on a 2-core EPYC).
    """
    cfg = cfg or PointCloudConfig()
    depth, _ = _check_depth_args(depth, cfg.max_depth, cfg.depth_scale, cfg.pixel_stride, None)
    integer = np.issubdtype(depth.dtype, np.integer)
    max_units = _max_depth_units(cfg.max_depth, cfg.depth_scale, depth.dtype) if integer else 0
    if integer and pointcloud_jit.available() and max_units <= pointcloud_jit.MAX_TABLE_UNITS:
        stride = cfg.pixel_stride
        shape = ((depth.shape[0] + stride - 1) // stride, (depth.shape[1] + stride - 1) // stride)
        a_u, b_v, t = _ray_tables(shape, stride, intrinsics, T_base_cam)
        return pointcloud_jit.depth_voxels(
            np.ascontiguousarray(depth),
            stride,
            max_units,
            cfg.depth_scale,
            a_u,
            b_v,
            t,
            np.asarray(cfg.crop_low, np.float64),
            np.asarray(cfg.crop_high, np.float64),
            cfg.voxel_size,
            DENSE_CELLS_PER_POINT,
            DENSE_CELLS_MIN,
            _voxelize_columns,
        )
    xyz = _base_frame_columns(
        depth, intrinsics, T_base_cam, cfg.max_depth, cfg.depth_scale, cfg.pixel_stride
    )[0]
    keep = _box_mask(xyz, np.asarray(cfg.crop_low), np.asarray(cfg.crop_high))
    if not keep.any():
        return np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    return _voxelize_columns([v[keep] for v in xyz], cfg.voxel_size)


# ----------------------------------------------------------------------------- batching


class VoxelBatch(NamedTuple):
    """A sparse batch: coords (M, 4) int32 [batch_index, x, y, z], feats (M, C) float32, batch_size."""

    coords: Any  # torch.Tensor
    feats: Any  # torch.Tensor
    batch_size: int


def collate_voxels(samples: Sequence[tuple[Any, Any]]) -> VoxelBatch:
    """Stack per-sample (coords (Mi, 3), feats (Mi, C)) into one sparse batch.

    Sample i always gets batch index i, whether or not it has voxels: an empty sample contributes
    no rows but keeps its slot, so the voxels stay paired with that sample's images and actions.
    Accepts numpy arrays or torch tensors. Returns a :class:`VoxelBatch` of torch tensors.
    """
    import torch

    if len(samples) == 0:
        raise ValueError("collate_voxels needs at least one sample")
    coords_list, feats_list = [], []
    for i, item in enumerate(samples):
        if not isinstance(item, (tuple, list)) or len(item) != 2:
            raise ValueError(f"sample {i}: expected a (coords, feats) pair, got {type(item).__name__}")
        c, f = (x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x)) for x in item)
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"sample {i}: coords must have shape (M, 3), got {tuple(c.shape)}")
        if c.dtype.is_floating_point or c.dtype == torch.bool:
            raise ValueError(f"sample {i}: coords must be integer voxel indices, got {c.dtype}")
        if f.ndim != 2 or f.shape[0] != c.shape[0]:
            raise ValueError(f"sample {i}: feats must have shape ({c.shape[0]}, C), got {tuple(f.shape)}")
        batch_col = torch.full((c.shape[0], 1), i, dtype=torch.int32)
        coords_list.append(torch.cat([batch_col, c.to(torch.int32)], 1))
        feats_list.append(f.to(torch.float32))
    # the channel count comes from the non-empty samples; empty ones may have any (0, C)
    widths = {f.shape[1] for f in feats_list if f.shape[0] > 0} or {feats_list[0].shape[1]}
    if len(widths) != 1:
        raise ValueError(f"feats of different samples have different channel counts {sorted(widths)}")
    (channels,) = widths
    feats_list = [f if f.shape[1] == channels else f.reshape(0, channels) for f in feats_list]
    return VoxelBatch(torch.cat(coords_list, 0), torch.cat(feats_list, 0), len(samples))
