"""Sub-pixel affine alignment of matched image patches (inverse compositional).

A detector's keypoint is where its blob response peaks, not the projection of one scene
point: under the perspective change between two views the two keypoints of a match sit at
slightly different scene points. On the rendered object rings this is a field
``dy ~ q x y / f`` (q about 0.01) of opposite sign in the two images, up to 0.4 px at the
corners, and it biases the near-affine pairs' relative yaw (benchmarks/results/README.md,
``real_rendered_seeds/``). Aligning the patch around the keypoint of one image to the other
image by an affine warp puts the second observation where the first one's scene point is.

The alignment is Baker and Matthews' inverse compositional Lucas-Kanade ("Lucas-Kanade 20
years on", 2004) with the affine warp ``x = M [u; 1]`` of template offsets ``u``, and
zero-mean unit-variance patches (the photometric gain and offset of each patch cancel, as in
ECC), compiled (``patch_align_kernels.py``). ``cv2.findTransformECC`` solves the same
problem (about 0.45 ms per match called from Python, sixteenth session): too slow for the
10^5 matches of a 48-view ring.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.refine.patch_align_kernels import align_pair

__all__ = ["PatchAlignment", "align_patches", "local_affines"]


@dataclass(frozen=True)
class PatchAlignment:
    """Where each template's centre lies in its target image.

    Attributes
    ----------
    xy_px : (n,) x 2 float64
        The template centre's position in the target image (the input target position
        where ``ok`` is False).
    linear : (n, 2, 2) float64
        The warp's linear part (target px per template px).
    ncc : (n,) float64
        Zero-mean normalised cross-correlation of the aligned patches (NaN where a patch
        left its image).
    var_px2 : (n,) float64
        Variance of ``xy_px`` per axis, px^2, from the fit's residuals and curvature
        (``patch_align_kernels.align_pair``; NaN where not ``ok``).
    ok : (n,) bool
        Converged inside the image, moved at most ``max_move_px``, ``ncc >= min_ncc``, a
        linear part with singular values in [0.5, 2], and a template with texture.
    """

    xy_px: np.ndarray
    linear: np.ndarray
    ncc: np.ndarray
    var_px2: np.ndarray
    ok: np.ndarray


def _plausible(L: np.ndarray) -> np.ndarray:
    """Linear parts with singular values in [0.5, 2] (a match's patch neither halved nor
    doubled): (n,) bool."""
    sv = np.linalg.svd(L, compute_uv=False)
    return (sv[:, 1] >= 0.5) & (sv[:, 0] <= 2.0)


def local_affines(
    xy_a: np.ndarray, xy_b: np.ndarray, group: np.ndarray, neighbours: int = 8
) -> np.ndarray:
    """Each match's linear map from image a to image b, fitted to the offsets of its
    ``neighbours`` nearest matches of the same group (pair) in image a; identity where a
    group has too few matches or the fit is degenerate. (n, 2, 2)."""
    from scipy.spatial import cKDTree

    n = len(xy_a)
    A = np.tile(np.eye(2), (n, 1, 1))
    for g in np.unique(group):
        idx = np.flatnonzero(group == g)
        k = min(neighbours + 1, len(idx))
        if k < 5:
            continue
        _, nb = cKDTree(xy_a[idx]).query(xy_a[idx], k=k)
        da = xy_a[idx][nb[:, 1:]] - xy_a[idx][:, None, :]  # (m, k-1, 2)
        db = xy_b[idx][nb[:, 1:]] - xy_b[idx][:, None, :]
        # db ~ A da: A^T = (da^T da)^-1 da^T db
        ata = np.einsum("mki,mkj->mij", da, da)
        atb = np.einsum("mki,mkj->mij", da, db)
        good = np.linalg.cond(ata) < 1e4
        sol = np.linalg.solve(ata[good], atb[good]).transpose(0, 2, 1)
        fine = _plausible(sol) & (np.linalg.det(sol) > 0)
        A[idx[np.flatnonzero(good)[fine]]] = sol[fine]
    return A


def align_patches(
    image: Callable[[int], np.ndarray],
    cam_a: np.ndarray,
    xy_a: np.ndarray,
    cam_b: np.ndarray,
    xy_b: np.ndarray,
    linear0: np.ndarray | None = None,
    *,
    radius: int = 7,
    iterations: int = 12,
    max_move_px: float = 2.0,
    min_ncc: float = 0.8,
    workers: int = 1,
) -> PatchAlignment:
    """Align the patch of image ``cam_a`` around ``xy_a`` to image ``cam_b`` near ``xy_b``.

    Parameters
    ----------
    image : callable
        ``image(c)``: camera c's grey image, (H, W) float32 (the same smoothing for all).
    cam_a, cam_b : (n,) int
        Template and target camera of each match.
    xy_a, xy_b : (n, 2) float
        Template centre in image a, start of its position in image b (u, v) px.
    linear0 : (n, 2, 2), optional
        Start of the warp's linear part (``local_affines``); identity if None.
    radius : int
        Patches of (2 radius + 1)^2 px, Gaussian-weighted with sigma ``radius``.
    iterations : int
        Most Gauss-Newton steps per patch (each stops when its step is below 1e-3 px).
    workers : int
        Threads, over the pairs of cameras (the compiled kernel releases the GIL).
    max_move_px, min_ncc : float
        Acceptance (``PatchAlignment.ok``).

    Returns
    -------
    PatchAlignment
    """
    cam_a = np.asarray(cam_a, np.int64)
    cam_b = np.asarray(cam_b, np.int64)
    xy_a = np.ascontiguousarray(np.asarray(xy_a, np.float64).reshape(-1, 2))
    xy_b = np.ascontiguousarray(np.asarray(xy_b, np.float64).reshape(-1, 2))
    n = len(xy_a)
    L0 = np.tile(np.eye(2), (n, 1, 1)) if linear0 is None else np.asarray(linear0, np.float64)
    out_xy, out_L, out_ncc = xy_b.copy(), L0.copy(), np.full(n, np.nan)
    out_var = np.full(n, np.nan)
    order = np.lexsort((cam_b, cam_a))
    ka, kb = cam_a[order], cam_b[order]
    cut = np.flatnonzero((ka[1:] != ka[:-1]) | (kb[1:] != kb[:-1])) + 1

    def run(i: np.ndarray) -> None:
        xy, L = np.empty((len(i), 2)), np.empty((len(i), 2, 2))
        ncc, var = np.empty(len(i)), np.empty(len(i))
        align_pair(
            np.ascontiguousarray(image(int(cam_a[i[0]])), np.float32),
            np.ascontiguousarray(image(int(cam_b[i[0]])), np.float32),
            xy_a[i], xy_b[i], np.ascontiguousarray(L0[i]), int(radius), int(iterations),
            xy, L, ncc, var,
        )  # fmt: skip
        out_xy[i], out_L[i], out_ncc[i], out_var[i] = xy, L, ncc, var

    groups = [i for i in np.split(order, cut) if len(i)]
    if workers > 1 and len(groups) > 1:
        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(run, groups))
    else:
        for i in groups:
            run(i)
    move = np.linalg.norm(out_xy - xy_b, axis=1)
    with np.errstate(invalid="ignore"):
        ok = (
            (out_ncc >= min_ncc)
            & (move <= max_move_px)
            & _plausible(out_L)
            & np.isfinite(out_xy).all(1)
        )
    return PatchAlignment(
        np.where(ok[:, None], out_xy, xy_b), out_L, out_ncc, np.where(ok, out_var, np.nan), ok
    )
