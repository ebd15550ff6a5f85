"""Stage ``two_view``: relative yaw of every matched pair (prefilter, then the two-view route)."""

from __future__ import annotations

import logging
import time

import numpy as np

from pipeline.config import MatchingConfig, TwoViewConfig, to_mapping
from pipeline.errors import InputError
from pipeline.frontend.executor import Executor, LocalExecutor
from pipeline.frontend.store import Store, settings_key
from pipeline.io.work_files import save_work_file
from pipeline.scene.cameras import CameraSet
from pipeline.stages.common import (
    finish_stage,
    load_features,
    progress,
    stage_clock,
    undistorted_keypoints,
    worker_count,
)
from pipeline.stages.pair_prefilter import lens_key_fields, prefilter_key, prefilter_row
from pipeline.stages.records import FeaturesOutput, PairGeometry, PairsOutput, TwoViewOutput
from pipeline.stages.workdir import WorkDir
from pipeline.two_view.cheirality import cheirality_ratio

__all__ = [
    "run_two_view",
]


logger = logging.getLogger(__name__)


#: Version of the two-view code behind a stored row; bump when a change alters results.
#: 2: with inexact gravity, eta from the given gravity when the images cannot tell the tilt.
#: 3: inexact gravity: plain RANSAC threshold, the prior's eta sigma at least the given fit's.
#: 4: inexact gravity: the gravity-prior refinement also from starts turned about the vertical.
#: 5: the given fit's bound (U5) on every pair again, searched by the starts or not.
#: 6: the focal lengths' share of var(eta) (U7); U5's bound only where the starts did not run.
_CODE_VERSION = 6

#: TwoViewConfig fields that do not change a pair's result (left out of its store key).
_NOT_KEYED = ("workers", "parallel_min_pairs", "parallel_min_seconds")

#: Pairs computed in this process first, timed (at most a quarter of them): they predict
#: the rest's cost.
_PROBE_PAIRS = 12


def _two_view_key(match_key: str, cam_v, cam_u, two_view_cfg) -> str:
    return settings_key(
        "two_view",
        code=_CODE_VERSION,
        matches=match_key,
        **lens_key_fields(cam_v, cam_u),
        G_v=cam_v.R_level_from_cam,
        G_u=cam_u.R_level_from_cam,
        sigma_v=cam_v.gravity_sigma_rad,
        sigma_u=cam_u.gravity_sigma_rad,
        focal_sigma_v=cam_v.focal_sigma_rel,
        focal_sigma_u=cam_u.focal_sigma_rel,
        two_view={k: v for k, v in to_mapping(two_view_cfg).items() if k not in _NOT_KEYED},
    )


def _two_view_payload(yaw, info, pts_v, pts_u, K_v, K_u, num_matches: int) -> dict:
    """Plain-data record of one pair's ``estimate_relative_yaw`` output (TwoViewInfo)."""
    ok = bool(info.ok) and yaw is not None
    out = {
        "ok": ok,
        "decision": "" if ok else (info.decision or "two-view geometry failed"),
        "num_matches": num_matches,
        "route": info.route,
        "inliers": int(info.num_inliers),
        "inlier_ratio": float(info.inlier_ratio),
        "iterations": int(info.ransac_iterations),
        "sampson_rms_px": None
        if not np.isfinite(info.sampson_rms_px)
        else float(info.sampson_rms_px),
    }
    if not ok:
        return out
    mask = np.asarray(info.inlier_mask, bool)
    R = np.asarray(yaw.R_u_from_v, float)
    t = np.asarray(yaw.t_u_from_v, float).reshape(3)
    hv = np.column_stack([pts_v[mask], np.ones(mask.sum())]) @ np.linalg.inv(K_v).T
    hu = np.column_stack([pts_u[mask], np.ones(mask.sum())]) @ np.linalg.inv(K_u).T
    out.update(
        eta_rad=float(yaw.eta_rad),
        eta_sigma_rad=float(yaw.eta_sigma_rad),
        eta_sigma_focal_rad=float(yaw.eta_sigma_focal_rad),
        residual_tilt_rad=float(yaw.residual_tilt_rad),
        cheirality_ratio=cheirality_ratio(R, t, hv, hu),
        R_u_from_v=R.tolist(),
        t_u_from_v=t.tolist(),
    )
    if yaw.yaw_profile is not None:
        # The yaw profile (issue 9): verify turns it into an honest eta sigma.
        prof = yaw.yaw_profile
        out["yaw_profile_step_rad"] = float(prof.offsets_rad[1] - prof.offsets_rad[0])
        out["yaw_profile_dchi2"] = [round(float(v), 3) for v in prof.dchi2]
    return out


def _option_warnings(config: TwoViewConfig, cams: CameraSet) -> list[str]:
    """Settings known to give confidently wrong yaws on the cameras given."""
    out = []
    inexact = [c.id for c in cams.cameras if c.gravity_sigma_rad > config.exact_gravity_sigma_rad]
    if config.route == "upright" and config.gravity_threshold_factor > 0 and inexact:
        out.append(
            f"two_view.gravity_threshold_factor = {config.gravity_threshold_factor:g} with "
            f"inexact gravity ({len(inexact)} cameras, e.g. {inexact[0]!r}): the RANSAC "
            "threshold grows by f * sigma (34 px at 14 deg field of view and 0.5 deg), "
            "nearly any match fits any model, and narrow views on a small object come out "
            "wrong (configs/object_ring_48.yaml at 0.5 deg: two-step yaws 7.6 deg RMS "
            "against 1.1 at the default 0, which is the setting measured; "
            "pipeline/config.py)"
        )
    return out


def _focal_sigma_summary(config: TwoViewConfig, cams: CameraSet) -> dict:
    """Which cameras state ``focal_sigma_percent`` and which take the config's default."""
    stated = [c.focal_sigma_rel for c in cams.cameras if c.focal_sigma_rel is not None]
    return {
        "default_percent": float(config.focal_sigma_percent),
        "cameras_at_default": len(cams.cameras) - len(stated),
        "stated_percent_range": [100.0 * min(stated), 100.0 * max(stated)] if stated else None,
    }


def run_two_view(
    workdir: WorkDir,
    config: TwoViewConfig,
    cams: CameraSet,
    features: FeaturesOutput,
    pairs: PairsOutput,
    *,
    matching: MatchingConfig,
    min_inliers: int,
    executor: Executor | None = None,
) -> TwoViewOutput:
    """Stage 3: relative yaw of every pair with enough matches (``pipeline.two_view.route``).

    Keypoints are undistorted with each camera's model before geometry. The pair
    ``(a, b)`` is the edge ``(s, t) = (v, u) = (a, b)``: ``eta = theta_a - theta_b``.
    Besides its own section it reads ``matching`` (``min_matches`` and the prefilter
    settings) and ``min_inliers`` (``verify.min_inliers``, the prefilter's bar).
    What the store lacks is computed first by ``executor``, one task per pair
    (``_pair_task``), and stored as it comes back. Without one, the first pairs are
    computed in this process and timed; the rest go to ``two_view.workers`` processes
    when they are ``parallel_min_pairs`` or more and predicted to take
    ``parallel_min_seconds`` or more inline, else stay here.
    Writes ``OUT/two_view.json`` and ``OUT/reports/two_view.json``; returns the record.
    """
    t0 = stage_clock()
    mcfg = matching
    min_matches = mcfg.min_matches
    warnings = _option_warnings(config, cams)
    for w in warnings:
        logger.warning("two-view: %s", w)
    prefilter_computed = 0
    records = []
    computed = cached = 0
    seconds = []
    with Store(workdir.store_path) as store:
        feats = load_features(features, store)
        pts = undistorted_keypoints(cams, feats)

        todo = list(_missing(store, cams, pairs, config, mcfg, min_inliers))
        args = (config, mcfg, min_inliers)
        if executor is None:
            executor, remote, estimate_s = _compute_locally(store, pts, cams, todo, *args)
        else:
            estimate_s = None
            remote = _compute_missing(executor, store, pts, cams, todo, *args)

        for p in progress(pairs.pairs, len(pairs.pairs), "two-view"):
            a, b = p.a, p.b
            rec = {
                "a": a,
                "b": b,
                "source": p.source,
                "target": p.target,
                "num_matches": p.num_matches,
            }
            records.append(rec)
            if p.num_matches < min_matches:
                rec.update(
                    ok=False,
                    stage="matching",
                    decision=(f"{p.num_matches} matches < matching.min_matches = {min_matches}"),
                )
                continue
            cv, cu = cams.cameras[a], cams.cameras[b]

            def matched(p=p, a=a, b=b):
                m = store.get_matches(p.matches_key)
                if m is None:
                    raise InputError(
                        f"matches of pair {p.source}-{p.target} are "
                        f"missing from {store.path}: rerun or use --force"
                    )
                return m, pts(a)[m[:, 0]], pts(b)[m[:, 1]]

            if mcfg.prefilter_threshold_px > 0:
                pkey = prefilter_key(p.matches_key, cv, cu, mcfg, min_inliers)
                pre = store.get_two_view(pkey)
                if pre is None:
                    _, pv, pu = matched()
                    ts = time.perf_counter()
                    pre = prefilter_row(pv, pu, cv, cu, mcfg, min_inliers)
                    store.put_two_view(pkey, pre, time.perf_counter() - ts)
                    prefilter_computed += 1
                rec["prefilter_inliers"] = pre["inliers"]
                if pre["inliers"] < min_inliers:
                    rec.update(
                        ok=False,
                        stage="prefilter",
                        decision=(
                            f"prefilter: {pre['inliers']} "
                            f"{pre.get('model', 'fundamental-matrix')} inliers "
                            f"< verify.min_inliers = {min_inliers}"
                        ),
                    )
                    continue
            key = _two_view_key(p.matches_key, cv, cu, config)
            payload = store.get_two_view(key)
            if payload is None:
                m, pv, pu = matched()
                payload = _two_view_row(pv, pu, cv, cu, config, len(m))
                dt = payload["seconds"]
                store.put_two_view(key, payload, dt)
                seconds.append(dt)
                computed += 1
            else:
                cached += 1
            rec.update(payload, stage="two_view")
            rec.setdefault(
                "gravity_sigma_rad", float(np.hypot(cv.gravity_sigma_rad, cu.gravity_sigma_rad))
            )
    # The pairs the executor computed were read back from the store above: count them.
    prefilter_computed += remote["prefilter"]
    computed, cached = computed + len(remote["seconds"]), cached - len(remote["seconds"])
    seconds += remote["seconds"]
    output = TwoViewOutput(config.route, tuple(_pair_geometry(r) for r in records))
    save_work_file(workdir, output)
    n_ok = sum(bool(r.get("ok")) for r in records)
    tried = sum(r.get("stage") == "two_view" for r in records)
    finish_stage(
        workdir,
        "two_view",
        t0,
        {
            "route": config.route,
            "num_pairs_tried": tried,
            "num_pairs_prefiltered_out": sum(r.get("stage") == "prefilter" for r in records),
            "prefilter_computed": prefilter_computed,
            "num_pairs_ok": n_ok,
            "computed": computed,
            "from_store": cached,
            "seconds_per_pair": float(np.mean(seconds)) if seconds else None,
            "executor": executor.describe(),
            # Local: the inline seconds the first pairs predicted for the others.
            "parallel_estimate_s": None if estimate_s is None else round(estimate_s, 3),
            # The focal lengths' sigma behind each pair's share of eta_sigma (upright.py U7).
            "focal_sigma": _focal_sigma_summary(config, cams),
            "decisions": warnings
            + [
                f"{r['source']}-{r['target']}: {r['decision']}"
                for r in records
                if r.get("stage") == "two_view" and not r.get("ok")
            ],
        },
    )
    logger.info(
        "two-view (%s): %d of %d pairs gave a relative yaw (%d computed, %d from the store)",
        config.route,
        n_ok,
        tried,
        computed,
        cached,
    )
    return output


def _two_view_row(pv, pu, cv, cu, config: TwoViewConfig, num_matches: int) -> dict:
    """The stored two-view result of one pair (``estimate_relative_yaw``), timed."""
    from pipeline.two_view.route import estimate_relative_yaw

    ts = time.perf_counter()
    yaw, info = estimate_relative_yaw(
        pv,
        pu,
        cv.K,
        cu.K,
        cv.R_level_from_cam,
        cu.R_level_from_cam,
        config,
        gravity_sigma_v_rad=cv.gravity_sigma_rad,
        gravity_sigma_u_rad=cu.gravity_sigma_rad,
        focal_sigma_v=cv.focal_sigma_rel,
        focal_sigma_u=cu.focal_sigma_rel,
    )
    payload = _two_view_payload(yaw, info, pv, pu, cv.K, cu.K, num_matches)
    payload["seconds"] = time.perf_counter() - ts
    return payload


def _pair_task(
    pv, pu, cv, cu, config, mcfg, min_inliers: int, need_prefilter: bool, need_two_view: bool
):
    """One pair's missing rows (a task): ``(prefilter row or None, its s, two-view row or None)``.

    The two-view row is left out when it is stored or the prefilter (computed here) drops
    the pair.
    """
    pre = pre_s = None
    if need_prefilter:
        ts = time.perf_counter()
        pre = prefilter_row(pv, pu, cv, cu, mcfg, min_inliers)
        pre_s = time.perf_counter() - ts
        if pre["inliers"] < min_inliers:
            return pre, pre_s, None
    if not need_two_view:
        return pre, pre_s, None
    return pre, pre_s, _two_view_row(pv, pu, cv, cu, config, len(pv))


def _missing(store, cams, pairs, config, mcfg, min_inliers):
    """``(pair, prefilter key or None, two-view key or None)`` of each pair with a row to
    compute: a key is given where that row is missing (the prefilter is computed first).
    Pairs the stored prefilter drops, or with both rows stored, are left out.
    """
    for p in pairs.pairs:
        if p.num_matches < mcfg.min_matches:
            continue
        cv, cu = cams.cameras[p.a], cams.cameras[p.b]
        pkey = pre = None
        if mcfg.prefilter_threshold_px > 0:
            pkey = prefilter_key(p.matches_key, cv, cu, mcfg, min_inliers)
            pre = store.get_two_view(pkey)
            if pre is not None and pre["inliers"] < min_inliers:
                continue
        key = _two_view_key(p.matches_key, cv, cu, config)
        need_pre = pkey is not None and pre is None
        need_two_view = store.get_two_view(key) is None
        if need_pre or need_two_view:
            yield p, (pkey if need_pre else None), (key if need_two_view else None)


def _compute_locally(store, pts, cams, todo, config, mcfg, min_inliers):
    """``todo`` on this machine: the first pairs here, timed; the rest in
    ``two_view.workers`` processes when they are predicted to take
    ``parallel_min_seconds`` or more, else here too.

    Returns ``(executor of the rest, _compute_missing's counts, predicted seconds)``.
    """
    args = (config, mcfg, min_inliers)
    workers = worker_count(config.workers)
    probe = todo
    if workers > 1 and len(todo) >= config.parallel_min_pairs:
        probe = todo[: max(2, min(_PROBE_PAIRS, len(todo) // 4))]
    # The first pair untimed: it loads the compiled kernels.
    inline = LocalExecutor(1)
    done = _compute_missing(inline, store, pts, cams, probe[:1], *args)
    ts = time.perf_counter()
    timed = _compute_missing(inline, store, pts, cams, probe[1:], *args)
    per_pair = (time.perf_counter() - ts) / max(len(probe) - 1, 1)
    rest = todo[len(probe) :]
    estimate_s = per_pair * len(rest)
    par = bool(rest) and estimate_s >= config.parallel_min_seconds
    executor = LocalExecutor(workers if par else 1, processes=par)
    more = _compute_missing(executor, store, pts, cams, rest, *args)
    return executor, {k: done[k] + timed[k] + more[k] for k in done}, estimate_s


def _compute_missing(executor, store, pts, cams, todo, config, mcfg, min_inliers) -> dict:
    """Compute (with ``executor``) and store the prefilter and two-view rows the store lacks.

    ``todo`` is :func:`_missing`'s list: the pairs the loop of ``run_two_view`` would
    compute, with the same keys; the loop then reads them back (and computes itself whatever
    this missed). Each task carries the pair's matched points only (two ``(K, 2)`` float64
    arrays).
    """
    jobs = []  # (prefilter key or None, two-view key)
    done = {"prefilter": 0, "seconds": []}

    def tasks():
        for p, pkey, key in todo:
            m = store.get_matches(p.matches_key)
            if m is None:
                continue  # the loop names the missing matches
            jobs.append((pkey, key))
            pv, pu = pts(p.a)[m[:, 0]], pts(p.b)[m[:, 1]]
            cv, cu = cams.cameras[p.a], cams.cameras[p.b]
            yield pv, pu, cv, cu, config, mcfg, min_inliers, pkey is not None, key is not None

    for j, (pre, pre_s, payload) in executor.map_unordered(_pair_task, tasks()):
        pkey, key = jobs[j]
        if pre is not None:
            store.put_two_view(pkey, pre, pre_s)
            done["prefilter"] += 1
        if payload is not None:
            store.put_two_view(key, payload, payload["seconds"])
            done["seconds"].append(payload["seconds"])
    return done


def _pair_geometry(rec: dict) -> PairGeometry:
    """The record of one pair (the store's payload holds the pose as lists)."""
    rec = dict(rec)
    if rec.get("R_u_from_v") is not None:
        rec["R_u_from_v"] = tuple(tuple(float(x) for x in r) for r in rec["R_u_from_v"])
    if rec.get("t_u_from_v") is not None:
        rec["t_u_from_v"] = tuple(float(x) for x in rec["t_u_from_v"])
    if rec.get("yaw_profile_dchi2") is not None:
        rec["yaw_profile_dchi2"] = tuple(float(x) for x in rec["yaw_profile_dchi2"])
    return PairGeometry(**rec)
