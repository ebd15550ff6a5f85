"""Two-view yaw measurements of a calibration run against the rendered ground truth.

For a dataset rendered by ``camnet render`` and calibrated by ``camnet calibrate``,
every pair (v, u) that gave a relative yaw has ``eta_vu`` and a stated first-order
``eta_sigma`` (``OUT/two_view.json``); the truth is ``wrap(theta_v - theta_u)``
(paper eq. 1 without noise, CONVENTIONS.md). The z statistic of an edge is its error
over its stated sigma: if the stated sigmas were right, z would be roughly standard
normal, and ``|z| > 5`` would essentially never happen.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.scene.ground_truth import GroundTruth

__all__ = ["EdgeZ", "ZSummary", "edge_z_scores", "summarize_z"]


@dataclass(frozen=True)
class EdgeZ:
    """One two-view yaw measurement against the truth.

    Attributes
    ----------
    source, target : str
        The pair (v, u): ``eta = wrap(theta_v - theta_u + noise)``.
    eta_rad, eta_sigma_rad : float
        The measurement and its stated standard deviation.
    true_eta_rad : float
        ``wrap(theta_v - theta_u)`` from the ground truth.
    error_rad : float
        ``wrap(eta - true_eta)``.
    z : float
        ``error_rad / eta_sigma_rad``.
    used : bool
        The edge survived verification and entered the estimate (``result.json``).
    overlap : float
        True overlap of the two views (``ground_truth.yaml``; 0 if not listed).
    """

    source: str
    target: str
    eta_rad: float
    eta_sigma_rad: float
    true_eta_rad: float
    error_rad: float
    z: float
    used: bool
    overlap: float


@dataclass(frozen=True)
class ZSummary:
    """z statistics of a set of edges.

    Attributes
    ----------
    count : int
    std_z : float
        Root mean square of z (the std about 0; 1 for calibrated sigmas).
    median_abs_z : float
        0.674 for calibrated Gaussian sigmas.
    count_abs_z_gt_5 : int
    max_abs_error_deg : float
    worst : tuple of EdgeZ
        The edges of largest ``|z|``, largest first (at most 10).
    """

    count: int
    std_z: float
    median_abs_z: float
    count_abs_z_gt_5: int
    max_abs_error_deg: float
    worst: tuple[EdgeZ, ...]


def edge_z_scores(out_dir: str | Path, ground_truth: GroundTruth) -> tuple[EdgeZ, ...]:
    """Every pair of ``OUT/two_view.json`` that gave a yaw, against ``ground_truth``.

    Parameters
    ----------
    out_dir : str or Path
        The ``--out`` folder of ``camnet calibrate``.
    ground_truth : GroundTruth
        ``pipeline.io.ground_truth.load_ground_truth(DATASET/ground_truth.yaml)``.

    Returns
    -------
    tuple of EdgeZ
        In the order of ``two_view.json``.
    """
    out_dir = Path(out_dir)
    pairs = json.loads((out_dir / "two_view.json").read_text())["pairs"]
    result = json.loads((out_dir / "result.json").read_text())
    used = {(e["source"], e["target"]) for e in result["edges"]}
    yaw = {c.id: c.yaw_rad for c in ground_truth.cameras}
    overlap = {(p.source, p.target): p.overlap for p in ground_truth.pairs}
    out = []
    for p in pairs:
        if not p.get("ok") or p.get("eta_rad") is None:
            continue
        s, t = p["source"], p["target"]
        truth = wrap(yaw[s] - yaw[t])
        err = wrap(p["eta_rad"] - truth)
        sigma = float(p["eta_sigma_rad"])
        out.append(
            EdgeZ(
                source=s,
                target=t,
                eta_rad=float(p["eta_rad"]),
                eta_sigma_rad=sigma,
                true_eta_rad=truth,
                error_rad=err,
                z=err / sigma if sigma > 0 else math.inf,
                used=(s, t) in used or (t, s) in used,
                overlap=overlap.get((s, t), overlap.get((t, s), 0.0)),
            )
        )
    return tuple(out)


def summarize_z(edges) -> ZSummary:
    """:class:`ZSummary` of a sequence of :class:`EdgeZ`."""
    edges = tuple(edges)
    if not edges:
        return ZSummary(0, math.nan, math.nan, 0, math.nan, ())
    z = np.array([e.z for e in edges])
    order = np.argsort(-np.abs(z))
    return ZSummary(
        count=len(edges),
        std_z=float(np.sqrt(np.mean(z**2))),
        median_abs_z=float(np.median(np.abs(z))),
        count_abs_z_gt_5=int(np.sum(np.abs(z) > 5)),
        max_abs_error_deg=float(np.degrees(np.max(np.abs([e.error_rad for e in edges])))),
        worst=tuple(edges[i] for i in order[:10]),
    )
