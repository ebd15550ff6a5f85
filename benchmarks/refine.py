"""``camnet bench refine``: the bundle adjustment's solver against scipy's, by measurement.

The issue asks to choose between ``scipy.optimize.least_squares`` (with a sparse Jacobian)
and a Schur-complement solver (pyceres is not installed here) by measuring. On synthetic
grids (``synth/bundle_scene.py``: ``n x n`` cameras 3 m apart, points on and above the
ground, Gaussian pixel noise and gross outliers) both solvers minimise the same robust
reprojection cost over yaw, position and points from the same perturbed start, with the
same gauge (anchor yaw and position, one coordinate of the farthest camera) and the same
analytic Jacobian (``pipeline.refine.bundle.jacobian``):

- ``camnet``: ``pipeline.refine.bundle.solve_bundle`` (Levenberg-Marquardt, points
  eliminated exactly, sparse reduced camera system, Huber on each observation's 2D norm);
- ``scipy``: ``least_squares(method="trf", loss="huber", tr_solver="lsmr")`` with the
  Jacobian as a ``scipy.sparse`` matrix (``jac_sparsity`` is implied by the sparse
  analytic Jacobian; scipy's Huber acts on each residual component, not on the norm).

With ``--workdirs OUT ...`` (folders of earlier ``camnet calibrate`` runs) it instead
reruns the stages refine and report on each (the front end stays as stored) and prints
the refined and two-step yaw errors, the refine stage's CPU seconds and their ratio to
the CPU seconds of the front end (features ... estimate) recorded in ``OUT/reports/``
by the first run (``--set section.key=value`` applies to the rerun).

Printed per case: CPU seconds, iterations (function evaluations for scipy), the yaw RMS
error against the truth (deg, after removing the mean: the gauge) and the ratio of the CPU
times. Output: ``refine.csv`` in ``--out`` (default ``./bench-out/refine-<UTC>/``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from pipeline.refine.bundle import (
    BundleGauge,
    BundleOptions,
    BundleState,
    jacobian,
    residuals,
    solve_bundle,
)
from synth.bundle_scene import scene

__all__ = ["add_arguments", "rerun_refine", "run", "run_refine_bench"]


def _start(truth, rng, gauge):
    N = len(truth.yaw_rad)
    yaw = truth.yaw_rad + rng.normal(0, np.radians(0.2), N)
    pos = truth.position + rng.normal(0, 0.05, (N, 3))
    yaw[gauge.anchor] = truth.yaw_rad[gauge.anchor]
    pos[gauge.anchor] = truth.position[gauge.anchor]
    pos[gauge.scale_camera, gauge.scale_axis] = truth.position[gauge.scale_camera, gauge.scale_axis]
    pts = truth.points + rng.normal(0, 0.05, truth.points.shape)
    return BundleState(yaw, pos, np.zeros((N, 2)), pts)


def _yaw_rms_deg(est, truth):
    d = np.degrees(est - truth)
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))


def _scipy_solve(problem, start, gauge, huber_px, max_nfev):
    N, M = len(start.yaw_rad), len(start.points)
    free = np.ones((N, 4), bool)
    free[gauge.anchor] = False
    free[gauge.scale_camera, 1 + gauge.scale_axis] = False
    fc = np.flatnonzero(free.ravel())
    ci, pj = problem.obs_camera, problem.obs_point
    n = len(ci)

    def unpack(x):
        cam = np.column_stack([start.yaw_rad, start.position]).ravel()
        cam[fc] = x[: fc.size]
        cam = cam.reshape(N, 4)
        return BundleState(cam[:, 0], cam[:, 1:], start.gravity_rad, x[fc.size :].reshape(M, 3))

    col_of = -np.ones(4 * N, np.int64)
    col_of[fc] = np.arange(fc.size)
    rows = np.repeat(np.arange(2 * n), 4).reshape(n, 2, 4)
    cam_cols = col_of[(4 * ci)[:, None] + np.arange(4)][:, None, :].repeat(2, 1)
    pt_cols = fc.size + (3 * pj)[:, None, None] + np.arange(3)[None, None, :]

    def fun(x):
        return residuals(problem, unpack(x)).ravel()

    def jac(x):
        Jc, Jx = jacobian(problem, unpack(x), with_gravity=False)
        keep = cam_cols >= 0
        r = np.concatenate([rows[keep], np.repeat(np.arange(2 * n), 3)])
        c = np.concatenate([cam_cols[keep], pt_cols.repeat(2, 1).ravel()])
        v = np.concatenate([Jc[keep], Jx.ravel()])
        return sp.csr_matrix((v, (r, c)), shape=(2 * n, fc.size + 3 * M))

    x0 = np.concatenate([np.column_stack([start.yaw_rad, start.position]).ravel()[fc],
                         start.points.ravel()])  # fmt: skip
    sol = least_squares(
        fun, x0, jac=jac, method="trf", loss="huber", f_scale=huber_px, tr_solver="lsmr",
        x_scale="jac", max_nfev=max_nfev, ftol=1e-12, xtol=1e-12, gtol=1e-12,
    )  # fmt: skip
    return unpack(sol.x), sol.nfev


def run_refine_bench(sides=(5, 10), points_per_camera=150, noise_px=0.5, outliers=0.02, seed=0):
    """Rows of the comparison (module docstring)."""
    rows = []
    for n_side in sides:
        N = n_side * n_side
        problem, truth, _ = scene(
            seed=seed, n_side=n_side, n_points=points_per_camera * N, noise_px=noise_px,
            outlier_fraction=outliers,
        )  # fmt: skip
        gauge = BundleGauge(0, N - 1, 0)
        start = _start(truth, np.random.default_rng(seed + 1), gauge)
        c0 = time.process_time()
        res = solve_bundle(problem, start, gauge, BundleOptions(huber_px=1.0, max_iterations=50))
        t_own = time.process_time() - c0
        c0 = time.process_time()
        st, nfev = _scipy_solve(problem, start, gauge, 1.0, max_nfev=200)
        t_sp = time.process_time() - c0
        for name, state, cpu, its in (
            ("camnet", res.state, t_own, res.iterations),
            ("scipy", st, t_sp, nfev),
        ):
            rows.append(
                {
                    "cameras": N,
                    "observations": len(problem.obs_camera),
                    "solver": name,
                    "cpu_s": cpu,
                    "iterations": its,
                    "yaw_rms_deg": _yaw_rms_deg(state.yaw_rad, truth.yaw_rad),
                    "reproj_rms_px": float(np.sqrt(np.mean(residuals(problem, state) ** 2))),
                    "cpu_ratio_vs_camnet": cpu / t_own,
                }
            )
    return rows


def rerun_refine(workdirs, overrides=()) -> list[dict]:
    """Rerun stages refine and report on calibrate outputs (module docstring)."""
    import json

    from pipeline.config import load_config
    from pipeline.stages.run import run_stage
    from pipeline.stages.workdir import WorkDir

    cfg = load_config(None, [*overrides, "report.plots=false"])
    front = ("features", "matching", "two_view", "verify", "estimate")
    rows = []
    for d in workdirs:
        wd = WorkDir(d)
        fe = sum(wd.load_stage_report(s)["cpu_s"] for s in front)
        (wd.root / "refine.json").unlink(missing_ok=True)  # recompute, not kept by its key
        c0 = time.process_time()
        out = run_stage(wd, "refine", cfg)
        cpu = time.process_time() - c0
        run_stage(wd, "report", cfg)
        m = json.loads(wd.result_path.read_text())["metrics"]
        comp = out.components[0] if out.components else None
        rows.append(
            {
                # bench real's work folders are <set>/camnet: name them by the set
                "data": wd.root.parent.name if wd.root.name == "camnet" else wd.root.name,
                "rms_refined_deg": m.get("yaw_rms_aligned_deg"),
                "max_refined_deg": m.get("yaw_max_aligned_deg"),
                "rms_two_step_deg": m.get("yaw_rms_aligned_two_step_deg"),
                "max_two_step_deg": m.get("yaw_max_aligned_two_step_deg"),
                "refine_cpu_s": cpu,
                "front_end_cpu_s": fe,
                "ratio": cpu / fe,
                "accepted": None if comp is None else comp.accepted,
                "reproj_rms_px": None if comp is None else comp.reprojection_rms_refined_px,
                "observations": None if comp is None else comp.num_observations,
            }
        )
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench refine``."""
    parser.add_argument(
        "--workdirs", nargs="+", default=None, help="rerun refine on these calibrate outputs"
    )
    parser.add_argument("--set", action="append", default=[], help="section.key=value")
    parser.add_argument("--sides", default="5,10", help="grid sides n (N = n^2 cameras)")
    parser.add_argument("--noise-px", type=float, default=0.5)
    parser.add_argument("--outliers", type=float, default=0.02, help="fraction of outliers")


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench refine``; prints the table, writes ``refine.csv``."""
    from benchmarks import _common

    out = Path(args.out) if args.out else _common.default_out_dir("refine")
    if args.workdirs:
        rows = rerun_refine(args.workdirs, args.set)
        cols = list(rows[0])
        print(_common.format_table(rows, cols, floatfmt=".4g"))
        _common.write_csv(out / "refine_workdirs.csv", rows, cols)
        print(f"wrote {out / 'refine_workdirs.csv'}")
        return 0
    rows = run_refine_bench(
        sides=tuple(int(s) for s in args.sides.split(",")),
        noise_px=args.noise_px,
        outliers=args.outliers,
        seed=args.seed,
    )
    cols = list(rows[0])
    print(_common.format_table(rows, cols, floatfmt=".4g"))
    _common.write_csv(out / "refine.csv", rows, cols)
    print(f"wrote {out / 'refine.csv'}")
    return 0
