"""Compiled inverse compositional affine alignment of one pair's patches
(:mod:`pipeline.refine.patch_align`).

One loop over the matches, each converging on its own (most stop after 3-5 steps): in
numpy the whole batch ran the slowest patch's steps, about 0.1 ms per match on the
48-view ring; here a few microseconds.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["align_pair"]


@numba.njit(cache=True, nogil=True)
def _bilinear(img, x, y):  # pragma: no cover - compiled
    """``img`` at (x, y) = (column, row), bilinear; NaN outside [0, W-1] x [0, H-1]."""
    h, w = img.shape
    if not (x >= 0.0 and y >= 0.0 and x <= w - 1.0 and y <= h - 1.0):
        return np.nan
    x0 = min(int(math.floor(x)), w - 2)
    y0 = min(int(math.floor(y)), h - 2)
    fx = x - x0
    fy = y - y0
    top = (1.0 - fx) * img[y0, x0] + fx * img[y0, x0 + 1]
    bottom = (1.0 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]
    return (1.0 - fy) * top + fy * bottom


@numba.njit(cache=True, nogil=True)
def _warped(img, L, t, du, dv, out):  # pragma: no cover - compiled
    """Samples at ``L [du; dv] + t`` into ``out``, then weighted-normalised in place by
    the caller; returns False when a sample left the image."""
    for p in range(du.shape[0]):
        x = L[0, 0] * du[p] + L[0, 1] * dv[p] + t[0]
        y = L[1, 0] * du[p] + L[1, 1] * dv[p] + t[1]
        v = _bilinear(img, x, y)
        if v != v:
            return False
        out[p] = v
    return True


@numba.njit(cache=True, nogil=True)
def _normalise(p, w):  # pragma: no cover - compiled
    mu = 0.0
    for i in range(p.shape[0]):
        mu += w[i] * p[i]
    var = 0.0
    for i in range(p.shape[0]):
        var += w[i] * (p[i] - mu) ** 2
    sd = math.sqrt(max(var, 1e-12))
    for i in range(p.shape[0]):
        p[i] = (p[i] - mu) / sd
    return sd


@numba.njit(cache=True, nogil=True)
def align_pair(
    img_a, img_b, xa, xb, L0, radius, iterations, out_xy, out_L, out_ncc, out_var
):  # pragma: no cover - compiled
    """Align each patch of ``img_a`` around ``xa[k]`` to ``img_b`` from ``xb[k]``, ``L0[k]``.

    Writes the template centre's position in ``img_b`` (``out_xy``), the warp's linear
    part (``out_L``), the normalised cross-correlation (``out_ncc``; NaN where the patch
    left an image or the template has no texture: the caller's ``ok``) and the variance
    of the position, px^2 per axis (``out_var``): the Gauss-Newton covariance
    ``s^2 sum(w^2) H^-1`` of the translation, with ``s^2`` the weighted mean squared
    residual, carried into image b by the warp.
    """
    side = 2 * radius + 1
    P = side * side
    du = np.empty(P)
    dv = np.empty(P)
    w = np.empty(P)
    ws = 0.0
    for i in range(side):
        for j in range(side):
            p = i * side + j
            du[p] = j - radius
            dv[p] = i - radius
            w[p] = math.exp(-0.5 * (du[p] ** 2 + dv[p] ** 2) / radius**2)
            ws += w[p]
    w2 = 0.0
    for p in range(P):
        w[p] /= ws
        w2 += w[p] ** 2
    T = np.empty(P)
    Tu = np.empty(P)
    Tv = np.empty(P)
    big = np.empty((side + 2, side + 2))
    SD = np.empty((P, 6))
    H = np.empty((6, 6))
    Iw = np.empty(P)
    g = np.empty(6)
    L = np.empty((2, 2))
    t = np.empty(2)
    for k in range(xa.shape[0]):
        out_xy[k, 0] = xb[k, 0]
        out_xy[k, 1] = xb[k, 1]
        out_L[k] = L0[k]
        out_ncc[k] = np.nan
        out_var[k] = np.nan
        bad = False
        for i in range(side + 2):
            for j in range(side + 2):
                v = _bilinear(img_a, xa[k, 0] + j - radius - 1, xa[k, 1] + i - radius - 1)
                if v != v:
                    bad = True
                big[i, j] = v
        if bad:
            continue
        for i in range(side):
            for j in range(side):
                p = i * side + j
                T[p] = big[i + 1, j + 1]
                Tu[p] = 0.5 * (big[i + 1, j + 2] - big[i + 1, j])
                Tv[p] = 0.5 * (big[i + 2, j + 1] - big[i, j + 1])
        sd = _normalise(T, w)
        for p in range(P):
            Tu[p] /= sd
            Tv[p] /= sd
            SD[p, 0] = Tu[p] * du[p]
            SD[p, 1] = Tu[p] * dv[p]
            SD[p, 2] = Tv[p] * du[p]
            SD[p, 3] = Tv[p] * dv[p]
            SD[p, 4] = Tu[p]
            SD[p, 5] = Tv[p]
        H[:] = 0.0
        for p in range(P):
            for a in range(6):
                for b in range(a, 6):
                    H[a, b] += w[p] * SD[p, a] * SD[p, b]
        for a in range(6):
            for b in range(a):
                H[a, b] = H[b, a]
        # Texture: the translation block's smaller eigenvalue (unit-variance patch).
        tr = H[4, 4] + H[5, 5]
        det = H[4, 4] * H[5, 5] - H[4, 5] ** 2
        if 0.5 * tr - math.sqrt(max(0.25 * tr * tr - det, 0.0)) <= 1e-3:
            continue
        for a in range(6):
            H[a, a] += 1e-9
        Hinv = np.linalg.inv(H)
        L[:, :] = L0[k]
        t[0] = xb[k, 0]
        t[1] = xb[k, 1]
        for _ in range(iterations):
            if not _warped(img_b, L, t, du, dv, Iw):
                bad = True
                break
            _normalise(Iw, w)
            g[:] = 0.0
            for p in range(P):
                e = w[p] * (Iw[p] - T[p])
                for a in range(6):
                    g[a] += SD[p, a] * e
            dp = Hinv @ g
            # Inverse composition: W <- W o dW^-1, dW(u) = (I + D) u + d.
            d00, d01, d10, d11 = 1.0 + dp[0], dp[1], dp[2], 1.0 + dp[3]
            dd = d00 * d11 - d01 * d10
            i00, i01, i10, i11 = d11 / dd, -d01 / dd, -d10 / dd, d00 / dd
            l00 = L[0, 0] * i00 + L[0, 1] * i10
            l01 = L[0, 0] * i01 + L[0, 1] * i11
            l10 = L[1, 0] * i00 + L[1, 1] * i10
            l11 = L[1, 0] * i01 + L[1, 1] * i11
            L[0, 0], L[0, 1], L[1, 0], L[1, 1] = l00, l01, l10, l11
            t[0] -= l00 * dp[4] + l01 * dp[5]
            t[1] -= l10 * dp[4] + l11 * dp[5]
            if max(abs(dp[4]), abs(dp[5])) < 1e-3:
                break
        if bad or not _warped(img_b, L, t, du, dv, Iw):
            continue
        _normalise(Iw, w)
        ssd = 0.0
        for p in range(P):
            ssd += w[p] * (Iw[p] - T[p]) ** 2
        out_xy[k, 0] = t[0]
        out_xy[k, 1] = t[1]
        out_L[k] = L
        out_ncc[k] = 1.0 - 0.5 * ssd
        # trace(L C L^T) / 2, C = the translation block of H^-1.
        c00, c01, c11 = Hinv[4, 4], Hinv[4, 5], Hinv[5, 5]
        tr_ = 0.0
        for r in range(2):
            tr_ += L[r, 0] * (L[r, 0] * c00 + L[r, 1] * c01) + L[r, 1] * (
                L[r, 0] * c01 + L[r, 1] * c11
            )
        out_var[k] = ssd * w2 * 0.5 * tr_
