"""The project's S1 MJCF: degrees of freedom, published figures, limits, gripper stroke, no welds."""

import math

import mujoco
import numpy as np
import pytest

from dspv2.sim import robot as R
from dspv2.sim.mjcf import COLLIDE_WORLD, SceneBuilder, sub
from dspv2.sim.simulation import Simulation


@pytest.fixture(scope="module")
def sim():
    scene = SceneBuilder("test_robot")
    scene.add_room(wall_distance=None)
    R.add_robot(scene)
    return Simulation(scene)


def _set(sim, joints):
    mujoco.mj_resetData(sim.model, sim.data)
    for name, value in joints.items():
        sim.data.qpos[sim.model.joint(name).qposadr[0]] = value
    mujoco.mj_forward(sim.model, sim.data)


def test_degrees_of_freedom_and_actuators(sim):
    m = sim.model
    names = {m.joint(j).name for j in range(m.njnt)}
    body = set(R.CHASSIS_JOINTS) | set(R.TORSO_JOINTS) | set(R.HEAD_JOINTS)
    body |= {j for s in R.ARMS for j in R.arm_joints(s)}
    assert len(body) == 3 + 4 + 2 * 7 + 2  # 23 + 2 grippers = the S1's 25 DoF
    fingers = {j for s in R.ARMS for j in R.finger_joints(s)}
    assert names == body | fingers
    # one actuator per body joint, one per gripper (both fingers through a tendon)
    assert m.nu == len(body) + 2
    assert {m.actuator(i).name for i in range(m.nu)} >= {"left_gripper", "right_gripper"}
    assert m.ncam >= 4 and all(m.camera(c).id >= 0 for c in R.CAMERAS)


def test_joint_limits_follow_reference(sim):
    m = sim.model
    expected = {
        "torso_j1": (0.0, 1.5),
        "torso_j2": (-2.35, 0.0),
        "torso_j3": (0.0, 2.4),
        "torso_j4": (-1.58, 1.58),
        "head_j1": (-1.6, 1.6),
        "head_j2": (-1.0, 1.0),
        "left_arm_j1": (-3.087, 1.517),
        "right_arm_j4": (0.0, 2.55),
        "left_arm_j6": (-0.78, 0.78),
        "right_arm_j7": (-1.55, 1.55),
    }
    for name, (lo, hi) in expected.items():
        np.testing.assert_allclose(m.jnt_range[m.joint(name).id], (lo, hi), err_msg=name)
        assert m.jnt_limited[m.joint(name).id]


@pytest.mark.parametrize(
    ("a", "shoulder_z", "head_cam_z"),
    [(0.0, 1.386, 1.669), (0.6, 1.252, 1.534), (1.175, 0.913, 1.195)],  # reference §1.4 [FK] table
)
def test_knee_fold_heights_match_reference(sim, a, shoulder_z, head_cam_z):
    _set(sim, {"torso_j1": a, "torso_j2": -2 * a, "torso_j3": a})
    d = sim.data
    shoulders = [d.xpos[sim.model.body(f"{s}_arm_link1").id] for s in R.ARMS]
    assert abs(shoulders[0][2] - shoulder_z) < 0.006
    assert abs(np.linalg.norm(shoulders[0] - shoulders[1]) - 0.300) < 1e-6
    assert abs(d.site(R.HEAD_SITE).xpos[2] - head_cam_z) < 0.006
    # the upper body stays above the base (fore-aft shift under 1 cm)
    assert abs(d.site(R.TORSO_SITE).xpos[0]) < 0.01


def test_arm_segments_and_tool_point(sim):
    _set(sim, {})
    d = sim.data
    for side in R.ARMS:
        shoulder = d.xpos[sim.model.body(f"{side}_arm_link1").id]
        wrist = d.xpos[sim.model.body(f"{side}_arm_link6").id]
        tool = d.site(R.TOOL_SITES[side]).xpos
        assert abs(np.linalg.norm(wrist - shoulder) - (0.05 + 0.309 + 0.277)) < 1e-9
        assert abs(np.linalg.norm(tool - wrist) - 0.15) < 1e-9
        # tool frame: x = approach (down at zero pose), y = finger axis
        Rt = d.site(R.TOOL_SITES[side]).xmat.reshape(3, 3)
        np.testing.assert_allclose(Rt[:, 0], [0, 0, -1], atol=1e-9)
        np.testing.assert_allclose(Rt[:, 1], [0, 1, 0], atol=1e-9)
    # shoulder axis: sideways and 20 degrees up
    axis = d.xaxis[sim.model.joint("left_arm_j1").id]
    assert abs(math.degrees(math.asin(axis[2])) - 20.0) < 1e-6 and axis[1] > 0.9


def test_gripper_stroke_is_94mm(sim):
    m, d = sim.model, sim.data
    for side in R.ARMS:
        a, b = R.finger_joints(side)
        for q, gap in ((0.047, 0.094), (0.0, 0.0)):
            _set(sim, {a: q, b: q})
            pa = d.geom(f"{side}_pad_a").xpos
            pb = d.geom(f"{side}_pad_b").xpos
            thickness = m.geom_size[m.geom(f"{side}_pad_a").id][1] * 2
            assert abs(np.linalg.norm(pa - pb) - thickness - gap) < 1e-9


def test_equality_constraints_only_couple_fingers(sim):
    m = sim.model
    assert m.neq == 2
    for e in range(m.neq):
        assert m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT
        joints = {m.joint(int(m.eq_obj1id[e])).name, m.joint(int(m.eq_obj2id[e])).name}
        assert joints in [set(R.finger_joints(s)) for s in R.ARMS]


def _part(m, g):
    """'left' / 'right' (arm geoms), 'body' (chassis, torso, head) of a robot geom."""
    side = m.body(int(m.geom_bodyid[g])).name.split("_", 1)[0]
    return side if side in R.ARMS else "body"


def test_self_collisions_arms_vs_body_and_arm_vs_arm(sim):
    m = sim.model
    robot_bodies = [b for b in range(m.nbody) if sim._root_in(b, {m.body("base").id})]
    assert all(m.body_gravcomp[b] == 1.0 for b in robot_bodies)
    solid = [g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_bodies and m.geom_contype[g]]
    pairs = set()
    for g1 in solid:
        for g2 in solid:
            if m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1]:
                pairs.add(tuple(sorted((_part(m, g1), _part(m, g2)))))
    assert pairs == {("body", "left"), ("body", "right"), ("left", "right")}
    names = {m.geom(g).name for g in solid}
    assert {"chest", "head_geom", "chassis", "torso_link2_geom", "left_upper_arm", "right_pad_a"} <= names
    # at the start posture nothing penetrates (the upper arms hang just clear of the chest)
    _set(sim, {})
    robot = set(solid)
    for i in range(sim.data.ncon):
        c = sim.data.contact[i]
        if c.geom[0] in robot and c.geom[1] in robot:
            assert c.dist > -1e-3, (m.geom(c.geom[0]).name, m.geom(c.geom[1]).name, c.dist)


def test_visual_geoms_add_no_mass(sim):
    m = sim.model
    act = R.S1Actuation()
    designed = (
        act.chassis_mass
        + sum(act.torso_masses)
        + act.head_mass
        + 0.1  # head pan housing
        + 0.2  # neck
        + 2 * (sum(act.arm_masses) + 0.3 + 0.2 + 2 * (act.finger_mass + 0.02))  # + elbow, wrist, fingers
    )
    assert abs(m.body_subtreemass[m.body("base").id] - designed) < 1e-6
    visual = [g for g in range(m.ngeom) if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0]
    assert {m.geom(g).name for g in visual} >= {"chassis_stripe", "wheel_0", "chest_panel", "head_visor"}


def test_floor_is_hard_and_walls_are_solid():
    """A 0.5 kg bottle-sized cylinder dropped from 0.3 m sinks < 5 mm into the floor; walls collide."""
    scene = SceneBuilder("drop")
    scene.add_room()
    body = sub(scene.worldbody, "body", name="bottle", pos=(0, 0, 0.3))
    sub(body, "freejoint")
    sub(body, "geom", type="cylinder", size=(0.0335, 0.1), mass=0.5, **COLLIDE_WORLD)
    m = scene.compile()
    d = mujoco.MjData(m)
    deepest = 0.0
    for _ in range(500):
        mujoco.mj_step(m, d)
        if d.ncon:
            deepest = max(deepest, float(-d.contact.dist[: d.ncon].min()))
    assert 0.0 < deepest < 0.005
    for wall in ("wall_n", "wall_s", "wall_e", "wall_w"):
        g = m.geom(wall).id
        assert m.geom_contype[g] and m.geom_conaffinity[g]


def test_torso_closed_form_matches_model():
    ik = R.build_ik_model()
    d = mujoco.MjData(ik)
    rng = np.random.default_rng(0)
    kin = R.S1Kinematics()
    for _ in range(5):
        q = {j: rng.uniform(kin.limits[j].lo, kin.limits[j].hi) for j in R.TORSO_JOINTS}
        for name, value in q.items():
            d.qpos[ik.joint(name).qposadr[0]] = value
        mujoco.mj_forward(ik, d)
        T = R.torso_frame_pose(kin, *q.values())
        np.testing.assert_allclose(T[:3, 3], d.site(R.TORSO_SITE).xpos, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], d.site(R.TORSO_SITE).xmat.reshape(3, 3), atol=1e-12)
