"""``dspv2 export lerobot``: our episode files -> a LeRobotDataset v3.0 folder that LeRobot opens.

What goes where (LeRobot's names; ``D`` = the embodiment's vector size, 33 for ``s1``)::

    observation.state, action              float64 (D,), names = "<component>.<entry>" per dimension
    observation.images.<camera>            video (H, W, 3): AV1 (or H.264) mp4, one file per camera
    observation.images.<camera>_depth      image (H, W, 1): 16-bit PNG millimetres in the data rows
                                           (LeRobot's lossless depth storage, ``image.is_depth_map``);
                                           or, with ``depth=video``, 12-bit HEVC (lossless codes of a
                                           linear 1..k mm quantization, ``video.is_depth_map``)
    dspv2.chassis_world                    float64 (3,) world x, y, yaw (the odometry input)
    dspv2.T_base_cam.<camera>              float64 (16,) row-major camera pose in the base frame
    dspv2.extras.<key>                     per-step extras (stage flags, timestamps, ...)
    timestamp, frame_index, episode_index, index, task_index   LeRobot's default columns

The ``dspv2.*`` features do not start with ``observation.``, so LeRobot policies do not take them
as inputs. ``meta/dspv2.json`` keeps what has no LeRobot field (embodiment layout, intrinsics,
``extrinsics_known``, success, seed, variant, per-episode constants), so ``dspv2 import lerobot``
with the ``s1`` preset gives the episodes back.

The dataset is built in a hidden folder next to ``--out`` and renamed into place at the end, so a
failure never leaves a half-written dataset and an existing ``--out`` is never touched.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm.auto import tqdm

from dspv2.configs import ConfigError, load_config
from dspv2.data.episode import EpisodeReader, list_episodes
from dspv2.data.importers.lerobot_format import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    DEPTH_QMAX,
    EPISODES_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    VideoWriter,
    _pyarrow,
    depth_mm_to_codes,
    is_depth_feature,
)
from dspv2.embodiment import Embodiment

SIDECAR_PATH = "meta/dspv2.json"
SIDECAR_FORMAT = "dspv2-lerobot-export"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


@dataclass
class LeRobotExportConfig:
    """Settings of ``dspv2 export lerobot``.

    Args:
        codec: colour video codec (LeRobot's default AV1, or H.264 for older players).
        crf: colour quality (LeRobot's default 30; lower = better, larger).
        dtype: of state/action; float64 keeps them bit-exact, float32 is LeRobot's usual choice.
        depth: ``png`` = lossless 16-bit PNG frames (exact); ``video`` = 12-bit HEVC codes of a
            linear quantization whose step is the smallest whole millimetre that fits the
            deepest pixel (exact up to 4.095 m); ``none`` = leave depth out.
        robot_type: ``info.json`` robot_type (default: the embodiment name).
        image_stats_frames: frames per episode sampled for the image statistics.
    """

    codec: Literal["libsvtav1", "h264"] = "libsvtav1"
    crf: int = 30
    dtype: Literal["float64", "float32"] = "float64"
    depth: Literal["png", "video", "none"] = "png"
    robot_type: str | None = None
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100
    video_files_size_in_mb: int = 200
    image_stats_frames: int = 8
    progress: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.crf <= 63:
            raise ValueError(f"crf must be in [0, 63], got {self.crf}")
        for key in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "image_stats_frames"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")


def vector_names(emb: Embodiment) -> list[str]:
    """``info.json`` names of the state/action entries, e.g. ``left_arm.qw``, ``chassis.dyaw``."""
    entries = {
        "se2_delta": ("dx", "dy", "dyaw"),
        "pose": ("x", "y", "z", "qx", "qy", "qz", "qw"),
        "scalar": ("pos",),
    }
    return [f"{c.name}.{e}" for c in emb.components for e in entries[c.kind]]


def _lerobot_dtype(dtype: np.dtype) -> str:
    return "bool" if dtype == np.bool_ else np.dtype(dtype).name


class _Stats:
    """Running LeRobot statistics of one feature (min/max/mean/std/count/quantiles per entry)."""

    def __init__(self) -> None:
        self.values: list[np.ndarray] = []

    def add(self, values: np.ndarray) -> None:
        self.values.append(np.asarray(values, dtype=np.float64).reshape(len(values), -1))

    def result(self, shape: tuple[int, ...] | None = None) -> dict[str, Any]:
        v = np.concatenate(self.values)
        out: dict[str, Any] = {
            "min": v.min(0),
            "max": v.max(0),
            "mean": v.mean(0),
            "std": v.std(0),
            "count": np.array([len(v)]),
        }
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0)
        return {k: (a.reshape(shape) if shape and k != "count" else a).tolist() for k, a in out.items()}


class _ImageStats:
    """Per-channel statistics of sampled frames, RGB in [0, 1] and depth in metres, shaped (C, 1, 1)
    as LeRobot stores image statistics."""

    def __init__(self, scale: float) -> None:
        self.scale = scale
        self.pixels: list[np.ndarray] = []

    def add(self, frames: np.ndarray) -> None:
        f = np.asarray(frames, dtype=np.float64) / self.scale
        if f.ndim == 3:
            f = f[..., None]
        self.pixels.append(f.reshape(-1, f.shape[-1])[:: max(1, f[..., 0].size // 20000)])

    def result(self) -> dict[str, Any]:
        stats = _Stats()
        stats.add(np.concatenate(self.pixels))
        c = self.pixels[0].shape[1]
        return stats.result((c, 1, 1))


def _png16(depth: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(depth, dtype=np.uint16)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class _Sharded:
    """Index of the chunk/file a writer is at, moving on when a file reaches its size limit."""

    def __init__(self, chunks_size: int, limit_mb: int) -> None:
        self.chunk, self.file, self.chunks_size, self.limit = 0, 0, chunks_size, limit_mb * 1024 * 1024

    def full(self, path: Path) -> bool:
        return path.is_file() and path.stat().st_size >= self.limit

    def advance(self) -> None:
        self.file += 1
        if self.file == self.chunks_size:
            self.chunk, self.file = self.chunk + 1, 0


class _VideoFiles:
    """The open mp4 of each video key; episodes are appended, a full file is closed and the next
    one started (LeRobot's ``video_files_size_in_mb``)."""

    def __init__(self, root: Path, fps: float, cfg: LeRobotExportConfig) -> None:
        self.root, self.fps, self.cfg = root, fps, cfg
        self.shards: dict[str, _Sharded] = {}
        self.writers: dict[str, VideoWriter] = {}

    def _path(self, key: str) -> Path:
        shard = self.shards[key]
        return self.root / VIDEO_PATH.format(video_key=key, chunk_index=shard.chunk, file_index=shard.file)

    def append(self, key: str, frames: Any, n: int, size: tuple[int, int], depth: bool) -> dict[str, Any]:
        """Write ``n`` frames (an iterable) of one episode; returns its ``videos/<key>/*`` columns."""
        shard = self.shards.setdefault(key, _Sharded(self.cfg.chunks_size, self.cfg.video_files_size_in_mb))
        if key in self.writers and shard.full(self._path(key)):
            self.writers.pop(key).close()
            shard.advance()
        if key not in self.writers:
            h, w = size
            self.writers[key] = VideoWriter(
                self._path(key), w, h, self.fps, self.cfg.codec, depth, self.cfg.crf
            )
        writer = self.writers[key]
        start = writer.frames / self.fps
        for frame in frames:
            writer.write(frame)
        return {
            f"videos/{key}/chunk_index": shard.chunk,
            f"videos/{key}/file_index": shard.file,
            f"videos/{key}/from_timestamp": start,
            f"videos/{key}/to_timestamp": start + n / self.fps,
        }

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()


def _schema_of(reader: EpisodeReader, cfg: LeRobotExportConfig) -> dict[str, Any]:
    """What every episode must share: embodiment, fps, cameras, image sizes, per-step extras."""
    cams = {}
    for name in reader.camera_names:
        cams[name] = {
            "size": reader.image_size(name),
            "depth": reader.has_depth(name) and cfg.depth != "none",
        }
    n = reader.num_frames
    extras = {}
    for key in reader.extra_names:
        arr = reader.extra(key)
        if arr.ndim in (1, 2) and arr.shape[0] == n and arr.dtype.kind in "biuf":
            extras[key] = (_lerobot_dtype(arr.dtype), [1] if arr.ndim == 1 else [int(arr.shape[1])])
    return {"embodiment": reader.embodiment_name, "fps": reader.fps, "cameras": cams, "extras": extras}


def _features(schema: dict[str, Any], emb: Embodiment, cfg: LeRobotExportConfig, depth_step: int) -> dict:
    names = vector_names(emb)
    d = len(names)
    feats: dict[str, Any] = {
        "observation.state": {"dtype": cfg.dtype, "shape": [d], "names": names},
        "action": {"dtype": cfg.dtype, "shape": [d], "names": names},
    }
    fps = schema["fps"]
    for cam, c in schema["cameras"].items():
        h, w = c["size"]
        feats[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "av1" if cfg.codec == "libsvtav1" else "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "video.g": 2,
                "video.crf": cfg.crf,
                "has_audio": False,
            },
        }
        if c["depth"]:
            key = f"observation.images.{cam}_depth"
            shape = {"dtype": None, "shape": [h, w, 1], "names": ["height", "width", "channels"]}
            if cfg.depth == "png":
                shape["dtype"] = "image"
                shape["info"] = {
                    "image.height": h,
                    "image.width": w,
                    "image.channels": 1,
                    "image.is_depth_map": True,
                    "image.format": "png16",
                    "depth_unit": "mm",
                }
            else:
                shape["dtype"] = "video"
                shape["info"] = {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": "hevc",
                    "video.pix_fmt": "gray12le",
                    "video.is_depth_map": True,
                    "is_depth_map": True,
                    "video.fps": fps,
                    "video.channels": 1,
                    "video.depth_min": 0.0,
                    "video.depth_max": DEPTH_QMAX * depth_step / 1000.0,
                    "video.shift": 0.0,
                    "video.use_log": False,
                    "video.extra_options": {"x265-params": "lossless=1"},
                    "depth_unit": "mm",
                    "has_audio": False,
                }
            feats[key] = shape
        feats[f"dspv2.T_base_cam.{cam}"] = {
            "dtype": "float64",
            "shape": [16],
            "names": [f"T{i}{j}" for i in range(4) for j in range(4)],
        }
    feats["dspv2.chassis_world"] = {"dtype": "float64", "shape": [3], "names": ["x", "y", "yaw"]}
    for key, (dtype, shape) in schema["extras"].items():
        feats[f"dspv2.extras.{key}"] = {"dtype": dtype, "shape": shape, "names": None}
    feats.update(json.loads(json.dumps(DEFAULT_FEATURES)))
    return feats


def _arrow_type(feature: dict[str, Any]) -> Any:
    """The parquet column type LeRobot (Hugging Face ``datasets``) uses for a feature."""
    pa, _ = _pyarrow()
    dtype = feature["dtype"]
    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(np.bool_ if dtype == "bool" else dtype))
    if list(feature["shape"]) == [1]:
        return scalar
    return pa.list_(scalar, int(np.prod(feature["shape"])))


def _arrow_column(values: np.ndarray, feature: dict[str, Any]) -> Any:
    pa, _ = _pyarrow()
    dtype = feature["dtype"]
    if dtype == "image":
        return pa.array(values, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    arr = np.asarray(values).astype(np.bool_ if dtype == "bool" else dtype)
    if list(feature["shape"]) == [1]:
        return pa.array(arr.reshape(len(arr)))
    flat = pa.array(arr.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(feature["shape"])))


def _tasks_table(tasks: dict[str, int]) -> Any:
    """``meta/tasks.parquet`` as LeRobot writes it with pandas: column ``task_index`` and the task
    strings as the (named) index ``task``, recorded in the pandas schema metadata so that
    ``pandas.read_parquet`` gives back the same frame without us depending on pandas."""
    pa, _ = _pyarrow()
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()), "task": list(tasks)})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _depth_step(files: list[Path], cfg: LeRobotExportConfig) -> int:
    """Smallest whole-millimetre step whose 4095 codes reach the deepest pixel (video depth only)."""
    if cfg.depth != "video":
        return 1
    deepest = 0
    for path in files:
        with EpisodeReader(path) as r:
            for cam in r.camera_names:
                if r.has_depth(cam):
                    for t in range(r.num_frames):
                        deepest = max(deepest, int(r.depth(cam, t).max()))
    return max(1, -(-deepest // DEPTH_QMAX))


def export_lerobot(episodes: str | Path, out: str | Path, cfg: LeRobotExportConfig | None = None) -> Path:
    """Write every episode of ``episodes`` into a new LeRobotDataset v3.0 folder ``out``."""
    cfg = cfg or LeRobotExportConfig()
    _pyarrow()  # fail early when the extra is missing
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists and is not empty; export into a new folder")
    files = list_episodes(episodes)
    if not files:
        raise FileNotFoundError(f"no episode files in {episodes}")
    with EpisodeReader(files[0]) as first:
        schema = _schema_of(first, cfg)
        emb = first.embodiment
    if emb is None:
        raise ValueError(
            f"{files[0].name}: embodiment {schema['embodiment']!r} is not a preset; cannot name entries"
        )
    depth_step = _depth_step(files, cfg)
    features = _features(schema, emb, cfg, depth_step)
    tmp = out.parent / f".{out.name}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.mkdir(parents=True)
    try:
        _write_dataset(tmp, files, schema, emb, features, depth_step, cfg)
        if out.exists():
            out.rmdir()  # empty (checked above)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def _write_dataset(
    root: Path,
    files: list[Path],
    schema: dict[str, Any],
    emb: Embodiment,
    features: dict[str, Any],
    depth_step: int,
    cfg: LeRobotExportConfig,
) -> None:
    pa, pq = _pyarrow()
    fps = schema["fps"]
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    numeric = [k for k, f in features.items() if f["dtype"] not in ("video", "image")]
    stats = {k: _Stats() for k in numeric}
    image_stats = {
        k: _ImageStats(1000.0 if is_depth_feature(f) else 255.0)
        for k, f in features.items()
        if f["dtype"] in ("video", "image")
    }
    tasks: dict[str, int] = {}
    data_shard = _Sharded(cfg.chunks_size, cfg.data_files_size_in_mb)
    videos = _VideoFiles(root, fps, cfg)
    data_writer: Any = None
    data_path: Path | None = None
    episodes_rows: list[dict[str, Any]] = []
    sidecar: dict[str, Any] = {
        "format": SIDECAR_FORMAT,
        "version": 1,
        "embodiment": emb.to_dict(),
        "depth_step_mm": depth_step,
        "episodes": {},
    }
    global_index = 0
    schema_pa = pa.schema([(k, _arrow_type(f)) for k, f in features.items() if f["dtype"] != "video"])
    for ep_index, path in enumerate(tqdm(files, desc="export lerobot", unit="ep", disable=not cfg.progress)):
        with EpisodeReader(path) as r:
            mine = _schema_of(r, cfg)
            for key in ("embodiment", "fps", "cameras", "extras"):
                if mine[key] != schema[key]:
                    raise ValueError(
                        f"{path.name}: {key} {mine[key]!r} differs from {files[0].name}'s {schema[key]!r}; "
                        "a LeRobot dataset has one schema: export such episodes separately"
                    )
            n = r.num_frames
            task = r.task or "default"
            task_index = tasks.setdefault(task, len(tasks))
            cols: dict[str, Any] = {
                "observation.state": r.state,
                "action": r.action,
                "dspv2.chassis_world": r.chassis_world,
                "timestamp": np.arange(n) / fps,
                "frame_index": np.arange(n),
                "episode_index": np.full(n, ep_index),
                "index": global_index + np.arange(n),
                "task_index": np.full(n, task_index),
            }
            for cam in schema["cameras"]:
                cols[f"dspv2.T_base_cam.{cam}"] = r.T_base_cam(cam).reshape(n, 16)
            for key in schema["extras"]:
                cols[f"dspv2.extras.{key}"] = r.extra(key)
            ep_row: dict[str, Any] = {"episode_index": ep_index, "tasks": [task], "length": n}
            sample = np.unique(np.linspace(0, n - 1, min(n, cfg.image_stats_frames)).round().astype(int))
            for cam, c in schema["cameras"].items():
                key = f"observation.images.{cam}"
                rgb = (r.rgb(cam, t) for t in range(n))
                ep_row.update(videos.append(key, rgb, n, c["size"], depth=False))
                image_stats[key].add(r.rgb(cam, sample.tolist()))
                if c["depth"]:
                    dkey = f"{key}_depth"
                    image_stats[dkey].add(r.depth(cam, sample.tolist()))
                    if cfg.depth == "png":
                        cols[dkey] = [{"bytes": _png16(r.depth(cam, t)), "path": None} for t in range(n)]
                    else:
                        codes = (depth_mm_to_codes(r.depth(cam, t), depth_step) for t in range(n))
                        ep_row.update(videos.append(dkey, codes, n, c["size"], depth=True))
            table = pa.table({k: _arrow_column(v, features[k]) for k, v in cols.items()})
            table = table.select(list(schema_pa.names)).cast(schema_pa)
            if data_writer is not None and data_shard.full(data_path):
                data_writer.close()
                data_writer = None
                data_shard.advance()
            if data_writer is None:
                data_path = root / DATA_PATH.format(chunk_index=data_shard.chunk, file_index=data_shard.file)
                data_path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(data_path, schema_pa, compression="snappy")
            data_writer.write_table(table)
            ep_row.update(
                {
                    "data/chunk_index": data_shard.chunk,
                    "data/file_index": data_shard.file,
                    "dataset_from_index": global_index,
                    "dataset_to_index": global_index + n,
                }
            )
            for k in numeric:
                values = np.asarray(cols[k], dtype=np.float64).reshape(n, -1)
                stats[k].add(values)
                ep_stats = _Stats()
                ep_stats.add(values)
                for s, v in ep_stats.result().items():
                    if not s.startswith("q"):
                        ep_row[f"stats/{k}/{s}"] = v
            episodes_rows.append(ep_row)
            sidecar["episodes"][str(ep_index)] = {
                "source_file": path.name,
                "variant": r.variant,
                "success": r.success,
                "seed": r.seed,
                "source": r.source,
                "metadata": r.metadata,
                "cameras": {
                    cam: {
                        "intrinsics": r.intrinsics(cam).tolist(),
                        "extrinsics_known": r.extrinsics_known(cam),
                    }
                    for cam in schema["cameras"]
                },
                "constant_extras": {
                    k: {"dtype": r.extra(k).dtype.name, "data": r.extra(k).tolist()}
                    for k in r.extra_names
                    if k not in schema["extras"] and r.extra(k).dtype.kind in "biuf"
                },
            }
            global_index += n
    videos.close()
    if data_writer is not None:
        data_writer.close()
    for row in episodes_rows:
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
    ep_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes_rows), ep_path, compression="snappy")
    pq.write_table(_tasks_table(tasks), root / TASKS_PATH)
    all_stats = {k: s.result() for k, s in stats.items()}
    all_stats.update({k: s.result() for k, s in image_stats.items() if s.pixels})
    (root / STATS_PATH).write_text(json.dumps(all_stats, indent=2))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": cfg.robot_type or emb.name,
        "total_episodes": len(episodes_rows),
        "total_frames": global_index,
        "total_tasks": len(tasks),
        "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.data_files_size_in_mb,
        "video_files_size_in_mb": cfg.video_files_size_in_mb,
        "fps": int(fps) if float(fps).is_integer() else fps,
        "splits": {"train": f"0:{len(episodes_rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if video_keys else None,
        "features": features,
    }
    (root / INFO_PATH).write_text(json.dumps(info, indent=4))
    (root / SIDECAR_PATH).write_text(json.dumps(sidecar, indent=1))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 export",
        description="Write dspv2 episode files in another dataset format (docs/lerobot.md).",
    )
    sub = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    lr = sub.add_parser(
        "lerobot", help="LeRobotDataset v3.0 (parquet + mp4)", description=__doc__.split("\n\n")[0]
    )
    lr.add_argument("--episodes", required=True, help="folder of episode files")
    lr.add_argument("--out", required=True, help="new dataset folder (must not exist or be empty)")
    lr.add_argument("--config", help="YAML with LeRobotExportConfig fields")
    lr.add_argument("--no-progress", action="store_true")
    lr.add_argument(
        "overrides", nargs="*", metavar="key=value", help="e.g. codec=h264 depth=video dtype=float32"
    )
    args = p.parse_args(argv)
    overrides = list(args.overrides) + (["progress=false"] if args.no_progress else [])
    try:
        cfg = load_config(LeRobotExportConfig, args.config, overrides)
        out = export_lerobot(args.episodes, args.out, cfg)
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"dspv2 export: {err}", file=sys.stderr)
        return 2
    info = json.loads((out / INFO_PATH).read_text())
    print(
        f"wrote {out}: {info['total_episodes']} episodes, {info['total_frames']} frames "
        f"(LeRobotDataset {CODEBASE_VERSION})"
    )
    return 0
