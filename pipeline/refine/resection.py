"""Register a camera into a refined component from its matches to the component's points.

A camera the SO(2) stage could not place (no verified edge, or a component of its own) may
still see many of the points a refined component has triangulated: its matches to that
component's cameras tie its keypoints to those points (2D-3D correspondences). With the
gravity known, its pose has four unknowns, the yaw ``theta`` and the centre ``t``:
``X_j - t`` is parallel to ``Rz(theta) l_j`` with ``l_j = G K^-1 (u_j, v_j, 1)`` the
keypoint's ray in the camera's level frame (CONVENTIONS.md "Poses"). For a fixed
``theta`` the centre is linear: the point closest to the rays through the ``X_j``,

    sum_j (I - w_j w_j^T) t = sum_j (I - w_j w_j^T) X_j,    w_j = Rz(theta) l_j,      (R1)

so two correspondences fix ``t(theta)`` and ``theta`` is searched on a grid
(``yaw_step_deg``). RANSAC over pairs of correspondences (all grid yaws at once) finds
the largest set whose rays pass within ``threshold_rad`` of their points, in front of
the camera; ``t`` is then (R1) on that set and ``theta`` refined on a finer grid around
the best. The registration is refused when too few correspondences agree, or when the
best pose at a yaw more than ``ambiguity_separation_deg`` away, polished the same way,
explains all the correspondences almost as well (truncated angular cost within
``ambiguity_dchi2`` noise variances): then the images do not tell where the camera
looks. Counting inliers alone is not enough to tell: a narrow field of view on a small
object (a textureless 48-view ring at 14 deg, the object 0.6 m across at 5.5 m) gives a
yaw 10-25 deg away with 65-100 % of the best's inliers, while the polished poses' costs
still separate (the counts refused all 7 cameras the SO(2) stage left out there, 3 of
them with a best yaw within 1 deg of the truth; configs/object_ring_lowtex_48.yaml).

The refinement adds the registered cameras and their observations to the component and
adjusts everything again (``pipeline.stages.refine``), so the pose here only has to be in
the right basin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.angles import wrap
from pipeline.geometry.rotation import rot_z, rot_z_many
from pipeline.refine.resection_kernels import polish_costs

__all__ = ["AMBIGUITY_DCHI2", "Resection", "resect_known_gravity"]


#: ``resect_known_gravity``'s default bar: a pose another yaw (10 deg or more away) explains
#: the correspondences within this many noise variances of is ambiguous.
AMBIGUITY_DCHI2 = 25.0


@dataclass(frozen=True)
class Resection:
    """A registered pose (``resect_known_gravity``).

    Attributes
    ----------
    yaw_rad : float
        ``theta``: ``R_world_from_cam = Rz(theta) G``.
    centre : (3,) float64
        ``t``, in the points' frame.
    inliers : (n,) bool
        Correspondences within the threshold, in front of the camera.
    num_inliers : int
    runner_up : int
        Inliers of the best pose at a yaw ``ambiguity_separation_deg`` or more away.
    ambiguity_dchi2 : float
        How much worse that pose explains the correspondences (module docstring).
    runner_up_yaw_rad : float
        That pose's yaw (NaN when there is none).
    """

    yaw_rad: float
    centre: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    runner_up: int
    ambiguity_dchi2: float = float("inf")
    runner_up_yaw_rad: float = float("nan")


def _centres(W: np.ndarray, X: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """(R1) for every leading index: ``W`` (..., n, 3) unit rays, ``X`` (n, 3) points.

    ``sum_j (I - w_j w_j^T) = (sum_j 1) I - sum_j w_j w_j^T`` and likewise the right-hand
    side, without the (..., n, 3, 3) projectors.
    """
    if weight is None:
        weight = np.ones(W.shape[:-1])
    Ww = W * weight[..., None]
    A = np.sum(weight, axis=-1)[..., None, None] * np.eye(3) - np.einsum(
        "...ni,...nj->...ij", Ww, W
    )
    wx = np.einsum("...ni,ni->...n", Ww, X)  # weight_j (w_j . X_j)
    b = np.einsum("...n,ni->...i", weight, X) - np.einsum("...n,...ni->...i", wx, W)
    A = A + 1e-12 * np.eye(3)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _inliers(W: np.ndarray, X: np.ndarray, t: np.ndarray, threshold_rad: float) -> np.ndarray:
    """Rays ``W`` (..., n, 3) within ``threshold_rad`` of ``X - t`` and in front."""
    D = X - t[..., None, :]
    nd = np.linalg.norm(D, axis=-1)
    cos = np.einsum("...ni,...ni->...n", W, D) / np.maximum(nd, 1e-300)
    return cos >= np.cos(threshold_rad)


def _inlier_counts(W: np.ndarray, X: np.ndarray, t: np.ndarray, threshold_rad: float) -> np.ndarray:
    """``_inliers(W[i], X, t[i, s]).sum()`` for every yaw ``i`` and sample ``s``, (T, S).

    ``W`` (T, m, 3) unit rays, ``t`` (T, S, 3) centres. With ``D = X - t``, a ray is an
    inlier when ``W.D >= cos(thr) |D|``: ``W.D = W.X - W.t`` and ``|D|^2 = |X|^2 - 2 X.t
    + |t|^2`` are products of the precomputed ``W.X`` and ``|X|^2``, a few samples at a
    time (the per-sample loop over (T, m, 3) differences cost 0.9 ms a sample).
    """
    c0 = np.cos(threshold_rad)
    WX = np.einsum("tmi,mi->tm", W, X)
    XX = np.einsum("mi,mi->m", X, X)
    T, S = t.shape[:2]
    out = np.empty((T, S), np.int64)
    chunk = max(1, 2_000_000 // max(T * len(X), 1))
    for lo in range(0, S, chunk):
        tt = t[:, lo : lo + chunk]  # (T, s, 3)
        wd = WX[:, None, :] - tt @ np.swapaxes(W, 1, 2)  # (T, s, m)
        dd = (tt.reshape(-1, 3) @ (-2.0 * X.T)).reshape(wd.shape)
        dd += XX
        dd += np.einsum("tsi,tsi->ts", tt, tt)[..., None]
        dd = np.maximum(dd, 0.0)
        if c0 >= 0:  # the squares, no root: both sides are >= 0
            ok = (wd >= 0.0) & (wd * wd >= (c0 * c0) * dd) & (dd > 0)
        else:
            ok = (wd >= c0 * np.sqrt(dd)) & (dd > 0)
        out[:, lo : lo + chunk] = ok.sum(-1)
    return out


def _angles(L: np.ndarray, X: np.ndarray, theta: float, t: np.ndarray) -> np.ndarray:
    """Angle between each ray ``Rz(theta) l_j`` and its point's direction ``X_j - t``, rad."""
    w = np.einsum("ij,nj->ni", rot_z_many(np.array(theta)), L)
    d = X - t
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return np.arccos(np.clip(np.einsum("ni,ni->n", w, d), -1.0, 1.0))


def _polish(L, X, theta, inl, yaw_step_deg, threshold_rad):
    """The centre (R1) on the inliers, the yaw on finer grids around ``theta``, then a
    bounded 1-D minimisation; returns ``(theta, t, inliers)``. The costs are compiled
    (``resection_kernels.polish_costs``)."""
    from scipy.optimize import minimize_scalar

    for step in (yaw_step_deg / 10.0, yaw_step_deg / 100.0):
        fine = theta + np.radians(np.arange(-10, 11) * step)
        cost, tf = polish_costs(L, X, inl.astype(float), fine)
        k = int(np.argmin(cost))
        theta = float(fine[k])
        inl = _inliers(L @ rot_z(theta).T, X, tf[k], threshold_rad)
    wgt = inl.astype(float)
    h = np.radians(yaw_step_deg / 100.0)
    theta = float(
        minimize_scalar(lambda th: float(polish_costs(L, X, wgt, np.array([th]))[0][0]),
                        bounds=(theta - h, theta + h), method="bounded",
                        options={"xatol": 1e-10}).x
    )  # fmt: skip
    w = np.einsum("ij,nj->ni", rot_z_many(np.array(theta)), L)
    t = _centres(w, X, wgt)
    return theta, t, _inliers(w, X, t, threshold_rad)


def resect_known_gravity(
    rays_level: np.ndarray,
    points: np.ndarray,
    *,
    threshold_rad: float,
    min_inliers: int,
    yaw_step_deg: float = 1.0,
    samples: int = 96,
    ambiguity_separation_deg: float = 10.0,
    ambiguity_dchi2: float = AMBIGUITY_DCHI2,
    seed: int = 0,
    score_max: int = 1500,
    yaw_window: tuple[float, float] | None = None,
) -> Resection | None:
    """The yaw and centre of a camera of known gravity from 2D-3D correspondences.

    Parameters
    ----------
    rays_level : (n, 3) float
        Unit rays of the keypoints in the camera's level frame (``G K^-1 x``).
    points : (n, 3) float
        Their points, world frame (z up).
    threshold_rad : float
        Largest angle between a ray and its point's direction for an inlier.
    min_inliers : int
        Fewer agreeing correspondences: None.
    yaw_step_deg, samples : float, int
        The yaw grid and the RANSAC samples (pairs of correspondences).
    ambiguity_separation_deg, ambiguity_dchi2 : float
        None when the best pose at a yaw this far from the best explains all the
        correspondences almost as well: its truncated cost ``sum min(angle^2, thr^2)``
        exceeds the best's by less than this many angular noise variances (estimated
        from the best's inliers).
    seed : int
    score_max : int
        RANSAC scores on a random subset of at most this many correspondences.
    yaw_window : (centre_rad, half_width_rad), optional
        Search only these yaws (a check of a pose, not a search from nothing); the
        ambiguity test then looks for a runner-up inside the window too.

    Returns
    -------
    Resection or None

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, (40, 3)) + [5.0, 0.0, 0.0]
    >>> t, th = np.array([0.0, 0.5, 1.0]), 0.3
    >>> L = np.einsum("ji,nj->ni", rot_z_many(np.array(th)), X - t)  # Rz(th)^T (X - t)
    >>> L /= np.linalg.norm(L, axis=1, keepdims=True)
    >>> r = resect_known_gravity(L, X, threshold_rad=1e-3, min_inliers=10)
    >>> round(r.yaw_rad, 6), np.round(r.centre, 6).tolist(), r.num_inliers
    (0.3, [0.0, 0.5, 1.0], 40)
    """
    L = np.asarray(rays_level, float)
    X = np.asarray(points, float)
    n = len(L)
    if n < max(min_inliers, 2):
        return None
    rng = np.random.default_rng(seed)
    if yaw_window is None:
        thetas = np.radians(np.arange(0.0, 360.0, yaw_step_deg))
    else:
        k = int(np.ceil(np.degrees(yaw_window[1]) / yaw_step_deg))
        thetas = yaw_window[0] + np.radians(np.arange(-k, k + 1) * yaw_step_deg)
    W = np.einsum("tij,nj->tni", rot_z_many(thetas), L)  # (T, n, 3)
    pairs = np.stack([rng.choice(n, 2, replace=False) for _ in range(samples)])  # (S, 2)
    Wp = W[:, pairs]  # (T, S, 2, 3)
    P = np.eye(3) - Wp[..., :, None] * Wp[..., None, :]  # (T, S, 2, 3, 3)
    A = P.sum(-3) + 1e-12 * np.eye(3)
    b = np.einsum("tsnij,snj->tsi", P, X[pairs])
    tc = np.linalg.solve(A, b[..., None])[..., 0]  # (T, S, 3)
    # Scored on at most score_max correspondences.
    sub = rng.choice(n, score_max, replace=False) if n > score_max else np.arange(n)
    count = _inlier_counts(W[:, sub], X[sub], tc, threshold_rad)
    best_per_theta = count.max(1)
    ti = int(np.argmax(best_per_theta))
    si = int(np.argmax(count[ti]))
    inl = _inliers(W[ti], X, tc[ti, si], threshold_rad)
    theta, t, inl = _polish(L, X, float(thetas[ti]), inl, yaw_step_deg, threshold_rad)
    num = int(inl.sum())
    if num < min_inliers:
        return None
    # The best pose a yaw ambiguity_separation_deg or more away, polished the same way,
    # against the best on the truncated cost of all correspondences.
    far = np.abs(wrap(thetas - theta)) >= np.radians(ambiguity_separation_deg)
    runner, dchi2, yaw2 = 0, float("inf"), float("nan")
    if far.any():
        t2i, s2i = np.unravel_index(np.argmax(np.where(far[:, None], count, -1)), count.shape)
        inl2 = _inliers(W[t2i], X, tc[t2i, s2i], threshold_rad)
        if inl2.sum() >= 2:
            th2, c2, inl2 = _polish(L, X, float(thetas[t2i]), inl2, yaw_step_deg, threshold_rad)
            runner, yaw2 = int(inl2.sum()), float(wrap(th2))
            a1 = _angles(L, X, theta, t)
            a2 = _angles(L, X, th2, c2)
            thr2 = threshold_rad**2
            # Angular noise from the best's inliers (2-D residual: median |r|^2 = 2 ln 2
            # sigma^2), floored at a tenth of the threshold.
            s2 = max(float(np.median(a1[inl] ** 2)) / (2 * np.log(2)), 0.01 * thr2)
            dchi2 = float(np.sum(np.minimum(a2**2, thr2)) - np.sum(np.minimum(a1**2, thr2))) / s2
    if dchi2 < ambiguity_dchi2:
        return None
    return Resection(float(wrap(theta)), t, inl, num, runner, dchi2, yaw2)
