"""A small rendered and calibrated object ring, for tests of edge uncertainty.

``configs/object_ring_48.yaml`` reproduces the failure of real narrow-field object
rings (neighbouring views come out confidently wrong: errors of several degrees with a
stated sigma of hundredths of a degree). Rendering and calibrating all 48 cameras takes
minutes; :func:`small_object_ring` keeps its first ``count`` consecutive cameras (the
same poses, images and sensor errors as in the full ring), renders and calibrates them,
and returns the folders. The session fixture ``object_ring_small`` (tests/conftest.py)
calls it once per test session.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.config import CamnetConfig
from pipeline.io.ground_truth import load_ground_truth
from pipeline.scene.ground_truth import GroundTruth
from synth.dataset import render_dataset
from synth.layout import load_layout

__all__ = ["OBJECT_RING_LAYOUT", "ObjectRing", "small_object_ring"]

OBJECT_RING_LAYOUT = Path(__file__).resolve().parents[2] / "configs" / "object_ring_48.yaml"


@dataclass(frozen=True)
class ObjectRing:
    """A rendered, calibrated object ring.

    Attributes
    ----------
    dataset_dir : Path
        ``camnet render`` output (images, cameras.yaml, ground_truth.yaml).
    out_dir : Path
        ``camnet calibrate`` output (two_view.json, result.json, ...).
    ground_truth : GroundTruth
    """

    dataset_dir: Path
    out_dir: Path
    ground_truth: GroundTruth


def small_object_ring(base_dir: str | Path, count: int = 8) -> ObjectRing:
    """Render the first ``count`` cameras of the object ring and calibrate them.

    Parameters
    ----------
    base_dir : str or Path
        Receives ``dataset/`` and ``out/``.
    count : int
        Consecutive cameras kept (7.5 deg apart on the ring).
    """
    from pipeline.stages.run import run_calibrate

    base_dir = Path(base_dir)
    layout = load_layout(OBJECT_RING_LAYOUT)
    layout = replace(layout, cameras=layout.cameras[:count])
    dataset = base_dir / "dataset"
    render_dataset(layout, dataset, force=True, progress=False)
    out = base_dir / "out"
    run_calibrate(dataset, out, CamnetConfig())
    return ObjectRing(dataset, out, load_ground_truth(dataset / "ground_truth.yaml"))
