"""Tests of pipeline/refine/schur.py: the reduced camera system, sparse and dense."""

import numpy as np

from pipeline.refine.schur import ReducedCameraSystem


def _system(seed, n_cam=7, n_pt=60, bc=4, bp=3):
    """Random observations (each point in 2-5 cameras), blocks and the dense truth."""
    rng = np.random.default_rng(seed)
    ci, pj = [], []
    for j in range(n_pt):
        cams = rng.choice(n_cam, rng.integers(2, 6), replace=False)
        ci += cams.tolist()
        pj += [j] * len(cams)
    ci, pj = np.array(ci), np.array(pj)
    perm = rng.permutation(len(ci))  # observations in no particular order
    ci, pj = ci[perm], pj[perm]
    U = rng.standard_normal((n_cam, bc, bc))
    H = rng.standard_normal((len(ci), bc, bp))
    # B = W V^-1 with V symmetric per point, as the Gauss-Newton step forms it.
    V = rng.standard_normal((n_pt, bp, bp))
    V = np.einsum("mij,mkj->mik", V, V) + np.eye(bp)
    B = np.einsum("nij,njk->nik", H, np.linalg.inv(V)[pj])
    return ci, pj, n_cam, n_pt, bc, bp, U, B, H, _expected(U, B, H, ci, pj)


def _expected(U, B, H, ci, pj):
    """``U - B W^T`` block by block, by the definition."""
    n_cam, bc = U.shape[:2]
    S = np.zeros((n_cam * bc, n_cam * bc))
    for i in range(n_cam):
        S[i * bc:(i + 1) * bc, i * bc:(i + 1) * bc] += U[i]
    for o1 in range(len(ci)):
        for o2 in np.flatnonzero(pj == pj[o1]):
            a, b = ci[o1], ci[o2]
            S[a * bc:(a + 1) * bc, b * bc:(b + 1) * bc] -= B[o1] @ H[o2].T
    return S


def test_dense_and_sparse_reduced_systems_are_the_same_matrix():
    ci, pj, n_cam, n_pt, bc, bp, U, B, H, S = _system(1)
    dense = ReducedCameraSystem(ci, pj, n_cam, n_pt, bc, bp)
    sparse = ReducedCameraSystem(ci, pj, n_cam, n_pt, bc, bp, dense_max=n_cam * bc - 1)
    too_many_pairs = ReducedCameraSystem(ci, pj, n_cam, n_pt, bc, bp, max_pairs=len(ci))
    Sd = dense.matrix_from_products(U, B, H)
    Ss = sparse.matrix_from_products(U, B, H)
    Sp = too_many_pairs.matrix_from_products(U, B, H)
    assert isinstance(Sd, np.ndarray) and not isinstance(Ss, np.ndarray)
    assert not isinstance(Sp, np.ndarray)
    assert np.allclose(Sd, S, atol=1e-12) and np.allclose(Ss.toarray(), S, atol=1e-12)
    assert np.allclose(Sp.toarray(), S, atol=1e-12)
    # A second build with other blocks reuses the camera pairs of the first.
    U2, B2, H2 = 2.0 * U, 3.0 * B, -H
    assert np.allclose(dense.matrix_from_products(U2, B2, H2), _expected(U2, B2, H2, ci, pj))


def test_dense_build_of_a_camera_without_shared_points():
    # Camera 2 sees only a point of its own: its block is U alone, its row zero elsewhere.
    ci, pj = np.array([0, 1, 2, 0, 1]), np.array([0, 0, 1, 2, 2])
    rng = np.random.default_rng(4)
    U = rng.standard_normal((3, 2, 2))
    H = rng.standard_normal((5, 2, 1))
    B = H * 0.5
    S = ReducedCameraSystem(ci, pj, 3, 3, 2, 1).matrix_from_products(U, B, H)
    assert np.allclose(S, _expected(U, B, H, ci, pj), atol=1e-14)
    assert np.allclose(S[4:, :4], 0.0)


def test_solve_and_inverse_block_agree_dense_and_sparse():
    ci, pj, n_cam, n_pt, bc, bp, U, B, H, _ = _system(2)
    # A symmetric positive definite system: B = H V^-1 with V positive definite per point.
    rng = np.random.default_rng(3)
    V = np.stack([np.eye(bp) * 5.0 + 0.1 * rng.standard_normal((bp, bp)) for _ in range(n_pt)])
    V = 0.5 * (V + np.swapaxes(V, 1, 2))
    B = np.einsum("nij,njk->nik", H, np.linalg.inv(V)[pj])
    U = np.stack([np.eye(bc) * 40.0] * n_cam) + sum(
        np.einsum("ij,kj->ik", H[o], H[o]) * (ci[o] == np.arange(n_cam))[:, None, None]
        for o in range(len(ci))
    )  # fmt: skip
    free = np.ones(n_cam * bc, bool)
    free[:bc] = False  # the gauge camera
    rhs = rng.standard_normal(n_cam * bc)
    out = []
    for dm in (2000, n_cam * bc - 1):
        rcs = ReducedCameraSystem(ci, pj, n_cam, n_pt, bc, bp, dense_max=dm)
        S = rcs.matrix_from_products(U, B, H)
        which = np.flatnonzero(free)[::bc]
        out.append((rcs.solve(S, rhs, free), rcs.inverse_block(S, free, which)))
    assert np.allclose(out[0][0], out[1][0]) and np.allclose(out[0][1], out[1][1])
