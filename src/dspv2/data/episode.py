"""The episode format: one HDF5 file per demonstration, the contract between the
simulator's collector, the importers and preprocessing.

Layout (full description with units and frames in ``docs/episode_format.md``)::

    /  attrs: format="dspv2-episode", version=1, embodiment, fps, task, variant, success, seed, source
    /cameras/<name>/rgb         (N, H, W, 3) uint8        one frame per chunk, compressed
    /cameras/<name>/depth       (N, H, W)    uint16 mm    optional, registered to rgb; 0 = invalid
    /cameras/<name>/intrinsics  (4,)         float64     fx, fy, cx, cy (all 0 = unknown)
    /cameras/<name>/T_base_cam  (N, 4, 4)    float64     OpenCV camera frame in the base frame
    /state                      (N, D)       float64     embodiment vector; chassis = delta into t
    /action                     (N, D)       float64     commanded vector; chassis = delta during t
    /chassis_world              (N, 3)       float64     x, y, yaw in the world (odometry input)
    /extras/<key>               any numeric array (e.g. per-step stage flags, (N, ...))
    /extras/object_pose_<name>  (N, 7)       float64     a tracked object's pose in the base frame
                                                         (xyz + quaternion xyzw; simulated episodes)
    /metadata                   attrs only: free-form provenance (str / int / float / bool)

Files are written to a temporary name and linked into place atomically, so a reader never sees
a half-written episode and an existing file is never replaced unless asked. Readers validate the
schema on open and raise :class:`EpisodeError` naming the file and the field.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import h5py
import numpy as np
from tqdm import tqdm

from dspv2.embodiment import Embodiment, get_embodiment
from dspv2.errors import UserError
from dspv2.safe_io import check_disk_full, discard, ensure_free_space, temp_path, writing_h5

# extras/<prefix><name>: per-frame ground-truth pose of the task object <name> (training-only targets)
OBJECT_POSE_PREFIX = "object_pose_"

FORMAT_NAME = "dspv2-episode"
FORMAT_VERSION = 1
EPISODE_SUFFIX = ".hdf5"

# Tolerances of the sanity checks. Quaternions are stored unit-norm (importers and the simulator
# normalize), so 1e-3 only admits float noise; rotations of T_base_cam likewise.
QUAT_NORM_TOL = 1e-3
ROTATION_TOL = 1e-4
SCALAR_RANGE_TOL = 1e-6

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_EPISODE_NAME_RE = re.compile(r"^episode_(\d+)\.hdf5$")
MetadataValue = str | int | float | bool


class EpisodeError(UserError, ValueError):
    """An episode (file or in-memory) breaks the format. ``path`` and ``field`` say where."""

    def __init__(self, message: str, path: str | os.PathLike | None = None, field: str | None = None):
        self.path = Path(path) if path is not None else None
        self.field = field
        self.detail = message
        prefix = f"{self.path.name}: " if self.path is not None else ""
        super().__init__(prefix + message)


@runtime_checkable
class FrameSource(Protocol):
    """Anything that behaves like a read-only (N, ...) array: numpy, an h5py dataset, or a lazy
    decoder. Lets the importers stream frames into :func:`write_episode` without holding a whole
    episode of full-resolution images in memory."""

    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> np.dtype: ...

    def __getitem__(self, index: Any) -> np.ndarray: ...


@dataclass
class CameraData:
    """One camera of an episode.

    ``rgb`` / ``depth`` may be numpy arrays or any :class:`FrameSource`; ``rgb`` is None only in an
    episode read with ``load_images=False``. ``extrinsics_known=False`` marks a ``T_base_cam`` that
    is a placeholder (identity) because the mount calibration is not known.
    """

    rgb: np.ndarray | FrameSource | None
    intrinsics: np.ndarray
    T_base_cam: np.ndarray
    depth: np.ndarray | FrameSource | None = None
    extrinsics_known: bool = True

    @property
    def intrinsics_known(self) -> bool:
        return bool(np.any(np.asarray(self.intrinsics) != 0))


@dataclass
class Episode:
    """Everything in one episode file. Arrays are kept as given; :meth:`validate` checks them."""

    embodiment: str
    fps: float
    state: np.ndarray
    action: np.ndarray
    chassis_world: np.ndarray
    cameras: dict[str, CameraData] = field(default_factory=dict)
    task: str = ""
    variant: str = ""
    success: bool = False
    seed: int | None = None
    source: str = ""
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, MetadataValue] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(np.shape(self.state)[0]) if np.ndim(self.state) >= 1 else 0

    def __len__(self) -> int:
        return self.num_frames

    def validate(self, embodiment: Embodiment | str | None = None, require_images: bool = True) -> None:
        """Check every field against the format; raise :class:`EpisodeError` naming the first bad one.

        ``embodiment`` defaults to the preset named by ``self.embodiment``; for a custom embodiment
        that is not a preset and not given, only the layout-independent checks run.
        Image arrays are checked by shape and dtype only (never loaded), so this is cheap on lazy
        sources.
        """
        _validate_episode(self, _resolve_embodiment(self.embodiment, embodiment), require_images)


# ---------------------------------------------------------------------------------- validation


def _resolve_embodiment(name: str, embodiment: Embodiment | str | None) -> Embodiment | None:
    if isinstance(embodiment, str):
        embodiment = get_embodiment(embodiment)
    if embodiment is not None:
        if embodiment.name != name:
            raise EpisodeError(
                f"episode is for embodiment {name!r}, expected {embodiment.name!r}", field="/attrs/embodiment"
            )
        return embodiment
    try:
        return get_embodiment(name)
    except KeyError:
        return None


def _fail(field_: str, message: str) -> None:
    raise EpisodeError(f"{field_} {message}", field=field_)


def _check_array(
    value: Any, field_: str, shape: Sequence[int | None], dtype: type | np.dtype, finite: bool = False
) -> None:
    """Shape (None = any size) and exact dtype of an array-like; optionally that it is all finite."""
    if value is None:
        _fail(field_, "is missing")
    if not hasattr(value, "shape") or not hasattr(value, "dtype"):
        _fail(field_, f"must be an array, got {type(value).__name__}")
    actual = tuple(int(s) for s in value.shape)
    expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if len(actual) != len(shape) or any(e is not None and e != a for e, a in zip(shape, actual)):
        _fail(field_, f"has shape {actual}, expected {expected}")
    if np.dtype(value.dtype) != np.dtype(dtype):
        _fail(field_, f"has dtype {np.dtype(value.dtype)}, expected {np.dtype(dtype)}")
    if finite:
        arr = np.asarray(value)
        if not np.isfinite(arr).all():
            bad = np.argwhere(~np.isfinite(arr))[0]
            _fail(field_, f"has a non-finite value {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")


def _check_frames(value: Any, field_: str, n: int) -> None:
    count = int(value.shape[0])
    if count != n:
        _fail(field_, f"has {count} frames, /state has {n}")


def _check_name(name: Any, what: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise EpisodeError(
            f"{what} name {name!r} must be letters, digits, '_', '.', '-' (no '/')", field=what
        )


def _check_vector(arr: np.ndarray, field_: str, emb: Embodiment) -> None:
    """Layout-aware checks: unit quaternions, wrapped chassis yaw, bounded scalars.

    Either sign of a quaternion is accepted (q and -q are the same rotation; the writers of this
    project store w >= 0, recorders of real robots need not). Policies never regress the raw sign:
    they learn a continuous rotation representation (``dspv2.embodiment.FeatureLayout``).
    """
    for comp, sl in emb.slices().items():
        c = emb.component(comp)
        part = arr[:, sl]
        if c.kind == "pose":
            q = part[:, 3:7]
            norm = np.linalg.norm(q, axis=-1)
            bad = np.flatnonzero(np.abs(norm - 1.0) > QUAT_NORM_TOL)
            if bad.size:
                t = int(bad[0])
                _fail(
                    f"{field_}[:, {sl.start + 3}:{sl.stop}]",
                    f"({comp} quaternion) is not unit-norm at frame {t}: |q| = {norm[t]:.6f} "
                    "(use dspv2.geometry.quat_standardize)",
                )
        elif c.kind == "se2_delta":
            yaw = part[:, 2]
            bad = np.flatnonzero(np.abs(yaw) > math.pi + 1e-9)
            if bad.size:
                t = int(bad[0])
                _fail(
                    f"{field_}[:, {sl.start + 2}]",
                    f"({comp} delta yaw) is outside (-pi, pi] at frame {t}: {yaw[t]:.6f} "
                    "(deltas are body-frame and wrapped, see dspv2.geometry.se2_deltas_from_trajectory)",
                )
        elif c.kind == "scalar" and c.low is not None and c.high is not None:
            v = part[:, 0]
            bad = np.flatnonzero((v < c.low - SCALAR_RANGE_TOL) | (v > c.high + SCALAR_RANGE_TOL))
            if bad.size:
                t = int(bad[0])
                _fail(
                    f"{field_}[:, {sl.start}]",
                    f"({comp}) is {v[t]:.6g} at frame {t}, outside [{c.low}, {c.high}]"
                    + (" (1 = open)" if "gripper" in comp else ""),
                )


def _check_transform(T: np.ndarray, field_: str) -> None:
    if not np.allclose(T[:, 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        t = int(np.flatnonzero(~np.all(np.isclose(T[:, 3, :], [0, 0, 0, 1], atol=1e-9), axis=-1))[0])
        _fail(field_, f"frame {t}: last row is {T[t, 3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ROTATION_TOL) | (det < 0))
    if bad.size:
        t = int(bad[0])
        _fail(
            field_, f"frame {t}: rotation is not orthonormal (|RR^T - I| = {err[t]:.2e}, det = {det[t]:.4f})"
        )


def _validate_episode(ep: Episode, emb: Embodiment | None, require_images: bool) -> None:
    for attr in ("embodiment", "task", "variant", "source"):
        if not isinstance(getattr(ep, attr), str):
            _fail(f"/attrs/{attr}", f"must be a string, got {getattr(ep, attr)!r}")
    if not ep.embodiment:
        _fail("/attrs/embodiment", "must be a non-empty preset/embodiment name")
    fps = ep.fps
    if (
        isinstance(fps, (bool, np.bool_))
        or not isinstance(fps, (int, float, np.number))
        or not fps > 0
        or not math.isfinite(fps)
    ):
        _fail("/attrs/fps", f"must be a positive number, got {ep.fps!r}")
    if not isinstance(ep.success, (bool, np.bool_)):
        _fail("/attrs/success", f"must be a bool, got {ep.success!r}")
    if ep.seed is not None and (
        isinstance(ep.seed, bool) or not isinstance(ep.seed, (int, np.integer)) or ep.seed < 0
    ):
        _fail("/attrs/seed", f"must be None or a non-negative integer, got {ep.seed!r}")

    _check_array(ep.state, "/state", (None, None), np.float64, finite=True)
    n, d = (int(s) for s in ep.state.shape)
    if n < 1:
        _fail("/state", "has 0 frames; an episode needs at least one")
    if emb is not None and d != emb.dim:
        _fail("/state", f"has shape {(n, d)}, expected (N, {emb.dim}) for embodiment {emb.name!r}")
    _check_array(ep.action, "/action", (None, d), np.float64, finite=True)
    _check_frames(ep.action, "/action", n)
    _check_array(ep.chassis_world, "/chassis_world", (None, 3), np.float64, finite=True)
    _check_frames(ep.chassis_world, "/chassis_world", n)
    if emb is not None:
        _check_vector(np.asarray(ep.state), "/state", emb)
        _check_vector(np.asarray(ep.action), "/action", emb)

    if not isinstance(ep.cameras, Mapping):
        _fail("/cameras", f"must be a dict of CameraData, got {type(ep.cameras).__name__}")
    for name, cam in ep.cameras.items():
        _check_name(name, "/cameras/<name>")
        where = f"/cameras/{name}"
        if not isinstance(cam, CameraData):
            _fail(where, f"must be a CameraData, got {type(cam).__name__}")
        hw: tuple[int, int] | None = None
        if cam.rgb is None:
            if require_images:
                _fail(f"{where}/rgb", "is missing")
        else:
            _check_array(cam.rgb, f"{where}/rgb", (None, None, None, 3), np.uint8)
            _check_frames(cam.rgb, f"{where}/rgb", n)
            hw = (int(cam.rgb.shape[1]), int(cam.rgb.shape[2]))
            if hw[0] < 1 or hw[1] < 1:
                _fail(f"{where}/rgb", f"has an empty image size {hw}")
        if cam.depth is not None:
            _check_array(cam.depth, f"{where}/depth", (None, None, None), np.uint16)
            _check_frames(cam.depth, f"{where}/depth", n)
            dhw = (int(cam.depth.shape[1]), int(cam.depth.shape[2]))
            if hw is not None and dhw != hw:
                _fail(
                    f"{where}/depth",
                    f"is {dhw[0]}x{dhw[1]} but rgb is {hw[0]}x{hw[1]}; depth must be registered to the "
                    "colour image (one set of intrinsics per camera)",
                )
        _check_array(cam.intrinsics, f"{where}/intrinsics", (4,), np.float64, finite=True)
        fx, fy = float(cam.intrinsics[0]), float(cam.intrinsics[1])
        if cam.intrinsics_known and (fx <= 0 or fy <= 0):
            _fail(
                f"{where}/intrinsics",
                f"fx, fy must be > 0 (or all four 0 = unknown), got {list(cam.intrinsics)}",
            )
        _check_array(cam.T_base_cam, f"{where}/T_base_cam", (None, 4, 4), np.float64, finite=True)
        _check_frames(cam.T_base_cam, f"{where}/T_base_cam", n)
        _check_transform(np.asarray(cam.T_base_cam), f"{where}/T_base_cam")
        if not isinstance(cam.extrinsics_known, (bool, np.bool_)):
            _fail(f"{where}/attrs/extrinsics_known", f"must be a bool, got {cam.extrinsics_known!r}")

    for key, value in ep.extras.items():
        _check_name(key, "/extras/<key>")
        if not isinstance(value, np.ndarray):
            _fail(f"/extras/{key}", f"must be a numpy array, got {type(value).__name__}")
        if value.dtype.kind not in "biufS":
            _fail(f"/extras/{key}", f"has dtype {value.dtype}; extras hold numeric, bool or bytes arrays")
    for key, value in ep.metadata.items():
        _check_name(key, "/metadata/<key>")
        if not isinstance(value, (str, bool, int, float, np.integer, np.floating, np.bool_)):
            _fail(f"/metadata/{key}", f"must be a str, int, float or bool, got {type(value).__name__}")


# ---------------------------------------------------------------------------------- writing


def _compression_kwargs(compression: str | None, level: int | None) -> dict[str, Any]:
    if compression in (None, "none"):
        return {}
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4 if level is None else int(level)}
    if compression == "lzf":
        return {"compression": "lzf"}
    raise ValueError(f"compression must be 'gzip', 'lzf' or 'none', got {compression!r}")


def _frame_block(frame_bytes: int, budget_bytes: int = 64 << 20) -> int:
    return max(1, budget_bytes // max(1, frame_bytes))


def _copy_frames(
    dst: h5py.Dataset, src: Any, field_: str, bar: tqdm | None, frame_shape: tuple[int, ...]
) -> None:
    """Stream ``src`` into ``dst`` in ~64 MB blocks, checking what a lazy source actually returns."""
    n = dst.shape[0]
    frame_bytes = int(np.prod(frame_shape)) * dst.dtype.itemsize
    step = _frame_block(frame_bytes)
    for start in range(0, n, step):
        stop = min(n, start + step)
        ensure_free_space(dst.file.filename, (stop - start) * frame_bytes)  # HDF5 cannot survive ENOSPC
        block = np.asarray(src[start:stop])
        if block.shape != (stop - start, *frame_shape) or block.dtype != dst.dtype:
            raise EpisodeError(
                f"{field_} source returned {block.dtype}{block.shape} for frames {start}:{stop}, "
                f"expected {dst.dtype}{(stop - start, *frame_shape)}",
                field=field_,
            )
        dst[start:stop] = block
        if bar is not None:
            bar.update(stop - start)


def _write_contents(f: h5py.File, ep: Episode, comp: dict[str, Any], progress: bool, desc: str) -> None:
    ensure_free_space(f.filename, 0)
    f.attrs["format"] = FORMAT_NAME
    f.attrs["version"] = FORMAT_VERSION
    f.attrs["embodiment"] = ep.embodiment
    f.attrs["fps"] = float(ep.fps)
    f.attrs["task"] = ep.task
    f.attrs["variant"] = ep.variant
    f.attrs["success"] = bool(ep.success)
    f.attrs["seed"] = -1 if ep.seed is None else int(ep.seed)
    f.attrs["source"] = ep.source
    n = ep.num_frames
    for key in ("state", "action", "chassis_world"):
        f.create_dataset(key, data=np.asarray(getattr(ep, key)), chunks=True, **comp)
    cams = f.create_group("cameras")
    total = sum(n * (1 + (c.depth is not None)) for c in ep.cameras.values())
    with tqdm(total=total, desc=desc, unit="frame", disable=not progress, leave=False) as bar:
        for name, cam in ep.cameras.items():
            g = cams.create_group(name)
            g.attrs["extrinsics_known"] = bool(cam.extrinsics_known)
            g.create_dataset("intrinsics", data=np.asarray(cam.intrinsics))
            g.create_dataset("T_base_cam", data=np.asarray(cam.T_base_cam), chunks=True, **comp)
            for key, src, shuffle in (("rgb", cam.rgb, False), ("depth", cam.depth, True)):
                if src is None:
                    continue
                frame_shape = tuple(int(s) for s in src.shape[1:])
                dset = g.create_dataset(
                    key,
                    shape=(n, *frame_shape),
                    dtype=np.dtype(src.dtype),
                    chunks=(1, *frame_shape),
                    shuffle=shuffle and bool(comp),
                    **comp,
                )
                _copy_frames(dset, src, f"/cameras/{name}/{key}", bar, frame_shape)
    ext = f.create_group("extras")
    for key, value in ep.extras.items():
        ext.create_dataset(key, data=value, **(comp if value.ndim > 0 and value.size > 0 else {}))
    meta = f.create_group("metadata")
    for key, value in ep.metadata.items():
        meta.attrs[key] = value.item() if isinstance(value, np.generic) else value


def write_episode(
    path: str | os.PathLike,
    episode: Episode,
    overwrite: bool = False,
    *,
    embodiment: Embodiment | str | None = None,
    compression: str | None = "gzip",
    compression_level: int | None = 1,
    progress: bool = False,
) -> Path:
    """Validate ``episode`` and write it to ``path`` atomically; returns the path.

    The file is built under a hidden temporary name in the destination folder (so the final move
    is a same-filesystem rename) and is removed if anything fails, so no partial file is ever
    left. Without ``overwrite`` the final step is a hard link, which fails atomically if ``path``
    appeared meanwhile (e.g. a parallel collector picked the same name): an existing file is never
    replaced. A full disk raises :class:`~dspv2.safe_io.DiskFullError` naming ``path`` (and leaves
    no temporary behind). Images are chunked one frame per chunk so that random frame access
    decompresses one frame. gzip (default, level 1) is readable by any HDF5 tool; lzf is ~4x
    faster but h5py-only.
    """
    path = Path(path)
    if path.suffix != EPISODE_SUFFIX:
        raise ValueError(f"{path}: episode files end in {EPISODE_SUFFIX}")
    if not overwrite and path.exists():
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it")
    episode.validate(embodiment)
    comp = _compression_kwargs(compression, compression_level)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        with writing_h5(tmp, path) as f:
            _write_contents(f, episode, comp, progress, desc=path.name)
        try:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        except OSError as err:
            check_disk_full(path, err)
            raise
        if overwrite:
            os.replace(tmp, path)
        else:
            _link_no_clobber(tmp, path)
    except BaseException:
        discard(tmp)
        raise
    tmp.unlink(missing_ok=True)  # after the hard link, the temporary name is a second link
    return path


def _link_no_clobber(tmp: Path, path: Path) -> None:
    """Move ``tmp`` to ``path`` unless ``path`` exists, atomically where the filesystem allows."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it") from None
    except OSError:  # filesystems without hard links: check-then-rename (tiny race window)
        if path.exists():
            raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it") from None
        os.replace(tmp, path)


# ---------------------------------------------------------------------------------- reading


def _py_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


class EpisodeReader:
    """Lazy, validated access to one episode file: small arrays are loaded on open, images are
    read frame by frame on request (what preprocessing and datasets need).

    Use as a context manager. Opening checks the whole schema (format, version, every dataset's
    presence, shape, dtype and frame count, finite values, quaternions) without touching image
    data; a corrupt image chunk found later raises :class:`EpisodeError` naming the dataset.
    """

    def __init__(
        self, path: str | os.PathLike, embodiment: Embodiment | str | None = None, validate: bool = True
    ):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"episode file not found: {self.path}")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as err:
            raise EpisodeError(
                f"cannot open as HDF5 (truncated or not an HDF5 file): {err}", self.path
            ) from None
        try:
            self._load(embodiment, validate)
        except EpisodeError as err:
            self._f.close()
            raise EpisodeError(err.detail, self.path, err.field) from None
        except (OSError, KeyError, ValueError, TypeError) as err:
            self._f.close()
            raise EpisodeError(f"unreadable ({type(err).__name__}: {err})", self.path) from None

    # -- opening ------------------------------------------------------------------------------
    def _dataset(self, key: str) -> h5py.Dataset:
        obj = self._f.get(key)
        if obj is None:
            raise EpisodeError(f"/{key} is missing", field=f"/{key}")
        if not isinstance(obj, h5py.Dataset):
            raise EpisodeError(f"/{key} is a {type(obj).__name__}, expected a dataset", field=f"/{key}")
        return obj

    def _read(self, key: str) -> np.ndarray:
        dset = self._dataset(key)
        try:
            return dset[()]
        except (OSError, ValueError) as err:
            raise EpisodeError(
                f"/{key} cannot be read (corrupt or truncated): {err}", field=f"/{key}"
            ) from None

    def _load(self, embodiment: Embodiment | str | None, validate: bool) -> None:
        attrs = {k: _py_attr(v) for k, v in self._f.attrs.items()}
        fmt = attrs.get("format")
        if fmt != FORMAT_NAME:
            hint = ""
            if "images_dict" in self._f or "poses_dict" in self._f:
                hint = " (this looks like a raw Astribot recording: convert it with `dspv2 import astribot`)"
            raise EpisodeError(
                f"/attrs/format is {fmt!r}, expected {FORMAT_NAME!r}{hint}", field="/attrs/format"
            )
        version = attrs.get("version")
        if not isinstance(version, int) or version < 1:
            raise EpisodeError(
                f"/attrs/version is {version!r}, expected {FORMAT_VERSION}", field="/attrs/version"
            )
        if version > FORMAT_VERSION:
            raise EpisodeError(
                f"/attrs/version is {version}: written by a newer dspv2; this one reads {FORMAT_VERSION}",
                field="/attrs/version",
            )
        for key in ("embodiment", "fps", "task", "variant", "success", "seed", "source"):
            if key not in attrs:
                raise EpisodeError(f"/attrs/{key} is missing", field=f"/attrs/{key}")
        self.version: int = version
        self.embodiment_name: str = attrs["embodiment"]
        self.fps: float = attrs["fps"]
        self.task: str = attrs["task"]
        self.variant: str = attrs["variant"]
        self.success: bool = attrs["success"]
        self.seed: int | None = None if attrs["seed"] == -1 else attrs["seed"]
        self.source: str = attrs["source"]
        self.state = self._read("state")
        self.action = self._read("action")
        self.chassis_world = self._read("chassis_world")
        self._cams: dict[str, h5py.Group] = {}
        self._intrinsics: dict[str, np.ndarray] = {}
        self._T: dict[str, np.ndarray] = {}
        self._ext_known: dict[str, bool] = {}
        grp = self._f.get("cameras")
        if grp is None or not isinstance(grp, h5py.Group):
            raise EpisodeError("/cameras group is missing", field="/cameras")
        for name, g in grp.items():
            if not isinstance(g, h5py.Group):
                raise EpisodeError(f"/cameras/{name} is not a group", field=f"/cameras/{name}")
            self._cams[name] = g
            for key in ("rgb",) + (("depth",) if "depth" in g else ()):
                self._dataset(f"cameras/{name}/{key}")
            self._intrinsics[name] = self._read(f"cameras/{name}/intrinsics")
            self._T[name] = self._read(f"cameras/{name}/T_base_cam")
            self._ext_known[name] = bool(_py_attr(g.attrs.get("extrinsics_known", True)))
        ext = self._f.get("extras")
        self._extras: dict[str, h5py.Dataset] = dict(ext.items()) if isinstance(ext, h5py.Group) else {}
        meta = self._f.get("metadata")
        self.metadata: dict[str, Any] = (
            {k: _py_attr(v) for k, v in meta.attrs.items()} if isinstance(meta, h5py.Group) else {}
        )
        self.embodiment = _resolve_embodiment(self.embodiment_name, embodiment)
        if validate:
            # the lazy h5py datasets stand in for images: validation only reads their shape/dtype
            _validate_episode(self._episode(None, lazy=True, extras={}), self.embodiment, True)

    # -- attributes ---------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    def __len__(self) -> int:
        return self.num_frames

    @property
    def camera_names(self) -> list[str]:
        return list(self._cams)

    @property
    def extra_names(self) -> list[str]:
        return list(self._extras)

    def _camera(self, name: str) -> h5py.Group:
        if not self._f.id.valid:
            raise ValueError(f"{self.path.name}: the reader is closed")
        if name not in self._cams:
            raise KeyError(f"{self.path.name}: no camera {name!r}; cameras: {self.camera_names}")
        return self._cams[name]

    def has_depth(self, camera: str) -> bool:
        return "depth" in self._camera(camera)

    def image_size(self, camera: str) -> tuple[int, int]:
        """(height, width) of the camera's images."""
        shape = self._camera(camera)["rgb"].shape
        return int(shape[1]), int(shape[2])

    def intrinsics(self, camera: str) -> np.ndarray:
        self._camera(camera)
        return self._intrinsics[camera].copy()

    def T_base_cam(self, camera: str) -> np.ndarray:
        self._camera(camera)
        return self._T[camera].copy()

    def extrinsics_known(self, camera: str) -> bool:
        self._camera(camera)
        return self._ext_known[camera]

    # -- frame access -------------------------------------------------------------------------
    def _frames(self, camera: str, key: str, index: int | slice | Sequence[int]) -> np.ndarray:
        g = self._camera(camera)
        if key not in g:
            raise KeyError(f"{self.path.name}: camera {camera!r} has no {key}")
        dset = g[key]
        field_ = f"/cameras/{camera}/{key}"
        try:
            if isinstance(index, (int, np.integer)):
                i = int(index)
                if not -dset.shape[0] <= i < dset.shape[0]:
                    raise IndexError(f"{self.path.name}: frame {i} out of range for {dset.shape[0]} frames")
                return dset[i]
            if isinstance(index, slice):
                return dset[index]
            idx = np.asarray(index, dtype=np.int64)
            uniq, inverse = np.unique(idx, return_inverse=True)  # h5py wants increasing indices
            return dset[uniq.tolist()][inverse]
        except (OSError, RuntimeError) as err:
            raise EpisodeError(
                f"{field_} cannot be read (corrupt or truncated): {err}", self.path, field_
            ) from None

    def rgb(self, camera: str, index: int | slice | Sequence[int]) -> np.ndarray:
        """(H, W, 3) uint8 for an int index, (K, H, W, 3) for a slice or list of frame indices."""
        return self._frames(camera, "rgb", index)

    def depth(self, camera: str, index: int | slice | Sequence[int]) -> np.ndarray:
        """(H, W) / (K, H, W) uint16 millimetres, 0 = invalid."""
        return self._frames(camera, "depth", index)

    def observation(
        self, t: int, cameras: Sequence[str], depth_cameras: Sequence[str] | None = None
    ) -> dict[str, Any]:
        """Frame t as the live raw observation (what the robot client sends, ``dspv2.observation``):
        the cameras' rgb, intrinsics and ``T_base_cam``, the depth of ``depth_cameras`` (default:
        every listed camera that recorded one), the state, and the odometry (the base's pose in its
        frame at the episode's first frame)."""
        from dspv2 import geometry

        missing = [c for c in cameras if c not in self.camera_names]
        if missing:
            raise KeyError(f"{self.path.name} lacks cameras {missing}; it has {self.camera_names}")
        obs: dict[str, Any] = {
            "rgb": {c: self.rgb(c, t) for c in cameras},
            "depth": {
                c: self.depth(c, t)
                for c in (cameras if depth_cameras is None else depth_cameras)
                if self.has_depth(c)
            },
            "intrinsics": {c: self.intrinsics(c) for c in cameras},
            "T_base_cam": {c: self.T_base_cam(c)[t] for c in cameras},
            "state": self.state[t],
            "odometry": geometry.se2_delta(self.chassis_world[0], self.chassis_world[t]),
        }
        return obs

    def extra(self, key: str) -> np.ndarray:
        if key not in self._extras:
            raise KeyError(f"{self.path.name}: no extra {key!r}; extras: {self.extra_names}")
        try:
            return self._extras[key][()]
        except (OSError, ValueError) as err:
            raise EpisodeError(f"/extras/{key} cannot be read: {err}", self.path, f"/extras/{key}") from None

    # -- whole episode ------------------------------------------------------------------------
    def _episode(self, cameras: Sequence[str] | None, lazy: bool, extras: dict[str, np.ndarray]) -> Episode:
        names = self.camera_names if cameras is None else list(cameras)
        cams = {}
        for name in names:
            g = self._camera(name)
            rgb: Any = g["rgb"] if lazy else None
            depth: Any = g["depth"] if (lazy and "depth" in g) else None
            cams[name] = CameraData(rgb, self._intrinsics[name], self._T[name], depth, self._ext_known[name])
        return Episode(
            embodiment=self.embodiment_name,
            fps=self.fps,
            state=self.state,
            action=self.action,
            chassis_world=self.chassis_world,
            cameras=cams,
            task=self.task,
            variant=self.variant,
            success=self.success,
            seed=self.seed,
            source=self.source,
            extras=extras,
            metadata=dict(self.metadata),
        )

    def to_episode(self, cameras: Sequence[str] | None = None, load_images: bool = True) -> Episode:
        """The episode in memory; ``load_images=False`` leaves ``rgb``/``depth`` as None."""
        ep = self._episode(cameras, lazy=False, extras={k: self.extra(k) for k in self.extra_names})
        if load_images:
            for name, cam in ep.cameras.items():
                cam.rgb = self.rgb(name, slice(None))
                if self.has_depth(name):
                    cam.depth = self.depth(name, slice(None))
        return ep

    def close(self) -> None:
        if getattr(self, "_f", None) is not None and self._f.id.valid:
            self._f.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return (
            f"EpisodeReader({str(self.path)!r}, frames={self.num_frames}, "
            f"embodiment={self.embodiment_name!r}, "
            f"cameras={self.camera_names})"
        )


def read_episode(
    path: str | os.PathLike,
    cameras: Sequence[str] | None = None,
    load_images: bool = True,
    embodiment: Embodiment | str | None = None,
) -> Episode:
    """Read and validate a whole episode (``cameras`` = subset to load, default all)."""
    with EpisodeReader(path, embodiment=embodiment) as reader:
        return reader.to_episode(cameras=cameras, load_images=load_images)


def verify_episode(path: str | os.PathLike) -> None:
    """Open, validate and read back *every* byte of an episode; raise EpisodeError naming the part.

    Opening checks the schema and the small arrays only; damage inside image data shows up only
    when that frame is read. This reads all frames (in ~64 MB blocks), so it costs about as much
    as decompressing the file once: use it before reusing a file that a crash or a bad disk may
    have damaged.
    """
    with EpisodeReader(path) as reader:
        for name in reader.camera_names:
            for key in ("rgb", "depth"):
                if key == "depth" and not reader.has_depth(name):
                    continue
                dset = reader._camera(name)[key]
                step = _frame_block(int(np.prod(dset.shape[1:])) * dset.dtype.itemsize)
                for start in range(0, dset.shape[0], step):
                    reader._frames(name, key, slice(start, start + step))
        for key in reader.extra_names:
            reader.extra(key)


# ---------------------------------------------------------------------------------- folders


def list_episodes(folder: str | os.PathLike) -> list[Path]:
    """Episode files (``*.hdf5``, not hidden temporaries) in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"episode folder not found: {folder}")
    return sorted(p for p in folder.glob(f"*{EPISODE_SUFFIX}") if p.is_file() and not p.name.startswith("."))


def episode_filename(index: int) -> str:
    """``episode_000123.hdf5``; zero-padded so that name order is index order."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"episode index must be a non-negative integer, got {index!r}")
    return f"episode_{int(index):06d}{EPISODE_SUFFIX}"


def next_episode_path(folder: str | os.PathLike) -> Path:
    """The first ``episode_<k>.hdf5`` after the highest index present (single-writer use).

    Parallel collectors should not race on this: name each episode by its unique seed,
    ``folder / episode_filename(seed)``. Either way :func:`write_episode` never replaces an
    existing file, so a collision fails loudly instead of losing data.
    """
    folder = Path(folder)
    indices = [
        int(m.group(1))
        for p in (folder.iterdir() if folder.is_dir() else ())
        if (m := _EPISODE_NAME_RE.match(p.name))
    ]
    return folder / episode_filename(max(indices, default=-1) + 1)


def iter_episodes(folder: str | os.PathLike, **reader_kwargs: Any) -> Iterator[EpisodeReader]:
    """Open each episode of ``folder`` in turn (the caller uses each reader inside the loop)."""
    for path in list_episodes(folder):
        with EpisodeReader(path, **reader_kwargs) as reader:
            yield reader
