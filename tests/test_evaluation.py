"""Success statistics, reports, and real rollout campaigns in the simulator (every executor)."""

from __future__ import annotations

import json
import math

import pytest

from dspv2.evaluation.compare import comparison_markdown
from dspv2.evaluation.metrics import success_rate, wilson_interval
from dspv2.evaluation.report import markdown_table, stage_rates
from dspv2.evaluation.rollout import EvalConfig, evaluate

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (5, 10, 0.2366, 0.7634), (18, 20, 0.6990, 0.9721)],
)
def test_wilson_interval_known_values(k, n, lo, hi):
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(lo, abs=1e-4) and high == pytest.approx(hi, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_stage_rates_and_tables():
    rates = stage_rates(
        [{"pick": True, "place": False}, {"pick": True, "place": True}, {"pick": False, "place": False}]
    )
    assert (rates["pick"].successes, rates["place"].successes, rates["pick"].trials) == (2, 1, 3)
    md = markdown_table({"dspv2": rates})
    assert "| dspv2 | 67 [21-94] | 33 [6-79] |" in md
    assert success_rate([]).percent() == "n/a"
    stage = {"rate": 0.5, "trials": 4, "successes": 2, "ci95": [0.15, 0.85]}
    results = {
        "tasks": {
            "PickAndPlace": {
                "dspv2": {
                    "evals": {
                        "original": {
                            "stages": {"pick": {**stage, "successes": 3, "rate": 0.75, "ci95": [0.3, 0.95]}}
                        },
                        "light": {"stages": {"pick": stage}},
                    }
                }
            }
        }
    }
    md = comparison_markdown(results)
    assert "| dspv2 | 75 [30-95] |" in md and "| dspv2 | 75 → 50 |" in md


def test_evaluate_one_episode_writes_reports_and_resumes(tmp_path):
    from tests_helpers import tiny_dspv2_policy

    policy = tiny_dspv2_policy(image=28)
    policy.save_pretrained(tmp_path / "ckpt")
    cfg = EvalConfig(
        checkpoint=str(tmp_path / "ckpt"),
        episodes=1,
        max_steps=12,
        videos=1,
        out=str(tmp_path / "eval"),
        progress=False,
    )
    summary = evaluate(cfg)
    ep = summary["episodes"][0]
    assert ep["steps"] == 12 and set(ep["stages"]) == {"pick", "place"} and ep["inference_ms_mean"] > 0
    want = {"goal_distance_m", "goal_forward_m", "goal_left_m", "tilt_deg", "lowest_point_m"}
    assert set(ep["outcome"]) == want
    o = ep["outcome"]
    assert abs(math.hypot(o["goal_forward_m"], o["goal_left_m"]) - o["goal_distance_m"]) < 2e-3
    assert ep["outcome"]["tilt_deg"] < 5 and ep["outcome"]["lowest_point_m"] > 0.7  # still on the table
    for name in ("eval.json", "eval.md", "success.png", "videos/episode_100000.mp4"):
        assert (tmp_path / "eval" / name).is_file(), name
    again = evaluate(cfg)  # resumes: the finished episode is not re-run
    assert again["episodes"][0]["wall_s"] == ep["wall_s"]
    ensemble = evaluate(
        EvalConfig(**{**cfg.__dict__, "execution": "ensemble", "videos": 0, "out": str(tmp_path / "ens")})
    )
    assert ensemble["episodes"][0]["steps"] == 12 and ensemble["episodes"][0]["requests"] == 12
    # the task's own episode limit (the environment truncates) is a time-out too, not a blank reason
    own = evaluate(
        EvalConfig(
            **{
                **cfg.__dict__,
                "max_steps": None,
                "videos": 0,
                "env_kwargs": {"max_steps": 5},
                "out": str(tmp_path / "own"),
            }
        )
    )
    assert own["episodes"][0]["steps"] == 5 and own["episodes"][0]["failure"] == "time limit"
    assert ep["failure"] == "time limit"
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["checkpoint"].endswith("ckpt")


def test_evaluation_workers_give_the_same_episodes(tmp_path):
    """Episodes shared out to worker processes: each depends only on its seed, so the records equal
    the single-process campaign's; a campaign resumes across worker counts (workers is no result)."""
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    base = dict(checkpoint=str(tmp_path / "ckpt"), max_steps=8, videos=1, progress=False)
    one = evaluate(EvalConfig(**base, episodes=3, out=str(tmp_path / "one")))
    two = evaluate(EvalConfig(**base, episodes=2, workers=2, out=str(tmp_path / "two")))
    more = evaluate(EvalConfig(**base, episodes=3, workers=1, out=str(tmp_path / "two")))  # resumes

    def outcome(r):
        return {k: v for k, v in r.items() if k not in ("wall_s", "inference_ms_mean")}

    assert [outcome(r) for r in more["episodes"]] == [outcome(r) for r in one["episodes"]]
    assert more["episodes"][:2] == two["episodes"]  # the two workers' episodes were kept, not re-run
    assert (tmp_path / "two" / "videos" / "episode_100000.mp4").is_file()  # written by a worker
    with pytest.raises(ValueError, match="workers"):
        EvalConfig(workers=0)


def test_bar_chart_all_or_nothing(tmp_path):
    from dspv2.evaluation.report import bar_chart

    rates = stage_rates([{"pick": True, "place": False}] * 3)
    assert bar_chart({"m": rates}, tmp_path / "c.png").stat().st_size > 1000


def test_ensemble_with_observation_history_runs_past_one_chunk(tmp_path):
    """To = 2 policies: the ensembled chunk rows start at the current step (regression: IndexError)."""
    from tests_helpers import tiny_dp3_policy

    tiny_dp3_policy().save_pretrained(tmp_path / "dp3")
    cfg = EvalConfig(
        checkpoint=str(tmp_path / "dp3"), episodes=1, max_steps=20, videos=0, execution="ensemble",
        out=str(tmp_path / "e"), progress=False, env_kwargs={"image_size": 32},
    )  # fmt: skip
    summary = evaluate(cfg)
    assert summary["episodes"][0]["steps"] == 20
    # a setting that changes outcomes is refused in the same folder (results are never mixed or
    # overwritten); another folder starts afresh
    from dspv2.configs import ConfigError

    with pytest.raises(ConfigError, match="other settings"):
        evaluate(EvalConfig(**{**cfg.__dict__, "n_action_steps": 2, "execution": "open_loop"}))
    again = evaluate(
        EvalConfig(
            **{**cfg.__dict__, "n_action_steps": 2, "execution": "open_loop", "out": str(tmp_path / "o")}
        )
    )
    assert again["config"]["execution"] == "open_loop" and len(again["episodes"]) == 1


def test_simulator_render_width_for_any_policy_input_size():
    """Evaluation renders 16:9 frames: the training frames' size, else the smallest covering the input;
    frames of the old square cameras cannot be reproduced and are refused with the reason."""
    from dspv2.evaluation.rollout import sim_render_width
    from dspv2.observation import ObservationSpec

    assert sim_render_width(ObservationSpec(image_size=(84, 84), render_size=(72, 128))) == 128
    assert sim_render_width(ObservationSpec(image_size=(84, 84))) == 150  # 150 x 84
    assert sim_render_width(ObservationSpec(image_size=(180, 320))) == 320
    with pytest.raises(ValueError, match="old square cameras"):
        sim_render_width(ObservationSpec(image_size=(84, 84), render_size=(96, 96)))


def test_eval_executors_with_simulated_latency(tmp_path):
    """``dspv2 eval --executor X --latency-ms N``: the robot holds while a synchronous chunk is
    computed, the async executor keeps moving; seams and holds are recorded per episode."""
    from dspv2.evaluation.cli import main
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")  # chunk 8, executes 8; 10 Hz sim
    args = ["--checkpoint", str(tmp_path / "ckpt"), "--episodes", "1", "--videos", "0", "max_steps=20"]
    args += ["progress=false"]
    assert main([*args, "--executor", "open_loop", "--latency-ms", "200", "--out", str(tmp_path / "ol")]) == 0
    ol = json.loads((tmp_path / "ol" / "eval.json").read_text())
    ep = ol["episodes"][0]
    # ask at 0, hold 0-1, rows at 2-9, ask at 10, hold 10-11, rows at 12-19
    assert (ep["steps"], ep["requests"], ep["hold_steps"]) == (20, 2, 4)
    assert ol["config"]["execution"] == "open_loop" and ol["config"]["latency_ms"] == 200
    assert set(ep["jumps"]["seam"]) == {"chassis", "torso", "left_arm", "left_gripper", "right_arm",
                                        "right_gripper", "head"}  # fmt: skip
    assert (
        set(ep["jumps"]["seam"]["left_arm"]) == {"cm", "deg"} and ol["jumps"]["seam"]["left_arm"]["cm"] >= 0
    )
    out = str(tmp_path / "as")
    assert main([*args, "--executor", "async", "--latency-ms", "200", "--request-at", "4", "--out", out]) == 0
    ep = json.loads((tmp_path / "as" / "eval.json").read_text())["episodes"][0]
    assert ep["hold_steps"] == 2 and ep["requests"] == 5  # asks at 0, 4, 8, 12, 16; waits only at 0
