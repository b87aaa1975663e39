"""Cheats score failures: per task, a scripted policy that reaches the task's end state the wrong way
(the checks are defined in docs/simulator.md, next to the paper's wording of each task)."""

import math

import numpy as np

import dspv2.sim  # noqa: F401
from dspv2.sim.env import make_env
from dspv2.sim.tasks.bowling import BowlingExpert
from dspv2.sim.tasks.pick_and_place import PickAndPlaceExpert
from dspv2.sim.tasks.sort import SortExpert
from sim_helpers import rollout


def _run(env, expert, seed=None, edit=None):
    """Roll out a given expert (already reset-independent: built for ``env``) until the episode ends."""
    obs, info = env.reset(seed=seed)
    expert.reset(obs)
    for _ in range(env.max_steps):
        action = expert.act(obs)
        if edit is not None:
            action = edit(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info


class CarryBallIntoThePins(BowlingExpert):
    """Grasp the ball, drive down the lane, swing the held ball into the pins, back up, let go."""

    def script(self):
        yield from self.grasp_ball()
        info = self.task.privileged(self.sim)
        u = np.array([math.cos(info["lane_yaw"]), math.sin(info["lane_yaw"])])
        v = np.array([-u[1], u[0]])
        spot = info["head_pin_xy"] - (self.front_x - 0.05) * u - self.hand_y * v
        yield from self.drive_to(np.array([*spot, info["lane_yaw"]]), max_speed=self.speed)
        self.release = False
        yield from self.bowl()
        back = info["foul_xy"] - 0.8 * u - self.hand_y * v
        yield from self.drive_to(np.array([*back, info["lane_yaw"]]), max_speed=self.speed)
        self.cmd["right_gripper"] = 1.0
        yield from self.wait(3.0)


def test_bowling_carrying_the_ball_into_the_pins_fails():
    env = make_env("Bowling", render=False)
    info = _run(env, CarryBallIntoThePins(env, np.random.default_rng(0)), seed=90002)
    assert env.task.carry.lifted  # the ball was grasped and carried
    assert not info["success"] and not info["stages"]["hit"]
    assert info["failure"] == "the chassis crossed the foul line"
    env.close()


def test_cart_pushing_with_open_grippers_fails():
    """Shove the cart along the expert's route with both grippers open the whole time."""
    env = make_env("CartPushing", render=False)
    sl = env.sim.controller.slices

    def open_grippers(action):
        action = action.copy()
        action[sl["left_gripper"]] = action[sl["right_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 90001, edit=lambda step, action, info, expert: open_grippers(action))
    assert env.task.path > 1.0  # the shove really moved the cart along the route
    assert env.task.held_fraction < 0.1
    assert not info["success"]
    env.close()


class SetDownBesideThenShove(PickAndPlaceExpert):
    """Pick the basket, set it down on the floor 0.6 m short of the mat, then shove it onto the mat."""

    def script(self):
        goal = self.task.privileged(self.sim)["goal_xy"]
        yield from self.pick()
        short = goal - 0.6 * goal / np.linalg.norm(goal)  # towards the start, away from the table
        yield from self.carry_to(short)
        yield from self.put_down()
        here = self.sim.base_world()
        yield from self.drive_to(np.array([*(here[:2] + (goal - short)), here[2]]), max_speed=0.2)


def test_pick_and_place_shoving_the_basket_onto_the_mat_fails():
    env = make_env("PickAndPlace", render=False)
    info = _run(env, SetDownBesideThenShove(env, np.random.default_rng(0)), seed=0)
    assert info["stages"]["pick"] and not info["stages"]["place"] and not info["success"]
    assert info["failure"] == "basket put down (or dragged) on the floor outside the goal area"
    env.close()


def test_deliver_dropping_the_bottle_onto_the_target_fails():
    """Let go of the bottle 15 cm above the target mat instead of putting it down."""
    env = make_env("Deliver", render=False)
    info, _ = rollout(env, 3, expert_kwargs={"release_height": 0.15})
    assert env.task.carry.lifted and not info["success"]
    assert info["failure"] in ("bottle dropped (released in mid-air)", "bottle tipped over")
    env.close()


class StackInTheWrongOrder(SortExpert):
    """Put the small bucket into the medium one first (then the medium one would go into the tube)."""

    def script(self):
        yield from self._pick("bucket_2", "right")
        yield from self._place("bucket_2", "right", into="bucket_1")
        yield from self._pick("bucket_1", "left")
        yield from self._place("bucket_1", "left")


def test_sort_stacking_in_the_wrong_order_fails():
    env = make_env("Sort", render=False)
    info = _run(env, StackInTheWrongOrder(env, np.random.default_rng(0)), seed=1)
    assert not info["success"] and not info["stages"]["stack_1"]
    assert (
        info["failure"] == "bucket_2 put into bucket_1 before bucket_1 was in the tube (Stack-I comes first)"
    )
    env.close()
