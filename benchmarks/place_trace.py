"""The place stage step by step, policy beside expert (PickAndPlace, one seed).

    python benchmarks/place_trace.py --checkpoint CKPT --seed 100003 [--out trace.json]

From the pick until the episode ends: the basket's distance to the mat centre and its lowest
point, whether the robot touches it, the commanded and measured gripper openings and the chassis
step; for the expert and for the policy (temporal ensembling, decay 0.01). Shows why a policy that
carries the basket to the mat does not score the place: where it sets the basket down, whether its
grippers open, and whether it drags the basket out of the goal afterwards (the failure
"put down (or dragged) on the floor outside the goal area" is scored at the first floor contact
outside the 0.3 m radius).

Each row also holds where the mat centre lies from the basket in the robot's frame
(``goal_forward_m`` < 0: driven past it), the head cloud's points on the mat (inside the policy's
crop box: what the policy can see of it) and, for the policy, the chassis step of the newest chunk
beside the executed (ensembled) one: whether an overshoot is the ensembling's lag or the policy's
own prediction.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine  # noqa: E402
from dspv2.pointcloud import PointCloudConfig, crop_mask, depth_to_base_points  # noqa: E402
from dspv2.sim.tasks.pick_and_place import MAT_RADIUS  # noqa: E402
from grasp_alignment import expert_actor, load_policy_env, policy_actor  # noqa: E402


def mat_points(obs: dict, goal_xy: np.ndarray, T_world_base: np.ndarray, crop: PointCloudConfig) -> int:
    """Head-camera points inside the policy's crop box that lie on the goal mat (world frame)."""
    pts = depth_to_base_points(
        obs["depth"]["head"], obs["intrinsics"]["head"], obs["T_base_cam"]["head"], crop.max_depth, 1.0
    )
    pts = pts[crop_mask(pts, crop.crop_low, crop.crop_high)] @ T_world_base[:3, :3].T + T_world_base[:3, 3]
    on = (np.hypot(pts[:, 0] - goal_xy[0], pts[:, 1] - goal_xy[1]) < MAT_RADIUS) & (pts[:, 2] < 0.02)
    return int(on.sum())


def trace(env, seed: int, make_actor) -> dict:
    """Rows from the first picked step to the end; ``make_actor(obs)`` gives ``obs -> action`` (an
    actor with a ``newest`` attribute also reports the newest chunk's first action)."""
    u = env.unwrapped
    sl = u.sim.controller.slices
    crop = PointCloudConfig()
    obs, _ = env.reset(seed=seed)
    act = make_actor(obs)
    rows, picked, end = [], False, {"reason": "time limit"}
    for step in range(u.max_steps):
        action = act(obs)
        seen = mat_points(obs, u.task.goal_xy, u.sim.T_world_base(), crop)
        newest = getattr(act, "newest", None)
        obs, _, terminated, truncated, info = env.step(action)
        picked = picked or bool(info["stages"]["pick"])
        if picked:
            sim, task = u.sim, u.task
            T = task.privileged(sim)["basket"]
            pairs = sim.contact_pairs()
            rows.append(
                {
                    "step": step,
                    "goal_distance_m": round(float(np.linalg.norm(T[:2, 3] - task.goal_xy)), 4),
                    "lowest_point_m": round(float(task._lowest_point(T)), 4),
                    "touched_by_robot": bool(sim.touching(pairs, task.basket_geoms, task.robot_geoms)),
                    "on_floor": bool(sim.touching(pairs, task.basket_geoms, task.floor_geoms)),
                    "gripper_command": [
                        round(float(action[sl[g]][0]), 3) for g in ("left_gripper", "right_gripper")
                    ],
                    "gripper_measured": [
                        round(float(obs["state"][sl[g]][0]), 3) for g in ("left_gripper", "right_gripper")
                    ],
                    "chassis_step": [round(float(v), 4) for v in action[sl["chassis"]]],
                    "stages": dict(info["stages"]),
                    **{k: v for k, v in task.outcome(sim).items() if k in ("goal_forward_m", "goal_left_m")},
                    "mat_points_seen": seen,
                }
            )
            if newest is not None and newest.get("chunk") is not None:
                rows[-1]["newest_chunk_chassis_step"] = [
                    round(float(v), 4) for v in newest["chunk"][0][sl["chassis"]]
                ]
        if terminated or truncated:
            reason = info.get("failure") or ("success" if info["success"] else "time limit")
            end = {"reason": reason, "step": step}
            break
    return {"end": end, "rows": rows}


def summary(result: dict) -> dict:
    rows = result["rows"]
    if not rows:
        return {"picked": False, **result["end"]}
    floor = [r for r in rows if r["on_floor"]]
    first_floor = floor[0] if floor else None
    opened = [r for r in rows if min(r["gripper_command"]) > 0.5]
    return {
        "picked": True,
        **result["end"],
        "first_floor_contact": None
        if first_floor is None
        else {k: first_floor[k] for k in ("step", "goal_distance_m", "touched_by_robot", "gripper_command")},
        "first_open_command_step": opened[0]["step"] if opened else None,
        "largest_open_command": max(max(r["gripper_command"]) for r in rows),
        "final": {
            k: rows[-1][k] for k in ("step", "goal_distance_m", "touched_by_robot", "gripper_measured")
        },
    }


def main() -> None:
    from dspv2.evaluation.rollout import EvalConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seed", type=int, nargs="+", default=[100003])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out")
    args = p.parse_args()
    policy, processor, env = load_policy_env(args.checkpoint, args.threads)

    cfg = EvalConfig(checkpoint=args.checkpoint, execution="ensemble", ensemble_decay=0.01)
    seeds = {}
    for seed in args.seed:
        expert = trace(env, seed, expert_actor(env))
        pol = trace(env, seed, lambda obs: policy_actor(policy, processor, cfg))
        seeds[str(seed)] = {
            "summary": {"expert": summary(expert), "policy": summary(pol)},
            "expert": expert,
            "policy": pol,
        }
        print(seed, json.dumps(seeds[str(seed)]["summary"], indent=1))
    env.close()
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        result = {
            "benchmark": "place_trace",
            "machine": machine(),
            "checkpoint": args.checkpoint,
            "seeds": seeds,
        }
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
