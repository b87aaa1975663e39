import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dspv2 import geometry as g


def random_quats(n, seed=0):
    return Rotation.random(n, random_state=seed).as_quat()  # xyzw


def test_wrap_angle_range_and_identity():
    a = np.linspace(-20, 20, 2001)
    w = g.wrap_angle(a)
    assert (w > -math.pi).all() and (w <= math.pi).all()
    assert np.allclose(np.sin(w), np.sin(a)) and np.allclose(np.cos(w), np.cos(a))
    assert g.wrap_angle(np.array(-math.pi)) == pytest.approx(math.pi)
    assert torch.allclose(g.wrap_angle(torch.tensor(a)), torch.tensor(w))


def test_quat_matrix_roundtrip_matches_scipy():
    q = random_quats(500)
    m = g.quat_to_matrix(q)
    assert np.allclose(m, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    q2 = g.matrix_to_quat(m)
    assert (q2[:, 3] >= 0).all()
    assert np.allclose(np.abs((q * q2).sum(-1)), 1.0, atol=1e-10)
    qt = g.matrix_to_quat(torch.tensor(m))
    assert torch.allclose(qt, torch.tensor(q2), atol=1e-10)


def test_matrix_to_quat_near_180_degrees():
    for axis in np.eye(3):
        m = Rotation.from_rotvec(axis * (math.pi - 1e-9)).as_matrix()
        q = g.matrix_to_quat(m)
        assert np.allclose(g.quat_to_matrix(q), m, atol=1e-8)


def test_quat_multiply_matches_scipy():
    a, b = random_quats(100, 1), random_quats(100, 2)
    ref = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    assert np.allclose(np.abs((g.quat_multiply(a, b) * ref).sum(-1)), 1.0)


def test_standardize_normalizes_and_canonicalizes():
    q = np.array([[0.0, 0.0, 0.0, -2.0], [0.1, 0.2, 0.3, -0.4], [0, 0, 0, 0]])
    s = g.quat_standardize(q)
    assert np.allclose(np.linalg.norm(s, axis=-1), 1.0)
    assert (s[:, 3] >= 0).all()
    assert np.allclose(s[0], [0, 0, 0, 1]) and np.allclose(s[2], [0, 0, 0, 1])
    st = g.quat_standardize(torch.tensor(q))
    assert torch.allclose(st, torch.tensor(s))


def test_quat_angle():
    a = np.array([0, 0, 0, 1.0])
    b = g.quat_from_axis_angle(np.array([0, 0, 1.0]), np.array(0.3))
    assert g.quat_angle(a, b) == pytest.approx(0.3)
    assert g.quat_angle(b, -b) == pytest.approx(0.0, abs=1e-7)


def test_pose_matrix_roundtrip_and_inverse():
    rng = np.random.default_rng(0)
    pose = np.concatenate([rng.normal(size=(50, 3)), random_quats(50)], -1)
    m = g.pose_to_matrix(pose)
    assert np.allclose(g.invert_transform(m) @ m, np.eye(4), atol=1e-12)
    back = g.matrix_to_pose(m)
    assert np.allclose(back[:, :3], pose[:, :3])
    assert np.allclose(g.pose_to_matrix(back), m, atol=1e-10)
    pts = rng.normal(size=(50, 10, 3))
    assert np.allclose(
        g.transform_points(m, pts), np.einsum("bij,bnj->bni", m[:, :3, :3], pts) + m[:, None, :3, 3]
    )


def test_se2_delta_integrate_roundtrip_with_yaw_wrap():
    rng = np.random.default_rng(0)
    # a trajectory that turns through +-pi several times
    yaw = np.cumsum(rng.uniform(0.2, 0.6, size=60))
    xy = np.cumsum(rng.normal(size=(60, 2)) * 0.05, axis=0)
    world = np.concatenate([xy, g.wrap_angle(yaw)[:, None]], -1)
    deltas = g.se2_deltas_from_trajectory(world)
    assert np.allclose(deltas[0], 0)
    assert (np.abs(deltas[1:, 2]) < 0.7).all(), "yaw deltas must be wrapped, never ~2pi spikes"
    rebuilt = g.se2_integrate(world[0], deltas[1:])
    assert np.allclose(rebuilt[:, :2], world[1:, :2], atol=1e-9)
    assert np.allclose(g.wrap_angle(rebuilt[:, 2] - world[1:, 2]), 0, atol=1e-9)
    # torch path agrees
    dt = g.se2_deltas_from_trajectory(torch.tensor(world))
    assert torch.allclose(dt, torch.tensor(deltas))


def test_se2_delta_is_body_frame():
    # facing +y (yaw = 90 deg) and moving +y in the world is "forward" (+x) in the body frame
    prev = np.array([1.0, 1.0, math.pi / 2])
    nxt = np.array([1.0, 1.5, math.pi / 2])
    assert np.allclose(g.se2_delta(prev, nxt), [0.5, 0.0, 0.0])
    assert np.allclose(g.se2_compose(prev, g.se2_inverse(prev)), 0, atol=1e-12)
    m = g.se2_to_matrix(prev)
    assert np.allclose(m[:3, :3], Rotation.from_euler("z", math.pi / 2).as_matrix())


def test_single_pose_fast_paths_match_the_batched_conversions():
    """One numpy quaternion / matrix goes through plain float math; it must agree with the batch path."""
    rng = np.random.default_rng(4)
    q = g.quat_standardize(rng.normal(size=(200, 4)))
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # 180-degree turns and identity
    mats = g.quat_to_matrix(q)
    for i in range(len(q)):
        np.testing.assert_allclose(g.quat_to_matrix(q[i]), mats[i], atol=1e-12)
        batched = g.matrix_to_quat(mats[i : i + 1])[0]
        np.testing.assert_allclose(g.matrix_to_quat(mats[i]), batched, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(np.zeros(4)), np.eye(3))
    np.testing.assert_allclose(g.quat_to_matrix(2 * q[10]), mats[10], atol=1e-12)  # normalizes


def test_quat_to_yaw_inverts_yaw_to_quat():
    yaw = np.array([-3.0, -1.2, 0.0, 0.7, 3.1])
    np.testing.assert_allclose(g.quat_to_yaw(g.yaw_to_quat(yaw)), yaw, atol=1e-12)
    t = torch.tensor(yaw)
    torch.testing.assert_close(g.quat_to_yaw(g.yaw_to_quat(t)), t)
