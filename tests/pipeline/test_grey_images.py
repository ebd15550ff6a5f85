"""The decoded grey images of the patch alignment (pipeline/frontend/grey_images.py)."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.frontend.grey_images import GreyImages
from tests.pipeline.frontend_data import make_room_dataset


def test_smoothed_float_images_kept_within_the_budget(tmp_path):
    cams, _ = make_room_dataset(tmp_path / "room", yaws_deg=[0, 20, 40, 60, 80, 100])
    raw = cv2.imread(str(cams.cameras[2].image), cv2.IMREAD_GRAYSCALE)
    images = GreyImages(cams, blur_sigma_px=1.0, max_bytes=1)  # holds the minimum, 4
    im = images(2)
    assert im.dtype == np.float32 and im.shape == raw.shape
    np.testing.assert_allclose(im, cv2.GaussianBlur(raw.astype(np.float32), (0, 0), 1.0))
    for c in range(6):
        images(c)
    assert list(images._cache) == [2, 3, 4, 5]  # least recently used out first
    assert images(5) is images(5)  # kept ones are not read again
    sharp = GreyImages(cams, blur_sigma_px=0.0)(2)
    np.testing.assert_array_equal(sharp, raw.astype(np.float32))
