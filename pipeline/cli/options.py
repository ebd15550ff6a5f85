"""Command-line options that several commands share."""

from __future__ import annotations

import argparse

__all__ = ["add_config_options"]


def add_config_options(p: argparse.ArgumentParser, *, config_help: str, set_help: str) -> None:
    """``--config YAML`` and the repeatable ``--set SECTION.KEY=VALUE`` (into ``overrides``)."""
    p.add_argument("--config", metavar="YAML", default=None, help=config_help)
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help=set_help,
    )
