"""Local features: detectors, image loading, undistortion, pixel convention (pipeline/frontend/features.py)."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from pipeline.config import FeaturesConfig, load_config
from pipeline.errors import ConfigError, InputError
from pipeline.frontend.features import (
    ImageFeatures,
    descriptor_norm,
    detect_features,
    load_image,
    undistort_points,
)
from tests.pipeline.frontend_data import face_textures, render_room

K = np.array([[240.0, 0.0, 159.5], [0.0, 240.0, 119.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def room_image() -> np.ndarray:
    from pipeline.geometry.gravity import level_from_cam_from_tilt_roll

    G = level_from_cam_from_tilt_roll(np.radians(8.0), 0.0)
    return render_room(K, G, np.array([0.0, 0.0, 1.5]), (320, 240), face_textures(0))


def blobs(centres, shape=(120, 200), sigma_px=3.0) -> np.ndarray:
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    img = np.zeros(shape)
    for cu, cv in centres:
        img += 200.0 * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma_px**2))
    return img.astype(np.uint8)


def test_keypoints_use_the_pixel_centre_convention(rng):
    # CONVENTIONS.md: (0, 0) is the centre of the top-left pixel. Blobs at known sub-pixel
    # centres are found there (OpenCV's default SIFT upscaling is 0.25 px off; see features.py).
    centres = rng.uniform([30, 30], [170, 90], (12, 2))
    errs = []
    for c in centres:
        f = detect_features(blobs([c]), FeaturesConfig())
        d = np.linalg.norm(f.keypoints_px - c, axis=1)
        errs.append(f.keypoints_px[np.argmin(d)] - c)
    errs = np.array(errs)
    assert np.abs(errs.mean(axis=0)).max() < 0.03
    assert np.abs(errs).max() < 0.08
    # The OpenCV default is measurably off: the option matters.
    f = detect_features(blobs([centres[0]]), FeaturesConfig(sift_precise_upscale=False))
    d = f.keypoints_px[np.argmin(np.linalg.norm(f.keypoints_px - centres[0], axis=1))]
    assert 0.15 < (d - centres[0]).mean() < 0.35


def test_sift_rootsift_descriptors(room_image):
    f = detect_features(room_image, FeaturesConfig())
    assert f.detector == "sift" and (f.width_px, f.height_px) == (320, 240)
    assert 300 < f.num_keypoints <= 4000
    assert f.keypoints_px.dtype == np.float64 and f.descriptors.dtype == np.float32
    assert f.descriptors.shape == (f.num_keypoints, 128)
    # RootSIFT: square roots of an L1-normalised vector have unit L2 norm.
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    plain = detect_features(room_image, FeaturesConfig(root_sift=False))
    assert np.linalg.norm(plain.descriptors, axis=1).max() > 10.0
    assert descriptor_norm("sift") == cv2.NORM_L2
    # Inside the image.
    assert (f.keypoints_px >= -0.5).all()
    assert (f.keypoints_px[:, 0] <= 319.5).all() and (f.keypoints_px[:, 1] <= 239.5).all()


@pytest.mark.parametrize(("detector", "dim"), [("orb", 32), ("akaze", 61)])
def test_binary_detectors(room_image, detector, dim):
    f = detect_features(room_image, FeaturesConfig(detector=detector))
    assert f.detector == detector and f.descriptors.dtype == np.uint8
    assert f.descriptors.shape == (f.num_keypoints, dim) and f.num_keypoints > 50
    assert descriptor_norm(detector) == cv2.NORM_HAMMING


def test_max_features_caps_strongest_first(room_image):
    f = detect_features(room_image, FeaturesConfig(max_features=100))
    assert 90 <= f.num_keypoints <= 100
    g = detect_features(room_image, FeaturesConfig(max_features=0))
    assert g.num_keypoints > f.num_keypoints


def test_keypoint_sizes_grow_with_the_blob_scale():
    # KeyPoint.size is proportional to the detection scale: Gaussian blobs of sigma 1.5,
    # 3 and 6 px give sizes in one ratio to sigma (measured 1.72, 1.76, 1.77).
    c = np.array([100.3, 60.7])
    ratios = []
    for sigma in (1.5, 3.0, 6.0):
        f = detect_features(blobs([c], shape=(160, 220), sigma_px=sigma), FeaturesConfig())
        i = np.argmin(np.linalg.norm(f.keypoints_px - c, axis=1))
        ratios.append(f.sizes_px[i] / sigma)
    assert 1.4 < min(ratios) and max(ratios) < 2.2, ratios
    assert max(ratios) / min(ratios) < 1.1, ratios


@pytest.mark.parametrize("detector", ["sift", "orb", "akaze"])
def test_sizes_are_opencvs_in_keypoint_order(room_image, detector):
    from pipeline.frontend.features import make_detector

    cfg = FeaturesConfig(detector=detector)
    f = detect_features(room_image, cfg)
    assert f.sizes_px.shape == (f.num_keypoints,) and f.sizes_px.dtype == np.float64
    assert np.all(np.isfinite(f.sizes_px) & (f.sizes_px > 0))
    kps, _ = make_detector(cfg).detectAndCompute(room_image, None)
    sizes_at: dict = {}  # ORB may put keypoints of two pyramid levels at one position
    for kp in kps:
        sizes_at.setdefault(kp.pt, []).append(np.float32(kp.size))
    for pt, size in zip(f.keypoints_px[:50], f.sizes_px[:50], strict=True):
        assert np.float32(size) in sizes_at[tuple(pt)]
    assert len(np.unique(f.sizes_px)) > 3  # several scales, not one constant


def test_features_without_sizes_hold_nan_and_bad_sizes_are_refused():
    f = ImageFeatures(np.zeros((3, 2)), np.zeros((3, 8), np.uint8), "orb", 4, 4)
    assert f.sizes_px.shape == (3,) and np.isnan(f.sizes_px).all()
    with pytest.raises(ValueError, match=r"sizes_px must have shape \(3,\)"):
        ImageFeatures(np.zeros((3, 2)), np.zeros((3, 8), np.uint8), "orb", 4, 4, np.ones(2))


def test_blank_image_gives_no_features():
    f = detect_features(np.full((60, 80), 128, np.uint8), FeaturesConfig())
    assert f.num_keypoints == 0 and f.descriptors.shape == (0, 128)
    assert f.sizes_px.shape == (0,)


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"gray must be a \(H, W\) uint8 image"):
        detect_features(np.zeros((4, 4, 3), np.uint8), FeaturesConfig())
    with pytest.raises(ConfigError, match=r"features.detector: 'surf' is not one of 'sift'"):
        load_config(overrides=["features.detector=surf"])
    with pytest.raises(ValueError, match=r"descriptors must have shape \(2, D\)"):
        ImageFeatures(np.zeros((2, 2)), np.zeros((3, 8)), "orb", 4, 4)


def test_load_image_hash_and_errors(tmp_path, room_image):
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), room_image)
    img = load_image(p, camera_id="c1")
    assert img.sha256 == hashlib.sha256(p.read_bytes()).hexdigest()
    assert (img.width_px, img.height_px) == (320, 240)
    np.testing.assert_array_equal(img.gray, room_image)
    # JPEG and colour images load as grey.
    j = tmp_path / "b.jpg"
    cv2.imwrite(str(j), cv2.cvtColor(room_image, cv2.COLOR_GRAY2BGR))
    assert load_image(j).gray.shape == (240, 320)
    with pytest.raises(InputError, match=r"camera 'c1': image file .*missing.png does not exist"):
        load_image(tmp_path / "missing.png", camera_id="c1")
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    with pytest.raises(InputError, match=r"camera 'c2': image file .*corrupt.png is corrupt"):
        load_image(bad, camera_id="c2")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty.png is corrupt or not an image .*\(0 bytes\)"):
        load_image(empty, camera_id="c3")
    with pytest.raises(InputError, match=r"camera 'c4': image file .* does not exist"):
        load_image(tmp_path, camera_id="c4")  # a folder is not an image file


def test_undistort_round_trip_and_identity(rng):
    d = np.array([-0.25, 0.08, 0.001, -0.0015, -0.01])
    X = np.column_stack([rng.uniform(-0.6, 0.6, (50, 2)), np.ones(50)])
    ideal = X[:, :2] * K[0, 0] + K[:2, 2]
    distorted, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, d)
    out = undistort_points(distorted.reshape(-1, 2), K, d)
    np.testing.assert_allclose(out, ideal, atol=1e-6)
    # Distortion moves the points (two-sided: the test would catch a no-op).
    assert np.abs(distorted.reshape(-1, 2) - ideal).max() > 5.0
    # No distortion: the same points, as a copy.
    p = rng.uniform(0, 300, (5, 2))
    for none in (None, (), np.zeros(5)):
        q = undistort_points(p, K, none)
        np.testing.assert_array_equal(q, p)
        assert q is not p
    assert undistort_points(np.zeros((0, 2)), K, d).shape == (0, 2)


def test_unreadable_image_names_camera_and_file(tmp_path, monkeypatch, room_image):
    # Root reads any file, so the permission error is simulated at the read.
    from pathlib import Path

    p = tmp_path / "locked.png"
    cv2.imwrite(str(p), room_image)

    def deny(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", deny)
    with pytest.raises(
        InputError,
        match=r"camera 'c9': image file .*locked.png cannot be read "
        r"\(Permission denied\)",
    ):
        load_image(p, camera_id="c9")


def test_detection_in_threads_is_deterministic(room_image):
    # The features stage detects images in parallel threads: the result must not
    # depend on that (nor on which thread runs first).
    from concurrent.futures import ThreadPoolExecutor

    cfg = FeaturesConfig(max_features=800)
    imgs = [room_image, np.ascontiguousarray(room_image[:, ::-1]), room_image]
    seq = [detect_features(g, cfg) for g in imgs]
    with ThreadPoolExecutor(3) as pool:
        par = list(pool.map(lambda g: detect_features(g, cfg), imgs))
    for a, b in zip(seq, par, strict=True):
        assert a.num_keypoints > 300
        np.testing.assert_array_equal(a.keypoints_px, b.keypoints_px)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_feature_settings_leave_out_only_the_thread_count():
    import dataclasses

    from pipeline.frontend.features import feature_settings

    s = feature_settings(FeaturesConfig(workers=3))
    not_in_key = {"workers", "duplicate_max_rms_grey"}  # neither changes the features
    assert set(s) == {f.name for f in dataclasses.fields(FeaturesConfig)} - not_in_key
    assert s == feature_settings(FeaturesConfig())
    assert s != feature_settings(FeaturesConfig(max_features=10))


def test_low_texture_images_are_detected_again_at_the_lower_threshold(room_image):
    # An image starved of keypoints at sift_contrast_threshold gets the strongest
    # sift_min_features at sift_min_contrast_threshold: the first pass's keypoints and more.
    faint = (room_image.astype(np.float64) * 0.3 + 110).astype(np.uint8)
    once = detect_features(faint, FeaturesConfig(sift_min_features=0))
    cfg = FeaturesConfig(sift_min_features=400)
    again = detect_features(faint, cfg)
    assert 20 < once.num_keypoints < 200
    assert again.num_keypoints == 400
    d = np.linalg.norm(once.keypoints_px[:, None] - again.keypoints_px[None], axis=2)
    assert np.mean(d.min(axis=1) < 0.05) > 0.9
    # An image with enough keypoints is detected once, as before.
    rich = detect_features(room_image, FeaturesConfig(sift_min_features=0))
    same = detect_features(room_image, FeaturesConfig(sift_min_features=400))
    assert rich.num_keypoints > 400
    np.testing.assert_array_equal(rich.keypoints_px, same.keypoints_px)
    # Off when the lower threshold is not lower.
    off = detect_features(
        faint, FeaturesConfig(sift_min_features=400, sift_min_contrast_threshold=0.02)
    )
    np.testing.assert_array_equal(off.keypoints_px, once.keypoints_px)


@pytest.mark.parametrize("contrast", [0.3, 0.45, 1.0])
def test_low_texture_pass_first_gives_the_same_features_in_fewer_detections(
    room_image, monkeypatch, contrast
):
    # The images of a low-texture set mostly need SIFT's second pass; run first, it
    # replaces both passes where the first's answer cannot matter (features.py _sift_passes).
    import pipeline.frontend.features as F

    img = (room_image.astype(np.float64) * contrast + 128 * (1 - contrast)).astype(np.uint8)
    cfg = FeaturesConfig(sift_min_features=400)
    calls = []
    make = F.make_detector

    def counted(config, *, low_texture=False):
        calls.append(low_texture)
        return make(config, low_texture=low_texture)

    monkeypatch.setattr(F, "make_detector", counted)
    a = detect_features(img, cfg)
    first_only = calls == [False]
    calls.clear()
    b = detect_features(img, cfg, low_texture_first=True)
    np.testing.assert_array_equal(a.keypoints_px, b.keypoints_px)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.sizes_px, b.sizes_px)
    if first_only:  # rich enough: the low pass tried, then the first as before
        assert a.num_keypoints > 400 and calls == [True, False]
    else:  # starved: one detection instead of two (OpenCV keeps ties at the cap)
        assert 400 <= a.num_keypoints <= 402 and calls == [True]
