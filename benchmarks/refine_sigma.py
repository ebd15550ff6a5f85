"""Per-observation sigma of the bundle adjustment: the measurements behind its default.

``python -m benchmarks.refine_sigma [--gravity-given] OUT ...`` takes work folders of
earlier ``camnet calibrate`` runs (front end stored) and, on each, reruns the stages refine
and report with the observations' sigma factors set by a rule, the same tracks and start
every time (``pipeline.stages.refine`` passes the keypoint sizes; this harness wraps its
call of ``pipeline.refine.network.refine_component`` to swap the rule):

- ``uniform``: every sigma 1 (``refine.observation_sigma = "uniform"``);
- ``p0.5``, ``p1``: ``size^p`` (``"scale"`` with ``observation_sigma_power = p``);
- ``maxmed``, ``hypmed``: a floor at the median size, ``max(size, med)``, ``hypot(size, med)``;
- ``fit``: ``sqrt(a^2 + (b size)^2)`` with ``a, b`` fitted (non-negative least squares on
  the squared robust sigmas of 20 size quantile bins, relative) to the true-pixel residuals
  of the uniform solution, which is solved first.

It prints per rule the offset-aligned yaw RMS and max against the truth (``result.json``)
and the refine stage's CPU seconds, and first the robust residual sigma (median norm /
sqrt(2 ln 2)) per size decile of the uniform solution. ``--gravity-given`` adds
``refine.gravity_prior=given`` (the gravity held). Leaves ``OUT/refine.json`` and
``OUT/result.json`` of the last rule behind; a later ``camnet calibrate`` into the same
folder reruns refine if its settings differ.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

import pipeline.stages.refine as stage_refine
from pipeline.config import load_config
from pipeline.refine.bundle import BundleProblem, BundleState, residuals
from pipeline.stages.run import run_stage
from pipeline.stages.workdir import WorkDir

RULES = ("uniform", "p0.5", "p1", "maxmed", "hypmed", "fit")


def _uniform_residual_norms(args, r):
    """True-px residual norm and keypoint size of each observation kept by ``r``."""
    K, G, oc_all, ok_all, opx_all, size_all = args[0], args[1], args[7], args[9], args[10], args[13]
    code = oc_all.astype(np.int64) * 10**7 + ok_all
    where = {k: i for i, k in enumerate(code.tolist())}
    kept = (r.obs_camera.astype(np.int64) * 10**7 + r.obs_keypoint).tolist()
    sel = np.array([where[k] for k in kept])
    prob = BundleProblem(K, G, np.zeros(len(K)), r.obs_camera, r.obs_point, opx_all[sel])
    st = BundleState(
        np.nan_to_num(r.yaw_rad), np.nan_to_num(r.position_m), r.gravity_rad, r.points_m
    )
    return np.linalg.norm(residuals(prob, st), axis=1), size_all[sel]


def _binned_sigma(size, nrm, bins):
    edges = np.quantile(size, np.linspace(0, 1, bins + 1))
    out = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (size >= a) & (size <= b)
        out.append((float(np.median(size[m])), float(np.median(nrm[m]) / np.sqrt(2 * np.log(2)))))
    return np.array(out)


def _fit_floor_slope(size, nrm):
    s, sig = _binned_sigma(size, nrm, 20).T
    A = np.column_stack([np.ones_like(s), s**2]) / (sig**2)[:, None]
    x, _ = nnls(A, np.ones_like(s))
    return float(np.sqrt(x[0])), float(np.sqrt(x[1]))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workdirs", nargs="+", type=Path)
    ap.add_argument("--rules", default=",".join(RULES))
    ap.add_argument("--gravity-given", action="store_true")
    a = ap.parse_args(argv)
    orig = stage_refine.refine_component
    state = {}

    def wrapped(*args):
        size = args[-1]  # the stage passes size^power; the harness sets power 1
        rule = state["rule"]
        if rule == "uniform" or rule == "deciles":
            r = orig(*args[:-1], None)
            if rule == "deciles":
                state["deciles"] = _binned_sigma(*reversed(_uniform_residual_norms(args, r)), 10)
            return r
        if rule.startswith("p"):
            return orig(*args[:-1], size ** float(rule[1:]))
        med = np.median(size)
        if rule == "maxmed":
            return orig(*args[:-1], np.maximum(size, med))
        if rule == "hypmed":
            return orig(*args[:-1], np.hypot(size, med))
        if rule == "fit":
            nrm, s_kept = _uniform_residual_norms(args, orig(*args[:-1], None))
            fa, fb = _fit_floor_slope(s_kept, nrm)
            state["fit"] = (fa, fb)
            return orig(*args[:-1], np.sqrt(fa**2 + (fb * size) ** 2))
        raise ValueError(f"unknown rule {rule!r}; known: {', '.join(RULES)}")

    stage_refine.refine_component = wrapped
    over = ["refine.observation_sigma=scale", "refine.observation_sigma_power=1.0"]
    over += ["refine.colmap_export=false"]
    if a.gravity_given:
        over.append("refine.gravity_prior=given")
    cfg = load_config(overrides=over)
    for wd_path in a.workdirs:
        wd = WorkDir(wd_path)
        for rule in ["deciles", *a.rules.split(",")]:
            state.update(rule=rule, fit=None)
            (wd_path / "refine.json").unlink(missing_ok=True)  # rerun, whatever its key
            run_stage(wd, "refine", cfg)
            if rule == "deciles":
                rows = " ".join(f"{s:.2f}:{g:.3f}" for s, g in state["deciles"])
                print(f"{wd_path}  size px : robust sigma px per decile  {rows}")
                continue
            run_stage(wd, "report", cfg)
            m = json.loads((wd_path / "result.json").read_text())["metrics"]
            cpu = json.loads((wd_path / "reports" / "refine.json").read_text())["cpu_s"]
            fit = ""
            if state["fit"] is not None:
                fit = f" floor {state['fit'][0]:.3f} px, slope {state['fit'][1]:.4f}"
            print(
                f"{wd_path}  {rule:8s} yaw RMS {m['yaw_rms_aligned_deg']:.4f} max "
                f"{m['yaw_max_aligned_deg']:.4f} deg, refine CPU {cpu:.1f} s{fit}",
                flush=True,
            )


if __name__ == "__main__":
    main()
