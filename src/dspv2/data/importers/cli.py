"""``dspv2 import <source> --src DIR --out DIR [--config YAML] [key=value ...]``.

Converts a folder of recordings into episode files. Re-running is safe: episodes already
converted are skipped (``--overwrite`` redoes them), a bad recording is reported at the end
without stopping the others, and nothing already written is ever replaced or deleted.
"""

from __future__ import annotations

import argparse
import sys

from dspv2.configs import ConfigError, to_dict

SOURCES = {"astribot": "the DSPv2 authors' raw Astribot S1 HDF5 (images_dict / poses_dict / joints_dict)"}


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
            epilog="Overrides are dotted config keys, e.g. task=bowling gripper.raw_open=100 "
            "cameras.head.resize=[640,360] fps=30",
        )
        p.add_argument(
            "--src", required=True, help="a recording file or a folder of *.hdf5 / *.h5 recordings"
        )
        p.add_argument("--out", required=True, help="output folder for the episode files (created if needed)")
        p.add_argument(
            "--config", default=None, help="YAML import config (default: built-in Astribot S1 values)"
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
    if args.source == "astribot":
        import yaml

        from dspv2.data.importers.astribot import import_astribot, load_import_config

        try:
            cfg = load_import_config(args.config, args.overrides)
        except ConfigError as err:
            print(f"dspv2 import: config error: {err}", file=sys.stderr)
            return 2
        if args.print_config:
            print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")
            return 0
        try:
            report = import_astribot(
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
    raise AssertionError(args.source)  # argparse restricts the choices
