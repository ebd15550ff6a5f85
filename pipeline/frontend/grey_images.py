"""The cameras' grey images as float32, smoothed, decoded on demand and kept within a budget.

The patch alignment (``pipeline/refine/patch_align.py``) reads two images per pair of cameras, many times
over: a thread-safe least-recently-used cache keeps the decoded images up to
``max_bytes`` (a set of large photographs is read again rather than held whole).
"""

from __future__ import annotations

import collections
import threading

import cv2
import numpy as np

from pipeline.frontend.features import load_image

__all__ = ["GreyImages"]


class GreyImages:
    """``images(c)``: camera ``c``'s image as float32 grey levels, Gaussian-smoothed.

    Parameters
    ----------
    cams : CameraSet
        Image paths (``cams.cameras[c].image``) and camera ids (named in read errors).
    blur_sigma_px : float
        Smoothing of every image (px; 0: none), the same for all so that an alignment of
        two of them is unbiased.
    max_bytes : int
        Decoded images kept; at least 4 are, whatever their size.
    """

    def __init__(self, cams, blur_sigma_px: float = 1.0, max_bytes: int = 1 << 30):
        self._cams = cams
        self._sigma = float(blur_sigma_px)
        self._max = int(max_bytes)
        self._cache: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._lock = threading.Lock()

    def __call__(self, c: int) -> np.ndarray:
        with self._lock:
            if c in self._cache:
                self._cache.move_to_end(c)
                return self._cache[c]
        cam = self._cams.cameras[c]
        im = load_image(cam.image, camera_id=cam.id).gray.astype(np.float32)
        if self._sigma > 0:
            im = cv2.GaussianBlur(im, (0, 0), self._sigma)
        with self._lock:
            self._cache[c] = im
            while len(self._cache) > 4 and self._bytes() > self._max:
                self._cache.popitem(last=False)
        return im

    def _bytes(self) -> int:
        return sum(a.nbytes for a in self._cache.values())
