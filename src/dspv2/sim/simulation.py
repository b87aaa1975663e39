"""One compiled scene (robot + room + task elements), its controller, and physics-state queries.

The gymnasium environment (:mod:`dspv2.sim.env`) wraps this; tasks read object poses and
contacts through it to compute their stage flags from the physics state alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from dspv2 import geometry
from dspv2.sim import robot as R
from dspv2.sim.controller import NOMINAL_HEAD, ControllerConfig, WholeBodyController, nominal_joints
from dspv2.sim.mjcf import SceneBuilder


@dataclass
class SimConfig:
    """Physics and control timing.

    Args:
        control_hz: rate of the action vector (the paper's robot runs its policy at 10 Hz-ish).
        physics_dt: MuJoCo timestep (2 ms: fast and stable for the stiff grasp contacts).
        offscreen_size: largest rendered image side (the GL offscreen buffer).
        controller: whole-body controller settings.
    """

    control_hz: float = 10.0
    physics_dt: float = 0.002
    offscreen_size: int = 256
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        if self.control_hz <= 0 or self.physics_dt <= 0:
            raise ValueError("control_hz and physics_dt must be > 0")
        n = 1.0 / (self.control_hz * self.physics_dt)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(
                f"1 / (control_hz * physics_dt) must be a whole number of substeps, got {n:.4f} "
                f"(control_hz={self.control_hz}, physics_dt={self.physics_dt})"
            )

    @property
    def n_substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.physics_dt))

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz


class Simulation:
    """Compiled model + data + whole-body controller for one scene."""

    def __init__(self, scene: SceneBuilder, config: SimConfig | None = None) -> None:
        self.cfg = config or SimConfig()
        self.model = scene.compile()
        self.data = mujoco.MjData(self.model)
        self.controller = WholeBodyController(self.model, self.data, self.cfg.control_dt, self.cfg.controller)
        self._jq = {self.model.joint(j).name: self.model.jnt_qposadr[j] for j in range(self.model.njnt)}
        self.step_count = 0

    # ------------------------------------------------------------------------------- robot
    def set_robot_start(
        self,
        chassis_world: Iterable[float],
        joints: dict[str, float] | None = None,
        gripper_opening: float = 1.0,
    ) -> None:
        """Place the robot at reset: chassis (x, y, yaw), joint positions (default nominal), grippers."""
        x, y, yaw = (float(v) for v in chassis_world)
        q = self.data.qpos
        for name, value in zip(R.CHASSIS_JOINTS, (x, y, yaw)):
            q[self._jq[name]] = value
        for name, value in {**nominal_joints(), **NOMINAL_HEAD, **(joints or {})}.items():
            q[self._jq[name]] = value
        travel = float(np.clip(gripper_opening, 0, 1)) * self.controller.kin.finger_travel
        for side in R.ARMS:
            for name in R.finger_joints(side):
                q[self._jq[name]] = travel

    def set_free_body_pose(self, body: str, pos: Iterable[float], yaw: float = 0.0) -> None:
        """Reset-time placement of a free object (only called from a task's ``reset``)."""
        jnt = self.model.body(body).jntadr[0]
        if jnt < 0 or self.model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"body {body!r} has no free joint")
        adr = self.model.jnt_qposadr[jnt]
        self.data.qpos[adr : adr + 3] = list(pos)
        self.data.qpos[adr + 3 : adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]  # wxyz
        dadr = self.model.jnt_dofadr[jnt]
        self.data.qvel[dadr : dadr + 6] = 0.0

    def reset_data(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.step_count = 0

    def finish_reset(self, settle_time: float) -> None:
        """Forward kinematics, controller sync, and a short hold so objects come to rest."""
        mujoco.mj_forward(self.model, self.data)
        self.controller.reset()
        hold = self.controller.read_state()
        hold[self.controller.slices["chassis"]] = 0.0
        for _ in range(round(settle_time * self.cfg.control_hz)):
            self.step(hold)
        self.controller.reset()
        self.step_count = 0

    # ------------------------------------------------------------------------------- stepping
    def step(self, action: np.ndarray) -> None:
        """One control step: plan with the controller, then run the physics substeps."""
        ctrl = self.controller
        ctrl.set_action(action)
        n = self.cfg.n_substeps
        dt = self.cfg.physics_dt
        for k in range(n):
            ctrl.apply_substep((k + 1) / n, dt)
            mujoco.mj_step(self.model, self.data)
        self.step_count += 1

    # ------------------------------------------------------------------------------- queries
    def body_pose(self, body: str) -> np.ndarray:
        """World 4x4 pose of a body."""
        b = self.model.body(body).id
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def body_velocity(self, body: str) -> np.ndarray:
        """(6,) linear (world) and angular velocity of a body's frame."""
        out = np.zeros(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self.model.body(body).id, out, 0
        )
        return np.concatenate([out[3:], out[:3]])

    def geoms_of(self, *bodies: str, subtree: bool = False) -> frozenset[int]:
        """Geom ids belonging to the given bodies (optionally their whole subtrees)."""
        ids = {self.model.body(b).id for b in bodies}
        if subtree:
            ids = {i for i in range(self.model.nbody) if self._root_in(i, ids)}
        return frozenset(int(g) for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in ids)

    def _root_in(self, body: int, roots: set[int]) -> bool:
        while True:
            if body in roots:
                return True
            if body == 0:
                return False
            body = int(self.model.body_parentid[body])

    def contact_pairs(self) -> set[tuple[int, int]]:
        """Geom pairs in (penetrating or touching) contact now, each pair sorted."""
        n = self.data.ncon
        if n == 0:
            return set()
        geom = self.data.contact.geom[:n]
        dist = self.data.contact.dist[:n]
        return {(int(min(a, b)), int(max(a, b))) for (a, b), d in zip(geom, dist) if d <= 1e-4}

    @staticmethod
    def touching(pairs: set[tuple[int, int]], a: frozenset[int], b: frozenset[int]) -> bool:
        return any((g1 in a and g2 in b) or (g1 in b and g2 in a) for g1, g2 in pairs)

    def base_world(self) -> np.ndarray:
        return self.controller.chassis_world()

    def T_world_base(self) -> np.ndarray:
        return self.controller.T_world_base()

    def to_base(self, T_world: np.ndarray) -> np.ndarray:
        return geometry.invert_transform(self.T_world_base()) @ T_world

    @property
    def time(self) -> float:
        return float(self.data.time)
