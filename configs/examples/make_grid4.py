"""Regenerate the bundled example ``measurements_grid4.json`` and ``truth_grid4.json``.

A 4 x 4 grid of cameras (row-major ids ``c<row><col>``), true yaws uniform in
[-pi, pi) with the anchor ``c00`` at 0, and noise uniform in [-5, 5] deg on every
measurement ``eta = wrap(theta_s - theta_t + eps)`` (paper eq. 1), drawn by
``synth.graphs``. One pair is measured a second time from the other side, to show how
``camnet estimate`` merges duplicate and reversed edges. Seeded: the output is the
same on every run::

    .venv/bin/python configs/examples/make_grid4.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.geometry.angles import wrap
from synth.graphs import make_measurements, square_grid

SEED = 20261214
N = 4
NOISE_DEG = 5.0
HERE = Path(__file__).resolve().parent


def main() -> None:
    rng = np.random.default_rng(SEED)
    ids = tuple(f"c{r}{c}" for r in range(N) for c in range(N))
    graph, truth = make_measurements(
        square_grid(n=N), rng=rng, eps_bar=np.deg2rad(NOISE_DEG), camera_ids=ids
    )
    edges = [
        {"source": ids[s], "target": ids[t], "eta_rad": round(float(e), 6)}
        for s, t, e in zip(graph.source, graph.target, graph.eta_rad, strict=True)
    ]
    # The pair c11 - c12 measured again, from c12's side: eta of (c12, c11).
    theta = truth.theta_rad
    eta = wrap(theta[6] - theta[5] + rng.uniform(-1.0, 1.0) * np.deg2rad(NOISE_DEG))
    edges.append({"source": "c12", "target": "c11", "eta_rad": round(float(eta), 6)})
    measurements = {
        "comment": f"4 x 4 grid, noise uniform +-{NOISE_DEG:g} deg, seed {SEED} "
        "(configs/examples/make_grid4.py); c12 -> c11 repeats c11 -> c12 reversed",
        "cameras": ids,
        "anchor": "c00",
        "edges": edges,
    }
    truth_file = {
        "comment": "true yaws of measurements_grid4.json (configs/examples/make_grid4.py)",
        "noise_sigma_rad": round(truth.sigma_rad, 9),
        "cameras": [
            {"id": i, "yaw_deg": round(float(np.rad2deg(t)), 6)}
            for i, t in zip(ids, theta, strict=True)
        ],
    }
    for name, data in (("measurements_grid4.json", measurements), ("truth_grid4.json", truth_file)):
        rows = ",\n".join("  " + json.dumps(r) for r in data[list(data)[-1]])
        head = ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in list(data.items())[:-1])
        key = json.dumps(list(data)[-1])
        (HERE / name).write_text("{\n" + head + f",\n {key}: [\n{rows}\n ]\n}}\n")


if __name__ == "__main__":
    main()
