"""Whole-body controller: pose tracking, chassis deltas, head pointing, limits, bad actions."""

import math

import mujoco
import numpy as np
import pytest

from dspv2 import geometry as G
from dspv2.sim import robot as R
from dspv2.sim.controller import head_angles, nominal_joints, project_torso_pose, self_collision_groups
from dspv2.sim.mjcf import SceneBuilder
from dspv2.sim.simulation import Simulation


@pytest.fixture(scope="module")
def sim():
    scene = SceneBuilder("test_controller")
    scene.add_room(wall_distance=None)
    R.add_robot(scene)
    return Simulation(scene)


def _reset(sim, joints=None):
    sim.reset_data()
    sim.set_robot_start((0.0, 0.0, 0.0), joints)
    sim.finish_reset(0.0)
    return sim.controller.read_state()


def _run(sim, action, steps):
    state = None
    for _ in range(steps):
        sim.step(action)
        state = sim.controller.read_state()
    return state


def _self_clearance(ik, data):
    """Smallest distance between the geom pairs the IK keeps apart (arms vs body, arm vs arm)."""
    fromto = np.zeros(6)
    best = np.inf
    for group_a, group_b in self_collision_groups(ik):
        for a in group_a:
            for b in group_b:
                if ik.body_parentid[ik.geom_bodyid[a]] != ik.geom_bodyid[b]:
                    best = min(best, mujoco.mj_geomDistance(ik, data, a, b, 0.2, fromto))
    return best


def _random_reachable_targets(rng, n):
    """Tool/torso poses from FK of random joint configurations around the nominal posture whose
    arms stay 2 cm clear of the body and of each other (so the self-collision margins allow them)."""
    ik = R.build_ik_model()
    data = mujoco.MjData(ik)
    kin = R.S1Kinematics()
    out = []
    while len(out) < n:
        q = nominal_joints()
        a = rng.uniform(0.0, 0.5)
        q.update(
            torso_j1=a, torso_j2=-2 * a, torso_j3=a + rng.uniform(0.0, 0.4), torso_j4=rng.uniform(-0.4, 0.4)
        )
        for side in R.ARMS:
            for j in R.arm_joints(side):
                lim = kin.limits[j]
                q[j] = float(np.clip(q[j] + rng.uniform(-0.5, 0.5), lim.lo + 0.05, lim.hi - 0.05))
        for name, value in q.items():
            if name not in R.HEAD_JOINTS:  # the IK model's head is rigid
                data.qpos[ik.joint(name).qposadr[0]] = value
        mujoco.mj_forward(ik, data)
        if _self_clearance(ik, data) < 0.02:
            continue
        poses = {}
        for name, site in (
            ("torso", R.TORSO_SITE),
            ("left_arm", R.TOOL_SITES["left"]),
            ("right_arm", R.TOOL_SITES["right"]),
        ):
            T = np.eye(4)
            T[:3, :3] = data.site(site).xmat.reshape(3, 3)
            T[:3, 3] = data.site(site).xpos
            poses[name] = G.matrix_to_pose(T)
        out.append(poses)
    return out


def test_tracks_reachable_arm_and_torso_targets(sim):
    rng = np.random.default_rng(1)
    sl = sim.controller.slices
    for targets in _random_reachable_targets(rng, 4):
        state = _reset(sim)
        action = state.copy()
        for name, pose in targets.items():
            action[sl[name]] = pose
        final = _run(sim, action, 25)  # 2.5 s: motion under velocity limits, then settling
        for arm in ("left_arm", "right_arm"):
            pos_err = np.linalg.norm(final[sl[arm]][:3] - action[sl[arm]][:3])
            ang_err = math.degrees(G.quat_angle(final[sl[arm]][3:], action[sl[arm]][3:]))
            assert pos_err < 0.01, (arm, pos_err)
            assert ang_err < 3.0, (arm, ang_err)
        assert np.linalg.norm(final[sl["torso"]][:3] - action[sl["torso"]][:3]) < 0.01


def test_joint_velocities_respect_limits(sim):
    state = _reset(sim)
    sl = sim.controller.slices
    action = state.copy()
    action[sl["left_arm"]][:3] += [0.15, 0.1, 0.25]  # a big jump: the IK must spread it over steps
    m, d = sim.model, sim.data
    dofs = [m.joint(j).dofadr[0] for j in R.arm_joints("left")]
    vmax = np.array([sim.controller.kin.limits[j].vmax for j in R.arm_joints("left")])
    peak = np.zeros(len(dofs))
    for _ in range(10):
        sim.controller.set_action(action)
        for k in range(sim.cfg.n_substeps):
            sim.controller.apply_substep((k + 1) / sim.cfg.n_substeps, sim.cfg.physics_dt)
            mujoco.mj_step(m, d)
            peak = np.maximum(peak, np.abs(d.qvel[dofs]))
    assert np.all(peak <= vmax * 1.15), (peak, vmax)


def test_chassis_moves_by_commanded_body_frame_delta(sim):
    state = _reset(sim)
    action = state.copy()
    delta = np.array([0.04, -0.02, 0.06])
    action[sim.controller.slices["chassis"]] = delta
    start = sim.base_world()
    measured = []
    for _ in range(12):
        sim.step(action)
        measured.append(sim.controller.read_state()[sim.controller.slices["chassis"]])
    expected = G.se2_integrate(start, np.tile(delta, (12, 1)))[-1]
    end = sim.base_world()
    assert np.linalg.norm(end[:2] - expected[:2]) < 0.01
    assert abs(G.wrap_angle(end[2] - expected[2])) < 0.01
    # the state's chassis entry is the measured delta into each frame (after the first step's ramp)
    for m in measured[2:]:
        np.testing.assert_allclose(m, delta, atol=(2e-3))
    # holding still reports a zero delta
    action[sim.controller.slices["chassis"]] = 0.0
    _run(sim, action, 3)
    np.testing.assert_allclose(sim.controller.read_state()[:3], 0.0, atol=1e-3)


def test_chassis_delta_is_clipped_to_speed_limits(sim):
    state = _reset(sim)
    action = state.copy()
    action[:3] = [1.0, 0.0, 0.0]  # 10 m/s requested
    _run(sim, action, 5)
    limit = sim.controller.cfg.chassis_max_speed[0] * sim.cfg.control_dt
    assert sim.base_world()[0] < 5 * limit + 0.01


def test_head_points_where_commanded(sim):
    state = _reset(sim)
    sl = sim.controller.slices
    action = state.copy()
    direction = np.array([0.8, 0.35, -0.5])
    direction /= np.linalg.norm(direction)
    y = np.cross([0, 0, 1.0], direction)
    y /= np.linalg.norm(y)
    Rm = np.stack([direction, y, np.cross(direction, y)], 1)
    action[sl["head"]][3:] = G.matrix_to_quat(Rm)
    final = _run(sim, action, 15)
    x_axis = G.quat_to_matrix(final[sl["head"]][3:])[:, 0]
    assert math.degrees(math.acos(np.clip(x_axis @ direction, -1, 1))) < 1.0


def test_gripper_opening_tracks_command_in_free_space(sim):
    state = _reset(sim)
    sl = sim.controller.slices
    action = state.copy()
    action[sl["left_gripper"]] = 0.3
    action[sl["right_gripper"]] = 0.8
    final = _run(sim, action, 10)
    assert abs(final[sl["left_gripper"]][0] - 0.3) < 0.02
    assert abs(final[sl["right_gripper"]][0] - 0.8) < 0.02


def test_state_quaternions_are_canonical(sim):
    state = _reset(sim, {"torso_j4": 1.2, "left_arm_j5": 2.0})
    for s in sim.controller.emb.quaternion_slices():
        q = state[s]
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-9


def test_torso_projection_and_head_closed_form():
    kin = R.S1Kinematics()
    T = R.torso_frame_pose(kin, 0.4, -0.7, 0.6, 0.3)
    np.testing.assert_allclose(project_torso_pose(T), T, atol=1e-12)  # reachable: unchanged
    shifted = T.copy()
    shifted[1, 3] = 0.2
    assert project_torso_pose(shifted)[1, 3] == 0.0
    pan, tilt = head_angles(np.eye(3), G.quat_to_matrix(G.quat_from_axis_angle(np.array([0, 1.0, 0]), 0.4)))
    assert abs(pan) < 1e-12 and abs(tilt - 0.4) < 1e-12


def test_bad_actions_raise_clear_errors(sim):
    state = _reset(sim)
    with pytest.raises(ValueError, match=r"shape \(33,\)"):
        sim.step(state[:-1])
    bad = state.copy()
    bad[sim.controller.slices["left_arm"].start] = np.nan
    with pytest.raises(ValueError, match="left_arm"):
        sim.step(bad)


def _robot_contacts(sim):
    m, d = sim.model, sim.data
    robot = sim.geoms_of("base", subtree=True)
    out = []
    for i in range(d.ncon):
        g1, g2 = int(d.contact.geom[i][0]), int(d.contact.geom[i][1])
        if g1 in robot and g2 in robot:
            out.append((m.geom(g1).name, m.geom(g2).name, float(d.contact.dist[i])))
    return out


def test_ik_keeps_the_hands_out_of_the_body_and_out_of_each_other(sim):
    state = _reset(sim)
    sl = sim.controller.slices
    action = state.copy()
    action[sl["left_arm"]][:3] = [0.0, 0.0, 1.1]  # inside the chest
    action[sl["right_arm"]][:3] = [0.0, 0.0, 1.1]  # ... and where the left hand is sent
    worst = 0.0
    for _ in range(30):
        sim.step(action)
        for _, _, dist in _robot_contacts(sim):
            worst = max(worst, -dist)
    assert worst < 0.002, _robot_contacts(sim)
    # the hands stop in front of the chest, clear of it and of each other
    m, d = sim.model, sim.data
    fromto = np.zeros(6)
    for a, b in (("left_palm", "chest"), ("right_palm", "chest"), ("left_palm", "right_palm")):
        dist = mujoco.mj_geomDistance(m, d, m.geom(a).id, m.geom(b).id, 0.1, fromto)
        assert dist > 0.005, (a, b, dist)


def test_reachable_keeps_reachable_targets_and_predicts_where_the_robot_settles(sim):
    rng = np.random.default_rng(3)
    sl = sim.controller.slices
    for targets in _random_reachable_targets(rng, 2):
        _reset(sim)
        T = {name: G.pose_to_matrix(pose) for name, pose in targets.items()}
        got = sim.controller.reachable(
            T["torso"], {"left": T["left_arm"], "right": T["right_arm"]}, settle_steps=60
        )
        for name in T:
            assert np.linalg.norm(got[-1][name][:3, 3] - T[name][:3, 3]) < 2e-3, name
    # an arm target out of reach: the torso leans towards it; the robot passes through the predicted
    # poses step by step and settles where predicted
    state = _reset(sim)
    action = state.copy()
    action[sl["left_arm"]][:3] = [1.1, 0.3, 0.6]
    T = {name: G.pose_to_matrix(action[sl[name]]) for name in ("torso", "left_arm", "right_arm")}
    got = sim.controller.reachable(
        T["torso"], {"left": T["left_arm"], "right": T["right_arm"]}, settle_steps=40
    )
    assert np.linalg.norm(got[-1]["left_arm"][:3, 3] - T["left_arm"][:3, 3]) > 0.05  # not reachable
    ik = sim.controller.ik_config
    sites = {"torso": R.TORSO_SITE, "left_arm": R.TOOL_SITES["left"], "right_arm": R.TOOL_SITES["right"]}
    for k in range(40):
        state = _run(sim, action, 1)
        expect = got[min(k, len(got) - 1)]
        for name, site in sites.items():  # the controller's own IK takes the predicted steps
            assert np.linalg.norm(ik.data.site(site).xpos - expect[name][:3, 3]) < 2e-3, (k, name)
    for name in T:  # and the robot settles there
        assert np.linalg.norm(state[sl[name]][:3] - got[-1][name][:3, 3]) < 0.005, name
