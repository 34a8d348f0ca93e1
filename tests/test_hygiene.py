"""Mesh hygiene: each defect made on its own mesh, detected, and repaired with the UV map kept."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _shapes import grid_disk, icosphere, signed_volume, uv_sphere

from tissuecarto import Mesh
from tissuecarto.hygiene import (
    clean_mesh,
    diagnose_mesh,
    drop_unused_vertices,
    orient_faces,
    restore_vertices,
    surface_for_fitting,
    topology_causes,
)
from tissuecarto.io import read_mesh, write_mesh


def _with_uv(mesh: Mesh) -> Mesh:
    """A UV map that is a function of position (so corners can be checked after repairs)."""
    return mesh.replace(uv=_uv_of(mesh.vertices), uv_faces=mesh.faces.copy())


def _uv_of(p: np.ndarray) -> np.ndarray:
    return np.column_stack([0.5 + 0.3 * p[:, 0] + 0.1 * p[:, 2], 0.5 + 0.3 * p[:, 1]])


def _assert_uv_follows_positions(mesh: Mesh) -> None:
    corners_uv = mesh.uv[mesh.uv_faces]
    corners_xyz = mesh.vertices[mesh.faces]
    np.testing.assert_allclose(corners_uv, _uv_of(corners_xyz.reshape(-1, 3)).reshape(-1, 3, 2),
                               atol=1e-12)


def _split_faces(mesh: Mesh) -> Mesh:
    """Every face with its own three vertices (STL style): duplicates everywhere."""
    v = mesh.vertices[mesh.faces].reshape(-1, 3)
    out = Mesh(v, np.arange(len(v)).reshape(-1, 3), name=mesh.name)
    if mesh.uv is not None:
        out = out.replace(uv=mesh.uv, uv_faces=mesh.uv_faces)
    return out


def test_clean_sphere_has_no_problems():
    d = diagnose_mesh(icosphere(2))
    assert d.problems() == []
    assert d.ok
    assert d.components == 1 and d.genus == 0 and d.boundary_loops == 0
    assert d.signed_volume == pytest.approx(signed_volume(icosphere(2)), rel=1e-12)
    assert not d.inside_out


def test_unused_vertex_detected_and_genus_on_used_vertices():
    s = icosphere(2)
    m = Mesh(np.vstack([s.vertices, [[5.0, 5.0, 5.0]]]), s.faces, name="keyframe")
    d = diagnose_mesh(m)
    assert d.unused_vertices == 1
    assert d.genus == 0  # the genus of the surface, not of V - E + F with the stray vertex
    lines = d.problems()
    assert len(lines) == 1 and lines[0].startswith("1 unused vertex")
    assert "unused vertex" in topology_causes(d)[0]


def test_drop_and_restore_unused_vertices_keep_indexing_and_uv():
    s = _with_uv(icosphere(2))
    stray = np.array([[5.0, 0.0, 0.0], [0.0, 6.0, 0.0]])
    # stray vertices in the middle of the array, as Blender exports them
    v = np.vstack([s.vertices[:10], stray, s.vertices[10:]])
    f = np.where(s.faces >= 10, s.faces + 2, s.faces)
    m = Mesh(v, f, s.uv, s.uv_faces, name="k")
    compact, kept = drop_unused_vertices(m)
    assert compact.n_vertices == s.n_vertices
    np.testing.assert_array_equal(kept, np.r_[0:10, 12:m.n_vertices])
    np.testing.assert_array_equal(compact.faces, s.faces)
    assert compact.uv is m.uv  # the UV array untouched
    np.testing.assert_array_equal(compact.uv_faces, m.uv_faces)
    # a solver moves the compact mesh; restoring gives back the file's indexing
    moved = compact.with_vertices(compact.vertices * 2.0)
    shift = np.eye(4)
    shift[:3, 3] = [1.0, 2.0, 3.0]
    back = restore_vertices(moved, m, kept, transform=shift)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_array_equal(back.uv_faces, m.uv_faces)
    np.testing.assert_array_equal(back.uv, m.uv)
    np.testing.assert_allclose(back.vertices[kept], m.vertices[kept] * 2.0)
    np.testing.assert_allclose(back.vertices[10:12], stray + [1.0, 2.0, 3.0])
    plain = restore_vertices(moved, m, kept)
    np.testing.assert_allclose(plain.vertices[10:12], stray)
    with pytest.raises(ValueError, match="vertices"):
        restore_vertices(moved, m, kept[:-1])


def test_drop_unused_vertices_without_unused_returns_the_mesh():
    s = icosphere(1)
    compact, kept = drop_unused_vertices(s)
    assert compact is s
    np.testing.assert_array_equal(kept, np.arange(s.n_vertices))


def test_duplicate_vertices_detected_and_merged_keeping_uv():
    s = _with_uv(icosphere(2))
    split = _split_faces(s)
    d = diagnose_mesh(split)
    assert d.duplicate_vertices == split.n_vertices - s.n_vertices
    # seen as one closed surface despite the cuts
    assert d.components == 1 and d.boundary_loops == 0 and d.genus == 0
    out, rep = clean_mesh(split)
    assert out.n_vertices == s.n_vertices and out.n_faces == s.n_faces
    assert rep["duplicates_merged"] == split.n_vertices - s.n_vertices
    assert out.is_closed() and out.is_manifold()
    _assert_uv_follows_positions(out)
    assert diagnose_mesh(out).ok


def test_near_duplicate_within_tolerance_only():
    s = icosphere(2)
    h = np.linalg.norm(s.vertices[s.edges[:, 0]] - s.vertices[s.edges[:, 1]], axis=1).mean()
    v = np.vstack([s.vertices, s.vertices[3] + [1e-8 * h, 0, 0], s.vertices[4] + [1e-3 * h, 0, 0]])
    f = s.faces.copy()
    for old, new in ((3, s.n_vertices), (4, s.n_vertices + 1)):
        row = np.flatnonzero((f == old).any(axis=1))[0]
        f[row][f[row] == old] = new
    d = diagnose_mesh(Mesh(v, f))
    assert d.duplicate_vertices == 1  # 1e-8 of an edge is a duplicate, 1e-3 is not


def test_zero_area_faces_detected_and_dropped():
    s = _with_uv(icosphere(2))
    a, b, c = s.edges[0][0], s.edges[0][1], s.edges[5][0]
    extra = np.array([[a, a, b], [c, b, c]])
    m = Mesh(s.vertices, np.vstack([s.faces, extra]), s.uv, np.vstack([s.uv_faces, extra]))
    d = diagnose_mesh(m)
    assert d.zero_area_faces == 2
    assert any(line.startswith("2 zero-area faces") for line in d.problems())
    out, rep = clean_mesh(m)
    assert rep["degenerate_faces_dropped"] == 2
    assert out.n_faces == s.n_faces
    _assert_uv_follows_positions(out)
    assert diagnose_mesh(out).ok


def test_collinear_face_has_zero_area():
    d = grid_disk(5)
    v = np.vstack([d.vertices, [[0.5, 2.0, 0.0], [1.0, 2.0, 0.0], [1.5, 2.0, 0.0]]])
    f = np.vstack([d.faces, [[25, 26, 27]]])
    assert diagnose_mesh(Mesh(v, f)).zero_area_faces == 1


def test_small_extra_component_detected_and_dropped():
    big = _with_uv(icosphere(2))
    small = _with_uv(Mesh(icosphere(0).vertices * 0.1 + [3.0, 0, 0], icosphere(0).faces))
    n = big.n_vertices
    m = Mesh(np.vstack([big.vertices, small.vertices]), np.vstack([big.faces, small.faces + n]),
             np.vstack([big.uv, small.uv]), np.vstack([big.uv_faces, small.uv_faces + n]))
    d = diagnose_mesh(m)
    assert d.components == 2 and d.small_component_faces == small.n_faces
    assert any("1 extra component" in line and f"{small.n_faces} faces" in line
               for line in d.problems())
    out, rep = clean_mesh(m)
    assert rep["component_faces_dropped"] == small.n_faces
    assert out.n_vertices == n and out.n_faces == big.n_faces
    _assert_uv_follows_positions(out)
    kept, _ = clean_mesh(m, keep_largest=False)
    assert kept is m  # nothing else to repair


def test_non_manifold_edge_detected():
    s = icosphere(1)
    a, b = s.edges[0]
    m = Mesh(np.vstack([s.vertices, [[2.0, 2.0, 2.0]]]), np.vstack([s.faces, [[a, b, s.n_vertices]]]))
    d = diagnose_mesh(m)
    assert d.non_manifold_edges == 1
    assert any(line.startswith("1 non-manifold edge") for line in d.problems())
    assert "1 non-manifold edge (in more than two faces)" in topology_causes(d)


def test_inside_out_detected_and_turned_outward():
    s = _with_uv(icosphere(2))
    inv = s.replace(faces=s.faces[:, ::-1], uv_faces=s.uv_faces[:, ::-1])
    d = diagnose_mesh(inv)
    assert d.inside_out and d.signed_volume < 0
    assert d.signed_volume == pytest.approx(-signed_volume(s), rel=1e-12)
    out, rep = clean_mesh(inv)
    assert rep["faces_flipped"] == s.n_faces
    assert signed_volume(out) > 0
    _assert_uv_follows_positions(out)
    # UV triangles keep their own orientation relative to the 3D ones
    from tissuecarto.geometry import signed_areas_2d

    np.testing.assert_allclose(signed_areas_2d(out.uv, out.uv_faces),
                               signed_areas_2d(s.uv, s.uv_faces), atol=1e-15)


def test_inconsistent_winding_detected_and_fixed():
    s = icosphere(2)
    f = s.faces.copy()
    flip = np.arange(0, len(f), 7)
    f[flip] = f[flip][:, ::-1]
    m = Mesh(s.vertices, f)
    d = diagnose_mesh(m)
    assert d.misoriented_edges > 0
    out, n = orient_faces(m)
    assert n == len(flip)
    # the flipped faces are back to the sphere's winding (up to a cyclic rotation)
    rot = np.stack([np.roll(out.faces, k, axis=1) for k in range(3)], 1)
    assert np.all(np.any(np.all(rot == s.faces[:, None], axis=2), axis=1))
    assert diagnose_mesh(out).ok


def test_opposite_winding_to_reference():
    key = icosphere(2)
    frame = uv_sphere(12, 24)  # another connectivity, as a frame remeshed on its own
    flipped = frame.replace(faces=frame.faces[:, ::-1])
    assert diagnose_mesh(frame, reference=key).opposite_winding is False
    assert diagnose_mesh(flipped, reference=key).opposite_winding is True
    assert "opposite to the reference" in " ".join(diagnose_mesh(flipped, reference=key).problems())
    # same connectivity: face by face
    same = key.replace(faces=key.faces[:, [1, 0, 2]])
    assert diagnose_mesh(same, reference=key).opposite_winding is True
    assert diagnose_mesh(key, reference=key).opposite_winding is False
    assert diagnose_mesh(key).opposite_winding is None
    # open surfaces: normals of the closest reference faces
    disk, other = grid_disk(10), grid_disk(7)
    assert diagnose_mesh(other, reference=disk).opposite_winding is False
    assert diagnose_mesh(other.replace(faces=other.faces[:, ::-1]), reference=disk
                         ).opposite_winding is True
    assert diagnose_mesh(disk).signed_volume is None


def test_surface_for_fitting_whatever_the_file():
    s = icosphere(2)
    bad = _split_faces(Mesh(s.vertices, s.faces[:, ::-1]))
    bad = Mesh(np.vstack([bad.vertices, [[9.0, 9.0, 9.0]]]),
               np.vstack([bad.faces, [[0, 0, 1]]]))
    t = surface_for_fitting(bad)
    d = diagnose_mesh(t)
    assert d.ok, d.problems()
    assert t.n_vertices == s.n_vertices and t.n_faces == s.n_faces
    assert signed_volume(t) == pytest.approx(signed_volume(s), rel=1e-12)
    assert surface_for_fitting(s) is s


def test_as_dict_is_plain():
    d = diagnose_mesh(icosphere(1), reference=icosphere(1)).as_dict()
    assert json.loads(json.dumps(d))["problems"] == []
    assert d["opposite_winding"] is False


BLENDER_OBJ = """\
# Blender 4.1.0
mtllib cube.mtl
o Cube
v 1.0 1.0 -1.0
v 1.0 -1.0 -1.0
v 1.0 1.0 1.0
v 1.0 -1.0 1.0
v -1.0 1.0 -1.0
v -1.0 -1.0 -1.0
v -1.0 1.0 1.0
v -1.0 -1.0 1.0
v 7.0 7.0 7.0
vn -0.0 1.0 -0.0
vt 0.625 0.50
vt 0.375 0.50
vt 0.625 0.75
vt 0.375 0.75
vt 0.875 0.50
vt 0.625 0.25
vt 0.125 0.50
vt 0.375 0.25
vt 0.875 0.75
vt 0.625 1.00
vt 0.625 0.00
vt 0.375 1.00
vt 0.375 0.00
vt 0.125 0.75
s off
usemtl Material
f 1/1/1 5/5/1 7/9/1 3/3/1
f 4/4/1 3/3/1 7/10/1 8/12/1
f 8/13/1 7/11/1 5/6/1 6/8/1
f 6/7/1 2/2/1 4/4/1 8/14/1
f 2/2/1 1/1/1 3/3/1 4/4/1
f -4/8/1 -5/6/1 -9/1/1 -8/2/1
"""


def test_blender_style_obj_diagnosed_and_fixed(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(BLENDER_OBJ)
    mesh = read_mesh(path)
    d = diagnose_mesh(mesh)
    assert d.unused_vertices == 1
    assert d.n_faces == 12 and d.components == 1 and d.boundary_loops == 0
    assert d.signed_volume == pytest.approx(8.0)
    out, rep = clean_mesh(mesh)
    assert rep["unused_vertices_dropped"] == 1 and out.n_vertices == 8
    np.testing.assert_array_equal(out.uv, mesh.uv)
    # each corner keeps its UV coordinate
    np.testing.assert_array_equal(out.uv[out.uv_faces], mesh.uv[mesh.uv_faces])
    np.testing.assert_array_equal(out.vertices[out.faces], mesh.vertices[mesh.faces])
    write_mesh(out, tmp_path / "fixed.obj")
    again = read_mesh(tmp_path / "fixed.obj")
    assert diagnose_mesh(again).ok
    np.testing.assert_allclose(again.uv[again.uv_faces], mesh.uv[mesh.uv_faces])


MESHLAB_OBJ = """\
####
# OBJ File Generated by Meshlab
####
# Vertices: 5
# Faces: 2
####
v 0.000000 0.000000 0.000000
v 1.000000 0.000000 0.000000
v 1.000000 1.000000 0.000000
v 0.000000 1.000000 0.000000
v 0.000000 0.000000 0.000000
vt 0.0 0.0
vt 1.0 0.0
vt 1.0 1.0
vt 0.0 1.0
# 2 faces, 0 coords texture

# End of File
f 1/1 2/2 3/3
f 5/1 3/3 4/4
"""


def test_meshlab_style_obj_with_duplicate_vertex(tmp_path):
    path = tmp_path / "square.obj"
    path.write_text(MESHLAB_OBJ)
    mesh = read_mesh(path)
    d = diagnose_mesh(mesh)
    assert d.duplicate_vertices == 1 and d.boundary_loops == 1 and d.components == 1
    out, rep = clean_mesh(mesh)
    assert out.n_vertices == 4 and rep["duplicates_merged"] == 1
    np.testing.assert_array_equal(out.uv[out.uv_faces], mesh.uv[mesh.uv_faces])


# ----------------------------------------------------------------------------------------------
# tissuecarto info: lists each defect; --fix writes the repaired copy
# ----------------------------------------------------------------------------------------------

def _run_cli(argv, capsys):
    from tissuecarto.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _defective_mesh() -> Mesh:
    """Inside out, split along one face's vertices, one stray vertex, one zero-area face, one
    small extra component; UV map a function of position."""
    s = _with_uv(icosphere(2))
    inv = s.replace(faces=s.faces[:, ::-1], uv_faces=s.uv_faces[:, ::-1])
    n = inv.n_vertices
    f = inv.faces.copy()
    dup = f[0].copy()
    f[0] = [n, n + 1, n + 2]  # face 0 on its own copies of its vertices
    small = icosphere(0)
    sv = small.vertices * 0.1 + [3.0, 0, 0]
    v = np.vstack([inv.vertices, inv.vertices[dup], [[9.0, 9.0, 9.0]], sv])
    fs = small.faces[:, ::-1] + n + 4
    faces = np.vstack([f, [[1, 1, 2]], fs])
    m = Mesh(v, faces, _uv_of(v), faces.copy(), name="bad")
    return m


def test_info_lists_each_defect(tmp_path, capsys):
    p = tmp_path / "bad.obj"
    write_mesh(_defective_mesh(), p)
    code, out, err = _run_cli(["info", p], capsys)
    assert code == 0, err
    assert "defects         5" in out
    for start in ("  - 1 unused vertex", "  - 3 duplicate vertices", "  - 1 zero-area face",
                  "  - 1 extra component besides the largest (20 faces)", "  - inside out"):
        assert start in out, (start, out)
    code, out, _ = _run_cli(["info", p, "--json"], capsys)
    d = json.loads(out)["defects"]
    assert d["unused_vertices"] == 1 and d["duplicate_vertices"] == 3
    assert d["zero_area_faces"] == 1 and d["small_component_faces"] == 20
    assert d["inside_out"] and d["components"] == 2
    # a clean mesh says so
    write_mesh(icosphere(1), tmp_path / "ok.obj")
    assert "defects         none" in _run_cli(["info", tmp_path / "ok.obj"], capsys)[1]


def test_info_reference_reports_opposite_winding(tmp_path, capsys):
    key, frame = tmp_path / "key.obj", tmp_path / "frame.obj"
    write_mesh(icosphere(2), key)
    f = uv_sphere(10, 20)
    write_mesh(f.replace(faces=f.faces[:, ::-1]), frame)
    code, out, _ = _run_cli(["info", frame, "--reference", key], capsys)
    assert code == 0 and "opposite to the reference" in out


def test_info_fix_writes_repaired_copy_with_uv(tmp_path, capsys):
    p, out_obj = tmp_path / "bad.obj", tmp_path / "fixed.obj"
    write_mesh(_defective_mesh(), p)
    code, out, err = _run_cli(["info", p, "--fix", out_obj], capsys)
    assert code == 0, err
    assert f"fixed           {out_obj}" in out
    fixed = read_mesh(out_obj)
    assert diagnose_mesh(fixed).ok
    assert fixed.n_vertices == icosphere(2).n_vertices and fixed.n_faces == icosphere(2).n_faces
    assert signed_volume(fixed) > 0
    _assert_uv_follows_positions(fixed)
    code, out, _ = _run_cli(["info", p, "--fix", tmp_path / "f2.obj", "--json"], capsys)
    fix = json.loads(out)["fix"]
    assert fix["duplicates_merged"] == 3 and fix["unused_vertices_dropped"] >= 1
    assert fix["component_faces_dropped"] == 20 and fix["faces_flipped"] == icosphere(2).n_faces
    assert fix["after"]["problems"] == []


def test_info_fix_bad_input_is_one_line_exit_2_nothing_written(tmp_path, capsys):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    out_obj = tmp_path / "out.obj"
    code, out, err = _run_cli(["info", bad, "--fix", out_obj], capsys)
    assert code == 2 and out == "" and err.count("\n") == 1 and "bad.obj" in err
    assert not out_obj.exists()
    good = tmp_path / "good.obj"
    write_mesh(icosphere(1), good)
    code, out, err = _run_cli(["info", good, "--fix", tmp_path / "out.nosuchformat"], capsys)
    assert code == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err
    assert list(tmp_path.glob("*out.nosuchformat*")) == []


# ----------------------------------------------------------------------------------------------
# genus messages name the real cause
# ----------------------------------------------------------------------------------------------

def test_genus_messages_name_the_cause():
    from _shapes import torus

    from tissuecarto.hygiene import MeshTopologyError
    from tissuecarto.moebius import wrap_moebius
    from tissuecarto.parametrize import map_to_sphere

    s = icosphere(2)
    stray = Mesh(np.vstack([s.vertices, [[5.0, 5.0, 5.0]]]), s.faces, name="keyframe")
    for call in (lambda: map_to_sphere(stray), lambda: wrap_moebius(stray, s)):
        with pytest.raises(MeshTopologyError) as exc:
            call()
        msg = str(exc.value)
        assert "mesh 'keyframe' has 1 unused vertex" in msg and "drop_unused_vertices" in msg
        assert "genus -1" not in msg
    two = Mesh(np.vstack([s.vertices, s.vertices + 5.0]), np.vstack([s.faces, s.faces + s.n_vertices]),
               name="two")
    with pytest.raises(MeshTopologyError, match="mesh 'two' has 2 components"):
        wrap_moebius(two, s)
    with pytest.raises(MeshTopologyError, match="1 handle \\(genus 1"):
        map_to_sphere(torus())
    with pytest.raises(MeshTopologyError, match="not closed genus 0.*1 boundary loop"):
        map_to_sphere(grid_disk(6))
    cut = _split_faces(s).replace(name="cut")
    with pytest.raises(MeshTopologyError, match="duplicate vertices that cut the surface"):
        map_to_sphere(cut)
    # the CLI prints it as one line with exit code 2 (a TissuecartoError)
    from tissuecarto.errors import TissuecartoError

    assert issubclass(MeshTopologyError, TissuecartoError)
    assert issubclass(MeshTopologyError, ValueError)


def test_uv_islands_with_unused_uv_vertices():
    from tissuecarto.uv import uv_islands

    d = grid_disk(4)
    uv = np.vstack([[[9.0, 9.0]], d.vertices[:, :2]])  # an unused UV vertex first
    m = d.replace(uv=uv, uv_faces=d.faces + 1)
    np.testing.assert_array_equal(uv_islands(m), np.zeros(d.n_faces, int))
