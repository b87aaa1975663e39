"""``dspv2 eval``: evaluate a checkpoint in the simulator and print the success table.

Example::

    dspv2 eval --checkpoint runs/quickstart/run --task PickAndPlace --episodes 20
    dspv2 eval --checkpoint runs/quickstart/run --task PickAndPlace --variant light --executor open_loop
    dspv2 eval --checkpoint runs/quickstart/run --task PickAndPlace --executor async --latency-ms 200
    dspv2 eval --checkpoint runs/quickstart/run --task PickAndPlace --precision bf16

``--checkpoint`` takes a run folder (its last checkpoint), a ``checkpoints/<step>`` folder or a
``pretrained`` folder. Results go to ``<run>/eval/<task>[-<variant>]`` unless ``--out`` says
otherwise; a folder holds the results of one checkpoint and one set of settings.

Executors (the robot client runs the same code): ``open_loop`` executes n_action_steps of each
chunk and waits for the next; ``ensemble`` averages every prediction of the current step;
``async`` asks for the next chunk while the current one executes and blends into it.
``--latency-ms`` simulates the inference delay in control steps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dspv2.configs import load_config
from dspv2.threads import add_threads_argument, configure_threads


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="dspv2 eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="pretrained folder, checkpoint folder, or run folder")
    p.add_argument("--task", help="PickAndPlace, Deliver, Sort, Bowling, CartPushing")
    p.add_argument("--variant", help="generalization variant (light, spatial, color, shape, scene)")
    p.add_argument("--episodes", type=int)
    p.add_argument("--seed", type=int, help="first episode seed")
    p.add_argument("--executor", "--execution", dest="execution", choices=["open_loop", "ensemble", "async"])
    p.add_argument("--latency-ms", dest="latency_ms", type=float, help="simulated inference latency")
    p.add_argument(
        "--request-at", dest="request_at", type=int, help="async: ask when this many actions remain"
    )
    p.add_argument(
        "--blend-steps", dest="blend_steps", type=int, help="async: steps to blend into a new chunk"
    )
    p.add_argument("--precision", choices=["fp32", "bf16"], help="inference precision (default fp32)")
    p.add_argument("--videos", type=int)
    p.add_argument(
        "--workers", type=int, help="episodes in this many processes (--threads is shared among them)"
    )
    p.add_argument("--out", help="output folder")
    p.add_argument("--config", help="YAML with EvalConfig fields")
    p.add_argument(
        "--diagnose", help="diagnose.png of `dspv2 diagnose` for report.html (default: one next to it)"
    )
    add_threads_argument(p)
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. env_kwargs.control_hz=10")
    args = p.parse_args(argv)  # before the heavy imports: --help stays instant
    from dspv2.evaluation.rollout import EvalConfig, evaluate

    overrides = [f"checkpoint={args.checkpoint}", *args.overrides]
    keys = ("task", "variant", "episodes", "seed", "execution", "latency_ms", "request_at", "blend_steps")
    for key in (*keys, "precision", "videos", "workers", "out"):
        if getattr(args, key) is not None:
            overrides.append(f"{key}={getattr(args, key)}")
    cfg = load_config(EvalConfig, args.config, overrides)
    configure_threads(args.threads, cfg.device)
    summary = evaluate(cfg)
    from dspv2.evaluation.report_html import write_eval_report

    report = write_eval_report(summary["out"], args.diagnose)
    print((Path(summary["out"]) / "eval.md").read_text())
    print(f"results: {summary['out']} (page: {report})")
    return 0
