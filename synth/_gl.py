"""Headless OpenGL set-up for pyrender: the one place that touches the GL platform.

Two known traps are handled here, once, before pyrender is imported:

- ``PYOPENGL_PLATFORM`` must be set before anything imports ``OpenGL``. We set it to
  ``egl`` (Mesa's software renderer on machines without a GPU) unless the user has
  set it, and fall back to ``osmesa`` when no EGL library can be found.
- pyrender 0.1.45 uses ``np.infty``, which NumPy 2 removed (scene bounds and shadows
  crash). We restore the alias ``np.infty = np.inf``. Deviation: this patches the
  ``numpy`` module namespace for the whole process; it only adds the removed name
  back with its old meaning, so no other code can observe a change.

Import pyrender through :func:`import_pyrender`, never directly.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import sys

import numpy as np

__all__ = ["GL_PLATFORM_ENV", "import_pyrender", "select_platform"]

logger = logging.getLogger(__name__)

GL_PLATFORM_ENV = "PYOPENGL_PLATFORM"


def select_platform() -> str:
    """Set ``PYOPENGL_PLATFORM`` if unset (``egl``, else ``osmesa``); return its value.

    Has no effect once ``OpenGL`` is imported with another platform; that case is
    logged, because pyrender then cannot make an offscreen context.
    """
    current = os.environ.get(GL_PLATFORM_ENV)
    if current:
        return current
    if "OpenGL" in sys.modules:
        logger.warning(
            "OpenGL was imported before %s was set; offscreen rendering may fail",
            GL_PLATFORM_ENV,
        )
    platform = "egl"
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa"):
        platform = "osmesa"
        logger.info("no EGL library found; using OSMesa for offscreen rendering")
    os.environ[GL_PLATFORM_ENV] = platform
    return platform


def _patch_numpy_infty() -> None:
    if "infty" not in np.__dict__:
        np.inf = np.inf  # pyrender 0.1.45 on NumPy >= 2 (module docstring)


def import_pyrender():
    """Select the GL platform, patch NumPy for pyrender, and return the pyrender module."""
    select_platform()
    _patch_numpy_infty()
    import pyrender

    return pyrender


select_platform()
_patch_numpy_infty()
