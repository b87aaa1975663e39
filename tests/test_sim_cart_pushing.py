"""CartPushing: the expert steers the cart into the goal past the obstacles; success is denied when
the cart stops short or is pushed straight into an obstacle (the collision flag trips); the cart
really rolls on its wheels; the ``scene`` variant is a different room and layout; resets are
deterministic; the cart is a free body with no equality constraints."""

import math

import mujoco
import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2 import geometry
from sim_helpers import env_fixture, rollout

env = env_fixture("CartPushing")
scene_env = env_fixture("CartPushing", "scene")


def _axle_angles(env):
    m, d = env.sim.model, env.sim.data
    return np.array([d.qpos[m.jnt_qposadr[m.joint(f"cart_axle_r{s}").id]] for s in ("l", "r")])


@pytest.mark.parametrize("seed", [300, 301])
def test_expert_pushes_the_cart_into_the_goal(env, seed):
    obs, _ = env.reset(seed=seed)
    start = env.task.cart_planar(env.sim)
    axles0 = _axle_angles(env)
    info, _ = rollout(env, seed)
    assert info["success"] and info["failure"] is None, info
    assert not env.task.collided and env.task.in_goal(env.sim)
    end = env.task.cart_planar(env.sim)
    travelled = float(np.linalg.norm(end[:2] - start[:2]))
    assert 1.4 < travelled < 1.8  # 1.5 m ahead plus the side offset
    # the rear wheels rolled (no sliding): axle rotation x radius ~ the distance they travelled
    rolled = np.abs(_axle_angles(env) - axles0) * env.task.cart.wheel_radius
    assert np.all(rolled > 0.85 * travelled) and np.all(rolled < 1.3 * travelled), (rolled, travelled)


def test_expert_succeeds_in_the_new_scene(scene_env):
    info, _ = rollout(scene_env, 302)
    assert info["success"] and not scene_env.task.collided, info


def test_pushing_straight_trips_the_collision_flag(env):
    info, _ = rollout(env, 303, expert_kwargs={"straight": True})
    assert env.task.collided
    assert not info["success"] and info["failure"] is not None and "collision" in info["failure"]
    assert "box_a" in info["failure"]  # the obstacle in the straight-ahead path


def test_stopping_short_is_not_success(env):
    info, _ = rollout(env, 304, expert_kwargs={"stop_short": 0.6}, max_steps=140)
    assert not info["success"] and not info["stages"]["success"]
    assert not env.task.in_goal(env.sim) and not env.task.collided
    # the cart did move (the grasp and push worked), just not far enough
    moved = geometry.se2_delta(env.task.cart_start, env.task.cart_planar(env.sim))
    assert 0.6 < moved[0] < 1.3


def test_scene_variant_is_a_different_room_and_layout(env, scene_env):
    m0, m1 = env.sim.model, scene_env.sim.model
    # floor texture and wall material differ
    t0, t1 = m0.texture("floor_tex").id, m1.texture("floor_tex").id
    a0, a1 = m0.tex_adr[t0], m1.tex_adr[t1]
    n0 = m0.tex_width[t0] * m0.tex_height[t0] * m0.tex_nchannel[t0]
    n1 = m1.tex_width[t1] * m1.tex_height[t1] * m1.tex_nchannel[t1]
    rgb0 = m0.tex_data[a0 : a0 + n0].reshape(-1, 3).mean(0)
    rgb1 = m1.tex_data[a1 : a1 + n1].reshape(-1, 3).mean(0)
    assert np.abs(rgb0 - rgb1).max() > 20
    wall0, wall1 = m0.mat_rgba[m0.material("wall_mat").id], m1.mat_rgba[m1.material("wall_mat").id]
    assert np.abs(wall0 - wall1).max() > 0.1
    # the room walls moved in
    assert abs(m1.geom_pos[m1.geom("wall_n").id][0]) < abs(m0.geom_pos[m0.geom("wall_n").id][0]) - 1.0
    # different obstacles (a collidable side wall, a round bin, a cabinet instead of two boxes)
    assert env.task.obstacle_names == ["box_a", "box_b"]
    assert scene_env.task.obstacle_names == ["corridor_wall", "bin", "cabinet"]
    assert m1.geom_type[m1.geom("bin").id] == mujoco.mjtGeom.mjGEOM_CYLINDER
    # the layout differs for the same seeds: the goal turns a corner, obstacles elsewhere
    heads0, heads1 = [], []
    for seed in range(5):
        env.reset(seed=seed)
        scene_env.reset(seed=seed)
        heads0.append(abs(env.task.goal_local[2]))
        heads1.append(abs(scene_env.task.goal_local[2]))
        assert not np.allclose(env.task.cart_start[:2], scene_env.task.cart_start[:2], atol=0.5)
    assert max(heads0) <= 0.1 < 0.3 <= min(heads1)


def test_reset_is_deterministic_per_seed(env):
    env.reset(seed=41)
    a = env.sim.data.qpos.copy(), env.sim.data.mocap_pos.copy()
    env.step(env.sim.controller.read_state())
    env.reset(seed=41)
    np.testing.assert_array_equal(a[0], env.sim.data.qpos)
    np.testing.assert_array_equal(a[1], env.sim.data.mocap_pos)
    env.reset(seed=42)
    assert not np.allclose(a[1], env.sim.data.mocap_pos)


def test_cart_is_a_free_body_on_hinged_wheels(env):
    m = env.sim.model
    cart = m.body("cart")
    assert m.jnt_type[cart.jntadr[0]] == mujoco.mjtJoint.mjJNT_FREE
    cart_bodies = {i for i in range(m.nbody) if m.body(i).name.startswith("cart")}
    hinges = [j for j in range(m.njnt) if m.jnt_bodyid[j] in cart_bodies and j != cart.jntadr[0]]
    assert len(hinges) == 6 and all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE for j in hinges)
    for i in range(m.neq):  # only the robot's finger couplings
        assert m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT
        assert not {int(m.jnt_bodyid[m.eq_obj1id[i]]), int(m.jnt_bodyid[m.eq_obj2id[i]])} & cart_bodies
    # sizes: handle ~1 m high, footprint 0.8-1.0 x 0.5-0.6 m, 12-20 kg
    c = env.task.cart
    assert 0.95 <= c.handle_height <= 1.05 and 0.8 <= c.length <= 1.0 and 0.5 <= c.width <= 0.6
    assert 12.0 <= m.body_subtreemass[cart.id] <= 20.0
    # at rest on its four wheels after reset
    env.reset(seed=43)
    T = env.sim.body_pose("cart")
    assert T[2, 2] > math.cos(math.radians(1.0)) and abs(T[2, 3]) < 0.005
