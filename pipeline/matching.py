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
    Nearest neighbours by brute force (L2 for SIFT, Hamming for ORB/AKAZE), Lowe's
    ratio test [2]_ (best / second best distance below ``ratio``), and a mutual check
    (the match is also the best one from the other image).

References
----------
.. [1] J. Sivic, A. Zisserman, "Video Google: a text retrieval approach to object
   matching in videos", ICCV 2003.
.. [2] D. G. Lowe, "Distinctive image features from scale-invariant keypoints", IJCV 2004.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.config import MatchingConfig
from pipeline.features import ImageFeatures, descriptor_norm

__all__ = [
    "PairSelection",
    "bag_of_words",
    "match_descriptors",
    "select_pairs",
]

logger = logging.getLogger(__name__)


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
    """

    pairs: np.ndarray
    method: str
    similarity: np.ndarray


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
    """
    if not 0.0 < config.ratio <= 1.0:
        raise ValueError(f"matching.ratio must be in (0, 1], got {config.ratio}")
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int32)
    if detector == "sift":
        out = _match_l2(
            np.asarray(desc_a, np.float32),
            np.asarray(desc_b, np.float32),
            config.ratio,
            config.mutual,
        )
        return out[np.argsort(out[:, 0], kind="stable")]
    matcher = cv2.BFMatcher(descriptor_norm(detector), crossCheck=False)
    knn = matcher.knnMatch(desc_a, desc_b, k=2)
    rows = []
    for m in knn:
        if len(m) == 2 and m[0].distance < config.ratio * m[1].distance:
            rows.append((m[0].queryIdx, m[0].trainIdx))
        elif len(m) == 1:
            rows.append((m[0].queryIdx, m[0].trainIdx))
    if not rows:
        return np.zeros((0, 2), np.int32)
    out = np.asarray(rows, dtype=np.int32)
    if config.mutual:
        back = matcher.match(desc_b, desc_a)
        best_a_of_b = np.full(len(desc_b), -1, dtype=np.int64)
        for m in back:
            best_a_of_b[m.queryIdx] = m.trainIdx
        out = out[best_a_of_b[out[:, 1]] == out[:, 0]]
    return out[np.argsort(out[:, 0], kind="stable")]


def _match_l2(
    a: np.ndarray, b: np.ndarray, ratio: float, mutual: bool, chunk: int = 4096
) -> np.ndarray:
    """Brute-force L2 ratio test (and mutual check) from one distance matrix per chunk.

    Squared distances ``|a|^2 + |b|^2 - 2 a.b`` by one BLAS product give both
    directions at once (the same result as OpenCV's ``BFMatcher`` knn + reverse match,
    about four times faster here).
    """
    b2 = np.einsum("ij,ij->i", b, b)
    col_best = np.full(len(b), np.inf, np.float32)
    col_arg = np.full(len(b), -1, np.int64)
    j1_all = np.empty(len(a), np.int64)
    keep_all = np.empty(len(a), bool)
    for s in range(0, len(a), chunk):
        ac = a[s : s + chunk]
        a2 = np.einsum("ij,ij->i", ac, ac)
        d = ac @ b.T
        d *= -2.0
        d += b2[None, :]  # squared distance minus |a_i|^2 (same order along each row)
        r = np.arange(len(ac))
        j1 = np.argmin(d, axis=1)
        d1 = d[r, j1]
        d[r, j1] = np.inf
        d2 = d.min(axis=1)
        d[r, j1] = d1
        d += a2[:, None]  # full squared distances, for the columns' best rows
        cmin = np.argmin(d, axis=0)
        cval = d[cmin, np.arange(len(b))]
        better = cval < col_best
        col_best[better] = cval[better]
        col_arg[better] = cmin[better] + s
        j1_all[s : s + chunk] = j1
        keep_all[s : s + chunk] = np.sqrt(np.maximum(d1 + a2, 0.0)) < ratio * np.sqrt(
            np.maximum(d2 + a2, 0.0)
        )
    idx = np.flatnonzero(keep_all)
    if mutual:
        idx = idx[col_arg[j1_all[idx]] == idx]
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
    if config.retrieval_top_k < 1:
        raise ValueError(f"matching.retrieval_top_k must be >= 1, got {config.retrieval_top_k}")
    hist = bag_of_words(features, config)
    sub = hist[usable]
    sim = sub @ sub.T
    np.fill_diagonal(sim, -np.inf)
    k = min(config.retrieval_top_k, len(usable) - 1)
    top = np.argpartition(-sim, kth=k - 1, axis=1)[:, :k]
    a = np.repeat(np.arange(len(usable)), k)
    b = top.ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    uniq = np.unique(np.stack([lo, hi], axis=1), axis=0)
    pairs = np.stack([usable[uniq[:, 0]], usable[uniq[:, 1]]], axis=1).astype(np.int32)
    logger.debug("retrieval: %d candidate pairs of %d images", len(pairs), len(usable))
    return PairSelection(pairs, "retrieval", sim[uniq[:, 0], uniq[:, 1]].astype(np.float64))
