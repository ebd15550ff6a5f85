"""Synthetic camera networks: layouts, a procedural scene, a headless renderer, datasets.

Importing ``synth`` first selects the headless OpenGL platform (``synth._gl``), so that
pyrender, imported later, gets an offscreen context. ``pipeline`` never imports
``synth`` (except ``camnet render``, lazily); ``synth`` writes exactly the files that
``pipeline.io`` reads.
"""

from synth import _gl  # noqa: F401  (sets PYOPENGL_PLATFORM before OpenGL is imported)
