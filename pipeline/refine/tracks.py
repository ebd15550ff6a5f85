"""Feature tracks across three and more views from the verified pair inliers.

A track is a connected component of the graph whose nodes are ``(image, keypoint)`` and
whose edges are the inlier matches of the verified pairs (union-find, here
``scipy.sparse.csgraph.connected_components``). A component that holds two keypoints of
the same image is contradictory (some match in it is wrong) and is dropped whole.

Splitting such components instead was measured and not kept (sixteenth session, stored
matches, the refine stage rerun): a greedy union-find, pairs with more matches first,
joining two parts only where they hold no camera in common (Theia's track builder). It
kept 15 % more observations on configs/object_ring_48.yaml (30 943 -> 35 450) and 3-4 % on
the shared real sets, and moved the textured ring at seeds 0-3 0.0509 / 0.0471 / 0.0458 /
0.0525 -> 0.0527 / 0.0446 / 0.0450 / 0.0461 deg, fountain-P11 0.0219 -> 0.0213, Herz-Jesu-P8
0.0072 -> 0.0077, squirrel36 0.1748 -> 0.1711; but the low-texture ring at 0.5 deg stated
0.277 -> 0.315, and at seed 3 0.787 -> 2.26 deg with seven cameras uncovered (a
seven-camera chain left 10-16 deg off). Splitting only where at most 10 % of a component's
matches contradict the rest still gave 0.310 and, at seed 4, one uncovered camera. The
parts carry the wrong matches that made the contradiction; COLMAP's triangulator joins
tracks only where the merged point reprojects within a threshold, a geometric check this
split lacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["PairMatches", "Tracks", "build_tracks", "consistent_additions"]


@dataclass(frozen=True)
class PairMatches:
    """The inlier matches of one verified pair.

    Attributes
    ----------
    camera_a, camera_b : int
        Camera indices (0..N-1).
    keypoints_a, keypoints_b : (K,) int
        Keypoint indices into each camera's keypoint array; row k is one match.
    """

    camera_a: int
    camera_b: int
    keypoints_a: np.ndarray
    keypoints_b: np.ndarray


@dataclass(frozen=True)
class Tracks:
    """Observations grouped into tracks (one 3D point each).

    Attributes
    ----------
    camera : (n,) int64
        Camera of each observation.
    keypoint : (n,) int64
        Keypoint index (into that camera's keypoints) of each observation.
    track : (n,) int64
        Track of each observation, 0..num_tracks-1; observations sorted by track.
    num_tracks : int
    num_dropped_inconsistent : int
        Tracks dropped because they held two keypoints of one image.
    """

    camera: np.ndarray
    keypoint: np.ndarray
    track: np.ndarray
    num_tracks: int
    num_dropped_inconsistent: int

    @property
    def num_observations(self) -> int:
        return int(len(self.camera))

    def track_lengths(self) -> np.ndarray:
        """Observations per track, (num_tracks,) int64."""
        return np.bincount(self.track, minlength=self.num_tracks)


def build_tracks(pairs: list[PairMatches], num_keypoints: np.ndarray) -> Tracks:
    """Union-find over ``(image, keypoint)`` of the matches of ``pairs``.

    Parameters
    ----------
    pairs : list of PairMatches
    num_keypoints : (N,) int
        Keypoints per camera (node ids are ``offset[camera] + keypoint``).

    Returns
    -------
    Tracks
        Tracks of 2 or more observations, each from distinct cameras.

    Examples
    --------
    >>> p = [PairMatches(0, 1, np.array([0, 1]), np.array([5, 6])),
    ...      PairMatches(1, 2, np.array([5]), np.array([2]))]
    >>> t = build_tracks(p, np.array([2, 7, 3]))
    >>> t.num_tracks, t.track_lengths().tolist(), t.camera.tolist()
    (2, [3, 2], [0, 1, 2, 0, 1])
    """
    num_keypoints = np.asarray(num_keypoints, np.int64)
    offset = np.concatenate([[0], np.cumsum(num_keypoints)])
    n_nodes = int(offset[-1])
    if not pairs or n_nodes == 0:
        e = np.zeros(0, np.int64)
        return Tracks(e, e, e, 0, 0)
    ia = np.concatenate([offset[p.camera_a] + np.asarray(p.keypoints_a, np.int64) for p in pairs])
    ib = np.concatenate([offset[p.camera_b] + np.asarray(p.keypoints_b, np.int64) for p in pairs])
    adj = sp.coo_matrix((np.ones(len(ia), np.int8), (ia, ib)), shape=(n_nodes, n_nodes)).tocsr()
    _, label = connected_components(adj, directed=False)
    used = np.zeros(n_nodes, bool)
    used[ia] = True
    used[ib] = True
    nodes = np.flatnonzero(used)
    cam = np.searchsorted(offset, nodes, side="right") - 1
    kp = nodes - offset[cam]
    lab = label[nodes]
    # Contradictory components: a camera appears twice.
    order = np.lexsort((cam, lab))
    lab_s, cam_s = lab[order], cam[order]
    dup = (lab_s[1:] == lab_s[:-1]) & (cam_s[1:] == cam_s[:-1])
    bad = np.unique(lab_s[1:][dup])
    keep = ~np.isin(lab, bad)
    lab, cam, kp = lab[keep], cam[keep], kp[keep]
    uniq, track = np.unique(lab, return_inverse=True)
    order = np.lexsort((cam, track))
    return Tracks(
        camera=cam[order].astype(np.int64),
        keypoint=kp[order].astype(np.int64),
        track=track[order].astype(np.int64),
        num_tracks=int(len(uniq)),
        num_dropped_inconsistent=int(len(bad)),
    )


def consistent_additions(
    pairs: list[PairMatches], more: list[PairMatches], num_keypoints: np.ndarray
) -> list[PairMatches]:
    """The matches of ``more`` that ``build_tracks(pairs + kept)`` takes without dropping a
    track: each, in order, is kept unless it joins two tracks that hold one camera (or a
    track with a camera it already holds), or touches a track ``pairs`` alone makes
    contradictory. Two tracks of different cameras are merged; a match within one track is
    left out (it adds nothing).

    Examples
    --------
    >>> p = [PairMatches(0, 1, np.array([0]), np.array([0])),
    ...      PairMatches(2, 3, np.array([0]), np.array([0]))]
    >>> m = [PairMatches(1, 2, np.array([0, 1]), np.array([0, 0]))]  # joins; then conflicts
    >>> kept = consistent_additions(p, m, [2, 2, 2, 2])
    >>> [(q.camera_a, q.camera_b, q.keypoints_a.tolist(), q.keypoints_b.tolist()) for q in kept]
    [(1, 2, [0], [0])]
    """
    num_keypoints = np.asarray(num_keypoints, np.int64)
    offset = np.concatenate([[0], np.cumsum(num_keypoints)])
    n_nodes = int(offset[-1])
    parent = np.arange(n_nodes)

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    t = build_tracks(pairs, num_keypoints)
    mask: dict[int, int] = {}  # root -> bit set of its cameras
    first = np.r_[0, np.flatnonzero(np.diff(t.track)) + 1] if t.num_observations else []
    last = [*first[1:], t.num_observations] if t.num_observations else []
    nodes = offset[t.camera] + t.keypoint
    for s, e in zip(first, last, strict=True):
        root = int(nodes[s])
        parent[nodes[s:e]] = root
        mask[root] = sum(1 << int(c) for c in t.camera[s:e])
    # Keypoints in a contradictory track of ``pairs``: never touched.
    blocked = np.zeros(n_nodes, bool)
    for p in pairs:
        blocked[offset[p.camera_a] + np.asarray(p.keypoints_a, np.int64)] = True
        blocked[offset[p.camera_b] + np.asarray(p.keypoints_b, np.int64)] = True
    blocked[nodes] = False
    out = []
    for p in more:
        ka, kb = np.asarray(p.keypoints_a, np.int64), np.asarray(p.keypoints_b, np.int64)
        keep = np.zeros(len(ka), bool)
        for k, (u, v) in enumerate(
            zip(offset[p.camera_a] + ka, offset[p.camera_b] + kb, strict=True)
        ):
            if blocked[u] or blocked[v]:
                continue
            ru, rv = find(int(u)), find(int(v))
            if ru == rv:
                continue
            mu = mask.get(ru, 1 << p.camera_a)
            mv = mask.get(rv, 1 << p.camera_b)
            if mu & mv:
                continue
            parent[rv] = ru
            mask[ru] = mu | mv
            mask.pop(rv, None)
            keep[k] = True
        if keep.any():
            out.append(PairMatches(p.camera_a, p.camera_b, ka[keep], kb[keep]))
    return out
