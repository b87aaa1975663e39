"""SE(2) / SE(3) helpers and quaternions (order x, y, z, w) for numpy arrays and torch tensors.

Conventions:
- quaternions are ``(..., 4)`` in **x, y, z, w** order (scipy's ``from_quat`` order);
- poses are ``(..., 7)`` = xyz in metres + quaternion, or ``(..., 4, 4)`` homogeneous matrices;
- planar poses / chassis deltas are ``(..., 3)`` = x, y, yaw with yaw wrapped to (-pi, pi].

Every function accepts numpy arrays or torch tensors and returns the same kind.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np


class _LazyTorch:
    """torch, imported on first use: numpy callers (the robot-side client, the episode format, the
    command line's --help) never pay for importing it, and torch need not be installed for them."""

    def __getattr__(self, name: str) -> Any:
        import torch as module

        return getattr(module, name)


torch: Any = _LazyTorch()

Array = Any  # np.ndarray | torch.Tensor


def _is_torch(x: Array) -> bool:
    module = sys.modules.get("torch")  # a tensor cannot exist before torch is imported
    return module is not None and isinstance(x, module.Tensor)


def _stack(parts: list[Array], axis: int = -1) -> Array:
    return torch.stack(parts, dim=axis) if _is_torch(parts[0]) else np.stack(parts, axis=axis)


def _where(cond: Array, a: Array, b: Array) -> Array:
    return torch.where(cond, a, b) if _is_torch(cond) else np.where(cond, a, b)


def _cat(parts: list[Array], axis: int = -1) -> Array:
    return torch.cat(parts, dim=axis) if _is_torch(parts[0]) else np.concatenate(parts, axis=axis)


def _norm(x: Array) -> Array:
    return (
        torch.linalg.norm(x, dim=-1, keepdim=True)
        if _is_torch(x)
        else np.linalg.norm(x, axis=-1, keepdims=True)
    )


def _dot(a: Array, b: Array) -> Array:
    """Inner product over the last axis, keeping it (..., 1)."""
    return (a * b).sum(-1, keepdim=True) if _is_torch(a) else np.sum(a * b, axis=-1, keepdims=True)


def _clamp_min(x: Array, lo: float) -> Array:
    return torch.clamp(x, min=lo) if _is_torch(x) else np.maximum(x, lo)


def _cross(a: Array, b: Array) -> Array:
    return torch.linalg.cross(a, b, dim=-1) if _is_torch(a) else np.cross(a, b)


def _asarray(x: Array) -> Array:
    return x if _is_torch(x) else np.asarray(x, dtype=np.float64)


# ----------------------------------------------------------------------------- angles


def wrap_angle(a: Array) -> Array:
    """Wrap angles to (-pi, pi]."""
    a = _asarray(a)
    if _is_torch(a):
        wrapped = torch.remainder(a + math.pi, 2 * math.pi) - math.pi
        return torch.where(wrapped <= -math.pi, wrapped + 2 * math.pi, wrapped)
    wrapped = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(wrapped <= -np.pi, wrapped + 2 * np.pi, wrapped)


# ----------------------------------------------------------------------------- quaternions


def quat_normalize(q: Array, eps: float = 1e-12) -> Array:
    """Unit-normalize quaternions; an all-zero quaternion becomes the identity (0, 0, 0, 1)."""
    q = _asarray(q)
    if _is_torch(q):
        norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        identity = torch.zeros_like(q)
        identity[..., 3] = 1.0
        return torch.where(norm > eps, q / norm.clamp_min(eps), identity)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    identity = np.zeros_like(q)
    identity[..., 3] = 1.0
    return np.where(norm > eps, q / np.maximum(norm, eps), identity)


def quat_canonicalize(q: Array) -> Array:
    """Pick the representative with w >= 0 (q and -q are the same rotation)."""
    q = _asarray(q)
    return _where(q[..., 3:4] < 0, -q, q)  # the same bits as q * (+-1), in one op


def quat_standardize(q: Array) -> Array:
    """Normalize then canonicalize: what every quaternion leaving a policy goes through."""
    return quat_canonicalize(quat_normalize(q))


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product a * b (apply b first, then a)."""
    a, b = _asarray(a), _asarray(b)
    ax, ay, az, aw = (a[..., i] for i in range(4))
    bx, by, bz, bw = (b[..., i] for i in range(4))
    return _stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(q: Array) -> Array:
    q = _asarray(q)
    return _stack([-q[..., 0], -q[..., 1], -q[..., 2], q[..., 3]])


def _quat_to_matrix_one(q: np.ndarray) -> np.ndarray:
    """:func:`quat_to_matrix` of one numpy quaternion in plain float math (the simulator's hot path)."""
    x, y, z, w = (float(v) for v in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if norm > 1e-12:
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
    else:
        x, y, z, w = 0.0, 0.0, 0.0, 1.0
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix_to_quat_one(m: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_quat` of one numpy matrix in plain float math (the same Shepperd choice)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m.tolist()
    traces = (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22)
    best = max(range(4), key=traces.__getitem__)
    d = 2 * math.sqrt(max(traces[best], 1e-12))
    if best == 0:
        q = ((m21 - m12) / d, (m02 - m20) / d, (m10 - m01) / d, traces[0] / d)
    elif best == 1:
        q = (traces[1] / d, (m01 + m10) / d, (m02 + m20) / d, (m21 - m12) / d)
    elif best == 2:
        q = ((m01 + m10) / d, traces[2] / d, (m12 + m21) / d, (m02 - m20) / d)
    else:
        q = ((m02 + m20) / d, (m12 + m21) / d, traces[3] / d, (m10 - m01) / d)
    norm = math.sqrt(sum(v * v for v in q))
    sign = -1.0 if q[3] < 0 else 1.0
    if norm <= 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.array([sign * v / norm for v in q])


def quat_to_matrix(q: Array) -> Array:
    """(..., 4) xyzw -> (..., 3, 3) rotation matrices (normalizes first)."""
    if isinstance(q, np.ndarray) and q.shape == (4,):
        return _quat_to_matrix_one(q)
    q = quat_normalize(q)
    x, y, z, w = (q[..., i] for i in range(4))
    rows = [
        _stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)]),
        _stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)]),
        _stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]),
    ]
    return _stack(rows, axis=-2)


def matrix_to_quat(m: Array) -> Array:
    """(..., 3, 3) rotation matrices -> (..., 4) xyzw with w >= 0 (Shepperd's method, branch-free)."""
    if isinstance(m, np.ndarray) and m.shape == (3, 3):
        return _matrix_to_quat_one(m)
    m = _asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # four candidate solutions; pick the numerically best per element
    if _is_torch(m):

        def sqrt(v: Array) -> Array:
            return torch.sqrt(torch.clamp(v, min=1e-12))
    else:

        def sqrt(v: Array) -> Array:
            return np.sqrt(np.maximum(v, 1e-12))

    tw = 1 + m00 + m11 + m22
    tx = 1 + m00 - m11 - m22
    ty = 1 - m00 + m11 - m22
    tz = 1 - m00 - m11 + m22
    cand_w = (
        _stack(
            [(m[..., 2, 1] - m[..., 1, 2]), (m[..., 0, 2] - m[..., 2, 0]), (m[..., 1, 0] - m[..., 0, 1]), tw]
        )
        / (2 * sqrt(tw))[..., None]
    )
    cand_x = (
        _stack(
            [tx, (m[..., 0, 1] + m[..., 1, 0]), (m[..., 0, 2] + m[..., 2, 0]), (m[..., 2, 1] - m[..., 1, 2])]
        )
        / (2 * sqrt(tx))[..., None]
    )
    cand_y = (
        _stack(
            [(m[..., 0, 1] + m[..., 1, 0]), ty, (m[..., 1, 2] + m[..., 2, 1]), (m[..., 0, 2] - m[..., 2, 0])]
        )
        / (2 * sqrt(ty))[..., None]
    )
    cand_z = (
        _stack(
            [(m[..., 0, 2] + m[..., 2, 0]), (m[..., 1, 2] + m[..., 2, 1]), tz, (m[..., 1, 0] - m[..., 0, 1])]
        )
        / (2 * sqrt(tz))[..., None]
    )
    traces = _stack([tw, tx, ty, tz])
    best = traces.argmax(-1) if _is_torch(traces) else np.argmax(traces, axis=-1)
    q = cand_w
    for idx, cand in ((1, cand_x), (2, cand_y), (3, cand_z)):
        q = _where((best == idx)[..., None], cand, q)
    return quat_standardize(q)


def matrix_to_rot6d(m: Array) -> Array:
    """(..., 3, 3) rotations -> (..., 6): the first two columns (Zhou et al., CVPR 2019).

    Unlike a quaternion (q and -q are one rotation, so any sign convention jumps somewhere), this
    representation is continuous: nearby rotations always have nearby vectors. Policies regress it.
    """
    m = _asarray(m)
    return _cat([m[..., :, 0], m[..., :, 1]])


def rot6d_to_matrix(r: Array, eps: float = 1e-8) -> Array:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (any non-degenerate 6-vector gives a rotation)."""
    r = _asarray(r)
    a, b = r[..., 0:3], r[..., 3:6]
    x = a / _clamp_min(_norm(a), eps)
    b = b - _dot(x, b) * x
    y = b / _clamp_min(_norm(b), eps)
    z = _cross(x, y)
    return _stack([x, y, z], axis=-1)


def quat_align(q: Array, reference: Array) -> Array:
    """Flip each quaternion to the hemisphere of ``reference`` (same rotation, q . ref >= 0).

    Averaging or interpolating quaternions is only meaningful after this: q and -q are the same
    rotation but their mean is not.
    """
    q = _asarray(q)
    ref = _asarray(reference)
    return _where(_dot(q, ref) < 0, -q, q)


def quat_angle(a: Array, b: Array) -> Array:
    """Rotation angle (radians, in [0, pi]) between two orientations."""
    a, b = quat_normalize(a), quat_normalize(b)
    dot = (a * b).sum(-1)
    if _is_torch(dot):
        return 2 * torch.acos(torch.clamp(dot.abs(), max=1.0))
    return 2 * np.arccos(np.clip(np.abs(dot), 0.0, 1.0))


def quat_from_axis_angle(axis: Array, angle: Array) -> Array:
    axis = _asarray(axis)
    angle = _asarray(angle)
    if _is_torch(axis):
        axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
        half = angle[..., None] / 2 if angle.ndim else angle / 2
        return torch.cat([axis * torch.sin(half), torch.cos(half) * torch.ones_like(axis[..., :1])], -1)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = np.asarray(angle)[..., None] / 2
    return np.concatenate([axis * np.sin(half), np.cos(half) * np.ones_like(axis[..., :1])], -1)


def quat_to_yaw(q: Array) -> Array:
    """(..., 4) xyzw -> (...) heading about z (rad, (-pi, pi]), the inverse of :func:`yaw_to_quat`."""
    q = _asarray(q)
    x, y, z, w = (q[..., i] for i in range(4))
    num, den = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    return torch.atan2(num, den) if _is_torch(q) else np.arctan2(num, den)


def yaw_to_quat(yaw: Array) -> Array:
    yaw = _asarray(yaw)
    zero = 0 * yaw
    return _stack(
        [
            zero,
            zero,
            (yaw / 2).sin() if _is_torch(yaw) else np.sin(yaw / 2),
            (yaw / 2).cos() if _is_torch(yaw) else np.cos(yaw / 2),
        ]
    )


# ----------------------------------------------------------------------------- SE(3)


def pose_to_matrix(pose: Array) -> Array:
    """(..., 7) xyz + xyzw -> (..., 4, 4)."""
    pose = _asarray(pose)
    rot = quat_to_matrix(pose[..., 3:7])
    if _is_torch(pose):
        out = torch.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype, device=pose.device)
    else:
        out = np.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype)
    out[..., :3, :3] = rot
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def matrix_to_pose(mat: Array) -> Array:
    """(..., 4, 4) -> (..., 7) xyz + xyzw with w >= 0."""
    mat = _asarray(mat)
    q = matrix_to_quat(mat[..., :3, :3])
    pos = mat[..., :3, 3]
    return torch.cat([pos, q], -1) if _is_torch(mat) else np.concatenate([pos, q], -1)


def invert_transform(mat: Array) -> Array:
    """Inverse of rigid (..., 4, 4) transforms without a general matrix inverse."""
    mat = _asarray(mat)
    rot_t = mat[..., :3, :3].transpose(-1, -2) if _is_torch(mat) else np.swapaxes(mat[..., :3, :3], -1, -2)
    out = torch.zeros_like(mat) if _is_torch(mat) else np.zeros_like(mat)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(mat: Array, points: Array) -> Array:
    """Apply (4, 4) (or (..., 4, 4)) transforms to (..., N, 3) points."""
    mat, points = _asarray(mat), _asarray(points)
    rot = mat[..., :3, :3]
    rot_t = rot.transpose(-1, -2) if _is_torch(rot) else np.swapaxes(rot, -1, -2)
    return points @ rot_t + mat[..., None, :3, 3]


# ----------------------------------------------------------------------------- SE(2)


def se2_compose(a: Array, b: Array) -> Array:
    """a ∘ b for planar poses (x, y, yaw): b expressed in a's frame, result in a's parent frame."""
    a, b = _asarray(a), _asarray(b)
    c, s = (a[..., 2].cos(), a[..., 2].sin()) if _is_torch(a) else (np.cos(a[..., 2]), np.sin(a[..., 2]))
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return _stack([x, y, wrap_angle(a[..., 2] + b[..., 2])])


def se2_inverse(a: Array) -> Array:
    a = _asarray(a)
    c, s = (a[..., 2].cos(), a[..., 2].sin()) if _is_torch(a) else (np.cos(a[..., 2]), np.sin(a[..., 2]))
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return _stack([x, y, wrap_angle(-a[..., 2])])


def se2_delta(prev: Array, nxt: Array) -> Array:
    """Motion from ``prev`` to ``nxt`` (world x, y, yaw) expressed in ``prev``'s body frame."""
    return se2_compose(se2_inverse(prev), nxt)


def se2_deltas_from_trajectory(world: Array) -> Array:
    """(N, 3) world chassis poses -> (N, 3) per-step body-frame deltas; delta[0] = 0.

    delta[t] is the motion that led *into* frame t (from t-1), the chassis entry of the state.
    """
    world = _asarray(world)
    deltas = se2_delta(world[:-1], world[1:])
    zero = deltas[:0].new_zeros((1, 3)) if _is_torch(deltas) else np.zeros((1, 3), dtype=world.dtype)
    return torch.cat([zero, deltas], 0) if _is_torch(deltas) else np.concatenate([zero, deltas], 0)


def se2_integrate(start: Array, deltas: Array) -> Array:
    """Compose body-frame deltas (..., K, 3) onto ``start`` (..., 3): returns (..., K, 3) poses."""
    start, deltas = _asarray(start), _asarray(deltas)
    out = []
    pose = start
    for k in range(deltas.shape[-2]):
        pose = se2_compose(pose, deltas[..., k, :])
        out.append(pose)
    return _stack(out, axis=-2)


def se2_to_matrix(pose: Array) -> Array:
    """(..., 3) planar pose -> (..., 4, 4) SE(3) transform (rotation about +z)."""
    pose = _asarray(pose)
    yaw = pose[..., 2]
    c, s = (yaw.cos(), yaw.sin()) if _is_torch(yaw) else (np.cos(yaw), np.sin(yaw))
    if _is_torch(pose):
        out = torch.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype, device=pose.device)
    else:
        out = np.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    out[..., 0, 3], out[..., 1, 3] = pose[..., 0], pose[..., 1]
    return out
