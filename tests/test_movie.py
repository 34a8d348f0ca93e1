"""Tests of the movie pipeline: configuration, planning, runs, resuming, errors, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tissuecarto.config import load_config, parse_config
from tissuecarto.engine.steps import FOLLOW_AGREE
from tissuecarto.errors import ConfigError
from tissuecarto.io import read_mesh, write_mesh
from tissuecarto.movie import plan_sources, run_movie
from tissuecarto.synthetic import ellipsoid, synthetic_movie, write_synthetic_movie

REPO = Path(__file__).resolve().parents[1]


def _small(tmp: Path, deformation: str = "moderate", n: int = 4, regime: str = "shrinkwrap",
           grid: int = 64, seed: int = 0) -> Path:
    mv = synthetic_movie(shape=ellipsoid((26.0, 15.0, 15.0), subdivisions=4),
                         deformation=deformation, n_frames=n, n_vertices=600, n_spots=40,
                         voxel_size=(2.0, 1.5, 1.5), seed=seed)
    return write_synthetic_movie(tmp, movie=mv, regime=regime, grid=grid)


@pytest.fixture(scope="module")
def movie_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("movie")
    _small(d)
    return d


def _toml(folder: Path, text: str) -> Path:
    p = folder / "m.toml"
    p.write_text(text)
    return p


BASE = """
[frames]
mesh = "meshes/mesh_{t:04d}.obj"
image = "volumes/volume_{t:04d}.tif"
times = [0, 3]
[[keyframes]]
t = 0
mesh = "keyframe_0000.obj"
"""


# ------------------------------------------------------------------------------ configuration
def test_config_loads_and_resolves_paths(movie_dir):
    cfg = load_config(movie_dir / "movie.toml")
    assert cfg.times == [0, 1, 2, 3]
    assert cfg.meshes[2] == movie_dir / "meshes" / "mesh_0002.obj"
    assert cfg.images[3] == movie_dir / "volumes" / "volume_0003.tif"
    assert cfg.keyframes[0].t == 0 and cfg.regime == "shrinkwrap"
    assert cfg.grid == 64 and cfg.offsets == (-1.0, 0.0, 1.0)
    assert cfg.output == movie_dir / "out"
    json.dumps(cfg.to_dict())  # serializable


@pytest.mark.parametrize("extra, field", [
    ("[projection]\ngrid = 'big'\n", "projection.grid"),
    ("[projection]\noffsets = 3\n", "projection.offsets"),
    ("[projection]\nquantiles = [0.9, 0.1]\n", "projection.quantiles"),
    ("[wrapping]\nregime = 'magic'\n", "wrapping.regime"),
    ("[wrapping]\ndirection = 'sideways'\n", "wrapping.direction"),
    ("[wrapping]\nfidelity_threshold = -1\n", "wrapping.fidelity_threshold"),
    ("[projection]\ngird = 512\n", "projection.gird"),
    ("[run]\nworkers = 0\n", "run.workers"),
    ("[[wrapping.stretch]]\ntimes = [1]\nregime = 'moebius'\n", "wrapping.stretch[0]"),
    ("[wrapping.options.shrinkwrap]\npattern = 'nearest'\n",
     "wrapping.options.shrinkwrap.pattern"),
    ("[wrapping.options.shrinkwrap]\npattern_smoothness = 0\n",
     "wrapping.options.shrinkwrap.pattern_smoothness"),
    ("[wrapping.options.moebius]\npattern = 'previous'\n",
     "wrapping.options.moebius.pattern"),
    ("[wrapping.options.moebius]\npattern_iterations = 0\n",
     "wrapping.options.moebius.pattern_iterations"),
    ("[wrapping.options.moebius]\npattern_start = 'keyframe'\n",
     "wrapping.options.moebius.pattern_start"),
    ("[wrapping.options.shrinkwrap]\npattern_intensity = 'local'\n",
     "wrapping.options.shrinkwrap.pattern_intensity"),
])
def test_config_errors_name_the_field(movie_dir, extra, field):
    p = _toml(movie_dir, BASE + extra)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert field in msg and str(p) in msg and "\n" not in msg


def test_config_errors_for_syntax_missing_files_and_keyframes(movie_dir):
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(_toml(movie_dir, "[frames\nmesh = 1"))
    with pytest.raises(ConfigError, match=r"t=4: no such file: .*mesh_0004\.obj"):
        load_config(_toml(movie_dir, BASE.replace("[0, 3]", "[0, 9]")))
    with pytest.raises(ConfigError, match=r"keyframes\[0\]\.t"):
        load_config(_toml(movie_dir, BASE.replace("t = 0", "t = 7")))
    with pytest.raises(ConfigError, match="no such movie file"):
        load_config(movie_dir / "nope.toml")
    with pytest.raises(ConfigError, match="frames.mesh"):
        parse_config({"frames": {"mesh": "m.obj", "image": "i_{t}.tif", "times": [0, 2]},
                      "keyframes": [{"t": 0, "mesh": "k.obj"}]}, check_files=False)


def test_config_lists_and_stretches():
    cfg = parse_config({
        "frames": {"meshes": ["a.obj", "b.obj", "c.obj"], "images": ["a.tif", "b.tif", "c.tif"],
                   "times": [5]},
        "keyframes": [{"t": 7, "mesh": "k.obj"}],
        "wrapping": {"regime": "rigid", "stretch": [{"times": [6, 7], "regime": "moebius"}]},
    }, base="/data", check_files=False)
    assert cfg.times == [5, 6, 7] and cfg.images[1] == Path("/data/b.tif")
    assert [cfg.regime_of(t) for t in cfg.times] == ["rigid", "moebius", "moebius"]


# ------------------------------------------------------------------------------ planning
def test_plan_sources_nearest_keyframe_and_direction():
    times = list(range(10))
    reg = {t: "shrinkwrap" for t in times}
    plan = plan_sources(times, [0, 9], reg, "both")
    assert [plan[t][0] for t in times] == [0, 0, 0, 0, 0, 9, 9, 9, 9, 9]
    assert plan[3] == (0, 2) and plan[6] == (9, 7) and plan[0] == (0, None)
    fwd = plan_sources(times, [2, 6], reg, "forward")
    assert [fwd[t][0] for t in times] == [2, 2, 2, 2, 2, 2, 6, 6, 6, 6]
    assert fwd[0] == (2, 1) and fwd[5] == (2, 4)
    bwd = plan_sources(times, [2, 6], reg, "backward")
    assert [bwd[t][0] for t in times] == [2, 2, 2, 6, 6, 6, 6, 6, 6, 6]
    moe = plan_sources(times, [0], {t: "moebius" for t in times}, "forward")
    assert all(moe[t] == (0, None) for t in times)


# ------------------------------------------------------------------------------ runs
def test_run_writes_layout_and_resumes(movie_dir):
    cfg = load_config(movie_dir / "movie.toml")
    res = run_movie(cfg, progress=False)
    out = cfg.output
    assert res.done["wrap"] and sorted(res.done["project"]) == [0, 1, 2, 3]
    run = json.loads((out / "run.json").read_text())
    assert [f["t"] for f in run["frames"]] == [0, 1, 2, 3]
    assert run["frames"][1]["voxel_size"] == [2.0, 1.5, 1.5] and run["keyframes"][0]["t"] == 0
    key = read_mesh(movie_dir / "keyframe_0000.obj")
    for t in range(4):
        w = read_mesh(out / "meshes" / f"frame_{t:04d}.obj")
        np.testing.assert_array_equal(w.faces, key.faces)
        np.testing.assert_array_equal(w.uv, key.uv)
        # stored once: the projection in movie.ome.zarr, the positions, normals and metric
        # maps in the wrapped mesh; each frame keeps its JSON sidecar
        for suffix, kept in ((".tif", False), ("_positions.tif", False),
                             ("_normals.tif", False), ("_metric.tif", False), (".json", True)):
            assert (out / "projections" / f"frame_{t:04d}{suffix}").exists() == kept
    assert not (out / "movie.tif").exists()
    import zarr

    from tissuecarto.io.runfolder import RunFolder

    z = zarr.open_group(str(out / "movie.ome.zarr"), mode="r")
    stack = np.asarray(z["0"]).transpose(0, 2, 1, 3, 4)
    assert stack.shape == (4, 3, 2, 64, 64) and stack.dtype == np.float32
    np.testing.assert_array_equal(stack[2], RunFolder(out).read_projection(2))
    assert np.isfinite(stack).mean() > 0.5
    assert z.attrs["multiscales"][0]["axes"][0]["name"] == "t"
    rep = json.loads((out / "report.json").read_text())
    f1 = rep["frames"][1]
    assert f1["regime"] == "shrinkwrap" and f1["keyframe"] == 0 and f1["source"] == 0
    assert f1["fidelity"]["wrapped_to_target"]["p95"] < 0.5
    assert f1["flipped_uv"] == 0 and f1["timings"]["project"] > 0
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and (out / "plots" / "montage.png").exists()
    # a second run redoes nothing; changing the grid redoes the projections only
    again = run_movie(cfg, progress=False, report=False)
    assert again.done == {"wrap": [], "project": []}
    assert sorted(again.skipped["project"]) == [0, 1, 2, 3]
    import dataclasses

    regrid = run_movie(dataclasses.replace(cfg, grid=48), progress=False, report=False)
    assert regrid.done["wrap"] == [] and sorted(regrid.done["project"]) == [0, 1, 2, 3]
    assert RunFolder(out).read_projection(1).shape[-1] == 48
    forced = run_movie(dataclasses.replace(cfg, grid=48), progress=False, report=False,
                       force=True)
    assert sorted(forced.done["wrap"]) == [0, 1, 2, 3]
    assert not list(out.rglob("*.part*"))


def test_two_keyframes_and_auto_regime(tmp_path):
    toml = _small(tmp_path, deformation="static", n=5, regime="auto", grid=32)
    m4 = read_mesh(tmp_path / "meshes" / "mesh_0004.obj")
    from tissuecarto.uv import cylindrical_uv

    write_mesh(cylindrical_uv(m4, axis="x"), tmp_path / "keyframe_0004.obj")
    text = toml.read_text().replace(
        '[wrapping]', '[[keyframes]]\nt = 4\nmesh = "keyframe_0004.obj"\n\n[wrapping]')
    text = text.replace('direction = "forward"', 'direction = "both"')
    toml.write_text(text)
    res = run_movie(load_config(toml), progress=False, report=False)
    by_t = {f["t"]: f for f in res.frames}
    assert [by_t[t]["keyframe"] for t in range(5)] == [0, 0, 0, 4, 4]
    assert by_t[4]["regime"] == "keyframe"
    # static surface, new meshes: the keyframe itself already fits, auto keeps 'fixed'
    assert by_t[1]["regime"] == "fixed" and by_t[3]["regime"] == "fixed"
    assert by_t[1]["tried"]["fixed"]["score"] <= 1.0


def test_auto_falls_back_when_fixed_does_not_fit(tmp_path):
    toml = _small(tmp_path, deformation="moderate", n=3, regime="auto", grid=32)
    text = toml.read_text().replace('direction = "forward"',
                                    'direction = "forward"\nfidelity_threshold = 0.3')
    toml.write_text(text)
    res = run_movie(load_config(toml), progress=False, report=False)
    last = res.frames[-1]
    assert last["regime"] in ("rigid", "shrinkwrap", "moebius")
    assert last["tried"]["fixed"]["score"] > 0.3
    assert next(iter(last["tried"])) == "fixed"


def test_non_overlapping_mesh_fails_before_any_work(tmp_path):
    toml = _small(tmp_path, n=3, grid=32)
    m = read_mesh(tmp_path / "meshes" / "mesh_0002.obj")
    write_mesh(m.with_vertices(m.vertices + 1000.0), tmp_path / "meshes" / "mesh_0002.obj")
    with pytest.raises(ConfigError, match=r"t=2.*does not overlap the volume"):
        run_movie(load_config(toml), progress=False)
    assert not (tmp_path / "out" / "meshes").exists()
    r = subprocess.run([sys.executable, "-m", "tissuecarto", "movie", "run", str(toml)],
                       check=False, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "does not overlap" in lines[0] and "Traceback" not in r.stderr


def test_cli_bad_toml_is_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[frames]\nmesh = 3\n")
    r = subprocess.run([sys.executable, "-m", "tissuecarto", "movie", "run", str(p)],
                       check=False, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "frames" in r.stderr and "Traceback" not in r.stderr


def test_sigint_half_way_then_resume(tmp_path):
    # serial, and projections big enough (~0.11 s each) that the interrupt lands between the
    # third and the last frame even on a loaded machine (grid 200 on two workers: the eight
    # projections were written within 0.2 s, and once the run finished before the signal)
    toml = _small(tmp_path, n=8, grid=480, seed=5)
    proj = tmp_path / "out" / "projections"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # a child inherits an ignored SIGINT (pytest started in the background of a script, as a
    # CI job may be), and Python then keeps ignoring it: the run gets Ctrl-C's usual handler,
    # as in a terminal, before the CLI starts
    start = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler);"
             " sys.argv[0] = 'tissuecarto'; runpy.run_module('tissuecarto', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-c", start, "movie", "run", str(toml),
                             "--quiet", "--no-report", "--workers", "1"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and not (proj / "frame_0002.json").exists():
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    done_before = sorted(p.name for p in proj.glob("frame_????.json"))
    assert proc.returncode == 130, err.decode()[-500:]
    assert 3 <= len(done_before) < 8  # interrupted half-way
    assert not (tmp_path / "out" / "movie.ome.zarr").exists()
    assert not list((tmp_path / "out").rglob("*.part*"))  # no half-written file left
    mtimes = {n: (proj / n).stat().st_mtime_ns for n in done_before}
    res = run_movie(load_config(toml), progress=False, report=False)
    redone = {f"frame_{t:04d}.json" for t in res.done["project"]}
    assert not redone & set(done_before)  # no frame redone
    assert sorted(res.done["project"] + res.skipped["project"]) == list(range(8))
    assert all((proj / n).stat().st_mtime_ns == mtimes[n] for n in done_before)
    import zarr

    from tissuecarto.io.runfolder import RunFolder

    stack = zarr.open_group(str(tmp_path / "out" / "movie.ome.zarr"), mode="r")["0"]
    assert stack.shape[:3] == (8, 2, 3)  # t, c, z
    assert not list(proj.glob("*.tif"))  # stored once, in the movie and the meshes
    for t in range(8):
        assert np.isfinite(RunFolder(tmp_path / "out").read_projection(t)).any()
        read_mesh(tmp_path / "out" / "meshes" / f"frame_{t:04d}.obj")
        json.loads((proj / f"frame_{t:04d}.json").read_text())


def test_shrinkwrap_aligns_to_the_image_pattern(tmp_path):
    # the same small movie wrapped with and without the pattern stabilization: the wrap follows
    # the material (ground truth) better and the spots drift less in the projections
    from tissuecarto.synthetic import correspondence_error, uv_drift

    figures = {}
    for pattern in ("previous", "none"):
        mv = synthetic_movie(shape=ellipsoid((26.0, 15.0, 15.0), subdivisions=4),
                             deformation="moderate", n_frames=5, n_vertices=600, n_spots=40,
                             voxel_size=(2.0, 1.5, 1.5), seed=0)
        toml = write_synthetic_movie(tmp_path / pattern, movie=mv, grid=32)
        toml.write_text(toml.read_text().replace(
            "[projection]", f'[wrapping.options.shrinkwrap]\npattern = "{pattern}"\n\n'
                            "[projection]"))
        cfg = load_config(toml)
        res = run_movie(cfg, progress=False, report=False)
        assert all(("pattern" in f["step"]) == (pattern != "none") for f in res.frames[1:])
        w = [read_mesh(cfg.output / "meshes" / f"frame_{t:04d}.obj") for t in cfg.times]
        err = correspondence_error(w, mv)[1:]
        figures[pattern] = (np.median(err), uv_drift(w, mv, 512, periodic=(True, False)))
        assert max(f["fidelity"]["wrapped_to_target"]["p95"] for f in res.frames) < 0.3
    (e1, d1), (e0, d0) = figures["previous"], figures["none"]
    # measured: correspondence error median 0.22 -> 0.09 µm, drift median 1.36 -> 0.45 px
    # and max 5.2 -> 2.1 px (grid 512)
    assert e1 < 0.6 * e0 and d1.median < 0.5 * d0.median and d1.max < 0.6 * d0.max
    assert d1.median < 0.7 and d1.max < 3.0


def test_moebius_frames_align_to_the_keyframe_pattern(tmp_path):
    # large deformation, every frame from the keyframe: aligned to the keyframe's image the
    # wraps follow the material better, and each frame's reference is the keyframe
    from tissuecarto.synthetic import correspondence_error

    figures = {}
    mv = synthetic_movie(shape="egg", deformation="large", n_frames=4, n_vertices=1000,
                         n_spots=60, voxel_size=(2.0, 1.5, 1.5), seed=0)
    for pattern, start in (("keyframe", "neighbour"), ("none", "neighbour"),
                           ("keyframe", "wrap")):
        folder = tmp_path / f"{pattern}-{start}"
        toml = write_synthetic_movie(folder, movie=mv, regime="moebius", grid=32)
        toml.write_text(toml.read_text().replace(
            "[projection]", f'[wrapping.options.moebius]\npattern = "{pattern}"\n'
                            f'pattern_start = "{start}"\n\n[projection]'))
        cfg = load_config(toml)
        res = run_movie(cfg, workers=2, progress=False, report=False)
        assert all(("pattern" in f["step"]) == (pattern != "none") for f in res.frames[1:])
        if start == "wrap":  # independent frames: each aligned from its own wrap, in a worker
            assert not any("pattern_start" in f["step"] for f in res.frames[1:])
            assert not any("start" in f["step"]["pattern"] for f in res.frames[1:])
            pattern = "wrap"
        w = [read_mesh(cfg.output / "meshes" / f"frame_{t:04d}.obj") for t in cfg.times]
        figures[pattern] = np.percentile(correspondence_error(w, mv)[1:], 95)
        if pattern == "keyframe":
            # frame 1 starts from its own wrap (its neighbour is the keyframe); the later ones
            # from the candidate (own wrap, the neighbour's correction carried over, the
            # neighbour registered) whose image matches the keyframe's best
            assert "pattern_start" not in res.frames[1]["step"]
            for f in res.frames[2:]:
                ps = f["step"]["pattern_start"]
                assert set(ps["mismatch"]) == {"own", "carried", "registered"}
                assert ps["mismatch"][ps["chosen"]] == min(ps["mismatch"].values())
                assert (f["step"]["pattern"].get("start") == "neighbour") == (
                    ps["chosen"] != "own")
            # the neighbour followed into each frame slides to where the frame's own wrap
            # does (within FOLLOW_AGREE): the image cannot tell them apart, and the own
            # one, which does not carry the neighbour's error on, is kept
            for f in res.frames[1:]:
                tr = f["step"]["track"]
                assert tr["apart_voxels"] <= FOLLOW_AGREE, tr
                assert tr["chosen_by"] == "agreement" and not tr["chosen"], tr
            # resumable: nothing redone, and a frame redone gives the same wrap
            again = run_movie(cfg, workers=1, progress=False, report=False)
            assert again.skipped["wrap"] == cfg.times and not again.done["wrap"]
            (cfg.output / "meshes" / "frame_0002.obj").unlink()
            again = run_movie(cfg, workers=1, progress=False, report=False)
            assert again.done["wrap"] == [2]
            np.testing.assert_allclose(read_mesh(cfg.output / "meshes" / "frame_0002.obj")
                                       .vertices, w[2].vertices, atol=1e-9)
    # measured: p95 correspondence error 2.07 (none) -> 0.72 (from the neighbour), 0.70 µm
    # (independent; with 3 frames after the keyframe the neighbour's start matters little)
    assert figures["keyframe"] < 0.5 * figures["none"]
    assert figures["wrap"] < 0.5 * figures["none"]
