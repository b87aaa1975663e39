"""Bowling: the expert grasps, bowls and knocks pins down; the stage detectors say no when the ball
goes the wrong way, is never released, or is dropped; resets are deterministic; the ball and pins
are free bodies held and moved by contact only."""

import math

import mujoco
import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from sim_helpers import env_fixture, rollout

env = env_fixture("Bowling")


@pytest.mark.parametrize("seed", [200, 201])
def test_expert_grasps_and_hits(env, seed):
    info, history = rollout(env, seed)
    assert info["success"] and info["failure"] is None, info
    first_grasp = next(i for i, h in enumerate(history) if h["stages"]["grasp"])
    assert not history[first_grasp]["stages"]["hit"]  # the grasp comes first
    assert sum(env.task.pins_down(env.sim)) >= 1
    # the ball is on the floor near the deck, away from the robot: it was bowled, not carried
    ball = env.sim.data.xpos[env.task.ball_body]
    assert ball[2] < 0.06
    assert np.linalg.norm(ball[:2] - env.task.head_xy) < 1.0
    assert np.linalg.norm(ball[:2] - env.sim.base_world()[:2]) > 1.0


def test_bowling_the_wrong_way_misses(env):
    # the chassis turns 0.6 rad off the lane before the swing: the ball rolls past the deck
    info, _ = rollout(env, 202, expert_kwargs={"aim_offset": 0.6})
    assert info["stages"]["grasp"] and not info["stages"]["hit"] and not info["success"]
    assert info["failure"] == "the ball missed the pins"
    assert not any(env.task.pins_down(env.sim))


def test_never_released_is_no_hit(env):
    info, _ = rollout(env, 203, expert_kwargs={"release": False}, max_steps=240)
    assert info["stages"]["grasp"] and not info["stages"]["hit"] and not info["success"]
    assert not any(env.task.pins_down(env.sim))
    # still in the hand: both right pads touch the ball
    pairs = env.sim.contact_pairs()
    a, b = env.task.pads["right"]
    assert env.sim.touching(pairs, env.task.ball_geoms, a) and env.sim.touching(pairs, env.task.ball_geoms, b)


def test_opening_before_the_lift_is_no_grasp(env):
    sl = env.sim.controller.slices
    closed = {}

    def edit(step, action, info, expert):
        # as soon as the right gripper has closed on the ball (measured gap ~ ball), open it again
        g = env.sim.controller.gripper_opening("right")
        if "step" not in closed and action[sl["right_gripper"]][0] < 0.7 and g < 0.9:
            closed["step"] = step
        if "step" in closed:
            action = action.copy()
            action[sl["right_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 204, edit=edit, max_steps=110)
    assert "step" in closed, "the expert never closed the gripper"
    assert not info["stages"]["grasp"] and not info["success"]


def test_drop_in_mid_air_clears_the_grasp_flag(env):
    sl = env.sim.controller.slices
    seen = {}

    def edit(step, action, info, expert):
        if info["stages"]["grasp"] and "step" not in seen:
            seen["step"] = step
        if "step" in seen and step >= seen["step"] + 25:  # carried clear of the table: let go
            action = action.copy()
            action[sl["right_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 205, edit=edit, max_steps=120)
    assert "step" in seen
    status = env.task.evaluate(env.sim)  # the instantaneous flag, not the latched stage
    assert status.stages["grasp"] is False and status.stages["hit"] is False
    ball = env.sim.data.xpos[env.task.ball_body]
    assert ball[2] < 0.05, "the dropped ball should lie on the floor"
    assert not info["stages"]["hit"]


def test_reset_is_deterministic_per_seed(env):
    env.reset(seed=31)
    a = env.sim.data.qpos.copy(), env.sim.data.mocap_pos.copy()
    env.step(env.sim.controller.read_state())
    env.reset(seed=31)
    np.testing.assert_array_equal(a[0], env.sim.data.qpos)
    np.testing.assert_array_equal(a[1], env.sim.data.mocap_pos)
    env.reset(seed=32)
    assert not np.allclose(a[1], env.sim.data.mocap_pos)


def test_free_bodies_no_equalities_and_standing_pins(env):
    m = env.sim.model
    task = env.task
    for name in ["ball", *task.pin_names]:
        body = m.body(name)
        assert body.jntnum[0] == 1 and m.jnt_type[body.jntadr[0]] == mujoco.mjtJoint.mjJNT_FREE
    task_bodies = {m.body(n).id for n in ["ball", *task.pin_names]}
    for i in range(m.neq):
        assert m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT  # only the robot's finger couplings
        joints = {int(m.eq_obj1id[i]), int(m.eq_obj2id[i])}
        assert not {int(m.jnt_bodyid[j]) for j in joints} & task_bodies
    # sizes within the toy-set ranges
    assert 0.035 <= task.ball.radius <= 0.045 and 0.15 <= task.ball.mass <= 0.5
    assert 0.18 <= task.pin.height <= 0.25 and 0.05 <= task.pin.mass <= 0.15 and 6 <= task.pin.count <= 10
    # after reset every pin stands upright on the floor
    env.reset(seed=33)
    hold = env.sim.controller.read_state()
    hold[:3] = 0.0
    for _ in range(5):
        env.step(hold)
    tilt = [math.degrees(math.acos(min(1.0, env.sim.data.xmat[b][8]))) for b in task.pin_body_ids]
    assert max(tilt) < 2.0
    assert not any(task.pins_down(env.sim))
