"""Wavefront OBJ reading and writing, vectorized.

The reader classifies lines and parses all numbers of a kind with one numpy call; polygons
are fan-triangulated identically for positions, UVs and normals. Any file the fast path does
not fully understand (unusual whitespace, mixed face formats, bad tokens) is re-read by a
line-by-line parser, which either yields the same arrays or raises :class:`MeshFormatError`
naming the line. Supported: ``v`` (optionally with ``w`` or ``r g b``), ``vt``, ``vn``, faces
``v``, ``v/vt``, ``v//vn``, ``v/vt/vn``, negative (relative) indices, comments, CRLF, blank
lines; ``o g s usemtl mtllib l p vp`` and other statements are skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import MeshFormatError
from ..mesh import Mesh
from .atomic import atomic_path

__all__ = ["read_obj", "write_obj", "parse_obj_bytes"]

_SPACE, _NL, _SLASH = 32, 10, 47
_SKIP_KEYWORDS = {b"o", b"g", b"s", b"usemtl", b"mtllib", b"l", b"p", b"vp", b"cstype", b"deg",
                  b"curv", b"surf", b"parm", b"end", b"mg", b"lod", b"shadow_obj", b"trace_obj",
                  b"bevel", b"c_interp", b"d_interp", b"ctech", b"stech", b"maplib", b"usemap"}

# line kinds of the fast path
_EMPTY, _V, _VT, _VN, _F, _SKIP, _OTHER = range(7)


class _Fallback(Exception):
    """The fast path cannot decide; use the line parser."""


def read_obj(path: str | os.PathLike) -> Mesh:
    """Read an OBJ file into a :class:`Mesh`.

    Parameters
    ----------
    path : path-like
        The ``.obj`` file.

    Returns
    -------
    Mesh
        With ``uv``/``uv_faces`` if the faces reference ``vt`` entries, and
        ``normals``/``normal_faces`` if they reference ``vn`` entries.

    Raises
    ------
    MeshFormatError
        For empty or truncated files, out-of-range or zero indices, non-numeric tokens,
        NaN or infinite coordinates, faces with fewer than 3 vertices.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshFormatError(f"cannot read file ({exc.strerror or exc})", path) from None
    return parse_obj_bytes(data, name=path.stem, path=path)


def parse_obj_bytes(data: bytes, name: str = "", path: object = "<bytes>") -> Mesh:
    """Parse the bytes of an OBJ file; see :func:`read_obj`."""
    try:
        arrays = _parse_fast(data)
    except _Fallback:
        arrays = _parse_lines(data, path)
    v, vt, vn, fv, ft, fn = arrays
    _validate(v, vt, vn, fv, ft, fn, data, path)
    uv = vt if ft is not None else None
    nrm = vn if fn is not None else None
    return Mesh(v, fv, uv, ft, nrm, fn, name=name)


# ------------------------------------------------------------------ fast path
def _parse_fast(data: bytes):
    if len(data) == 0:
        raise _Fallback
    b = np.frombuffer(data, dtype=np.uint8)
    if b[-1] != _NL:
        b = np.concatenate([b, np.array([_NL], np.uint8)])
    else:
        b = b.copy()
    b[(b == 13) | (b == 9)] = _SPACE  # CR and tabs are whitespace
    nl = np.flatnonzero(b == _NL)
    starts = np.concatenate([[0], nl[:-1] + 1])
    lengths = nl - starts  # without the newline
    c0 = b[starts]
    c1 = np.where(lengths > 1, b[np.minimum(starts + 1, len(b) - 1)], _NL)
    c2 = np.where(lengths > 2, b[np.minimum(starts + 2, len(b) - 1)], _NL)
    kind = np.full(len(starts), _OTHER, dtype=np.int8)
    blank_or_space = (c1 == _SPACE) | (c1 == _NL)
    kind[lengths == 0] = _EMPTY
    kind[(c0 == ord("#"))] = _SKIP
    kind[(c0 == ord("v")) & (c1 == _SPACE)] = _V
    kind[(c0 == ord("v")) & (c1 == ord("t")) & (c2 == _SPACE)] = _VT
    kind[(c0 == ord("v")) & (c1 == ord("n")) & (c2 == _SPACE)] = _VN
    kind[(c0 == ord("f")) & (c1 == _SPACE)] = _F
    for ch in b"ogslp":
        kind[(c0 == ch) & blank_or_space] = _SKIP
    kind[(c0 == ord("u")) | (c0 == ord("m"))] = _OTHER  # usemtl/mtllib: checked below
    other = np.flatnonzero(kind == _OTHER)
    if len(other) > 64:
        raise _Fallback
    for i in other.tolist():  # at most a few header lines
        word = bytes(b[starts[i]:nl[i]]).split(maxsplit=1)
        if word and word[0] in _SKIP_KEYWORDS:
            kind[i] = _SKIP
        else:
            raise _Fallback
    if not np.any(kind == _F) and not np.any(kind == _V):
        raise _Fallback
    byte_kind = np.repeat(kind, lengths + 1)
    # blank the keyword characters so that only numbers (and slashes) remain
    for k, width in ((_V, 1), (_VT, 2), (_VN, 2), (_F, 1)):
        s = starts[kind == k]
        for off in range(width):
            b[s + off] = _SPACE
    v = _numbers(b, byte_kind, kind, _V, (3, 4, 6, 7))
    vt = _numbers(b, byte_kind, kind, _VT, (1, 2, 3))
    vn = _numbers(b, byte_kind, kind, _VN, (3,))
    v = v[:, :3]
    vt = vt[:, :2] if vt.shape[1] >= 2 else np.column_stack([vt[:, 0], np.zeros(len(vt))])
    fv, ft, fn = _faces(b, byte_kind, kind, len(v), len(vt), len(vn))
    return v, vt, vn, fv, ft, fn


def _token_counts(sel: np.ndarray, line_ends: np.ndarray) -> np.ndarray:
    """Tokens per line of a byte selection whose lines end at ``line_ends`` (newline index)."""
    ws = (sel == _SPACE) | (sel == _NL)
    tok_start = ~ws & np.concatenate([[True], ws[:-1]])
    cum = np.cumsum(tok_start)
    at_end = cum[line_ends]
    return np.diff(np.concatenate([[0], at_end]))


def _numbers(b, byte_kind, kind, k, allowed_cols) -> np.ndarray:
    n_lines = int(np.count_nonzero(kind == k))
    if n_lines == 0:
        return np.zeros((0, 3 if k != _VT else 2))
    sel = b[byte_kind == k]
    ends = np.flatnonzero(sel == _NL)
    counts = _token_counts(sel, ends)
    cols = int(counts[0])
    if cols not in allowed_cols or np.any(counts != cols):
        raise _Fallback
    try:
        vals = np.fromstring(sel.tobytes(), dtype=np.float64, sep=" ")
    except ValueError:
        raise _Fallback from None
    if vals.size != n_lines * cols:
        raise _Fallback
    return vals.reshape(n_lines, cols)


def _faces(b, byte_kind, kind, nv, nvt, nvn):
    face_lines = np.flatnonzero(kind == _F)
    if len(face_lines) == 0:
        return np.zeros((0, 3), np.int64), None, None
    sel = b[byte_kind == _F]
    ends = np.flatnonzero(sel == _NL)
    corners = _token_counts(sel, ends)
    if np.any(corners < 3):
        raise _Fallback
    is_slash = sel == _SLASH
    slashes = np.diff(np.concatenate([[0], np.cumsum(is_slash)[ends]]))
    dbl = is_slash & np.concatenate([is_slash[1:], [False]])
    doubles = np.diff(np.concatenate([[0], np.cumsum(dbl)[ends]]))
    per = slashes[0] // corners[0]
    if per not in (0, 1, 2) or np.any(slashes != per * corners):
        raise _Fallback
    has_double = doubles[0] > 0
    if has_double and (per != 2 or np.any(doubles != corners)):
        raise _Fallback
    if not has_double and np.any(doubles != 0):
        raise _Fallback
    fields = {0: 1, 1: 2, 2: 2 if has_double else 3}[int(per)]
    sel = sel.copy()
    sel[is_slash] = _SPACE
    try:
        vals = np.fromstring(sel.tobytes(), dtype=np.int64, sep=" ")
    except ValueError:
        raise _Fallback from None
    total = int(corners.sum())
    if vals.size != total * fields:
        raise _Fallback
    vals = vals.reshape(total, fields)
    # counts of each element kind defined before every face line, for negative indices
    before = {kk: np.cumsum(kind == kk)[face_lines] for kk in (_V, _VT, _VN)}
    line_of_corner = np.repeat(np.arange(len(face_lines)), corners)

    def resolve(col, kk, n):
        raw = vals[:, col]
        if np.any(raw == 0):
            raise _Fallback
        nb = before[kk][line_of_corner]
        idx = np.where(raw > 0, raw - 1, nb + raw)
        if np.any(idx < 0) or np.any(idx >= n):
            raise _Fallback
        return idx

    vi = resolve(0, _V, nv)
    ti = ni = None
    if fields == 2 and not has_double:
        ti = resolve(1, _VT, nvt)
    elif fields == 2:
        ni = resolve(1, _VN, nvn)
    elif fields == 3:
        ti = resolve(1, _VT, nvt)
        ni = resolve(2, _VN, nvn)
    tri = _fan(corners)
    return vi[tri], (None if ti is None else ti[tri]), (None if ni is None else ni[tri])


def _fan(corners: np.ndarray) -> np.ndarray:
    """(t, 3) corner indices fan-triangulating polygons of the given corner counts."""
    corners = np.asarray(corners, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(corners)[:-1]])
    ntri = corners - 2
    poly = np.repeat(np.arange(len(corners)), ntri)
    first_tri = np.concatenate([[0], np.cumsum(ntri)[:-1]])
    j = np.arange(int(ntri.sum())) - first_tri[poly] + 1
    o = offsets[poly]
    return np.stack([o, o + j, o + j + 1], axis=1)


# ------------------------------------------------------------------ line parser
def _parse_lines(data: bytes, path):
    """Careful line-by-line parser: same result as the fast path, precise errors."""
    if len(data.strip()) == 0:
        raise MeshFormatError("file is empty", path)
    v, vt, vn = [], [], []
    corners_v, corners_t, corners_n, counts, face_lineno = [], [], [], [], []
    for lineno, raw in enumerate(data.split(b"\n"), start=1):
        line = raw.replace(b"\r", b" ").replace(b"\t", b" ").strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        key = parts[0]
        if key in (b"v", b"vt", b"vn"):
            try:
                nums = [float(x) for x in parts[1:]]
            except ValueError:
                raise MeshFormatError(f"non-numeric coordinate in {key.decode()!r} line", path,
                                      lineno) from None
            need = {b"v": 3, b"vt": 1, b"vn": 3}[key]
            if len(nums) < need:
                raise MeshFormatError(
                    f"{key.decode()!r} line has {len(nums)} numbers, needs at least {need}",
                    path, lineno)
            if not all(np.isfinite(nums)):
                raise MeshFormatError(f"NaN or infinite value in {key.decode()!r} line", path,
                                      lineno)
            if key == b"v":
                v.append(nums[:3])
            elif key == b"vt":
                vt.append((nums + [0.0])[:2])
            else:
                vn.append(nums[:3])
        elif key == b"f":
            toks = parts[1:]
            if len(toks) < 3:
                raise MeshFormatError(f"face has {len(toks)} vertices, needs at least 3", path,
                                      lineno)
            for tok in toks:
                fields = tok.split(b"/")
                if len(fields) > 3 or fields[0] == b"":
                    raise MeshFormatError(f"malformed face corner {tok.decode(errors='replace')!r}",
                                          path, lineno)
                try:
                    ids = [int(x) if x else None for x in fields]
                except ValueError:
                    raise MeshFormatError(
                        f"non-integer index in face corner {tok.decode(errors='replace')!r}",
                        path, lineno) from None
                ids += [None] * (3 - len(ids))
                for slot, (idx, n, store) in enumerate(
                        zip(ids, (len(v), len(vt), len(vn)), (corners_v, corners_t, corners_n))):
                    if idx is None:
                        store.append(None)
                        continue
                    if idx == 0:
                        raise MeshFormatError("index 0 in face (OBJ indices start at 1)", path,
                                              lineno)
                    store.append(idx - 1 if idx > 0 else n + idx)
                    if idx < 0 and n + idx < 0:
                        raise MeshFormatError(f"relative index {idx} before the first element",
                                              path, lineno)
            counts.append(len(toks))
            face_lineno.append(lineno)
        elif key in _SKIP_KEYWORDS or key.isalpha():
            continue  # unknown statements are skipped like the standard asks
        else:
            raise MeshFormatError(f"unrecognized line starting with {key.decode(errors='replace')!r}",
                                  path, lineno)
    if not v:
        raise MeshFormatError("no vertices ('v' lines) in file", path)
    nv, nvt, nvn = len(v), len(vt), len(vn)
    counts_a = np.array(counts, dtype=np.int64)
    line_of_corner = np.repeat(np.array(face_lineno, dtype=np.int64), counts_a) if counts else []

    def column(store, n, what):
        present = [x is not None for x in store]
        if not any(present):
            return None
        if not all(present):
            k = present.index(False)
            raise MeshFormatError(f"some faces have {what} indices and others do not", path,
                                  int(line_of_corner[k]))
        arr = np.array(store, dtype=np.int64)
        bad = np.flatnonzero((arr < 0) | (arr >= n))
        if len(bad):
            raise MeshFormatError(
                f"{what} index {arr[bad[0]] + 1} out of range (file has {n})", path,
                int(line_of_corner[bad[0]]))
        return arr

    vi = column(corners_v, nv, "vertex")
    ti = column(corners_t, nvt, "texture")
    ni = column(corners_n, nvn, "normal")
    if vi is None:
        fv = np.zeros((0, 3), np.int64)
        return np.array(v, float), np.array(vt, float).reshape(-1, 2), \
            np.array(vn, float).reshape(-1, 3), fv, None, None
    tri = _fan(counts_a)
    return (np.array(v, float), np.array(vt, float).reshape(-1, 2),
            np.array(vn, float).reshape(-1, 3), vi[tri],
            None if ti is None else ti[tri], None if ni is None else ni[tri])


def _validate(v, vt, vn, fv, ft, fn, data, path):
    """Checks both parsers share; for errors found here, find the line with the line parser."""
    if len(v) == 0:
        raise MeshFormatError("no vertices ('v' lines) in file", path)
    bad = not (np.all(np.isfinite(v)) and np.all(np.isfinite(vt)) and np.all(np.isfinite(vn)))
    if bad:
        _parse_lines(data, path)  # raises with the line number
        raise MeshFormatError("NaN or infinite coordinate", path)


# ------------------------------------------------------------------ writer
def _fmt_rows(prefix: str, arr: np.ndarray, fmt: str) -> str:
    if len(arr) == 0:
        return ""
    cols = arr.shape[1]
    row = prefix + (" " + fmt) * cols + "\n"
    return (row * len(arr)) % tuple(arr.ravel().tolist())


def write_obj(mesh: Mesh, path: str | os.PathLike, precision: int = 17) -> Path:
    """Write a mesh to OBJ (1-based indices, counter-clockwise faces, as Blender expects).

    Coordinates are written with ``precision`` significant digits; the default 17 makes a
    read-back give bit-identical float64 arrays. UVs are written as ``vt``, file normals as
    ``vn``. The write is atomic.
    """
    path = Path(path)
    fmt = f"%.{int(precision)}g"
    parts = [f"# tissuecarto OBJ: {mesh.n_vertices} vertices, {mesh.n_faces} faces\n"]
    if mesh.name:
        parts.append(f"o {mesh.name}\n")
    parts.append(_fmt_rows("v", mesh.vertices, fmt))
    if mesh.uv is not None:
        parts.append(_fmt_rows("vt", mesh.uv, fmt))
    if mesh.normals is not None:
        parts.append(_fmt_rows("vn", mesh.normals, fmt))
    f = mesh.faces + 1
    if mesh.uv is not None and mesh.normals is not None:
        cols = np.stack([f, mesh.uv_faces + 1, mesh.normal_faces + 1], axis=2).reshape(-1, 9)
        parts.append(_fmt_rows_corner(cols, "%d/%d/%d"))
    elif mesh.uv is not None:
        cols = np.stack([f, mesh.uv_faces + 1], axis=2).reshape(-1, 6)
        parts.append(_fmt_rows_corner(cols, "%d/%d"))
    elif mesh.normals is not None:
        cols = np.stack([f, mesh.normal_faces + 1], axis=2).reshape(-1, 6)
        parts.append(_fmt_rows_corner(cols, "%d//%d"))
    else:
        parts.append(_fmt_rows("f", f, "%d"))
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            fh.writelines(parts)
    return path


def _fmt_rows_corner(cols: np.ndarray, corner: str) -> str:
    if len(cols) == 0:
        return ""
    row = "f " + " ".join([corner] * 3) + "\n"
    return (row * len(cols)) % tuple(cols.ravel().tolist())
