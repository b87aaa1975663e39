"""Import the DSPv2 authors' raw Astribot S1 recordings (one HDF5 per episode) into the episode
format (:mod:`dspv2.data.episode`).

Raw layout (``reference/dspv2_reference.md`` §1.1)::

    /images_dict/{head,left,right,torso}/rgb     (N, H, W, 3) uint8, or per-frame JPEG/PNG bytes + rgb_size
    /images_dict/{...}/depth                     (N, H, W) uint16 mm (head only is used)
    /joints_dict/joints_position_state           (N, 25): 0:3 chassis world x, y, yaw | torso 4 | ...
    /poses_dict/astribot_{chassis,torso,arm_left,gripper_left,arm_right,gripper_right,head}
                                                 (N, 7) xyz + quaternion xyzw, or (N, 1) gripper 0..100
    /command_poses_dict/...                      optional, same parts: the commanded poses
    /time                                        (N,) timestamps; its length is the episode length

What the conversion fixes relative to the authors' preprocessing: chassis deltas are body-frame
(not world-frame) with wrapped yaw, computed once from the world trajectory (never in place, so
re-running is harmless); quaternions are normalized and sign-canonical; grippers are mapped to
[0, 1] with 1 = open. Every robot constant (intrinsics, T_head_cam, camera names, gripper scale)
comes from :class:`AstribotImportConfig` (``configs/import/astribot_s1.yaml``).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from dspv2 import geometry
from dspv2.configs import load_config, to_dict
from dspv2.data.episode import FORMAT_NAME, CameraData, Episode, EpisodeError, write_episode
from dspv2.data.importers.common import ImportReport, SourceFormatError, run_batch
from dspv2.embodiment import Embodiment, get_embodiment
from dspv2.safe_io import remove_stale_temporaries

SOURCE_NAME = "astribot-hdf5"

# --------------------------------------------------------------------------------------- config


def _default_parts() -> dict[str, str]:
    return {
        "torso": "astribot_torso",
        "left_arm": "astribot_arm_left",
        "left_gripper": "astribot_gripper_left",
        "right_arm": "astribot_arm_right",
        "right_gripper": "astribot_gripper_right",
        "head": "astribot_head",
    }


def _default_T_head_cam() -> list[list[float]]:
    # dspv2_reference.md §1.2 (the authors' dataset/constants.py), as rounded there; the importer
    # re-orthonormalizes the rotation.
    return [
        [-0.0135, -0.1932, 0.9811, 0.0649],
        [-0.0131, 0.9811, 0.1930, -0.2112],
        [-0.9998, -0.0103, -0.0158, -0.0296],
        [0.0, 0.0, 0.0, 1.0],
    ]


@dataclass
class GripperMapping:
    """Raw gripper value -> our [0, 1] opening (1 = open): ``(raw - raw_closed) / (raw_open - raw_closed)``.

    Default assumption: the Astribot gripper command/state runs 0 = open ... 100 = closed (the
    public S1 MJCF actuator maps ctrl 100 to the closed finger angle, robots_reference.md §1.7).
    If your recordings use the opposite sense, swap the two values.
    """

    raw_open: float = 0.0
    raw_closed: float = 100.0
    clip: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.raw_open) and math.isfinite(self.raw_closed)):
            raise ValueError("gripper raw_open/raw_closed must be finite")
        if self.raw_open == self.raw_closed:
            raise ValueError(f"gripper raw_open and raw_closed must differ, both are {self.raw_open}")

    def to_unit(self, raw: np.ndarray) -> np.ndarray:
        unit = (np.asarray(raw, dtype=np.float64) - self.raw_closed) / (self.raw_open - self.raw_closed)
        return np.clip(unit, 0.0, 1.0) if self.clip else unit


@dataclass
class AstribotCameraConfig:
    """One raw camera -> one of our views.

    Args:
        raw_name: group under ``/images_dict``.
        intrinsics: fx, fy, cx, cy at ``width`` x ``height``; None = the embodiment preset's camera
            (if it has them) else unknown (stored as zeros). Scaled if the data has another size
            of the same aspect ratio, and for ``resize``.
        width, height: the image size the intrinsics refer to; 0 = the data's size.
        mount: embodiment pose component the camera rides on (``head``, ``left_arm`` ...), with
            ``T_mount_cam`` the OpenCV camera pose in that part's frame; None = unknown extrinsics,
            stored as identity with ``extrinsics_known = False``.
        depth: import ``/images_dict/<raw_name>/depth`` (uint16 mm registered to the colour image).
        resize: (width, height) to store images at; None = as recorded.
    """

    raw_name: str
    intrinsics: tuple[float, float, float, float] | None = None
    width: int = 0
    height: int = 0
    mount: str | None = None
    T_mount_cam: list[list[float]] | None = None
    depth: bool = False
    resize: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not self.raw_name:
            raise ValueError("raw_name must be non-empty")
        if self.width < 0 or self.height < 0 or (self.width == 0) != (self.height == 0):
            raise ValueError(f"width/height must both be > 0 or both 0, got {self.width}x{self.height}")
        if self.intrinsics is not None and (self.intrinsics[0] <= 0 or self.intrinsics[1] <= 0):
            raise ValueError(f"intrinsics fx, fy must be > 0, got {self.intrinsics}")
        if self.resize is not None and (self.resize[0] < 1 or self.resize[1] < 1):
            raise ValueError(f"resize must be (width, height) >= 1, got {self.resize}")
        if (self.mount is None) != (self.T_mount_cam is None):
            raise ValueError("give both mount and T_mount_cam, or neither (unknown extrinsics)")
        if self.T_mount_cam is not None:
            _rigid(self.T_mount_cam, "T_mount_cam")


def _default_cameras() -> dict[str, AstribotCameraConfig]:
    return {
        "head": AstribotCameraConfig(
            raw_name="head",
            intrinsics=(748.029, 747.688, 633.376, 355.198),
            width=1280,
            height=720,
            mount="head",
            T_mount_cam=_default_T_head_cam(),
            depth=True,
        ),
        "left_wrist": AstribotCameraConfig(raw_name="left"),
        "right_wrist": AstribotCameraConfig(raw_name="right"),
        "torso": AstribotCameraConfig(raw_name="torso"),
    }


@dataclass
class AstribotImportConfig:
    """How to read an Astribot recording. Defaults are the S1 values of the authors' code.

    Args:
        embodiment: target preset; every non-chassis component must be mapped in ``parts``.
        fps: control/recording rate; None = 1 / median step of ``/time``.
        time_unit: unit of ``/time``; ``auto`` picks the first of s, ms, us, ns that gives a
            step between 1 ms and 2 s.
        chassis_joints: columns of ``joints_position_state`` holding world x, y, yaw.
        parts: our component name -> ``poses_dict`` dataset name.
        poses_frame: ``chassis`` = part poses are chassis-relative (the README's statement);
            ``world`` = convert with ``poses_dict/astribot_chassis`` as T_world_chassis.
        action_source: ``command`` = ``command_poses_dict`` (pose commands at each step),
            ``next_state`` = the measured poses of the next frame (the authors' choice; the last
            frame repeats), ``auto`` = command if every part has one, else next_state.
        missing_cameras: what to do when a configured raw camera is absent.
        rgb_channel_order: channel order of *decoded* raw RGB arrays (compressed JPEG/PNG frames
            decode to RGB regardless).
        depth_unit_mm: millimetres per raw depth unit (1 for uint16 mm, 1000 for float metres).
        truncate_to_shortest: cut every stream to the shortest one instead of failing on a
            frame-count mismatch (recordings sometimes drop a trailing frame).
        keep_raw_joints: keep ``joints_position_state`` as ``/extras/raw_joints_position_state``.
        compression, compression_level: of the written episode (gzip is portable, lzf faster).
    """

    embodiment: str = "s1"
    fps: float | None = None
    time_unit: Literal["auto", "s", "ms", "us", "ns"] = "auto"
    task: str = ""
    variant: str = ""
    success: bool = True
    chassis_joints: tuple[int, int, int] = (0, 1, 2)
    parts: dict[str, str] = field(default_factory=_default_parts)
    poses_frame: Literal["chassis", "world"] = "chassis"
    chassis_pose: str = "astribot_chassis"
    action_source: Literal["auto", "command", "next_state"] = "auto"
    gripper: GripperMapping = field(default_factory=GripperMapping)
    cameras: dict[str, AstribotCameraConfig] = field(default_factory=_default_cameras)
    missing_cameras: Literal["error", "skip"] = "error"
    rgb_channel_order: Literal["rgb", "bgr"] = "rgb"
    depth_unit_mm: float = 1.0
    truncate_to_shortest: bool = False
    keep_raw_joints: bool = True
    compression: Literal["gzip", "lzf", "none"] = "gzip"
    compression_level: int = 1

    def __post_init__(self) -> None:
        if self.fps is not None and not (self.fps > 0 and math.isfinite(self.fps)):
            raise ValueError(f"fps must be > 0 or null, got {self.fps}")
        if not self.depth_unit_mm > 0:
            raise ValueError(f"depth_unit_mm must be > 0, got {self.depth_unit_mm}")
        if len(set(self.chassis_joints)) != 3 or min(self.chassis_joints) < 0:
            raise ValueError(f"chassis_joints must be 3 distinct column indices, got {self.chassis_joints}")
        emb = get_embodiment(self.embodiment)
        for name, raw in self.parts.items():
            comp = emb.component(name)
            if comp.kind == "se2_delta":
                raise ValueError(f"parts.{name}: the chassis comes from chassis_joints, not poses_dict")
            if not raw:
                raise ValueError(f"parts.{name}: empty poses_dict name")
        missing = [c.name for c in emb.components if c.kind != "se2_delta" and c.name not in self.parts]
        if missing:
            raise ValueError(f"parts: no poses_dict source for {missing} of embodiment {emb.name!r}")
        for view, cam in self.cameras.items():
            if cam.mount is not None and emb.component(cam.mount).kind != "pose":
                raise ValueError(f"cameras.{view}.mount: {cam.mount!r} is not a pose component")

    @property
    def embodiment_spec(self) -> Embodiment:
        return get_embodiment(self.embodiment)


def load_import_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> AstribotImportConfig:
    """YAML file (or the built-in S1 defaults) <- ``key=value`` overrides (``gripper.raw_open=100``).

    A file is the complete specification: its ``cameras`` block lists every camera to import
    (so a robot without, e.g., a torso camera just leaves it out). Without a file, overrides
    refine the defaults, so ``cameras.head.resize=[640,360]`` keeps the other cameras.
    """
    base = None if path is not None else AstribotImportConfig()
    return load_config(AstribotImportConfig, path, overrides, base=base)


# ---------------------------------------------------------------------------------- raw access


def _rigid(T: Any, what: str) -> np.ndarray:
    """A 4x4 rigid transform with its rotation projected to SO(3): published calibrations are
    rounded (the reference T_head_cam to 4 decimals), which would fail orthonormality checks."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{what}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ vt
    if np.linalg.det(R) < 0 or np.abs(R - T[:3, :3]).max() > 0.01:
        raise ValueError(f"{what}: rotation block is not a rotation (off by > 0.01 or reflected)")
    out = T.copy()
    out[:3, :3] = R
    return out


class _Raw:
    """An open raw file with reads that turn any low-level failure into a SourceFormatError."""

    def __init__(self, f: h5py.File, path: Path):
        self.f = f
        self.path = path

    def error(self, key: str | None, message: str) -> SourceFormatError:
        return SourceFormatError(self.path, None if key is None else "/" + key.lstrip("/"), message)

    def lookup(self, key: str) -> Any:
        """The object at ``key``, or None if it is *absent*. Damage on the way (a group whose member
        list or object header cannot be read) raises instead: a damaged file is not a file that
        lacks the field, and must not be imported as one."""
        node: Any = self.f
        parts = [p for p in key.split("/") if p]
        for i, part in enumerate(parts):
            here = "/".join(parts[: i + 1])
            where = "/".join(parts[:i]) or None
            try:
                names = set(node.keys())
            except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
                raise self.error(where, f"cannot be read (corrupt or truncated file): {err}") from None
            if any(not isinstance(n, str) for n in names):  # h5py hands back undecodable names as bytes
                raise self.error(where, "has unreadable member names (corrupt file)")
            if part not in names:
                return None
            try:
                node = node[part]
            except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
                raise self.error(here, f"cannot be read (corrupt or truncated file): {err}") from None
            if i < len(parts) - 1 and not isinstance(node, h5py.Group):
                return None
        return node

    def has(self, key: str) -> bool:
        return self.lookup(key) is not None

    def dataset(self, key: str) -> h5py.Dataset:
        obj = self.lookup(key)
        if obj is None:
            raise self.error(key, "is missing")
        if not isinstance(obj, h5py.Dataset):
            raise self.error(key, f"is a {type(obj).__name__}, expected a dataset")
        return obj

    def read(self, key: str, index: Any = ()) -> np.ndarray:
        dset = self.dataset(key)
        try:
            return dset[index]
        except (OSError, RuntimeError, ValueError, TypeError) as err:
            raise self.error(key, f"cannot be read (corrupt or truncated file): {err}") from None

    def numeric(self, key: str, n: int, width: int | None) -> np.ndarray:
        """(n, width) float64 (or (n,) if width is None) with a finite check naming the frame."""
        arr = np.asarray(self.read(key, slice(0, n)))
        if arr.dtype.kind not in "biuf":
            raise self.error(key, f"has dtype {arr.dtype}, expected numbers")
        arr = arr.astype(np.float64)
        if width is None:
            arr = arr.reshape(arr.shape[0], -1)
            if arr.shape[1] != 1:
                raise self.error(key, f"has shape {self.dataset(key).shape}, expected (N,)")
            arr = arr[:, 0]
        else:
            if arr.ndim == 1 and width == 1:
                arr = arr[:, None]
            if arr.ndim != 2 or arr.shape[1] != width:
                raise self.error(key, f"has shape {self.dataset(key).shape}, expected (N, {width})")
        if arr.shape[0] != n:
            raise self.error(key, f"has {arr.shape[0]} frames, expected {n}")
        if not np.isfinite(arr).all():
            t = int(np.argwhere(~np.isfinite(arr))[0][0])
            raise self.error(key, f"has a non-finite value at frame {t}")
        return arr


def _pil() -> Any:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow comes with matplotlib
        raise ImportError(
            "decoding compressed Astribot images or resizing needs Pillow: pip install pillow"
        ) from None
    return Image


class _Frames:
    """A lazy (N, H, W[, 3]) frame array over a raw camera stream (a FrameSource): frames are
    read, decoded and resized only when :func:`write_episode` asks for them."""

    def __init__(
        self,
        shape: tuple[int, ...],
        dtype: np.dtype,
        frame: Callable[[int], np.ndarray],
        block: Callable[[int, int], np.ndarray] | None = None,
    ):
        self.shape = shape
        self.dtype = np.dtype(dtype)
        self._frame = frame
        self._block = block

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: Any) -> np.ndarray:
        n = self.shape[0]
        if isinstance(index, (int, np.integer)):
            i = int(index) + (n if index < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"frame {index} out of range for {n} frames")
            return self._frame(i)
        if isinstance(index, slice):
            start, stop, step = index.indices(n)
            if step == 1 and self._block is not None:
                return (
                    self._block(start, stop) if stop > start else np.empty((0, *self.shape[1:]), self.dtype)
                )
            ids = range(start, stop, step)
        else:
            ids = [int(i) for i in index]
        frames = [self._frame(i) for i in ids]
        return np.stack(frames) if frames else np.empty((0, *self.shape[1:]), self.dtype)


def _encoded_frames(raw: _Raw, key: str) -> tuple[int, Callable[[int], bytes]] | None:
    """Per-frame byte strings of a compressed stream, or None if ``key`` holds decoded frames.

    Handles the first-commit layout (flat uint8 bytes + ``<key>_size`` per-frame lengths), padded
    (N, L) uint8 + sizes, and variable-length / opaque per-frame datasets.
    """
    dset = raw.dataset(key)
    size_key = key + "_size"
    if dset.dtype.kind == "O" or h5py.check_vlen_dtype(dset.dtype) is not None or dset.dtype.kind in "SV":

        def get(i: int) -> bytes:
            value = raw.read(key, i)
            return value.tobytes() if isinstance(value, np.ndarray | np.void) else bytes(value)

        return int(dset.shape[0]), get
    if not raw.has(size_key):
        return None
    if dset.dtype != np.uint8 or dset.ndim not in (1, 2):
        raise raw.error(key, f"with {size_key} present must be uint8 bytes, got {dset.dtype}{dset.shape}")
    sizes = np.asarray(raw.read(size_key)).reshape(-1).astype(np.int64)
    if (sizes < 0).any():
        raise raw.error(size_key, "has negative frame sizes")
    if dset.ndim == 1:
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        if offsets[-1] > dset.shape[0]:
            raise raw.error(
                size_key, f"sums to {offsets[-1]} bytes but {key} has {dset.shape[0]} (truncated stream?)"
            )

        def get(i: int) -> bytes:
            return raw.read(key, slice(int(offsets[i]), int(offsets[i + 1]))).tobytes()

    else:
        if dset.shape[0] != sizes.shape[0] or (sizes > dset.shape[1]).any():
            raise raw.error(size_key, f"does not match {key} of shape {dset.shape}")

        def get(i: int) -> bytes:
            return raw.read(key, (i, slice(0, int(sizes[i])))).tobytes()

    return int(sizes.shape[0]), get


def _decode_rgb(raw: _Raw, key: str, i: int, buf: bytes) -> np.ndarray:
    Image = _pil()
    try:
        with Image.open(io.BytesIO(buf)) as img:
            return np.asarray(img.convert("RGB"))
    except Exception as err:
        raise raw.error(key, f"frame {i}: cannot decode {len(buf)} bytes as JPEG/PNG: {err}") from None


def _decode_depth(raw: _Raw, key: str, i: int, buf: bytes, hw: tuple[int, int] | None) -> np.ndarray:
    Image = _pil()
    try:
        with Image.open(io.BytesIO(buf)) as img:
            arr = np.asarray(img)
    except Exception as err:
        if hw is not None and len(buf) == hw[0] * hw[1] * 2:  # a raw uint16 buffer (as eval.py reads it)
            return np.frombuffer(buf, dtype="<u2").reshape(hw)
        raise raw.error(
            key, f"frame {i}: cannot decode {len(buf)} bytes as 16-bit PNG or raw uint16: {err}"
        ) from None
    if arr.ndim != 2:
        raise raw.error(key, f"frame {i}: decoded depth has shape {arr.shape}, expected (H, W)")
    return arr


def _resize_rgb(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or (img.shape[1], img.shape[0]) == tuple(size):
        return img
    Image = _pil()
    return np.asarray(Image.fromarray(img).resize(tuple(size), Image.Resampling.BILINEAR))


def _resize_depth(depth: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Nearest-neighbour (never blend depths across an edge into a phantom surface)."""
    if size is None or (depth.shape[1], depth.shape[0]) == tuple(size):
        return depth
    w, h = size
    rows = np.minimum(((np.arange(h) + 0.5) * depth.shape[0] / h).astype(np.int64), depth.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * depth.shape[1] / w).astype(np.int64), depth.shape[1] - 1)
    return depth[rows[:, None], cols[None, :]]


def _depth_to_mm(arr: np.ndarray, unit_mm: float) -> np.ndarray:
    if arr.dtype == np.uint16 and unit_mm == 1.0:
        return arr
    mm = np.asarray(arr, dtype=np.float64) * unit_mm
    mm = np.where(np.isfinite(mm) & (mm > 0) & (mm <= 65535), np.rint(mm), 0)  # unrepresentable = invalid
    return mm.astype(np.uint16)


def _stream_length(raw: _Raw, key: str) -> int:
    enc = _encoded_frames(raw, key)
    return enc[0] if enc is not None else int(raw.dataset(key).shape[0])


def _rgb_source(
    raw: _Raw, key: str, n: int, cfg: AstribotImportConfig, cam: AstribotCameraConfig
) -> tuple[_Frames, tuple[int, int]]:
    """Lazy RGB frames and the raw (H, W) before any resize."""
    enc = _encoded_frames(raw, key)
    if enc is None:
        dset = raw.dataset(key)
        if dset.ndim != 4 or dset.shape[-1] != 3 or dset.dtype != np.uint8:
            raise raw.error(
                key, f"has {dset.dtype}{dset.shape}, expected (N, H, W, 3) uint8 or compressed frames"
            )
        bgr = cfg.rgb_channel_order == "bgr"

        def post(block: np.ndarray) -> np.ndarray:
            block = block[..., ::-1] if bgr else block
            if cam.resize is None:
                return np.ascontiguousarray(block)
            return np.stack([_resize_rgb(np.ascontiguousarray(b), cam.resize) for b in block])

        h, w = int(dset.shape[1]), int(dset.shape[2])
        out_w, out_h = cam.resize or (w, h)
        frames = _Frames(
            (n, out_h, out_w, 3),
            np.uint8,
            frame=lambda i: post(raw.read(key, slice(i, i + 1)))[0],
            block=lambda a, b: post(raw.read(key, slice(a, b))),
        )
        return frames, (h, w)
    _, get = enc
    first = _decode_rgb(raw, key, 0, get(0))
    h, w = first.shape[:2]
    out_w, out_h = cam.resize or (w, h)

    def frame(i: int) -> np.ndarray:
        img = _decode_rgb(raw, key, i, get(i))
        if img.shape[:2] != (h, w):
            raise raw.error(key, f"frame {i} decodes to {img.shape[1]}x{img.shape[0]}, frame 0 to {w}x{h}")
        return _resize_rgb(img, cam.resize)

    return _Frames((n, out_h, out_w, 3), np.uint8, frame), (h, w)


def _depth_source(
    raw: _Raw, key: str, n: int, cfg: AstribotImportConfig, cam: AstribotCameraConfig, rgb_hw: tuple[int, int]
) -> _Frames:
    """Depth in uint16 mm at the colour image's (raw) size, resized like it."""
    enc = _encoded_frames(raw, key)
    out_w, out_h = cam.resize or (rgb_hw[1], rgb_hw[0])

    def check(i: int, arr: np.ndarray) -> np.ndarray:
        if arr.shape != rgb_hw:
            raise raw.error(
                key,
                f"frame {i} is {arr.shape[1]}x{arr.shape[0]} but rgb is {rgb_hw[1]}x{rgb_hw[0]}; "
                "depth must be registered to the colour image",
            )
        return _resize_depth(_depth_to_mm(arr, cfg.depth_unit_mm), cam.resize)

    if enc is None:
        dset = raw.dataset(key)
        if dset.ndim == 4 and dset.shape[-1] == 1:
            shape = dset.shape[:3]
        elif dset.ndim == 3:
            shape = dset.shape
        else:
            raise raw.error(key, f"has shape {dset.shape}, expected (N, H, W) or compressed frames")
        if dset.dtype.kind not in "uif":
            raise raw.error(key, f"has dtype {dset.dtype}, expected numbers")
        if tuple(shape[1:3]) != rgb_hw:
            raise raw.error(
                key,
                f"is {shape[2]}x{shape[1]} but rgb is {rgb_hw[1]}x{rgb_hw[0]}; "
                "depth must be registered to the colour image",
            )

        def block(a: int, b: int) -> np.ndarray:
            arr = np.asarray(raw.read(key, slice(a, b))).reshape(b - a, *rgb_hw)
            return np.stack([check(a + k, d) for k, d in enumerate(arr)]) if b > a else arr

        return _Frames((n, out_h, out_w), np.uint16, frame=lambda i: block(i, i + 1)[0], block=block)
    _, get = enc
    return _Frames(
        (n, out_h, out_w), np.uint16, lambda i: check(i, _decode_depth(raw, key, i, get(i), rgb_hw))
    )


def _scaled_intrinsics(
    raw: _Raw, key: str, cam: AstribotCameraConfig, emb: Embodiment, view: str, data_wh: tuple[int, int]
) -> np.ndarray:
    """Intrinsics at the stored image size (pixel-centre convention: c' = (c + 0.5) s - 0.5)."""
    intr, ref = cam.intrinsics, (cam.width, cam.height)
    if intr is None:
        spec = next((c for c in emb.cameras if c.name == view), None)
        if spec is None or spec.fx <= 0:
            return np.zeros(4)
        intr, ref = (spec.fx, spec.fy, spec.cx, spec.cy), (spec.width, spec.height)
    fx, fy, cx, cy = (float(v) for v in intr)
    w0, h0 = data_wh
    if ref[0] > 0 and ref != (w0, h0):
        if abs(ref[0] / ref[1] - w0 / h0) > 0.01:
            raise raw.error(
                key,
                f"images are {w0}x{h0} but the intrinsics are for {ref[0]}x{ref[1]} (another aspect "
                "ratio); set cameras.<view>.intrinsics/width/height for this recording",
            )
        s = w0 / ref[0]
        fx, fy, cx, cy = fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5
    if cam.resize is not None:
        sx, sy = cam.resize[0] / w0, cam.resize[1] / h0
        fx, fy, cx, cy = fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5
    return np.array([fx, fy, cx, cy], dtype=np.float64)


_TIME_SCALES = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def _infer_fps(raw: _Raw, time: np.ndarray, unit: str) -> tuple[float, float]:
    """(fps, seconds per raw time unit) from the median step of ``/time``."""
    if time.shape[0] < 2:
        raise raw.error("time", "has fewer than 2 frames; cannot derive fps (set fps in the config)")
    dt = float(np.median(np.diff(time)))
    if not dt > 0:
        raise raw.error("time", f"is not increasing (median step {dt}); set fps in the config")
    if unit == "auto":
        unit = next((u for u, s in _TIME_SCALES.items() if 1e-3 <= dt * s <= 2.0), "")
        if not unit:
            raise raw.error("time", f"median step {dt} fits no unit (s, ms, us, ns); set time_unit or fps")
    return 1.0 / (dt * _TIME_SCALES[unit]), _TIME_SCALES[unit]


def _poses(raw: _Raw, key: str, n: int) -> np.ndarray:
    """(n, 7) poses with unit, w >= 0 quaternions; a far-from-unit quaternion means bad data."""
    pose = raw.numeric(key, n, 7)
    norm = np.linalg.norm(pose[:, 3:], axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 0.05)
    if bad.size:
        t = int(bad[0])
        raise raw.error(key, f"frame {t}: quaternion (xyzw) has norm {norm[t]:.4f}, expected 1")
    pose[:, 3:] = geometry.quat_standardize(pose[:, 3:])
    return pose


# ---------------------------------------------------------------------------------- conversion


def build_astribot_episode(f: h5py.File, path: str | Path, config: AstribotImportConfig) -> Episode:
    """The episode of an open raw file, with images as lazy sources reading from ``f`` (keep it
    open until the episode is written)."""
    raw = _Raw(f, Path(path))
    cfg = config
    emb = cfg.embodiment_spec
    if _attr(f, "format") == FORMAT_NAME:
        raise raw.error(None, "is already a dspv2 episode, not a raw Astribot recording")
    joints_key = "joints_dict/joints_position_state"

    # -- which streams exist and how long each is --------------------------------------------
    lengths: dict[str, int] = {}
    has_time = raw.has("time")
    if has_time:
        lengths["time"] = int(raw.dataset("time").shape[0])
    lengths[joints_key] = int(raw.dataset(joints_key).shape[0])
    pose_keys = {name: f"poses_dict/{rawname}" for name, rawname in cfg.parts.items()}
    for key in pose_keys.values():
        lengths[key] = int(raw.dataset(key).shape[0])
    if cfg.poses_frame == "world":
        lengths[f"poses_dict/{cfg.chassis_pose}"] = int(
            raw.dataset(f"poses_dict/{cfg.chassis_pose}").shape[0]
        )
    cmd_keys = {name: f"command_poses_dict/{rawname}" for name, rawname in cfg.parts.items()}
    use_command = cfg.action_source == "command" or (
        cfg.action_source == "auto" and all(raw.has(k) for k in cmd_keys.values())
    )
    if use_command:
        for key in cmd_keys.values():
            lengths[key] = int(raw.dataset(key).shape[0])
    views: dict[str, AstribotCameraConfig] = {}
    for view, cam in cfg.cameras.items():
        rgb_key = f"images_dict/{cam.raw_name}/rgb"
        if not raw.has(rgb_key):
            if cfg.missing_cameras == "skip":
                continue
            raise raw.error(
                rgb_key, f"is missing (camera {view!r}; set missing_cameras=skip to import without it)"
            )
        views[view] = cam
        lengths[rgb_key] = _stream_length(raw, rgb_key)
        if cam.depth:
            lengths[f"images_dict/{cam.raw_name}/depth"] = _stream_length(
                raw, f"images_dict/{cam.raw_name}/depth"
            )
    ref_key = "time" if has_time else joints_key
    n = lengths[ref_key]
    mismatched = {k: v for k, v in lengths.items() if v != n}
    if mismatched:
        if not cfg.truncate_to_shortest:
            key, count = next(iter(mismatched.items()))
            raise raw.error(
                key,
                f"has {count} frames, /{ref_key} has {n} (or set truncate_to_shortest=true)",
            )
        n = min(lengths.values())
    if n < 1:
        raise raw.error(ref_key, "has no frames")

    # -- vectors ------------------------------------------------------------------------------
    joints_dset = raw.dataset(joints_key)
    if joints_dset.ndim != 2:
        raise raw.error(joints_key, f"has shape {joints_dset.shape}, expected (N, joints)")
    joints = raw.numeric(joints_key, n, int(joints_dset.shape[1]))
    if joints.shape[1] <= max(cfg.chassis_joints):
        raise raw.error(
            joints_key, f"has {joints.shape[1]} columns; chassis_joints {cfg.chassis_joints} need more"
        )
    world = joints[:, list(cfg.chassis_joints)]
    T_world_chassis = None
    if cfg.poses_frame == "world":
        T_world_chassis = geometry.pose_to_matrix(_poses(raw, f"poses_dict/{cfg.chassis_pose}", n))

    def part(kind: str, key: str) -> np.ndarray:
        if kind == "pose":
            pose = _poses(raw, key, n)
            if T_world_chassis is not None:
                pose = geometry.matrix_to_pose(
                    geometry.invert_transform(T_world_chassis) @ geometry.pose_to_matrix(pose)
                )
            return pose
        return cfg.gripper.to_unit(raw.numeric(key, n, 1))

    parts: dict[str, np.ndarray] = {}
    cmd_parts: dict[str, np.ndarray] = {}
    for comp in emb.components:
        if comp.kind == "se2_delta":
            continue
        parts[comp.name] = part(comp.kind, pose_keys[comp.name])
        if use_command:
            cmd_parts[comp.name] = part(comp.kind, cmd_keys[comp.name])
    chassis = emb.chassis
    if chassis is not None:
        parts[chassis] = geometry.se2_deltas_from_trajectory(world)
    state = emb.join(parts).astype(np.float64)
    if use_command:
        action = emb.join({**cmd_parts, **({chassis: parts[chassis]} if chassis else {})}).astype(np.float64)
    else:
        action = np.concatenate([state[1:], state[-1:]], 0)
    if chassis is not None:  # the body-frame motion to execute during step t (t -> t+1); none after the end
        sl = emb.slice(chassis)
        action[:, sl] = np.concatenate([state[1:, sl], np.zeros((1, 3))], 0)

    # -- timing -------------------------------------------------------------------------------
    extras: dict[str, np.ndarray] = {}
    metadata: dict[str, Any] = {}
    if has_time:
        time = raw.numeric("time", n, None)
        if cfg.fps is None:
            fps, scale = _infer_fps(raw, time, cfg.time_unit)
        else:  # a configured fps wins; /time is only kept as timestamps if its unit is clear
            fps, scale = cfg.fps, _TIME_SCALES.get(cfg.time_unit)
            if scale is None and n > 1:
                try:
                    scale = _infer_fps(raw, time, "auto")[1]
                except SourceFormatError:
                    scale = None
        if scale is not None:
            extras["timestamp"] = (time - time[0]) * scale
    elif cfg.fps is None:
        raise raw.error("time", "is missing and no fps is configured")
    else:
        fps = cfg.fps
    if cfg.keep_raw_joints:
        extras["raw_joints_position_state"] = joints

    # -- cameras ------------------------------------------------------------------------------
    cameras: dict[str, CameraData] = {}
    for view, cam in views.items():
        rgb_key = f"images_dict/{cam.raw_name}/rgb"
        rgb, raw_hw = _rgb_source(raw, rgb_key, n, cfg, cam)
        depth = None
        if cam.depth:
            depth = _depth_source(raw, f"images_dict/{cam.raw_name}/depth", n, cfg, cam, raw_hw)
        intr = _scaled_intrinsics(raw, rgb_key, cam, emb, view, (raw_hw[1], raw_hw[0]))
        if cam.mount is not None:
            T_mount = geometry.pose_to_matrix(state[:, emb.slice(cam.mount)])
            T = T_mount @ _rigid(cam.T_mount_cam, f"cameras.{view}.T_mount_cam")
            T[:, 3] = [0.0, 0.0, 0.0, 1.0]
        else:
            T = np.tile(np.eye(4), (n, 1, 1))
        cameras[view] = CameraData(rgb, intr, T, depth, extrinsics_known=cam.mount is not None)

    metadata.update(
        {
            "source_file": raw.path.name,
            "importer": "dspv2.data.importers.astribot",
            "action_source": "command" if use_command else "next_state",
            "poses_frame": cfg.poses_frame,
            "gripper_raw_open": float(cfg.gripper.raw_open),
            "gripper_raw_closed": float(cfg.gripper.raw_closed),
            "import_config": json.dumps(to_dict(cfg), sort_keys=True),
        }
    )
    if n != lengths[ref_key]:
        metadata["truncated_from"] = int(lengths[ref_key])
    return Episode(
        embodiment=emb.name,
        fps=float(fps),
        state=state,
        action=action,
        chassis_world=np.ascontiguousarray(world),
        cameras=cameras,
        task=cfg.task,
        variant=cfg.variant,
        success=cfg.success,
        seed=None,
        source=SOURCE_NAME,
        extras=extras,
        metadata=metadata,
    )


def _attr(f: h5py.File, key: str) -> Any:
    value = f.attrs.get(key)
    return value.decode() if isinstance(value, bytes) else value


def _open_raw(src: Path) -> h5py.File:
    if not src.is_file():
        raise FileNotFoundError(f"source recording not found: {src}")
    try:
        return h5py.File(src, "r")
    except OSError as err:
        raise SourceFormatError(
            src, None, f"cannot open as HDF5 (truncated or not an HDF5 file): {err}"
        ) from None


def _wrap_episode_error(src: Path, err: EpisodeError) -> SourceFormatError:
    return SourceFormatError(src, None, f"converted episode is invalid: {err}")


def load_astribot_episode(src: str | Path, config: AstribotImportConfig | None = None) -> Episode:
    """Convert one recording fully in memory (small files, tests, inspection)."""
    src = Path(src)
    cfg = config or AstribotImportConfig()
    with _open_raw(src) as f:
        ep = build_astribot_episode(f, src, cfg)
        for cam in ep.cameras.values():
            cam.rgb = np.asarray(cam.rgb[:])
            if cam.depth is not None:
                cam.depth = np.asarray(cam.depth[:])
    try:
        ep.validate()
    except EpisodeError as err:
        raise _wrap_episode_error(src, err) from None
    return ep


def import_astribot_file(
    src: str | Path, dst: str | Path, config: AstribotImportConfig | None = None, overwrite: bool = False
) -> Path:
    """Convert one recording to the episode file ``dst`` (streamed frame blocks, atomic write)."""
    src, dst = Path(src), Path(dst)
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} already exists; pass overwrite=True to replace it")
    if dst.exists() and src.resolve() == dst.resolve():
        raise ValueError(f"{src}: output would replace the source recording")
    cfg = config or AstribotImportConfig()
    with _open_raw(src) as f:
        ep = build_astribot_episode(f, src, cfg)
        try:
            return write_episode(
                dst,
                ep,
                overwrite=overwrite,
                compression=cfg.compression,
                compression_level=cfg.compression_level,
            )
        except EpisodeError as err:
            raise _wrap_episode_error(src, err) from None


def _import_job(src: Path, dst: Path, config: AstribotImportConfig, overwrite: bool) -> Path:
    return import_astribot_file(src, dst, config, overwrite)


RAW_SUFFIXES = (".hdf5", ".h5")


def find_recordings(src: str | Path) -> list[Path]:
    """A single file, or the ``*.hdf5`` / ``*.h5`` files of a folder (sorted, not recursive)."""
    src = Path(src)
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise FileNotFoundError(f"source not found: {src}")
    return sorted(
        p for p in src.iterdir() if p.suffix in RAW_SUFFIXES and p.is_file() and not p.name.startswith(".")
    )


def output_path(src: Path, out_dir: Path) -> Path:
    """Episode file for a recording: same stem, so the mapping is obvious and re-runs find it."""
    return Path(out_dir) / f"{Path(src).stem}.hdf5"


def import_astribot(
    src: str | Path,
    out_dir: str | Path,
    config: AstribotImportConfig | None = None,
    overwrite: bool = False,
    workers: int = 1,
    progress: bool = True,
) -> ImportReport:
    """Convert every recording of ``src`` (file or folder) into ``out_dir``.

    Idempotent: outputs that exist are skipped unless ``overwrite``. A bad recording is reported
    in the returned :class:`ImportReport` and the others still convert; nothing already written is
    touched (outputs are written atomically, never over an existing file without ``overwrite``).
    """
    cfg = config or AstribotImportConfig()
    src, out_dir = Path(src), Path(out_dir)
    files = find_recordings(src)
    if not files:
        raise FileNotFoundError(f"no recordings (*{', *'.join(RAW_SUFFIXES)}) in {src}")
    src_dir = src.parent if src.is_file() else src
    if out_dir.exists() and out_dir.resolve() == src_dir.resolve():
        raise ValueError(f"--out {out_dir} is the source folder; choose a separate output folder")
    jobs = [(p, output_path(p, out_dir)) for p in files]
    seen: dict[Path, Path] = {}
    for p, dst in jobs:
        if dst in seen:
            raise ValueError(f"{seen[dst].name} and {p.name} would both be written to {dst.name}")
        seen[dst] = p
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out_dir)  # left by a killed import
    return run_batch(
        _import_job, jobs, cfg, overwrite=overwrite, workers=workers, progress=progress, desc="astribot"
    )
