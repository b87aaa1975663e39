"""Raw camera frames -> policy inputs, shared by the training cache and live inference.

Preprocessing (``dspv2 preprocess``) and evaluation/serving use the same functions here
(:func:`resize_images`, :func:`cloud_voxels`, :func:`sample_points`; live inference through
:func:`frame_inputs`), so a policy sees the same image resizing, point cloud crop, voxelization and
point sampling at training and at test time. What a policy needs is described by its :class:`ObservationSpec`.

Raw observation layout (the simulator's, and what the robot client sends)::

    {"rgb": {cam: uint8 (H, W, 3)}, "depth": {cam: float32 metres or uint16 mm (H, W)},
     "intrinsics": {cam: (4,) fx fy cx cy}, "T_base_cam": {cam: (4, 4)}, "state": (D,),
     "odometry": (3,) x, y (m), yaw (rad) of the base in its episode-start frame (policies with
                 ``observation.odometry`` only)}
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from dspv2 import pointcloud as pc
from dspv2.constants import (
    OBS_IMAGES,
    OBS_ODOMETRY,
    OBS_POINTS,
    OBS_STATE,
    OBS_VOXEL_COORDS,
    OBS_VOXEL_FEATS,
)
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
        odometry: the policy also reads ``odometry``, the base's planar pose relative to where the
            episode started (x, y, yaw: wheel odometry reset at the start; the simulator's
            ``odometry`` observation; in training from the episodes' ``chassis_world``). The state's
            chassis entries are only the last step's motion, so without it a policy cannot tell how
            far it has driven, e.g. when to stop at a place target it cannot see.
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
    odometry: bool = False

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


def resize_views(rgb: Mapping[str, Any], views: list[str], size: tuple[int, int]) -> torch.Tensor:
    """``{view: uint8 (H_v, W_v, 3)}`` -> ``(V, 3, h, w)`` uint8: each view resized on its own, as
    preprocessing resizes it, so cameras of different resolutions (a 1280x720 head, 640x360 wrists)
    go through the same path live and in the training cache."""
    return torch.stack([resize_images(np.asarray(rgb[v]), size) for v in views])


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
        out[OBS_IMAGES] = resize_views(rgb, spec.views, spec.image_size)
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


# ----------------------------------------------------------------------------- live input checks

DEFAULT_MAX_IMAGE = (1080, 1920)  # (H, W) of the largest legal frame of a camera of unknown size
STATE_QUATERNION_TOL = 1e-2  # a measured orientation off unit norm by more than this is refused


class ObservationError(ValueError):
    """A raw observation that cannot be used; ``field`` names the entry, e.g. ``depth['head']``."""

    def __init__(self, field_: str, message: str) -> None:
        text = message if message.startswith(field_) else f"{field_}: {message}"
        super().__init__(f"observation {text}")
        self.field = field_


def legal_image_sizes(spec: ObservationSpec, embodiment: Any = None) -> dict[str, tuple[int, int]]:
    """The largest legal (H, W) per camera the policy reads: the embodiment's native camera size
    (:data:`DEFAULT_MAX_IMAGE` when unknown), and never less than the frames it was trained on."""
    cams = {c.name: c for c in getattr(embodiment, "cameras", ())}
    trained = spec.render_size or spec.image_size
    out = {}
    for view in [*spec.views, *([spec.depth_camera] if spec.needs_depth else [])]:
        cam = cams.get(view)
        native = (
            (cam.height, cam.width) if cam is not None and cam.width and cam.height else DEFAULT_MAX_IMAGE
        )
        out[view] = (max(int(native[0]), int(trained[0])), max(int(native[1]), int(trained[1])))
    return out


def _array(raw: Mapping[str, Any], key: str, cam: str | None, where: str) -> np.ndarray:
    """``raw[key][cam]`` (or ``raw[key]``) as a numeric ndarray, or an ObservationError naming it."""
    name = f"{where}{key}" + (f"[{cam!r}]" if cam is not None else "")
    value = raw.get(key)
    if cam is not None:
        if value is None:
            raise ObservationError(f"{where}{key}", f"missing (the policy reads {key}[{cam!r}])")
        if not isinstance(value, Mapping):
            raise ObservationError(
                f"{where}{key}", f"must map camera names to arrays, got {type(value).__name__}"
            )
        if cam not in value:
            raise ObservationError(name, f"missing (has {sorted(map(str, value))})")
        value = value[cam]
    elif value is None:
        raise ObservationError(name, "missing")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as err:
        raise ObservationError(name, f"not an array: {err}") from None
    if arr.dtype.kind not in "iuf":
        raise ObservationError(name, f"must be numeric, got dtype {arr.dtype}")
    return arr


def _check_intrinsics(
    raw: Mapping[str, Any], cam: str, hw: tuple[int, int], where: str, required: bool
) -> None:
    """fx, fy > 0 and a principal point in the middle half of the image: intrinsics of another
    resolution (e.g. 1280x720 values with a 640x360 frame) are refused. All zeros = unknown."""
    given = raw.get("intrinsics")
    if not required and not (isinstance(given, Mapping) and cam in given):
        return
    name = f"{where}intrinsics[{cam!r}]"
    k = _array(raw, "intrinsics", cam, where).astype(np.float64)
    if k.shape == (3, 3):
        k = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    if k.shape != (4,):
        raise ObservationError(name, f"must be (fx, fy, cx, cy) or a 3x3 matrix, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise ObservationError(name, f"not finite: {k.tolist()}")
    if not required and not k.any():
        return
    fx, fy, cx, cy = k.tolist()
    h, w = hw
    if fx <= 0 or fy <= 0:
        raise ObservationError(name, f"fx, fy must be > 0, got {fx:g}, {fy:g}")
    if abs(cx - w / 2) > w / 4 or abs(cy - h / 2) > h / 4:
        raise ObservationError(
            name,
            f"principal point ({cx:g}, {cy:g}) does not fit a {w}x{h} image (expected near "
            f"({w / 2:g}, {h / 2:g})): intrinsics of another resolution?",
        )


def check_raw_observation(
    raw: Any,
    spec: ObservationSpec,
    embodiment: Any = None,
    max_image_size: Mapping[str, tuple[int, int]] | None = None,
    where: str = "",
) -> None:
    """Refuse a raw observation the policy cannot use, naming the field (:class:`ObservationError`).

    Checks what the policy reads: ``state`` a finite (D,) vector within the embodiment's limits
    (:meth:`dspv2.embodiment.Embodiment.check_values`, quaternions unit within 1e-2); ``odometry``
    a finite (3,) where the spec reads it; each view's ``rgb`` uint8 (H, W, 3) no larger than
    ``max_image_size``; the depth camera's ``depth`` (H, W) integer millimetres or float metres
    (NaN / inf / 0 mark invalid pixels), the same size as its rgb; ``intrinsics`` consistent with
    the image size; ``T_base_cam`` a finite rigid (4, 4). Other entries are ignored.
    """
    if not isinstance(raw, Mapping):
        raise ObservationError(where.rstrip(".") or "message", f"must be a mapping, got {type(raw).__name__}")
    state = _array(raw, "state", None, where)
    dim = embodiment.dim if embodiment is not None else None
    if state.ndim != 1 or (dim is not None and state.shape != (dim,)):
        raise ObservationError(f"{where}state", f"must be ({dim or 'D'},), got shape {state.shape}")
    if embodiment is not None:
        try:
            embodiment.check_values(
                state, f"{where}state", quaternion_tol=STATE_QUATERNION_TOL, scalar_tol=0.05
            )
        except ValueError as err:
            raise ObservationError(f"{where}state", str(err)) from None
    elif not np.isfinite(state).all():
        raise ObservationError(f"{where}state", "contains NaN or inf")
    if spec.odometry:
        odometry = _array(raw, "odometry", None, where)
        if odometry.shape != (3,):
            raise ObservationError(
                f"{where}odometry",
                f"must be (3,) x, y (m), yaw (rad) since the episode start, got shape {odometry.shape}",
            )
        if not np.isfinite(odometry).all():
            raise ObservationError(f"{where}odometry", "contains NaN or inf")
    sizes = dict(max_image_size or {})
    rgb_views = list(spec.views) + ([spec.depth_camera] if spec.needs_depth and spec.voxel_colors else [])
    shapes: dict[str, tuple[int, int]] = {}
    for view in dict.fromkeys(rgb_views):
        img = _array(raw, "rgb", view, where)
        name = f"{where}rgb[{view!r}]"
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or min(img.shape) < 1:
            raise ObservationError(name, f"must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        limit = sizes.get(view)
        if limit is not None and (img.shape[0] > limit[0] or img.shape[1] > limit[1]):
            raise ObservationError(
                name, f"is {img.shape[1]}x{img.shape[0]}, larger than the largest legal {limit[1]}x{limit[0]}"
            )
        shapes[view] = img.shape[:2]
        _check_intrinsics(raw, view, shapes[view], where, required=False)
    if not spec.needs_depth:
        return
    cam = spec.depth_camera
    depth = _array(raw, "depth", cam, where)
    name = f"{where}depth[{cam!r}]"
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise ObservationError(name, f"must be one (H, W) image, got shape {depth.shape}")
    limit = sizes.get(cam)
    if limit is not None and (depth.shape[0] > limit[0] or depth.shape[1] > limit[1]):
        raise ObservationError(
            name, f"is {depth.shape[1]}x{depth.shape[0]}, larger than the largest legal {limit[1]}x{limit[0]}"
        )
    rgb = raw.get("rgb")
    if isinstance(rgb, Mapping) and cam in rgb:
        img_shape = np.shape(rgb[cam])[:2]
        if tuple(img_shape) != depth.shape:
            raise ObservationError(
                name,
                f"is {depth.shape[1]}x{depth.shape[0]} but rgb[{cam!r}] is {img_shape[1]}x{img_shape[0]}: "
                "depth must be registered to the colour image (same size)",
            )
    _check_intrinsics(raw, cam, depth.shape, where, required=True)
    T = _array(raw, "T_base_cam", cam, where)
    name = f"{where}T_base_cam[{cam!r}]"
    try:
        pc._as_transform(T, name)
    except ValueError as err:
        raise ObservationError(name, str(err)) from None


class ObservationProcessor:
    """Live observations -> a policy batch of one sample on ``device`` (serving, evaluation).

    Every observation is checked first (:func:`check_raw_observation`): with ``embodiment`` the
    state is checked against its layout and limits, with ``max_image_size`` the frame sizes too.
    """

    def __init__(
        self,
        spec: ObservationSpec,
        device: torch.device | str = "cpu",
        seed: int = 0,
        embodiment: Any = None,
        max_image_size: Mapping[str, tuple[int, int]] | None = None,
    ) -> None:
        self.spec = spec
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.embodiment, self.max_image_size = embodiment, max_image_size

    def __call__(self, raw: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        check_raw_observation(raw, self.spec, self.embodiment, self.max_image_size)
        state = torch.as_tensor(np.asarray(raw["state"], dtype=np.float32))
        inputs = frame_inputs(raw, self.spec, self.rng)
        batch: dict[str, torch.Tensor] = {OBS_STATE: state[None]}
        if self.spec.odometry:
            batch[OBS_ODOMETRY] = torch.as_tensor(np.asarray(raw["odometry"], dtype=np.float32))[None]
        if OBS_IMAGES in inputs:
            batch[OBS_IMAGES] = inputs[OBS_IMAGES][None]
        if OBS_VOXEL_COORDS in inputs and self.spec.use_voxels:
            coords = torch.as_tensor(inputs[OBS_VOXEL_COORDS])
            batch[OBS_VOXEL_COORDS] = torch.cat([torch.zeros(len(coords), 1, dtype=torch.int32), coords], 1)
            batch[OBS_VOXEL_FEATS] = torch.as_tensor(inputs[OBS_VOXEL_FEATS])
        if OBS_POINTS in inputs:
            batch[OBS_POINTS] = torch.as_tensor(inputs[OBS_POINTS])[None]
        return {k: v.to(self.device) for k, v in batch.items()}
