"""Raw camera frames -> policy inputs, shared by the training cache and live inference.

Preprocessing (``dspv2 preprocess``) and evaluation/serving use the same functions here
(:func:`resize_images`, :func:`cloud_voxels`, :func:`sample_points`; live inference through
:func:`frame_inputs`), so a policy sees the same image resizing, point cloud crop, voxelization and
point sampling at training and at test time. What a policy needs is described by its :class:`ObservationSpec`.

Raw observation layout (the simulator's, and what the robot client sends)::

    {"rgb": {cam: uint8 (H, W, 3)}, "depth": {cam: float32 metres or uint16 mm (H, W)},
     "intrinsics": {cam: (4,) fx fy cx cy}, "T_base_cam": {cam: (4, 4)}, "state": (D,)}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from dspv2 import pointcloud as pc
from dspv2.constants import OBS_IMAGES, OBS_POINTS, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.pointcloud import PointCloudConfig


@dataclass
class ObservationSpec:
    """What a policy consumes, beyond the state vector.

    Args:
        views: RGB cameras in the order the network sees them (empty = no images).
        image_size: (H, W) the images are resized to.
        pointcloud: depth -> base frame -> crop -> voxels settings (None = no 3D input).
        depth_camera: the camera whose depth gives the point cloud.
        voxel_colors: append the mean RGB (in [0, 1]) of each voxel to its features.
        use_voxels: the policy consumes the sparse voxel batch (DSPv2).
        num_points: the policy consumes ``points (N, 3 | 6)`` sampled from the voxel centres
            (DP3, WB-VIMA); None = no point input.
        point_sampling: farthest point sampling (DP3) or uniform random sampling.
        render_size: (H, W) of the raw frames the policy was trained on, recorded by the trainer;
            simulator evaluation renders at this size and resizes like preprocessing did, so depth
            density and image filtering match training (None = render at ``image_size``).
    """

    views: list[str] = field(default_factory=lambda: ["head", "left_wrist", "right_wrist", "torso"])
    image_size: tuple[int, int] = (224, 224)
    pointcloud: PointCloudConfig | None = field(default_factory=PointCloudConfig)
    depth_camera: str = "head"
    voxel_colors: bool = False
    use_voxels: bool = True
    num_points: int | None = None
    point_sampling: Literal["fps", "random"] = "fps"
    render_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if len(set(self.views)) != len(self.views):
            raise ValueError(f"observation.views has duplicates: {self.views}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"observation.image_size must be (H, W) >= 1, got {self.image_size}")
        if (self.use_voxels or self.num_points) and self.pointcloud is None:
            raise ValueError("observation: voxels/points need a pointcloud config")
        if self.num_points is not None and self.num_points < 1:
            raise ValueError(f"observation.num_points must be >= 1, got {self.num_points}")

    @property
    def needs_depth(self) -> bool:
        return self.pointcloud is not None and (self.use_voxels or self.num_points is not None)

    @property
    def point_channels(self) -> int:
        return 6 if self.voxel_colors else 3


def resize_images(images: np.ndarray | torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, h, w) uint8, antialiased bilinear (no-op when equal)."""
    t = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    if t.dtype != torch.uint8 or t.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (..., H, W, 3), got {t.dtype} {tuple(t.shape)}")
    lead = t.shape[:-3]
    chw = t.reshape(-1, *t.shape[-3:]).permute(0, 3, 1, 2)
    if tuple(chw.shape[-2:]) != tuple(size):
        chw = F.interpolate(
            chw.float(), size=tuple(size), mode="bilinear", antialias=True, align_corners=False
        )
        chw = chw.round_().clamp_(0, 255).to(torch.uint8)
    return chw.reshape(*lead, 3, *size)


def cloud_voxels(
    depth: np.ndarray, intrinsics: Any, T_base_cam: np.ndarray, cfg: PointCloudConfig, rgb: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel coords (M, 3) int32 and feats (M, 3 | 6) float32 (mean xyz [+ mean rgb in [0, 1]]).

    Float depth (metres) is first quantized like episode files store it (:func:`pc.quantize_depth`),
    so a live frame and its cached copy give identical voxels.
    """
    depth = pc.quantize_depth(depth, cfg.depth_scale)
    if rgb is None:
        return pc.process_depth_to_voxels(depth, intrinsics, T_base_cam, cfg)
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"coloured voxels need rgb aligned with depth: rgb {rgb.shape}, depth {depth.shape}")
    points, colours = pc.depth_to_base_points(
        depth, intrinsics, T_base_cam, cfg.max_depth, cfg.depth_scale, cfg.pixel_stride, rgb=rgb
    )
    keep = pc.crop_mask(points, cfg.crop_low, cfg.crop_high)
    cloud = np.concatenate([points[keep], colours[keep].astype(np.float64) / 255.0], axis=1)
    return pc.voxelize(cloud, cfg.voxel_size)


def sample_points(feats: np.ndarray, spec: ObservationSpec, rng: np.random.Generator) -> np.ndarray:
    """(num_points, C) float32 points from voxel features; an empty cloud gives zeros."""
    n = int(spec.num_points or 0)
    if len(feats) == 0:
        return np.zeros((n, feats.shape[1] if feats.ndim == 2 else spec.point_channels), np.float32)
    if spec.point_sampling == "fps":
        out = pc.farthest_point_sample(feats, n, start=rng)
    else:
        out = pc.random_sample(feats, n, rng)
    return np.asarray(out, dtype=np.float32)


def frame_inputs(
    raw: Mapping[str, Any], spec: ObservationSpec, rng: np.random.Generator | None = None
) -> dict[str, np.ndarray | torch.Tensor]:
    """One frame's raw cameras -> ``images (V, 3, h, w) uint8``, voxel coords/feats, points."""
    out: dict[str, Any] = {}
    rgb = raw.get("rgb", {})
    if spec.views:
        missing = [v for v in spec.views if v not in rgb]
        if missing:
            raise KeyError(f"observation lacks rgb for views {missing}; has {sorted(rgb)}")
        out[OBS_IMAGES] = resize_images(np.stack([np.asarray(rgb[v]) for v in spec.views]), spec.image_size)
    if spec.needs_depth:
        cam = spec.depth_camera
        for key in ("depth", "intrinsics", "T_base_cam"):
            if cam not in raw.get(key, {}):
                raise KeyError(f"observation lacks {key}[{cam!r}] needed for the point cloud")
        colour = np.asarray(rgb[cam]) if spec.voxel_colors else None
        coords, feats = cloud_voxels(
            np.asarray(raw["depth"][cam]),
            raw["intrinsics"][cam],
            np.asarray(raw["T_base_cam"][cam]),
            spec.pointcloud,
            colour,
        )
        out[OBS_VOXEL_COORDS], out[OBS_VOXEL_FEATS] = coords, feats
        if spec.num_points:
            out[OBS_POINTS] = sample_points(feats, spec, rng or np.random.default_rng(0))
    return out


class ObservationProcessor:
    """Live observations -> a policy batch of one sample on ``device`` (serving, evaluation)."""

    def __init__(self, spec: ObservationSpec, device: torch.device | str = "cpu", seed: int = 0) -> None:
        self.spec = spec
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)

    def __call__(self, raw: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        if "state" not in raw:
            raise KeyError("observation lacks 'state'")
        state = torch.as_tensor(np.asarray(raw["state"], dtype=np.float32))
        if state.ndim != 1:
            raise ValueError(f"observation 'state' must be (D,), got {tuple(state.shape)}")
        inputs = frame_inputs(raw, self.spec, self.rng)
        batch: dict[str, torch.Tensor] = {OBS_STATE: state[None]}
        if OBS_IMAGES in inputs:
            batch[OBS_IMAGES] = inputs[OBS_IMAGES][None]
        if OBS_VOXEL_COORDS in inputs and self.spec.use_voxels:
            coords = torch.as_tensor(inputs[OBS_VOXEL_COORDS])
            batch[OBS_VOXEL_COORDS] = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], 1)
            batch[OBS_VOXEL_FEATS] = torch.as_tensor(inputs[OBS_VOXEL_FEATS])
        if OBS_POINTS in inputs:
            batch[OBS_POINTS] = torch.as_tensor(inputs[OBS_POINTS])[None]
        return {k: v.to(self.device) for k, v in batch.items()}
