"""Batched affine patch alignment (pipeline/refine/patch_align.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.refine.patch_align import align_patches, local_affines


def _texture(shape=(360, 480), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random(shape) * 255).astype(np.float32), (0, 0), 2.0)


#: Target image = the template image warped by x_b = A [x_a; 1].
_A = np.array([[1.06, 0.07, 9.3], [-0.05, 0.96, -6.2]])


@pytest.fixture(scope="module")
def pair():
    a = _texture()
    b = cv2.warpAffine(a, _A, (a.shape[1], a.shape[0]), flags=cv2.INTER_CUBIC)
    rng = np.random.default_rng(1)
    xa = np.c_[rng.uniform(40, 440, 400), rng.uniform(40, 320, 400)]
    return [a, b], xa, xa @ _A[:, :2].T + _A[:, 2]


def test_recovers_the_correspondence_from_a_displaced_start(pair):
    ims, xa, xb = pair
    start = xb + np.random.default_rng(2).normal(0, 0.5, xb.shape)
    n = len(xa)
    r = align_patches(lambda c: ims[c], np.zeros(n, int), xa, np.ones(n, int), start)
    assert r.ok.mean() > 0.95
    err = np.linalg.norm(r.xy_px[r.ok] - xb[r.ok], axis=1)
    assert np.median(err) < 0.03 and np.percentile(err, 95) < 0.08
    assert np.median(np.linalg.norm(start - xb, axis=1)) > 0.4  # it did move them
    np.testing.assert_allclose(np.median(r.linear[r.ok], axis=0), _A[:, :2], atol=2e-3)
    assert np.all(r.ncc[r.ok] > 0.95)


def test_each_match_is_aligned_on_its_own(pair):
    ims, xa, xb = pair
    n = len(xa)
    start = xb + 0.3
    one = align_patches(lambda c: ims[c], np.zeros(n, int), xa, np.ones(n, int), start)
    # Shuffled, and mixed with matches of the reverse direction: the same per match.
    p = np.random.default_rng(3).permutation(n)
    cam_a = np.r_[np.zeros(n, int), np.ones(n, int)]
    mixed = align_patches(
        lambda c: ims[c], cam_a, np.r_[xa[p], xb], 1 - cam_a, np.r_[start[p], xa - 0.3]
    )
    np.testing.assert_allclose(mixed.xy_px[:n], one.xy_px[p], atol=1e-12)
    np.testing.assert_array_equal(mixed.ok[:n], one.ok[p])
    back = mixed.ok[n:]
    assert back.mean() > 0.95  # b -> a lands on a's points
    assert np.median(np.linalg.norm(mixed.xy_px[n:][back] - xa[back], axis=1)) < 0.03


def test_refuses_patches_off_the_image_flat_or_of_another_place(pair):
    ims, xa, xb = pair
    flat = np.full_like(ims[0], 100.0)
    im3 = [ims[0], ims[1], flat]
    cam_a = np.array([0, 2, 0])
    pa = np.array([[3.0, 3.0], [200.0, 150.0], [200.0, 150.0]])  # edge; flat; wrong place
    pb = np.array([xb[0], [200.0, 150.0], [320.0, 60.0]])
    r = align_patches(lambda c: im3[c], cam_a, pa, np.array([1, 1, 1]), pb)
    assert not r.ok.any()
    np.testing.assert_array_equal(r.xy_px, pb)  # not ok: the start is kept


def test_local_affines_fit_the_neighbouring_matches(pair):
    _, xa, xb = pair
    L = local_affines(xa, xb, np.zeros(len(xa), int))
    np.testing.assert_allclose(L, np.broadcast_to(_A[:, :2], L.shape), atol=1e-9)
    few = local_affines(xa[:3], xb[:3], np.zeros(3, int))  # too few: identity
    np.testing.assert_array_equal(few, np.broadcast_to(np.eye(2), (3, 2, 2)))
