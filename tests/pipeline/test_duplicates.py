"""One image given to two cameras (pipeline/frontend/duplicates.py and the features stage)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from pipeline.cli.main import main
from pipeline.frontend.duplicates import find_duplicates, thumbnail
from tests.pipeline.frontend_data import calibrated_room


def test_identical_and_near_identical_pairs_hand_worked():
    base = np.zeros((24, 32), np.float32)
    thumbs = [base, base + 1.5, base + 4.0, None]
    pairs = find_duplicates(["h0", "h1", "h2", "h0"], thumbs, 2.0)
    assert [(p.a, p.b, p.kind) for p in pairs] == [(0, 1, "near-identical"), (0, 3, "identical")]
    assert pairs[0].rms_grey == pytest.approx(1.5, abs=1e-4)
    assert [(p.a, p.b) for p in find_duplicates(["a", "b", "c", None], thumbs, 0.0)] == []
    assert [(p.a, p.b) for p in find_duplicates(["a", "b", "c", None], thumbs, 3.0)] == [
        (0, 1),
        (1, 2),
    ]


def test_different_views_of_the_room_are_far_apart_and_a_jpeg_copy_is_close():
    """The threshold's margin, measured on the room dataset (325 x 240 px renders)."""
    dataset, _ = calibrated_room()
    grays = [
        cv2.imread(str(dataset / "images" / f"cam_{i:02d}.png"), cv2.IMREAD_GRAYSCALE)
        for i in range(6)
    ]
    thumbs = [thumbnail(g) for g in grays]
    ok, buf = cv2.imencode(".jpg", grays[2], [cv2.IMWRITE_JPEG_QUALITY, 85])
    jpeg = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    rms_copy = float(np.sqrt(np.mean((thumbnail(jpeg) - thumbs[2]) ** 2)))
    rms_views = [
        float(np.sqrt(np.mean((thumbs[i] - thumbs[j]) ** 2)))
        for i in range(6)
        for j in range(i + 1, 6)
    ]
    # Measured: the JPEG copy ~0.2 grey levels, the closest two views (25 deg apart) > 10.
    assert 0.0 < rms_copy < 1.0 and min(rms_views) > 10.0


@pytest.mark.parametrize("kind", ["identical", "near-identical"])
def test_a_copy_under_another_id_leaves_both_cameras_out_with_a_reason(tmp_path, capsys, kind):
    """QA: a copy of cam_02's image given to cam_05 got a yaw 19.5 deg off, silently."""
    dataset, run = calibrated_room()
    ds, out = tmp_path / "dataset", tmp_path / "out"
    shutil.copytree(dataset, ds)
    shutil.copytree(run.workdir.root, out)  # resumes from the store
    src = ds / "images" / "cam_02.png"
    if kind == "identical":
        shutil.copy2(src, ds / "images" / "cam_05.png")
    else:  # the copy re-encoded with +-1 grey level of noise: another file, one image
        g = cv2.imread(str(src), cv2.IMREAD_GRAYSCALE).astype(np.int16)
        g += np.random.default_rng(5).integers(-1, 2, g.shape).astype(np.int16)
        cv2.imwrite(str(ds / "images" / "cam_05.png"), np.clip(g, 0, 255).astype(np.uint8))
    argv = ["calibrate", str(ds), "--out", str(out), "--set", "report.plots=false"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "result.json").read_text())
    cams = {c["id"]: c for c in result["cameras"]}
    for me, other in (("cam_02", "cam_05"), ("cam_05", "cam_02")):
        assert cams[me]["status"] == "rejected" and cams[me]["yaw_deg"] is None
        assert f"camera {other!r}'s image" in cams[me]["reason"]
        assert ("same file content" if kind == "identical" else "near-identical") in (
            cams[me]["reason"]
        )
        assert f"{me}: rejected: camera {me!r}: image" in printed
    assert not any({e["source"], e["target"]} & {"cam_02", "cam_05"} for e in result["edges"])
    est = [c for c in result["cameras"] if c["status"] == "estimated"]
    assert len(est) == 4
    # The others are not pulled off (the QA saw 2 deg): the 4 left measured 0.12 deg max.
    assert max(abs(c["yaw_error_aligned_deg"]) for c in est) < 0.5
