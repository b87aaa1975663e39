"""Sort: the expert stacks both buckets; the stage detectors say no when a bucket is dropped
mid-carry, put down beside the tube, or the tube is knocked over; the tubs nest; the ``shape``
variant really changes the buckets' shape and size; resets are deterministic; tubs are free bodies."""

import math

import mujoco
import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2 import geometry
from dspv2.sim.env import make_env
from dspv2.sim.tasks.sort import BUCKET_1, BUCKET_2, SHAPE_BUCKET_1, SHAPE_BUCKET_2, TUBE, TubSpec
from sim_helpers import env_fixture, hold, rollout

TUBS = ("tube", "bucket_1", "bucket_2")


env = env_fixture("Sort")


@pytest.mark.parametrize("seed", [100, 101])
def test_expert_stacks_both_buckets(env, seed):
    info, history = rollout(env, seed)
    assert info["success"] and info["failure"] is None, info
    first_1 = next(i for i, h in enumerate(history) if h["stages"]["stack_1"])
    first_2 = next(i for i, h in enumerate(history) if h["stages"]["stack_2"])
    assert 0 < first_1 < first_2  # Stack-I strictly before Stack-II
    assert env.task.inside(env.sim, "bucket_1", "tube") and env.task.inside(env.sim, "bucket_2", "bucket_1")
    for name in TUBS:  # everything ends upright, the tube where it was (not dragged along)
        assert env.sim.body_pose(name)[2, 2] > math.cos(math.radians(20))


def test_nothing_done_without_acting(env):
    env.reset(seed=7)
    for _ in range(5):
        _, reward, terminated, _, info = env.step(hold(env))
    assert info["stages"] == {"stack_1": False, "stack_2": False} and reward == 0.0 and not terminated


def test_opening_the_gripper_mid_carry_is_a_drop(env):
    sl = env.sim.controller.slices
    seen = {}

    def edit(step, action, info, expert):
        if env.sim.body_pose("bucket_1")[2, 3] > 0.25:  # carried above tube height
            seen.setdefault("step", step)
        if "step" in seen and step >= seen["step"] + 3:
            action = action.copy()
            action[sl["left_gripper"]] = 1.0
        return action

    info, _ = rollout(env, 102, edit=edit)
    assert "step" in seen, "the expert never lifted bucket_1"
    assert not info["stages"]["stack_1"] and not info["success"]
    assert info["failure"] is not None and "bucket_1 dropped" in info["failure"]


def test_putting_the_bucket_down_beside_the_tube_is_not_stack_1(env):
    info, _ = rollout(env, 103, expert_kwargs={"place_offset": (0.30, 0.0), "only_first": True})
    assert not info["stages"]["stack_1"] and not info["success"]
    assert info["failure"] is not None and "outside the tube" in info["failure"]
    assert not env.task.inside(env.sim, "bucket_1", "tube")


def test_knocking_the_tube_over_undoes_the_stack(env):
    """Stack bucket_1, then sweep the left hand through the top of the tube (action interface)."""
    sl = env.sim.controller.slices
    state = {}

    def edit(step, action, info, expert):
        if info["stages"]["stack_1"]:
            state.setdefault("from", step)
        if "from" not in state:
            return action
        k = step - state["from"]
        if k == 0:
            T_tube = env.sim.to_base(env.sim.body_pose("tube"))
            d = T_tube[:2, 3] / np.linalg.norm(T_tube[:2, 3])  # base -> tube, horizontal
            z = T_tube[2, 3] + TUBE.height - 0.04
            state["a"] = np.r_[T_tube[:2, 3] - 0.25 * d, z]  # in front of the tube, below its rim
            state["b"] = np.r_[T_tube[:2, 3] + 0.25 * d, z]  # ... and through it
            state["T"] = expert.cmd["left_arm"].copy()
        T = state["T"].copy()
        if k <= 20:  # 2 s: hand to the near side of the tube
            T[:3, 3] = state["T"][:3, 3] + (k / 20) * (state["a"] - state["T"][:3, 3])
        else:  # then 0.6 s: straight through it
            T[:3, 3] = state["a"] + min((k - 20) / 6, 1.0) * (state["b"] - state["a"])
        action = action.copy()
        action[sl["left_arm"]] = geometry.matrix_to_pose(T)
        action[sl["left_gripper"]] = 0.0
        action[sl["torso"]] = geometry.matrix_to_pose(
            expert.torso_pose(crouch=0.6, lean=0.85)
        )  # lean to reach
        return action

    info, _ = rollout(env, 104, expert_kwargs={"only_first": True}, edit=edit, max_steps=400)
    assert "from" in state, "the expert never stacked bucket_1"
    assert info["stages"]["stack_1"]  # latched by the environment ...
    now = env.task.evaluate(env.sim)
    assert not now.stages["stack_1"] and not now.stages["stack_2"]  # ... but no longer true
    assert info["failure"] is not None and "tipped" in info["failure"]


def _nests(inner: TubSpec, outer: TubSpec) -> bool:
    """Resting on the outer tub's bottom, the inner one's corners clear its inner walls all the way up."""
    return all(
        inner.bottom_radius + (inner.top_radius - inner.bottom_radius) * z / inner.height
        < outer.inner_apothem(outer.bottom + z)
        for z in np.linspace(0.0, min(inner.height, outer.height - outer.bottom), 20)
    )


def test_tub_sizes_nest_and_match_the_reference():
    for spec in (TUBE, BUCKET_1, BUCKET_2, SHAPE_BUCKET_1, SHAPE_BUCKET_2):
        assert 0.70 <= spec.bottom_radius / spec.top_radius <= 0.80, spec.name
        assert 0.020 <= spec.mass <= 0.15, spec.name
    assert 0.18 <= 2 * TUBE.top_radius <= 0.22 and 0.22 <= TUBE.height <= 0.30
    assert 0.15 <= 2 * BUCKET_1.top_radius <= 0.18 and 0.16 <= BUCKET_1.height <= 0.20
    assert 0.12 <= 2 * BUCKET_2.top_radius <= 0.15 and 0.12 <= BUCKET_2.height <= 0.16
    assert _nests(BUCKET_1, TUBE) and _nests(BUCKET_2, BUCKET_1)
    assert _nests(SHAPE_BUCKET_1, TUBE) and _nests(SHAPE_BUCKET_2, SHAPE_BUCKET_1)


def test_shape_variant_changes_the_buckets():
    shape = make_env("Sort", variant="shape", render=False)
    base = make_env("Sort", render=False)
    try:
        for name, (orig, new) in {
            "bucket_1": (BUCKET_1, SHAPE_BUCKET_1),
            "bucket_2": (BUCKET_2, SHAPE_BUCKET_2),
        }.items():
            assert (orig.sides, new.sides) == (16, 6)  # round (16 panels) -> hexagonal
            for attr in ("top_radius", "bottom_radius", "height"):
                ratio = getattr(new, attr) / getattr(orig, attr)
                assert 0.70 <= ratio <= 0.85, (name, attr, ratio)  # ~20 % smaller
        for env, specs in ((base, (BUCKET_1, BUCKET_2)), (shape, (SHAPE_BUCKET_1, SHAPE_BUCKET_2))):
            m = env.sim.model
            for name, spec in zip(("bucket_1", "bucket_2"), specs):
                walls = [g for g in env.sim.geoms_of(name) if m.geom(g).name.startswith(f"{name}_wall")]
                assert len(walls) == spec.sides
                # the compiled panels really stand at the spec's radius and span its height
                top = max(m.geom_pos[g][2] + m.geom_size[g][2] for g in walls)
                assert abs(top - spec.height) < 0.01
                r = np.mean([np.hypot(*m.geom_pos[g][:2]) for g in walls])
                mid = 0.5 * (spec.outer_apothem(0) + spec.outer_apothem(spec.height)) - spec.wall / 2
                assert abs(r - mid) < 1e-3
            tube_walls = sorted(m.geom(g).name for g in env.sim.geoms_of("tube"))
            assert len(tube_walls) == TUBE.sides + 1  # the tube is the same in both
        mb, ms = base.sim.model, shape.sim.model
        assert mb.body_mass[mb.body("bucket_1").id] > ms.body_mass[ms.body("bucket_1").id]
        np.testing.assert_allclose(mb.body_mass[mb.body("tube").id], ms.body_mass[ms.body("tube").id])
    finally:
        shape.close()
        base.close()


def test_reset_is_deterministic_per_seed(env):
    def snapshot(seed):
        obs, _ = env.reset(seed=seed)
        return obs["state"].copy(), env.sim.data.qpos.copy()

    a = snapshot(21)
    env.step(hold(env))
    b = snapshot(21)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = snapshot(22)
    assert not np.allclose(a[1], c[1])
    # all three tubs stand upright on the floor, at least 0.7 m apart
    xy = [env.sim.body_pose(n)[:2, 3] for n in TUBS]
    assert min(np.linalg.norm(xy[i] - xy[j]) for i in range(3) for j in range(i + 1, 3)) >= 0.69
    assert all(env.sim.body_pose(n)[2, 2] > 0.999 and abs(env.sim.body_pose(n)[2, 3]) < 0.005 for n in TUBS)


def test_tubs_are_free_bodies_without_constraints(env):
    m = env.sim.model
    for name in TUBS:
        body = m.body(name).id
        assert m.body_jntnum[body] == 1 and m.jnt_type[m.body_jntadr[body]] == mujoco.mjtJoint.mjJNT_FREE
        assert m.body_weldid[body] == body and m.body_mocapid[body] == -1
        jnt = m.body_jntadr[body]
        for e in range(m.neq):
            objs = (m.eq_obj1id[e], m.eq_obj2id[e])
            if m.eq_type[e] in (mujoco.mjtEq.mjEQ_WELD, mujoco.mjtEq.mjEQ_CONNECT):
                assert body not in objs
            elif m.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT:
                assert jnt not in objs
