"""Depth unprojection, crop, voxelization, point sampling and sparse collation."""

import numpy as np
import pytest
import torch

from dspv2 import pointcloud_jit
from dspv2.configs import ConfigError, from_dict
from dspv2.geometry import invert_transform, pose_to_matrix, quat_from_axis_angle, transform_points
from dspv2.pointcloud import (
    PointCloudConfig,
    collate_voxels,
    crop_box,
    crop_mask,
    depth_to_base_points,
    depth_to_points,
    farthest_point_sample,
    process_depth_to_voxels,
    random_sample,
    voxelize,
)

H, W = 48, 64
K = (60.0, 62.0, 31.5, 23.25)  # fx, fy, cx, cy


def _T_base_cam() -> np.ndarray:
    """A camera 1.2 m up, pitched down and yawed: nothing axis-aligned."""
    q = quat_from_axis_angle(np.array([0.3, -0.8, 0.5]), 2.1)
    return pose_to_matrix(np.concatenate([[0.4, -0.1, 1.2], q]))


def _plane_depth(normal: np.ndarray, dist: float) -> np.ndarray:
    """Float depth (metres) of the plane {p : n . p = dist} in the camera frame, per pixel."""
    fx, fy, cx, cy = K
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    return dist / (rays @ normal)


PLANE_N = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])  # tilted, facing the camera
PLANE_D = 1.1


def test_known_pixel_unprojects_with_opencv_convention():
    depth = np.zeros((H, W), np.uint16)
    depth[10, 50] = 1500  # row v=10, column u=50, 1.5 m
    (p,) = depth_to_points(depth, K)
    fx, fy, cx, cy = K
    np.testing.assert_allclose(p, [(50 - cx) * 1.5 / fx, (10 - cy) * 1.5 / fy, 1.5])


def test_tilted_plane_lands_on_the_plane_in_the_base_frame():
    depth = _plane_depth(PLANE_N, PLANE_D)
    T = _T_base_cam()
    pts = depth_to_base_points(depth, K, T)
    assert pts.shape == (H * W, 3)
    # the plane moved into the base frame: n_b = R n, d_b = d + n_b . t
    n_b = T[:3, :3] @ PLANE_N
    d_b = PLANE_D + n_b @ T[:3, 3]
    np.testing.assert_allclose(pts @ n_b, d_b, atol=1e-9)
    # and mapping back gives the camera-frame points
    back = transform_points(invert_transform(T), pts)
    np.testing.assert_allclose(back, depth_to_points(depth, K), atol=1e-9)


def test_uint16_millimetres_and_float_metres_agree():
    mm = np.round(_plane_depth(PLANE_N, PLANE_D) * 1000).astype(np.uint16)
    a = depth_to_base_points(mm, K, _T_base_cam())
    b = depth_to_base_points(mm.astype(np.float32) / 1000.0, K, _T_base_cam())
    np.testing.assert_allclose(a, b, atol=1e-6)
    # millimetre rounding keeps points within ~1 mm of the plane
    n_b = _T_base_cam()[:3, :3] @ PLANE_N
    assert np.abs(a @ n_b - (PLANE_D + n_b @ _T_base_cam()[:3, 3])).max() < 1.5e-3


def test_invalid_far_and_nonfinite_pixels_are_dropped():
    depth = np.full((H, W), 2.0)
    depth[0, :] = 0.0
    depth[1, :5] = np.nan
    depth[2, :7] = np.inf
    depth[3, :2] = -1.0
    depth[4, :3] = 3.5  # beyond max_depth
    pts = depth_to_points(depth, K, max_depth=3.0)
    assert len(pts) == H * W - W - 5 - 7 - 2 - 3
    assert np.all(np.isfinite(pts)) and np.all(pts[:, 2] == 2.0)
    mm = np.full((H, W), 2000, np.uint16)
    mm[5:, :] = 0
    assert len(depth_to_points(mm, K)) == 5 * W


def test_pixel_stride_keeps_the_full_image_geometry():
    depth = _plane_depth(PLANE_N, PLANE_D)
    full = depth_to_points(depth, K).reshape(H, W, 3)
    sub = depth_to_points(depth, K, stride=3)
    np.testing.assert_allclose(sub, full[::3, ::3].reshape(-1, 3))


def test_rgb_stays_aligned_with_kept_pixels():
    depth = np.zeros((H, W), np.uint16)
    depth[7, 9] = depth[20, 30] = 1000
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[7, 9] = (1, 2, 3)
    rgb[20, 30] = (4, 5, 6)
    pts, colours = depth_to_points(depth, K, rgb=rgb)
    assert pts.shape == (2, 3)
    np.testing.assert_array_equal(colours, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: depth_to_points(np.zeros((2, H, W)), K), "depth"),
        (lambda: depth_to_points(np.zeros((H, W), bool), K), "depth"),
        (lambda: depth_to_points(np.zeros((H, W)), (1.0, 2.0, 3.0)), "intrinsics"),
        (lambda: depth_to_points(np.zeros((H, W)), (0.0, 2.0, 3.0, 4.0)), "intrinsics"),
        (lambda: depth_to_points(np.zeros((H, W)), K, stride=0), "stride"),
        (lambda: depth_to_base_points(np.zeros((H, W)), K, np.eye(4)[:3]), "T_base_cam"),
        (lambda: depth_to_base_points(np.zeros((H, W)), K, np.diag([1.0, 1.0, -1.0, 1.0])), "T_base_cam"),
        (lambda: voxelize(np.zeros((5, 2))), "points"),
        (lambda: voxelize(np.zeros((5, 3)), voxel_size=0.0), "voxel_size"),
        (lambda: voxelize(np.array([[0.0, np.nan, 0.0]])), "NaN"),
        (lambda: crop_box(np.zeros((4, 3)), (0, 0), (1, 1, 1)), "low"),
    ],
)
def test_bad_inputs_raise_clear_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_crop_is_inclusive_and_keeps_extra_channels():
    pts = np.array([[0.0, 0.0, 0.0, 7], [1.0, 1.0, 1.0, 8], [1.0001, 0.5, 0.5, 9], [0.5, -0.1, 0.5, 10]])
    out = crop_box(pts, (0, 0, 0), (1, 1, 1))
    np.testing.assert_array_equal(out[:, 3], [7, 8])
    np.testing.assert_array_equal(crop_mask(pts, (0, 0, 0), (1, 1, 1)), [True, True, False, False])


def test_voxelize_merges_duplicates_with_mean_and_floors_negatives():
    vs = 0.01
    pts = np.array(
        [
            [0.001, 0.002, 0.003],
            [0.009, 0.004, 0.001],  # same cell (0, 0, 0) as the first
            [-0.0001, 0.0, 0.0],  # floor -> cell (-1, 0, 0), not 0
            [0.015, -0.025, 0.0],  # cell (1, -3, 0)
            [-0.0001, 0.005, 0.0099],  # cell (-1, 0, 0) again
        ]
    )
    coords, feats = voxelize(pts, vs)
    assert coords.dtype == np.int32 and feats.dtype == np.float32
    np.testing.assert_array_equal(coords, [[-1, 0, 0], [0, 0, 0], [1, -3, 0]])  # lexicographic
    np.testing.assert_allclose(feats[0], pts[[2, 4]].mean(0), atol=1e-7)
    np.testing.assert_allclose(feats[1], pts[[0, 1]].mean(0), atol=1e-7)
    np.testing.assert_allclose(feats[2], pts[3], atol=1e-7)
    np.testing.assert_array_equal(coords, np.floor(feats / vs))  # every mean lies in its own cell


def test_voxelize_averages_extra_channels_and_handles_empty():
    pts = np.array([[0.001, 0, 0, 10.0], [0.002, 0, 0, 20.0]])
    coords, feats = voxelize(pts, 0.005)
    assert coords.shape == (1, 3) and feats.shape == (1, 4) and feats[0, 3] == 15.0
    coords, feats = voxelize(np.zeros((0, 3)))
    assert coords.shape == (0, 3) and coords.dtype == np.int32
    assert feats.shape == (0, 3) and feats.dtype == np.float32


def test_voxelize_matches_bruteforce_on_random_cloud():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.05, 0.05, (3000, 3))
    coords, feats = voxelize(pts, 0.01)
    cells = np.floor(pts / 0.01).astype(int)
    expected = sorted({tuple(c) for c in cells})
    np.testing.assert_array_equal(coords, expected)
    for c, f in zip(coords[::37], feats[::37]):
        np.testing.assert_allclose(f, pts[np.all(cells == c, axis=1)].mean(0), atol=1e-6)


def _cube_with_inner_points(rng):
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    inner = rng.uniform(0.3, 0.7, (200, 3))
    return np.concatenate([inner[:100], corners, inner[100:]])


def test_farthest_point_sampling_picks_cube_corners_first():
    pts = _cube_with_inner_points(np.random.default_rng(0))
    corner_ids = set(range(100, 108))
    out, idx = farthest_point_sample(pts, 8, start=100, return_indices=True)
    assert set(idx.tolist()) == corner_ids
    assert idx[1] == 107  # the opposite corner of (0, 0, 0) is (1, 1, 1)
    np.testing.assert_array_equal(out, pts[idx])
    _, idx = farthest_point_sample(pts, 8, start=np.random.default_rng(3), return_indices=True)
    assert len(corner_ids & set(idx.tolist())) >= 7  # a random (inner) start, then the corners


def test_farthest_point_sampling_with_n_at_least_n_points():
    pts = np.random.default_rng(0).normal(size=(10, 6))
    out, idx = farthest_point_sample(pts, 25, return_indices=True)
    assert out.shape == (25, 6)
    assert sorted(idx[:10].tolist()) == list(range(10))  # every point once, then repeats
    np.testing.assert_array_equal(idx[10:20], idx[:10])
    with pytest.raises(ValueError, match="empty"):
        farthest_point_sample(np.zeros((0, 3)), 4)


@pytest.mark.skipif(not pointcloud_jit.HAVE_NUMBA, reason="numba not installed")
def test_farthest_point_sampling_compiled_equals_numpy(monkeypatch):
    """DP3's points: the compiled loop picks the same indices in the same order as numpy's, ties
    (duplicated points, an equidistant grid) included, from any start."""
    rng = np.random.default_rng(1)
    cloud = rng.normal(size=(3000, 6)).astype(np.float32)
    cloud[1500:2000, :3] = cloud[:500, :3]  # exact duplicates: equal distances
    grid = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), -1).reshape(-1, 3)  # many equidistant points
    for pts, n, start in [(cloud, 512, 7), (cloud, 3500, 0), (grid, 100, 5), (grid[:4], 3, 1)]:
        monkeypatch.setenv("DSPV2_JIT", "1")
        _, fast = farthest_point_sample(pts, n, start=start, return_indices=True)
        monkeypatch.setenv("DSPV2_JIT", "0")
        _, slow = farthest_point_sample(pts, n, start=start, return_indices=True)
        np.testing.assert_array_equal(fast, slow)
        assert len(fast) == n


def test_random_sample_with_and_without_replacement():
    pts = np.arange(30.0).reshape(10, 3)
    out, idx = random_sample(pts, 6, rng=0, return_indices=True)
    assert out.shape == (6, 3) and len(set(idx.tolist())) == 6
    np.testing.assert_array_equal(out, pts[idx])
    _, idx = random_sample(pts, 25, rng=0, return_indices=True)
    assert len(idx) == 25 and set(idx.tolist()) == set(range(10))  # all points kept, then repeats
    a = random_sample(pts, 6, rng=np.random.default_rng(5))
    b = random_sample(pts, 6, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)


def test_point_cloud_config_validation():
    cfg = PointCloudConfig()
    assert cfg.crop_low == (0.0, -1.0, -0.2) and cfg.crop_high == (3.0, 1.0, 1.5) and cfg.voxel_size == 0.005
    for bad in (
        {"crop_low": (0.0, 0.0, 0.0), "crop_high": (1.0, 0.0, 1.0)},
        {"crop_low": (0.0, 0.0)},
        {"voxel_size": 0.0},
        {"voxel_size": -1.0},
        {"max_depth": 0.0},
        {"depth_scale": -5.0},
        {"pixel_stride": 0},
    ):
        with pytest.raises(ValueError):
            PointCloudConfig(**bad)
    with pytest.raises(ConfigError, match="crop_low"):
        from_dict(PointCloudConfig, {"crop_low": [3, 0, 0]})
    assert from_dict(PointCloudConfig, {"voxel_size": 0.01}).voxel_size == 0.01


def test_process_depth_to_voxels_crops_in_the_base_frame():
    depth = _plane_depth(PLANE_N, PLANE_D)
    T = _T_base_cam()
    cfg = PointCloudConfig(crop_low=(-5.0, -5.0, 0.0), crop_high=(5.0, 5.0, 0.6), voxel_size=0.02)
    coords, feats = process_depth_to_voxels(depth, K, T, cfg)
    pts = depth_to_base_points(depth, K, T)
    inside = pts[(pts[:, 2] >= 0.0) & (pts[:, 2] <= 0.6)]
    assert 0 < len(coords) <= len(inside) < len(pts)
    assert feats[:, 2].min() >= 0.0 and feats[:, 2].max() <= 0.6 + 1e-6
    np.testing.assert_array_equal(coords, voxelize(inside, 0.02)[0])
    np.testing.assert_array_equal(coords, np.floor(feats / 0.02))


def test_collate_keeps_empty_samples_aligned():
    a = (np.array([[1, 2, 3], [4, 5, 6]]), np.ones((2, 3), np.float32))
    empty = (np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32))
    b = (torch.tensor([[7, 8, 9]]), torch.full((1, 3), 2.0))
    batch = collate_voxels([empty, a, empty, b, empty])
    assert batch.batch_size == 5
    assert batch.coords.dtype == torch.int32 and batch.feats.dtype == torch.float32
    assert batch.coords[:, 0].tolist() == [1, 1, 3]
    assert batch.coords[:, 1:].tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]]
    assert batch.feats[:, 0].tolist() == [1.0, 1.0, 2.0]
    only_empty = collate_voxels([empty, empty])
    assert only_empty.coords.shape == (0, 4) and only_empty.feats.shape == (0, 3)
    assert only_empty.batch_size == 2


def test_collate_rejects_inconsistent_samples():
    with pytest.raises(ValueError, match="channel"):
        collate_voxels([(np.zeros((1, 3), int), np.zeros((1, 3))), (np.zeros((1, 3), int), np.zeros((1, 6)))])
    with pytest.raises(ValueError, match="coords"):
        collate_voxels([(np.zeros((2, 3)), np.zeros((2, 3)))])
    with pytest.raises(ValueError, match="feats"):
        collate_voxels([(np.zeros((2, 3), int), np.zeros((3, 3)))])
    with pytest.raises(ValueError, match="at least one"):
        collate_voxels([])


def _reference_depth_to_voxels(depth, intrinsics, T, cfg):
    """The straightforward chain the vectorized one replaced: (N, 3) points, matmul, crop, np.unique."""
    fx, fy, cx, cy = intrinsics
    z = depth.astype(np.float64) / cfg.depth_scale
    v, u = np.nonzero((z > 0) & (z <= cfg.max_depth))
    z = z[v, u]
    cam = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1)
    base = cam @ T[:3, :3].T + T[:3, 3]
    base = base[np.all((base >= cfg.crop_low) & (base <= cfg.crop_high), axis=1)]
    cells = np.floor(base / cfg.voxel_size).astype(np.int64)
    coords, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    feats = np.stack([np.bincount(inverse, weights=base[:, j]) for j in range(3)], 1) / counts[:, None]
    return coords, feats


@pytest.mark.parametrize("voxel_size", [0.005, 0.01, 0.02])
def test_full_resolution_head_depth_matches_the_reference_chain(voxel_size):
    """A 1280x720 floor-and-table depth image (the benchmark's scene): same voxels, same means
    (5 mm and 1 cm take the sort path, 2 cm the dense-grid path)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from common import synthetic_head_depth

    scene = synthetic_head_depth()
    cfg = PointCloudConfig(voxel_size=voxel_size)
    coords, feats = process_depth_to_voxels(scene["depth"], scene["intrinsics"], scene["T_base_cam"], cfg)
    ref_coords, ref_feats = _reference_depth_to_voxels(
        scene["depth"], scene["intrinsics"], scene["T_base_cam"], cfg
    )
    assert len(coords) > 10_000
    np.testing.assert_array_equal(coords, ref_coords)
    # float32 features: half an ulp is 1.2e-7 for the metres in [2, 4) that the 3 m crop keeps
    np.testing.assert_allclose(feats, ref_feats, rtol=0, atol=1.25e-7)


def test_dense_grid_and_sort_paths_give_identical_bits(monkeypatch):
    """The two ways of finding the cells (bincount over the bounding grid, or one sort) must agree to
    the bit, so that a cache and live inference never differ by which path a cloud happened to take."""
    import dspv2.pointcloud as pc

    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.normal(0.0, 0.3, (20000, 3)), rng.uniform(-1, 1, (500, 3)) + 0.004])
    pts = np.hstack([pts, rng.uniform(0, 1, (len(pts), 3))])  # extra channels are averaged too
    columns = [pts[:, j].copy() for j in range(6)]
    cells = np.floor(pts[:, :3] / 0.05).astype(np.int64)
    grid = np.prod(cells.max(0) - cells.min(0) + 1)
    assert grid <= pc.DENSE_CELLS_PER_POINT * len(pts) + pc.DENSE_CELLS_MIN  # the dense path by default
    dense = pc._voxelize_columns(columns, 0.05)
    monkeypatch.setattr(pc, "DENSE_CELLS_PER_POINT", 0)
    monkeypatch.setattr(pc, "DENSE_CELLS_MIN", 0)
    sorted_path = pc._voxelize_columns(columns, 0.05)
    np.testing.assert_array_equal(dense[0], sorted_path[0])
    assert dense[1].tobytes() == sorted_path[1].tobytes()
    np.testing.assert_array_equal(dense[0], np.unique(cells, axis=0))


def test_voxelize_far_apart_points_takes_the_lexsort_path():
    """Cells too spread for one packed int64 key still come out unique, sorted and averaged."""
    pts = np.array([[-2e6, 0, 0], [2e6, 5, 1], [-2e6, 0, 0.002], [7, -3e6, 2e6], [2e6, 5, 1.004]])
    coords, feats = voxelize(pts, 0.01)
    cells = np.floor(pts / 0.01).astype(np.int64)
    np.testing.assert_array_equal(coords, np.unique(cells, axis=0))
    np.testing.assert_allclose(feats[0], pts[[0, 2]].mean(0), rtol=1e-6)
    assert len(coords) == 3


@pytest.mark.parametrize("scale", [1000.0, 4000.0 / 3.0, 256.0])
def test_integer_depth_cut_at_max_depth_is_exact(scale):
    """The integer-domain max-depth test keeps exactly the pixels whose d / scale <= max_depth."""
    d = np.arange(3900, 4100, dtype=np.uint16).reshape(10, 20)
    pts = depth_to_points(d, K, max_depth=3.0, depth_scale=scale)
    assert len(pts) == int(np.sum(d.astype(np.float64) / scale <= 3.0))


def test_live_float_depth_gives_the_voxels_of_its_stored_millimetres():
    """The cache voxelizes uint16 millimetres, live inference gets float metres: one quantization."""
    from dspv2.observation import cloud_voxels
    from dspv2.pointcloud import PointCloudConfig, quantize_depth

    rng = np.random.default_rng(0)
    h, w = 48, 64
    depth_m = (1.0 + rng.uniform(0, 1.5, (h, w))).astype(np.float32)  # metres, sub-mm detail
    depth_m[0, :5] = 0.0
    depth_m[1, :3] = np.nan
    intr = np.array([50.0, 50.0, w / 2, h / 2])
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera looking along +x of the base
    cfg = PointCloudConfig(voxel_size=0.01, crop_low=(0, -2, -2), crop_high=(3, 2, 2))
    stored = quantize_depth(depth_m, cfg.depth_scale)
    assert stored.dtype == np.uint16 and stored[0, 0] == 0 and stored[1, 0] == 0
    live = cloud_voxels(depth_m, intr, T, cfg, None)
    cached = cloud_voxels(stored, intr, T, cfg, None)
    np.testing.assert_array_equal(live[0], cached[0])
    np.testing.assert_array_equal(live[1], cached[1])
    assert len(live[0]) > 100


def _both_paths(monkeypatch, depth, intrinsics, T, cfg):
    """(compiled, numpy) results of process_depth_to_voxels on the same input."""
    monkeypatch.setenv("DSPV2_JIT", "1")
    fast = process_depth_to_voxels(depth, intrinsics, T, cfg)
    monkeypatch.setenv("DSPV2_JIT", "0")
    slow = process_depth_to_voxels(depth, intrinsics, T, cfg)
    return fast, slow


def _assert_same_bits(a, b):
    assert a[0].dtype == b[0].dtype == np.int32 and a[1].dtype == b[1].dtype == np.float32
    assert a[0].shape == b[0].shape and a[1].shape == b[1].shape
    assert a[0].tobytes() == b[0].tobytes()
    assert a[1].tobytes() == b[1].tobytes()


@pytest.mark.parametrize(
    "voxel_size, stride, crop",
    [
        (0.02, 1, None),  # the small config: dense grid
        (0.005, 1, None),  # the paper's 5 mm: the sparse-grid fallback
        (0.01, 3, None),
        (0.02, 2, ((0.9, -0.3, 0.7), (1.3, 0.3, 0.8))),  # a crop that cuts through the table top
        (0.02, 1, ((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))),  # nothing inside: empty
    ],
)
def test_compiled_depth_voxels_give_the_numpy_bits(monkeypatch, voxel_size, stride, crop):
    """The numba kernels (dspv2.pointcloud_jit) must reproduce the numpy path to the bit, or a cache
    built on one machine and live inference on another would see different voxels."""
    import sys
    from pathlib import Path

    from dspv2 import pointcloud_jit

    if not pointcloud_jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install dspv2[fast])")
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from common import synthetic_head_depth

    scene = synthetic_head_depth(width=640, height=360, seed=3)
    kw = {} if crop is None else {"crop_low": crop[0], "crop_high": crop[1]}
    cfg = PointCloudConfig(voxel_size=voxel_size, pixel_stride=stride, **kw)
    fast, slow = _both_paths(monkeypatch, scene["depth"], scene["intrinsics"], scene["T_base_cam"], cfg)
    _assert_same_bits(fast, slow)
    if crop is None:
        assert len(fast[0]) > 1000


def test_compiled_depth_voxels_on_noisy_depth_with_holes(monkeypatch):
    """Random depth with zeros, values past max_depth and a random camera pose: still the same bits."""
    from dspv2 import pointcloud_jit

    if not pointcloud_jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install dspv2[fast])")
    rng = np.random.default_rng(11)
    depth = rng.integers(0, 4500, (97, 131)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0
    axis = rng.normal(size=3)
    quat = quat_from_axis_angle(axis / np.linalg.norm(axis), 0.7)
    T = pose_to_matrix(np.concatenate([rng.normal(0, 0.5, 3), quat]))
    for voxel_size in (0.003, 0.05):
        cfg = PointCloudConfig(voxel_size=voxel_size, crop_low=(-3, -3, -3), crop_high=(3, 3, 3))
        fast, slow = _both_paths(monkeypatch, depth, (60.0, 61.0, 64.5, 48.2), T, cfg)
        assert len(fast[0]) > 100
        _assert_same_bits(fast, slow)


def test_compiled_unprojection_gives_the_numpy_float64_bits():
    """The kept points themselves (float64, before voxel means round them to float32) are bitwise
    those of the numpy unprojection and crop, so no cell boundary can ever be crossed differently."""
    import dspv2.pointcloud as pc
    from dspv2 import pointcloud_jit

    if not pointcloud_jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install dspv2[fast])")
    rng = np.random.default_rng(5)
    depth = rng.integers(0, 3000, (60, 80)).astype(np.uint16)
    T = _T_base_cam()
    cfg = PointCloudConfig(crop_low=(-2, -2, -2), crop_high=(2, 2, 2))
    xyz = pc._base_frame_columns(depth, K, T, cfg.max_depth, cfg.depth_scale, 1)[0]
    keep = pc._box_mask(xyz, np.asarray(cfg.crop_low), np.asarray(cfg.crop_high))
    a_u, b_v, t = pc._ray_tables(depth.shape, 1, K, T)
    out = np.empty((3, depth.size))
    units = pc._max_depth_units(cfg.max_depth, cfg.depth_scale, depth.dtype)
    n, _, _ = pointcloud_jit.kernels().kept_points(
        depth, 1, units, pointcloud_jit.depth_table(units, cfg.depth_scale),
        a_u, b_v, t, np.asarray(cfg.crop_low), np.asarray(cfg.crop_high), cfg.voxel_size, out,
    )  # fmt: skip
    assert 0 < n == keep.sum() < depth.size
    for i in range(3):
        assert out[i, :n].tobytes() == xyz[i][keep].tobytes()


def test_compiled_cell_index_is_floor_of_the_quotient():
    """The kernels' multiply-first cell index equals ``floor(x / voxel_size)`` everywhere, also on
    and next to cell boundaries, far out, for negative values and -0.0."""
    from dspv2 import pointcloud_jit

    if not pointcloud_jit.HAVE_NUMBA:
        pytest.skip("numba is not installed (pip install dspv2[fast])")
    cell_index = pointcloud_jit.kernels().cell_index
    rng = np.random.default_rng(2)
    for s in (0.005, 0.01, 0.02, 0.03, 0.1, 0.32, 1 / 3):
        k = np.concatenate([np.arange(-3000, 3000), rng.integers(-(2**40), 2**40, 2000)]).astype(np.float64)
        on = k * s
        xs = np.concatenate(
            [on, np.nextafter(on, np.inf), np.nextafter(on, -np.inf), rng.uniform(-50, 50, 5000), [0.0, -0.0]]
        )
        want = np.floor(xs / s)
        got = np.array([cell_index(float(x), s, 1.0 / s) for x in xs])
        assert np.array_equal(got, want), s


def test_depth_table_is_the_per_pixel_quotient():
    from dspv2 import pointcloud_jit

    table = pointcloud_jit.depth_table(5000, 1000.0)
    assert not table.flags.writeable
    assert all(table[d] == np.float64(d) / 1000.0 for d in range(5001))
