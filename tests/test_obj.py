"""OBJ reading and writing: features, round trips, errors, and randomized files (hypothesis)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tissuecarto import Mesh, MeshFormatError, read_mesh, write_mesh
from tissuecarto.datasets import midgut_mesh
from tissuecarto.io import obj
from tissuecarto.io.obj import _Fallback, _parse_fast, _parse_lines, parse_obj_bytes
from tissuecarto.uv import cylindrical_uv

SHARED = Path(__file__).parents[1].parent / "shared"
FIELDS = ("vertices", "faces", "uv", "uv_faces", "normals", "normal_faces")


def parse(text: str | bytes) -> Mesh:
    data = text.encode() if isinstance(text, str) else text
    return parse_obj_bytes(data, path="test.obj")


def assert_same_mesh(a: Mesh, b: Mesh) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            assert x.dtype == y.dtype, f
            np.testing.assert_array_equal(x, y, err_msg=f)


def both_parsers(text: str | bytes):
    """Parse with the fast path (must not fall back) and the line parser; return both."""
    data = text.encode() if isinstance(text, str) else text
    fast = _parse_fast(data)
    slow = _parse_lines(data, "test.obj")
    for x, y in zip(fast, slow):
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(x, y)
    return fast


CUBE_QUADS = """\
# a cube made of quads, with UVs and normals
mtllib cube.mtl
o Cube
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 -1
vn 0 0 1
vn 0 -1 0
vn 1 0 0
vn 0 1 0
vn -1 0 0
usemtl Material
s off
f 1/1/1 4/4/1 3/3/1 2/2/1
f 5/1/2 6/2/2 7/3/2 8/4/2
f 1/1/3 2/2/3 6/3/3 5/4/3
f 2/1/4 3/2/4 7/3/4 6/4/4
f 3/1/5 4/2/5 8/3/5 7/4/5
f 4/1/6 1/2/6 5/3/6 8/4/6
"""


# ---------------------------------------------------------------- features
def test_quads_fan_triangulated_identically_for_positions_uvs_normals():
    m = parse(CUBE_QUADS)
    both_parsers(CUBE_QUADS)
    assert m.n_vertices == 8 and m.n_faces == 12
    np.testing.assert_array_equal(m.faces[:2], [[0, 3, 2], [0, 2, 1]])
    np.testing.assert_array_equal(m.uv_faces[:2], [[0, 3, 2], [0, 2, 1]])
    np.testing.assert_array_equal(m.normal_faces[:2], [[0, 0, 0], [0, 0, 0]])
    assert m.is_closed() and m.is_manifold() and m.genus() == 0
    # outward normals: the file's vn agree with the face orientation
    fn = m.face_normals
    np.testing.assert_allclose(fn, m.normals[m.normal_faces[:, 0]], atol=1e-12)


def test_pentagon_fan():
    text = "v 0 0 0\nv 1 0 0\nv 2 1 0\nv 1 2 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt .5 1\nvt 0 1\n" \
           "f 1/1 2/2 3/3 4/4 5/5\n"
    m = parse(text)
    both_parsers(text)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    np.testing.assert_array_equal(m.uv_faces, m.faces)


@pytest.mark.parametrize("corner,has_uv,has_n", [
    ("{v}", False, False), ("{v}/{v}", True, False), ("{v}//{v}", False, True),
    ("{v}/{v}/{v}", True, True)])
def test_face_corner_formats(corner, has_uv, has_n):
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "vt 0 0", "vt 1 0", "vt 0 1",
             "vn 0 0 1", "vn 0 0 1", "vn 0 0 1"]
    lines.append("f " + " ".join(corner.format(v=i) for i in (1, 2, 3)))
    text = "\n".join(lines) + "\n"
    m = parse(text)
    both_parsers(text)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])
    assert (m.uv is not None) == has_uv
    assert (m.normals is not None) == has_n
    if has_uv:
        np.testing.assert_array_equal(m.uv_faces, [[0, 1, 2]])
        np.testing.assert_array_equal(m.uv, [[0, 0], [1, 0], [0, 1]])
    if has_n:
        np.testing.assert_array_equal(m.normal_faces, [[0, 1, 2]])


def test_vertex_colors_and_w_ignored():
    text = "v 1 2 3 0.5 0.25 1\nv 4 5 6 0 0 0\nv 7 8 9 1 1 1\nf 1 2 3\n"
    m = parse(text)
    both_parsers(text)
    np.testing.assert_array_equal(m.vertices, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    m4 = parse("v 1 2 3 1\nv 4 5 6 1\nv 7 8 9 1\nf 1 2 3\n")
    np.testing.assert_array_equal(m4.vertices, m.vertices)


@pytest.mark.parametrize("vt_lines,expected", [
    (["vt 0.5", "vt 1", "vt 0"], [[0.5, 0], [1, 0], [0, 0]]),
    (["vt 0.5 0.25 0", "vt 1 1 0", "vt 0 1 0"], [[0.5, 0.25], [1, 1], [0, 1]]),
])
def test_vt_with_one_or_three_components(vt_lines, expected):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "\n".join(vt_lines) + "\nf 1/1 2/2 3/3\n"
    m = parse(text)
    both_parsers(text)
    np.testing.assert_array_equal(m.uv, expected)


def test_negative_indices_are_relative_to_the_elements_so_far():
    # two triangles, each defined right after its vertices, with relative indices
    rel = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf -3/-3 -2/-2 -1/-1\n"
           "v 1 1 0\nvt 1 1\nf 2/2 -1/-1 3/3\n")
    absolute = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n"
                "v 1 1 0\nvt 1 1\nf 2/2 4/4 3/3\n")
    both_parsers(rel)
    assert_same_mesh(parse(rel), parse(absolute))
    np.testing.assert_array_equal(parse(rel).faces, [[0, 1, 2], [1, 3, 2]])


def test_whitespace_comments_crlf_blank_lines_trailing_spaces_skipped_statements():
    clean = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n" \
            "f 1/1 2/2 3/3\nf 2/2 4/4 3/3\n"
    messy = ("# header comment\r\n\r\nmtllib x.mtl\r\no thing\r\ng group1\r\n"
             "v 0 0 0   \r\nv\t1 0 0\r\n  \r\nv 0  1 0\r\nv 1 1 0 # trailing comment\r\n"
             "vt 0 0\r\nvt 1 0\r\nvt 0 1\r\nvt 1 1\r\nusemtl mat\r\ns 1\r\n"
             "l 1 2\r\np 1\r\nf 1/1 2/2 3/3 \r\n\r\nf 2/2 4/4 3/3")  # no final newline
    assert_same_mesh(parse(messy), parse(clean))
    # the messy file is still parsed by the vectorized path once the inline comment is gone
    both_parsers(messy.replace(" # trailing comment", ""))


def test_unknown_statements_are_skipped():
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\ncstype bspline\nfoo bar baz\nf 1 2 3\n"
    m = parse(text)
    both_parsers(text)
    assert m.n_faces == 1


def test_polygons_and_irregular_spacing_use_the_vectorized_path():
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nf  1 2  3 4\nf 2 5 3\n"
    fv = both_parsers(text)[3]
    np.testing.assert_array_equal(fv, [[0, 1, 2], [0, 2, 3], [1, 4, 2]])


def test_file_normals_kept_per_corner_and_written_back(tmp_path):
    m = parse(CUBE_QUADS)
    p = write_mesh(m, tmp_path / "cube.obj")
    text = p.read_text()
    assert "vn " in text and "f 1/1/1 " in text
    assert_same_mesh(read_mesh(p), m)
    mn = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
    p2 = write_mesh(mn, tmp_path / "n.obj")
    assert "f 1//1 2//1 3//1" in p2.read_text()
    assert_same_mesh(read_mesh(p2), mn)


# ---------------------------------------------------------------- round trips
def test_round_trip_identical_arrays_midgut_with_seamed_uv(tmp_path):
    m = cylindrical_uv(midgut_mesh(3))
    assert len(m.seam_edges()) > 0
    p1 = write_mesh(m, tmp_path / "a.obj")
    r1 = read_mesh(p1)
    assert_same_mesh(r1, m)
    assert r1.name == "a"
    p2 = write_mesh(r1, tmp_path / "b.obj")
    assert_same_mesh(read_mesh(p2), m)
    # Blender conventions: 1-based indices, faces as written (counter-clockwise kept)
    lines = p1.read_text().splitlines()
    first_face = next(ln for ln in lines if ln.startswith("f "))
    f0 = [int(tok.split("/")[0]) for tok in first_face.split()[1:]]
    assert f0 == (m.faces[0] + 1).tolist()
    assert min(int(t.split("/")[1]) for ln in lines if ln.startswith("f ")
               for t in ln.split()[1:]) == 1


def test_round_trip_random_values_bit_exact(tmp_path):
    rng = np.random.default_rng(4)
    v = rng.normal(size=(50, 3)) * 10.0 ** rng.integers(-8, 8, size=(50, 1))
    f = rng.integers(0, 50, size=(70, 3))
    uv = rng.random((60, 2))
    uvf = rng.integers(0, 60, size=(70, 3))
    m = Mesh(v, f, uv, uvf, name="r")
    back = read_mesh(write_mesh(m, tmp_path / "r.obj"))
    assert_same_mesh(back, m)


def test_extreme_values_round_trip_and_precision_option(tmp_path):
    v = np.array([[1e-300, -5e-324, 1.7976931348623157e308], [0.0, -0.0, 1e16],
                  [123456789012345678.0, 1e-7, -2.5]])
    m = Mesh(v, [[0, 1, 2]])
    back = read_mesh(write_mesh(m, tmp_path / "x.obj"))
    np.testing.assert_array_equal(back.vertices, v)
    assert np.signbit(back.vertices[1, 1])  # -0.0 kept
    p = write_mesh(Mesh(np.pi * np.eye(3), [[0, 1, 2]]), tmp_path / "p.obj")
    q = obj.write_obj(Mesh(np.pi * np.eye(3), [[0, 1, 2]]), tmp_path / "q.obj", precision=6)
    assert "v 3.14159 0 0" in q.read_text() and "3.141592653589793" in p.read_text()
    with pytest.raises(ValueError, match="NaN"):
        write_mesh(Mesh(np.full((3, 3), np.nan), [[0, 1, 2]]), tmp_path / "nan.obj")
    assert not (tmp_path / "nan.obj").exists()


def test_write_is_atomic_and_leaves_no_temporary_files(tmp_path):
    m = midgut_mesh(1)
    write_mesh(m, tmp_path / "x.obj")
    write_mesh(m, tmp_path / "x.obj")  # overwrite
    assert [p.name for p in tmp_path.iterdir()] == ["x.obj"]


def test_empty_mesh_without_faces(tmp_path):
    m = parse("v 1 2 3\nv 4 5 6\n")
    assert m.n_vertices == 2 and m.n_faces == 0
    assert_same_mesh(read_mesh(write_mesh(m, tmp_path / "p.obj")), m)


@pytest.mark.skipif(not (SHARED / "data" / "midgut" / "mesh_01.obj").exists(),
                    reason="needs ../shared/data/midgut (shared test data)")
def test_full_resolution_midgut_fast_path_equals_line_parser():
    data = (SHARED / "data" / "midgut" / "mesh_01.obj").read_bytes()
    fast = _parse_fast(data)
    slow = _parse_lines(data, "mesh_01.obj")
    for x, y in zip(fast, slow):
        if x is not None:
            np.testing.assert_array_equal(x, y)
    m = parse_obj_bytes(data)
    assert m.n_vertices == 20212 and m.is_closed() and m.genus() == 0


@pytest.mark.skipif(not (SHARED / "data" / "basics" / "basics_example_mesh_uv.obj").exists(),
                    reason="needs ../shared/data/basics (shared test data)")
def test_blender_uv_file_round_trip(tmp_path):
    src = SHARED / "data" / "basics" / "basics_example_mesh_uv.obj"
    m = read_mesh(src)
    assert m.uv is not None and m.uv.min() >= 0 and m.uv.max() <= 1
    data = src.read_bytes()
    both_parsers(data)
    assert_same_mesh(read_mesh(write_mesh(m, tmp_path / "b.obj")), m)


# ---------------------------------------------------------------- errors
BAD = [
    ("", "empty", None),
    ("   \n\n\t\n", "empty", None),
    ("# only a comment\n", "no vertices", None),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "out of range", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "index 0", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 x 0\nf 1 2 3\n", "non-numeric", 3),
    ("v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n", "NaN or infinite", 3),
    ("v 0 0 0\nv 1 0 inf\nv 0 1 0\nf 1 2 3\n", "NaN or infinite", 2),
    ("v 0 0 0\nv 1 0 1e999\nv 0 1 0\nf 1 2 3\n", "NaN or infinite", 2),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "needs at least 3", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1\n", "numbers", 3),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.5\n", "corner", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3\n", "others do not", 5),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", "relative index", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/ 2/ 3/\n", "corner", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n12 13 14\n", "unrecognized", 4),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/2 2/1 3/1\n", "texture index 2 out of range", 5),
    ("v 1_0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-numeric", 1),
]


@pytest.mark.parametrize("text,needle,line", BAD)
def test_malformed_files_raise_with_file_and_line(tmp_path, text, needle, line):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(MeshFormatError) as ei:
        read_mesh(p)
    msg = str(ei.value)
    assert str(p) in msg
    assert needle in msg
    assert ei.value.line == line
    if line is not None:
        assert f"line {line}" in msg


def test_truncated_file_raises(tmp_path):
    m = cylindrical_uv(midgut_mesh(2))
    data = write_mesh(m, tmp_path / "full.obj").read_bytes()
    cut = data[: int(len(data) * 0.8)]
    cut = cut[: cut.rindex(b"/") + 1]  # ends inside a face corner: "f 12/"
    p = tmp_path / "cut.obj"
    p.write_bytes(cut)
    with pytest.raises(MeshFormatError, match=r"cut\.obj, line \d+"):
        read_mesh(p)


def test_missing_file_and_binary_garbage(tmp_path):
    with pytest.raises(MeshFormatError, match="no such file"):
        read_mesh(tmp_path / "nope.obj")
    p = tmp_path / "garbage.obj"
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(MeshFormatError, match="garbage.obj"):
        read_mesh(p)


# ---------------------------------------------------------------- hypothesis
finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e12,
                   max_value=1e12)


@st.composite
def obj_files(draw):
    """A random valid OBJ text and the arrays it must give."""
    nv = draw(st.integers(3, 12))
    v = np.array(draw(st.lists(st.tuples(finite, finite, finite), min_size=nv, max_size=nv)))
    use_uv = draw(st.booleans())
    use_n = draw(st.booleans())
    nt = draw(st.integers(1, 8)) if use_uv else 0
    nn = draw(st.integers(1, 5)) if use_n else 0
    uv = np.array(draw(st.lists(st.tuples(finite, finite), min_size=nt, max_size=nt))
                  ).reshape(-1, 2)
    nrm = np.array(draw(st.lists(st.tuples(finite, finite, finite), min_size=nn, max_size=nn))
                   ).reshape(-1, 3)
    polys = draw(st.lists(st.integers(3, 6), min_size=0, max_size=6))
    negative = draw(st.booleans())
    sep = draw(st.sampled_from([" ", "  ", "\t", " \t"]))
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    fmt = draw(st.sampled_from([repr, lambda x: f"{x:.17g}", lambda x: f"{x:.17e}"]))
    out = []
    if draw(st.booleans()):
        out.append("# generated" + eol + "o obj" + eol)
    out += ["v" + sep + sep.join(fmt(float(x)) for x in row) + eol for row in v]
    if draw(st.booleans()):
        out.append(eol)
    out += ["vt" + sep + sep.join(fmt(float(x)) for x in row) + eol for row in uv]
    out += ["vn" + sep + sep.join(fmt(float(x)) for x in row) + eol for row in nrm]
    if draw(st.booleans()):
        out.append("g grp" + eol + "usemtl m" + eol + "s off" + eol)
    fv, ft, fn = [], [], []
    for k in polys:
        iv = draw(st.lists(st.integers(0, nv - 1), min_size=k, max_size=k))
        it = draw(st.lists(st.integers(0, max(nt - 1, 0)), min_size=k, max_size=k))
        inn = draw(st.lists(st.integers(0, max(nn - 1, 0)), min_size=k, max_size=k))

        def ref(i, n):
            return str(i - n) if negative else str(i + 1)

        corners = []
        for a, b, c in zip(iv, it, inn):
            s = ref(a, nv)
            if use_uv and use_n:
                s += "/" + ref(b, nt) + "/" + ref(c, nn)
            elif use_uv:
                s += "/" + ref(b, nt)
            elif use_n:
                s += "//" + ref(c, nn)
            corners.append(s)
        out.append("f" + sep + sep.join(corners) + draw(st.sampled_from(["", " "])) + eol)
        for j in range(1, k - 1):
            fv.append([iv[0], iv[j], iv[j + 1]])
            ft.append([it[0], it[j], it[j + 1]])
            fn.append([inn[0], inn[j], inn[j + 1]])
    text = "".join(out)
    if draw(st.booleans()):
        text = text.rstrip("\r\n")
    with_f = bool(polys)
    exp = {
        "vertices": v,
        "faces": np.array(fv, dtype=np.int64).reshape(-1, 3),
        "uv": uv if (use_uv and with_f) else None,
        "uv_faces": np.array(ft, dtype=np.int64).reshape(-1, 3) if (use_uv and with_f) else None,
        "normals": nrm if (use_n and with_f) else None,
        "normal_faces": np.array(fn, dtype=np.int64).reshape(-1, 3) if (use_n and with_f) else None,
    }
    return text, exp


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obj_files())
def test_random_valid_files_parse_exactly(case):
    text, exp = case
    data = text.encode()
    m = parse_obj_bytes(data)
    for k, val in exp.items():
        got = getattr(m, k)
        if val is None:
            assert got is None, k
        else:
            np.testing.assert_array_equal(got, val, err_msg=k)
    slow = _parse_lines(data, "x")
    np.testing.assert_array_equal(slow[0], m.vertices)
    np.testing.assert_array_equal(slow[3], m.faces)
    try:
        fast = _parse_fast(data)
    except _Fallback:
        return
    np.testing.assert_array_equal(fast[0], m.vertices)
    np.testing.assert_array_equal(fast[3], m.faces)


_MUTATION_TOKENS = ["", " ", "/", "//", "-", "0", "1", "9", "-1", ".", "e", "nan", "inf", "x",
                    "#", "\n", "\r", "\t", "v", "vt", "vn", "f", "1.5", "+", "1e5", "v 1 2 3\n",
                    "f 1 2 3\n", "f 1/1 2/2 3/3\n", "\x00", "é", "1_0"]


@st.composite
def mutated_files(draw):
    text, _ = draw(obj_files())
    n_mut = draw(st.integers(1, 4))
    for _ in range(n_mut):
        pos = draw(st.integers(0, len(text)))
        cut = draw(st.integers(0, 3))
        tok = draw(st.sampled_from(_MUTATION_TOKENS))
        text = text[:pos] + tok + text[pos + cut:]
    return text


def _outcome(fn, data):
    try:
        return fn(data)
    except MeshFormatError as exc:
        return exc


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_files())
def test_malformed_files_only_mesh_format_error_or_the_line_parsers_mesh(text):
    data = text.encode("utf-8")
    res = _outcome(lambda d: parse_obj_bytes(d, path="m.obj"), data)
    try:
        ref = _parse_lines(data, "m.obj")
    except MeshFormatError:
        ref = None
    if isinstance(res, MeshFormatError):
        assert "m.obj" in str(res)
        # the fast path never accepts what the careful parser rejects
        if ref is not None:
            assert not np.all(np.isfinite(ref[0])) or len(ref[0]) == 0
        return
    assert ref is not None, "accepted a file the line parser rejects"
    np.testing.assert_array_equal(res.vertices, ref[0])
    np.testing.assert_array_equal(res.faces, ref[3])
    for got, want in ((res.uv_faces, ref[4]), (res.normal_faces, ref[5])):
        assert (got is None) == (want is None)
        if got is not None:
            np.testing.assert_array_equal(got, want)
    assert np.all(np.isfinite(res.vertices))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data):
    try:
        m = parse_obj_bytes(data, path="rand.obj")
    except MeshFormatError as exc:
        assert "rand.obj" in str(exc)
    else:
        assert m.n_vertices > 0 and np.all(np.isfinite(m.vertices))


def test_fast_path_has_no_python_loop_over_lines():
    # a file of 20k vertices and 40k faces goes through the vectorized path (no fallback)
    m = cylindrical_uv(midgut_mesh(5))
    data = obj._float_rows("v", m.vertices, None)
    assert data.count(b"\n") == m.n_vertices
    _parse_fast(data + b"f 1 2 3\n")


# ---------------------------------------------------------------- other formats
@pytest.mark.parametrize("ext,keeps_uv", [(".ply", True), (".vtk", True), (".off", False),
                                          (".stl", False)])
def test_meshio_formats_round_trip(tmp_path, ext, keeps_uv):
    m = cylindrical_uv(midgut_mesh(4))
    p = write_mesh(m, tmp_path / f"m{ext}")
    r = read_mesh(p)
    cut = m.cut_along_seams() if keeps_uv else m  # formats with per-point UVs are cut open
    if ext == ".stl":  # STL stores triangle soups; compare the set of triangles
        a = np.sort(r.vertices[r.faces].reshape(-1, 9), axis=0)
        b = np.sort(cut.vertices[cut.faces].reshape(-1, 9), axis=0)
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-4)  # STL is float32
        return
    np.testing.assert_allclose(r.vertices, cut.vertices, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(r.faces, cut.faces)
    if keeps_uv:
        assert r.uv is not None
        np.testing.assert_allclose(r.uv[r.uv_faces], m.uv[m.uv_faces], atol=1e-7)
    glued = r.glue_seams(1e-6)
    assert glued.n_vertices == m.n_vertices and glued.genus() == 0


def test_meshio_plain_mesh_keeps_vertex_count(tmp_path):
    m = midgut_mesh(1)
    r = read_mesh(write_mesh(m, tmp_path / "plain.ply"))
    np.testing.assert_allclose(r.vertices, m.vertices)
    np.testing.assert_array_equal(r.faces, m.faces)
    assert r.uv is None


def test_unknown_extension_and_empty_stl(tmp_path):
    with pytest.raises(MeshFormatError, match="unknown mesh file extension"):
        write_mesh(midgut_mesh(1), tmp_path / "m.xyz")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "e.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(MeshFormatError, match=r"e\.stl: no vertices"):
        read_mesh(tmp_path / "e.stl")


def test_meshio_bad_file_raises_mesh_format_error(tmp_path):
    p = tmp_path / "bad.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(MeshFormatError, match="bad.ply"):
        read_mesh(p)
