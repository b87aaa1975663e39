"""The task framework: what one simulated task (scene elements, randomization, stage flags,
variants, expert) must provide. Adding a task = one new module in ``dspv2/sim/tasks/`` with a
``@register_task`` subclass of :class:`Task` (plus its expert); the environment id
``dspv2/<Task.name>-v0`` appears automatically.

Lifecycle (driven by :class:`dspv2.sim.env.SimEnv`)::

    task = TaskCls(variant)             # validated variant (None = the original setup)
    scene = SceneBuilder(...); scene.set_lighting(task.lighting()); scene.add_room()
    add_robot(scene); task.build(scene)  # furniture and free objects into the MJCF
    sim = Simulation(scene)              # compile once per (task, variant)
    task.bind(sim)                       # cache ids
    per episode:  task.reset(sim, rng)   # robot start pose + object poses (reset time only)
                  sim.finish_reset()     # objects settle under physics
    per step:     flags = task.evaluate(sim)   -> TaskStatus(stages, failure)

Rules: objects are free bodies moved only by physics after reset (no welds, no equality
constraints, no pose writes); stage flags are computed from the physics state (poses, contacts).
The environment latches stage flags (once achieved, a stage stays achieved) and ends the episode
when all stages are done or ``failure`` is set.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from dspv2.sim.lighting import Lighting, LightVariation, apply_lighting, lamp_position
from dspv2.sim.mjcf import SceneBuilder
from dspv2.sim.simulation import Simulation

if TYPE_CHECKING:
    from dspv2.sim.env import SimEnv
    from dspv2.sim.expert import Expert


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
        touch = Simulation.touching
        return any(touch(pairs, geoms, a) and touch(pairs, geoms, b) for a, b in self.pads.values())

    def privileged(self, sim: Simulation) -> dict[str, Any]:
        """Ground-truth quantities an expert may plan with (object poses, goal positions)."""
        return {}

    @abc.abstractmethod
    def make_expert(self, env: SimEnv, rng: np.random.Generator, **kwargs: Any) -> Expert:
        """The scripted expert for this task (acts only through the action vector)."""
