"""Point-cloud augmentation: one planar rigid motion moves the cloud and every pose label alike."""

from __future__ import annotations

import numpy as np
import pytest

from dspv2 import geometry
from dspv2.configs import ConfigError
from dspv2.constants import ACTION, OBS_STATE, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.data.dataset import DatasetConfig, PointCloudAugmentationConfig, build_datasets
from dspv2.data.episode import write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.pointcloud import PointCloudConfig
from tests_helpers import tiny_dspv2_config

IMG = (28, 28)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("pcaug")
    for i in range(2):
        write_episode(root / "episodes" / f"episode_{i:06d}.hdf5", make_synthetic_episode(10, IMG, seed=i))
    preprocess(
        PreprocessConfig(
            episodes=str(root / "episodes"),
            out=str(root / "cache"),
            image_size=IMG,
            pointcloud=PointCloudConfig(voxel_size=0.02),
            progress=False,
        )
    )
    return str(root / "cache")


def _datasets(cache, enabled, translation=0.05, yaw_degrees=10.0, poses=None):
    aug = PointCloudAugmentationConfig(
        enabled=enabled, translation=translation, yaw_degrees=yaw_degrees, poses=poses
    )
    data = DatasetConfig(cache_dir=cache, val_fraction=0.0, pointcloud_augmentation=aug)
    train, _, _ = build_datasets(data, tiny_dspv2_config(), seed=0)
    return train


def _pose_matrix(vec, emb, name):
    return geometry.pose_to_matrix(np.asarray(vec, np.float64)[emb.slice(name)])


def test_cloud_and_pose_labels_move_together(cache):
    plain, moved = _datasets(cache, False), _datasets(cache, True)
    emb = plain.embodiment
    poses = [c.name for c in emb.components if c.kind == "pose"]
    others = [c.name for c in emb.components if c.kind != "pose"]
    seen_motion = False
    for index in (0, 3, 7):
        a, b = plain[(index, 1)], moved[(index, 1)]
        state_a, state_b = np.atleast_2d(a[OBS_STATE])[-1], np.atleast_2d(b[OBS_STATE])[-1]
        # the motion, recovered from the left hand's state: planar (about the base z axis)
        T = _pose_matrix(state_b, emb, "left_arm") @ geometry.invert_transform(
            _pose_matrix(state_a, emb, "left_arm")
        )
        dx, dy, yaw = T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])
        np.testing.assert_allclose(T[2, :], [0, 0, 1, 0], atol=1e-5)
        assert abs(dx) <= 0.05 + 1e-5 and abs(dy) <= 0.05 + 1e-5 and abs(np.degrees(yaw)) <= 10 + 1e-3
        seen_motion |= abs(dx) + abs(dy) > 1e-3
        for name in poses:  # every pose of state and action moved by the same T
            for va, vb in ((state_a, state_b), (a[ACTION][5], b[ACTION][5])):
                np.testing.assert_allclose(
                    _pose_matrix(vb, emb, name), T @ _pose_matrix(va, emb, name), atol=2e-5, err_msg=name
                )
        for name in others:  # chassis deltas and grippers are not poses in the base frame
            s = emb.slice(name)
            np.testing.assert_allclose(b[ACTION][:, s], a[ACTION][:, s], atol=1e-6, err_msg=name)
        # every voxel kept is an original voxel moved by T, and its cell is where its mean now lies
        xyz_a = np.asarray(a[OBS_VOXEL_FEATS], np.float64)[:, :3]
        xyz_b = np.asarray(b[OBS_VOXEL_FEATS], np.float64)[:, :3]
        assert 0 < len(xyz_b) <= len(xyz_a)
        moved_a = geometry.transform_points(T, xyz_a)
        nearest = np.min(np.linalg.norm(xyz_b[:, None] - moved_a[None], axis=-1), axis=1)
        assert nearest.max() < 1e-4
        np.testing.assert_array_equal(np.asarray(b[OBS_VOXEL_COORDS]), np.floor(xyz_b / 0.02))
    assert seen_motion


def test_validation_and_evaluation_samples_are_never_moved(cache):
    aug = PointCloudAugmentationConfig(enabled=True)
    data = DatasetConfig(cache_dir=cache, val_fraction=0.5, pointcloud_augmentation=aug)
    _, val, _ = build_datasets(data, tiny_dspv2_config(), seed=0)
    data_off = DatasetConfig(cache_dir=cache, val_fraction=0.5)
    _, val_off, _ = build_datasets(data_off, tiny_dspv2_config(), seed=0)
    a, b = val[(0, 1)], val_off[(0, 1)]
    np.testing.assert_array_equal(a[OBS_STATE], b[OBS_STATE])
    np.testing.assert_array_equal(a[OBS_VOXEL_FEATS], b[OBS_VOXEL_FEATS])
    with pytest.raises(ValueError, match=">= 0"):
        PointCloudAugmentationConfig(translation=-0.1)


def test_only_the_named_poses_move(cache):
    """``poses=[left_arm, right_arm]``: the hands follow the scene, torso and head stay on the base."""
    plain, moved = _datasets(cache, False), _datasets(cache, True, poses=["left_arm", "right_arm"])
    emb = plain.embodiment
    a, b = plain[(3, 1)], moved[(3, 1)]
    for name in ("torso", "head"):
        s = emb.slice(name)
        np.testing.assert_allclose(b[ACTION][:, s], a[ACTION][:, s], atol=1e-6, err_msg=name)
    for name in ("left_arm", "right_arm"):
        s = emb.slice(name)
        assert np.abs(b[ACTION][:, s][:, :3] - a[ACTION][:, s][:, :3]).max() > 1e-3, name
    with pytest.raises(ConfigError, match="pointcloud_augmentation.poses.*left_gripper"):
        _datasets(cache, True, poses=["left_arm", "left_gripper"])
