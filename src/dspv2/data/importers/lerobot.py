"""``dspv2 import lerobot``: LeRobotDataset v3.0 / v2.1 folders -> our episode files.

A typed mapping (:class:`LeRobotImportConfig`) says which dataset features (``observation.state``
entries by name or position, ``action`` entries, ``observation.images.<cam>``, depth) become which
component and camera of our embodiment, and how to convert them (quaternion order, Euler angles,
gripper range, chassis as deltas, world poses or body velocities). Two presets:

- ``s1`` (the default, ``configs/import/lerobot_s1.yaml``): the layout ``dspv2 export lerobot``
  writes, so ours -> LeRobot -> ours gives the episodes back.
- ``r1`` (``configs/import/lerobot_r1.yaml``): a Galaxea R1 whole-body recording (the BRS /
  WB-VIMA robot) with end-effector poses, LeRobot's LeKiwi-style base velocities ``x.vel``,
  ``y.vel``, ``theta.vel``, 0..100 grippers and head + wrist cameras without depth or calibration.

What the dataset does not say stays explicit: cameras without calibration get zero intrinsics and
an identity ``T_base_cam`` with ``extrinsics_known = False``; a camera without depth has none, so
``dspv2 preprocess`` refuses to build point clouds from it with a message saying so.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dspv2 import geometry
from dspv2.configs import load_config, to_dict
from dspv2.data.episode import CameraData, Episode, EpisodeError, write_episode
from dspv2.data.importers.astribot import _rigid
from dspv2.data.importers.common import ImportReport, SourceFormatError, run_batch
from dspv2.data.importers.lerobot_format import LeRobotDatasetReader
from dspv2.embodiment import Embodiment, get_embodiment

SIDECAR_PATH = "meta/dspv2.json"
RotationFormat = Literal["quat_xyzw", "quat_wxyz", "euler", "rotvec"]
ChassisFormat = Literal["se2_delta", "world_pose", "body_velocity"]


@dataclass
class VectorSource:
    """Where one component's numbers are in the dataset, and how to read them.

    Args:
        feature: a numeric vector feature (``observation.state``, ``action``, ...).
        names: its entries by their ``info.json`` names, in our order; or ``indices`` by position.
        rotation: poses only: how the entries after x, y, z hold the orientation
            (``euler`` uses ``euler_order``, radians, scipy's convention: lower case = extrinsic).
        position_scale: poses only: metres per stored position unit.
        raw_open, raw_closed: scalars only: the stored values meaning fully open / closed; the
            opening is ``(raw - raw_closed) / (raw_open - raw_closed)`` clipped to the range.
        chassis: the chassis only: ``se2_delta`` = our convention already (body-frame step
            deltas), ``world_pose`` = odometry x, y, yaw, ``body_velocity`` = vx, vy, wz (m/s,
            rad/s; vx, wz for a differential drive) held for one frame period.
    """

    feature: str = "observation.state"
    names: list[str] | None = None
    indices: list[int] | None = None
    rotation: RotationFormat = "quat_xyzw"
    euler_order: str = "xyz"
    position_scale: float = 1.0
    raw_open: float = 1.0
    raw_closed: float = 0.0
    chassis: ChassisFormat = "se2_delta"

    def __post_init__(self) -> None:
        if (self.names is None) == (self.indices is None):
            raise ValueError(f"{self.feature}: give exactly one of names or indices")
        if self.raw_open == self.raw_closed:
            raise ValueError(f"{self.feature}: raw_open and raw_closed must differ")
        if not self.position_scale > 0:
            raise ValueError(f"{self.feature}: position_scale must be > 0")

    @property
    def width(self) -> int:
        return len(self.names if self.names is not None else self.indices or [])


@dataclass
class LeRobotCameraConfig:
    """One dataset camera -> one of our views.

    Args:
        rgb: the colour feature (``observation.images.<cam>``, a video or image feature).
        depth: a depth feature registered to it, or None (no depth).
        depth_unit_mm: millimetres per stored unit of an ``image`` depth feature (16-bit PNG mm:
            1); depth videos carry their own quantization.
        intrinsics: fx, fy, cx, cy at ``width`` x ``height`` (0 = the data's size); None = the
            calibration a dspv2 export recorded, else unknown (zeros).
        T_base_cam: a fixed OpenCV camera pose in the base frame, or ``T_base_cam_feature``: a
            16-entry per-frame feature (row-major); neither = unknown, ``extrinsics_known = false``.
    """

    rgb: str
    depth: str | None = None
    depth_unit_mm: float = 1.0
    intrinsics: tuple[float, float, float, float] | None = None
    width: int = 0
    height: int = 0
    T_base_cam: list[list[float]] | None = None
    T_base_cam_feature: str | None = None

    def __post_init__(self) -> None:
        if self.T_base_cam is not None and self.T_base_cam_feature is not None:
            raise ValueError(f"{self.rgb}: give T_base_cam or T_base_cam_feature, not both")
        if self.T_base_cam is not None:
            _rigid(self.T_base_cam, f"{self.rgb}: T_base_cam")
        if self.intrinsics is not None and min(self.intrinsics[:2]) <= 0:
            raise ValueError(f"{self.rgb}: intrinsics fx, fy must be > 0, got {self.intrinsics}")
        if not self.depth_unit_mm > 0:
            raise ValueError(f"{self.rgb}: depth_unit_mm must be > 0")


@dataclass
class LeRobotImportConfig:
    """The mapping from a LeRobot dataset to our embodiment (``dspv2 import lerobot --config``).

    Args:
        embodiment: target preset; every component needs a ``state`` source.
        state: component -> where its measured value is.
        action: component -> where its command is; a component not listed here takes the next
            frame's measured state (the chassis: the step into the next frame), as our format says.
        chassis_world: world x, y, yaw (``chassis=world_pose``); None = the chassis steps
            integrated from the origin.
        cameras: our view name -> dataset camera.
        missing_cameras: ``skip`` leaves out cameras whose features the dataset lacks.
        extras: our ``/extras`` key -> a per-frame feature to keep.
        dspv2_extras: also keep every ``dspv2.extras.<key>`` feature (written by our exporter).
        use_dspv2_metadata: take success, seed, variant, calibration and episode names from a
            dspv2 export's ``meta/dspv2.json`` where the config leaves them open.
        episodes: dataset episode indices to import (None = all).
        task: "" = each episode's task string from the dataset.
    """

    embodiment: str = "s1"
    state: dict[str, VectorSource] = field(default_factory=dict)
    action: dict[str, VectorSource] = field(default_factory=dict)
    chassis_world: VectorSource | None = None
    cameras: dict[str, LeRobotCameraConfig] = field(default_factory=dict)
    missing_cameras: Literal["error", "skip"] = "error"
    extras: dict[str, str] = field(default_factory=dict)
    dspv2_extras: bool = True
    use_dspv2_metadata: bool = True
    episodes: list[int] | None = None
    task: str = ""
    variant: str = ""
    success: bool = True
    compression: Literal["gzip", "lzf", "none"] = "gzip"
    compression_level: int = 1

    def __post_init__(self) -> None:
        emb = get_embodiment(self.embodiment)
        for table, label in ((self.state, "state"), (self.action, "action")):
            for name, src in table.items():
                comp = emb.component(name)
                want = {"pose": (6, 7), "scalar": (1,), "se2_delta": (2, 3)}[comp.kind]
                if src.width not in want:
                    raise ValueError(
                        f"{label}.{name}: a {comp.kind} component needs {' or '.join(map(str, want))} "
                        f"entries, got {src.width}"
                    )
                if comp.kind == "pose":
                    quat = src.rotation.startswith("quat")
                    if src.width != (7 if quat else 6):
                        raise ValueError(
                            f"{label}.{name}: rotation {src.rotation} needs {7 if quat else 6} entries"
                        )
                if comp.kind == "se2_delta" and src.width == 2 and src.chassis != "body_velocity":
                    raise ValueError(f"{label}.{name}: 2 entries only for body_velocity (vx, wz)")
        missing = [c for c in emb.component_names if c not in self.state]
        if missing:
            raise ValueError(f"state: no source for components {missing} of embodiment {emb.name!r}")
        if self.chassis_world is not None and self.chassis_world.width != 3:
            raise ValueError("chassis_world needs 3 entries (x, y, yaw)")

    @property
    def embodiment_spec(self) -> Embodiment:
        return get_embodiment(self.embodiment)


# ---------------------------------------------------------------------------------- presets


def s1_preset() -> LeRobotImportConfig:
    """The layout ``dspv2 export lerobot`` writes for the s1 embodiment (names ``<component>.<entry>``)."""
    from dspv2.data.exporters.lerobot import vector_names

    emb = get_embodiment("s1")
    names = vector_names(emb)
    state, action = {}, {}
    for comp in emb.components:
        mine = [n for n in names if n.split(".")[0] == comp.name]
        state[comp.name] = VectorSource("observation.state", names=mine)
        action[comp.name] = VectorSource("action", names=mine)
    cameras = {
        cam.name: LeRobotCameraConfig(
            rgb=f"observation.images.{cam.name}",
            depth=f"observation.images.{cam.name}_depth" if cam.name == emb.depth_camera else None,
            T_base_cam_feature=f"dspv2.T_base_cam.{cam.name}",
        )
        for cam in emb.cameras
    }
    world = VectorSource("dspv2.chassis_world", names=["x", "y", "yaw"], chassis="world_pose")
    return LeRobotImportConfig("s1", state, action, world, cameras)


def r1_preset() -> LeRobotImportConfig:
    """A Galaxea R1 recording (BRS / WB-VIMA robot): base velocities, EE poses, 0..100 grippers."""

    def pose(feature: str, part: str) -> VectorSource:
        return VectorSource(feature, names=[f"{part}.{e}" for e in ("x", "y", "z", "qx", "qy", "qz", "qw")])

    def gripper(feature: str, side: str) -> VectorSource:
        return VectorSource(feature, names=[f"{side}_gripper.pos"], raw_open=100.0, raw_closed=0.0)

    def table(feature: str) -> dict[str, VectorSource]:
        return {
            "chassis": VectorSource(feature, names=["x.vel", "y.vel", "theta.vel"], chassis="body_velocity"),
            "torso": pose(feature, "torso_ee"),
            "left_arm": pose(feature, "left_ee"),
            "left_gripper": gripper(feature, "left"),
            "right_arm": pose(feature, "right_ee"),
            "right_gripper": gripper(feature, "right"),
        }

    cameras = {
        "head": LeRobotCameraConfig(rgb="observation.images.head_rgb"),
        "left_wrist": LeRobotCameraConfig(rgb="observation.images.left_wrist_rgb"),
        "right_wrist": LeRobotCameraConfig(rgb="observation.images.right_wrist_rgb"),
    }
    return LeRobotImportConfig("r1", table("observation.state"), table("action"), None, cameras)


PRESETS = {"s1": s1_preset, "r1": r1_preset}


def load_lerobot_import_config(
    path: str | Path | None = None, overrides: Sequence[str] = (), preset: str = "s1"
) -> LeRobotImportConfig:
    """A YAML mapping (complete), or a preset refined by ``key=value`` overrides."""
    if path is None and preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    base = None if path is not None else PRESETS[preset]()
    return load_config(LeRobotImportConfig, path, overrides, base=base)


# ---------------------------------------------------------------------------------- conversion


def _columns(reader: LeRobotDatasetReader, src: VectorSource, where: str) -> np.ndarray:
    """Positions in ``src.feature`` of the entries ``src`` names."""
    feature = reader.feature(src.feature, where)
    shape = feature.get("shape") or [1]
    size = int(np.prod(shape))
    if src.indices is not None:
        bad = [i for i in src.indices if not 0 <= i < size]
        if bad:
            raise SourceFormatError(
                reader.root, src.feature, f"{where}: indices {bad} outside its {size} entries"
            )
        return np.asarray(src.indices)
    names = reader.names(src.feature)
    if names is None:
        raise SourceFormatError(
            reader.root, src.feature, f"{where}: has no entry names in info.json; map it with indices"
        )
    absent = [n for n in src.names or [] if n not in names]
    if absent:
        raise SourceFormatError(
            reader.root, src.feature, f"{where}: entries {absent} are not among its names {names}"
        )
    return np.asarray([names.index(n) for n in src.names or []])


def _rotation_to_quat(values: np.ndarray, src: VectorSource) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if src.rotation == "quat_xyzw":
        q = values
    elif src.rotation == "quat_wxyz":
        q = values[:, [1, 2, 3, 0]]
    elif src.rotation == "euler":
        q = Rotation.from_euler(src.euler_order, values).as_quat()
    else:
        q = Rotation.from_rotvec(values).as_quat()
    return np.asarray(q, dtype=np.float64)  # normalized and made w >= 0 with the whole vector


def _twist_steps(vel: np.ndarray, dt: float) -> np.ndarray:
    """Body-frame velocities (N, 3) held for ``dt`` -> the SE(2) steps they produce (N, 3)."""
    vx, vy, w = vel[:, 0], vel[:, 1], vel[:, 2]
    th = w * dt
    small = np.abs(th) < 1e-9
    safe = np.where(small, 1.0, w)
    s, c = np.sin(th), np.cos(th)
    dx = np.where(small, vx * dt, (vx * s - vy * (1 - c)) / safe)
    dy = np.where(small, vy * dt, (vx * (1 - c) + vy * s) / safe)
    return np.stack([dx, dy, geometry.wrap_angle(th)], -1)


def _component(
    values: np.ndarray, src: VectorSource, kind: str, fps: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Dataset entries (N, k) -> our component (N, dim); the chassis also returns its world path."""
    if kind == "pose":
        return np.concatenate(
            [values[:, :3] * src.position_scale, _rotation_to_quat(values[:, 3:], src)], 1
        ), None
    if kind == "scalar":
        return (values - src.raw_closed) / (src.raw_open - src.raw_closed), None
    if src.chassis == "world_pose":
        return geometry.se2_deltas_from_trajectory(values), values
    if src.chassis == "body_velocity":
        vel = values if values.shape[1] == 3 else np.stack([values[:, 0], 0 * values[:, 0], values[:, 1]], -1)
        steps = _twist_steps(vel, 1.0 / fps)  # step t -> t+1
        return steps, None
    return values, None


def _standardized(emb: Embodiment, vec: np.ndarray) -> np.ndarray:
    """Unit quaternions with w >= 0, wrapped yaw, clipped scalars; entries that already satisfy
    that (within float noise) are kept bit for bit, so exported episodes come back unchanged."""
    out = emb.standardize(vec)
    keep = np.abs(out - vec) <= 1e-9
    out[keep] = vec[keep]
    return out


def _sidecar(reader: LeRobotDatasetReader) -> dict[str, Any]:
    path = reader.root / SIDECAR_PATH
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SourceFormatError(reader.root, SIDECAR_PATH, f"is not valid JSON: {err}") from None


def _intrinsics(cam: LeRobotCameraConfig, known: list[float] | None, hw: tuple[int, int]) -> np.ndarray:
    """At the stored size (pixel-centre convention ``c' = (c + 0.5) s - 0.5`` when scaled)."""
    if cam.intrinsics is None:
        return np.asarray(known if known is not None else [0.0] * 4, dtype=np.float64)
    fx, fy, cx, cy = (float(v) for v in cam.intrinsics)
    h, w = hw
    if cam.width and (cam.width, cam.height) != (w, h):
        s = w / cam.width
        fx, fy, cx, cy = fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5
    return np.array([fx, fy, cx, cy])


def check_mapping(
    reader: LeRobotDatasetReader, cfg: LeRobotImportConfig
) -> tuple[dict[str, LeRobotCameraConfig], dict[str, VectorSource], dict[str, np.ndarray], dict[str, str]]:
    """Every feature and entry the mapping names, resolved against ``info.json`` (or a
    :class:`SourceFormatError` naming the first that the dataset lacks): the cameras to import,
    the vector sources with their entry positions, and the extras to keep."""
    cameras = {}
    for view, cam in cfg.cameras.items():
        wanted = [k for k in (cam.rgb, cam.depth, cam.T_base_cam_feature) if k]
        absent = [k for k in wanted if k not in reader.features]
        if absent and cfg.missing_cameras == "skip":
            continue
        cameras[view] = cam
        for key in wanted:
            reader.feature(key, f"cameras.{view}")
    sources = {
        **{f"state.{k}": v for k, v in cfg.state.items()},
        **{f"action.{k}": v for k, v in cfg.action.items()},
    }
    if cfg.chassis_world is not None:
        sources["chassis_world"] = cfg.chassis_world
    cols = {where: _columns(reader, src, where) for where, src in sources.items()}
    extras = dict(cfg.extras)
    if cfg.dspv2_extras:
        extras.update(
            {k[len("dspv2.extras.") :]: k for k in reader.features if k.startswith("dspv2.extras.")}
        )
    for key, feature in extras.items():
        reader.feature(feature, f"extras.{key}")
    return cameras, sources, cols, extras


def build_lerobot_episode(reader: LeRobotDatasetReader, index: int, cfg: LeRobotImportConfig) -> Episode:
    """One dataset episode as an in-memory :class:`Episode` (images decoded)."""
    emb = cfg.embodiment_spec
    entry = reader.episode(index)
    fps = reader.fps
    side = _sidecar(reader) if cfg.use_dspv2_metadata else {}
    side_ep = side.get("episodes", {}).get(str(index), {})
    cameras, sources, cols, extras = check_mapping(reader, cfg)
    columns = {s.feature for s in sources.values()} | set(extras.values()) | {"timestamp"}
    columns |= {c.T_base_cam_feature for c in cameras.values() if c.T_base_cam_feature}
    columns |= {
        k for c in cameras.values() for k in (c.rgb, c.depth) if k and reader.features[k]["dtype"] == "image"
    }
    data = reader.frames(index, sorted(columns))
    n = entry.length
    if n < 1:
        raise SourceFormatError(reader.root, "length", f"episode {index} has no frames")

    def entries(where: str, src: VectorSource) -> np.ndarray:
        arr = np.asarray(data[src.feature], dtype=np.float64).reshape(n, -1)[:, cols[where]]
        if not np.isfinite(arr).all():
            t = int(np.argwhere(~np.isfinite(arr))[0][0])
            raise SourceFormatError(reader.root, src.feature, f"{where}: non-finite value at frame {t}")
        return arr

    state_parts, action_parts, world = {}, {}, None
    chassis = emb.chassis
    for comp in emb.components:
        src = cfg.state[comp.name]
        value, path = _component(entries(f"state.{comp.name}", src), src, comp.kind, fps)
        if (
            comp.kind == "se2_delta" and src.chassis == "body_velocity"
        ):  # steps t->t+1: state is the step into t
            value = np.concatenate([np.zeros((1, 3)), value[:-1]], 0)
        state_parts[comp.name] = value
        world = path if path is not None else world
        if comp.name in cfg.action:
            asrc = cfg.action[comp.name]
            avalue, _ = _component(entries(f"action.{comp.name}", asrc), asrc, comp.kind, fps)
            if comp.kind == "se2_delta" and asrc.chassis == "world_pose":  # a target path: the step during t
                avalue = np.concatenate([avalue[1:], np.zeros((1, 3))], 0)
            action_parts[comp.name] = avalue
        elif comp.kind == "se2_delta":
            action_parts[comp.name] = np.concatenate([value[1:], np.zeros((1, 3))], 0)
        else:
            action_parts[comp.name] = np.concatenate([value[1:], value[-1:]], 0)
    state = _standardized(emb, emb.join(state_parts))
    action = _standardized(emb, emb.join(action_parts))
    if cfg.chassis_world is not None:
        world = entries("chassis_world", cfg.chassis_world)
    if world is None:
        deltas = state[:, emb.slice(chassis)] if chassis else np.zeros((n, 3))
        world = np.concatenate([np.zeros((1, 3)), geometry.se2_integrate(np.zeros(3), deltas[1:])], 0)

    timestamps = np.asarray(data["timestamp"], dtype=np.float64).reshape(n)
    cams: dict[str, CameraData] = {}
    for view, cam in cameras.items():
        rgb = _frames(reader, index, cam.rgb, data, timestamps)
        depth = None
        if cam.depth:
            depth = _frames(reader, index, cam.depth, data, timestamps)
            if reader.features[cam.depth]["dtype"] == "image" and cam.depth_unit_mm != 1.0:
                depth = np.rint(depth * cam.depth_unit_mm).clip(0, 65535).astype(np.uint16)
            if depth.shape[1:] != rgb.shape[1:3]:
                raise SourceFormatError(
                    reader.root,
                    cam.depth,
                    f"depth frames are {depth.shape[1:]}, colour {rgb.shape[1:3]}: not registered",
                )
        side_cam = side_ep.get("cameras", {}).get(view, {})
        if cam.T_base_cam_feature:
            T = np.asarray(data[cam.T_base_cam_feature], dtype=np.float64).reshape(n, 4, 4)
            known = bool(side_cam.get("extrinsics_known", True))
        elif cam.T_base_cam is not None:
            T, known = np.repeat(_rigid(cam.T_base_cam, view)[None], n, 0), True
        else:
            T, known = np.tile(np.eye(4), (n, 1, 1)), False
        intr = _intrinsics(cam, side_cam.get("intrinsics"), rgb.shape[1:3])
        cams[view] = CameraData(rgb=rgb, intrinsics=intr, T_base_cam=T, depth=depth, extrinsics_known=known)

    ep_extras = {k: np.asarray(data[f]) for k, f in extras.items()}
    for k, spec in side_ep.get("constant_extras", {}).items():
        ep_extras.setdefault(k, np.asarray(spec["data"], dtype=spec["dtype"]))
    action_source = (
        "dataset"
        if set(cfg.action) == set(emb.component_names)
        else ("next_state" if not cfg.action else "dataset+next_state")
    )
    task = cfg.task or (
        entry.tasks[0]
        if entry.tasks
        else reader.tasks.get(int(np.asarray(data.get("task_index", [0]))[0]), "")
    )
    metadata = {
        **{k: v for k, v in side_ep.get("metadata", {}).items() if isinstance(v, (str, int, float, bool))},
        "importer": "dspv2.data.importers.lerobot",
        "source_dataset": str(reader.root),
        "lerobot_version": reader.version,
        "lerobot_episode_index": int(index),
        "action_source": action_source,
        "import_config": json.dumps(to_dict(cfg)),
    }
    return Episode(
        embodiment=emb.name,
        fps=fps,
        state=state,
        action=action,
        chassis_world=world,
        cameras=cams,
        task=task,
        variant=cfg.variant or side_ep.get("variant", ""),
        success=bool(side_ep.get("success", cfg.success)),
        seed=side_ep.get("seed"),
        source=side_ep.get("source") or "lerobot",
        extras=ep_extras,
        metadata=metadata,
    )


def _frames(
    reader: LeRobotDatasetReader, index: int, key: str, data: dict[str, Any], timestamps: np.ndarray
) -> np.ndarray:
    if reader.features[key]["dtype"] == "image":
        return reader.image_frames(key, data[key])
    return reader.video_frames(index, key, timestamps)


# ---------------------------------------------------------------------------------- batch


def output_name(reader: LeRobotDatasetReader, index: int) -> str:
    """``episode_<index>.hdf5``, or the original file name a dspv2 export recorded."""
    side = _sidecar(reader).get("episodes", {}).get(str(index), {})
    name = side.get("source_file")
    return (
        name
        if isinstance(name, str) and name.endswith(".hdf5") and "/" not in name
        else f"episode_{index:06d}.hdf5"
    )


def import_lerobot_episode(
    root: str | Path, index: int, dst: str | Path, cfg: LeRobotImportConfig, overwrite: bool = False
) -> Path:
    reader = LeRobotDatasetReader(root)
    ep = build_lerobot_episode(reader, index, cfg)
    try:
        return write_episode(
            dst, ep, overwrite=overwrite, compression=cfg.compression, compression_level=cfg.compression_level
        )
    except EpisodeError as err:
        raise SourceFormatError(
            reader.root, f"episode {index}", f"converted episode is invalid: {err}"
        ) from None


def _job(src: Path, dst: Path, cfg: LeRobotImportConfig, overwrite: bool) -> Path:
    return import_lerobot_episode(src.parent, int(src.name.split("_")[-1]), dst, cfg, overwrite)


def import_lerobot(
    src: str | Path,
    out_dir: str | Path,
    config: LeRobotImportConfig | None = None,
    overwrite: bool = False,
    workers: int = 1,
    progress: bool = True,
) -> ImportReport:
    """Convert the dataset's episodes into ``out_dir`` (existing outputs skipped, bad episodes
    reported at the end, nothing already written touched)."""
    cfg = config or s1_preset()
    reader = LeRobotDatasetReader(src)
    out_dir = Path(out_dir)
    if out_dir.resolve() == reader.root.resolve() or reader.root.resolve() in out_dir.resolve().parents:
        raise ValueError(f"--out {out_dir} is inside the dataset folder; choose a separate output folder")
    indices = list(reader.episodes) if cfg.episodes is None else list(cfg.episodes)
    for i in indices:
        reader.episode(i)
    check_mapping(reader, cfg)  # a mapping that does not fit fails once, before any episode
    jobs = [(reader.root / f"episode_{i:06d}", out_dir / output_name(reader, i)) for i in indices]
    out_dir.mkdir(parents=True, exist_ok=True)
    return run_batch(_job, jobs, cfg, overwrite=overwrite, workers=workers, progress=progress, desc="lerobot")
