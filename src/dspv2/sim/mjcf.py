"""A small MJCF scene builder: the robot, the room and each task add elements to one XML tree.

Why a builder and not a template file: the robot's kinematic figures are named Python parameters
(:mod:`dspv2.sim.robot`), tasks add their furniture and objects programmatically, and variants
change numbers (table height, light intensity) before compilation, so one model per (task,
variant) is compiled from code and nothing is patched after the fact.

Collision filtering (``contype`` / ``conaffinity`` bits) used throughout the project:

- world and object geoms: contype ``WORLD`` (1), conaffinity all bits: they touch everything;
- robot body geoms (chassis, torso links, head): contype ``BODY`` (2), conaffinity ``WORLD | LEFT |
  RIGHT``: they touch the world, objects and both arms, but not each other;
- robot arm geoms (arm links, gripper): contype ``LEFT`` (4) or ``RIGHT`` (8), conaffinity ``WORLD |
  BODY | <other arm>``: an arm touches the world, the body and the other arm, not itself (links of one
  arm cannot meet within the joint ranges, except through the elbow's full flex, which the IK avoids);
  MuJoCo also drops every parent-child pair (``filterparent``), so adjacent links never collide;
- visual-only geoms: 0 / 0, and no mass (``density 0``) unless a mass is given explicitly.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from collections.abc import Iterable

import mujoco
import numpy as np

from dspv2.sim.lighting import MAIN_LIGHT, Lighting, LightVariation

WORLD_BIT = 1
BODY_BIT = 2
ARM_BITS = {"left": 4, "right": 8}
ALL_BITS = WORLD_BIT | BODY_BIT | ARM_BITS["left"] | ARM_BITS["right"]

# geom "classes" as attribute dicts (explicit attributes instead of MJCF default classes, so a
# fragment means the same wherever it is inserted)
COLLIDE_WORLD = {"contype": str(WORLD_BIT), "conaffinity": str(ALL_BITS)}
COLLIDE_BODY = {
    "contype": str(BODY_BIT),
    "conaffinity": str(WORLD_BIT | ARM_BITS["left"] | ARM_BITS["right"]),
}
VISUAL = {"contype": "0", "conaffinity": "0", "group": "1", "density": "0"}
FLOOR_SOLREF = (0.005, 1.0)  # time constant (s), damping ratio
RENDER_SLICES, RENDER_STACKS = 12, 6  # tessellation of spheres, capsules, cylinders
FLOOR_GRID, LAMP_FLOOR_GRID = 0.5, 0.1  # floor render quads (m): plain lights / a spot light
FLOOR_SOLIMP = (0.95, 0.99, 0.001)


def collide_arm(side: str) -> dict[str, str]:
    """Collision bits of one arm's geoms: world, body and the other arm (see the module docstring)."""
    other = "right" if side == "left" else "left"
    return {"contype": str(ARM_BITS[side]), "conaffinity": str(WORLD_BIT | BODY_BIT | ARM_BITS[other])}


def fmt(values: float | Iterable[float]) -> str:
    """Numbers as an MJCF attribute string (compact, enough digits for millimetre geometry)."""
    if isinstance(values, (int, float, np.floating, np.integer)):
        return f"{float(values):.8g}"
    return " ".join(f"{float(v):.8g}" for v in values)


def sub(parent: ET.Element, tag: str, **attrs: object) -> ET.Element:
    """``ET.SubElement`` with numbers and sequences formatted; ``None`` attributes are dropped."""
    out = {}
    for key, value in attrs.items():
        if value is None:
            continue
        key = key.rstrip("_")  # class_ -> class
        out[key] = value if isinstance(value, str) else fmt(value)  # type: ignore[arg-type]
    return ET.SubElement(parent, tag, out)


class SceneBuilder:
    """One MJCF document under construction. Sections are created up front, in MJCF order.

    Args:
        name: model name.
        timestep: physics step in seconds.
        offscreen_size: largest image that will be rendered (the offscreen buffer size).
    """

    def __init__(self, name: str, timestep: float = 0.002, offscreen_size: int = 256) -> None:
        self.root = ET.Element("mujoco", {"model": name})
        sub(self.root, "compiler", angle="radian", autolimits="true")
        # implicitfast: actuator damping (kv) is integrated implicitly, so stiff servos stay stable
        # at 2 ms; elliptic cones + impratio reduce slip of frictional grasps.
        sub(
            self.root,
            "option",
            timestep=timestep,
            integrator="implicitfast",
            cone="elliptic",
            impratio=10,
        )
        vis = sub(self.root, "visual")
        # shadows and MSAA off (reference/simulation_notes.md: 70-90 ms/camera and 1.3-1.9x); round
        # geoms tessellated with 12 slices x 6 stacks instead of MuJoCo's 28 x 16: software GL pays per
        # vertex, and at 128 px the change moves silhouettes by < 1 px (a 4 cm bottle's outline by
        # 1.4 mm) for ~40 % less render time (benchmarks/sim_speed.py)
        sub(vis, "quality", shadowsize=0, offsamples=0, numslices=RENDER_SLICES, numstacks=RENDER_STACKS)
        sub(vis, "global", offwidth=offscreen_size, offheight=offscreen_size)
        self.headlight = sub(vis, "headlight")
        self.asset = sub(self.root, "asset")
        self.worldbody = sub(self.root, "worldbody")
        self.contact = sub(self.root, "contact")
        self.equality = sub(self.root, "equality")
        self.tendon = sub(self.root, "tendon")
        self.actuator = sub(self.root, "actuator")
        self.sensor = sub(self.root, "sensor")
        self.keyframe: ET.Element | None = None
        self._materials: set[str] = set()
        self.floor_grid = FLOOR_GRID  # render quad size of the floor (m); finer under a lamp

    # -- helpers -----------------------------------------------------------------------------
    def material(self, name: str, rgba: Iterable[float], **attrs: object) -> str:
        """Add a named material once; returns its name."""
        if name not in self._materials:
            sub(self.asset, "material", name=name, rgba=tuple(rgba), **attrs)
            self._materials.add(name)
        return name

    def set_lighting(self, lighting: Lighting, variation: LightVariation | None = None) -> None:
        """Headlight plus the main light (see :mod:`dspv2.sim.lighting`): a directional ceiling light
        without shadows, or, for ``lighting.is_lamp``, a shadow-casting spot light that follows the
        robot (its position and colour are set per seed at reset)."""
        c = np.asarray(lighting.colour)
        self.headlight.attrib.update(
            {
                "ambient": fmt(lighting.headlight_ambient * c),
                "diffuse": fmt(lighting.headlight_diffuse * c),
                "specular": fmt((0.05, 0.05, 0.05)),
            }
        )
        common = {
            "name": MAIN_LIGHT,
            "diffuse": lighting.main_diffuse * c,
            "ambient": lighting.main_ambient * c,
            "specular": (0.1, 0.1, 0.1),
            "castshadow": "true" if lighting.shadows else "false",
        }
        if not lighting.is_lamp:
            sub(
                self.worldbody,
                "light",
                pos=(0.0, 0.0, 4.0),
                dir=(0.0, 0.0, -1.0),
                directional="true",
                **common,
            )
            return
        variation = variation or LightVariation()
        self.root.find("visual/quality").set("shadowsize", str(variation.shadow_size))
        self.floor_grid = LAMP_FLOOR_GRID
        floor = self.worldbody.find("geom[@name='floor']")
        if floor is not None:
            size = floor.get("size", "").split()
            floor.set("size", fmt((float(size[0]), float(size[1]), self.floor_grid)))
        sub(
            self.worldbody,
            "light",
            pos=(0.0, 0.0, 3.0),
            dir=(0.0, 0.0, -1.0),
            mode="targetbody",
            target="torso_link3",  # the robot's hip: the lamp keeps the robot in its cone
            cutoff=variation.cutoff_deg,
            exponent=2,
            attenuation=(1.0, 0.0, 0.0),
            **common,
        )

    def add_room(self, floor_half_size: float = 8.0, wall_distance: float | None = 6.0) -> None:
        """Floor (coarse checker: a fine grid costs ~3x render time) and, optionally, four solid walls."""
        sub(
            self.asset,
            "texture",
            name="floor_tex",
            type="2d",
            builtin="checker",
            rgb1=(0.62, 0.60, 0.56),
            rgb2=(0.52, 0.50, 0.47),
            width=64,
            height=64,
        )
        sub(self.asset, "material", name="floor_mat", texture="floor_tex", texrepeat=(8, 8), reflectance=0)
        sub(
            self.asset,
            "texture",
            name="sky_tex",
            type="skybox",
            builtin="gradient",
            rgb1=(0.75, 0.8, 0.85),
            rgb2=(0.35, 0.4, 0.45),
            width=32,
            height=32,
        )
        sub(
            self.worldbody,
            "geom",
            name="floor",
            type="plane",
            # the third size is the plane's render grid: MuJoCo draws it as quads of that side, and at
            # 5 cm the 16 x 16 m floor took two thirds of a four-camera render; coarse quads only
            # matter for a spot light's falloff on the floor (the light variant's lamp)
            size=(floor_half_size, floor_half_size, self.floor_grid),
            material="floor_mat",
            friction=(1.0, 0.005, 0.0001),
            # a hard floor: MuJoCo's default contact (solref 0.02 s) let a dropped 0.5 kg bottle sink
            # 2.6 cm; the large solmix makes the floor's stiffness win in every contact (friction and
            # condim still take the larger of the two geoms')
            solref=FLOOR_SOLREF,
            solimp=FLOOR_SOLIMP,
            solmix=1000.0,
            **COLLIDE_WORLD,
        )
        if wall_distance is not None:
            wall = self.material("wall_mat", (0.80, 0.78, 0.72, 1.0))
            d, h, t = wall_distance, 1.5, 0.05
            for name, pos, size in (
                ("wall_n", (d + t, 0, h), (t, d, h)),
                ("wall_s", (-d - t, 0, h), (t, d, h)),
                ("wall_e", (0, d + t, h), (d, t, h)),
                ("wall_w", (0, -d - t, h), (d, t, h)),
            ):
                sub(
                    self.worldbody,
                    "geom",
                    name=name,
                    type="box",
                    pos=pos,
                    size=size,
                    material=wall,
                    **COLLIDE_WORLD,
                )

    def add_overview_camera(self, target: str = "torso_link3") -> None:
        """A world camera that follows ``target`` from behind-left (for videos, not observations)."""
        sub(
            self.worldbody,
            "camera",
            name="overview",
            mode="targetbody",
            target=target,
            pos=(-1.6, 2.4, 2.8),
            fovy=60,
        )

    def exclude(self, body1: str, body2: str) -> None:
        sub(self.contact, "exclude", body1=body1, body2=body2)

    # -- output ------------------------------------------------------------------------------
    def to_xml(self) -> str:
        """The document as text (empty sections dropped; the builder itself is not changed)."""
        root = copy.deepcopy(self.root)
        for section in list(root):
            if section.tag in ("contact", "equality", "tendon", "actuator", "sensor") and len(section) == 0:
                root.remove(section)
        ET.indent(root)
        return ET.tostring(root, encoding="unicode")

    def compile(self) -> mujoco.MjModel:
        xml = self.to_xml()
        try:
            return mujoco.MjModel.from_xml_string(xml)
        except ValueError as err:  # name the problem, keep the document for debugging
            raise ValueError(f"MJCF of model {self.root.get('model')!r} does not compile: {err}") from err
