"""``action_positions='relative'``: pose positions are learned relative to the current state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dspv2.constants import ACTION, ACTION_IS_PAD, OBS_POINTS, OBS_STATE
from dspv2.data.dataset import DatasetConfig, build_datasets
from dspv2.data.episode import write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.normalization import compute_stats
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import make_policy
from tests_helpers import robot_range_stats, tiny_dp3_config, tiny_dspv2_config

IMG = (28, 28)


def _robot_vectors(emb, shape, seed):
    """Plausible robot vectors: unit quaternions, positions around half a metre."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.5, 0.5, (*shape, emb.dim))
    for c in emb.components:
        if c.kind == "pose":
            s = emb.slice(c.name)
            q = rng.normal(size=(*shape, 4))
            v[..., s.start + 3 : s.stop] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return torch.as_tensor(v)


def test_config_rejects_an_unknown_mode():
    with pytest.raises(ValueError, match="action_positions"):
        tiny_dspv2_config(action_positions="delta")


def test_targets_round_trip_and_hold_is_the_same_target_everywhere():
    cfg = tiny_dspv2_config(action_positions="relative")
    policy = make_policy(cfg, robot_range_stats(cfg))
    emb = policy.embodiment
    action, state = _robot_vectors(emb, (2, 8), 0), _robot_vectors(emb, (2,), 1)
    target = policy.normalize(ACTION, action, state=state)
    back = policy.unnormalize_actions(target, state).double()
    np.testing.assert_allclose(back.numpy(), emb.standardize(action.numpy()), atol=1e-5)
    # "stay where you are" (every step at the state's pose) is one target whatever the pose is
    arm = emb.slice("left_arm")
    pos = policy.features.slice("left_arm").start
    holds = []
    for seed in (2, 3):
        s = _robot_vectors(emb, (1,), seed)
        hold = s[:, None].repeat(1, 8, 1)
        holds.append(policy.normalize(ACTION, hold, state=s)[..., pos : pos + 3])
    torch.testing.assert_close(holds[0], holds[1])
    assert not torch.allclose(s[0, arm.start : arm.start + 3], _robot_vectors(emb, (1,), 2)[0, arm][:3])
    with pytest.raises(ValueError, match="relative"):
        policy.normalize(ACTION, action)
    with pytest.raises(ValueError, match="relative"):
        policy.unnormalize_actions(target)


def test_training_targets_are_relative_to_the_current_frame(monkeypatch):
    """forward() hands the network the chunk minus the state's positions, normalized."""
    cfg = tiny_dp3_config(action_positions="relative")  # To = 2: the newest frame is the reference
    policy = make_policy(cfg, robot_range_stats(cfg))
    emb, feats = policy.embodiment, policy.features
    to, (_, horizon) = cfg.n_obs_steps, cfg.action_window
    state = _robot_vectors(emb, (2, to), 4).float()
    action = _robot_vectors(emb, (2, horizon), 5).float()
    seen = {}

    def capture(batch):
        seen.update(batch)
        return torch.zeros((), requires_grad=True), {}

    monkeypatch.setattr(policy, "compute_loss", capture)
    batch = {
        OBS_STATE: state,
        OBS_POINTS: torch.rand(2, to, cfg.observation.num_points, cfg.observation.point_channels),
        ACTION: action,
        ACTION_IS_PAD: torch.zeros(2, horizon, dtype=torch.bool),
    }
    policy(batch)
    want = feats.encode(action.double())
    current = feats.encode(state[:, -1].double())
    idx = feats.position_indices()
    want[..., idx] -= current[:, None, idx]
    expected = policy.normalizers[ACTION].normalize(want.float())
    torch.testing.assert_close(seen[ACTION], expected)


def test_a_predicted_chunk_moves_with_the_current_state_only(monkeypatch):
    for mode, shift in (("relative", 0.05), ("absolute", 0.0)):
        cfg = tiny_dp3_config(action_positions=mode)
        policy = make_policy(cfg, robot_range_stats(cfg))
        emb = policy.embodiment
        zeros = torch.zeros(2, cfg.chunk_size, policy.features.dim)
        monkeypatch.setattr(policy, "generate_actions", lambda obs, z=zeros: z)
        to = cfg.n_obs_steps
        obs = {
            OBS_STATE: _robot_vectors(emb, (2, to), 6).float(),
            OBS_POINTS: torch.rand(2, to, cfg.observation.num_points, cfg.observation.point_channels),
        }
        x = emb.slice("left_arm").start
        before = policy.predict_action_chunk(obs)
        older = {**obs, OBS_STATE: obs[OBS_STATE].clone()}
        older[OBS_STATE][:, 0, x] += 0.05  # an older frame of the history: not the reference
        torch.testing.assert_close(policy.predict_action_chunk(older), before)
        moved = {**obs, OBS_STATE: obs[OBS_STATE].clone()}
        moved[OBS_STATE][:, -1, x] += 0.05
        after = policy.predict_action_chunk(moved)
        torch.testing.assert_close(after[..., x] - before[..., x], torch.full_like(before[..., x], shift))
        g = emb.slice("left_gripper").start
        torch.testing.assert_close(after[..., g], before[..., g])


def test_statistics_describe_the_relative_targets(tmp_path):
    episodes = tmp_path / "episodes"
    eps = [make_synthetic_episode(10, IMG, seed=i) for i in range(3)]
    for i, ep in enumerate(eps):
        write_episode(episodes / f"episode_{i:06d}.hdf5", ep)
    pc = PointCloudConfig(voxel_size=0.02)
    preprocess(
        PreprocessConfig(
            episodes=str(episodes), out=str(tmp_path / "cache"), image_size=IMG, pointcloud=pc, progress=False
        )
    )
    data = DatasetConfig(cache_dir=str(tmp_path / "cache"), val_fraction=0.0, stats_range_floor=1e-6)
    cfg = tiny_dspv2_config(action_positions="relative")
    _, _, rel_stats = build_datasets(data, cfg, seed=0)
    _, _, abs_stats = build_datasets(data, tiny_dspv2_config(), seed=0)
    # by hand: every (frame, step) pair, the step clipped at the episode's end, minus the frame's state
    arm = cfg.embodiment.slice("left_arm")
    offsets = [
        ep.action[min(t + k, len(ep.action) - 1), arm.start] - ep.state[t, arm.start]
        for ep in eps
        for t in range(len(ep.state))
        for k in range(cfg.chunk_size)
    ]
    want = compute_stats(np.array(offsets)[:, None], low_q=5.0, high_q=95.0, range_floor=1e-6)
    i = cfg.features.slice("left_arm").start
    got = rel_stats.features[ACTION]
    np.testing.assert_allclose([got.low[i], got.high[i]], [want.low[0], want.high[0]], rtol=1e-6)
    # a gripper is not moved: its statistics are those of the same chunks' absolute openings
    grip = cfg.embodiment.slice("left_gripper").start
    openings = [
        ep.action[min(t + k, len(ep.action) - 1), grip] for ep in eps for t in range(10) for k in range(8)
    ]
    want_g = compute_stats(np.array(openings)[:, None], low_q=5.0, high_q=95.0, range_floor=1e-6)
    g = cfg.features.slice("left_gripper").start
    np.testing.assert_allclose([got.low[g], got.high[g]], [want_g.low[0], want_g.high[0]], rtol=1e-6)
    assert not np.isclose(got.low[i], abs_stats.features[ACTION].low[i])
