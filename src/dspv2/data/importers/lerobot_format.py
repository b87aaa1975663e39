"""The LeRobotDataset layout on disk, read without depending on ``lerobot`` (pyarrow + PyAV only).

v3.0 (``codebase_version: "v3.0"``), as LeRobot documents it::

    meta/info.json                                  schema, fps, path templates, counts
    meta/stats.json                                 per-feature mean/std/min/max/count/quantiles
    meta/tasks.parquet                              task string (index "task") <-> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, tasks, frame range,
                                                    data file, and per video key its file and
                                                    from_timestamp/to_timestamp inside that file
    data/chunk-000/file-000.parquet                 frame rows of many episodes
    videos/<video_key>/chunk-000/file-000.mp4       frames of many episodes, concatenated

v2.1 (and v2.0): one parquet and one mp4 per episode, ``meta/episodes.jsonl`` and
``meta/tasks.jsonl``; the templates in ``info.json`` use ``episode_chunk`` and ``episode_index``.

Frame ``r`` of an episode in camera ``k`` is the video frame at ``from_timestamp(k) + timestamp(r)``
(v2.1: ``from_timestamp`` = 0). Depth maps (``info["is_depth_map"]``) are 12-bit codes in the
luma plane (``gray12le`` / ``yuv420p12le``), de-quantized with the ``video.depth_min``,
``video.depth_max``, ``video.shift`` and ``video.use_log`` of the feature's ``info``
(LeRobot's ``depth_utils``).

Every problem is a :class:`~dspv2.data.importers.common.SourceFormatError` naming the dataset
folder and the file or feature at fault.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dspv2.data.importers.common import SourceFormatError

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
LEGACY_TASKS_PATH = "meta/tasks.jsonl"
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
CODEBASE_VERSION = "v3.0"
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
DEPTH_QMAX = 4095  # 12-bit codes
# LeRobot's defaults when a depth feature does not spell its quantization out.
DEPTH_DEFAULTS = {"video.depth_min": 0.01, "video.depth_max": 10.0, "video.shift": 3.5, "video.use_log": True}


def _pyarrow() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - part of the [lerobot] extra
        raise ImportError("LeRobot datasets need pyarrow: pip install 'dspv2[lerobot]'") from None
    return pa, pq


def _av() -> Any:
    try:
        import av
    except ImportError:  # pragma: no cover - part of the [lerobot] extra
        raise ImportError("LeRobot videos need PyAV: pip install 'dspv2[lerobot]'") from None
    return av


def is_depth_feature(feature: dict[str, Any]) -> bool:
    info = feature.get("info") or {}
    dtype = feature.get("dtype", "")
    return bool(
        info.get("is_depth_map") or info.get(f"{dtype}.is_depth_map") or info.get("video.is_depth_map")
    )


def depth_codes_to_mm(codes: np.ndarray, info: dict[str, Any]) -> np.ndarray:
    """12-bit depth codes -> uint16 millimetres (LeRobot's de-quantization); code 0 -> 0 = invalid.

    Code 0 holds everything at or below ``depth_min``, which is where a sensor's invalid pixels
    (depth 0) land when quantized, so it stays our "no reading" value.
    """
    params = {k: info.get(k, v) for k, v in DEPTH_DEFAULTS.items()}
    lo, hi = float(params["video.depth_min"]), float(params["video.depth_max"])
    shift, use_log = float(params["video.shift"]), bool(params["video.use_log"])
    c = codes.astype(np.float64)
    if use_log:
        a, b = math.log(lo + shift), math.log(hi + shift)
        metres = np.exp(c * (b - a) / DEPTH_QMAX + a) - shift
    else:
        metres = c * (hi - lo) / DEPTH_QMAX + lo
    mm = np.rint(np.clip(metres, lo, hi) * 1000.0).clip(0, 65535).astype(np.uint16)
    mm[codes == 0] = 0
    return mm


def depth_mm_to_codes(depth_mm: np.ndarray, mm_per_code: int) -> np.ndarray:
    """uint16 mm -> 12-bit linear codes, ``code = round(mm / mm_per_code)``: exact when the step is
    1 mm and every depth is below 4.096 m; larger values saturate at the last code."""
    codes = np.rint(depth_mm.astype(np.float64) / mm_per_code)
    return codes.clip(0, DEPTH_QMAX).astype(np.uint16)


# ------------------------------------------------------------------------------------ video


def _plane_u16(frame: Any) -> np.ndarray:
    """The luma plane of a 9..16-bit frame as (H, W) uint16 codes, without any rescaling."""
    plane = frame.planes[0]
    arr = np.frombuffer(memoryview(plane), dtype=np.uint16)
    return arr.reshape(frame.height, plane.line_size // 2)[:, : frame.width].copy()


def decode_video(
    path: Path, start_s: float, timestamps: np.ndarray, depth: bool, fps: float, where: tuple[Path, str]
) -> np.ndarray:
    """Frames at ``start_s + timestamps`` of one video file: (N, H, W, 3) uint8, or (N, H, W)
    uint16 codes for a depth stream. Seeks to the keyframe before ``start_s`` and decodes forward;
    each wanted time takes the decoded frame within half a frame period of it."""
    av = _av()
    root, feature = where
    if not path.is_file():
        raise SourceFormatError(root, feature, f"video file {path.relative_to(root)} is missing")
    wanted = start_s + np.asarray(timestamps, dtype=np.float64)
    tol = 0.5 / fps
    out: list[np.ndarray | None] = [None] * len(wanted)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if start_s > 0:
                container.seek(int(max(0.0, start_s - tol) / stream.time_base), stream=stream, backward=True)
            j = 0
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time)
                while j < len(wanted) and wanted[j] < t - tol:
                    j += 1  # a wanted time with no frame: reported below
                if j >= len(wanted):
                    break
                if abs(t - wanted[j]) <= tol:
                    out[j] = _plane_u16(frame) if depth else frame.to_ndarray(format="rgb24")
                    j += 1
    except av.error.FFmpegError as err:
        raise SourceFormatError(root, feature, f"cannot decode {path.name}: {err}") from None
    missing = [i for i, f in enumerate(out) if f is None]
    if missing:
        i = missing[0]
        raise SourceFormatError(
            root,
            feature,
            f"{path.relative_to(root)} has no frame at t={wanted[i]:.4f} s (episode frame {i}; "
            f"{len(missing)} of {len(wanted)} frames missing): frame counts of data and video differ",
        )
    return np.stack(out)  # type: ignore[arg-type]


class VideoWriter:
    """Appends frames to one mp4 (constant ``fps``, pts = frame count) for the exporter.

    RGB uses LeRobot's defaults (AV1 ``libsvtav1``, ``yuv420p``, GOP 2, CRF 30; or ``h264``); depth
    is 12-bit ``gray12le`` HEVC with ``lossless=1``, so the stored codes decode bit-exactly.
    """

    def __init__(self, path: Path, width: int, height: int, fps: float, codec: str, depth: bool, crf: int):
        av = _av()
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.depth = depth
        self.frames = 0
        self.container = av.open(str(path), "w")
        if depth:
            codec, pix_fmt, opts = "libx265", "gray12le", {"x265-params": "lossless=1:log-level=error"}
        else:
            pix_fmt = "yuv420p"
            opts = {"g": "2", "crf": str(crf)}
            if codec == "libsvtav1":
                opts["preset"] = "12"
            elif codec in ("h264", "libx264"):
                codec = "libx264"
        from fractions import Fraction

        rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream(codec, rate=rate, options=opts)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = pix_fmt
        self.codec_name = "hevc" if depth else ("av1" if codec == "libsvtav1" else "h264")
        self.pix_fmt = pix_fmt

    def write(self, frame: np.ndarray) -> None:
        av = _av()
        if self.depth:
            vf = av.VideoFrame(frame.shape[1], frame.shape[0], "gray12le")
            plane = vf.planes[0]
            buf = np.zeros((frame.shape[0], plane.line_size // 2), np.uint16)
            buf[:, : frame.shape[1]] = frame
            plane.update(buf.tobytes())
        else:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self.frames
        self.frames += 1
        for packet in self.stream.encode(vf):
            self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


# ------------------------------------------------------------------------------------ reader


@dataclass
class EpisodeEntry:
    """One episode's row of the episodes metadata (v3) or ``episodes.jsonl`` line (v2.1)."""

    index: int
    length: int
    tasks: list[str]
    row: dict[str, Any]


class LeRobotDatasetReader:
    """Metadata and per-episode access to a LeRobot dataset folder (v3.0, v2.1 or v2.0)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset folder not found: {self.root}")
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise SourceFormatError(
                self.root,
                INFO_PATH,
                "is missing: not a LeRobot dataset folder (expected meta/info.json, data/ and videos/)",
            )
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise SourceFormatError(self.root, INFO_PATH, f"is not valid JSON: {err}") from None
        for key in ("codebase_version", "fps", "features", "data_path"):
            if key not in self.info:
                raise SourceFormatError(self.root, INFO_PATH, f"has no {key!r}")
        self.version = str(self.info["codebase_version"])
        if self.version not in SUPPORTED_VERSIONS:
            raise SourceFormatError(
                self.root,
                INFO_PATH,
                f"codebase_version {self.version!r} is not supported (reads {', '.join(SUPPORTED_VERSIONS)})",
            )
        self.v3 = self.version.startswith("v3")
        self.fps = float(self.info["fps"])
        if not self.fps > 0:
            raise SourceFormatError(self.root, INFO_PATH, f"fps must be > 0, got {self.info['fps']}")
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes()
        self._data_cache: tuple[Path, Any] | None = None

    # -- metadata -----------------------------------------------------------------------------
    def _read_parquet(self, rel: str | Path, **kwargs: Any) -> Any:
        _, pq = _pyarrow()
        path = self.root / rel
        if not path.is_file():
            raise SourceFormatError(self.root, str(rel), "is missing")
        try:
            return pq.read_table(path, **kwargs)
        except Exception as err:  # pyarrow raises ArrowInvalid, OSError, ...
            raise SourceFormatError(self.root, str(rel), f"is not a readable parquet file: {err}") from None

    def _jsonl(self, rel: str) -> list[dict[str, Any]]:
        path = self.root / rel
        if not path.is_file():
            raise SourceFormatError(self.root, rel, "is missing")
        rows = []
        for i, line in enumerate(path.read_text().splitlines()):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as err:
                    raise SourceFormatError(self.root, rel, f"line {i + 1} is not JSON: {err}") from None
        return rows

    def _load_tasks(self) -> dict[int, str]:
        if not self.v3:
            return {int(r["task_index"]): str(r["task"]) for r in self._jsonl(LEGACY_TASKS_PATH)}
        if not (self.root / TASKS_PATH).is_file() and (self.root / LEGACY_TASKS_PATH).is_file():
            return {int(r["task_index"]): str(r["task"]) for r in self._jsonl(LEGACY_TASKS_PATH)}
        cols = self._read_parquet(TASKS_PATH).to_pydict()
        text = cols.get("task", cols.get("__index_level_0__"))
        if text is None or "task_index" not in cols:
            raise SourceFormatError(
                self.root, TASKS_PATH, f"needs columns task and task_index, has {list(cols)}"
            )
        return {int(i): str(t) for i, t in zip(cols["task_index"], text)}

    def _load_episodes(self) -> dict[int, EpisodeEntry]:
        rows: list[dict[str, Any]] = []
        if self.v3:
            files = sorted((self.root / EPISODES_DIR).glob("*/*.parquet"))
            if not files:
                raise SourceFormatError(self.root, EPISODES_DIR, "has no chunk-*/file-*.parquet")
            for path in files:
                table = self._read_parquet(path.relative_to(self.root))
                keep = [c for c in table.column_names if not c.startswith("stats/")]
                rows += table.select(keep).to_pylist()
        else:
            rows = self._jsonl(LEGACY_EPISODES_PATH)
        out: dict[int, EpisodeEntry] = {}
        where = EPISODES_DIR if self.v3 else LEGACY_EPISODES_PATH
        for row in rows:
            for key in ("episode_index", "length"):
                if key not in row:
                    raise SourceFormatError(self.root, where, f"an episode row has no {key!r}: {sorted(row)}")
            i = int(row["episode_index"])
            tasks = row.get("tasks") or []
            out[i] = EpisodeEntry(i, int(row["length"]), [str(t) for t in tasks], row)
        return dict(sorted(out.items()))

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @property
    def image_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "image"]

    def feature(self, key: str, where: str) -> dict[str, Any]:
        """The feature ``key`` or an error naming who asked (``where``) and what the dataset has."""
        if key not in self.features:
            raise SourceFormatError(
                self.root,
                key,
                f"feature {key!r} (named by {where}) is not in the dataset; "
                f"features: {sorted(self.features)}",
            )
        return self.features[key]

    def names(self, key: str) -> list[str] | None:
        """A vector feature's entry names (LeRobot allows a list, or a dict holding one list)."""
        names = self.features[key].get("names")
        if isinstance(names, dict):
            lists = [v for v in names.values() if isinstance(v, list)]
            names = lists[0] if len(lists) == 1 else None
        if isinstance(names, list) and len(names) == 1 and isinstance(names[0], list):
            names = names[0]
        return [str(n) for n in names] if isinstance(names, list) else None

    def episode(self, index: int) -> EpisodeEntry:
        if index not in self.episodes:
            raise SourceFormatError(
                self.root,
                "episode_index",
                f"episode {index} is not in the dataset ({len(self.episodes)} episodes)",
            )
        return self.episodes[index]

    # -- frames -------------------------------------------------------------------------------
    def _data_file(self, ep: EpisodeEntry) -> str:
        template = self.info["data_path"]
        if self.v3:
            return template.format(
                chunk_index=int(ep.row.get("data/chunk_index", 0)),
                file_index=int(ep.row.get("data/file_index", 0)),
            )
        return template.format(episode_chunk=ep.index // self.chunks_size, episode_index=ep.index)

    def frames(self, index: int, columns: Sequence[str]) -> dict[str, np.ndarray]:
        """The episode's rows (sorted by ``frame_index``) of the given columns, as numpy arrays.

        Vector columns become (N, k) arrays; image columns (dtype ``image``) stay lists of the
        stored ``{"bytes", "path"}`` structs. The row count must equal the episode's ``length``.
        """
        ep = self.episode(index)
        rel = self._data_file(ep)
        cols = list(dict.fromkeys([*columns, "frame_index", "episode_index"]))
        table = self._read_parquet(rel, filters=[("episode_index", "=", index)] if self.v3 else None)
        absent = [c for c in cols if c not in table.column_names]
        if absent:
            raise SourceFormatError(self.root, rel, f"has no column(s) {absent} (features in info.json)")
        table = table.select(cols)
        data = table.to_pydict()
        order = np.argsort(np.asarray(data["frame_index"], dtype=np.int64), kind="stable")
        n = len(order)
        if n != ep.length:
            raise SourceFormatError(
                self.root,
                rel,
                f"episode {index} has {n} frame rows but its metadata says length {ep.length}: "
                "mismatched frame counts",
            )
        out: dict[str, np.ndarray] = {}
        for c in cols:
            values = data[c]
            if self.features.get(c, {}).get("dtype") == "image":
                out[c] = [values[i] for i in order]  # type: ignore[assignment]
                continue
            try:
                arr = np.asarray(values)
            except ValueError as err:
                raise SourceFormatError(self.root, c, f"ragged values in {rel}: {err}") from None
            if arr.dtype == object:
                raise SourceFormatError(self.root, c, f"has rows of different lengths in {rel}")
            out[c] = arr[order]
        return out

    def video_frames(self, index: int, key: str, timestamps: np.ndarray) -> np.ndarray:
        """Frames of camera ``key`` at the episode's row ``timestamps`` (see :func:`decode_video`)."""
        ep = self.episode(index)
        feature = self.feature(key, "the camera mapping")
        depth = is_depth_feature(feature)
        if feature.get("dtype") == "image":
            raise ValueError("image features are decoded from the data rows")  # pragma: no cover
        template = self.info.get("video_path")
        if not template:
            raise SourceFormatError(
                self.root, INFO_PATH, "has no video_path but the dataset has video features"
            )
        if self.v3:
            try:
                chunk, file = (
                    int(ep.row[f"videos/{key}/chunk_index"]),
                    int(ep.row[f"videos/{key}/file_index"]),
                )
                start = float(ep.row[f"videos/{key}/from_timestamp"])
            except KeyError as err:
                raise SourceFormatError(
                    self.root, EPISODES_DIR, f"episode {index} has no {err.args[0]!r} column"
                ) from None
            rel = template.format(video_key=key, chunk_index=chunk, file_index=file)
        else:
            rel, start = (
                template.format(video_key=key, episode_chunk=index // self.chunks_size, episode_index=index),
                0.0,
            )
        frames = decode_video(self.root / rel, start, timestamps, depth, self.fps, (self.root, key))
        if depth:
            return depth_codes_to_mm(frames, feature.get("info") or {})
        return frames

    def image_frames(self, key: str, cells: list[Any]) -> np.ndarray:
        """Decode an ``image`` feature's stored PNG/JPEG cells: RGB (N, H, W, 3) or depth (N, H, W)."""
        from PIL import Image

        depth = is_depth_feature(self.features[key])
        out = []
        for i, cell in enumerate(cells):
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if data is None and isinstance(cell, dict) and cell.get("path"):
                data = (self.root / cell["path"]).read_bytes()
            try:
                img = Image.open(io.BytesIO(data))
                arr = np.asarray(img) if depth else np.asarray(img.convert("RGB"))
            except Exception as err:
                raise SourceFormatError(self.root, key, f"frame {i} cannot be decoded: {err}") from None
            out.append(arr.astype(np.uint16) if depth else arr)
        return np.stack(out)

    def iter_episode_indices(self) -> Iterator[int]:
        yield from self.episodes
