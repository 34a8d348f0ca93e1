"""solve_spd: block-Jacobi preconditioned CG with an LU fallback."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from tissuecarto.geometry import cotangent_laplacian
from tissuecarto.linsolve import solve_spd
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
