"""``dspv2 bench <what>``: measurements to run on your own machine (each prints and writes JSON).

dspv2 bench serve --checkpoint runs/pick_and_place      # client round trip, server, network
"""

from __future__ import annotations

import importlib
import sys

BENCHES: dict[str, tuple[str, str]] = {
    "serve": ("dspv2.serving.bench", "latency of a served checkpoint over loopback, 1 and several clients"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        lines = ["usage: dspv2 bench <what> [options]", "", "what:"]
        lines += [f"  {name:8s}  {help_}" for name, (_, help_) in BENCHES.items()]
        known = not argv or argv[0] in ("-h", "--help")
        print("\n".join(lines), file=sys.stdout if known else sys.stderr)
        return 0 if known else 2
    return int(importlib.import_module(BENCHES[argv[0]][0]).main(argv[1:]) or 0)
