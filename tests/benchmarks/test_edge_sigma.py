"""benchmarks/edge_sigma.py: z of the verified edges from a work folder (hand-made files)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks.edge_sigma import edge_z


def test_edge_z_of_a_hand_made_work_folder(tmp_path):
    # Three cameras at yaws 0, 10, 30 deg; edges err by +0.1, -0.2, +0.3 deg with sigmas
    # 0.1, 0.1, 0.3 deg (honest) and 0.01 deg (two-view): z = 1, -2, 1 and 10, -20, 30.
    yaw = {"a": 0.0, "b": 10.0, "c": 30.0}
    (tmp_path / "truth.json").write_text(
        json.dumps({"cameras": [{"id": k, "yaw_deg": v} for k, v in yaw.items()]})
    )
    kept = []
    for (s, t), e, sig in zip(
        [("a", "b"), ("b", "c"), ("a", "c")], (0.1, -0.2, 0.3), (0.1, 0.1, 0.3), strict=True
    ):
        kept.append(
            {
                "source": s,
                "target": t,
                "eta_rad": math.radians(yaw[s] - yaw[t] + e),
                "eta_sigma_rad": math.radians(sig),
                "eta_sigma_two_view_rad": math.radians(0.01),
                "inliers": 100,
            }
        )
    (tmp_path / "edges.json").write_text(json.dumps({"kept": kept, "dropped": []}))
    pairs = [dict(k, ok=True, stage="two_view") for k in kept]
    (tmp_path / "two_view.json").write_text(json.dumps({"pairs": pairs}))
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "verify.json").write_text(json.dumps({}))
    s = edge_z(tmp_path, tmp_path / "truth.json")
    z = s["err_rad"] / s["sigma_rad"]
    assert z.tolist() == pytest.approx([1.0, -2.0, 1.0])
    assert (s["err_rad"] / s["sigma_two_view_rad"]).tolist() == pytest.approx([10, -20, 30])
    assert (s["pairs"], s["reached_two_view"], s["kept"]) == (3, 3, 3)
    # Per-camera offsets explain all of a triangle's errors but its closure (-0.4 deg).
    assert np.isfinite(s["z_cycle_space"]) and s["z_cycle_space"] > 0
