"""PickAndPlace: the expert succeeds, and the stage detector says no when the basket is dropped,
the goal is missed, or nothing has happened yet."""

import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2 import geometry
from sim_helpers import env_fixture, rollout

env = env_fixture("PickAndPlace")


@pytest.mark.parametrize("seed", [100, 101])
def test_expert_succeeds(env, seed):
    info, history = rollout(env, seed)
    assert info["success"], info
    assert info["stages"] == {"pick": True, "place": True}
    assert info["failure"] is None
    first_pick = next(i for i, h in enumerate(history) if h["stages"]["pick"])
    assert 0 < first_pick < len(history) - 1  # pick happens strictly before place
    assert not history[first_pick]["stages"]["place"]
    outcome = env.task.outcome(env.sim)  # what evaluation stores per episode
    assert outcome["goal_distance_m"] < 0.3 and outcome["tilt_deg"] < 15 and outcome["lowest_point_m"] < 0.01


def test_stop_spread_is_opt_in_and_leaves_the_default_plan_alone(env):
    """Off-centre stops are drawn only when asked (after every other plan parameter), so the default
    demonstrations stay what they were; out-of-range spreads are refused."""
    env.reset(seed=3)
    centred = env.make_expert()
    env.reset(seed=3)
    spread = env.make_expert(stop_spread=(0.08, 0.10))
    assert (centred.stop_lateral, centred.stop_yaw) == (0.0, 0.0)
    assert 0 < abs(spread.stop_lateral) <= 0.08 and 0 < abs(spread.stop_yaw) <= 0.10
    plan = ("standoff", "tilt", "depth", "speed", "place_lean")
    assert [getattr(spread, k) for k in plan] == [getattr(centred, k) for k in plan]
    with pytest.raises(ValueError, match="stop_spread"):
        env.make_expert(stop_spread=(0.3, 0.0))
    with pytest.raises(ValueError, match="standoff"):
        env.make_expert(standoff=(0.6, 0.5))


def test_off_centre_stops_are_grasped_by_the_arms(env):
    """When the base stops 4 cm off the basket's centre line the arms reach for the basket where it
    is: such demonstrations show hands correcting for the base's stop."""
    lateral = {}
    for offset in (0.04, -0.04):
        at_pick = {}

        def note(step, action, info, expert, at_pick=at_pick):
            if info["stages"]["pick"] and not at_pick:
                at_pick["basket"] = expert.world_to_base(expert.task.privileged(expert.sim)["basket"])
            return action

        info, _ = rollout(env, 100, expert_kwargs={"stop_offset": (offset, 0.0)}, edit=note)
        assert info["stages"]["pick"], info
        lateral[offset] = at_pick["basket"][1, 3]
    # the basket lies on the other side of the base's centre line by the offset (8 cm apart)
    assert lateral[-0.04] - lateral[0.04] == pytest.approx(0.08, abs=0.015)


def test_hold_push_records_labels_that_lead_back_to_the_stance(env):
    """With ``hold_push`` the executed chassis command is pushed off the stance while the recorded
    (clean) one points back to it; the base returns, and the demonstration still succeeds. The arms
    reach for the pre-grasp meanwhile, so the hold is not a pause (a one-frame policy trained on a
    pause stays in it)."""
    sl = env.sim.controller.slices["chassis"]
    arm = env.sim.controller.slices["left_arm"]
    seen, arm_labels = [], []

    def note(step, action, info, expert):
        if np.any(expert._chassis_push != 0):
            err = geometry.se2_delta(expert.sim.base_world(), expert.hold_goal)  # stance, base frame
            seen.append((err.copy(), expert.clean_action[sl].copy(), action[sl].copy()))
            arm_labels.append(expert.clean_action[arm][:3].copy())
        return action

    info, _ = rollout(env, 101, expert_kwargs={"hold_push": 0.05, "stop_spread": (0.08, 0.10)}, edit=note)
    assert info["success"], info
    assert len(seen) >= 10
    errs = np.array([e for e, _, _ in seen])
    labels = np.array([c for _, c, _ in seen])
    executed = np.array([a for _, _, a in seen])
    assert np.abs(executed - labels).max() > 0.01  # the push is executed, never recorded
    off = np.linalg.norm(errs[:, :2], axis=1)
    assert off.max() > 0.03  # the base was really pushed off the stance
    far = off > 0.01
    # every label points back to the stance: positive projection on the error towards the goal
    assert np.all(np.sum(labels[far, :2] * errs[far, :2], axis=1) > 0)
    steps = np.linalg.norm(np.diff(np.array(arm_labels), axis=0), axis=1)
    assert steps.sum() > 0.03 and np.median(steps) > 0.002, "the arms stood still through the hold"
    with pytest.raises(ValueError, match="hold_push"):
        env.make_expert(hold_push=0.2)


def test_nothing_done_without_acting(env):
    obs, info = env.reset(seed=7)
    hold = obs["state"].copy()
    hold[:3] = 0.0
    for _ in range(5):
        _, reward, terminated, _, info = env.step(hold)
    assert info["stages"] == {"pick": False, "place": False} and reward == 0.0 and not terminated


def test_opening_the_grippers_mid_air_is_a_drop(env):
    picked_at = {}
    sl = env.sim.controller.slices

    def edit(step, action, info, expert):
        if info["stages"]["pick"] and "step" not in picked_at:
            picked_at["step"] = step
        if "step" in picked_at and step >= picked_at["step"] + 8:  # lifted and held: let go
            action = action.copy()
            action[sl["left_gripper"]] = 1.0
            action[sl["right_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 102, edit=edit)
    assert "step" in picked_at, "the expert never picked the basket"
    assert info["stages"]["pick"] and not info["stages"]["place"]
    assert not info["success"]
    assert info["failure"] is not None and "dropped" in info["failure"]


def test_release_high_above_the_mat_is_a_drop(env):
    info, _ = rollout(env, 103, expert_kwargs={"release_height": 0.35})
    assert not info["success"] and "dropped" in (info["failure"] or "")


def test_placing_outside_the_goal_area_is_not_success(env):
    # the expert puts the basket down 0.6 m from the mat centre (the goal radius is 0.3 m)
    info, _ = rollout(env, 104, expert_kwargs={"place_offset": (0.6, 0.0)}, max_steps=300)
    assert info["stages"]["pick"], "the expert should still pick"
    assert not info["stages"]["place"] and not info["success"]
    basket = env.sim.body_pose("basket")
    assert basket[2, 3] < 0.02 and basket[2, 2] > 0.95, "the basket was set down upright on the floor"
    assert np.linalg.norm(basket[:2, 3] - env.task.goal_xy) > 0.4
    outcome = env.task.outcome(env.sim)
    assert outcome["goal_distance_m"] > 0.4 and outcome["tilt_deg"] < 18
    # the miss in the robot's frame: the mat centre lies ~0.6 m in world -x of the basket
    mat_in_base = np.linalg.inv(env.sim.T_world_base()) @ np.array([*env.task.goal_xy, 0.0, 1.0])
    basket_in_base = np.linalg.inv(env.sim.T_world_base()) @ basket[:, 3]
    expected = (mat_in_base - basket_in_base)[:2]
    np.testing.assert_allclose([outcome["goal_forward_m"], outcome["goal_left_m"]], expected, atol=2e-3)
    R = env.sim.T_world_base()[:2, :2]
    np.testing.assert_allclose(R @ expected, [-0.6, 0.0], atol=0.15)


def test_goal_mat_lies_to_the_right_unless_the_side_is_drawn(env):
    """A one-frame policy cannot see the mat when it must choose which way to turn, so by default the
    mat is always to the right of the start heading; ``random_goal_side`` draws the side per seed
    and leaves the rest of the scene (basket, table, start) as it was."""

    def scene(seed):
        env.reset(seed=seed)
        T_world_base = env.unwrapped.sim.T_world_base()
        goal = np.linalg.inv(T_world_base) @ np.array([*env.unwrapped.task.goal_xy, 0.0, 1.0])
        basket = env.unwrapped.task.privileged(env.unwrapped.sim)["basket"]
        return goal[:3], basket

    task = env.unwrapped.task
    fixed = {seed: scene(seed) for seed in range(8)}
    task.random_goal_side = True
    try:
        drawn = {seed: scene(seed) for seed in range(8)}
    finally:
        task.random_goal_side = False
    assert all(-1.55 < goal[1] < -1.05 for goal, _ in fixed.values())
    assert {np.sign(goal[1]) for goal, _ in drawn.values()} == {-1.0, 1.0}
    for seed in range(8):
        np.testing.assert_allclose(fixed[seed][1], drawn[seed][1])  # same basket pose
        np.testing.assert_allclose(abs(fixed[seed][0][1]), abs(drawn[seed][0][1]), atol=1e-9)
