"""``dspv2 train``: train a policy from a YAML config plus dotted overrides.

Examples::

    dspv2 train --config configs/train/small_cpu.yaml dataset.cache_dir=data/cache steps=2000
    dspv2 train --config configs/train/pick_and_place.yaml --policy dp3 run_name=pnp_dp3
    dspv2 train --resume runs/small_cpu             # continue exactly where it stopped
    torchrun --nproc-per-node 4 $(which dspv2) train --config configs/train/pick_and_place.yaml
"""

from __future__ import annotations

import argparse
import logging

from dspv2.configs import ConfigError, load_config
from dspv2.threads import add_threads_argument, configure_threads


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dspv2 train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", help="YAML/JSON TrainConfig file (defaults are used for anything it omits)")
    p.add_argument(
        "--policy", help="method to train: dspv2, dspv2_diffusion, dp, dp3, wbvima (= policy.type=NAME)"
    )
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint")
    add_threads_argument(p)
    p.add_argument("overrides", nargs="*", help="dotted overrides, e.g. policy.dim_model=256 steps=500")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)  # before the heavy imports: --help stays instant
    from dspv2.training.config import TrainConfig
    from dspv2.training.trainer import load_resume_config, train

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    overrides = list(args.overrides)
    if args.policy:
        overrides.insert(0, f"policy.type={args.policy}")
    if args.resume:
        if args.config or args.policy:
            raise ConfigError("--resume takes the run's saved config; do not pass --config/--policy")
        cfg = load_resume_config(args.resume, overrides)
    else:
        cfg = load_config(TrainConfig, args.config, overrides)
    configure_threads(args.threads, cfg.device)
    run_dir = train(cfg, resume=bool(args.resume))
    print(f"run folder: {run_dir}")
    return 0
