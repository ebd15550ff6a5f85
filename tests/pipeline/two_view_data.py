"""Synthetic two-view correspondences for the stage-tier tests of stage 3 (no rendering).

The generator lives in :mod:`benchmarks.two_view` so that the benchmark and the tests
draw pairs the same way; this module re-exports it for the tests.
"""

from __future__ import annotations

from benchmarks.two_view import (
    SyntheticPair,
    default_K,
    make_pair,
    orbit_pair,
    perturb_gravity,
    random_pair,
)

__all__ = [
    "SyntheticPair",
    "default_K",
    "make_pair",
    "orbit_pair",
    "perturb_gravity",
    "random_pair",
]
