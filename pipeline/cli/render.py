"""``camnet render LAYOUT.yaml --out DIR``: a synthetic dataset with exact ground truth.

Writes ``DIR/images/<id>.png``, ``DIR/cameras.yaml`` (what a user with real cameras
knows: intrinsics and gravity, no yaw), ``DIR/ground_truth.yaml`` (true poses and the
overlapping pairs) and ``DIR/layout.yaml`` (the effective layout: every default and the
seed filled in, so ``camnet render DIR/layout.yaml`` renders the same images again).
A non-empty ``DIR`` is refused unless ``--force``. ``--set key.path=value`` overrides
layout keys, e.g. ``--set render.noise_sigma_grey=2 --set image.width=1280``.

Deviation: ``pipeline`` never imports ``synth`` (STYLE.md, "Dependencies point one
way"), except here, and only lazily inside the handler, so that ``camnet`` starts
without OpenGL and ``pipeline`` stays usable without the renderer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_parser", "run_render", "run_render_command"]


def run_render(layout_path, out_dir, *, seed=None, force=False, overrides=(), progress=None):
    """Render ``layout_path`` into ``out_dir``; returns ``synth.dataset.DatasetResult``.

    Raises
    ------
    ConfigError, SchemaError, DegenerateInputError
        A bad layout or override (the message names the file and key or camera).
    InputError
        ``out_dir`` is not empty and ``force`` is false.
    """
    import synth  # noqa: F401  (selects the GL platform before OpenGL is imported)
    from synth.dataset import render_dataset
    from synth.layout import load_layout

    layout = load_layout(layout_path, overrides, seed=seed)
    return render_dataset(layout, Path(out_dir), force=force, progress=progress)


def run_render_command(args: argparse.Namespace) -> int:
    """Handler of ``camnet render``: render, then print a short summary."""
    result = run_render(
        args.layout,
        args.out,
        seed=args.seed,
        force=args.force,
        overrides=args.overrides,
        progress=None if not args.no_progress else False,
    )
    r = result.report
    fps = f"{r['frames_per_s']:.1f} frames/s" if r["frames_per_s"] else "1 frame"
    print(
        f"rendered {r['cameras']} cameras of {r['layout']} (seed {r['seed']}) into "
        f"{result.out_dir}: {r['pairs']} overlapping pairs, {fps}, {r['total_s']:.1f} s"
    )
    return 0


def add_parser(subparsers) -> None:
    """Register ``camnet render``."""
    p = subparsers.add_parser(
        "render",
        help="render a synthetic camera network from a layout YAML (configs/*.yaml)",
        description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("layout", metavar="LAYOUT.yaml", help="camera layout (data_schema/layout)")
    p.add_argument("--out", required=True, metavar="DIR", help="output dataset folder")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of every random draw (default: the layout's seed, else 0)",
    )
    p.add_argument("--force", action="store_true", help="overwrite a non-empty DIR")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a layout value (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_render_command)
