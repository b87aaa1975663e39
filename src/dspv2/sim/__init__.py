"""MuJoCo simulation of the S1-like whole-body robot: model, controller, cameras, tasks, experts.

Importing this package registers the gymnasium environments ``dspv2/<Task>-v0`` and, when
``MUJOCO_GL`` is unset, selects headless EGL rendering (set ``MUJOCO_GL=osmesa`` for software
OSMesa). See ``docs/simulator.md``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dspv2.sim.env import EnvConfig, SimEnv, make_env, register_envs  # noqa: E402
from dspv2.sim.tasks import get_task, task_names  # noqa: E402

ENV_IDS = register_envs()

__all__ = ["ENV_IDS", "EnvConfig", "SimEnv", "get_task", "make_env", "register_envs", "task_names"]
