"""The ``camnet`` command line: one subcommand per job, each in ``pipeline/commands/``.

Commands stay thin: they parse arguments, validate inputs up front, and call a
``run_*`` function that tests call directly. Only here is logging configured.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from pipeline import __version__
from pipeline.errors import EXIT_CODES, CamnetError

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

#: Subcommand modules, in the order ``camnet --help`` lists them. Each defines
#: ``add_parser(subparsers)``, which registers its parser with ``func=<callable(args)>``.
COMMAND_MODULES = (
    "pipeline.commands.demo",
    "pipeline.commands.render",
    "pipeline.commands.calibrate",
    "pipeline.commands.estimate",
    "pipeline.commands.simulate",
    "pipeline.commands.bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="camnet",
        description="Targetless yaw calibration of camera networks "
        "(Borra et al., two-step SO(2) estimator).",
    )
    parser.add_argument("--version", action="version", version=f"camnet {__version__}")
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more log output (default: INFO, stage summaries; -v: DEBUG, every solve)",
    )
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", title="commands (camnet COMMAND --help for each)"
    )
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose + 1, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CamnetError as exc:
        print(f"camnet {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_CODES.get(type(exc), 1)
    except KeyboardInterrupt:
        print(
            f"camnet {args.command}: interrupted; rerun the same command to resume", file=sys.stderr
        )
        return 130
