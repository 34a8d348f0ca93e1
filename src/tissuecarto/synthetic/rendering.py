"""Material points of a synthetic surface, independent remeshing, and rendering of the
fluorescent pattern into volumes.

Rendering splats material samples trilinearly into the voxel grid (anisotropic voxels), blurs
with a Gaussian point spread function (wider along z), adds a background and Gaussian noise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh

__all__ = [
    "MaterialPoints",
    "render_volume",
]


@dataclass(frozen=True)
class MaterialPoints:
    """Points attached to the material: a face of the reference mesh and barycentrics.

    Attributes
    ----------
    face : (n,) int64
        Face index into the reference mesh.
    bary : (n, 3) float64
        Barycentric coordinates in that face (rows sum to 1).
    """

    face: np.ndarray
    bary: np.ndarray

    def __len__(self) -> int:
        return len(self.face)

    def positions(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(n, 3) positions on a mesh with the reference connectivity and ``vertices``."""
        corners = vertices[faces[self.face]]  # (n, 3, 3)
        return np.einsum("nk,nkd->nd", self.bary, corners)


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> MaterialPoints:
    """``n`` points uniformly distributed by area on ``mesh`` as :class:`MaterialPoints`."""
    a = mesh.face_areas
    face = rng.choice(len(a), size=int(n), p=a / a.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    bary = np.column_stack([1 - r1, r1 * (1 - r2), r1 * r2])
    return MaterialPoints(face.astype(np.int64), bary)


def _separated_spots(mesh: Mesh, n: int, rng: np.random.Generator) -> MaterialPoints:
    """About ``n`` random points with a minimum separation (no two closer than ~0.6 of the mean
    spacing): sample more, drop the later point of every close pair."""
    from scipy.spatial import cKDTree

    cand = sample_surface(mesh, 4 * n, rng)
    pts = cand.positions(mesh.vertices, mesh.faces)
    dmin = 0.6 * math.sqrt(mesh.area / max(n, 1))
    pairs = cKDTree(pts).query_pairs(dmin, output_type="ndarray")
    keep = np.ones(len(pts), dtype=bool)
    keep[pairs.max(axis=1)] = False
    idx = np.flatnonzero(keep)[:n]
    return MaterialPoints(cand.face[idx], cand.bary[idx])


def remesh(mesh: Mesh, target_length: float, method: str = "isotropic",
           seed: int = 0) -> Mesh:
    """Remesh a surface independently of its input connectivity.

    Parameters
    ----------
    mesh : Mesh
        Input surface.
    target_length : float
        Target edge length in µm.
    method : {'isotropic', 'jitter'}
        'isotropic': pymeshlab isotropic explicit remeshing (new vertices and connectivity).
        'jitter': keep the connectivity, move every vertex tangentially by a random offset of
        up to 0.35 edge length and snap it back onto the surface (needs no pymeshlab).
    seed : int
        Random seed for 'jitter'.
    """
    if method == "isotropic":
        try:
            import pymeshlab
        except ImportError as exc:
            from ..core.errors import install_hint

            raise ImportError(f"synthetic remeshing='isotropic' needs pymeshlab: "
                              f"{install_hint('remesh')} (or use remeshing='jitter')") from exc

        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces))
        # all parameters given: pymeshlab keeps a filter's last values for those left out
        ms.meshing_isotropic_explicit_remeshing(
            iterations=6, targetlen=pymeshlab.PureValue(float(target_length)),
            featuredeg=30.0, checksurfdist=True,
            maxsurfdist=pymeshlab.PureValue(float(target_length) * 0.05))
        m = ms.current_mesh()
        out = Mesh(np.asarray(m.vertex_matrix(), dtype=np.float64),
                   np.asarray(m.face_matrix(), dtype=np.int64), name=mesh.name)
        return out.remove_unreferenced()
    if method == "jitter":
        rng = np.random.default_rng(seed)
        n = mesh.vertex_normals
        d = rng.normal(size=mesh.vertices.shape)
        d -= (d * n).sum(axis=1, keepdims=True) * n
        d *= 0.35 * target_length / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        d *= rng.random((len(d), 1))
        _, _, cp, _ = SurfaceLocator(mesh.vertices, mesh.faces).query(mesh.vertices + d)
        return mesh.with_vertices(cp)
    raise ValueError(f"remesh method must be 'isotropic' or 'jitter', got {method!r}")


def _splat(points: np.ndarray, weights: np.ndarray, shape: tuple[int, int, int],
           voxel_size: np.ndarray) -> np.ndarray:
    """Trilinear splatting of weighted points (µm) into a (z, y, x) grid; preserves the
    total weight and the weighted centroid of points inside the grid."""
    q = points / voxel_size
    i0 = np.floor(q).astype(np.int64)
    fr = q - i0
    out = np.zeros(int(np.prod(shape)), dtype=np.float64)
    shp = np.asarray(shape)
    for corner in range(8):  # the 8 corners of a voxel cell, not a loop over points
        off = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        idx = i0 + off
        w = weights * np.prod(np.where(off == 1, fr, 1.0 - fr), axis=1)
        ok = np.all((idx >= 0) & (idx < shp), axis=1)
        flat = np.ravel_multi_index(tuple(idx[ok].T), shape)
        out += np.bincount(flat, weights=w[ok], minlength=out.size)
    return out.reshape(shape)


def render_volume(sources: dict[str, tuple[np.ndarray, np.ndarray, float]],
                  shape: tuple[int, int, int], voxel_size: Sequence[float],
                  psf_sigma: Sequence[float] = (1.6, 0.6, 0.6), background: float = 0.05,
                  noise: float = 0.02, seed: int = 0) -> np.ndarray:
    """Render point sources into a blurred, noisy multichannel volume.

    Parameters
    ----------
    sources : dict
        Channel name -> (points (n, 3) µm, weights (n,), extra blur sigma in µm for the
        object's own size). Channels are stacked in dict order.
    shape : (3,) int
        Volume shape (z, y, x) in voxels.
    voxel_size : (3,) float
        Voxel size in µm per axis (same order as the point coordinates).
    psf_sigma : (3,) float
        Gaussian point spread function sigma in µm per axis (elongated along the first axis).
    background, noise : float
        Constant background and standard deviation of additive Gaussian noise, both relative
        to each channel's peak signal.
    seed : int
        Noise seed.

    Returns
    -------
    (C, z, y, x) float32
        Each channel's signal scaled to peak 1, plus background and noise.
    """
    from scipy.ndimage import gaussian_filter

    vs = np.asarray(voxel_size, dtype=np.float64)
    rng = np.random.default_rng(seed)
    chans = []
    for pts, w, size in sources.values():
        img = _splat(np.asarray(pts, dtype=np.float64), np.asarray(w, dtype=np.float64),
                     tuple(int(s) for s in shape), vs)
        sig = np.sqrt(np.asarray(psf_sigma, dtype=np.float64) ** 2 + size ** 2) / vs
        img = gaussian_filter(img, sig, mode="constant", truncate=3.0)
        peak = img.max()
        if peak > 0:
            img /= peak
        img += background + noise * rng.standard_normal(img.shape)
        chans.append(img.astype(np.float32))
    return np.stack(chans)
