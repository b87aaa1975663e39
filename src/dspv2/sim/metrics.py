"""Physical-fidelity figures of a rollout: how deep the robot went into itself and into objects, and
how far the achieved poses were from the commanded ones.

Used by ``benchmarks/expert_success.py`` (committed per task) and by the tests::

    monitor = FidelityMonitor(env.sim)
    obs, info = env.reset(seed=0)
    while ...:
        action = policy(obs)
        obs, *_ = env.step(action)
        monitor.update(action, obs["state"])
    monitor.summary()   # {"robot_robot_mm": ..., "robot_object_mm": ..., "tracking": {...}}

- **Penetration** is read from MuJoCo's contacts after every control step: the deepest robot-robot
  contact (arm vs body, arm vs arm; the pairs that collide) and the deepest contact between a robot
  geom and anything else (objects, furniture, floor). Contacts closer than 0 m are penetrating.
- **Tracking** compares the command of a control step with the pose reached at the end of it, for
  the torso frame and both tool points, at the steps where the command has been *stationary* (moved
  less than 1 cm and 0.05 rad over the last 0.5 s): there the servos have had time to arrive, and a
  remaining error means the command was not reachable.
- **Head**: the 2-DoF head realizes only a pointing direction, so it is compared by its x axis (the
  optical axis): the angle between the commanded and the reached direction at every step, and the
  largest change of the commanded direction from one step to the next (a gaze that jumps faster
  than the head turns is a label the robot never follows).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from dspv2 import geometry
from dspv2.sim.simulation import Simulation

TRACKED = ("torso", "left_arm", "right_arm")
STATIONARY_STEPS = 5  # 0.5 s at 10 Hz
STATIONARY_POSITION = 0.01  # m
STATIONARY_ANGLE = 0.05  # rad


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class FidelityMonitor:
    """Collects penetration depths and stationary-command tracking errors over one or more episodes."""

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        robot = np.zeros(sim.model.ngeom, dtype=bool)
        robot[list(sim.geoms_of("base", subtree=True))] = True
        self._robot = robot
        self.slices = sim.controller.slices
        self.robot_robot = 0.0  # deepest penetration (m) so far
        self.robot_object = 0.0
        self.robot_robot_pair = ""
        self.errors: dict[str, list[tuple[float, float]]] = {c: [] for c in TRACKED}
        self.head_pointing: list[float] = []  # rad, every step
        self.head_command_step = 0.0  # rad, the largest step-to-step change of the commanded gaze
        self.new_episode()

    def new_episode(self) -> None:
        """Forget the command history (call after each reset)."""
        self._history: dict[str, deque[np.ndarray]] = {c: deque(maxlen=STATIONARY_STEPS + 1) for c in TRACKED}
        self._last_gaze: np.ndarray | None = None

    def update(self, action: np.ndarray, state: np.ndarray) -> None:
        """After ``env.step(action)``: record this step's contacts and tracking errors."""
        self._contacts()
        self._head(np.asarray(action), np.asarray(state))
        for c in TRACKED:
            cmd = geometry.pose_to_matrix(np.asarray(action)[self.slices[c]])
            hist = self._history[c]
            hist.append(cmd)
            if len(hist) <= STATIONARY_STEPS:
                continue
            if any(
                np.linalg.norm(h[:3, 3] - cmd[:3, 3]) > STATIONARY_POSITION
                or _angle(h[:3, :3], cmd[:3, :3]) > STATIONARY_ANGLE
                for h in hist
            ):
                continue
            got = geometry.pose_to_matrix(np.asarray(state)[self.slices[c]])
            self.errors[c].append(
                (float(np.linalg.norm(got[:3, 3] - cmd[:3, 3])), _angle(got[:3, :3], cmd[:3, :3]))
            )

    def _head(self, action: np.ndarray, state: np.ndarray) -> None:
        s = self.slices["head"]
        gaze = geometry.quat_to_matrix(action[s][3:7])[:, 0]
        reached = geometry.quat_to_matrix(state[s][3:7])[:, 0]
        self.head_pointing.append(float(np.arccos(np.clip(gaze @ reached, -1.0, 1.0))))
        if self._last_gaze is not None:
            step = float(np.arccos(np.clip(gaze @ self._last_gaze, -1.0, 1.0)))
            self.head_command_step = max(self.head_command_step, step)
        self._last_gaze = gaze

    def _contacts(self) -> None:
        d = self.sim.data
        n = d.ncon
        if n == 0:
            return
        geom = d.contact.geom[:n]
        depth = -d.contact.dist[:n]
        robot = self._robot[geom]
        both = robot[:, 0] & robot[:, 1]
        one = robot[:, 0] ^ robot[:, 1]
        if both.any():
            i = int(np.argmax(np.where(both, depth, -np.inf)))
            if depth[i] > self.robot_robot:
                self.robot_robot = float(depth[i])
                m = self.sim.model
                self.robot_robot_pair = f"{m.geom(int(geom[i, 0])).name}/{m.geom(int(geom[i, 1])).name}"
        if one.any():
            self.robot_object = max(self.robot_object, float(depth[one].max()))

    def summary(self) -> dict[str, Any]:
        """Deepest penetrations (mm) and tracking p50 / p95 (mm, deg) per component."""
        tracking = {}
        for c, rows in self.errors.items():
            if not rows:
                tracking[c] = {"n": 0}
                continue
            a = np.asarray(rows)
            tracking[c] = {
                "n": len(rows),
                "position_mm_p50": round(float(np.percentile(a[:, 0], 50)) * 1e3, 2),
                "position_mm_p95": round(float(np.percentile(a[:, 0], 95)) * 1e3, 2),
                "angle_deg_p50": round(float(np.degrees(np.percentile(a[:, 1], 50))), 2),
                "angle_deg_p95": round(float(np.degrees(np.percentile(a[:, 1], 95))), 2),
            }
        if self.head_pointing:
            p = np.degrees(np.asarray(self.head_pointing))
            tracking["head_pointing"] = {
                "n": len(p),
                "angle_deg_p50": round(float(np.percentile(p, 50)), 2),
                "angle_deg_p95": round(float(np.percentile(p, 95)), 2),
                "largest_command_step_deg": round(float(np.degrees(self.head_command_step)), 2),
            }
        return {
            "robot_robot_mm": round(self.robot_robot * 1e3, 2),
            "robot_robot_pair": self.robot_robot_pair,
            "robot_object_mm": round(self.robot_object * 1e3, 2),
            "tracking": tracking,
        }
