"""A model-agnostic RANSAC loop (MSAC score, batched hypotheses, local optimisation)."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "RansacResult",
    "ransac",
    "ransac_iterations",
]


logger = logging.getLogger(__name__)


# --- the RANSAC loop (model-agnostic) ---------------------------------------------


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac`.

    Attributes
    ----------
    model : object or None
        Best hypothesis (None when no sample gave one).
    inlier_mask : (N,) bool
        ``residual(model) < threshold`` on all points.
    iterations : int
        Samples drawn.
    score : float
        MSAC score of ``model``: ``sum(min(r^2, threshold^2))`` (lower is better).
    """

    model: Any
    inlier_mask: np.ndarray
    iterations: int
    score: float


def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Samples needed to draw one all-inlier sample with probability ``confidence``.

    ``k = log(1 - p) / log(1 - w^s)`` ([FB]); ``inf`` for ``w = 0`` and ``0`` for
    ``w = 1``. Not rounded, so callers can compare with ``ceil``.

    Examples
    --------
    >>> math.ceil(ransac_iterations(0.5, 8, 0.99))  # log(0.01) / log(255/256)
    1177
    >>> math.ceil(ransac_iterations(0.5, 3, 0.999))  # log(0.001) / log(7/8)
    52
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    w_s = float(inlier_ratio) ** sample_size
    if w_s <= 0.0:
        return math.inf
    if w_s >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log1p(-w_s)


def ransac(
    num_points: int,
    sample_size: int,
    solver: Callable[[np.ndarray], Sequence[Any]] | None,
    residuals: Callable[[Any], np.ndarray],
    *,
    threshold: float,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    rng: np.random.Generator,
    accept: Callable[[Any, np.ndarray], bool] | None = None,
    local_optimize: Callable[[Any, np.ndarray], Any] | None = None,
    batch_size: int = 1,
    batch_solver: Callable[[np.ndarray], tuple[list, np.ndarray]] | None = None,
    batch_residuals: Callable[[list], np.ndarray] | None = None,
    sampler: Callable[[int], np.ndarray] | None = None,
    preview_residuals: Callable[[Any], np.ndarray] | None = None,
    preview_z: float = 3.0,
    track_local: bool = False,
) -> RansacResult:
    """MSAC-scored RANSAC with the adaptive stopping rule of [FB].

    Parameters
    ----------
    num_points : int
        Number of data points N.
    sample_size : int
        Points per minimal sample s.
    solver : callable or None
        ``solver(indices) -> list of models`` for an (s,) int array of sample
        indices; an empty list when the sample yields no model. None when
        ``batch_solver`` solves every sample.
    residuals : callable
        ``residuals(model) -> (N,) float`` (any sign; compared by absolute value).
    threshold : float
        Inlier threshold on ``abs(residual)``.
    confidence, max_iterations, min_iterations
        Stop after ``max(min_iterations, ceil(ransac_iterations(w, s, confidence)))``
        samples (``w`` the best inlier ratio so far), and never after more than
        ``max_iterations``.
    rng : numpy.random.Generator
        Draws the samples (deterministic given its seed).
    accept : callable, optional
        ``accept(model, indices) -> bool``, a check (e.g. cheirality of the sample)
        run only on a hypothesis that would become the best, since it costs more
        than scoring; a rejected hypothesis is skipped.
    local_optimize : callable, optional
        ``local_optimize(model, inlier_mask) -> model or None``, run on each new best
        hypothesis (LO-RANSAC: O. Chum, J. Matas, J. Kittler, "Locally optimized
        RANSAC", DAGM 2003); its result replaces the hypothesis if it scores better.
        The stopping rule then sees the larger inlier ratio, so fewer samples run.
    batch_size : int
        Samples drawn, solved and scored together (vectorised solvers). The stopping
        rule is checked between batches, so up to ``batch_size - 1`` more samples
        than the rule asks for may run (never more than ``max_iterations``).
    batch_solver : callable, optional
        ``batch_solver(samples) -> (models, rows)`` for a (B, s) array of samples:
        every model with the row of the sample it came from. Default: ``solver``
        on each row.
    batch_residuals : callable, optional
        ``batch_residuals(models) -> (H, N)``. Default: ``residuals`` of each model.
    sampler : callable, optional
        ``sampler(b) -> (b, s)`` int array of samples (distinct indices per row),
        drawn from ``rng`` by the caller. Default: the ``s`` smallest of ``N``
        uniform keys per row (exact, but O(N) per sample).
    preview_residuals : callable, optional
        ``preview_residuals(models) -> (H, m)``: the residuals of a batch's models on
        a fixed random subset of m points. Once a best model exists (inlier ratio
        ``w``), a model is scored on all N points only if its subset inlier count is
        at least ``m w - preview_z sqrt(m w (1 - w))``: a bail-out test in the
        spirit of D. Capel, "An effective bail-out test for RANSAC consensus
        scoring", BMVC 2005 (binomial bound; a model as good as the best is dropped
        with probability about 0.1 % at ``preview_z = 3``). Saves most of the
        scoring of bad hypotheses when N is large.
    preview_z : float
        Standard deviations of the bail-out bound.
    track_local : bool
        Keep two tracks: a hypothesis that beats the best *hypothesis* so far is
        handed to ``local_optimize``, and the result is the best *optimised* model
        (whose inlier ratio drives the stopping rule; the bail-out test compares with
        the best hypothesis). For hypotheses that are not valid models themselves
        (rank-2 estimates of an essential matrix, which can fit a dominant plane
        better than any essential matrix fits the scene). Requires ``local_optimize``.

    Returns
    -------
    RansacResult
        With ``track_local`` its model, mask and score are the best optimised model's.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if track_local and local_optimize is None:
        raise ValueError("track_local=True needs a local_optimize")
    if solver is None and batch_solver is None:
        raise ValueError("ransac needs a solver or a batch_solver")
    if batch_solver is None:

        def batch_solver(samples):
            models, rows = [], []
            for row, sample in enumerate(samples):
                got = list(solver(sample))
                models.extend(got)
                rows.extend([row] * len(got))
            return models, np.asarray(rows, dtype=np.int64)

    if batch_residuals is None:

        def batch_residuals(models):
            return np.stack([residuals(m) for m in models])

    best_model = None
    best_score = math.inf
    best_mask = np.zeros(num_points, dtype=bool)
    # The hypotheses' own track (with track_local the best model is a refined one).
    hyp_score, hyp_mask = math.inf, best_mask
    needed = max_iterations
    thr2 = threshold * threshold
    it = 0
    while it < min(needed, max_iterations):
        b = min(batch_size, min(needed, max_iterations) - it)
        it += b
        if sampler is not None:
            samples = sampler(b)
        elif b == 1:
            samples = rng.choice(num_points, size=sample_size, replace=False)[None, :]
        else:  # b samples without replacement within each: the s smallest random keys
            samples = np.argpartition(rng.random((b, num_points)), sample_size - 1, axis=1)
            samples = samples[:, :sample_size]
        models, rows = batch_solver(samples)
        if len(models) > 0 and preview_residuals is not None and math.isfinite(hyp_score):
            r2_preview = np.square(preview_residuals(models))  # (H, m)
            hits = (r2_preview < thr2).sum(axis=1)
            m, w = r2_preview.shape[1], float(hyp_mask.mean())
            keep = np.flatnonzero(hits >= m * w - preview_z * math.sqrt(m * w * (1.0 - w)))
            models = models[keep] if isinstance(models, np.ndarray) else [models[i] for i in keep]
            rows = rows[keep]
        if len(models) == 0:
            continue
        r2_all = np.square(batch_residuals(models))
        scores = np.minimum(r2_all, thr2).sum(axis=1)
        for h in np.argsort(scores, kind="stable"):
            if scores[h] >= (hyp_score if track_local else best_score):
                break
            if accept is not None and not accept(models[h], samples[rows[h]]):
                continue
            if track_local:
                hyp_score, hyp_mask = float(scores[h]), r2_all[h] < thr2
                lo = local_optimize(models[h], hyp_mask)
                if lo is None:
                    break
                r2 = np.square(residuals(lo))
                lo_score = float(np.minimum(r2, thr2).sum())
                if lo_score >= best_score:
                    break
                best_score, best_model, best_mask = lo_score, lo, r2 < thr2
            else:
                best_score, best_model, best_mask = float(scores[h]), models[h], r2_all[h] < thr2
                hyp_mask = best_mask
            if local_optimize is not None and not track_local:
                lo = local_optimize(best_model, best_mask)
                if lo is not None:
                    r2 = np.square(residuals(lo))
                    lo_score = float(np.minimum(r2, thr2).sum())
                    if lo_score < best_score:
                        best_score, best_model, best_mask = lo_score, lo, r2 < thr2
            if not track_local:
                hyp_score = best_score
            k = ransac_iterations(best_mask.mean(), sample_size, confidence)
            needed = max_iterations if not math.isfinite(k) else max(min_iterations, math.ceil(k))
            break
    return RansacResult(best_model, best_mask, it, best_score)
