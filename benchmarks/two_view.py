"""``camnet bench two-view``: eta accuracy and time of the two-view routes (issue 5, stage 3).

Synthetic pairs (no rendering), generated here so the tests and this benchmark share
one generator (``tests/pipeline/two_view_data.py`` re-exports it): two cameras 640 x 480,
f = 500 px, tilt 4-12 deg (looking down), roll +-3 deg, yaws 10-40 deg apart, a
baseline of 0.5-3 m, 200 matches with 0.5 px of pixel noise and 20 % random
outliers. The gravity handed to the estimator is the true one turned by
N(0, sigma^2) per axis, sigma in ``--gravity-noise-deg`` (default 0, 0.1, 0.2, 0.5).

Routes: ``upright`` (the default: the gravity prior weighted by the true sigma),
``upright-hard`` (the same solver told that gravity is exact: no prior), ``five-point``,
``eight-point`` and, if ``pycolmap`` imports (bench extra), ``pycolmap``
(``estimate_calibrated_two_view_geometry``: LO-RANSAC five-point with Sampson
refinement) whose ``cam2_from_cam1`` goes through the same gravity alignment. Every
route sees the same pairs. Per (route, sigma): median, RMS, 90th percentile and max
of ``|wrap(eta - eta_true)|`` in degrees, failures, the RMS of ``error / eta_sigma``
(1 for a calibrated uncertainty) and the mean wall and CPU time per pair (the CPU
time of this process: robust to a loaded machine; pycolmap may use threads, its
RANSAC is told to use one); with pycolmap, the ratio of each route's median error
and CPU time to pycolmap's.

Outputs in ``--out``: ``two_view.csv`` (one row per pair and route),
``two_view_summary.csv`` and ``meta.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.config import TwoViewConfig
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import (
    down_from_level_from_cam,
    level_from_cam_from_down,
    level_from_cam_from_tilt_roll,
)
from pipeline.geometry.rotation import rot_z

__all__ = [
    "ROUTES",
    "SyntheticPair",
    "add_arguments",
    "default_K",
    "load_rendered_pairs",
    "make_pair",
    "orbit_pair",
    "perturb_gravity",
    "random_pair",
    "run",
    "run_rendered",
    "run_two_view",
]

logger = logging.getLogger(__name__)

#: Routes measured: name -> (TwoViewConfig route, pass the gravity sigma?).
ROUTES = {
    "upright": ("upright", True),
    "upright-hard": ("upright", False),
    "five-point": ("five-point", True),
    "eight-point": ("eight-point", True),
}

DEFAULT_GRAVITY_NOISE_DEG = (0.0, 0.1, 0.2, 0.5)
DEFAULT_TRIALS = 60


# --- synthetic pairs -----------------------------------------------------------------


def default_K(width_px: int = 640, height_px: int = 480, f_px: float = 500.0) -> np.ndarray:
    """Pinhole K with the principal point at the image centre (pixel-centre convention)."""
    return np.array(
        [[f_px, 0.0, (width_px - 1) / 2.0], [0.0, f_px, (height_px - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


@dataclass(frozen=True)
class SyntheticPair:
    """A generated pair; ``G_v``/``G_u`` are what the estimator is given (maybe noisy)."""

    pts_v_px: np.ndarray
    pts_u_px: np.ndarray
    K_v: np.ndarray
    K_u: np.ndarray
    G_v: np.ndarray
    G_u: np.ndarray
    G_v_true: np.ndarray
    G_u_true: np.ndarray
    R_u_from_v: np.ndarray
    t_u_from_v: np.ndarray
    eta_true_rad: float
    is_inlier: np.ndarray
    pitch_v_rad: float


def perturb_gravity(G: np.ndarray, sigma_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``G`` rebuilt from its down vector turned by N(0, sigma^2) about two orthogonal axes."""
    if sigma_rad == 0.0:
        return G
    d = down_from_level_from_cam(G)
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = a - (a @ d) * d
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(d, b1)
    w = rng.normal(0.0, sigma_rad, 2)
    axis = w[0] * b1 + w[1] * b2
    angle = np.linalg.norm(axis)
    k = axis / angle
    d2 = d * np.cos(angle) + np.cross(k, d) * np.sin(angle) + k * (k @ d) * (1 - np.cos(angle))
    return level_from_cam_from_down(d2 / np.linalg.norm(d2))


def _project(X_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    return X_cam[:, :2] / X_cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def _ground_points(rng, n, R_v, g_v, K, R_vu, t_vu, size, depth_m) -> np.ndarray:
    """``n`` points of the ground z = 0 seen by v (depths ``depth_m``) and by u, in v's frame."""
    out = []
    for _ in range(200):
        uv = rng.uniform([0, 0], size, (8 * n, 2))
        rays = np.column_stack([(uv - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(8 * n)])
        down = (rays @ R_v.T)[:, 2]  # world z of each ray (per unit optical depth)
        with np.errstate(divide="ignore"):
            z = np.where(down < 0, -g_v[2] / down, -1.0)  # optical depth of the hit
        ok = (z >= depth_m[0]) & (z <= depth_m[1])
        Xv = rays[ok] * z[ok, None]
        Xu = Xv @ R_vu.T + t_vu
        pu = _project(Xu, K)
        keep = (Xu[:, 2] > 0.5) & np.all((pu >= 0) & (pu <= size - 1), axis=1)
        out.append(Xv[keep])
        if sum(len(p) for p in out) >= n:
            break
    X = np.concatenate(out)[:n]
    if len(X) < n:
        raise ValueError("the two views do not share enough ground for the ground points")
    return X


def make_pair(
    rng: np.random.Generator,
    *,
    yaw_v_rad: float = 0.0,
    yaw_u_rad: float = 0.4,
    tilt_v_rad: float = np.radians(8.0),
    roll_v_rad: float = np.radians(1.0),
    tilt_u_rad: float = np.radians(6.0),
    roll_u_rad: float = np.radians(-2.0),
    baseline_m: np.ndarray | tuple = (1.0, 1.5, 0.05),
    num_points: int = 200,
    depth_m: tuple[float, float] = (4.0, 15.0),
    pixel_noise_px: float = 0.5,
    outlier_ratio: float = 0.2,
    gravity_sigma_rad: float = 0.0,
    width_px: int = 640,
    height_px: int = 480,
    f_px: float = 500.0,
    ground_fraction: float = 0.0,
) -> SyntheticPair:
    """A pair of cameras and ``num_points`` matches (``outlier_ratio`` of them random).

    Camera v sits at the world origin at 1.5 m height, camera u at ``baseline_m``
    (world coordinates) from it. Points are drawn in v's frustum at depths
    ``depth_m`` and kept when they project inside u's image in front of it.
    A share ``ground_fraction`` of them lies on the ground plane (world z = 0, 1.5 m
    below v), as in the rendered scenes (a dominant plane: 25-95 % of the verified
    matches of a rendered 3 x 3 grid pair); with 0 the draws are those of the
    earlier generator, point for point.
    """
    K = default_K(width_px, height_px, f_px)
    Gv = level_from_cam_from_tilt_roll(tilt_v_rad, roll_v_rad)
    Gu = level_from_cam_from_tilt_roll(tilt_u_rad, roll_u_rad)
    Rv = rot_z(yaw_v_rad) @ Gv
    Ru = rot_z(yaw_u_rad) @ Gu
    gv = np.array([0.0, 0.0, 1.5])
    gu = gv + np.asarray(baseline_m, dtype=np.float64)
    R_vu = Ru.T @ Rv
    t_vu = Ru.T @ (gv - gu)  # p_u = Ru^T (Rv p_v + gv - gu)
    pts = []
    size = np.array([width_px, height_px])
    for _ in range(200):
        uv = rng.uniform([0, 0], size, (4 * num_points, 2))
        z = rng.uniform(*depth_m, 4 * num_points)
        Xv = np.column_stack([(uv - K[:2, 2]) / [K[0, 0], K[1, 1]] * z[:, None], z])
        Xu = Xv @ R_vu.T + t_vu
        ok = Xu[:, 2] > 0.5
        pu = _project(Xu, K)
        ok &= np.all((pu >= 0) & (pu <= size - 1), axis=1)
        pts.append(Xv[ok])
        if sum(len(p) for p in pts) >= num_points:
            break
    n_ground = int(round(ground_fraction * num_points))
    Xv = np.concatenate(pts)[: num_points - n_ground]
    if n_ground:
        Xv = np.concatenate(
            [Xv, _ground_points(rng, n_ground, Rv, gv, K, R_vu, t_vu, size, depth_m)]
        )
    if len(Xv) < num_points:
        raise ValueError("the two views do not overlap enough for num_points points")
    Xu = Xv @ R_vu.T + t_vu
    pv = _project(Xv, K) + rng.normal(0.0, pixel_noise_px, (num_points, 2))
    pu = _project(Xu, K) + rng.normal(0.0, pixel_noise_px, (num_points, 2))
    n_out = int(round(outlier_ratio * num_points))
    is_inlier = np.ones(num_points, dtype=bool)
    if n_out:
        idx = rng.choice(num_points, n_out, replace=False)
        pu[idx] = rng.uniform([0, 0], size - 1, (n_out, 2))
        is_inlier[idx] = False
    tn = np.linalg.norm(t_vu)
    return SyntheticPair(
        pts_v_px=pv,
        pts_u_px=pu,
        K_v=K,
        K_u=K.copy(),
        G_v=perturb_gravity(Gv, gravity_sigma_rad, rng),
        G_u=perturb_gravity(Gu, gravity_sigma_rad, rng),
        G_v_true=Gv,
        G_u_true=Gu,
        R_u_from_v=R_vu,
        t_u_from_v=t_vu / tn if tn > 0 else t_vu,
        eta_true_rad=float(wrap(yaw_v_rad - yaw_u_rad)),
        is_inlier=is_inlier,
        pitch_v_rad=float(tilt_v_rad),
    )


def random_pair(rng: np.random.Generator, *, gravity_sigma_rad: float, **kwargs) -> SyntheticPair:
    """One benchmark pair with the geometry drawn as described in the module docstring."""
    d_yaw = rng.uniform(np.radians(10.0), np.radians(40.0)) * rng.choice([-1.0, 1.0])
    yaw_v = rng.uniform(-np.pi, np.pi)
    base = rng.uniform(0.5, 3.0)
    heading = rng.uniform(-np.pi, np.pi)
    return make_pair(
        rng,
        yaw_v_rad=yaw_v,
        yaw_u_rad=yaw_v - d_yaw,
        tilt_v_rad=np.radians(rng.uniform(4.0, 12.0)),
        roll_v_rad=np.radians(rng.uniform(-3.0, 3.0)),
        tilt_u_rad=np.radians(rng.uniform(4.0, 12.0)),
        roll_u_rad=np.radians(rng.uniform(-3.0, 3.0)),
        baseline_m=(base * np.cos(heading), base * np.sin(heading), rng.uniform(-0.2, 0.2)),
        gravity_sigma_rad=gravity_sigma_rad,
        **kwargs,
    )


def orbit_pair(
    rng: np.random.Generator,
    *,
    gravity_sigma_rad: float,
    d_yaw_deg: float = 10.0,
    focal_error: float = 0.0,
) -> tuple[SyntheticPair, np.ndarray]:
    """A near-affine, turntable-like pair: a small object seen by a narrow camera.

    The object is +-1 m deep at 10 m; the image 400 x 700 px at f = 1680 px (13 x 23 deg,
    the squirrel object's share of its 42 deg frame); both cameras 7.5 deg down, roll
    +-1 deg, aimed at the object and ``d_yaw_deg`` apart on its orbit; 300 matches, 0.5 px
    noise, 10 % outliers. ``focal_error`` is the relative error of the focal length handed
    to the estimator (the squirrel set's images disagree with its K by about -5 %: its
    five-point yaws are 5 % too large, and right with 0.95 f). Returns ``(pair, K)``, K the
    camera matrix to give the estimator (``pair.K_v`` is the true one).
    """
    yaw_v = rng.uniform(-np.pi, np.pi)
    yaw_u = yaw_v - math.radians(d_yaw_deg)
    tilt = math.radians(7.5)

    def forward(yaw):
        return np.array(
            [math.cos(tilt) * math.cos(yaw), math.cos(tilt) * math.sin(yaw), -math.sin(tilt)]
        )

    pair = make_pair(
        rng,
        yaw_v_rad=yaw_v,
        yaw_u_rad=yaw_u,
        tilt_v_rad=tilt,
        roll_v_rad=math.radians(rng.uniform(-1.0, 1.0)),
        tilt_u_rad=tilt,
        roll_u_rad=math.radians(rng.uniform(-1.0, 1.0)),
        baseline_m=10.0 * (forward(yaw_v) - forward(yaw_u)),  # u on v's orbit
        depth_m=(9.0, 11.0),
        num_points=300,
        pixel_noise_px=0.5,
        outlier_ratio=0.1,
        gravity_sigma_rad=gravity_sigma_rad,
        width_px=400,
        height_px=700,
        f_px=1680.0,
    )
    K = pair.K_v @ np.diag([1.0 + focal_error, 1.0 + focal_error, 1.0])
    return pair, K


# --- routes ----------------------------------------------------------------------------


def _pycolmap_eta(pair: SyntheticPair, threshold_px: float, seed: int):
    """pycolmap's calibrated two-view geometry on the same pair: (eta_rad or None)."""
    import pycolmap

    from pipeline.geometry.gravity import align_relative_rotation
    from pipeline.geometry.yaw import yaw_from_upright

    def cam(K):
        return pycolmap.Camera(
            model="PINHOLE",
            width=640,
            height=480,
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )

    opts = pycolmap.TwoViewGeometryOptions()
    opts.compute_relative_pose = True
    opts.ransac.max_error = threshold_px
    opts.ransac.random_seed = seed
    opts.ransac.num_threads = 1
    n = pair.pts_v_px.shape[0]
    matches = np.column_stack([np.arange(n), np.arange(n)]).astype(np.uint32)
    geo = pycolmap.estimate_calibrated_two_view_geometry(
        cam(pair.K_v), pair.pts_v_px, cam(pair.K_u), pair.pts_u_px, matches, opts
    )
    if geo.inlier_matches is None or len(geo.inlier_matches) < 15:
        return None
    R = np.asarray(geo.cam2_from_cam1.rotation.matrix())
    if not np.all(np.isfinite(R)) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        return None
    return yaw_from_upright(align_relative_rotation(R, pair.G_v, pair.G_u))[0]


def _have_pycolmap() -> str | None:
    try:
        import pycolmap  # noqa: F401
    except Exception as exc:  # any import failure: the reference is optional
        return f"pycolmap unavailable ({type(exc).__name__}: {exc})"
    return None


def run_two_view(
    *,
    out_dir: str | Path | None,
    seed: int = 0,
    trials: int = DEFAULT_TRIALS,
    gravity_noise_deg=DEFAULT_GRAVITY_NOISE_DEG,
    routes=None,
    references: str = "auto",
    config: TwoViewConfig | None = None,
    ground_fraction: float = 0.0,
) -> tuple[list[dict], list[dict]]:
    """Run the benchmark; returns ``(rows, summary)`` and writes CSVs if ``out_dir``.

    ``ground_fraction`` puts that share of each pair's points on the ground plane
    (:func:`make_pair`): the dominant plane of the rendered scenes.

    Pair ``k`` at noise level ``i`` is drawn from ``default_rng([seed, i, k])``, so every
    route sees the same pairs.
    """
    from pipeline.two_view.route import estimate_relative_yaw

    config = config or TwoViewConfig()
    routes = list(routes) if routes else list(ROUTES)
    unknown = [r for r in routes if r not in ROUTES and r != "pycolmap"]
    if unknown:
        from pipeline.errors import ConfigError

        raise ConfigError(
            f"unknown route {unknown[0]!r}; choose from {', '.join(list(ROUTES) + ['pycolmap'])}"
        )
    if references != "none" and "pycolmap" not in routes:
        why = _have_pycolmap()
        if why is None:
            routes.append("pycolmap")
        else:
            logger.warning("%s: reference skipped", why)
    rows = []
    t_start = time.perf_counter()
    for i, sigma_deg in enumerate(gravity_noise_deg):
        sigma = math.radians(sigma_deg)
        for k in range(trials):
            pair = random_pair(
                np.random.default_rng([seed, i, k]),
                gravity_sigma_rad=sigma,
                ground_fraction=ground_fraction,
            )
            for name in routes:
                t0, c0 = time.perf_counter(), time.process_time()
                eta_sigma = math.nan
                if name == "pycolmap":
                    eta = _pycolmap_eta(pair, config.ransac_threshold_px, seed + k)
                    ok = eta is not None
                else:
                    route, pass_sigma = ROUTES[name]
                    s = sigma if pass_sigma else 0.0
                    model, info = estimate_relative_yaw(
                        pair.pts_v_px,
                        pair.pts_u_px,
                        pair.K_v,
                        pair.K_u,
                        pair.G_v,
                        pair.G_u,
                        dataclasses.replace(config, route=route),
                        gravity_sigma_v_rad=s,
                        gravity_sigma_u_rad=s,
                    )
                    ok = model is not None
                    eta = model.eta_rad if ok else None
                    eta_sigma = model.eta_sigma_rad if ok else math.nan
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                err = math.degrees(abs(wrap(eta - pair.eta_true_rad))) if ok else math.nan
                rows.append(
                    {
                        "gravity_noise_deg": sigma_deg,
                        "pair": k,
                        "route": name,
                        "ok": ok,
                        "eta_error_deg": err,
                        "eta_sigma_deg": math.degrees(eta_sigma),
                        "time_ms": 1e3 * dt,
                        "cpu_ms": 1e3 * dc,
                    }
                )
    wall = time.perf_counter() - t_start
    summary = _summarise(rows, routes, gravity_noise_deg)
    if out_dir is not None:
        from benchmarks import _common

        out = Path(out_dir)
        _common.write_csv(out / "two_view.csv", rows)
        _common.write_csv(out / "two_view_summary.csv", summary)
        _common.write_meta(
            out,
            command=sys.argv,
            seeds={"seed": seed, "pair": "default_rng([seed, i, k])"},
            timings_s={"total": wall},
            extra={
                "trials": trials,
                "gravity_noise_deg": list(gravity_noise_deg),
                "routes": routes,
                "ground_fraction": ground_fraction,
                "config": dataclasses.asdict(config),
            },
        )
    return rows, summary


# --- rendered pairs (the matches of a `camnet calibrate` output folder) -----------------


def load_rendered_pairs(out_dir: str | Path, ground_truth: str | Path | None = None) -> list[dict]:
    """Every matched pair of a ``camnet calibrate`` OUT folder, with its true pose.

    Reads the features and matches from ``OUT``'s store (undistorted as stage 3 does),
    the true poses from ``ground_truth`` (default: the one named in ``OUT/inputs.json``).
    Per pair: the points, cameras, given gravity, the true ``R_vu``, ``t_vu`` (unit),
    ``eta``, the true inliers (Sampson error under the true pose below 1.5 px) and,
    for each match, whether it triangulates (with the true poses) on the ground
    plane z = 0 (within 3 cm).
    """
    from pipeline.frontend.features import undistort_points
    from pipeline.frontend.store import Store
    from pipeline.io.cameras import load_cameras
    from pipeline.io.ground_truth import load_ground_truth
    from pipeline.stages.workdir import WorkDir
    from pipeline.two_view.epipolar import (
        essential_from_pose,
        fundamental_from_essential,
        homogeneous,
        normalized_from_pixel,
        sampson_error_px,
        triangulation_depths,
    )

    wd = WorkDir(out_dir)
    inputs = wd.load_json("inputs")
    cams = load_cameras(inputs["cameras"])
    truth = {c.id: c for c in load_ground_truth(ground_truth or inputs["ground_truth"]).cameras}
    feature_keys = [
        e["features_key"] if e["status"] == "ok" else None
        for e in wd.load_json("features")["cameras"]
    ]
    pairs = []
    with Store(wd.store_path) as store:
        feats = {}

        def pts(i):
            if i not in feats:
                c = cams.cameras[i]
                kp = store.get_features(feature_keys[i]).keypoints_px
                feats[i] = undistort_points(kp, c.K, c.distortion)
            return feats[i]

        for p in wd.load_json("pairs")["pairs"]:
            m = store.get_matches(p["matches_key"]) if p["num_matches"] >= 8 else None
            if m is None:
                continue
            a, b = p["a"], p["b"]
            cv, cu = cams.cameras[a], cams.cameras[b]
            tv, tu = truth[cv.id], truth[cu.id]
            pv, pu = pts(a)[m[:, 0]], pts(b)[m[:, 1]]
            R_vu = tu.R_world_from_cam.T @ tv.R_world_from_cam
            t_vu_m = tu.R_world_from_cam.T @ (tv.position_m - tu.position_m)
            t_vu = t_vu_m / np.linalg.norm(t_vu_m)
            F = fundamental_from_essential(essential_from_pose(R_vu, t_vu), cv.K, cu.K)
            is_inlier = np.abs(sampson_error_px(F, homogeneous(pv), homogeneous(pu))) < 1.5
            x_v = normalized_from_pixel(pv, cv.K)
            lam_v, _ = triangulation_depths(R_vu, t_vu_m, x_v, normalized_from_pixel(pu, cu.K))
            X_w = (x_v * lam_v[:, None]) @ tv.R_world_from_cam.T + tv.position_m
            pairs.append(
                {
                    "pair": f"{cv.id}-{cu.id}",
                    "pts_v_px": pv,
                    "pts_u_px": pu,
                    "K_v": cv.K,
                    "K_u": cu.K,
                    "G_v": cv.R_level_from_cam,
                    "G_u": cu.R_level_from_cam,
                    "R_u_from_v": R_vu,
                    "eta_true_rad": float(wrap(tv.yaw_rad - tu.yaw_rad)),
                    "is_inlier": is_inlier,
                    "on_ground": np.abs(X_w[:, 2]) < 0.03,
                }
            )
    return pairs


def run_rendered(
    out_dir: str | Path,
    *,
    ground_truth: str | Path | None = None,
    routes=("eight-point", "five-point", "upright"),
    min_true_inliers: int = 15,
    config: TwoViewConfig | None = None,
    csv_out: str | Path | None = None,
) -> tuple[list[dict], list[dict]]:
    """The routes on the real matches of rendered pairs: per pair and route, inliers
    (found, and how many of the true ones), iterations, rotation and eta errors and
    CPU time; only pairs with at least ``min_true_inliers`` true inliers."""
    from pipeline.geometry.rotation import geodesic_angle_rad
    from pipeline.two_view.route import estimate_relative_yaw

    config = config or TwoViewConfig()
    rows = []
    for pr in load_rendered_pairs(out_dir, ground_truth):
        tin = pr["is_inlier"]
        if tin.sum() < min_true_inliers:
            continue
        for name in routes:
            c0 = time.process_time()
            model, info = estimate_relative_yaw(
                pr["pts_v_px"],
                pr["pts_u_px"],
                pr["K_v"],
                pr["K_u"],
                pr["G_v"],
                pr["G_u"],
                dataclasses.replace(config, route=name),
            )
            cpu = time.process_time() - c0
            ok = model is not None
            rows.append(
                {
                    "pair": pr["pair"],
                    "route": name,
                    "matches": len(tin),
                    "true_inliers": int(tin.sum()),
                    "ground_fraction": float(pr["on_ground"][tin].mean()),
                    "ok": ok,
                    "inliers": info.num_inliers,
                    "true_inliers_found": int((info.inlier_mask & tin).sum()),
                    "iterations": info.ransac_iterations,
                    "rotation_error_deg": math.degrees(
                        geodesic_angle_rad(model.R_u_from_v.T @ pr["R_u_from_v"])
                    )
                    if ok
                    else math.nan,
                    "eta_error_deg": math.degrees(abs(wrap(model.eta_rad - pr["eta_true_rad"])))
                    if ok
                    else math.nan,
                    "cpu_ms": 1e3 * cpu,
                }
            )
    summary = []
    for name in routes:
        sel = [r for r in rows if r["route"] == name]
        err = np.array([r["eta_error_deg"] for r in sel if r["ok"]])
        cpu = np.array([r["cpu_ms"] for r in sel])
        summary.append(
            {
                "route": name,
                "pairs": len(sel),
                "failed": sum(not r["ok"] for r in sel),
                "eta_over_1deg": int((err > 1.0).sum()),
                "median_deg": float(np.median(err)) if err.size else math.nan,
                "p90_deg": float(np.percentile(err, 90)) if err.size else math.nan,
                "max_deg": float(err.max()) if err.size else math.nan,
                "cpu_ms_mean": float(cpu.mean()) if cpu.size else math.nan,
                "cpu_ms_max": float(cpu.max()) if cpu.size else math.nan,
                "iterations_mean": float(np.mean([r["iterations"] for r in sel])),
            }
        )
    if csv_out is not None:
        from benchmarks import _common

        _common.write_csv(Path(csv_out), rows)
    return rows, summary


def _summarise(rows, routes, levels) -> list[dict]:
    out = []
    for s in levels:
        ref = None
        block = []
        for name in routes:
            sel = [r for r in rows if r["route"] == name and r["gravity_noise_deg"] == s]
            err = np.array([r["eta_error_deg"] for r in sel if r["ok"]])
            sig = np.array([r["eta_sigma_deg"] for r in sel if r["ok"]])
            t = np.array([r["time_ms"] for r in sel])
            c = np.array([r["cpu_ms"] for r in sel])
            z = err / sig if sig.size and np.all(np.isfinite(sig)) else np.array([math.nan])
            rec = {
                "gravity_noise_deg": s,
                "route": name,
                "pairs": len(sel),
                "failed": int(sum(not r["ok"] for r in sel)),
                "median_deg": float(np.median(err)) if err.size else math.nan,
                "rms_deg": float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
                "p90_deg": float(np.percentile(err, 90)) if err.size else math.nan,
                "max_deg": float(err.max()) if err.size else math.nan,
                "z_rms": float(np.sqrt(np.mean(z**2))) if err.size else math.nan,
                "time_ms": float(t.mean()) if t.size else math.nan,
                "cpu_ms": float(c.mean()) if c.size else math.nan,
            }
            if name == "pycolmap":
                ref = rec
            block.append(rec)
        for rec in block:
            if ref is not None and ref["median_deg"] > 0:
                rec["median_vs_pycolmap"] = rec["median_deg"] / ref["median_deg"]
                rec["time_vs_pycolmap"] = rec["cpu_ms"] / ref["cpu_ms"]
        out.extend(block)
    return out


_TABLE = (
    "gravity_noise_deg",
    "route",
    "pairs",
    "failed",
    "median_deg",
    "rms_deg",
    "p90_deg",
    "max_deg",
    "z_rms",
    "time_ms",
    "cpu_ms",
    "median_vs_pycolmap",
    "time_vs_pycolmap",
)


_RENDERED_TABLE = (
    "route",
    "pairs",
    "failed",
    "eta_over_1deg",
    "median_deg",
    "p90_deg",
    "max_deg",
    "cpu_ms_mean",
    "cpu_ms_max",
    "iterations_mean",
)


def _float_list(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers like 0,0.1,0.2") from None
    if any(v < 0 or not math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: noise levels must be finite and >= 0")
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench two-view`` (the common ``--out --seed --trials`` first)."""
    parser.add_argument(
        "--gravity-noise-deg",
        type=_float_list,
        default=DEFAULT_GRAVITY_NOISE_DEG,
        metavar="a,b,...",
        help="per-axis gravity noise levels in degrees (default 0,0.1,0.2,0.5)",
    )
    parser.add_argument(
        "--routes",
        default=None,
        help="comma-separated subset of: " + ", ".join(list(ROUTES) + ["pycolmap"]),
    )
    parser.add_argument(
        "--no-references",
        action="store_true",
        help="skip the pycolmap reference",
    )
    parser.add_argument(
        "--ground-fraction",
        type=float,
        default=0.0,
        metavar="F",
        help="share of each synthetic pair's points on the ground plane (default 0)",
    )
    parser.add_argument(
        "--rendered",
        default=None,
        metavar="CALIBRATE_OUT",
        help="instead of synthetic pairs: the routes on the matches stored in a "
        "`camnet calibrate` output folder, against its ground truth",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``camnet bench two-view`` from parsed arguments; prints the summary table."""
    from benchmarks import _common
    from pipeline.errors import ConfigError

    trials = args.trials if args.trials is not None else DEFAULT_TRIALS
    if trials < 1:
        raise ConfigError(f"--trials {trials}: must be at least 1")
    out = Path(args.out) if args.out else _common.default_out_dir("two-view")
    routes = [r.strip() for r in args.routes.split(",")] if args.routes else None
    if args.rendered:
        from pipeline.two_view.route import ROUTES as TWO_VIEW_ROUTES

        bad = [r for r in routes or () if r not in TWO_VIEW_ROUTES]
        if bad:
            raise ConfigError(
                f"--rendered: route {bad[0]!r} is not one of {', '.join(TWO_VIEW_ROUTES)}"
            )
        name = Path(args.rendered).name
        _, summary = run_rendered(
            args.rendered,
            routes=routes or ("eight-point", "five-point", "upright"),
            csv_out=out / f"rendered_{name}.csv",
        )
        print(_common.format_table(summary, _RENDERED_TABLE))
        _common.write_csv(out / f"rendered_{name}_summary.csv", summary)
        print(f"wrote {out}")
        return 0
    if not 0.0 <= args.ground_fraction <= 1.0:
        raise ConfigError(f"--ground-fraction {args.ground_fraction}: must be in [0, 1]")
    _, summary = run_two_view(
        out_dir=out,
        seed=args.seed,
        trials=trials,
        gravity_noise_deg=args.gravity_noise_deg,
        routes=routes,
        references="none" if args.no_references else "auto",
        ground_fraction=args.ground_fraction,
    )
    print(_common.format_table(summary, _TABLE))
    print(f"wrote {out}")
    return 0


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.two_view", description=__doc__)
    parser.add_argument("--out", default=None, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trials", type=int, default=None)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(_main())
