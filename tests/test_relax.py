import numpy as np
import pytest

from tissuecarto.geometry import SurfaceLocator
from tissuecarto.relax import relax_on_surface
from tissuecarto.synthetic import icosphere


def _slid(mesh, angle):
    """The sphere's vertices slid along it: a rotation about z growing towards the equator."""
    v = mesh.vertices
    a = angle * (1.0 - (v[:, 2] / np.abs(v[:, 2]).max()) ** 2)
    c, s = np.cos(a), np.sin(a)
    return mesh.replace(vertices=np.column_stack([c * v[:, 0] - s * v[:, 1],
                                                  s * v[:, 0] + c * v[:, 1], v[:, 2]]))


def _edge_error(mesh, rest):
    e = np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]])
    length = lambda v: np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    return np.abs(length(mesh.vertices) - length(rest.vertices))


@pytest.mark.parametrize("energy", ["membrane", "arap"])
def test_relax_undoes_tangential_sliding(energy):
    sphere = icosphere(10.0, 3)
    slid = _slid(sphere, 0.15)
    out, rep = relax_on_surface(slid, sphere, sphere, iterations=3, energy=energy)
    if energy == "membrane":  # the displacement from the rest shape is undone
        before = np.linalg.norm(slid.vertices - sphere.vertices, axis=1)
        after = np.linalg.norm(out.vertices - sphere.vertices, axis=1)
        assert np.median(after) < 0.2 * np.median(before)
    else:  # the twist is undone up to a rotation (a rigid mode on a sphere): edge lengths
        assert np.median(_edge_error(out, sphere)) < 0.3 * np.median(_edge_error(slid, sphere))
    assert SurfaceLocator(sphere.vertices, sphere.faces).distance(out.vertices).max() < 1e-6
    assert np.array_equal(out.faces, slid.faces)
    assert rep["iterations"] == 3 and rep["moved_max"] > 0


def test_relax_rejects_mismatched_rest_and_energy():
    sphere = icosphere(10.0, 2)
    with pytest.raises(ValueError, match="same vertices"):
        relax_on_surface(sphere, icosphere(10.0, 1), sphere)
    with pytest.raises(ValueError, match="energy"):
        relax_on_surface(sphere, sphere, sphere, energy="spring")
