"""``camnet bench real``: camnet (and, with ``--colmap``, COLMAP) on real photographs.

For every image set with a ``truth_yaws.json`` or a render's ``ground_truth.yaml``
(:func:`truth_file`; default: every set in the shared real-data
folder, ``$CAMNET_REALDATA`` or ``<repo>/../shared/realdata``; see :func:`find_realdata`),
the benchmark runs ``camnet calibrate`` in-process (``pipeline.stages.run.run_calibrate``, the
default config plus ``--set`` overrides, ``force=True``) and reports:

- cameras estimated / total and the number of components;
- the offset-aligned yaw error against ``truth_yaws.json`` (RMS and max, degrees), and the
  same for the two-step yaws when the result carries ``yaw_two_step_rad`` (a refinement
  stage then puts its own yaws in ``yaw_rad``);
- edge z statistics: ``z_e = wrap(eta_e - (theta_s - theta_t)) / eta_sigma_e`` with the
  true yaws, the ``eta_sigma`` the front end stated for the edge (:func:`edge_z_statistics`):
  std, median ``|z|``, how many ``|z| > 5``, the worst 3 edges;
- ``uncovered_over_1deg``: cameras more than 1 deg off whose stated ``yaw_sigma_deg`` does
  not cover the error (``|e| > 3 sigma``; issue 9 allows none), ``e`` the error relative to
  the component's anchor, as the sigma is (:func:`uncovered_cameras`);
- ``camera_z_rms``, ``camera_z_over_3``: over the cameras with a stated ``yaw_sigma_deg >
  0``, ``z = yaw_error_anchored_deg / yaw_sigma_deg`` (the sigma is the yaw's relative to
  the component's anchor, as that error is): its RMS, and how many ``|z| > 3``. The truth's
  own error is in ``z`` too (squirrel36's truth is good to about 0.15 deg);
- the wall (and CPU) time of each stage from ``OUT/reports/<stage>.json``, and the total.

Yaw errors (CONVENTIONS.md, "Errors against ground truth")
----------------------------------------------------------
camnet: per camera ``d_v = wrap(theta_hat_v - theta_v)``; within each component the best
offset ``c`` (circular mean of its ``d_v``) is removed: ``e_v = wrap(d_v - c)``. RMS and max
are over every estimated camera with truth (:func:`aligned_yaw_errors_deg`).

COLMAP (``--colmap``, needs pycolmap from the ``bench`` extra)
--------------------------------------------------------------
On the same images, in a scratch folder: SIFT features (pycolmap's defaults, CPU), one
COLMAP camera per distinct intrinsics of ``cameras.yaml`` (model PINHOLE, or FULL_OPENCV when
a distortion is given; ``has_prior_focal_length``), exhaustive matching with COLMAP's own
geometric verification, then two mappers on the same database:

- **incremental** (``pycolmap.incremental_mapping``) with the intrinsics held fixed
  (``ba_refine_focal_length = ba_refine_principal_point = ba_refine_extra_params = False``).
  COLMAP's incremental mapper has no use for gravity;
- **global** (GLOMAP, ``pycolmap.global_mapping``) with one ``PosePrior`` per image whose
  ``gravity`` is the camera's down vector of ``cameras.yaml`` (COLMAP's camera frame is the
  OpenCV optical frame, like ours, so the vector is passed as it is),
  ``rotation_averaging.use_gravity = True`` and the intrinsics fixed in its bundle
  adjustments. Its final bundle adjustment does not hold gravity;
- both again with the focal length refined in their bundle adjustments
  (``colmap-incremental-focal``, ``colmap-global-focal``; principal point and distortion
  held), the freedom camnet's ``refine.focal`` has.

Of each mapper's reconstructions the one with the most registered images is scored;
cameras not in it count as not registered. COLMAP's world frame is arbitrary (any rotation,
translation and scale), so its rotations are turned into camnet yaws with the information
camnet itself has, the gravity of ``cameras.yaml`` (:func:`colmap_yaws_from_rotations`):

1. the down direction of COLMAP's world is the normalised sum over the registered cameras
   of ``R_cam_from_world_v^T d_v`` (the least-squares unit vector);
2. ``Q``, the smallest rotation taking it to ``(0, 0, -1)``, makes the world z up;
   ``R_world_from_cam_v = Q R_cam_from_world_v^T``;
3. ``theta_v`` is the yaw of the z rotation nearest to ``R_world_from_cam_v G_v^T``
   (``G_v`` from ``d_v``; ``pipeline.geometry.yaw.yaw_from_upright``, the same extraction the
   front end applies to an edge), so a COLMAP rotation that agrees with the stated gravity
   gives the azimuth of its optical axis, exactly how ``truth_yaws.json`` defines yaw;
4. the azimuth of ``Q`` about z is free; it is one global offset, removed as for camnet
   (circular mean over the registered cameras, then ``wrap(d_v - c)``).

So both get the same gravity and the same one-offset alignment: nothing is fitted to the
truth but the single offset that camnet's errors also drop. The angle between
``Q R_cam_from_world_v^T d_v`` and the world down, per camera, measures how far COLMAP's
rotations disagree with the stated gravity (``tilt_disagreement_median_deg``). The
correlation of COLMAP's per-camera errors with camnet's, and the RMS of their difference
(``error_corr_with_camnet``, ``error_diff_rms_deg``), tell an error both share (in the
truth, the intrinsics or the gravity both are given) from one of either method. For the
same reason each COLMAP row has ``edge_z_std_floor``: camnet's edges, their sigmas raised by
the floor (``z_std_floor``), against that reconstruction's yaws instead of the truth's
(:func:`edge_z_against_yaws`). COLMAP's features, matches and adjustment are its own, so
where that is near 1 and ``z_std_floor`` is not, the edges' excess error is in the truth
(fountain-P11: 1.49 against the truth, 0.96-0.98 against COLMAP's two mappers).

Outputs in ``--out`` (default ``./bench-out/real-<UTC timestamp>/``, never
``benchmarks/results`` unless given): ``results.md`` (the tables), ``camnet.csv`` (one row per
set), ``comparison.csv`` (one row per set and method), ``stages.csv`` (stage times),
``cameras.csv`` (per-camera errors), ``yaw_errors.png`` (per-camera aligned yaw error,
camnet vs COLMAP), ``results.json`` and ``meta.json`` (machine, versions, command line, load
average at start and end). The calibration and COLMAP work folders go to ``--work``
(default ``./bench-out/real-<timestamp>/work``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks import _common
from pipeline.errors import InputError
from pipeline.geometry.angles import wrap
from pipeline.geometry.gravity import level_from_cam_from_down
from pipeline.geometry.yaw import yaw_from_upright

__all__ = [
    "CAMERA_COLUMNS",
    "CAMNET_COLUMNS",
    "COMPARE_COLUMNS",
    "ENV_VAR",
    "STAGE_NAMES",
    "ColmapYaws",
    "EdgeZStats",
    "add_arguments",
    "aligned_yaw_errors_deg",
    "colmap_yaws_from_rotations",
    "edge_z_against_yaws",
    "edge_z_statistics",
    "find_realdata",
    "find_sets",
    "run",
    "run_camnet_set",
    "run_colmap_set",
    "uncovered_cameras",
]

logger = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
#: Environment variable naming the real-data folder (a folder of sets, or one set).
ENV_VAR = "CAMNET_REALDATA"
#: The calibrate stages, in order (``pipeline.stages.workdir.STAGES``).
STAGE_NAMES = ("features", "matching", "two_view", "verify", "estimate", "refine", "report")

CAMNET_COLUMNS = [
    "set",
    "cameras_estimated",
    "cameras_total",
    "components",
    "yaw_rms_deg",
    "yaw_max_deg",
    "two_step_rms_deg",
    "two_step_max_deg",
    "edges",
    "z_std",
    "z_median_abs",
    "z_over_5",
    "z_std_floor",
    "z_over_5_floor",
    "uncovered_over_1deg",
    "camera_z_rms",
    "camera_z_over_3",
    "worst_edges",
    *[f"{s}_s" for s in STAGE_NAMES],
    "estimator_s",
    "total_s",
    "cpu_s",
]
COMPARE_COLUMNS = [
    "set",
    "method",
    "cameras_registered",
    "cameras_total",
    "yaw_rms_deg",
    "yaw_max_deg",
    "rms_ratio_to_camnet",
    "wall_s",
    "cpu_s",
    "wall_ratio_to_camnet",
    "tilt_disagreement_median_deg",
    "error_corr_with_camnet",
    "error_diff_rms_deg",
    "edge_z_std_floor",
    "note",
]
STAGE_COLUMNS = ["set", "stage", "wall_s", "cpu_s", "share_of_total"]
CAMERA_COLUMNS = [
    "set",
    "camera",
    "true_yaw_deg",
    "camnet_err_deg",
    "camnet_two_step_err_deg",
    "colmap_incremental_err_deg",
    "colmap_global_err_deg",
    "colmap_incremental_focal_err_deg",
    "colmap_global_focal_err_deg",
]


# --- finding the data ------------------------------------------------------------------


def find_realdata(env: Mapping[str, str] | None = None) -> tuple[Path | None, str]:
    """The real-data folder, or None and why.

    ``$CAMNET_REALDATA`` when set (it must exist), else the first ``shared/realdata`` found
    going up from the repository (``<repo>/../shared/realdata`` first; a git worktree in a
    subfolder finds the main checkout's).

    Returns
    -------
    path : Path or None
    reason : str
        Where it was looked for, when ``path`` is None (else ``""``).
    """
    env = os.environ if env is None else env
    if env.get(ENV_VAR):
        p = Path(env[ENV_VAR])
        if p.is_dir():
            return p, ""
        return None, f"{ENV_VAR}={p} is not a folder"
    tried = []
    for parent in REPO.parents:
        cand = parent / "shared" / "realdata"
        tried.append(str(cand))
        if cand.is_dir():
            return cand, ""
    return None, f"no real-data folder: {ENV_VAR} is unset and none of {', '.join(tried[:3])}"


def truth_file(set_dir: str | Path) -> Path | None:
    """The set's truth: ``truth_yaws.json``, else a render's ``ground_truth.yaml``, or None.

    So that ``camnet render LAYOUT --out D`` then ``camnet bench real --data D`` works.
    """
    for name in ("truth_yaws.json", "ground_truth.yaml"):
        if (Path(set_dir) / name).is_file():
            return Path(set_dir) / name
    return None


def find_sets(dirs: Iterable[str | Path]) -> tuple[list[Path], list[str]]:
    """Image sets among ``dirs``: each a set (has a truth: ``truth_file``) or a folder of sets.

    Returns
    -------
    sets : list of Path
        In the order given; the sets of a folder sorted by name.
    skipped : list of str
        One reason per folder left out.
    """
    sets: list[Path] = []
    skipped: list[str] = []
    for d in map(Path, dirs):
        if truth_file(d) is not None:
            sets.append(d)
        elif d.is_dir():
            found = False
            for sub in sorted(p for p in d.iterdir() if p.is_dir()):
                if truth_file(sub) is not None:
                    sets.append(sub)
                    found = True
                else:
                    skipped.append(f"{sub}: no truth_yaws.json or ground_truth.yaml")
            if not found:
                skipped.append(f"{d}: no set with a truth_yaws.json or ground_truth.yaml in it")
        else:
            skipped.append(f"{d}: not a folder")
    return sets, skipped


# --- errors against truth ----------------------------------------------------------------


def aligned_yaw_errors_deg(
    yaw_rad_by_id: Mapping[str, float | None],
    true_rad_by_id: Mapping[str, float],
    component_by_id: Mapping[str, object] | None = None,
) -> dict[str, float]:
    """Offset-aligned yaw errors (degrees) by camera, one offset per component.

    ``d_v = wrap(yaw_v - true_v)``; within each component ``e_v = wrap(d_v - c)`` with ``c``
    the circular mean of its ``d_v`` (CONVENTIONS.md, "Errors against ground truth").
    Cameras without a yaw (None, NaN) or without truth are left out.

    Examples
    --------
    >>> e = aligned_yaw_errors_deg({"a": 0.0, "b": 0.1, "c": 3.1},
    ...                            {"a": 1.0, "b": 1.1, "c": 1.0}, {"a": 0, "b": 0, "c": 1})
    >>> {k: round(v, 9) for k, v in e.items()}
    {'a': 0.0, 'b': 0.0, 'c': 0.0}
    """
    groups: dict[object, list[str]] = {}
    for cid, y in yaw_rad_by_id.items():
        if y is None or not math.isfinite(float(y)) or cid not in true_rad_by_id:
            continue
        comp = None if component_by_id is None else component_by_id.get(cid)
        groups.setdefault(comp, []).append(cid)
    out: dict[str, float] = {}
    for ids in groups.values():
        d = wrap(np.array([float(yaw_rad_by_id[i]) - true_rad_by_id[i] for i in ids]))
        c = math.atan2(float(np.mean(np.sin(d))), float(np.mean(np.cos(d))))
        for i, e in zip(ids, np.degrees(wrap(d - c)), strict=True):
            out[i] = float(e)
    return out


def _rms_max(errors_deg: Mapping[str, float]) -> tuple[float | None, float | None]:
    if not errors_deg:
        return None, None
    e = np.array(list(errors_deg.values()))
    return float(np.sqrt(np.mean(e**2))), float(np.max(np.abs(e)))


@dataclass(frozen=True)
class EdgeZStats:
    """How the front end's stated ``eta_sigma`` matches its errors against truth.

    ``z_e = wrap(eta_e - (theta_s - theta_t)) / eta_sigma_e``: for honest sigmas and
    Gaussian errors, ``z`` ~ N(0, 1) (std 1, median ``|z|`` 0.674, ``|z| > 5`` never).

    Attributes
    ----------
    num_edges : int
        Edges with truth at both ends and a positive sigma.
    z_std, z_median_abs : float
        ``std(z)`` (about zero, not about the mean) and ``median |z|``; NaN without edges.
    num_abs_over_5 : int
    worst : tuple of tuple
        The largest ``|z|`` first: ``(source, target, z, error_deg, sigma_deg)``.
    """

    num_edges: int
    z_std: float
    z_median_abs: float
    num_abs_over_5: int
    worst: tuple

    def worst_text(self) -> str:
        """The worst edges as ``s-t z=... (err ... deg, sigma ... deg)``, ``; ``-joined."""
        return "; ".join(
            f"{s}-{t} z={z:+.1f} (err {e:+.3f} deg, sigma {sd:.4f} deg)"
            for s, t, z, e, sd in self.worst
        )


def edge_z_statistics(
    edges: Sequence[Mapping], true_rad_by_id: Mapping[str, float], worst: int = 3
) -> EdgeZStats:
    """Edge z statistics of a result's edges against true yaws.

    Parameters
    ----------
    edges : sequence of mapping
        Each with ``source``, ``target``, ``eta_rad`` (paper eq. 1: ``eta = wrap(theta_s -
        theta_t + eps)``) and ``eta_sigma_rad`` or ``eta_sigma_deg`` (``result.json`` edges).
    true_rad_by_id : mapping of str to float
    worst : int
        How many of the largest ``|z|`` to list.

    Examples
    --------
    >>> e = [{"source": "a", "target": "b", "eta_rad": 0.01, "eta_sigma_rad": 0.01},
    ...      {"source": "b", "target": "c", "eta_rad": -0.06, "eta_sigma_rad": 0.01}]
    >>> s = edge_z_statistics(e, {"a": 0.0, "b": 0.0, "c": 0.0}, worst=1)
    >>> s.num_edges, round(s.z_std, 6), s.num_abs_over_5, s.worst[0][:3]
    (2, 4.301163, 1, ('b', 'c', -6.0))
    """
    rows = []
    for e in edges:
        s, t = e["source"], e["target"]
        if s not in true_rad_by_id or t not in true_rad_by_id:
            continue
        sig = e.get("eta_sigma_rad")
        if sig is None and e.get("eta_sigma_deg") is not None:
            sig = math.radians(e["eta_sigma_deg"])
        if sig is None or not sig > 0:
            continue
        err = float(wrap(e["eta_rad"] - (true_rad_by_id[s] - true_rad_by_id[t])))
        rows.append((s, t, err / sig, math.degrees(err), math.degrees(sig)))
    if not rows:
        return EdgeZStats(0, float("nan"), float("nan"), 0, ())
    z = np.array([r[2] for r in rows])
    order = np.argsort(-np.abs(z), kind="stable")[:worst]
    return EdgeZStats(
        num_edges=len(rows),
        z_std=float(np.sqrt(np.mean(z**2))),
        z_median_abs=float(np.median(np.abs(z))),
        num_abs_over_5=int(np.sum(np.abs(z) > 5)),
        worst=tuple(rows[i] for i in order),
    )


def with_edge_floor(result: Mapping) -> list[dict]:
    """The result's edges with each sigma raised by its component's refinement floor,
    ``sqrt(sigma^2 + floor^2)`` (``refinement.components[].edge_sigma_floor_deg``,
    pipeline/refine/edge_floor.py); edges of components without one as they are.

    >>> r = {"edges": [{"component": 0, "eta_sigma_deg": 0.03}],
    ...      "refinement": {"components": [{"id": 0, "edge_sigma_floor_deg": 0.04}]}}
    >>> round(with_edge_floor(r)[0]["eta_sigma_deg"], 6)
    0.05
    """
    comps = (result.get("refinement") or {}).get("components") or []
    floor = {c["id"]: c.get("edge_sigma_floor_deg") for c in comps}
    out = []
    for e in result["edges"]:
        f = floor.get(e.get("component"))
        e = dict(e)
        if f and e.get("eta_sigma_deg") is not None:
            e["eta_sigma_deg"] = math.hypot(e["eta_sigma_deg"], f)
            e.pop("eta_sigma_rad", None)
        out.append(e)
    return out


# --- COLMAP rotations to camnet yaws --------------------------------------------------------


def edge_z_against_yaws(
    edges: Sequence[Mapping], truth_rad: Mapping[str, float], errors_deg: Mapping
) -> float | None:
    """``z_std`` of ``edges`` against another method's yaws: ``truth + aligned error``.

    The one offset of the alignment cancels in every edge's difference.

    >>> e = [{"source": "a", "target": "b", "eta_rad": 0.02, "eta_sigma_rad": 0.01}]
    >>> round(edge_z_against_yaws(e, {"a": 0.0, "b": 0.0}, {"a": 1.0, "b": 1.0 - 1.1459156}), 6)
    0.0
    """
    yaws = {
        k: truth_rad[k] + math.radians(v)
        for k, v in errors_deg.items()
        if v is not None and k in truth_rad
    }
    z = edge_z_statistics(edges, yaws)
    return z.z_std if z.num_edges else None


@dataclass(frozen=True)
class ColmapYaws:
    """Yaws of cameras posed by COLMAP, in a z-up world made from their gravity.

    Attributes
    ----------
    yaw_rad : (N,) float64
        camnet yaws, up to one global offset (the free azimuth of the levelled world).
    down_world : (3,) float64
        The estimated down direction in COLMAP's world frame (unit).
    world_from_colmap : (3, 3) float64
        ``Q``: COLMAP world to the z-up world (``Q @ down_world = (0, 0, -1)``).
    tilt_disagreement_rad : (N,) float64
        Angle between each camera's stated down vector mapped into the z-up world by
        COLMAP's rotation and the world down: zero when COLMAP agrees with the gravity.
    """

    yaw_rad: np.ndarray
    down_world: np.ndarray
    world_from_colmap: np.ndarray
    tilt_disagreement_rad: np.ndarray


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation ``Q`` with ``Q a = b`` (unit vectors; Rodrigues)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def colmap_yaws_from_rotations(R_cam_from_world: np.ndarray, down_cam: np.ndarray) -> ColmapYaws:
    """camnet yaws of cameras from COLMAP's ``cam_from_world`` rotations and their gravity.

    Steps 1-3 of the module docstring: the world down is the normalised sum of
    ``R_v^T d_v``, ``Q`` the smallest rotation taking it to ``(0, 0, -1)``, and ``theta_v``
    the yaw of ``Q R_v^T G_v^T`` (``pipeline.geometry.yaw.yaw_from_upright``).

    Parameters
    ----------
    R_cam_from_world : (N, 3, 3)
        COLMAP ``image.cam_from_world().rotation.matrix()`` (optical frame x right, y down,
        z forward, as ours), any world frame.
    down_cam : (N, 3)
        Each camera's unit down vector in its optical frame (``cameras.yaml`` gravity).

    Returns
    -------
    ColmapYaws

    Examples
    --------
    A level camera looking along +x of a z-up world has ``R_cam_from_world = C0^T``:

    >>> from pipeline.geometry.gravity import C0_LEVEL_FROM_OPTICAL as C0
    >>> r = colmap_yaws_from_rotations(C0.T[None], np.array([[0.0, 1.0, 0.0]]))
    >>> round(float(r.yaw_rad[0]), 12), r.down_world.round(12).tolist()
    (0.0, [0.0, 0.0, -1.0])
    """
    R = np.asarray(R_cam_from_world, dtype=np.float64)
    d = np.asarray(down_cam, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or d.shape != (R.shape[0], 3) or not len(R):
        raise ValueError(
            f"expected R_cam_from_world (N, 3, 3) and down_cam (N, 3) with N >= 1, got "
            f"{R.shape} and {d.shape}"
        )
    down_each = np.einsum("nji,nj->ni", R, d)  # R_v^T d_v, in COLMAP's world
    s = down_each.sum(axis=0)
    down_world = s / np.linalg.norm(s)
    Q = _rotation_taking(down_world, np.array([0.0, 0.0, -1.0]))
    yaw = np.empty(len(R))
    for v in range(len(R)):
        G = level_from_cam_from_down(d[v] / np.linalg.norm(d[v]))
        yaw[v] = yaw_from_upright(Q @ R[v].T @ G.T)[0]
    cosang = np.clip((down_each @ Q.T) @ np.array([0.0, 0.0, -1.0]), -1.0, 1.0)
    return ColmapYaws(yaw, down_world, Q, np.arccos(cosang))


# --- camnet on one set ----------------------------------------------------------------------


def _two_step_by_id(result: dict) -> dict[str, float | None] | None:
    """The two-step yaws of a result when it has them (per camera ``yaw_two_step_rad``)."""
    cams = result["cameras"]
    if any("yaw_two_step_rad" in c for c in cams):
        return {c["id"]: c.get("yaw_two_step_rad") for c in cams}
    top = result.get("yaw_two_step_rad")
    if isinstance(top, Mapping):
        return dict(top)
    if isinstance(top, list) and len(top) == len(cams):
        return {c["id"]: y for c, y in zip(cams, top, strict=True)}
    return None


def _two_step_components(workdir, comp: dict) -> dict:
    """Each camera's SO(2) component (``OUT/estimate.json``): the two-step yaws are in its
    frame even where the refinement moved the camera into another component (a merge)."""
    from pipeline.io.work_files import load_work_file

    if not workdir.json_exists("estimate"):
        return comp
    net = load_work_file(workdir, "estimate").network
    ids = list(comp)
    if len(ids) != len(net.component):
        return comp
    return {k: int(c) for k, c in zip(ids, net.component, strict=True)}


def uncovered_cameras(cams: list[dict], limit_deg: float = 1.0, sigmas: float = 3.0) -> int:
    """Estimated cameras of a result more than ``limit_deg`` off whose stated sigma does
    not cover the error (``|e| > sigmas * yaw_sigma_deg``, none stated counting as 0).

    ``e`` is ``yaw_error_anchored_deg``: the sigma is the yaw's relative to its component's
    anchor (whose own sigma is 0), and so is that error. (The offset-aligned error counted
    an anchor as uncovered whenever its component's alignment moved it by 1 deg.)

    Examples
    --------
    >>> uncovered_cameras([
    ...     {"yaw_error_anchored_deg": 0.0, "yaw_sigma_deg": 0.0},   # an anchor
    ...     {"yaw_error_anchored_deg": 2.0, "yaw_sigma_deg": 0.5},   # 4 sigma: counted
    ...     {"yaw_error_anchored_deg": -2.0, "yaw_sigma_deg": 1.0},  # covered
    ...     {"yaw_error_anchored_deg": 0.9, "yaw_sigma_deg": 0.01},  # under 1 deg
    ...     {"yaw_error_anchored_deg": 1.5, "yaw_sigma_deg": None},  # no sigma: counted
    ...     {"yaw_error_anchored_deg": None, "yaw_sigma_deg": None},  # not estimated
    ... ])
    2
    """
    n = 0
    for c in cams:
        e, s = c.get("yaw_error_anchored_deg"), c.get("yaw_sigma_deg") or 0.0
        if e is not None and abs(e) > limit_deg and abs(e) > sigmas * s:
            n += 1
    return n


def run_camnet_set(set_dir: str | Path, work: str | Path, overrides: Sequence[str] = ()) -> dict:
    """``camnet calibrate`` on one set, in-process, and its figures against the truth.

    Parameters
    ----------
    set_dir : path
        Folder with ``cameras.yaml``, the images and ``truth_yaws.json`` (or a render's
        ``ground_truth.yaml``).
    work : path
        The calibration's output folder (recomputed: ``force=True``).
    overrides : sequence of str
        ``section.key=value`` config overrides.

    Returns
    -------
    dict
        ``row`` (the ``CAMNET_COLUMNS`` row), ``errors_deg`` and ``two_step_errors_deg`` (by
        camera), ``stages`` (wall and CPU seconds per stage), ``truth_rad``, ``ids``.
    """
    from pipeline.config import load_config
    from pipeline.io.truth_yaws import load_truth_yaws
    from pipeline.stages.run import run_calibrate
    from pipeline.stages.workdir import WorkDir

    set_dir = Path(set_dir)
    truth_path = truth_file(set_dir)
    truth = load_truth_yaws(truth_path)
    config = load_config(None, list(overrides))
    t0, c0 = time.perf_counter(), time.process_time()
    run = run_calibrate(set_dir, work, config, ground_truth=truth_path, force=True)
    total_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    result = run.result
    cams = result["cameras"]
    ids = [c["id"] for c in cams]
    est = {c["id"]: c.get("yaw_rad") if c["status"] == "estimated" else None for c in cams}
    comp = {c["id"]: c.get("component") for c in cams}
    errs = aligned_yaw_errors_deg(est, truth, comp)
    rms, mx = _rms_max(errs)
    two = _two_step_by_id(result)
    two_errs = {}
    if two is not None:
        two = {k: (v if est.get(k) is not None else None) for k, v in two.items()}
        two_errs = aligned_yaw_errors_deg(two, truth, _two_step_components(run.workdir, comp))
    two_rms, two_max = _rms_max(two_errs)
    z = edge_z_statistics(result["edges"], truth)
    zf = edge_z_statistics(with_edge_floor(result), truth)
    uncovered = uncovered_cameras(cams)
    cz = np.array(
        [
            c["yaw_error_anchored_deg"] / c["yaw_sigma_deg"]
            for c in cams
            if c.get("yaw_sigma_deg") and c.get("yaw_error_anchored_deg") is not None
        ]
    )
    wd = WorkDir(work)
    stages = {}
    for s in STAGE_NAMES:
        path = wd.root / "reports" / f"{s}.json"
        rep = json.loads(path.read_text()) if path.is_file() else {}
        stages[s] = {"wall_s": rep.get("wall_s"), "cpu_s": rep.get("cpu_s")}
        if s == "estimate":
            stages[s]["estimator_s"] = (rep.get("timing_s") or {}).get("total")
    row = {
        "set": set_dir.name,
        "cameras_estimated": sum(c["status"] == "estimated" for c in cams),
        "cameras_total": len(cams),
        "components": len(result["components"]),
        "yaw_rms_deg": rms,
        "yaw_max_deg": mx,
        "two_step_rms_deg": two_rms,
        "two_step_max_deg": two_max,
        "edges": len(result["edges"]),
        "z_std": z.z_std,
        "z_median_abs": z.z_median_abs,
        "z_over_5": z.num_abs_over_5,
        "z_std_floor": zf.z_std,
        "z_over_5_floor": zf.num_abs_over_5,
        "uncovered_over_1deg": uncovered,
        "camera_z_rms": float(np.sqrt(np.mean(cz**2))) if cz.size else None,
        "camera_z_over_3": int(np.sum(np.abs(cz) > 3.0)),
        "worst_edges": z.worst_text(),
        **{f"{s}_s": stages[s]["wall_s"] for s in STAGE_NAMES},
        "estimator_s": stages["estimate"].get("estimator_s"),
        "total_s": total_s,
        "cpu_s": cpu_s,
    }
    return {
        "row": row,
        "errors_deg": errs,
        "two_step_errors_deg": two_errs,
        "stages": stages,
        "truth_rad": truth,
        "ids": ids,
        "edges_floor": [
            {k: e.get(k) for k in ("source", "target", "eta_rad", "eta_sigma_rad", "eta_sigma_deg")}
            for e in with_edge_floor(result)
        ],
        "camnet_metrics": result.get("metrics", {}),
        "edge_z": {
            "num_edges": z.num_edges,
            "z_std": z.z_std,
            "z_median_abs": z.z_median_abs,
            "num_abs_over_5": z.num_abs_over_5,
            "worst": [list(w) for w in z.worst],
        },
    }


# --- COLMAP on one set ----------------------------------------------------------------------


def _colmap_camera(cam) -> tuple[str, str]:
    """(COLMAP model name, params string) holding ``cam``'s intrinsics."""
    k = cam.intrinsics
    dist = [float(x) for x in cam.distortion]
    if not any(dist):
        return "PINHOLE", f"{k.fx!r},{k.fy!r},{k.cx!r},{k.cy!r}"
    if len(dist) > 8:
        raise InputError(
            f"camera {cam.id!r}: {len(dist)} distortion coefficients; COLMAP's FULL_OPENCV "
            "takes at most 8 (k1 k2 p1 p2 k3 k4 k5 k6)"
        )
    params = [k.fx, k.fy, k.cx, k.cy, *dist, *[0.0] * (8 - len(dist))]
    return "FULL_OPENCV", ",".join(repr(float(p)) for p in params)


def _score_reconstructions(recs: dict, name_to_cam: dict, truth: dict) -> dict:
    """Yaw errors of the largest reconstruction of a mapper (module docstring)."""
    if not recs:
        return {"registered": 0, "errors_deg": {}, "note": "no reconstruction"}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    names, rots, downs = [], [], []
    for im in rec.images.values():
        if not im.has_pose or im.name not in name_to_cam:
            continue
        names.append(im.name)
        rots.append(np.asarray(im.cam_from_world().rotation.matrix(), float))
        downs.append(np.asarray(name_to_cam[im.name].down_cam, float))
    if not names:
        return {"registered": 0, "errors_deg": {}, "note": "no posed image"}
    conv = colmap_yaws_from_rotations(np.array(rots), np.array(downs))
    ids = [name_to_cam[n].id for n in names]
    errs = aligned_yaw_errors_deg(dict(zip(ids, conv.yaw_rad, strict=True)), truth)
    note = f"{len(recs)} reconstructions, scored the largest" if len(recs) > 1 else ""
    return {
        "registered": len(ids),
        "errors_deg": errs,
        "yaw_rad": dict(zip(ids, conv.yaw_rad.tolist(), strict=True)),
        "tilt_disagreement_median_deg": float(np.degrees(np.median(conv.tilt_disagreement_rad))),
        "num_reconstructions": len(recs),
        "note": note,
    }


#: COLMAP's mapper runs on one database: label -> (mapper, focal length refined). The
#: intrinsics are held in the first two, as camnet's were before it estimated a focal
#: scale (``refine.focal``); the "-focal" runs give COLMAP the same freedom.
COLMAP_MAPPERS = {
    "colmap-incremental": ("incremental", False),
    "colmap-global": ("global", False),
    "colmap-incremental-focal": ("incremental", True),
    "colmap-global-focal": ("global", True),
}


def run_colmap_set(
    set_dir: str | Path, work: str | Path, *, threads: int = -1, seed: int = 0
) -> dict:
    """COLMAP's incremental and global mappers on one set (module docstring).

    Returns
    -------
    dict
        ``timings`` (wall and CPU seconds of ``features``, ``matching``, ``incremental``,
        ``global``), and per mapper (``incremental``, ``global``) ``registered``,
        ``errors_deg`` by camera, ``tilt_disagreement_median_deg``, ``wall_s`` / ``cpu_s``
        (features + matching + that mapper), ``note``.
    """
    import pycolmap

    from pipeline.io.cameras import load_cameras
    from pipeline.io.truth_yaws import load_truth_yaws

    set_dir, work = Path(set_dir), Path(work)
    cams = load_cameras(set_dir / "cameras.yaml")
    truth = load_truth_yaws(truth_file(set_dir))
    root = Path(os.path.commonpath([str(Path(c.image).resolve().parent) for c in cams.cameras]))
    name_to_cam = {Path(c.image).resolve().relative_to(root).as_posix(): c for c in cams.cameras}
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()
    pycolmap.logging.minloglevel = 2
    pycolmap.set_random_seed(seed)
    timings: dict[str, dict[str, float]] = {}

    def clock(name, t0):
        timings[name] = {
            "wall_s": time.perf_counter() - t0[0],
            "cpu_s": time.process_time() - t0[1],
        }

    t = (time.perf_counter(), time.process_time())
    groups: dict[tuple[str, str], list[str]] = {}
    for name, cam in name_to_cam.items():
        if Path(cam.image).is_file():
            groups.setdefault(_colmap_camera(cam), []).append(name)
    for (model, params), names in groups.items():
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        reader.camera_params = params
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = threads
        pycolmap.extract_features(
            db_path,
            root,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    db = pycolmap.Database.open(db_path)
    try:
        for im in db.read_all_images():
            prior = pycolmap.PosePrior()
            prior.corr_data_id = im.data_id
            prior.gravity = np.asarray(name_to_cam[im.name].down_cam, float)
            db.write_pose_prior(prior)
    finally:
        db.close()
    clock("features", t)

    t = (time.perf_counter(), time.process_time())
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    pycolmap.match_exhaustive(db_path, matching_options=matching, device=pycolmap.Device.cpu)
    clock("matching", t)

    out: dict = {"timings": timings}
    for mapper, focal in COLMAP_MAPPERS.values():
        name = mapper + ("-focal" if focal else "")
        t = (time.perf_counter(), time.process_time())
        (work / name).mkdir(exist_ok=True)
        if mapper == "incremental":
            inc = pycolmap.IncrementalPipelineOptions()
            inc.ba_refine_focal_length = focal
            inc.ba_refine_principal_point = False
            inc.ba_refine_extra_params = False
            inc.num_threads = threads
            inc.random_seed = seed
            recs = pycolmap.incremental_mapping(db_path, root, work / name, options=inc)
        else:
            glo = pycolmap.GlobalPipelineOptions()
            glo.num_threads = threads
            glo.random_seed = seed
            glo.mapper.rotation_averaging.use_gravity = True
            ba = glo.mapper.bundle_adjustment
            ba.refine_focal_length = focal
            ba.refine_principal_point = False
            ba.refine_extra_params = False
            recs = pycolmap.global_mapping(db_path, root, work / name, options=glo)
        clock(name, t)
        out[name] = _score_reconstructions(recs, name_to_cam, truth)

    front = {k: timings["features"][k] + timings["matching"][k] for k in ("wall_s", "cpu_s")}
    for mapper in out.keys() - {"timings"}:
        out[mapper]["wall_s"] = front["wall_s"] + timings[mapper]["wall_s"]
        out[mapper]["cpu_s"] = front["cpu_s"] + timings[mapper]["cpu_s"]
    out["num_cameras"] = len(cams.cameras)
    return out


# --- the benchmark ------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``camnet bench real`` (beside the common ``--out --seed --trials``)."""
    for action in parser._actions:  # the common --out's help names benchmarks/results
        if "--out" in action.option_strings:
            action.help = "output folder (default ./bench-out/real-<UTC timestamp>/)"
    parser.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="DIR",
        help=f"image sets, or folders of sets (default ${ENV_VAR} or ../shared/realdata)",
    )
    parser.add_argument(
        "--colmap",
        action="store_true",
        help="also run COLMAP (pycolmap: SIFT, exhaustive matching, incremental and global "
        "mappers) on the same images",
    )
    parser.add_argument(
        "--colmap-threads",
        type=int,
        default=-1,
        help="pycolmap threads (default -1: all cores)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="camnet config override for every calibration (repeatable)",
    )
    parser.add_argument(
        "--work",
        default=None,
        metavar="DIR",
        help="calibration and COLMAP work folders (default ./bench-out/real-<timestamp>/work)",
    )


def _md_table(rows: Sequence[Mapping], columns: Sequence[str], floatfmt: str = ".4g") -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [_common._fmt(r.get(c), floatfmt).replace("|", "/") for c in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plot(path: Path, per_set: list[dict]) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not per_set:
        return None
    fig, axes = plt.subplots(len(per_set), 1, figsize=(8.0, 3.0 * len(per_set)), squeeze=False)
    for ax, s in zip(axes[:, 0], per_set, strict=True):
        ids = s["camnet"]["ids"]
        x = np.arange(len(ids))
        series = [("camnet", s["camnet"]["errors_deg"], "o-")]
        if s["camnet"]["two_step_errors_deg"]:
            series.append(("camnet two-step", s["camnet"]["two_step_errors_deg"], "^:"))
        if s.get("colmap"):
            col = s["colmap"]
            for key, label, style in (
                ("incremental", "COLMAP incremental", "s--"),
                ("global", "COLMAP global (GLOMAP)", "d--"),
                ("incremental-focal", "COLMAP incremental, focal refined", "s:"),
                ("global-focal", "COLMAP global, focal refined", "d:"),
            ):
                if key in col:
                    series.append((label, col[key]["errors_deg"], style))
        for label, errs, style in series:
            y = [errs.get(i, np.nan) for i in ids]
            ax.plot(x, y, style, markersize=4, label=label)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title(s["name"], fontsize=9)
        ax.set_ylabel("aligned yaw error (deg)")
        step = max(1, len(ids) // 12)
        ax.set_xticks(x[::step])
        ax.set_xticklabels(ids[::step], fontsize=7)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("camera")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _compare_rows(name: str, cam: dict, col: dict | None) -> list[dict]:
    r = cam["row"]
    rows = [
        {
            "set": name,
            "method": "camnet",
            "cameras_registered": r["cameras_estimated"],
            "cameras_total": r["cameras_total"],
            "yaw_rms_deg": r["yaw_rms_deg"],
            "yaw_max_deg": r["yaw_max_deg"],
            "rms_ratio_to_camnet": 1.0,
            "wall_s": r["total_s"],
            "cpu_s": r["cpu_s"],
            "wall_ratio_to_camnet": 1.0,
        }
    ]
    if col is None:
        return rows
    for label, (mapper, focal) in COLMAP_MAPPERS.items():
        key = mapper + ("-focal" if focal else "")
        if key not in col:  # results of a run before the focal variants
            continue
        m = col[key]
        rms, mx = _rms_max(m["errors_deg"])
        rows.append(
            {
                "set": name,
                "method": label,
                "cameras_registered": m["registered"],
                "cameras_total": col["num_cameras"],
                "yaw_rms_deg": rms,
                "yaw_max_deg": mx,
                "rms_ratio_to_camnet": rms / r["yaw_rms_deg"]
                if rms is not None and r["yaw_rms_deg"]
                else None,
                "wall_s": m["wall_s"],
                "cpu_s": m["cpu_s"],
                "wall_ratio_to_camnet": m["wall_s"] / r["total_s"],
                "tilt_disagreement_median_deg": m.get("tilt_disagreement_median_deg"),
                **_error_agreement(cam["errors_deg"], m["errors_deg"]),
                "edge_z_std_floor": edge_z_against_yaws(
                    cam.get("edges_floor", ()), cam["truth_rad"], m["errors_deg"]
                ),
                "note": m.get("note", ""),
            }
        )
    return rows


def _error_agreement(a: Mapping[str, float | None], b: Mapping[str, float | None]) -> dict:
    """Correlation and RMS difference of two methods' per-camera aligned errors.

    Errors the two share (correlation near 1, small difference) are in what both are given
    (the truth, the intrinsics, the gravity), not in either method.

    >>> _error_agreement({"a": 0.1, "b": -0.1, "c": 0.0}, {"a": 0.2, "b": -0.2, "c": 0.0})
    {'error_corr_with_camnet': 1.0, 'error_diff_rms_deg': 0.08164965809277261}
    """
    keys = [k for k in a if a.get(k) is not None and b.get(k) is not None]
    if len(keys) < 3:
        return {"error_corr_with_camnet": None, "error_diff_rms_deg": None}
    x = np.array([a[k] for k in keys], float)
    y = np.array([b[k] for k in keys], float)
    corr = float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else None
    return {
        "error_corr_with_camnet": None if corr is None else round(corr, 12),
        "error_diff_rms_deg": float(np.sqrt(np.mean((x - y) ** 2))),
    }


def run(args: argparse.Namespace) -> int:
    """Run the benchmark (``camnet bench real``); returns the exit code."""
    out = Path(args.out) if getattr(args, "out", None) else _common.default_out_dir("real")
    default_root = out
    work = Path(args.work) if getattr(args, "work", None) else default_root / "work"
    load_start = list(os.getloadavg())
    skipped: list[str] = []
    if args.data:
        sets, skipped = find_sets(args.data)
    else:
        root, why = find_realdata()
        if root is None:
            print(f"bench real: skipped: {why}")
            return 0
        sets, skipped = find_sets([root])
    for s in skipped:
        print(f"bench real: skipped {s}")
    if not sets:
        print("bench real: no image set with a truth_yaws.json or ground_truth.yaml; nothing to do")
        return 0
    if args.colmap:
        try:
            import pycolmap  # noqa: F401
        except ModuleNotFoundError:
            raise InputError(
                "bench real --colmap needs pycolmap (the bench extra: pip install 'camnet[bench]')"
            ) from None

    t_start = time.perf_counter()
    per_set, cam_rows, cmp_rows, stage_rows, camera_rows = [], [], [], [], []
    main_cols = [c for c in CAMNET_COLUMNS if c != "worst_edges" and not c.endswith("_s")]
    time_cols = ["set", *[f"{s}_s" for s in STAGE_NAMES], "estimator_s", "total_s", "cpu_s"]
    cmp_cols = [c for c in COMPARE_COLUMNS if c != "note"]

    def write_outputs() -> Path | None:
        """Write every output for the sets done so far (after each set: a long run that
        is stopped keeps what it finished)."""
        wall = time.perf_counter() - t_start
        out.mkdir(parents=True, exist_ok=True)
        _common.write_csv(out / "camnet.csv", cam_rows, CAMNET_COLUMNS)
        _common.write_csv(out / "comparison.csv", cmp_rows, COMPARE_COLUMNS)
        _common.write_csv(out / "stages.csv", stage_rows, STAGE_COLUMNS)
        _common.write_csv(out / "cameras.csv", camera_rows, CAMERA_COLUMNS)
        plot = _plot(out / "yaw_errors.png", per_set)
        md = [
            "# camnet bench real",
            "",
            "Offset-aligned yaw errors in degrees against `truth_yaws.json` (module docstring of "
            "`benchmarks/real.py`: one offset per component for camnet, one for COLMAP's largest "
            "reconstruction after levelling it with the cameras' gravity).",
            "",
            "## camnet",
            "",
            _md_table(cam_rows, main_cols),
            "",
            "Worst edges (z = eta error vs truth / stated eta_sigma):",
            "",
            *[f"- {r['set']}: {r['worst_edges']}" for r in cam_rows],
            "",
            "## Wall time per calibrate stage (s)",
            "",
            _md_table(cam_rows, time_cols, ".3g"),
            "",
            "## camnet beside COLMAP",
            "",
            _md_table(cmp_rows, cmp_cols),
            "",
        ]
        colmap_rows = [r for r in stage_rows if r["stage"].startswith("colmap")]
        if colmap_rows:
            md += [
                "## COLMAP time per phase (s; features and matching serve both mappers)",
                "",
                _md_table(colmap_rows, ["set", "stage", "wall_s", "cpu_s"], ".3g"),
                "",
            ]
        md.append(
            f"Load average (1, 5, 15 min) at the start {[round(x, 2) for x in load_start]}, at the end "
            f"{[round(x, 2) for x in os.getloadavg()]}; machine and versions in meta.json."
        )
        (out / "results.md").write_text("\n".join(md))
        (out / "results.json").write_text(
            json.dumps(_common._jsonable({"sets": per_set, "skipped": skipped}), indent=1) + "\n"
        )
        _common.write_meta(
            out,
            command=["camnet", "bench", "real", *sys.argv[3:]]
            if sys.argv[1:3] == ["bench", "real"]
            else sys.argv,
            seeds={"colmap_random_seed": args.seed},
            timings_s={"total": wall, **{r["set"]: r["total_s"] for r in cam_rows}},
            extra={
                "load_average_start": load_start,
                "load_average_end": list(os.getloadavg()),
                "sets_done": [p["name"] for p in per_set],
                "sets": [str(s) for s in sets],
                "skipped": skipped,
                "camnet_overrides": list(args.overrides),
                "colmap": bool(args.colmap),
                "colmap_threads": args.colmap_threads,
                "work": str(work),
            },
        )
        return plot

    for set_dir in sets:
        name = set_dir.name
        print(f"bench real: {name}: camnet calibrate ...", flush=True)
        cam = run_camnet_set(set_dir, work / name / "camnet", args.overrides)
        col = None
        if args.colmap:
            print(f"bench real: {name}: COLMAP ...", flush=True)
            col = run_colmap_set(
                set_dir, work / name / "colmap", threads=args.colmap_threads, seed=args.seed
            )
        per_set.append({"name": name, "path": str(set_dir), "camnet": cam, "colmap": col})
        cam_rows.append(cam["row"])
        cmp_rows.extend(_compare_rows(name, cam, col))
        total = cam["row"]["total_s"]
        for s in STAGE_NAMES:
            st = cam["stages"][s]
            stage_rows.append(
                {
                    "set": name,
                    "stage": s,
                    "wall_s": st["wall_s"],
                    "cpu_s": st["cpu_s"],
                    "share_of_total": st["wall_s"] / total if st["wall_s"] is not None else None,
                }
            )
        if col is not None:
            for mapper in col["timings"]:
                st = col["timings"][mapper]
                stage_rows.append(
                    {
                        "set": name,
                        "stage": f"colmap {mapper}",
                        "wall_s": st["wall_s"],
                        "cpu_s": st["cpu_s"],
                    }
                )
        for cid in cam["ids"]:
            camera_rows.append(
                {
                    "set": name,
                    "camera": cid,
                    "true_yaw_deg": math.degrees(cam["truth_rad"][cid])
                    if cid in cam["truth_rad"]
                    else None,
                    "camnet_err_deg": cam["errors_deg"].get(cid),
                    "camnet_two_step_err_deg": cam["two_step_errors_deg"].get(cid),
                    **{
                        f"colmap_{key.replace('-', '_')}_err_deg": col[key]["errors_deg"].get(cid)
                        if col and key in col
                        else None
                        for key in ("incremental", "global", "incremental-focal", "global-focal")
                    },
                }
            )
        plot = write_outputs()
    print()
    print(_common.format_table(cam_rows, main_cols))
    print()
    print(_common.format_table(cam_rows, time_cols, ".3g"))
    print()
    print(_common.format_table(cmp_rows, cmp_cols))
    print(f"\nwrote {out} ({'plot ' + plot.name if plot else 'no plot'}); work folders in {work}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m benchmarks.real", description=__doc__)
    p.add_argument("--out", default=None)
    p.add_argument("--seed", type=int, default=0)
    add_arguments(p)
    sys.exit(run(p.parse_args()))
