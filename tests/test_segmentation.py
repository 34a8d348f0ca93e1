"""Tests of tissuecarto.segmentation: shared normalization, seeded active contours, meshing."""

from __future__ import annotations

import json
import sys

import igl
import numpy as np
import pytest
from scipy import ndimage as ndi

from tissuecarto import ConfigError, read_mesh
from tissuecarto.cli import main
from tissuecarto.geometry import SurfaceLocator
from tissuecarto.io.volumes import Volume
from tissuecarto.segmentation import (
    Segmentation,
    SegmentationError,
    TopologyWarning,
    iter_segment_movie,
    mesh_from_segmentation,
    movie_limits,
    normalize_movie,
    segment_frame,
    segment_movie,
    working_factors,
)
from tissuecarto.synthetic import synthetic_movie


# ------------------------------------------------------------------------------ helpers
def _voxel_error(mesh, truth, voxel_size) -> np.ndarray:
    """Distance of each mesh vertex to the true surface, in voxels along each axis: the
    displacement to the closest true point divided by the voxel size per axis."""
    _, _, cp, _ = SurfaceLocator(truth.vertices, truth.faces).query(mesh.vertices)
    return np.linalg.norm((mesh.vertices - cp) / np.asarray(voxel_size), axis=1)


def _render_solid(mesh, shape, voxel_size, psf=1.0, noise=0.1, seed=0) -> np.ndarray:
    """A filled object: the inside indicator (fast winding number at voxel centres) blurred by
    an isotropic Gaussian PSF of ``psf`` µm, plus Gaussian noise. The true surface is the
    0.5 level."""
    vs = np.asarray(voxel_size, dtype=np.float64)
    grids = np.meshgrid(*[np.arange(n) * v for n, v in zip(shape, vs)], indexing="ij")
    pts = np.stack([g.ravel() for g in grids], axis=1)
    w = igl.fast_winding_number(mesh.vertices, mesh.faces, pts).reshape(shape)
    img = ndi.gaussian_filter((w > 0.5).astype(np.float64), psf / vs)
    img += noise * np.random.default_rng(seed).standard_normal(shape)
    return img.astype(np.float32)


@pytest.fixture(scope="module")
def sheet_movie():
    """F's synthetic movie: a thin fluorescent sheet (uniform, no stripes), voxels (2, 1, 1)."""
    return synthetic_movie(n_frames=3, deformation="moderate", channels=("stripes",),
                           stripe_period=1e9, n_vertices=1500, seed=1)


@pytest.fixture(scope="module")
def solid_movie(sheet_movie):
    """Filled objects rendered from the same ground-truth surfaces."""
    vs = sheet_movie.voxel_size
    shape = sheet_movie.volume_shape
    vols = [_render_solid(sheet_movie.reference_mesh(t), shape, vs, seed=t)
            for t in range(sheet_movie.n_frames)]
    return sheet_movie, vols


# ------------------------------------------------------------------------------ working grid
def test_working_factors_budget_and_isotropy():
    assert working_factors((50, 60, 70), (1, 1, 1), 10**6) == (1, 1, 1)
    assert working_factors((50, 60, 70), (1, 1, 1), None) == (1, 1, 1)
    shape, vs = (200, 400, 250), (1.0, 0.25, 0.25)
    f = working_factors(shape, vs, 1_000_000)
    n = np.prod(-(-np.asarray(shape) // np.asarray(f)))
    assert n <= 1_000_000
    wvs = np.asarray(vs) * np.asarray(f)
    assert wvs.max() / wvs.min() < 1.6  # near-isotropic working voxels
    assert f[1] == f[2] and f[1] >= 4 * f[0] - 1


# ------------------------------------------------------------------------------ normalization
def test_movie_limits_are_shared_and_normalize_maps_them_to_unit_range():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 100, (20, 30, 30)).astype(np.float32)
    b = (2.0 * rng.uniform(0, 100, (20, 30, 30)) + 50).astype(np.float32)
    lim = movie_limits([a, b], (0.0, 1.0), voxel_size=1.0, samples_per_frame=10**6)
    assert lim.shape == (1, 2)
    assert lim[0, 0] == pytest.approx(min(a.min(), b.min()), abs=0.5)
    assert lim[0, 1] == pytest.approx(max(a.max(), b.max()), abs=0.5)
    shared = normalize_movie([a, b], (0.0, 1.0), voxel_size=1.0, samples_per_frame=10**6)
    per = normalize_movie([a, b], (0.0, 1.0), shared=False, voxel_size=1.0)
    # shared: one affine map for both frames, so intensity order across frames is kept
    x = np.float32(120.0)
    ya = (x - lim[0, 0]) / (lim[0, 1] - lim[0, 0])
    np.testing.assert_allclose(shared[0].metadata["normalized_limits"],
                               shared[1].metadata["normalized_limits"])
    assert shared[1].data.mean() > shared[0].data.mean() + 0.2
    assert 0 < ya < 1
    # per frame: each frame spans [0, 1] on its own
    for v in per:
        assert v.data.min() == pytest.approx(0.0, abs=1e-6)
        assert v.data.max() == pytest.approx(1.0, abs=1e-6)
    assert abs(per[1].data.mean() - per[0].data.mean()) < 0.05


def test_movie_limits_reject_mismatched_channels():
    a = np.zeros((2, 5, 5, 5), np.float32)
    b = np.zeros((3, 5, 5, 5), np.float32)
    with pytest.raises(ConfigError, match="channels"):
        movie_limits([a, b], voxel_size=1.0)


# ------------------------------------------------------------------------------ accuracy
def test_solid_movie_meshes_within_one_voxel_and_seeding_saves_iterations(solid_movie):
    movie, vols = solid_movie
    vs = movie.voxel_size
    vols = normalize_movie(vols, voxel_size=vs)  # shared limits, as segment_movie does
    fresh = [segment_frame(v, init="ellipsoid") for v in vols]
    seeded = segment_movie(vols, init="ellipsoid", normalize=None, progress=False)
    assert all(s.converged for s in fresh + seeded)
    assert seeded[0].iterations == fresh[0].iterations
    # each later frame, seeded by the previous one, needs fewer iterations than a fresh start
    for f, s in zip(fresh[1:], seeded[1:]):
        assert s.iterations < f.iterations
    for t, seg in enumerate(seeded):
        mesh = mesh_from_segmentation(seg)
        assert mesh.is_closed() and mesh.is_manifold() and mesh.genus() == 0
        err = _voxel_error(mesh, movie.reference_mesh(t), vs)
        assert np.percentile(err, 95) < 1.0
        # and the other way round: the true surface is covered by the mesh
        back = _voxel_error(movie.reference_mesh(t), mesh, vs)
        assert np.percentile(back, 95) < 1.0


def test_sheet_movie_midsurface_within_one_voxel(sheet_movie):
    vs = sheet_movie.voxel_size
    vols = [v for v in sheet_movie.volumes]
    segs = segment_movie(vols, vs, target="sheet", progress=False)
    for t, seg in enumerate(segs):
        assert seg.target == "sheet" and seg.converged
        mesh = mesh_from_segmentation(seg)
        assert mesh.is_closed() and mesh.genus() == 0
        err = _voxel_error(mesh, sheet_movie.reference_mesh(t), vs)
        assert np.percentile(err, 95) < 1.0
        # outward orientation: positive enclosed volume close to the truth's
        ref = sheet_movie.reference_mesh(t)
        vol = igl.volume(np.vstack([mesh.vertices, [0, 0, 0]]),
                         np.column_stack([mesh.faces, np.full(mesh.n_faces, mesh.n_vertices)]))
        true = igl.volume(np.vstack([ref.vertices, [0, 0, 0]]),
                          np.column_stack([ref.faces, np.full(ref.n_faces, ref.n_vertices)]))
        assert abs(vol.sum()) == pytest.approx(abs(true.sum()), rel=0.05)
        assert np.sign(vol.sum()) == np.sign(true.sum())


def test_working_grid_refinement_beats_coarse_mask(solid_movie):
    movie, vols = solid_movie
    vs = movie.voxel_size
    small = 40_000  # forces a coarse working grid
    coarse = segment_frame(vols[0], vs, max_voxels=small, refine=False)
    fine = segment_frame(vols[0], vs, max_voxels=small, refine=True)
    assert coarse.factors == fine.factors and max(fine.factors) > 1
    assert fine.mask.shape == vols[0].shape
    truth = movie.reference_mesh(0)
    e_coarse = np.percentile(_voxel_error(mesh_from_segmentation(coarse), truth, vs), 95)
    e_fine = np.percentile(_voxel_error(mesh_from_segmentation(fine), truth, vs), 95)
    assert e_fine < e_coarse
    assert e_fine < 1.0


def test_geodesic_active_contour_inflates_an_ellipsoid_seed(solid_movie):
    movie, vols = solid_movie
    vs = movie.voxel_size
    truth_mask = ndi.gaussian_filter(vols[0], 1.0) > 0.5
    seg = segment_frame(vols[0], vs, method="geodesic", init="ellipsoid", max_iter=150)
    assert seg.method == "geodesic" and seg.iterations > 5
    inter = np.logical_and(seg.mask, truth_mask).sum()
    dice = 2 * inter / (seg.mask.sum() + truth_mask.sum())
    assert dice > 0.9


def test_dark_foreground_equals_bright_of_inverted(solid_movie):
    movie, vols = solid_movie
    vs = movie.voxel_size
    a = segment_frame(vols[0], vs, init="threshold")
    b = segment_frame(1.0 - vols[0], vs, init="threshold", foreground="dark")
    np.testing.assert_array_equal(a.mask, b.mask)
    assert a.means[1] > a.means[0]  # inside brighter


# ------------------------------------------------------------------------------ meshing
def _ball(shape, centre, radius, voxel_size):
    g = np.meshgrid(*[np.arange(n) * v for n, v in zip(shape, voxel_size)], indexing="ij")
    return sum((gi - c) ** 2 for gi, c in zip(g, centre)) <= radius ** 2


def test_mesh_from_mask_sphere_properties():
    vs = (1.5, 0.5, 0.5)
    mask = _ball((30, 90, 90), (22.0, 22.0, 22.0), 15.0, vs)
    mesh = mesh_from_segmentation(mask, vs, edge_length=1.5, origin=(10.0, 0.0, 0.0))
    assert mesh.is_closed() and mesh.is_manifold() and mesh.genus() == 0
    r = np.linalg.norm(mesh.vertices - np.array([32.0, 22.0, 22.0]), axis=1)
    assert np.percentile(np.abs(r - 15.0), 95) < 0.5 * max(vs)
    # isotropic: edges close to the target length
    e = mesh.edges
    lengths = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    assert np.median(lengths) == pytest.approx(1.5, rel=0.25)
    # outward normals
    assert np.mean(np.einsum("ij,ij->i", mesh.vertex_normals,
                             mesh.vertices - [32.0, 22.0, 22.0]) > 0) > 0.99


def test_mesh_keeps_largest_component_and_fills_cavities():
    vs = (1.0, 1.0, 1.0)
    big = _ball((60, 60, 60), (30, 30, 30), 18.0, vs)
    cavity = _ball((60, 60, 60), (30, 30, 30), 6.0, vs)
    speck = _ball((60, 60, 60), (5, 5, 5), 3.0, vs)
    mesh = mesh_from_segmentation((big & ~cavity) | speck, vs, edge_length=2.0)
    assert len(np.unique(mesh.connected_components())) == 1
    r = np.linalg.norm(mesh.vertices - 30.0, axis=1)
    assert r.min() > 16.0  # neither the cavity's nor the speck's surface is kept


def test_mesh_genus_check_torus():
    vs = (1.0, 1.0, 1.0)
    g = np.meshgrid(*[np.arange(60.0)] * 3, indexing="ij")
    z, y, x = (gi - 30.0 for gi in g)
    torus = (np.sqrt(y ** 2 + x ** 2) - 18.0) ** 2 + z ** 2 <= 6.0 ** 2
    mesh = mesh_from_segmentation(torus, vs, genus=1)
    assert mesh.genus() == 1 and mesh.is_closed()
    with pytest.raises(SegmentationError, match="genus 1"):
        mesh_from_segmentation(torus, vs, genus=0)
    with pytest.warns(TopologyWarning, match="genus"):
        mesh_from_segmentation(torus, vs, genus=0, check="warn")


def test_mesh_without_pymeshlab_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pymeshlab", None)
    mask = _ball((30, 30, 30), (15, 15, 15), 8.0, (1, 1, 1))
    with pytest.raises(ConfigError, match="pymeshlab"):
        mesh_from_segmentation(mask, (1, 1, 1))
    mesh = mesh_from_segmentation(mask, (1, 1, 1), remesh=False)
    assert mesh.is_closed() and mesh.genus() == 0


def test_bad_inputs_raise_clear_errors():
    vol = np.zeros((10, 10, 10), np.float32)
    with pytest.raises(ConfigError, match="voxel_size"):
        segment_frame(vol)
    with pytest.raises(ConfigError, match="init"):
        segment_frame(vol, 1.0, init="nonsense")
    with pytest.raises(ConfigError, match="ellipsoid"):
        segment_frame(vol, 1.0, init="ellipsoid", target="sheet")
    with pytest.raises(ConfigError, match="init mask has shape"):
        segment_frame(vol, 1.0, init=np.ones((3, 3, 3), bool))
    with pytest.raises(SegmentationError, match="empty"):
        mesh_from_segmentation(np.zeros((5, 5, 5), bool), 1.0)
    with pytest.raises(ConfigError, match="voxel_size"):
        mesh_from_segmentation(np.ones((5, 5, 5), bool))
    with pytest.raises(ConfigError, match="method"):
        segment_frame(vol, 1.0, method="snake")


# ------------------------------------------------------------------------------ files and CLI
def test_ilastik_probability_maps_from_hdf5(tmp_path, solid_movie):
    h5py = pytest.importorskip("h5py")
    movie, vols = solid_movie
    vs = movie.voxel_size
    paths = []
    for t, v in enumerate(vols[:2]):
        p = np.clip(ndi.gaussian_filter(v, 0.7), 0, 1)
        arr = np.stack([1 - p, p], axis=-1).astype(np.float32)  # ilastik order zyxc
        path = tmp_path / f"prob_{t}.h5"
        with h5py.File(path, "w") as f:
            ds = f.create_dataset("exported_data", data=arr)
            ds.attrs["axistags"] = json.dumps(
                {"axes": [{"key": k, "typeFlags": 2, "resolution": 0, "description": ""}
                          for k in "zyxc"]})
        paths.append(path)
    segs = segment_movie(paths, vs, normalize=None, probability=True, channel=1,
                         progress=False)
    for t, seg in enumerate(segs):
        assert seg.mask.shape == vols[t].shape
        err = _voxel_error(mesh_from_segmentation(seg), movie.reference_mesh(t), vs)
        assert np.percentile(err, 95) < 1.0


def test_iter_segment_movie_yields_lazily_and_accepts_volumes(solid_movie):
    movie, vols = solid_movie
    frames = [Volume(data=v, voxel_size=movie.voxel_size, name=f"f{t}")
              for t, v in enumerate(vols[:2])]
    it = iter_segment_movie(frames, progress=False, normalize="frame")
    first = next(it)
    assert isinstance(first, Segmentation) and first.name == "f0"
    second = next(it)
    assert second.mask.shape == vols[1].shape
    with pytest.raises(StopIteration):
        next(it)


def test_cli_segment_writes_meshes_ready_for_a_movie(tmp_path, solid_movie):
    tifffile = pytest.importorskip("tifffile")
    movie, vols = solid_movie
    vz, vy, vx = movie.voxel_size
    paths = []
    for t, v in enumerate(vols[:2]):
        p = tmp_path / f"vol_{t}.tif"
        tifffile.imwrite(p, v)
        paths.append(str(p))
    out = tmp_path / "meshes"
    code = main(["segment", *paths, "--resolution", str(vz), str(vy), str(vx),
                 "--out", str(out), "--quiet", "--edge-length", "2.5"])
    assert code == 0
    report = json.loads((out / "segmentation.json").read_text())
    assert [f["t"] for f in report["frames"]] == [0, 1]
    for t in range(2):
        mesh = read_mesh(out / f"mesh_{t:04d}.obj")
        assert mesh.is_closed() and mesh.genus() == 0
        err = _voxel_error(mesh, movie.reference_mesh(t), movie.voxel_size)
        assert np.percentile(err, 95) < 1.0


def test_cli_segment_user_errors(tmp_path, capsys):
    code = main(["segment", str(tmp_path / "missing.tif"), "--out", str(tmp_path / "o")])
    assert code == 2
    assert "missing.tif" in capsys.readouterr().err
    p = tmp_path / "v.tif"
    import tifffile

    tifffile.imwrite(p, np.zeros((8, 8, 8), np.float32))
    code = main(["segment", str(p), "--out", str(tmp_path / "o"), "--pattern", "mesh.obj"])
    assert code == 2
    assert "--pattern" in capsys.readouterr().err


def test_seeding_tracks_the_object_when_a_brighter_larger_one_appears():
    vs = (1.0, 1.0, 1.0)
    shape = (50, 50, 90)
    tracked = _ball(shape, (25, 25, 20), 9.0, vs)
    other = _ball(shape, (25, 25, 65), 14.0, vs)
    rng = np.random.default_rng(0)
    f0 = ndi.gaussian_filter(tracked.astype(float), 1.0) + 0.05 * rng.standard_normal(shape)
    f1 = ndi.gaussian_filter((tracked | other).astype(float), 1.0) \
        + 0.05 * rng.standard_normal(shape)
    s0 = segment_frame(f0, vs)
    fresh = segment_frame(f1, vs)  # threshold init: the largest bright region, the newcomer
    seeded = segment_frame(f1, vs, init=s0)
    assert fresh.mask[25, 25, 65] and not fresh.mask[25, 25, 20]
    assert seeded.mask[25, 25, 20] and not seeded.mask[25, 25, 65]
    mesh = mesh_from_segmentation(seeded, edge_length=2.0)
    r = np.linalg.norm(mesh.vertices - [25.0, 25.0, 20.0], axis=1)
    assert np.percentile(np.abs(r - 9.0), 95) < 1.0


def test_converged_result_does_not_depend_on_the_init(solid_movie):
    movie, vols = solid_movie
    vs = movie.voxel_size
    a = segment_frame(vols[1], vs, init="threshold")
    b = segment_frame(vols[1], vs, init="ellipsoid")
    c = segment_frame(vols[1], vs, init=segment_frame(vols[0], vs))
    for other in (b, c):
        assert np.count_nonzero(a.mask != other.mask) < 1e-3 * a.mask.sum()


def test_voxelized_midgut_remeshes_to_a_closed_sphere_near_the_original():
    from tissuecarto.datasets import midgut_mesh

    truth = midgut_mesh(1)  # decimated embedded frame: constrictions, closed genus 0
    vs = np.array([3.0, 1.5, 1.5])
    origin = truth.vertices.min(axis=0) - 4 * vs
    shape = tuple(int(n) for n in np.ceil(np.ptp(truth.vertices, axis=0) / vs) + 8)
    g = np.meshgrid(*[origin[i] + np.arange(shape[i]) * vs[i] for i in range(3)],
                    indexing="ij")
    w = igl.fast_winding_number(truth.vertices, truth.faces,
                                np.stack([x.ravel() for x in g], axis=1)).reshape(shape)
    mask = np.abs(w) > 0.5  # binary voxelization, no partial volumes
    mesh = mesh_from_segmentation(mask, vs, origin=origin, edge_length=3.0)
    assert mesh.is_closed() and mesh.is_manifold() and mesh.genus() == 0
    assert np.percentile(_voxel_error(mesh, truth, vs), 95) < 1.0
    assert np.percentile(_voxel_error(truth, mesh, vs), 95) < 1.0


def test_cli_segment_one_hdf5_movie_with_a_time_axis(tmp_path, solid_movie):
    h5py = pytest.importorskip("h5py")
    movie, vols = solid_movie
    vz, vy, vx = movie.voxel_size
    prob = np.stack([np.clip(ndi.gaussian_filter(v, 0.7), 0, 1) for v in vols[:2]])
    path = tmp_path / "movie.h5"
    with h5py.File(path, "w") as f:
        ds = f.create_dataset("exported_data", data=prob[..., None].astype(np.float32))
        ds.attrs["axistags"] = json.dumps({"axes": [{"key": k} for k in "tzyxc"]})
    out = tmp_path / "meshes"
    code = main(["segment", str(path), "--resolution", str(vz), str(vy), str(vx),
                 "--probability", "--out", str(out), "--quiet"])
    assert code == 0
    report = json.loads((out / "segmentation.json").read_text())
    assert [f["time_index"] for f in report["frames"]] == [0, 1]
    for t in range(2):
        mesh = read_mesh(out / f"mesh_{t:04d}.obj")
        err = _voxel_error(mesh, movie.reference_mesh(t), movie.voxel_size)
        assert np.percentile(err, 95) < 1.0
