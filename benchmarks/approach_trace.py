"""The approach to the basket step by step, policy beside expert (PickAndPlace, one seed).

    python benchmarks/approach_trace.py --checkpoint CKPT --seed 100002 [--out trace.json]

Per control step until the left gripper's close command (at most 200 steps): the basket's position
in the base frame (x ahead, y left) and the commanded chassis step (dx, dy, dyaw), for the expert and
for the policy (temporal ensembling, decay 0.01). Shows where a policy's base stops and why: a
policy that never commands a zero step keeps creeping, and the creep adds up.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine  # noqa: E402
from grasp_alignment import basket_geometry, expert_actor, load_policy_env, policy_actor  # noqa: E402


def trace(env, seed: int, make_actor, steps: int) -> list[dict]:
    """Rows until the close command; ``make_actor(obs)`` gives the episode's ``obs -> action``."""
    sl = env.unwrapped.sim.controller.slices
    obs, _ = env.reset(seed=seed)
    act = make_actor(obs)
    rows = []
    for step in range(steps):
        action = act(obs)
        geom = basket_geometry(env)
        b = geom["basket_in_base"]
        rows.append(
            {
                "step": step,
                "basket_x": round(b["x"], 4),
                "basket_y": round(b["y"], 4),
                "chassis_step": [round(float(v), 5) for v in action[sl["chassis"]]],
                # where the left tool is: does the arm progress towards the rim, or stand still?
                "left_tool_in_basket": geom["left_tool_in_basket"],
                "left_arm_command_xyz": [round(float(v), 4) for v in action[sl["left_arm"]][:3]],
            }
        )
        if action[sl["left_gripper"]][0] < 0.5:
            break
        obs, *_ = env.step(action)
    return rows


def main() -> None:
    from dspv2.evaluation.rollout import EvalConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seed", type=int, default=100002)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out")
    args = p.parse_args()
    policy, processor, env = load_policy_env(args.checkpoint, args.threads)

    expert_rows = trace(env, args.seed, expert_actor(env), args.steps)
    cfg = EvalConfig(checkpoint=args.checkpoint, execution="ensemble", ensemble_decay=0.01)
    policy_rows = trace(env, args.seed, lambda obs: policy_actor(policy, processor, cfg), args.steps)
    env.close()
    stop = {
        who: {
            "close_step": rows[-1]["step"],
            "basket_at_close": [rows[-1]["basket_x"], rows[-1]["basket_y"]],
            "steps_creeping_after_x_below_0.55": int(
                sum(1 for r in rows if r["basket_x"] < 0.55 and abs(r["chassis_step"][0]) > 0.002)
            ),
        }
        for who, rows in (("expert", expert_rows), ("policy", policy_rows))
    }
    result = {
        "benchmark": "approach_trace",
        "machine": machine(),
        "checkpoint": args.checkpoint,
        "seed": args.seed,
        "summary": stop,
        "expert": expert_rows,
        "policy": policy_rows,
    }
    print(json.dumps(stop, indent=1))
    for i in range(0, max(len(expert_rows), len(policy_rows)), 4):
        cells = []
        for rows in (expert_rows, policy_rows):
            r = rows[i] if i < len(rows) else None
            cells.append(
                f"{r['basket_x']:.3f} {r['basket_y']:+.3f} {r['chassis_step'][0]:+.4f}" if r else "-"
            )
        print(i, "|", " | ".join(cells))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
