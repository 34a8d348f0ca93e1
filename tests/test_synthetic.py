"""Tests of synthetic movies: shapes, deformations, remeshing, rendering and ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tissuecarto.mesh import Mesh
from tissuecarto.synthetic import (
    Bend,
    Constriction,
    Growth,
    Rigid,
    correspondence_error,
    cylinder,
    ellipsoid,
    icosphere,
    plane_patch,
    render_volume,
    synthetic_movie,
    uv_drift,
)


def _signed_volume(m: Mesh) -> float:
    a, b, c = (m.vertices[m.faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.fixture(scope="module")
def small_movie():
    return synthetic_movie(shape=ellipsoid((30.0, 18.0, 18.0), subdivisions=4),
                           deformation="moderate", n_frames=4, n_vertices=700, n_spots=60,
                           seed=3)


def test_icosphere_counts_radius_orientation():
    s = icosphere(7.0, 3)
    assert s.n_vertices == 10 * 4**3 + 2
    assert np.allclose(np.linalg.norm(s.vertices, axis=1), 7.0)
    assert s.is_closed() and s.genus() == 0
    # outward orientation: positive enclosed volume, below the sphere's 4/3 pi r^3
    v = _signed_volume(s)
    assert 0.95 * (4 / 3) * math.pi * 7.0**3 < v < (4 / 3) * math.pi * 7.0**3


def test_open_shapes_have_expected_boundaries():
    assert len(cylinder(5.0, 20.0, 1.0).boundary_loops()) == 2
    assert len(plane_patch((10.0, 6.0), 1.0).boundary_loops()) == 1
    c = cylinder(5.0, 20.0, 1.0)
    assert np.allclose(np.linalg.norm(c.vertices[:, 1:], axis=1), 5.0)
    # outward normals on the tube
    n = c.face_normals
    centre = c.vertices[c.faces].mean(axis=1)
    radial = centre.copy()
    radial[:, 0] = 0
    assert np.all(np.einsum("ij,ij->i", n, radial) > 0)


def test_deformations_identity_at_time_zero_and_properties():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3)) * 10
    for d in (Rigid(), Growth(), Constriction(), Bend()):
        assert np.allclose(d(x, 0.0), x)
    # rigid keeps distances
    y = Rigid(axis=(1, 2, 3), angle=70, translation=(1, 2, 3))(x, 0.7)
    assert np.allclose(np.linalg.norm(y[1:] - y[:-1], axis=1),
                       np.linalg.norm(x[1:] - x[:-1], axis=1))
    # bending keeps arc length along the axis and moves the axis onto a circle of radius 1/k
    t = np.linspace(-30, 30, 601)
    axis = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])
    b = Bend(curvature=1 / 25.0)(axis, 1.0)
    assert np.isclose(np.linalg.norm(np.diff(b, axis=0), axis=1).sum(), 60.0, rtol=1e-4)
    assert np.allclose(np.linalg.norm(b - [0, 0, 25.0], axis=1), 25.0)
    # constriction shrinks radius at its centre by the depth, not far away
    ring = np.array([[0.0, 10.0, 0.0], [100.0, 10.0, 0.0]])
    c = Constriction(position=0.0, width=5.0, depth=0.4)(ring, 1.0)
    assert np.isclose(c[0, 1], 6.0) and np.isclose(c[1, 1], 10.0)
    assert np.allclose(Growth((2.0, 1.0, 0.5))(np.ones((1, 3)), 0.5), [[1.5, 1.0, 0.75]])


def test_frames_are_remeshed_independently_and_inside_volume(small_movie):
    m = small_movie
    assert len(m.meshes) == 4 and len(m.volumes) == 4
    shape = np.array(m.volume_shape)
    for mesh in m.meshes:
        assert mesh.is_closed() and mesh.genus() == 0
        q = mesh.vertices / m.voxel_size
        assert np.all(q >= 0) and np.all(q <= shape - 1)
        assert 400 < mesh.n_vertices < 1100
    # frames share no vertex: frame 0's vertices are not on frame 1's vertices
    d, _ = cKDTree(m.meshes[1].vertices).query(m.meshes[0].vertices)
    assert np.median(d) > 0.1
    # every frame mesh lies on the exact deformed reference surface
    from tissuecarto.geometry import SurfaceLocator

    for t, mesh in enumerate(m.meshes):
        dist = SurfaceLocator(m.reference_vertices[t], m.reference.faces).distance(mesh.vertices)
        assert dist.max() < 0.5


def test_ground_truth_map_round_trip_and_rigid_case():
    mv = synthetic_movie(shape=icosphere(15.0, 3), deformation=[Rigid((0, 0, 1), 90.0)],
                         n_frames=3, n_vertices=300, render=False, seed=1)
    pts = mv.meshes[0].vertices
    back = mv.ground_truth_map(mv.ground_truth_map(pts, 0, 2), 2, 0)
    assert np.abs(back - pts).max() < 0.05  # a frame vertex is within chord error of R_0
    # rotation by 90 degrees about z through the rest centre, then the common offset
    centre = mv.offset
    fwd = mv.ground_truth_map(pts, 0, 2) - centre
    rel = pts - centre
    expect = np.column_stack([-rel[:, 1], rel[:, 0], rel[:, 2]])
    assert np.abs(fwd - expect).max() < 0.3


def test_render_volume_spot_centroid_is_exact():
    vs = np.array([2.0, 1.0, 1.0])
    centre = np.array([[20.3, 15.7, 16.2]])
    vol = render_volume({"spots": (centre, np.ones(1), 1.0)}, (20, 32, 32), vs, noise=0.0,
                        background=0.0)
    assert vol.shape == (1, 20, 32, 32) and vol.dtype == np.float32
    assert np.isclose(vol.max(), 1.0)
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in vol.shape[1:]], indexing="ij"), -1)
    w = vol[0].astype(np.float64)
    c = (grid * w[..., None]).reshape(-1, 3).sum(0) / w.sum() * vs
    assert np.allclose(c, centre[0], atol=1e-3)


def test_spots_visible_in_volume(small_movie):
    m = small_movie
    vol = m.volumes[2][m.channels.index("spots")]
    idx = np.round(m.spot_positions(2) / m.voxel_size).astype(int)
    at_spots = vol[tuple(idx.T)]
    assert np.median(at_spots) > 0.4 > 3 * np.median(vol)


def test_correspondence_error_and_drift_zero_for_exact_wraps(small_movie):
    m = small_movie
    rest = m.reference.vertices
    uv = (rest[:, :2] - rest[:, :2].min(0)) / np.ptp(rest[:, :2], axis=0)
    exact = [m.reference_mesh(t).replace(uv=uv, uv_faces=m.reference.faces)
             for t in range(m.n_frames)]
    err = correspondence_error(exact, m)
    assert err.shape == (4, m.reference.n_vertices) and err.max() < 1e-9
    drift = uv_drift(exact, m, grid=512)
    assert drift.max < 1e-6
    # carrying the frame-0 mesh unchanged through a deforming movie: real drift
    fixed = [exact[0]] * m.n_frames
    bad = uv_drift(fixed, m, grid=512)
    assert bad.median > 1.0 and bad.pairwise_median[0, 3] > bad.pairwise_median[0, 1]
    assert correspondence_error(fixed, m)[3].mean() > 1.0


def test_write_movie_files(tmp_path, small_movie):
    import tifffile

    from tissuecarto.io import read_mesh

    out = small_movie.write(tmp_path)
    assert len(out["meshes"]) == 4 and len(out["volumes"]) == 4
    with tifffile.TiffFile(out["volumes"][1]) as tf:
        arr = tf.asarray()
        assert tf.imagej_metadata["spacing"] == pytest.approx(small_movie.voxel_size[0])
    assert arr.shape == (small_movie.volume_shape[0], 2) + small_movie.volume_shape[1:]
    np.testing.assert_array_equal(arr.transpose(1, 0, 2, 3), small_movie.volumes[1])
    back = read_mesh(out["meshes"][2])
    np.testing.assert_allclose(back.vertices, small_movie.meshes[2].vertices)
    assert not list(tmp_path.rglob("*.part*"))


def test_egg_is_closed_and_asymmetric():
    from tissuecarto.synthetic import egg

    e = egg(subdivisions=3)
    assert e.is_closed() and e.genus() == 0 and _signed_volume(e) > 0
    v = e.vertices - e.vertices.mean(0)
    # no half-turn about the long axis maps it onto itself (an ellipsoid's would)
    turned = v * [1, -1, -1]
    d, _ = cKDTree(v).query(turned)
    assert d.max() > 3.0


def test_ground_truth_round_trip_and_movie_folder(tmp_path, small_movie):
    from tissuecarto.config import load_config
    from tissuecarto.synthetic import load_ground_truth, save_ground_truth, write_synthetic_movie

    p = save_ground_truth(small_movie, tmp_path / "gt.npz")
    back = load_ground_truth(p, small_movie.meshes)
    pts = small_movie.meshes[1].vertices[:50]
    np.testing.assert_allclose(back.ground_truth_map(pts, 1, 3),
                               small_movie.ground_truth_map(pts, 1, 3))
    np.testing.assert_array_equal(back.spot_positions(2), small_movie.spot_positions(2))
    toml = write_synthetic_movie(tmp_path / "mv", movie=small_movie, regime="moebius", grid=64)
    cfg = load_config(toml)
    assert cfg.times == [0, 1, 2, 3] and cfg.regime == "moebius" and cfg.grid == 64
    key = __import__("tissuecarto").read_mesh(cfg.keyframes[0].mesh)
    assert key.has_uv and key.n_vertices == small_movie.meshes[0].n_vertices


def test_well_mapped_excludes_the_poles_of_a_cylindrical_map(small_movie):
    from tissuecarto.synthetic import keyframe_uv, well_mapped

    key = keyframe_uv(small_movie, 0)
    ok = well_mapped(small_movie.spots, small_movie, key, max_stretch=1.5)
    x = small_movie.spot_positions(0)[:, 0]
    x = (x - x.min()) / np.ptp(x)
    assert 0 < ok.sum() < len(ok)
    # the excluded points are near the ends of the long axis (the poles of the map)
    assert np.all(np.abs(x[~ok] - 0.5) > np.median(np.abs(x[ok] - 0.5)))


def test_uv_stretch_of_a_scaled_planar_map():
    from tissuecarto.synthetic import uv_stretch

    p = plane_patch((10.0, 6.0), 1.0)
    uv = p.vertices[:, :2] * [0.1, 0.05]  # 0.1 per µm along x, 0.05 along y
    s = uv_stretch(p.replace(uv=uv, uv_faces=p.faces))
    np.testing.assert_allclose(s, 0.1)


def test_uv_drift_across_the_seam_of_a_cylindrical_map():
    # a static movie whose second "wrap" is the first turned by 0.2 degrees about the map's
    # axis: every point moves by 0.2 / 360 of the circumference, about 0.3 px at grid 512,
    # also the points that the turn carries across the seam (the map compresses its last
    # strip, so its two sides are not exactly 1 apart in u)
    from tissuecarto.synthetic import MaterialPoints, _seam_period, keyframe_uv

    mv = synthetic_movie(shape=ellipsoid((30.0, 18.0, 18.0), subdivisions=4),
                         deformation="static", n_frames=2, n_vertices=900, render=False, seed=1)
    key = keyframe_uv(mv, 0)
    a = math.radians(0.2)
    c = key.vertices.mean(axis=0)
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    turned = key.with_vertices((key.vertices - c) @ rot.T + c)
    ref = mv.reference
    dense = MaterialPoints(np.arange(ref.n_faces), np.full((ref.n_faces, 3), 1 / 3))
    drift = uv_drift([key, turned], mv, grid=512, material=dense, periodic=(True, False))
    period = _seam_period(key, 0, np.array([0.5]))
    assert 0.9 < period[0] < 1.0  # the compressed seam strip
    assert drift.median < 0.5 and drift.max < 1.5
    # measured the plain way round (period 1), the seam points jump by the compression
    uv = drift.uv
    du = np.abs((uv[1, :, 0] - uv[0, :, 0] + 0.5) % 1.0 - 0.5) * 511
    assert du.max() > 5.0
