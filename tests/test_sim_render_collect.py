"""Collector -> episode file -> renderer, on a tiny episode (small images, a few steps)."""

import json

import numpy as np
import pytest

import dspv2.sim  # noqa: F401
from dspv2.data.episode import read_episode
from dspv2.sim import collect, render
from dspv2.sim.env import make_env


def test_tile_and_annotate_shapes():
    rgb = {c: np.full((20, 30, 3), i * 40, np.uint8) for i, c in enumerate(render.VIEW_ORDER[1:])}
    tile = render.tile_frame(rgb)
    assert tile.shape == (40, 60, 3)
    assert (tile[:20, :30] == 0).all() and (tile[20:, 30:] == 120).all()  # head first, torso last
    out = render.annotate(tile, ["step 3", "pick:Y place:-"], scale=2)
    assert out.shape == (80, 120, 3) and out.dtype == np.uint8
    with pytest.raises(ValueError, match="expected"):
        render.tile_frame({"head": np.zeros((4, 4, 3), np.uint8), "torso": np.zeros((5, 4, 3), np.uint8)})


def test_collect_writes_a_valid_episode_and_render_reads_it(tmp_path):
    env = make_env("PickAndPlace", image_size=32, max_steps=6)
    episode = collect.record_episode(env, seed=1)
    env.close()
    assert episode.num_frames == 6 and not episode.success
    path = tmp_path / "episode_000001.hdf5"
    from dspv2.data.episode import write_episode

    write_episode(path, episode)
    back = read_episode(path)
    assert back.task == "PickAndPlace" and back.seed == 1 and back.source == "sim"
    assert set(back.cameras) == {"head", "left_wrist", "right_wrist", "torso"}
    head = back.cameras["head"]
    assert head.depth is not None and head.depth.dtype == np.uint16 and head.depth.max() > 0
    np.testing.assert_array_equal(back.state, episode.state)
    # frame 0: the state before the first action; the expert's first arm/torso command starts there
    # (its head command turns straight towards the basket, so the head is left out)
    np.testing.assert_allclose(back.state[0, 3:26], back.action[0, 3:26], atol=0.05)
    # the basket's ground-truth pose in the base frame, per frame (training-only targets)
    basket = back.extras["object_pose_basket"]
    assert basket.shape == (6, 7)
    env = make_env("PickAndPlace", image_size=32, max_steps=6)
    env.reset(seed=1)
    want = env.sim.to_base(env.sim.body_pose("basket"))
    mat = env.sim.to_base(env.sim.body_pose("goal_mat"))
    env.close()
    np.testing.assert_allclose(basket[0, :3], want[:3, 3], atol=1e-9)
    assert 1.2 < basket[0, 0] < 2.8, "the basket lies 1.5-2.5 m ahead of the base"
    # and the goal mat's (a static body: only the base moves under it), on the floor to the right
    np.testing.assert_allclose(back.extras["object_pose_goal_mat"][0, :3], mat[:3, 3], atol=1e-9)
    assert back.extras["object_pose_goal_mat"][0, 1] < -0.8 and abs(mat[2, 3] + 0.095) < 0.01

    out = tmp_path / "render"
    assert render.main(["--episode", str(path), "--out", str(out), "--frames", "3"]) == 0
    assert (out / "episode_000001.png").stat().st_size > 1000
    assert (out / "episode_000001.mp4").stat().st_size > 1000


def test_collect_cli_rejects_unknown_task_and_variant(tmp_path, capsys):
    with pytest.raises(SystemExit):
        collect.main(["--task", "Juggle", "--out", str(tmp_path)])
    assert "unknown task" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect.main(["--task", "PickAndPlace", "--variant", "scene", "--out", str(tmp_path)])
    assert "no variant" in capsys.readouterr().err
    # expert options are checked against the task's expert before anything is written
    for option, named in (("stop_sprad=[0.08,0.1]", "stop_sprad"), ("stop_spread=[0.5,0.1]", "stop_spread")):
        with pytest.raises(SystemExit):
            collect.main(["--task", "PickAndPlace", "--out", str(tmp_path / "x"), "--expert", option])
        err = capsys.readouterr().err
        assert "expert options" in err and named in err, err
        assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit):
        collect.main(["--task", "PickAndPlace", "--out", str(tmp_path), "--expert", "stop_spread"])
    assert "KEY=VALUE" in capsys.readouterr().err


def test_parallel_collection_is_reproducible_and_never_overwrites(tmp_path):
    """Two workers produce the same files as one; a second run skips them; nothing is replaced."""
    serial = collect.collect("PickAndPlace", 2, tmp_path / "a", image_size=24, workers=1, progress=False)
    parallel = collect.collect("PickAndPlace", 2, tmp_path / "b", image_size=24, workers=2, progress=False)
    assert serial["written"] == parallel["written"] == 2
    for name in ("episode_000000.hdf5", "episode_000001.hdf5"):
        a, b = read_episode(tmp_path / "a" / name), read_episode(tmp_path / "b" / name)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.cameras["head"].rgb, b.cameras["head"].rgb)
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "a").iterdir()}
    again = collect.collect("PickAndPlace", 3, tmp_path / "a", image_size=24, workers=1, progress=False)
    assert again["skipped"] == 2 and again["written"] == 1
    assert all((tmp_path / "a" / n).stat().st_mtime_ns == t for n, t in before.items())
    with pytest.raises(ValueError, match="image size"):  # reusing files recorded at another size
        collect.collect("PickAndPlace", 2, tmp_path / "a", image_size=32, workers=1, progress=False)


def test_expert_options_are_recorded_and_checked_on_reuse(tmp_path):
    """``expert_kwargs`` reach the expert, are stored with the episode, and a re-run with the same
    options (tuples or lists) reuses the file while other options are refused."""
    kwargs = {"stop_spread": (0.08, 0.10)}
    args = ["--task", "PickAndPlace", "--episodes", "1", "--out", str(tmp_path), "--image-size", "24"]
    assert collect.main([*args, "--expert", "stop_spread=[0.08, 0.10]"]) == 0  # the command line's way
    meta = read_episode(tmp_path / "episode_000000.hdf5").metadata
    assert json.loads(meta["expert_kwargs"]) == {"stop_spread": [0.08, 0.10]}
    again = collect.collect("PickAndPlace", 1, tmp_path, image_size=24, progress=False, expert_kwargs=kwargs)
    assert again["skipped"] == 1
    with pytest.raises(ValueError, match="expert kwargs"):
        collect.collect("PickAndPlace", 1, tmp_path, image_size=24, progress=False)


def test_recording_to_the_script_end_keeps_the_release(tmp_path):
    """By default a PickAndPlace demonstration stops when the place is scored, three frames into
    the grippers' opening; ``to_script_end`` records the opening and withdrawal to the end of the
    expert's script, is stored with the episode and checked when a folder is reused."""
    env = make_env("PickAndPlace", image_size=24)
    with pytest.raises(ValueError, match="end_on_success"):
        collect.record_episode(env, seed=3, to_script_end=True)
    short = collect.record_episode(env, seed=3, clean_labels=True)
    env.close()
    env = make_env("PickAndPlace", image_size=24, end_on_success=False)
    full = collect.record_episode(env, seed=3, clean_labels=True, to_script_end=True)
    some = collect.record_episode(env, seed=3, clean_labels=True, after_success_steps=8)
    with pytest.raises(ValueError, match="not both"):
        collect.record_episode(env, seed=3, to_script_end=True, after_success_steps=8)
    env.close()
    grip = slice(17, 18)  # left gripper in the s1 action vector (1 = open)
    assert short.success and full.success
    assert short.action[-1, grip].item() < 0.5, "the default episode ends before the grippers are open"
    n = short.num_frames
    assert full.num_frames >= n + 20
    np.testing.assert_array_equal(full.action[:n], short.action[:n])  # the same demonstration, longer
    assert (full.action[n:, grip] > 0.99).sum() >= 10, "the tail holds the open grippers"
    assert full.extras["stage_place"][n:].all()  # the place stays scored while the arms withdraw
    # after_success_steps stops that many frames past the scoring step: the opening, then the wait
    assert some.success and some.num_frames == n + 8
    np.testing.assert_array_equal(some.action, full.action[: n + 8])
    assert some.action[-1, grip].item() > 0.99 and some.extras["stage_place"][n:].all()
    # the option is stored only when on (older folders still match) and refused on a mismatch
    done = collect.collect(
        "PickAndPlace", 1, tmp_path, seed_start=3, image_size=24, progress=False, to_script_end=True
    )
    assert done["written"] == 1
    settings = json.loads(read_episode(tmp_path / "episode_000003.hdf5").metadata["collect_settings"])
    assert settings["to_script_end"] is True
    with pytest.raises(ValueError, match="to script end"):
        collect.collect("PickAndPlace", 1, tmp_path, seed_start=3, image_size=24, progress=False)
    with pytest.raises(ValueError, match="after success steps"):
        collect.collect(
            "PickAndPlace", 1, tmp_path, seed_start=3, image_size=24, progress=False, after_success_steps=8
        )
