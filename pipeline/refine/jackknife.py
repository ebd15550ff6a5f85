"""Delete-a-group jackknife of the refined yaws over tracks: how far the images move them.

The bundle adjustment's covariance (``bundle.solve_bundle``) assumes independent pixel
errors of the residuals' own size. On photographs and on weakly textured objects that
is optimistic: errors shared along a track (a feature that slides with the viewpoint, a
silhouette, a repeated texture) fit the point well and leave small residuals, but
bend the poses. Re-solving without one group of tracks at a time measures what the
tracks themselves do to the yaws, whatever their error model (Efron & Stein, *The
Jackknife Estimate of Variance*, Ann. Statist. 1981; the delete-a-group form,
Kott, *The Delete-a-Group Jackknife*, J. Off. Stat. 2001):

    var_J(yaw_i) = (G - 1) / G * sum_g (yaw_i^(g) - mean_g yaw_i^(g))^2,

with the tracks split at random into ``G`` groups and ``yaw^(g)`` the adjustment without
group ``g`` (warm-started from the full solution, same gauge). Each camera's variance
has only ``G - 1`` degrees of freedom, so ``pipeline.refine.network.jackknife_sigma``
scales the model covariance by the ratio of the summed jackknife variances to the
summed model variances where that is above 1, and uses a camera's own jackknife
variance only to raise its sigma further.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.refine.bundle import (
    BundleGauge,
    BundleOptions,
    BundleProblem,
    BundleState,
    solve_bundle,
)

__all__ = ["TrackJackknife", "track_jackknife"]


@dataclass(frozen=True)
class TrackJackknife:
    """Result of ``track_jackknife``.

    Attributes
    ----------
    variance_rad2 : (N,) float64
        Jackknife variance of each camera's yaw (0 where it is held).
    yaw_rad : (G, N) float64
        The yaws of each delete-a-group adjustment (one row per group of tracks).
    """

    variance_rad2: np.ndarray
    yaw_rad: np.ndarray

    def factor(self, model_variance_rad2: np.ndarray, cameras: np.ndarray) -> float:
        """``sum var_J / sum var_model`` over ``cameras`` (bool, (N,)); NaN without any.

        >>> jk = TrackJackknife(np.array([0.0, 4.0, 2.0]), np.zeros((8, 3)))
        >>> jk.factor(np.array([0.0, 1.0, 2.0]), np.array([False, True, True]))
        2.0
        """
        m = np.asarray(cameras, bool) & (np.asarray(model_variance_rad2) > 0)
        den = float(np.sum(np.asarray(model_variance_rad2)[m]))
        return float(np.sum(self.variance_rad2[m])) / den if den > 0 else float("nan")


def track_jackknife(
    problem: BundleProblem,
    state: BundleState,
    gauge: BundleGauge,
    options: BundleOptions,
    groups: int,
    *,
    iterations: int | None = None,
    seed: int = 0,
    workers: int = 1,
) -> TrackJackknife:
    """Re-solve the adjustment ``groups`` times, each without one random group of tracks.

    Parameters
    ----------
    problem, state, gauge, options
        The adjusted problem and its solution (``state``: the start of every re-solve).
    groups : int
        ``G >= 2``.
    iterations : int, optional
        Levenberg-Marquardt iterations of each re-solve (default ``options``').
    seed : int
        Of the split of the tracks into groups (the result is reproducible).
    workers : int
        Threads re-solving groups at once (numpy releases the GIL in the large array
        operations: 1.3-1.5x with 2 on configs/grid_5x5.yaml); the result does not depend on
        it.

    Returns
    -------
    TrackJackknife
    """
    if groups < 2:
        raise ValueError(f"groups = {groups}: the jackknife needs at least 2")
    M = len(state.points)
    if iterations is not None:
        options = dataclasses.replace(options, max_iterations=iterations)
    group_of = np.random.default_rng(seed).permutation(M) % groups

    def without(g: int) -> np.ndarray:
        keep_pt = group_of != g
        new_index = np.cumsum(keep_pt) - 1
        keep = keep_pt[problem.obs_point]
        sub = dataclasses.replace(
            problem,
            obs_camera=problem.obs_camera[keep],
            obs_point=new_index[problem.obs_point[keep]],
            obs_px=problem.obs_px[keep],
            obs_sigma=None if problem.obs_sigma is None else problem.obs_sigma[keep],
        )
        start = dataclasses.replace(state, points=state.points[keep_pt])
        return solve_bundle(sub, start, gauge, options, compute_sigma=False).state.yaw_rad

    if workers > 1:
        with ThreadPoolExecutor(min(workers, groups)) as pool:
            yaws = np.array(list(pool.map(without, range(groups))))
    else:
        yaws = np.array([without(g) for g in range(groups)])
    dev = yaws - yaws.mean(axis=0)
    var = (groups - 1) / groups * np.sum(dev**2, axis=0)
    return TrackJackknife(variance_rad2=var, yaw_rad=yaws)
