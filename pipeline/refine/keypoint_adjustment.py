"""Track keypoints moved to one scene point each, by patch alignment along the matches.

Each match of a track (one edge of its union-find component, ``tracks.py``) is aligned
(``patch_align.py``): the patch around the observation in camera a, warped affinely into
camera b, says where camera a's point lies in b. That gives, per edge, a linear constraint
on the observations' corrections d:

    d_b - L_ab d_a = c_ab,   c_ab = (aligned position in b) - (keypoint in b)

with L_ab the warp's linear part, weighted by the alignment's own variance, and a prior
d ~ N(0, keypoint_sigma_px^2) on every observation (the detector's localisation error):
one sparse least squares. Where the patches are textured the alignments are far more
precise than the detections and a track's observations become one scene point's images,
the point where its keypoints put it on average; on a weak patch the correction stays
small. This is Pixel-Perfect SfM's keypoint adjustment (Lindenberger et
al., ICCV 2021) with grey patches for its dense features and the linearised cost solved in
one step. Aligning every observation to one reference view instead (tried in the sixteenth
session) fails where a track spans 60 deg of views, because a 15 px affine patch no longer
matches across that; along the matches, each alignment spans one verified pair.

Measured (seventeenth session, ``refine.keypoint_adjustment = true``, benchmarks/results/
real_keypoint_adjustment/): the textured 48-view ring's refined yaws 0.0509 / 0.0471 /
0.0458 / 0.0525 -> 0.0331 / 0.0392 / 0.0400 / 0.0414 deg at seeds 0-3 (COLMAP's global
mapper 0.0451-0.0572), squirrel36 0.1748 -> 0.1690, the low-texture ring at 0.5 deg
gravity noise 0.321 / 0.395 / 0.338 / 0.515 -> 0.310 / 0.341 / 0.293 / 0.379 deg at seeds
2, 5, 6, 7; but Herz-Jesu-P8 0.0072 -> 0.0079 and fountain-P11 0.0219 -> 0.0242 (nearer
COLMAP's yaws: 0.0053 -> 0.0020 deg RMS apart), and the low-texture ring 0.407 -> 0.417 at
seed 4 and 0.787 -> 1.02 deg at seed 3. The jackknife's inflation of
the yaw sigmas (``jackknife.py``), which the detections' track-shared errors had raised,
falls to about 1 with them gone, while the errors left are not the residuals': at seed 6,
9 cameras more than 1 deg off lie beyond 3 sigma (2 without). Hence off by default.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from pipeline.refine.patch_align import align_patches, local_affines
from pipeline.refine.tracks import PairMatches, Tracks

__all__ = ["KeypointAdjustment", "adjust_track_keypoints"]


@dataclass(frozen=True)
class KeypointAdjustment:
    """Corrections of the tracks' observations.

    Attributes
    ----------
    delta_px : (n, 2) float64
        Correction of each observation of ``tracks`` (in the recorded image), px.
    num_edges, num_aligned : int
        Matches inside the tracks, and those whose alignment was accepted.
    median_move_px : float
        Median correction over the moved observations (0 when none moved).
    """

    delta_px: np.ndarray
    num_edges: int
    num_aligned: int
    median_move_px: float


def adjust_track_keypoints(
    tracks: Tracks,
    pairs: list[PairMatches],
    keypoints_px: list[np.ndarray | None],
    image: Callable[[int], np.ndarray],
    *,
    radius: int = 7,
    max_move_px: float = 2.0,
    min_ncc: float = 0.8,
    keypoint_sigma_px: float = 0.5,
    workers: int = 1,
) -> KeypointAdjustment:
    """Corrections that make each track's observations one scene point's images.

    Parameters
    ----------
    tracks : Tracks
        From ``build_tracks(pairs, ...)``.
    pairs : list of PairMatches
        The matches the tracks were built from; those inside a track are its edges.
    keypoints_px : list of (K_i, 2) arrays or None
        Each camera's keypoints in its recorded image, px.
    image : callable
        ``image(c)``: camera c's grey image, float32 (``patch_align.align_patches``).
    radius, max_move_px, min_ncc
        Patch size and acceptance of each alignment (``align_patches``).
    keypoint_sigma_px : float
        Localisation error of the detections (px): the prior on each correction, against
        which each alignment weighs by its own variance (``PatchAlignment.var_px2``).
    workers : int
        Threads of the alignment (``image`` must then be safe to call from them).

    Returns
    -------
    KeypointAdjustment
    """
    n_obs = tracks.num_observations
    zero = KeypointAdjustment(np.zeros((n_obs, 2)), 0, 0, 0.0)
    if n_obs == 0 or not pairs:
        return zero
    sizes = np.array([0 if k is None else len(k) for k in keypoints_px], np.int64)
    offset = np.concatenate([[0], np.cumsum(sizes)])
    obs_of = np.full(int(offset[-1]), -1, np.int64)
    obs_of[offset[tracks.camera] + tracks.keypoint] = np.arange(n_obs)
    ea, eb, grp = [], [], []
    for g, p in enumerate(pairs):
        oa = obs_of[offset[p.camera_a] + np.asarray(p.keypoints_a, np.int64)]
        ob = obs_of[offset[p.camera_b] + np.asarray(p.keypoints_b, np.int64)]
        both = (oa >= 0) & (ob >= 0)
        ea.append(oa[both])
        eb.append(ob[both])
        grp.append(np.full(int(both.sum()), g))
    ea, eb, grp = np.concatenate(ea), np.concatenate(eb), np.concatenate(grp)
    ne = len(ea)
    if ne == 0:
        return zero
    xy = np.zeros((n_obs, 2))
    for c in np.unique(tracks.camera):
        s = tracks.camera == c
        xy[s] = keypoints_px[int(c)][tracks.keypoint[s]]
    ca, cb = tracks.camera[ea], tracks.camera[eb]
    L0 = local_affines(xy[ea], xy[eb], grp)
    al = align_patches(
        image, ca, xy[ea], cb, xy[eb], L0, radius=radius, max_move_px=max_move_px,
        min_ncc=min_ncc, workers=workers,
    )  # fmt: skip
    ok = al.ok
    ea, eb, L = ea[ok], eb[ok], al.linear[ok]
    c = al.xy_px[ok] - xy[eb]
    m = len(ea)
    if m == 0:
        return KeypointAdjustment(np.zeros((n_obs, 2)), ne, 0, 0.0)
    # Rows 2k, 2k+1: d_b - L d_a = c, weighted by the alignment's own variance (floored
    # at (0.01 px)^2: interpolation, not noise, below that). Unknowns 2 per observation.
    wt = 1.0 / np.maximum(al.var_px2[ok], 1e-4)
    rows = np.repeat(np.arange(2 * m), 3)
    r2 = np.arange(m)
    cols = np.stack(
        [np.stack([2 * eb, 2 * ea, 2 * ea + 1], 1), np.stack([2 * eb + 1, 2 * ea, 2 * ea + 1], 1)],
        axis=1,
    ).reshape(-1)  # (m, 2 rows, 3 entries)
    vals = np.stack(
        [np.stack([np.ones(m), -L[r2, 0, 0], -L[r2, 0, 1]], 1),
         np.stack([np.ones(m), -L[r2, 1, 0], -L[r2, 1, 1]], 1)], axis=1,
    ).reshape(-1)  # fmt: skip
    A = sp.csr_matrix((vals, (rows, cols)), shape=(2 * m, 2 * n_obs))
    Wd = sp.diags(np.repeat(wt, 2))
    # The detections' own error, keypoint_sigma_px, is the prior that holds each track's
    # scene point where its keypoints put it on average (no observation is held).
    N = (A.T @ Wd @ A + sp.identity(2 * n_obs) / keypoint_sigma_px**2).tocsc()
    d = spsolve(N, A.T @ (Wd @ c.reshape(-1)))
    delta = d.reshape(n_obs, 2)
    move = np.linalg.norm(delta, axis=1)
    delta[move > max_move_px] = 0.0
    moved = move[(move > 0) & (move <= max_move_px)]
    return KeypointAdjustment(delta, ne, m, float(np.median(moved)) if len(moved) else 0.0)
