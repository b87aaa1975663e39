"""Helpers shared by the simulated-task tests (``test_sim_<task>.py``)."""

from __future__ import annotations

import pytest

import dspv2.sim  # noqa: F401  (registers the tasks)
from dspv2.sim.env import make_env


def env_fixture(task: str, variant: str | None = None):
    """A module-scoped fixture: the task's state-only environment (no rendering), closed afterwards."""

    @pytest.fixture(scope="module")
    def env():
        e = make_env(task, variant, render=False)
        yield e
        e.close()

    return env


def rollout(env, seed, expert_kwargs=None, edit=None, max_steps=None):
    """Run the expert; ``edit(step, action, info, expert)`` may change the action. Returns (info, history)."""
    obs, info = env.reset(seed=seed)
    expert = env.make_expert(**(expert_kwargs or {}))
    expert.reset(obs)
    history = [info]
    for _ in range(max_steps or env.max_steps):
        action = expert.act(obs)
        if edit is not None:
            action = edit(len(history), action, history[-1], expert)
        obs, _, terminated, truncated, info = env.step(action)
        history.append(info)
        if terminated or truncated:
            break
    return info, history


def hold(env):
    """An action that holds the robot's current joint state with the chassis still."""
    state = env.sim.controller.read_state()
    state[env.sim.controller.slices["chassis"]] = 0.0
    return state
