"""``dspv2 import <source> --src DIR --out DIR [--config YAML] [key=value ...]``.

Converts a folder of recordings into episode files. Re-running is safe: episodes already
converted are skipped (``--overwrite`` redoes them), a bad recording is reported at the end
without stopping the others, and nothing already written is ever replaced or deleted.
"""

from __future__ import annotations

import argparse
import sys

from dspv2.configs import ConfigError, to_dict

SOURCES = {
    "astribot": "the DSPv2 authors' raw Astribot S1 HDF5 (images_dict / poses_dict / joints_dict)",
    "lerobot": "a LeRobotDataset folder (v3.0, or v2.1 / v2.0), mapped by a typed feature mapping",
}
EPILOGS = {
    "astribot": "Overrides are dotted config keys, e.g. task=bowling gripper.raw_open=100 "
    "cameras.head.resize=[640,360] fps=30",
    "lerobot": "Overrides are dotted config keys, e.g. 'episodes=[0,1,2]' task='pick the basket' "
    "missing_cameras=skip. Mapping reference: docs/lerobot.md",
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dspv2 import",
        description="Convert real-robot recordings into dspv2 episode files (docs/episode_format.md).",
    )
    sub = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)
    for name, help_ in SOURCES.items():
        p = sub.add_parser(
            name,
            help=help_,
            description=f"Import {help_}.",
            epilog=EPILOGS[name],
        )
        src_help = (
            "a recording file or a folder of *.hdf5 / *.h5 recordings"
            if name == "astribot"
            else "the dataset folder (holding meta/info.json)"
        )
        p.add_argument("--src", required=True, help=src_help)
        p.add_argument("--out", required=True, help="output folder for the episode files (created if needed)")
        p.add_argument(
            "--config",
            default=None,
            help="YAML import config (default: built-in Astribot S1 values)"
            if name == "astribot"
            else "YAML feature mapping (default: the --preset)",
        )
        if name == "lerobot":
            p.add_argument(
                "--preset",
                default="s1",
                choices=["s1", "r1"],
                help="built-in mapping when there is no --config: s1 = what `dspv2 export lerobot` "
                "writes, r1 = a Galaxea R1 whole-body layout (default s1)",
            )
        p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
        p.add_argument("--overwrite", action="store_true", help="re-convert episodes whose output exists")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
        p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    return parser


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    if args.workers < 1:
        print("dspv2 import: --workers must be >= 1", file=sys.stderr)
        return 2
    import yaml

    if args.source == "astribot":
        from dspv2.data.importers.astribot import import_astribot as run
        from dspv2.data.importers.astribot import load_import_config

        def load() -> object:
            return load_import_config(args.config, args.overrides)
    else:
        from dspv2.data.importers.lerobot import import_lerobot as run
        from dspv2.data.importers.lerobot import load_lerobot_import_config

        def load() -> object:
            return load_lerobot_import_config(args.config, args.overrides, preset=args.preset)

    try:
        cfg = load()
    except (ConfigError, KeyError) as err:
        print(f"dspv2 import: config error: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")
        return 0
    try:
        report = run(
            args.src,
            args.out,
            cfg,
            overwrite=args.overwrite,
            workers=args.workers,
            progress=not args.no_progress,
        )
    except (FileNotFoundError, ValueError) as err:
        print(f"dspv2 import: {err}", file=sys.stderr)
        return 2
    print(report.summary(), file=sys.stderr if report.failed else sys.stdout)
    return 0 if report.ok else 1
