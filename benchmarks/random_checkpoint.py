"""A random-init DSPv2 checkpoint of the small or paper configuration, for latency measurements.

    python benchmarks/random_checkpoint.py --config paper --out /tmp/dspv2_paper \
        --stats-from runs/quickstart/checkpoints/last/pretrained

Latency does not depend on the weights (DSPv2's head is a fixed number of passes), so a random
init of the same architecture times like a trained model; the paper config's DINOv2-base weights
cannot be downloaded here, so its backbone is a random ViT-B/14 too. ``--stats-from`` copies the
normalization statistics of a trained checkpoint of the same embodiment, so the actions stay in
the robot's range and the policy server answers them (with identity statistics a random policy
may command far-out poses, which ``dspv2 serve`` refuses).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from dspv2.constants import NORMALIZATION_NAME  # noqa: E402
from dspv2.normalization import NormalizationStats  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from inference_latency import build  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", choices=["small", "paper"], default="small")
    p.add_argument("--out", required=True, help="the pretrained folder to write")
    p.add_argument("--stats-from", help="a trained pretrained folder whose normalization.json to use")
    args = p.parse_args()
    stats = NormalizationStats.load(Path(args.stats_from) / NORMALIZATION_NAME) if args.stats_from else None
    if stats is None:
        print(
            "warning: identity statistics; the server may refuse a random policy's actions", file=sys.stderr
        )
    print(DSPv2Policy(build(args.config), stats).save_pretrained(args.out))


if __name__ == "__main__":
    main()
