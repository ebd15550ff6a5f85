"""SQLite store and resumption (pipeline/frontend/store.py, pipeline/stages/workdir.py, pipeline/stages/)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import CamnetConfig, FeaturesConfig, to_mapping
from pipeline.errors import InputError
from pipeline.frontend.features import ImageFeatures
from pipeline.frontend.store import Store, settings_key
from pipeline.io.results import atomic_write_text
from pipeline.stages.run import run_stage
from pipeline.stages.workdir import WorkDir
from tests.pipeline.frontend_data import make_room_dataset

REPO = Path(__file__).resolve().parents[2]


def feats(n: int, detector: str = "sift") -> ImageFeatures:
    rng = np.random.default_rng(n)
    if detector == "sift":
        d = rng.random((n, 128)).astype(np.float32)
    else:
        d = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return ImageFeatures(rng.random((n, 2)) * 100, d, detector, 100, 80, rng.uniform(2, 40, n))


def test_round_trips_keep_dtype_and_values(tmp_path):
    with Store(tmp_path / "s.sqlite") as s:
        for det in ("sift", "orb"):
            f = feats(7, det)
            s.put_features(f"k-{det}", "abc", f, 0.1)
            g = s.get_features(f"k-{det}")
            assert g.detector == det and (g.width_px, g.height_px) == (100, 80)
            assert g.descriptors.dtype == f.descriptors.dtype
            np.testing.assert_array_equal(g.descriptors, f.descriptors)
            np.testing.assert_array_equal(g.keypoints_px, f.keypoints_px)
            assert g.sizes_px.dtype == np.float64
            np.testing.assert_array_equal(g.sizes_px, f.sizes_px)
        m = np.array([[0, 3], [2, 1]], np.int32)
        s.put_matches("m", m, 0.2)
        np.testing.assert_array_equal(s.get_matches("m"), m)
        s.put_two_view("t", {"ok": True, "eta_rad": 0.125, "R": [[1.0, 0.0]]}, 0.3)
        assert s.get_two_view("t") == {"ok": True, "eta_rad": 0.125, "R": [[1.0, 0.0]]}
        assert s.get_features("nope") is None and s.get_matches("nope") is None
        assert (s.hits, s.misses) == (4, 2)
        assert [s.count(t) for t in ("features", "matches", "two_view")] == [2, 1, 1]
        with pytest.raises(ValueError, match="unknown table 'x'; known: features"):
            s.count("x")
    # Persisted across connections.
    with Store(tmp_path / "s.sqlite") as s:
        assert s.count("features") == 2


def test_settings_key_depends_on_every_setting():
    base = settings_key("features", image="ab", features=to_mapping(FeaturesConfig()))
    assert base == settings_key("features", image="ab", features=to_mapping(FeaturesConfig()))
    assert len(base) == 64
    assert base != settings_key("features", image="ac", features=to_mapping(FeaturesConfig()))
    other = to_mapping(FeaturesConfig(max_features=3999))
    assert base != settings_key("features", image="ab", features=other)
    assert base != settings_key("matches", image="ab", features=to_mapping(FeaturesConfig()))
    # Arrays (K, G) key by value.
    assert settings_key("t", K=np.eye(3)) == settings_key("t", K=np.eye(3).tolist())
    assert settings_key("t", K=np.eye(3)) != settings_key("t", K=np.eye(3) * (1 + 1e-12))


#: The features table as stores before FEATURES_CODE_VERSION 2 wrote it (no sizes).
_OLD_FEATURES_TABLE = """
CREATE TABLE features (
    key TEXT PRIMARY KEY, image_sha256 TEXT NOT NULL, detector TEXT NOT NULL,
    width_px INTEGER NOT NULL, height_px INTEGER NOT NULL, keypoints BLOB NOT NULL,
    descriptors BLOB NOT NULL, seconds REAL NOT NULL
);
"""


def test_a_store_without_sizes_is_migrated_and_its_rows_recomputed(tmp_path):
    from pipeline.frontend.store import _to_npy

    p = tmp_path / "camnet.sqlite"
    con = sqlite3.connect(p)
    con.executescript(_OLD_FEATURES_TABLE)
    f = feats(5)
    row = ("old", "abc", "sift", 100, 80, _to_npy(f.keypoints_px), _to_npy(f.descriptors), 0.1)
    con.execute("INSERT INTO features VALUES (?, ?, ?, ?, ?, ?, ?, ?)", row)
    con.commit()
    con.close()
    with Store(p) as s:
        # The old row is kept but never read: a miss, so its features are recomputed.
        assert s.count("features") == 1
        assert s.get_features("old") is None and (s.hits, s.misses) == (0, 1)
        s.put_features("old", "abc", f, 0.2)  # the recomputation replaces it, with sizes
        g = s.get_features("old")
        np.testing.assert_array_equal(g.sizes_px, f.sizes_px)
        assert s.count("features") == 1


def test_features_key_carries_the_code_version(tmp_path, room):
    from pipeline.frontend.features import FEATURES_CODE_VERSION, feature_settings

    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    cam = wd.load_json("features")["cameras"][0]
    settings = feature_settings(FeaturesConfig())
    assert FEATURES_CODE_VERSION == 2
    assert cam["features_key"] == settings_key(
        "features", image=cam["sha256"], features=settings, code=FEATURES_CODE_VERSION
    )
    # What the stage keyed before the sizes (no code version): a different key, so a
    # store written then misses and is recomputed.
    assert cam["features_key"] != settings_key("features", image=cam["sha256"], features=settings)
    with Store(wd.store_path) as s:
        f = s.get_features(cam["features_key"])
    assert np.all(np.isfinite(f.sizes_px) & (f.sizes_px > 0))


def test_corrupt_store_is_refused_with_advice(tmp_path):
    p = tmp_path / "camnet.sqlite"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match=r"not a usable camnet store .*--force"):
        Store(p)


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "r.json"
    atomic_write_text(p, "old")

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(InputError, match=r"cannot write .*r\.json: disk full"):  # one line
        atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]  # no temp left


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    d = tmp_path_factory.mktemp("room")
    make_room_dataset(d, yaws_deg=[0, 25, 50, 75, 100])
    return d


def _workdir(tmp_path, room) -> WorkDir:
    wd = WorkDir(tmp_path / "out")
    wd.root.mkdir()
    wd.save_json(
        "inputs",
        {
            "dataset_dir": str(room),
            "cameras": str(room / "cameras.yaml"),
            "ground_truth": None,
            "num_cameras": 5,
            "camnet_version": "test",
        },
    )
    return wd


def run_features(wd: WorkDir, config: CamnetConfig) -> dict:
    """The features stage on ``wd``; its report (``OUT/reports/features.json``)."""
    run_stage(wd, "features", config)
    return wd.load_stage_report("features")


def run_matching(wd: WorkDir, config: CamnetConfig) -> dict:
    run_stage(wd, "matching", config)
    return wd.load_stage_report("matching")


def _kill_after(wd: WorkDir, stage: str, method: str, n: int, *, inside: bool) -> int:
    """Run ``stage`` in a child that SIGKILLs itself at the n-th call of ``Store.method``.

    ``inside``: kill between the INSERT and the COMMIT of that call's transaction (a torn
    transaction); otherwise right after the call returns (committed).
    """
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(REPO)!r})
        from pipeline.frontend import store
        from pipeline.stages.run import run_stage
        from pipeline.config import CamnetConfig
        from pipeline.stages.workdir import WorkDir
        calls = [0]
        orig_put, orig_method = store.Store._put, store.Store.{method}
        def put(self, sql, params):
            if calls[0] == {n} - 1 and {inside!r}:
                self._conn.execute("BEGIN IMMEDIATE")
                self._conn.execute(sql, params)
                os.kill(os.getpid(), signal.SIGKILL)
            return orig_put(self, sql, params)
        def method(self, *a, **k):
            out = orig_method(self, *a, **k)
            calls[0] += 1
            if calls[0] == {n}:
                os.kill(os.getpid(), signal.SIGKILL)
            return out
        store.Store._put = put
        store.Store.{method} = method
        run_stage(WorkDir({str(wd.root)!r}), {stage!r}, CamnetConfig())
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    return proc.returncode


@pytest.mark.slow
@pytest.mark.parametrize("inside", [False, True])
def test_killed_features_stage_resumes_without_recomputing(tmp_path, room, inside):
    wd = _workdir(tmp_path, room)
    rc = _kill_after(wd, "features", "put_features", 3, inside=inside)
    assert rc == -signal.SIGKILL
    assert not wd.json_exists("features")  # the stage never finished
    # The database is intact; it holds the committed rows only.
    con = sqlite3.connect(wd.store_path)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    stored = con.execute("SELECT COUNT(*) FROM features").fetchone()[0]
    con.close()
    assert stored == (2 if inside else 3)
    report = run_features(wd, CamnetConfig())
    assert (report["computed"], report["from_store"]) == (5 - stored, stored)
    again = run_features(wd, CamnetConfig())
    assert (again["computed"], again["from_store"]) == (0, 5)
    assert [c["status"] for c in wd.load_json("features")["cameras"]] == ["ok"] * 5


@pytest.mark.slow
def test_killed_matching_stage_resumes(tmp_path, room):
    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    rc = _kill_after(wd, "matching", "put_matches", 4, inside=False)
    assert rc == -signal.SIGKILL
    report = run_matching(wd, CamnetConfig())
    assert (report["computed"], report["from_store"]) == (10 - 4, 4)
    pairs = wd.load_json("pairs")["pairs"]
    assert len(pairs) == 10 and all(p["num_matches"] >= 0 for p in pairs)


def test_changed_setting_recomputes_and_force_clears(tmp_path, room):
    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    cfg = CamnetConfig(features=FeaturesConfig(max_features=500))
    r = run_features(wd, cfg)
    assert (r["computed"], r["from_store"]) == (5, 0)
    assert max(c["num_keypoints"] for c in wd.load_json("features")["cameras"]) <= 500
    # Both settings are now stored side by side.
    assert (run_features(wd, CamnetConfig())["computed"], run_features(wd, cfg)["computed"]) == (
        0,
        0,
    )
    # A changed image misses too: its content hash differs.
    img = room / "images" / "cam_02.png"
    original = img.read_bytes()
    try:
        import cv2

        cv2.imwrite(str(img), 255 - cv2.imread(str(img), 0))
        assert run_features(wd, cfg)["computed"] == 1
    finally:
        img.write_bytes(original)
    wd.clear_outputs()
    assert not wd.store_path.exists() and not wd.json_exists("features")
    assert not wd.json_exists("inputs")  # inputs.json is written by each run


def test_matcher_setting_is_in_the_matches_key_and_workers_are_not(tmp_path, room):
    from pipeline.config import MatchingConfig

    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    # The thread count changes neither the features nor their key.
    r = run_features(wd, CamnetConfig(features=FeaturesConfig(workers=1)))
    assert (r["computed"], r["from_store"], r["workers"]) == (0, 5, 1)
    first = run_matching(wd, CamnetConfig())
    assert (first["computed"], first["matcher"]) == (10, "blas")
    blas_pairs = wd.load_json("pairs")["pairs"]
    counts = [p["num_matches"] for p in blas_pairs]
    keys = {p["matches_key"] for p in blas_pairs}
    one = run_matching(wd, CamnetConfig(matching=MatchingConfig(workers=1)))
    assert (one["computed"], one["from_store"], one["workers"]) == (0, 10, 1)
    # Another matcher is another key: recomputed, stored beside the first, same matches.
    cv = run_matching(wd, CamnetConfig(matching=MatchingConfig(matcher="opencv")))
    assert (cv["computed"], cv["from_store"], cv["matcher"]) == (10, 0, "opencv")
    pairs = wd.load_json("pairs")["pairs"]
    assert not keys & {p["matches_key"] for p in pairs}
    with Store(wd.store_path) as s:
        assert s.count("matches") == 20
        for p, q in zip(blas_pairs, pairs, strict=True):
            np.testing.assert_array_equal(
                s.get_matches(p["matches_key"]), s.get_matches(q["matches_key"])
            )
    assert [p["num_matches"] for p in pairs] == counts
    assert sum(counts) > 100


def test_pair_selection_round_trips(tmp_path):
    pairs = np.array([[0, 2], [1, 3]], np.int32)
    sim = np.array([0.25, np.nan])
    image_sim = np.arange(16.0).reshape(4, 4)
    with Store(tmp_path / "s.sqlite") as s:
        s.put_pair_selection("p", pairs, "retrieval", sim, 0.5, image_sim)
        got, method, got_sim, got_image = s.get_pair_selection("p")
        assert method == "retrieval" and got.dtype == np.int32
        np.testing.assert_array_equal(got, pairs)
        np.testing.assert_array_equal(got_sim, sim)  # nan where all-pairs has no similarity
        np.testing.assert_array_equal(got_image, image_sim)
        s.put_pair_selection("q", pairs, "all-pairs", sim, 0.5)
        assert s.get_pair_selection("q")[3] is None
        assert s.get_pair_selection("nope") is None and s.count("pair_selection") == 2


def test_a_store_from_before_the_image_similarity_gains_its_column(tmp_path):
    import sqlite3

    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path)
    conn.execute(
        "CREATE TABLE pair_selection (key TEXT PRIMARY KEY, method TEXT NOT NULL, "
        "pairs BLOB NOT NULL, similarity BLOB NOT NULL, seconds REAL NOT NULL)"
    )
    conn.commit()
    conn.close()
    pairs = np.array([[0, 1]], np.int32)
    with Store(path) as s:
        s.put_pair_selection("p", pairs, "retrieval", np.array([0.5]), 0.1, np.eye(2))
        np.testing.assert_array_equal(s.get_pair_selection("p")[3], np.eye(2))


def test_a_resumed_matching_stage_reads_its_retrieval_from_the_store(tmp_path, room, monkeypatch):
    from pipeline.config import MatchingConfig
    from pipeline.frontend import matching as fm

    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    retrieval = CamnetConfig(matching=MatchingConfig(all_pairs_max_cameras=2, retrieval_top_k=2))
    first = run_matching(wd, retrieval)
    assert (first["pair_selection"], first["selection_from_store"]) == ("retrieval", False)
    pairs = wd.load_json("pairs")["pairs"]

    def no_vocabulary(*a, **k):
        raise AssertionError("the vocabulary was built again")

    monkeypatch.setattr(fm, "bag_of_words", no_vocabulary)
    again = run_matching(wd, retrieval)
    assert again["selection_from_store"] and again["computed"] == 0
    assert wd.load_json("pairs")["pairs"] == pairs
    # A retrieval setting is in the key: another top-k selects again.
    with pytest.raises(AssertionError, match="vocabulary was built again"):
        run_matching(wd, CamnetConfig(matching=MatchingConfig(all_pairs_max_cameras=2)))


def test_the_pair_expansion_adds_the_overlaps_retrieval_missed(tmp_path, room):
    """Top-1 retrieval on the 5-view room finds the chain of neighbours; the expansion
    adds the second neighbours (which overlap) and then the third (which do not, so the
    rounds end), and the two-view stage reads the prefilter rows the expansion stored."""
    from pipeline.config import MatchingConfig

    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())

    def config(rounds):
        return CamnetConfig(
            matching=MatchingConfig(
                all_pairs_max_cameras=2, retrieval_top_k=1, expansion_rounds=rounds
            )
        )

    off = run_matching(wd, config(0))
    chain = [(p["a"], p["b"]) for p in wd.load_json("pairs")["pairs"]]
    assert off["expansion"] == [] and chain == [(0, 1), (1, 2), (2, 3), (3, 4)]
    on = run_matching(wd, config(4))
    pairs = wd.load_json("pairs")["pairs"]
    rounds = {(p["a"], p["b"]): p["selection_round"] for p in pairs}
    assert rounds == {
        **dict.fromkeys(chain, 0),
        (0, 2): 1,
        (1, 3): 1,
        (2, 4): 1,
        (0, 3): 2,
        (1, 4): 2,
    }
    assert [r["new_pairs"] for r in on["expansion"]] == [3, 2, 0]
    assert (on["num_pairs_selected"], on["num_pairs"], on["from_store"]) == (4, 9, 4)
    run_stage(wd, "two_view", config(4))
    two_view = wd.load_stage_report("two_view")
    assert two_view["prefilter_computed"] == 0 and two_view["num_pairs_ok"] >= 6
    # A resumed run repeats the rounds from the store: nothing is matched again.
    again = run_matching(wd, config(4))
    assert again["computed"] == 0 and wd.load_json("pairs")["pairs"] == pairs


def test_a_lost_prefilter_row_does_not_recompute_the_stored_two_view_row(tmp_path, room):
    wd = _workdir(tmp_path, room)
    run_features(wd, CamnetConfig())
    run_matching(wd, CamnetConfig())
    run_stage(wd, "two_view", CamnetConfig())
    first = wd.load_stage_report("two_view")
    assert first["computed"] > 0
    con = sqlite3.connect(wd.store_path)
    rows = [(k, json.loads(p)) for k, p in con.execute("SELECT key, payload FROM two_view")]
    prefilter = [k for k, p in rows if "route" not in p]
    con.executemany("DELETE FROM two_view WHERE key = ?", [(k,) for k in prefilter])
    con.commit()
    con.close()
    run_stage(wd, "two_view", CamnetConfig())
    again = wd.load_stage_report("two_view")
    assert again["prefilter_computed"] == len(prefilter) > 0
    assert (again["computed"], again["from_store"]) == (0, first["computed"])
