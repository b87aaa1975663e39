"""The task framework and the pieces tasks share. Adding a task = one new module in
``dspv2/sim/tasks/`` with a ``@register_task`` subclass of :class:`Task` and its :class:`Expert`;
the environment id ``dspv2/<Task.name>-v0`` appears automatically. Everything a task file needs
comes from this module (scene pieces, contact and release checks, the expert base class and its
geometry helpers), so one task reads on its own.

Layers (imports run one way): the environment (:mod:`dspv2.sim.env`, collection, rendering) uses
the tasks (this package and :mod:`dspv2.sim.expert`), which use the simulation (:mod:`~dspv2.sim.
simulation`, controller, robot, MJCF builder, cameras, lighting); nothing below imports upwards.

Lifecycle (driven by :class:`dspv2.sim.env.SimEnv`)::

    task = TaskCls(variant)             # validated variant (None = the original setup)
    scene = SceneBuilder(...); scene.set_lighting(task.lighting()); scene.add_room()
    add_robot(scene); task.build(scene)  # furniture and free objects into the MJCF
    sim = Simulation(scene)              # compile once per (task, variant)
    task.bind(sim)                       # cache ids
    per episode:  task.reset(sim, rng)   # robot start pose + object poses (reset time only)
                  task.reset_lighting(sim, rng)   # the light variant's lamp for this seed
                  sim.finish_reset()     # objects settle under physics
    per step:     flags = task.evaluate(sim)   -> TaskStatus(stages, failure)

Rules: objects are free bodies moved only by physics after reset (no welds, no equality
constraints, no pose writes); stage flags are computed from the physics state (poses, contacts),
and each check says what it refuses (a cheat that reaches the end state the wrong way must fail:
``tests/test_sim_cheats.py``). The environment latches stage flags (once achieved, a stage stays
achieved) and ends the episode when all stages are done or ``failure`` is set.
"""

from __future__ import annotations

import abc
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from dspv2.sim.expert import Expert, frame_from_x, planar_frame, raised, rot2d
from dspv2.sim.lighting import Lighting, LightVariation, apply_lighting, lamp_position
from dspv2.sim.mjcf import COLLIDE_WORLD, VISUAL, SceneBuilder, sub
from dspv2.sim.simulation import Simulation

__all__ = [
    "COLLIDE_WORLD",
    "VISUAL",
    "Carried",
    "Expert",
    "SceneBuilder",
    "Simulation",
    "Task",
    "TaskStatus",
    "add_table",
    "frame_from_x",
    "geom",
    "planar_frame",
    "raised",
    "rot2d",
    "static_body",
    "sub",
]


# ----------------------------------------------------------------------------------- scene pieces
def static_body(scene: SceneBuilder, name: str) -> ET.Element:
    """A static (mocap) body at the origin: furniture and markers, placed at reset by ``place_static``."""
    return sub(scene.worldbody, "body", name=name, mocap="true", pos=(0, 0, 0))


def geom(body: ET.Element, name: str, kind: str, size: Any, solid: bool = True, **attrs: Any) -> ET.Element:
    """A geom of a task element: solid (touches the robot and every object) or visual only (no mass)."""
    return sub(body, "geom", name=name, type=kind, size=size, **attrs, **(COLLIDE_WORLD if solid else VISUAL))


def add_table(
    scene: SceneBuilder,
    name: str,
    depth: float,
    length: float,
    height: float,
    thickness: float,
    leg: float,
    top_material: str,
    leg_material: str,
    leg_bottom: float = 0.0,
) -> ET.Element:
    """A four-legged table as a static body: top ``depth`` (x) by ``length`` (y) at ``height``, square
    legs of side ``leg`` down to ``leg_bottom`` (below 0 so it can be raised at reset); geoms are
    named ``<name>_top`` and ``<name>_leg<i>``."""
    table = static_body(scene, name)
    geom(
        table,
        f"{name}_top",
        "box",
        (depth / 2, length / 2, thickness / 2),
        pos=(0, 0, height - thickness / 2),
        material=top_material,
        friction=(0.8, 0.005, 0.0001),
    )
    top, bottom = height - thickness, leg_bottom
    lx, ly = depth / 2 - leg, length / 2 - leg
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        geom(
            table,
            f"{name}_leg{i}",
            "box",
            (leg / 2, leg / 2, (top - bottom) / 2),
            pos=(sx * lx, sy * ly, (top + bottom) / 2),
            material=leg_material,
        )
    return table


# ----------------------------------------------------------------------------------- checks
@dataclass
class Carried:
    """Per-episode memory of an object the robot carries: whether it was lifted, and where and when
    the robot last let go of it (:meth:`update` once per control step, from the task's ``evaluate``).

    ``released`` = lifted and no robot part touches it now; ``release_height`` = the object's height
    at the last step the robot touched it, so a check can tell a put-down from a drop (the object
    landing far below where it was let go) however short the fall was between two control steps.
    """

    lifted: bool = False
    touched: bool = False
    release_step: int | None = None
    release_height: float = math.nan
    _height_while_touched: float = math.nan

    def update(self, step: int, lifted_now: bool, touched: bool, height: float) -> None:
        self.lifted = self.lifted or lifted_now
        if touched:
            self.release_step = None
            self._height_while_touched = height
        elif self.touched and self.lifted:
            self.release_step, self.release_height = step, self._height_while_touched
        self.touched = touched

    @property
    def released(self) -> bool:
        return self.lifted and self.release_step is not None

    def just_released(self, step: int) -> bool:
        return self.release_step == step

    def fall(self, height: float) -> float:
        """How far (m) the object is below where it was let go (0 while held / before a release)."""
        return max(0.0, self.release_height - height) if self.released else 0.0


@dataclass
class TaskStatus:
    """Stage flags at this step (before latching) and, if the episode cannot succeed any more, why."""

    stages: dict[str, bool]
    failure: str | None = None


class Task(abc.ABC):
    """Base class of a simulated task.

    Class attributes a subclass sets:
        name: environment name (``dspv2/<name>-v0``), CamelCase.
        stages: ordered sub-stage names (the paper's metrics, e.g. ``("pick", "place")``).
        variants: generalization variants this task supports (e.g. ``("light", "spatial")``).
        max_steps: default episode length in control steps at 10 Hz.
        light_variation: ranges of the ``light`` variant (a lamp whose direction, colour temperature
            and intensity change per seed; see :mod:`dspv2.sim.lighting`).
    """

    name: ClassVar[str] = ""
    stages: ClassVar[tuple[str, ...]] = ()
    variants: ClassVar[tuple[str, ...]] = ()
    max_steps: ClassVar[int] = 400
    # bodies whose base-frame pose every recorded frame stores (extras/object_pose_<name>): ground
    # truth for auxiliary training targets and analysis, never an input of a policy
    tracked_objects: ClassVar[tuple[str, ...]] = ()
    light_variation: ClassVar[LightVariation] = LightVariation()

    def __init__(self, variant: str | None = None) -> None:
        if variant is not None and variant not in self.variants:
            raise ValueError(
                f"task {self.name!r} has no variant {variant!r}; variants: {list(self.variants)} (or None)"
            )
        self.variant = variant

    # -- build time --------------------------------------------------------------------------
    def lighting(self) -> Lighting:
        """Build-time lights: the original white ceiling light, or for the ``light`` variant a
        shadow-casting lamp (placed, coloured and dimmed per seed by :meth:`reset_lighting`)."""
        if self.variant == "light":
            return self.light_variation.sample(np.random.default_rng(0))
        return Lighting()

    def reset_lighting(self, sim: Simulation, rng: np.random.Generator) -> None:
        """The ``light`` variant: this seed's lighting condition (after :meth:`reset`, so the layout
        of a seed is the same as in the original setting). Other settings keep the build-time lights."""
        if self.variant != "light":
            return
        self.current_lighting = self.light_variation.sample(rng)
        lamp = lamp_position(self.current_lighting, sim.base_world()[:2], self.light_variation.distance)
        apply_lighting(sim.model, self.current_lighting, lamp)

    @abc.abstractmethod
    def build(self, scene: SceneBuilder) -> None:
        """Add furniture, free objects, markers and materials to the scene (variant-aware)."""

    def bind(self, sim: Simulation) -> None:  # noqa: B027 - optional hook
        """Cache model ids once after compilation."""

    def bind_common(self, sim: Simulation) -> None:
        """Cache the ids every task uses: ``floor_geoms``, ``robot_geoms`` and each gripper's ``pads``."""
        m = sim.model
        self.floor_geoms = frozenset({m.geom("floor").id})
        self.robot_geoms = sim.geoms_of("base", subtree=True)
        self.pads = {
            side: (frozenset({m.geom(f"{side}_pad_a").id}), frozenset({m.geom(f"{side}_pad_b").id}))
            for side in ("left", "right")
        }

    # -- episode -----------------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, sim: Simulation, rng: np.random.Generator) -> None:
        """Randomize the episode: robot start (``sim.set_robot_start``) and object poses
        (``sim.set_free_body_pose``). Called after ``sim.reset_data()``; reset the task's own
        per-episode memory here too."""

    @abc.abstractmethod
    def evaluate(self, sim: Simulation) -> TaskStatus:
        """Stage flags and failure from the physics state; called after every control step."""

    # -- helpers for reset / evaluate --------------------------------------------------------
    @staticmethod
    def place_static(sim: Simulation, body: str, xy: Any, yaw: float, z: float = 0.0) -> None:
        """Reset-time placement of a mocap (static) body at ``(xy[0], xy[1], z)``, turned by ``yaw``."""
        i = int(sim.model.body_mocapid[sim.model.body(body).id])
        sim.data.mocap_pos[i] = [xy[0], xy[1], z]
        sim.data.mocap_quat[i] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]  # wxyz

    def held(self, pairs: set[tuple[int, int]], geoms: frozenset[int]) -> bool:
        """Whether both pads of at least one gripper touch ``geoms`` (``pairs`` from ``contact_pairs``)."""
        return any(self.gripped(pairs, geoms, side) for side in self.pads)

    def gripped(self, pairs: set[tuple[int, int]], geoms: frozenset[int], side: str) -> bool:
        """Whether both pads of the ``side`` gripper touch ``geoms``."""
        a, b = self.pads[side]
        return Simulation.touching(pairs, geoms, a) and Simulation.touching(pairs, geoms, b)

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        """Ground-truth quantities an expert may plan with (object poses, goal positions)."""
        return {}

    def outcome(self, sim: Simulation) -> dict[str, float]:
        """Where the episode left the task's objects, in numbers (e.g. distance to the goal, tilt);
        evaluation stores it with each episode so that failures can be told apart. Default: none."""
        return {}

    @abc.abstractmethod
    def make_expert(self, env: Any, rng: np.random.Generator, **kwargs: Any) -> Expert:
        """The scripted expert for this task (acts only through the action vector)."""
