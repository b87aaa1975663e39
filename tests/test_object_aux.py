"""The auxiliary object-pose target: episode extras -> cache -> dataset -> the DSPv2 loss."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dspv2.configs import ConfigError
from dspv2.constants import OBS_OBJECT_POSES
from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples
from dspv2.data.episode import write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.models.object_head import ObjectPoseConfig, object_pose_features
from dspv2.models.readout import ReadoutConfig
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.dspv2 import DSPv2Policy
from tests_helpers import tiny_dspv2_config

IMG = (28, 28)
FRAMES = 10


def _box_poses(seed: int) -> np.ndarray:
    """A box drifting ahead of the base, turning about z: (FRAMES, 7) xyz + quaternion xyzw."""
    t = np.arange(FRAMES)
    yaw = 0.3 * seed + 0.1 * t
    xyz = np.stack([1.0 + 0.05 * t + 0.1 * seed, 0.2 - 0.02 * t, np.full(FRAMES, 0.6)], -1)
    quat = np.stack([np.zeros(FRAMES), np.zeros(FRAMES), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    return np.concatenate([xyz, quat], -1)


def _cache(tmp_path: Path, object_poses: bool = True, bad_shape: bool = False) -> tuple[Path, dict]:
    eps = tmp_path / "episodes"
    for i in range(3):
        ep = make_synthetic_episode(FRAMES, (16, 16), seed=i)
        if object_poses:
            pose = _box_poses(i)
            ep.extras["object_pose_box"] = pose[:, :6] if bad_shape else pose
        write_episode(eps / f"episode_{i:06d}.hdf5", ep)
    cfg = PreprocessConfig(
        episodes=str(eps),
        out=str(tmp_path / "cache"),
        image_size=IMG,
        pointcloud=PointCloudConfig(voxel_size=0.02),
        workers=1,
        progress=False,
    )
    return tmp_path / "cache", preprocess(cfg)


def _aux_config(names=("box",), weight=1.0, **kw):
    return tiny_dspv2_config(
        image=IMG[0], object_aux=ObjectPoseConfig(names=names, weight=weight, yaw_symmetry=2), **kw
    )


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="weight must be >= 0"):
        ObjectPoseConfig(names=("box",), weight=-1.0)
    with pytest.raises(ValueError, match="needs object_aux.names"):
        ObjectPoseConfig(weight=1.0)
    with pytest.raises(ValueError, match="yaw_symmetry"):
        ObjectPoseConfig(names=("box",), weight=1.0, yaw_symmetry=0)
    with pytest.raises(ValueError, match="duplicates"):
        ObjectPoseConfig(names=("box", "box"), weight=1.0)
    with pytest.raises(ValueError, match=r"visible_only \['mat'\] are not in"):
        ObjectPoseConfig(names=("box",), weight=1.0, visible_only=("mat",))
    with pytest.raises(ValueError, match=r"detached \['mat'\] are not in"):
        ObjectPoseConfig(names=("box",), weight=1.0, detached=("mat",))
    with pytest.raises(ValueError, match="visible_radius must be > 0"):
        ObjectPoseConfig(names=("box",), weight=1.0, visible_radius=0.0)
    with pytest.raises(ValueError, match="visible_min_voxels must be >= 1"):
        ObjectPoseConfig(names=("box",), weight=1.0, visible_min_voxels=0)
    assert not ObjectPoseConfig().enabled and tiny_dspv2_config().training_targets == ()
    assert _aux_config().training_targets == (OBS_OBJECT_POSES,)


def test_pose_features_read_the_yaw_modulo_the_symmetry():
    def pose(yaw):
        return torch.tensor([0.5, -0.25, 1.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])

    f = object_pose_features(pose(0.4), yaw_symmetry=1, position_scale=0.5)
    torch.testing.assert_close(f, torch.tensor([1.0, -0.5, 2.0, math.cos(0.4), math.sin(0.4)]))
    # a basket turned by half a turn looks the same: symmetry 2 gives it the same target
    a = object_pose_features(pose(0.4), yaw_symmetry=2, position_scale=0.5)
    b = object_pose_features(pose(0.4 + math.pi), yaw_symmetry=2, position_scale=0.5)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert not torch.allclose(a, object_pose_features(pose(0.4 + math.pi / 2), 2, 0.5), atol=0.1)
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        object_pose_features(torch.zeros(2, 6), 1, 0.5)


def test_dataset_gives_the_observed_frames_object_pose(tmp_path):
    cache, _ = _cache(tmp_path)
    train, _, _ = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), _aux_config(), seed=0)
    for index in (0, 7, 23):
        name, t = train.episode_of(index)
        want = _box_poses(int(name.split("_")[-1]))[t]
        np.testing.assert_allclose(train[index][OBS_OBJECT_POSES], want[None], atol=1e-6)
    # the policy without the auxiliary loss does not get the key
    plain, _, _ = build_datasets(
        DatasetConfig(cache_dir=str(cache), val_fraction=0.0), tiny_dspv2_config(IMG[0]), 0
    )
    assert OBS_OBJECT_POSES not in plain[0]


def test_a_cache_without_the_objects_is_refused_by_name(tmp_path):
    cache, _ = _cache(tmp_path)
    with pytest.raises(ConfigError, match=r"poses of \['cup'\].*has \['box'\]"):
        build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), _aux_config(("cup",)), 0)
    bare, _ = _cache(tmp_path / "bare", object_poses=False)
    with pytest.raises(ConfigError, match="object_aux.weight=0"):
        build_datasets(DatasetConfig(cache_dir=str(bare), val_fraction=0.0), _aux_config(), 0)


def test_a_malformed_object_pose_names_the_field(tmp_path):
    _, meta = _cache(tmp_path, bad_shape=True)
    assert not meta["episodes"] and len(meta["errors"]) == 3
    assert all("/extras/object_pose_box" in e and "(10, 7)" in e for e in meta["errors"].values())


def test_the_auxiliary_loss_is_added_and_learns(tmp_path, single_thread):
    cache, _ = _cache(tmp_path)
    cfg = _aux_config()
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), cfg, seed=0)
    policy = DSPv2Policy(cfg, stats)
    batch = collate_samples([train[i] for i in range(0, 30, 3)])
    _, metrics = policy(batch)
    assert {"object_loss", "object_error_cm"} <= set(metrics)
    first, first_cm = metrics["object_loss"], metrics["object_error_cm"]
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(60):
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert metrics["object_loss"] < 0.2 * first, (first, metrics["object_loss"])
    # the scene tokens are what it learns from: the gradient reaches the sparse encoder
    policy.zero_grad()
    state = policy.policy_state(policy.normalize("state", batch["state"]))
    objects = policy.model.condition(batch, state)[2]
    policy.model.object_head.loss(objects, batch[OBS_OBJECT_POSES])[0].backward()
    grads = [p.grad for p in policy.model.sparse_encoder.parameters() if p.grad is not None]
    assert grads and max(float(g.abs().max()) for g in grads) > 0
    no_target = {k: v for k, v in batch.items() if k != OBS_OBJECT_POSES}
    with pytest.raises(KeyError, match="object_aux is on"):
        policy(no_target)
    # the head is training-only: inference does not need the poses
    policy.eval()
    first_voxels = no_target["voxel_coords"][:, 0] == 0
    obs = {
        "state": no_target["state"][:1],
        "images": no_target["images"][:1],
        "voxel_coords": no_target["voxel_coords"][first_voxels],
        "voxel_feats": no_target["voxel_feats"][first_voxels],
    }
    assert policy.predict_action_chunk(obs).shape == (1, cfg.chunk_size, policy.embodiment.dim)
    # its estimates (in metres) are what the training loss measured: far nearer the truth than at first
    full = {k: v for k, v in no_target.items() if k != "action"}
    est = policy.predict_object_poses(full)[:, 0]
    err_cm = float((est[:, :3] - batch[OBS_OBJECT_POSES][:, 0, :3]).norm(dim=-1).mean()) * 100
    assert err_cm < 0.5 * first_cm and abs(err_cm - metrics["object_error_cm"]) < 0.3 * err_cm
    with pytest.raises(ValueError, match="no object head"):
        DSPv2Policy(tiny_dspv2_config(IMG[0]), stats).predict_object_poses(obs)


def test_object_tokens_as_condition_tokens_of_the_head(tmp_path, single_thread):
    cache, _ = _cache(tmp_path)
    readout = ReadoutConfig(mode="all_tokens", num_layers=0, num_heads=4)  # padded tokens: a mask
    plain, cond = _aux_config(readout=readout), _aux_config(readout=readout)
    cond.object_aux.as_condition = True
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), plain, seed=0)
    batch = collate_samples([train[i] for i in range(0, 30, 3)])
    a, b = DSPv2Policy(plain, stats), DSPv2Policy(cond, stats)
    state = a.policy_state(a.normalize("state", batch["state"]))
    tokens_a, _, objects = a.model.condition(batch, state)
    tokens_b, mask_b, _ = b.model.condition(batch, state)
    # one object token more, just before the state token, never padding
    assert tokens_b.shape[1] == tokens_a.shape[1] + 1 and objects.shape == (10, 1, tokens_a.shape[2])
    assert mask_b is not None and not mask_b[:, -2:].any()
    loss, metrics = b(batch)
    loss.backward()
    assert "object_loss" in metrics and b.model.object_head.queries.grad.abs().sum() > 0


def test_a_detached_object_trains_its_head_and_not_the_tokens(tmp_path, single_thread):
    """``detached``: the same loss value, and the object's gradient stops at the shared tokens (its
    head still learns); with ``as_condition`` the action loss still reaches the encoder through it."""
    cache, _ = _cache(tmp_path)
    plain, detached = _aux_config(), _aux_config()
    detached.object_aux.detached = ("box",)
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), plain, seed=0)
    batch = collate_samples([train[i] for i in range(0, 30, 3)])
    torch.manual_seed(0)
    a = DSPv2Policy(plain, stats)
    torch.manual_seed(0)
    b = DSPv2Policy(detached, stats)
    torch.manual_seed(1)
    loss_a, metrics_a = a(batch)
    torch.manual_seed(1)
    loss_b, metrics_b = b(batch)
    torch.testing.assert_close(loss_b, loss_a)
    assert metrics_b["object_loss"] == pytest.approx(metrics_a["object_loss"])

    def object_loss_grads(policy):
        policy.zero_grad()
        torch.manual_seed(2)  # the same state dropout in both
        state = policy.policy_state(policy.normalize("state", batch["state"]))
        objects = policy.model.condition(batch, state)[2]
        policy.model.object_head.loss(objects, batch[OBS_OBJECT_POSES])[0].backward()
        encoder = [p.grad for p in policy.model.sparse_encoder.parameters() if p.grad is not None]
        head = policy.model.object_head.queries.grad
        return max((float(g.abs().max()) for g in encoder), default=0.0), head

    enc_a, head_a = object_loss_grads(a)
    enc_b, head_b = object_loss_grads(b)
    assert enc_a > 0 and enc_b == 0.0
    assert head_b is not None and float(head_b.abs().sum()) > 0
    torch.testing.assert_close(head_b, head_a)  # the head itself learns exactly as before
    # as a condition token, the action loss still reaches the object head (and through it the tokens)
    grads = []
    for as_condition in (False, True):
        cfg = _aux_config(weight=1e-6)  # the object loss's own gradient negligible
        cfg.object_aux.as_condition, cfg.object_aux.detached = as_condition, ("box",)
        torch.manual_seed(0)
        c = DSPv2Policy(cfg, stats)
        torch.manual_seed(1)
        c(batch)[0].backward()
        grads.append(c.model.object_head.queries.grad)
    assert float(grads[1].abs().max()) > 100 * float(grads[0].abs().max())


def test_a_position_only_object_has_no_yaw_target():
    """A round mat's yaw in the base frame is only the robot's heading: its yaw terms are not in the
    loss (whatever yaw the pose carries, the loss is the same), the other objects' still are, and the
    estimate's yaw is NaN for it."""
    from dspv2.models.object_head import ObjectPoseHead

    with pytest.raises(ValueError, match=r"position_only \['mat'\] are not in"):
        ObjectPoseConfig(names=("box",), weight=1.0, position_only=("mat",))
    torch.manual_seed(0)
    cfg = ObjectPoseConfig(names=("box", "mat"), weight=1.0, position_only=("mat",))
    head = ObjectPoseHead(16, cfg)
    objects = torch.randn(4, 2, 16)
    poses = torch.as_tensor(np.stack([_box_poses(0)[:4], _box_poses(1)[:4]], 1), dtype=torch.float32)

    def with_yaw(i, yaw):
        p = poses.clone()
        p[:, i, 5], p[:, i, 6] = math.sin(yaw / 2), math.cos(yaw / 2)
        return p

    mat_a, mat_b = head.loss(objects, with_yaw(1, 0.0))[0], head.loss(objects, with_yaw(1, 2.0))[0]
    box_a, box_b = head.loss(objects, with_yaw(0, 0.0))[0], head.loss(objects, with_yaw(0, 2.0))[0]
    torch.testing.assert_close(mat_a, mat_b)
    assert abs(float((box_a - box_b).detach())) > 1e-3
    # each object's loss is the mean over its supervised terms, and the objects' losses add: the
    # mat takes no weight from the box
    pred = head.read(objects)
    target = object_pose_features(poses, 1, cfg.position_scale)
    sq = (pred - target) ** 2
    torch.testing.assert_close(head.loss(objects, poses)[0], sq[:, 0].mean() + sq[:, 1, :3].mean())


def test_init_from_fresh_relearns_the_object_head_for_new_objects(tmp_path, single_thread):
    """Fine-tuning a checkpoint whose object head regressed one object with a head for two: without
    ``fresh`` the head's other shape is refused; with it the rest of the network is the checkpoint's
    (same action features) and the head starts from this run's initialization. A prefix that names
    nothing is refused."""
    from dspv2.training.config import TrainConfig
    from dspv2.training.trainer import load_init_weights

    with pytest.raises(ValueError, match="init_from_fresh .* needs init_from"):
        TrainConfig(init_from_fresh=["model.object_head."])
    cache, _ = _cache(tmp_path)
    one = _aux_config()
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), one, seed=0)
    base = DSPv2Policy(one, stats).eval()
    with torch.no_grad():
        for p in base.parameters():
            p.add_(0.01 * torch.randn_like(p))
    base.save_pretrained(tmp_path / "one")
    two = _aux_config(names=("box", "mat"))
    two.object_aux.position_only = ("mat",)
    policy = DSPv2Policy(two, stats).eval()
    fresh_head = {k: v.clone() for k, v in policy.state_dict().items() if k.startswith("model.object_head.")}
    assert fresh_head
    with pytest.raises(ConfigError, match="other shapes"):
        load_init_weights(policy, tmp_path / "one")
    with pytest.raises(ConfigError, match="names no parameter"):
        load_init_weights(policy, tmp_path / "one", fresh=["model.objcet_head."])
    load_init_weights(policy, tmp_path / "one", fresh=["model.object_head."])
    own = policy.state_dict()
    for k, v in fresh_head.items():
        torch.testing.assert_close(own[k], v)
    batch = collate_samples([train[i] for i in range(0, 30, 10)])
    obs = {k: v for k, v in batch.items() if k not in ("action", OBS_OBJECT_POSES)}
    with torch.no_grad():
        torch.testing.assert_close(policy.predict_action_features(obs), base.predict_action_features(obs))


def test_visible_objects_counts_the_voxels_near_each_object():
    from dspv2.models.object_head import visible_objects

    # frame 0: 3 voxels around (1, 0, 0) and 1 far away; frame 1: 1 voxel near (1, 0, 0)
    xyz = torch.tensor([[1.0, 0.0, 0.0], [1.1, 0.0, 0.0], [0.9, 0.1, 0.0], [3.0, 0.0, 0.0], [1.0, 0.05, 0.0]])
    batch = torch.tensor([0, 0, 0, 0, 1])
    centres = torch.tensor([[[1.0, 0.0, 0.0], [3.0, 0.0, 0.5]], [[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]]])
    got = visible_objects(batch, xyz, centres, radius=0.3, min_voxels=2)
    assert got.tolist() == [[True, False], [False, False]]  # frame 0's far voxel is 0.5 m off in z
    assert visible_objects(batch, xyz, centres, radius=0.6, min_voxels=1).tolist() == [
        [True, True],
        [True, False],
    ]


def test_a_visible_only_object_is_learnt_only_where_the_cloud_shows_it(tmp_path, single_thread):
    """An object out of view has a pose no frame tells: its loss counts only on frames whose input
    cloud has voxels near it; elsewhere its pose can be anything without changing the loss, and the
    other objects are supervised on every frame."""
    cache, _ = _cache(tmp_path)
    cfg = _aux_config(("box", "mat"))
    cfg.object_aux.visible_only = ("mat",)
    cfg.object_aux.visible_radius, cfg.object_aux.visible_min_voxels = 0.2, 3
    torch.manual_seed(0)
    policy = DSPv2Policy(
        cfg, build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), _aux_config(), 0)[2]
    )
    b = 4
    # every frame: a 4 x 4 x 4 block of 2 cm voxels around (0.5, 0.5, 0.5) and 20 scattered ones
    block = torch.stack(torch.meshgrid(*[torch.arange(23, 27)] * 3, indexing="ij"), -1).reshape(-1, 3)
    frames = [torch.cat([block, torch.randint(0, 50, (20, 3))]) for _ in range(b)]
    coords = torch.cat([torch.cat([torch.full((len(v), 1), i), v], 1) for i, v in enumerate(frames)]).int()
    feats = coords[:, 1:].float() * 0.02  # voxel positions in metres
    mat_seen = torch.tensor([0.5, 0.5, 0.5])  # the block is on it
    mat_unseen = torch.tensor([-4.0, 2.0, 0.0])  # behind the robot
    poses = torch.zeros(b, 2, 7)
    poses[..., 6] = 1.0
    poses[:, 0, :3] = torch.tensor([0.5, 0.2, 0.4])
    poses[:, 1, :3] = torch.stack([mat_seen, mat_seen, mat_unseen, mat_unseen])
    obs = {"voxel_coords": coords, "voxel_feats": feats}
    supervised = policy.model.supervised_objects(obs, poses)
    assert supervised.tolist() == [[True, True], [True, True], [True, False], [True, False]]
    head = policy.model.object_head
    objects = torch.randn(b, 2, cfg.dim_model)
    loss, metrics = head.loss(objects, poses, supervised)
    assert metrics["object_supervised_frac"] == 0.75
    moved = poses.clone()
    moved[2:, 1, :3] += torch.tensor([1.0, -3.0, 0.5])  # where the unseen mat is does not matter
    torch.testing.assert_close(head.loss(objects, moved, supervised)[0], loss)
    moved_seen = poses.clone()
    moved_seen[:2, 1, :3] += 0.5
    moved_box = poses.clone()
    moved_box[2:, 0, :3] += 0.5
    for other in (moved_seen, moved_box):
        assert abs(float(head.loss(objects, other, supervised)[0] - loss)) > 1e-3
    # the mean over the supervised frames is over all frames: two unsupervised frames weigh zero
    pred, target = head.read(objects), object_pose_features(poses, 2, cfg.object_aux.position_scale)
    sq = (pred - target) ** 2
    torch.testing.assert_close(loss, sq[:, 0].mean() + sq[:2, 1].sum() / (5 * b))
    with pytest.raises(ValueError, match=r"supervised must be \(4, 2\)"):
        head.loss(objects, poses, supervised[:, :1])
    # the training loss applies it: on the cache's frames the reported fraction is the visibility's
    seen_box = _aux_config(("box",))
    seen_box.object_aux.visible_only, seen_box.object_aux.visible_radius = ("box",), 0.5
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), seen_box, 0)
    batch = collate_samples([train[i] for i in range(0, 30, 3)])
    box_policy = DSPv2Policy(seen_box, stats)
    want = box_policy.model.supervised_objects(batch, batch[OBS_OBJECT_POSES]).float().mean()
    assert box_policy(batch)[1]["object_supervised_frac"] == pytest.approx(float(want))
