"""PickAndPlace: the expert succeeds, and the stage detector says no when the basket is dropped,
the goal is missed, or nothing has happened yet."""

import numpy as np
import pytest

import dspv2.sim  # noqa: F401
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
