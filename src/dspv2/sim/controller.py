"""Whole-body controller: the 33-d embodiment action -> joint targets -> actuator commands.

The simulated robot is commanded exactly like the real one (docs/simulator.md): per control step
(default 10 Hz) one action vector ``chassis Δ(x, y, yaw) | torso pose | left tool pose | left
gripper | right tool pose | right gripper | head pose``, poses relative to the base. Frames (all
x forward / y left / z up unless said otherwise; details in ``docs/simulator.md``):

- **base**: the chassis frame, at the chassis centre 0.095 m above the floor, yawing with the
  chassis (site ``base_frame``);
- **torso**: site ``torso_frame``, 0.34475 m above the waist-yaw joint (the URDF's torso end
  effector), rotating with the upper body;
- **left_arm / right_arm**: the tool point 0.15 m past the wrist centre (sites ``*_tool``),
  x = approach direction (out through the fingers), y = finger axis, z = x × y;
- **head**: site ``head_frame`` at the head camera's optical centre, x = optical axis, z = image up.
- **grippers**: opening in [0, 1] = pad gap / 94 mm (1 = open).

How each command is realized:

- **Chassis**: the delta is composed onto the controller's own chassis target (re-synced to the
  measured pose if they drift apart by more than a few cm, e.g. after a collision), clipped to the
  speed limits, and tracked by velocity servos on the planar x/y/yaw joints with the planned
  speed fed forward plus proportional feedback on the planned-pose error, so the base really
  moves the commanded delta within one step.
- **Torso** (4 DoF: three parallel pitch joints + waist yaw): reachable torso frames have
  ``y = 0`` in the base frame and orientation ``Ry(pitch) Rz(yaw)``. The command is projected
  onto that set (its y and roll are dropped; pitch = the tilt of its z axis in the x-z plane, yaw
  = the remaining rotation about that z axis) and tracked by a weighted frame task.
- **Arms**: weighted frame tasks on the tool points (position and orientation).
- All three are solved together by mink differential IK (QP solver ``daqp``) on a fixed-base
  kinematic copy of the robot whose world frame is the base frame, with a low-weight posture task
  (resolves the arms' elbow redundancy), joint-position limits and joint-velocity limits, for
  ``ik_iterations`` sub-iterations per control step: joints never move faster than their limits.
- **Head** (2 DoF: pan, tilt): only the pointing direction can be realized. Pan/tilt are solved in
  closed form so that the head frame's x axis is parallel to the commanded one, given the
  IK-solved torso; the commanded head position and roll are not used. Rate- and range-limited.
- **Grippers**: the finger-travel target moves towards ``opening * 47 mm`` at a limited speed;
  one force-limited position servo per gripper drives both (coupled) fingers, so grasps hold by
  contact force and friction only.

Joint targets are interpolated linearly across the physics substeps of a control step and
tracked by position servos (gravity is compensated on every robot body).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from dspv2 import geometry
from dspv2.embodiment import Embodiment, get_embodiment
from dspv2.sim import robot as R


@dataclass
class ControllerConfig:
    """Whole-body controller settings.

    Args:
        ik_iterations: differential-IK sub-steps per control step (each ``control_dt / n`` long).
        arm_position_cost / arm_orientation_cost: frame-task weights of the tool points (per m, rad).
        torso_position_cost / torso_orientation_cost: weights of the (projected) torso target;
            below the arms', so the torso yields first when an arm target is out of reach.
        posture_cost: weight pulling joints towards the nominal posture (redundancy only).
        lm_damping: Levenberg-Marquardt damping of the frame tasks (graceful when unreachable).
        chassis_max_speed: per-axis limits (m/s, m/s, rad/s) applied to the commanded delta.
        chassis_feedback: proportional gain (1/s) on the planned-pose error of the chassis.
        chassis_resync: (m, rad) drift between target and measured chassis pose beyond which the
            chassis target restarts from the measured pose.
        finger_speed: finger travel speed (m/s; one finger; 0.047 m = full stroke).
        avoid_self_collisions: the IK keeps the arms off the body (chassis, torso, head) and off
            each other (mink collision-avoidance limits on those geom pairs).
        self_collision_margin: smallest distance (m) the IK leaves between such geoms.
        self_collision_detection: distance (m) below which a pair is constrained at all.
    """

    ik_iterations: int = 4
    arm_position_cost: float = 1.0
    arm_orientation_cost: float = 0.5
    torso_position_cost: float = 0.6
    torso_orientation_cost: float = 0.6
    posture_cost: float = 2e-3
    lm_damping: float = 1e-3
    chassis_max_speed: tuple[float, float, float] = (1.0, 1.0, 1.5)
    chassis_feedback: float = 20.0
    chassis_resync: tuple[float, float] = (0.05, 0.1)
    finger_speed: float = 0.12
    avoid_self_collisions: bool = True
    self_collision_margin: float = 0.015
    self_collision_detection: float = 0.06

    def __post_init__(self) -> None:
        if self.ik_iterations < 1:
            raise ValueError(f"controller.ik_iterations must be >= 1, got {self.ik_iterations}")
        if min(self.chassis_max_speed) <= 0 or self.finger_speed <= 0:
            raise ValueError("controller speed limits must be > 0")


# nominal posture: torso upright, elbows bent, forearms forward and a little down
NOMINAL_ARM = (-0.45, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0)
# an idle arm's posture: upper arm along the torso and a little out, forearm folded up; it stays
# >= 4 cm clear of the body (knee, thighs, chest) in every crouch and lean the experts use
TUCKED_ARM = (0.0, -0.3, 0.0, 2.0, 0.0, 0.0, 0.0)
# head tilted 0.5 rad down at reset: a level head sees nothing inside the policies' crop box on the
# first frame in 4 of 5 tasks (0-220 points at 84 px); tilted, it sees 1.5-3k points of the workspace
NOMINAL_HEAD = {"head_j1": 0.0, "head_j2": 0.5}


def nominal_joints() -> dict[str, float]:
    """Nominal torso and arm posture: the IK's posture target and, with :data:`NOMINAL_HEAD`, the
    robot's reset posture."""
    q = dict.fromkeys(R.TORSO_JOINTS, 0.0)
    for side in R.ARMS:
        q.update(dict(zip(R.arm_joints(side), NOMINAL_ARM)))
    return q


SETTLED = 5e-4  # m per control step: reachable() stops holding the targets below this motion
IK_SITES = {"torso": R.TORSO_SITE, "left_arm": R.TOOL_SITES["left"], "right_arm": R.TOOL_SITES["right"]}


def self_collision_groups(ik_model: mujoco.MjModel) -> list[tuple[list[int], list[int]]]:
    """Geom groups whose pairs the IK keeps apart: each arm vs the body, and arm vs arm.

    Groups follow the collision bits of :mod:`dspv2.sim.mjcf` (an arm's geoms sit on bodies named
    ``<side>_...``); mink drops parent-child and same-body pairs itself.
    """
    solid = [g for g in range(ik_model.ngeom) if ik_model.geom_contype[g]]
    name = lambda g: ik_model.body(int(ik_model.geom_bodyid[g])).name  # noqa: E731
    arm = {s: [g for g in solid if name(g).startswith(f"{s}_")] for s in R.ARMS}
    body = [g for g in solid if not any(g in a for a in arm.values())]
    return [(arm["left"], body), (arm["right"], body), (arm["left"], arm["right"])]


def project_torso_pose(T: np.ndarray) -> np.ndarray:
    """Nearest pose the 4-DoF torso can take: y = 0, orientation Ry(pitch) @ Rz(yaw)."""
    R_cmd = T[:3, :3]
    pitch = math.atan2(R_cmd[0, 2], R_cmd[2, 2])
    c, s = math.cos(pitch), math.sin(pitch)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    M = Ry.T @ R_cmd
    yaw = math.atan2(M[1, 0], M[0, 0])
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    out = np.eye(4)
    out[:3, :3] = Ry @ Rz
    out[0, 3], out[2, 3] = T[0, 3], T[2, 3]
    return out


def head_angles(R_top: np.ndarray, R_head_cmd: np.ndarray) -> tuple[float, float] | None:
    """Pan/tilt that point the head x axis along the command's (None if it points straight up/down)."""
    d = R_top.T @ R_head_cmd[:, 0]
    horiz = math.hypot(d[0], d[1])
    if horiz < 1e-6:
        return None
    return math.atan2(d[1], d[0]), math.atan2(-d[2], horiz)


def _site_T(data: mujoco.MjData, site_id: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.site_xmat[site_id].reshape(3, 3)
    T[:3, 3] = data.site_xpos[site_id]
    return T


class WholeBodyController:
    """Drives one robot in a compiled scene (``model``/``data``) from embodiment action vectors.

    Usage per control step: :meth:`set_action` once, then :meth:`apply_substep` before each of the
    ``n_substeps`` physics steps, then :meth:`read_state`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        control_dt: float,
        config: ControllerConfig | None = None,
        kinematics: R.S1Kinematics | None = None,
        embodiment: Embodiment | None = None,
    ) -> None:
        self.model, self.data = model, data
        self.cfg = config or ControllerConfig()
        self.kin = kinematics or R.S1Kinematics()
        self.emb = embodiment or get_embodiment("s1")
        self.control_dt = float(control_dt)
        self.slices = self.emb.slices()
        expected = {"chassis", "torso", "left_arm", "left_gripper", "right_arm", "right_gripper", "head"}
        if set(self.slices) != expected:
            raise ValueError(
                f"the simulated S1 needs components {sorted(expected)}, got {sorted(self.slices)}"
            )

        jid = lambda name: model.joint(name).id  # noqa: E731
        self.chassis_qadr = np.array([model.jnt_qposadr[jid(j)] for j in R.CHASSIS_JOINTS])
        self.chassis_act = np.array([model.actuator(f"act_{j}").id for j in R.CHASSIS_JOINTS])
        self.head_qadr = np.array([model.jnt_qposadr[jid(j)] for j in R.HEAD_JOINTS])
        self.head_act = np.array([model.actuator(f"act_{j}").id for j in R.HEAD_JOINTS])
        self.head_lim = np.array([[self.kin.limits[j].lo, self.kin.limits[j].hi] for j in R.HEAD_JOINTS])
        self.head_vmax = np.array([self.kin.limits[j].vmax for j in R.HEAD_JOINTS])
        self.finger_qadr = {
            s: np.array([model.jnt_qposadr[jid(j)] for j in R.finger_joints(s)]) for s in R.ARMS
        }
        self.gripper_act = {s: model.actuator(f"{s}_gripper").id for s in R.ARMS}
        self.site = {
            "base": model.site(R.BASE_SITE).id,
            "torso": model.site(R.TORSO_SITE).id,
            "left_arm": model.site(R.TOOL_SITES["left"]).id,
            "right_arm": model.site(R.TOOL_SITES["right"]).id,
            "head": model.site(R.HEAD_SITE).id,
        }

        # fixed-base IK copy: joints torso + both arms, world frame = base frame
        self.ik_model = R.build_ik_model(self.kin)
        self.ik_joints = [self.ik_model.joint(j).name for j in range(self.ik_model.njnt)]
        self.ik_sim_qadr = np.array([model.jnt_qposadr[jid(j)] for j in self.ik_joints])
        self.ik_act = np.array([model.actuator(f"act_{j}").id for j in self.ik_joints])
        self.ik_config = mink.Configuration(self.ik_model)
        cfg = self.cfg
        self.torso_task, self.arm_tasks = self._frame_tasks()
        self.posture_task = mink.PostureTask(self.ik_model, cost=cfg.posture_cost)
        nominal = nominal_joints()
        q_nom = np.zeros(self.ik_model.nq)
        for j, name in enumerate(self.ik_joints):
            q_nom[self.ik_model.jnt_qposadr[j]] = nominal[name]
        self.posture_task.set_target(q_nom)
        self.tasks = [self.torso_task, *self.arm_tasks.values(), self.posture_task]
        self.limits = [
            mink.ConfigurationLimit(self.ik_model, gain=0.95),
            mink.VelocityLimit(self.ik_model, {j: self.kin.limits[j].vmax for j in self.ik_joints}),
        ]
        if cfg.avoid_self_collisions:
            self.limits.append(
                mink.CollisionAvoidanceLimit(
                    self.ik_model,
                    self_collision_groups(self.ik_model),
                    minimum_distance_from_collisions=cfg.self_collision_margin,
                    collision_detection_distance=cfg.self_collision_detection,
                )
            )
        # the IK model's head and fingers have no joints; they are posed each step like the robot's
        # (head pan/tilt, finger travel) so that the collision limits see where they really are
        ik = self.ik_model
        self.ik_head_bodies = (ik.body("head_pan").id, ik.body("head_tilt").id)
        self.ik_fingers = {
            s: [(ik.body(f"{s}_finger_{x}").id, sign) for x, sign in (("a", 1.0), ("b", -1.0))]
            for s in R.ARMS
        }
        self.ik_top_body = self.ik_model.body("torso_link4").id
        self._settle: tuple | None = None  # lazily built solver state of reachable()
        self.ik_time_ms: deque[float] = deque(maxlen=5000)  # recent IK times per control step
        self.reset()

    # ------------------------------------------------------------------------------- state
    def chassis_world(self) -> np.ndarray:
        """Measured (x, y, yaw) of the base in the world."""
        q = self.data.qpos[self.chassis_qadr]
        return np.array([q[0], q[1], geometry.wrap_angle(q[2])], dtype=np.float64)

    def T_world_base(self) -> np.ndarray:
        return _site_T(self.data, self.site["base"])

    def gripper_opening(self, side: str) -> float:
        q = self.data.qpos[self.finger_qadr[side]]
        return float(np.clip(q.mean() / self.kin.finger_travel, 0.0, 1.0))

    def component_poses(self) -> dict[str, np.ndarray]:
        """FK 4x4 poses of torso, arms (tool points) and head relative to the base."""
        T_base_inv = geometry.invert_transform(self.T_world_base())
        return {
            name: T_base_inv @ _site_T(self.data, self.site[name])
            for name in ("torso", "left_arm", "right_arm", "head")
        }

    def read_state(self) -> np.ndarray:
        """The state vector in the embodiment layout (chassis = measured delta into this frame)."""
        state = np.zeros(self.emb.dim, dtype=np.float64)
        state[self.slices["chassis"]] = geometry.se2_delta(self._world_at_step_start, self.chassis_world())
        for name, T in self.component_poses().items():
            state[self.slices[name]] = geometry.matrix_to_pose(T)
        for side in R.ARMS:
            state[self.slices[f"{side}_gripper"]] = self.gripper_opening(side)
        return self.emb.standardize(state)

    # ------------------------------------------------------------------------------- reset
    def reset(self) -> None:
        """Adopt the current (just reset) joint positions as targets; no motion pending."""
        d = self.data
        q = np.zeros(self.ik_model.nq)
        q[self.ik_model.jnt_qposadr] = d.qpos[self.ik_sim_qadr]
        self.ik_config.update(q)
        self.q_prev = q[self.ik_model.jnt_qposadr].copy()
        self.q_goal = self.q_prev.copy()
        self.head_prev = d.qpos[self.head_qadr].copy()
        self.head_goal = self.head_prev.copy()
        world = self.chassis_world()
        self._world_at_step_start = world
        self.chassis_start = world.copy()
        self.chassis_goal = world.copy()
        self._chassis_diff = np.zeros(3)
        self._chassis_ff = np.zeros(3)
        self.finger_ctrl = {s: float(d.qpos[self.finger_qadr[s]].mean()) for s in R.ARMS}
        self.finger_goal = dict(self.finger_ctrl)
        self._write_ctrl(0.0)
        d.ctrl[self.chassis_act] = 0.0

    # ------------------------------------------------------------------------------- command
    def validate_action(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.emb.dim,):
            raise ValueError(
                f"action must have shape ({self.emb.dim},) in the {self.emb.name} layout "
                f"{[(n, s.stop - s.start) for n, s in self.slices.items()]}, got shape {a.shape}"
            )
        bad = ~np.isfinite(a)
        if bad.any():
            names = sorted({n for n, s in self.slices.items() if bad[s].any()})
            raise ValueError(f"action has non-finite values (NaN/inf) in component(s) {names}")
        return a

    def set_action(self, action: np.ndarray) -> None:
        """Plan this control step: chassis goal, IK joint goals, head and gripper goals."""
        a = self.validate_action(action)
        cfg, dt = self.cfg, self.control_dt
        s = self.slices
        # chassis: compose onto the internal target, or onto the measured pose after a big drift
        measured = self.chassis_world()
        self._world_at_step_start = measured
        drift = self.chassis_goal - measured
        if (
            math.hypot(drift[0], drift[1]) > cfg.chassis_resync[0]
            or abs(geometry.wrap_angle(drift[2])) > cfg.chassis_resync[1]
        ):
            self.chassis_goal = measured.copy()
        limit = np.asarray(cfg.chassis_max_speed) * dt
        delta = np.clip(a[s["chassis"]], -limit, limit)
        self.chassis_start = self.chassis_goal.copy()
        self.chassis_goal = geometry.se2_compose(self.chassis_start, delta)
        self._chassis_diff = self.chassis_goal - self.chassis_start
        self._chassis_diff[2] = geometry.wrap_angle(self._chassis_diff[2])
        self._chassis_ff = self._chassis_diff / dt

        # torso + arms: whole-body differential IK on the fixed-base copy
        T_torso = project_torso_pose(geometry.pose_to_matrix(a[s["torso"]]))
        self.torso_task.set_target(mink.SE3.from_matrix(T_torso))
        for side in R.ARMS:
            self.arm_tasks[side].set_target(
                mink.SE3.from_matrix(geometry.pose_to_matrix(a[s[f"{side}_arm"]]))
            )
        self.q_prev = self.q_goal.copy()
        self._pose_ik_head_and_fingers()
        sub_dt = dt / cfg.ik_iterations
        t0 = time.perf_counter()
        for _ in range(cfg.ik_iterations):
            try:
                v = mink.solve_ik(
                    self.ik_config, self.tasks, sub_dt, "daqp", damping=1e-6, limits=self.limits
                )
            except mink.NoSolutionFound:
                break
            self.ik_config.integrate_inplace(v, sub_dt)
        self.ik_time_ms.append((time.perf_counter() - t0) * 1e3)
        self.q_goal = self.ik_config.q[self.ik_model.jnt_qposadr].copy()

        # head: closed-form pan/tilt for the commanded pointing direction, given the solved torso
        self.head_prev = self.head_goal.copy()
        R_top = self.ik_config.data.xmat[self.ik_top_body].reshape(3, 3)
        angles = head_angles(R_top, geometry.quat_to_matrix(a[s["head"]][3:7]))
        if angles is not None:
            step = self.head_vmax * dt
            target = np.clip(np.asarray(angles), self.head_lim[:, 0], self.head_lim[:, 1])
            self.head_goal = self.head_prev + np.clip(target - self.head_prev, -step, step)

        for side in R.ARMS:
            opening = float(np.clip(a[s[f"{side}_gripper"]][0], 0.0, 1.0))
            self.finger_goal[side] = opening * self.kin.finger_travel

    def _frame_tasks(self) -> tuple[mink.FrameTask, dict[str, mink.FrameTask]]:
        """The IK's frame tasks: the torso frame and both tool points, with the configured weights."""
        cfg = self.cfg
        torso = mink.FrameTask(
            R.TORSO_SITE,
            "site",
            cfg.torso_position_cost,
            cfg.torso_orientation_cost,
            lm_damping=cfg.lm_damping,
        )
        arms = {
            side: mink.FrameTask(
                R.TOOL_SITES[side],
                "site",
                cfg.arm_position_cost,
                cfg.arm_orientation_cost,
                lm_damping=cfg.lm_damping,
            )
            for side in R.ARMS
        }
        return torso, arms

    def tool_in_torso(self, side: str, arm_joints: tuple[float, ...]) -> np.ndarray:
        """4x4 pose of a tool point in the torso frame for these arm joint values (torso-independent)."""
        data = mujoco.MjData(self.ik_model)
        for name, value in zip(R.arm_joints(side), arm_joints):
            data.qpos[self.ik_model.jnt_qposadr[self.ik_model.joint(name).id]] = value
        mujoco.mj_kinematics(self.ik_model, data)
        T_torso = _site_T(data, self.ik_model.site(R.TORSO_SITE).id)
        return geometry.invert_transform(T_torso) @ _site_T(data, self.ik_model.site(R.TOOL_SITES[side]).id)

    def reachable(
        self,
        torso: np.ndarray,
        arms: dict[str, np.ndarray],
        parked: dict[str, np.ndarray] | None = None,
        path: list[tuple[np.ndarray, dict[str, np.ndarray]]] | None = None,
        settle_steps: int = 15,
    ) -> list[dict[str, np.ndarray]]:
        """The poses the robot passes through (base-frame 4x4 of ``torso``, ``left_arm``, ``right_arm``,
        one dict per control step) when it is commanded along ``path`` (one ``(torso, arms)`` target
        per control step) and then holds these targets until it settles (at most ``settle_steps``
        more steps): the online IK itself (weights, joint and velocity limits, self-collision
        margins) run kinematically from the current joint targets, one solve per control step.

        ``arms`` maps ``"left"`` / ``"right"`` to tool targets; an arm in ``parked`` (a pose in the
        torso frame) holds that pose relative to the torso instead. Reachable targets are met (to
        ~1 mm); for the others the torso yields first, as on the robot. Commanding the returned
        poses step by step is commanding a motion the robot really makes, in the branch it really
        takes (a far unreachable goal reached in one jump can settle elsewhere, e.g. with a
        straight elbow). Scripted experts use this so that their commands are reachable.
        """
        if self._settle is None:
            cfg = self.cfg
            torso_task, arm_tasks = self._frame_tasks()
            # a parked arm holds its pose in the torso frame (its error does not pull the torso)
            parked_tasks = {
                side: mink.RelativeFrameTask(
                    R.TOOL_SITES[side],
                    "site",
                    R.TORSO_SITE,
                    "site",
                    cfg.arm_position_cost,
                    cfg.arm_orientation_cost,
                    lm_damping=cfg.lm_damping,
                )
                for side in R.ARMS
            }
            self._settle = (mink.Configuration(self.ik_model), torso_task, arm_tasks, parked_tasks)
        config, torso_task, arm_tasks, parked_tasks = self._settle
        config.update(self.ik_config.q.copy())
        parked = parked or {}
        for side, rel in parked.items():
            parked_tasks[side].set_target(mink.SE3.from_matrix(rel))
        tasks = [
            torso_task,
            *(arm_tasks[s] for s in R.ARMS if s in arms),
            *(parked_tasks[s] for s in R.ARMS if s in parked),
            self.posture_task,
        ]
        dt = self.control_dt / self.cfg.ik_iterations

        def solve(T_torso: np.ndarray, T_arms: dict[str, np.ndarray]) -> None:
            """One control step of the online IK (``ik_iterations`` sub-steps)."""
            torso_task.set_target(mink.SE3.from_matrix(project_torso_pose(T_torso)))
            for side, T in T_arms.items():
                arm_tasks[side].set_target(mink.SE3.from_matrix(T))
            for _ in range(self.cfg.ik_iterations):
                try:
                    v = mink.solve_ik(config, tasks, dt, "daqp", damping=1e-6, limits=self.limits)
                except mink.NoSolutionFound:
                    return
                config.integrate_inplace(v, dt)

        sites = {name: self.ik_model.site(site).id for name, site in IK_SITES.items()}

        def poses() -> dict[str, np.ndarray]:
            return {name: _site_T(config.data, i) for name, i in sites.items()}

        out = []
        for T_torso, T_arms in path or []:
            solve(T_torso, T_arms)
            out.append(poses())
        for _ in range(settle_steps):
            before = out[-1] if out else poses()
            solve(torso, arms)
            out.append(poses())
            if max(np.linalg.norm(out[-1][n][:3, 3] - before[n][:3, 3]) for n in sites) < SETTLED:
                break
        return out

    def _pose_ik_head_and_fingers(self) -> None:
        """Copy the head angles and finger travel into the IK model's rigid head and finger bodies."""
        ik = self.ik_model
        pan, tilt = self.head_goal
        ik.body_quat[self.ik_head_bodies[0]] = (math.cos(pan / 2), 0.0, 0.0, math.sin(pan / 2))
        ik.body_quat[self.ik_head_bodies[1]] = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)
        for side, fingers in self.ik_fingers.items():
            travel = float(self.data.qpos[self.finger_qadr[side]].mean())
            for body, sign in fingers:
                ik.body_pos[body, 1] = sign * travel
        self.ik_config.update()

    def apply_substep(self, frac: float, sub_dt: float) -> None:
        """Actuator commands at fraction ``frac`` in (0, 1] of the control step (hot path: scalar math)."""
        self._write_ctrl(frac)
        ctrl = self.data.ctrl
        step = self.cfg.finger_speed * sub_dt
        for side in R.ARMS:
            cur = self.finger_ctrl[side]
            cur += min(max(self.finger_goal[side] - cur, -step), step)
            self.finger_ctrl[side] = cur
            ctrl[self.gripper_act[side]] = cur
        # chassis: feed-forward planned velocity + feedback on the planned pose (world axes)
        err = self.chassis_start + frac * self._chassis_diff - self.data.qpos[self.chassis_qadr]
        err[2] = (err[2] + math.pi) % (2 * math.pi) - math.pi
        ctrl[self.chassis_act] = self._chassis_ff + self.cfg.chassis_feedback * err

    def _write_ctrl(self, frac: float) -> None:
        d = self.data
        d.ctrl[self.ik_act] = self.q_prev + frac * (self.q_goal - self.q_prev)
        d.ctrl[self.head_act] = self.head_prev + frac * (self.head_goal - self.head_prev)
