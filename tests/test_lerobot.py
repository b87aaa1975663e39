"""LeRobotDataset import/export: ours -> v3.0 -> ours, folders written by an independent minimal
writer (v3.0 and v2.1, built here from LeRobot's documented layout, not by our exporter), presets,
and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from dspv2.configs import ConfigError, load_config, to_dict  # noqa: E402
from dspv2.data.episode import list_episodes, read_episode, write_episode  # noqa: E402
from dspv2.data.exporters.lerobot import LeRobotExportConfig, export_lerobot, vector_names  # noqa: E402
from dspv2.data.importers.common import SourceFormatError  # noqa: E402
from dspv2.data.importers.lerobot import (  # noqa: E402
    LeRobotCameraConfig,
    LeRobotImportConfig,
    import_lerobot,
    r1_preset,
    s1_preset,
)
from dspv2.data.synthetic import make_synthetic_episode  # noqa: E402
from dspv2.embodiment import get_embodiment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
H, W = 48, 64


def _smooth_rgb(n: int, seed: int) -> np.ndarray:
    """Gradients that change per frame: video codecs keep them to a few grey levels."""
    yy, xx = np.mgrid[0:H, 0:W]
    frames = np.empty((n, H, W, 3), np.uint8)
    for t in range(n):
        frames[t, ..., 0] = xx * 2 + 8 * t + 5 * seed
        frames[t, ..., 1] = yy * 3 + 5 * t
        frames[t, ..., 2] = 40 + 15 * t
    return frames


def _our_episodes(folder: Path, count: int = 2) -> list[Path]:
    paths = []
    for i in range(count):
        ep = make_synthetic_episode(num_frames=6 + 3 * i, image_size=(H, W), seed=i)
        for cam in ep.cameras.values():
            cam.rgb = _smooth_rgb(ep.num_frames, i)
        depth = ep.cameras["head"].depth.copy()
        depth[:, :5, :7] = 0  # invalid pixels
        depth[:, 20:, 30:] = 3210 + np.arange(ep.num_frames)[:, None, None]
        ep.cameras["head"].depth = depth
        ep.extras["stage_grasp"] = np.arange(ep.num_frames) >= 3
        ep.extras["final_stages"] = np.array([True, False])
        paths.append(write_episode(folder / f"episode_{i:06d}.hdf5", ep))
    return paths


@pytest.mark.parametrize("depth", ["png", "video"])
def test_round_trip_ours_to_v3_to_ours(tmp_path, depth):
    src = tmp_path / "ours"
    _our_episodes(src)
    v3 = export_lerobot(src, tmp_path / "v3", LeRobotExportConfig(depth=depth, progress=False))
    report = import_lerobot(v3, tmp_path / "back", s1_preset(), progress=False)
    assert report.ok and len(report.converted) == 2, report.summary()
    for path in list_episodes(src):
        a, b = read_episode(path), read_episode(tmp_path / "back" / path.name)
        np.testing.assert_array_equal(a.state, b.state)  # float64 in the parquet: bit-exact
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.chassis_world, b.chassis_world)
        assert b.fps == a.fps and b.task == a.task and b.success == a.success and b.seed == a.seed
        assert set(b.cameras) == set(a.cameras)
        for name, cam in a.cameras.items():
            got = b.cameras[name]
            err = np.abs(cam.rgb.astype(int) - got.rgb.astype(int))
            assert err.mean() < 3.0 and err.max() < 60, (name, err.mean(), err.max())  # AV1, CRF 30
            np.testing.assert_array_equal(cam.T_base_cam, got.T_base_cam)
            np.testing.assert_array_equal(cam.intrinsics, got.intrinsics)
            assert got.extrinsics_known == cam.extrinsics_known
            if cam.depth is not None:
                np.testing.assert_array_equal(cam.depth, got.depth)  # lossless PNG / HEVC codes
            else:
                assert got.depth is None
        for key, value in a.extras.items():
            np.testing.assert_array_equal(value, b.extras[key])


def test_export_follows_the_v3_layout(tmp_path):
    _our_episodes(tmp_path / "ours")
    root = export_lerobot(
        tmp_path / "ours", tmp_path / "v3", LeRobotExportConfig(codec="h264", progress=False)
    )
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["total_episodes"] == 2 and info["total_frames"] == 6 + 9 and info["total_tasks"] == 1
    feats = info["features"]
    assert feats["observation.state"]["names"] == vector_names(get_embodiment("s1"))
    assert feats["observation.state"]["shape"] == [33] and feats["action"]["shape"] == [33]
    for cam in ("head", "left_wrist", "right_wrist", "torso"):
        f = feats[f"observation.images.{cam}"]
        assert f["dtype"] == "video" and f["shape"] == [H, W, 3]
        assert f["names"] == ["height", "width", "channels"]
        assert (root / f"videos/observation.images.{cam}/chunk-000/file-000.mp4").is_file()
    assert feats["observation.images.head_depth"]["info"]["image.is_depth_map"] is True
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in feats
    # frame rows of both episodes in one file, global index contiguous
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["index"] == list(range(15)) and data["episode_index"] == [0] * 6 + [1] * 9
    assert data["frame_index"] == list(range(6)) + list(range(9))
    np.testing.assert_allclose(data["timestamp"][6:8], [0.0, 0.1], atol=1e-6)
    # episodes: frame ranges and the second episode's offset inside the shared mp4
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"], e["length"]) for e in eps] == [
        (0, 6, 6),
        (6, 15, 9),
    ]
    assert eps[1]["videos/observation.images.head/from_timestamp"] == pytest.approx(0.6)
    assert eps[0]["tasks"] == ["synthetic"]
    with av.open(str(root / "videos/observation.images.head/chunk-000/file-000.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == 15
    # tasks.parquet as pandas writes it: the task strings are the index named "task"
    tasks = pq.read_table(root / "meta/tasks.parquet")
    meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert meta["index_columns"] == ["task"] and tasks.to_pydict() == {
        "task_index": [0],
        "task": ["synthetic"],
    }
    stats = json.loads((root / "meta/stats.json").read_text())
    state = np.concatenate([read_episode(p).state for p in list_episodes(tmp_path / "ours")])
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0))
    assert stats["observation.state"]["count"] == [15]
    assert np.asarray(stats["observation.images.head"]["mean"]).shape == (3, 1, 1)


def test_export_never_touches_an_existing_folder(tmp_path):
    _our_episodes(tmp_path / "ours", count=1)
    out = tmp_path / "v3"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        export_lerobot(tmp_path / "ours", out, LeRobotExportConfig(progress=False))
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


# ------------------------------------------------------------------ an independent minimal writer

R1_NAMES = (
    ["x.vel", "y.vel", "theta.vel"]
    + [
        f"{p}.{e}"
        for p in ("torso_ee", "left_ee", "right_ee")
        for e in ("x", "y", "z", "qx", "qy", "qz", "qw")
    ]
    + ["left_gripper.pos", "right_gripper.pos"]
)
CAMS = ("head_rgb", "left_wrist_rgb", "right_wrist_rgb")


def _brightness_frame(global_frame: int) -> np.ndarray:
    return np.full((H, W, 3), 20 + 9 * global_frame, np.uint8)


def _encode(path: Path, frames: list[np.ndarray], fps: int, depth: bool = False) -> None:
    """PyAV directly: H.264 yuv420p colour, or LeRobot's depth stream (12-bit HEVC, lossless codes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        if depth:
            s = c.add_stream("libx265", rate=fps, options={"x265-params": "lossless=1:log-level=error"})
            s.pix_fmt = "gray12le"
        else:
            s = c.add_stream("libx264", rate=fps, options={"crf": "10", "g": "2"})
            s.pix_fmt = "yuv420p"
        s.width, s.height = W, H
        for i, f in enumerate(frames):
            if depth:
                vf = av.VideoFrame(W, H, "gray12le")
                stride = vf.planes[0].line_size // 2
                buf = np.zeros((H, stride), np.uint16)
                buf[:, :W] = f
                vf.planes[0].update(buf.tobytes())
            else:
                vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _lerobot_log_codes(depth_m: np.ndarray) -> np.ndarray:
    """LeRobot's default depth quantization (log, 0.01..10 m, shift 3.5 m) written out by hand."""
    a, b = math.log(0.01 + 3.5), math.log(10.0 + 3.5)
    return np.rint((np.log(depth_m + 3.5) - a) / (b - a) * 4095).clip(0, 4095).astype(np.uint16)


def _r1_rows(lengths: list[int], fps: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(3)
    eps = []
    for n in lengths:
        state = np.zeros((n, len(R1_NAMES)), np.float32)
        state[:, 0] = 0.2  # 0.2 m/s forward
        state[:, 2] = 0.5  # turning at 0.5 rad/s
        for k in range(3):
            base = 3 + 7 * k
            state[:, base : base + 3] = rng.uniform(-0.5, 0.5, (n, 3))
            q = rng.normal(size=(n, 4))
            state[:, base + 3 : base + 7] = q / np.linalg.norm(q, axis=1, keepdims=True)
        state[:, -2] = np.linspace(0, 100, n)  # left gripper opens
        state[:, -1] = 50.0
        eps.append({"state": state, "action": state + np.float32(0.01)})
    return eps


def _write_v3(root: Path, lengths: list[int], fps: int = 10, with_depth: bool = True) -> list[dict]:
    """A LeRobotDataset v3.0 folder following LeRobot's documentation (one data file, one mp4 per
    camera with both episodes concatenated)."""
    eps = _r1_rows(lengths, fps)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [len(R1_NAMES)], "names": R1_NAMES},
        "action": {"dtype": "float32", "shape": [len(R1_NAMES)], "names": R1_NAMES},
        **{
            f"observation.images.{c}": {
                "dtype": "video",
                "shape": [H, W, 3],
                "names": ["height", "width", "channels"],
            }
            for c in CAMS
        },
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if with_depth:
        feats["observation.images.head_depth"] = {
            "dtype": "video",
            "shape": [H, W, 1],
            "names": ["height", "width", "channels"],
            "info": {
                "video.codec": "hevc",
                "video.pix_fmt": "gray12le",
                "is_depth_map": True,
                "video.depth_min": 0.01,
                "video.depth_max": 10.0,
                "video.shift": 3.5,
                "video.use_log": True,
            },
        }
    info = {
        "codebase_version": "v3.0",
        "robot_type": "galaxea_r1",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": feats,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    rows: dict[str, list] = {
        k: []
        for k in (
            "observation.state",
            "action",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    ep_rows, start = [], 0
    for e, ep in enumerate(eps):
        n = len(ep["state"])
        rows["observation.state"] += ep["state"].tolist()
        rows["action"] += ep["action"].tolist()
        rows["timestamp"] += (np.arange(n, dtype=np.float32) / fps).tolist()
        rows["frame_index"] += list(range(n))
        rows["episode_index"] += [e] * n
        rows["index"] += list(range(start, start + n))
        rows["task_index"] += [0] * n
        row = {
            "episode_index": e,
            "tasks": ["tidy the table"],
            "length": n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for c in (*CAMS, *(["head_depth"] if with_depth else [])):
            row.update(
                {
                    f"videos/observation.images.{c}/chunk_index": 0,
                    f"videos/observation.images.{c}/file_index": 0,
                    f"videos/observation.images.{c}/from_timestamp": start / fps,
                    f"videos/observation.images.{c}/to_timestamp": (start + n) / fps,
                }
            )
        ep_rows.append(row)
        start += n
    table = pa.table(
        {
            "observation.state": pa.array(rows["observation.state"], pa.list_(pa.float32(), len(R1_NAMES))),
            "action": pa.array(rows["action"], pa.list_(pa.float32(), len(R1_NAMES))),
            **{
                k: pa.array(rows[k], pa.float32() if k == "timestamp" else pa.int64()) for k in list(rows)[2:]
            },
        }
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(
        pa.table({"task_index": [0], "__index_level_0__": ["tidy the table"]}), root / "meta/tasks.parquet"
    )
    total = sum(lengths)
    for c in CAMS:
        _encode(
            root / f"videos/observation.images.{c}/chunk-000/file-000.mp4",
            [_brightness_frame(g) for g in range(total)],
            fps,
        )
    if with_depth:
        depth_m = [np.full((H, W), 0.5 + 0.1 * g) for g in range(total)]
        _encode(
            root / "videos/observation.images.head_depth/chunk-000/file-000.mp4",
            [_lerobot_log_codes(d) for d in depth_m],
            fps,
            depth=True,
        )
    return eps


def _r1_with_depth() -> LeRobotImportConfig:
    cfg = r1_preset()
    cfg.cameras["head"] = LeRobotCameraConfig(
        rgb="observation.images.head_rgb", depth="observation.images.head_depth"
    )
    return cfg


def _check_r1_import(out: Path, eps: list[dict], fps: int, depth: bool) -> None:
    files = list_episodes(out)
    assert [p.name for p in files] == [f"episode_{i:06d}.hdf5" for i in range(len(eps))]
    emb = get_embodiment("r1")
    offset = 0
    for path, raw in zip(files, eps):
        ep = read_episode(path)
        n = len(raw["state"])
        assert ep.embodiment == "r1" and ep.num_frames == n and ep.fps == fps and ep.task == "tidy the table"
        parts = emb.split(ep.state)
        # 0.2 m/s at 0.5 rad/s for 1/fps: the exact SE(2) step (chord of the arc)
        th = 0.5 / fps
        step = [0.2 * math.sin(th) / 0.5, 0.2 * (1 - math.cos(th)) / 0.5, th]
        np.testing.assert_allclose(parts["chassis"][0], 0.0)
        np.testing.assert_allclose(parts["chassis"][1:], np.tile(step, (n - 1, 1)), atol=1e-6)
        np.testing.assert_allclose(ep.chassis_world[-1, 2], th * (n - 1), atol=1e-6)  # integrated path
        np.testing.assert_allclose(parts["left_arm"][:, :3], raw["state"][:, 10:13], atol=1e-6)
        q = raw["state"][:, 13:17] * np.where(raw["state"][:, 16:17] < 0, -1, 1)  # w >= 0
        np.testing.assert_allclose(parts["left_arm"][:, 3:], q, atol=1e-6)
        np.testing.assert_allclose(parts["left_gripper"][:, 0], np.linspace(0, 1, n), atol=1e-6)
        np.testing.assert_allclose(parts["right_gripper"][:, 0], 0.5, atol=1e-6)
        np.testing.assert_allclose(emb.split(ep.action)["torso"][:, :3], raw["action"][:, 3:6], atol=1e-6)
        for cam in ("head", "left_wrist", "right_wrist"):
            c = ep.cameras[cam]
            assert not c.extrinsics_known and not c.intrinsics_known  # the dataset has no calibration
            # each frame's brightness names its global frame: episode 1 starts at from_timestamp
            np.testing.assert_allclose(c.rgb.mean(axis=(1, 2, 3)), 20 + 9 * (offset + np.arange(n)), atol=2.0)
        head = ep.cameras["head"]
        if depth:
            want = 1000 * (0.5 + 0.1 * (offset + np.arange(n)))
            np.testing.assert_allclose(head.depth.mean(axis=(1, 2)), want, rtol=3e-3)  # 12-bit log steps
        else:
            assert head.depth is None
        offset += n


def test_import_independent_v3_with_r1_preset(tmp_path):
    eps = _write_v3(tmp_path / "v3", [5, 7])
    report = import_lerobot(tmp_path / "v3", tmp_path / "out", _r1_with_depth(), progress=False)
    assert report.ok, report.summary()
    _check_r1_import(tmp_path / "out", eps, 10, depth=True)
    # re-running skips what exists and never rewrites it
    before = [p.stat().st_mtime_ns for p in list_episodes(tmp_path / "out")]
    again = import_lerobot(tmp_path / "v3", tmp_path / "out", _r1_with_depth(), progress=False)
    assert (
        len(again.skipped) == 2 and [p.stat().st_mtime_ns for p in list_episodes(tmp_path / "out")] == before
    )


def _write_v21(root: Path, lengths: list[int], fps: int = 15) -> list[dict]:
    """LeRobot v2.1: one parquet and one mp4 per episode, episodes.jsonl and tasks.jsonl."""
    eps = _r1_rows(lengths, fps)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [len(R1_NAMES)], "names": {"motors": R1_NAMES}},
        "action": {"dtype": "float32", "shape": [len(R1_NAMES)], "names": {"motors": R1_NAMES}},
        **{
            f"observation.images.{c}": {
                "dtype": "video",
                "shape": [3, H, W],
                "names": ["channels", "height", "width"],
            }
            for c in CAMS
        },
    }
    info = {
        "codebase_version": "v2.1",
        "fps": fps,
        "chunks_size": 1000,
        "total_episodes": len(lengths),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": feats,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "tidy the table"}) + "\n")
    lines, start = [], 0
    for e, ep in enumerate(eps):
        n = len(ep["state"])
        lines.append(json.dumps({"episode_index": e, "tasks": ["tidy the table"], "length": n}))
        table = pa.table(
            {
                "observation.state": pa.array(ep["state"].tolist(), pa.list_(pa.float32())),
                "action": pa.array(ep["action"].tolist(), pa.list_(pa.float32())),
                "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
                "frame_index": pa.array(np.arange(n)),
                "episode_index": pa.array(np.full(n, e)),
                "index": pa.array(start + np.arange(n)),
                "task_index": pa.array(np.zeros(n, np.int64)),
            }
        )
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/episode_{e:06d}.parquet")
        for c in CAMS:  # each episode file restarts at t = 0
            _encode(
                root / f"videos/chunk-000/observation.images.{c}/episode_{e:06d}.mp4",
                [_brightness_frame(start + t) for t in range(n)],
                fps,
            )
        start += n
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    return eps


def test_import_v21_through_the_cli_with_a_yaml_mapping(tmp_path):
    from dspv2.cli import main

    eps = _write_v21(tmp_path / "v21", [4, 6])
    rc = main(
        [
            "import",
            "lerobot",
            "--src",
            str(tmp_path / "v21"),
            "--out",
            str(tmp_path / "out"),
            "--config",
            str(ROOT / "configs/import/lerobot_r1.yaml"),
            "--no-progress",
        ]
    )
    assert rc == 0
    _check_r1_import(tmp_path / "out", eps, 15, depth=False)


def test_preset_files_equal_the_built_in_presets():
    for name, preset in (("s1", s1_preset), ("r1", r1_preset)):
        cfg = load_config(LeRobotImportConfig, ROOT / f"configs/import/lerobot_{name}.yaml")
        assert to_dict(cfg) == to_dict(preset()), name


# ------------------------------------------------------------------------------- bad input


def test_missing_info_json_is_named(tmp_path):
    _write_v3(tmp_path / "v3", [3])
    (tmp_path / "v3/meta/info.json").unlink()
    with pytest.raises(SourceFormatError, match=r"meta/info\.json: is missing: not a LeRobot dataset"):
        import_lerobot(tmp_path / "v3", tmp_path / "out", r1_preset(), progress=False)
    assert not (tmp_path / "out").exists()


def test_a_mapped_feature_the_dataset_lacks_is_named(tmp_path):
    _write_v3(tmp_path / "v3", [3], with_depth=False)
    with pytest.raises(
        SourceFormatError, match=r"'observation.images.head_depth' \(named by cameras.head\) is not"
    ):
        import_lerobot(tmp_path / "v3", tmp_path / "out", _r1_with_depth(), progress=False)
    cfg = r1_preset()
    cfg.state["torso"].names[0] = "torso_ee.px"
    with pytest.raises(
        SourceFormatError, match=r"state.torso: entries \['torso_ee.px'\] are not among its names"
    ):
        import_lerobot(tmp_path / "v3", tmp_path / "out", cfg, progress=False)
    assert not list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else True


def test_mismatched_frame_counts_fail_without_partial_output(tmp_path):
    _write_v3(tmp_path / "v3", [4, 5])
    # episode 0: the metadata claims more frames than the data rows hold
    path = tmp_path / "v3/meta/episodes/chunk-000/file-000.parquet"
    rows = pq.read_table(path).to_pylist()
    rows[0]["length"] = 6
    pq.write_table(pa.Table.from_pylist(rows), path)
    # episode 1: its camera video is one frame short
    video = tmp_path / "v3/videos/observation.images.left_wrist_rgb/chunk-000/file-000.mp4"
    _encode(video, [_brightness_frame(g) for g in range(8)], 10)
    report = import_lerobot(tmp_path / "v3", tmp_path / "out", _r1_with_depth(), progress=False)
    failed = dict(report.failed)
    assert len(failed) == 2 and not report.converted
    msg0, msg1 = failed[tmp_path / "v3/episode_000000"], failed[tmp_path / "v3/episode_000001"]
    assert "episode 0 has 4 frame rows but its metadata says length 6" in msg0
    assert "observation.images.left_wrist_rgb" in msg1 and "frame counts of data and video differ" in msg1
    assert not list((tmp_path / "out").iterdir())  # no partial episode file


def test_preprocess_refuses_clouds_from_an_import_without_depth(tmp_path):
    from dspv2.data.preprocess import PreprocessConfig, preprocess

    _write_v3(tmp_path / "v3", [3], with_depth=False)
    assert import_lerobot(tmp_path / "v3", tmp_path / "eps", r1_preset(), progress=False).ok
    cfg = PreprocessConfig(
        episodes=str(tmp_path / "eps"),
        out=str(tmp_path / "cache"),
        image_size=(16, 16),
        workers=1,
        progress=False,
    )
    with pytest.raises(ConfigError, match="have no depth for camera 'head'.*pointcloud=null"):
        preprocess(cfg)
    image_only = PreprocessConfig(
        episodes=str(tmp_path / "eps"),
        out=str(tmp_path / "cache"),
        image_size=(16, 16),
        pointcloud=None,
        workers=1,
        progress=False,
    )
    assert preprocess(image_only)["counts"]["written"] == 1


def test_export_and_import_commands(tmp_path, capsys):
    from dspv2.cli import main

    _our_episodes(tmp_path / "ours", count=1)
    assert main(["export", "lerobot", "--episodes", str(tmp_path / "ours"), "--out", str(tmp_path / "v3"),
                 "--no-progress", "codec=h264"]) == 0  # fmt: skip
    assert "1 episodes, 6 frames" in capsys.readouterr().out
    assert (
        main(["export", "lerobot", "--episodes", str(tmp_path / "ours"), "--out", str(tmp_path / "v3")]) == 2
    )
    assert "already exists and is not empty" in capsys.readouterr().err
    assert main(["import", "lerobot", "--src", str(tmp_path / "v3"), "--out", str(tmp_path / "back"),
                 "--no-progress"]) == 0  # fmt: skip
    np.testing.assert_array_equal(
        read_episode(tmp_path / "back/episode_000000.hdf5").state,
        read_episode(tmp_path / "ours/episode_000000.hdf5").state,
    )
    assert main(["import", "lerobot", "--src", str(tmp_path / "ours"), "--out", str(tmp_path / "x")]) == 2
    assert "meta/info.json: is missing" in capsys.readouterr().err
