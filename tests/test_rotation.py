"""Tests of spherical harmonics, Wigner-D matrices and SO(3)/SO(2) alignment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import sph_harm_y

from tissuecarto.rotation import (
    align_circular,
    align_sphere,
    euler_zyz_to_matrix,
    matrix_to_euler_zyz,
    random_rotation,
    rotate_coefficients,
    sph_harm_coefficients,
    sph_harm_evaluate,
    sph_harm_matrix,
    wigner_D,
    wigner_d_small,
)
from tissuecarto.synthetic import icosphere


def _vertex_areas(v, f):
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    out = np.zeros(len(v))
    for k in range(3):
        np.add.at(out, f[:, k], a / 3)
    return out


def _angle_deg(r1, r2):
    return float(np.degrees(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1, 1))))


def _signal(x):
    return np.exp(2.5 * x[:, 0]) + np.sin(4 * x[:, 1] + x[:, 2]) + 2 * x[:, 2] ** 3 * x[:, 0]


def test_sph_harm_matrix_matches_scipy():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(60, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    l_max = 8
    ls = np.concatenate([np.full(2 * k + 1, k) for k in range(l_max + 1)])
    ms = np.concatenate([np.arange(-k, k + 1) for k in range(l_max + 1)])
    th, ph = np.arccos(p[:, 2]), np.arctan2(p[:, 1], p[:, 0])
    ref = sph_harm_y(ls[None], ms[None], th[:, None], ph[:, None])
    np.testing.assert_allclose(sph_harm_matrix(p, l_max), ref, atol=1e-12)


def test_sph_harm_orthonormal_under_mesh_quadrature():
    s = icosphere(1.0, 5)
    w = _vertex_areas(s.vertices, s.faces)
    w *= 4 * np.pi / w.sum()
    y = sph_harm_matrix(s.vertices, 6)
    gram = np.conj(y).T @ (w[:, None] * y)
    np.testing.assert_allclose(gram, np.eye(gram.shape[0]), atol=5e-3)


def test_coefficients_reproduce_a_band_limited_signal():
    s = icosphere(1.0, 5)
    w = _vertex_areas(s.vertices, s.faces)
    c_true = np.zeros(16, complex)
    c_true[0], c_true[2], c_true[6] = 1.0, 0.5, 0.25  # real: m = 0 terms
    c_true[5], c_true[7] = 0.3 + 0.2j, -(0.3 - 0.2j)  # l=2, m=-1 and m=1 (real signal)
    f = sph_harm_evaluate(c_true, s.vertices)
    c = sph_harm_coefficients(s.vertices, f, w, 3)
    np.testing.assert_allclose(c, c_true, atol=5e-3)


def test_wigner_small_d_properties():
    for l in (1, 3, 7):
        np.testing.assert_allclose(wigner_d_small(l, 0.0), np.eye(2 * l + 1), atol=1e-12)
        d = wigner_d_small(l, 0.7)
        np.testing.assert_allclose(d @ d.T, np.eye(2 * l + 1), atol=1e-12)
        np.testing.assert_allclose(wigner_d_small(l, 0.3) @ wigner_d_small(l, 0.4), d,
                                   atol=1e-12)
    # closed form for l = 1: d^1_{00}(β) = cos β, d^1_{11} = (1 + cos β) / 2
    b = 0.9
    d1 = wigner_d_small(1, b)
    assert d1[1, 1] == pytest.approx(np.cos(b))
    assert d1[2, 2] == pytest.approx((1 + np.cos(b)) / 2)
    # vectorized over angles
    assert wigner_d_small(2, np.array([0.1, 0.2, 0.3])).shape == (3, 5, 5)


def test_wigner_D_is_unitary_and_a_representation():
    r1, r2 = random_rotation(1), random_rotation(2)
    for l in (2, 5):
        d1 = wigner_D(l, *matrix_to_euler_zyz(r1))
        d2 = wigner_D(l, *matrix_to_euler_zyz(r2))
        d12 = wigner_D(l, *matrix_to_euler_zyz(r1 @ r2))
        np.testing.assert_allclose(d1 @ np.conj(d1).T, np.eye(2 * l + 1), atol=1e-12)
        np.testing.assert_allclose(d1 @ d2, d12, atol=1e-10)


def test_rotate_coefficients_matches_rotating_the_function():
    rng = np.random.default_rng(4)
    l_max = 6
    c = rng.normal(size=(l_max + 1) ** 2) + 1j * rng.normal(size=(l_max + 1) ** 2)
    p = rng.normal(size=(200, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    r = random_rotation(5)
    direct = sph_harm_matrix(p @ r, l_max) @ c  # f(R^-1 x): rows x R = (R^T x)^T
    via_d = sph_harm_matrix(p, l_max) @ rotate_coefficients(c, r)
    np.testing.assert_allclose(direct, via_d, atol=1e-10)


def test_euler_round_trip():
    for seed in range(5):
        r = random_rotation(seed)
        np.testing.assert_allclose(euler_zyz_to_matrix(*matrix_to_euler_zyz(r)), r, atol=1e-12)
    r = euler_zyz_to_matrix(0.3, 0.0, 0.2)  # gimbal lock
    np.testing.assert_allclose(euler_zyz_to_matrix(*matrix_to_euler_zyz(r)), r, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_align_sphere_recovers_a_known_rotation_within_2_degrees(seed):
    src = icosphere(1.0, 5)
    tgt = icosphere(1.0, 4)  # a different sampling of the sphere
    tv = tgt.vertices @ random_rotation(100 + seed).T
    r = random_rotation(seed)
    fit = align_sphere(src.vertices, _signal(src.vertices), _vertex_areas(src.vertices, src.faces),
                       tv, _signal(tv @ r), _vertex_areas(tv, tgt.faces), l_max=10)
    assert _angle_deg(fit.matrix, r) < 2.0
    assert not fit.reflected
    assert fit.overlap > 0.99


def test_align_sphere_finds_a_reflection_only_when_allowed():
    s = icosphere(1.0, 4)
    w = _vertex_areas(s.vertices, s.faces)
    r = random_rotation(7)
    mirror = np.diag([1.0, -1.0, 1.0])
    m = r @ mirror  # target signal g(y) = f(M^-1 y)
    g = _signal(s.vertices @ np.linalg.inv(m).T)
    fit = align_sphere(s.vertices, _signal(s.vertices), w, s.vertices, g, w, l_max=10,
                       allow_reflection=True)
    assert fit.reflected
    assert np.linalg.det(fit.matrix) < 0
    assert np.max(np.abs(fit.matrix - m)) < 0.03
    proper = align_sphere(s.vertices, _signal(s.vertices), w, s.vertices, g, w, l_max=10)
    assert not proper.reflected and proper.overlap < fit.overlap


def test_align_circular_recovers_shift_and_reflection():
    n_r, n_t = 20, 180
    th = 2 * np.pi * np.arange(n_t) / n_t
    r = np.linspace(0.1, 1, n_r)[:, None]

    def sig(t):
        return np.exp(np.cos(t - 0.4)) * r + np.sin(3 * t) * r ** 2 + 0.5 * np.cos(2 * t + 1) * r

    phi = 1.234
    fit = align_circular(sig(th), sig(th - phi), radial_weights=r.ravel())
    assert abs(np.angle(np.exp(1j * (fit.angle - phi)))) < np.radians(1.0)
    assert fit.overlap > 0.99
    np.testing.assert_allclose(fit.matrix @ [1.0, 0.0], [np.cos(fit.angle), np.sin(fit.angle)])
    # reflected: target(θ) = source(φ - θ)
    fr = align_circular(sig(th), sig(phi - th), allow_reflection=True)
    assert fr.reflected
    assert abs(np.angle(np.exp(1j * (fr.angle - phi)))) < np.radians(1.0)
    with pytest.raises(ValueError, match="same 2D shape"):
        align_circular(np.zeros((3, 4)), np.zeros((3, 5)))
