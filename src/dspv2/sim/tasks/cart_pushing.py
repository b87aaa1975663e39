"""Cart Pushing (DSPv2 §Tasks): grasp the handle of a shopping cart with both grippers and push it
1.5 m through the room into a goal area without touching the obstacles.

The cart (sizes after ``reference/robots_reference.md`` §4, a smaller 60-100 L shopping cart):
footprint 0.85 x 0.55 m, handle bar (Ø 30 mm, 0.5 m wide) 1.0 m high and 3.5 cm behind the
basket, basket rim 0.88 m, 12.8 kg, a free body rolling on four wheels: two **fixed** rear wheels
(hinge axles) and two **swivel castors** (vertical swivel hinge, 4 cm trail, hinge axle), all
Ø 10 cm spheres. The rear axle cannot slide sideways, so the cart turns like a real one (about
its rear axle): the robot must steer it with its chassis (turning and side-stepping together) while
the arms hold the handle.

Scene (randomized per episode; "course frame" = the cart's start pose, x forward):

- the cart starts near the origin (±0.1 m, any heading; ``scene``: 1.2 m behind the room centre,
  heading ±0.15 rad); the robot starts 0.4-0.6 m behind its grasp spot (±0.1 m lateral,
  ±0.15 rad);
- the goal area (1.15 x 0.85 m marked rectangle) is centred 1.5 m ahead and 0.35-0.5 m to one side
  (original: heading ±0.1 rad; ``scene``: the path turns a corner, goal heading 0.30-0.45 rad);
- obstacles: original = two 0.4 x 0.4 x 0.5 m cardboard boxes, one in the straight-ahead path
  (pushing straight collides) and one beside the route on the other side; ``scene`` = a
  different room: collidable side wall along the route, a round bin (Ø 0.4 m) and a low cabinet,
  new floor and wall textures and colours, and the room walls closer in. Obstacles are placed by
  rejection sampling so that the straight push hits one of them while the expert's nominal curve
  (cart + robot footprints) keeps 8 cm of clearance from all.

Stage (physics only):

- ``success``: all four corners of the cart's footprint inside the goal rectangle, the cart
  (nearly) at rest and upright, and no contact between the cart or the robot and any obstacle at
  any time of the episode (contacts are tracked every control step).

Failures (episode ends): the cart or the robot touched an obstacle; the cart tipped over.

Expert: drives up behind the handle, grasps it from behind with both grippers (horizontal
approach, fingers closing vertically on the bar), then tracks a smooth route (a cubic Hermite
curve of the rear-axle centre, shape jittered, checked against the obstacles) closed-loop on the
cart's measured pose, as a unicycle at the rear axle; the chassis turns and side-steps to produce
that motion while the arms twist the handle by up to 35 % of each turn (steering shared between
chassis and arms). Its action noise is kept consistent with the held cart (see
:meth:`CartPushingExpert._action`). Stops in the goal area.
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
    COLLIDE_WORLD,
    Expert,
    SceneBuilder,
    Simulation,
    Task,
    TaskStatus,
    geom,
    static_body,
    sub,
)


@dataclass(frozen=True)
class CartSpec:
    """Cart frame: origin on the floor under the footprint centre, x forward (away from the handle)."""

    length: float = 0.85
    width: float = 0.55
    wheel_radius: float = 0.05
    wheel_x: float = 0.32  # axle / swivel axis distance from the centre
    wheel_y: float = 0.22
    castor_trail: float = 0.04
    basket_length: float = 0.78
    basket_width: float = 0.52
    basket_bottom: float = 0.46
    basket_top: float = 0.88
    handle_height: float = 1.0
    handle_x: float = -0.425  # handle bar axis (3.5 cm behind the basket)
    handle_radius: float = 0.015
    handle_width: float = 0.50

    @property
    def rear_axle_x(self) -> float:
        return -self.wheel_x


@dataclass(frozen=True)
class GoalSpec:
    length: float = 1.15  # along the goal heading
    width: float = 0.85
    distance: float = 1.5  # ahead of the cart's start (course frame x)


BOX = (0.4, 0.4, 0.5)  # cardboard box (x, y, z)
BIN_RADIUS, BIN_HEIGHT = 0.2, 0.6
CABINET = (0.5, 0.35, 0.45)
CLEARANCE = 0.08  # obstacles keep this distance from the expert's nominal swept footprints
ROBOT_RADIUS = 0.30
HELD_FRACTION = 0.8  # share of the cart's path that must be pushed with both hands on the handle


@register_task
class CartPushing(Task):
    name = "CartPushing"
    stages = ("success",)
    variants = ("scene",)
    max_steps = 400
    tracked_objects = ("cart",)

    cart = CartSpec()
    goal = GoalSpec()
    # where the expert holds the handle: base centre this far behind the bar axis (m)
    grasp_reach = 0.47

    # ------------------------------------------------------------------------------- build
    def build(self, scene: SceneBuilder) -> None:
        c = self.cart
        metal = scene.material("cart_metal", (0.62, 0.64, 0.68, 1))
        plastic = scene.material("cart_handle", (0.85, 0.15, 0.12, 1))
        rubber = scene.material("cart_wheel", (0.12, 0.12, 0.12, 1))
        goal_mat = scene.material("cart_goal", (0.20, 0.60, 0.30, 1))
        if self.variant == "scene":
            self._restyle_room(scene)
        # ---- the cart: a free body; all collision geoms are boxes/capsules/spheres
        cart = sub(scene.worldbody, "body", name="cart", pos=(0, 0, 0))
        sub(cart, "freejoint", name="cart")
        wall = 0.008
        bl, bw = c.basket_length, c.basket_width
        bz0, bz1 = c.basket_bottom, c.basket_top
        hz = (bz1 - bz0) / 2
        parts = [  # name, size (half), pos, mass
            ("cart_tray", (0.34, 0.21, 0.01), (0.0, 0.0, 0.14), 2.6),
            ("cart_rail_l", (0.38, 0.015, 0.015), (0.0, c.wheel_y, 0.11), 0.9),
            ("cart_rail_r", (0.38, 0.015, 0.015), (0.0, -c.wheel_y, 0.11), 0.9),
            ("cart_bottom", (bl / 2, bw / 2, wall / 2), (0.0, 0.0, bz0 + wall / 2), 1.4),
            ("cart_front", (wall / 2, bw / 2, hz), (bl / 2 - wall / 2, 0.0, bz0 + hz), 0.9),
            ("cart_back", (wall / 2, bw / 2, hz), (-bl / 2 + wall / 2, 0.0, bz0 + hz), 0.9),
            ("cart_side_l", (bl / 2, wall / 2, hz), (0.0, bw / 2 - wall / 2, bz0 + hz), 1.0),
            ("cart_side_r", (bl / 2, wall / 2, hz), (0.0, -bw / 2 + wall / 2, bz0 + hz), 1.0),
        ]
        for name, size, pos, mass in parts:
            geom(cart, name, "box", size, pos=pos, mass=mass, material=metal)
        # legs from the rails to the basket corners, and the handle posts
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            leg = (sx * 0.36, sy * c.wheel_y, 0.12, sx * (bl / 2 - 0.02), sy * (bw / 2 - 0.02), bz0)
            geom(cart, f"cart_leg{i}", "capsule", (0.012,), fromto=leg, mass=0.25, material=metal)
        hy = c.handle_width / 2
        for i, sy in enumerate((1, -1)):
            post = (-bl / 2 + 0.01, sy * (bw / 2 - 0.01), bz1 - 0.05, c.handle_x, sy * hy, c.handle_height)
            geom(cart, f"cart_post{i}", "capsule", (0.012,), fromto=post, mass=0.3, material=metal)
        bar = (c.handle_x, -hy, c.handle_height, c.handle_x, hy, c.handle_height)
        geom(
            cart,
            "cart_handle",
            "capsule",
            (c.handle_radius,),
            fromto=bar,
            mass=0.4,
            material=plastic,
            friction=(1.0, 0.01, 0.001),
        )
        # wheels: fixed rear axles, front swivel castors with trail
        r = c.wheel_radius
        wheel_geom = {
            "type": "sphere",
            "size": (r,),
            "mass": 0.25,
            "material": rubber,
            "friction": (1.0, 0.005, 0.0001),
            **COLLIDE_WORLD,
        }
        for side, sy in (("l", 1), ("r", -1)):
            w = sub(cart, "body", name=f"cart_wheel_r{side}", pos=(-c.wheel_x, sy * c.wheel_y, r))
            sub(
                w,
                "joint",
                name=f"cart_axle_r{side}",
                type="hinge",
                axis=(0, 1, 0),
                damping=0.002,
                armature=0.001,
            )
            sub(w, "geom", name=f"cart_wheel_r{side}", **wheel_geom)
            fork = sub(cart, "body", name=f"cart_castor_f{side}", pos=(c.wheel_x, sy * c.wheel_y, r))
            sub(
                fork,
                "joint",
                name=f"cart_swivel_f{side}",
                type="hinge",
                axis=(0, 0, 1),
                damping=0.01,
                armature=0.002,
            )
            geom(
                fork,
                f"cart_fork_f{side}",
                "box",
                (c.castor_trail / 2 + 0.01, 0.012, 0.01),
                solid=False,
                pos=(-c.castor_trail / 2, 0, r + 0.005),
                mass=0.1,
                material=metal,
            )
            w = sub(fork, "body", name=f"cart_wheel_f{side}", pos=(-c.castor_trail, 0, 0))
            sub(
                w,
                "joint",
                name=f"cart_axle_f{side}",
                type="hinge",
                axis=(0, 1, 0),
                damping=0.002,
                armature=0.001,
            )
            sub(w, "geom", name=f"cart_wheel_f{side}", **wheel_geom)
        # the wheels touch the floor (and obstacles), never their own cart
        for side in ("l", "r"):
            for wheel in (f"cart_wheel_r{side}", f"cart_wheel_f{side}", f"cart_castor_f{side}"):
                scene.exclude("cart", wheel)
        # ---- goal area: a marked rectangle (visual) on a static body
        g = self.goal
        goal = static_body(scene, "cart_goal")
        geom(
            goal,
            "cart_goal",
            "box",
            (g.length / 2, g.width / 2, 0.0008),
            solid=False,
            pos=(0, 0, 0.0009),
            material=goal_mat,
        )
        t = 0.025
        for name, size, pos in (
            ("cart_goal_edge0", (g.length / 2, t / 2, 0.001), (0, g.width / 2 - t / 2, 0.0012)),
            ("cart_goal_edge1", (g.length / 2, t / 2, 0.001), (0, -g.width / 2 + t / 2, 0.0012)),
            ("cart_goal_edge2", (t / 2, g.width / 2, 0.001), (g.length / 2 - t / 2, 0, 0.0012)),
            ("cart_goal_edge3", (t / 2, g.width / 2, 0.001), (-g.length / 2 + t / 2, 0, 0.0012)),
        ):
            geom(goal, name, "box", size, solid=False, pos=pos, rgba=(0.95, 0.95, 0.95, 1))
        # ---- obstacles: static bodies, placed at reset
        self.obstacle_names: list[str] = []
        if self.variant == "scene":
            side_wall = scene.material("corridor_wall", (0.36, 0.48, 0.62, 1))
            bin_mat = scene.material("bin", (0.20, 0.30, 0.25, 1))
            cab_mat = scene.material("cabinet", (0.70, 0.62, 0.50, 1))
            self._obstacle(scene, "corridor_wall", "box", (1.6, 0.05, 0.6), side_wall)
            self._obstacle(scene, "bin", "cylinder", (BIN_RADIUS, BIN_HEIGHT / 2), bin_mat)
            self._obstacle(scene, "cabinet", "box", tuple(v / 2 for v in CABINET), cab_mat)
        else:
            box_mat = scene.material("cardboard", (0.72, 0.55, 0.36, 1))
            self._obstacle(scene, "box_a", "box", tuple(v / 2 for v in BOX), box_mat)
            self._obstacle(scene, "box_b", "box", tuple(v / 2 for v in BOX), box_mat)

    def _obstacle(
        self, scene: SceneBuilder, name: str, kind: str, size: tuple[float, ...], material: str
    ) -> None:
        body = static_body(scene, name)
        half_h = size[-1] if kind == "box" else size[1]
        geom(body, name, kind, size, pos=(0, 0, half_h), material=material)
        self.obstacle_names.append(name)

    @staticmethod
    def _restyle_room(scene: SceneBuilder) -> None:
        """The ``scene`` variant's different background: floor texture, wall colour, a smaller room."""
        tex = scene.asset.find("texture[@name='floor_tex']")
        mat = scene.asset.find("material[@name='wall_mat']")
        if tex is None or mat is None:
            raise RuntimeError("the scene variant expects the room of SceneBuilder.add_room()")
        tex.attrib.update(
            {
                "builtin": "checker",
                "rgb1": "0.42 0.30 0.22",
                "rgb2": "0.50 0.37 0.27",
                "width": "32",
                "height": "32",
            }
        )
        floor_mat = scene.asset.find("material[@name='floor_mat']")
        floor_mat.attrib["texrepeat"] = "20 3"
        mat.attrib["rgba"] = "0.55 0.68 0.60 1"
        d, h, t = 4.0, 1.5, 0.05
        for name, pos, size in (
            ("wall_n", (d + t, 0, h), (t, d, h)),
            ("wall_s", (-d - t, 0, h), (t, d, h)),
            ("wall_e", (0, d + t, h), (d, t, h)),
            ("wall_w", (0, -d - t, h), (d, t, h)),
        ):
            wall = scene.worldbody.find(f"geom[@name='{name}']")
            if wall is not None:
                wall.attrib.update({"pos": " ".join(map(str, pos)), "size": " ".join(map(str, size))})

    def bind(self, sim: Simulation) -> None:
        self.bind_common(sim)
        m = sim.model
        self.cart_geoms = sim.geoms_of("cart", subtree=True)
        self.obstacle_geoms = sim.geoms_of(*self.obstacle_names)
        self.mover_geoms = self.cart_geoms | self.robot_geoms
        self.cart_body = m.body("cart").id
        self.handle_geoms = frozenset({m.geom("cart_handle").id})

    # ------------------------------------------------------------------------------- episode
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        c, g = self.cart, self.goal
        cart_pose = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi)])
        if self.variant == "scene":
            cart_pose[:2] = (-1.2, 0.0) + rng.uniform(-0.1, 0.1, 2)
            cart_pose[2] = rng.uniform(-0.15, 0.15)
        self.cart_start = cart_pose
        behind = c.handle_x - self.grasp_reach - rng.uniform(0.4, 0.6)
        robot = geometry.se2_compose(
            cart_pose, np.array([behind, rng.uniform(-0.1, 0.1), rng.uniform(-0.15, 0.15)])
        )
        sim.set_robot_start(robot)
        sim.set_free_body_pose("cart", (cart_pose[0], cart_pose[1], 0.0005), float(cart_pose[2]))
        side = float(rng.choice((-1.0, 1.0)))
        if self.variant == "scene":
            goal_local = np.array([g.distance, side * rng.uniform(0.35, 0.5), side * rng.uniform(0.30, 0.45)])
        else:
            goal_local = np.array([g.distance, side * rng.uniform(0.35, 0.5), rng.uniform(-0.1, 0.1)])
        self.goal_local = goal_local
        self.goal_pose = geometry.se2_compose(cart_pose, goal_local)
        self.place_static(sim, "cart_goal", self.goal_pose[:2], self.goal_pose[2])
        self.side = side
        self.obstacles_local = self._place_obstacles(rng, goal_local, side)
        for name, pose in self.obstacles_local.items():
            w = geometry.se2_compose(cart_pose, pose)
            self.place_static(sim, name, w[:2], w[2])
        self._collided = False
        self._collision: str | None = None
        self._last_xy: np.ndarray | None = None
        self.path = self.path_held = 0.0  # metres the cart moved, and with both hands on the handle

    # ---- layout
    def nominal_path(self, goal_local: np.ndarray, n: int = 60, k: float = 1.0) -> np.ndarray:
        """(n, 3) cart poses (course frame) along the expert's route: a cubic Hermite curve of the
        rear-axle centre from the start to the goal pose (the cart's heading = its tangent, so the
        fixed rear wheels roll without side slip); ``k`` scales the end tangents (1 = nominal)."""
        ax = self.cart.rear_axle_x
        p0 = np.array([ax, 0.0])
        p1 = geometry.se2_compose(goal_local, np.array([ax, 0.0, 0.0]))[:2]
        return hermite_poses(p0, 0.0, p1, float(goal_local[2]), n, offset=-ax, k=k)

    def route_clearance(self, route: np.ndarray) -> float:
        """Smallest distance (m) between the obstacles and the cart + chassis footprints along a
        route of cart poses in the course frame (negative: they overlap)."""
        pts = np.concatenate([self.footprint_points(p) for p in route])
        return min(self._obstacle_distance(n, p, pts) for n, p in self.obstacles_local.items())

    def footprint_points(self, cart_pose: np.ndarray) -> np.ndarray:
        """Boundary points (course frame) of the cart and the robot (chassis disc) at a cart pose."""
        c = self.cart
        L, W = c.length / 2, c.width / 2
        k = np.linspace(-1, 1, 9)
        rect = np.concatenate(
            [np.stack([k * L, np.full(9, W)], 1), np.stack([k * L, np.full(9, -W)], 1)]
            + [np.stack([np.full(7, x), np.linspace(-W, W, 7)], 1) for x in (L, -L)]
        )
        base_x = c.handle_x - self.grasp_reach
        a = np.linspace(0, 2 * math.pi, 20, endpoint=False)
        disc = np.stack([base_x + ROBOT_RADIUS * np.cos(a), ROBOT_RADIUS * np.sin(a)], 1)
        pts = np.concatenate([rect, disc, [[base_x, 0.0]]])
        cs, sn = math.cos(cart_pose[2]), math.sin(cart_pose[2])
        return pts @ np.array([[cs, sn], [-sn, cs]]) + cart_pose[:2]

    def _obstacle_distance(self, name: str, pose: np.ndarray, pts: np.ndarray) -> float:
        """Signed distance (m, < 0 inside) from the points to an obstacle's footprint."""
        rel = pts - pose[:2]
        cs, sn = math.cos(pose[2]), math.sin(pose[2])
        local = rel @ np.array([[cs, -sn], [sn, cs]])
        if name == "bin":
            return float((np.linalg.norm(local, axis=1) - BIN_RADIUS).min())
        half = {"corridor_wall": (1.6, 0.05), "cabinet": (CABINET[0] / 2, CABINET[1] / 2)}.get(
            name, (BOX[0] / 2, BOX[1] / 2)
        )
        q = np.abs(local) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(np.maximum(q[:, 0], q[:, 1]), 0.0)
        return float((outside + inside).min())

    def _place_obstacles(
        self, rng: np.random.Generator, goal_local: np.ndarray, side: float
    ) -> dict[str, np.ndarray]:
        """Rejection sampling per obstacle (deterministic per rng): each keeps ``CLEARANCE`` from the
        nominal route's footprints; the blocker also overlaps the footprints of a straight push."""
        route = np.concatenate([self.footprint_points(p) for p in self.nominal_path(goal_local)])
        straight = np.concatenate(
            [self.footprint_points(np.array([x, 0.0, 0.0])) for x in np.linspace(0.0, self.goal.distance, 30)]
        )
        u = rng.uniform
        if self.variant == "scene":
            samplers = {
                # wall along the outside of the turn, bin in the straight-ahead path, cabinet inside
                "corridor_wall": lambda: (u(0.9, 1.3), side * u(1.25, 1.45), side * u(0.2, 0.4)),
                "bin": lambda: (u(1.3, 2.0), -side * u(0.0, 0.4), 0.0),
                "cabinet": lambda: (u(-0.3, 0.4), -side * u(0.75, 0.95), u(-0.3, 0.3)),
            }
            blocker = "bin"
        else:
            samplers = {
                "box_a": lambda: (u(1.0, 1.8), -side * u(0.0, 0.4), u(-0.4, 0.4)),  # straight ahead
                "box_b": lambda: (u(0.2, 1.2), side * u(0.75, 1.15), u(-0.4, 0.4)),  # outside the curve
            }
            blocker = "box_a"
        poses = {}
        for name, sample in samplers.items():
            for _ in range(1000):
                pose = np.array(sample(), dtype=float)
                if self._obstacle_distance(name, pose, route) <= CLEARANCE:
                    continue
                if name == blocker and self._obstacle_distance(name, pose, straight) > -0.05:
                    continue
                poses[name] = pose
                break
            else:
                raise RuntimeError(f"could not place obstacle {name!r} for goal {goal_local}")
        return poses

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        return {
            "cart": sim.body_pose("cart"),
            "cart_start": self.cart_start.copy(),
            "goal_pose": self.goal_pose.copy(),
            "goal_local": self.goal_local.copy(),
            "cart_spec": self.cart,
            "obstacles": {
                n: geometry.se2_compose(self.cart_start, p) for n, p in self.obstacles_local.items()
            },
        }

    def cart_planar(self, sim: Simulation) -> np.ndarray:
        T = sim.body_pose("cart")
        return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])

    def in_goal(self, sim: Simulation) -> bool:
        """All four footprint corners inside the goal rectangle."""
        c, g = self.cart, self.goal
        pose = self.cart_planar(sim)
        corners = np.array([[sx * c.length / 2, sy * c.width / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        for corner in corners:
            w = geometry.se2_compose(pose, corner)
            local = geometry.se2_delta(self.goal_pose, w)
            if abs(local[0]) > g.length / 2 or abs(local[1]) > g.width / 2:
                return False
        return True

    def evaluate(self, sim: Simulation) -> TaskStatus:
        pairs = sim.contact_pairs()
        if not self._collided:
            for a, b in pairs:
                if (a in self.obstacle_geoms and b in self.mover_geoms) or (
                    b in self.obstacle_geoms and a in self.mover_geoms
                ):
                    self._collided = True
                    mover = b if a in self.obstacle_geoms else a
                    who = "cart" if mover in self.cart_geoms else "robot"
                    other = a if mover == b else b
                    self._collision = (
                        f"{who} geom {sim.model.geom(mover).name!r} hit {sim.model.geom(other).name!r}"
                    )
                    break
        T = sim.body_pose("cart")
        # the push must be made holding the handle: the cart's path counts as held while both pads
        # of both grippers touch the handle bar
        xy = T[:2, 3].copy()
        moved = 0.0 if self._last_xy is None else float(np.linalg.norm(xy - self._last_xy))
        self._last_xy = xy
        both_hands = all(self.gripped(pairs, self.handle_geoms, side) for side in ("left", "right"))
        self.path += moved
        self.path_held += moved if both_hands else 0.0
        upright = T[2, 2]
        speed = float(np.linalg.norm(sim.body_velocity("cart")[:3]))
        success = (
            (not self._collided)
            and upright > math.cos(math.radians(10))
            and speed < 0.05
            and self.in_goal(sim)
            and self.held_fraction >= HELD_FRACTION
        )
        failure = None
        if self._collided:
            failure = f"collision with an obstacle ({self._collision})"
        elif upright < math.cos(math.radians(30)):
            failure = "the cart tipped over"
        return TaskStatus({"success": success}, failure)

    @property
    def held_fraction(self) -> float:
        """Share of the cart's path so far travelled with both hands gripping the handle."""
        return self.path_held / self.path if self.path > 0 else 0.0

    @property
    def collided(self) -> bool:
        """Latched: the cart or the robot has touched an obstacle during this episode."""
        return self._collided

    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> CartPushingExpert:
        return CartPushingExpert(env, rng, **kwargs)


def hermite_poses(
    p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float, n: int, offset: float = 0.0, k: float = 1.0
) -> np.ndarray:
    """(n, 3) poses along a cubic Hermite curve from (p0, yaw0) to (p1, yaw1); each pose's heading is
    the curve's tangent and its position is ``offset`` ahead of the curve point along that heading."""
    d = k * float(np.linalg.norm(p1 - p0))
    t0 = d * np.array([math.cos(yaw0), math.sin(yaw0)])
    t1 = d * np.array([math.cos(yaw1), math.sin(yaw1)])
    s = np.linspace(0.0, 1.0, n)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    p = h00 * p0 + h10 * t0 + h01 * p1 + h11 * t1
    dh00, dh10, dh01, dh11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    dp = dh00 * p0 + dh10 * t0 + dh01 * p1 + dh11 * t1
    yaw = np.arctan2(dp[:, 1], dp[:, 0])
    p = p + offset * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    return np.concatenate([p, yaw[:, None]], 1)


class CartPushingExpert(Expert):
    """Two-handed handle grasp, then steering along the rear-axle route; see the module docstring.

    Steering is shared: the chassis turns (and side-steps) by ``1 - arm_share`` of the cart's
    heading change and the arms twist the handle about its centre by the rest, so the cart's yaw
    relative to the chassis changes along the route (the arms really steer, by up to ~9 deg).

    Args:
        noise: smooth action-noise scale (see :class:`~dspv2.sim.expert.Expert`).
        jitter: randomize the plan (grasp spacing, speeds, route shape, arms' share, timing).
        stop_short: metres of the route left undriven (tests: the cart stops short of the goal).
        straight: push straight ahead instead of following the route (tests: hits an obstacle).
    """

    def __init__(
        self,
        env: Any,
        rng: np.random.Generator,
        noise: float = 0.5,
        jitter: bool = True,
        stop_short: float = 0.0,
        straight: bool = False,
    ) -> None:
        super().__init__(env, rng, noise, jitter)
        u = self.draw
        self.hand_y = u(0.15, 0.19)  # grasp points on the bar, either side of the centre
        self.speed = u(0.35, 0.45)
        self.push_speed = u(0.28, 0.36)
        self.depth = u(-0.005, 0.005)  # bar centre relative to the pads' centre along the approach
        self.grip = u(0.15, 0.25)
        self.bend = u(0.85, 1.15)  # tangent scale of the route (shape diversity)
        self.arm_share = u(0.0, 0.35)
        self.stop_short = float(stop_short)
        self.straight = bool(straight)
        self._holding = False
        self._phi_now = 0.0  # the held cart's yaw relative to the chassis (the arms' part of the turn)

    def _action(self) -> np.ndarray:
        """The base class's action, with its smooth noise made consistent with the held cart.

        While both hands hold the handle, robot and cart move as one body whose fixed rear wheels
        cannot slide sideways: independent per-hand noise would twist the cart, and sideways chassis
        noise would push the rear axle sideways (the stiff arms then tip the cart onto one side's
        wheels). So the hands share one perturbation along the cart's heading, and the chassis'
        sideways noise is replaced by the one that keeps the rear axle rolling straight.
        """
        a = super()._action()
        if not self._holding:
            return a
        T_bc = geometry.se2_compose(
            np.array([self.task.grasp_reach, 0.0, self._phi_now]),
            np.array([-self.task.cart.handle_x, 0.0, 0.0]),
        )
        axle = geometry.se2_compose(T_bc, np.array([self.task.cart.rear_axle_x, 0.0, 0.0]))[:2]
        heading = np.array([math.cos(self._phi_now), math.sin(self._phi_now)])
        common = self._noise_arms["left_arm"][:2] @ heading * heading
        for arm in ("left_arm", "right_arm"):
            start = self.slices[arm].start
            a[start : start + 2] = self.cmd[arm][:2, 3] + common
            a[start + 2] = self.cmd[arm][2, 3]
        if np.any(self.chassis_cmd != 0):
            nx, _, nw = self._noise_chassis
            # rear-axle velocity (nx - nw * y, ny + nw * x) must stay along the cart's heading
            ny = (nx - nw * axle[1]) * heading[1] / heading[0] - nw * axle[0]
            a[self.slices["chassis"]] = self.chassis_cmd + np.array([nx, ny, nw])
        return a

    # ------------------------------------------------------------------------------- geometry
    def _handle_poses(self, back: float = 0.0, phi: float = 0.0) -> dict[str, np.ndarray]:
        """Tool poses (base frame) on the bar, its centre ``grasp_reach`` ahead of the base, the bar
        turned by ``phi`` about the vertical through its centre (the cart's yaw relative to the base)."""
        c: CartSpec = self.task.cart
        z = c.handle_height - self.kin.base_height
        centre = np.array([self.task.grasp_reach, 0.0, z])
        cp, sp = math.cos(phi), math.sin(phi)
        Rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
        out = {}
        for side, sy in (("left", 1.0), ("right", -1.0)):
            # approach = the cart's forward, finger axis = up (left) / down (right, the mirror)
            x_axis = Rz[:, 0]
            y_axis = np.array([0.0, 0.0, sy])
            T = np.eye(4)
            T[:3, :3] = np.stack([x_axis, y_axis, np.cross(x_axis, y_axis)], 1)
            pad = centre + Rz @ np.array([self.depth, sy * self.hand_y, 0.0])
            T[:3, 3] = pad - (self.kin.pad_centre - self.kin.tool_offset + back) * x_axis
            out[side] = T
        return out

    def _cart_to_base(self, phi: float) -> np.ndarray:
        """Planar pose of the base in the cart frame when the held cart is turned by ``phi``."""
        c: CartSpec = self.task.cart
        # cart origin in the base frame: bar centre, then back along the turned cart axis
        T_bc = geometry.se2_compose(
            np.array([self.task.grasp_reach, 0.0, phi]), np.array([-c.handle_x, 0.0, 0.0])
        )
        return geometry.se2_inverse(T_bc)

    def _phi(self, route: np.ndarray) -> np.ndarray:
        return self.arm_share * (route[:, 2] - route[0, 2])

    def _chassis_clearance(self, route: np.ndarray, phi: np.ndarray) -> float:
        """Smallest distance from the obstacles to the chassis disc along the route (course frame)."""
        a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        ring = ROBOT_RADIUS * np.stack([np.cos(a), np.sin(a)], 1)
        pts = np.concatenate(
            [geometry.se2_compose(p, self._cart_to_base(f))[:2] + ring for p, f in zip(route, phi)]
        )
        return min(self.task._obstacle_distance(n, p, pts) for n, p in self.task.obstacles_local.items())

    # ------------------------------------------------------------------------------- script
    def script(self) -> Iterator[None]:
        info = self.task.privileged(self.sim)
        cart0 = info["cart_start"]
        c: CartSpec = self.task.cart
        grasp_spot = geometry.se2_compose(cart0, self._cart_to_base(0.0))
        bar = geometry.se2_compose(cart0, np.array([c.handle_x, 0.0, 0.0]))
        self.look_at(np.array([bar[0], bar[1], c.handle_height]))
        # 1. drive up behind the handle with the hands 10 cm short of the bar, reach in, close
        pre = self._handle_poses(back=0.10)
        self.plan(2.0, left=pre["left"], right=pre["right"])
        yield from self.wait(0.3)
        yield from self.drive_to(grasp_spot, max_speed=self.speed)
        yield from self.wait_motions()
        grasp = self._handle_poses()
        yield from self.move(1.0, left=grasp["left"], right=grasp["right"])
        self._holding = True
        yield from self.move(0.8, left_gripper=self.grip, right_gripper=self.grip)
        yield from self.wait(0.3)
        # 2. push along the route: per step the cart pose on the route gives the base pose (through
        #    the arms' share of the turn) and the hand poses that hold the turned handle
        goal = info["goal_local"]
        if self.straight:
            route = np.array([[x, 0.0, 0.0] for x in np.linspace(0.0, goal[0], 60)])
        else:
            route = self.task.nominal_path(goal, n=200, k=self.bend)
            if self.task.route_clearance(route[::4]) < 0.04:  # the jittered shape comes too close
                route = self.task.nominal_path(goal, n=200)
        phi = self._phi(route)
        if self.arm_share > 0 and self._chassis_clearance(route[::4], phi[::4]) < 0.04:
            self.arm_share = 0.0  # the turned chassis would pass too close: steer with it alone
            phi = self._phi(route)
        # 3. track the route closed-loop on the *cart's* measured pose, as a unicycle at the rear
        #    axle (the only motions its fixed wheels allow): steer towards the reference by curvature,
        #    catch up along it by speed; the next cart pose then gives the chassis target through the
        #    grasp (arms' share of the turn) and the hands' poses
        ax = self.task.cart.rear_axle_x
        axle_route = np.array([geometry.se2_compose(p, np.array([ax, 0.0, 0.0])) for p in route])
        seg = np.maximum(np.linalg.norm(np.diff(axle_route[:, :2], axis=0), axis=1), 1e-6)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        kappa = np.gradient(np.unwrap(axle_route[:, 2]), arc)
        length = max(arc[-1] - self.stop_short, 0.0)
        self.look_at(np.array([*info["goal_pose"][:2], 0.3]))
        accel, v, s = 0.4, 0.0, 0.0
        for _ in range(round(30.0 / self.dt)):
            axle = geometry.se2_delta(
                cart0, geometry.se2_compose(self.task.cart_planar(self.sim), [ax, 0.0, 0.0])
            )
            if s >= length and geometry.se2_delta(_interp(axle_route, arc, s), axle)[0] > -0.005:
                break  # the end of the route, the cart no longer lagging behind it
            v = max(
                0.0,
                min(self.push_speed, v + accel * self.dt, math.sqrt(2 * accel * max(length - s, 0.0)) + 0.02),
            )
            s = min(s + v * self.dt, length)
            e = geometry.se2_delta(_interp(axle_route, arc, s), axle)  # actual axle w.r.t. the reference
            step = float(np.clip(v * self.dt - 0.5 * e[0], 0.0, 1.5 * self.push_speed * self.dt))
            turn = step * (float(np.interp(s, arc, kappa)) - 10.0 * e[1] - 5.0 * math.sin(e[2]))
            new_axle = geometry.se2_compose(
                axle, np.array([step * math.cos(turn / 2), step * math.sin(turn / 2), turn])
            )
            new_cart = geometry.se2_compose(cart0, geometry.se2_compose(new_axle, np.array([-ax, 0.0, 0.0])))
            f = self._phi_now = float(np.interp(s, arc, phi))
            target = geometry.se2_compose(new_cart, self._cart_to_base(f))
            self.chassis_cmd = geometry.se2_delta(self.sim.base_world(), target)
            hands = self._handle_poses(phi=f)
            self.cmd["left_arm"], self.cmd["right_arm"] = hands["left"], hands["right"]
            yield
        self.chassis_cmd = np.zeros(3)
        yield from self.wait(1.5)


def _interp(route: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    """Pose at arc length ``s`` along a route of poses (linear position, shortest-way yaw)."""
    i = int(np.clip(np.searchsorted(arc, s) - 1, 0, len(arc) - 2))
    f = (s - arc[i]) / max(arc[i + 1] - arc[i], 1e-9)
    a, b = route[i], route[i + 1]
    yaw = a[2] + f * geometry.wrap_angle(b[2] - a[2])
    return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), yaw])
