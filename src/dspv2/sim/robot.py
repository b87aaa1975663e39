"""The project's own MJCF model of an Astribot-S1-like whole-body robot, built from primitives.

Every figure comes from ``shared/reference/robots_reference.md`` §0-§1 (link lengths, axes, limits,
shoulder/head/camera placement, gripper stroke) and is a named field of :class:`S1Kinematics`;
the vendor's model files are not used. Where the reference is silent (joint zero conventions,
axis signs of the arm's inner joints, chassis outline, torso camera mount) the choice is ours and
is documented here and in ``docs/simulator.md``.

Structure (25 DoF + finger slides)::

    base (chassis frame, 0.095 m above the floor)   joints chassis_x, chassis_y (slides, world axes),
     |                                               chassis_yaw (hinge): a holonomic base
     +- torso_link1  torso_j1  pitch (about base +y) at 0.12 m above the chassis frame
         +- torso_link2  torso_j2 pitch, 0.38 m up
             +- torso_link3  torso_j3 pitch, 0.39 m up (the "hip", 0.987 m above the floor)
                 +- torso_link4  torso_j4 yaw (waist), same point
                     +- site torso_frame 0.34475 m up (URDF torso end effector)
                     +- left/right arm: shoulder at (0, +-0.150, 0.399)
                     +- head_pan (head_j1, yaw) / head_tilt (head_j2, pitch) at 0.468 m up
                     +- torso camera on the chest

The three torso pitch joints are independent actuated joints, as on the real robot (it has four
torso motors); nothing couples them mechanically. The knee-fold ``j1 = a, j2 = -2a, j3 = a``
lowers the upper body straight down (reference §1.4); the controller's torso task picks such
configurations because its target is a reachable pose (see :mod:`dspv2.sim.controller`).

Arm (left; the right one is its mirror image): at all-zero joints the arm hangs straight down.
``j1`` turns about the shoulder axis, which points sideways and 20 degrees up (reference: arm base
rpy (0, -70, -+90) degrees), so forward-reaching arms converge in front of the chest;
``j2`` abducts (about forward x), ``j3`` twists the upper arm, ``j4`` is the elbow (0.309 m down,
axis offset 0.03 m forward), ``j5`` twists the forearm, ``j6``/``j7`` are the wrist (0.277 m past
the elbow), the tool point is 0.15 m past the wrist centre. Right-arm axes are the pseudo-vector
mirror of the left's, so equal joint values give mirror-symmetric poses and both arms share the
limit table (positive j1 = swing back, positive j2 = towards the body, positive j4 = flex).

Gripper: two fingers on slide joints along the tool y axis, coupled by an equality constraint and
driven by one position actuator on the tendon ``0.5 (a + b)`` (a finger's travel, 0..47 mm):
pad gap 0..94 mm. Pads are 10 x 27 x 60 mm boxes centred 0.17 m past the wrist (reference §1.7).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from dspv2.constants import SIM_CAMERA_MODEL as CAMERA_MODEL  # noqa: F401  (re-exported)
from dspv2.sim.mjcf import COLLIDE_BODY, VISUAL, SceneBuilder, collide_arm, sub

ARMS = ("left", "right")
CHASSIS_JOINTS = ("chassis_x", "chassis_y", "chassis_yaw")
TORSO_JOINTS = ("torso_j1", "torso_j2", "torso_j3", "torso_j4")
HEAD_JOINTS = ("head_j1", "head_j2")
ARM_JOINT_SUFFIXES = tuple(f"j{i}" for i in range(1, 8))


def arm_joints(side: str) -> tuple[str, ...]:
    return tuple(f"{side}_arm_{s}" for s in ARM_JOINT_SUFFIXES)


def finger_joints(side: str) -> tuple[str, str]:
    return (f"{side}_finger_a", f"{side}_finger_b")


# sites / cameras whose poses make up the action/state vector and the observations
BASE_SITE = "base_frame"
TORSO_SITE = "torso_frame"
HEAD_SITE = "head_frame"
TOOL_SITES = {"left": "left_tool", "right": "right_tool"}
CAMERAS = ("head", "left_wrist", "right_wrist", "torso")
# Every S1 camera delivers 16:9 colour frames: Femto Bolt colour (80 x 51 deg; the S1 records 1280 x 720),
# the D401 wrist modules (87 x 58 deg; recorded at 640 x 360) and the Gemini 335 colour camera
# (86 x 55 deg, 1920 x 1080). The simulated cameras keep that aspect ratio at any size.
CAMERA_ASPECT = 16 / 9


def image_shape(width: int) -> tuple[int, int]:
    """(H, W) of the simulated camera images ``width`` pixels wide (height from the 16:9 sensors)."""
    return max(1, round(width / CAMERA_ASPECT)), int(width)


def width_covering(height: int, width: int) -> int:
    """The smallest camera width whose images are at least ``height`` x ``width`` (for resizing down)."""
    w = max(int(width), math.ceil(height * CAMERA_ASPECT - 1e-9))
    while image_shape(w)[0] < height:
        w += 1
    return w


@dataclass(frozen=True)
class JointSpec:
    """A joint's range (rad or m), velocity limit (rad/s or m/s) and effort limit (Nm or N)."""

    lo: float
    hi: float
    vmax: float
    effort: float


def _default_limits() -> dict[str, JointSpec]:
    """Nominal set from the newest URDF (reference §1.5); both arms share the left's table."""
    table = {
        "torso_j1": JointSpec(0.0, 1.5, 1.5, 200.0),
        "torso_j2": JointSpec(-2.35, 0.0, 2.0, 200.0),
        "torso_j3": JointSpec(0.0, 2.4, 2.0, 200.0),
        "torso_j4": JointSpec(-1.58, 1.58, 3.0, 200.0),
        "head_j1": JointSpec(-1.6, 1.6, 2.0, 15.0),
        "head_j2": JointSpec(-1.0, 1.0, 2.0, 15.0),
    }
    arm = {
        "j1": JointSpec(-3.087, 1.517, 3.0, 80.0),
        "j2": JointSpec(-1.517, 0.55, 3.0, 80.0),
        "j3": JointSpec(-3.08, 1.517, 3.0, 40.0),
        "j4": JointSpec(0.0, 2.55, 5.0, 45.0),
        "j5": JointSpec(-2.37, 2.37, 10.0, 20.0),
        "j6": JointSpec(-0.78, 0.78, 5.0, 8.0),
        "j7": JointSpec(-1.55, 1.55, 5.0, 8.0),
    }
    for side in ARMS:
        for suffix, spec in arm.items():
            table[f"{side}_arm_{suffix}"] = spec
    return table


@dataclass(frozen=True)
class S1Kinematics:
    """Kinematic figures (metres, radians) of the S1-like robot; sources in the module docstring."""

    base_height: float = 0.095  # chassis frame above the floor (new s1.xml)
    chassis_radius: float = 0.30  # collision cylinder of the old URDF (footprint ~0.60 m)
    chassis_bottom: float = 0.025  # clearance of the chassis body above the floor
    chassis_top: float = 0.20  # top of the chassis body above the floor [guess]
    wheel_radius: float = 0.078
    wheel_xy: tuple[float, float] = (0.216, 0.216)
    torso_j1_height: float = 0.12  # above the chassis frame (0.217 m above the floor)
    torso_link1: float = 0.38
    torso_link2: float = 0.39
    torso_frame_height: float = 0.34475  # URDF astribot_torso_end_effector above the waist yaw
    shoulder_height: float = 0.399  # arm joint-1 centres above the waist-yaw origin
    shoulder_half_width: float = 0.150
    shoulder_axis_elevation: float = math.radians(20.0)  # j1 axis: sideways, 20 deg up
    head_pan_height: float = 0.468
    head_cam_up: float = 0.214  # head RGB-D camera above the pan/tilt point ...
    head_cam_forward: float = 0.06  # ... and forward of it
    head_fovy_deg: float = 51.42  # Femto Bolt colour camera (horizontal ~81 deg at 16:9)
    arm_j3_offset: float = 0.05  # upper-arm twist joint along the arm
    upper_arm: float = 0.309  # j3 -> elbow
    elbow_offset: float = 0.03  # elbow axis offset (forward at zero pose)
    forearm_twist: float = 0.10  # elbow -> j5 (location on the forearm does not change kinematics)
    forearm: float = 0.277  # elbow -> wrist centre (j6, j7)
    tool_offset: float = 0.15  # wrist centre -> tool point (URDF tool frame)
    gripper_base: float = 0.045  # wrist centre -> gripper base (palm)
    pad_centre: float = 0.17  # wrist centre -> pad centre
    pad_size: tuple[float, float, float] = (0.027, 0.010, 0.060)  # width, thickness, length
    finger_travel: float = 0.047  # per finger: pad gap 0 .. 94 mm
    wrist_fovy_deg: float = 58.0  # D401 module, 87 x 58 deg (horizontal ~89 deg at 16:9)
    wrist_cam_back: float = 0.10  # wrist camera: this far past the wrist centre ...
    wrist_cam_side: float = 0.06  # ... offset this much along the tool z axis ...
    wrist_cam_tilt_deg: float = 25.0  # ... and tilted towards the fingers
    # torso camera [our choice; the real mount is unverified]: top of the chest front between the
    # shoulders, pitched 25 deg down, so it looks over the forearms at the workspace in front
    torso_cam_pos: tuple[float, float, float] = (0.10, 0.0, 0.38)  # from the waist-yaw origin
    torso_cam_pitch_deg: float = 25.0
    torso_fovy_deg: float = 55.0  # Gemini 335 colour camera, 86 x 55 deg (horizontal ~86 deg at 16:9)
    limits: dict[str, JointSpec] = field(default_factory=_default_limits)

    @property
    def hip_height(self) -> float:
        """Waist-yaw origin above the chassis frame with the torso upright."""
        return self.torso_j1_height + self.torso_link1 + self.torso_link2


@dataclass(frozen=True)
class S1Actuation:
    """Masses, servo gains and armatures: ours, chosen for stable 2 ms steps and mm-level tracking.

    Position servos are critically damped (``dampratio=1``, integrated implicitly); gravity is
    compensated on every robot body (``gravcomp=1``), so the servos only carry payloads and
    accelerations. Forces are clipped at the URDF efforts.
    """

    chassis_mass: float = 40.0
    torso_masses: tuple[float, float, float, float] = (9.26, 5.62, 0.49, 11.77)
    head_mass: float = 1.06
    arm_masses: tuple[float, ...] = (1.2, 0.6, 1.6, 1.2, 1.0, 0.4, 0.5)  # ~6.9 kg per arm with gripper
    finger_mass: float = 0.05
    chassis_kv: tuple[float, float, float] = (12000.0, 12000.0, 1500.0)  # velocity servos
    chassis_force: tuple[float, float, float] = (4000.0, 4000.0, 800.0)
    torso_kp: float = 6000.0
    torso_armature: float = 2.0
    arm_kp: tuple[float, ...] = (1500.0, 1500.0, 800.0, 800.0, 300.0, 200.0, 200.0)
    arm_armature: tuple[float, ...] = (0.3, 0.3, 0.15, 0.15, 0.05, 0.03, 0.03)
    head_kp: float = 60.0
    head_armature: float = 0.02
    gripper_kp: float = 6000.0  # on the tendon (finger travel); ~30 N squeeze at 5 mm error
    gripper_force: float = 40.0
    finger_armature: float = 0.05
    joint_damping: float = 0.5  # passive, small: the servos provide the damping


def _axis(side: str, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Left axes as given; right axes mirrored as pseudo-vectors (x, y, z) -> (-x, y, -z)."""
    return v if side == "left" else (-v[0], v[1], -v[2])


def _y(side: str, y: float) -> float:
    return y if side == "left" else -y


class _RobotWriter:
    """Writes the robot's bodies, actuators, tendons and equalities into a scene."""

    def __init__(self, scene: SceneBuilder, kin: S1Kinematics, act: S1Actuation, for_ik: bool) -> None:
        self.s, self.k, self.a, self.ik = scene, kin, act, for_ik
        m = scene.material
        self.m_body = m("robot_white", (0.88, 0.88, 0.86, 1))
        self.m_dark = m("robot_dark", (0.18, 0.19, 0.21, 1))
        self.m_accent = m("robot_accent", (0.20, 0.45, 0.75, 1))
        self.m_pad = m("robot_pad", (0.10, 0.10, 0.10, 1))

    # -- primitives ------------------------------------------------------------------------
    def body(self, parent: ET.Element, name: str, pos=(0.0, 0.0, 0.0), **attrs: object) -> ET.Element:
        return sub(parent, "body", name=name, pos=pos, gravcomp=None if self.ik else 1, **attrs)

    def hinge(self, body: ET.Element, name: str, axis, armature: float) -> None:
        spec = self.k.limits[name]
        sub(
            body,
            "joint",
            name=name,
            type="hinge",
            axis=axis,
            range=(spec.lo, spec.hi),
            armature=armature,
            damping=self.a.joint_damping,
            limited="true",
        )
        if not self.ik:
            # kp / dampratio: critically damped position servo around the IK's joint target
            sub(
                self.s.actuator,
                "position",
                name=f"act_{name}",
                joint=name,
                kp=self._kp[name],
                dampratio=1.0,
                ctrlrange=(spec.lo, spec.hi),
                forcerange=(-spec.effort, spec.effort),
            )

    def geom(self, body: ET.Element, solid: bool = True, **attrs: object) -> None:
        """A geom on ``body``: collision bits of its part (an arm's bodies are named ``<side>_...``,
        everything else is the body: chassis, torso, head), or visual only (no mass unless given)."""
        if not solid:
            base = VISUAL
        else:
            side = body.get("name", "").split("_", 1)[0]
            base = collide_arm(side) if side in ARMS else COLLIDE_BODY
        sub(body, "geom", **{**base, **attrs})

    # -- parts -----------------------------------------------------------------------------
    def build(self) -> None:
        k, a = self.k, self.a
        self._kp: dict[str, float] = dict.fromkeys(TORSO_JOINTS, a.torso_kp)
        self._kp.update(dict.fromkeys(HEAD_JOINTS, a.head_kp))
        for side in ARMS:
            self._kp.update(dict(zip(arm_joints(side), a.arm_kp)))

        base = self.body(self.s.worldbody, "base", pos=(0.0, 0.0, 0.0 if self.ik else k.base_height))
        if not self.ik:
            # Slides along the world axes, then yaw: the chassis is a holonomic planar base whose
            # joints are driven by velocity servos (the controller feeds forward the planned speed).
            for name, jtype, axis in (
                ("chassis_x", "slide", (1, 0, 0)),
                ("chassis_y", "slide", (0, 1, 0)),
                ("chassis_yaw", "hinge", (0, 0, 1)),
            ):
                sub(base, "joint", name=name, type=jtype, axis=axis, damping=0, armature=0, limited="false")
            for name, kv, force in zip(CHASSIS_JOINTS, a.chassis_kv, a.chassis_force):
                sub(
                    self.s.actuator,
                    "velocity",
                    name=f"act_{name}",
                    joint=name,
                    kv=kv,
                    forcerange=(-force, force),
                    ctrlrange=(-5.0, 5.0),
                )
        sub(base, "site", name=BASE_SITE, size=(0.02,), rgba=(1, 0, 0, 0), group=4)
        z0, z1 = k.chassis_bottom - k.base_height, k.chassis_top - k.base_height
        self.geom(
            base,
            name="chassis",
            type="cylinder",
            size=(k.chassis_radius, (z1 - z0) / 2),
            pos=(0, 0, (z0 + z1) / 2),
            mass=a.chassis_mass,
            material=self.m_dark,
        )
        self.geom(
            base,
            solid=False,
            name="chassis_stripe",
            type="cylinder",
            size=(k.chassis_radius + 0.003, 0.012),
            pos=(0, 0, z1 - 0.03),
            material=self.m_accent,
        )
        wx, wy = k.wheel_xy
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            self.geom(
                base,
                solid=False,
                name=f"wheel_{i}",
                type="cylinder",
                size=(k.wheel_radius, 0.02),
                pos=(sx * wx, sy * wy, k.wheel_radius - k.base_height),
                euler=(math.pi / 2, 0, 0),
                material=self.m_body,
            )
        self.build_torso(base)
        if not self.ik:
            for side in ARMS:
                self.gripper_actuation(side)

    def build_torso(self, base: ET.Element) -> None:
        k, a = self.k, self.a
        link1 = self.body(base, "torso_link1", pos=(0, 0, k.torso_j1_height))
        self.hinge(link1, "torso_j1", (0, 1, 0), a.torso_armature)
        self.geom(
            link1,
            name="torso_link1_geom",
            type="capsule",
            fromto=(0, 0, 0, 0, 0, k.torso_link1),
            size=(0.075,),
            mass=a.torso_masses[0],
            material=self.m_body,
        )
        link2 = self.body(link1, "torso_link2", pos=(0, 0, k.torso_link1))
        self.hinge(link2, "torso_j2", (0, 1, 0), a.torso_armature)
        self.geom(
            link2,
            name="torso_link2_geom",
            type="capsule",
            fromto=(0, 0, 0, 0, 0, k.torso_link2),
            size=(0.07,),
            mass=a.torso_masses[1],
            material=self.m_body,
        )
        link3 = self.body(link2, "torso_link3", pos=(0, 0, k.torso_link2))
        self.hinge(link3, "torso_j3", (0, 1, 0), a.torso_armature)
        self.geom(
            link3,
            name="hip_geom",
            type="cylinder",
            size=(0.085, 0.05),
            euler=(math.pi / 2, 0, 0),
            mass=a.torso_masses[2],
            material=self.m_dark,
        )
        top = self.body(link3, "torso_link4")
        self.hinge(top, "torso_j4", (0, 0, 1), a.torso_armature)
        self.geom(
            top,
            name="chest",
            type="box",
            size=(0.09, 0.08, 0.19),  # narrower than the shoulders: the arms hang 2 cm clear
            pos=(0, 0, 0.23),
            mass=a.torso_masses[3],
            material=self.m_body,
        )
        self.geom(
            top,
            solid=False,
            name="chest_panel",
            type="box",
            size=(0.005, 0.06, 0.06),
            pos=(0.09, 0, 0.30),
            material=self.m_accent,
        )
        sub(
            top,
            "site",
            name=TORSO_SITE,
            pos=(0, 0, k.torso_frame_height),
            size=(0.02,),
            rgba=(0, 1, 0, 0),
            group=4,
        )
        if not self.ik:
            pitch = math.radians(k.torso_cam_pitch_deg)
            # MuJoCo cameras look along -z with +y up: forward-and-down view, image right = -y
            sub(
                top,
                "camera",
                name="torso",
                pos=k.torso_cam_pos,
                xyaxes=(0, -1, 0, math.sin(pitch), 0, math.cos(pitch)),
                fovy=k.torso_fovy_deg,
            )
        self.build_head(top)
        for side in ARMS:
            self.build_arm(top, side)

    def build_head(self, top: ET.Element) -> None:
        k, a = self.k, self.a
        self.geom(
            top,
            name="neck",
            type="capsule",
            fromto=(0, 0, 0.40, 0, 0, k.head_pan_height),
            size=(0.035,),
            mass=0.2,
            material=self.m_dark,
        )
        pan = self.body(top, "head_pan", pos=(0, 0, k.head_pan_height))
        tilt = self.body(pan, "head_tilt")
        if self.ik:
            # the controller solves the 2-DoF head in closed form; the IK model keeps it rigid
            self.geom(pan, solid=False, name="head_pan_geom", type="sphere", size=(0.03,), mass=0.1)
        else:
            self.hinge(pan, "head_j1", (0, 0, 1), a.head_armature)
            self.geom(pan, name="head_pan_geom", type="sphere", size=(0.03,), mass=0.1, material=self.m_dark)
            self.hinge(tilt, "head_j2", (0, 1, 0), a.head_armature)
        self.geom(
            tilt,
            name="head_geom",
            type="box",
            size=(0.05, 0.09, 0.09),
            pos=(0, 0, 0.155),
            mass=a.head_mass,
            material=self.m_body,
        )
        self.geom(
            tilt,
            solid=False,
            name="head_visor",
            type="box",
            size=(0.006, 0.075, 0.03),
            pos=(0.05, 0, 0.19),
            material=self.m_dark,
        )
        cam_pos = (k.head_cam_forward, 0, k.head_cam_up)
        sub(tilt, "site", name=HEAD_SITE, pos=cam_pos, size=(0.01,), rgba=(0, 0, 1, 0), group=4)
        if not self.ik:
            sub(tilt, "camera", name="head", pos=cam_pos, xyaxes=(0, -1, 0, 0, 0, 1), fovy=k.head_fovy_deg)

    def build_arm(self, top: ET.Element, side: str) -> None:
        k, a = self.k, self.a
        names = arm_joints(side)
        el = k.shoulder_axis_elevation
        axes = [
            (0.0, math.cos(el), math.sin(el)),  # j1: shoulder, sideways and 20 deg up
            (-1.0, 0.0, 0.0),  # j2: abduction; positive = towards the body
            (0.0, 0.0, 1.0),  # j3: upper-arm twist
            (0.0, -1.0, 0.0),  # j4: elbow; positive = flex (forearm forward at zero pose)
            (0.0, 0.0, 1.0),  # j5: forearm twist
            (1.0, 0.0, 0.0),  # j6: wrist
            (0.0, 1.0, 0.0),  # j7: wrist (approach axis tilts in the x-z plane)
        ]
        offsets = [
            (0.0, _y(side, k.shoulder_half_width), k.shoulder_height),
            (0.0, 0.0, 0.0),
            (0.0, 0.0, -k.arm_j3_offset),
            (k.elbow_offset, 0.0, -k.upper_arm),
            (-k.elbow_offset, 0.0, -k.forearm_twist),
            (0.0, 0.0, -(k.forearm - k.forearm_twist)),
            (0.0, 0.0, 0.0),
        ]
        parent = top
        bodies = []
        for i in range(7):
            b = self.body(parent, f"{side}_arm_link{i + 1}", pos=offsets[i])
            self.hinge(b, names[i], _axis(side, axes[i]), a.arm_armature[i])
            bodies.append(b)
            parent = b
        l1, l2, l3, l4, l5, l6, l7 = bodies
        masses = a.arm_masses
        self.geom(
            l1,
            name=f"{side}_shoulder_geom",
            type="sphere",
            size=(0.055,),
            mass=masses[0],
            material=self.m_dark,
        )
        self.geom(
            l2,
            solid=False,
            name=f"{side}_shoulder_ring",
            type="sphere",
            size=(0.045,),
            mass=masses[1],
            material=self.m_body,
        )
        self.geom(
            l3,
            name=f"{side}_upper_arm",
            type="capsule",
            fromto=(0, 0, 0, 0, 0, -k.upper_arm + 0.02),
            size=(0.045,),
            mass=masses[2],
            material=self.m_body,
        )
        self.geom(
            l4,
            name=f"{side}_elbow",
            type="cylinder",
            size=(0.045, 0.04),
            euler=(math.pi / 2, 0, 0),
            mass=0.3,
            material=self.m_dark,
        )
        self.geom(
            l4,
            name=f"{side}_forearm_upper",
            type="capsule",
            fromto=(-k.elbow_offset, 0, 0, -k.elbow_offset, 0, -k.forearm_twist),
            size=(0.04,),
            mass=masses[3],
            material=self.m_body,
        )
        self.geom(
            l5,
            name=f"{side}_forearm",
            type="capsule",
            fromto=(0, 0, 0, 0, 0, -(k.forearm - k.forearm_twist) + 0.03),
            size=(0.037,),
            mass=masses[4],
            material=self.m_body,
        )
        self.geom(
            l6,
            solid=False,
            name=f"{side}_wrist_ring",
            type="sphere",
            size=(0.035,),
            mass=masses[5],
            material=self.m_dark,
        )
        self.build_gripper(l7, side, masses[6])

    def build_gripper(self, l7: ET.Element, side: str, mass: float) -> None:
        """Tool frame: x = approach (out of the fingers), y = finger axis (finger a at +y), z = x × y.

        In the link-7 frame (aligned with the torso at zero pose) the approach is -z, so at zero
        joints the tool is pointing straight down with the fingers opening along the base y axis.
        """
        k, a = self.k, self.a
        width, thick, length = k.pad_size
        palm_d0, palm_d1 = k.gripper_base, k.gripper_base + 0.06
        self.geom(
            l7,
            name=f"{side}_wrist_housing",
            type="cylinder",
            fromto=(0, 0, 0, 0, 0, -palm_d0),
            size=(0.038,),
            mass=0.2,
            material=self.m_dark,
        )
        self.geom(
            l7,
            name=f"{side}_palm",
            type="box",
            size=(0.03, k.finger_travel + thick + 0.008, 0.03),
            pos=(0, 0, -(palm_d0 + palm_d1) / 2),
            mass=mass,
            material=self.m_body,
        )
        sub(
            l7,
            "site",
            name=TOOL_SITES[side],
            pos=(0, 0, -k.tool_offset),
            xyaxes=(0, 0, -1, 0, 1, 0),
            size=(0.01,),
            rgba=(1, 1, 0, 0),
            group=4,
        )
        if not self.ik:
            tilt = math.radians(k.wrist_cam_tilt_deg)
            # looks along the approach axis tilted towards the fingers; image up = away from them
            up = (math.cos(tilt), 0.0, -math.sin(tilt))
            cam_pos = (k.wrist_cam_side, 0.0, -k.wrist_cam_back)
            self.geom(
                l7,
                solid=False,
                name=f"{side}_wrist_cam_housing",
                type="box",
                size=(0.012, 0.03, 0.012),
                pos=(k.wrist_cam_side, 0, -k.wrist_cam_back + 0.014),
                material=self.m_dark,
            )
            sub(
                l7, "camera", name=f"{side}_wrist", pos=cam_pos, xyaxes=(0, -1, 0, *up), fovy=k.wrist_fovy_deg
            )
        # fingers: slide along +-y; the joint value is that finger's inner-face distance from the
        # centre line, so the pad gap is 2 q (0 .. 94 mm)
        pad_z = -(k.pad_centre - palm_d1)
        stem_len = (k.pad_centre - length / 2) - palm_d1
        for letter, sign in (("a", 1.0), ("b", -1.0)):
            f = self.body(l7, f"{side}_finger_{letter}", pos=(0, 0, -palm_d1))
            if not self.ik:
                sub(
                    f,
                    "joint",
                    name=f"{side}_finger_{letter}",
                    type="slide",
                    axis=(0, sign, 0),
                    range=(0.0, k.finger_travel),
                    armature=a.finger_armature,
                    damping=1.0,
                    limited="true",
                )
            pad_attrs = (
                {}
                if self.ik
                else {
                    "friction": (1.5, 0.02, 0.001),
                    "condim": "4",
                    "solref": (0.008, 1.0),
                    "solimp": (0.95, 0.99, 0.001),
                    "priority": "1",
                }
            )
            self.geom(
                f,
                name=f"{side}_pad_{letter}",
                type="box",
                size=(width / 2, thick / 2, length / 2),
                pos=(0, sign * thick / 2, pad_z),
                mass=a.finger_mass,
                material=self.m_pad,
                **pad_attrs,
            )
            if stem_len > 0:
                self.geom(
                    f,
                    name=f"{side}_stem_{letter}",
                    type="box",
                    size=(width / 2, thick / 2, stem_len / 2),
                    pos=(0, sign * thick / 2, -stem_len / 2),
                    mass=0.02,
                    material=self.m_dark,
                )

    def gripper_actuation(self, side: str) -> None:
        a_name, b_name = finger_joints(side)
        sub(
            self.s.equality,
            "joint",
            name=f"{side}_finger_couple",
            joint1=b_name,
            joint2=a_name,
            polycoef=(0, 1, 0, 0, 0),
            solref=(0.005, 1),
        )
        t = sub(self.s.tendon, "fixed", name=f"{side}_grip")
        sub(t, "joint", joint=a_name, coef=0.5)
        sub(t, "joint", joint=b_name, coef=0.5)
        sub(
            self.s.actuator,
            "position",
            name=f"{side}_gripper",
            tendon=f"{side}_grip",
            kp=self.a.gripper_kp,
            dampratio=1.0,
            ctrlrange=(0.0, self.k.finger_travel),
            forcerange=(-self.a.gripper_force, self.a.gripper_force),
        )


def add_robot(
    scene: SceneBuilder,
    kin: S1Kinematics | None = None,
    act: S1Actuation | None = None,
    for_ik: bool = False,
) -> None:
    """Write the robot into ``scene``.

    ``for_ik=True`` writes the fixed-base kinematic copy the controller's IK runs on: no chassis,
    head or finger joints, no actuators or cameras (the geoms keep their collision bits, for the
    IK's self-collision limits); its world frame *is* the base frame, so IK targets are the
    action's base-relative poses as they are.
    """
    _RobotWriter(scene, kin or S1Kinematics(), act or S1Actuation(), for_ik).build()


def build_ik_model(kin: S1Kinematics | None = None):
    """Compile the fixed-base kinematic model used by the whole-body IK."""
    scene = SceneBuilder("s1_ik")
    # geoms keep their collision bits (the IK's self-collision limits pick pairs by them), but this
    # model never simulates contacts
    sub(scene.root.find("option"), "flag", contact="disable")
    add_robot(scene, kin, for_ik=True)
    return scene.compile()


def torso_frame_pose(kin: S1Kinematics, j1: float, j2: float, j3: float, j4: float) -> np.ndarray:
    """Closed-form FK of the torso frame in the base frame (4x4): the planar 3R chain + waist yaw."""

    def ry(t: float) -> np.ndarray:
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    up = lambda length: np.array([0.0, 0.0, length])  # noqa: E731
    p = up(kin.torso_j1_height) + ry(j1) @ up(kin.torso_link1) + ry(j1 + j2) @ up(kin.torso_link2)
    theta = j1 + j2 + j3
    p = p + ry(theta) @ up(kin.torso_frame_height)
    c, s = math.cos(j4), math.sin(j4)
    T = np.eye(4)
    T[:3, :3] = ry(theta) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T[:3, 3] = p
    return T


def torso_pose_for(kin: S1Kinematics, crouch: float = 0.0, lean: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """Torso frame for a knee-fold ``crouch`` (j1 = a, j2 = -2a, j3 = a) plus a forward ``lean``."""
    return torso_frame_pose(kin, crouch, -2.0 * crouch, crouch + lean, yaw)
