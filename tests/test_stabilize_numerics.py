"""The numerical pieces of the control-point pattern alignment against their plain
definitions: the block smoothing against scipy's Gaussian filter, the fused sampler against
seven trilinear samples, the touched-block marks against the volume reader's, the coarse
Galerkin maps against the sparse product, and the two-level solve given its coarse matrix."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy import ndimage

import tissuecarto.stabilize as st
from tissuecarto.io.volumes import Volume, _mark_blocks
from tissuecarto.linsolve import solve_spd_two_level
from tissuecarto.projection import sample_trilinear


@pytest.mark.parametrize("sigma_um, voxel_size", [(1.5, (1.2, 0.8, 1.0)), (1.0, (1.0, 1.0, 1.0)),
                                                  (0.8, (3.0, 0.4, 0.5))])
def test_block_smoothing_equals_scipy_gaussian_filter(monkeypatch, sigma_um, voxel_size):
    rng = np.random.default_rng(3)
    data = (rng.random((37, 45, 29)) * 1000).astype(np.uint16)
    vol = Volume(data, voxel_size=voxel_size)
    sig = sigma_um / np.asarray(voxel_size)
    ref = ndimage.gaussian_filter(data.astype(np.float32), sig, mode="nearest")
    for whole in (True, False):
        monkeypatch.setattr(st, "_WHOLE_VOXELS", 1 << 24 if whole else 0)
        monkeypatch.setattr(st, "_BLOCK", 16)  # several blocks, and partial ones at the faces
        ch = st._channels(vol, sigma_um)[0][0]
        assert ch.whole == whole
        ch.ensure(np.argwhere(np.ones(data.shape)).T.astype(np.float64), 1.0)  # every voxel
        assert ch.done.all()
        # float32 products against scipy's float64 sums: within float32 rounding of the values
        # (~1000), measured 1.8e-4 at most
        np.testing.assert_allclose(ch.values, ref, rtol=0, atol=1e-3)
    # sigma 0 on an axis: no smoothing along it
    monkeypatch.setattr(st, "_WHOLE_VOXELS", 1 << 24)
    ch = st._Smoothed(vol, 0, np.array([0.0, 1.0, 1.0]))
    ch.ensure(None, 1.0)
    np.testing.assert_allclose(ch.values, ndimage.gaussian_filter(
        data.astype(np.float32), (0.0, 1.0, 1.0), mode="nearest"), rtol=0, atol=1e-3)


def test_gaussian_matrix_rows_sum_to_one_and_repeat_the_edges():
    w = st._gaussian_matrix(10, 0, 10, 1.0)
    assert w.shape == (10, 10) and w.dtype == np.float32
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    # voxel 0: its taps beyond the start all land on voxel 0 (mode "nearest")
    t = np.exp(-0.5 * np.arange(-4, 5) ** 2)
    t /= t.sum()
    assert w[0, 0] == pytest.approx(t[:5].sum(), rel=1e-6)
    assert w[5, 1:10] == pytest.approx(t, rel=1e-6)
    # a window of the output rows is the same rows of the full matrix
    np.testing.assert_array_equal(st._gaussian_matrix(10, 3, 7, 1.0), w[3:7])


def test_trilinear_and_differences_are_seven_trilinear_samples():
    rng = np.random.default_rng(1)
    v = rng.random((12, 15, 18)).astype(np.float32)
    k = 20000
    vox = np.stack([rng.uniform(-1.5, n + 0.5, k) for n in v.shape])
    # the faces exactly, one voxel in, and a NaN point
    vox[:, :6] = [[0, 11, 1, 10, 6, 1.0], [0, 14, 1, 13, 7, 14], [0, 17, 1, 16, 8, 3.0]]
    vox[:, 6] = np.nan
    val, diff = st._trilinear_and_differences(v, vox)
    np.testing.assert_array_equal(val, sample_trilinear(v, vox))
    for d in range(3):
        e = np.zeros((3, 1))
        e[d] = 1.0
        ref = sample_trilinear(v, vox + e).astype(np.float64) - sample_trilinear(v, vox - e)
        np.testing.assert_array_equal(diff[d], ref)
    # on a face a neighbour is outside; one voxel in, both are inside
    assert np.isnan(diff[:, :2]).all() and np.isfinite(diff[:, 2:5]).all()
    assert np.isnan(diff[:, 5]).tolist() == [False, True, False] and np.isnan(val[6])


@pytest.mark.parametrize("support, block", [(1.0, 32), (2.0, 16), (3.5, 8), (2.0, 5)])
def test_touched_blocks_match_the_volume_readers_marks(support, block):
    rng = np.random.default_rng(2)
    shape = np.array([90, 70, 110])
    blk = np.full(3, block)
    grid = tuple(int(g) for g in -(-shape // blk))
    # points on a sphere (a shell of blocks), some beyond the volume's faces, some NaN
    u = rng.normal(size=(3, 3000))
    q = shape[:, None] / 2.0 + 52.0 * u / np.linalg.norm(u, axis=0)
    q[:, :3] = np.nan
    ref = np.zeros(grid, dtype=bool)
    _mark_blocks(ref, q, shape, blk, support)
    got = st._blocks_touched(grid, q, shape, blk, support)
    np.testing.assert_array_equal(got, ref)
    assert 0 < got.sum() < got.size
    assert not st._blocks_touched(grid, np.full((3, 4), np.nan), shape, blk, support).any()


def test_coarse_galerkin_maps_give_the_sparse_product():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3000, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True) / 30.0  # a sphere of 30 µm
    pr, ctrl = st._control_points(x, 4.0)
    m = pr.shape[1]
    pr2, _ = st._control_points(ctrl, 12.0, k=4)
    assert pr2.shape[1] < m
    pat = (pr.T @ pr).tocsr()
    pat.sort_indices()
    key = np.repeat(np.arange(m, dtype=np.int64), np.diff(pat.indptr)) * m + pat.indices
    # blocks of kc = 3 unknowns, symmetric (their upper triangle: 6 columns)
    pairs = [(i, j) for i in range(3) for j in range(i, 3)]
    w = rng.normal(size=(len(key), len(pairs)))
    w = (w + w[np.searchsorted(key, (key % m) * m + key // m)]) / 2  # block (j, i) = (i, j)
    expand = np.zeros((len(pairs), 9))
    for c, (i, j) in enumerate(pairs):
        expand[c, 3 * i + j] = expand[c, 3 * j + i] = 1.0
    a = sp.bsr_matrix(((w @ expand).reshape(-1, 3, 3), pat.indices, pat.indptr),
                      shape=(3 * m, 3 * m))
    c = sp.kron(pr2, sp.identity(3), format="csr")
    ref = (c.T @ (a.tocsr() @ c)).toarray()
    got = st._galerkin_map(pat, key, pr2)(w, expand).toarray()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_two_level_solve_takes_the_callers_coarse_matrix():
    rng = np.random.default_rng(5)
    n = 400
    lap = sp.diags([-np.ones(n - 1), 2.0 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    a = (lap + 1e-3 * sp.identity(n)).tocsr()
    coarse = sp.kron(sp.identity(n // 20), np.ones((20, 1)), format="csr")
    b = rng.normal(size=n)
    direct = np.linalg.solve(a.toarray(), b)
    x1 = solve_spd_two_level(a, b, coarse, rtol=1e-10)
    x2 = solve_spd_two_level(a, b, coarse, rtol=1e-10, coarse_matrix=coarse.T @ a @ coarse)
    np.testing.assert_allclose(x1, direct, rtol=1e-6)
    np.testing.assert_allclose(x2, direct, rtol=1e-6)
    with pytest.raises(ValueError, match="coarse_matrix"):
        solve_spd_two_level(a, b, coarse, coarse_matrix=sp.identity(3))
