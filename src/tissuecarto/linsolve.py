"""Sparse symmetric positive definite solves for the per-vertex systems of the relaxation and
pattern-alignment steps.

Those systems couple ``block`` unknowns per vertex (3 coordinates, or 2 tangential ones) through
a mesh Laplacian, change at every outer iteration (the tangent planes move), and are solved
from a good start (the previous iterate). A direct factorization costs ~0.3 s for a
5000-vertex mesh each time; conjugate gradients preconditioned by the inverse of each vertex's
diagonal block, started from the previous solution, needs a few tens of sparse products.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator, cg

__all__ = ["solve_spd"]


def _block_jacobi(a: sp.csr_matrix, block: int) -> LinearOperator:
    """Preconditioner: the inverses of the (block x block) diagonal blocks of ``a``."""
    n = a.shape[0] // block
    base = block * np.arange(n)
    d = np.empty((n, block, block))
    for i in range(block):
        for j in range(block):
            d[:, i, j] = np.asarray(a[base + i, base + j]).ravel()
    # a block that is singular on its own (a vertex held only through its neighbours) is
    # regularized by its trace
    tr = np.trace(d, axis1=1, axis2=2) / block
    d += (1e-12 * np.maximum(tr, 1e-300))[:, None, None] * np.eye(block)
    inv = np.linalg.inv(d)
    return LinearOperator(a.shape, dtype=np.float64,
                          matvec=lambda r: np.einsum("nij,nj->ni", inv,
                                                     np.reshape(r, (n, block))).ravel())


def solve_spd(a: sp.spmatrix, b: np.ndarray, x0: np.ndarray | None = None, block: int = 1,
              rtol: float = 1e-8, maxiter: int = 2000) -> np.ndarray:
    """Solve ``a x = b`` for a sparse symmetric positive definite ``a``.

    Block-Jacobi preconditioned conjugate gradients from ``x0``; falls back to a sparse LU
    factorization when CG does not reach ``rtol`` within ``maxiter`` iterations.

    Parameters
    ----------
    a : (k, k) sparse matrix
        Symmetric positive definite, ``k = block * n`` with the ``block`` unknowns of each
        vertex consecutive.
    b : (k,) float64
    x0 : (k,) float64, optional
        Start (e.g. the previous outer iteration's solution); default zero.
    block : int
        Unknowns per vertex (size of the diagonal blocks of the preconditioner).
    rtol : float
        Relative residual ``|b - a x| / |b|`` to reach.
    maxiter : int

    Returns
    -------
    (k,) float64
    """
    a = sp.csr_matrix(a)
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape[0] % block:
        raise ValueError(f"solve_spd: size {a.shape[0]} is not a multiple of block {block}")
    if not np.any(b) and x0 is None:
        return np.zeros_like(b)
    x, info = cg(a, b, x0=None if x0 is None else np.asarray(x0, dtype=np.float64).ravel(),
                 rtol=rtol, atol=0.0, maxiter=maxiter, M=_block_jacobi(a, block))
    if info == 0 and np.all(np.isfinite(x)):
        return x
    from .parametrize import _spd_solver  # an ill-conditioned system: factorize

    return _spd_solver(a)(b)
