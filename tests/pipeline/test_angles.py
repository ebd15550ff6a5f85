"""Pins CONVENTIONS.md "Angles": wrap into [-pi, pi) and x = wrap(x) + 2 pi q(x)."""

import numpy as np
import pytest

from pipeline.geometry.angles import TWO_PI, q, wrap


@pytest.mark.parametrize(
    "x, wrapped, k",
    [
        (0.0, 0.0, 0),
        (np.pi, -np.pi, 1),  # half-open: +pi maps to -pi
        (-np.pi, -np.pi, 0),
        (3 * np.pi / 2, -np.pi / 2, 1),
        (-3 * np.pi / 2, np.pi / 2, -1),
        (7.0, 7.0 - TWO_PI, 1),
        (-20.0, -20.0 + 3 * TWO_PI, -3),
    ],
)
def test_hand_worked_values(x, wrapped, k):
    assert wrap(x) == pytest.approx(wrapped, abs=1e-15)
    assert q(x) == k


def test_decomposition_and_range_on_random_angles(rng):
    x = rng.uniform(-100.0, 100.0, size=10_000)
    w, k = wrap(x), q(x)
    assert w.shape == x.shape and k.dtype == np.int64
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(w + TWO_PI * k, x, atol=1e-12)


def test_wrap_never_returns_plus_pi_from_rounding():
    x = np.nextafter(np.pi, 0.0) + TWO_PI * np.arange(-50, 50)
    assert np.all(wrap(x) < np.pi)


def test_scalar_in_scalar_out():
    assert isinstance(wrap(1.0), float)
    assert isinstance(q(1.0), int)
