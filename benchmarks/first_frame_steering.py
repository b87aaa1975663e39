"""Does a PickAndPlace policy steer towards the basket it perceives? First frames of unseen scenes.

    python benchmarks/first_frame_steering.py --checkpoint RUN/checkpoints/last/pretrained \
        [--seeds 100000 ... | --count 20] [--steps 12] [--out result.json]

For each seed, on the first observation of the episode: the basket's true position in the base
frame, the auxiliary head's estimate of it (checkpoints trained with ``object_aux``), and the
chassis motion (lateral m, yaw rad, summed) that the first ``--steps`` rows of the predicted chunk
command, beside the expert's over its first ``--steps`` steps (it turns towards the basket early in
the approach). The summary regresses the policy's motion on the expert's, per component: slope 1
copies the expert; a policy that perceives the basket (estimate close to the truth) but barely
steers has a small slope, i.e. the scene reaches the condition tokens and not the chassis rows.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402
from grasp_alignment import basket_geometry  # noqa: E402


def expert_motion(seed: int, steps: int) -> np.ndarray:
    """The expert's summed chassis command (dx, dy, dyaw) over its first ``steps`` steps."""
    import gymnasium as gym

    env = gym.make("dspv2/PickAndPlace-v0", image_size=128, render=False)
    obs, _ = env.reset(seed=seed)
    expert = env.unwrapped.make_expert()
    expert.reset(obs)
    sl = env.unwrapped.sim.controller.slices["chassis"]
    total = np.zeros(3)
    for _ in range(steps):
        action = expert.act(obs)
        total += action[sl]
        obs, *_ = env.step(action)
    return total


def fit(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Least-squares line y = slope * x + intercept (intercept in y's unit) and the correlation."""
    slope, intercept = np.polyfit(x, y, 1)
    return {"slope": round(float(slope), 3), "intercept": round(float(intercept), 4),
            "correlation": round(float(np.corrcoef(x, y)[0, 1]), 3)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a pretrained policy folder")
    p.add_argument("--seeds", type=int, nargs="+")
    p.add_argument("--count", type=int, default=20, help="seeds 100000 .. 100000 + count - 1")
    p.add_argument("--steps", type=int, default=12, help="chunk rows (and expert steps) summed")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    import gymnasium as gym

    import dspv2.sim  # noqa: F401
    from dspv2.evaluation.rollout import sim_render_width
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    policy = Policy.from_pretrained(args.checkpoint, device=torch.device("cpu"))
    if args.steps > policy.config.chunk_size:
        raise SystemExit(f"--steps {args.steps} exceeds the chunk size {policy.config.chunk_size}")
    processor = ObservationProcessor(policy.config.observation, torch.device("cpu"))
    env = gym.make("dspv2/PickAndPlace-v0", image_size=sim_render_width(policy.config.observation))
    sl = env.unwrapped.sim.controller.slices["chassis"]
    has_head = getattr(policy.model, "object_head", None) is not None
    rows = []
    for seed in args.seeds or range(100_000, 100_000 + args.count):
        obs, _ = env.reset(seed=seed)
        true = basket_geometry(env)["basket_in_base"]
        batch = processor(obs)
        chunk = policy.predict_action_chunk(batch)[0].numpy()
        mine, theirs = chunk[: args.steps, sl].sum(0), expert_motion(seed, args.steps)
        row = {
            "seed": seed,
            "basket_x": true["x"],
            "basket_y": true["y"],
            "basket_yaw_rad": round(math.radians(true["yaw_deg"]), 4),
            "policy_lateral_m": round(float(mine[1]), 4),
            "expert_lateral_m": round(float(theirs[1]), 4),
            "policy_yaw_rad": round(float(mine[2]), 4),
            "expert_yaw_rad": round(float(theirs[2]), 4),
        }
        if has_head:
            x, y, _, yaw = policy.predict_object_poses(batch)[0, 0].tolist()
            row["estimate_x"], row["estimate_y"] = round(x, 4), round(y, 4)
            row["estimate_yaw_rad"] = round(yaw, 4)
        rows.append(row)
    col = lambda k: np.array([r[k] for r in rows])  # noqa: E731
    summary = {
        "policy_vs_expert_lateral": fit(col("expert_lateral_m"), col("policy_lateral_m")),
        "policy_vs_expert_yaw": fit(col("expert_yaw_rad"), col("policy_yaw_rad")),
        "expert_yaw_vs_basket_yaw": fit(col("basket_yaw_rad"), col("expert_yaw_rad")),
        "policy_yaw_vs_basket_yaw": fit(col("basket_yaw_rad"), col("policy_yaw_rad")),
    }
    if has_head:
        est = np.array([[r["estimate_x"], r["estimate_y"]] for r in rows])
        truth = np.array([[r["basket_x"], r["basket_y"]] for r in rows])
        summary["estimate_abs_error_m"] = [round(float(v), 4) for v in np.abs(est - truth).mean(0)]
        summary["estimate_y_vs_basket_y"] = fit(col("basket_y"), est[:, 1])
        summary["estimate_yaw_vs_basket_yaw"] = fit(col("basket_yaw_rad"), col("estimate_yaw_rad"))
    result = {
        "benchmark": "first_frame_steering",
        "machine": machine(),
        "checkpoint": args.checkpoint,
        "steps": args.steps,
        "summary": summary,
        "episodes": rows,
    }
    write_result(result, "first_frame_steering", args.out)


if __name__ == "__main__":
    main()
