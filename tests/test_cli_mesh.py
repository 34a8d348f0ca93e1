"""The ``tissuecarto info`` and ``tissuecarto uv`` subcommands."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _shapes import annulus, icosphere, torus

from tissuecarto import read_mesh, write_mesh
from tissuecarto.cli import main
from tissuecarto.datasets import midgut_mesh
from tissuecarto.uv import flipped_triangles


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_info_text_and_json(tmp_path, capsys):
    p = write_mesh(torus(), tmp_path / "torus.obj")
    code, out, err = run(["info", p], capsys)
    assert code == 0 and err == ""
    assert "vertices        288" in out and "genus           1" in out
    assert "UV map          none" in out
    code, out, _ = run(["info", p, "--json"], capsys)
    info = json.loads(out)
    assert info["vertices"] == 288 and info["faces"] == 576 and info["genus"] == 1
    assert info["euler_characteristic"] == 0 and info["manifold"] and info["closed"]
    ring = write_mesh(annulus(), tmp_path / "ring.ply")
    info = json.loads(run(["info", ring, "--json"], capsys)[1])
    assert info["boundary_loops"] == 2 and info["genus"] == 0


def test_uv_then_info_reports_seams_and_flips(tmp_path, capsys):
    src = write_mesh(icosphere(3).transform(np.diag([1.0, 1.0, 2.0, 1.0])), tmp_path / "e.obj")
    out_obj, png = tmp_path / "e_uv.obj", tmp_path / "e_uv.png"
    code, out, err = run(["uv", src, "--method", "spherical", "--out", out_obj, "--plot", png],
                         capsys)
    assert code == 0 and err == ""
    assert "0 flipped UV triangles" in out and str(out_obj) in out
    assert png.read_bytes()[:4] == b"\x89PNG"
    m = read_mesh(out_obj)
    assert m.uv is not None and m.uv.min() >= 0 and m.uv.max() <= 1
    info = json.loads(run(["info", out_obj, "--json"], capsys)[1])
    assert info["uv_vertices"] == len(m.uv) and info["seam_edges"] == len(m.seam_edges()) > 0
    assert info["flipped_uv_triangles"] == 0 and info["uv_islands"] == 1


def test_uv_repair_and_axis_options(tmp_path, capsys):
    src = write_mesh(midgut_mesh(1), tmp_path / "gut.obj")
    out_obj = tmp_path / "gut_uv.obj"
    code, out, _ = run(["uv", src, "--repair", "--axis", "1,0,0", "--out", out_obj, "-q"],
                       capsys)
    assert code == 0 and out == ""
    repaired = read_mesh(out_obj)
    code, _, _ = run(["uv", src, "--axis", "x", "--out", tmp_path / "raw.obj", "-q"], capsys)
    raw = read_mesh(tmp_path / "raw.obj")
    assert flipped_triangles(repaired).sum() < flipped_triangles(raw).sum()
    code, _, err = run(["uv", src, "--axis", "sideways", "--out", out_obj], capsys)
    assert code == 2 and "--axis" in err


@pytest.mark.parametrize("content", ["v 0 0 0\nv 1 0 0\nf 1 2 9\n", ""])
def test_bad_mesh_is_one_line_and_exit_code_2(tmp_path, capsys, content):
    p = tmp_path / "bad.obj"
    p.write_text(content)
    for cmd in (["info", p], ["uv", p, "--out", tmp_path / "o.obj"]):
        code, out, err = run(cmd, capsys)
        assert code == 2 and out == ""
        assert err.count("\n") == 1 and "bad.obj" in err and "Traceback" not in err
    code, _, err = run(["info", tmp_path / "missing.obj"], capsys)
    assert code == 2 and "missing.obj" in err


def test_a_closed_stdout_ends_quietly(tmp_path):
    """``tissuecarto info MESH | head -1``: the reader is gone before the table is written;
    the command ends with 141 (SIGPIPE's shell code) and no traceback."""
    import os
    import subprocess
    import sys

    p = write_mesh(torus(), tmp_path / "torus.obj")
    for argv, code in ((["info", str(p)], 141), (["--help"], 0)):
        r, w = os.pipe()
        os.close(r)  # the reader has closed the pipe before the first line
        try:
            done = subprocess.run([sys.executable, "-m", "tissuecarto", *argv], stdout=w,
                                  stderr=subprocess.PIPE, text=True, timeout=120, check=False)
        finally:
            os.close(w)
        assert done.returncode == code, done.stderr
        assert done.stderr == ""
    # with a reader, the same command still prints its table and ends with 0
    done = subprocess.run([sys.executable, "-m", "tissuecarto", "info", str(p)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0 and "vertices        288" in done.stdout
