"""The base's pose since the episode start as a policy input (``observation.odometry``): simulator
observation, training cache, live processor, the networks of every method, serving metadata."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dspv2 import geometry
from dspv2.constants import OBS_ODOMETRY
from dspv2.data.dataset import DatasetConfig, build_datasets, collate_samples
from dspv2.data.episode import write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.observation import ObservationError, ObservationProcessor, ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.base import ODOMETRY_FEATURES, make_policy, odometry_features
from dspv2.policies.dspv2 import DSPv2Policy
from tests_helpers import tiny_dp3_config, tiny_dspv2_config

IMG = 28
FRAMES = 12


def _odometry_config(**kw):
    cfg = tiny_dspv2_config(IMG, **kw)
    cfg.observation.odometry = True
    return cfg


def _cache(tmp_path):
    eps = tmp_path / "episodes"
    for i in range(2):
        write_episode(eps / f"episode_{i:06d}.hdf5", make_synthetic_episode(FRAMES, (16, 16), seed=i))
    preprocess(
        PreprocessConfig(
            episodes=str(eps),
            out=str(tmp_path / "cache"),
            image_size=(IMG, IMG),
            pointcloud=PointCloudConfig(voxel_size=0.02),
            workers=1,
            progress=False,
        )
    )
    return tmp_path / "cache"


def test_the_simulator_reports_the_pose_since_reset_as_the_chassis_deltas_integrate():
    from dspv2.sim.env import make_env

    env = make_env("PickAndPlace", render=False)
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(obs["odometry"], 0.0, atol=1e-12)
    emb = env.embodiment
    chassis = emb.slice(emb.chassis)
    deltas = []
    for _ in range(12):  # drive forward while turning, everything else held
        action = obs["state"].copy()
        action[chassis] = [0.04, 0.0, 0.05]
        obs, *_ = env.step(action)
        deltas.append(obs["state"][chassis])
    integrated = geometry.se2_integrate(np.zeros(3), np.stack(deltas))[-1]
    # two measurements of one motion: the pose since reset, and the per-step deltas of the state
    np.testing.assert_allclose(obs["odometry"], integrated, atol=1e-6)
    assert obs["odometry"][0] > 0.2 and obs["odometry"][2] > 0.3, obs["odometry"]
    assert env.observation_space["odometry"].contains(obs["odometry"])
    obs, _ = env.reset(seed=4)  # a new episode starts a new frame
    np.testing.assert_allclose(obs["odometry"], 0.0, atol=1e-12)
    env.close()


def test_the_dataset_gives_the_pose_in_the_episodes_first_frame(tmp_path):
    cache = _cache(tmp_path)
    train, _, _ = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), _odometry_config(), 0)
    world = make_synthetic_episode(FRAMES, (16, 16), seed=1).chassis_world
    for index in range(len(train)):
        name, t = train.episode_of(index)
        if name.endswith("1"):
            want = geometry.se2_delta(world[0], world[t])
            np.testing.assert_allclose(train[index][OBS_ODOMETRY], want, atol=1e-5)
    assert np.abs(train[len(train) - 1][OBS_ODOMETRY][:2]).max() > 0.3  # the arc drives away
    data = DatasetConfig(cache_dir=str(cache), val_fraction=0.0)
    plain, _, _ = build_datasets(data, tiny_dspv2_config(IMG), 0)
    assert OBS_ODOMETRY not in plain[0]


def test_dspv2_reads_it_and_refuses_a_batch_without_it(tmp_path, single_thread):
    cache = _cache(tmp_path)
    cfg = _odometry_config()
    train, _, stats = build_datasets(DatasetConfig(cache_dir=str(cache), val_fraction=0.0), cfg, 0)
    policy = DSPv2Policy(cfg, stats).eval()
    assert policy.network_state_names[-4:] == list(ODOMETRY_FEATURES)
    assert policy.model.state_encoder.state_dim == len(policy._state_index) + 4
    batch = collate_samples([train[i] for i in (0, 5, 14)])
    loss, _ = policy(batch)
    assert torch.isfinite(loss)
    obs = {k: v for k, v in batch.items() if k not in ("action", "action_is_pad")}
    torch.manual_seed(0)
    a = policy.predict_action_chunk(obs)
    moved = dict(obs, **{OBS_ODOMETRY: obs[OBS_ODOMETRY] + torch.tensor([0.5, -0.3, 1.0])})
    b = policy.predict_action_chunk(moved)
    assert (a - b).abs().max() > 1e-4  # the network's output depends on where the base has got to
    with pytest.raises(KeyError, match="missing \\['odometry'\\]"):
        policy.predict_action_chunk({k: v for k, v in obs.items() if k != OBS_ODOMETRY})
    with pytest.raises(ValueError, match=r"batch\['odometry'\] must be \(3, 3\)"):
        policy.predict_action_chunk(dict(obs, **{OBS_ODOMETRY: obs[OBS_ODOMETRY][:, :2]}))
    bad = obs[OBS_ODOMETRY].clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"batch\['odometry'\] contains NaN"):
        policy.predict_action_chunk(dict(obs, **{OBS_ODOMETRY: bad}))
    # the flag travels with the checkpoint
    policy.save_pretrained(tmp_path / "ckpt")
    again = DSPv2Policy.from_pretrained(tmp_path / "ckpt").eval()
    assert again.config.observation.odometry
    torch.testing.assert_close(again.predict_action_chunk(obs), a)


def test_every_method_widens_its_state_input_by_the_odometry_features():
    plain = make_policy(tiny_dp3_config())
    cfg = tiny_dp3_config()
    cfg.observation.odometry = True
    policy = make_policy(cfg)  # DP3 (To = 2): the same base-class path as DP and WB-VIMA
    assert policy.network_state_names == plain.network_state_names + list(ODOMETRY_FEATURES)
    assert policy.model.state_mlp[0].in_features == plain.model.state_mlp[0].in_features + 4
    b, to = 2, cfg.n_obs_steps
    state = torch.zeros(b, to, policy.features.dim)
    odo = torch.tensor([[0.1, -0.2, 0.3], [0.5, 0.0, -2.0]]).expand(to, b, 3).transpose(0, 1)
    net = policy.network_state(state, {OBS_ODOMETRY: odo})
    assert net.shape == (b, to, len(policy.network_state_names))
    torch.testing.assert_close(net[..., -4:], odometry_features(odo))
    torch.testing.assert_close(net[..., -2], torch.cos(odo[..., 2]))
    with pytest.raises(KeyError):
        policy.network_state(state, {})


def test_the_live_processor_passes_it_and_names_it_when_missing_or_bad():
    spec = ObservationSpec(views=[], pointcloud=None, use_voxels=False, odometry=True)
    proc = ObservationProcessor(spec)
    state = np.zeros(33)
    batch = proc({"state": state, "odometry": np.array([0.4, -1.2, 0.5])})
    assert batch[OBS_ODOMETRY].shape == (1, 3) and batch[OBS_ODOMETRY].dtype == torch.float32
    with pytest.raises(ObservationError, match="odometry.*missing"):
        proc({"state": state})
    with pytest.raises(ObservationError, match=r"odometry.*\(3,\)"):
        proc({"state": state, "odometry": np.zeros(2)})
    with pytest.raises(ObservationError, match="odometry.*NaN"):
        proc({"state": state, "odometry": np.array([0.0, np.nan, 0.0])})
    # a policy without it ignores the entry
    blind = ObservationProcessor(ObservationSpec(views=[], pointcloud=None, use_voxels=False))
    assert OBS_ODOMETRY not in blind({"state": state, "odometry": np.zeros(3)})


def test_diagnose_feeds_an_odometry_policy_the_pose_training_saw(tmp_path, monkeypatch):
    from dspv2.evaluation import diagnose as diag

    episodes = tmp_path / "episodes"
    for i in range(2):
        write_episode(episodes / f"episode_{i:06d}.hdf5", make_synthetic_episode(FRAMES, (IMG, IMG), seed=i))
    ckpt = DSPv2Policy(_odometry_config()).save_pretrained(tmp_path / "ckpt")
    seen = []
    frames = diag._frames

    def recording(reader, spec, t):
        obs = frames(reader, spec, t)
        seen.append((t, obs["odometry"], reader.chassis_world))
        return obs

    monkeypatch.setattr(diag, "_frames", recording)
    report = diag.diagnose(
        diag.DiagnoseConfig(checkpoint=str(ckpt), episodes=str(episodes), blind_steps=0, progress=False)
    )
    assert len(report["episodes"]) == 2 and seen
    for t, odometry, world in seen:
        np.testing.assert_allclose(odometry, geometry.se2_delta(world[0], world[t]), atol=1e-12)
    assert max(np.abs(o[:2]).max() for _, o, _ in seen) > 0.3


def test_fine_tuning_across_the_odometry_setting_is_refused(tmp_path):
    from dspv2.configs import ConfigError
    from dspv2.training.trainer import load_init_weights

    plain = DSPv2Policy(tiny_dspv2_config(IMG)).save_pretrained(tmp_path / "plain")
    with pytest.raises(ConfigError, match="odometry=false, this run has true"):
        load_init_weights(DSPv2Policy(_odometry_config()), plain, new_channels=True)
    same = DSPv2Policy(_odometry_config())
    load_init_weights(same, same.save_pretrained(tmp_path / "same"))  # the same setting loads


def test_odometry_noise_blurs_training_samples_only(tmp_path):
    cache = _cache(tmp_path)
    noisy = DatasetConfig(cache_dir=str(cache), val_fraction=0.5, odometry_noise=(0.1, 0.2))
    train, val, _ = build_datasets(noisy, _odometry_config(), 0)
    clean, clean_val, _ = build_datasets(
        DatasetConfig(cache_dir=str(cache), val_fraction=0.5), _odometry_config(), 0
    )
    err = np.stack(
        [train[(i, e)][OBS_ODOMETRY] - clean[i][OBS_ODOMETRY] for i in range(len(train)) for e in range(20)]
    )
    assert np.std(err[:, :2]) == pytest.approx(0.1, rel=0.25) and np.std(err[:, 2]) == pytest.approx(
        0.2, rel=0.25
    )
    assert np.abs(err.mean(0)).max() < 0.05
    np.testing.assert_array_equal(train[(3, 1)][OBS_ODOMETRY], train[(3, 1)][OBS_ODOMETRY])  # reproducible
    for i in range(len(val)):  # validation sees the recorded pose
        np.testing.assert_array_equal(val[i][OBS_ODOMETRY], clean_val[i][OBS_ODOMETRY])
    with pytest.raises(ValueError, match="odometry_noise"):
        DatasetConfig(odometry_noise=(0.1, -1.0))
