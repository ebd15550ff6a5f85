"""``camnet demo``: render the default layout and calibrate it (README's main command).

Renders ``--layout`` (default ``configs/grid_3x3.yaml``, 9 cameras at 640 x 480) into
``OUT/dataset`` with ``camnet render``'s code, then runs ``camnet calibrate`` on it
with ``OUT`` as the output folder, and prints the table of yaws with their errors
against the rendered ground truth. Without ``--force`` an already rendered
``OUT/dataset`` is reused and the calibration resumes from ``OUT``'s store.

Deviation: ``pipeline`` never imports ``synth`` (STYLE.md, "Dependencies point one
way"), except the ``render`` and ``demo`` commands, which import it lazily inside their
handlers (through ``pipeline.cli.render.run_render``), so ``camnet`` starts
without OpenGL.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from pipeline.cli.calibrate import add_common_options, build_config, format_summary
from pipeline.errors import InputError
from pipeline.stages.workdir import WorkDir

__all__ = ["DEFAULT_LAYOUT", "add_parser", "run_demo", "run_demo_command"]

logger = logging.getLogger(__name__)

#: The default layout, relative to the repository root (``configs/`` is not packaged).
DEFAULT_LAYOUT = Path(__file__).resolve().parents[2] / "configs" / "grid_3x3.yaml"


def run_demo(out, config, *, layout=DEFAULT_LAYOUT, force: bool = False):
    """Render ``layout`` into ``out/dataset`` (unless already there) and calibrate it.

    Returns
    -------
    pipeline.stages.run.CalibrationRun
    """
    from pipeline.cli.render import run_render
    from pipeline.stages.run import run_calibrate

    out = Path(out)
    layout = Path(layout)
    if not layout.is_file():
        raise InputError(f"layout {layout} does not exist (give --layout configs/NAME.yaml)")
    dataset = out / "dataset"
    wd = WorkDir(out)
    if (
        out.is_dir()
        and any(out.iterdir())
        and not wd.is_camnet_folder()
        and not (dataset / "cameras.yaml").is_file()
        and not force
    ):
        raise InputError(
            f"--out {out} is not empty and not a camnet demo folder; choose "
            "another folder or pass --force"
        )
    if force or not (dataset / "cameras.yaml").is_file():
        logger.info("demo: rendering %s into %s", layout, dataset)
        run_render(layout, dataset, force=True)
    else:
        logger.info("demo: reusing the rendered %s (use --force to render again)", dataset)
    # OUT holds only the dataset just rendered, or an earlier demo run: resume it.
    return run_calibrate(dataset, out, config, force=force or not wd.is_camnet_folder())


def run_demo_command(args: argparse.Namespace) -> int:
    """Handler of ``camnet demo``."""
    config = build_config(args)
    t0 = time.perf_counter()
    run = run_demo(args.out, config, layout=args.layout, force=args.force)
    print(f"demo: rendered {args.layout} into {Path(args.out) / 'dataset'} and calibrated it")
    print(format_summary(run.result, Path(args.out), time.perf_counter() - t0))
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo",
        help="render the default layout and calibrate it (start here)",
        description="Render a layout (default configs/grid_3x3.yaml) into OUT/dataset and "
        "calibrate it with camnet calibrate, printing the yaws and their errors against the "
        "rendered ground truth.",
    )
    p.add_argument(
        "--out",
        default="out/demo",
        metavar="DIR",
        help="output folder (default out/demo; the images go to DIR/dataset)",
    )
    p.add_argument(
        "--layout",
        default=str(DEFAULT_LAYOUT),
        metavar="YAML",
        help="camera layout to render (default configs/grid_3x3.yaml)",
    )
    add_common_options(p)
    p.set_defaults(func=run_demo_command)
    return p
