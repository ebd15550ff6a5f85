"""The refine stage (pipeline/stages/refine.py): what it hands the refinement."""

from __future__ import annotations

import numpy as np
import pytest

import pipeline.stages.refine as stage_refine
from pipeline.config import load_config
from pipeline.frontend.store import Store
from pipeline.io.work_files import load_work_file
from pipeline.stages.common import load_features
from pipeline.stages.run import run_stage
from pipeline.stages.workdir import STAGES, WorkDir
from tests.pipeline.frontend_data import make_room_dataset


@pytest.fixture(scope="module")
def front_end(tmp_path_factory):
    """A room dataset run through the stages before refine (about 2 s)."""
    d = tmp_path_factory.mktemp("room")
    make_room_dataset(d / "room", yaws_deg=[0, 25, 50, 75, 100])
    wd = WorkDir(d / "out")
    wd.root.mkdir()
    wd.save_json(
        "inputs",
        {
            "dataset_dir": str(d / "room"),
            "cameras": str(d / "room" / "cameras.yaml"),
            "ground_truth": None,
            "num_cameras": 5,
            "camnet_version": "test",
        },
    )
    cfg = load_config()
    for stage in STAGES[: STAGES.index("refine")]:
        run_stage(wd, stage, cfg)
    return wd


def _refine_inputs(wd, monkeypatch, overrides):
    """The arguments of each ``refine_component`` call of one refine stage run."""
    calls = []
    orig = stage_refine.refine_component

    def spy(*args):
        calls.append(args)
        return orig(*args)

    monkeypatch.setattr(stage_refine, "refine_component", spy)
    (wd.root / "refine.json").unlink(missing_ok=True)
    run_stage(wd, "refine", load_config(overrides=overrides))
    assert calls
    return calls


def test_observation_sigma_is_the_tracks_keypoint_size_to_the_power(front_end, monkeypatch):
    wd = front_end
    over = ["refine.observation_sigma=scale", "refine.observation_sigma_power=0.5"]
    args = _refine_inputs(wd, monkeypatch, over)[0]
    obs_camera, obs_keypoint, obs_sigma = args[7], args[9], args[13]
    with Store(wd.store_path) as s:
        feats = load_features(load_work_file(wd, "features"), s)
    size = np.array([feats[c].sizes_px[k] for c, k in zip(obs_camera, obs_keypoint, strict=True)])
    assert np.all(size > 0) and len(np.unique(size)) > 10
    np.testing.assert_array_equal(obs_sigma, size**0.5)
    refined = wd.load_json("refine")["components"][0]
    assert refined["accepted"], refined["reason"]
    assert any("weighted by their sigma factors" in n for n in refined["notes"])


def test_uniform_passes_no_sigma(front_end, monkeypatch):
    args = _refine_inputs(front_end, monkeypatch, ["refine.observation_sigma=uniform"])[0]
    assert args[13] is None
    notes = front_end.load_json("refine")["components"][0]["notes"]
    assert not any("sigma factors" in n for n in notes)
