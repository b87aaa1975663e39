"""Open loop on held-out demonstrations: does a policy's predicted grasp position follow the
demonstrated one across episodes (PickAndPlace)?

    python benchmarks/grasp_open_loop.py --checkpoint RUN/checkpoints/last/pretrained \
        --episodes DIR [--lead 2] [--out result.json]

For each episode, the frame ``lead`` steps before the left gripper's first close command is fed to
the policy, and the chunk row for the close step is compared with the demonstrated action: per arm
and axis (base frame) the spread of the true and predicted tool positions across episodes, the
slope of predicted on true (1 = the prediction follows the scene; 0 = it ignores it) and the mean
absolute error. Pair it with ``grasp_alignment.py`` (closed loop) to tell a policy that cannot see
where the basket is from one that drives where its data never went.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine  # noqa: E402


def main() -> None:
    from dspv2.data.episode import EpisodeReader, list_episodes
    from dspv2.evaluation.diagnose import _frames, target_chunk
    from dspv2.observation import ObservationProcessor
    from dspv2.policies.base import Policy

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="a pretrained policy folder")
    p.add_argument("--episodes", required=True, help="held-out episode folder")
    p.add_argument("--lead", type=int, default=2, help="steps before the close command")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    policy = Policy.from_pretrained(args.checkpoint)
    emb, spec = policy.embodiment, policy.config.observation
    sl = emb.slices()
    first = policy.config.first_executed
    horizon = policy.config.chunk_size - first
    row = min(max(args.lead - first, 0), horizon - 1)
    processor = ObservationProcessor(spec, torch.device("cpu"))
    episodes = []
    for path in list_episodes(args.episodes):
        with EpisodeReader(path) as r:
            state, action = np.asarray(r.state), np.asarray(r.action)
            close = int(np.argmax(action[:, sl["left_gripper"]][:, 0] < 0.5))
            t = close - args.lead
            if close == 0 or t < 0:
                raise ValueError(f"{path}: no gripper close at least {args.lead} steps into the episode")
            target, _ = target_chunk(action, t, horizon, emb)
            with torch.no_grad():
                feats = policy.predict_action_features(processor(_frames(r, spec, t)))[0, first:]
            pred = policy.unnormalize_actions(feats, torch.as_tensor(state[t])).double().numpy()
            episodes.append(
                {
                    "episode": path.stem,
                    "close_step": close,
                    **{
                        c: {"true": target[row, sl[c]][:3].tolist(), "pred": pred[row, sl[c]][:3].tolist()}
                        for c in ("left_arm", "right_arm")
                    },
                }
            )
    summary = {}
    for c in ("left_arm", "right_arm"):
        for axis, name in ((0, "x"), (1, "y"), (2, "z")):
            true = np.array([e[c]["true"][axis] for e in episodes])
            pred = np.array([e[c]["pred"][axis] for e in episodes])
            summary[f"{c}.{name}"] = {
                "true_std_cm": round(100 * float(true.std()), 2),
                "pred_std_cm": round(100 * float(pred.std()), 2),
                "slope": round(float(np.polyfit(true, pred, 1)[0]), 2),
                "mean_abs_error_cm": round(100 * float(np.abs(true - pred).mean()), 2),
            }
    result = {
        "benchmark": "grasp_open_loop",
        "machine": machine(),
        "checkpoint": args.checkpoint,
        "episodes_dir": args.episodes,
        "lead_steps": args.lead,
        "summary": summary,
        "episodes": episodes,
    }
    text = json.dumps(result, indent=1)
    print(json.dumps(summary, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
