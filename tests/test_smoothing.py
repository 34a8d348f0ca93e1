"""Properties of Laplacian and Taubin smoothing."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from tissuecarto.smoothing import (
    smooth_laplacian,
    smooth_taubin,
    smooth_vertex_field,
    umbrella_operator,
)
from tissuecarto.synthetic import icosphere

sys.path.insert(0, str(Path(__file__).parent))
from _shapes import grid_disk


@pytest.fixture(scope="module")
def noisy_disk():
    rng = np.random.default_rng(0)
    m = grid_disk(15, size=10.0)
    v = m.vertices.copy()
    v[:, 2] = rng.normal(0, 0.3, len(v))
    return m.with_vertices(v)


def test_umbrella_operator_kills_constants(noisy_disk):
    for w in ("uniform", "cotangent"):
        u = umbrella_operator(noisy_disk.vertices, noisy_disk.faces, w)
        np.testing.assert_allclose(u @ np.ones(noisy_disk.n_vertices), 0.0, atol=1e-12)


@pytest.mark.parametrize("weights", ["uniform", "cotangent"])
@pytest.mark.parametrize("method", ["explicit", "implicit"])
def test_fixed_boundary_never_moves(noisy_disk, weights, method):
    m = noisy_disk
    s = smooth_laplacian(m, iterations=5, step=0.5, weights=weights, method=method)
    b = np.unique(m.boundary_edges().ravel())
    np.testing.assert_array_equal(s.vertices[b], m.vertices[b])
    interior = np.setdiff1d(np.arange(m.n_vertices), b)
    assert np.abs(s.vertices[interior] - m.vertices[interior]).max() > 1e-3
    # the noise (z of the interior of a flat disk) goes down
    assert s.vertices[interior, 2].std() < 0.7 * m.vertices[interior, 2].std()
    np.testing.assert_array_equal(s.faces, m.faces)


def test_free_boundary_moves_and_extra_fixed_vertices_do_not(noisy_disk):
    m = noisy_disk
    fixed = np.array([40, 41, 100])
    s = smooth_laplacian(m, iterations=5, fix_boundary=False, fixed=fixed)
    b = np.unique(m.boundary_edges().ravel())
    assert np.abs(s.vertices[b] - m.vertices[b]).max() > 1e-3
    np.testing.assert_array_equal(s.vertices[fixed], m.vertices[fixed])


def test_smoothing_a_plane_keeps_it_planar():
    m = grid_disk(10, 5.0)
    rng = np.random.default_rng(2)
    v = m.vertices.copy()
    v[:, :2] += rng.uniform(-0.1, 0.1, (len(v), 2))
    m = m.with_vertices(v)
    for s in (smooth_laplacian(m, 10), smooth_laplacian(m, 3, method="implicit"),
              smooth_taubin(m, 10), smooth_laplacian(m, 5, weights="cotangent")):
        assert np.abs(s.vertices[:, 2]).max() == 0.0


def test_taubin_shrinks_a_sphere_much_less_than_laplacian():
    s = icosphere(10.0, 3)
    rng = np.random.default_rng(4)
    noisy = s.with_vertices(s.vertices * (1 + rng.normal(0, 0.01, (s.n_vertices, 1))))
    lap = smooth_laplacian(noisy, iterations=20, fix_boundary=False)
    tau = smooth_taubin(noisy, iterations=20, fix_boundary=False)
    r_lap = np.linalg.norm(lap.vertices, axis=1).mean()
    r_tau = np.linalg.norm(tau.vertices, axis=1).mean()
    assert 10 - r_tau < 0.25 * (10 - r_lap)
    assert np.linalg.norm(tau.vertices, axis=1).std() < np.linalg.norm(noisy.vertices,
                                                                          axis=1).std()


def test_vertex_field_smoothing_keeps_constants_and_fixed_values(noisy_disk):
    m = noisy_disk
    c = np.full(m.n_vertices, 3.5)
    np.testing.assert_allclose(smooth_vertex_field(c, m, 10), c)
    rng = np.random.default_rng(5)
    f = rng.normal(size=(m.n_vertices, 2))
    fixed = np.zeros(m.n_vertices, bool)
    fixed[:7] = True
    g = smooth_vertex_field(f, m, 10, fixed=fixed)
    np.testing.assert_array_equal(g[:7], f[:7])
    assert g[7:].std() < f[7:].std()


def test_bad_parameters_raise(noisy_disk):
    with pytest.raises(ValueError, match="lamb"):
        smooth_taubin(noisy_disk, lamb=0.5, mu=0.1)
    with pytest.raises(ValueError, match="weights"):
        smooth_laplacian(noisy_disk, weights="harmonic")
    with pytest.raises(ValueError, match="method"):
        smooth_laplacian(noisy_disk, method="semi")
    with pytest.raises(ValueError, match="fixed vertex indices"):
        smooth_laplacian(noisy_disk, fixed=[10 ** 6])
