"""The experts' demonstrations are physically faithful: the robot never goes into itself, and where a
command is stationary the robot has reached it (one seed per task; the 50-seed figures are in
benchmarks/results/expert_success_<Task>.json)."""

import math

import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2 import geometry
from dspv2.sim.env import make_env
from dspv2.sim.metrics import FidelityMonitor


@pytest.mark.parametrize("task", ["PickAndPlace", "Deliver", "Sort", "Bowling", "CartPushing"])
def test_expert_demonstration_has_no_self_penetration_and_reachable_commands(task):
    env = make_env(task, render=False)
    obs, info = env.reset(seed=7)
    expert = env.make_expert()
    expert.reset(obs)
    monitor = FidelityMonitor(env.sim)
    head = env.sim.controller.slices["head"]
    gaze = []  # the commanded head x axis (base frame) per step
    for _ in range(env.max_steps):
        action = expert.act(obs)
        gaze.append(geometry.quat_to_matrix(action[head][3:7])[:, 0])
        obs, _, terminated, truncated, info = env.step(action)
        monitor.update(action, obs["state"])
        if terminated or truncated:
            break
    ctrl = env.sim.controller
    env.close()
    summary = monitor.summary()
    assert info["success"], info
    # the head command is one the 2-DoF head can follow: no step faster than its joints, no tilt
    # beyond its limit (a plain look-at flipped by up to 175 deg in one step as a target passed below)
    gaze = np.array(gaze)
    step_deg = np.degrees(np.arccos(np.clip((gaze[1:] * gaze[:-1]).sum(1), -1, 1)))
    max_step = np.degrees(math.hypot(*(ctrl.head_vmax * env.sim.cfg.control_dt))) + 0.5
    assert step_deg.max() <= max_step, (step_deg.max(), int(step_deg.argmax()))
    tilt = np.arctan2(-gaze[:, 2], np.hypot(gaze[:, 0], gaze[:, 1]))
    assert tilt.max() <= ctrl.head_lim[1, 1] + 1e-6, tilt.max()
    head = summary["tracking"]["head_pointing"]
    assert abs(head["largest_command_step_deg"] - step_deg.max()) < 0.01, head
    assert head["angle_deg_p95"] < 3.0, head
    assert summary["robot_robot_mm"] < 5.0, summary
    for part, limit in (("torso", 30.0), ("left_arm", 20.0), ("right_arm", 20.0)):
        track = summary["tracking"][part]
        assert track["n"] > 20 and track["position_mm_p95"] < limit, (part, track)


def test_monitor_sees_a_hand_pushed_into_the_chest():
    """With the IK's self-collision limits off, a hand sent into the chest penetrates it; the monitor
    reports the contact (and the stationary command is far from what the robot reached)."""
    env = make_env("PickAndPlace", render=False, controller={"avoid_self_collisions": False})
    obs, _ = env.reset(seed=0)
    monitor = FidelityMonitor(env.sim)
    action = obs["state"].copy()
    action[:3] = 0.0
    sl = env.sim.controller.slices
    action[sl["left_arm"]][:3] = [0.0, 0.0, 1.1]  # the chest
    for _ in range(25):
        obs, *_ = env.step(action)
        monitor.update(action, obs["state"])
    env.close()
    summary = monitor.summary()
    assert summary["robot_robot_mm"] > 0.5 and "chest" in summary["robot_robot_pair"], summary
    assert summary["tracking"]["left_arm"]["position_mm_p95"] > 50, summary
