"""Identical and near-identical images: one image given to two cameras.

A copy of one camera's image under another camera's id passes every two-view test
(thousands of inliers, zero residual tilt) and makes a confident, wrong edge: the copy
gets the other camera's view with its own gravity, and the error pulls the whole network
(issue 10, QA: a copy gave a yaw 19.5 deg off with a sigma of 0.07 deg and moved every
other camera by 2 deg). So such pairs are found before matching, and both cameras are
left out with a reason naming the other:

- *identical*: the same SHA-256 of the image file's bytes;
- *near-identical*: the RMS grey-level difference of the two images, each reduced to a
  ``THUMBNAIL_PX`` thumbnail by area averaging, at most ``max_rms_grey`` (a re-encoded
  or resized copy). Two real cameras at different poses differ by tens of grey levels
  (parallax and a different view); independent pixel noise of sigma ``s`` averages down
  to about ``s / 10 * sqrt(2)`` on the thumbnail of a 320 x 240 image.

The near-identical test compares every pair through one matrix product
(``|a - b|^2 = |a|^2 + |b|^2 - 2 a.b``), up to ``NEAR_MAX_IMAGES`` images; above, only
identical files are found (a warning says so).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["NEAR_MAX_IMAGES", "THUMBNAIL_PX", "DuplicatePair", "find_duplicates", "thumbnail"]

logger = logging.getLogger(__name__)

#: Thumbnail size (width, height) of the near-identical test, pixels.
THUMBNAIL_PX = (32, 24)
#: Most images the near-identical test compares pairwise (all pairs: O(n^2)).
NEAR_MAX_IMAGES = 3000


@dataclass(frozen=True)
class DuplicatePair:
    """Two images that are one image.

    Attributes
    ----------
    a, b : int
        Indices of the two images (``a < b``).
    kind : str
        ``"identical"`` (same file content) or ``"near-identical"``.
    rms_grey : float
        RMS grey-level difference of the thumbnails (0 for identical files).
    """

    a: int
    b: int
    kind: str
    rms_grey: float


def thumbnail(gray: np.ndarray) -> np.ndarray:
    """The ``THUMBNAIL_PX`` area-averaged thumbnail of a grey image, float32 (grey levels).

    >>> thumbnail(np.full((240, 320), 7, np.uint8)).shape, float(thumbnail(np.full((9, 9), 7, np.uint8)).max())
    ((24, 32), 7.0)
    """
    return cv2.resize(gray, THUMBNAIL_PX, interpolation=cv2.INTER_AREA).astype(np.float32)


def find_duplicates(
    sha256: list[str | None], thumbs: list[np.ndarray | None], max_rms_grey: float
) -> list[DuplicatePair]:
    """Pairs of images that are identical files or near-identical thumbnails.

    Parameters
    ----------
    sha256 : list of str or None
        Content hash per image (None: no image).
    thumbs : list of (24, 32) float32 or None
        ``thumbnail`` per image (None: not compared).
    max_rms_grey : float
        Largest RMS thumbnail difference of a near-identical pair, grey levels (0: only
        identical files).

    Returns
    -------
    list of DuplicatePair
        Sorted by ``(a, b)``; an identical pair is not listed again as near-identical.

    Examples
    --------
    >>> t = [np.zeros((24, 32), np.float32), np.full((24, 32), 0.5, np.float32),
    ...      np.full((24, 32), 90.0, np.float32)]
    >>> [(p.a, p.b, p.kind) for p in find_duplicates(["x", "y", "x"], t, 1.0)]
    [(0, 1, 'near-identical'), (0, 2, 'identical')]
    """
    pairs: dict[tuple[int, int], DuplicatePair] = {}
    first: dict[str, int] = {}
    for i, h in enumerate(sha256):
        if h is None:
            continue
        if h in first:
            pairs[(first[h], i)] = DuplicatePair(first[h], i, "identical", 0.0)
        else:
            first[h] = i
    idx = [i for i, t in enumerate(thumbs) if t is not None]
    if max_rms_grey > 0 and len(idx) > 1:
        if len(idx) > NEAR_MAX_IMAGES:
            logger.warning(
                "%d images: the near-identical image test runs up to %d; only identical "
                "files were looked for",
                len(idx),
                NEAR_MAX_IMAGES,
            )
        else:
            X = np.stack([thumbs[i].ravel() for i in idx]).astype(np.float64)
            sq = np.einsum("ij,ij->i", X, X)
            d2 = (sq[:, None] + sq[None, :] - 2.0 * (X @ X.T)) / X.shape[1]
            ia, ib = np.nonzero(np.triu(d2 <= max_rms_grey**2, k=1))
            for a, b in zip(ia.tolist(), ib.tolist(), strict=True):
                key = (idx[a], idx[b])
                if key not in pairs:
                    rms = float(np.sqrt(max(d2[a, b], 0.0)))
                    pairs[key] = DuplicatePair(key[0], key[1], "near-identical", rms)
    return [pairs[k] for k in sorted(pairs)]
