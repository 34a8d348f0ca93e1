"""The Mesh model: validation, normals, transforms, topology helpers, UV seams and field maps."""

from __future__ import annotations

import numpy as np
import pytest
from _shapes import annulus, grid_disk, icosphere, signed_volume, torus, uv_sphere

from tissuecarto import Mesh
from tissuecarto.datasets import midgut_mesh
from tissuecarto.mesh import boundary_edges, is_manifold
from tissuecarto.uv import cylindrical_uv, spherical_uv


# ---------------------------------------------------------------- construction
def test_dtypes_and_validation():
    m = Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    with pytest.raises(ValueError, match="vertices"):
        Mesh(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="outside"):
        Mesh(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match="together"):
        Mesh(np.zeros((3, 3)), [[0, 1, 2]], uv=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="uv_faces"):
        Mesh(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((3, 2)), [[0, 1, 5]])
    with pytest.raises(ValueError, match="integer"):
        Mesh(np.zeros((3, 3)), [[0, 1, 1.5]])


def test_copies_are_independent_and_inputs_never_mutated():
    m = cylindrical_uv(icosphere(2))
    before = [a.copy() for a in (m.vertices, m.faces, m.uv, m.uv_faces)]
    c = m.copy()
    c.vertices[0] = 99.0
    c.uv[0] = 5.0
    m.transform(np.diag([-1.0, 2.0, 1.0, 1.0]))
    m.cut_along_seams().glue_seams()
    m.with_vertices(m.vertices * 2)
    for a, b in zip(before, (m.vertices, m.faces, m.uv, m.uv_faces)):
        np.testing.assert_array_equal(a, b)
    w = m.with_vertices(m.vertices * 2)
    assert w.uv is m.uv and np.array_equal(w.vertices, 2 * m.vertices)


def test_replace_drops_stale_file_normals_and_caches():
    m = Mesh(np.eye(3), [[0, 1, 2]], normals=[[0, 0, 1.0]], normal_faces=[[0, 0, 0]])
    _ = m.face_normals
    r = m.replace(vertices=np.eye(3) * 2)
    assert r.normals is None and "face_normals" not in r._cache
    assert m.replace(name="x").normals is not None


# ---------------------------------------------------------------- normals, areas
def test_sphere_normals_areas_point_outward():
    m = icosphere(4)
    np.testing.assert_allclose(m.area, 4 * np.pi, rtol=2e-3)
    radial = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    assert np.min(np.einsum("ij,ij->i", m.vertex_normals, radial)) > 0.999
    centers = m.vertices[m.faces].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.face_normals, centers) > 0)
    np.testing.assert_allclose(np.linalg.norm(m.face_normals, axis=1), 1.0)


def test_corner_normals_prefer_file_normals():
    m = Mesh(np.eye(3), [[0, 1, 2]], normals=[[0, 0, 2.0], [0, 3.0, 0]],
             normal_faces=[[0, 1, 0]])
    cn = m.corner_normals()
    np.testing.assert_allclose(cn[0], [[0, 0, 1], [0, 1, 0], [0, 0, 1]])
    plain = Mesh(np.eye(3), [[0, 1, 2]])
    np.testing.assert_allclose(plain.corner_normals()[0], plain.vertex_normals)


# ---------------------------------------------------------------- transforms
@pytest.mark.parametrize("diag", [(-1, 1, 1), (1, -2, 1), (-1, -1, -1), (2, 3, 0.5)])
def test_transform_keeps_outward_orientation_under_reflections(diag):
    m = icosphere(2)
    a = np.diag(list(diag) + [1.0])
    a[:3, 3] = [5.0, -3.0, 1.0]
    t = m.transform(a)
    np.testing.assert_allclose(t.vertices, m.vertices * diag + [5.0, -3.0, 1.0])
    assert signed_volume(t) > 0  # faces still counter-clockwise seen from outside
    centers = t.vertices[t.faces].mean(axis=1) - [5.0, -3.0, 1.0]
    assert np.all(np.einsum("ij,ij->i", t.face_normals, centers) > 0)
    np.testing.assert_allclose(signed_volume(t), signed_volume(m) * abs(np.prod(diag)))


def test_transform_maps_file_normals_by_inverse_transpose_and_keeps_uv():
    m = cylindrical_uv(uv_sphere(12, 24))
    m = m.replace(normals=m.vertices.copy(), normal_faces=m.faces.copy())  # exact sphere normals
    s = np.diag([3.0, 1.0, 0.5, 1.0])
    s[0, 1] = 0.4  # shear too
    t = m.transform(s)
    # the ellipsoid x^T Q x = 1 with Q = A^-T A^-1 has normal Q x
    a_inv = np.linalg.inv(s[:3, :3])
    q = a_inv.T @ a_inv
    expect = t.vertices @ q.T
    expect /= np.linalg.norm(expect, axis=1, keepdims=True)
    np.testing.assert_allclose(t.normals, expect, atol=1e-12)
    assert t.uv is m.uv and np.array_equal(t.uv_faces, m.uv_faces)
    r = m.transform(np.diag([-1.0, 1, 1, 1]))
    # a reflection reverses every face's corner order, UV corners and normal corners alike
    np.testing.assert_array_equal(r.faces, m.faces[:, [0, 2, 1]])
    np.testing.assert_array_equal(r.uv_faces, m.uv_faces[:, [0, 2, 1]])
    np.testing.assert_array_equal(r.normal_faces, m.normal_faces[:, [0, 2, 1]])


def test_transform_rejects_bad_matrices():
    m = icosphere(0)
    with pytest.raises(ValueError, match="4x4"):
        m.transform(np.eye(3))
    with pytest.raises(ValueError, match="singular"):
        m.transform(np.diag([1.0, 0, 1, 1]))
    with pytest.raises(ValueError, match="NaN"):
        m.transform(np.full((4, 4), np.nan))


# ---------------------------------------------------------------- topology
@pytest.mark.parametrize("make,chi,genus,loops", [
    (lambda: icosphere(2), 2, 0, 0), (uv_sphere, 2, 0, 0), (torus, 0, 1, 0),
    (grid_disk, 1, 0, 1), (annulus, 0, 0, 2)])
def test_euler_genus_boundary_loops(make, chi, genus, loops):
    m = make()
    assert m.euler_characteristic() == chi
    assert m.genus() == genus
    assert len(m.boundary_loops()) == loops
    assert m.is_manifold()
    assert m.is_closed() == (loops == 0)
    e = m.edges
    assert e.shape[1] == 2 and np.all(e[:, 0] < e[:, 1])
    assert len(np.unique(e, axis=0)) == len(e)
    # every edge of a closed mesh has two faces: 3F = 2E
    if loops == 0:
        assert 3 * m.n_faces == 2 * len(e)


def test_genus_ignores_unreferenced_vertices():
    m = icosphere(1)
    extra = Mesh(np.vstack([m.vertices, [[5.0, 5.0, 5.0]]]), m.faces)
    assert extra.genus() == 0 and extra.euler_characteristic() == 2
    assert extra.remove_unreferenced().n_vertices == m.n_vertices


def test_boundary_loops_are_closed_oriented_cycles():
    m = annulus(30, 5)
    loops = m.boundary_loops()
    assert sorted(len(lp) for lp in loops) == [30, 30]
    be = {tuple(e) for e in boundary_edges(m.faces).tolist()}
    for lp in loops:
        for a, b in zip(lp, np.roll(lp, -1)):
            assert (int(a), int(b)) in be
    r = np.linalg.norm(m.vertices[:, :2], axis=1)
    assert {round(float(r[lp].mean()), 9) for lp in loops} == {1.0, 2.0}
    disk = grid_disk(8)
    (lp,) = disk.boundary_loops()
    assert len(lp) == 4 * 7
    # counter-clockwise faces give a counter-clockwise outer boundary: positive shoelace area
    xy = disk.vertices[lp, :2]
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    assert area == pytest.approx(1.0)


def test_manifoldness_detects_fins_bowties_and_flipped_faces():
    base = np.array([[0, 1, 2], [0, 2, 3]])
    assert is_manifold(base)
    assert not is_manifold(np.vstack([base, [[0, 2, 4]]]))  # three faces on edge 0-2
    assert not is_manifold(np.array([[0, 1, 2], [0, 3, 4]]))  # bowtie at vertex 0
    assert not is_manifold(np.array([[0, 1, 2], [0, 3, 2]]))  # inconsistent orientation
    m = icosphere(1)
    assert not m.replace(faces=np.vstack([m.faces[:-1], m.faces[-1:, ::-1]])).is_manifold()


def test_connected_components_and_adjacency():
    a, b = icosphere(1), grid_disk(5)
    both = Mesh(np.vstack([a.vertices, b.vertices + 10]),
                np.vstack([a.faces, b.faces + a.n_vertices]))
    lab = both.connected_components()
    assert lab.max() == 1
    assert len(set(lab[: a.n_vertices])) == 1 and lab[0] != lab[-1]
    assert both.genus() == 0 and len(both.boundary_loops()) == 1
    adj = both.adjacency()
    assert (adj != adj.T).nnz == 0
    assert adj.nnz == 2 * len(both.edges)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    assert deg[:12].tolist() == [5] * 12  # icosahedron corners stay degree 5


def test_vertex_adjacency_has_no_self_loops_from_degenerate_faces():
    from tissuecarto.mesh import vertex_adjacency

    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 3, 1]])  # the last face is degenerate
    a = vertex_adjacency(faces, 5)
    assert a.shape == (5, 5) and a.has_sorted_indices
    assert a.diagonal().tolist() == [0, 0, 0, 0, 0]
    assert sorted(zip(*a.nonzero())) == [(0, 1), (0, 2), (1, 0), (1, 2), (1, 3), (2, 0), (2, 1),
                                         (2, 3), (3, 1), (3, 2)]
    assert set(a.data.tolist()) == {1.0}


def test_submesh_and_remove_unreferenced():
    m = cylindrical_uv(icosphere(2))
    half = m.submesh(m.vertices[m.faces].mean(axis=1)[:, 2] > 0)
    assert half.n_faces < m.n_faces and half.uv is not None
    assert set(np.unique(half.faces)) == set(range(half.n_vertices))
    assert set(np.unique(half.uv_faces)) == set(range(len(half.uv)))
    assert np.all(half.vertices[:, 2] > -0.5)


# ---------------------------------------------------------------- UV seams and field maps
@pytest.mark.parametrize("make_uv", [cylindrical_uv, spherical_uv])
def test_cut_and_glue_seams_round_trip(make_uv):
    m = make_uv(icosphere(3))
    seams = m.seam_edges()
    assert len(seams) > 0
    cut = m.cut_along_seams()
    assert cut.n_vertices == len(m.uv)
    np.testing.assert_array_equal(cut.faces, m.uv_faces)
    np.testing.assert_array_equal(cut.vertices[cut.faces], m.vertices[m.faces])
    # every seam edge becomes two boundary edges of the cut mesh
    assert len(boundary_edges(cut.faces)) == 2 * len(seams)
    assert len(cut.boundary_loops()) >= 1 and cut.genus() == 0
    glued = cut.glue_seams()
    assert glued.n_vertices == m.n_vertices
    np.testing.assert_array_equal(glued.vertices[glued.faces], m.vertices[m.faces])
    assert glued.is_closed() and glued.genus() == 0 and glued.is_manifold()
    np.testing.assert_array_equal(glued.uv_faces, m.uv_faces)


def test_seam_edges_are_where_faces_disagree_on_uv():
    m = cylindrical_uv(uv_sphere(10, 20))
    seams = {tuple(e) for e in m.seam_edges().tolist()}
    he = np.stack([m.faces, np.roll(m.faces, -1, axis=1)], -1).reshape(-1, 2)
    uhe = np.stack([m.uv_faces, np.roll(m.uv_faces, -1, axis=1)], -1).reshape(-1, 2)
    by_edge: dict = {}
    for (a, b), (ua, ub) in zip(he.tolist(), uhe.tolist()):
        key = (min(a, b), max(a, b))
        by_edge.setdefault(key, []).append(frozenset([(a, ua), (b, ub)]))
    expect = {k for k, v in by_edge.items() if len(v) == 2 and v[0] != v[1]}
    assert seams == expect
    assert Mesh(m.vertices, m.faces, m.vertices[:, :2], m.faces).seam_edges().shape == (0, 2)


def test_vertex_uv_field_maps():
    m = cylindrical_uv(midgut_mesh(1))
    u2v = m.uv_to_vertex()
    assert u2v.shape == (len(m.uv),) and u2v.min() >= 0
    np.testing.assert_array_equal(u2v[m.uv_faces], m.faces)
    v2u = m.vertex_to_uv()
    np.testing.assert_array_equal(u2v[v2u], np.arange(m.n_vertices))
    field = m.vertices @ [1.0, -2.0, 0.5]
    on_uv = m.vertex_field_to_uv(field)
    np.testing.assert_array_equal(on_uv, field[u2v])
    np.testing.assert_allclose(m.uv_field_to_vertex(on_uv), field, rtol=1e-12)
    vec = m.vertex_field_to_uv(m.vertices)  # (k, 3) fields too
    assert vec.shape == (len(m.uv), 3)
    # averaging over the UV copies of a seam vertex
    uvf = np.zeros(len(m.uv))
    uvf[m.uv[:, 0] >= 1.0] = 2.0
    back = m.uv_field_to_vertex(uvf)
    assert back.max() <= 2.0 and np.any((back > 0) & (back < 2))
    with pytest.raises(ValueError, match="no UV"):
        midgut_mesh(1).uv_to_vertex()


def test_unused_uv_vertices_map_to_minus_one_and_nan():
    m = Mesh(np.eye(3), [[0, 1, 2]], uv=np.zeros((4, 2)), uv_faces=[[0, 1, 2]])
    np.testing.assert_array_equal(m.uv_to_vertex(), [0, 1, 2, -1])
    out = m.vertex_field_to_uv(np.array([1.0, 2.0, 3.0]))
    assert np.isnan(out[3]) and out[:3].tolist() == [1.0, 2.0, 3.0]
