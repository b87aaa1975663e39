"""Deliver (DSPv2 §Tasks): grasp a water bottle from a low table and stand it upright on a counter
elsewhere in the room.

Scene (randomized per episode; sizes from ``reference/robots_reference.md`` §4):

- the robot starts near the origin (±0.1 m, ±0.25 rad);
- a low coffee table (0.9 x 0.5 m, top at 0.40-0.50 m) 1.3-1.7 m ahead, ±0.3 m lateral, its yaw
  ±0.3 rad off the robot's heading; the bottle (500 ml PET: Ø 6.7 cm, 21.5 cm tall with the cap,
  0.52 kg, free body) stands upright 8-16 cm behind the table's near edge, ±0.25 m along it, at a
  random yaw;
- a kitchen counter (1.2 x 0.55 m cabinet, top at 0.86-0.92 m) 1.8-2.4 m from the start at a
  bearing of 80-150 deg to the left or right (so the robot turns and drives with the bottle), its
  front facing the start ±0.3 rad; a round target mat (Ø 16 cm, visual only) on its top, 15-25 cm
  behind the front edge and ±0.35 m along it.

Heights are randomized without recompiling: table and counter are mocap bodies whose legs /
cabinet reach below the floor, raised or lowered at reset.

Stage (physics only): ``success`` = the bottle rests on the counter top (touching it, not the floor,
no robot part touching it: released), upright (tilt < 15 deg), its axis within 8 cm of the target
centre, slower than 5 cm/s.

Failures (episode ends): the bottle touches the floor; it tips over (> 45 deg); it is dropped
(after it was lifted it touches nothing and falls faster than 0.5 m/s: let go in mid-air).

Variant ``color`` (DSPv2 "Object Color"): the bottle body, label and cap take colours never used in
training. Training colours (the original task, every episode): body light blue
``BOTTLE_COLORS["train"]``; ``color`` uses ``BOTTLE_COLORS["color"]`` (orange body, green cap,
purple label).

Expert: drives up to the table edge facing it, crouches and leans (knee-fold + lean) and grasps the
bottle from the side with the right gripper (approach horizontal, pitched 12-20 deg down, fingers
closing horizontally above the centre of mass), lifts, backs away while standing up, raises the
bottle above counter height, turns and drives to the counter, drives up to it with the bottle held
over the top, lowers it onto the target mat, opens and withdraws.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from dspv2 import geometry
from dspv2.sim.tasks import register_task
from dspv2.sim.tasks.base import (
    Carried,
    Expert,
    SceneBuilder,
    Simulation,
    Task,
    TaskStatus,
    add_table,
    frame_from_x,
    geom,
    planar_frame,
    raised,
    rot2d,
    static_body,
    sub,
)


@dataclass(frozen=True)
class BottleSpec:
    """A 500 ml PET water bottle (m, kg); origin at the bottom centre, z up the axis."""

    radius: float = 0.0335  # Ø 6.7 cm
    body_height: float = 0.170  # the straight cylindrical part
    shoulder_radius: float = 0.024
    shoulder_height: float = 0.025
    neck_radius: float = 0.0145  # the cap
    neck_height: float = 0.020
    mass: float = 0.52
    label_low: float = 0.060  # label band (visual), height range on the body
    label_high: float = 0.125

    @property
    def height(self) -> float:
        return self.body_height + self.shoulder_height + self.neck_height


@dataclass(frozen=True)
class FurnitureSpec:
    table_length: float = 0.9  # along the near edge
    table_depth: float = 0.5
    table_height: tuple[float, float] = (0.40, 0.50)
    table_thickness: float = 0.03
    table_leg: float = 0.04
    counter_length: float = 1.2
    counter_depth: float = 0.55
    counter_height: tuple[float, float] = (0.86, 0.92)
    counter_slab: float = 0.03  # worktop thickness
    counter_overhang: float = 0.02  # worktop beyond the cabinet front
    below_floor: float = 0.08  # legs / cabinet extend this far below the floor at the lowest height


# RGBA per part. Training colours: the original task uses "train" in every episode; the "color"
# variant uses "color", whose every part differs from training (asserted in the tests).
BOTTLE_COLORS: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "train": {
        "body": (0.55, 0.78, 0.95, 1.0),  # light blue (tinted PET)
        "label": (0.10, 0.35, 0.80, 1.0),  # dark blue label
        "cap": (0.95, 0.95, 0.95, 1.0),  # white cap
    },
    "color": {
        "body": (0.95, 0.50, 0.10, 1.0),  # orange
        "label": (0.55, 0.15, 0.60, 1.0),  # purple label
        "cap": (0.10, 0.65, 0.20, 1.0),  # green cap
    },
}

TARGET_RADIUS = 0.08  # bottle axis within this distance of the mat centre
MAT_RADIUS = 0.08
UPRIGHT_DEG = 15.0
DROP_HEIGHT = 0.03  # landing this far below where the robot let go = dropped, not put down
TIPPED_DEG = 45.0


@register_task
class Deliver(Task):
    name = "Deliver"
    stages = ("success",)
    variants = ("color",)
    max_steps = 500
    tracked_objects = ("bottle",)

    bottle = BottleSpec()
    furniture = FurnitureSpec()

    @property
    def colors(self) -> dict[str, tuple[float, float, float, float]]:
        return BOTTLE_COLORS["color" if self.variant == "color" else "train"]

    # ------------------------------------------------------------------------------- build
    def build(self, scene: SceneBuilder) -> None:
        f, b = self.furniture, self.bottle
        wood = scene.material("lowtable_wood", (0.50, 0.34, 0.22, 1))
        legs = scene.material("lowtable_leg", (0.28, 0.20, 0.14, 1))
        cabinet = scene.material("counter_cabinet", (0.85, 0.84, 0.80, 1))
        worktop = scene.material("counter_top", (0.35, 0.36, 0.38, 1))
        mat = scene.material("deliver_mat", (0.90, 0.75, 0.25, 1))
        # furniture are static bodies (placed and raised/lowered at reset); the reference
        # heights below are the lowest ones, so the legs / cabinet always reach the floor
        h0 = f.table_height[0]
        add_table(
            scene,
            "low_table",
            f.table_depth,
            f.table_length,
            h0,
            f.table_thickness,
            f.table_leg,
            wood,
            legs,
            leg_bottom=-f.below_floor,
        )
        c0 = f.counter_height[0]
        counter = static_body(scene, "counter")
        slab = (f.counter_depth / 2, f.counter_length / 2, f.counter_slab / 2)
        geom(
            counter,
            "counter_top",
            "box",
            slab,
            pos=(0, 0, c0 - f.counter_slab / 2),
            material=worktop,
            friction=(0.8, 0.005, 0.0001),
        )
        cab_top, cab_bot = c0 - f.counter_slab, -f.below_floor
        cab = (
            (f.counter_depth - f.counter_overhang) / 2,
            f.counter_length / 2 - 0.01,
            (cab_top - cab_bot) / 2,
        )
        geom(
            counter,
            "counter_cabinet",
            "box",
            cab,
            pos=(f.counter_overhang / 2, 0, (cab_top + cab_bot) / 2),
            material=cabinet,
        )
        target = static_body(scene, "deliver_target")
        geom(
            target,
            "deliver_mat",
            "cylinder",
            (MAT_RADIUS, 0.0006),
            solid=False,
            pos=(0, 0, 0.0008),
            material=mat,
        )
        # the bottle: a free body (body cylinder, shoulder, cap); most of the mass is the water
        col = self.colors
        body_mat = scene.material("bottle_body", col["body"])
        label_mat = scene.material("bottle_label", col["label"])
        cap_mat = scene.material("bottle_cap", col["cap"])
        bottle = sub(scene.worldbody, "body", name="bottle", pos=(0, 0, 0))
        sub(bottle, "freejoint", name="bottle")
        friction = (1.0, 0.005, 0.0001)
        z_shoulder, z_cap = b.body_height, b.body_height + b.shoulder_height
        for name, radius, z0, height, mass, material in (
            ("bottle_body", b.radius, 0.0, b.body_height, b.mass - 0.04, body_mat),
            ("bottle_shoulder", b.shoulder_radius, z_shoulder, b.shoulder_height, 0.03, body_mat),
            ("bottle_cap", b.neck_radius, z_cap, b.neck_height, 0.01, cap_mat),
        ):
            geom(
                bottle,
                name,
                "cylinder",
                (radius, height / 2),
                pos=(0, 0, z0 + height / 2),
                mass=mass,
                material=material,
                friction=friction,
            )
        label = (b.radius + 0.0008, (b.label_high - b.label_low) / 2)
        geom(
            bottle,
            "bottle_label",
            "cylinder",
            label,
            solid=False,
            pos=(0, 0, (b.label_high + b.label_low) / 2),
            material=label_mat,
        )

    def bind(self, sim: Simulation) -> None:
        self.bind_common(sim)
        self.bottle_geoms = sim.geoms_of("bottle")
        self.table_geoms = sim.geoms_of("low_table")
        self.counter_geoms = sim.geoms_of("counter")
        self.counter_top_geom = frozenset({sim.model.geom("counter_top").id})

    # ------------------------------------------------------------------------------- episode
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        f = self.furniture
        start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-0.25, 0.25)])
        sim.set_robot_start(start)
        heading = np.array([math.cos(start[2]), math.sin(start[2])])
        left = np.array([-heading[1], heading[0]])
        # low table ahead; its local x points away from the robot (near edge at x = -depth/2)
        table_xy = start[:2] + rng.uniform(1.3, 1.7) * heading + rng.uniform(-0.3, 0.3) * left
        table_yaw = start[2] + rng.uniform(-0.3, 0.3)
        self.table_height = float(rng.uniform(*f.table_height))
        # counter at a bearing of 80-150 deg to a random side; its local x points away from its front
        side = float(rng.choice((-1.0, 1.0)))
        bearing = start[2] + side * rng.uniform(math.radians(80), math.radians(150))
        dist = rng.uniform(1.8, 2.4)
        counter_xy = start[:2] + dist * np.array([math.cos(bearing), math.sin(bearing)])
        counter_yaw = bearing + rng.uniform(-0.3, 0.3)  # front (local -x) faces the start
        self.counter_height = float(rng.uniform(*f.counter_height))
        self.place_static(sim, "low_table", table_xy, table_yaw, self.table_height - f.table_height[0])
        self.place_static(sim, "counter", counter_xy, counter_yaw, self.counter_height - f.counter_height[0])
        # target mat on the worktop: 15-25 cm behind the front edge, +-0.35 m along it
        depth_in = rng.uniform(0.15, 0.25)
        t_local = np.array([-f.counter_depth / 2 + depth_in, rng.uniform(-0.35, 0.35)])
        self.target_xy = counter_xy + rot2d(counter_yaw) @ t_local
        self.place_static(sim, "deliver_target", self.target_xy, counter_yaw, self.counter_height)
        # bottle upright on the table, 8-16 cm behind the near edge, +-0.25 m along it
        b_local = np.array([-f.table_depth / 2 + rng.uniform(0.08, 0.16), rng.uniform(-0.25, 0.25)])
        bottle_xy = table_xy + rot2d(table_yaw) @ b_local
        sim.set_free_body_pose(
            "bottle", (bottle_xy[0], bottle_xy[1], self.table_height + 0.001), rng.uniform(-math.pi, math.pi)
        )
        self.table_pose = np.array([table_xy[0], table_xy[1], table_yaw])
        self.counter_pose = np.array([counter_xy[0], counter_xy[1], counter_yaw])
        self.carry = Carried()

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        return {
            "bottle": sim.body_pose("bottle"),
            "bottle_spec": self.bottle,
            "table_pose": self.table_pose.copy(),
            "table_height": self.table_height,
            "table_depth": self.furniture.table_depth,
            "counter_pose": self.counter_pose.copy(),
            "counter_height": self.counter_height,
            "counter_depth": self.furniture.counter_depth,
            "target_xy": self.target_xy.copy(),
        }

    def evaluate(self, sim: Simulation) -> TaskStatus:
        pairs = sim.contact_pairs()
        touch = lambda g: sim.touching(pairs, self.bottle_geoms, g)  # noqa: E731
        on_table, on_counter, on_floor, by_robot = (
            touch(self.table_geoms),
            touch(self.counter_top_geom),
            touch(self.floor_geoms),
            touch(self.robot_geoms),
        )
        T = sim.body_pose("bottle")
        upright = float(T[2, 2])
        vel = sim.body_velocity("bottle")[:3]
        held = self.held(pairs, self.bottle_geoms)
        bottom = float(T[2, 3])
        self.carry.update(
            sim.step_count, held and not on_table and bottom > self.table_height + 0.02, by_robot, bottom
        )
        in_target = float(np.linalg.norm(T[:2, 3] - self.target_xy)) <= TARGET_RADIUS
        success = (
            self.carry.released  # grasped, lifted off the table and let go
            and on_counter
            and not on_floor
            and upright > math.cos(math.radians(UPRIGHT_DEG))
            and bottom > self.counter_height - 0.01
            and in_target
            and float(np.linalg.norm(vel)) < 0.05
        )
        failure = None
        if on_floor:
            failure = "bottle fell to the floor"
        elif upright < math.cos(math.radians(TIPPED_DEG)):
            failure = "bottle tipped over"
        elif self.carry.released and (
            (not (on_table or on_counter) and vel[2] < -0.5)
            or (on_counter and self.carry.fall(bottom) > DROP_HEIGHT)
        ):
            failure = "bottle dropped (released in mid-air)"
        return TaskStatus({"success": success}, failure)

    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> DeliverExpert:
        return DeliverExpert(env, rng, **kwargs)


class DeliverExpert(Expert):
    """Right-hand side grasp, carry, upright placement; see the module docstring.

    Plans from the bottle's true pose, re-planning from the measured base pose before each contact
    phase; after the grasp the bottle's pose in the hand is measured, so the placement is computed
    for the bottle itself (slip in the grasp does not shift the placement).

    Args:
        noise: smooth action-noise scale (see :class:`~dspv2.sim.expert.Expert`).
        jitter: randomize the plan (stand-offs, approach pitch, grasp height, speeds, timing).
        place_offset: (x, y) metres added to the placement target in the world (tests use it to
            miss the target on purpose).
        release_height: bottle bottom above the worktop (m) when the gripper opens.
    """

    arm = "right"

    def __init__(
        self,
        env: Any,
        rng: np.random.Generator,
        noise: float = 0.5,
        jitter: bool = True,
        place_offset: tuple[float, float] = (0.0, 0.0),
        release_height: float = 0.004,
    ) -> None:
        super().__init__(env, rng, noise, jitter)
        u = self.draw
        self.edge_standoff = u(0.38, 0.42)  # base centre to the table's near edge when grasping
        self.lateral = u(-0.21, -0.17)  # bottle y in the base frame (in front of the right shoulder)
        self.pitch = u(0.21, 0.35)  # approach pitched down from horizontal (rad)
        self.grasp_frac = u(0.52, 0.60)  # pad centre height / bottle body height
        self.grasp_depth = u(-0.005, 0.008)  # pad centre past the bottle axis along the approach
        self.crouch = u(0.68, 0.76)
        self.lean = u(0.38, 0.48)
        self.speed = u(0.40, 0.55)
        self.backoff = u(0.45, 0.55)
        self.carry_x = u(0.50, 0.54)
        self.clearance = u(0.05, 0.07)  # bottle bottom above the worktop while approaching it
        self.counter_standoff = u(0.35, 0.39)  # base centre to the counter front when placing
        self.place_lean = u(0.12, 0.22)
        self.place_offset = np.asarray(place_offset, float)
        self.release_height = float(release_height)

    # ------------------------------------------------------------------------------- helpers
    def _tool_rotation(self) -> np.ndarray:
        """Approach along base x pitched down; fingers close along base y; z = x × y (up-ish)."""
        return frame_from_x(np.array([math.cos(self.pitch), 0.0, -math.sin(self.pitch)]))

    def _grasp_pose(self, T_base_bottle: np.ndarray, back: float = 0.0, up: float = 0.0) -> np.ndarray:
        """Tool pose (base frame) whose pad centre is on the bottle axis at the grasp height."""
        b: BottleSpec = self.task.bottle
        R_tool = self._tool_rotation()
        a = R_tool[:, 0]
        pad = T_base_bottle[:3, 3] + np.array([0.0, 0.0, self.grasp_frac * b.body_height])
        pad = pad + self.grasp_depth * a
        T = np.eye(4)
        T[:3, :3] = R_tool
        T[:3, 3] = pad - (self.kin.pad_centre - self.kin.tool_offset) * a - back * a + np.array([0, 0, up])
        return T

    def _bottle_base(self) -> np.ndarray:
        return self.world_to_base(self.sim.body_pose("bottle"))

    def _tool_for_bottle(self, T_base_bottle_goal: np.ndarray) -> np.ndarray:
        """Tool pose that puts the bottle (as it sits in the hand now) at the given base-frame pose."""
        T = T_base_bottle_goal @ self.T_bottle_tool
        T[:3, :3] = self._tool_rotation()  # keep the hand's orientation (bottle stays upright)
        return T

    # ------------------------------------------------------------------------------- script
    def script(self) -> Iterator[None]:
        info = self.task.privileged(self.sim)
        T_wb = info["bottle"]
        b: BottleSpec = info["bottle_spec"]
        arm = f"{self.arm}_arm"
        grip = f"{self.arm}_gripper"
        self.look_at(T_wb[:3, 3] + np.array([0, 0, b.height / 2]))
        # 1. stop facing the table (perpendicular to its near edge), bottle in front of the right shoulder
        tx, ty, tyaw = info["table_pose"]
        R_t = rot2d(tyaw)
        b_local = R_t.T @ (T_wb[:2, 3] - np.array([tx, ty]))  # bottle in table coordinates
        behind_edge = b_local[0] + info["table_depth"] / 2
        ahead = self.edge_standoff + behind_edge
        goal_xy = T_wb[:2, 3] - R_t @ np.array([ahead, self.lateral])
        goal = np.array([goal_xy[0], goal_xy[1], tyaw])
        T_goal_bottle = planar_frame(goal, self.kin.base_height, inverse=True) @ T_wb
        pre = self._grasp_pose(T_goal_bottle, back=0.10, up=0.02)
        torso_grasp = self.torso_pose(crouch=self.crouch, lean=self.lean)
        self.plan(2.5, **{arm: pre, grip: 1.0, "torso": torso_grasp})
        yield from self.wait(0.5)
        yield from self.drive_to(goal, max_speed=self.speed)
        yield from self.wait_motions()
        # 2. re-plan from the measured base pose: pre-grasp, approach, close
        pre = self._grasp_pose(self._bottle_base(), back=0.10, up=0.02)
        yield from self.move(0.6, **{arm: pre})
        grasp = self._grasp_pose(self._bottle_base())
        yield from self.move(1.2, **{arm: grasp})
        yield from self.move(0.8, **{grip: 0.0})
        yield from self.wait(0.4)
        # 3. lift straight up; remember where the bottle sits in the hand
        lifted = raised(grasp, 0.07)
        yield from self.move(1.0, **{arm: lifted})
        yield from self.wait(0.2)
        T_tool = geometry.pose_to_matrix(self.obs["state"][self.slices[arm]])
        self.T_bottle_tool = geometry.invert_transform(self._bottle_base()) @ T_tool
        # 4. back away while half standing up (hand kept well out: folding it in close to the chest
        #    while the torso rises drives the IK into a poor elbow configuration), then stand up and
        #    raise the bottle above worktop height
        self.look_at(None)
        here = self.sim.base_world()
        half = lifted.copy()
        half[0, 3], half[2, 3] = self.carry_x, max(lifted[2, 3], 0.72)
        self.plan(2.0, **{arm: half, "torso": self.torso_pose(crouch=0.3, lean=0.2)})
        yield from self.drive_to(
            geometry.se2_compose(here, np.array([-self.backoff, 0.0, 0.0])), max_speed=0.3
        )
        yield from self.wait_motions()
        floor_z = -self.kin.base_height
        bottle_z = floor_z + info["counter_height"] + self.clearance  # bottle bottom (base frame)
        T_bb = self._bottle_base()
        goal_bottle = T_bb.copy()
        goal_bottle[2, 3] = bottle_z
        self.plan(1.5, **{arm: self._tool_for_bottle(goal_bottle), "torso": self.torso_pose(lean=0.15)})
        # 5. turn to the counter, drive to a point in front of it, face it
        target = info["target_xy"] + self.place_offset
        cx, cy, cyaw = info["counter_pose"]
        front = -np.array([math.cos(cyaw), math.sin(cyaw)])  # out of the counter front
        self.look_at(np.array([target[0], target[1], info["counter_height"]]))
        here = self.sim.base_world()
        approach_xy = target + front * (self.counter_standoff + 0.55 + _depth_in(info, target))
        heading = math.atan2(approach_xy[1] - here[1], approach_xy[0] - here[0])
        yield from self.drive_to(np.array([here[0], here[1], heading]), max_yaw_rate=0.7)
        yield from self.drive_to(np.array([approach_xy[0], approach_xy[1], heading]), max_speed=self.speed)
        face = math.atan2(-front[1], -front[0])
        yield from self.drive_to(np.array([approach_xy[0], approach_xy[1], face]), max_yaw_rate=0.7)
        yield from self.wait_motions()
        # 6. reach out so the bottle will be over the target, then drive up to the counter
        reach = self.counter_standoff + _depth_in(info, target)
        T_bb = self._bottle_base()
        goal_bottle = T_bb.copy()
        goal_bottle[0, 3], goal_bottle[2, 3] = reach, bottle_z
        yield from self.move(
            1.2, **{arm: self._tool_for_bottle(goal_bottle), "torso": self.torso_pose(lean=self.place_lean)}
        )
        T_bb = self._bottle_base()
        bx, by = T_bb[0, 3], T_bb[1, 3]
        c, s = math.cos(face), math.sin(face)
        place_base = np.array([target[0] - (c * bx - s * by), target[1] - (s * bx + c * by), face])
        yield from self.drive_to(place_base, max_speed=0.3)
        # 7. correct the remaining offset with the arm, lower onto the worktop, release, withdraw
        T_bb = self._bottle_base()
        target_base = self.world_to_base(_point(target, 0.0))[:3, 3]
        goal_bottle = T_bb.copy()
        goal_bottle[:2, 3] = target_base[:2]
        yield from self.move(0.6, **{arm: self._tool_for_bottle(goal_bottle)})
        goal_bottle[2, 3] = floor_z + info["counter_height"] + self.release_height
        yield from self.move(1.5, **{arm: self._tool_for_bottle(goal_bottle)})
        yield from self.wait(0.3)
        yield from self.move(0.8, **{grip: 1.0})
        yield from self.wait(0.3)
        away = self.cmd[arm].copy()
        away[:3, 3] -= 0.12 * away[:3, 0]
        away[2, 3] += 0.02
        yield from self.move(1.0, **{arm: away})
        yield from self.wait(1.0)


def _depth_in(info: dict[str, Any], target: np.ndarray) -> float:
    """Distance of ``target`` behind the counter's front edge."""
    cx, cy, cyaw = info["counter_pose"]
    local = rot2d(cyaw).T @ (np.asarray(target) - np.array([cx, cy]))
    return float(local[0] + info["counter_depth"] / 2)


def _point(xy: np.ndarray, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [xy[0], xy[1], z]
    return T
