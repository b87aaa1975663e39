"""Success and seam smoothness of each executor at simulated inference latencies, as JSON + a table.

    python benchmarks/execution_latency.py --checkpoint runs/pick_and_place --task PickAndPlace \
        --episodes 20 [--executors open_loop ensemble async] [--latencies 0 200 1000] \
        [--out benchmarks/results]

For every executor and latency this runs ``dspv2 eval --executor E --latency-ms L`` (the same
executor code the robot client runs; the simulator holds the robot, or keeps executing, while a
chunk is "computed") on the same seeds and reports the success rate (95 % Wilson interval), the
largest action jump at chunk seams per component (cm, degrees; the chassis step in cm / degrees
per control step; grippers in opening units), the largest jump inside chunks for comparison,
and the steps spent holding. Campaigns resume: a rerun only runs what is missing.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write_result  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")

from dspv2.evaluation.metrics import success_rate  # noqa: E402
from dspv2.evaluation.rollout import EvalConfig, default_output_dir, evaluate, resolve_checkpoint  # noqa: E402

GROUPS = {  # table columns: the largest jump over these components
    "arms": ("left_arm", "right_arm"),
    "torso+head": ("torso", "head"),
    "chassis": ("chassis",),
    "grippers": ("left_gripper", "right_gripper"),
}


def largest(jumps: dict[str, dict[str, float]], names: tuple[str, ...], unit: str) -> float | None:
    values = [jumps[n][unit] for n in names if n in jumps and unit in jumps[n]]
    return max(values) if values else None


def run(args: argparse.Namespace) -> dict:
    ckpt = resolve_checkpoint(args.checkpoint)
    work = Path(args.work) if args.work else default_output_dir(ckpt) / "execution_latency"
    rows = []
    for executor in args.executors:
        for latency in args.latencies:
            cfg = EvalConfig(
                checkpoint=str(ckpt),
                task=args.task,
                variant=args.variant,
                episodes=args.episodes,
                seed=args.seed,
                max_steps=args.max_steps,
                execution=executor,
                latency_ms=float(latency),
                request_at=args.request_at,
                blend_steps=args.blend_steps,
                videos=args.videos,
                out=str(work / f"{args.task}_{executor}_{latency:g}ms"),
                progress=not args.quiet,
            )
            summary = evaluate(cfg)
            episodes = summary["episodes"]
            rate = success_rate([e["success"] for e in episodes])
            rows.append(
                {
                    "executor": executor,
                    "latency_ms": latency,
                    "success": rate.to_dict(),
                    "stages": summary["stages"],
                    "steps_mean": sum(e["steps"] for e in episodes) / len(episodes),
                    "hold_steps_mean": sum(e["hold_steps"] for e in episodes) / len(episodes),
                    "requests_mean": sum(e["requests"] for e in episodes) / len(episodes),
                    "inference_ms_mean": summary["episodes"][0]["inference_ms_mean"],
                    "largest_jump": summary["jumps"],
                    "eval": summary["out"],
                }
            )
    return {
        "benchmark": "execution_latency",
        "machine": machine(),
        "checkpoint": str(ckpt),
        "task": args.task,
        "variant": args.variant,
        "episodes": args.episodes,
        "first_seed": args.seed,
        "request_at": args.request_at,
        "blend_steps": args.blend_steps,
        "rows": rows,
    }


def table(result: dict) -> str:
    head = "| executor | latency (ms) | success (%) | hold steps |"
    head += (
        "".join(f" {g} seam (cm / deg) |" for g in GROUPS if g != "grippers") + " arms within (cm / deg) |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in result["rows"]:
        seam, within = r["largest_jump"].get("seam", {}), r["largest_jump"].get("within", {})
        cells = [
            r["executor"],
            f"{r['latency_ms']:g}",
            success_percent(r["success"]),
            f"{r['hold_steps_mean']:.1f}",
        ]
        for group, names in GROUPS.items():
            if group != "grippers":
                cells.append(pair(largest(seam, names, "cm"), largest(seam, names, "deg")))
        cells.append(pair(largest(within, GROUPS["arms"], "cm"), largest(within, GROUPS["arms"], "deg")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def success_percent(s: dict) -> str:
    lo, hi = s["ci95"]
    return f"{100 * s['rate']:.0f} [{100 * lo:.0f}-{100 * hi:.0f}]"


def pair(cm: float | None, deg: float | None) -> str:
    return "-" if cm is None else f"{cm:.1f} / {deg:.1f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="PickAndPlace")
    p.add_argument("--variant")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=100_000)
    p.add_argument("--max-steps", type=int)
    p.add_argument("--executors", nargs="+", default=["open_loop", "ensemble", "async"])
    p.add_argument("--latencies", type=float, nargs="+", default=[0, 200, 1000])
    p.add_argument("--request-at", type=int, help="async: ask when this many actions remain (default: auto)")
    p.add_argument("--blend-steps", type=int, default=3)
    p.add_argument("--videos", type=int, default=0)
    p.add_argument("--work", help="evaluation folders (default: <run>/eval/execution_latency)")
    p.add_argument("--out", help="JSON file or folder (execution_latency_<date>.json)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args()
    result = run(args)
    result["table"] = table(result)
    write_result(result, "execution_latency", args.out)
    print("\n" + result["table"], file=sys.stderr)


if __name__ == "__main__":
    main()
