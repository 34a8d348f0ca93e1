"""Metrics of a run against a synthetic movie's ground truth.

:func:`correspondence_error` measures, in µm, how far wrapped vertices are from where the
material they carry has really moved; :func:`uv_drift` measures, in pixels of a projection
grid, how far the pattern drifts in UV between frames; :func:`well_mapped` selects the
material points where a UV map is usable for such statistics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh
from .ground_truth import SyntheticMovie
from .rendering import MaterialPoints

__all__ = [
    "DriftStats",
    "correspondence_error",
    "uv_drift",
    "uv_stretch",
    "well_mapped",
]


def correspondence_error(wrapped: Sequence[Mesh], movie: SyntheticMovie,
                         key_index: int = 0) -> np.ndarray:
    """Distance (µm) between each wrapped vertex and where its material point really is.

    The keyframe ``wrapped[key_index]`` defines which material point each vertex carries;
    in frame ``t`` that point is at ``movie.positions(material, t)``.

    Returns
    -------
    (T, n) float64
        Error per frame and wrapped vertex (row ``key_index`` is the keyframe's distance to the
        exact surface, near zero).

    Examples
    --------
    >>> from tissuecarto import correspondence_error, propagate, synthetic_movie
    >>> from tissuecarto.synthetic.movies import egg, keyframe_uv
    >>> movie = synthetic_movie(egg(subdivisions=3), "rigid", n_frames=3, n_vertices=300,
    ...                         render=False)
    >>> key = keyframe_uv(movie, 0)
    >>> fixed = propagate(key, movie.meshes, regime="fixed", progress=False, measure=False)
    >>> rigid = propagate(key, movie.meshes, regime="rigid", progress=False, measure=False)
    >>> error = correspondence_error(rigid.meshes, movie)
    >>> error.shape[0], bool(error.max() < correspondence_error(fixed.meshes, movie).max())
    (3, True)
    """
    mat = movie.material_points(wrapped[key_index].vertices, key_index)
    return np.stack([np.linalg.norm(w.vertices - movie.positions(mat, t), axis=1)
                     for t, w in enumerate(wrapped)])


@dataclass(frozen=True)
class DriftStats:
    """Pattern drift in UV pixels between frames.

    Attributes
    ----------
    median, p95, max : float
        Over all material points and all frame pairs (pixels).
    pairwise_median, pairwise_max : (T, T) float64
        Per pair of frames (pixels).
    uv : (T, n, 2) float64
        UV coordinates of each tracked material point in each frame.
    """

    median: float
    p95: float
    max: float
    pairwise_median: np.ndarray
    pairwise_max: np.ndarray
    uv: np.ndarray

    def as_dict(self) -> dict:
        return {"median": self.median, "p95": self.p95, "max": self.max}


def uv_of_points(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """UV coordinates (n, 2) of the points of ``mesh`` closest to ``points`` (n, 3)."""
    if not mesh.has_uv:
        raise ValueError("uv_of_points needs a mesh with a UV map")
    _, face, _, bary = SurfaceLocator(mesh.vertices, mesh.faces).query(points)
    return np.einsum("nk,nkd->nd", bary, mesh.uv[mesh.uv_faces[face]])


def _seam_period(mesh: Mesh, axis: int, other: np.ndarray) -> np.ndarray | float:
    """The period of a periodic UV map along ``axis``, as a function of the other coordinate.

    A seamed map identifies the two UV copies of each seam vertex; their distance along
    ``axis`` is the period there (1 for an exact map; less where the map compresses its last
    strip so that the seam faces fit in [0, 1], see :func:`tissuecarto.uv.cylindrical_uv`).
    Interpolated over the seam vertices at ``other`` (any shape); 1 without seam vertices."""
    if mesh.uv is None:
        return 1.0
    owner = mesh.uv_to_vertex()
    used = owner >= 0
    idx = np.flatnonzero(used)
    u = mesh.uv[idx, axis]
    lo = np.full(mesh.n_vertices, np.inf)
    hi = np.full(mesh.n_vertices, -np.inf)
    np.minimum.at(lo, owner[idx], u)
    np.maximum.at(hi, owner[idx], u)
    copies = np.bincount(owner[idx], minlength=mesh.n_vertices)
    # exactly two copies: a seam vertex (a pole vertex of a spherical map has one per face)
    seam = np.flatnonzero((copies == 2) & (hi - lo > 0.5))
    if not len(seam):
        return 1.0
    o = np.zeros(mesh.n_vertices)
    np.add.at(o, owner[idx], mesh.uv[idx, 1 - axis])
    o /= np.maximum(copies, 1)
    order = np.argsort(o[seam])
    return np.interp(other, o[seam][order], (hi - lo)[seam][order])


def uv_drift(wrapped: Sequence[Mesh], movie: SyntheticMovie, grid: int = 512,
             material: MaterialPoints | None = None,
             periodic: tuple[bool, bool] = (False, False)) -> DriftStats:
    """How far the pattern drifts in the UV projections between frames, in pixels.

    In frame ``t`` the material point is at ``movie.positions(material, t)``; its place in the
    cartographic projection is the UV coordinate of the closest point of ``wrapped[t]``.
    A perfect wrap keeps it at the same UV in every frame.

    Parameters
    ----------
    wrapped : sequence of Mesh
        The wrapped meshes (one per frame, with the same UV map).
    movie : SyntheticMovie
        The ground truth.
    grid : int
        Projection grid size; a UV distance ``d`` is ``d * (grid - 1)`` pixels.
    material : MaterialPoints, optional
        Points to track (default: the movie's spots).
    periodic : (bool, bool)
        Whether u and v wrap around (periodic maps: measure the shorter way round, across the
        seam by the map's own identification of its two sides, :func:`_seam_period`).

    Examples
    --------
    >>> from tissuecarto import propagate, synthetic_movie, uv_drift
    >>> from tissuecarto.synthetic.movies import egg, keyframe_uv
    >>> movie = synthetic_movie(egg(subdivisions=3), "rigid", n_frames=3, n_vertices=300,
    ...                         render=False)
    >>> key = keyframe_uv(movie, 0)
    >>> fixed = propagate(key, movie.meshes, regime="fixed", progress=False, measure=False)
    >>> rigid = propagate(key, movie.meshes, regime="rigid", progress=False, measure=False)
    >>> bool(uv_drift(rigid.meshes, movie).median < uv_drift(fixed.meshes, movie).median)
    True
    """
    material = movie.spots if material is None else material
    uv = np.stack([uv_of_points(w, movie.positions(material, t))
                   for t, w in enumerate(wrapped)])  # (T, n, 2)
    d = uv[:, None, :, :] - uv[None, :, :, :]  # (T, T, n, 2)
    for ax in (0, 1):
        if periodic[ax]:
            period = _seam_period(wrapped[0], ax, 0.5 * (uv[:, None, :, 1 - ax]
                                                         + uv[None, :, :, 1 - ax]))
            d[..., ax] = (d[..., ax] + 0.5 * period) % period - 0.5 * period
    px = np.linalg.norm(d, axis=-1) * (grid - 1)  # (T, T, n)
    iu = np.triu_indices(len(wrapped), k=1)
    vals = px[iu].ravel() if len(wrapped) > 1 else np.zeros(1)
    return DriftStats(median=float(np.median(vals)), p95=float(np.percentile(vals, 95)),
                      max=float(vals.max()), pairwise_median=np.median(px, axis=-1),
                      pairwise_max=px.max(axis=-1), uv=uv)



def uv_stretch(mesh: Mesh) -> np.ndarray:
    """(m,) largest stretch of the UV map on each face: the largest singular value of the
    Jacobian from the triangle (µm) to UV (map units per µm)."""
    v = mesh.vertices[mesh.faces]
    w = mesh.uv[mesh.uv_faces]
    a, b = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    la = np.maximum(np.linalg.norm(a, axis=1), 1e-300)
    x = a / la[:, None]
    bx = np.einsum("ij,ij->i", b, x)
    y = b - bx[:, None] * x
    by = np.maximum(np.linalg.norm(y, axis=1), 1e-300)
    f1, f2 = w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]
    # J = F E^-1 with E = [[la, bx], [0, by]]
    j11 = f1[:, 0] / la
    j21 = f1[:, 1] / la
    j12 = (f2[:, 0] - j11 * bx) / by
    j22 = (f2[:, 1] - j21 * bx) / by
    fro = j11**2 + j12**2 + j21**2 + j22**2
    det = j11 * j22 - j12 * j21
    return np.sqrt(0.5 * (fro + np.sqrt(np.maximum(fro**2 - 4 * det**2, 0.0))))


def well_mapped(material: MaterialPoints, movie: SyntheticMovie, keyframe: Mesh,
                key_index: int = 0, max_stretch: float = 2.0) -> np.ndarray:
    """(n,) bool: material points where the keyframe's UV map is well conditioned.

    A map from a closed surface to a rectangle is singular somewhere (the poles of a
    cylindrical or spherical map), and there one µm on the surface spans many pixels, so a
    pixel drift is not a measure of the wrap. A point is kept where the largest stretch of
    the keyframe face it falls in (:func:`uv_stretch`) is at most ``max_stretch`` times the
    area-weighted median stretch over the mesh.
    """
    pts = movie.positions(material, key_index)
    _, face, _, _ = SurfaceLocator(keyframe.vertices, keyframe.faces).query(pts)
    a3 = keyframe.face_areas
    scale = uv_stretch(keyframe)
    order = np.argsort(scale)
    cum = np.cumsum(a3[order])
    median = scale[order][np.searchsorted(cum, cum[-1] / 2)]
    return scale[np.asarray(face)] <= max_stretch * median
