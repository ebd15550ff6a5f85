"""More candidate pairs from the pairs already found to overlap (retrieval's second chance).

Bag-of-words retrieval misses overlaps where the texture repeats: on the rendered
``grid_10x10`` ground, top-10 retrieval finds 46 % of the overlapping pairs and the
overlap graph falls apart in 10 pieces, so cameras are lost for want of a pair, not of
an image. Two rules propose new pairs from the pairs that passed the prefilter (the
overlap graph), round after round until neither proposes anything:

- **weak cameras:** a camera with fewer than ``min_partners`` overlapping partners is
  paired with its partners' partners (two cameras that overlap a third often overlap
  each other: the pairs of a grid's row or column, a ring's second neighbours);
- **bridges:** a camera outside the largest piece of the overlap graph is paired with
  its ``bridge_top_k`` most similar cameras (retrieval similarity) of the other pieces.
  A transitive pair never joins two pieces, a bridge can.

Pairs already tried are never proposed again, so the rounds end; each round costs only
its new pairs. The matching stage runs the rounds (``pipeline/stages/matching.py``).

Both rules need only part of the overlap graph: whether a camera has ``min_partners``
partners, and the graph's pieces. :func:`settle_overlaps` runs the prefilter on just
enough pairs to know both exactly (on a ring that retrieval served well, a third to a
half of them); the two-view stage prefilters the rest, in worker processes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = [
    "expand_pairs",
    "settle_overlaps",
]

Pair = tuple[int, int]


def _pieces(num_images: int, edges: Iterable[Pair]) -> np.ndarray:
    e = np.array(list(edges), np.int64).reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_images, num_images))
    return connected_components(A, directed=False)[1]


def settle_overlaps(
    num_images: int,
    candidates: dict[Pair, int],
    known: dict[Pair, bool],
    evaluate: Callable[[list[Pair]], dict[Pair, bool]],
    *,
    min_partners: int,
) -> dict[Pair, bool]:
    """Which candidate pairs overlap, asked of ``evaluate`` only as far as the rules need.

    Parameters
    ----------
    num_images : int
    candidates : dict (a, b) -> priority
        The pairs that may overlap (enough matches), with their match counts: a camera's
        pairs are asked about in decreasing count.
    known : dict (a, b) -> bool
        Pairs already decided (e.g. stored); not asked again.
    evaluate : callable
        Decides a list of pairs at once (the prefilter, in parallel): ``{pair: overlaps}``.
    min_partners : int

    Returns
    -------
    dict (a, b) -> bool
        Every pair decided, ``known`` included. Afterwards each camera has
        ``min_partners`` overlapping partners among them or has all its candidates
        decided, and no undecided candidate joins two pieces of the overlapping pairs:
        so :func:`expand_pairs` sees the weak cameras and the pieces the whole graph has
        (a weak camera's partners' partners, though, only through the pairs decided).

    Examples
    --------
    A chain 0-1-2-3 of overlaps: with one partner needed, two pairs settle both rules.

    >>> calls = []
    >>> def evaluate(pairs):
    ...     calls.append(sorted(pairs))
    ...     return {p: True for p in pairs}
    >>> got = settle_overlaps(4, {(0, 1): 50, (1, 2): 40, (2, 3): 60}, {}, evaluate,
    ...                       min_partners=1)
    >>> calls, sorted(got)
    ([[(0, 1), (2, 3)], [(1, 2)]], [(0, 1), (1, 2), (2, 3)])
    """
    decided = {p: bool(v) for p, v in known.items() if p in candidates}
    by_camera: dict[int, list[Pair]] = {}
    for p in sorted(candidates, key=lambda q: (-candidates[q], q)):
        for c in p:
            by_camera.setdefault(c, []).append(p)

    def ask(pairs: set[Pair]) -> None:
        if pairs:
            got = evaluate(sorted(pairs))
            decided.update({p: bool(got[p]) for p in pairs})

    while True:  # each camera: its best pairs until min_partners overlap or none is left
        batch: set[Pair] = set()
        for pairs in by_camera.values():
            need = min_partners - sum(decided.get(p, False) for p in pairs)
            if need > 0:
                batch.update([p for p in pairs if p not in decided][:need])
        if not batch:
            break
        ask(batch)
    while True:  # every undecided pair that would join two pieces
        label = _pieces(num_images, [p for p, v in decided.items() if v])
        batch = {p for p in candidates if p not in decided and label[p[0]] != label[p[1]]}
        if not batch:
            return decided
        ask(batch)


def expand_pairs(
    num_images: int,
    tried: np.ndarray,
    overlapping: np.ndarray,
    similarity: np.ndarray,
    usable: np.ndarray,
    *,
    min_partners: int,
    bridge_top_k: int,
) -> np.ndarray:
    """The new candidate pairs of one expansion round.

    Parameters
    ----------
    num_images : int
    tried : (T, 2) int
        Every pair matched so far (either order).
    overlapping : (E, 2) int
        The tried pairs that passed the prefilter: the overlap graph.
    similarity : (N, N) float
        Retrieval similarity of every two images (larger is more alike).
    usable : (N,) bool
        Images with features; the others are never paired.
    min_partners, bridge_top_k : int
        The two rules of the module docstring (0 turns a rule off).

    Returns
    -------
    (P, 2) int32
        New pairs ``(a, b)``, ``a < b``, none of them in ``tried``, sorted.

    Examples
    --------
    Cameras 0-1-2 found to overlap in a chain, camera 3 with no partner (its pair with 0
    tried and failed): the chain's ends have one partner each and are paired with each
    other; camera 3, alone, is paired with its most similar untried camera, 2.

    >>> sim = np.array([[1, .2, .1, .9], [.2, 1, .3, .1], [.1, .3, 1, .8], [.9, .1, .8, 1]])
    >>> tried = np.array([[0, 1], [1, 2], [0, 3]])
    >>> expand_pairs(4, tried, tried[:2], sim, np.ones(4, bool),
    ...              min_partners=2, bridge_top_k=1).tolist()
    [[0, 2], [2, 3]]
    """
    n = int(num_images)
    usable = np.asarray(usable, bool)
    done = np.zeros((n, n), bool)
    t = np.asarray(tried, np.int64).reshape(-1, 2)
    done[t[:, 0], t[:, 1]] = done[t[:, 1], t[:, 0]] = True
    np.fill_diagonal(done, True)
    done[~usable, :] = done[:, ~usable] = True
    e = np.asarray(overlapping, np.int64).reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.int32)
    new = np.zeros((n, n), bool)
    if min_partners > 0:
        degree = np.asarray(A.sum(axis=1)).ravel()
        weak = np.flatnonzero(usable & (degree < min_partners))
        two_hop = (A[weak] @ A).toarray() > 0  # partners' partners of each weak camera
        new[weak] |= two_hop
    if bridge_top_k > 0:
        label = _pieces(n, e.tolist())
        sizes = np.bincount(label[usable], minlength=label.max() + 1)
        largest = int(np.argmax(sizes))
        sim = np.asarray(similarity, float)
        for i in np.flatnonzero(usable & (label != largest)):
            free = np.flatnonzero((label != label[i]) & ~done[i])
            if free.size:
                best = free[np.argsort(-sim[i, free], kind="stable")[:bridge_top_k]]
                new[i, best] = True
    new = (new | new.T) & ~done
    a, b = np.nonzero(np.triu(new, k=1))
    return np.stack([a, b], axis=1).astype(np.int32).reshape(-1, 2)
