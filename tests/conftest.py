"""Test tiers, deterministic seeds, and the offscreen-GL probe shared by all tests."""

from __future__ import annotations

import os
import zlib

import numpy as np
import pytest

# Must be set before anything imports OpenGL (pyrender reads it at import).
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

SUITE_SEED = int(os.environ.get("CAMNET_TEST_SEED", "20261214"))


def pytest_addoption(parser):
    parser.addoption(
        "--runslow",
        action="store_true",
        default=False,
        help="also run tests marked slow (rendering, end to end)",
    )


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A generator whose seed derives from the test's node id and the suite seed."""
    return np.random.default_rng([SUITE_SEED, zlib.crc32(request.node.nodeid.encode())])


_GL_PROBE: dict = {}


def offscreen_gl_reason() -> str | None:
    """None if an offscreen GL context can be made, else why not (cached)."""
    if "reason" not in _GL_PROBE:
        try:
            import pyrender

            r = pyrender.OffscreenRenderer(8, 8)
            r.delete()
            _GL_PROBE["reason"] = None
        except Exception as exc:  # any failure to make a context means: skip
            _GL_PROBE["reason"] = f"no offscreen GL context ({type(exc).__name__}: {exc})"
    return _GL_PROBE["reason"]


@pytest.fixture
def require_gl():
    """Skip (with the reason) when no offscreen OpenGL context can be made."""
    reason = offscreen_gl_reason()
    if reason:
        pytest.skip(reason)


@pytest.fixture(scope="session")
def object_ring_small(tmp_path_factory):
    """The first 8 cameras of configs/object_ring_48.yaml, rendered and calibrated once
    per session (tests/synth/object_ring_data.py); skips without offscreen GL."""
    reason = offscreen_gl_reason()
    if reason:
        pytest.skip(reason)
    from tests.synth.object_ring_data import small_object_ring

    return small_object_ring(tmp_path_factory.mktemp("object_ring"))
