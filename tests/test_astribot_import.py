"""Astribot raw HDF5 -> episode import, on synthetic files built in the authors' layout."""

from __future__ import annotations

import io
import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from dspv2 import geometry
from dspv2.cli import main as dspv2_main
from dspv2.configs import ConfigError
from dspv2.data.episode import EpisodeReader, read_episode
from dspv2.data.importers.astribot import (
    AstribotImportConfig,
    SourceFormatError,
    import_astribot,
    import_astribot_file,
    load_astribot_episode,
    load_import_config,
)
from dspv2.embodiment import get_embodiment

REPO = Path(__file__).resolve().parents[1]
N, H, W = 6, 18, 32  # 16:9 frames, so the 1280x720 reference intrinsics scale by 1/40
PARTS = ["chassis", "torso", "arm_left", "gripper_left", "arm_right", "gripper_right", "head"]


def raw_trajectory() -> np.ndarray:
    """World x, y, yaw driving forward while turning through yaw = +-pi (as the robot wraps it)."""
    yaw = geometry.wrap_angle(np.pi - 0.25 + 0.1 * np.arange(N))
    xy = np.cumsum(np.stack([0.05 * np.cos(yaw), 0.05 * np.sin(yaw)], -1), 0) + [1.0, -2.0]
    return np.concatenate([xy, yaw[:, None]], -1)


def make_raw(
    path: Path,
    seed: int = 0,
    encoded: str | None = None,
    world_poses: bool = False,
    with_command: bool = False,
    time_ns: bool = False,
    layout: str = "flat",
) -> dict[str, np.ndarray]:
    """Write one raw recording in the authors' layout; returns the ground truth used."""
    rng = np.random.default_rng(seed)
    truth: dict[str, np.ndarray] = {"world": raw_trajectory()}
    joints = rng.normal(size=(N, 25))
    joints[:, :3] = truth["world"]
    poses: dict[str, np.ndarray] = {}
    for part in PARTS:
        if part.startswith("gripper"):
            poses[part] = (
                np.linspace(0.0, 100.0, N)[:, None] if part.endswith("left") else np.full((N, 1), 37.5)
            )
            continue
        q = Rotation.random(N, random_state=rng.integers(1 << 30)).as_quat()
        q[::2] *= -1  # non-canonical signs (w < 0 on some frames)
        q *= 1.01  # and not quite unit
        poses[part] = np.concatenate([rng.uniform(-0.5, 1.2, (N, 3)), q], -1)
    truth.update({f"pose_{k}": v.copy() for k, v in poses.items()})
    T_wc = geometry.se2_to_matrix(truth["world"])
    rgb = {
        cam: rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8) for cam in ("head", "left", "right", "torso")
    }
    depth = np.full((N, H, W), 1500, dtype=np.uint16)  # a wall 1.5 m in front of the head camera
    depth[:, :3] = 0  # invalid rows
    truth.update({f"rgb_{k}": v for k, v in rgb.items()})
    truth["depth"] = depth
    with h5py.File(path, "w") as f:
        f["joints_dict/joints_position_state"] = joints
        f["joints_dict/joints_position_command"] = joints
        for part, value in poses.items():
            if world_poses and part == "chassis":
                value = geometry.matrix_to_pose(T_wc)
            elif world_poses and value.shape[1] == 7:
                value = geometry.matrix_to_pose(T_wc @ geometry.pose_to_matrix(value))
            f[f"poses_dict/astribot_{part}"] = value
        f["poses_dict/merge_pose"] = np.concatenate([poses[p] for p in PARTS], -1)
        if with_command:
            for part, value in poses.items():
                cmd = value.copy()
                cmd[:, :3] += 0.01
                if part.startswith("gripper"):
                    cmd = 100.0 - value
                f[f"command_poses_dict/astribot_{part}"] = cmd
                truth[f"cmd_{part}"] = cmd
        t = 1.7e9 + np.arange(N) / 30.0
        f["time"] = (t * 1e9).astype(np.int64) if time_ns else t
        for cam, frames in rgb.items():
            g = f.create_group(f"images_dict/{cam}")
            if encoded is None:
                g["rgb"] = frames
                if cam == "head":
                    g["depth"] = depth
            else:
                blobs = [_encode(fr, encoded) for fr in frames]
                truth[f"decoded_{cam}"] = np.stack([np.asarray(Image.open(io.BytesIO(b))) for b in blobs])
                _store_blobs(g, "rgb", blobs, layout)
                if cam == "head":  # 16-bit PNG, or the raw uint16 buffers eval.py reads
                    dblobs = [_encode(d, "png") if layout != "vlen" else d.tobytes() for d in depth]
                    _store_blobs(g, "depth", dblobs, layout)
    return truth


def _store_blobs(g: h5py.Group, key: str, blobs: list[bytes], layout: str) -> None:
    """Per-frame compressed streams in the layouts seen in the wild."""
    if layout == "flat":  # the first commit's README: one byte stream + per-frame sizes
        g[key] = np.frombuffer(b"".join(blobs), dtype=np.uint8)
        g[key + "_size"] = np.array([len(b) for b in blobs])
    elif layout == "padded":
        arr = np.zeros((len(blobs), max(map(len, blobs)) + 5), dtype=np.uint8)
        for i, b in enumerate(blobs):
            arr[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)
        g[key] = arr
        g[key + "_size"] = np.array([len(b) for b in blobs])
    else:
        d = g.create_dataset(key, (len(blobs),), dtype=h5py.vlen_dtype(np.uint8))
        for i, b in enumerate(blobs):
            d[i] = np.frombuffer(b, dtype=np.uint8)


def _encode(arr: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    img = Image.fromarray(arr)  # uint16 -> 16-bit greyscale PNG
    img.save(buf, format={"png": "PNG", "jpeg": "JPEG"}[fmt], **({"quality": 95} if fmt == "jpeg" else {}))
    return buf.getvalue()


def _yaw_close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(geometry.wrap_angle(a - b), 0.0, atol=1e-9))


# ------------------------------------------------------------------------------ conversion


def test_vector_layout_chassis_quaternions_gripper(tmp_path: Path) -> None:
    truth = make_raw(tmp_path / "raw.hdf5")
    ep = load_astribot_episode(tmp_path / "raw.hdf5")
    emb = get_embodiment("s1")
    assert ep.state.shape == (N, 33) == ep.action.shape and ep.source == "astribot-hdf5"
    parts = emb.split(ep.state)

    # chassis: body-frame wrapped deltas that integrate back to the world trajectory across +-pi
    world = truth["world"]
    assert np.array_equal(ep.chassis_world, world)
    assert np.all(parts["chassis"][0] == 0) and np.all(np.abs(parts["chassis"][:, 2]) < 0.2)
    back = geometry.se2_integrate(world[0], parts["chassis"][1:])
    assert np.allclose(back[:, :2], world[1:, :2], atol=1e-12) and _yaw_close(back[:, 2], world[1:, 2])
    # moving straight ahead in the body frame: dx = 0.05, dy = 0, whatever the heading
    assert np.allclose(parts["chassis"][1:, 0], 0.05 * np.cos(0.1), atol=1e-3)

    # poses: same rotation as recorded, unit norm and w >= 0
    for ours, raw in (
        ("torso", "torso"),
        ("left_arm", "arm_left"),
        ("right_arm", "arm_right"),
        ("head", "head"),
    ):
        pose, src = parts[ours], truth[f"pose_{raw}"]
        assert np.allclose(pose[:, :3], src[:, :3])
        assert np.allclose(np.linalg.norm(pose[:, 3:], axis=-1), 1.0) and (pose[:, 6] >= 0).all()
        assert np.allclose(np.abs((pose[:, 3:] * src[:, 3:]).sum(-1)) / 1.01, 1.0)

    # grippers: raw 0 (open) .. 100 (closed) -> 1 .. 0
    assert np.allclose(parts["left_gripper"][:, 0], 1.0 - np.linspace(0, 1, N))
    assert np.allclose(parts["right_gripper"][:, 0], 0.625)

    # actions: no command_poses_dict -> next frame's state; chassis = the step t -> t+1
    assert np.array_equal(ep.action[:-1, 3:], ep.state[1:, 3:]) and np.array_equal(
        ep.action[-1, 3:], ep.state[-1, 3:]
    )
    assert np.array_equal(ep.action[:-1, :3], ep.state[1:, :3]) and np.all(ep.action[-1, :3] == 0)
    assert ep.metadata["action_source"] == "next_state"
    assert ep.fps == pytest.approx(30.0) and np.allclose(ep.extras["timestamp"], np.arange(N) / 30.0)
    assert ep.extras["raw_joints_position_state"].shape == (N, 25)


def test_cameras_extrinsics_intrinsics_images(tmp_path: Path) -> None:
    truth = make_raw(tmp_path / "raw.hdf5")
    cfg = AstribotImportConfig()
    ep = load_astribot_episode(tmp_path / "raw.hdf5", cfg)
    assert list(ep.cameras) == ["head", "left_wrist", "right_wrist", "torso"]
    head = ep.cameras["head"]
    T_head_cam = np.array(cfg.cameras["head"].T_mount_cam)
    T_base_head = geometry.pose_to_matrix(get_embodiment("s1").split(ep.state)["head"])
    assert np.allclose(head.T_base_cam, T_base_head @ T_head_cam, atol=2e-4)  # reference is rounded
    R = head.T_base_cam[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)  # re-orthonormalized
    assert head.extrinsics_known and not ep.cameras["torso"].extrinsics_known
    assert np.array_equal(ep.cameras["left_wrist"].T_base_cam, np.tile(np.eye(4), (N, 1, 1)))
    s = W / 1280
    assert np.allclose(
        head.intrinsics, [748.029 * s, 747.688 * s, (633.376 + 0.5) * s - 0.5, (355.198 + 0.5) * s - 0.5]
    )
    assert not ep.cameras["torso"].intrinsics_known
    assert np.array_equal(head.rgb, truth["rgb_head"]) and np.array_equal(
        ep.cameras["left_wrist"].rgb, truth["rgb_left"]
    )
    assert np.array_equal(head.depth, truth["depth"]) and ep.cameras["torso"].depth is None

    # the depth plane back-projects to 1.5 m along the camera's optical axis
    fx, fy, cx, cy = head.intrinsics
    v, u = np.nonzero(head.depth[0])
    z = head.depth[0][v, u] / 1000.0
    pts_cam = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1)
    assert np.allclose(pts_cam[:, 2], 1.5)
    pts_base = geometry.transform_points(head.T_base_cam[0], pts_cam)
    cam_origin, axis = head.T_base_cam[0, :3, 3], head.T_base_cam[0, :3, 2]
    assert np.allclose((pts_base - cam_origin) @ axis, 1.5)


def test_resize_scales_intrinsics_and_uses_nearest_depth(tmp_path: Path) -> None:
    make_raw(tmp_path / "raw.hdf5")
    cfg = load_import_config(None, ["cameras.head.resize=[16,9]"])
    ep = load_astribot_episode(tmp_path / "raw.hdf5", cfg)
    head = ep.cameras["head"]
    assert head.rgb.shape == (N, 9, 16, 3) and head.depth.shape == (N, 9, 16)
    assert set(np.unique(head.depth)) <= {0, 1500}  # nearest neighbour: no blended depths
    s = 16 / 1280
    assert np.allclose(head.intrinsics[:2], [748.029 * s, 747.688 * s])
    assert ep.cameras["torso"].rgb.shape == (N, H, W, 3)


@pytest.mark.parametrize(
    ("fmt", "layout"), [("png", "flat"), ("jpeg", "flat"), ("png", "padded"), ("jpeg", "vlen")]
)
def test_compressed_frames_decode(tmp_path: Path, fmt: str, layout: str) -> None:
    truth = make_raw(tmp_path / "raw.hdf5", encoded=fmt, time_ns=True, layout=layout)
    ep = load_astribot_episode(tmp_path / "raw.hdf5")
    head = ep.cameras["head"]
    assert head.rgb.shape == (N, H, W, 3) and head.rgb.dtype == np.uint8
    assert np.array_equal(head.rgb, truth["decoded_head"])
    if fmt == "png":
        assert np.array_equal(head.rgb, truth["rgb_head"])
    assert np.array_equal(head.depth, truth["depth"])  # 16-bit PNG is lossless
    assert ep.fps == pytest.approx(30.0, rel=1e-4)  # /time in nanoseconds, unit found automatically


def test_command_poses_become_actions(tmp_path: Path) -> None:
    truth = make_raw(tmp_path / "raw.hdf5", with_command=True)
    ep = load_astribot_episode(tmp_path / "raw.hdf5")
    parts = get_embodiment("s1").split(ep.action)
    assert ep.metadata["action_source"] == "command"
    assert np.allclose(parts["left_arm"][:, :3], truth["cmd_arm_left"][:, :3])
    assert np.allclose(parts["left_gripper"][:, 0], 1.0 - truth["cmd_gripper_left"][:, 0] / 100.0)
    assert (parts["head"][:, 6] >= 0).all()
    assert np.array_equal(ep.action[:-1, :3], ep.state[1:, :3])  # chassis still the measured step
    forced = load_astribot_episode(
        tmp_path / "raw.hdf5", load_import_config(None, ["action_source=next_state"])
    )
    assert np.array_equal(forced.action[:-1, 3:], forced.state[1:, 3:])


def test_world_frame_poses_are_made_chassis_relative(tmp_path: Path) -> None:
    make_raw(tmp_path / "rel.hdf5", seed=4)
    make_raw(tmp_path / "world.hdf5", seed=4, world_poses=True)
    rel = load_astribot_episode(tmp_path / "rel.hdf5")
    world = load_astribot_episode(tmp_path / "world.hdf5", load_import_config(None, ["poses_frame=world"]))
    assert np.allclose(world.state, rel.state, atol=1e-9)


def test_gripper_direction_is_configurable(tmp_path: Path) -> None:
    make_raw(tmp_path / "raw.hdf5")
    ep = load_astribot_episode(
        tmp_path / "raw.hdf5", load_import_config(None, ["gripper.raw_open=100", "gripper.raw_closed=0"])
    )
    assert np.allclose(ep.state[:, 17], np.linspace(0, 1, N))


def test_shipped_yaml_equals_defaults() -> None:
    cfg = load_import_config(REPO / "configs/import/astribot_s1.yaml")
    assert cfg == AstribotImportConfig()
    assert cfg.cameras["head"].intrinsics == (748.029, 747.688, 633.376, 355.198)
    with pytest.raises(ConfigError, match="gripper"):
        load_import_config(None, ["gripper.raw_open=5", "gripper.raw_closed=5"])
    with pytest.raises(ConfigError, match="T_mount_cam"):
        load_import_config(None, ["cameras.torso.mount=torso"])


# ------------------------------------------------------------------------------ bad input


def _spoil(path: Path, fn) -> None:
    with h5py.File(path, "a") as f:
        fn(f)


def test_errors_name_file_and_field(tmp_path: Path) -> None:
    p = tmp_path / "ep7.hdf5"
    make_raw(p)
    _spoil(p, lambda f: f.__delitem__("poses_dict/astribot_head"))
    with pytest.raises(SourceFormatError, match=r"ep7.hdf5: /poses_dict/astribot_head: is missing"):
        load_astribot_episode(p)

    make_raw(p)

    def short_depth(f):
        d = f["images_dict/head/depth"][:-1]
        del f["images_dict/head/depth"]
        f["images_dict/head/depth"] = d

    _spoil(p, short_depth)
    with pytest.raises(
        SourceFormatError, match=r"ep7.hdf5: /images_dict/head/depth: has 5 frames, /time has 6"
    ):
        load_astribot_episode(p)
    ep = load_astribot_episode(p, load_import_config(None, ["truncate_to_shortest=true"]))
    assert ep.num_frames == 5 and ep.metadata["truncated_from"] == 6

    make_raw(p)
    _spoil(p, lambda f: f["poses_dict/astribot_arm_left"].__setitem__((3, 0), np.nan))
    with pytest.raises(
        SourceFormatError, match=r"/poses_dict/astribot_arm_left: has a non-finite value at frame 3"
    ):
        load_astribot_episode(p)

    make_raw(p)
    _spoil(p, lambda f: f["poses_dict/astribot_torso"].__setitem__((2, slice(3, 7)), 0.0))
    with pytest.raises(SourceFormatError, match=r"/poses_dict/astribot_torso: frame 2: quaternion"):
        load_astribot_episode(p)

    make_raw(p)
    _spoil(p, lambda f: f.__delitem__("images_dict/torso"))
    with pytest.raises(SourceFormatError, match=r"/images_dict/torso/rgb: is missing"):
        load_astribot_episode(p)
    ep = load_astribot_episode(p, load_import_config(None, ["missing_cameras=skip"]))
    assert "torso" not in ep.cameras


def test_corrupt_compressed_frame_leaves_no_output(tmp_path: Path) -> None:
    src = tmp_path / "raw.hdf5"
    make_raw(src, encoded="png")

    def garble(f):
        sizes = f["images_dict/left/rgb_size"][:]
        start = int(sizes[:3].sum())
        f["images_dict/left/rgb"][start : start + 40] = 7

    _spoil(src, garble)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(SourceFormatError, match=r"raw.hdf5: /images_dict/left/rgb: frame 3: cannot decode"):
        import_astribot_file(src, out / "raw.hdf5")
    assert os.listdir(out) == []


def test_batch_with_corrupt_file_and_rerun(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "episodes"
    src.mkdir()
    for i in range(3):
        make_raw(src / f"ep_{i:04d}.hdf5", seed=i)
    data = (src / "ep_0001.hdf5").read_bytes()
    (src / "ep_0001.hdf5").write_bytes(data[: len(data) // 2])  # truncated copy
    report = import_astribot(src, out, progress=False)
    assert [p.name for p in report.converted] == ["ep_0000.hdf5", "ep_0002.hdf5"]
    assert len(report.failed) == 1 and report.failed[0][0].name == "ep_0001.hdf5"
    assert "ep_0001.hdf5" in report.failed[0][1] and "truncated" in report.failed[0][1]
    assert "FAILED" in report.summary()
    assert sorted(os.listdir(out)) == ["ep_0000.hdf5", "ep_0002.hdf5"]
    with EpisodeReader(out / "ep_0002.hdf5") as r:
        assert (
            r.num_frames == N and r.source == "astribot-hdf5" and r.metadata["source_file"] == "ep_0002.hdf5"
        )

    # re-running skips what exists and never touches it
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    make_raw(src / "ep_0001.hdf5", seed=1)  # the bad file was re-copied
    again = import_astribot(src, out, progress=False)
    assert [p.name for p in again.skipped] == ["ep_0000.hdf5", "ep_0002.hdf5"]
    assert [p.name for p in again.converted] == ["ep_0001.hdf5"] and again.ok
    for p, (data, mtime) in before.items():
        assert p.read_bytes() == data and p.stat().st_mtime_ns == mtime
    with pytest.raises(FileExistsError):
        import_astribot_file(src / "ep_0000.hdf5", out / "ep_0000.hdf5")
    redo = import_astribot(src, out, overwrite=True, progress=False)
    assert len(redo.converted) == 3
    with pytest.raises(ValueError, match="source folder"):
        import_astribot(src, src, progress=False)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    src, out = tmp_path / "raw", tmp_path / "episodes"
    src.mkdir()
    make_raw(src / "a.hdf5")
    (src / "b.h5").write_bytes(b"garbage")
    args = ["import", "astribot", "--src", str(src), "--out", str(out), "--no-progress", "task=bowling"]
    assert dspv2_main(args) == 1
    err = capsys.readouterr().err
    assert "1 converted" in err and "b.h5" in err
    assert read_episode(out / "a.hdf5", load_images=False).task == "bowling"
    (src / "b.h5").unlink()
    assert dspv2_main(args) == 0 and "1 skipped" in capsys.readouterr().out
    assert (
        dspv2_main(args[:6] + ["--config", str(REPO / "configs/import/astribot_s1.yaml"), "--print-config"])
        == 0
    )
    assert "748.029" in capsys.readouterr().out
    assert dspv2_main(args[:6] + ["nonsense.key=1"]) == 2


@pytest.mark.slow
def test_parallel_workers(tmp_path: Path) -> None:
    src, out = tmp_path / "raw", tmp_path / "episodes"
    src.mkdir()
    for i in range(3):
        make_raw(src / f"ep_{i}.hdf5", seed=i)
    (src / "ep_9.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n broken")
    report = import_astribot(src, out, workers=2, progress=False)
    assert len(report.converted) == 3 and [p.name for p, _ in report.failed] == ["ep_9.hdf5"]
    serial = load_astribot_episode(src / "ep_1.hdf5")
    assert np.array_equal(read_episode(out / "ep_1.hdf5").state, serial.state)
