"""Tests of maps to disk, annulus and sphere, stereographic projection and Moebius maps."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from tissuecarto import read_mesh
from tissuecarto.datasets import midgut_mesh
from tissuecarto.geometry import face_areas, signed_areas_2d
from tissuecarto.parametrize import (
    center_disk,
    center_sphere,
    map_to_annulus,
    map_to_disk,
    map_to_sphere,
    moebius_disk,
    moebius_sphere,
    rotation_between,
    sphere_coverage,
    sphere_orientations,
    stereographic_to_plane,
    stereographic_to_sphere,
)
from tissuecarto.synthetic import cylinder, ellipsoid, icosphere, plane_patch

SHARED = Path(__file__).parents[1].parent / "shared" / "data" / "midgut"


def _unit(n, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _face_centroid_mean(points, faces, weights):
    c = points[faces].mean(axis=1)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    return (weights / weights.sum()) @ c


def _conformal_distortion(v3, v2, f):
    """Per-face ratio of the singular values of the map's Jacobian (1 = conformal)."""
    def frames(p):
        a, b, c = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
        e1, e2 = b - a, c - a
        x = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
        y = np.cross(np.cross(e1, e2), x)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        return np.stack([np.stack([(e1 * x).sum(1), (e1 * y).sum(1)], 1),
                         np.stack([(e2 * x).sum(1), (e2 * y).sum(1)], 1)], 2)
    j = frames(v2) @ np.linalg.inv(frames(v3))
    s = np.linalg.svd(j, compute_uv=False)
    return s[:, 0] / s[:, 1]


# --- stereographic projection and Moebius maps -------------------------------------------------

def test_stereographic_round_trip_and_landmarks():
    p = _unit(500)
    p = p[p[:, 2] < 0.99]
    np.testing.assert_allclose(stereographic_to_sphere(stereographic_to_plane(p)), p, atol=1e-12)
    w = stereographic_to_plane(np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    np.testing.assert_allclose(w, [[0, 0], [1, 0], [0, -1]], atol=1e-15)
    q = stereographic_to_sphere(np.random.default_rng(1).normal(size=(100, 2)) * 5)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)


def test_moebius_sphere_maps_sphere_to_itself_and_inverts():
    p = _unit(400, 2)
    c = np.array([0.3, -0.2, 0.5])
    q = moebius_sphere(p, c)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(moebius_sphere(q, -c), p, atol=1e-10)  # T_c^-1 = T_-c
    with pytest.raises(ValueError, match="< 1"):
        moebius_sphere(p, [1.0, 0.0, 0.0])


def test_moebius_sphere_is_conformal_and_orientation_preserving():
    s = icosphere(1.0, 4)
    q = moebius_sphere(s.vertices, np.array([0.2, 0.4, -0.3]))
    assert np.all(sphere_orientations(q, s.faces) > 0)
    qc = _conformal_distortion(s.vertices, q, s.faces)
    assert np.percentile(qc, 99) < 1.1  # discretization error of linear triangles only


def test_moebius_disk_sends_a_to_origin_and_keeps_the_disk():
    rng = np.random.default_rng(3)
    r = np.sqrt(rng.random(300))
    t = rng.random(300) * 2 * np.pi
    z = np.column_stack([r * np.cos(t), r * np.sin(t)])
    a = 0.4 - 0.3j
    w = moebius_disk(np.vstack([z, [[a.real, a.imag]]]), a, angle=0.7)
    assert np.all(np.linalg.norm(w, axis=1) <= 1 + 1e-12)
    np.testing.assert_allclose(w[-1], 0.0, atol=1e-15)
    circ = np.column_stack([np.cos(t), np.sin(t)])
    np.testing.assert_allclose(np.linalg.norm(moebius_disk(circ, a), axis=1), 1.0, atol=1e-12)


def test_center_sphere_moves_the_weighted_centroid_to_the_origin():
    s = icosphere(1.0, 3)
    p = moebius_sphere(s.vertices, np.array([0.0, 0.5, 0.3]))  # decentre
    w = face_areas(s.vertices, s.faces)
    assert np.linalg.norm(_face_centroid_mean(p, s.faces, w)) > 0.2
    q, it = center_sphere(p, s.faces, weights=w, tol=1e-8)
    assert np.linalg.norm(_face_centroid_mean(q, s.faces, w)) < 1e-8
    assert it > 0
    # centring undoes the Moebius map up to a rotation: distances to the original agree
    r = np.linalg.svd(q.T @ s.vertices)
    rot = r[0] @ r[2]
    assert np.max(np.linalg.norm(s.vertices @ rot.T - q, axis=1)) < 1e-6


def test_center_disk():
    pl = plane_patch((40.0, 40.0), 2.0)
    dm = map_to_disk(pl)
    z = moebius_disk(dm.uv, 0.5 + 0.2j)
    q, _ = center_disk(z, pl.faces, weights=pl.face_areas, tol=1e-9)
    c = (pl.face_areas / pl.area) @ q[pl.faces].mean(axis=1)
    assert np.linalg.norm(c) < 1e-9


def test_rotation_between():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-2.0, 0.5, 1.0])
    r = rotation_between(a, b)
    np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    r2 = rotation_between(a, -a)
    np.testing.assert_allclose(r2 @ a, -a, atol=1e-12)


# --- sphere -------------------------------------------------------------------------------------

def _check_bijective_sphere(mesh, sm):
    orient = sphere_orientations(sm.points, mesh.faces)
    assert sm.n_flipped == 0
    assert np.all(orient > 0)
    assert sm.coverage == pytest.approx(1.0, abs=1e-9)  # total signed solid angle = 4π
    np.testing.assert_allclose(np.linalg.norm(sm.points, axis=1), 1.0, atol=1e-12)
    # centred: the surface's area has its centre of mass at the origin
    assert np.linalg.norm(_face_centroid_mean(sm.points, mesh.faces, mesh.face_areas)) < 1e-5


def test_sphere_map_of_an_ellipsoid_is_bijective_and_conformal():
    e = ellipsoid((45.0, 25.0, 20.0), 4)
    sm = map_to_sphere(e)
    _check_bijective_sphere(e, sm)
    qc = _conformal_distortion(e.vertices, sm.points, e.faces)
    assert np.median(qc) < 1.1 and np.percentile(qc, 99) < 1.3


def test_sphere_map_of_a_round_sphere_is_a_rotation():
    s = icosphere(7.0, 3)
    sm = map_to_sphere(s)
    u = s.vertices / 7.0
    r = np.linalg.svd(sm.points.T @ u)
    rot = r[0] @ r[2]
    assert np.max(np.linalg.norm(u @ rot.T - sm.points, axis=1)) < 3e-2


def test_sphere_map_of_the_embedded_midgut_is_bijective():
    m = midgut_mesh(1)
    _check_bijective_sphere(m, map_to_sphere(m))


@pytest.mark.skipif(not SHARED.exists(), reason="needs ../shared/data/midgut (full resolution)")
def test_sphere_map_of_a_full_resolution_midgut_frame_is_bijective():
    m = read_mesh(SHARED / "mesh_20.obj")
    _check_bijective_sphere(m, map_to_sphere(m))


def test_sphere_map_tutte_is_bijective():
    e = ellipsoid((30.0, 20.0, 12.0), 3)
    sm = map_to_sphere(e, method="tutte")
    _check_bijective_sphere(e, sm)


def test_sphere_map_rejects_other_topologies():
    with pytest.raises(ValueError, match="not closed genus 0"):
        map_to_sphere(cylinder(5.0, 20.0, 2.0))
    with pytest.raises(ValueError, match="method"):
        map_to_sphere(icosphere(1.0, 1), method="nope")


def test_sphere_coverage_counts_double_cover():
    s = icosphere(1.0, 2)
    assert sphere_coverage(s.vertices, s.faces) == pytest.approx(1.0, abs=1e-12)
    assert sphere_coverage(s.vertices, s.faces[:, ::-1]) == pytest.approx(-1.0, abs=1e-12)
    both = np.vstack([s.faces, s.faces])
    assert sphere_coverage(s.vertices, both) == pytest.approx(2.0, abs=1e-12)


# --- disk ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["harmonic", "tutte"])
def test_disk_map_boundary_on_circle_and_bijective(method):
    pl = plane_patch((30.0, 20.0), 1.5)
    dm = map_to_disk(pl, method=method)
    assert dm.n_flipped == 0
    np.testing.assert_allclose(np.linalg.norm(dm.uv[dm.boundary], axis=1), 1.0, atol=1e-12)
    inner = np.setdiff1d(np.arange(pl.n_vertices), dm.boundary)
    assert np.all(np.linalg.norm(dm.uv[inner], axis=1) < 1.0)
    assert np.all(signed_areas_2d(dm.uv, pl.faces) > 0)
    # arc-length spacing on the circle
    b = pl.vertices[dm.boundary]
    seg3 = np.linalg.norm(b - np.roll(b, -1, axis=0), axis=1)
    ang = np.mod(np.diff(np.unwrap(np.arctan2(dm.uv[dm.boundary, 1], dm.uv[dm.boundary, 0]),
                                  ), append=np.nan), 2 * np.pi)[:-1]
    np.testing.assert_allclose(ang, 2 * np.pi * seg3[:-1] / seg3.sum(), atol=1e-9)


def test_harmonic_disk_map_of_a_round_planar_disk_is_nearly_the_identity():
    s = icosphere(1.0, 4)
    keep = np.all(s.vertices[s.faces][:, :, 2] <= 1e-9, axis=1)  # lower hemisphere
    hemi = s.submesh(keep)
    r = np.linalg.norm(hemi.vertices[:, :2], axis=1)
    # flatten the hemisphere radially onto the disk (a planar, round disk mesh)
    flat = hemi.with_vertices(np.column_stack([hemi.vertices[:, :2] / np.maximum(r, 1e-12)[:, None]
                                               * np.sin(np.arccos(-hemi.vertices[:, 2]))[:, None]
                                               , np.zeros(hemi.n_vertices)]))
    dm = map_to_disk(flat)
    x = flat.vertices[:, :2]
    u, _, vt = np.linalg.svd(dm.uv.T @ x)  # the map is defined up to a rotation
    diff = np.linalg.norm(dm.uv - x @ (u @ vt).T, axis=1)
    assert diff.max() < 0.02


def test_conformal_disk_map_of_a_planar_mesh_is_a_similarity():
    pl = plane_patch((30.0, 20.0), 2.0)
    dm = map_to_disk(pl, method="conformal")
    assert dm.n_flipped == 0
    assert np.max(np.linalg.norm(dm.uv, axis=1)) == pytest.approx(1.0)
    x = pl.vertices[:, :2] - pl.vertices[:, :2].mean(axis=0)
    y = dm.uv - dm.uv.mean(axis=0)
    # best similarity y ~ s R x
    u, sv, vt = np.linalg.svd(y.T @ x)
    rot = u @ vt
    scale = sv.sum() / np.sum(x * x)
    assert np.max(np.linalg.norm(y - scale * x @ rot.T, axis=1)) < 1e-8


def test_disk_map_needs_a_boundary():
    with pytest.raises(ValueError, match="no boundary"):
        map_to_disk(icosphere(1.0, 1))


# --- annulus ------------------------------------------------------------------------------------

def test_annulus_map_of_a_round_tube():
    radius, length = 8.0, 50.0
    cy = cylinder(radius, length, 1.0)
    am = map_to_annulus(cy)
    assert am.n_flipped == 0
    assert am.modulus == pytest.approx(length / (2 * np.pi * radius), rel=0.02)
    assert am.inner_radius == pytest.approx(np.exp(-2 * np.pi * am.modulus), rel=1e-9)
    b0, b1 = am.boundaries
    np.testing.assert_allclose(np.linalg.norm(am.uv[b0], axis=1), am.inner_radius, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(am.uv[b1], axis=1), 1.0, atol=1e-9)
    # s is the axial coordinate, theta the angle up to a constant offset
    x = (cy.vertices[:, 0] - cy.vertices[:, 0].min()) / length
    s = am.strip[:, 0]
    assert np.max(np.abs(np.minimum(np.abs(s - x), np.abs(s - (1 - x))))) < 0.01
    ang = np.arctan2(cy.vertices[:, 2], cy.vertices[:, 1])
    d = np.angle(np.exp(1j * (am.strip[:, 1] - ang)))
    spread = np.angle(np.exp(1j * (d - d[0])))
    assert np.max(np.abs(spread)) < 0.02 or np.max(np.abs(np.angle(np.exp(
        1j * (am.strip[:, 1] + ang - am.strip[0, 1] - ang[0]))))) < 0.02
    assert np.all(signed_areas_2d(am.uv, cy.faces) > 0)


def test_annulus_map_needs_two_boundaries():
    with pytest.raises(ValueError, match="2 boundary loops"):
        map_to_annulus(plane_patch((10.0, 10.0), 2.0))


def test_flipped_maps_warn():
    from tissuecarto.parametrize import ParametrizationWarning, _warn_flips

    with pytest.warns(ParametrizationWarning, match="3 of 10"):
        _warn_flips(3, 10, "test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _warn_flips(0, 10, "test")
