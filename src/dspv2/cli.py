"""``dspv2 <command> [args]``: one entry point, each command implemented in its own module.

Every command module exposes ``main(argv: list[str]) -> int`` and parses its own arguments, so a
command is added by one line in :data:`COMMANDS` and imports only what it needs.
"""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": (
        "dspv2.quickstart",
        "collect demos, preprocess, train a CPU config, evaluate, print the table",
    ),
    "collect": ("dspv2.sim.collect", "record scripted-expert demonstrations in the simulator"),
    "import": (
        "dspv2.data.importers.cli",
        "convert recordings (Astribot HDF5, LeRobot datasets) to episodes",
    ),
    "export": ("dspv2.data.exporters.lerobot", "write episodes as a LeRobotDataset v3.0 folder"),
    "preprocess": ("dspv2.data.preprocess", "build the training cache (voxels, images, statistics)"),
    "train": ("dspv2.training.cli", "train a policy (CPU, one GPU, or many via torchrun/accelerate)"),
    "eval": ("dspv2.evaluation.cli", "evaluate a checkpoint in the simulator"),
    "diagnose": ("dspv2.evaluation.diagnose", "open-loop action error of a checkpoint on held-out episodes"),
    "compare": ("dspv2.evaluation.compare", "train and evaluate several methods on several tasks"),
    "report": (
        "dspv2.evaluation.report_html",
        "HTML page of an eval or compare folder (tables, chart, videos)",
    ),
    "serve": ("dspv2.serving.server", "serve a checkpoint over websocket + msgpack"),
    "bench": ("dspv2.bench", "measure on this machine: bench serve (client round trip, server, network)"),
    "render": ("dspv2.sim.render", "write an mp4 / contact sheet of an episode file"),
    "view": (
        "dspv2.viewer",
        "rerun recording (.rrd) of an episode, a cache entry, or a policy on an episode",
    ),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = ["usage: dspv2 [--debug] <command> [options]   (dspv2 <command> --help for details)", ""]
    lines += ["commands:"] + [f"  {name.ljust(width)}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Errors in configs, files and folders are reported as one line; --debug (or DSPV2_DEBUG=1)"]
    lines += ["shows the traceback instead."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("DSPV2_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from dspv2 import __version__

        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"dspv2: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        print(f"dspv2 {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        from dspv2.configs import ConfigError
        from dspv2.errors import user_message

        message = None if debug else user_message(err)
        if message is None:
            raise
        print(f"dspv2 {name}: error: {message}", file=sys.stderr)
        return 2 if isinstance(err, ConfigError) else 1


if __name__ == "__main__":
    raise SystemExit(main())
