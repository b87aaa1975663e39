"""The episode file format: round trips, validation messages, atomic writes, lazy reading."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from dspv2.data.episode import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CameraData,
    Episode,
    EpisodeError,
    EpisodeReader,
    episode_filename,
    list_episodes,
    next_episode_path,
    read_episode,
    write_episode,
)
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.embodiment import Component, Embodiment


@pytest.fixture
def ep() -> Episode:
    return make_synthetic_episode(num_frames=8, image_size=(12, 16))


@pytest.fixture
def written(tmp_path: Path, ep: Episode) -> Path:
    return write_episode(tmp_path / "episode_000000.hdf5", ep)


def assert_same_episode(a: Episode, b: Episode) -> None:
    for key in ("embodiment", "fps", "task", "variant", "success", "seed", "source", "metadata"):
        assert getattr(a, key) == getattr(b, key), key
    for key in ("state", "action", "chassis_world"):
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and np.array_equal(x, y), key
    assert list(a.cameras) == list(b.cameras)
    for name in a.cameras:
        ca, cb = a.cameras[name], b.cameras[name]
        assert ca.extrinsics_known == cb.extrinsics_known
        for key in ("rgb", "depth", "intrinsics", "T_base_cam"):
            x, y = getattr(ca, key), getattr(cb, key)
            if x is None:
                assert y is None, (name, key)
                continue
            assert x.dtype == y.dtype and np.array_equal(x, y), (name, key)
    assert sorted(a.extras) == sorted(b.extras)
    for key in a.extras:
        assert a.extras[key].dtype == b.extras[key].dtype and np.array_equal(a.extras[key], b.extras[key])


# ------------------------------------------------------------------------------ round trip


def test_round_trip_every_field_bit_exact(tmp_path: Path, ep: Episode) -> None:
    path = write_episode(tmp_path / "episode_000000.hdf5", ep)
    assert path.exists() and os.listdir(tmp_path) == [path.name]  # no temporary left behind
    back = read_episode(path)
    assert_same_episode(ep, back)
    assert back.cameras["torso"].extrinsics_known is False and back.cameras["left_wrist"].depth is None
    with h5py.File(path) as f:
        assert f.attrs["format"] == FORMAT_NAME and f.attrs["version"] == FORMAT_VERSION
        assert f["cameras/head/rgb"].chunks == (1, 12, 16, 3)  # one frame per chunk
        assert f["cameras/head/rgb"].compression == "gzip"


@pytest.mark.parametrize("compression", ["lzf", "none"])
def test_round_trip_other_compressions_and_no_seed(tmp_path: Path, ep: Episode, compression: str) -> None:
    ep.seed = None
    path = write_episode(tmp_path / "e.hdf5", ep, compression=compression)
    back = read_episode(path)
    assert back.seed is None
    assert_same_episode(ep, back)


def test_read_subset_and_without_images(written: Path, ep: Episode) -> None:
    sub = read_episode(written, cameras=["head"])
    assert list(sub.cameras) == ["head"] and np.array_equal(
        sub.cameras["head"].depth, ep.cameras["head"].depth
    )
    light = read_episode(written, load_images=False)
    assert light.cameras["head"].rgb is None and light.cameras["head"].depth is None
    assert np.array_equal(light.cameras["head"].T_base_cam, ep.cameras["head"].T_base_cam)
    light.validate(require_images=False)
    with pytest.raises(EpisodeError, match="/cameras/head/rgb is missing"):
        light.validate()


def test_reader_random_access(written: Path, ep: Episode) -> None:
    with EpisodeReader(written) as r:
        assert len(r) == 8 and r.camera_names == ["head", "left_wrist", "right_wrist", "torso"]
        assert np.array_equal(r.rgb("head", 5), ep.cameras["head"].rgb[5])
        assert np.array_equal(r.rgb("torso", [6, 1, 6]), ep.cameras["torso"].rgb[[6, 1, 6]])
        assert np.array_equal(r.depth("head", slice(2, 4)), ep.cameras["head"].depth[2:4])
        assert r.has_depth("head") and not r.has_depth("torso")
        assert r.image_size("head") == (12, 16)
        assert np.array_equal(r.intrinsics("head"), ep.cameras["head"].intrinsics)
        assert np.array_equal(r.extra("stage"), ep.extras["stage"])
        assert r.extrinsics_known("head") and not r.extrinsics_known("torso")
        with pytest.raises(IndexError):
            r.rgb("head", 8)
        with pytest.raises(KeyError, match="no camera 'nope'"):
            r.rgb("nope", 0)
    with pytest.raises(ValueError, match="closed"):
        r.rgb("head", 0)


def test_custom_embodiment_not_a_preset(tmp_path: Path) -> None:
    emb = Embodiment("arm5", (Component("arm", "pose"), Component("grip", "scalar", 0.0, 1.0)))
    state = np.tile([0, 0, 0, 0, 0, 0, 1, 0.5], (3, 1)).astype(np.float64)
    ep = Episode("arm5", 15.0, state, state.copy(), np.zeros((3, 3)))
    write_episode(tmp_path / "a.hdf5", ep, embodiment=emb)  # layout checks against the given spec
    assert read_episode(tmp_path / "a.hdf5").embodiment == "arm5"  # unknown preset: generic checks only
    bad = Episode("arm5", 15.0, state * 2, state.copy(), np.zeros((3, 3)))
    with pytest.raises(EpisodeError, match="quaternion"):
        bad.validate(emb)


# ------------------------------------------------------------------------------ validation


def _expect(ep: Episode, *fragments: str) -> None:
    with pytest.raises(EpisodeError) as info:
        ep.validate()
    for frag in fragments:
        assert frag in str(info.value), (frag, str(info.value))


def test_validation_names_field_expected_and_actual(ep: Episode) -> None:
    ep.state = ep.state[:, :32].copy()
    _expect(ep, "/state", "(8, 32)", "(N, 33)")


def test_validation_nan_in_state(ep: Episode) -> None:
    ep.state[3, 12] = np.nan
    _expect(ep, "/state", "non-finite", "(3, 12)")


def test_validation_wrong_dtype(ep: Episode) -> None:
    ep.action = ep.action.astype(np.float32)
    _expect(ep, "/action", "float32", "float64")


def test_validation_unnormalized_quaternion(ep: Episode) -> None:
    ep.action[2, 13:17] *= 1.2  # left_arm quaternion
    _expect(ep, "/action[:, 13:17]", "left_arm", "not unit-norm", "frame 2")


def test_either_quaternion_sign_is_a_valid_episode(ep: Episode, tmp_path) -> None:
    ep.state[4, 6:10] *= -1  # torso quaternion, w < 0: the same rotation, as a real recorder may write it
    ep.validate()
    back = read_episode(write_episode(tmp_path / "episode_000000.hdf5", ep))
    np.testing.assert_array_equal(back.state, ep.state)  # stored as recorded, nothing flipped


def test_validation_gripper_scale(ep: Episode) -> None:
    ep.state[:, 17] = 50.0  # 0-100 raw scale leaked through
    _expect(ep, "/state[:, 17]", "left_gripper", "outside [0.0, 1.0]")


def test_validation_unwrapped_chassis_yaw(ep: Episode) -> None:
    ep.state[1, 2] = 2 * np.pi - 0.1
    _expect(ep, "/state[:, 2]", "chassis", "(-pi, pi]")


def test_validation_frame_count_mismatch(ep: Episode) -> None:
    ep.cameras["head"].depth = ep.cameras["head"].depth[:7]
    _expect(ep, "/cameras/head/depth has 7 frames, /state has 8")


def test_validation_depth_not_registered(ep: Episode) -> None:
    ep.cameras["head"].depth = ep.cameras["head"].depth[:, :6]
    _expect(ep, "/cameras/head/depth", "registered")


def test_validation_rgb_shape_and_transform(ep: Episode) -> None:
    good = ep.cameras["left_wrist"].rgb
    ep.cameras["left_wrist"].rgb = good[..., 0]
    _expect(ep, "/cameras/left_wrist/rgb", "(N, N, N, 3)")
    ep.cameras["left_wrist"].rgb = good
    ep.cameras["left_wrist"].T_base_cam[5, :3, :3] *= 2
    _expect(ep, "/cameras/left_wrist/T_base_cam", "frame 5", "orthonormal")


def test_validation_attrs(ep: Episode) -> None:
    ep.fps = 0.0
    _expect(ep, "/attrs/fps")
    ep.fps = 10.0
    ep.seed = -3
    _expect(ep, "/attrs/seed")
    ep.seed = 1
    with pytest.raises(EpisodeError, match="expected 'r1'"):
        ep.validate("r1")


def test_write_refuses_invalid_episode_and_leaves_nothing(tmp_path: Path, ep: Episode) -> None:
    ep.state[0, 0] = np.inf
    with pytest.raises(EpisodeError, match="/state"):
        write_episode(tmp_path / "bad.hdf5", ep)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------ files on disk


def test_truncated_file_raises_naming_the_file(tmp_path: Path, written: Path) -> None:
    data = written.read_bytes()
    for frac in (0.05, 0.5, 0.9, 0.999):
        cut = tmp_path / f"cut_{frac}.hdf5"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(EpisodeError) as info:
            read_episode(cut)
        assert cut.name in str(info.value)


def test_not_hdf5_and_empty_file(tmp_path: Path) -> None:
    (tmp_path / "junk.hdf5").write_text("not an hdf5 file")
    (tmp_path / "empty.hdf5").write_bytes(b"")
    for name in ("junk.hdf5", "empty.hdf5"):
        with pytest.raises(EpisodeError, match=name):
            EpisodeReader(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        EpisodeReader(tmp_path / "missing.hdf5")


def _edit(path: Path, fn) -> None:
    with h5py.File(path, "a") as f:
        fn(f)


def test_file_missing_dataset(written: Path) -> None:
    _edit(written, lambda f: f.__delitem__("action"))
    with pytest.raises(EpisodeError, match=r"episode_000000.hdf5: /action is missing") as info:
        read_episode(written)
    assert info.value.field == "/action" and info.value.path == written


def test_file_wrong_format_attr(written: Path) -> None:
    _edit(written, lambda f: f.attrs.__setitem__("format", "robomimic"))
    with pytest.raises(EpisodeError, match="/attrs/format is 'robomimic'"):
        read_episode(written)


def test_file_newer_version(written: Path) -> None:
    _edit(written, lambda f: f.attrs.__setitem__("version", FORMAT_VERSION + 1))
    with pytest.raises(EpisodeError, match="newer dspv2"):
        EpisodeReader(written)


def test_file_frame_count_mismatch_names_file_and_field(written: Path) -> None:
    def cut_depth(f: h5py.File) -> None:
        d = f["cameras/head/depth"][:7]
        del f["cameras/head/depth"]
        f["cameras/head/depth"] = d

    _edit(written, cut_depth)
    with pytest.raises(EpisodeError) as info:
        EpisodeReader(written)
    assert str(info.value) == "episode_000000.hdf5: /cameras/head/depth has 7 frames, /state has 8"


def test_file_quaternion_checked_on_open(written: Path) -> None:
    def spoil(f: h5py.File) -> None:
        f["state"][1, 30:33] = 0.9

    _edit(written, spoil)
    with pytest.raises(EpisodeError, match=r"episode_000000.hdf5: /state\[:, 29:33\] \(head quaternion\)"):
        EpisodeReader(written)


def test_raw_astribot_file_gets_a_hint(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "raw.hdf5", "w") as f:
        f.create_dataset("poses_dict/astribot_head", data=np.zeros((2, 7)))
    with pytest.raises(EpisodeError, match="dspv2 import astribot"):
        EpisodeReader(tmp_path / "raw.hdf5")


def test_never_overwrites_without_permission(tmp_path: Path, ep: Episode, written: Path) -> None:
    before = written.read_bytes()
    other = make_synthetic_episode(num_frames=5, seed=3)
    with pytest.raises(FileExistsError, match=str(written)):
        write_episode(written, other)
    assert written.read_bytes() == before
    write_episode(written, other, overwrite=True)
    assert read_episode(written).num_frames == 5
    assert os.listdir(tmp_path) == [written.name]


class _ExplodingFrames:
    """A lazy source that fails mid-episode (e.g. a decoder hitting a corrupt frame)."""

    def __init__(self, frames: np.ndarray, fail_at: int):
        self._frames, self._fail_at = frames, fail_at
        self.shape, self.dtype = frames.shape, frames.dtype

    def __getitem__(self, index):
        if isinstance(index, slice) and index.stop > self._fail_at:
            raise RuntimeError("decoder exploded")
        return self._frames[index]


def test_failing_write_leaves_no_partial_file(tmp_path: Path, ep: Episode) -> None:
    ep.cameras["torso"].rgb = _ExplodingFrames(ep.cameras["torso"].rgb, fail_at=3)
    with pytest.raises(RuntimeError, match="decoder exploded"):
        write_episode(tmp_path / "e.hdf5", ep)
    assert os.listdir(tmp_path) == []


def test_failing_overwrite_keeps_the_original(tmp_path: Path, ep: Episode, written: Path) -> None:
    before = written.read_bytes()
    ep.cameras["torso"].rgb = _ExplodingFrames(ep.cameras["torso"].rgb, fail_at=3)
    with pytest.raises(RuntimeError):
        write_episode(written, ep, overwrite=True)
    assert written.read_bytes() == before and os.listdir(tmp_path) == [written.name]


def test_lazy_source_with_wrong_frames_is_caught(tmp_path: Path, ep: Episode) -> None:
    class Liar(_ExplodingFrames):
        def __getitem__(self, index):
            return self._frames[index][:, :5]

    ep.cameras["torso"].rgb = Liar(ep.cameras["torso"].rgb, 99)
    with pytest.raises(EpisodeError, match="/cameras/torso/rgb source returned"):
        write_episode(tmp_path / "e.hdf5", ep)
    assert os.listdir(tmp_path) == []


def test_listing_and_naming(tmp_path: Path, ep: Episode) -> None:
    assert next_episode_path(tmp_path) == tmp_path / "episode_000000.hdf5"
    for seed in (12, 3):
        write_episode(tmp_path / episode_filename(seed), ep)
    (tmp_path / ".episode_000099.hdf5.abc.tmp").write_bytes(b"")  # a writer's temporary
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in list_episodes(tmp_path)] == ["episode_000003.hdf5", "episode_000012.hdf5"]
    assert next_episode_path(tmp_path).name == "episode_000013.hdf5"
    with pytest.raises(ValueError):
        episode_filename(-1)
    with pytest.raises(ValueError, match=".hdf5"):
        write_episode(tmp_path / "e.h5", ep)


def test_camera_data_intrinsics_unknown_flag(ep: Episode) -> None:
    cam = ep.cameras["left_wrist"]
    assert cam.intrinsics_known
    cam.intrinsics = np.zeros(4)
    assert not cam.intrinsics_known
    ep.validate()  # all-zero = unknown is allowed
    cam.intrinsics = np.array([0.0, 10.0, 1.0, 1.0])
    _expect(ep, "/cameras/left_wrist/intrinsics")
    assert isinstance(cam, CameraData)
