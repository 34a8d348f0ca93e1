"""Following the tissue through the volume (tissuecarto.image.tracking): a 3D registration of
the frames' images carries the wrap where geometry alone cannot see the motion."""

from __future__ import annotations

import numpy as np
import pytest

from tissuecarto.core.geometry import SurfaceLocator
from tissuecarto.image.tracking import track_in_volume
from tissuecarto.io.volumes import Volume
from tissuecarto.synthetic import Rigid, synthetic_movie


@pytest.fixture(scope="module")
def turning_sphere():
    # a sphere turning about z by 8 degrees between the frames (about 2.8 voxels at the
    # equator): the surface does not change, only the spots on it move
    return synthetic_movie(shape="sphere", deformation=[Rigid(axis=(0, 0, 1), angle=8.0)],
                           n_frames=2, n_vertices=1500, channels=("spots",), n_spots=300,
                           voxel_size=(1.0, 1.0, 1.0), seed=3)


def _truth(mv):
    """(n, 3) µm: where frame 1 really has the keyframe's vertices' material."""
    key = mv.meshes[0]
    return mv.positions(mv.material_points(key.vertices, 0), 1)


def _errors(mv, mesh):
    return np.linalg.norm(mesh.vertices - _truth(mv), axis=1)


def _volumes(mv):
    return [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]


def _on_surface(mesh, target):
    """The best geometric wrap: ``mesh``'s vertices put on ``target`` (nearest points)."""
    return mesh.with_vertices(SurfaceLocator(target.vertices, target.faces).query(
        mesh.vertices)[2])


def test_tracking_follows_a_turn_that_the_surface_cannot_show(turning_sphere):
    mv = turning_sphere
    key = mv.meshes[0]
    vols = _volumes(mv)
    target = mv.reference_mesh(1)
    # the best geometric wrap: the keyframe itself, on the (unchanged) surface
    start = _on_surface(key, target)
    err0 = _errors(mv, start)
    out, rep = track_in_volume(start, vols[1], key, vols[0], target)
    err1 = _errors(mv, out)
    assert np.median(err0) > 3.0  # the turn's chord: measured 3.62 / 4.18 µm (1 µm voxels)
    assert rep["kept"] and rep["mismatch_end"] < rep["mismatch_start"]
    # measured 0.072 / 0.23 µm
    assert np.median(err1) < 0.1 * np.median(err0), (np.median(err0), np.median(err1))
    assert np.percentile(err1, 95) < 0.15 * np.percentile(err0, 95)
    # on the target, same connectivity and UV map
    d = SurfaceLocator(target.vertices, target.faces).query(out.vertices)[0]
    assert np.abs(d).max() < 1e-6
    assert np.array_equal(out.faces, key.faces) and out.uv is key.uv


def test_tracking_keeps_a_right_wrap_and_refuses_a_worse_one(turning_sphere):
    mv = turning_sphere
    key = mv.meshes[0]
    vol0 = Volume(mv.volumes[0], tuple(mv.voxel_size))
    # nothing moved: nothing may move (and the global turn is not adopted)
    out, rep = track_in_volume(key, vol0, key, vol0, key)
    assert np.linalg.norm(out.vertices - key.vertices, axis=1).max() < 0.3
    assert not rep["search"]["adopted"]
    # an image with no relation to the reference: whatever the flow finds, the wrap that
    # comes back never matches worse than the start
    noise = Volume(np.random.default_rng(0).random(mv.volumes[0].shape, dtype=np.float32),
                   tuple(mv.voxel_size))
    out, rep = track_in_volume(key, noise, key, vol0, key)
    assert (rep["mismatch_end"] < rep["mismatch_start"]) if rep["kept"] else (
        out is key and "did not lower" in rep["reason"])
    with pytest.raises(ValueError, match="same vertices"):
        track_in_volume(mv.meshes[1], vol0, key, vol0, key)


def test_a_big_volume_is_tracked_on_a_coarser_grid(turning_sphere):
    mv = turning_sphere
    key = mv.meshes[0]
    vols = _volumes(mv)
    target = mv.reference_mesh(1)
    out, rep = track_in_volume(key, vols[1], key, vols[0], target, max_voxels=60_000)
    assert rep["spacing_um"] > 1.5 and np.prod(rep["grid"]) <= 60_000
    # a 2.3 µm grid, still following the turn: measured 0.13 µm of 3.6
    assert np.median(_errors(mv, out)) < 0.1 * np.median(_errors(mv, key))


@pytest.fixture(scope="module")
def rolling_ellipsoid():
    # an ellipsoid (90 x 50 x 50 µm, round in cross-section) rolled about its long axis by
    # 30 degrees in one frame: the surface does not change, the spots slide 13 µm, about 21 px
    # of a 256-px cylindrical map
    return synthetic_movie(shape="ellipsoid", deformation=[Rigid(axis=(1, 0, 0), angle=30.0)],
                           n_frames=2, n_vertices=2000, channels=("spots",), n_spots=300,
                           voxel_size=(1.0, 1.0, 1.0), seed=3)


def _roll_px(a, b, grid=256):
    # the roll (px of a `grid`-px cylindrical map about the long axis, column 0) between two
    # point sets about the ellipsoid's axis through the origin
    ang = np.arctan2(b[:, 1], b[:, 2]) - np.arctan2(a[:, 1], a[:, 2])
    return np.abs((ang + np.pi) % (2 * np.pi) - np.pi) / (2 * np.pi) * grid


def test_a_slide_of_20_px_in_one_frame_is_captured(rolling_ellipsoid):
    mv = rolling_ellipsoid
    key = mv.meshes[0]
    vols = _volumes(mv)
    target = mv.reference_mesh(1)
    start = _on_surface(key, target)
    truth = _truth(mv)
    centre = key.vertices.mean(axis=0)
    # the warm start is the whole slide away: >= 20 px on the map (measured 21.3)
    assert np.median(_roll_px(start.vertices - centre, truth - centre)) >= 20.0
    err0 = _errors(mv, start)
    out, rep = track_in_volume(start, vols[1], key, vols[0], target, max_voxels=150_000)
    err1 = _errors(mv, out)
    # the global turn found the roll and the flow refined it; voxels are 1 µm, the grid
    # 1.57 µm. Measured: 11.6 / 12.9 µm -> 0.08 / 0.20 µm (the flow alone: 11.5 / 17.0)
    assert rep["search"]["adopted"] and rep["kept"]
    assert abs(np.linalg.norm(rep["search"]["rotvec_deg"]) - 30.0) < 3.0
    assert np.median(err0) > 10.0
    assert np.median(err1) <= 0.5 and np.percentile(err1, 95) <= 1.5, (
        np.median(err1), np.percentile(err1, 95))
    # without the global step the flow alone does not capture it
    out_local, _ = track_in_volume(start, vols[1], key, vols[0], target, max_voxels=150_000,
                                   search=False)
    assert np.median(_errors(mv, out_local)) > 5.0


# --------------------------------------------------------------------------------------------
# anisotropic voxels: the published organoid stack (6.7 µm planes against 3.4 µm pixels)
# --------------------------------------------------------------------------------------------

def test_tracking_follows_a_turn_in_an_anisotropic_real_stack():
    truth = pytest.importorskip("tissuecarto.synthetic.truth")
    try:
        vol, vs = truth.load_organoid(z_step=2)
    except FileNotFoundError as exc:
        pytest.skip(f"needs ../shared/data/real (the organoid stack): {exc}")
    assert vs[0] > 1.9 * vs[1]  # every other plane: anisotropic voxels
    # the organoid is a flat disk, nearly round in the image plane (321 x 306 µm): a turn
    # about z is almost invisible to the surface, only the cell outlines show it
    mv = truth.truth_movie("turn", n_frames=2, rate=6.0, volume=vol, voxel_size=vs,
                           long_axis=1, pad=(3, 8, 8))
    vols = _volumes(mv)
    key, target = mv.keyframe, mv.meshes[1]
    start = _on_surface(key, target)
    true = mv.forward(key.vertices, 1)
    err0 = np.linalg.norm(start.vertices - true, axis=1)
    out, rep = track_in_volume(start, vols[1], key, vols[0], target)
    err1 = np.linalg.norm(out.vertices - true, axis=1)
    # the working grid has the coarsest voxel side (the planes' spacing)
    assert rep["spacing_um"] == pytest.approx(vs[0], rel=1e-6)
    assert rep["kept"]
    # measured: 11.5 / 16.3 µm -> 1.93 / 6.56 µm median / p95, 0.29 / 0.98 of a 6.7 µm voxel
    assert np.median(err0) > 8.0
    assert np.median(err1) < 0.5 * vs[0], (np.median(err0), np.median(err1))
    assert np.percentile(err1, 95) < 1.5 * vs[0]
