"""Where the basket is when the gripper close is commanded: a policy's closed-loop grasp geometry
beside the expert's (PickAndPlace).

    python benchmarks/grasp_alignment.py --checkpoint RUN/checkpoints/last/pretrained \
        --seeds 100000 100001 100002 [--out benchmarks/results/grasp_alignment.json]

Each episode runs the policy with the evaluation's executor (temporal ensembling by default) until
its left gripper command first drops below 0.5 (the close), and records the basket's pose in the
base frame (x ahead, y left, yaw) and each tool point's position in the basket frame; the expert is
run on the same seeds without rendering. The expert closes with the basket 0.50-0.55 m ahead,
within a few mm of the base's centre line and aligned in yaw, its tools at y = +-0.215 m in the
basket frame (on the end walls). A policy whose base stops off that stance and whose hands still go
to the same place relative to the base closes beside the rim: the tools' lateral error in the basket
frame then equals the base's lateral stop error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402


def basket_geometry(env) -> dict:
    from dspv2 import geometry

    u = env.unwrapped
    B = geometry.invert_transform(u.sim.T_world_base()) @ u.task.privileged(u.sim)["basket"]
    ctrl = u.sim.controller
    state = ctrl.read_state()
    out = {
        "basket_in_base": {"x": B[0, 3], "y": B[1, 3], "yaw_deg": math.degrees(math.atan2(B[1, 0], B[0, 0]))}
    }
    for side in ("left", "right"):
        P = geometry.invert_transform(B) @ geometry.pose_to_matrix(state[ctrl.slices[f"{side}_arm"]])
        out[f"{side}_tool_in_basket"] = {"x": P[0, 3], "y": P[1, 3], "z": P[2, 3]}
    return json.loads(json.dumps(out, default=float), parse_float=lambda v: round(float(v), 4))


def run_expert(seed: int) -> dict | None:
    import gymnasium as gym

    env = gym.make("dspv2/PickAndPlace-v0", image_size=128, render=False)
    obs, _ = env.reset(seed=seed)
    expert = env.unwrapped.make_expert()
    expert.reset(obs)
    grip = env.unwrapped.sim.controller.slices["left_gripper"]
    for step in range(env.unwrapped.max_steps):
        action = expert.act(obs)
        if action[grip][0] < 0.5:
            return {"seed": seed, "step": step, **basket_geometry(env)}
        obs, *_ = env.step(action)
    return None


def policy_actor(policy, processor, cfg):
    """``obs -> action`` for one episode: the evaluation's executor around ``policy`` (no latency)."""
    from dspv2.evaluation.rollout import make_scheduler
    from dspv2.execution import SimulatedLatency

    policy.reset()
    driver = SimulatedLatency(make_scheduler(policy, cfg), 0)
    first = policy.config.first_executed

    def act(obs):
        def infer():
            act.newest["chunk"] = policy.predict_action_chunk(processor(obs))[0, first:].float().cpu().numpy()
            return act.newest["chunk"]

        return driver.step(infer, state=obs["state"])

    act.newest = {"chunk": None}  # the latest predicted chunk, for traces
    return act


def load_policy_env(checkpoint: str, threads: int):
    """(policy, observation processor, rendering PickAndPlace env) for a checkpoint, on the CPU."""
    import gymnasium as gym

    import dspv2.sim  # noqa: F401
    from dspv2.evaluation.rollout import sim_render_width
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    torch.set_num_threads(threads)
    policy = Policy.from_pretrained(checkpoint, device=torch.device("cpu"))
    policy.eval()
    processor = ObservationProcessor(policy.config.observation, torch.device("cpu"))
    env = gym.make("dspv2/PickAndPlace-v0", image_size=sim_render_width(policy.config.observation))
    return policy, processor, env


def expert_actor(env):
    """``make_actor`` for the task's scripted expert: ``obs -> action`` for one episode."""

    def make(obs):
        expert = env.unwrapped.make_expert()
        expert.reset(obs)
        return expert.act

    return make


def run_policy(seed: int, policy, processor, cfg) -> dict:
    import gymnasium as gym

    from dspv2.evaluation.rollout import sim_render_width

    env = gym.make("dspv2/PickAndPlace-v0", image_size=sim_render_width(policy.config.observation))
    obs, _ = env.reset(seed=seed)
    start = basket_geometry(env)["basket_in_base"]  # where the basket lay at the start
    act = policy_actor(policy, processor, cfg)
    grip = env.unwrapped.sim.controller.slices["left_gripper"]
    for step in range(env.unwrapped.max_steps):
        action = act(obs)
        if action[grip][0] < 0.5:
            out = {"seed": seed, "step": step, "basket_at_start": start, **basket_geometry(env)}
            if getattr(policy.model, "object_head", None) is not None:  # what its tokens say
                x, y, _, yaw = policy.predict_object_poses(processor(obs))[0, 0].tolist()
                out["policy_estimate"] = {
                    "x": round(x, 4),
                    "y": round(y, 4),
                    "yaw_deg": round(math.degrees(yaw), 2),
                }
            return out
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return {"seed": seed, "step": step, "ended": str(info.get("failure") or "time limit")}
    return {"seed": seed, "step": None, "ended": "never closed"}


def summary(records: list[dict]) -> dict:
    closed = [r for r in records if r and "basket_in_base" in r]
    if not closed:
        return {"closed": 0}
    lat = np.array([r["basket_in_base"]["y"] for r in closed])
    yaw = np.array([r["basket_in_base"]["yaw_deg"] for r in closed])
    tool = np.array(
        [abs(abs(r[f"{s}_tool_in_basket"]["y"]) - 0.215) for r in closed for s in ("left", "right")]
    )
    return {
        "closed": len(closed),
        "basket_lateral_cm_median_abs": round(float(np.median(np.abs(lat))) * 100, 2),
        "basket_yaw_deg_median_abs": round(float(np.median(np.abs(yaw))), 2),
        "tool_off_end_wall_cm_median": round(float(np.median(tool)) * 100, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a pretrained policy folder")
    p.add_argument("--seeds", type=int, nargs="+", default=[100000, 100001, 100002, 100003, 100004])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    import dspv2.sim  # noqa: F401
    from dspv2.evaluation.rollout import EvalConfig
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    policy = Policy.from_pretrained(args.checkpoint, device=torch.device("cpu"))
    processor = ObservationProcessor(policy.config.observation, torch.device("cpu"))
    cfg = EvalConfig(checkpoint=args.checkpoint, task="PickAndPlace")
    expert = [run_expert(s) for s in args.seeds]
    runs = [run_policy(s, policy, processor, cfg) for s in args.seeds]
    result = {
        "benchmark": "grasp_alignment",
        "machine": machine(),
        "checkpoint": args.checkpoint,
        "execution": cfg.execution,
        "ensemble_decay": cfg.ensemble_decay,
        "expert": {"summary": summary(expert), "episodes": expert},
        "policy": {"summary": summary(runs), "episodes": runs},
    }
    write_result(result, "grasp_alignment", args.out and str(args.out))


if __name__ == "__main__":
    main()
