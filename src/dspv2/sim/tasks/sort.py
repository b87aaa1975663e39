"""Sort (DSPv2 §Tasks): stack two popcorn buckets scattered on the floor into the largest popcorn
tube: first the medium bucket into the tube (``stack_1``), then the small bucket into the medium
one (``stack_2``).

Objects (free bodies on the floor; sizes from ``reference/robots_reference.md`` §4). Each is a
hollow tapered tub built from primitives: a ring of thin box panels, each tilted outwards by the
taper, plus a disc bottom. Radii are outer corner radii of the panel ring; the bottoms are
72-75 % of the tops, so the tubs nest (each inner tub clears the next one's inner wall at any
relative yaw, resting on its bottom):

============  ======  ====================  ===========  ======  ========  =======
tub           sides   top / bottom Ø (cm)   height (cm)  wall    bottom    mass
============  ======  ====================  ===========  ======  ========  =======
tube          16      20.0 / 15.0           26           4 mm    12 mm     150 g
bucket_1      16      16.5 / 12.4           18           4 mm    10 mm     50 g
bucket_2      16      13.5 / 10.0           14           4 mm    10 mm     35 g
============  ======  ====================  ===========  ======  ========  =======

Variant ``shape`` (DSPv2 "Object Shape": novel shape, smaller relative size): both buckets become
hexagonal (6 flat panels) and about 20 % smaller: bucket_1 13.2 / 9.9 Ø x 14.4 cm (32 g),
bucket_2 10.0 / 7.2 Ø x 11.2 cm (20 g) (corner diameters); the tube is unchanged.

The tub contacts are stiffer than MuJoCo's default (``solref`` 0.01 s instead of 0.02 s) and the
bottoms are thicker than real paper ones: a bucket dropped 10-20 cm into a tub hits at ~1.5-2 m/s,
and with softer contacts or thinner bottoms its walls sank through the bottom below it.

Scene (per episode): the robot starts near the origin (±0.1 m, ±0.25 rad); the tube 1.3-1.8 m ahead
(±0.5 m lateral) and the two buckets anywhere 0.9-2.2 m ahead and ±0.9 m lateral, all upright at
random yaws, at least 0.7 m apart.

Stages (physics only; "inside" = the inner tub's bottom centre lies within the outer tub's inner
volume: between its bottom and its rim, closer to its axis than its inner wall):

- ``stack_1``: bucket_1 inside the tube, upright within 30 deg, released (no robot contact), at rest
  (< 5 cm/s); the tube upright within 20 deg and standing on the floor;
- ``stack_2``: bucket_2 inside bucket_1 the same way, while ``stack_1`` holds.

Failures (episode ends): the tube tips over (> 45 deg); a bucket tips over on the floor (> 45 deg,
outside the tube); a bucket touches the floor after it was lifted (dropped, or put down outside the
tube).

Expert: for each bucket in turn (left gripper for bucket_1, right for bucket_2) it picks an approach
heading that puts one rim panel exactly beside the chosen hand, and a chassis route (straight, or
through one via point) that keeps the chassis clear of the other objects; it drives there with the
hand held high, crouches and leans deep (knee-fold ~1.0 rad + lean ~1.0 rad), pinches the panel's
rim from above (approach tilted 31-39 deg forward, 10-26 deg on the hexagons so the tilted pad stays on
one flat panel, fingers across the wall), lifts, carries the bucket above tube height to the tube,
centres it over the tube from the measured poses, lowers it until the fingers are just above the
tube rim, opens, lifts the hand away and stands up.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from dspv2 import geometry
from dspv2.sim.tasks import register_task
from dspv2.sim.tasks.base import (
    Expert,
    SceneBuilder,
    Simulation,
    Task,
    TaskStatus,
    geom,
    planar_frame,
    raised,
    rot2d,
    sub,
)


@dataclass(frozen=True)
class TubSpec:
    """A hollow tapered tub (m, kg); origin at the bottom centre, z up the axis.

    ``top_radius`` / ``bottom_radius`` are the outer corner radii of the panel ring.
    """

    name: str
    top_radius: float
    bottom_radius: float
    height: float
    sides: int
    mass: float
    wall: float = 0.004
    bottom: float = 0.010
    colors: tuple[tuple[float, float, float, float], tuple[float, float, float, float]] = (
        (0.85, 0.12, 0.12, 1.0),
        (0.96, 0.94, 0.90, 1.0),
    )

    @property
    def cos_half(self) -> float:
        return math.cos(math.pi / self.sides)

    def outer_apothem(self, z: float) -> float:
        """Distance from the axis to the outer face of a panel (middle) at height ``z``."""
        r = self.bottom_radius + (self.top_radius - self.bottom_radius) * z / self.height
        return r * self.cos_half

    def inner_apothem(self, z: float) -> float:
        """Distance from the axis to the inner face of a panel at height ``z`` (inscribed radius)."""
        return self.outer_apothem(z) - self.wall

    @property
    def taper(self) -> float:
        """Outward tilt of the panels from vertical (rad)."""
        return math.atan2((self.top_radius - self.bottom_radius) * self.cos_half, self.height)

    def scaled(self, name: str, factor: float, sides: int) -> TubSpec:
        return replace(
            self,
            name=name,
            top_radius=self.top_radius * factor,
            bottom_radius=self.bottom_radius * factor,
            height=self.height * factor,
            sides=sides,
            mass=self.mass * factor**2,  # same material: the area scales with the square
        )


TUBE = TubSpec(
    "tube",
    0.100,
    0.075,
    0.26,
    16,
    0.15,
    bottom=0.010,
    colors=((0.15, 0.30, 0.75, 1.0), (0.96, 0.94, 0.90, 1.0)),
)
BUCKET_1 = TubSpec("bucket_1", 0.0825, 0.062, 0.18, 16, 0.05)
BUCKET_2 = TubSpec("bucket_2", 0.0675, 0.050, 0.14, 16, 0.035)
# Object Shape variant: hexagonal, ~20 % smaller (bucket_2 a little more, so the hexagons nest at
# any relative yaw: its corner radius stays below bucket_1's inscribed radius)
SHAPE_BUCKET_1 = BUCKET_1.scaled("bucket_1", 0.8, 6)
SHAPE_BUCKET_2 = replace(BUCKET_2, top_radius=0.050, bottom_radius=0.036, height=0.112, sides=6, mass=0.020)

UPRIGHT_INSIDE_DEG = 30.0
# contacts of the thin tub parts: stiffer than MuJoCo's default (0.02 s), so a bucket dropped into
# a tub (~1.5-2 m/s) does not sink through a 4-10 mm wall or bottom before the contact pushes back
TUB_SOLREF = (0.01, 1.0)
TUBE_UPRIGHT_DEG = 20.0
TIPPED_DEG = 45.0
REST_SPEED = 0.05


def add_tub(scene: SceneBuilder, spec: TubSpec, friction: tuple[float, float, float]) -> None:
    """A free body ``spec.name``: ``sides`` tilted box panels (alternating colours) + a disc bottom."""
    n, t, h = spec.sides, spec.wall, spec.height
    mats = [scene.material(f"{spec.name}_{i}", c) for i, c in enumerate(spec.colors)]
    body = sub(scene.worldbody, "body", name=spec.name, pos=(0, 0, 0))
    sub(body, "freejoint", name=spec.name)
    a0 = spec.outer_apothem(0.0) - t / 2  # panel centre plane at the bottom / top
    a1 = spec.outer_apothem(h) - t / 2
    alpha = spec.taper
    slant = h / math.cos(alpha)
    width = (a0 + a1) * math.tan(math.pi / n) + t * math.tan(math.pi / n)  # mid-height chord + corner
    bottom_r = a0 - t / 2
    wall_area = n * width * slant
    bottom_area = math.pi * bottom_r**2
    density = spec.mass / (wall_area + bottom_area)
    solid = {"friction": friction, "solref": TUB_SOLREF}
    geom(
        body,
        f"{spec.name}_bottom",
        "cylinder",
        (bottom_r, spec.bottom / 2),
        pos=(0, 0, spec.bottom / 2),
        mass=density * bottom_area,
        material=mats[1],
        **solid,
    )
    for k in range(n):
        phi = 2 * math.pi * k / n
        u = np.array([math.cos(phi), math.sin(phi), 0.0])  # radial
        v = np.array([-math.sin(phi), math.cos(phi), 0.0])  # tangential
        normal = math.cos(alpha) * u - math.sin(alpha) * np.array([0, 0, 1.0])
        centre = (a0 + a1) / 2 * u + np.array([0, 0, h / 2])
        geom(
            body,
            f"{spec.name}_wall{k}",
            "box",
            (width / 2, t / 2, slant / 2),
            pos=centre,
            xyaxes=(*v, *normal),
            mass=density * width * slant,
            material=mats[k % 2],
            **solid,
        )


@register_task
class Sort(Task):
    name = "Sort"
    stages = ("stack_1", "stack_2")
    variants = ("shape",)
    max_steps = 600

    tube = TUBE

    @property
    def buckets(self) -> tuple[TubSpec, TubSpec]:
        if self.variant == "shape":
            return SHAPE_BUCKET_1, SHAPE_BUCKET_2
        return BUCKET_1, BUCKET_2

    @property
    def specs(self) -> dict[str, TubSpec]:
        b1, b2 = self.buckets
        return {"tube": self.tube, "bucket_1": b1, "bucket_2": b2}

    # ------------------------------------------------------------------------------- build
    def build(self, scene: SceneBuilder) -> None:
        for spec in self.specs.values():
            add_tub(scene, spec, friction=(0.7, 0.005, 0.0001))

    def bind(self, sim: Simulation) -> None:
        self.bind_common(sim)
        self.geoms = {name: sim.geoms_of(name) for name in self.specs}

    # ------------------------------------------------------------------------------- episode
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        start = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-0.25, 0.25)])
        sim.set_robot_start(start)
        R0 = rot2d(start[2])
        local = [np.array([rng.uniform(1.3, 1.8), rng.uniform(-0.5, 0.5)])]
        while len(local) < 3:  # rejection sampling: all objects >= 0.7 m apart
            p = np.array([rng.uniform(0.9, 2.2), rng.uniform(-0.9, 0.9)])
            if all(np.linalg.norm(p - q) >= 0.7 for q in local):
                local.append(p)
        self.start_xy = start[:2].copy()
        for name, p in zip(("tube", "bucket_1", "bucket_2"), local):
            xy = start[:2] + R0 @ p
            sim.set_free_body_pose(name, (xy[0], xy[1], 0.0005), rng.uniform(-math.pi, math.pi))
        self._lifted = {"bucket_1": False, "bucket_2": False}
        self._stacked_1 = False

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        out: dict[str, Any] = {name: sim.body_pose(name) for name in self.specs}
        out["specs"] = self.specs
        return out

    def inside(self, sim: Simulation, inner: str, outer: str) -> bool:
        """Whether ``inner``'s bottom centre lies within ``outer``'s inner volume (see the docstring)."""
        T_out = sim.body_pose(outer)
        T_in = sim.body_pose(inner)
        spec = self.specs[outer]
        p = (geometry.invert_transform(T_out) @ T_in[:, 3])[:3]
        z = float(p[2])
        if not -0.005 <= z <= spec.height:
            return False
        return math.hypot(p[0], p[1]) < spec.inner_apothem(max(z, 0.0))

    def evaluate(self, sim: Simulation) -> TaskStatus:
        pairs = sim.contact_pairs()
        touch = lambda a, b: sim.touching(pairs, a, b)  # noqa: E731
        up = {name: float(sim.body_pose(name)[2, 2]) for name in self.specs}
        speed = {name: float(np.linalg.norm(sim.body_velocity(name)[:3])) for name in self.specs}
        tube_ok = up["tube"] > math.cos(math.radians(TUBE_UPRIGHT_DEG)) and touch(
            self.geoms["tube"], self.floor_geoms
        )

        def resting_inside(inner: str, outer: str) -> bool:
            return (
                self.inside(sim, inner, outer)
                and float(sim.body_pose(inner)[:3, 2] @ sim.body_pose(outer)[:3, 2])
                > math.cos(math.radians(UPRIGHT_INSIDE_DEG))
                and not touch(self.geoms[inner], self.robot_geoms)
                and not touch(self.geoms[inner], self.floor_geoms)
                and speed[inner] < REST_SPEED
            )

        stack_1 = tube_ok and resting_inside("bucket_1", "tube")
        stack_2 = stack_1 and resting_inside("bucket_2", "bucket_1")
        failure = None
        if self.inside(sim, "bucket_2", "bucket_1") and not (self._stacked_1 or stack_1):
            failure = "bucket_2 put into bucket_1 before bucket_1 was in the tube (Stack-I comes first)"
        self._stacked_1 = self._stacked_1 or stack_1
        for name in ("bucket_1", "bucket_2"):
            g = self.geoms[name]
            held = self.held(pairs, g)
            on_floor = touch(g, self.floor_geoms)
            if held and not on_floor and sim.body_pose(name)[2, 3] > 0.03:
                self._lifted[name] = True
            if on_floor and self._lifted[name] and not self.inside(sim, name, "tube"):
                failure = failure or f"{name} dropped or put down outside the tube"
            elif on_floor and up[name] < math.cos(math.radians(TIPPED_DEG)):
                failure = failure or f"{name} tipped over"
        if up["tube"] < math.cos(math.radians(TIPPED_DEG)):
            failure = "tube tipped over"
        return TaskStatus({"stack_1": stack_1, "stack_2": stack_2}, failure)

    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> SortExpert:
        return SortExpert(env, rng, **kwargs)


def _yaw(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


CHASSIS_RADIUS = 0.30


class SortExpert(Expert):
    """Rim pinch from above, carry, drop into the tube; see the module docstring.

    Plans from the true object poses, re-planning from the measured base pose before each contact
    phase; after each grasp the bucket's pose in the hand is measured, so the bucket itself (not the
    hand) is centred over the tube.

    Args:
        noise: smooth action-noise scale (see :class:`~dspv2.sim.expert.Expert`).
        jitter: randomize the plan (reach, approach tilt, grasp depth, postures, speeds).
        place_offset: (x, y) metres added to the drop point in the world (tests: miss the tube).
        only_first: stop after the first bucket (tests).
    """

    def __init__(
        self,
        env: Any,
        rng: np.random.Generator,
        noise: float = 0.5,
        jitter: bool = True,
        place_offset: tuple[float, float] = (0.0, 0.0),
        only_first: bool = False,
    ) -> None:
        super().__init__(env, rng, noise, jitter)
        u = self.draw
        self.reach = u(0.50, 0.54)  # pad ahead of the base when grasping / placing
        self.side_offset = u(0.17, 0.20)  # pad beside the base centre line (towards the hand)
        self.tilt = u(0.55, 0.68)  # approach tilt from vertical, forward (rad)
        self.depth = u(0.022, 0.028)  # pad centre below the rim, along the wall
        self.crouch = u(0.95, 1.05)
        self.lean = u(0.95, 1.05)
        self.carry_clearance = u(0.08, 0.11)  # bucket bottom above the tube rim while carrying
        self.release_gap = u(0.008, 0.015)  # lowest pad point above the tube rim at release
        self.speed = u(0.40, 0.55)
        self.travel_height = u(0.28, 0.32)  # hand raised this much above the pre-grasp while driving
        self.place_offset = np.asarray(place_offset, float)
        self.only_first = only_first

    # ------------------------------------------------------------------------------- geometry
    def _obstacles(self, exclude: tuple[str, ...]) -> list[tuple[np.ndarray, float]]:
        """Floor objects the chassis must keep clear of: (centre xy, radius)."""
        info = self.task.privileged(self.sim)
        out = []
        for name, spec in info["specs"].items():
            if name not in exclude:
                out.append((info[name][:2, 3].copy(), spec.top_radius))
        return out

    def _free(self, a: np.ndarray, b: np.ndarray, obstacles: list[tuple[np.ndarray, float]]) -> bool:
        """Whether the chassis can drive straight from ``a`` to ``b`` (xy) without touching them.

        An obstacle the chassis is already close to (e.g. the tube right after a drop) only blocks
        segments that lead closer to it."""
        d = b - a
        L2 = float(d @ d)
        for c, r in obstacles:
            clear = CHASSIS_RADIUS + r + 0.05
            if np.linalg.norm(a - c) < clear:
                if float((a - c) @ d) < 0.0:
                    return False
                continue
            s = 0.0 if L2 < 1e-9 else min(max(float((c - a) @ d) / L2, 0.0), 1.0)
            if np.linalg.norm(a + s * d - c) < clear:
                return False
        return True

    def _route(
        self, candidates: list[tuple[float, np.ndarray]], obstacles: list[tuple[np.ndarray, float]]
    ) -> tuple[float, np.ndarray, list[np.ndarray]]:
        """(heading, base xy, via points): the first candidate reachable in a straight line, else the
        shortest detour through one via point on a ring around an obstacle; the first candidate
        if nothing is free."""
        here = self.sim.base_world()[:2]
        for heading, xy in candidates:
            if self._free(here, xy, obstacles):
                return heading, xy, []
        best: tuple[float, float, np.ndarray, np.ndarray] | None = None
        for heading, xy in candidates:
            for c, r in obstacles:
                ring = CHASSIS_RADIUS + r + 0.20
                for ang in np.linspace(0.0, 2 * math.pi, 16, endpoint=False):
                    via = c + ring * np.array([math.cos(ang), math.sin(ang)])
                    if self._free(here, via, obstacles) and self._free(via, xy, obstacles):
                        length = float(np.linalg.norm(via - here) + np.linalg.norm(xy - via))
                        if best is None or length < best[0]:
                            best = (length, heading, xy, via)
        if best is not None:
            return best[1], best[2], [best[3]]
        heading, xy = candidates[0]
        return heading, xy, []

    def _drive_route(self, heading: float, xy: np.ndarray, vias: list[np.ndarray]) -> Iterator[None]:
        for via in vias:
            yield from self.drive_to(
                np.array([via[0], via[1], heading]), max_speed=self.speed, tol=(0.05, 0.1)
            )
        yield from self.drive_to(np.array([xy[0], xy[1], heading]), max_speed=self.speed)

    def _grasp_frame(self, spec: TubSpec, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Tool rotation and pad position in a frame at the bucket's bottom centre whose y axis
        points at the grasped panel (left hand) or away from it (right hand)."""
        sgn = 1.0 if side == "left" else -1.0
        alpha = spec.taper
        u = np.array([0.0, sgn, 0.0])  # towards the panel
        up = np.array([0.0, 0.0, 1.0])
        slant = math.sin(alpha) * u + math.cos(alpha) * up  # up along the wall
        normal = math.cos(alpha) * u - math.sin(alpha) * up  # outward
        y = sgn * normal  # finger axis (towards base +y)
        tilt = self._tilt_for(spec)
        a = math.sin(tilt) * np.array([1.0, 0, 0]) - math.cos(tilt) * slant
        R = np.stack([a, y, np.cross(a, y)], axis=1)
        rim = (spec.outer_apothem(spec.height) - spec.wall / 2) * u + spec.height * up
        pad = rim - self.depth * slant
        return R, pad

    def _tilt_for(self, spec: TubSpec) -> float:
        """Approach tilt for this tub. The tilted pad's footprint on the wall spans
        ``L sin(t) + W cos(t)`` along the rim; on a flat-sided tub (hexagon) it must stay within the
        gripped panel, or the inner pad jams against the neighbouring panels."""
        if spec.sides >= 12:  # nearly round: neighbouring panels turn by <= 30 deg, no jam
            return self.tilt
        width, _, length = self.kin.pad_size
        half = 0.8 * spec.outer_apothem(spec.height - self.depth) * math.tan(math.pi / spec.sides)
        t = self.tilt
        while t > 0.0 and length * math.sin(t) + width * math.cos(t) > 2 * half:
            t -= 0.01
        return max(t, 0.0)

    def _tool_pose(
        self, T_base_frame: np.ndarray, spec: TubSpec, side: str, back: float = 0.0, up: float = 0.0
    ):
        R, pad = self._grasp_frame(spec, side)
        a = R[:, 0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pad - (self.kin.pad_centre - self.kin.tool_offset) * a - back * a + np.array([0, 0, up])
        return T_base_frame @ T

    def _grasp_candidates(self, name: str, side: str) -> list[tuple[float, np.ndarray]]:
        """(heading, base xy) per panel: that panel beside the hand, sorted by how directly the
        robot then faces the bucket from where it is now."""
        info = self.task.privileged(self.sim)
        spec: TubSpec = info["specs"][name]
        T = info[name]
        c = T[:2, 3]
        here = self.sim.base_world()
        bearing = math.atan2(c[1] - here[1], c[0] - here[0])
        sgn = 1.0 if side == "left" else -1.0
        out = []
        for k in range(spec.sides):
            phi = _yaw(T) + 2 * math.pi * k / spec.sides
            heading = geometry.wrap_angle(phi - sgn * math.pi / 2)
            # pad at (reach, sgn * side_offset) in the base frame; bucket centre is 'apothem' inside it
            rim_r = spec.outer_apothem(spec.height) - spec.wall / 2
            centre_in_base = np.array([self.reach, sgn * (self.side_offset - rim_r)])
            xy = c - rot2d(heading) @ centre_in_base
            out.append((float(heading), xy))
        out.sort(key=lambda hx: abs(geometry.wrap_angle(hx[0] - bearing)))
        return out

    def _frame_at(self, name: str, heading: float) -> np.ndarray:
        """World frame at the bucket's bottom centre with yaw ``heading`` (the grasp frame)."""
        T = np.eye(4)
        T[:3, :3] = _Rz(heading)
        T[:3, 3] = self.sim.body_pose(name)[:3, 3]
        return T

    def _body_base(self, name: str) -> np.ndarray:
        return self.world_to_base(self.sim.body_pose(name))

    # ------------------------------------------------------------------------------- script
    def script(self) -> Iterator[None]:
        for name, side in (("bucket_1", "left"), ("bucket_2", "right")):
            yield from self._pick(name, side)
            yield from self._place(name, side)
            if self.only_first:
                break
        yield from self.wait(1.0)

    def _pick(self, name: str, side: str) -> Iterator[None]:
        spec: TubSpec = self.task.specs[name]
        arm, grip = f"{side}_arm", f"{side}_gripper"
        self.look_at(self.sim.body_pose(name)[:3, 3])
        heading, xy, vias = self._route(self._grasp_candidates(name, side), self._obstacles((name,)))
        goal = np.array([xy[0], xy[1], heading])
        T_goal_frame = planar_frame(goal, self.kin.base_height, inverse=True) @ self._frame_at(name, heading)
        # drive with the hand high (above the tube rim, clear of every object on the floor) and the
        # torso half bent; crouch and lower the hand only at the goal
        high = self._tool_pose(T_goal_frame, spec, side, back=0.08, up=self.travel_height)
        other = "right_arm" if side == "left" else "left_arm"
        self.plan(1.5, **{arm: high, grip: 1.0, "torso": self.torso_pose(0.3, 0.4)})
        self.park(other, 1.5, self.tucked[other])
        yield from self.wait(0.8)
        yield from self._drive_route(heading, xy, vias)
        yield from self.wait_motions()
        # re-plan from the measured base pose: pre-grasp, descend, close
        torso = self.torso_pose(crouch=self.crouch, lean=self.lean)
        T_frame = self.world_to_base(self._frame_at(name, heading))
        yield from self.move(
            2.0, **{arm: self._tool_pose(T_frame, spec, side, back=0.08, up=0.04), "torso": torso}
        )
        T_frame = self.world_to_base(self._frame_at(name, heading))
        grasp = self._tool_pose(T_frame, spec, side)
        # slow descent: the torso may still be settling into the crouch (it yields to the arm while
        # the hand is high), and a fast swing would drag the fingers across the rim
        yield from self.move(1.8, **{arm: grasp})
        yield from self.move(0.7, **{grip: 0.0})
        yield from self.wait(0.4)
        # lift straight up, then rise to the carry height while half standing up
        yield from self.move(0.8, **{arm: raised(grasp, 0.08)})
        tool = geometry.pose_to_matrix(self.obs["state"][self.slices[arm]])
        self.T_bucket_tool = geometry.invert_transform(self._body_base(name)) @ tool
        self.R_hold = tool[:3, :3].copy()
        floor_z = -self.kin.base_height
        carry_bottom = floor_z + self.task.tube.height + self.carry_clearance
        T_bb = self._body_base(name)
        T_bb[2, 3] = carry_bottom
        carry = self._tool_for(T_bb)
        yield from self.move(1.5, **{arm: carry, "torso": self.torso_pose(crouch=0.5, lean=0.6)})

    def _tool_for(self, T_base_bucket: np.ndarray) -> np.ndarray:
        """Tool pose that puts the held bucket at ``T_base_bucket`` (hand orientation kept)."""
        T = T_base_bucket @ self.T_bucket_tool
        T[:3, :3] = self.R_hold
        return T

    def _place(self, name: str, side: str, into: str = "tube") -> Iterator[None]:
        """Carry the held bucket over the tub ``into``, lower it to just above the rim, let go."""
        arm, grip = f"{side}_arm", f"{side}_gripper"
        tube = self.task.tube
        info = self.task.privileged(self.sim)
        target = info[into][:2, 3] + self.place_offset
        self.look_at(np.array([target[0], target[1], tube.height]))
        # where the bucket hangs in the base frame now -> base poses that put it over the tube
        T_bb = self._body_base(name)
        held = T_bb[:2, 3]
        here = self.sim.base_world()
        bearing = math.atan2(target[1] - here[1], target[0] - here[0])
        candidates = []
        for dk in (0.0, 0.5, -0.5, 1.0, -1.0, 1.5, -1.5, 2.0, -2.0, 2.6, -2.6):
            heading = geometry.wrap_angle(bearing - math.atan2(held[1], held[0]) + dk)
            candidates.append((heading, target - rot2d(heading) @ held))
        heading, xy, vias = self._route(candidates, self._obstacles((name,)))
        yield from self._drive_route(heading, xy, vias)
        # centre the bucket over the tub (measured poses), then lower it until the fingers are
        # just above the highest rim there (the tube's, when the tub is already inside it)
        info = self.task.privileged(self.sim)
        target_base = self.world_to_base(info[into])[:3, 3] + self._world_vec_to_base(self.place_offset)
        rim = max(
            self.world_to_base(info[tub])[2, 3] + spec.height
            for tub, spec in info["specs"].items()
            if tub != name and np.linalg.norm(info[tub][:2, 3] - info[into][:2, 3]) < 0.1
        )
        T_bb = self._body_base(name)
        T_bb[:2, 3] = target_base[:2]
        yield from self.move(0.8, **{arm: self._tool_for(T_bb)})
        lowest_pad = self._lowest_pad_z(arm)
        drop = self.cmd[arm][2, 3] - lowest_pad  # tool point above the lowest pad point
        tool_z = rim + self.release_gap + drop
        T = self.cmd[arm].copy()
        T[2, 3] = tool_z
        torso = self.torso_pose(crouch=0.6, lean=0.85)
        yield from self.move(1.5, **{arm: T, "torso": torso})
        yield from self.wait(0.3)
        yield from self.move(0.6, **{grip: 1.0})
        yield from self.wait(0.3)
        away = self.cmd[arm].copy()
        away[:3, 3] -= 0.10 * away[:3, 0]
        away[2, 3] += 0.10
        yield from self.move(1.0, **{arm: away})
        self.park(arm, 1.5, self.tucked[arm])
        yield from self.move(1.5, torso=self.torso_pose(crouch=0.3, lean=0.4))

    def _lowest_pad_z(self, arm: str) -> float:
        """Height (base frame) of the lowest pad corner for the current commanded tool pose."""
        T = self.cmd[arm]
        a, z = T[:3, 0], T[:3, 2]
        width, _, length = self.kin.pad_size
        centre = T[:3, 3] + (self.kin.pad_centre - self.kin.tool_offset) * a
        return float(centre[2] - abs(a[2]) * length / 2 - abs(z[2]) * width / 2)

    def _world_vec_to_base(self, v: np.ndarray) -> np.ndarray:
        """A horizontal world offset (x, y) in base-frame axes (for ``place_offset``)."""
        R = self.sim.T_world_base()[:3, :3]
        return R.T @ np.array([v[0], v[1], 0.0])


def _Rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
