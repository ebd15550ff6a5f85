"""Stage ``matching``: select candidate pairs, match their descriptors, expand the pairs."""

from __future__ import annotations

import logging
import time

import numpy as np

from pipeline.config import MatchingConfig
from pipeline.frontend.executor import Executor, LocalExecutor
from pipeline.frontend.features import ImageFeatures
from pipeline.frontend.matching import (
    PairSelection,
    match_descriptors,
    match_settings,
    select_pairs,
    selection_settings,
)
from pipeline.frontend.pair_expansion import expand_pairs, settle_overlaps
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
from pipeline.stages.pair_prefilter import prefilter_key, prefilter_task
from pipeline.stages.records import FeaturesOutput, MatchedPair, PairsOutput
from pipeline.stages.workdir import WorkDir

__all__ = [
    "run_matching",
]


logger = logging.getLogger(__name__)


# --- stage 2: matching ----------------------------------------------------------


def _match_task(fa: ImageFeatures, fb: ImageFeatures, config: MatchingConfig):
    """One pair's matches (``match_descriptors``), with its wall and CPU time (a task)."""
    t0, c0 = time.perf_counter(), time.thread_time()
    m = match_descriptors(fa.descriptors, fb.descriptors, fa.detector, config)
    return m, time.perf_counter() - t0, time.thread_time() - c0


def _matches_key(entries, a: int, b: int, settings: dict) -> str:
    return settings_key(
        "matches", a=entries[a].features_key, b=entries[b].features_key, matching=settings
    )


class _PairMatcher:
    """Matches pairs (from the store, else with the executor) and remembers their counts."""

    def __init__(self, store, executor, entries, feats, config: MatchingConfig):
        self.store, self.executor = store, executor
        self.entries, self.feats, self.config = entries, feats, config
        self.settings = match_settings(config)
        self.keys: dict[tuple[int, int], str] = {}
        self.counts: dict[tuple[int, int], int] = {}
        self.seconds: list[float] = []
        self.cpu_seconds: list[float] = []
        self.cached = 0

    def match(self, pairs, desc: str = "matching") -> None:
        todo = []
        for a, b in pairs:
            a, b = int(a), int(b)
            key = _matches_key(self.entries, a, b, self.settings)
            self.keys[a, b] = key
            m = self.store.get_matches(key)
            if m is None:
                todo.append((a, b))
            else:
                self.counts[a, b] = len(m)
                self.cached += 1
        used = sorted({c for ab in todo for c in ab})
        with self.executor.shared([self.feats[c] for c in used]) as handles:
            handle = dict(zip(used, handles, strict=True))
            tasks = ((handle[a], handle[b], self.config) for a, b in todo)
            results = self.executor.map_unordered(_match_task, tasks)
            for j, (m, dt, dc) in progress(results, len(todo), desc):
                self.store.put_matches(self.keys[todo[j]], m, dt)
                self.counts[todo[j]] = len(m)
                self.seconds.append(dt)
                self.cpu_seconds.append(dc)


class _Prefilter:
    """Prefilter inliers of pairs: stored rows, else computed (``executor``) and stored under
    the key the two-view stage reads (``pipeline.stages.pair_prefilter``)."""

    def __init__(self, store, executor, cams, feats, matcher, mcfg, min_inliers):
        self.store, self.executor, self.cams = store, executor, cams
        self.matcher, self.mcfg, self.min_inliers = matcher, mcfg, min_inliers
        self.computed = 0
        self._pts = undistorted_keypoints(cams, feats)

    def overlaps(self, pairs: list[tuple[int, int]]) -> dict[tuple[int, int], bool]:
        """``{pair: inliers >= min_inliers}`` of each pair."""
        cams, mcfg = self.cams.cameras, self.mcfg
        out, todo = {}, []
        for a, b in pairs:
            key = prefilter_key(self.matcher.keys[a, b], cams[a], cams[b], mcfg, self.min_inliers)
            row = self.store.get_two_view(key)
            if row is None:
                todo.append((a, b, key))
            else:
                out[a, b] = int(row["inliers"]) >= self.min_inliers

        def tasks():
            for a, b, _ in todo:
                m = self.store.get_matches(self.matcher.keys[a, b])
                pv, pu = self._pts(a)[m[:, 0]], self._pts(b)[m[:, 1]]
                yield pv, pu, cams[a], cams[b], mcfg, self.min_inliers

        results = self.executor.map_unordered(prefilter_task, tasks())
        for j, (row, dt) in progress(results, len(todo), "prefilter"):
            a, b, key = todo[j]
            self.store.put_two_view(key, row, dt)
            out[a, b] = int(row["inliers"]) >= self.min_inliers
        self.computed += len(todo)
        return out


def _expand(store, executor, cams, feats, matcher, sel, rounds, mcfg, min_inliers):
    """Retrieval's pair expansion (``pipeline.frontend.pair_expansion``), round by round.

    Returns the round of each pair (0: retrieval) and the rounds' report rows.
    """
    round_of = {(int(a), int(b)): 0 for a, b in sel.pairs}
    usable = np.array([f is not None and f.num_keypoints > 0 for f in feats])
    prefilter = _Prefilter(store, executor, cams, feats, matcher, mcfg, min_inliers)
    decided: dict[tuple[int, int], bool] = {}
    report = []
    for r in range(1, rounds + 1):
        tried = list(round_of)
        enough = {ab: matcher.counts[ab] for ab in tried if matcher.counts[ab] >= mcfg.min_matches}
        before = prefilter.computed
        if mcfg.prefilter_threshold_px > 0:
            decided = settle_overlaps(
                len(feats),
                enough,
                decided,
                prefilter.overlaps,
                min_partners=mcfg.expansion_min_partners,
            )
            overlapping = [ab for ab, v in decided.items() if v]
        else:
            overlapping = list(enough)
        new = expand_pairs(
            len(feats),
            np.array(tried, np.int64).reshape(-1, 2),
            np.array(overlapping, np.int64).reshape(-1, 2),
            sel.image_similarity,
            usable,
            min_partners=mcfg.expansion_min_partners,
            bridge_top_k=mcfg.expansion_bridge_top_k,
        )
        report.append(
            {
                "round": r,
                "pairs_prefiltered": len(decided),
                "prefilter_computed": prefilter.computed - before,
                "overlapping_pairs": len(overlapping),
                "new_pairs": len(new),
            }
        )
        if len(new) == 0:
            break
        matcher.match(new, f"matching, expansion {r}")
        for a, b in new.tolist():
            round_of[a, b] = r
    return round_of, report


def run_matching(
    workdir: WorkDir,
    config: MatchingConfig,
    features: FeaturesOutput,
    cams: CameraSet,
    *,
    min_inliers: int,
    executor: Executor | None = None,
) -> PairsOutput:
    """Stage 2: select candidate pairs and match them (ratio test, mutual check).

    Pairs missing from the store are matched by ``executor`` (default: a ``LocalExecutor``
    of ``matching.workers`` threads), one task per pair, each camera's features shared
    once (``Executor.shared``), and stored as they finish. The
    matches' store key holds both feature keys and ``match_settings`` (ratio, mutual,
    matcher, code version), so a changed matcher setting recomputes.

    With retrieval, ``matching.expansion_rounds`` rounds of pair expansion follow
    (``pipeline.frontend.pair_expansion``): the overlap graph is the pairs that pass the
    prefilter (``min_inliers``: ``verify.min_inliers``, as in the two-view stage, which
    then reads the same stored prefilter rows). The expansion is not stored: it is
    recomputed from the stored matches and prefilter rows, so a resumed run repeats it
    without matching again.

    Writes ``OUT/pairs.json`` and ``OUT/reports/matching.json``; returns the record.
    """
    t0 = stage_clock()
    mcfg = config
    with Store(workdir.store_path) as store:
        entries = features.cameras
        feats = load_features(features, store)
        ts = time.perf_counter()
        sel_key = settings_key(
            "pair_selection",
            features=[
                e.features_key if f is not None else None
                for e, f in zip(entries, feats, strict=True)
            ],
            selection=selection_settings(mcfg),
        )
        stored = store.get_pair_selection(sel_key)
        if stored is None:
            sel = select_pairs(feats, mcfg)
            store.put_pair_selection(
                sel_key,
                sel.pairs,
                sel.method,
                sel.similarity,
                time.perf_counter() - ts,
                sel.image_similarity,
            )
        else:
            sel = PairSelection(*stored)
        select_s = time.perf_counter() - ts
        executor = executor or LocalExecutor(worker_count(mcfg.workers))
        matcher = _PairMatcher(store, executor, entries, feats, mcfg)
        matcher.match(sel.pairs)
        first_round = len(sel.pairs)
        round_of = {(int(a), int(b)): 0 for a, b in sel.pairs}
        expansion = []
        if sel.method == "retrieval" and mcfg.expansion_rounds > 0:
            round_of, expansion = _expand(
                store,
                executor,
                cams,
                feats,
                matcher,
                sel,
                mcfg.expansion_rounds,
                mcfg,
                min_inliers,
            )
        sim_of = dict(zip(map(tuple, sel.pairs.tolist()), sel.similarity.tolist(), strict=True))
        pairs = []
        for a, b in sorted(round_of):
            sim = sim_of.get((a, b))
            if sim is None and sel.image_similarity is not None:
                sim = float(sel.image_similarity[a, b])
            pairs.append(
                MatchedPair(
                    a=a,
                    b=b,
                    source=entries[a].id,
                    target=entries[b].id,
                    num_matches=matcher.counts[a, b],
                    matches_key=matcher.keys[a, b],
                    similarity=None if sim is None or np.isnan(sim) else sim,
                    selection_round=round_of[a, b],
                )
            )
    output = PairsOutput(sel.method, tuple(pairs))
    save_work_file(workdir, output)
    enough = sum(p.num_matches >= mcfg.min_matches for p in pairs)
    seconds, cpu_seconds = matcher.seconds, matcher.cpu_seconds
    finish_stage(
        workdir,
        "matching",
        t0,
        {
            "pair_selection": sel.method,
            "matcher": mcfg.matcher,
            "workers": worker_count(mcfg.workers),
            "executor": executor.describe(),
            "num_pairs": len(pairs),
            "num_pairs_selected": first_round,
            "expansion": expansion,
            "num_pairs_with_min_matches": enough,
            "computed": len(seconds),
            "from_store": matcher.cached,
            "selection_s": round(select_s, 4),
            "selection_from_store": stored is not None,
            "seconds_per_pair": float(np.mean(seconds)) if seconds else None,
            "cpu_seconds_per_pair": float(np.mean(cpu_seconds)) if cpu_seconds else None,
            "decisions": [],
        },
    )
    logger.info(
        "matching: %d pairs (%s%s), %d with at least %d matches (%d computed, %d from the store)",
        len(pairs),
        sel.method,
        f", {len(pairs) - first_round} from expansion" if expansion else "",
        enough,
        mcfg.min_matches,
        len(seconds),
        matcher.cached,
    )
    return output
