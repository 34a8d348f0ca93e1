"""Base surfaces of the synthetic movies: sphere, ellipsoid, egg, open cylinder, plane patch.

Coordinates in µm; the long axis is the first coordinate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..core.mesh import Mesh

__all__ = [
    "cylinder",
    "egg",
    "ellipsoid",
    "icosphere",
    "plane_patch",
]


def icosphere(radius: float = 1.0, subdivisions: int = 4) -> Mesh:
    """A unit icosahedron subdivided ``subdivisions`` times and projected on a sphere.

    Parameters
    ----------
    radius : float
        Sphere radius in µm.
    subdivisions : int
        Number of 1-to-4 subdivisions; the mesh has ``10 * 4**subdivisions + 2`` vertices.

    Returns
    -------
    Mesh
        Closed genus-0 mesh centred at the origin, faces oriented outwards.
    """
    import igl

    p = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0],
                  [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    if subdivisions > 0:
        v, f = igl.upsample(v, f, int(subdivisions))
    v = np.asarray(v, dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return Mesh(v * float(radius), np.asarray(f, dtype=np.int64), name="sphere")


def ellipsoid(semi_axes: Sequence[float] = (45.0, 25.0, 25.0), subdivisions: int = 5) -> Mesh:
    """An ellipsoid with the given semi-axes (µm) along x, y, z, centred at the origin."""
    s = icosphere(1.0, subdivisions)
    return Mesh(s.vertices * np.asarray(semi_axes, dtype=np.float64), s.faces, name="ellipsoid")


def egg(semi_axes: Sequence[float] = (45.0, 25.0, 19.0), taper: float = 0.25,
        bump: float = 6.0, subdivisions: int = 5) -> Mesh:
    """An asymmetric closed surface: an ellipsoid (semi-axes in µm along x, y, z) whose
    cross-section widens by ``taper`` from the -x to the +x end, with a Gaussian bump of
    height ``bump`` µm on the +y side near +x. No rotation maps it onto itself, so the
    orientation of every frame is unambiguous (unlike an ellipsoid's)."""
    s = icosphere(1.0, subdivisions)
    v = s.vertices * np.asarray(semi_axes, dtype=np.float64)
    v[:, 1:] *= (1.0 + taper * v[:, 0] / semi_axes[0])[:, None]
    n = s.vertices  # unit sphere normals as bump direction
    w = np.exp(-((s.vertices - np.array([0.45, 0.89, 0.0])) ** 2).sum(1) / (2 * 0.25**2))
    v += bump * w[:, None] * n
    return Mesh(v, s.faces, name="egg")


def cylinder(radius: float = 20.0, length: float = 90.0, resolution: float = 1.5) -> Mesh:
    """An open tube along x (two boundary loops), centred at the origin.

    Parameters
    ----------
    radius, length : float
        Tube radius and length in µm.
    resolution : float
        Approximate edge length in µm.
    """
    n_theta = max(8, round(2 * math.pi * radius / resolution))
    n_x = max(2, round(length / resolution) + 1)
    theta = np.arange(n_theta) * (2 * math.pi / n_theta)
    x = np.linspace(-length / 2, length / 2, n_x)
    xx, tt = np.meshgrid(x, theta, indexing="ij")  # (n_x, n_theta)
    v = np.column_stack([xx.ravel(), radius * np.cos(tt.ravel()), radius * np.sin(tt.ravel())])
    i, j = np.meshgrid(np.arange(n_x - 1), np.arange(n_theta), indexing="ij")
    i, j = i.ravel(), j.ravel()
    a = i * n_theta + j
    b = i * n_theta + (j + 1) % n_theta
    c = (i + 1) * n_theta + j
    d = (i + 1) * n_theta + (j + 1) % n_theta
    # outward orientation: (d theta) x (d x) points away from the axis
    f = np.concatenate([np.column_stack([a, d, c]), np.column_stack([a, b, d])])
    return Mesh(v, f, name="cylinder")


def plane_patch(size: Sequence[float] = (90.0, 60.0), resolution: float = 1.5) -> Mesh:
    """A flat rectangular patch in the z = 0 plane, centred at the origin, normal +z."""
    nx = max(2, round(size[0] / resolution) + 1)
    ny = max(2, round(size[1] / resolution) + 1)
    x = np.linspace(-size[0] / 2, size[0] / 2, nx)
    y = np.linspace(-size[1] / 2, size[1] / 2, ny)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    v = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b = a + 1
    c = a + ny
    d = c + 1
    f = np.concatenate([np.column_stack([a, c, d]), np.column_stack([a, d, b])])
    return Mesh(v, f, name="plane")


def _base_surface(shape: str | Mesh) -> Mesh:
    if isinstance(shape, Mesh):
        v = shape.vertices - shape.vertices.mean(axis=0)
        return Mesh(v, shape.faces, name=shape.name or "mesh")
    if shape == "sphere":
        return icosphere(30.0, 5)
    if shape == "ellipsoid":
        return ellipsoid()
    if shape == "egg":
        return egg()
    if shape == "cylinder":
        return cylinder()
    if shape in ("plane", "plane_patch"):
        return plane_patch()
    raise ValueError(f"shape must be 'sphere', 'ellipsoid', 'egg', 'cylinder', 'plane' or a Mesh, "
                     f"got {shape!r}")
