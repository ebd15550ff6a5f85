"""What the SO(2) estimators return: the yaw estimate, its diagnostics, the per-component network estimate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "NetworkEstimate",
    "SO2Info",
    "YawEstimate",
]


# --- SO(2) estimates (produced by so2 / baselines) ------------------------------------


@dataclass(frozen=True)
class YawEstimate:
    """Yaws of one connected component, anchored (paper eq. 18 / Algorithms 1-2).

    Attributes
    ----------
    yaw_rad : (N,) float64
        ``theta_hat_v`` in ``[-pi, pi)``, rotation about world +z (CONVENTIONS.md), with
        ``yaw_rad[anchor] == 0``.
    yaw_std_rad : (N,) float64 or None
        Standard deviation of each yaw from the weighted least squares of step C, taking the
        weights as inverse variances (rad^-2): ``sqrt(diag(L_w^-1))`` of the anchored
        weighted Laplacian, 0 at the anchor; None when not computed (``SO2Config.yaw_std``).
    k : (M,) int64
        Integer lift consistent with ``yaw_rad``:
        ``yaw_s - yaw_t - eta_e - 2 pi k_e = residual_rad_e`` exactly (it equals the
        algorithm's ``K_hat - A h`` for the ``h`` that wraps the output, eq. 18).
    residual_rad : (M,) float64
        ``theta_hat_s - theta_hat_t - eta_e - 2 pi k_e`` (rad), the fitted noise with its
        sign flipped (``-eps_e`` for a perfect fit, eq. 11).
    anchor : int
        Node index of the anchor.
    method : str
        ``"minimal-cycles"``, ``"tree"``, ``"fl"`` or ``"spectral"``.
    """

    yaw_rad: np.ndarray
    yaw_std_rad: np.ndarray | None
    k: np.ndarray
    residual_rad: np.ndarray
    anchor: int
    method: str


@dataclass(frozen=True)
class SO2Info:
    """How one SO(2) estimate was obtained (the ``info`` of ``(model, info)``).

    Attributes
    ----------
    method, tree : str
        Estimator and spanning-tree kind used.
    cycles : str or None
        Cycle basis used (``"minimal"``, ``"fundamental"``, or None if the method built none).
    k_hat : (M,) int64 or None
        The algorithm's ``K_hat`` (eq. 14-15; zero on tree edges) before the output wrap;
        None for the spectral method, which estimates no K.
    tree_edge_mask : (M,) bool
        Edges of the spanning tree.
    num_cycles : int
        ``M - N + 1``.
    max_cycle_length : int or None
        ``||R||_inf`` (Remark 5.1: K is recovered when ``eps_bar * max_cycle_length < pi``);
        None when no cycle matrix was built (the Tree-algorithm uses eq. 20 instead).
    solver : str
        Linear solver of step C (``"direct"``, ``"amg-cg"``), or the method's own solver.
    iterations : int
        Iterations of the iterative solver (CG, FL or LOBPCG); 0 for direct solves.
    converged : bool
        Whether the iterative part reached its tolerance.
    solver_residual : float
        Relative residual of step C (``||b - L x|| / ||b||``), or FL's ``max |wrap(R psi)|``
        (rad), or the eigen-residual of the spectral method.
    variance_factor : float or None
        ``sum_e w_e r_e^2 / (M - N + 1)``: a posteriori variance of unit weight (1 when the
        weights are exact inverse variances); None on a tree (no redundancy).
    timing_s : dict of str to float
        Wall time per stage: ``tree``, ``cycles``, ``k``, ``step_c``, ``yaw_std``, ``total``.
    """

    method: str
    tree: str
    cycles: str | None
    k_hat: np.ndarray | None
    tree_edge_mask: np.ndarray
    num_cycles: int
    max_cycle_length: int | None
    solver: str
    iterations: int
    converged: bool
    solver_residual: float
    variance_factor: float | None
    timing_s: dict


@dataclass(frozen=True)
class NetworkEstimate:
    """Yaws of a whole (possibly disconnected) network, one anchor per component.

    Attributes
    ----------
    yaw_rad : (N,) float64
        In ``[-pi, pi)`` relative to the anchor of the camera's component; NaN for
        ``not_connected`` cameras (no measurement touches them).
    yaw_std_rad : (N,) float64 or None
        As :attr:`YawEstimate.yaw_std_rad`; NaN for ``not_connected`` cameras.
    component : (N,) int32
        Connected component of each camera: 0 holds the graph's anchor, the others are
        numbered by their lowest camera index.
    status : tuple of str, length N
        ``"estimated"`` or ``"not_connected"`` (an isolated camera).
    component_anchor : (C,) int64
        Anchor (node index) of each component: the graph's anchor for its component, the
        lowest-index camera of every other component.
    k : (M,) int64
        Integer lift per edge, as :attr:`YawEstimate.k`.
    residual_rad : (M,) float64
        As :attr:`YawEstimate.residual_rad`.
    method : str
    infos : tuple of SO2Info
        One per component with at least two cameras, in component order.
    timing_s : dict of str to float
        Stage times summed over components, plus ``components`` (the split) and ``total``.
    """

    yaw_rad: np.ndarray
    yaw_std_rad: np.ndarray | None
    component: np.ndarray
    status: tuple
    component_anchor: np.ndarray
    k: np.ndarray
    residual_rad: np.ndarray
    method: str
    infos: tuple
    timing_s: dict

    def convergence_notes(self) -> list[str]:
        """One note per component whose iterative solver stopped at its iteration cap.

        Such a component's yaws are returned (an iterate, not a failure) but may be off;
        the note goes into result.json (issue 10: FL at its cap left only a log line).
        """
        return [
            f"component {c}: the {info.solver} solver of {info.method} stopped after "
            f"{info.iterations} iterations without converging (residual "
            f"{info.solver_residual:.3g}); its yaws may be off: raise the iteration cap "
            "(e.g. so2.fl_max_iterations) or use another method"
            for c, info in enumerate(self.infos)
            if info is not None and not info.converged
        ]

    @property
    def num_components(self) -> int:
        return int(self.component_anchor.shape[0])
