"""Regenerate the bundled example ``measurements_grid4.json`` and ``truth_grid4.json``.

A 4 x 4 grid of cameras (row-major ids ``c<row><col>``, neighbours joined right and
down), true yaws uniform in [-pi, pi) with the anchor ``c00`` at 0, and noise uniform
in [-5, 5] deg on every measurement ``eta = wrap(theta_s - theta_t + eps)`` (paper
eq. 1). One pair is measured a second time from the other side, to show how
``camnet estimate`` merges duplicate and reversed edges. Seeded: the output is the
same on every run::

    .venv/bin/python configs/examples/make_grid4.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.angles import wrap

SEED = 20261214
N = 4
NOISE_DEG = 5.0
HERE = Path(__file__).resolve().parent


def main() -> None:
    rng = np.random.default_rng(SEED)
    ids = [f"c{r}{c}" for r in range(N) for c in range(N)]
    theta = rng.uniform(-np.pi, np.pi, N * N)
    theta[0] = 0.0
    eps_max = np.deg2rad(NOISE_DEG)
    edges = []
    for r in range(N):
        for c in range(N):
            v = r * N + c
            for u in ([v + 1] if c + 1 < N else []) + ([v + N] if r + 1 < N else []):
                eta = wrap(theta[v] - theta[u] + rng.uniform(-eps_max, eps_max))
                edges.append({"source": ids[v], "target": ids[u], "eta_rad": round(eta, 6)})
    # The pair c11 - c12 measured again, from c12's side: eta of (c12, c11).
    eta = wrap(theta[6] - theta[5] + rng.uniform(-eps_max, eps_max))
    edges.append({"source": "c12", "target": "c11", "eta_rad": round(eta, 6)})
    measurements = {
        "comment": f"4 x 4 grid, noise uniform +-{NOISE_DEG:g} deg, seed {SEED} "
        "(configs/examples/make_grid4.py); c12 -> c11 repeats c11 -> c12 reversed",
        "cameras": ids,
        "anchor": "c00",
        "edges": edges,
    }
    truth = {
        "comment": "true yaws of measurements_grid4.json (configs/examples/make_grid4.py)",
        "cameras": [
            {"id": i, "yaw_deg": round(float(np.rad2deg(t)), 6)}
            for i, t in zip(ids, theta, strict=True)
        ],
    }
    for name, data in (("measurements_grid4.json", measurements), ("truth_grid4.json", truth)):
        rows = ",\n".join("  " + json.dumps(r) for r in data[list(data)[-1]])
        head = ",\n".join(f" {json.dumps(k)}: {json.dumps(v)}" for k, v in list(data.items())[:-1])
        key = json.dumps(list(data)[-1])
        (HERE / name).write_text("{\n" + head + f",\n {key}: [\n{rows}\n ]\n}}\n")


if __name__ == "__main__":
    main()
