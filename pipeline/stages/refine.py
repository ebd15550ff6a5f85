"""Stage ``refine``: multi-view refinement of the SO(2) estimate (``pipeline.refine``).

Reads the edges the estimate kept (``EstimateOutput.kept``), their matches (store) and
two-view poses (``TwoViewOutput``); the inliers of each pair are the matches within
``refine.inlier_threshold_px`` Sampson distance of its pose. Per component of the
estimate, ``pipeline.refine.network.refine_component`` builds tracks, places the cameras
and runs the gravity-constrained bundle adjustment, each observation weighted by its
keypoint's size when ``refine.observation_sigma = "scale"`` (``sizes_px`` of the
features; ``pipeline.refine.bundle``, "Per-observation noise"). Writes ``OUT/refine.json``
(:class:`~pipeline.stages.records.RefineOutput`: per camera the two-step and refined
yaw, sigma, position; per component what was decided), ``OUT/colmap/`` (COLMAP text
model of the largest refined component) and ``OUT/reports/refine.json``. Resumable:
``refine.json`` carries the key of its inputs, and a rerun with the same key keeps it.

Growing the largest component (``refine.register_cameras``, ``refine.merge_components``):
the cameras outside it are resected against its points from their stored matches, the
pairs the earlier stages dropped included (``pipeline.refine.resection``). A camera the
SO(2) stage left out joins alone; another component joins whole when its resected
cameras agree on one yaw offset, and the union is refined again (``_grow_largest``). Its
cameras then report the largest component's frame, with ``registered_component`` set.

Covisible pairs (``refine.covisible_pairs``): where retrieval chose the pairs, two cameras
whose pair was never matched may still observe many of a component's points, their tracks
meeting through other cameras: the wide-baseline pairs of a ring that image similarity
ranks low, and that tie its geometry most (object_ring_48: 271 pairs matched, 486 more
share 15 points or more). Every pair that was matched but gave no verified inliers (its
two-view geometry failed, or the verify stage or the SO(2) estimate dropped the edge:
where gravity is less exact than cameras.yaml says, object_ring_48 without its sigma, 119
of 551) is taken too, with its stored matches, when ``refine.covisible_dropped_min_matches``
of them agree, whatever points its cameras share: where the SO(2) estimate dropped every
edge across a cut of the ring, no track crosses it (``_covisible_candidates``). All are
matched after the other steps and their matches checked against the refined epipolar
geometry; those that join two tracks of different cameras, or extend one to a camera it
lacks, are added (``pipeline.refine.tracks.consistent_additions``: the others are in one
track already or would make one contradictory, which ``build_tracks`` drops whole) and the
component is refined again with them (``_match_covisible``), kept when accepted and no
camera is lost.
COLMAP matches every pair and merges its tracks; this is the part of that the refined
geometry says is worth it.

Wrong basins (``refine.reseat_cameras``, ``_reseat``): each refined camera is resected
against the points the other cameras place; one far from where its correspondences put it
is started there and the component refined again (``_reseat_once``); where only the
full-circle resection finds that yaw, the camera is turned together with the cameras tied
to the rest through it alone (``_move_block``), and kept there when the truncated cost
says so; two yaws alike are settled by three refinements (``_settle_ambiguous``). The
first check (``_reseat_once``) runs again after the covisible pairs, whose matches tie a
camera to points it did not share before.

Yaw sigmas: every decision of the stage (which solution to keep, which camera sits in a
wrong basin) compares the adjustments' own covariances. The sigmas reported are those of
the kept solution, scaled up where the delete-a-group jackknife over its tracks says the
tracks move the yaws more (``refine.sigma_jackknife_groups``,
``pipeline.refine.jackknife``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor

import networkx as nx
import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from pipeline.config import MatchingConfig, RefineConfig, to_mapping
from pipeline.errors import InputError
from pipeline.frontend.grey_images import GreyImages
from pipeline.frontend.matching import match_descriptors, match_settings
from pipeline.frontend.store import Store, settings_key
from pipeline.geometry.angles import wrap
from pipeline.io.colmap import colmap_text_files
from pipeline.io.work_files import load_work_file, save_work_file
from pipeline.refine.edge_floor import edge_sigma_floor
from pipeline.refine.keypoint_adjustment import adjust_track_keypoints
from pipeline.refine.network import (
    RefineOptions,
    focal_share_sigma,
    jackknife_sigma,
    refine_component,
)
from pipeline.refine.resection import AMBIGUITY_DCHI2, resect_known_gravity
from pipeline.refine.tracks import PairMatches, build_tracks, consistent_additions
from pipeline.scene.cameras import CameraSet
from pipeline.stages.common import (
    finish_stage,
    load_features,
    stage_clock,
    undistorted_keypoints,
    worker_count,
)
from pipeline.stages.records import (
    EstimateOutput,
    FeaturesOutput,
    PairsOutput,
    RefinedCamera,
    RefinedComponent,
    RefineGround,
    RefineOutput,
    RefineTracks,
    TwoViewOutput,
)
from pipeline.stages.workdir import WorkDir
from pipeline.two_view.epipolar import (
    essential_from_pose,
    fundamental_from_essential,
    homogeneous,
    sampson_error_px,
)

__all__ = ["refine_options", "run_refine"]

logger = logging.getLogger(__name__)

#: Bumped when the refinement's code changes what it computes (part of the stage key).
_CODE_VERSION = 46
#: Half-width of the yaw window in which ``_reseat_once`` checks each refined camera.
_CHECK_WINDOW_RAD = float(np.radians(15.0))


def refine_options(config: RefineConfig) -> RefineOptions:
    """The thresholds of ``refine_component`` from the config section."""
    return RefineOptions(
        min_triangulation_angle_deg=config.min_triangulation_angle_deg,
        max_reprojection_px=config.max_reprojection_px,
        huber_px=config.huber_px,
        pixel_sigma_px=config.pixel_sigma_px,
        max_iterations=config.max_iterations,
        camera_step_sigmas=config.camera_step_sigmas,
        min_tracks=config.min_tracks,
        min_camera_observations=config.min_camera_observations,
        max_yaw_change_deg=config.max_yaw_change_deg,
        ground_tolerance=config.ground_tolerance,
        screening_iterations=config.screening_iterations,
        final_huber_sigmas=config.final_huber_sigmas,
        final_pass_alpha=config.final_pass_alpha,
        gravity_prior=config.gravity_prior,
        gravity_vce_iterations=config.gravity_vce_iterations,
        gravity_sigma_start_deg=config.gravity_sigma_start_deg,
        gravity_test_alpha=config.gravity_test_alpha,
        focal=config.focal,
        focal_max_change=config.focal_max_change,
        focal_min_change=config.focal_min_change,
        focal_test_alpha=config.focal_test_alpha,
    )


def _adjusted_features(cams, feats, tracks, pm, config: RefineConfig):
    """``feats`` with the tracks' keypoints moved by ``adjust_track_keypoints``, and the
    ``KeypointAdjustment``."""
    t0 = time.perf_counter()
    image = GreyImages(cams, blur_sigma_px=1.0)
    adj = adjust_track_keypoints(
        tracks, pm, [None if f is None else f.keypoints_px for f in feats], image,
        radius=config.keypoint_patch_radius_px, keypoint_sigma_px=config.keypoint_sigma_px,
        workers=worker_count(config.workers),
    )  # fmt: skip
    out = list(feats)
    for c in np.unique(tracks.camera):
        s = tracks.camera == c
        kp = feats[c].keypoints_px.copy()
        kp[tracks.keypoint[s]] += adj.delta_px[s]
        out[c] = dataclasses.replace(feats[c], keypoints_px=kp)
    logger.info(
        "refine: keypoints of %d observations adjusted along %d of %d matches (median move "
        "%.3f px) in %.1f s", tracks.num_observations, adj.num_aligned, adj.num_edges,
        adj.median_move_px, time.perf_counter() - t0,
    )  # fmt: skip
    return out, adj


def _f(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _two_step_only(estimate: EstimateOutput, reason: str) -> RefineOutput:
    net = estimate.network
    std = net.yaw_std_rad
    cams = tuple(
        RefinedCamera(
            id=cid,
            yaw_two_step_rad=_f(net.yaw_rad[i]),
            yaw_rad=_f(net.yaw_rad[i]),
            yaw_sigma_rad=None if std is None else _f(std[i]),
            yaw_refined=False,
            position_m=None,
            num_observations=0,
            reason=reason,
        )
        for i, cid in enumerate(estimate.graph.camera_ids)
    )
    return RefineOutput(method="none", positions_metric=False, cameras=cams, reason=reason)


def run_refine(
    workdir: WorkDir,
    config: RefineConfig,
    cams: CameraSet,
    features: FeaturesOutput,
    pairs: PairsOutput,
    two_view: TwoViewOutput,
    estimate: EstimateOutput,
    matching: MatchingConfig | None = None,
    focal_sigma_default_rel: float = 0.02,
) -> RefineOutput:
    """Stage 6: tracks, known-rotation positions, gravity-constrained bundle adjustment.

    Parameters
    ----------
    workdir : WorkDir
    config : RefineConfig
    cams : CameraSet
    features, pairs, two_view, estimate
        The records of the earlier stages: keypoints (store keys), matches (store
        keys), two-view poses, and the SO(2) estimate with the edges it kept.
    matching : MatchingConfig, optional
        How the covisible pairs are matched (``refine.covisible_pairs``; default: the
        defaults).
    focal_sigma_default_rel : float
        Focal sigma (fraction) of a camera whose cameras.yaml states none
        (``two_view.focal_sigma_percent`` / 100): ``refine.focal_share``.

    Returns
    -------
    RefineOutput
        Also written to ``OUT/refine.json``.
    """
    t0 = stage_clock()
    matching = MatchingConfig() if matching is None else matching
    if config.method == "none":
        out = _two_step_only(estimate, "refine.method = none: two-step yaw kept")
        save_work_file(workdir, out)
        finish_stage(workdir, "refine", t0, {"method": "none", "decisions": ["skipped"]})
        return out
    tv = {(p.a, p.b): p for p in two_view.pairs}
    mk = {(p.a, p.b): p.matches_key for p in pairs.pairs}
    kept = estimate.kept
    net = estimate.network
    fsig = np.array([
        focal_sigma_default_rel if c.focal_sigma_rel is None else c.focal_sigma_rel
        for c in cams.cameras
    ])  # fmt: skip
    key = settings_key(
        "refine",
        code=_CODE_VERSION,
        # Threads do not change the result.
        refine={k: v for k, v in to_mapping(config).items() if k != "workers"},
        features=[f.features_key for f in features.cameras],
        edges=[(k.a, k.b, mk[(k.a, k.b)]) for k in kept],
        poses=[[*tv[(k.a, k.b)].R_u_from_v, tv[(k.a, k.b)].t_u_from_v] for k in kept],
        yaws=[_f(y) for y in net.yaw_rad],
        K=[c.K for c in cams.cameras],
        G=[c.R_level_from_cam for c in cams.cameras],
        gravity_sigma=[c.gravity_sigma_rad for c in cams.cameras],
        height=[c.height_m for c in cams.cameras],
        focal_sigma=fsig.tolist(),
        matching=match_settings(matching) if config.covisible_pairs else None,
    )
    if workdir.json_exists("refine"):
        old = load_work_file(workdir, "refine")
        if old.key == key:
            logger.info("refine: inputs unchanged, kept %s", workdir.path("refine"))
            finish_stage(
                workdir,
                "refine",
                t0,
                {"method": config.method, "from_store": True, "decisions": []},
            )
            return old
    N = len(cams.cameras)
    rejected: dict[int, str] = {}  # camera -> why the refinement rejected its yaw
    with Store(workdir.store_path) as store:
        feats = load_features(features, store)
        pts = undistorted_keypoints(cams, feats)

        pm = []
        n_inl = 0
        for k in kept:
            a, b = k.a, k.b
            m = store.get_matches(mk[(a, b)])
            if m is None:
                raise InputError(
                    f"matches of pair {k.source}-{k.target} are missing from "
                    f"{store.path}: rerun or use --force"
                )
            rec = tv[(a, b)]
            inl = _pose_inliers(
                np.array(rec.R_u_from_v), np.array(rec.t_u_from_v), cams.cameras[a].K,
                cams.cameras[b].K, pts(a)[m[:, 0]], pts(b)[m[:, 1]], config.inlier_threshold_px,
            )  # fmt: skip
            n_inl += int(inl.sum())
            pm.append(PairMatches(a, b, m[inl, 0], m[inl, 1]))
    num_kp = np.array([0 if f is None else len(f.keypoints_px) for f in feats])
    tracks = build_tracks(pm, num_kp)
    adj = None
    if config.keypoint_adjustment:
        feats, adj = _adjusted_features(cams, feats, tracks, pm, config)
        pts = undistorted_keypoints(cams, feats)
    obs_px = np.zeros((tracks.num_observations, 2))
    for i in np.unique(tracks.camera):
        s = tracks.camera == i
        obs_px[s] = pts(int(i))[tracks.keypoint[s]]
    raw_kp = [None if f is None else f.keypoints_px for f in feats]
    obs_sigma = _observation_sigma(tracks, feats, config)
    K = np.stack([c.K for c in cams.cameras])
    G = np.stack([c.R_level_from_cam for c in cams.cameras])
    gsig = np.array([c.gravity_sigma_rad for c in cams.cameras])
    hm = np.array([np.nan if c.height_m is None else c.height_m for c in cams.cameras])
    yaw_ts = np.asarray(net.yaw_rad, np.float64)
    estimated = np.array([s == "estimated" for s in estimate.camera_status])
    comp_of = np.where(estimated, np.asarray(net.component), -1)
    yaw = yaw_ts.copy()
    std = net.yaw_std_rad
    sig = np.full(N, np.nan) if std is None else np.asarray(std, np.float64).copy()
    refined = np.zeros(N, bool)
    pos = np.full((N, 3), np.nan)
    down = np.full((N, 3), np.nan)  # refined gravity where the adjustment estimated it
    n_obs = np.zeros(N, np.int64)
    comps, decisions, best = [], [], None
    opts = refine_options(config)
    metric_all = True

    def sigma_of(t):
        return _observation_sigma(t, feats, config)
    # BLAS threads capped: the solves are small, and spare threads only spin on a shared
    # machine (their CPU time counted against the stage).
    def blas():
        return (
            threadpool_limits(limits=config.blas_threads, user_api="blas")
            if config.blas_threads is not None
            else contextlib.nullcontext()
        )

    with blas():
        results = [
            (c_id, refine_component(
                K, G, gsig, hm, yaw_ts, comp_of == c_id, int(net.component_anchor[c_id]),
                tracks.camera, tracks.track, tracks.keypoint, obs_px, opts,
                None if std is None else np.asarray(std, np.float64), obs_sigma,
            ))
            for c_id in range(net.num_components)
            if np.count_nonzero(comp_of == c_id) >= 2
        ]  # fmt: skip
        registered = np.zeros(N, bool)
        reg_notes: dict[int, list[str]] = {}
        pm_of: dict[int, list] = {}  # a grown component's pair matches (default: pm)
        accepted = [(c_id, r) for c_id, r in results if r.accepted]
        if config.register_cameras and accepted:
            # The largest refined component takes the cameras the SO(2) stage left out, and
            # (refine.merge_components) the other components.
            c_big, r_big = max(accepted, key=lambda cr: np.count_nonzero(comp_of == cr[0]))
            yaw_own = yaw_ts.copy()  # each camera's yaw in its own component's frame
            for c_id, r in accepted:
                m = comp_of == c_id
                yaw_own[m] = r.yaw_rad[m]
            with Store(workdir.store_path) as store:
                grown = _grow_largest(
                    store, mk, pts, num_kp, K, G, gsig, hm, comp_of, estimated, c_big,
                    int(net.component_anchor[c_big]), r_big, yaw_own, pm, opts, config,
                    cams.ids, sigma_of,
                )  # fmt: skip
            r_big, joined, merged, reg_notes[c_big], pm_of[c_big] = grown
            registered = joined
            comp_of = np.where(joined, c_big, comp_of)
            results = [(c, r_big if c == c_big else r) for c, r in results if c not in merged]
        if config.reseat_cameras:
            with Store(workdir.store_path) as store:
                for j, (c_id, r) in enumerate(results):
                    if not r.accepted:
                        continue
                    r, more, contra = _reseat(
                        store, mk, pts, num_kp, K, G, gsig, hm, comp_of == c_id,
                        int(net.component_anchor[c_id]), r, pm_of.get(c_id, pm), opts,
                        config, cams.ids, sigma_of,
                    )  # fmt: skip
                    results[j] = (c_id, r)
                    reg_notes.setdefault(c_id, []).extend(more)
                    rejected.update(_rejections(contra, r))
    if config.covisible_pairs:
        with blas(), Store(workdir.store_path) as store:
            for j, (c_id, r) in enumerate(results):
                if not r.accepted:
                    continue
                r, note, pm_c = _match_covisible(
                    K, G, gsig, hm, comp_of == c_id, int(net.component_anchor[c_id]), r,
                    pm_of.get(c_id, pm), mk, lambda ab: store.get_matches(mk[ab]), num_kp,
                    pts, feats, set(rejected), opts, config, matching,
                    sigma_of,
                )  # fmt: skip
                if note:
                    reg_notes.setdefault(c_id, []).append(note)
                if config.reseat_cameras and pm_c is not None:
                    # The covisible pairs tie cameras to points they did not share before:
                    # a camera's resection against the others' points says more now (the
                    # low-texture ring at seed 7: cam_28 2.9 deg off with a sigma of 0.40
                    # deg, resected 0.4 deg from the truth on 80 points only after them).
                    r, more, _ = _reseat_rounds(
                        store, mk, pts, num_kp, K, G, gsig, hm, comp_of == c_id,
                        int(net.component_anchor[c_id]), r, pm_c, opts, config, cams.ids,
                        sigma_of,
                    )  # fmt: skip
                    reg_notes.setdefault(c_id, []).extend(
                        f"after the covisible pairs: {n}" for n in more
                    )
                results[j] = (c_id, r)
    for c_id, r in results:
        members = comp_of == c_id
        anchor = int(net.component_anchor[c_id])
        anchor_id = cams.ids[anchor]
        # The edges' floor against the adjustment's own yaw variance: the refined yaws share
        # the edges' matches, so the edges scatter less around them than their error, and
        # the smaller variance leaves more of it to the floor. Measured (bench real,
        # z_std_floor against the jackknifed sigmas'): fountain-P11 1.49 (1.50), Herz-Jesu-P8
        # 1.23 (1.26), squirrel36 0.91 (0.92), the low-texture ring 1.02-1.11 (1.02-1.13).
        floor, n_floor = _edge_floor(kept, r, members, anchor) if r.accepted else (None, 0)
        # On the kept solution only: the decisions above compare the adjustments' own
        # covariances (module docstring, "Yaw sigmas").
        with blas():
            r, jk_f = jackknife_sigma(
                r,
                config.sigma_jackknife_groups,
                config.sigma_jackknife_iterations,
                worker_count(config.workers),
            )
        share = None
        if config.focal_share:
            with blas():
                r, share = focal_share_sigma(r, fsig)
        if jk_f is not None:
            reg_notes.setdefault(c_id, []).append(
                f"yaw sigmas x {np.sqrt(max(jk_f, 1.0)):.3g} or more: the delete-a-group "
                f"jackknife over {config.sigma_jackknife_groups} groups of tracks gives "
                f"{jk_f:.3g} x the adjustment's summed yaw variance, and each camera at least "
                "its own jackknife variance (pipeline/refine/jackknife.py)"
                + ("" if jk_f > 1 else "; never scaled down")
            )
        if share is not None:
            m = r.yaw_refined
            reg_notes.setdefault(c_id, []).append(
                f"yaw sigmas with the focal lengths' share (refine.focal_share): RMS "
                f"{np.degrees(np.sqrt(np.mean(share[m]))):.3g} deg added in quadrature, "
                f"largest {np.degrees(np.sqrt(share[m].max())):.3g} deg, from focal sigmas "
                f"of {100 * np.median(fsig[m]):.3g} % (median; pipeline/refine/network.py "
                "focal_share_sigma)"
            )
        ground = None
        if r.ground is not None:
            g = r.ground
            ground = RefineGround(
                num_points=int(g.num_ground_points),
                scale_m_per_unit=_f(g.scale),
                height_rel_rms=_f(g.height_rel_rms),
                height_rel_max=_f(g.height_rel_max),
                num_heights=int(g.num_heights),
            )
        comps.append(
            RefinedComponent(
                id=c_id,
                anchor=anchor_id,
                accepted=bool(r.accepted),
                reason=r.reason,
                num_tracks=int(r.num_tracks),
                num_points=int(r.num_points),
                num_observations=int(len(r.obs_camera)),
                cost_two_step_px2=_f(r.cost_two_step),
                cost_refined_px2=_f(r.cost_refined),
                reprojection_rms_two_step_px=_f(r.rms_two_step_px),
                reprojection_rms_refined_px=_f(r.rms_refined_px),
                iterations=int(r.iterations),
                positions_metric=bool(r.metric),
                notes=tuple(r.notes)
                + tuple(reg_notes.get(c_id, ()))
                + (
                    ()
                    if floor is None
                    else (
                        f"error floor of the {n_floor} kept edges against the refined yaws: "
                        f"{np.degrees(floor):.3g} deg (pipeline/refine/edge_floor.py; the "
                        "edge sigmas the data support are hypot(eta_sigma, floor))",
                    )
                ),
                ground=ground,
                gravity_prior=config.gravity_prior,
                gravity_sigma_deg=None
                if r.gravity_sigma is None
                else _f(np.degrees(np.sqrt(np.mean(r.gravity_sigma.sigma_rad[members] ** 2)))),
                gravity_redundancy=None
                if r.gravity_sigma is None
                else _f(r.gravity_sigma.redundancy),
                gravity_refined=bool(r.gravity_refined),
                focal_scale=None if r.focal is None else _f(r.focal.scale),
                focal_refined=bool(r.focal is not None and r.focal.kept),
                edge_sigma_floor_deg=None if floor is None else _f(np.degrees(floor)),
                edge_floor_edges=int(n_floor),
                sigma_jackknife_factor=_f(jk_f),
            )
        )
        if not r.accepted:
            decisions.append(
                f"component {c_id} (anchor {anchor_id}): refinement rejected: {r.reason}; "
                "two-step yaws kept"
            )
            metric_all = False
            continue
        decisions += [f"component {c_id}: {n}" for n in (*r.notes, *reg_notes.get(c_id, ()))]
        metric_all &= r.metric
        yaw[members] = r.yaw_rad[members]
        sig[r.yaw_refined] = r.yaw_sigma_rad[r.yaw_refined]
        sig[anchor] = 0.0
        refined |= r.yaw_refined
        pos[members] = r.position_m[members]
        if r.gravity_refined:
            est = members & (r.num_observations > 0) & np.any(r.gravity_rad != 0, axis=1)
            down[est] = _down_of(r.world_from_cam[est])
        n_obs += np.where(members, r.num_observations, 0)
        if best is None or members.sum() > best[0].sum():
            best = (members, r)
    out_cams = []
    for i, cid in enumerate(cams.ids):
        ok = bool(estimated[i] or registered[i]) and np.isfinite(yaw[i])
        reason = ""
        if registered[i] and estimated[i]:
            reason = (
                f"merged by the refinement: its SO(2) component {int(net.component[i])} "
                f"joined component {int(comp_of[i])} (resected from its cameras' matches to "
                "that component's points); yaw_two_step_rad is in its own component's frame"
            )
        elif registered[i]:
            reason = (
                f"registered by the refinement: not estimated by the SO(2) stage, resected "
                f"into component {int(comp_of[i])} from its matches to the component's points"
            )
        elif not estimated[i]:
            reason = "not estimated by the SO(2) stage"
        elif not refined[i]:
            reason = (
                "anchor: yaw held"
                if i in set(net.component_anchor.tolist())
                else "two-step yaw kept (rejected component or too few observations)"
            )
        if i in rejected:
            ok, reason = False, rejected[i]
            refined[i] = False
            pos[i] = np.nan
        out_cams.append(
            RefinedCamera(
                id=cid,
                yaw_two_step_rad=_f(yaw_ts[i]) if estimated[i] else None,
                yaw_rad=float(math.remainder(yaw[i], 2 * math.pi)) if ok else None,
                yaw_sigma_rad=_f(sig[i]) if ok else None,
                yaw_refined=bool(refined[i]),
                position_m=tuple(float(x) for x in pos[i]) if np.all(np.isfinite(pos[i])) else None,
                num_observations=int(n_obs[i]),
                reason=reason,
                registered_component=int(comp_of[i]) if registered[i] else None,
                rejected=i in rejected,
                gravity_refined=tuple(float(x) for x in down[i])
                if np.all(np.isfinite(down[i]))
                else None,
                gravity_change_deg=_f(
                    np.degrees(np.arccos(np.clip(down[i] @ _given_down(G[i]), -1.0, 1.0)))
                )
                if np.all(np.isfinite(down[i]))
                else None,
            )
        )
    if rejected:
        decisions.append(
            f"{len(rejected)} camera(s) rejected, their yaws not supported by the images: "
            + ", ".join(cams.ids[i] for i in sorted(rejected))
        )
        if best is not None:
            gone = np.zeros(N, bool)
            gone[list(rejected)] = True
            best = (best[0] & ~gone, best[1])
    colmap = None
    if config.colmap_export and best is not None:
        _export_colmap(workdir, cams, best, raw_kp)
        colmap = str(workdir.colmap_dir)
    out = RefineOutput(
        method=config.method,
        positions_metric=bool(metric_all and best is not None),
        cameras=tuple(out_cams),
        components=tuple(comps),
        tracks=RefineTracks(
            num_inlier_matches=n_inl,
            num_tracks=int(tracks.num_tracks),
            num_observations=int(tracks.num_observations),
            num_dropped_inconsistent=int(tracks.num_dropped_inconsistent),
            num_matches_aligned=None if adj is None else adj.num_aligned,
            keypoint_median_move_px=None if adj is None else adj.median_move_px,
        ),
        colmap=colmap,
        key=key,
    )
    save_work_file(workdir, out)
    n_ref = int(refined.sum())
    finish_stage(
        workdir,
        "refine",
        t0,
        {
            "method": config.method,
            "observation_sigma": config.observation_sigma,
            "num_refined": n_ref,
            "num_tracks": int(tracks.num_tracks),
            "components": [
                {
                    "id": c.id,
                    "accepted": c.accepted,
                    "iterations": c.iterations,
                    "reprojection_rms_refined_px": c.reprojection_rms_refined_px,
                }
                for c in comps
            ],
            "decisions": decisions,
        },
    )
    logger.info(
        "refine: %d cameras refined from %d tracks; %s",
        n_ref,
        tracks.num_tracks,
        "; ".join(decisions) if decisions else "no rejection",
    )
    return out


def _rejections(contra, r) -> dict[int, str]:
    """Why each camera ``_reseat`` confirmed contradicted is rejected, by camera."""
    out = {}
    for c, (n, rz, why) in contra.items():
        where = (
            f"best with a yaw {np.degrees(wrap(rz.yaw_rad - r.yaw_rad[c])):+.1f}"
            f" deg from it ({rz.num_inliers} of them)"
            if why == "elsewhere"
            else f"with two yaws 10 deg or more apart alike ({rz.num_inliers} "
            f"and {rz.runner_up} of them, dchi2 {rz.ambiguity_dchi2:.3g})"
        )
        out[c] = (
            f"rejected by the refinement: its {n} matches to points two or "
            "more other cameras place agree with no yaw within 15 deg of its "
            f"refined one, or as well with another, and {where} (pipeline/"
            "stages/refine.py _reseat): its yaw is not supported by the images"
        )
    return out


def _match_covisible(
    K, G, gsig, hm, members, anchor, r, pm, mk, stored, num_kp, pts, feats, rejected, opts,
    config, mcfg, sigma_of,
):  # fmt: skip
    """The component's pairs without verified inliers (``_covisible_candidates``: never
    matched but whose cameras observe ``refine.covisible_min_points`` or more points in
    common, or matched and dropped by the two-view, verify or SO(2) stage), matched now or
    read from the store and checked against the refined geometry; the component refined
    again with the matches that join tracks or extend them (module docstring, "Covisible
    pairs"). Returns ``(r, note, pm)``: the new refinement when it is accepted and keeps
    every camera, else ``r``; no note where no pair qualifies; the pair matches the new
    refinement's tracks came from (None where ``r`` is returned)."""
    R = r.world_from_cam
    if R is None or len(r.points_m) == 0:
        return r, "", None
    cand = _covisible_candidates(
        r, members, rejected, pm, len(K), config.covisible_min_points, matched=mk
    )
    if not cand:
        return r, "", None
    # The matching stage's own matches where it ran (read here: the store is this thread's).
    known = {ab: stored(ab) for ab in cand if ab in mk}
    n_dropped = len(known)
    C = r.position_m
    Kf = _focal_of(K, r)

    def checked(ab):
        a, b = ab
        m = known.get(ab)
        if m is None:
            m = match_descriptors(
                feats[a].descriptors, feats[b].descriptors, feats[a].detector, mcfg
            )
        return _covisible_matches(m, a, b, ab in known, R, C, Kf, pts, config)

    with ThreadPoolExecutor(worker_count(config.workers)) as pool:
        found = [p for p in pool.map(checked, cand) if p is not None]
    n_found = sum(len(p.keypoints_a) for p in found)
    new = consistent_additions(pm, found, num_kp)
    n_new = sum(len(p.keypoints_a) for p in new)
    what = (
        f"covisible pairs: {len(cand)} pairs without verified inliers ("
        f"{len(cand) - n_dropped} never matched whose cameras share >= "
        f"{config.covisible_min_points} points, {n_dropped} matched and dropped by the "
        f"two-view, verify or SO(2) stage); matched, {n_found} matches "
        f"of {len(found)} pairs within {config.inlier_threshold_px:g} px (Sampson) of the "
        f"refined epipolar geometry (a dropped pair with "
        f"{config.covisible_dropped_min_matches} or more), {n_new} of them join or extend "
        "tracks (the rest are in one track already, or would make one contradictory)"
    )
    if n_new == 0 or n_new < config.covisible_min_fraction * len(r.obs_camera):
        why = (
            f"{what}: fewer than refine.covisible_min_fraction = "
            f"{config.covisible_min_fraction:g} of the {len(r.obs_camera)} observations, "
            "not refined again"
        )
        return r, why, None
    r2, _ = _refine_with_registered(
        K, G, gsig, hm, members, anchor, r, {}, pm + new, num_kp, pts,
        _kept_self_calibration(opts, r, gsig), sigma_of,
    )  # fmt: skip
    if not r2.accepted or _lost_a_camera(r, r2, members):
        why = r2.reason if not r2.accepted else "it left a camera without a yaw"
        return r, f"{what}; the refinement with them rejected ({why}): the one before kept", None
    return r2, f"{what}; the component refined again with them", pm + new


def _covisible_matches(m, a, b, dropped, R, C, K, pts, config) -> PairMatches | None:
    """The matches ``m`` of cameras ``a``, ``b`` within ``refine.inlier_threshold_px`` of the
    refined epipolar geometry, or None when fewer than ``refine.guided_min_matches`` pass
    (``refine.covisible_dropped_min_matches`` for a pair the front end ``dropped``: it failed
    once, and comes back only with as many inliers as verify asks of any pair)."""
    # Only the epipolar geometry: in near-affine views a refined point's depth is what a
    # new view corrects, so its projection there is no test (checked against the points'
    # projections: object_ring_48 0.054 deg against 0.048, the low-texture ring worse on
    # three of four variants).
    need = config.covisible_dropped_min_matches if dropped else config.guided_min_matches
    if len(m) < need:
        return None
    good = _epipolar_inliers(R, C, K, pts, a, b, m, config.inlier_threshold_px)
    if good.sum() < need:
        return None
    return PairMatches(a, b, m[good, 0].astype(np.int64), m[good, 1].astype(np.int64))


def _covisible_candidates(r, members, rejected, pm, n_cameras, min_points, matched=()) -> list:
    """Pairs ``(a, b)``, ``a < b``, of the component's placed cameras outside ``rejected``
    without verified inliers in ``pm``: those that observe ``min_points`` or more of the
    refinement ``r``'s points in common, and every pair of ``matched`` (the matching
    stage's, ``a < b``; their pair dropped upstream) whatever they share. Where the SO(2)
    estimate dropped every edge across a cut of a ring, its tracks end there and the pairs
    across share no point (configs/object_ring_48.yaml at seed 3: 14 edges 8-27 deg off
    after a wrong two-step solution, none of the 6 cameras either side sharing a point,
    0.197 deg RMS against 0.056 with them)."""
    ok = members & np.all(np.isfinite(r.position_m), axis=1)
    ok[list(rejected)] = False
    have = {
        (min(p.camera_a, p.camera_b), max(p.camera_a, p.camera_b))
        for p in pm
        if len(p.keypoints_a)
    }
    # Points two cameras share: the camera-point incidence times its transpose (sparse).
    obs = np.unique(np.column_stack([r.obs_camera, r.obs_point]), axis=0)
    inc = sp.csr_matrix(
        (np.ones(len(obs), np.float32), (obs[:, 0], obs[:, 1])),
        shape=(n_cameras, len(r.points_m)),
    )
    shared = sp.triu(inc @ inc.T, k=1).tocoo()
    out = {
        (int(a), int(b))
        for a, b, n in zip(shared.row, shared.col, shared.data, strict=True)
        if ok[a] and ok[b] and (a, b) not in have and n >= min_points
    }
    out |= {(a, b) for a, b in matched if ok[a] and ok[b] and (a, b) not in have}
    return sorted(out)


def _edge_floor(kept, r, members, anchor) -> tuple[float | None, int]:
    """The error floor (rad) of the kept edges between refined cameras of a component
    against their refined yaws (``pipeline.refine.edge_floor``), and the edges used."""
    ok = r.yaw_refined.copy()
    ok[anchor] = True
    sig = np.where(r.yaw_refined, r.yaw_sigma_rad, 0.0)
    e = [k for k in kept if members[k.a] and members[k.b] and ok[k.a] and ok[k.b]]
    if not e:
        return None, 0
    a = np.array([k.a for k in e])
    b = np.array([k.b for k in e])
    eta = np.array([k.eta_rad for k in e])
    s_e = np.array([k.eta_sigma_rad for k in e])
    res = wrap(eta - (r.yaw_rad[a] - r.yaw_rad[b]))
    return edge_sigma_floor(res, s_e**2 + sig[a] ** 2 + sig[b] ** 2), len(e)


def _given_down(G: np.ndarray) -> np.ndarray:
    """The down vector in the optical frame of ``G = R_level_from_cam`` (``G down = -z``)."""
    return G.T @ np.array([0.0, 0.0, -1.0])


def _resect_left_out(
    store, mk, pts, num_kp, K, G, members, candidates, r, opts, ids=None, min_inliers=None,
    min_other_views=0, check_window_rad=None, tried=None, resect_options=None,
):  # fmt: skip
    """Cameras of ``candidates`` resected into the refined component ``r``.

    Each candidate's stored matches to the component's cameras tie its keypoints to the
    component's points (a keypoint seen with two different points is left out); the pose
    with the gravity known comes from :func:`pipeline.refine.resection.resect_known_gravity`
    at ``max_reprojection_px``. Returns the matches of the inliers (for the tracks), the
    resections by camera, and ``(note, camera)`` per camera tried and refused.
    ``min_inliers``: agreeing correspondences a pose needs (default
    ``opts.min_camera_observations``). ``min_other_views``: only points that at least this
    many cameras other than the candidate observe (a member camera resected against the
    points its own pose did not place: ``_reseat``). ``check_window_rad``: candidates
    with a yaw in ``r`` are resected only within this many rad of it, with fewer RANSAC
    samples (a check of the pose: about 0.05 s a camera, against 2 s for a search).
    ``tried``: filled with the number of correspondences of each camera resected.
    ``resect_options``: more keyword arguments of ``resect_known_gravity``.
    """
    need = opts.min_camera_observations if min_inliers is None else int(min_inliers)
    # The component's points are where its focal scale put them (refine.focal).
    K = _focal_of(K, r)
    if min_other_views:
        pc = np.unique(np.column_stack([r.obs_point, r.obs_camera]), axis=0)
        views = np.bincount(pc[:, 0], minlength=len(r.points_m))
    pmap = {}
    for m in np.flatnonzero(members):
        a = np.full(int(num_kp[m]), -1, np.int64)
        s = r.obs_camera == m
        a[r.obs_keypoint[s]] = r.obs_point[s]
        pmap[int(m)] = a
    new_pm, res, notes = [], {}, []
    found = {}  # camera -> (its matches to points, the distinct (keypoint, point) pairs)
    for c in np.flatnonzero(candidates & (num_kp > 0)):
        c = int(c)
        name = f"camera {ids[c]!r}" if ids is not None else f"camera {c}"
        rows = []
        for m, a in pmap.items():
            key = mk.get((min(c, m), max(c, m)))
            mt = None if key is None else store.get_matches(key)
            if mt is None or len(mt) == 0:
                continue
            kc, km = (mt[:, 0], mt[:, 1]) if c < m else (mt[:, 1], mt[:, 0])
            p = a[km]
            ok = p >= 0
            rows.append(np.column_stack([kc[ok], p[ok], np.full(ok.sum(), m), km[ok]]))
        rows = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 4), np.int64)
        if min_other_views:
            own = np.zeros(len(r.points_m), np.int64)
            own[pc[pc[:, 1] == c, 0]] = 1
            rows = rows[views[rows[:, 1]] - own[rows[:, 1]] >= min_other_views]
        if len(rows) == 0:  # matches, but none to a keypoint of the component's points
            continue
        uq, votes = np.unique(rows[:, :2], axis=0, return_counts=True)
        # A keypoint matched to several points (one physical point as two tracks, e.g.
        # SIFT's second keypoint at a location with another orientation; or a wrong
        # match): the point most of its matches agree on.
        order = np.lexsort((-votes, uq[:, 0]))
        uq = uq[order]
        uq = uq[np.r_[True, uq[1:, 0] != uq[:-1, 0]]]
        if len(uq) < need:
            if len(rows) >= need:
                notes.append((
                    f"{name}: {len(rows)} matches to the component's points, but only "
                    f"{len(uq)} distinct keypoints: not registered", c
                ))  # fmt: skip
            continue
        found[c] = (rows, uq)
        if tried is not None:
            tried[c] = len(uq)
    fast = {}
    if check_window_rad is not None:
        # A check of a pose, not a search from nothing: yaws within the window of the
        # refined one, a quarter of the samples and scores (2.9 -> 0.05 s a camera on
        # fountain-P11).
        fast = {"samples": 32, "score_max": 400}
    for c, (rows, uq) in found.items():
        name = f"camera {ids[c]!r}" if ids is not None else f"camera {c}"
        rays = np.column_stack([pts(c)[uq[:, 0]], np.ones(len(uq))]) @ np.linalg.inv(K[c]).T
        rays = rays @ G[c].T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        f = 0.5 * (K[c, 0, 0] + K[c, 1, 1])
        rz = resect_known_gravity(
            rays,
            r.points_m[uq[:, 1]],
            threshold_rad=opts.max_reprojection_px / f,
            min_inliers=need,
            seed=c,
            yaw_window=None if check_window_rad is None else (r.yaw_rad[c], check_window_rad),
            **fast,
            **(resect_options or {}),
        )
        if rz is None:
            notes.append((
                f"{name}: {len(uq)} matches to the component's points, no pose with "
                f">= {need} of them agreeing and no other yaw close behind: not "
                "registered", c
            ))  # fmt: skip
            continue
        # Rows (any camera of the component) whose (keypoint, point) is an inlier.
        code = rows[:, 0] * (len(r.points_m) + 1) + rows[:, 1]
        good = uq[rz.inliers]
        keep = np.isin(code, good[:, 0] * (len(r.points_m) + 1) + good[:, 1])
        for m in np.unique(rows[keep, 2]):
            s = keep & (rows[:, 2] == m)
            new_pm.append(PairMatches(c, int(m), rows[s, 0], rows[s, 3]))
        res[c] = rz
    return new_pm, res, notes


def _kept_self_calibration(opts: RefineOptions, r, gsig: np.ndarray) -> RefineOptions:
    """``opts`` for refining ``r``'s component again: what the images said about the focal
    scale and the gravity stays said, so a self-calibration ``r`` did not keep is not
    searched again ("given" gravity holds it only where no sigma is stated)."""
    return dataclasses.replace(
        opts,
        focal=opts.focal if r.focal is not None and r.focal.kept else "given",
        gravity_prior="given"
        if not r.gravity_refined and not np.any(gsig > 0)
        else opts.gravity_prior,
    )


def _focal_of(K: np.ndarray, r) -> np.ndarray:
    """``K`` with the focal scale the refinement ``r`` kept (``refine.focal``)."""
    if r.focal is None or not r.focal.kept:
        return K
    out = np.array(K, float, copy=True)
    out[:, 0, 0] *= r.focal.scale
    out[:, 1, 1] *= r.focal.scale
    return out


def _guided_pairs(store, mk, pts, K, r, members, have, threshold_px, min_matches):
    """Stored matches of member pairs that gave no verified inliers, checked against the
    refined poses: those within ``threshold_px`` Sampson distance of the epipolar geometry
    that ``r`` (a component's refinement) gives the pair. Pairs in ``have`` are skipped,
    and a pair keeps its matches only when ``min_matches`` pass. The tracks they add give
    the next resection points the first pass never triangulated (guided matching on the
    matches the pair's own two-view geometry could not verify).
    """
    R, C = r.world_from_cam, r.position_m
    if R is None:
        return []
    Kf = _focal_of(K, r)  # the intrinsics the refined poses were adjusted with
    out = []
    idx = [int(i) for i in np.flatnonzero(members) if np.all(np.isfinite(C[i]))]
    for ia, a in enumerate(idx):
        for b in idx[ia + 1 :]:
            key = mk.get((a, b))
            if key is None or (a, b) in have:
                continue
            m = store.get_matches(key)
            if m is None or len(m) < min_matches:
                continue
            inl = _epipolar_inliers(R, C, Kf, pts, a, b, m, threshold_px)
            if inl.sum() >= min_matches:
                out.append(PairMatches(a, b, m[inl, 0], m[inl, 1]))
    return out


def _epipolar_inliers(R, C, K, pts, a, b, m, threshold_px) -> np.ndarray:
    """Matches ``m`` of cameras ``a``, ``b`` within ``threshold_px`` Sampson distance of the
    epipolar geometry of the refined poses ``R`` (world from camera), ``C`` (centres)."""
    # x_b = R_b^T R_a x_a + R_b^T (c_a - c_b): camera b is u, a is v (epipolar.py).
    t = R[b].T @ (C[a] - C[b])
    nt = np.linalg.norm(t)
    if not nt > 0:
        return np.zeros(len(m), bool)
    return _pose_inliers(
        R[b].T @ R[a], t / nt, K[a], K[b], pts(a)[m[:, 0]], pts(b)[m[:, 1]], threshold_px
    )


def _pose_inliers(R_u_from_v, t_u_from_v, K_v, K_u, x_v, x_u, threshold_px) -> np.ndarray:
    """Correspondences ``x_v <-> x_u`` (pixels) within ``threshold_px`` Sampson distance
    of the epipolar geometry of the pose ``(R_u_from_v, t_u_from_v)``."""
    F = fundamental_from_essential(essential_from_pose(R_u_from_v, t_u_from_v), K_v, K_u)
    return np.abs(sampson_error_px(F, homogeneous(x_v), homogeneous(x_u))) <= threshold_px


def _grow_largest(
    store, mk, pts, num_kp, K, G, gsig, hm, comp_of, estimated, c_big, anchor, r_big,
    yaw_own, pm, opts, config, ids, sigma_of,
):  # fmt: skip
    """The largest refined component grown by resection (module docstring, "Growing the
    largest component").

    Each round resects the cameras outside the component against its points
    (``_resect_left_out``). A camera the SO(2) stage left out joins alone, at its resected
    yaw. A camera of another component is a vote for that component's yaw offset ``psi``
    (resected yaw minus its yaw in its own component's frame, ``yaw_own``); when it has two
    votes or more (or one with twice ``refine.register_min_inliers`` inliers: one
    resection on few matches may be a repeated texture) and every vote is within
    ``refine.merge_tolerance_deg`` of their circular mean, all of its cameras join at
    ``yaw_own + psi``, so its own tracks come along. The grown
    component is refined again (``_refine_with_registered``) and kept when that is
    accepted and no merged component was bent: its cameras' yaw changes from the start,
    their mean removed, within the tolerance. Up to ``refine.merge_rounds`` rounds (a
    component merged in one round brings points the next can resect against).

    Returns ``(r_big, joined, merged, notes, pm)``: the component's refinement, the
    cameras that joined it, the ids of the components merged, what was done and refused,
    and the pair matches its tracks were built from.
    """
    N = len(K)
    big = comp_of == c_big
    joined = np.zeros(N, bool)
    merged: list[int] = []
    notes: list[str] = []
    extra: list = []
    refused: dict[int, str] = {}
    comp_notes: dict[int, str] = {}  # the last round's reason a component did not merge
    tol = np.radians(config.merge_tolerance_deg)
    rounds = config.merge_rounds if config.merge_components else 1
    for _ in range(rounds):
        opts = _kept_self_calibration(opts, r_big, gsig)
        cand = ~big & (num_kp > 0)
        if not config.merge_components:
            cand &= ~estimated
        if not cand.any():
            break
        new_pm, res, rnotes = _resect_left_out(
            store, mk, pts, num_kp, K, G, big, cand, r_big, opts, ids,
            config.register_min_inliers,
        )  # fmt: skip
        refused.update({c: n for n, c in rnotes if not estimated[c]})  # the last round's
        start: dict[int, float] = {c: rz.yaw_rad for c, rz in res.items() if not estimated[c]}
        new_comps = []
        for b in sorted({int(comp_of[c]) for c in res if estimated[c]}):
            voters = [c for c in res if estimated[c] and comp_of[c] == b]
            off = wrap([res[c].yaw_rad - yaw_own[c] for c in voters])
            psi = float(np.angle(np.mean(np.exp(1j * off))))
            dev = np.abs(wrap(off - psi))
            members_b = np.flatnonzero(comp_of == b)
            strong = max(res[c].num_inliers for c in voters) >= 2 * config.register_min_inliers
            if len(voters) < 2 and not strong:
                comp_notes[b] = (
                    f"component {b} not merged: one camera resected, with "
                    f"{res[voters[0]].num_inliers} agreeing matches (a component joins on two "
                    f"or on one with >= 2 x refine.register_min_inliers)"
                )
                continue
            if dev.max() > tol:
                comp_notes[b] = (
                    f"component {b} not merged: its {len(voters)} resected camera(s) disagree "
                    f"on its yaw offset by up to {np.degrees(dev.max()):.2f} deg > "
                    f"refine.merge_tolerance_deg = {config.merge_tolerance_deg:g}"
                )
                continue
            for m in members_b:
                start[int(m)] = float(yaw_own[m] + psi)
            new_comps.append((b, members_b, len(voters), float(np.degrees(dev.max()))))
        guided = []
        if config.guided_matching:
            have = {(p.camera_a, p.camera_b) for p in pm + extra}
            have |= {(p.camera_b, p.camera_a) for p in pm + extra}
            guided = _guided_pairs(
                store, mk, pts, K, r_big, big, have, config.inlier_threshold_px,
                config.guided_min_matches,
            )  # fmt: skip
        if not start and not guided:
            break
        sel = [p for p in new_pm if p.camera_a in start]
        r2, members2 = _refine_with_registered(
            K, G, gsig, hm, big, anchor, r_big, start, pm + extra + guided + sel, num_kp, pts,
            opts, sigma_of,
        )  # fmt: skip
        weak = [c for c in start if not estimated[c] and r2.accepted and not r2.yaw_refined[c]]
        if weak:
            # A resected camera left with too few observations to adjust would be held at
            # its resected yaw, and bend the others: refined again without it.
            for c in weak:
                del start[c]
                refused[c] = (
                    f"camera {ids[c]!r}: resected, but {int(r2.num_observations[c])} "
                    f"observations after the adjustment's outlier screening < "
                    f"refine.min_camera_observations = {opts.min_camera_observations}: "
                    "not registered"
                )
            if not start and not guided:
                break
            sel = [p for p in new_pm if p.camera_a in start]
            r2, members2 = _refine_with_registered(
                K, G, gsig, hm, big, anchor, r_big, start, pm + extra + guided + sel, num_kp,
                pts, opts, sigma_of,
            )  # fmt: skip
        if not r2.accepted:
            notes.append(
                f"refinement with {len(start)} more camera(s) rejected ({r2.reason}); the "
                "component without them kept"
            )
            break
        bent = []
        for b, members_b, _, _ in new_comps:
            d = wrap(r2.yaw_rad[members_b] - np.array([start[int(m)] for m in members_b]))
            d = wrap(d - np.angle(np.mean(np.exp(1j * d))))
            if np.abs(d).max() > tol:
                bent.append(f"{b} ({np.degrees(np.abs(d).max()):.2f} deg)")
        if bent:
            notes.append(
                f"merge refused: the joint refinement bent component(s) {', '.join(bent)} "
                f"beyond refine.merge_tolerance_deg = {config.merge_tolerance_deg:g}"
            )
            break
        added = members2 & ~big
        left_out = [int(c) for c in np.flatnonzero(added & ~estimated)]
        if left_out:
            notes.append(
                f"registered {len(left_out)} camera(s) the SO(2) stage left out "
                f"({', '.join(ids[i] for i in left_out)}) and refined the component with them"
            )
        for b, members_b, nv, dmax in new_comps:
            notes.append(
                f"merged component {b} ({len(members_b)} camera(s)) and refined the union: "
                f"{nv} of its cameras, resected against this component's points, agree on "
                f"its yaw offset within {dmax:.2f} deg"
            )
            merged.append(b)
        if guided:
            notes.append(
                f"guided matching: {sum(len(p.keypoints_a) for p in guided)} stored matches "
                f"of {len(guided)} pair(s) without verified inliers agree with the refined "
                f"poses (Sampson <= {config.inlier_threshold_px:g} px) and joined the tracks"
            )
        joined |= added
        big = members2
        r_big = r2
        extra += sel + guided
    notes += [n for b, n in sorted(comp_notes.items()) if b not in merged]
    notes += [n for c, n in sorted(refused.items()) if not joined[c]]
    return r_big, joined, merged, notes, pm + extra


def _reseat_rounds(
    store, mk, pts, num_kp, K, G, gsig, hm, members, anchor, r, pm, opts, config, ids,
    sigma_of,
):  # fmt: skip
    """``_reseat_once`` until nothing moves, up to ``refine.reseat_rounds`` times (a moved
    camera brings points that may show the next one its basin). Returns ``(r, notes,
    contradicted)``, the last check's ``contradicted``."""
    notes: list[str] = []
    for _ in range(config.reseat_rounds):
        r2, more, contradicted = _reseat_once(
            store, mk, pts, num_kp, K, G, gsig, hm, members, anchor, r, pm, opts, config,
            ids, sigma_of,
        )  # fmt: skip
        notes += more
        if r2 is r:
            break
        r = r2
    return r, notes, contradicted


def _reseat(
    store, mk, pts, num_kp, K, G, gsig, hm, members, anchor, r, pm, opts, config, ids,
    sigma_of,
):  # fmt: skip
    """``_reseat_rounds``, then the cameras its last check found contradicted. Returns
    ``(r, notes, contradicted)``: those cameras that no yaw near their own explains
    (``_reseat_once``) and whose correspondences place them elsewhere or cannot tell
    (``_confirm_contradicted``), ``camera -> (correspondences, that pose, why)``."""
    r, notes, contradicted = _reseat_rounds(
        store, mk, pts, num_kp, K, G, gsig, hm, members, anchor, r, pm, opts, config, ids,
        sigma_of,
    )  # fmt: skip
    confirmed, more = _confirm_contradicted(
        store, mk, pts, num_kp, K, G, members, r, _kept_self_calibration(opts, r, gsig),
        config, ids, contradicted,
    )  # fmt: skip
    notes += more
    moved: set[int] = set()
    for c in [c for c, (_, _, why) in sorted(confirmed.items()) if why == "inside"]:
        rz = confirmed.pop(c)[1]
        if c in moved:
            continue
        r2, block, note = _move_block(
            K, G, gsig, hm, members, anchor, r, pm, num_kp, pts, opts, config, sigma_of, ids,
            c, rz,
        )  # fmt: skip
        if r2 is not r:  # turned: what the checks said of the block's cameras is stale
            for b in block:
                confirmed.pop(b, None)
        r = r2
        moved |= block
        notes.append(note)
    for c in [c for c, (_, _, why) in sorted(confirmed.items()) if why == "ambiguous"]:
        r, settled, note = _settle_ambiguous(
            K, G, gsig, hm, members, anchor, r, pm, num_kp, pts, opts, config, sigma_of, ids,
            c, confirmed[c][1],
        )  # fmt: skip
        notes.append(note)
        if settled:
            del confirmed[c]
    return r, notes, confirmed


def _bridged_side(pm, members, anchor, c) -> set[int]:
    """The cameras that reach ``anchor`` only through one pair of ``c``'s: the largest side
    with ``c`` of a bridge at ``c`` of the component's graph of pairs with verified inliers
    (``{c}`` when no bridge at ``c`` cuts it from the anchor)."""
    g = nx.Graph()
    g.add_edges_from(
        (p.camera_a, p.camera_b)
        for p in pm
        if len(p.keypoints_a) and members[p.camera_a] and members[p.camera_b]
    )
    side = {c}
    if c not in g or anchor not in g:
        return side
    for u, v in nx.bridges(g):
        if c in (u, v):
            h = g.copy()
            h.remove_edge(u, v)
            part = nx.node_connected_component(h, c)
            if anchor not in part and len(part) > len(side):
                side = set(part)
    return side


def _truncated_costs(sols, tau2: float) -> np.ndarray:
    """``n rms^2`` of each refinement over its observations, plus ``tau2`` for each
    observation the one with the most kept and it dropped (``_settle_ambiguous``)."""
    n = np.array([int(s.num_observations.sum()) for s in sols])
    rms = np.array([s.rms_refined_px for s in sols])
    return n * rms**2 + (n.max() - n) * tau2


def _truncated_dchi2(r, s, tau2: float) -> float:
    """How much cheaper refinement ``s`` is than ``r`` by ``_truncated_costs``, in noise
    variances (``s``'s ``rms^2``)."""
    cost = _truncated_costs([r, s], tau2)
    return float(cost[0] - cost[1]) / s.rms_refined_px**2


def _move_block(
    K, G, gsig, hm, members, anchor, r, pm, num_kp, pts, opts, config, sigma_of, ids, c, rz
):  # fmt: skip
    """Camera ``c``'s correspondences to points other cameras place agree, unambiguously,
    with a yaw inside the check's window but several sigmas from its refined one: the
    component is refined again with ``c``, and the cameras tied to the rest only through
    it (``_bridged_side``), started turned by that offset. Kept when it is accepted, keeps
    every camera and its truncated cost (``_truncated_costs``) is lower than ``r``'s by
    ``AMBIGUITY_DCHI2`` noise variances or more. Returns ``(r, block, note)``.

    The low-texture ring at seed 3 (benchmarks/results/README.md,
    ``real_rendered_lowtex_seeds/``): a 7-camera component whose link cam_28-cam_29 is 18
    deg off in its edge; the refinement held cam_29..cam_33 9-13 deg off with sigmas of
    1.6-2.2 deg, and cam_29's resection put it 8.8 deg away (27 against 25 agreeing, dchi2
    60). Turned together by that: 0.70 px on 379 observations against 0.85 on 362 (dchi2
    707), their errors 0.1-1.8 deg.
    """
    block = _bridged_side(pm, members, anchor, c)
    dy = wrap(rz.yaw_rad - r.yaw_rad[c])
    what = (
        f"{ids[c]}: its correspondences agree best with a yaw {np.degrees(dy):+.2f} deg "
        f"from its refined one ({rz.num_inliers} agreeing, dchi2 {rz.ambiguity_dchi2:.3g} "
        "to the best 10 deg or more away)"
        + (
            f"; turned with the {len(block) - 1} camera(s) tied through it alone ("
            + ", ".join(ids[b] for b in sorted(block - {c}))
            + ")"
            if len(block) > 1
            else ""
        )
    )
    s2, _ = _refine_with_registered(
        K, G, gsig, hm, members, anchor, r, {b: r.yaw_rad[b] + dy for b in block}, pm,
        num_kp, pts, _kept_self_calibration(opts, r, gsig), sigma_of,
    )  # fmt: skip
    if not s2.accepted or _lost_a_camera(r, s2, members):
        why = s2.reason if not s2.accepted else "it left a camera without a yaw"
        return r, block, f"{what}: the refinement from there rejected ({why}), kept"
    dchi2 = _truncated_dchi2(r, s2, opts.max_reprojection_px**2)
    fit = (
        f"{r.rms_refined_px:.4g} px on {int(r.num_observations.sum())} observations, from "
        f"there {s2.rms_refined_px:.4g} px on {int(s2.num_observations.sum())}"
    )
    if dchi2 >= AMBIGUITY_DCHI2:
        return s2, block, f"{what}: refined from there ({fit}, dchi2 {dchi2:.3g}), moved"
    return r, block, f"{what}: refined from there ({fit}, dchi2 {dchi2:.3g}), kept"


def _lost_a_camera(r, r2, members) -> bool:
    """A member camera with a yaw in refinement ``r`` has none in ``r2``."""
    return any(
        np.isfinite(r.yaw_rad[i]) and not np.isfinite(r2.yaw_rad[i])
        for i in np.flatnonzero(members)
    )


def _settle_ambiguous(
    K, G, gsig, hm, members, anchor, r, pm, num_kp, pts, opts, config, sigma_of, ids, c, rz
):  # fmt: skip
    """Camera ``c``'s two yaws that its correspondences explain alike, told apart by the
    whole adjustment. Returns ``(r, settled, note)``.

    The check's correspondences are those to points two or more other cameras place: a
    few dozen where the adjustment has the camera's every track. The component is refined
    again three times, ``c`` started at its refined yaw, at the best pose's and at the
    runner-up's (``rz.runner_up_yaw_rad``), its old sigma dropped. Each solution's cost,
    and ``r``'s, is truncated as the check's is: ``n rms^2`` over its observations plus
    ``refine.max_reprojection_px^2`` for each observation the one with the most kept and
    it dropped. The cheapest settles it when it is cheaper by ``AMBIGUITY_DCHI2`` or more
    noise variances (its ``rms^2``) than every solution whose yaw for ``c`` lies more than
    ``refine.merge_tolerance_deg`` from its own (another basin); it is returned (``r`` when
    that is the cheapest). Otherwise, or where a refinement was rejected or lost a
    camera, unsettled: the camera is rejected as before. The low-texture ring's cam_26 at
    0.5 deg gravity noise, 82 against 67 correspondences (dchi2 4.9): from the best 0.9548
    px on 8379 observations, from the runner-up (9 deg away) 0.9613 on 8359, dchi2 446,
    0.13 deg from the truth. Under top-20 retrieval its refined yaw was 7.4 deg off: from
    its own yaw the adjustment went to -165.8 deg (0.9815 px on 7890), from the best to
    -166.4 (0.9714 on 7908), from the runner-up to -173.4 (0.9799 on 7905): the best's,
    1.1 deg from the truth, cheaper than the runner-up's by 187 and than ``r``'s by 350.
    """
    what = (
        f"{ids[c]}: its correspondences explain two yaws alike ({rz.num_inliers} and "
        f"{rz.runner_up} agreeing, dchi2 {rz.ambiguity_dchi2:.3g})"
    )
    if not np.isfinite(rz.runner_up_yaw_rad):
        return r, False, f"{what}; no runner-up pose to refine from: not settled"
    what += "; refined again from its yaw, the best's and the runner-up's"
    starts = (r.yaw_rad[c], rz.yaw_rad, rz.runner_up_yaw_rad)
    sols = [r]

    def from_start(y):
        return _refine_with_registered(
            K, G, gsig, hm, members, anchor, r, {c: y}, pm, num_kp, pts,
            _kept_self_calibration(opts, r, gsig), sigma_of,
        )[0]  # fmt: skip

    # Three independent refinements: in threads (the adjustment's kernels release the GIL).
    with ThreadPoolExecutor(min(len(starts), worker_count(config.workers))) as pool:
        runs = list(pool.map(from_start, starts))
    for y, s in zip(starts, runs, strict=True):
        if not s.accepted or _lost_a_camera(r, s, members):
            why = "was rejected" if not s.accepted else "left a camera without a yaw"
            note = f"{what}: the refinement from {np.degrees(y):.2f} deg {why}, not settled"
            return r, False, note
        sols.append(s)
    n = [int(s.num_observations.sum()) for s in sols]
    cost = _truncated_costs(sols, opts.max_reprojection_px**2)
    w = int(np.argmin(cost))
    yaw = np.array([s.yaw_rad[c] for s in sols])
    other = np.abs(wrap(yaw - yaw[w])) > np.radians(config.merge_tolerance_deg)
    fit = "; ".join(
        f"{label} {np.degrees(wrap(y)):.2f} deg, {s.rms_refined_px:.4g} px on {k}"
        for label, y, s, k in zip(("refined", "from its yaw", "from the best", "from the runner-up"),
                                   yaw, sols, n, strict=True)
    )  # fmt: skip
    if not other.any():
        return r, False, f"{what} ({fit}): one basin, not settled"
    s2 = sols[w].rms_refined_px**2
    dchi2 = float(np.min(cost[other]) - cost[w]) / s2
    if dchi2 < AMBIGUITY_DCHI2:
        return r, False, f"{what} ({fit}): dchi2 {dchi2:.3g} to another basin, not settled"
    kept = ("its refined solution", "the solution from its yaw", "the solution from the best",
            "the solution from the runner-up")[w]  # fmt: skip
    return sols[w], True, f"{what} ({fit}): dchi2 {dchi2:.3g} to another basin, {kept} kept"


def _confirm_contradicted(
    store, mk, pts, num_kp, K, G, members, r, opts, config, ids, contradicted
):  # fmt: skip
    """The cameras of ``contradicted`` whose correspondences place them elsewhere, or
    cannot tell where.

    The check of ``_reseat_once`` resects within 15 deg of the refined yaw with 32 RANSAC
    samples; a camera it refuses is resected again over the full circle
    (``resect_known_gravity`` with its ambiguity test off, all samples). Returned,
    ``camera -> (correspondences, that pose, why)``: ``"elsewhere"`` where the best pose
    has ``refine.register_min_inliers`` agreeing and lies outside the window;
    ``"ambiguous"`` where a yaw 10 deg or more from it explains them within
    ``resection.AMBIGUITY_DCHI2`` noise variances with as many agreeing (the low-texture
    ring's cam_26 at 0.5 deg gravity noise: 67 against 61, dchi2 -7.5, and 7 deg off under
    more pairs); ``"inside"`` where the unambiguous best lies inside the window but more
    than ``refine.merge_tolerance_deg`` and 3 sigma from the refined yaw (the check's
    samples missed it; ``_move_block`` tries it). Kept, with a note: a camera no pose
    anywhere has that many agreeing for (matches that agree with nothing: edge cameras of
    configs/grid_10x10.yaml matched with all 99 others, 2-5 of 220-296 in the check, their
    two-step yaws 0.005-0.12 deg off), and one whose unambiguous best lies within that
    tolerance and 3 sigma of its refined yaw.
    """
    if not contradicted:
        return {}, []
    cand = np.zeros(len(members), bool)
    cand[list(contradicted)] = True
    need = config.register_min_inliers
    _, full, _ = _resect_left_out(
        store, mk, pts, num_kp, K, G, members, cand, r, opts, ids, need, min_other_views=2,
        resect_options={"ambiguity_dchi2": -np.inf},
    )  # fmt: skip
    confirmed, notes = {}, []
    for c, n in sorted(contradicted.items()):
        rz = full.get(c)
        if rz is None:
            notes.append(
                f"{ids[c]}: its {n} matches to points two or more other cameras place agree "
                "with no yaw within 15 deg of its refined one, nor with one pose anywhere "
                f"(fewer than refine.register_min_inliers = {need} at the best): no "
                "evidence against its yaw, kept"
            )
            continue
        off = wrap(rz.yaw_rad - r.yaw_rad[c])
        if abs(off) > _CHECK_WINDOW_RAD:
            confirmed[c] = (n, rz, "elsewhere")
        elif rz.ambiguity_dchi2 < AMBIGUITY_DCHI2 and rz.runner_up >= need:
            confirmed[c] = (n, rz, "ambiguous")
        elif abs(off) > max(np.radians(config.merge_tolerance_deg), 3.0 * r.yaw_sigma_rad[c]):
            confirmed[c] = (n, rz, "inside")
        else:
            notes.append(
                f"{ids[c]}: its {n} matches to points two or more other cameras place agree "
                f"best with a yaw {np.degrees(off):+.2f} deg from its refined one "
                f"({rz.num_inliers} of them; the best 10 deg or more from that: "
                f"{rz.runner_up}, dchi2 {rz.ambiguity_dchi2:.3g}), within the 15 deg "
                "checked: kept"
            )
    return confirmed, notes


def _reseat_once(
    store, mk, pts, num_kp, K, G, gsig, hm, members, anchor, r, pm, opts, config, ids,
    sigma_of,
):  # fmt: skip
    """Refined cameras in a wrong basin, moved to where the other cameras' points put them.

    A camera tied to its component by a pair or two whose two-view yaw was wrong (the
    near-affine ambiguity of narrow views on a small object) starts the adjustment in a
    basin of its own: its tracks were triangulated by its own wrong pose, so they agree
    with it, and its stated sigma describes that basin (object_ring_48 with more SIFT
    keypoints: a camera 7.3 deg off, sigma 0.09 deg). Each refined camera is resected
    (``_resect_left_out``, yaws within 15 deg of its refined one) from its stored matches
    to points that two or more other cameras observe; where that yaw is unambiguous (no
    other yaw in the window explains them almost as well) and more than
    ``refine.merge_tolerance_deg``
    (and 5 sigma) from the refined one, the component is refined again with those cameras
    started at their resected yaws. The new solution, of the same objective from another
    start, is kept when it is accepted and its reprojection RMS is not worse on at least
    99 % of the observations, or its truncated cost (``_truncated_costs``) is lower by
    ``AMBIGUITY_DCHI2`` noise variances or more (the low-texture ring at seed 7: cam_28
    moved 2.4 deg, 0.967 px on 6265 observations against 0.963 on 6254, dchi2 132).
    Returns ``(r, notes, contradicted)``: the cameras (and
    their correspondences) with ``2 x refine.register_min_inliers`` correspondences or
    more that no yaw in the window explains, or two explain alike (unchecked, ``{}``,
    after a move).
    """
    tol = np.radians(config.merge_tolerance_deg)
    cand = members & r.yaw_refined
    cand[anchor] = False
    opts = _kept_self_calibration(opts, r, gsig)
    tried: dict[int, int] = {}
    _, res, _ = _resect_left_out(
        store, mk, pts, num_kp, K, G, members, cand, r, opts, ids,
        config.register_min_inliers, min_other_views=2, check_window_rad=_CHECK_WINDOW_RAD,
        tried=tried,
    )  # fmt: skip
    # Many correspondences, and no yaw near the refined one that they agree on, or another
    # one they agree on almost as well: the images do not support the camera's yaw (the
    # low-texture ring at 0.5 deg gravity noise: one camera, 148 correspondences, 14 deg
    # off with a sigma of 0.42 deg; no camera of the shared sets or rendered layouts).
    contradicted = {
        c: n for c, n in tried.items() if c not in res and n >= 2 * config.register_min_inliers
    }
    far = {
        c: rz
        for c, rz in res.items()
        if abs(wrap(rz.yaw_rad - r.yaw_rad[c])) > max(tol, 5.0 * r.yaw_sigma_rad[c])
    }
    if not far:
        return r, [], contradicted
    what = ", ".join(
        f"{ids[c]} ({np.degrees(wrap(rz.yaw_rad - r.yaw_rad[c])):+.2f} deg, "
        f"{rz.num_inliers} points)"
        for c, rz in sorted(far.items())
    )
    r2, _ = _refine_with_registered(
        K, G, gsig, hm, members, anchor, r, {c: rz.yaw_rad for c, rz in far.items()}, pm,
        num_kp, pts, opts, sigma_of,
    )  # fmt: skip
    if not r2.accepted:
        return r, [f"resected off their refined yaws: {what}; moved there, the refinement "
                   f"was rejected ({r2.reason}): kept where they were"], contradicted  # fmt: skip
    lost = [
        ids[c]
        for c in np.flatnonzero(members)
        if np.isfinite(r.yaw_rad[c]) and not np.isfinite(r2.yaw_rad[c])
    ]
    if lost:
        return r, [
            f"resected off their refined yaws: {what}; moved there, the refinement left "
            f"{', '.join(lost)} without a yaw: kept where they were"
        ], contradicted
    # The same objective from another start: kept when it is no worse there, on (almost)
    # as many observations; a camera may go back to where it was.
    n1, n2 = int(r.num_observations.sum()), int(r2.num_observations.sum())
    dchi2 = _truncated_dchi2(r, r2, opts.max_reprojection_px**2)
    if not (r2.rms_refined_px <= r.rms_refined_px and n2 >= 0.99 * n1) and dchi2 < AMBIGUITY_DCHI2:
        return r, [
            f"resected off their refined yaws: {what}; moved there, the refinement gave "
            f"reprojection RMS {r2.rms_refined_px:.3g} px on {n2} observations (was "
            f"{r.rms_refined_px:.3g} on {n1}): kept where they were"
        ], contradicted
    back = [
        ids[c]
        for c, rz in far.items()
        if abs(wrap(r2.yaw_rad[c] - rz.yaw_rad)) > 0.5 * abs(wrap(rz.yaw_rad - r.yaw_rad[c]))
    ]
    return r2, [
        f"camera(s) in a wrong basin moved: {what} from their resection against points two "
        f"or more other cameras observe; refined again (reprojection RMS "
        f"{r.rms_refined_px:.3g} -> {r2.rms_refined_px:.3g} px on {n1} -> {n2} observations, "
        f"truncated cost dchi2 {dchi2:.3g}"
        + (f"; {', '.join(back)} went back towards their old yaws" if back else "")
        + ")"
    ], {}


def _observation_sigma(tracks, feats, config: RefineConfig) -> np.ndarray | None:
    """Sigma factor of each track observation: its keypoint's size to the power (``"scale"``).

    None for ``"uniform"``. ``refine_component`` divides by the median (px at the median
    keypoint).
    """
    if config.observation_sigma != "scale":
        return None
    size = np.zeros(tracks.num_observations)
    for i in np.unique(tracks.camera):
        s = tracks.camera == i
        size[s] = feats[int(i)].sizes_px[tracks.keypoint[s]]
    return size**config.observation_sigma_power


def _refine_with_registered(
    K, G, gsig, hm, members, anchor, r, res, pm, num_kp, pts, opts, sigma_of=None
):
    """The component refined again with more cameras (``res``: camera -> start yaw).

    ``sigma_of(tracks)``: the observations' sigma factors (``_observation_sigma``; None:
    equal weights).
    """
    tracks = build_tracks(pm, num_kp)
    obs_px = np.zeros((tracks.num_observations, 2))
    for i in np.unique(tracks.camera):
        s = tracks.camera == i
        obs_px[s] = pts(int(i))[tracks.keypoint[s]]
    members2 = members.copy()
    start = np.where(members, r.yaw_rad, np.nan)
    for c, y in res.items():
        members2[c] = True
        start[c] = y
    # The first refinement is what the second has to be better determined than; the
    # registered cameras had no yaw before.
    sig = np.where(members & r.yaw_refined, r.yaw_sigma_rad, np.inf)
    sig[list(res)] = np.inf  # moved cameras (_reseat): their old sigma described a wrong yaw
    sig[anchor] = 0.0
    r2 = refine_component(
        K, G, gsig, hm, start, members2, anchor,
        tracks.camera, tracks.track, tracks.keypoint, obs_px, opts, sig,
        None if sigma_of is None else sigma_of(tracks),
    )  # fmt: skip
    return r2, members2


def _with_focal_scale(cam, scale: float):
    """The camera with its focal lengths scaled (the refinement's self-calibration)."""
    if scale == 1.0:
        return cam
    k = cam.intrinsics
    return dataclasses.replace(
        cam, intrinsics=dataclasses.replace(k, fx=k.fx * scale, fy=k.fy * scale)
    )


def _down_of(R_world_from_cam: np.ndarray) -> np.ndarray:
    """Down vectors in the optical frame, (n, 3): ``R^T (0, 0, -1)``."""
    return -np.asarray(R_world_from_cam)[:, 2, :]


def _export_colmap(workdir: WorkDir, cams: CameraSet, best, raw_kp) -> None:
    """``OUT/colmap/*.txt`` of the largest refined component (through the work folder)."""
    members, r = best
    idx = np.flatnonzero(members & np.all(np.isfinite(r.position_m), axis=1))
    new = -np.ones(len(members), np.int64)
    new[idx] = np.arange(len(idx))
    keep = new[r.obs_camera] >= 0
    R = r.world_from_cam
    s = r.focal.scale if r.focal is not None and r.focal.kept else 1.0
    files = colmap_text_files(
        [_with_focal_scale(cams.cameras[i], s) for i in idx],
        R[idx],
        r.position_m[idx],
        [raw_kp[i] for i in idx],
        r.points_m,
        new[r.obs_camera[keep]],
        r.obs_point[keep],
        r.obs_keypoint[keep],
    )
    for name, text in files.items():
        workdir.save_colmap_text(name, text)
