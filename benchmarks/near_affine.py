"""Inexact gravity on near-affine pairs: eta with the gravity stated exact or with its sigma.

The upright route with ``gravity_sigma > 0`` re-estimates the gravity with the pose unless
the images cannot tell the relative tilt without exact focal lengths (kappa of
``pipeline.two_view.upright.tilt_information_ratio`` at or above
``two_view.tilt_information_ratio_max``): then eta comes from the given gravity, its sigma
plus the gravity's share. Per pair and per way of handing the gravity over:

* ``exact``: the given gravity, stated exact (sigma 0);
* ``stated``: the given gravity with its sigma (the defaults: the re-estimated gravity's
  eta, the cheapest of the refinements from yaw starts, eq. U6, its variance at least the
  given gravity's fit's, eq. U5, where the starts did not run; plus the focal lengths'
  share at the default ``two_view.focal_sigma_percent``, eq. U7);
* ``no-U5``: the same with the prior's own variance (``prior_sigma_from_given_fit`` off);
* ``no-U7``: the defaults without the focal lengths' share (``focal_sigma_percent = 0``);
* ``U4``: the same with the tilt test on (``tilt_information_ratio_max = 1``);
* ``prior-only``: the route before U5, U6 and U7 (no yaw starts, the RANSAC threshold inflated
  by ``f * sigma`` as it was): the prior's own covariance.

Sets: synthetic orbit pairs (``benchmarks.two_view.orbit_pair``: 10 deg apart, focal length
5 % off, gravity exact or 0.3 deg off, and 0.3 deg off with the focal length exact), the
two-view benchmark pairs (``random_pair``, 0.5 px; gravity noise 0.1, 0.2, 0.5 deg; 0.5 deg
with noise-free pixels), and the verified-or-not pairs with a two-view yaw of ``camnet
calibrate`` work folders (``--workdir``, truth from ``--truth``: a truth_yaws file), with
the given gravity and with every camera's gravity turned by N(0, sigma^2) per axis.

    python -m benchmarks.near_affine --out DIR [--workdir OUT --truth TRUTH_YAWS ...]
        [--sigma-deg S] [--max-true-deg D]

Writes ``DIR/near_affine.csv`` (one row per pair and variant) and
``DIR/near_affine_summary.csv``; prints the summary.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

__all__ = ["VARIANTS", "measure_pairs", "real_pairs", "run", "summarise", "synthetic_pairs"]

#: Variant -> (state the sigma?, TwoViewConfig overrides).
VARIANTS = {
    "exact": (False, {}),
    "stated": (True, {}),
    "U4": (True, {"tilt_information_ratio_max": 1.0}),
    "no-U5": (True, {"prior_sigma_from_given_fit": False}),
    "no-U7": (True, {"focal_sigma_percent": 0.0}),
    "prior-only": (
        True,
        {
            "focal_sigma_percent": 0.0,
            "tilt_information_ratio_max": 1e9,
            "prior_sigma_from_given_fit": False,
            "gravity_yaw_starts": 0,
            "gravity_threshold_factor": 1.0,
        },
    ),
}

_SUMMARY = ("set", "variant", "pairs", "mean_deg", "rms_deg", "median_abs_deg", "z_rms", "z_gt5")


def synthetic_pairs(rng: np.random.Generator, trials: int, sigma_deg: float) -> list[dict]:
    """The synthetic sets: dicts with the estimator's inputs, the truth and the set name."""
    from benchmarks.two_view import orbit_pair, random_pair

    s = math.radians(sigma_deg)
    out = []
    for name, g_noise, f_err in (
        ("orbit, f -5 %, gravity exact", 0.0, -0.05),
        ("orbit, f -5 %, gravity 0.3 deg off", s, -0.05),
        ("orbit, f exact, gravity 0.3 deg off", s, 0.0),
    ):
        for _ in range(trials):
            p, K = orbit_pair(rng, gravity_sigma_rad=g_noise, focal_error=f_err)
            out.append(_row(name, p.pts_v_px, p.pts_u_px, K, K, p.G_v, p.G_u, p.eta_true_rad, s))
    for g_deg, px in ((0.1, 0.5), (0.2, 0.5), (0.5, 0.5), (0.5, 0.0)):
        g = math.radians(g_deg)
        for _ in range(trials):
            p = random_pair(rng, gravity_sigma_rad=g, pixel_noise_px=px)
            name = f"benchmark, gravity {g_deg} deg, {px} px"
            out.append(
                _row(name, p.pts_v_px, p.pts_u_px, p.K_v, p.K_u, p.G_v, p.G_u, p.eta_true_rad, g)
            )
    return out


def _row(name, pv, pu, Kv, Ku, Gv, Gu, eta_true, sigma_rad, pair=""):
    return dict(
        set=name, pair=pair, pv=pv, pu=pu, Kv=Kv, Ku=Ku, Gv=Gv, Gu=Gu, eta_true=eta_true,
        sigma=sigma_rad,
    )  # fmt: skip


def real_pairs(
    workdir: str | Path,
    truth: str | Path,
    sigma_deg: float,
    rng: np.random.Generator,
    max_true_deg: float | None = None,
) -> list[dict]:
    """The pairs with a two-view yaw of a calibrate folder, given and perturbed gravity.

    ``max_true_deg``: only pairs whose true relative yaw is at most this (a ring's near
    neighbours; its far pairs hold few true matches and fail under every variant).
    """
    from benchmarks.two_view import perturb_gravity
    from pipeline.frontend.features import undistort_points
    from pipeline.frontend.store import Store
    from pipeline.geometry.angles import wrap
    from pipeline.io.cameras import load_cameras
    from pipeline.io.truth_yaws import load_truth_yaws
    from pipeline.stages.workdir import WorkDir

    wd = WorkDir(workdir)
    cams = load_cameras(wd.load_json("inputs")["cameras"])
    yaw = load_truth_yaws(truth)
    keys = [
        e["features_key"] if e["status"] == "ok" else None
        for e in wd.load_json("features")["cameras"]
    ]
    ok = {(r["a"], r["b"]) for r in wd.load_json("two_view")["pairs"] if r.get("ok")}
    s = math.radians(sigma_deg)
    G_noisy = [perturb_gravity(c.R_level_from_cam, s, rng) for c in cams.cameras]
    name = Path(workdir).name
    out = []
    with Store(wd.store_path) as store:
        pts = {}
        for p in wd.load_json("pairs")["pairs"]:
            a, b = p["a"], p["b"]
            if (a, b) not in ok:
                continue
            for i in (a, b):
                if i not in pts:
                    c = cams.cameras[i]
                    kp = store.get_features(keys[i]).keypoints_px
                    pts[i] = undistort_points(kp, c.K, c.distortion)
            m = store.get_matches(p["matches_key"])
            cv, cu = cams.cameras[a], cams.cameras[b]
            eta = float(yaw[cv.id] - yaw[cu.id])
            if max_true_deg is not None and abs(math.degrees(wrap(eta))) > max_true_deg:
                continue
            pv, pu = pts[a][m[:, 0]], pts[b][m[:, 1]]
            pid = f"{cv.id}-{cu.id}"
            G = (cv.R_level_from_cam, cu.R_level_from_cam)
            out.append(_row(f"{name}, given gravity", pv, pu, cv.K, cu.K, *G, eta, s, pid))
            G = (G_noisy[a], G_noisy[b])
            out.append(
                _row(f"{name}, gravity {sigma_deg} deg off", pv, pu, cv.K, cu.K, *G, eta, s, pid)
            )
    return out


def measure_pairs(pairs: list[dict]) -> list[dict]:
    """Eta error, eta sigma and kappa of every pair under every variant (CSV rows)."""
    from pipeline.config import TwoViewConfig
    from pipeline.geometry.angles import wrap
    from pipeline.two_view.upright import estimate_upright

    rows = []
    for p in pairs:
        for variant, (stated, overrides) in VARIANTS.items():
            cfg = TwoViewConfig(**overrides)
            s = p["sigma"] if stated else 0.0
            res = estimate_upright(
                p["pv"], p["pu"], p["Kv"], p["Ku"], p["Gv"], p["Gu"], cfg,
                gravity_sigma_v_rad=s, gravity_sigma_u_rad=s,
                focal_sigma=cfg.focal_sigma_percent / 100.0,
                rng=np.random.default_rng(cfg.seed),
            )  # fmt: skip
            if res.refinement is None:
                continue
            err = float(wrap(res.refinement.eta_rad - p["eta_true"]))
            rows.append(
                {
                    "set": p["set"],
                    "pair": p["pair"],
                    "variant": variant,
                    "err_deg": math.degrees(err),
                    "sigma_deg": math.degrees(math.sqrt(res.eta_variance_rad2)),
                    "kappa": res.tilt_information_ratio,
                }
            )
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Per set and variant: mean, RMS and median |error|, z RMS, |z| > 5 count."""
    out = []
    for key in dict.fromkeys((r["set"], r["variant"]) for r in rows):
        sel = [r for r in rows if (r["set"], r["variant"]) == key]
        e = np.array([r["err_deg"] for r in sel])
        z = e / np.array([r["sigma_deg"] for r in sel])
        out.append(
            {
                "set": key[0],
                "variant": key[1],
                "pairs": len(sel),
                "mean_deg": float(e.mean()),
                "rms_deg": float(np.sqrt(np.mean(e**2))),
                "median_abs_deg": float(np.median(np.abs(e))),
                "z_rms": float(np.sqrt(np.mean(z**2))),
                "z_gt5": int(np.sum(np.abs(z) > 5)),
            }
        )
    return out


def run(args: argparse.Namespace) -> int:
    from benchmarks import _common

    if len(args.workdir) != len(args.truth):
        raise SystemExit("--workdir and --truth must be given as many times each")
    rng = np.random.default_rng(args.seed)
    pairs = synthetic_pairs(rng, args.trials, args.sigma_deg)
    for wd, truth in zip(args.workdir, args.truth, strict=True):
        pairs += real_pairs(wd, truth, args.sigma_deg, rng, args.max_true_deg)
    rows = measure_pairs(pairs)
    summary = summarise(rows)
    out = Path(args.out)
    _common.write_csv(out / "near_affine.csv", rows)
    _common.write_csv(out / "near_affine_summary.csv", summary)
    print(_common.format_table(summary, _SUMMARY))
    print(f"wrote {out}")
    return 0


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.near_affine", description=__doc__)
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=20, help="synthetic pairs per set")
    parser.add_argument("--sigma-deg", type=float, default=0.3, help="stated gravity sigma")
    parser.add_argument("--workdir", action="append", default=[], metavar="CALIBRATE_OUT")
    parser.add_argument("--truth", action="append", default=[], metavar="TRUTH_YAWS")
    parser.add_argument(
        "--max-true-deg",
        type=float,
        default=None,
        help="only the work folders' pairs whose true relative yaw is at most this (deg)",
    )
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(_main())
