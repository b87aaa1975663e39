"""When does PickAndPlace's goal mat first appear in a camera, relative to the expert's turn to it?

    python benchmarks/goal_visibility.py --seeds 8 [--random-goal-side] [--out FILE.json]

Projects the mat's centre and 16 points of its rim (world frame, no occlusion test: an upper bound on
visibility) into the four cameras at every control step of the expert's demonstration, and reports,
per seed, the step at which the expert starts turning its head to the mat (the moment a one-frame
policy must know which way to go), how many of the 17 points any camera sees in the 10 steps before,
and the first step with any point in view. With ``--random-goal-side`` (the task before 2026-12-18)
the mat lies to a side drawn per seed; this is the measurement that made the default side fixed.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402


def points_in_view(obs: dict, points_world: np.ndarray, T_world_base: np.ndarray) -> int:
    """How many of ``points_world`` (N, 3) project inside at least one camera image."""
    T_base_world = np.linalg.inv(T_world_base)
    seen = np.zeros(len(points_world), bool)
    for cam, (fx, fy, cx, cy) in obs["intrinsics"].items():
        T = np.linalg.inv(obs["T_base_cam"][cam]) @ T_base_world
        p = points_world @ T[:3, :3].T + T[:3, 3]
        z = np.maximum(p[:, 2], 1e-9)
        u, v = fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy
        seen |= (p[:, 2] > 0.05) & (u >= 0) & (u < 2 * cx + 1) & (v >= 0) & (v < 2 * cy + 1)
    return int(seen.sum())


def run_seed(seed: int, random_side: bool) -> dict:
    from dspv2.sim.env import make_env

    env = make_env("PickAndPlace", render=False)
    env.unwrapped.task.random_goal_side = random_side
    obs, _ = env.reset(seed=seed)
    expert = env.make_expert()
    expert.reset(obs)
    gaze_calls: list[int] = []
    look_at = expert.look_at

    def recording_look_at(point, _look_at=look_at):
        gaze_calls.append(expert._step)
        _look_at(point)

    expert.look_at = recording_look_at
    goal = env.unwrapped.task.goal_xy
    angles = np.linspace(0, 2 * math.pi, 16, endpoint=False)
    rim = np.stack([goal[0] + 0.45 * np.cos(angles), goal[1] + 0.45 * np.sin(angles), np.zeros(16)], 1)
    points = np.vstack([[goal[0], goal[1], 0.0], rim])
    T0 = env.unwrapped.sim.T_world_base()
    side = "left" if (np.linalg.inv(T0) @ np.array([goal[0], goal[1], 0.0, 1.0]))[1] > 0 else "right"
    seen, info = [], {}
    for _ in range(600):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        seen.append(points_in_view(obs, points, env.unwrapped.sim.T_world_base()))
        if terminated or truncated or expert.done:
            break
    env.close()
    turn = gaze_calls[-1]  # the last gaze target is the mat (carry_to)
    first = next((i for i, n in enumerate(seen) if n), None)
    return {
        "seed": seed,
        "side": side,
        "turn_step": turn,
        "points_seen_before_turn": seen[max(0, turn - 10) : turn],
        "first_step_in_view": first,
        "in_view_at_turn": bool(seen[turn - 1]) if turn > 0 else False,
        "success": bool(info.get("success")),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--random-goal-side", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    rows = [run_seed(s, args.random_goal_side) for s in range(args.seeds)]
    result = {
        "benchmark": "goal_visibility",
        "random_goal_side": args.random_goal_side,
        "seeds": args.seeds,
        "not_in_view_at_turn": sum(not r["in_view_at_turn"] for r in rows),
        "episodes": rows,
        "machine": machine(),
    }
    write_result(result, "goal_visibility", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
