"""Stage 2 of the front end: pair selection and descriptor matching (issue 5, "Stages" 2).

Pair selection
    Up to ``MatchingConfig.all_pairs_max_cameras`` cameras every pair is matched
    (``N (N - 1) / 2`` pairs). Above that, candidate pairs come from image retrieval
    so that the matching cost grows as ``N k`` instead of ``N^2``: a bag of visual
    words [1]_ whose vocabulary is built on the dataset itself (k-means on a seeded
    sample of the descriptors of all images; no pretrained vocabulary), tf-idf
    weighted, L2-normalised histograms compared by cosine similarity; every image
    keeps its ``retrieval_top_k`` most similar partners, and the union of these
    (symmetrised) is matched. The histogram comparison is a dense ``N x N`` product of
    ``V``-vectors, negligible next to one descriptor match per pair.

Matching
    Exact nearest neighbours by brute force (L2 for SIFT, Hamming for ORB/AKAZE), Lowe's
    ratio test [2]_ (best / second best distance below ``ratio``), and a mutual check
    (the match is also the best one from the other image). Pairs are matched in
    ``MatchingConfig.workers`` threads (results do not depend on the thread count).

    For SIFT, ``MatchingConfig.matcher`` chooses between two implementations of the
    same exact matcher: ``"blas"`` (default) and ``"opencv"`` (``cv2.BFMatcher``
    knn + reverse match, the reference). ``"blas"`` takes the squared distances
    ``|a|^2 + |b|^2 - 2 a.b`` of a block of ``_CHUNK_ELEMENTS / Nb`` rows (about 2 M
    floats, so the block stays in cache) from one BLAS product, finds each row's best
    and second best column with numpy, and each column's best row with a compiled scan
    (numba) over the same block; it returns the same matches as ``"opencv"`` up to
    float rounding at exact ties (tests/pipeline/test_matching.py).

    Measured (4000 RootSIFT features per image, rendered 640 x 480 views of
    configs/grid_5x5.yaml; ``camnet bench frontend --matcher-study``, CPU time per pair
    on one thread, benchmarks/results/frontend/README.md): ``"blas"`` 47-72 ms
    (the BLAS product alone 48 ms of it at the lower figure), ``"opencv"`` 780-1075 ms
    in the same runs, i.e. 15x. The former numpy version (the whole 4000 x 4000
    matrix at once and six passes over it) took 125-135 ms where ``"blas"`` took
    60-64 ms. The 25-camera matching stage (300 pairs) went from 57.4 s wall / 69 s CPU
    to 13.7 s wall / 23 s CPU (two threads) on a quiet machine, with the same matches.

    Rejected, with figures:

    - Approximate nearest neighbours, OpenCV FLANN kd-trees (``cv2.flann_Index``,
      index built once per image, both directions queried), same runs as above: 1 tree
      and 32 checks 99 ms per pair (+9 ms per index), 30% of the exact matches lost;
      4 trees and 32 / 64 / 128 checks 139 / 243 / 429 ms (+28 ms per index), 15 / 7 /
      3% lost, against 72 ms for the exact ``"blas"``. At 8000 features per image (2x
      upscaled views): 258 ms for 4 trees and 32 checks against 225 ms exact. Slower
      and worse at every setting tried, so not offered.
    - Pre-emptive matching (Wu, VisualSFM [3]_: match the top-k features first, skip
      pairs with few matches): on the grid_5x5 renders the top-k matches hardly
      separate the 101 pairs that verify from the 194 the prefilter drops. Matches
      among the top k (verified pairs; dropped pairs): k = 500 strongest, ratio 0.8:
      10-167; 2-22. k = 1000 strongest, ratio 0.7: 3-277; 0-8. k = 1000 largest
      scale (Wu's choice), ratio 0.8: 6-183; 1-20. The best cut (k = 500 strongest,
      skip below 10) would save a third of the matching with no margin at all (the
      weakest verified pair has exactly 10), so it is not offered.
    - Halving ``features.max_features`` makes matching 4x cheaper but doubled the
      3 x 3 grid's yaw error.

References
----------
.. [1] J. Sivic, A. Zisserman, "Video Google: a text retrieval approach to object
   matching in videos", ICCV 2003.
.. [2] D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004.
.. [3] C. Wu, "Towards linear-time incremental structure from motion", 3DV 2013
   (pre-emptive matching).
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numba
import numpy as np
from threadpoolctl import threadpool_limits

from pipeline.config import MatchingConfig
from pipeline.frontend.features import ImageFeatures, descriptor_norm

__all__ = [
    "MATCHER_VERSION",
    "PairSelection",
    "bag_of_words",
    "match_descriptors",
    "match_pairs",
    "match_settings",
    "select_pairs",
]

logger = logging.getLogger(__name__)

#: Version of the matching code, part of the matches' store key (``match_settings``):
#: bumped when the code can return other matches for the same inputs, so that rows the
#: former code stored are recomputed. 2: the key names the matcher (blocked BLAS matcher).
MATCHER_VERSION = 2

#: SIFT matcher implementations (``MatchingConfig.matcher``); both exact.
_MATCHERS = ("blas", "opencv")

#: Floats of one block of the distance matrix in ``_match_l2`` (8 MB, cache-sized).
#: Changes speed only, not the matches.
_CHUNK_ELEMENTS = 1 << 21


@dataclass(frozen=True)
class PairSelection:
    """Candidate image pairs to match.

    Attributes
    ----------
    pairs : (P, 2) int32
        Image index pairs ``(a, b)`` with ``a < b``, sorted lexicographically.
    method : str
        ``"all-pairs"`` or ``"retrieval"`` (bag of words, top-k per image).
    similarity : (P,) float64
        Cosine similarity of the pair's word histograms (``nan`` for all-pairs).
    image_similarity : (N, N) float64 or None
        Retrieval: the cosine similarity of every two images (0 for an image without
        features), from which ``pipeline.frontend.pair_expansion`` ranks bridges; None
        for all-pairs.
    """

    pairs: np.ndarray
    method: str
    similarity: np.ndarray
    image_similarity: np.ndarray | None = None


def match_settings(config: MatchingConfig) -> dict:
    """The settings that decide a pair's matches: part of the matches' store key.

    ``ratio``, ``mutual``, ``matcher`` and the version of the matching code
    (``MATCHER_VERSION``). The other ``MatchingConfig`` fields choose pairs, filter them
    later, or set the thread count, and do not change a pair's matches.

    Examples
    --------
    >>> match_settings(MatchingConfig())
    {'ratio': 0.8, 'mutual': True, 'matcher': 'blas', 'version': 2}
    """
    return {
        "ratio": config.ratio,
        "mutual": config.mutual,
        "matcher": config.matcher,
        "version": MATCHER_VERSION,
    }


def _check(config: MatchingConfig) -> None:
    # Ranges (ratio, workers, retrieval_top_k) are checked when the config is built.
    if config.matcher not in _MATCHERS:
        raise ValueError(
            f"matching.matcher: {config.matcher!r} is not one of "
            + ", ".join(repr(m) for m in _MATCHERS)
        )


def match_descriptors(
    desc_a: np.ndarray, desc_b: np.ndarray, detector: str, config: MatchingConfig
) -> np.ndarray:
    """Match two descriptor sets with the ratio test and (optionally) the mutual check.

    Parameters
    ----------
    desc_a : (Na, D)
    desc_b : (Nb, D)
        Descriptors of images a and b (float32 for SIFT, uint8 for ORB/AKAZE).
    detector : str
        Decides the distance: L2 for ``"sift"``, Hamming otherwise.
    config : MatchingConfig
        ``ratio``, ``mutual`` and, for SIFT, ``matcher`` (both choices exact).

    Returns
    -------
    (K, 2) int32
        Rows ``(i, j)``: keypoint ``i`` of a matches keypoint ``j`` of b; sorted by ``i``.
        Each ``i`` and each ``j`` appears at most once when ``config.mutual``.

    Examples
    --------
    >>> a = np.eye(4, 8, dtype=np.float32)
    >>> b = a[[2, 0, 3, 1]] + 0.01
    >>> match_descriptors(a, b, "sift", MatchingConfig()).tolist()
    [[0, 1], [1, 3], [2, 0], [3, 2]]
    >>> match_descriptors(a, b, "sift", MatchingConfig(matcher="opencv")).tolist()
    [[0, 1], [1, 3], [2, 0], [3, 2]]
    """
    _check(config)
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int32)
    if detector == "sift" and config.matcher == "blas":
        out = _match_l2(
            np.ascontiguousarray(desc_a, np.float32),
            np.ascontiguousarray(desc_b, np.float32),
            config.ratio,
            config.mutual,
        )
        return out[np.argsort(out[:, 0], kind="stable")]
    return _match_opencv(desc_a, desc_b, descriptor_norm(detector), config.ratio, config.mutual)


def match_pairs(
    features: list[ImageFeatures | None], pairs: np.ndarray, config: MatchingConfig
) -> Iterator[tuple[np.ndarray, float, float]]:
    """Match many image pairs in ``config.workers`` threads, yielding results in order.

    The BLAS product of each pair runs single-threaded (threadpoolctl) while the pairs
    run in parallel: one pair per core wastes nothing on BLAS synchronisation, and the
    compiled scan releases the GIL. The matches do not depend on the thread count.

    Parameters
    ----------
    features : list of ImageFeatures or None
        Features per camera.
    pairs : (P, 2) int
        Index pairs into ``features`` (both present).
    config : MatchingConfig

    Yields
    ------
    matches : (K, 2) int32
        ``match_descriptors`` of pair p, for p = 0, 1, ... in order.
    wall_s : float
        Wall time of that pair's matching, in its thread.
    cpu_s : float
        CPU time of that pair's matching (its thread's ``time.thread_time``).

    Examples
    --------
    >>> f = ImageFeatures(np.zeros((3, 2)), np.eye(3, 8, dtype=np.float32), "sift", 4, 4)
    >>> [m.tolist() for m, _, _ in match_pairs([f, f], np.array([[0, 1]]), MatchingConfig())]
    [[[0, 0], [1, 1], [2, 2]]]
    """
    _check(config)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return

    def one(p: int) -> tuple[np.ndarray, float, float]:
        a, b = features[pairs[p, 0]], features[pairs[p, 1]]
        t0, c0 = time.perf_counter(), time.thread_time()
        m = match_descriptors(a.descriptors, b.descriptors, a.detector, config)
        return m, time.perf_counter() - t0, time.thread_time() - c0

    workers = config.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(pairs)))
    with threadpool_limits(limits=1, user_api="blas"):
        if workers == 1:
            for p in range(len(pairs)):
                yield one(p)
            return
        pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="camnet-match")
        try:
            # A bounded window of submitted pairs: an interrupted run stops soon, and
            # finished pairs are handed back (and stored) in order.
            pending: deque = deque()
            nxt = 0
            for _ in range(len(pairs)):
                while nxt < len(pairs) and len(pending) < 2 * workers:
                    pending.append(pool.submit(one, nxt))
                    nxt += 1
                yield pending.popleft().result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _match_opencv(
    desc_a: np.ndarray, desc_b: np.ndarray, norm: int, ratio: float, mutual: bool
) -> np.ndarray:
    """``cv2.BFMatcher`` knn (k = 2) with the ratio test, and the reverse match if mutual."""
    matcher = cv2.BFMatcher(norm, crossCheck=False)
    knn = matcher.knnMatch(desc_a, desc_b, k=2)
    rows = []
    for m in knn:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            rows.append((m[0].queryIdx, m[0].trainIdx))
        elif len(m) == 1:
            rows.append((m[0].queryIdx, m[0].trainIdx))
    if not rows:
        return np.zeros((0, 2), np.int32)
    out = np.asarray(rows, dtype=np.int32)
    if mutual:
        back = matcher.match(desc_b, desc_a)
        best_a_of_b = np.full(len(desc_b), -1, dtype=np.int64)
        for m in back:
            best_a_of_b[m.queryIdx] = m.trainIdx
        out = out[best_a_of_b[out[:, 1]] == out[:, 0]]
    return out[np.argsort(out[:, 0], kind="stable")]


@numba.njit(cache=True, nogil=True)
def _column_best(d, a2, row0, col_d, col_i):  # pragma: no cover - compiled
    """Running best row of every column: ``col_d[j] = min_i (d[i, j] + a2[row0 + i])``.

    ``d`` (m, Nb) float32 holds ``|b_j|^2 - 2 a_i.b_j`` for rows ``row0 .. row0 + m``;
    ``col_i`` gets the (first) row reaching the minimum, as numpy's argmin would.
    """
    m, nb = d.shape
    for i in range(m):
        ai = a2[row0 + i]
        for j in range(nb):
            w = d[i, j] + ai
            better = w < col_d[j]
            col_d[j] = w if better else col_d[j]
            col_i[j] = row0 + i if better else col_i[j]


def _match_l2(a: np.ndarray, b: np.ndarray, ratio: float, mutual: bool) -> np.ndarray:
    """Exact L2 ratio test (and mutual check) from one BLAS product per block of rows.

    Parameters
    ----------
    a : (Na, D) float32, C-contiguous
    b : (Nb, D) float32, C-contiguous
    ratio : float
    mutual : bool

    Returns
    -------
    (K, 2) int32
        Matches ``(i, j)``, sorted by ``i``.
    """
    na, nb = len(a), len(b)
    a2 = np.einsum("ij,ij->i", a, a)
    b2 = np.einsum("ij,ij->i", b, b)
    rows = int(max(1, min(na, _CHUNK_ELEMENTS // max(nb, 1))))
    buf = np.empty((rows, nb), np.float32)
    bt = b.T
    j1_all = np.empty(na, np.int64)
    d1_all = np.empty(na, np.float32)
    d2_all = np.empty(na, np.float32)
    col_d = np.full(nb, np.inf, np.float32)
    col_i = np.full(nb, -1, np.int64)
    for s in range(0, na, rows):
        ac = a[s : s + rows]
        r = np.arange(len(ac))
        d = np.matmul(ac, bt, out=buf[: len(ac)])
        d *= np.float32(-2.0)
        d += b2  # squared distance minus |a_i|^2 (same order along each row)
        if mutual:
            _column_best(d, a2, s, col_d, col_i)
        j1 = np.argmin(d, axis=1)
        d1 = d[r, j1]
        d[r, j1] = np.inf
        j1_all[s : s + len(ac)] = j1
        d1_all[s : s + len(ac)] = d1
        d2_all[s : s + len(ac)] = d.min(axis=1)
    keep = np.sqrt(np.maximum(d1_all + a2, 0.0)) < ratio * np.sqrt(np.maximum(d2_all + a2, 0.0))
    idx = np.flatnonzero(keep)
    if mutual:
        idx = idx[col_i[j1_all[idx]] == idx]
    return np.stack([idx, j1_all[idx]], axis=1).astype(np.int32).reshape(-1, 2)


def _as_float(desc: np.ndarray, detector: str) -> np.ndarray:
    """Descriptors as float32 vectors for k-means (binary ones unpacked to 0/1 bits)."""
    if detector == "sift":
        return np.asarray(desc, dtype=np.float32)
    return np.unpackbits(np.asarray(desc, dtype=np.uint8), axis=1).astype(np.float32)


def _nearest_word(x: np.ndarray, words: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """Index of the nearest row of ``words`` for each row of ``x`` (squared L2)."""
    w2 = (words * words).sum(axis=1)
    out = np.empty(len(x), dtype=np.int64)
    for s in range(0, len(x), chunk):
        xs = x[s : s + chunk]
        out[s : s + chunk] = np.argmin(w2[None, :] - 2.0 * xs @ words.T, axis=1)
    return out


def bag_of_words(features: list[ImageFeatures | None], config: MatchingConfig) -> np.ndarray:
    """tf-idf weighted, L2-normalised visual-word histograms, shape (N, V).

    The vocabulary (``V = config.vocabulary_size`` words) is built by k-means on at most
    ``config.vocabulary_sample`` descriptors drawn (seeded) from all images. Images
    without features (None or no keypoints) get a zero row.
    """
    n = len(features)
    present = [i for i, f in enumerate(features) if f is not None and f.num_keypoints > 0]
    if not present:
        return np.zeros((n, 0))
    detector = features[present[0]].detector
    rng = np.random.default_rng(config.vocabulary_seed)
    per_image = max(1, config.vocabulary_sample // len(present))
    sample = []
    for i in present:
        d = features[i].descriptors
        take = rng.choice(len(d), size=min(per_image, len(d)), replace=False)
        sample.append(_as_float(d[take], detector))
    sample = np.concatenate(sample)
    v = int(min(config.vocabulary_size, len(sample)))
    cv2.setRNGSeed(int(config.vocabulary_seed))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3)
    _, _, words = cv2.kmeans(sample, v, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    hist = np.zeros((n, v))
    for i in present:
        w = _nearest_word(_as_float(features[i].descriptors, detector), words)
        hist[i] = np.bincount(w, minlength=v)
    df = (hist > 0).sum(axis=0)
    idf = np.log((len(present) + 1.0) / (df + 1.0)) + 1.0
    tfidf = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1.0) * idf[None, :]
    norm = np.linalg.norm(tfidf, axis=1, keepdims=True)
    return np.where(norm > 0, tfidf / np.where(norm > 0, norm, 1.0), 0.0)


#: Version of ``select_pairs`` in the pair selection's store key.
#: 2: the retrieval's (N, N) image similarity stored with the pairs.
SELECTION_CODE_VERSION = 2


def selection_settings(config: MatchingConfig) -> dict:
    """The settings that decide ``select_pairs``' result (with the features): its store key."""
    return {
        "code": SELECTION_CODE_VERSION,
        "all_pairs_max_cameras": config.all_pairs_max_cameras,
        "retrieval_top_k": config.retrieval_top_k,
        "vocabulary_size": config.vocabulary_size,
        "vocabulary_sample": config.vocabulary_sample,
        "vocabulary_seed": config.vocabulary_seed,
    }


def select_pairs(features: list[ImageFeatures | None], config: MatchingConfig) -> PairSelection:
    """Choose the image pairs to match (all pairs for small networks, else retrieval).

    Parameters
    ----------
    features : list of ImageFeatures or None, length N
        Features per camera; None for a camera without a usable image (never paired).
    config : MatchingConfig

    Returns
    -------
    PairSelection

    Examples
    --------
    >>> f = ImageFeatures(np.zeros((3, 2)), np.zeros((3, 128), np.float32), "sift", 4, 4)
    >>> select_pairs([f, None, f, f], MatchingConfig()).pairs.tolist()
    [[0, 2], [0, 3], [2, 3]]
    """
    usable = np.array(
        [i for i, f in enumerate(features) if f is not None and f.num_keypoints > 0],
        dtype=np.int64,
    )
    if len(usable) <= config.all_pairs_max_cameras:
        ia, ib = np.triu_indices(len(usable), k=1)
        pairs = np.stack([usable[ia], usable[ib]], axis=1).astype(np.int32).reshape(-1, 2)
        return PairSelection(pairs, "all-pairs", np.full(len(pairs), np.nan))
    hist = bag_of_words(features, config)
    image_sim = hist @ hist.T
    sim = image_sim[np.ix_(usable, usable)]
    np.fill_diagonal(sim, -np.inf)
    k = min(config.retrieval_top_k, len(usable) - 1)
    top = np.argpartition(-sim, kth=k - 1, axis=1)[:, :k]
    a = np.repeat(np.arange(len(usable)), k)
    b = top.ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    uniq = np.unique(np.stack([lo, hi], axis=1), axis=0)
    pairs = np.stack([usable[uniq[:, 0]], usable[uniq[:, 1]]], axis=1).astype(np.int32)
    logger.debug("retrieval: %d candidate pairs of %d images", len(pairs), len(usable))
    return PairSelection(
        pairs, "retrieval", sim[uniq[:, 0], uniq[:, 1]].astype(np.float64), image_sim
    )
