"""Sub-pixel affine alignment of matched image patches (batched inverse compositional).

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
ECC). It runs on every match at once: one ``cv2.remap`` per image and iteration samples all
the patches that image holds, and the 6 x 6 normal equations are stacked.
``cv2.findTransformECC`` solves the same problem one patch at a time (about 0.45 ms per
match in Python, sixteenth session): too slow for the 10^5 matches of a 48-view ring.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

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
    ok : (n,) bool
        Converged inside the image, moved at most ``max_move_px``, ``ncc >= min_ncc``, a
        linear part with singular values in [0.5, 2], and a template with texture.
    """

    xy_px: np.ndarray
    linear: np.ndarray
    ncc: np.ndarray
    ok: np.ndarray


def _grid(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1, dtype=np.float64)
    gu, gv = np.meshgrid(r, r)  # row-major: v down, u across
    return np.stack([gu.ravel(), gv.ravel()], axis=1)  # (P, 2)


def _sample(img: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at ``x`` (..., 2) (u, v) px; NaN outside the image."""
    shp = x.shape[:-1]
    xf = x.reshape(-1, 2).astype(np.float32)
    # cv2.remap takes maps of at most 32767 rows: sample in blocks.
    out = np.empty(len(xf), np.float32)
    block = 32000 * 16
    for s in range(0, len(xf), block):
        m = xf[s : s + block]
        pad = (-len(m)) % 16
        mp = np.concatenate([m, np.zeros((pad, 2), np.float32)]) if pad else m
        mp = mp.reshape(-1, 16, 2)
        v = cv2.remap(img, mp[..., 0], mp[..., 1], cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)  # fmt: skip
        out[s : s + len(m)] = v.ravel()[: len(m)]
    return out.reshape(shp)


def _normalise(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted zero-mean, unit-variance rows (weights ``w`` sum to 1)."""
    mu = p @ w
    d = p - mu[:, None]
    sd = np.sqrt(np.maximum((d * d) @ w, 1e-12))
    return d / sd[:, None]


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
        sv = np.linalg.svd(sol, compute_uv=False)
        fine = (sv[:, 1] > 0.5) & (sv[:, 0] < 2.0) & (np.linalg.det(sol) > 0)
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
    block: int = 4096,
    **kw,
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
    block : int
        Matches per batch (memory: about 10 kB per match at radius 7).
    **kw
        ``radius`` (patches of (2 radius + 1)^2 px, Gaussian-weighted with sigma
        ``radius``; default 7), ``iterations`` (Gauss-Newton steps, fixed; 12),
        ``max_move_px`` (2) and ``min_ncc`` (0.8), the acceptance of ``PatchAlignment.ok``.

    Returns
    -------
    PatchAlignment
    """
    cam_a = np.asarray(cam_a, np.int64)
    cam_b = np.asarray(cam_b, np.int64)
    xy_a = np.asarray(xy_a, np.float64).reshape(-1, 2)
    xy_b = np.asarray(xy_b, np.float64).reshape(-1, 2)
    n = len(xy_a)
    L0 = np.tile(np.eye(2), (n, 1, 1)) if linear0 is None else np.asarray(linear0, np.float64)
    out_xy, out_L = xy_b.copy(), L0.copy()
    out_ncc, out_ok = np.full(n, np.nan), np.zeros(n, bool)
    order = np.lexsort((cam_a, cam_b))  # few target images per batch
    for s in range(0, n, block):
        i = order[s : s + block]
        r = _align_block(image, cam_a[i], xy_a[i], cam_b[i], xy_b[i], L0[i], **kw)
        out_xy[i], out_L[i], out_ncc[i], out_ok[i] = r.xy_px, r.linear, r.ncc, r.ok
    return PatchAlignment(out_xy, out_L, out_ncc, out_ok)


def _align_block(
    image: Callable[[int], np.ndarray],
    cam_a: np.ndarray,
    xy_a: np.ndarray,
    cam_b: np.ndarray,
    xy_b: np.ndarray,
    linear0: np.ndarray,
    *,
    radius: int = 7,
    iterations: int = 12,
    max_move_px: float = 2.0,
    min_ncc: float = 0.8,
) -> PatchAlignment:
    """One batch of ``align_patches``."""
    cam_a = np.asarray(cam_a, np.int64)
    cam_b = np.asarray(cam_b, np.int64)
    xy_a = np.asarray(xy_a, np.float64)
    xy_b = np.asarray(xy_b, np.float64)
    n = len(xy_a)
    u = _grid(radius)  # (P, 2)
    P = len(u)
    w = np.exp(-0.5 * (u * u).sum(1) / radius**2)
    w = (w / w.sum()).astype(np.float32)
    u32 = u.astype(np.float32)
    # Template and its gradient, from a patch one pixel wider (central differences).
    side = 2 * radius + 1
    big = _grid(radius + 1)
    T = np.empty((n, P), np.float32)
    Tu = np.empty((n, P), np.float32)
    Tv = np.empty((n, P), np.float32)
    for c in np.unique(cam_a):
        s = np.flatnonzero(cam_a == c)
        tb = _sample(image(int(c)), xy_a[s, None, :] + big[None]).reshape(
            len(s), side + 2, side + 2
        )
        T[s] = tb[:, 1:-1, 1:-1].reshape(len(s), P)
        Tu[s] = 0.5 * (tb[:, 1:-1, 2:] - tb[:, 1:-1, :-2]).reshape(len(s), P)
        Tv[s] = 0.5 * (tb[:, 2:, 1:-1] - tb[:, :-2, 1:-1]).reshape(len(s), P)
    valid = np.isfinite(T).all(1) & np.isfinite(Tu).all(1) & np.isfinite(Tv).all(1)
    T = np.where(valid[:, None], T, 0.0)
    Tu = np.where(valid[:, None], Tu, 0.0)
    Tv = np.where(valid[:, None], Tv, 0.0)
    mu = T @ w
    sd = np.sqrt(np.maximum(((T - mu[:, None]) ** 2) @ w, 1e-12))
    Tn = (T - mu[:, None]) / sd[:, None]
    Tu, Tv = Tu / sd[:, None], Tv / sd[:, None]
    # Steepest-descent images of p = (a11, a12, a21, a22, tu, tv) at the identity.
    SD = np.stack([Tu * u32[:, 0], Tu * u32[:, 1], Tv * u32[:, 0], Tv * u32[:, 1], Tu, Tv], 2)
    H = np.matmul(SD.transpose(0, 2, 1) * w, SD).astype(np.float64)
    del SD
    # Texture: the translation block's smaller eigenvalue (unit-variance patch).
    texture = np.linalg.eigvalsh(H[:, 4:, 4:])[:, 0]
    valid &= texture > 1e-3
    Hreg = H + 1e-9 * np.eye(6)
    Hinv = np.linalg.inv(np.where(valid[:, None, None], Hreg, np.eye(6)))
    L = np.array(linear0, np.float64)
    t = xy_b.copy()
    e = np.zeros((n, P), np.float32)
    active = valid.copy()
    for _ in range(iterations):
        x = np.stack(
            [L[:, 0, :1] * u[:, 0] + L[:, 0, 1:] * u[:, 1] + t[:, :1],
             L[:, 1, :1] * u[:, 0] + L[:, 1, 1:] * u[:, 1] + t[:, 1:]], axis=2,
        )  # fmt: skip
        Iw = np.empty((n, P), np.float32)
        for c in np.unique(cam_b):
            s = np.flatnonzero(cam_b == c)
            Iw[s] = _sample(image(int(c)), x[s])
        inside = np.isfinite(Iw).all(1)
        valid &= inside
        Iw = np.where(valid[:, None], Iw, 0.0)
        e = _normalise(Iw, w) - Tn
        ew = e * w
        gu, gv = Tu * ew, Tv * ew
        g = np.stack([gu @ u32[:, 0], gu @ u32[:, 1], gv @ u32[:, 0], gv @ u32[:, 1],
                      gu.sum(1), gv.sum(1)], axis=1).astype(np.float64)  # fmt: skip
        dp = np.matmul(Hinv, g[:, :, None])[:, :, 0]
        dp[~(valid & active)] = 0.0
        D = np.eye(2) + dp[:, :4].reshape(n, 2, 2)
        Dinv = np.linalg.inv(D)
        L = L @ Dinv
        t = t - np.matmul(L, dp[:, 4:, None])[:, :, 0]
        # A patch stops once its step is below 1e-4 px (the result of each patch does not
        # depend on the batch it is in).
        active &= np.abs(dp[:, 4:]).max(1) >= 1e-4
        if not active.any():
            break
    ncc = np.where(valid, 1.0 - 0.5 * ((e * e) @ w), np.nan)
    sv = np.linalg.svd(L, compute_uv=False)
    move = np.linalg.norm(t - xy_b, axis=1)
    ok = (
        valid
        & (ncc >= min_ncc)
        & (move <= max_move_px)
        & (sv[:, 1] >= 0.5)
        & (sv[:, 0] <= 2.0)
        & np.isfinite(t).all(1)
    )
    return PatchAlignment(np.where(ok[:, None], t, xy_b), L, ncc, ok)
