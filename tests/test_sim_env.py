"""Environment API: registration, observation layout, determinism, depth geometry, variants, errors."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dspv2.sim  # noqa: F401  (registers the environments)
from dspv2 import geometry as G
from dspv2.configs import ConfigError
from dspv2.sim.env import make_env
from dspv2.sim.lighting import kelvin_to_rgb

IMG = 64  # camera width: 64 x 36 images (16:9)
H, W = 36, 64


@pytest.fixture(scope="module")
def env():
    e = make_env("PickAndPlace", image_size=IMG)
    yield e
    e.close()


def test_registered_and_made_through_gymnasium():
    assert "dspv2/PickAndPlace-v0" in gym.registry
    e = gym.make("dspv2/PickAndPlace-v0", render=False, max_steps=2)
    obs, info = e.reset(seed=0)
    assert set(info["stages"]) == {"pick", "place"} and info["success"] is False
    _, reward, terminated, truncated, info = e.step(obs["state"])
    _, reward, terminated, truncated, info = e.step(obs["state"] * 0 + obs["state"])
    assert truncated and not terminated and reward == 0.0
    e.close()


def test_bad_names_and_options_raise():
    with pytest.raises(ValueError, match="unknown task 'Juggle'"):
        make_env("Juggle")
    with pytest.raises(ValueError, match="no variant 'scene'.*light"):
        make_env("PickAndPlace", variant="scene")
    with pytest.raises(ConfigError, match="image_sise"):
        make_env("PickAndPlace", image_sise=64)
    with pytest.raises(ValueError, match="image_size"):
        make_env("PickAndPlace", image_size=4)


def test_observation_layout(env):
    obs, info = env.reset(seed=3)
    assert set(obs) == {"rgb", "depth", "intrinsics", "T_base_cam", "state", "chassis_world", "odometry"}
    cams = ("head", "left_wrist", "right_wrist", "torso")
    assert tuple(obs["rgb"]) == cams
    for c in cams:
        assert obs["rgb"][c].shape == (H, W, 3) and obs["rgb"][c].dtype == np.uint8
        assert obs["intrinsics"][c].shape == (4,) and obs["intrinsics"][c].dtype == np.float64
        T = obs["T_base_cam"][c]
        assert T.shape == (4, 4) and T.dtype == np.float64
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert obs["rgb"][c].std() > 1.0, f"camera {c} renders a blank image"
    assert set(obs["depth"]) == {"head"}
    assert obs["depth"]["head"].shape == (H, W) and obs["depth"]["head"].dtype == np.float32
    assert obs["state"].shape == (33,) and obs["state"].dtype == np.float64
    assert obs["chassis_world"].shape == (3,) and obs["chassis_world"].dtype == np.float64
    assert env.observation_space.contains(obs)
    # head camera ~1.6 m up, looking forward and 0.5 rad down (the reset tilt) at the workspace
    T = obs["T_base_cam"]["head"]
    assert abs(T[2, 3] + 0.095 - 1.612) < 0.01
    np.testing.assert_allclose(T[:3, 2], [np.cos(0.5), 0.0, -np.sin(0.5)], atol=0.02)


def test_cameras_have_the_real_sensors_aspect_ratio_and_fields_of_view():
    """16:9 at every size, horizontal / vertical FOV of Femto Bolt, D401 and Gemini 335; intrinsics
    follow the rendered size (half the width: half the focal length, same field of view)."""
    expected = {
        "head": (81.0, 51.4),
        "left_wrist": (88.6, 58.0),
        "right_wrist": (88.6, 58.0),
        "torso": (85.5, 55.0),
    }
    small = make_env("PickAndPlace", image_size=128, render=False)
    large = make_env("PickAndPlace", image_size=256, render=False)
    assert small.config.image_shape == (72, 128) and large.config.image_shape == (144, 256)
    for cam, (hfov, vfov) in expected.items():
        for e in (small, large):
            h, w = e.config.image_shape
            fx, fy, cx, cy = e._intrinsics[cam]
            assert fx == fy and (cx, cy) == ((w - 1) / 2, (h - 1) / 2)
            assert abs(np.degrees(2 * np.arctan(w / 2 / fx)) - hfov) < 1.0, cam
            assert abs(np.degrees(2 * np.arctan(h / 2 / fy)) - vfov) < 0.1, cam
        np.testing.assert_allclose(large._intrinsics[cam][:2], 2 * small._intrinsics[cam][:2])
    for e in (small, large):
        e.close()


def test_torso_camera_sees_the_workspace_in_front():
    """At the grasp, the torso camera sees the basket and table, and the robot fills < half its image."""
    from dspv2.sim.cameras import CameraRenderer

    e = make_env("PickAndPlace", render=False)
    obs, _ = e.reset(seed=0)
    expert = e.make_expert()
    expert.reset(obs)
    for _ in range(75):  # the expert stands at the table, hands at the rim
        obs, *_ = e.step(expert.act(obs))
    renderer = CameraRenderer(e.sim.model, ("torso",), 128, 72, ())
    ids = renderer.render_geom_ids(e.sim.data)["torso"]
    renderer.close()
    robot = np.isin(ids, sorted(e.sim.geoms_of("base", subtree=True))).mean()
    basket = np.isin(ids, sorted(e.sim.geoms_of("basket"))).mean()
    table = np.isin(ids, sorted(e.sim.geoms_of("table"))).mean()
    assert robot < 0.5 and basket > 0.1 and table > 0.02, (robot, basket, table)
    e.close()


def test_reset_is_deterministic_per_seed(env):
    a, _ = env.reset(seed=11)
    a_basket = env.sim.body_pose("basket")
    env.step(a["state"])
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["chassis_world"], b["chassis_world"])
    np.testing.assert_array_equal(a_basket, env.sim.body_pose("basket"))
    for c in a["rgb"]:
        np.testing.assert_array_equal(a["rgb"][c], b["rgb"][c])
    np.testing.assert_array_equal(a["depth"]["head"], b["depth"]["head"])
    c, _ = env.reset(seed=12)
    assert not np.allclose(a["chassis_world"], c["chassis_world"])


def test_head_depth_unprojects_onto_the_scene(env):
    """Rendered depth equals ray casts, and floor pixels unproject to z = 0 in the world."""
    obs, _ = env.reset(seed=5)
    depth = obs["depth"]["head"].astype(np.float64)
    fx, fy, cx, cy = obs["intrinsics"]["head"]
    T_world_cam = G.se2_to_matrix(obs["chassis_world"])
    T_world_cam[2, 3] = env.sim.controller.kin.base_height
    T_world_cam = T_world_cam @ obs["T_base_cam"]["head"]
    m, d = env.sim.model, env.sim.data
    floor = m.geom("floor").id
    geomid = np.zeros(1, dtype=np.int32)
    errs, floor_z = [], []
    for v in range(0, H, 2):
        for u in range(0, W, 2):
            ray_cam = np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
            ray = T_world_cam[:3, :3] @ ray_cam
            hit = mujoco.mj_ray(m, d, T_world_cam[:3, 3], ray, None, 1, -1, geomid)
            if hit < 0 or depth[v, u] == 0:
                continue
            errs.append(abs(depth[v, u] - hit))  # |ray_cam.z| = 1, so hit is the optical-axis depth
            if geomid[0] == floor:
                p_cam = ray_cam * depth[v, u]
                floor_z.append((T_world_cam @ np.append(p_cam, 1.0))[2])
    errs = np.array(errs)
    assert len(errs) > 300 and len(floor_z) > 60
    assert np.median(errs) < 0.002 and np.mean(errs < 0.02) > 0.95
    assert np.median(np.abs(floor_z)) < 0.003


def test_variants_change_the_scene():
    base = make_env("PickAndPlace", render=False)
    spatial = make_env("PickAndPlace", variant="spatial", render=False)
    light = make_env("PickAndPlace", variant="light", image_size=32)
    lit = make_env("PickAndPlace", image_size=32)

    def table_top(e):
        m = e.sim.model
        g = m.geom("table_top").id
        return m.geom_pos[g][2] + m.geom_size[g][2]

    assert abs(table_top(spatial) - table_top(base) - 0.05) < 1e-9
    assert abs(table_top(base) - 0.74) < 1e-9
    # light: per seed a lamp from another direction, of another colour and intensity, with shadows;
    # the layout of a seed is the one of the original setting
    o0, _ = lit.reset(seed=0)
    m1, ranges = light.sim.model, light.task.light_variation
    main = m1.light("main_light").id
    conditions = []
    for seed in (0, 1, 2):
        o1, _ = light.reset(seed=seed)
        if seed == 0:
            np.testing.assert_allclose(light.sim.body_pose("basket"), lit.sim.body_pose("basket"))
            assert np.abs(o1["rgb"]["head"].astype(float) - o0["rgb"]["head"]).mean() > 10
        c = light.task.current_lighting
        assert ranges.elevation_deg[0] <= np.degrees(c.elevation) <= ranges.elevation_deg[1]
        assert ranges.main_diffuse[0] <= c.main_diffuse <= ranges.main_diffuse[1] and c.shadows
        np.testing.assert_allclose(m1.light_diffuse[main], c.main_diffuse * np.asarray(c.colour))
        lamp_dir = light.sim.data.light_xdir[main]
        assert m1.light_castshadow[main] and lamp_dir[2] < -0.3  # aimed down at the robot
        conditions.append((c.azimuth, c.colour[2], c.main_diffuse, tuple(lamp_dir)))
    for i in range(4):  # direction, colour temperature (blue channel), intensity all differ per seed
        assert len({round(float(np.sum(x[i])), 3) for x in conditions}) == 3
    assert m1.vis.quality.shadowsize == ranges.shadow_size and lit.sim.model.vis.quality.shadowsize == 0
    assert kelvin_to_rgb(2700)[2] < 0.4 < 0.95 < kelvin_to_rgb(6500)[2]  # incandescent vs daylight
    # spatial: the basket rests on the raised table
    spatial.reset(seed=0)
    assert abs(spatial.sim.body_pose("basket")[2, 3] - 0.79) < 0.005
    for e in (base, spatial, light, lit):
        e.close()


def test_step_rejects_bad_actions_and_requires_reset():
    e = make_env("PickAndPlace", render=False)
    with pytest.raises(RuntimeError, match="reset"):
        e.step(np.zeros(33))
    obs, _ = e.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        e.step(np.zeros(7))
    bad = obs["state"].copy()
    bad[-1] = np.inf
    with pytest.raises(ValueError, match="head"):
        e.step(bad)
    e.close()


def test_objects_are_free_bodies_never_welded():
    e = make_env("PickAndPlace", render=False)
    m = e.sim.model
    basket = m.body("basket").id
    assert m.body_jntnum[basket] == 1 and m.jnt_type[m.body_jntadr[basket]] == mujoco.mjtJoint.mjJNT_FREE
    robot_joints = {m.joint(j).name for j in range(m.njnt)} - {"basket"}
    for i in range(m.neq):
        # only joint couplings of robot fingers; no weld/connect touching any object
        assert m.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT
        assert m.joint(int(m.eq_obj1id[i])).name in robot_joints
        assert m.joint(int(m.eq_obj2id[i])).name in robot_joints
    assert m.body("basket").mocapid[0] == -1
    e.close()


def test_render_mode_rgb_array_tiles_the_cameras():
    e = make_env("PickAndPlace", image_size=32, render=False, render_mode="rgb_array")
    e.reset(seed=0)
    frame = e.render()
    assert frame.shape == (2 * 18, 2 * 32, 3) and frame.dtype == np.uint8 and frame.std() > 1.0
    e.close()
