"""``camnet bench frontend --matcher-study`` (benchmarks/frontend.py) on the room dataset."""

from __future__ import annotations

import pytest

from tests.pipeline.frontend_data import calibrated_room


@pytest.mark.slow
def test_matcher_study_rows():
    from benchmarks.frontend import STUDY_COLUMNS, matcher_study

    _, run = calibrated_room()
    rows = matcher_study(run.workdir.root, timing_pairs=3)
    by = {(r["method"], r["setting"]): r for r in rows}
    assert all(set(r) <= set(STUDY_COLUMNS) for r in rows)
    # The default matcher is what the run stored; OpenCV's brute force agrees (exact too).
    assert by[("blas", "exact")]["shared_with_exact"] == 1.0
    assert by[("opencv", "exact")]["shared_with_exact"] >= 0.99
    assert by[("blas", "exact")]["matches"] > 100
    assert by[("blas", "exact")]["cpu_ms_per_pair"] > 0
    # FLANN is approximate: one tree and 32 checks loses some exact matches.
    flann = by[("flann-kdtree", "trees=1 checks=32")]
    assert 0.3 < flann["shared_with_exact"] < 1.0 and flann["index_cpu_ms_per_image"] > 0
    pre = [r for r in rows if r["method"] == "pre-emptive"]
    assert len(pre) == 12 and all(r["pairs"] == 15 for r in pre)
    dropped = sum(r.get("stage") == "prefilter" for r in run.workdir.load_json("two_view")["pairs"])
    for r in pre:
        assert 0 <= r["verified_min"] <= r["verified_max"]
        if dropped:
            assert 0 <= r["dropped_min"] <= r["dropped_max"]
            assert 0 <= r["dropped_skipped_at_verified_min"] <= dropped
        else:  # nothing to skip: no figures rather than made-up ones
            assert r["dropped_min"] is None and r["dropped_skipped_at_verified_min"] is None
