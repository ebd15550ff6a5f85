"""Synthetic relative-yaw measurement graphs with exact truth (paper Sec. 8 protocol).

Two steps, both keyword-only and driven by a ``numpy.random.Generator`` passed in:

1. A topology (:class:`Topology`): square grids (row-major ids, so the comb tree of Fig. 6
   applies), grids with holes, triangular and hexagonal lattices, 3-D grids, complete graphs,
   rings, random geometric graphs (connected, mean degree about 6).
2. :func:`make_measurements`: ``theta_bar`` uniform on ``[-pi, pi)`` with the anchor at 0,
   noise ``eps`` uniform on ``[-eps_bar, eps_bar]`` (the paper's choice) or Gaussian, and
   ``eta = wrap(A theta_bar + eps)`` (eq. 2), with ``K_bar = q(A theta_bar + eps)`` so that
   ``eta = A theta_bar + eps - 2 pi K_bar`` exactly (eq. 11).

Examples
--------
>>> rng = np.random.default_rng(0)
>>> graph, truth = make_measurements(square_grid(n=3), rng=rng, eps_bar=np.pi / 8)
>>> graph.num_cameras, graph.num_edges, float(truth.theta_rad[0])
(9, 12, 0.0)
>>> A_theta = truth.theta_rad[graph.source] - truth.theta_rad[graph.target]
>>> bool(np.allclose(graph.eta_rad, A_theta + truth.eps_rad - 2 * np.pi * truth.k_bar))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry.angles import q, wrap
from pipeline.graph.measurement_graph import MeasurementGraph

__all__ = [
    "TOPOLOGIES",
    "SyntheticTruth",
    "Topology",
    "complete_graph",
    "grid3d",
    "grid_with_holes",
    "hexagonal_lattice",
    "make_measurements",
    "random_geometric",
    "ring",
    "square_grid",
    "topology",
    "triangular_lattice",
]


@dataclass(frozen=True)
class Topology:
    """An undirected graph with a fixed edge orientation, before measurements.

    Attributes
    ----------
    name : str
    num_nodes : int
    source, target : (M,) int32
        Edge orientation ``(s(e), t(e))``.
    positions : (N, d) float64 or None
        Node positions where the family has them (lattices, geometric graphs), unit-free.
    shape : tuple of int or None
        Grid shape ``(rows, cols)`` for row-major grids (what the comb tree needs).
    """

    name: str
    num_nodes: int
    source: np.ndarray
    target: np.ndarray
    positions: np.ndarray | None = None
    shape: tuple | None = None

    @property
    def num_edges(self) -> int:
        return int(self.source.shape[0])


@dataclass(frozen=True)
class SyntheticTruth:
    """Ground truth of a synthetic measurement graph.

    Attributes
    ----------
    theta_rad : (N,) float64
        ``theta_bar`` in ``[-pi, pi)``, 0 at the anchor.
    eps_rad : (M,) float64
        Noise of each edge, ``eta = wrap(theta_s - theta_t + eps)``.
    k_bar : (M,) int64
        ``q(A theta_bar + eps)`` (Sec. 5.1), so ``eta = A theta_bar + eps - 2 pi k_bar``.
    sigma_rad : float
        Standard deviation of the noise model (``eps_bar / sqrt(3)`` for uniform noise).
    """

    theta_rad: np.ndarray
    eps_rad: np.ndarray
    k_bar: np.ndarray
    sigma_rad: float


def _grid_edges(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    ids = np.arange(rows * cols, dtype=np.int64).reshape(rows, cols)
    s = np.concatenate([ids[:, :-1].ravel(), ids[:-1, :].ravel()])
    t = np.concatenate([ids[:, 1:].ravel(), ids[1:, :].ravel()])
    return s, t


def _positions_2d(rows: int, cols: int) -> np.ndarray:
    r, c = np.divmod(np.arange(rows * cols), cols)
    return np.stack([c, -r], axis=1).astype(np.float64)


def _topo(name, n, s, t, positions=None, shape=None) -> Topology:
    return Topology(
        name,
        int(n),
        np.asarray(s, dtype=np.int32),
        np.asarray(t, dtype=np.int32),
        positions,
        shape,
    )


def square_grid(*, n: int, cols: int | None = None) -> Topology:
    """``n x cols`` grid (``cols = n`` by default), node ``r * cols + c``, edges right and down.

    Edges are listed horizontal first (row by row), then vertical, each oriented from the
    lower to the higher index.

    >>> topo = square_grid(n=2)
    >>> topo.source.tolist(), topo.target.tolist()
    ([0, 2, 0, 1], [1, 3, 2, 3])
    """
    cols = n if cols is None else cols
    if n < 1 or cols < 1:
        raise ValueError(f"grid size must be >= 1, got {n} x {cols}")
    s, t = _grid_edges(n, cols)
    return _topo(f"grid{n}x{cols}", n * cols, s, t, _positions_2d(n, cols), (n, cols))


def grid_with_holes(
    *, n: int, holes: tuple = ((0.25, 0.25, 0.45, 0.5), (0.55, 0.6, 0.8, 0.75))
) -> Topology:
    """``n x n`` grid with rectangular holes (nodes removed), relabelled compactly.

    Parameters
    ----------
    n : int
    holes : tuple of (r0, c0, r1, c1)
        Holes as fractions of the side, rows ``[r0 n, r1 n)`` and columns ``[c0 n, c1 n)``
        (each bound rounded half up).
        Holes must not touch the border (the grid stays connected); the faces around a hole
        are long cycles.

    >>> topo = grid_with_holes(n=5, holes=((0.4, 0.4, 0.6, 0.6),))
    >>> topo.num_nodes, topo.num_edges
    (24, 36)
    """
    keep = np.ones((n, n), dtype=bool)
    for r0, c0, r1, c1 in holes:
        ra, rb = int(np.floor(r0 * n + 0.5)), int(np.floor(r1 * n + 0.5))
        ca, cb = int(np.floor(c0 * n + 0.5)), int(np.floor(c1 * n + 0.5))
        if ra < 1 or ca < 1 or rb > n - 1 or cb > n - 1:
            raise ValueError(f"hole {(r0, c0, r1, c1)} touches the border of a {n}-grid")
        keep[ra:rb, ca:cb] = False
    s, t = _grid_edges(n, n)
    flat = keep.ravel()
    ok = flat[s] & flat[t]
    new = np.cumsum(flat) - 1
    pos = _positions_2d(n, n)[flat]
    return _topo(f"grid{n}-holes", int(flat.sum()), new[s[ok]], new[t[ok]], pos)


def triangular_lattice(*, n: int) -> Topology:
    """``n x n`` grid plus one diagonal per square (``(r, c)-(r+1, c+1)``): triangles.

    >>> triangular_lattice(n=3).num_edges
    16
    """
    s, t = _grid_edges(n, n)
    ids = np.arange(n * n).reshape(n, n)
    ds, dt = ids[:-1, :-1].ravel(), ids[1:, 1:].ravel()
    return _topo(
        f"triangular{n}",
        n * n,
        np.concatenate([s, ds]),
        np.concatenate([t, dt]),
        _positions_2d(n, n),
    )


def hexagonal_lattice(*, rows: int, cols: int) -> Topology:
    """Honeycomb as a brick wall: all horizontal edges, vertical ones where ``r + c`` is even.

    Interior nodes have degree 3 and the faces are hexagons (6-cycles).

    >>> topo = hexagonal_lattice(rows=2, cols=4)
    >>> topo.num_edges
    8
    """
    ids = np.arange(rows * cols).reshape(rows, cols)
    hs, ht = ids[:, :-1].ravel(), ids[:, 1:].ravel()
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols), indexing="ij")
    even = ((r + c) % 2 == 0).ravel()
    vs, vt = ids[:-1, :].ravel()[even], ids[1:, :].ravel()[even]
    return _topo(
        f"hexagonal{rows}x{cols}",
        rows * cols,
        np.concatenate([hs, vs]),
        np.concatenate([ht, vt]),
        _positions_2d(rows, cols),
    )


def grid3d(*, n: int) -> Topology:
    """``n x n x n`` grid, node ``(i * n + j) * n + k``.

    >>> grid3d(n=2).num_edges
    12
    """
    ids = np.arange(n**3).reshape(n, n, n)
    s = np.concatenate([ids[:-1].ravel(), ids[:, :-1].ravel(), ids[:, :, :-1].ravel()])
    t = np.concatenate([ids[1:].ravel(), ids[:, 1:].ravel(), ids[:, :, 1:].ravel()])
    i, j, k = np.unravel_index(np.arange(n**3), (n, n, n))
    return _topo(f"grid3d{n}", n**3, s, t, np.stack([i, j, k], 1).astype(np.float64))


def complete_graph(*, n: int) -> Topology:
    """All ``n (n - 1) / 2`` pairs, oriented from the lower index.

    >>> complete_graph(n=4).num_edges
    6
    """
    s, t = np.triu_indices(n, k=1)
    return _topo(f"complete{n}", n, s, t)


def ring(*, n: int) -> Topology:
    """The ring ``0 -> 1 -> ... -> n-1 -> 0`` (Example 3.1 for ``n = 3``).

    >>> ring(n=3).target.tolist()
    [1, 2, 0]
    """
    s = np.arange(n)
    return _topo(f"ring{n}", n, s, (s + 1) % n)


def random_geometric(*, n: int, rng: np.random.Generator, mean_degree: float = 6.0) -> Topology:
    """Random geometric graph in the unit square, made connected.

    Points are uniform; pairs closer than ``r = sqrt(mean_degree / (pi n))`` are joined
    (expected degree ``mean_degree``, ignoring the border). Each component other than the
    largest is then joined to the largest by one edge between its nearest pair of points,
    so exactly ``n`` cameras form one component.

    >>> topo = random_geometric(n=300, rng=np.random.default_rng(1))
    >>> 5.0 < 2 * topo.num_edges / topo.num_nodes < 7.0
    True
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = rng.random((n, 2))
    radius = np.sqrt(mean_degree / (np.pi * n))
    tree = cKDTree(pts)
    pairs = tree.query_pairs(radius, output_type="ndarray").astype(np.int64)
    s, t = pairs[:, 0], pairs[:, 1]
    count, labels = connected_components(
        coo_matrix((np.ones(s.size), (s, t)), shape=(n, n)), directed=False
    )
    if count > 1:
        big = np.argmax(np.bincount(labels))
        giant = np.flatnonzero(labels == big)
        gtree = cKDTree(pts[giant])
        others = np.flatnonzero(labels != big)
        dist, j = gtree.query(pts[others])
        # For each small component, its point closest to the giant one.
        order = np.lexsort((dist, labels[others]))
        lab_sorted = labels[others][order]
        first = np.concatenate([[True], lab_sorted[1:] != lab_sorted[:-1]])
        pick = order[first]
        s = np.concatenate([s, others[pick]])
        t = np.concatenate([t, giant[j[pick]]])
    return _topo(f"rgg{n}", n, s, t, pts)


TOPOLOGIES = (
    "grid",
    "grid-holes",
    "triangular",
    "hexagonal",
    "grid3d",
    "complete",
    "ring",
    "rgg",
)


def topology(kind: str, *, size: int, rng: np.random.Generator | None = None) -> Topology:
    """A topology by name; ``size`` is the side (grids, lattices), the count (complete, ring,
    rgg) or the edge of the cube (grid3d).

    >>> topology("ring", size=5).num_nodes
    5
    """
    if kind == "grid":
        return square_grid(n=size)
    if kind == "grid-holes":
        return grid_with_holes(n=size)
    if kind == "triangular":
        return triangular_lattice(n=size)
    if kind == "hexagonal":
        return hexagonal_lattice(rows=size, cols=size)
    if kind == "grid3d":
        return grid3d(n=size)
    if kind == "complete":
        return complete_graph(n=size)
    if kind == "ring":
        return ring(n=size)
    if kind == "rgg":
        if rng is None:
            raise ValueError("topology 'rgg' needs rng")
        return random_geometric(n=size, rng=rng)
    raise ValueError(f"unknown topology {kind!r}; choose one of {', '.join(TOPOLOGIES)}")


def make_measurements(
    topo: Topology,
    *,
    rng: np.random.Generator,
    eps_bar: float | None = None,
    sigma_rad: float | np.ndarray | None = None,
    anchor: int = 0,
    flip_fraction: float = 0.0,
    weights: str = "unit",
    camera_ids: tuple | None = None,
) -> tuple[MeasurementGraph, SyntheticTruth]:
    """Draw ``theta_bar`` and noise on a topology and measure ``eta = wrap(A theta + eps)``.

    Parameters
    ----------
    topo : Topology
    rng : numpy.random.Generator
        All draws, in order: theta, edge flips, noise.
    eps_bar : float, optional
        Uniform noise on ``[-eps_bar, eps_bar]`` (rad), the paper's Sec. 8 model.
    sigma_rad : float or (M,) float, optional
        Gaussian noise with this standard deviation (rad), per edge if an array. Give exactly
        one of ``eps_bar`` and ``sigma_rad``; ``eps_bar = 0`` is noise-free.
    anchor : int
        Camera with ``theta_bar = 0``; also the graph's anchor.
    flip_fraction : float
        Fraction of edges whose orientation is reversed (measured ``t -> s`` instead), to
        exercise both orientations.
    weights : {"unit", "inverse_variance"}
        Edge weights: 1, or ``1 / sigma^2`` (rad^-2) of each edge's noise model.
    camera_ids : tuple of str, optional
        Default ``("0", "1", ...)``.

    Returns
    -------
    graph : MeasurementGraph
    truth : SyntheticTruth
    """
    if (eps_bar is None) == (sigma_rad is None):
        raise ValueError("give exactly one of eps_bar (uniform noise) and sigma_rad (Gaussian)")
    n, m = topo.num_nodes, topo.num_edges
    theta = rng.uniform(-np.pi, np.pi, n)
    theta[anchor] = 0.0
    s = topo.source.astype(np.int32)
    t = topo.target.astype(np.int32)
    if flip_fraction > 0:
        flip = rng.random(m) < flip_fraction
        s, t = np.where(flip, t, s).astype(np.int32), np.where(flip, s, t).astype(np.int32)
    if eps_bar is not None:
        eps = rng.uniform(-eps_bar, eps_bar, m) if eps_bar > 0 else np.zeros(m)
        sigma_e = np.full(m, eps_bar / np.sqrt(3.0))
        sigma = float(eps_bar / np.sqrt(3.0))
    else:
        sigma_e = np.broadcast_to(np.asarray(sigma_rad, dtype=np.float64), (m,)).copy()
        eps = rng.standard_normal(m) * sigma_e
        sigma = float(np.sqrt(np.mean(sigma_e**2))) if m else 0.0
    x = theta[s] - theta[t] + eps
    k_bar = q(x)
    eta = wrap(x)
    if weights == "unit":
        w = np.ones(m)
    elif weights == "inverse_variance":
        if not np.all(sigma_e > 0):
            raise ValueError("weights='inverse_variance' needs positive noise")
        w = 1.0 / sigma_e**2
    else:
        raise ValueError(f"weights must be 'unit' or 'inverse_variance', got {weights!r}")
    ids = tuple(str(i) for i in range(n)) if camera_ids is None else tuple(camera_ids)
    graph = MeasurementGraph(ids, s, t, eta, w, anchor=int(anchor))
    return graph, SyntheticTruth(theta, eps, np.asarray(k_bar, dtype=np.int64), sigma)
