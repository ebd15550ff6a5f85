"""Root conftest: applies to doctests of pipeline/ and synth/ as well as to tests/."""

import os

# pyrender reads this when OpenGL is first imported, which doctest collection may do.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
