"""Stage ``matching``: select candidate pairs and match their descriptors."""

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
from pipeline.frontend.store import Store, settings_key
from pipeline.io.work_files import save_work_file
from pipeline.stages.common import finish_stage, load_features, progress, stage_clock, worker_count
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


def run_matching(
    workdir: WorkDir,
    config: MatchingConfig,
    features: FeaturesOutput,
    *,
    executor: Executor | None = None,
) -> PairsOutput:
    """Stage 2: select candidate pairs and match them (ratio test, mutual check).

    Pairs missing from the store are matched by ``executor`` (default: a ``LocalExecutor``
    of ``matching.workers`` threads), one task per pair, each camera's features shared
    once (``Executor.shared``), and stored as they finish. The
    matches' store key holds both feature keys and ``match_settings`` (ratio, mutual,
    matcher, code version), so a changed matcher setting recomputes.

    Writes ``OUT/pairs.json`` and ``OUT/reports/matching.json``; returns the record.
    """
    t0 = stage_clock()
    mcfg = config
    settings = match_settings(mcfg)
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
                sel_key, sel.pairs, sel.method, sel.similarity, time.perf_counter() - ts
            )
        else:
            sel = PairSelection(*stored)
        select_s = time.perf_counter() - ts
        keys = [
            settings_key(
                "matches",
                a=entries[int(a)].features_key,
                b=entries[int(b)].features_key,
                matching=settings,
            )
            for a, b in sel.pairs
        ]
        counts: list[int | None] = [None] * len(keys)
        for p, key in enumerate(keys):
            m = store.get_matches(key)
            if m is not None:
                counts[p] = len(m)
        todo = [p for p, c in enumerate(counts) if c is None]
        cached = len(keys) - len(todo)
        seconds, cpu_seconds = [], []
        executor = executor or LocalExecutor(worker_count(mcfg.workers))
        used = sorted({int(c) for p in todo for c in sel.pairs[p]})
        with executor.shared([feats[c] for c in used]) as handles:
            handle = dict(zip(used, handles, strict=True))
            tasks = ((handle[int(a)], handle[int(b)], mcfg) for a, b in sel.pairs[todo])
            results = executor.map_unordered(_match_task, tasks)
            for j, (m, dt, dc) in progress(results, len(todo), "matching"):
                p = todo[j]
                store.put_matches(keys[p], m, dt)
                counts[p] = len(m)
                seconds.append(dt)
                cpu_seconds.append(dc)
        computed = len(todo)
        pairs = []
        for p, (a, b) in enumerate(sel.pairs):
            a, b = int(a), int(b)
            sim = float(sel.similarity[p])
            pairs.append(
                MatchedPair(
                    a=a,
                    b=b,
                    source=entries[a].id,
                    target=entries[b].id,
                    num_matches=counts[p],
                    matches_key=keys[p],
                    similarity=None if np.isnan(sim) else sim,
                )
            )
    output = PairsOutput(sel.method, tuple(pairs))
    save_work_file(workdir, output)
    enough = sum(p.num_matches >= mcfg.min_matches for p in pairs)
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
            "num_pairs_with_min_matches": enough,
            "computed": computed,
            "from_store": cached,
            "selection_s": round(select_s, 4),
            "selection_from_store": stored is not None,
            "seconds_per_pair": float(np.mean(seconds)) if seconds else None,
            "cpu_seconds_per_pair": float(np.mean(cpu_seconds)) if cpu_seconds else None,
            "decisions": [],
        },
    )
    logger.info(
        "matching: %d pairs (%s), %d with at least %d matches (%d computed, %d from the store)",
        len(pairs),
        sel.method,
        enough,
        mcfg.min_matches,
        computed,
        cached,
    )
    return output
