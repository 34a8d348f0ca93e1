"""Registration of nearly symmetric shapes: multi-start ICP recovers them exactly, and a truly
symmetric shape is reported as ambiguous (issue 14, item 5)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _shapes import icosphere
from scipy.spatial.transform import Rotation

from tissuecarto import Mesh
from tissuecarto.registration import (
    RegistrationWarning,
    _vertex_areas_normals,
    align_by_inertia,
    inertia_frame,
    register,
)


def bumpy_body(moments, *, seed: int = 0, n_bumps: int = 12, amplitude: float = 0.06,
               subdiv: int = 3) -> Mesh:
    """A sphere with ``n_bumps`` random radial bumps (the texture that fixes its orientation),
    stretched along its principal axes so that its (area-weighted) second moments are close to
    ``moments`` (µm²)."""
    s = icosphere(subdiv)
    u = s.vertices
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n_bumps, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    bump = np.exp(-((u[:, None, :] - c[None]) ** 2).sum(-1) / 0.08) @ rng.uniform(0.5, 1, n_bumps)
    v = u * (1 + amplitude * bump)[:, None]
    m = Mesh(v, s.faces)
    cen, lam, V = inertia_frame(v, _vertex_areas_normals(m)[0])
    A = V @ np.diag(np.sqrt(np.asarray(moments, float) / lam)) @ V.T
    return Mesh((v - cen) @ A.T, s.faces, name="bumpy")


def moments(mesh: Mesh) -> np.ndarray:
    return inertia_frame(mesh.vertices, _vertex_areas_normals(mesh)[0])[1]


def random_similarity(seed: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + seed)
    T = np.eye(4)
    T[:3, :3] = rng.uniform(0.5, 2.0) * Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(size=3) * 50.0
    return T


def recovery_errors(mesh: Mesh, n: int = 50) -> np.ndarray:
    """Mean vertex error (µm) of ``register`` on ``n`` random similarity copies of ``mesh``."""
    errors = []
    for seed in range(n):
        tgt = mesh.transform(random_similarity(seed))
        T, rep = register(mesh, tgt)
        assert not rep["ambiguous"]
        errors.append(np.linalg.norm(mesh.transform(T).vertices - tgt.vertices, axis=1).mean())
    return np.array(errors)


@pytest.mark.parametrize("name,target_moments,near", [
    # an elongated body whose two small moments are within 1 %: the roll about the long axis
    # is fixed only by the bumps
    ("axisymmetric", (100.0, 100.5, 500.0), "axial"),
    # all three moments within 1.5 %
    ("sphere", (100.0, 100.3, 100.6), "spherical"),
])
def test_near_symmetric_bodies_register_exactly(name, target_moments, near):
    body = bumpy_body(target_moments)
    lam = moments(body)
    if near == "axial":
        assert (lam[1] - lam[0]) / lam[1] < 0.03 and lam[2] > 3 * lam[1]
    else:
        assert (lam[2] - lam[0]) / lam[2] < 0.03
    info = align_by_inertia(body.vertices, body.vertices, return_info=True)[1]
    assert info["near_ties"] == near
    with warnings.catch_warnings():
        warnings.simplefilter("error", RegistrationWarning)
        err = recovery_errors(body, 50)
    assert err.max() <= 1e-6, (name, np.sort(err)[-5:])


def test_symmetric_shape_is_reported_ambiguous_with_candidates():
    # a smooth ellipsoid of revolution: every roll about its axis fits equally well
    s = icosphere(3)
    body = Mesh(s.vertices * [12.0, 12.0, 30.0], s.faces)
    tgt = body.transform(random_similarity(3))
    with pytest.warns(RegistrationWarning, match="ambiguous") as rec:
        T, rep = register(body, tgt)
    assert "candidates" in str(rec[0].message)
    assert rep["ambiguous"] and len(rep["candidates"]) >= 2
    best, second = rep["candidates"][:2]
    np.testing.assert_array_equal(best["transform"], T)
    assert best["rotation_deg"] == 0.0 and second["rotation_deg"] > 5.0
    assert second["residual"] <= 1.01 * best["residual"] + 1e-6
    # both put the body exactly onto the target (half turns about its axes are symmetries of
    # the triangulation too), and they are different alignments
    from scipy.spatial import cKDTree

    moved = [body.transform(c["transform"]).vertices for c in (best, second)]
    for m in moved:
        assert cKDTree(tgt.vertices).query(m)[0].max() < 1e-6
    assert np.linalg.norm(moved[0] - moved[1], axis=1).mean() > 1.0


def test_distinct_body_is_not_ambiguous_and_starts_once():
    body = bumpy_body((60.0, 100.0, 400.0))  # moments far apart
    tgt = body.transform(random_similarity(5))
    info = align_by_inertia(body.vertices, tgt.vertices, return_info=True)[1]
    assert info["near_ties"] is None and info["candidates"].shape == (info["n_candidates"], 4, 4)
    T, rep = register(body, tgt)
    assert not rep["ambiguous"]
    assert np.linalg.norm(body.transform(T).vertices - tgt.vertices, axis=1).mean() < 1e-6


def test_minimal_choice_keeps_a_single_start():
    body = bumpy_body((100.0, 100.5, 500.0))
    _, rep = register(body, body.transform(random_similarity(1)), choose="minimal")
    assert "candidates" not in rep
