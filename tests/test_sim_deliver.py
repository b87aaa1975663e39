"""Deliver: the expert succeeds; the success detector says no when the bottle is dropped mid-carry,
knocked over, put down off the target, or lies on its side on the target; the ``color`` variant
really recolours the bottle (and nothing else); resets are deterministic; the bottle is a free body."""

import math

import mujoco
import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2 import geometry
from dspv2.sim.env import make_env
from dspv2.sim.tasks.base import Carried
from dspv2.sim.tasks.deliver import BOTTLE_COLORS, TARGET_RADIUS
from sim_helpers import env_fixture, hold, rollout

env = env_fixture("Deliver")


@pytest.mark.parametrize("seed", [100, 101])
def test_expert_succeeds(env, seed):
    info, _ = rollout(env, seed)
    assert info["success"] and info["stages"] == {"success": True} and info["failure"] is None, info
    T = env.sim.body_pose("bottle")
    assert T[2, 2] > math.cos(math.radians(15))
    assert abs(T[2, 3] - env.task.counter_height) < 0.01  # standing on the worktop
    assert np.linalg.norm(T[:2, 3] - env.task.target_xy) <= TARGET_RADIUS
    # it came from the low table: the table is 0.40-0.50 m high, the counter 0.86-0.92 m
    assert 0.40 <= env.task.table_height <= 0.50 and 0.86 <= env.task.counter_height <= 0.92


def test_nothing_done_without_acting(env):
    env.reset(seed=7)
    for _ in range(5):
        _, reward, terminated, _, info = env.step(hold(env))
    assert info["stages"] == {"success": False} and reward == 0.0 and not terminated


def test_opening_the_gripper_mid_carry_is_a_drop(env):
    sl = env.sim.controller.slices
    seen = {}

    def edit(step, action, info, expert):
        # once the bottle is carried well above the low table, let go
        if env.sim.body_pose("bottle")[2, 3] > env.task.table_height + 0.15:
            seen.setdefault("step", step)
        if "step" in seen and step >= seen["step"] + 3:
            action = action.copy()
            action[sl["right_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 102, edit=edit)
    assert "step" in seen, "the expert never lifted the bottle"
    assert not info["success"] and not info["stages"]["success"]
    assert info["failure"] is not None and ("dropped" in info["failure"] or "floor" in info["failure"])


def test_knocking_the_bottle_over_is_a_failure(env):
    """Instead of closing, the open hand punches on through the bottle (approach direction)."""
    sl = env.sim.controller.slices
    punch = {}

    def edit(step, action, info, expert):
        if expert.cmd["right_gripper"] < 0.99 and "T" not in punch:
            T = geometry.pose_to_matrix(action[sl["right_arm"]])
            T[:3, 3] += 0.15 * T[:3, 0]
            punch["T"] = T
        if "T" in punch:
            action = action.copy()
            action[sl["right_arm"]] = geometry.matrix_to_pose(punch["T"])
            action[sl["right_gripper"]] = 1.0
            action[sl["chassis"]] = 0.0
        return action

    info, _ = rollout(env, 103, edit=edit, max_steps=150)
    assert "T" in punch
    assert not info["success"]
    assert info["failure"] is not None and ("tipped" in info["failure"] or "floor" in info["failure"])


def test_putting_it_down_off_target_is_not_success(env):
    env.reset(seed=104)
    cx, cy, cyaw = env.task.counter_pose
    along = np.array([-math.sin(cyaw), math.cos(cyaw)])  # the counter's length axis
    side = -np.sign(along @ (env.task.target_xy - np.array([cx, cy]))) or 1.0
    offset = side * 0.20 * along  # 20 cm along the worktop, towards its middle: still on the counter
    info, _ = rollout(env, 104, expert_kwargs={"place_offset": tuple(offset)})
    assert not info["success"], info
    T = env.sim.body_pose("bottle")
    assert T[2, 2] > math.cos(math.radians(10)) and abs(T[2, 3] - env.task.counter_height) < 0.01
    assert np.linalg.norm(T[:2, 3] - env.task.target_xy) > TARGET_RADIUS + 0.05
    assert not env.task.evaluate(env.sim).stages["success"]


def _place_bottle(env, seed, lying: bool):
    """Test-only scene construction at reset: the bottle upright or on its side on the target mat."""
    env.reset(seed=seed)
    sim = env.sim
    b = env.task.bottle
    x, y = env.task.target_xy
    adr = sim.model.jnt_qposadr[sim.model.body("bottle").jntadr[0]]
    if lying:  # axis horizontal, resting on the body cylinder
        q = geometry.quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), math.pi / 2)  # x, y, z, w
        pos = (x, y + b.height / 2, env.task.counter_height + b.radius + 0.001)
    else:
        q = np.array([0.0, 0.0, 0.0, 1.0])
        pos = (x, y, env.task.counter_height + 0.001)
    sim.data.qpos[adr : adr + 3] = pos
    sim.data.qpos[adr + 3 : adr + 7] = [q[3], q[0], q[1], q[2]]  # MuJoCo: w, x, y, z
    sim.data.qvel[:] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(10):
        sim.step(hold(env))
    return env.task.evaluate(sim)


def test_detector_on_constructed_states(env):
    upright = _place_bottle(env, 105, lying=False)
    assert not upright.stages["success"]  # a bottle that appears on the mat was not delivered ...
    env.task.carry = Carried(lifted=True, release_step=0, release_height=env.task.counter_height + 0.002)
    upright = env.task.evaluate(env.sim)  # ... one carried there and let go just above it was
    assert upright.stages["success"] and upright.failure is None  # the detector can say yes ...
    lying = _place_bottle(env, 105, lying=True)
    assert not lying.stages["success"]  # ... and says no for a bottle on its side on the mat
    assert lying.failure is not None and "tipped" in lying.failure


def test_color_variant_recolours_only_the_bottle():
    base = make_env("Deliver", render=False)
    color = make_env("Deliver", variant="color", render=False)
    try:
        for env, key in ((base, "train"), (color, "color")):
            m = env.sim.model
            for part, geom in (("body", "bottle_body"), ("label", "bottle_label"), ("cap", "bottle_cap")):
                rgba = m.mat_rgba[m.geom_matid[m.geom(geom).id]]
                np.testing.assert_allclose(rgba, BOTTLE_COLORS[key][part], atol=1e-6)
        for part in ("body", "label", "cap"):
            diff = np.abs(np.subtract(BOTTLE_COLORS["train"][part], BOTTLE_COLORS["color"][part]))[:3]
            assert diff.max() > 0.3, f"{part}: the unseen colour is too close to the training colour"
        mb, mc = base.sim.model, color.sim.model
        bottle = {mb.geom(g).id for g in ("bottle_body", "bottle_label", "bottle_cap", "bottle_shoulder")}
        for g in range(mb.ngeom):
            rgb_b = mb.mat_rgba[mb.geom_matid[g]] if mb.geom_matid[g] >= 0 else mb.geom_rgba[g]
            rgb_c = mc.mat_rgba[mc.geom_matid[g]] if mc.geom_matid[g] >= 0 else mc.geom_rgba[g]
            if g not in bottle:
                np.testing.assert_array_equal(rgb_b, rgb_c)
        np.testing.assert_array_equal(mb.geom_size, mc.geom_size)  # same geometry and physics
        np.testing.assert_array_equal(mb.body_mass, mc.body_mass)
    finally:
        base.close()
        color.close()


def test_reset_is_deterministic_per_seed(env):
    def snapshot(seed):
        obs, _ = env.reset(seed=seed)
        return (
            obs["state"].copy(),
            env.sim.data.qpos.copy(),
            env.sim.data.mocap_pos.copy(),
            env.sim.data.mocap_quat.copy(),
        )

    a = snapshot(21)
    env.step(hold(env))
    b = snapshot(21)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = snapshot(22)
    assert not np.allclose(a[1], c[1]) and not np.allclose(a[2], c[2])


def test_bottle_is_a_free_body_without_constraints(env):
    m = env.sim.model
    body = m.body("bottle").id
    assert m.body_jntnum[body] == 1 and m.jnt_type[m.body_jntadr[body]] == mujoco.mjtJoint.mjJNT_FREE
    assert m.body_weldid[body] == body and m.body_mocapid[body] == -1
    jnt = m.body_jntadr[body]
    for e in range(m.neq):  # the only equalities are the robot's finger couplings
        objs = (m.eq_obj1id[e], m.eq_obj2id[e])
        if m.eq_type[e] in (mujoco.mjtEq.mjEQ_WELD, mujoco.mjtEq.mjEQ_CONNECT):
            assert body not in objs
        elif m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT:
            assert jnt not in objs
