"""The ``camnet`` command line: one subcommand per job, each in ``pipeline/cli/``.

Commands stay thin: they parse arguments, validate inputs up front, and call a
``run_*`` function that tests call directly. Only here is logging configured.

Every error ends as one line ``camnet COMMAND: error: ...`` and an exit code
(``pipeline.errors.EXIT_CODES``): CamnetError by its class; a filesystem error not
mapped where it happened (OSError: read-only mount, full disk, permissions) names its
path and exits 4 like InputError; an input nested too deeply to parse
(RecursionError) exits 3 like SchemaError.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from pipeline import __version__
from pipeline.errors import EXIT_CODES, CamnetError, InputError, SchemaError

__all__ = ["COMMAND_MODULES", "build_parser", "main"]

#: Subcommand modules, in the order ``camnet --help`` lists them. Each defines
#: ``add_parser(subparsers)``, which registers its parser with ``func=<callable(args)>``.
COMMAND_MODULES = (
    "pipeline.cli.demo",
    "pipeline.cli.render",
    "pipeline.cli.calibrate",
    "pipeline.cli.estimate",
    "pipeline.cli.simulate",
    "pipeline.cli.bench",
)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``camnet`` parser; with ``command`` (a known subcommand) only its module is
    imported and registered (``camnet estimate`` then skips the imports of the front
    end, the renderer and the benchmarks: ~0.4 s of a process's start)."""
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
    names = COMMAND_MODULES
    if command is not None and f"pipeline.cli.{command}" in COMMAND_MODULES:
        names = (f"pipeline.cli.{command}",)
    for name in names:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # The top-level options take no value: the first other word names the command.
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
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
    except OSError as exc:
        where = f"{os.fsdecode(exc.filename)}: " if exc.filename is not None else ""
        print(f"camnet {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_CODES[InputError]
    except RecursionError:
        print(
            f"camnet {args.command}: error: an input is nested too deeply to read "
            "(a JSON or YAML file with thousands of nested levels?)",
            file=sys.stderr,
        )
        return EXIT_CODES[SchemaError]
    except KeyboardInterrupt:
        print(
            f"camnet {args.command}: interrupted; rerun the same command to resume", file=sys.stderr
        )
        return 130
