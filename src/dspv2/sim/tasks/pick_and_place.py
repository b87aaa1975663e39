"""Pick and Place (DSPv2 §Tasks): navigate to a cloth basket on a table, pick it up by its rim
from above, and put it down in an open floor area (a round mat).

Scene (randomized per episode, sizes from ``reference/robots_reference.md`` §4):

- the robot starts near the origin (±0.1 m, ±0.25 rad);
- the basket (0.44 x 0.32 x 0.25 m, 10 mm walls, 0.5 kg, free body) lies 1.5-2.5 m ahead with a
  lateral offset of ±0.4 m and a yaw of ±0.4 rad relative to the robot's heading, 10-16 cm behind
  the near edge of a 1.3 x 0.7 m table (top at 0.74 m, 0.79 m in the ``spatial`` variant) whose
  yaw differs from the basket's by up to ±0.15 rad;
- the goal mat (Ø 0.9 m, visual only) lies 0.2-0.7 m ahead and 1.1-1.5 m to the right (to a side
  drawn per seed with ``random_goal_side``). The side is fixed by default because a policy that sees
  one frame cannot know it: when the robot backs away from the table and must choose which way to
  turn, the mat lies behind and beside it, outside every camera in about half of the seeds, so
  the left and right demonstrations average to driving straight.

Stages (physics only):

- ``pick``: the basket touches neither table nor floor, its lowest point is > 3 cm above the table
  top, and both pads of at least one gripper touch it;
- ``place`` (after ``pick``): the basket rests on the floor (touching it, speed < 5 cm/s), upright
  (tilt < 15 deg), with its centre within 0.3 m of the mat centre, and no robot part touches it.

Failures (episode ends): the basket reaches the floor before being picked; it is dropped (after the
pick it touches nothing and hangs > 3 cm above the floor: released in mid-air); it tips over.

Variants: ``light`` (per seed a shadow-casting lamp of another direction, colour temperature and
intensity, the room lights dimmed: :mod:`dspv2.sim.lighting`), ``spatial`` (table 5 cm higher).

Expert: drives up to face the basket (optionally stopping off its centre line: ``stop_spread``),
grasps the two short end walls with both grippers (approach
tilted ~35 deg forward so the wrists stay within limits), lifts, backs away, turns and drives to
the mat, crouches and leans to set the basket down, releases and withdraws.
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
    geom,
    planar_frame,
    raised,
    static_body,
    sub,
)


@dataclass(frozen=True)
class BasketSpec:
    """Outer size (m) and mass (kg) of the basket; x = depth (facing the robot), y = length."""

    depth: float = 0.32
    length: float = 0.44
    height: float = 0.25
    wall: float = 0.010
    bottom: float = 0.010
    mass: float = 0.5


@dataclass(frozen=True)
class TableSpec:
    length: float = 1.3
    depth: float = 0.7
    top_height: float = 0.74
    thickness: float = 0.03
    leg: float = 0.045
    spatial_raise: float = 0.05  # DSPv2 Spatial Arrangement: table raised by 5 cm


GOAL_RADIUS = 0.30  # basket centre within this distance of the mat centre
DROP_HEIGHT = 0.05  # landing this far below where the robot let go = dropped, not put down
MAT_RADIUS = 0.45


@register_task
class PickAndPlace(Task):
    name = "PickAndPlace"
    stages = ("pick", "place")
    variants = ("light", "spatial")
    max_steps = 450
    tracked_objects = ("basket", "goal_mat")
    # draw the mat's side per seed (see the module docstring); off = always to the robot's right
    random_goal_side = False

    basket = BasketSpec()
    table = TableSpec()

    @property
    def table_height(self) -> float:
        return self.table.top_height + (self.table.spatial_raise if self.variant == "spatial" else 0.0)

    # ------------------------------------------------------------------------------- build
    def build(self, scene: SceneBuilder) -> None:
        t, b = self.table, self.basket
        wood = scene.material("table_wood", (0.55, 0.38, 0.24, 1))
        legs = scene.material("table_leg", (0.30, 0.22, 0.16, 1))
        weave = scene.material("basket_weave", (0.80, 0.66, 0.45, 1))
        rim = scene.material("basket_rim", (0.55, 0.42, 0.28, 1))
        mat = scene.material("goal_mat", (0.25, 0.55, 0.35, 1))
        # furniture and the mat are static bodies, placed at reset
        add_table(scene, "table", t.depth, t.length, self.table_height, t.thickness, t.leg, wood, legs)
        goal = static_body(scene, "goal_mat")
        geom(goal, "goal_mat", "cylinder", (MAT_RADIUS, 0.001), solid=False, pos=(0, 0, 0.0012), material=mat)
        geom(
            goal,
            "goal_ring",
            "cylinder",
            (GOAL_RADIUS, 0.0012),
            solid=False,
            pos=(0, 0, 0.0016),
            rgba=(0.85, 0.85, 0.3, 1),
        )
        # the basket: a free body, 4 thin walls + bottom; origin at the bottom centre
        body = sub(scene.worldbody, "body", name="basket", pos=(0, 0, 0))
        sub(body, "freejoint", name="basket")
        wall_area = 2 * (b.length + b.depth) * b.height
        bottom_area = b.length * b.depth
        density = b.mass / (wall_area + bottom_area)
        w, d, L, H = b.wall, b.depth, b.length, b.height
        solid = {"material": weave, "friction": (1.0, 0.005, 0.0001)}
        geom(
            body,
            "basket_bottom",
            "box",
            (d / 2 - w, L / 2 - w, b.bottom / 2),
            pos=(0, 0, b.bottom / 2),
            mass=density * bottom_area,
            **solid,
        )
        for k in (1, -1):
            sign = "+" if k > 0 else "-"
            geom(
                body,
                f"basket_side{sign}",
                "box",
                (w / 2, L / 2, H / 2),
                pos=(k * (d - w) / 2, 0, H / 2),
                mass=density * L * H,
                **solid,
            )
            geom(
                body,
                f"basket_end{sign}",
                "box",
                (d / 2 - w, w / 2, H / 2),
                pos=(0, k * (L - w) / 2, H / 2),
                mass=density * d * H,
                **solid,
            )
            # darker rim band (visual) so the graspable edge is visible to the cameras
            geom(
                body,
                f"basket_rim_side{sign}",
                "box",
                (w / 2 + 0.001, L / 2 + 0.001, 0.012),
                solid=False,
                pos=(k * (d - w) / 2, 0, H - 0.012),
                material=rim,
            )
            geom(
                body,
                f"basket_rim_end{sign}",
                "box",
                (d / 2 + 0.001, w / 2 + 0.001, 0.012),
                solid=False,
                pos=(0, k * (L - w) / 2, H - 0.012),
                material=rim,
            )

    def bind(self, sim: Simulation) -> None:
        self.bind_common(sim)
        self.basket_geoms = sim.geoms_of("basket")
        self.table_geoms = sim.geoms_of("table")

    # ------------------------------------------------------------------------------- episode
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        b, t = self.basket, self.table
        start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-0.25, 0.25)])
        sim.set_robot_start(start)
        c, s = math.cos(start[2]), math.sin(start[2])
        ahead, lateral = rng.uniform(1.5, 2.5), rng.uniform(-0.4, 0.4)
        basket_xy = start[:2] + ahead * np.array([c, s]) + lateral * np.array([-s, c])
        basket_yaw = start[2] + rng.uniform(-0.4, 0.4)
        table_yaw = basket_yaw + rng.uniform(-0.15, 0.15)
        margin = rng.uniform(0.10, 0.16)  # near wall of the basket -> near edge of the table
        along = rng.uniform(-0.15, 0.15)  # basket position along the table
        ct, st = math.cos(table_yaw), math.sin(table_yaw)
        # basket centre in table coordinates (x towards the far edge), then the table centre
        local = np.array([-t.depth / 2 + margin + b.depth / 2, along])
        table_xy = basket_xy - (local[0] * np.array([ct, st]) + local[1] * np.array([-st, ct]))
        self.place_static(sim, "table", table_xy, table_yaw)
        sim.set_free_body_pose("basket", (basket_xy[0], basket_xy[1], self.table_height + 0.002), basket_yaw)
        side = rng.choice((-1.0, 1.0))  # drawn either way, so the rest of the scene does not change
        if not self.random_goal_side:
            side = -1.0
        g_ahead, g_side = rng.uniform(0.2, 0.7), side * rng.uniform(1.1, 1.5)
        goal_xy = start[:2] + g_ahead * np.array([c, s]) + g_side * np.array([-s, c])
        self.place_static(sim, "goal_mat", goal_xy, 0.0)
        self.goal_xy = goal_xy
        self.carry = Carried()

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        return {
            "basket": sim.body_pose("basket"),
            "table_height": self.table_height,
            "goal_xy": self.goal_xy.copy(),
            "basket_spec": self.basket,
        }

    def evaluate(self, sim: Simulation) -> TaskStatus:
        pairs = sim.contact_pairs()
        touch = lambda g: sim.touching(pairs, self.basket_geoms, g)  # noqa: E731
        on_table, on_floor, by_robot = (
            touch(self.table_geoms),
            touch(self.floor_geoms),
            touch(self.robot_geoms),
        )
        T = sim.body_pose("basket")
        lowest = self._lowest_point(T)
        upright = T[2, 2]
        held = self.held(pairs, self.basket_geoms)
        pick = held and not on_table and not on_floor and lowest > self.table_height + 0.03
        self.carry.update(sim.step_count, pick, by_robot, lowest)
        speed = float(np.linalg.norm(sim.body_velocity("basket")[:3]))
        in_goal = float(np.linalg.norm(T[:2, 3] - self.goal_xy)) <= GOAL_RADIUS
        place = (
            self.carry.lifted
            and on_floor
            and not on_table
            and not by_robot
            and upright > math.cos(math.radians(15))
            and in_goal
            and speed < 0.05
        )
        in_mid_air = self.carry.lifted and not (on_table or on_floor or by_robot) and lowest > 0.03
        failure = None
        if on_floor and not self.carry.lifted:
            failure = "basket fell to the floor before it was picked"
        elif self.carry.lifted and on_floor and not in_goal:
            failure = "basket put down (or dragged) on the floor outside the goal area"
        elif in_mid_air or (on_floor and self.carry.fall(lowest) > DROP_HEIGHT):
            failure = "basket dropped (released in mid-air)"
        elif upright < math.cos(math.radians(45)):
            failure = "basket tipped over"
        return TaskStatus({"pick": pick, "place": place}, failure)

    def outcome(self, sim: Simulation) -> dict[str, float]:
        """The basket's distance from the mat centre (m, the goal radius is 0.3), the mat centre's
        offset from the basket in the robot's frame at the end (forward > 0: the robot stopped
        short; left > 0: the mat lies to its left), the basket's tilt (deg) and the height of its
        lowest point (m)."""
        T = sim.body_pose("basket")
        yaw = float(sim.base_world()[2])
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = self.goal_xy - T[:2, 3]
        return {
            "goal_distance_m": round(float(np.linalg.norm(T[:2, 3] - self.goal_xy)), 3),
            "goal_forward_m": round(float(c * dx + s * dy), 3),
            "goal_left_m": round(float(-s * dx + c * dy), 3),
            "tilt_deg": round(math.degrees(math.acos(float(np.clip(T[2, 2], -1.0, 1.0)))), 1),
            "lowest_point_m": round(self._lowest_point(T), 3),
        }

    def _lowest_point(self, T: np.ndarray) -> float:
        b = self.basket
        corners = np.array(
            [
                [sx * b.depth / 2, sy * b.length / 2, z]
                for sx in (-1, 1)
                for sy in (-1, 1)
                for z in (0.0, b.height)
            ]
        )
        return float((corners @ T[:3, :3].T + T[:3, 3])[:, 2].min())

    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> PickAndPlaceExpert:
        return PickAndPlaceExpert(env, rng, **kwargs)


class PickAndPlaceExpert(Expert):
    """Two-handed rim grasp; see the module docstring. Plans from the basket's true pose.

    Args:
        noise: smooth action-noise scale (see :class:`~dspv2.sim.expert.Expert`).
        jitter: randomize the plan (stand-off, approach tilt, grasp depth, speeds, timing).
        place_offset: (x, y) metres added to the placement target in the world (tests use it to
            miss the goal on purpose).
        release_height: height (m) of the basket bottom above the floor when the grippers open
            (tests use a large value to drop it).
        standoff: range (m) of the basket centre's distance ahead of the base when grasping.
        stop_spread: (lateral m, yaw rad) half-ranges of where the base stops relative to the
            centred stance, drawn per episode; (0, 0) = always centred (the default).
        stop_offset: a fixed (lateral m, yaw rad) stop offset instead of a drawn one.
        hold_push: after driving up, stand at the stance for ``hold_time`` s while the executed
            chassis command is pushed off it by up to this many metres per step and the recorded
            command leads back (:meth:`~dspv2.sim.expert.Expert.hold_stance`; recovery data for the
            stop, used with clean labels). 0 = no hold (the default).
        hold_time: duration (s) of that hold.
        hold_reach: during the hold the arms move from their tucked posture to the pre-grasp
            (they stay tucked while driving), so no frame of the hold shows the whole robot standing
            still (the default). False = the first version: the arms reach the pre-grasp while
            driving and stand still through the hold; a one-frame policy trained on that pause
            learns to stay in it (docs/dspv2.md, "Third session of 2026-12-23").
    """

    def __init__(
        self,
        env: Any,
        rng: np.random.Generator,
        noise: float = 0.5,
        jitter: bool = True,
        place_offset: tuple[float, float] = (0.0, 0.0),
        release_height: float = 0.01,
        standoff: tuple[float, float] = (0.50, 0.55),
        stop_spread: tuple[float, float] = (0.0, 0.0),
        stop_offset: tuple[float, float] | None = None,
        hold_push: float = 0.0,
        hold_time: float = 2.0,
        hold_reach: bool = True,
    ) -> None:
        super().__init__(env, rng, noise, jitter)
        if not (0 <= hold_push <= 0.05 and hold_time > 0):
            raise ValueError(
                f"hold_push must be in [0, 0.05] m per step and hold_time > 0, got {hold_push}, {hold_time}"
            )
        self.hold_push, self.hold_time, self.hold_reach = float(hold_push), float(hold_time), bool(hold_reach)
        if not 0.3 <= standoff[0] <= standoff[1] <= 0.7:
            raise ValueError(f"standoff must be a range (lo, hi) within [0.3, 0.7] m, got {standoff}")
        if not (0 <= stop_spread[0] <= 0.10 and 0 <= stop_spread[1] <= 0.15):
            raise ValueError(f"stop_spread must be (0-0.10 m lateral, 0-0.15 rad yaw), got {stop_spread}")
        u = self.draw
        self.standoff = u(*standoff)  # basket centre ahead of the base when grasping
        self.tilt = u(0.55, 0.70)  # approach tilt from vertical (rad)
        self.depth = u(0.020, 0.030)  # pad centre below the rim top
        self.speed = u(0.40, 0.55)
        self.lift = u(0.10, 0.14)
        self.backoff = u(0.65, 0.75)
        self.grasp_lean = u(0.15, 0.25)
        self.carry_reach = u(0.57, 0.60)  # basket centre ahead of the base while carrying / placing
        # a shallow knee-fold keeps the knee (0.38 sin(crouch) ahead of the base) clear of the
        # basket; the deep lean brings the hands to the floor (crouch + lean ~ 1.85 rad of j3)
        self.place_crouch = u(0.50, 0.70)
        self.place_lean = 1.85 - self.place_crouch + u(-0.03, 0.05)
        self.place_offset = np.asarray(place_offset, float)
        self.release_height = float(release_height)
        # where the base stops: with a centred stop the hands' grasp poses in the base frame vary by
        # 2.5 mm sideways across 100 demonstrations, so nothing shows arms reaching for a basket
        # the base stopped beside. The arms re-plan from the measured base either way. Drawn last
        # (and only when asked) so that the default demonstrations do not change.
        self.stop_lateral, self.stop_yaw = 0.0, 0.0
        if stop_spread[0] > 0 or stop_spread[1] > 0:
            lateral, yaw = stop_spread
            self.stop_lateral, self.stop_yaw = u(-lateral, lateral), u(-yaw, yaw)
        if stop_offset is not None:
            self.stop_lateral, self.stop_yaw = (float(v) for v in stop_offset)

    # ------------------------------------------------------------------------------- geometry
    def _grasp_poses(self, T_base_basket: np.ndarray, back: float = 0.0, up: float = 0.0):
        """Tool poses (base frame) pinching the two end walls; ``back`` retreats along the approach."""
        b: BasketSpec = self.task.basket
        a = np.array([math.sin(self.tilt), 0.0, -math.cos(self.tilt)])  # approach in basket frame
        y = np.array([0.0, 1.0, 0.0])
        R_tool = np.stack([a, y, np.cross(a, y)], axis=1)
        out = {}
        for side, sy in (("left", 1.0), ("right", -1.0)):
            pad = np.array([0.0, sy * (b.length - b.wall) / 2, b.height - self.depth])
            tool = pad - (self.kin.pad_centre - self.kin.tool_offset) * a - back * a + np.array([0, 0, up])
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R_tool, tool
            out[side] = T_base_basket @ T
        return out

    def _basket_base(self) -> np.ndarray:
        return self.world_to_base(self.task.privileged(self.sim)["basket"])

    # ------------------------------------------------------------------------------- script
    def script(self) -> Iterator[None]:
        yield from self.pick()
        yield from self.carry_to(self.task.privileged(self.sim)["goal_xy"] + self.place_offset)
        yield from self.put_down()
        yield from self.wait(1.0)

    def pick(self) -> Iterator[None]:
        """Drive up to the basket, grasp both end walls, lift it and hold it out."""
        info = self.task.privileged(self.sim)
        T_wb = info["basket"]
        yaw_b = math.atan2(T_wb[1, 0], T_wb[0, 0])
        centre = T_wb[:3, 3] + T_wb[:3, :3] @ np.array([0, 0, self.task.basket.height / 2])
        self.look_at(centre)
        # arms to the pre-grasp posture relative to where the base will stop, then drive there
        goal = np.array(
            [
                T_wb[0, 3] - self.standoff * math.cos(yaw_b) - self.stop_lateral * math.sin(yaw_b),
                T_wb[1, 3] - self.standoff * math.sin(yaw_b) + self.stop_lateral * math.cos(yaw_b),
                yaw_b + self.stop_yaw,
            ]
        )
        T_goal_basket = planar_frame(goal, self.kin.base_height, inverse=True) @ T_wb
        reach_in_hold = self.hold_push > 0 and self.hold_reach
        arms = {} if reach_in_hold else self._grasp_poses(T_goal_basket, back=0.10, up=0.06)
        self.plan(2.0, torso=self.torso_pose(lean=self.grasp_lean), **arms)
        yield from self.wait(0.5)
        yield from self.drive_to(goal, max_speed=self.speed)
        if self.hold_push > 0:
            if reach_in_hold:  # the arms' motion tells the hold's frames apart
                yield from self.wait_motions()
                pre = self._grasp_poses(self._basket_base(), back=0.10, up=0.06)
                self.plan(self.hold_time, left=pre["left"], right=pre["right"])
            yield from self.hold_stance(goal, self.hold_time, self.hold_push)
        yield from self.wait_motions()
        # re-plan from the measured base pose: pre-grasp, descend, close
        pre = self._grasp_poses(self._basket_base(), back=0.10, up=0.06)
        yield from self.move(0.8, left=pre["left"], right=pre["right"])
        grasp = self._grasp_poses(self._basket_base())
        yield from self.move(1.2, left=grasp["left"], right=grasp["right"])
        yield from self.move(0.8, left_gripper=0.0, right_gripper=0.0)
        yield from self.wait(0.4)
        # lift, then hold the basket a little further out (clear of the knee when crouching)
        lifted = {s: raised(T, self.lift) for s, T in grasp.items()}
        yield from self.move(1.2, left=lifted["left"], right=lifted["right"], torso=self.torso_pose(lean=0.1))
        forward = self.carry_reach - self._basket_base()[0, 3]
        carried = {s: _shifted(T, forward) for s, T in lifted.items()}
        yield from self.move(0.8, left=carried["left"], right=carried["right"])

    def carry_to(self, goal_xy: np.ndarray) -> Iterator[None]:
        """Back away from the table, turn towards ``goal_xy`` and drive so the basket hangs over it."""
        self.look_at(None)
        here = self.sim.base_world()
        back = _compose(here, (-self.backoff, 0.0, 0.0))
        yield from self.drive_to(back, max_speed=0.35)
        self.look_at(np.array([goal_xy[0], goal_xy[1], 0.0]))
        here = self.sim.base_world()
        heading = math.atan2(goal_xy[1] - here[1], goal_xy[0] - here[0])
        yield from self.drive_to(np.array([here[0], here[1], heading]), max_yaw_rate=0.7)
        T_bb = self._basket_base()
        bx, by = T_bb[0, 3], T_bb[1, 3]
        c, s = math.cos(heading), math.sin(heading)
        place_base = np.array([goal_xy[0] - (c * bx - s * by), goal_xy[1] - (s * bx + c * by), heading])
        yield from self.drive_to(place_base, max_speed=self.speed)

    def put_down(self, release: bool = True) -> Iterator[None]:
        """Crouch and lean, lowering the basket straight down until its bottom is just above the
        floor; then (``release``) open, withdraw along the approach and stand up."""
        T_bb = self._basket_base()
        floor_z = -self.kin.base_height
        drop = (T_bb[2, 3] - floor_z) - self.release_height
        lowered = {s: raised(self.cmd[f"{s}_arm"], -drop) for s in ("left", "right")}
        torso = self.torso_pose(crouch=self.place_crouch, lean=self.place_lean)
        yield from self.move(3.5, left=lowered["left"], right=lowered["right"], torso=torso)
        yield from self.wait(0.4)
        if not release:
            return
        yield from self.move(0.8, left_gripper=1.0, right_gripper=1.0)
        yield from self.wait(0.3)
        away = {}
        for side in ("left", "right"):
            T = self.cmd[f"{side}_arm"].copy()
            T[:3, 3] -= 0.10 * T[:3, 0]
            T[2, 3] += 0.08
            away[side] = T
        yield from self.move(1.0, left=away["left"], right=away["right"])


def _compose(pose: np.ndarray, delta: tuple[float, float, float]) -> np.ndarray:
    return geometry.se2_compose(np.asarray(pose, float), np.asarray(delta, float))


def _shifted(T: np.ndarray, dx: float) -> np.ndarray:
    out = T.copy()
    out[0, 3] += dx
    return out
