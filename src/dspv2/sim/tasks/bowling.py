"""Bowling (DSPv2 §Tasks): grasp a toy bowling ball from a table, go to the release area behind a
foul line, and bowl the ball along the lane to knock down the pins.

Scene (randomized per episode; toy-set sizes from ``reference/robots_reference.md`` §4):

- the robot starts near the origin (±0.1 m, ±0.25 rad);
- a 0.6 x 0.8 m pedestal side table (top 0.74 m) 1.2-1.6 m ahead (±0.3 m lateral, yaw ±0.3 rad) with a
  small ring stand holding the ball (Ø 8 cm, 0.3 kg) 13-17 cm behind the near edge;
- a lane (0.7 m wide, visual) to one side: foul line 1.4-1.8 m to the left or right, lane heading
  within -0.1..+0.3 rad of the robot's (angled away from the table), ten free-standing pins
  (22 cm tall, belly Ø 7 cm, 0.1 kg, weighted foot: centre of mass 5.7 cm up) in a 1-2-3-4
  triangle (13 cm spacing) whose head pin stands 1.6-2.2 m past the line.

Stages (physics only):

- ``grasp``: the ball touches neither the table (stand) nor the floor, its lowest point is
  > 3 cm above the table top, and both pads of one gripper touch it;
- ``hit`` (after ``grasp``): at least one pin is down (tilted > 45 deg) while the robot touches
  neither the ball nor any pin (the ball knocked it over after a real release).

Failures (episode ends): the ball reaches the floor before it is grasped; the robot touches a pin;
the chassis crosses the foul line; the released ball has rolled past the pin deck (or stopped, or
left the lane by > 1 m) without a pin down.

Expert: drives up to the table, pinches the ball with the right gripper from above (approach
tilted forward), lifts it, backs away, drives to the release spot facing the lane (the ball hand
on the lane's centre line), crouches and leans to bring the ball just above the floor at the back
of the swing, then swings the hand forward along the lane while the chassis creeps forward and
opens the gripper near the swing's peak speed: the ball leaves the fingers with the hand's
velocity, drops a few centimetres, and rolls into the pins.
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
    geom,
    raised,
    static_body,
    sub,
)


@dataclass(frozen=True)
class BallSpec:
    radius: float = 0.04
    mass: float = 0.30


@dataclass(frozen=True)
class PinSpec:
    """Toy pin from primitives: weighted cylindrical foot, spherical belly, capsule neck, head.

    Centre of mass 5.7 cm above the floor over a Ø 4.8 cm foot: it stands (tips past ~23 deg) and
    falls when the ball hits it at ~0.5 m/s or faster.
    """

    height: float = 0.22
    foot_radius: float = 0.024
    foot_height: float = 0.03
    belly_radius: float = 0.035
    neck_radius: float = 0.014
    head_radius: float = 0.022
    foot_mass: float = 0.05
    belly_mass: float = 0.035
    neck_mass: float = 0.008
    head_mass: float = 0.010
    spacing: float = 0.13  # centre to centre along a row and between rows (toy set)
    rows: int = 4  # 1 + 2 + 3 + 4 = 10 pins

    @property
    def count(self) -> int:
        return self.rows * (self.rows + 1) // 2

    @property
    def mass(self) -> float:
        return self.foot_mass + self.belly_mass + self.neck_mass + self.head_mass


@dataclass(frozen=True)
class SideTableSpec:
    depth: float = 0.6
    length: float = 0.8
    top_height: float = 0.74
    thickness: float = 0.03
    column_radius: float = 0.04
    foot_radius: float = 0.25
    foot_height: float = 0.012  # below the chassis' 25 mm floor clearance
    stand_radius: float = 0.028  # ring stand that keeps the ball from rolling
    stand_tube: float = 0.006


LANE_WIDTH = 0.7
PIN_MOVED = 0.005  # m: a pin that has moved this far was hit
BALL_NEAR_PIN = 0.35  # m: the ball is at most this far from a pin it has just hit (radii + a step of roll)
DOWN_TILT = math.radians(45.0)


def pin_offsets(spec: PinSpec) -> np.ndarray:
    """(n, 2) pin positions in the lane frame (x along the lane from the head pin, y left)."""
    out = []
    dx = spec.spacing * math.sqrt(3) / 2
    for row in range(spec.rows):
        for k in range(row + 1):
            out.append((row * dx, (k - row / 2) * spec.spacing))
    return np.array(out)


@register_task
class Bowling(Task):
    name = "Bowling"
    stages = ("grasp", "hit")
    variants = ()
    max_steps = 450
    tracked_objects = ("ball",)

    ball = BallSpec()
    pin = PinSpec()
    table = SideTableSpec()

    # ------------------------------------------------------------------------------- build
    def build(self, scene: SceneBuilder) -> None:
        t, b, p = self.table, self.ball, self.pin
        wood = scene.material("side_table_wood", (0.58, 0.42, 0.28, 1))
        legs = scene.material("side_table_leg", (0.28, 0.22, 0.18, 1))
        ring = scene.material("ball_stand", (0.75, 0.75, 0.78, 1))
        lane = scene.material("lane", (0.80, 0.66, 0.46, 1))
        pin_white = scene.material("pin_white", (0.95, 0.95, 0.93, 1))
        pin_red = scene.material("pin_red", (0.80, 0.10, 0.10, 1))
        ball_mat = scene.material("bowling_ball", (0.15, 0.25, 0.75, 1))
        h = t.top_height
        table = static_body(scene, "side_table")
        geom(
            table,
            "side_table_top",
            "box",
            (t.depth / 2, t.length / 2, t.thickness / 2),
            pos=(0, 0, h - t.thickness / 2),
            material=wood,
            friction=(0.8, 0.005, 0.0001),
        )
        # one central column on a thin round foot (a pedestal table): the chassis can roll partly
        # under the top from any side without meeting a corner leg
        col_h = (h - t.thickness) / 2
        geom(
            table, "side_table_column", "cylinder", (t.column_radius, col_h), pos=(0, 0, col_h), material=legs
        )
        geom(
            table,
            "side_table_foot",
            "cylinder",
            (t.foot_radius, t.foot_height / 2),
            pos=(0, 0, t.foot_height / 2),
            material=legs,
        )
        # ring stand: 8 capsules on an octagon around the ball's spot (furniture, placed at reset)
        stand = static_body(scene, "ball_stand")
        n = 8
        chord = 2 * t.stand_radius * math.sin(math.pi / n)
        for i in range(n):
            a = 2 * math.pi * (i + 0.5) / n
            c = t.stand_radius * math.cos(math.pi / n)
            geom(
                stand,
                f"ball_stand{i}",
                "capsule",
                (t.stand_tube, chord / 2),
                pos=(c * math.cos(a), c * math.sin(a), t.stand_tube),
                euler=(math.pi / 2, 0, a),
                material=ring,
            )
        # lane, foul line and pin spots: visual markings on the floor (one static body)
        deck = pin_offsets(p)
        lane_len = 1.0 + float(deck[:, 0].max()) + 4.0
        marks = static_body(scene, "lane")
        geom(
            marks,
            "lane_strip",
            "box",
            (lane_len / 2, LANE_WIDTH / 2, 0.0008),
            solid=False,
            pos=(lane_len / 2 - 1.0, 0, 0.0009),
            material=lane,
        )
        geom(
            marks,
            "foul_line",
            "box",
            (0.015, LANE_WIDTH / 2 + 0.15, 0.001),
            solid=False,
            pos=(0, 0, 0.0012),
            rgba=(0.85, 0.1, 0.1, 1),
        )
        # pins: free bodies, origin at the bottom centre of the foot
        belly_z = p.foot_height + p.belly_radius * 0.85
        head_z = p.height - p.head_radius
        neck = (0, 0, belly_z + p.belly_radius * 0.6, 0, 0, head_z - p.head_radius * 0.5)
        for i in range(p.count):
            body = sub(scene.worldbody, "body", name=f"pin{i}", pos=(0, 0, 0))
            sub(body, "freejoint", name=f"pin{i}")
            # plastic on plastic: a rolling ball's top-spin must not wedge the pin into the floor
            # (the floor's friction 1.0 wins against the pins' and the ball's 0.3: max rule)
            plastic = {"friction": (0.3, 0.005, 0.0001)}
            geom(
                body,
                f"pin{i}_foot",
                "cylinder",
                (p.foot_radius, p.foot_height / 2),
                pos=(0, 0, p.foot_height / 2),
                mass=p.foot_mass,
                material=pin_white,
                **plastic,
            )
            geom(
                body,
                f"pin{i}_belly",
                "sphere",
                (p.belly_radius,),
                pos=(0, 0, belly_z),
                mass=p.belly_mass,
                material=pin_white,
                **plastic,
            )
            geom(
                body,
                f"pin{i}_neck",
                "capsule",
                (p.neck_radius,),
                fromto=neck,
                mass=p.neck_mass,
                material=pin_red,
                **plastic,
            )
            geom(
                body,
                f"pin{i}_head",
                "sphere",
                (p.head_radius,),
                pos=(0, 0, head_z),
                mass=p.head_mass,
                material=pin_white,
                **plastic,
            )
        # the ball: a free sphere with a little rolling friction (condim 6; it stops after ~15 m)
        body = sub(scene.worldbody, "body", name="ball", pos=(0, 0, 0))
        sub(body, "freejoint", name="ball")
        geom(
            body,
            "ball",
            "sphere",
            (b.radius,),
            mass=b.mass,
            material=ball_mat,
            friction=(0.3, 0.005, 0.0002),
            condim="6",
        )
        # a visual band so the ball's spin is visible on camera
        geom(body, "ball_band", "cylinder", (b.radius * 1.003, 0.006), solid=False, rgba=(0.95, 0.85, 0.2, 1))

    def bind(self, sim: Simulation) -> None:
        self.bind_common(sim)
        m = sim.model
        self.ball_geoms = sim.geoms_of("ball")
        self.table_geoms = sim.geoms_of("side_table", "ball_stand")
        self.pin_names = [f"pin{i}" for i in range(self.pin.count)]
        self.pin_geoms = sim.geoms_of(*self.pin_names)
        self.pin_body_ids = [m.body(n).id for n in self.pin_names]
        self.ball_body = m.body("ball").id

    # ------------------------------------------------------------------------------- episode
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        t, b, p = self.table, self.ball, self.pin
        start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-0.25, 0.25)])
        sim.set_robot_start(start)
        f = np.array([math.cos(start[2]), math.sin(start[2])])
        left = np.array([-f[1], f[0]])
        # table and ball
        ball_xy = start[:2] + rng.uniform(1.2, 1.6) * f + rng.uniform(-0.3, 0.3) * left
        table_yaw = start[2] + rng.uniform(-0.3, 0.3)
        ct, st = math.cos(table_yaw), math.sin(table_yaw)
        local = np.array([-t.depth / 2 + rng.uniform(0.13, 0.17), rng.uniform(-0.2, 0.2)])
        table_xy = ball_xy - (local[0] * np.array([ct, st]) + local[1] * np.array([-st, ct]))
        self.place_static(sim, "side_table", table_xy, table_yaw)
        self.place_static(sim, "ball_stand", ball_xy, 0.0, t.top_height)
        ring_h = math.sqrt((b.radius + t.stand_tube) ** 2 - t.stand_radius**2 * math.cos(math.pi / 8) ** 2)
        sim.set_free_body_pose("ball", (ball_xy[0], ball_xy[1], t.top_height + t.stand_tube + ring_h + 1e-4))
        # lane: foul line to one side, heading angled away from the table
        side = float(rng.choice((-1.0, 1.0)))
        foul = start[:2] + rng.uniform(0.0, 0.5) * f + side * rng.uniform(1.4, 1.8) * left
        lane_yaw = start[2] + side * rng.uniform(-0.1, 0.3)
        u = np.array([math.cos(lane_yaw), math.sin(lane_yaw)])
        v = np.array([-u[1], u[0]])
        head = foul + rng.uniform(1.6, 2.2) * u
        self.place_static(sim, "lane", foul, lane_yaw)
        for name, (dx, dy) in zip(self.pin_names, pin_offsets(p)):
            xy = head + dx * u + dy * v
            sim.set_free_body_pose(name, (xy[0], xy[1], 0.0), lane_yaw)
        self.foul_xy, self.lane_yaw, self.head_xy = foul, lane_yaw, head
        self.lane_u, self.lane_v = u, v
        self.deck_depth = float(pin_offsets(p)[:, 0].max())
        self.carry = Carried()
        self.release: dict[str, float] | None = None  # when / where the robot let go of the ball
        self.pins_hit: dict[str, Any] | None = None  # the first time a pin moved, and by what
        self._pins_start: np.ndarray | None = None
        self._still = 0  # control steps the released ball has been at rest

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        return {
            "ball": sim.body_pose("ball"),
            "table_height": self.table.top_height,
            "foul_xy": self.foul_xy.copy(),
            "lane_yaw": self.lane_yaw,
            "head_pin_xy": self.head_xy.copy(),
            "pins": [sim.body_pose(n) for n in self.pin_names],
            "ball_spec": self.ball,
        }

    def pins_down(self, sim: Simulation) -> list[bool]:
        """Per pin: tilted past 45 degrees (or lying)."""
        zz = sim.data.xmat[self.pin_body_ids][:, 8]
        return [bool(z < math.cos(DOWN_TILT)) for z in zz]

    def evaluate(self, sim: Simulation) -> TaskStatus:
        pairs = sim.contact_pairs()
        touch = lambda a, g: sim.touching(pairs, a, g)  # noqa: E731
        ball = self.ball_geoms
        on_table, on_floor = touch(ball, self.table_geoms), touch(ball, self.floor_geoms)
        by_robot = touch(ball, self.robot_geoms)
        pos = sim.data.xpos[self.ball_body]
        held = self.held(pairs, ball)
        grasp = (
            held
            and not on_table
            and not on_floor
            and pos[2] - self.ball.radius > self.table.top_height + 0.03
        )
        step = sim.step_count
        self.carry.update(step, grasp, by_robot, float(pos[2]))
        base = sim.base_world()
        # the chassis footprint across the line, only where the lane is (the table is elsewhere)
        chassis_front = (
            float(np.dot(base[:2] - self.foul_xy, self.lane_u)) + sim.controller.kin.chassis_radius
        )
        in_lane_band = abs(float(np.dot(base[:2] - self.foul_xy, self.lane_v))) < LANE_WIDTH / 2 + 0.5
        past_line = chassis_front > 0 and in_lane_band
        rel = pos[:2] - self.foul_xy
        along, across = float(np.dot(rel, self.lane_u)), float(np.dot(rel, self.lane_v))
        if self.carry.just_released(step):
            self.release = {"step": step, "ball_along": along, "chassis_front": chassis_front}
        # the first time a pin moves (pins stand still until something hits them; a contact lasts
        # less than a control step, a moved pin does not): was it the released ball, next to it?
        pins_xy = sim.data.xpos[self.pin_body_ids][:, :2]
        if self._pins_start is None:
            self._pins_start = pins_xy.copy()
        if self.pins_hit is None:
            moved = np.linalg.norm(pins_xy - self._pins_start, axis=1) > PIN_MOVED
            if moved.any():
                near = float(np.linalg.norm(pins_xy[moved] - pos[:2], axis=1).min()) < BALL_NEAR_PIN
                self.pins_hit = {"step": step, "by_free_ball": self.carry.released and not by_robot and near}
        robot_on_pin = touch(self.robot_geoms, self.pin_geoms)
        down = any(self.pins_down(sim))
        hit = (
            down
            and self.pins_hit is not None
            and self.pins_hit["by_free_ball"]
            and not by_robot
            and not robot_on_pin
        )
        failure = None
        head_along = float(np.dot(self.head_xy - self.foul_xy, self.lane_u))
        if on_floor and not self.carry.lifted:
            failure = "ball fell to the floor before it was grasped"
        elif robot_on_pin:
            failure = "the robot touched a pin"
        elif self.carry.lifted and past_line:
            failure = "the chassis crossed the foul line"
        elif self.pins_hit is not None and not self.pins_hit["by_free_ball"]:
            failure = "the pins were hit by something other than the released ball (held ball or robot)"
        elif self.carry.released and not down and on_floor:
            speed = float(np.linalg.norm(sim.body_velocity("ball")[:3]))
            self._still = self._still + 1 if speed < 0.02 else 0
            # past the deck, off to the side, or at rest for 2 s (pins take a moment to fall)
            if along > head_along + self.deck_depth + 0.3 or abs(across) > 1.0 or self._still >= 20:
                failure = "the ball missed the pins"
        return TaskStatus({"grasp": grasp, "hit": hit}, failure)

    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> BowlingExpert:
        return BowlingExpert(env, rng, **kwargs)


class BowlingExpert(Expert):
    """Right-hand pinch, underarm swing and release; see the module docstring.

    Args:
        noise: smooth action-noise scale (see :class:`~dspv2.sim.expert.Expert`).
        jitter: randomize the plan (stand-offs, tilt, speeds, swing, release timing).
        aim_offset: radians added to the release direction (tests use it to bowl off the lane).
        release: open the gripper during the swing (False: the swing ends with the ball held).
    """

    def __init__(
        self,
        env: Any,
        rng: np.random.Generator,
        noise: float = 0.5,
        jitter: bool = True,
        aim_offset: float = 0.0,
        release: bool = True,
    ) -> None:
        super().__init__(env, rng, noise, jitter)
        u = self.draw
        self.standoff = u(0.46, 0.52)  # ball ahead of the base when grasping
        self.hand_y = -u(0.10, 0.14)  # ball to the right of the base centre (right hand)
        self.tilt = u(0.50, 0.65)  # approach tilt from vertical (rad)
        self.speed = u(0.40, 0.55)
        self.lift = u(0.10, 0.14)
        self.backoff = u(0.45, 0.55)
        self.behind_line = u(0.62, 0.72)  # base centre behind the foul line at the release spot
        self.crouch = u(0.55, 0.65)
        self.lean = 1.85 - self.crouch + u(-0.02, 0.04)
        self.back_x = u(0.38, 0.44)  # swing start (hand x in the base frame)
        self.front_x = u(0.74, 0.80)  # swing end
        self.low_z = u(0.045, 0.06)  # ball bottom above the floor during the swing
        self.swing_time = u(0.55, 0.7)
        self.creep = u(0.10, 0.18)  # chassis forward during the swing
        self.release_frac = u(0.45, 0.55)
        self.grip = u(
            0.55, 0.65
        )  # closing command (fraction of the 94 mm stroke)  # gripper opens at this fraction of the swing
        self.aim_offset = float(aim_offset)
        self.release = bool(release)

    # ------------------------------------------------------------------------------- geometry
    def _grasp_pose(self, ball_base: np.ndarray, back: float = 0.0, up: float = 0.0) -> np.ndarray:
        """Right tool pose (base frame) with the pads' centre on the ball centre."""
        a = np.array([math.sin(self.tilt), 0.0, -math.cos(self.tilt)])
        y = np.array([0.0, 1.0, 0.0])
        T = np.eye(4)
        T[:3, :3] = np.stack([a, y, np.cross(a, y)], axis=1)
        T[:3, 3] = ball_base - (self.kin.pad_centre - self.kin.tool_offset) * a - back * a + [0, 0, up]
        return T

    def _ball_base(self) -> np.ndarray:
        return self.world_to_base(self.task.privileged(self.sim)["ball"])[:3, 3]

    # ------------------------------------------------------------------------------- script
    def script(self) -> Iterator[None]:
        yield from self.grasp_ball()
        yield from self.go_to_release_spot()
        yield from self.bowl()

    def grasp_ball(self) -> Iterator[None]:
        """Drive up to the ball, pinch it from above with the right gripper and lift it."""
        info = self.task.privileged(self.sim)
        ball_w = info["ball"][:3, 3]
        self.look_at(ball_w)
        here = self.sim.base_world()
        # 1. face the ball, base so that the ball sits ahead and a little to the right
        yaw = math.atan2(ball_w[1] - here[1], ball_w[0] - here[0])
        c, s = math.cos(yaw), math.sin(yaw)
        goal = np.array(
            [
                ball_w[0] - self.standoff * c + self.hand_y * s,
                ball_w[1] - self.standoff * s - self.hand_y * c,
                yaw,
            ]
        )
        ball_goal = np.array([self.standoff, self.hand_y, ball_w[2] - self.kin.base_height])
        self.plan(2.0, right=self._grasp_pose(ball_goal, back=0.08, up=0.06), torso=self.torso_pose(lean=0.2))
        yield from self.wait(0.5)
        yield from self.drive_to(goal, max_speed=self.speed)
        yield from self.wait_motions()
        # 2. re-plan from the measured pose: pre-grasp, descend, close, lift
        yield from self.move(0.8, right=self._grasp_pose(self._ball_base(), back=0.08, up=0.06))
        grasp = self._grasp_pose(self._ball_base())
        yield from self.move(1.0, right=grasp)
        # a target only ~1.2 cm inside the ball still squeezes with the full (force-limited) 40 N,
        # and lets the fingers part within ~0.1 s when the release is commanded
        yield from self.move(0.7, right_gripper=self.grip)
        yield from self.wait(0.3)
        lifted = raised(grasp, self.lift)
        yield from self.move(1.0, right=lifted, torso=self.torso_pose(lean=0.1))

    def go_to_release_spot(self) -> Iterator[None]:
        """Back away, drive to the release spot behind the foul line facing down the lane."""
        info = self.task.privileged(self.sim)
        self.look_at(None)
        here = self.sim.base_world()
        yield from self.drive_to(
            geometry.se2_compose(here, np.array([-self.backoff, 0.0, 0.0])), max_speed=0.35
        )
        # the ball hand on the lane line through the head pin, behind the foul line; ``aim_offset``
        # turns the chassis (and so the swing) away from that line about the same spot
        lane_yaw = info["lane_yaw"]
        u = np.array([math.cos(lane_yaw), math.sin(lane_yaw)])
        v = np.array([-u[1], u[0]])
        head = info["head_pin_xy"]
        line_point = head - float(np.dot(head - info["foul_xy"], u)) * u
        base_xy = line_point - self.behind_line * u - self.hand_y * v
        heading = lane_yaw + self.aim_offset
        self.look_at(np.array([head[0], head[1], 0.1]))
        # never over the foul line: first back off along the lane until the chassis is behind it
        here = self.sim.base_world()
        along = float(np.dot(here[:2] - info["foul_xy"], u))
        behind = -(self.kin.chassis_radius + 0.25)
        if along > behind:
            via = here[:2] + (behind - along) * u
            yield from self.drive_to(
                np.array([via[0], via[1], heading]), max_speed=self.speed, tol=(0.05, 0.1)
            )
        yield from self.drive_to(np.array([base_xy[0], base_xy[1], heading]), max_speed=self.speed)

    def bowl(self) -> Iterator[None]:
        """Crouch and lean, swing the ball forward along the lane, let go near the peak speed, watch."""
        # 4. crouch, lean and lower the ball to the back of the swing
        ball_r = self.task.ball.radius
        ball_z = -self.kin.base_height + ball_r + self.low_z  # ball centre in the base frame
        back = self._grasp_pose(np.array([self.back_x, self.hand_y, ball_z]))
        torso = self.torso_pose(crouch=self.crouch, lean=self.lean)
        yield from self.move(3.0, right=back, torso=torso)
        yield from self.wait(0.5)
        # 5. swing forward along the lane with the chassis creeping forward; open near peak speed
        front = self._grasp_pose(np.array([self.front_x, self.hand_y, ball_z]))
        self.plan(self.swing_time, right=front)
        n = max(1, round(self.swing_time / self.dt))
        for k in range(n + 3):
            s = (k + 0.5) / n
            self.chassis_cmd = (
                np.array([self.creep / n * 1.875 * _bump(s), 0.0, 0.0]) if k < n else np.zeros(3)
            )
            if self.release and k == max(0, round(self.release_frac * n) - 1):
                self.cmd["right_gripper"] = 1.0  # at once: the fingers part ~0.1 s later
            yield
        self.chassis_cmd = np.zeros(3)
        yield from self.wait_motions()
        # 6. stand up slowly and watch
        yield from self.wait(0.5)
        up = front.copy()
        up[2, 3] += 0.25
        up[0, 3] -= 0.15
        yield from self.move(2.0, right=up, torso=self.torso_pose(lean=0.3))
        yield from self.wait(6.0)


def _bump(s: float) -> float:
    """Normalized min-jerk velocity profile on [0, 1] (peak 1 at s = 0.5, mean 1/1.875)."""
    s = min(max(s, 0.0), 1.0)
    return 16.0 * s * s * (1 - s) * (1 - s)
