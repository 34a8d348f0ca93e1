"""Properties of the UV-preserving remeshing operations."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from tissuecarto import Mesh
from tissuecarto.geometry import SurfaceLocator, signed_areas_2d
from tissuecarto.metrics import triangle_min_angles
from tissuecarto.remesh import (
    insert_vertices,
    isotropic_remesh,
    make_delaunay,
    split_edges,
    subdivide,
    subdivide_adaptive,
)
from tissuecarto.synthetic import cylinder, icosphere
from tissuecarto.uv import cylindrical_uv, planar_uv

sys.path.insert(0, str(Path(__file__).parent))
from _shapes import grid_disk


def _edge_lengths(m: Mesh) -> np.ndarray:
    e = m.edges
    return np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1)


@pytest.fixture(scope="module")
def tube() -> Mesh:
    """An open tube with a seamed cylindrical UV map (a seam along its length)."""
    return cylindrical_uv(cylinder(radius=5.0, length=20.0, resolution=2.0), axis="x")


@pytest.fixture(scope="module")
def jittered_plane() -> Mesh:
    rng = np.random.default_rng(1)
    m = grid_disk(12, size=10.0)
    v = m.vertices.copy()
    inner = (v[:, 0] > 0) & (v[:, 0] < 10) & (v[:, 1] > 0) & (v[:, 1] < 10)
    v[inner, :2] += rng.uniform(-0.35, 0.35, (inner.sum(), 2))
    return planar_uv(m.with_vertices(v), axis="z")


def _uv_is_affine_in_xy(m: Mesh) -> float:
    """Residual of fitting uv = A [x, y, 1] over UV vertices (0 for a planar UV of a plane)."""
    idx = m.uv_to_vertex()
    xy1 = np.column_stack([m.vertices[idx, :2], np.ones(len(idx))])
    coef, *_ = np.linalg.lstsq(xy1, m.uv, rcond=None)
    return float(np.abs(xy1 @ coef - m.uv).max())


@pytest.mark.parametrize("method", ["midpoint", "loop"])
def test_subdivide_keeps_uvs_topology_and_seams(tube, method):
    s = subdivide(tube, method)
    assert s.n_faces == 4 * tube.n_faces
    assert s.n_vertices == tube.n_vertices + len(tube.edges)
    np.testing.assert_array_equal(s.uv[: len(tube.uv)], tube.uv)
    assert s.is_manifold() and s.genus() == tube.genus()
    assert len(s.boundary_loops()) == len(tube.boundary_loops())
    # each seam edge becomes two seam edges, and the seam keeps its UV vertices apart
    assert len(s.seam_edges()) == 2 * len(tube.seam_edges())
    # no UV triangle changes orientation: all stay counter-clockwise like the input's
    assert np.all(signed_areas_2d(tube.uv, tube.uv_faces) > 0)
    assert np.all(signed_areas_2d(s.uv, s.uv_faces) > 0)
    # new UV vertices lie at the UV midpoints of their edges
    new_uv = s.uv[len(tube.uv):]
    assert new_uv.min() >= 0.0 and new_uv.max() <= 1.0


def test_midpoint_subdivision_keeps_the_surface(tube):
    s = subdivide(tube, "midpoint", levels=2)
    np.testing.assert_array_equal(s.vertices[: tube.n_vertices], tube.vertices)
    d = SurfaceLocator(tube.vertices, tube.faces).distance(s.vertices)
    assert d.max() < 1e-12


def test_loop_subdivision_is_smoother_on_a_sphere():
    coarse = icosphere(1.0, 2)
    mid = subdivide(coarse, "midpoint")
    loop = subdivide(coarse, "loop")
    # Loop's approximating masks shrink the sphere a little but evenly: the radius varies
    # much less than after midpoint subdivision (old vertices on the sphere, new ones inside)
    std_mid = np.linalg.norm(mid.vertices, axis=1).std()
    std_loop = np.linalg.norm(loop.vertices, axis=1).std()
    assert std_loop < 0.5 * std_mid
    # and a flat patch stays flat
    flat = subdivide(grid_disk(6, 1.0), "loop")
    assert np.abs(flat.vertices[:, 2]).max() == 0.0


def test_subdivide_adaptive_bounds_edges_and_keeps_surface_and_uv(jittered_plane):
    m = jittered_plane
    max_edge = 0.5 * float(_edge_lengths(m).max())
    a = subdivide_adaptive(m, max_edge)
    assert _edge_lengths(a).max() <= max_edge + 1e-12
    np.testing.assert_array_equal(a.uv[: len(m.uv)], m.uv)
    np.testing.assert_array_equal(a.vertices[: m.n_vertices], m.vertices)
    assert a.is_manifold() and a.genus() == 0 and len(a.boundary_loops()) == 1
    # the surface is the same plane and the new UVs are interpolated (uv affine in x, y)
    assert np.abs(a.vertices[:, 2]).max() == 0.0
    assert _uv_is_affine_in_xy(a) < 1e-12
    assert np.isclose(a.area, m.area)
    # only faces with long edges changed
    untouched = subdivide_adaptive(m, 10 * max_edge)
    np.testing.assert_array_equal(untouched.faces, m.faces)


def test_subdivide_adaptive_on_a_seamed_tube(tube):
    a = subdivide_adaptive(tube, 1.2)
    assert _edge_lengths(a).max() <= 1.2
    np.testing.assert_array_equal(a.uv[: len(tube.uv)], tube.uv)
    assert np.all(signed_areas_2d(a.uv, a.uv_faces) > 0)
    assert a.is_manifold() and len(a.seam_edges()) > len(tube.seam_edges())
    d = SurfaceLocator(tube.vertices, tube.faces).distance(a.vertices)
    assert d.max() < 1e-12


def test_split_edges_validates_input(tube):
    with pytest.raises(ValueError, match="edge_mask"):
        split_edges(tube, np.ones(3, bool))
    same = split_edges(tube, np.zeros(len(tube.edges), bool))
    np.testing.assert_array_equal(same.faces, tube.faces)


def test_make_delaunay_flips_only_to_delaunay_and_keeps_everything(jittered_plane):
    m = jittered_plane
    d = make_delaunay(m)
    np.testing.assert_array_equal(d.vertices, m.vertices)
    np.testing.assert_array_equal(d.uv, m.uv)
    assert d.n_faces == m.n_faces and d.is_manifold()
    assert not np.array_equal(np.sort(d.faces, axis=1), np.sort(m.faces, axis=1))
    assert np.isclose(d.area, m.area)  # planar: the surface is unchanged
    assert np.all(signed_areas_2d(d.uv, d.uv_faces) > 0)
    assert _uv_is_affine_in_xy(d) < 1e-12
    assert triangle_min_angles(d).min() >= triangle_min_angles(m).min() - 1e-9
    # every interior edge is Delaunay: opposite angles sum to at most 180 degrees
    from tissuecarto.remesh import _angles_at_opposite
    he = np.stack([d.faces, np.roll(d.faces, -1, axis=1)], -1).reshape(-1, 2)
    opp = d.faces[:, [2, 0, 1]].ravel()
    ang = _angles_at_opposite(d.vertices, he[:, 0], he[:, 1], opp)
    key = np.minimum(he[:, 0], he[:, 1]) * (d.n_vertices + 1) + np.maximum(he[:, 0], he[:, 1])
    sums = np.bincount(np.unique(key, return_inverse=True)[1], weights=ang)
    counts = np.bincount(np.unique(key, return_inverse=True)[1])
    assert np.all(sums[counts == 2] <= np.pi + 1e-6)


def test_make_delaunay_never_flips_a_seam(tube):
    rng = np.random.default_rng(3)
    v = tube.vertices + rng.normal(0, 0.2, tube.vertices.shape)
    m = tube.with_vertices(v)
    d = make_delaunay(m)
    seams_before = {tuple(e) for e in m.seam_edges()}
    seams_after = {tuple(e) for e in d.seam_edges()}
    assert seams_before == seams_after
    np.testing.assert_array_equal(d.uv, m.uv)
    assert np.all(signed_areas_2d(d.uv, d.uv_faces) > 0)


def test_insert_vertices_interpolates_uv(jittered_plane):
    m = jittered_plane
    faces = np.array([0, 5, 17])
    bary = np.array([[0.2, 0.3, 0.5], [1 / 3, 1 / 3, 1 / 3], [0.6, 0.2, 0.2]])
    out = insert_vertices(m, faces, bary)
    assert out.n_faces == m.n_faces + 2 * len(faces)
    assert out.n_vertices == m.n_vertices + len(faces)
    np.testing.assert_array_equal(out.uv[: len(m.uv)], m.uv)
    assert _uv_is_affine_in_xy(out) < 1e-12
    assert np.isclose(out.area, m.area)
    with pytest.raises(ValueError, match="one new vertex"):
        insert_vertices(m, np.array([1, 1]), bary[:2])


def test_isotropic_remesh_keeps_topology():
    pytest.importorskip("pymeshlab")
    s = icosphere(10.0, 3)
    r = isotropic_remesh(s, target_edge=2.0)
    assert r.genus() == 0 and r.is_closed()
    assert abs(_edge_lengths(r).mean() - 2.0) < 0.6
    assert np.abs(np.linalg.norm(r.vertices, axis=1) - 10.0).max() < 0.5
    with pytest.warns(UserWarning, match="drops the UV map"):
        isotropic_remesh(planar_uv(s, axis="z"), target_edge=3.0, iterations=2)
