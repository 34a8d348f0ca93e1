"""linsolve: the direct factorization and the two conjugate-gradient solves with their fallback."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from tissuecarto.geometry import cotangent_laplacian
from tissuecarto.linsolve import factorize_spd, solve_spd, solve_spd_columns
from tissuecarto.synthetic import icosphere


def _system(block: int, seed: int = 0):
    mesh = icosphere(3)
    n = mesh.n_vertices
    lap = -cotangent_laplacian(mesh.vertices, mesh.faces)  # positive semi-definite
    rng = np.random.default_rng(seed)
    nrm = rng.normal(size=(n, block))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    blocks = 10.0 * nrm[:, :, None] * nrm[:, None, :] + 1e-3 * np.eye(block)
    a = sp.kron(lap, sp.identity(block)) + sp.block_diag(list(blocks))
    return sp.csr_matrix(a), rng.normal(size=block * n)


@pytest.mark.parametrize("block", [1, 2, 3])
def test_solve_spd_matches_a_direct_solve(block):
    a, b = _system(block)
    exact = spsolve(a.tocsc(), b)
    x = solve_spd(a, b, block=block, rtol=1e-10)
    assert np.abs(x - exact).max() <= 1e-7 * np.abs(exact).max()
    # from a start near the answer, the same
    x2 = solve_spd(a, b, x0=exact + 1e-3, block=block, rtol=1e-10)
    assert np.abs(x2 - exact).max() <= 1e-7 * np.abs(exact).max()


def test_solve_spd_falls_back_to_a_factorization():
    a, b = _system(3, seed=1)
    exact = spsolve(a.tocsc(), b)
    x = solve_spd(a, b, block=3, rtol=1e-14, maxiter=1)  # CG cannot get there in one step
    assert np.abs(x - exact).max() <= 1e-9 * np.abs(exact).max()


def test_solve_spd_checks_the_block_size():
    a, b = _system(3)
    with pytest.raises(ValueError, match="multiple of block 4"):
        solve_spd(a, b, block=4)


def test_factorize_spd_solves_many_right_hand_sides():
    a, _ = _system(1, seed=2)
    rng = np.random.default_rng(3)
    b = rng.normal(size=(a.shape[0], 3))
    solve = factorize_spd(a)
    x = solve(b)
    assert x.shape == b.shape
    for k in range(3):
        exact = spsolve(a.tocsc(), b[:, k])
        assert np.abs(x[:, k] - exact).max() <= 1e-9 * np.abs(exact).max()
    np.testing.assert_allclose(solve(b[:, 0]), x[:, 0], rtol=0, atol=1e-12 * np.abs(x).max())


def test_solve_spd_columns_reaches_its_goal_from_a_start():
    a, _ = _system(1, seed=4)
    rng = np.random.default_rng(5)
    exact = rng.normal(size=(a.shape[0], 3))
    b = a @ exact
    x0 = exact + 0.1 * rng.normal(size=exact.shape)
    r0 = np.linalg.norm(b - a @ x0, axis=0)
    x = solve_spd_columns(a, b, x0, rtol=1e-6, atol=0.0, maxiter=500)
    r = np.linalg.norm(b - a @ x, axis=0)
    assert np.all(r <= 1e-6 * r0) and np.all(r > 1e-10 * r0)  # iterated, not factorized
    # one iteration cannot get there: the factorization answers, exact to rounding
    y = solve_spd_columns(a, b, x0, rtol=1e-12, atol=0.0, maxiter=1)
    assert np.abs(y - exact).max() <= 1e-9 * np.abs(exact).max()
    # already converged at the start: the start is returned as it is
    assert solve_spd_columns(a, b, exact, rtol=1e-3, atol=1e-4) is not None
    np.testing.assert_array_equal(solve_spd_columns(a, b, exact, rtol=1e-3, atol=1e-4), exact)


def test_solve_spd_columns_checks_shapes():
    a, b = _system(1)
    with pytest.raises(ValueError, match="do not match"):
        solve_spd_columns(a, b, b)  # b must be (k, r)


@pytest.mark.parametrize("block", [1, 3])
def test_solve_spd_two_level_matches_a_direct_solve(block):
    from tissuecarto.linsolve import solve_spd_two_level
    from tissuecarto.stabilize import _control_points

    a, b = _system(block)
    exact = spsolve(a.tocsc(), b)
    x = np.asarray(icosphere(3).vertices, dtype=np.float64)
    pr, _ = _control_points(x, 0.5)
    coarse = sp.kron(pr, sp.identity(block), format="csr")
    assert coarse.shape[1] < a.shape[0] / 4
    sol = solve_spd_two_level(a, b, coarse, block=block, rtol=1e-10)
    assert np.abs(sol - exact).max() <= 1e-7 * np.abs(exact).max()
    with pytest.raises(ValueError, match="do not match"):
        solve_spd_two_level(a, b, coarse[:-1], block=block)
