"""Small synthetic meshes with known topology for the mesh and UV tests."""

from __future__ import annotations

import igl
import numpy as np

from tissuecarto import Mesh


def icosphere(subdiv: int = 3, radius: float = 1.0) -> Mesh:
    """Closed genus-0 unit sphere, outward counter-clockwise faces."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    for _ in range(subdiv):
        v, f = igl.upsample(v, f)
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * radius
    return Mesh(v, f, name="icosphere")


def uv_sphere(n_lat: int = 16, n_lon: int = 32) -> Mesh:
    """Latitude-longitude sphere about z with single pole vertices (outward faces)."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.arange(n_lon) * 2 * np.pi / n_lon
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    idx = 1 + np.arange((n_lat - 1) * n_lon).reshape(n_lat - 1, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.zeros(n_lon, int), idx[0], nxt[0]], 1)]
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    faces += [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    faces.append(np.stack([np.full(n_lon, len(v) - 1), nxt[-1], idx[-1]], 1))
    return Mesh(v, np.vstack(faces), name="uv_sphere")


def torus(n_major: int = 24, n_minor: int = 12, r_major: float = 2.0, r_minor: float = 0.6
          ) -> Mesh:
    """Closed genus-1 torus about z (outward faces)."""
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a, b = 2 * np.pi * i / n_major, 2 * np.pi * j / n_minor
    v = np.stack([(r_major + r_minor * np.cos(b)) * np.cos(a),
                  (r_major + r_minor * np.cos(b)) * np.sin(a), r_minor * np.sin(b)],
                 -1).reshape(-1, 3)
    idx = (i * n_minor + j)
    i1 = np.roll(idx, -1, axis=0)
    j1 = np.roll(idx, -1, axis=1)
    ij1 = np.roll(i1, -1, axis=1)
    f = np.concatenate([np.stack([idx, i1, ij1], -1).reshape(-1, 3),
                        np.stack([idx, ij1, j1], -1).reshape(-1, 3)])
    return Mesh(v, f, name="torus")


def grid_disk(n: int = 10, size: float = 1.0) -> Mesh:
    """Flat triangulated square in the xy plane (a topological disk), counter-clockwise."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="xy")
    v = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                        np.stack([a, d, c], -1).reshape(-1, 3)])
    return Mesh(v, f, name="disk")


def annulus(n_around: int = 24, n_radial: int = 4) -> Mesh:
    """Flat ring (genus 0, two boundary loops), counter-clockwise seen from +z."""
    r = np.linspace(1, 2, n_radial)
    a = 2 * np.pi * np.arange(n_around) / n_around
    R, A = np.meshgrid(r, a, indexing="ij")
    v = np.column_stack([(R * np.cos(A)).ravel(), (R * np.sin(A)).ravel(), np.zeros(R.size)])
    idx = np.arange(R.size).reshape(n_radial, n_around)
    nx = np.roll(idx, -1, axis=1)
    f = np.concatenate([np.stack([idx[:-1], idx[1:], nx[1:]], -1).reshape(-1, 3),
                        np.stack([idx[:-1], nx[1:], nx[:-1]], -1).reshape(-1, 3)])
    return Mesh(v, f, name="annulus")


def signed_volume(mesh: Mesh) -> float:
    p = mesh.vertices[mesh.faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6)
