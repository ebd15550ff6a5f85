"""Singer's spectral synchronisation, a baseline SO(2) estimator (FL is in :mod:`pipeline.so2.fl`).

Own LOBPCG, not ``scipy.sparse.linalg.lobpcg`` (issue 10: scipy's unless the own one is
measurably better). ``camnet bench lobpcg`` runs both (``so2.spectral_solver`` = ``lobpcg``
/ ``scipy-lobpcg``) on the same matrix, AMG preconditioner, start and tolerance, pi/8 noise
(``benchmarks/results/lobpcg/``, median CPU of the whole spectral estimate): 10^4 cameras
0.51 s / 57 iterations (own) against 0.61 s / 58 (scipy), 10^5 8.1 s / 144 against
16.7 s / 240, 10^6 84 s / 158 against 137 s / 190 (stopping at relative residual
1.01e-13, just above the tolerance). scipy needs more iterations at 10^5
and costs more per step at 10^6 (its block Rayleigh-Ritz; see :func:`_lobpcg_largest`), so
the own solver stays; scipy's remains selectable.

References
----------
- FL: G. Piovan, I. Shames, B. Fidan, F. Bullo, B. D. O. Anderson, "On frame and orientation
  localization for relative sensing networks", Automatica, 2011 ([8] of the paper), as
  restated in Sec. 8 of the paper (``../shared/paper.txt``, eq. 21 and the iteration below it).
- Spectral: A. Singer, "Angular synchronization by eigenvectors and semidefinite
  programming", Appl. Comput. Harmon. Anal. 30(1):20-36, 2011 ([9] of the paper).

Both return ``(YawEstimate, SO2Info)`` like :func:`pipeline.so2.estimate.estimate_yaws` (which
dispatches here for ``method="fl"`` and ``"spectral"``). Their per-edge ``k`` is the region
of the output (eq. 10): ``k = q(A theta_hat - eta)``, so ``residual = wrap(A theta_hat - eta)``.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numba
import numpy as np
import scipy.sparse as sp

from pipeline.config import SO2Config
from pipeline.errors import ConfigError, DegenerateInputError
from pipeline.geometry.angles import wrap
from pipeline.graph.arrays import Adjacency, adjacency, check_graph
from pipeline.graph.measurement_graph import MeasurementGraph
from pipeline.graph.trees import bfs_tree
from pipeline.so2.k_from_yaw import region_k
from pipeline.so2.step_c import LaplacianSolver, blas_limit, finish_estimate, yaw_std_rad
from pipeline.so2.two_step import two_step
from pipeline.so2.types import SO2Info, YawEstimate

__all__ = [
    "LeadingEigenpair",
    "estimate_spectral",
    "hermitian_measurement_matrix",
    "leading_eigenpair",
]


logger = logging.getLogger(__name__)


def hermitian_measurement_matrix(
    graph: MeasurementGraph, gauge_rad: np.ndarray | None = None
) -> sp.csr_matrix:
    """Singer's ``H``: ``H[s, t] = w_e exp(i eta_e)``, ``H[t, s] = conj``, parallel edges summed.

    With ``eta_e ~ theta_s - theta_t``, ``z = exp(i theta)`` satisfies ``H z ~ deg * z``.
    With ``gauge_rad = g``, returns ``D^* H D``, ``D = diag(exp(i g))`` (the same spectrum,
    eigenvectors multiplied by ``exp(-i g)``).

    Examples
    --------
    >>> g = MeasurementGraph(("a", "b"), np.array([0]), np.array([1]), np.array([0.5]),
    ...                      np.array([2.0]))
    >>> np.round(hermitian_measurement_matrix(g).toarray(), 3)
    array([[0.   +0.j   , 1.755+0.959j],
           [1.755-0.959j, 0.   +0.j   ]])
    """
    n = graph.num_cameras
    s = np.asarray(graph.source, dtype=np.int64)
    t = np.asarray(graph.target, dtype=np.int64)
    phase = np.asarray(graph.eta_rad, dtype=np.float64)
    if gauge_rad is not None:
        phase = phase - gauge_rad[s] + gauge_rad[t]
    val = np.asarray(graph.weight, dtype=np.float64) * np.exp(1j * phase)
    H = sp.csr_matrix(
        (np.concatenate([val, val.conj()]), (np.concatenate([s, t]), np.concatenate([t, s]))),
        shape=(n, n),
    )
    H.sum_duplicates()
    return H


@dataclasses.dataclass(frozen=True)
class LeadingEigenpair:
    """The leading eigenpair of the spectral method's matrix (:func:`leading_eigenpair`).

    Attributes
    ----------
    eigenvalue : float
        Largest eigenvalue of ``D^-1/2 H D^-1/2`` (normalised) or ``H``.
    vector : (N,) complex128
        Its eigenvector in the original basis (gauge undone), unit norm.
    ritz_values : (k,) float64
        The ``k`` largest Ritz values (``k = spectral_block_size``; the ``min(N, 4)``
        largest eigenvalues for the dense solver), descending: ``eigenvalue - ritz_values[1]``
        is the gap that sets the eigenvector's conditioning.
    solver : str
        ``"dense"``, ``"lobpcg"`` or ``"scipy-lobpcg"``.
    gauge : str
        ``"none"`` or ``"minimal-cycles"`` (the basis LOBPCG worked in).
    iterations : int
        LOBPCG iterations (0 for the dense solver).
    rel_residual : float
        ``||M z - lambda z|| / (|lambda| ||z||)``, recomputed from ``z`` after the solve.
    converged : bool
        ``rel_residual <= spectral_tol`` (always True for the dense solver).
    ipr_n : float
        Localisation: ``N sum |z_v|^4 / (sum |z_v|^2)^2`` (1 for a vector spread evenly,
        ``N`` for one camera; the noise-free normalised eigenvector ``D^1/2 1`` gives
        ``N sum d^2 / (sum d)^2``, close to 1).
    """

    eigenvalue: float
    vector: np.ndarray
    ritz_values: np.ndarray
    solver: str
    gauge: str
    iterations: int
    rel_residual: float
    converged: bool
    ipr_n: float


def _hm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^* b`` by one BLAS ``zgemm`` (no conjugated copy of the long ``a``)."""
    from scipy.linalg.blas import zgemm

    return zgemm(1.0, a, b, trans_a=2)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a b`` for a long column-major ``a`` and a small ``b`` (column-major result)."""
    from scipy.linalg.blas import zgemm

    return zgemm(1.0, a, np.asfortranarray(b, dtype=np.complex128))


def _cols(*blocks: np.ndarray) -> np.ndarray:
    """Column-major ``hstack`` of ``(n, j)`` blocks."""
    out = np.empty((blocks[0].shape[0], sum(b.shape[1] for b in blocks)), np.complex128, "F")
    j = 0
    for b in blocks:
        out[:, j : j + b.shape[1]] = b
        j += b.shape[1]
    return out


def _svqb(S: np.ndarray, HS: np.ndarray, drop: float) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormalise the columns of ``S`` (and apply the same map to ``HS = A S``).

    SVQB (Stathopoulos and Wu, SIAM J. Sci. Comput. 23(6), 2002): columns scaled to unit
    norm, then ``S V diag(w)^-1/2`` from the eigen-decomposition ``V diag(w) V^*`` of the
    Gram matrix; directions with ``w < drop max(w)`` (nearly dependent columns) are dropped.
    """
    G = _hm(S, S)
    d = np.sqrt(np.maximum(np.real(np.diag(G)), 0.0))
    d[d == 0] = 1.0
    G = G / np.outer(d, d)
    w, V = np.linalg.eigh((G + G.conj().T) / 2)
    keep = w > drop * w[-1]
    T = (V[:, keep] / np.sqrt(w[keep])) / d[:, None]
    return _mm(S, T), _mm(HS, T)


@numba.njit(cache=True)
def _k1_residual(x, hx):  # pragma: no cover - compiled
    """Rayleigh quotient ``theta = Re(x^* hx) / (x^* x)``, ``r = hx - theta x``, ``||r||``."""
    xx = 0.0
    xhx = 0.0
    for i in range(x.size):
        xx += x[i].real * x[i].real + x[i].imag * x[i].imag
        xhx += (x[i].conjugate() * hx[i]).real
    theta = xhx / xx
    r = np.empty_like(x)
    rr = 0.0
    for i in range(x.size):
        r[i] = hx[i] - theta * x[i]
        rr += r[i].real * r[i].real + r[i].imag * r[i].imag
    return theta, r, np.sqrt(rr), np.sqrt(xx)


@numba.njit(cache=True)
def _k1_gram(x, w, p, hx, hw, hp, m):  # pragma: no cover - compiled
    """The ``m x m`` Gram matrices ``S^* S`` and ``S^* A S`` of ``S = [x, w, p][:m]``."""
    gb = np.zeros((3, 3), np.complex128)
    ga = np.zeros((3, 3), np.complex128)
    for i in range(x.size):
        v0, v1, v2 = x[i], w[i], p[i]
        a0, a1, a2 = hx[i], hw[i], hp[i]
        c0, c1, c2 = v0.conjugate(), v1.conjugate(), v2.conjugate()
        gb[0, 0] += c0 * v0
        gb[0, 1] += c0 * v1
        gb[1, 1] += c1 * v1
        ga[0, 0] += c0 * a0
        ga[0, 1] += c0 * a1
        ga[1, 1] += c1 * a1
        if m == 3:
            gb[0, 2] += c0 * v2
            gb[1, 2] += c1 * v2
            gb[2, 2] += c2 * v2
            ga[0, 2] += c0 * a2
            ga[1, 2] += c1 * a2
            ga[2, 2] += c2 * a2
    for a in range(3):
        for b in range(a):
            gb[a, b] = gb[b, a].conjugate()
            ga[a, b] = ga[b, a].conjugate()
    return gb[:m, :m], ga[:m, :m]


@numba.njit(cache=True)
def _k1_orth_w(x, w):  # pragma: no cover - compiled
    """In place: ``w <- w - x (x^* w) / (x^* x)``."""
    xx = 0.0
    xw = 0.0j
    for i in range(x.size):
        xx += x[i].real * x[i].real + x[i].imag * x[i].imag
        xw += x[i].conjugate() * w[i]
    c = xw / xx
    for i in range(x.size):
        w[i] -= c * x[i]


@numba.njit(cache=True)
def _k1_orth_p(x, w, p, hx, hw, hp):  # pragma: no cover - compiled
    """In place: ``p`` minus its parts along ``x`` and ``w`` (``hp`` by the same map);
    returns ``||p||`` before and after (``x`` and ``w`` nearly orthogonal)."""
    xx = 0.0
    ww = 0.0
    pp = 0.0
    xp = 0.0j
    wp = 0.0j
    for i in range(x.size):
        xx += x[i].real * x[i].real + x[i].imag * x[i].imag
        ww += w[i].real * w[i].real + w[i].imag * w[i].imag
        pp += p[i].real * p[i].real + p[i].imag * p[i].imag
        xp += x[i].conjugate() * p[i]
        wp += w[i].conjugate() * p[i]
    a = xp / xx
    b = wp / ww
    pp2 = 0.0
    for i in range(x.size):
        p[i] -= a * x[i] + b * w[i]
        hp[i] -= a * hx[i] + b * hw[i]
        pp2 += p[i].real * p[i].real + p[i].imag * p[i].imag
    return np.sqrt(pp), np.sqrt(pp2)


@numba.njit(cache=True)
def _k1_update(x, w, p, hx, hw, hp, c0, c1, c2):  # pragma: no cover - compiled
    """In place: ``p <- c1 w + c2 p``, ``x <- c0 x + p`` (and the same for the products)."""
    for i in range(x.size):
        pi = c1 * w[i] + c2 * p[i]
        hpi = c1 * hw[i] + c2 * hp[i]
        p[i] = pi
        hp[i] = hpi
        x[i] = c0 * x[i] + pi
        hx[i] = c0 * hx[i] + hpi


def _lobpcg_single(
    A: sp.csr_matrix, x: np.ndarray, precondition, tol: float, max_iterations: int
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """:func:`_lobpcg_largest` for one vector, in Knyazev's original form: Rayleigh-Ritz
    on ``[x, w, p]`` through their ``3 x 3`` Gram matrices (normalised and with nearly
    dependent directions dropped, as :func:`_svqb`), the long vectors touched by fused
    compiled loops (two passes per step besides the matrix and preconditioner products;
    the block form's dense products cost 0.3 s per step on 10^6 cameras here).
    """
    x = np.array(x[:, 0], dtype=np.complex128)  # a copy: updated in place below
    x /= np.linalg.norm(x)
    hx = np.ascontiguousarray(A @ x, dtype=np.complex128)
    p = np.zeros_like(x)
    hp = np.zeros_like(x)
    have_p = False
    it = 0
    since_fresh = 0
    while True:
        theta, r, rn, xn = _k1_residual(x, hx)
        rel = rn / (abs(theta) * xn)
        if rel <= tol or it >= max_iterations or since_fresh >= 50:
            # Fresh product (the updated one drifts by rounding); the test is on this one.
            scale = 1.0 / np.linalg.norm(x)
            x *= scale
            hx = np.ascontiguousarray(A @ x, dtype=np.complex128)
            theta, r, rn, xn = _k1_residual(x, hx)
            rel = rn / (abs(theta) * xn)
            since_fresh = 0
            have_p = False  # restart: hp has drifted like hx
            if rel <= tol or it >= max_iterations:
                break
        it += 1
        since_fresh += 1
        w = np.ascontiguousarray(precondition(r.reshape(-1, 1))[:, 0])
        # Explicit orthogonalisation keeps the 3 x 3 problem well conditioned near
        # convergence (without it the residual stalled near 1e-12 on the 10^6 grid).
        _k1_orth_w(x, w)
        hw = np.ascontiguousarray(A @ w, dtype=np.complex128)
        if have_p:
            before, after = _k1_orth_p(x, w, p, hx, hw, hp)
            # A direction that was almost all along x and w: its product is rounding noise.
            have_p = after > 1e-6 * before
        m = 3 if have_p else 2
        gb, ga = _k1_gram(x, w, p, hx, hw, hp, m)
        d = np.sqrt(np.maximum(np.real(np.diag(gb)), 0.0))
        d[d == 0] = 1.0
        gbn = gb / np.outer(d, d)
        gan = ga / np.outer(d, d)
        wv, V = np.linalg.eigh((gbn + gbn.conj().T) / 2)
        keep = wv > 1e-12 * wv[-1]
        T = V[:, keep] / np.sqrt(wv[keep])
        small = T.conj().T @ gan @ T
        _, Y = np.linalg.eigh((small + small.conj().T) / 2)
        c = (T @ Y[:, -1]) / d
        c = c / np.sqrt(max(np.real(c.conj() @ gb @ c), 1e-300))
        c2 = c[2] if m == 3 else 0.0
        _k1_update(x, w, p, hx, hw, hp, c[0], c[1], c2)
        have_p = True
    x /= np.linalg.norm(x)
    return np.array([theta]), x.reshape(-1, 1), it, float(rel)


def _lobpcg_largest(
    A: sp.csr_matrix,
    X: np.ndarray,
    precondition,
    tol: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """LOBPCG (Knyazev, SIAM J. Sci. Comput. 23(2), 2001) for the ``k`` largest eigenpairs
    of the Hermitian ``A``, in the orthonormal-basis form of Hetmaniuk and Lehoucq
    (J. Comput. Phys. 218, 2006): each step does Rayleigh-Ritz on ``[X, Q]``, ``Q`` the
    preconditioned residuals ``T R`` and the previous step's directions ``P``, normalised,
    orthogonalised against ``X`` twice and orthonormalised by :func:`_svqb`; the new ``P``
    is the ``Q`` part of the new ``X`` (no cancellation). Stops when
    ``||A x_1 - lambda_1 x_1|| / |lambda_1| <= tol`` for the leading column, confirmed on
    products ``A X`` recomputed from ``X``.

    Deviation from :func:`scipy.sparse.linalg.lobpcg`: that stops on the absolute residual
    of every column; here the leading column's relative residual decides (the other columns
    only speed it up). Used for ``spectral_block_size > 1``; one vector goes through
    :func:`_lobpcg_single` (per step on 10^6 cameras besides the matrix and preconditioner
    products: scipy 0.24 s, this block form 0.3 s, the single form 0.04 s, measured).

    Returns
    -------
    ritz_values : (k,) float64, descending
    X : (n, k) complex128, orthonormal columns
    iterations : int
    rel_residual : float
        Of the leading column, from a fresh ``A x``.
    """
    k = X.shape[1]
    X = np.asfortranarray(X, dtype=np.complex128)
    X, HX = _svqb(X, _cols(A @ X), 1e-12)
    if X.shape[1] < k:
        raise DegenerateInputError("spectral: LOBPCG start vectors are linearly dependent")
    theta, C = np.linalg.eigh(_hm(X, HX))
    C = C[:, ::-1]
    X, HX, theta = _mm(X, C), _mm(HX, C), theta[::-1]
    P = HP = None
    it = 0
    since_fresh = 0
    while True:
        R = HX - X * theta
        rel = float(np.linalg.norm(R[:, 0]) / abs(theta[0]))
        if rel <= tol or it >= max_iterations or since_fresh >= 50:
            # Fresh products (the updated ones drift by rounding); the test is on these.
            HX = _cols(A @ X)
            theta = np.real(np.einsum("ij,ij->j", X.conj(), HX))
            R = HX - X * theta
            rel = float(np.linalg.norm(R[:, 0]) / abs(theta[0]))
            since_fresh = 0
            if rel <= tol or it >= max_iterations:
                break
        it += 1
        since_fresh += 1
        Q = precondition(R) if P is None else _cols(precondition(R), P)
        nq = np.linalg.norm(Q, axis=0)
        nq[nq == 0] = 1.0
        Q /= nq
        C = _hm(X, Q)
        Q -= _mm(X, C)
        # H Q: fresh for the residual part, carried along for P (by the same maps as Q).
        if P is None:
            HQ = _cols(A @ Q)
        else:
            HQ = _cols(A @ Q[:, :k], HP / nq[k:] - _mm(HX, C[:, k:]))
        Q, HQ = _svqb(Q, HQ, 1e-12)
        C = _hm(X, Q)
        Q -= _mm(X, C)
        HQ -= _mm(HX, C)
        S, HS = _cols(X, Q), _cols(HX, HQ)
        G = _hm(S, HS)
        vals, V = np.linalg.eigh((G + G.conj().T) / 2)
        V = V[:, ::-1][:, :k]
        P, HP = _mm(Q, V[k:]), _mm(HQ, V[k:])
        X, HX = _mm(X, V[:k]) + P, _mm(HX, V[:k]) + HP
        theta = vals[::-1][:k]
    return theta, X, it, rel


def _scipy_lobpcg(
    A: sp.csr_matrix, X: np.ndarray, precondition, tol: float, max_iterations: int
) -> tuple[np.ndarray, np.ndarray, int, float]:
    """:func:`scipy.sparse.linalg.lobpcg` with the signature of :func:`_lobpcg_largest`.

    scipy stops on the absolute residual norm of every column; the normalised matrix has
    ``lambda`` near 1, so ``tol`` means nearly the same there (the relative residual is
    recomputed by the caller either way).
    """
    from scipy.sparse.linalg import LinearOperator, lobpcg

    n = A.shape[0]
    M = LinearOperator(
        (n, n),
        matvec=lambda r: precondition(np.asarray(r).reshape(-1, 1))[:, 0],
        matmat=precondition,
        dtype=np.complex128,
    )
    vals, vecs, history = lobpcg(
        A,
        np.asarray(X, np.complex128),
        M=M,
        tol=tol,
        maxiter=max_iterations,
        largest=True,
        retResidualNormsHistory=True,
    )
    order = np.argsort(-np.real(vals))
    vecs = vecs[:, order]
    rel = float(np.linalg.norm(A @ vecs[:, 0] - np.real(vals[order[0]]) * vecs[:, 0]))
    return np.real(vals[order]), vecs, len(history) - 1, rel


def leading_eigenpair(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> LeadingEigenpair:
    """The leading eigenpair that :func:`estimate_spectral` takes its phases from.

    Matrix: ``D^-1/2 H D^-1/2`` (``config.spectral_normalized``, default) or ``H``
    (:func:`hermitian_measurement_matrix`). Solver: ``config.spectral_solver``; ``"auto"`` is
    dense ``eigh`` up to ``spectral_dense_max_cameras``, else LOBPCG (:func:`_lobpcg_single`,
    or :func:`_lobpcg_largest` on ``spectral_block_size > 1`` vectors) to the relative
    eigen-residual ``spectral_tol``.

    LOBPCG's preconditioner approximates ``(sigma I - M)^-1`` with ``sigma = (1 +
    spectral_amg_shift) lambda_bound`` (``lambda_bound`` = 1 normalised, the largest degree
    otherwise; ``sigma I - M`` is then Hermitian positive definite) by one V-cycle of pyamg
    smoothed aggregation (energy-minimising prolongation, Gauss-Seidel forward before and
    backward after, so the cycle is symmetric), built on the complex matrix itself with
    near-null candidate ``D^1/2 1`` relaxed by ``spectral_amg_candidate_sweeps`` symmetric
    Gauss-Seidel sweeps on ``sigma I - M`` (which gives it the local phases of ``M``). Start: ``D^1/2 1`` (ones unnormalised; the noise-free
    eigenvector up to the unknown phases), further block columns random
    (``spectral_seed``).

    ``config.spectral_gauge = "minimal-cycles"`` instead works with ``E^* M E``,
    ``E = diag(exp(i g))``, ``g`` the Minimal cycles-algorithm's estimate: a diagonal unitary
    similarity, so the same eigenvalues and the eigenvectors ``E^* z`` (the same estimator;
    the vector is mapped back). Its phases are then noise-sized, the start ``D^1/2 1`` *is*
    the Minimal cycles estimate, and the preconditioner is built on the real ``|E^* M E|``
    (applied to real and imaginary parts). On the 10^6 grid it took 86 iterations against
    139, and the same CPU time (39 s each, its Minimal cycles run included); it is not the
    default because it makes the spectral method run the other estimator first.

    Numerical note, measured (``benchmarks/results/README.md``, spectral section): with
    uniform noise on ``[-pi/8, pi/8]`` the leading eigenvector of a large grid localises
    (``ipr_n`` about 3 at 50^2, 10 at 100^2, 50 at 200^2, 30-330 at 300^2, 657 at
    1000^2; at pi/32 it stays near 1). Most of its entries are then tiny (on the 1000^2
    grid 83 % of the cameras have ``|z_v| sqrt(N) < 1e-6``), and their phases are fixed by
    the last digits of the solve, not by the data: two solves converged to 1e-13 (both
    gauges) agree on the eigenvalue to 1e-12 and on ``|<z, z'>|`` to 1e-13, but their
    phases differ by a median 1.1 rad at the 70 % of cameras with ``|z_v| sqrt(N) < 1e-9``
    and their W are 3.4 and 5.1. Already at 300^2, LOBPCG at residual 1e-10 and an ARPACK
    shift-invert reference agree on the eigenvalue and on ``|<z_ref, z>|`` to 1e-14, yet
    their W are 0.96 and 0.20.

    Returns
    -------
    LeadingEigenpair
    """
    config = SO2Config(method="spectral") if config is None else config
    with blas_limit(config):  # also when called directly, not through estimate_yaws
        return _leading_eigenpair(graph, config, adj)


def _leading_eigenpair(
    graph: MeasurementGraph, config: SO2Config, adj: Adjacency | None
) -> LeadingEigenpair:
    n = graph.num_cameras
    kind = config.spectral_solver
    if kind == "auto":
        kind = "dense" if n <= config.spectral_dense_max_cameras else "lobpcg"
    if kind not in ("dense", "lobpcg", "scipy-lobpcg"):
        raise ConfigError(
            f"so2.spectral_solver: {config.spectral_solver!r} is not one of "
            "'auto', 'dense', 'lobpcg', 'scipy-lobpcg'"
        )
    if config.spectral_gauge not in ("none", "minimal-cycles"):
        raise ConfigError(
            f"so2.spectral_gauge: {config.spectral_gauge!r} is not one of 'none', 'minimal-cycles'"
        )
    k = int(config.spectral_block_size)  # ranges: checked when the config is built
    if kind != "dense" and n < 4 * k:
        kind = "dense"  # LOBPCG's 3k-column basis needs more cameras than that
    w = np.asarray(graph.weight, dtype=np.float64)
    deg = np.bincount(graph.source, weights=w, minlength=n) + np.bincount(
        graph.target, weights=w, minlength=n
    )
    scale = 1.0 / np.sqrt(deg) if config.spectral_normalized else np.ones(n)
    gauge = None
    gauge_kind = "none"
    if kind != "dense" and config.spectral_gauge == "minimal-cycles":
        first, _ = two_step(
            graph, dataclasses.replace(config, method="minimal-cycles", yaw_std="none"), adj
        )
        gauge = first.yaw_rad
        gauge_kind = "minimal-cycles"
    H = hermitian_measurement_matrix(graph, gauge)
    Dm = sp.diags(scale)
    H = (Dm @ H @ Dm).tocsr()
    iters = 0
    if kind == "dense":
        import scipy.linalg as sla

        # The top min(N, 4) eigenpairs only (LAPACK's MRRR, ~3x faster than all of them).
        vals, vecs = sla.eigh(H.toarray(), subset_by_index=[max(0, n - 4), n - 1], driver="evr")
        lam, z = float(vals[-1]), vecs[:, -1]
        ritz = vals[::-1].copy()
    else:
        import pyamg

        lam_bound = 1.0 if config.spectral_normalized else float(deg.max())
        sigma = (1.0 + config.spectral_amg_shift) * lam_bound
        x0 = 1.0 / scale
        sweeps = {"sweep": "symmetric", "iterations": int(config.spectral_amg_candidate_sweeps)}
        smoothers = {
            "smooth": "energy",
            "presmoother": ("gauss_seidel", {"sweep": "forward"}),
            "postsmoother": ("gauss_seidel", {"sweep": "backward"}),
            "improve_candidates": (("block_gauss_seidel", sweeps), None),
        }
        if gauge is None:
            P = (sp.identity(n, format="csr") * sigma - H).tocsr()
            ml = pyamg.smoothed_aggregation_solver(
                P, B=x0.astype(np.complex128).reshape(-1, 1), symmetry="hermitian", **smoothers
            )
            pc = ml.aspreconditioner(cycle="V")

            def precondition(R):
                out = np.empty(R.shape, np.complex128, "F")
                for j in range(R.shape[1]):
                    out[:, j] = pc @ R[:, j]
                return out

        else:
            P = (sp.identity(n, format="csr") * sigma - abs(H)).tocsr()
            ml = pyamg.smoothed_aggregation_solver(
                P, B=x0.reshape(-1, 1), symmetry="hermitian", **smoothers
            )
            pc = ml.aspreconditioner(cycle="V")

            def precondition(R):
                out = np.empty(R.shape, np.complex128, "F")
                for j in range(R.shape[1]):
                    out[:, j] = pc @ np.ascontiguousarray(R[:, j].real)
                    out[:, j] += 1j * (pc @ np.ascontiguousarray(R[:, j].imag))
                return out

        X = np.empty((n, k), dtype=np.complex128, order="F")
        X[:, 0] = x0
        if k > 1:
            rs = np.random.default_rng(config.spectral_seed)
            X[:, 1:] = rs.standard_normal((n, k - 1)) + 1j * rs.standard_normal((n, k - 1))
        solve = _lobpcg_single if k == 1 else _lobpcg_largest
        if kind == "scipy-lobpcg":
            solve = _scipy_lobpcg
        ritz, V, iters, _ = solve(
            H, X, precondition, config.spectral_tol, config.spectral_max_iterations
        )
        lam, z = float(ritz[0]), V[:, 0]
    z = z / np.linalg.norm(z)
    rel = float(np.linalg.norm(H @ z - lam * z) / abs(lam)) if lam else 0.0
    converged = kind == "dense" or rel <= config.spectral_tol
    if not converged:
        logger.warning(
            "spectral: LOBPCG stopped after %d iterations at relative eigen-residual %.3g "
            "(so2.spectral_tol %.3g)",
            iters,
            rel,
            config.spectral_tol,
        )
    if gauge is not None:
        z = np.exp(1j * gauge) * z
    a2 = np.abs(z) ** 2
    ipr_n = float(n * np.sum(a2**2) / np.sum(a2) ** 2)
    logger.info(
        "spectral (%s, gauge %s): lambda %.10g, %d iterations, relative residual %.2g, "
        "N * IPR %.3g, %d of %d cameras with |z_v| < 1e-12 / sqrt(N)",
        kind,
        gauge_kind,
        lam,
        iters,
        rel,
        ipr_n,
        int(np.sum(np.abs(z) * np.sqrt(n) < 1e-12)),
        n,
    )
    return LeadingEigenpair(
        eigenvalue=lam,
        vector=z,
        ritz_values=np.asarray(ritz, dtype=np.float64),
        solver=kind,
        gauge=gauge_kind,
        iterations=int(iters),
        rel_residual=rel,
        converged=bool(converged),
        ipr_n=ipr_n,
    )


def estimate_spectral(
    graph: MeasurementGraph, config: SO2Config | None = None, *, adj: Adjacency | None = None
) -> tuple[YawEstimate, SO2Info]:
    """Singer's spectral synchronisation: ``theta_v = arg z_v - arg z_anchor`` for the leading
    eigenvector ``z`` of the weighted Hermitian matrix ``H`` (:func:`hermitian_measurement_matrix`),
    degree-normalised by default; ``z`` from :func:`leading_eigenpair` (solvers, gauge,
    and why its phases are not all determined on large noisy graphs).

    Deviation: with ``config.spectral_normalized`` (default) the eigenvector is that of
    ``D^-1/2 H D^-1/2`` (``D`` = weighted degrees), whose noise-free leading eigenvector is
    ``D^1/2 exp(i theta)``, spread over every camera. Singer's ``H`` as is (set it False)
    has the Perron vector of the weighted adjacency in its modulus, which on irregular graphs
    localises on dense clusters: at weakly attached cameras its entries are so small that
    LOBPCG leaves their phases at rounding noise (a noise-free random geometric graph of 300
    cameras gave errors of 8e-4 rad; LAPACK's MRRR, the dense path, resolves such tails to
    full relative accuracy). On regular graphs the two coincide. Test:
    ``tests/pipeline/test_baselines.py::test_spectral_normalisation_matters``.

    Returns
    -------
    estimate : YawEstimate
    info : SO2Info
        ``k_hat`` is None; the estimate's ``k`` is the region of the output (module notes);
        ``solver`` is ``"spectral-dense"`` or ``"spectral-lobpcg"`` (``"...(gauge=minimal-cycles)"``
        with that gauge), ``iterations`` are LOBPCG's, ``solver_residual`` the relative
        eigen-residual ``||M z - lambda z|| / (|lambda| ||z||)``.

    Examples
    --------
    >>> from pipeline.geometry.angles import wrap
    >>> theta = np.array([0.0, 3.0, -3.0])
    >>> s, t = np.array([0, 1, 2]), np.array([1, 2, 0])
    >>> g = MeasurementGraph(tuple("abc"), s, t, wrap(theta[s] - theta[t]), np.ones(3))
    >>> est, info = estimate_spectral(g, SO2Config(method="spectral"))
    >>> np.round(est.yaw_rad, 12).tolist()
    [0.0, 3.0, -3.0]
    """
    config = SO2Config(method="spectral") if config is None else config
    check_graph(graph)
    t0 = time.perf_counter()
    n = graph.num_cameras
    adj = adjacency(graph) if adj is None else adj
    tree = bfs_tree(graph, adj)
    t_tree = time.perf_counter()
    eig = leading_eigenpair(graph, config, adj=adj)
    z = eig.vector
    t_eig = time.perf_counter()
    theta = wrap(np.angle(z) - np.angle(z[graph.anchor]))
    k_hat = region_k(graph, theta)
    solver = LaplacianSolver(graph, config)
    std, _ = yaw_std_rad(graph, config, solver)
    t_std = time.perf_counter()
    est, vf = finish_estimate(graph, theta, k_hat, "spectral", std)
    t_end = time.perf_counter()
    name = f"spectral-{eig.solver}"
    if eig.gauge != "none":
        name += f"(gauge={eig.gauge})"
    info = SO2Info(
        method="spectral",
        tree=tree.kind,
        cycles=None,
        k_hat=None,
        tree_edge_mask=tree.edge_mask,
        num_cycles=graph.num_edges - n + 1,
        max_cycle_length=None,
        solver=name,
        iterations=eig.iterations,
        converged=eig.converged,
        solver_residual=eig.rel_residual,
        variance_factor=vf,
        timing_s={
            "tree": t_tree - t0,
            "cycles": 0.0,
            "k": 0.0,
            "step_c": t_eig - t_tree,
            "yaw_std": t_std - t_eig,
            "total": t_end - t0,
        },
    )
    return est, info
