"""Small, valid, deterministic episodes for tests and examples (no simulator needed).

The head camera looks along the base +x axis at a wall 1.5 m away, so its depth is a plane whose
back-projection is easy to check; the other cameras carry random pixels and, for the torso,
an unknown (identity) extrinsic, exercising every optional part of the format.
"""

from __future__ import annotations

import numpy as np

from dspv2 import geometry
from dspv2.data.episode import CameraData, Episode
from dspv2.embodiment import Embodiment, get_embodiment

# OpenCV camera (+z forward, +y down, +x right) looking along base +x with base +z up.
_R_BASE_CV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def plane_depth(height: int, width: int, distance_m: float) -> np.ndarray:
    """uint16 mm depth of a fronto-parallel plane: constant z, exact under any intrinsics."""
    return np.full((height, width), round(distance_m * 1000), dtype=np.uint16)


def make_synthetic_episode(
    num_frames: int = 8,
    image_size: tuple[int, int] = (12, 16),
    embodiment: Embodiment | str = "s1",
    seed: int = 0,
    with_images: bool = True,
) -> Episode:
    """A valid episode of ``num_frames`` with ``image_size`` = (height, width) images.

    The chassis drives an arc that crosses yaw = ±pi, so wrapped body-frame deltas are exercised.
    """
    emb = get_embodiment(embodiment) if isinstance(embodiment, str) else embodiment
    rng = np.random.default_rng(seed)
    n = num_frames
    h, w = image_size
    t = np.arange(n, dtype=np.float64)
    world = np.stack([0.5 + 0.05 * t, -0.2 + 0.02 * t, geometry.wrap_angle(np.pi - 0.3 + 0.1 * t)], -1)
    parts: dict[str, np.ndarray] = {}
    for comp in emb.components:
        if comp.kind == "se2_delta":
            parts[comp.name] = geometry.se2_deltas_from_trajectory(world)
        elif comp.kind == "pose":
            xyz = rng.uniform(-0.5, 1.0, (n, 3))
            quat = geometry.quat_standardize(rng.normal(size=(n, 4)))
            parts[comp.name] = np.concatenate([xyz, quat], -1)
        else:
            parts[comp.name] = rng.uniform(0.0, 1.0, (n, 1))
    state = emb.join(parts).astype(np.float64)
    action = np.concatenate([state[1:], state[-1:]], 0)
    if emb.chassis is not None:
        sl = emb.slice(emb.chassis)
        action[:, sl] = np.concatenate([state[1:, sl], np.zeros((1, 3))], 0)
    cameras: dict[str, CameraData] = {}
    if with_images:
        for i, spec in enumerate(emb.cameras):
            fx = fy = 0.9 * w
            intr = np.array([fx, fy, (w - 1) / 2, (h - 1) / 2])
            T = np.tile(np.eye(4), (n, 1, 1))
            known = spec.name != "torso"
            if known:
                T[:, :3, :3] = _R_BASE_CV
                T[:, :3, 3] = [0.1 * i, 0.0, 1.2]
            depth = None
            if spec.name == emb.depth_camera:
                depth = np.repeat(plane_depth(h, w, 1.5)[None], n, 0)
            cameras[spec.name] = CameraData(
                rgb=rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8),
                intrinsics=intr,
                T_base_cam=T,
                depth=depth,
                extrinsics_known=known,
            )
    return Episode(
        embodiment=emb.name,
        fps=10.0,
        state=state,
        action=action,
        chassis_world=world,
        cameras=cameras,
        task="synthetic",
        variant="default",
        success=True,
        seed=seed,
        source="synthetic",
        extras={"stage": (t >= n // 2).astype(np.int8), "timestamp": t / 10.0},
        metadata={"generator": "dspv2.data.synthetic"},
    )
