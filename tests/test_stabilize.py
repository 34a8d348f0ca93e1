import numpy as np
import pytest

from tissuecarto.io.volumes import Volume
from tissuecarto.stabilize import align_to_pattern
from tissuecarto.synthetic import Rigid, synthetic_movie


@pytest.fixture(scope="module")
def turning_sphere():
    # a sphere turning about z by 2 degrees between the frames (~1 µm at the equator): no
    # surface-based method can see that motion, only the pattern of spots on it
    return synthetic_movie(shape="sphere", deformation=[Rigid(axis=(0, 0, 1), angle=2.0)],
                           n_frames=2, n_vertices=1500, channels=("spots",), n_spots=150,
                           seed=1)


def test_align_to_pattern_recovers_motion_along_the_surface(turning_sphere):
    mv = turning_sphere
    key = mv.meshes[0]
    mat = mv.material_points(key.vertices, 0)
    truth = mv.positions(mat, 1)
    vols = [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]
    # the surface does not move: the best geometric wrap of frame 1 is the keyframe itself
    start = key.with_vertices(mv.positions(mat, 0))
    err0 = np.linalg.norm(start.vertices - truth, axis=1)
    target = mv.reference_mesh(1)
    out, rep = align_to_pattern(start, vols[1], key, vols[0], target)
    err1 = np.linalg.norm(out.vertices - truth, axis=1)
    assert np.median(err0) > 0.85  # measured 0.91 µm
    # measured 0.081 / 0.19 µm (one gain per channel: 0.048 / 0.18 µm; the local gains
    # take a little of the spots' own contrast for brightness)
    assert np.median(err1) < 0.1
    assert err1.max() < 0.3
    assert rep["residual_end"] < rep["residual_start"]
    assert np.array_equal(out.faces, key.faces)
    # still on the target surface
    from tissuecarto.geometry import SurfaceLocator
    d, *_ = SurfaceLocator(target.vertices, target.faces).query(out.vertices)
    assert np.max(np.abs(d)) < 1e-6


def test_align_to_pattern_keeps_still_where_nothing_moved(turning_sphere):
    mv = turning_sphere
    key = mv.meshes[0]
    vol = Volume(mv.volumes[0], tuple(mv.voxel_size))
    out, _ = align_to_pattern(key, vol, key, vol, key)
    assert np.linalg.norm(out.vertices - key.vertices, axis=1).max() < 0.05
    with pytest.raises(ValueError, match="same vertices and faces"):
        align_to_pattern(key, vol, mv.meshes[1], vol, key)


def test_align_to_pattern_takes_a_brightness_gradient_for_brightness(turning_sphere):
    # the same image, 60% brighter on one side than on the other (a compressed fluorescent
    # sheet, uneven bleaching): nothing moved, so nothing may slide
    mv = turning_sphere
    key = mv.meshes[0]
    vs = tuple(mv.voxel_size)
    data = mv.volumes[0]
    x = np.arange(data.shape[3], dtype=np.float32)
    ramp = 1.0 + 0.6 * (x - x.mean()) / np.ptp(x)
    bright = Volume(data * ramp[None, None, None, :], vs)
    ref = Volume(data, vs)
    moved, gains = {}, {}
    for name, ell in (("local", 8.0), ("global", None)):
        out, rep = align_to_pattern(key, bright, key, ref, key, intensity_smoothness=ell)
        moved[name] = np.linalg.norm(out.vertices - key.vertices, axis=1)
        gains[name] = rep["gain_range"]
    lo, hi = gains["local"]
    assert lo < 0.9 and hi > 1.1  # the local gain follows the ramp
    # measured: slide median 0.007 / max 0.012 µm with local gains (0.83-1.30), median
    # 0.056 / max 0.28 µm with one gain per channel
    assert np.median(moved["local"]) < 0.5 * np.median(moved["global"])
    assert moved["local"].max() < 0.1


def test_carry_alignment_moves_a_wrap_by_its_neighbours_correction(turning_sphere):
    from tissuecarto.stabilize import carry_alignment

    mv = turning_sphere
    key = mv.meshes[0]
    mat = mv.material_points(key.vertices, 0)
    target = mv.reference_mesh(1)
    unaligned = key.with_vertices(mv.positions(mat, 0))
    aligned = key.with_vertices(mv.positions(mat, 1))  # what the pattern says
    # this frame's surface is where the neighbour's was (the sphere only turns), so carrying
    # the neighbour's correction over lands on the material
    out = carry_alignment(aligned, unaligned, unaligned, target)
    err = np.linalg.norm(out.vertices - aligned.vertices, axis=1)
    assert err.max() < 0.05  # measured 0.006 µm (the sphere's facets)
    assert np.array_equal(out.faces, key.faces)
    # no correction: the wrap stays where it is
    same = carry_alignment(unaligned, unaligned, aligned, target)
    assert np.linalg.norm(same.vertices - aligned.vertices, axis=1).max() < 0.05
    with pytest.raises(ValueError, match="same faces"):
        carry_alignment(aligned, mv.meshes[1], unaligned, target)


def test_pattern_mismatch_ranks_wraps_by_how_well_the_images_agree(turning_sphere):
    from tissuecarto.stabilize import pattern_mismatch

    mv = turning_sphere
    key = mv.meshes[0]
    mat = mv.material_points(key.vertices, 0)
    vols = [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]
    assert pattern_mismatch(key, vols[0], key, vols[0]) < 1e-6
    truth = key.with_vertices(mv.positions(mat, 1))
    still = key.with_vertices(mv.positions(mat, 0))  # ~0.9 µm behind the turning material
    good, bad = (pattern_mismatch(m, vols[1], key, vols[0]) for m in (truth, still))
    assert good < 0.5 * bad  # measured 0.086 vs 0.355


def test_align_on_control_points_matches_the_per_vertex_solve(turning_sphere):
    # the fields solved on control points 6 µm apart (a Galerkin reduction, samples at the
    # vertices and face centroids; 337 controls for 1292 vertices) against the per-vertex
    # solve: both recover the turn (measured median / max error 0.078 / 0.18 µm on the
    # controls, 0.081 / 0.19 µm per vertex)
    mv = turning_sphere
    key = mv.meshes[0]
    mat = mv.material_points(key.vertices, 0)
    truth = mv.positions(mat, 1)
    vols = [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]
    start = key.with_vertices(mv.positions(mat, 0))
    target = mv.reference_mesh(1)
    fine, rep_f = align_to_pattern(start, vols[1], key, vols[0], target, control_spacing=0)
    coarse, rep_c = align_to_pattern(start, vols[1], key, vols[0], target,
                                     control_spacing=6.0)
    assert rep_f["controls"] == key.n_vertices
    assert rep_c["controls"] < key.n_vertices / 3
    err_f = np.linalg.norm(fine.vertices - truth, axis=1)
    err_c = np.linalg.norm(coarse.vertices - truth, axis=1)
    assert np.median(err_c) < 0.1
    assert err_c.max() < 0.25
    assert np.median(err_c) < 1.2 * np.median(err_f)
    assert np.median(np.linalg.norm(fine.vertices - coarse.vertices, axis=1)) < 0.1
    with pytest.raises(ValueError, match="control_spacing"):
        align_to_pattern(start, vols[1], key, vols[0], target, control_spacing=-1.0)


def test_control_points_follow_the_area_not_the_vertex_count():
    from tissuecarto.stabilize import _control_points
    from tissuecarto.synthetic import icosphere

    counts = []
    for sub in (3, 5):
        x = np.asarray(icosphere(50.0, sub).vertices, dtype=np.float64)
        pr, ctrl = _control_points(x, 8.0)
        counts.append(pr.shape[1])
        assert pr.shape == (len(x), len(ctrl))
        # a partition of unity: constants are interpolated exactly
        assert np.allclose(np.asarray(pr.sum(axis=1)).ravel(), 1.0)
        # each vertex leans on controls near it
        rows = pr.tocoo()
        d = np.linalg.norm(x[rows.row] - ctrl[rows.col], axis=1)
        assert d[rows.data > 0].max() < 2.5 * 8.0
    # 16x the vertices, about the same controls
    assert 0.7 < counts[1] / counts[0] < 1.4
