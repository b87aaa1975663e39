"""Scripted experts: demonstrators that act only through the 33-d embodiment action vector.

An expert may *read* privileged ground truth (object poses from ``task.privileged``, the measured
chassis pose) to plan, but everything it does goes through ``env.step(action)``: no joint writes,
no object pose writes. A task's expert subclasses :class:`Expert` and writes :meth:`script` as a
generator that sets commands and ``yield``s once per control step::

    def script(self):
        yield from self.move(1.5, left=T_left, right=T_right, torso=T_torso)   # smooth, in parallel
        yield from self.drive_to(goal_xy_yaw)                                   # chassis, closed loop
        yield from self.move(0.8, left_gripper=0.0, right_gripper=0.0)          # close both

Commands persist between steps (``self.cmd``), component motions run concurrently (a ``plan``
continues while the chassis drives), and ``look_at`` keeps the head pointed at a world point.
An arm the script is not using is *parked*: its command follows the commanded torso at a fixed pose
in the torso frame (its joints stay still), so a crouch or lean never leaves it commanded to a
base-frame pose the robot cannot reach. Idle arms fold into ``self.tucked`` (clear of the knees and
chest in every crouch) in the first 1.5 s; ``plan`` with an arm target unparks it, ``park`` parks it
again (``park(arm, 1.5, self.tucked[arm])``; ``self.home`` is the start posture).
Diversity comes from the caller's RNG (task-specific parameter jitter) and optional smooth action
noise (``noise`` = scale of an AR(1) perturbation on the chassis and tool-point commands). The
noise-free command of every step is kept in ``clean_action``: recording it as the label while the
noisy action is executed gives DART-style recovery data (the states drift off the expert's path,
the labels lead back to it; Laskey et al., 2017).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from dspv2 import geometry
from dspv2.sim import robot as R
from dspv2.sim.controller import TUCKED_ARM

POSE_COMPONENTS = ("torso", "left_arm", "right_arm", "head")
ARM_COMPONENTS = ("left_arm", "right_arm")
BODY_COMPONENTS = ("torso", "left_arm", "right_arm")  # the IK's targets
GRIPPERS = ("left_gripper", "right_gripper")


def min_jerk(s: float) -> float:
    """Smooth 0 -> 1 profile with zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Linear position + slerp orientation between 4x4 poses."""
    qa = geometry.matrix_to_quat(a[:3, :3])
    qb = geometry.matrix_to_quat(b[:3, :3])
    dot = float(np.dot(qa, qb))
    if dot < 0:
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + s * (qb - qa)
    else:
        theta = math.acos(min(dot, 1.0))
        q = (math.sin((1 - s) * theta) * qa + math.sin(s * theta) * qb) / math.sin(theta)
    out = np.eye(4)
    out[:3, :3] = geometry.quat_to_matrix(geometry.quat_normalize(q))
    out[:3, 3] = (1 - s) * a[:3, 3] + s * b[:3, 3]
    return out


def frame_from_x(x_axis: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation whose x axis is ``x_axis`` and whose z axis is as close to ``up`` as possible."""
    x = np.asarray(x_axis, float) / np.linalg.norm(x_axis)
    y = np.cross(up, x)
    if np.linalg.norm(y) < 1e-6:
        y = np.array([0.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


GAZE_LIMIT_MARGIN = 0.05  # rad inside the head's pan/tilt limits, so a gaze command is always reachable


def gaze_direction(
    previous: np.ndarray,
    wanted: np.ndarray,
    limits: np.ndarray,
    max_step: np.ndarray,
    margin: float = 0.0,
) -> np.ndarray:
    """The head's next pointing direction (unit x axis, base frame) on its way to look along ``wanted``.

    A look-at command is not always one the 2-DoF head can follow: a target below the head makes the
    pan ill-defined (it flips by 180 deg as the target passes underneath), a target far to the side is
    beyond the pan limit, and a new target would be commanded in one step. So pan and tilt move
    towards the target's at most ``max_step`` (pan, tilt) rad per step, stay ``margin`` inside
    ``limits`` ((2, 2): pan and tilt (lo, hi), tilt positive = down), and the pan is held while the
    target is steeper below the head than the tilt can reach.
    """
    prev = np.asarray(previous, float)
    pan0 = math.atan2(prev[1], prev[0])
    tilt0 = math.atan2(-prev[2], math.hypot(prev[0], prev[1]))
    d = np.asarray(wanted, float)
    horizontal = math.hypot(d[0], d[1])
    tilt = math.atan2(-d[2], horizontal)
    tilt_hi = limits[1, 1] - margin
    pan = pan0 if tilt > tilt_hi else math.atan2(d[1], d[0])
    pan = float(np.clip(pan0 + geometry.wrap_angle(pan - pan0), limits[0, 0] + margin, limits[0, 1] - margin))
    tilt = float(np.clip(tilt, limits[1, 0] + margin, tilt_hi))
    pan = pan0 + float(np.clip(pan - pan0, -max_step[0], max_step[0]))
    tilt = tilt0 + float(np.clip(tilt - tilt0, -max_step[1], max_step[1]))
    return np.array([math.cos(tilt) * math.cos(pan), math.cos(tilt) * math.sin(pan), -math.sin(tilt)])


def planar_frame(pose: np.ndarray, height: float, inverse: bool = False) -> np.ndarray:
    """4x4 world pose of a base frame at planar pose (x, y, yaw), ``height`` above the floor."""
    T = geometry.se2_to_matrix(np.asarray(pose, float))
    T[2, 3] = height
    return geometry.invert_transform(T) if inverse else T


def raised(T: np.ndarray, dz: float) -> np.ndarray:
    """A copy of the 4x4 pose ``T`` moved up by ``dz``."""
    out = T.copy()
    out[2, 3] += dz
    return out


def rot2d(yaw: float) -> np.ndarray:
    """2x2 rotation matrix of a planar angle."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _close(A: np.ndarray, B: np.ndarray, position: float = 2e-3, angle: float = 0.02) -> bool:
    """Whether two 4x4 poses agree within ``position`` metres and ``angle`` radians."""
    c = (float(np.trace(A[:3, :3].T @ B[:3, :3])) - 1.0) / 2.0
    return bool(
        np.linalg.norm(A[:3, 3] - B[:3, 3]) <= position and math.acos(min(max(c, -1.0), 1.0)) <= angle
    )


@dataclass
class _Motion:
    start: np.ndarray | float
    goal: np.ndarray | float
    t0: int
    steps: int
    poses: list[np.ndarray] | None = None  # the command per step (1 .. steps), if not min-jerk


class Expert(abc.ABC):
    """Base class of the scripted experts (see the module docstring).

    Args:
        env: the environment (a :class:`~dspv2.sim.env.SimEnv`, possibly wrapped); the expert steps
            nothing itself.
        rng: randomness for the task's plan jitter and the action noise.
        noise: scale of the smooth action noise (0 = none; 1 = ~3 mm / 0.005 rad per step on the
            chassis and ~3 mm on the tool points).
        jitter: draw the task's plan parameters at random (:meth:`draw`); off = their midpoints.
    """

    def __init__(self, env: Any, rng: np.random.Generator, noise: float = 0.0, jitter: bool = True) -> None:
        self.env = env.unwrapped  # type: ignore[assignment]
        self.sim = self.env.sim
        self.task = self.env.task
        self.kin = self.sim.controller.kin
        self.rng = rng
        self.noise = float(noise)
        self.dt = self.sim.cfg.control_dt
        self.slices = self.sim.controller.slices
        self.jitter = bool(jitter)
        self.done = False

    def draw(self, lo: float, hi: float) -> float:
        """A plan parameter: uniform in [lo, hi] with ``jitter``, else the midpoint."""
        return float(self.rng.uniform(lo, hi)) if self.jitter else (lo + hi) / 2

    # ------------------------------------------------------------------------------- driver
    def reset(self, obs: dict[str, Any]) -> None:
        """Start a new episode from its first observation."""
        self.obs = obs
        state = obs["state"]
        self.cmd: dict[str, Any] = {
            c: geometry.pose_to_matrix(state[self.slices[c]]) for c in POSE_COMPONENTS
        }
        for g in GRIPPERS:
            self.cmd[g] = float(state[self.slices[g]][0])
        self.chassis_cmd = np.zeros(3)
        self.gaze: np.ndarray | None = None
        self._motions: dict[str, _Motion] = {}
        torso_inv = geometry.invert_transform(self.cmd["torso"])
        self.home = {arm: torso_inv @ self.cmd[arm] for arm in ARM_COMPONENTS}  # start posture, torso frame
        ctrl = self.sim.controller
        self.tucked = {arm: ctrl.tool_in_torso(arm.split("_")[0], TUCKED_ARM) for arm in ARM_COMPONENTS}
        steps = round(1.5 / self.dt)
        self._parked: dict[str, np.ndarray | _Motion] = {
            arm: _Motion(self.home[arm], self.tucked[arm], 0, steps) for arm in ARM_COMPONENTS
        }
        self._step = 0
        self._noise_chassis = np.zeros(3)
        self._chassis_push = np.zeros(3)
        self.hold_goal: np.ndarray | None = None  # the stance of the running hold_stance
        self._noise_arms = {"left_arm": np.zeros(3), "right_arm": np.zeros(3)}
        self.done = False
        self._script = self.script()

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The action for this observation (the script's next step; holds once it is finished)."""
        self.obs = obs
        if not self.done:
            try:
                next(self._script)
            except StopIteration:
                self.done = True
                self.chassis_cmd = np.zeros(3)
        self._advance_motions()
        action = self._action()
        self._step += 1
        return action

    @abc.abstractmethod
    def script(self) -> Iterator[None]:
        """The demonstration as a generator: set commands, ``yield`` once per control step."""

    # ------------------------------------------------------------------------------- commands
    def plan(self, duration: float, **targets: Any) -> None:
        """Start smooth motions of components (poses 4x4 in the base frame, grippers in [0, 1])."""
        steps = max(1, math.ceil(duration / self.dt - 1e-9))
        for name, goal in targets.items():
            name = {"left": "left_arm", "right": "right_arm"}.get(name, name)
            if name not in self.cmd:
                raise KeyError(f"unknown component {name!r}; known: {sorted(self.cmd)}")
            start = self.cmd[name].copy() if isinstance(self.cmd[name], np.ndarray) else self.cmd[name]
            self._motions[name] = _Motion(start, goal, self._step, steps)
            self._parked.pop(name, None)
        if any(c in self._motions for c in BODY_COMPONENTS):
            self._make_reachable(steps)

    def _make_reachable(self, steps: int) -> None:
        """Replace the planned torso and arm motions by the motion the robot really makes for them
        (:meth:`~dspv2.sim.controller.WholeBodyController.reachable`): step by step, the poses the
        whole-body IK reaches following these commands, until it settles. Every command is then one
        the robot reaches, and a component that must yield (the torso bending further so a hand
        reaches the floor) moves there in the same time."""
        parked = {a: p.goal if isinstance(p, _Motion) else p for a, p in self._parked.items()}
        active = [a for a in ARM_COMPONENTS if a not in parked]
        goal = {c: self._motions[c].goal if c in self._motions else self.cmd[c] for c in ("torso", *active)}
        path = []
        for k in range(1, max(m.steps for c, m in self._motions.items() if c in BODY_COMPONENTS) + 1):
            now = {c: self._motion_pose(c, self._step + k) for c in ("torso", *active)}
            path.append((now["torso"], {a.split("_")[0]: now[a] for a in active}))
        arms = {a.split("_")[0]: goal[a] for a in active}
        parked_sides = {a.split("_")[0]: p for a, p in parked.items()}
        trajectory = self.sim.controller.reachable(goal["torso"], arms, parked_sides, path)
        final = trajectory[-1]
        if all(_close(final[c], goal[c]) for c in ("torso", *active)):
            return  # reachable: the smooth planned motion stands
        for c in ("torso", *active):
            poses = [step[c] for step in trajectory]
            self._motions[c] = _Motion(self.cmd[c].copy(), poses[-1], self._step, len(poses), poses)

    def _motion_pose(self, name: str, step: int) -> np.ndarray:
        """The command of a pose component at control step ``step`` (its motion's, or the current)."""
        m = self._motions.get(name)
        if m is None:
            return self.cmd[name]
        k = step - m.t0
        if m.poses is not None:
            return m.poses[min(max(k, 1), len(m.poses)) - 1]
        return interpolate_pose(m.start, m.goal, min_jerk(k / m.steps))  # type: ignore[arg-type]

    def park(self, arm: str, duration: float = 0.0, pose_in_torso: np.ndarray | None = None) -> None:
        """Hold ``arm`` at a fixed pose in the torso frame from now on (default: where it is now),
        moving there smoothly in ``duration`` seconds; ``self.home[arm]`` is the start posture."""
        arm = {"left": "left_arm", "right": "right_arm"}.get(arm, arm)
        self._motions.pop(arm, None)
        now = geometry.invert_transform(self.cmd["torso"]) @ self.cmd[arm]
        goal = now if pose_in_torso is None else np.asarray(pose_in_torso, float)
        steps = math.ceil(duration / self.dt - 1e-9)
        self._parked[arm] = _Motion(now, goal, self._step, steps) if steps > 0 else goal

    def move(self, duration: float, **targets: Any) -> Iterator[None]:
        """:meth:`plan`, then wait until the motions are done."""
        self.plan(duration, **targets)
        yield from self.wait_motions()

    def wait(self, duration: float) -> Iterator[None]:
        for _ in range(max(1, round(duration / self.dt))):
            yield

    def wait_motions(self) -> Iterator[None]:
        while self._motions or any(isinstance(p, _Motion) for p in self._parked.values()):
            yield

    def look_at(self, point_world: np.ndarray | None) -> None:
        """Keep the head pointed at a world point (None = keep the current head command)."""
        self.gaze = None if point_world is None else np.asarray(point_world, float)

    def drive_to(
        self,
        goal: np.ndarray,
        max_speed: float = 0.5,
        max_yaw_rate: float = 0.8,
        accel: float = 0.8,
        yaw_accel: float = 1.5,
        tol: tuple[float, float] = (0.008, 0.01),
        timeout: float = 20.0,
    ) -> Iterator[None]:
        """Drive the chassis to a world pose (x, y, yaw) with a trapezoidal, closed-loop profile."""
        goal = np.asarray(goal, float)
        v_prev = np.zeros(3)
        for _ in range(round(timeout / self.dt)):
            err = geometry.se2_delta(self.sim.base_world(), goal)
            dist = math.hypot(err[0], err[1])
            if dist < tol[0] and abs(err[2]) < tol[1] and np.linalg.norm(v_prev[:2]) < 0.05:
                break
            speed = min(max_speed, math.sqrt(2 * accel * max(dist - tol[0] / 2, 0.0)))
            lin = err[:2] / dist * speed if dist > 1e-9 else np.zeros(2)
            yaw_rate = math.copysign(min(max_yaw_rate, math.sqrt(2 * yaw_accel * abs(err[2]))), err[2])
            v = np.array([lin[0], lin[1], yaw_rate])
            dv = np.array([accel, accel, yaw_accel]) * self.dt
            v = v_prev + np.clip(v - v_prev, -dv, dv)
            step = v * self.dt
            # never step past the goal
            if math.hypot(step[0], step[1]) > dist:
                step[:2] = err[:2]
            if abs(step[2]) > abs(err[2]):
                step[2] = err[2]
            v_prev = step / self.dt
            self.chassis_cmd = step
            yield
        self.chassis_cmd = np.zeros(3)

    def hold_stance(
        self,
        goal: np.ndarray,
        duration: float,
        push: float,
        settle: float = 0.8,
        gain: float = 0.3,
        max_step: tuple[float, float] = (0.03, 0.05),
    ) -> Iterator[None]:
        """Stand at the world pose ``goal`` for ``duration`` s while being pushed off it: recovery
        data for standing still (DART-style, with clean labels).

        The recorded (clean) chassis command is a servo back to ``goal`` (``gain`` of the body-frame
        error per step, clipped to ``max_step``); the executed one adds a push in one planar
        direction drawn per call, of up to ``push`` m (and up to ``push`` rad of yaw) per step
        under a half-sine profile, released for the last ``settle`` s so the base returns. The base
        then stands off the stance by up to ~push / gain while the labels lead back, where an
        unperturbed expert stands exactly on it and commands exactly zero.
        """
        goal = np.asarray(goal, float)
        self.hold_goal = goal
        angle = float(self.rng.uniform(-math.pi, math.pi))
        size = float(self.rng.uniform(0.3, 1.0)) * push
        direction = np.array([math.cos(angle), math.sin(angle), float(self.rng.uniform(-1, 1))])
        steps = max(1, round(duration / self.dt))
        pushed = max(1, steps - round(settle / self.dt))
        limit = np.array([max_step[0], max_step[0], max_step[1]])
        for k in range(steps):
            err = geometry.se2_delta(self.sim.base_world(), goal)
            self.chassis_cmd = np.clip(gain * err, -limit, limit)
            profile = math.sin(math.pi * (k + 0.5) / pushed) if k < pushed else 0.0
            self._chassis_push = size * profile * direction
            yield
        self._chassis_push = np.zeros(3)
        self.chassis_cmd = np.zeros(3)

    # ------------------------------------------------------------------------------- helpers
    def torso_pose(self, crouch: float = 0.0, lean: float = 0.0, yaw: float = 0.0) -> np.ndarray:
        return R.torso_pose_for(self.kin, crouch, lean, yaw)

    def world_to_base(self, T_world: np.ndarray) -> np.ndarray:
        return self.sim.to_base(T_world)

    # ------------------------------------------------------------------------------- internals
    def _advance_motions(self) -> None:
        for name in list(self._motions):
            m = self._motions[name]
            s = min_jerk((self._step + 1 - m.t0) / m.steps)
            if isinstance(m.goal, np.ndarray):
                self.cmd[name] = self._motion_pose(name, self._step + 1)
            else:
                self.cmd[name] = float(m.start + s * (m.goal - m.start))  # type: ignore[operator]
            if self._step + 1 - m.t0 >= m.steps:
                del self._motions[name]
        for arm, park in list(self._parked.items()):
            if isinstance(park, _Motion):
                rel = interpolate_pose(
                    park.start, park.goal, min_jerk((self._step + 1 - park.t0) / park.steps)
                )
                if self._step + 1 - park.t0 >= park.steps:
                    self._parked[arm] = park.goal
            else:
                rel = park
            self.cmd[arm] = self.cmd["torso"] @ rel
        if self.gaze is not None:
            head = self.cmd["head"].copy()
            p_head = geometry.pose_to_matrix(self.obs["state"][self.slices["head"]])[:3, 3]
            target = self.sim.to_base(np.block([[np.eye(3), self.gaze[:, None]], [np.zeros((1, 3)), 1]]))[
                :3, 3
            ]
            ctrl = self.sim.controller
            head[:3, :3] = frame_from_x(
                gaze_direction(
                    head[:3, 0], target - p_head, ctrl.head_lim, ctrl.head_vmax * self.dt, GAZE_LIMIT_MARGIN
                )
            )
            head[:3, 3] = p_head
            self.cmd["head"] = head

    def _action(self) -> np.ndarray:
        """The executed (noisy) action; the noise-free command is kept in ``clean_action``."""
        emb = self.sim.controller.emb
        rho = 0.8
        if self.noise > 0:
            k = math.sqrt(1 - rho * rho) * self.noise
            self._noise_chassis = rho * self._noise_chassis + k * self.rng.normal(0, [0.003, 0.003, 0.005])
            for arm in self._noise_arms:
                self._noise_arms[arm] = rho * self._noise_arms[arm] + k * self.rng.normal(0, 0.003, 3)
        clean, noisy = np.zeros(emb.dim), np.zeros(emb.dim)
        clean[self.slices["chassis"]] = self.chassis_cmd
        noisy[self.slices["chassis"]] = self.chassis_cmd
        if np.any(self.chassis_cmd != 0):
            noisy[self.slices["chassis"]] += self._noise_chassis
        noisy[self.slices["chassis"]] += self._chassis_push  # hold_stance's push, never in the label
        for c in POSE_COMPONENTS:
            T = self.cmd[c]
            clean[self.slices[c]] = geometry.matrix_to_pose(T)
            if c in self._noise_arms:
                T = T.copy()
                T[:3, 3] += self._noise_arms[c]
            noisy[self.slices[c]] = geometry.matrix_to_pose(T)
        for g in GRIPPERS:
            clean[self.slices[g]] = noisy[self.slices[g]] = self.cmd[g]
        # what the expert meant, whatever noise was executed: the label of DART-style recovery data
        self.clean_action = emb.standardize(clean)
        return emb.standardize(noisy)
