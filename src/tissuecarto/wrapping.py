"""Shrink-wrapping: deform a mesh (with its UV map) onto another surface.

The building blocks, from crude to careful:

- :func:`shrinkwrap` moves every vertex to its closest point on the target surface.
- :func:`smooth_on_surface` smooths a mesh while keeping it on the target surface (tangential
  Laplacian steps followed by projection), which removes the creases and tangles left by a
  closest-point projection.
- :func:`fit_surface` is a non-rigid fit that also *covers* the target: every round it finds
  closest points both ways (source vertices -> target surface, target vertices -> current fit)
  and solves one sparse least-squares problem with a membrane (graph Laplacian) regularizer on
  the displacement, so the fit reaches into constrictions and folds of the target; it ends with
  a projection onto the target and on-surface smoothing.
- :func:`shrinkwrap_step` is the propagation step of method ``"shrinkwrap"`` in
  :func:`tissuecarto.propagation.propagate`: fit, subdivide edges that got stretched (the
  keyframe's UV coordinates unchanged, new ones interpolated), untangle, snap.

Every function returns a new mesh with the source's connectivity (``fit_surface``,
``shrinkwrap``, ``smooth_on_surface``) and UV map; inputs are never modified.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp

from .geometry import SurfaceLocator, uniform_laplacian
from .mesh import Mesh
from .smoothing import umbrella_operator

__all__ = [
    "FlippedNormalsWarning",
    "fit_surface",
    "flipped_faces",
    "shrinkwrap",
    "shrinkwrap_step",
    "smooth_on_surface",
]


class FlippedNormalsWarning(UserWarning):
    """A wrap turned some normals by more than 90 degrees (a sign of tangled triangles)."""


# ---------------------------------------------------------------------- helpers
def _locator(target: Mesh, locator: SurfaceLocator | None) -> SurfaceLocator:
    if locator is not None:
        return locator
    if target.n_faces == 0:
        raise ValueError(f"target mesh {target.name!r} has no faces")
    return SurfaceLocator(target.vertices, target.faces)


def _check_target(source: Mesh, target: Mesh) -> None:
    if not np.all(np.isfinite(source.vertices)):
        raise ValueError(f"source mesh {source.name!r} has NaN or infinite vertices")
    if not np.all(np.isfinite(target.vertices)):
        raise ValueError(f"target mesh {target.name!r} has NaN or infinite vertices")


def _spd_solve(a: sp.spmatrix, rhs: np.ndarray) -> np.ndarray:
    """Solve ``a x = rhs`` for a sparse symmetric positive definite ``a`` (n, n), rhs (n, k).

    Uses libigl's sparse Cholesky (Eigen, one factorization for all right-hand sides).
    """
    import igl

    a = sp.csc_matrix(a)
    n, k = rhs.shape
    x = np.asarray(igl.min_quad_with_fixed(
        a, np.ascontiguousarray(-rhs), np.zeros(0, np.int64), np.zeros((0, k)),
        sp.csc_matrix((0, n)), np.zeros((0, k)), True))
    if x.shape == (n, k) and np.all(np.isfinite(x)):
        return x
    import scipy.sparse.linalg as sla  # pragma: no cover - Cholesky failed, fall back to LU

    lu = sla.splu(a, permc_spec="MMD_AT_PLUS_A")
    return lu.solve(rhs)


def flipped_faces(mesh: Mesh, target: Mesh, locator: SurfaceLocator | None = None
                  ) -> np.ndarray:
    """(m,) bool: faces of ``mesh`` whose normal points against the target surface's normal at
    the closest point of the face's centroid (or that are degenerate).

    A mesh lying on ``target`` without tangles has no flipped faces.
    """
    loc = _locator(target, locator)
    v = mesh.vertices[mesh.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    _, face, _, _ = loc.query(v.mean(axis=1))
    tn = target.face_normals[face]
    return np.einsum("ij,ij->i", n, tn) <= 0.0


def shrinkwrap(source: Mesh, target: Mesh, smooth_target: int = 1, smooth_wrapped: int = 0,
               locator: SurfaceLocator | None = None, warn: bool = True) -> Mesh:
    """Move every source vertex to its closest point on the target surface.

    Parameters
    ----------
    source : Mesh
        The mesh to wrap (keeps its faces and UV map).
    target : Mesh
        The surface to wrap onto.
    smooth_target : int
        Rounds of on-surface smoothing after the projection (tangential Laplacian steps and
        re-projection, see :func:`smooth_on_surface`); the result stays on the target.
    smooth_wrapped : int
        Iterations of plain Laplacian smoothing of the result (it leaves the target surface
        slightly, but removes creases).
    locator : SurfaceLocator, optional
        A prebuilt closest-point structure of ``target``.
    warn : bool
        Warn (:class:`FlippedNormalsWarning`) with the number of vertex normals the wrap turned
        by more than 90 degrees.

    Returns
    -------
    Mesh
        Source connectivity and UV map, vertices on the target surface.
    """
    _check_target(source, target)
    loc = _locator(target, locator)
    _, _, closest, _ = loc.query(source.vertices)
    wrapped = source.with_vertices(closest)
    if smooth_target > 0:
        wrapped = smooth_on_surface(wrapped, target, iterations=int(smooth_target), locator=loc)
    if smooth_wrapped > 0:
        from .smoothing import smooth_laplacian

        wrapped = smooth_laplacian(wrapped, iterations=int(smooth_wrapped), fix_boundary=False)
    if warn:
        from .metrics import count_flipped_normals

        k = count_flipped_normals(source, wrapped)
        if k:
            warnings.warn(f"shrinkwrap of {source.name or 'mesh'} onto {target.name or 'target'} "
                          f"flipped {k} vertex normals", FlippedNormalsWarning, stacklevel=2)
    return wrapped


def smooth_on_surface(mesh: Mesh, target: Mesh, iterations: int = 10, step: float = 0.5,
                      tangential: bool = True, weights: str = "uniform",
                      locator: SurfaceLocator | None = None, fixed=None,
                      active=None) -> Mesh:
    """Laplacian smoothing constrained to the target surface.

    Each iteration moves every vertex a fraction ``step`` toward its neighbours' mean (only the
    part tangent to the target at its closest point when ``tangential``) and projects it back
    onto the target. This evens out triangles and untangles folds without leaving the surface.

    Parameters
    ----------
    mesh : Mesh
        A mesh lying (roughly) on ``target``.
    target : Mesh
    iterations : int
    step : float
        In (0, 1].
    tangential : bool
        Remove the component of each move along the target normal before projecting.
    weights : {'uniform', 'cotangent'}
    locator : SurfaceLocator, optional
        Prebuilt closest-point structure of ``target``.
    fixed : (n,) bool or int array, optional
        Vertices that do not move (boundary vertices of open meshes always move along the
        surface like the others unless listed here).
    active : (n,) bool, optional
        Only these vertices move (the others are fixed); restricts the closest-point queries to
        them, which makes local untangling cheap.

    Returns
    -------
    Mesh
        Same connectivity and UV map, vertices on the target surface.
    """
    _check_target(mesh, target)
    loc = _locator(target, locator)
    n = mesh.n_vertices
    move = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool).copy()
    if fixed is not None:
        f = np.asarray(fixed)
        if f.dtype == bool:
            move &= ~f
        else:
            move[f.astype(np.int64)] = False
    idx = np.flatnonzero(move)
    u = umbrella_operator(mesh.vertices, mesh.faces, weights)[idx]
    x = mesh.vertices.copy()
    tnormals = target.face_normals
    _, face, _, _ = loc.query(x[idx])
    for _ in range(int(iterations)):
        d = step * (u @ x)
        if tangential:
            nrm = tnormals[face]
            d -= np.einsum("ij,ij->i", d, nrm)[:, None] * nrm
        _, face, x[idx], _ = loc.query(x[idx] + d)
    return mesh.with_vertices(x)


def _coverage_rows(wrapped_vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                   threshold: float):
    """Closest points on the wrapped surface of target points farther than ``threshold``.

    Returns the selection, the sparse (p, n) barycentric matrix B with ``B @ X`` the
    closest points, and the distances.
    """
    loc = SurfaceLocator(wrapped_vertices, faces)
    dist, face, _, bary = loc.query(points)
    sel = np.flatnonzero(dist > threshold)
    rows = np.repeat(np.arange(len(sel)), 3)
    cols = faces[face[sel]].ravel()
    b = sp.csr_matrix((bary[sel].ravel(), (rows, cols)), shape=(len(sel), len(wrapped_vertices)))
    return sel, b, dist


def fit_surface(source: Mesh, target: Mesh, *, iterations: int = 4,
                stiffness: float | tuple[float, ...] = (4.0, 2.0, 1.0, 0.5),
                coverage: float = 1.0, coverage_threshold: float = 0.0,
                project: bool = True, smooth: int = 5, incremental: bool = False,
                tolerance: float = 0.0,
                locator: SurfaceLocator | None = None, return_info: bool = False):
    """Non-rigid fit of ``source`` onto ``target`` that lands on it *and* covers it.

    Each round solves the sparse least-squares problem (three coordinates, one Cholesky
    factorization) ::

        min_X  sum_i |x_i - c_i|^2                    (source vertex -> closest target point)
             + coverage * sum_j |B_j X - t_j|^2        (target vertex -> closest wrapped point)
             + stiffness * sum_(i,k) |(x_i - x_k) - (x0_i - x0_k)|^2   (membrane, over edges)

    where ``c_i`` is the closest point on the target to the current ``x_i``, ``B_j X`` is the
    closest point on the current fit to target vertex ``t_j`` written in barycentric
    coordinates of its face, and ``x0`` are the source positions. The second term pulls the fit
    into constrictions that a plain closest-point wrap bridges over; the membrane term keeps the
    displacement smooth so triangles do not tangle. The stiffness decreases over the rounds
    (coarse to fine). Afterwards the vertices are projected onto the target and smoothed on it
    (:func:`smooth_on_surface`).

    Parameters
    ----------
    source : Mesh
        The mesh to deform (its faces and UV map are kept), roughly aligned with the target
        (e.g. after rigid registration, or the previous frame of a movie).
    target : Mesh
        The surface to fit; any connectivity.
    iterations : int
        Rounds of (closest points both ways -> sparse solve).
    stiffness : float or tuple of float
        Membrane weight per round (a tuple gives one value per round; the last value repeats).
        Dimensionless: 1 balances the data term of one vertex against the stretch of its edges.
    coverage : float
        Weight of the target -> fit term relative to the fit -> target term (0 disables it and
        gives a regularized shrink-wrap).
    coverage_threshold : float
        Only target vertices farther than this from the current fit (µm) enter the coverage term.
    project : bool
        Project the result onto the target and smooth it on the surface (``smooth`` rounds).
        Without it the result is the last least-squares solution (close to, not on, the target).
    smooth : int
        Rounds of on-surface smoothing after the projection.
    locator : SurfaceLocator, optional
        A prebuilt closest-point structure of ``target``.
    return_info : bool
        Also return a dict with per-round residuals (max/mean distances in µm).

    Returns
    -------
    Mesh, or (Mesh, dict) when ``return_info``
        Source connectivity and UV map, new vertices (on the target when ``project``).
    """
    _check_target(source, target)
    loc = _locator(target, locator)
    n = source.n_vertices
    x0 = source.vertices
    x = x0.copy()
    faces = source.faces
    stiff = np.atleast_1d(np.asarray(stiffness, dtype=np.float64))
    if np.any(stiff < 0) or coverage < 0:
        raise ValueError("stiffness and coverage must be non-negative")
    k = -uniform_laplacian(faces, n)  # PSD graph Laplacian D - A
    kx0 = k @ x0
    # per-vertex area weights, normalized to mean 1, so the data terms are area integrals
    tv = target.vertices
    ratio = n / max(len(tv), 1)
    info = {"rounds": []}
    eye = sp.eye(n, format="csr")
    for it in range(int(iterations)):
        lam = float(stiff[min(it, len(stiff) - 1)])
        d_fwd, _, c, _ = loc.query(x)
        a = eye.copy()
        rhs = c.copy()
        rnd = {"stiffness": lam, "w2t_max": float(d_fwd.max()), "w2t_mean": float(d_fwd.mean())}
        if coverage > 0:
            sel, b, d_bwd = _coverage_rows(x, faces, tv, coverage_threshold)
            w = coverage * ratio
            a = a + w * (b.T @ b)
            rhs = rhs + w * (b.T @ tv[sel])
            rnd.update(t2w_max=float(d_bwd.max()), t2w_mean=float(d_bwd.mean()))
        if tolerance > 0 and it > 0 and rnd["w2t_max"] <= tolerance and \
                rnd.get("t2w_max", 0.0) <= tolerance:
            break
        if lam > 0:
            a = a + lam * k
            rhs = rhs + lam * (k @ x if incremental else kx0)
        x = _spd_solve(a, rhs)
        info["rounds"].append(rnd)
    out = source.with_vertices(x)
    if project:
        _, _, c, _ = loc.query(x)
        out = source.with_vertices(c)
        if smooth > 0:
            out = smooth_on_surface(out, target, iterations=int(smooth), locator=loc)
    return (out, info) if return_info else out


def shrinkwrap_step(source: Mesh, target: Mesh, keyframe: Mesh | None = None, **options
                    ) -> tuple[Mesh, dict]:
    """Propagation step of method ``"shrinkwrap"``: fit ``source`` (the previous frame's wrap)
    onto ``target``; see :func:`fit_surface`. Options are passed to :func:`fit_surface`."""
    loc = SurfaceLocator(target.vertices, target.faces)
    out, info = fit_surface(source, target, locator=loc, return_info=True, **options)
    flips = flipped_faces(out, target, loc)
    info["flipped_faces"] = int(flips.sum())
    return out, info
