"""``dspv2 diagnose``: errors in robot units, the grasp window, the references and the flag."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from dspv2 import geometry
from dspv2.constants import OBS_IMAGES, OBS_VOXEL_COORDS, OBS_VOXEL_FEATS
from dspv2.data.episode import write_episode
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.embodiment import get_embodiment
from dspv2.evaluation.diagnose import (
    DiagnoseConfig,
    component_errors,
    diagnose,
    format_report,
    grasp_frames,
    hold_chunk,
)
from tests_helpers import tiny_dspv2_policy

EMB = get_embodiment("s1")


def test_component_errors_are_in_cm_and_degrees():
    target = np.zeros((4, EMB.dim))
    for s in EMB.quaternion_slices():
        target[:, s.stop - 1] = 1.0
    pred = target.copy()
    arm = EMB.slice("left_arm")
    pred[:, arm.start] += 0.03  # 3 cm along x
    pred[:, arm.start + 3 : arm.stop] = geometry.quat_from_axis_angle(np.array([0, 0, 1.0]), math.radians(10))
    pred[:, EMB.slice("chassis").start] = 0.01  # 1 cm per step: the integrated path drifts 1, 2, 3, 4 cm
    pred[:, EMB.slice("right_gripper").start] = 0.25
    err = component_errors(EMB, pred, target)
    np.testing.assert_allclose(err["left_arm.pos_cm"], 3.0, atol=1e-9)
    np.testing.assert_allclose(err["left_arm.rot_deg"], 10.0, atol=1e-6)
    np.testing.assert_allclose(err["chassis.pos_cm"], [1, 2, 3, 4], atol=1e-9)
    np.testing.assert_allclose(err["right_gripper"], 0.25)
    assert err["torso.pos_cm"].max() == 0 and err["head.rot_deg"].max() < 1e-6


def test_grasp_window_surrounds_each_closing():
    action = np.zeros((60, EMB.dim))
    g = EMB.slice("left_gripper").start
    action[:, g] = 1.0
    action[30:, g] = 0.0  # closes at frame 30
    window = grasp_frames(action, EMB, fps=10.0)
    assert window[10:36].all() and not window[:10].any() and not window[36:].any()


def test_hold_reference_stands_still():
    state = np.arange(EMB.dim, dtype=float)
    chunk = hold_chunk(EMB, state, 5)
    assert chunk.shape == (5, EMB.dim) and (chunk[:, :3] == 0).all() and (chunk[:, 3:] == state[3:]).all()


def test_an_untrained_policy_is_flagged_and_the_report_is_written(tmp_path):
    policy = tiny_dspv2_policy(image=28)
    with torch.no_grad():  # an untrained head can land near the mean by chance; push it clearly off
        policy.model.head.action_proj.bias.add_(3.0)
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    episodes = tmp_path / "episodes"
    for i in range(2):
        write_episode(episodes / f"episode_{i:06d}.hdf5", make_synthetic_episode(12, (28, 28), seed=i))
    report = diagnose(
        DiagnoseConfig(checkpoint=str(ckpt), episodes=str(episodes), out=str(tmp_path / "d"), progress=False)
    )
    assert report["which_episodes"].startswith("all episodes") and len(report["episodes"]) == 2
    assert report["flag_reference"] == "hold" and report["flagged"]  # off-target weights: worse than holding
    saved = json.loads((tmp_path / "d" / "diagnose.json").read_text())
    assert set(saved["errors"]) == {"policy", "hold"}
    assert "left_arm.pos_cm" in saved["errors"]["policy"]["all"]
    # the first step alone: for "hold" that is how far each frame's arm is from its next command
    arm = EMB.slice("left_arm")
    gaps = []
    for i in range(2):
        ep = make_synthetic_episode(12, (28, 28), seed=i)
        frames = (np.arange(12) % 4 == 0) | grasp_frames(ep.action, EMB, fps=10.0)  # frame_stride 4
        gap = np.linalg.norm(ep.state[:, arm][:, :3] - ep.action[:, arm][:, :3], axis=1)
        gaps.append(100 * gap[frames])
    next_err = saved["errors"]["hold"]["all_next"]["left_arm.pos_cm"]["mean"]
    assert next_err == pytest.approx(np.concatenate(gaps).mean(), rel=1e-6)
    assert (tmp_path / "d" / "diagnose.png").stat().st_size > 10_000
    with pytest.raises(FileNotFoundError, match="no episode files"):
        diagnose(DiagnoseConfig(checkpoint=str(ckpt), episodes=str(tmp_path / "d"), progress=False))


def test_a_policy_blind_to_its_cameras_is_flagged_by_the_scene_effect(tmp_path, monkeypatch):
    """The scene effect is measured on what the policy returns: one whose chunk follows the images is
    not flagged, one that sees the same (empty) scene whatever the cameras show is."""
    from dspv2.policies.dspv2.modeling_dspv2 import DSPv2Policy

    ckpt = tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    episodes = tmp_path / "episodes"
    for i in range(3):
        write_episode(episodes / f"episode_{i:06d}.hdf5", make_synthetic_episode(12, (28, 28), seed=i))
    cfg = DiagnoseConfig(
        checkpoint=str(ckpt), episodes=str(episodes), out=str(tmp_path / "d"), progress=False
    )
    original = DSPv2Policy.predict_action_features

    def follows_images(self, batch):
        return original(self, batch) + torch.sin(1000 * batch[OBS_IMAGES].float().mean())  # bounded

    def from_state_only(self, batch):
        fixed = dict(batch)
        fixed[OBS_IMAGES] = torch.zeros_like(batch[OBS_IMAGES])
        fixed[OBS_VOXEL_COORDS] = batch[OBS_VOXEL_COORDS][:0]
        fixed[OBS_VOXEL_FEATS] = batch[OBS_VOXEL_FEATS][:0]
        return original(self, fixed)

    monkeypatch.setattr(DSPv2Policy, "predict_action_features", follows_images)
    seeing = diagnose(cfg)
    assert seeing["scene_effect_ratio"] > 0.1 and not seeing["ignores_scene"]
    monkeypatch.setattr(DSPv2Policy, "predict_action_features", from_state_only)
    blind = diagnose(cfg)
    assert blind["scene_effect"] == 0 and blind["ignores_scene"] and blind["flagged"]
    assert "barely change with the scene" in format_report(blind)


def test_the_runs_label_only_tail_is_not_scored(tmp_path):
    """Frames trained as labels only were never inputs: diagnose skips them, taking the number from
    the run's config unless told, so its error is over the frames the policy learnt to act from."""
    run = tmp_path / "run"
    ckpt = tiny_dspv2_policy(image=28).save_pretrained(run / "checkpoints" / "000001" / "pretrained")
    (run / "config.yaml").write_text("dataset:\n  label_only_tail: 3\n")
    episodes = tmp_path / "episodes"
    for i in range(2):
        write_episode(episodes / f"episode_{i:06d}.hdf5", make_synthetic_episode(12, (28, 28), seed=i))

    def run_diagnose(**kw):
        cfg = DiagnoseConfig(
            checkpoint=str(ckpt),
            episodes=str(episodes),
            out=str(tmp_path / "d"),
            frame_stride=1,
            blind_steps=0,
            progress=False,
            **kw,
        )
        return diagnose(cfg)

    from_run = run_diagnose()
    assert from_run["label_only_tail"] == 3 and from_run["frames"] == 2 * (12 - 3)
    told = run_diagnose(label_only_tail=0)
    assert told["label_only_tail"] == 0 and told["frames"] == 2 * 12
    with pytest.raises(ValueError, match="label_only_tail must be >= 0"):
        DiagnoseConfig(checkpoint=str(ckpt), episodes=str(episodes), label_only_tail=-1)
