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
    assert np.median(err1) < 0.1  # measured 0.048 µm
    assert err1.max() < 0.3  # measured 0.18 µm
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
