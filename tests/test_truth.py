"""The real-data truth suite, sized for CI: movies of the published embryo stack with known
motions (tissuecarto.synthetic.truth), the drift measured on its real projection at any size,
and a regime run against the true material error."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from tissuecarto.engine.steps import FOLLOW_AGREE
from tissuecarto.synthetic.truth import Bend, Constrict, Growth, Jump, Roll, Shift, Turn

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
needs_data = pytest.mark.skipif(not (DATA / "embryo_tiny.tif").is_file(),
                                reason=f"real data not found at {DATA}")


def test_every_motion_has_an_exact_inverse():
    rng = np.random.default_rng(0)
    q = rng.uniform(-150, 150, (500, 3))
    for step in (Roll(20.0), Turn(-15.0), Shift((3.0, -2.0, 1.0)), Growth((1.2, 1.05, 0.9)),
                 Constrict(0.35, 40.0), Bend(60.0, 450.0)):
        for s in (0.0, 0.4, 1.0):
            back = step.inverse(step.forward(q, s), s)
            assert np.abs(back - q).max() < 1e-9, (step, s)
        if not isinstance(step, Shift):
            assert np.abs(step.forward(q, 0.0) - q).max() < 1e-12
    # the bend keeps arc length along the axis: the axis' points stay 1 µm apart
    axis = np.column_stack([np.zeros(301), np.linspace(-150, 150, 301), np.zeros(301)])
    bent = Bend(60.0, 300.0).forward(axis, 1.0)
    assert np.linalg.norm(np.diff(bent, axis=0), axis=1) == pytest.approx(1.0, abs=1e-5)
    t0, t1 = bent[1] - bent[0], bent[-1] - bent[-2]  # the axis turns by 60° end to end
    assert np.degrees(np.arccos(t0 @ t1 / np.linalg.norm(t0) / np.linalg.norm(t1))) == \
        pytest.approx(60.0, abs=0.5)
    # the waist: 35 % narrower at its centre, the axis coordinate unchanged
    p = np.array([[50.0, 0.0, 0.0], [0.0, 0.0, 50.0]])
    w = Constrict(0.35, 40.0).forward(p, 1.0)
    assert np.linalg.norm(w, axis=1) == pytest.approx(32.5)
    # a jump: nothing before its time, all of it from then on, and exactly undone
    jump = Jump(Roll(30.0), at=4 / 7)
    for s in (0.0, 3 / 7, 4 / 7, 1.0):
        whole = 1.0 if s >= 4 / 7 else 0.0
        assert np.abs(jump.forward(q, s) - Roll(30.0).forward(q, whole)).max() < 1e-12
        assert np.abs(jump.inverse(jump.forward(q, s), s) - q).max() < 1e-9


@pytest.fixture(scope="module")
def roll_movie():
    from tissuecarto.synthetic.truth import truth_movie

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return truth_movie("roll", n_frames=3, rate=5.0, holes=[2])


@needs_data
def test_segmented_targets_lie_on_the_forward_image_of_the_keyframe(roll_movie):
    from tissuecarto.geometry import SurfaceLocator

    mv = roll_movie
    vox = float(mv.voxel_size.max())
    x0 = mv.keyframe.vertices
    for t in (1, 2):
        m = mv.meshes[t]
        d = SurfaceLocator(m.vertices, m.faces).query(mv.forward(x0, t))[0]
        if t in mv.holes:  # the holes' own area is away from the target
            d = np.sort(d)[: int(0.97 * len(d))]
        assert np.median(d) < 0.2 * vox and np.percentile(d, 95) < 0.5 * vox, t
    # frame 2 has holes: two boundary loops
    from tissuecarto.mesh import Mesh

    assert isinstance(mv.meshes[2], Mesh)
    e = np.sort(mv.meshes[2].faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 1).sum() >= 12  # boundary edges of the holes
    # the fixed wrap (the keyframe itself): its true error is the roll's chord, and its
    # true UV drift is the roll's share of the azimuth
    err = mv.material_error([mv.keyframe] * 3)
    r = np.linalg.norm((x0 - mv.centre)[:, [0, 2]], axis=1)
    assert err[2] == pytest.approx(2 * r * np.sin(np.radians(10.0) / 2), abs=1e-6)
    ok = mv.well_mapped()
    assert 0.5 < ok.mean() < 1.0
    drift = mv.true_uv_drift(mv.keyframe, 1, 256)[ok]
    assert np.median(drift) == pytest.approx(5.0 / 360.0 * 255, rel=0.05)


def _warp(ref: np.ndarray, dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """``moving(x) = ref(x - d)``, columns periodic (the azimuth of a cylindrical map), rows
    not; NaN where the source is outside the map."""
    from scipy import ndimage

    h, w = ref.shape
    rows, cols = np.mgrid[:h, :w].astype(np.float64)
    fin = np.isfinite(ref)
    filled = np.where(fin, ref, np.nanmean(ref))
    src = [rows - dr, (cols - dc) % w]
    out = ndimage.map_coordinates(filled, src, order=3, mode="grid-wrap")
    ok = ndimage.map_coordinates(fin.astype(np.float64), src, order=1, mode="grid-wrap") > 0.99
    ok &= (src[0] >= 0) & (src[0] <= h - 1)
    return np.where(ok, out, np.nan)


@needs_data
def test_drift_of_the_real_projection_is_true_at_any_size(roll_movie):
    from tissuecarto.drift import image_drift, seam_periodic
    from tissuecarto.projection import project

    mv = roll_movie
    pr = project(mv.keyframe, mv.volumes[0], mv.voxel_size, offsets=(0.0,), grid=256)
    ref = np.asarray(pr.data, dtype=np.float64).reshape(-1, 256, 256)[0]
    assert seam_periodic(ref) == (False, True)  # the azimuth wraps around
    rng = np.random.default_rng(0)
    noise = 0.02 * np.nanstd(ref)
    h, w = ref.shape
    rows = np.mgrid[:h, :w][0].astype(np.float64)
    for size in (0.0, 2.0, 8.0, 20.0, 35.0, 50.0):
        # a roll (a slide across the seam), a slide along and across, a twist (the slide
        # grows along the axis from half to all of ``size``)
        for kind, (dr, dc) in {"roll": (0 * rows, size + 0 * rows),
                               "slide": (0.6 * size + 0 * rows, 0.8 * size + 0 * rows),
                               "twist": (0 * rows, size * (0.5 + 0.5 * rows / (h - 1)))}.items():
            mov = _warp(ref, dr, dc) + noise * rng.standard_normal(ref.shape)
            d = image_drift(ref, mov + 0.0, patch=32, step=16)
            # the truth at the centres of the patches measured
            true = np.hypot(dr, dc)
            tol = lambda x: max(0.5, 0.15 * x)
            med_true = float(np.median(true[np.isfinite(ref)]))
            assert abs(d.median - med_true) <= tol(med_true), (kind, size, d.median)
            max_true = float(true[np.isfinite(ref)].max())
            assert abs(d.max - max_true) <= tol(max_true), (kind, size, d.max)
            # the seam is measured across: a roll keeps the measured share of the map
            assert d.measured_share > (0.9 if kind != "slide" else 0.6), (kind, size)


def _run_truth_movie(mv, folder, regime: str, report: bool):
    """A truth movie written with README's TOML and run as a user would: (result, wraps)."""
    from tissuecarto.io import read_mesh
    from tissuecarto.pipeline.config import load_config
    from tissuecarto.pipeline.movie import run_movie

    cfg = load_config(mv.write(folder, regime=regime))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_movie(cfg, workers=1, progress=False, report=report)
    return res, [read_mesh(cfg.output / "meshes" / f"frame_{t:04d}.obj") for t in cfg.times]


@needs_data
def test_rigid_regime_meets_the_target_and_the_report_reads_the_true_drift(roll_movie, tmp_path):
    mv = roll_movie
    vox = float(mv.voxel_size.max())
    ok = mv.well_mapped()
    for regime in ("fixed", "rigid"):
        res, wrapped = _run_truth_movie(mv, tmp_path / regime, regime, report=True)
        err = mv.material_error(wrapped) / vox
        for i, fr in enumerate(res.frames[1:], 1):  # frame 2's target has holes
            if regime == "rigid":  # measured 0.09 / 0.12 voxel
                assert np.median(err[i]) <= 0.5 and np.percentile(err[i], 95) <= 1.5, i
            else:  # the keyframe unchanged: the roll's chord, 1.7 voxels a frame
                assert np.median(err[i]) > 1.5 * i
            true = float(np.median(mv.true_uv_drift(wrapped[i], i, 256)[ok]))
            rep = fr["drift"]["keyframe"]["median_px"]
            # measured: fixed 3.20 / 6.83 px reported, 3.52 / 7.04 true; rigid 0.20 / 0.10,
            # 0.17 / 0.12
            assert abs(rep - true) <= max(0.5, 0.15 * true), (regime, i, rep, true)
            assert fr["drift"]["keyframe"]["measured_share"] > 0.7


@needs_data
def test_capture_slide_undoes_a_roll_measured_in_the_projections(roll_movie):
    from tissuecarto.core.geometry import SurfaceLocator
    from tissuecarto.image.stabilize import capture_slide
    from tissuecarto.io.volumes import Volume

    mv = roll_movie
    vols = [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]
    key, tgt = mv.keyframe, mv.meshes[1]
    loc = SurfaceLocator(tgt.vertices, tgt.faces)
    start = key.with_vertices(loc.closest(key.vertices)[2])  # the roll not followed
    truth = mv.forward(key.vertices, 1)
    e0 = np.linalg.norm(start.vertices - truth, axis=1) / mv.voxel_size.max()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out, rep = capture_slide(start, vols[1], key, vols[0], tgt, locator=loc)
    e1 = np.linalg.norm(out.vertices - truth, axis=1) / mv.voxel_size.max()
    # 5° of roll: 1.76 px of the 128 px grid; measured 1.69 px, median error 1.74 -> 0.33
    # voxel (the tail near the map's poles stays: p95 2.1 -> 3.1 voxels)
    assert rep["moved"] and rep["drift_px"] == pytest.approx(5 / 360 * 127, rel=0.15)
    assert np.median(e1) < 0.4 * np.median(e0)
    assert rep["mismatch"][1] < rep["mismatch"][0]


@pytest.fixture(scope="module")
def bend_movie():
    from tissuecarto.synthetic.truth import truth_movie

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mv = truth_movie("bend", n_frames=8, rate=5.0)
    # the first three frames of the eight: a bend to 17°, a 10 % waist, 2° of roll
    mv.meshes, mv.volumes, mv.times = mv.meshes[:3], mv.volumes[:3], mv.times[:3]
    return mv


@needs_data
@pytest.mark.parametrize("regime", ["shrinkwrap", "moebius"])
def test_the_map_follows_a_bending_constricting_tissue(bend_movie, regime, tmp_path):
    # the tissue slides along its surface as it bends: only the volume's pattern shows it;
    # without tracking through the volume the true error was 1.27 / 2.90 voxels at frame 2
    # (shrinkwrap) and 6.65 / 7.36 (moebius)
    mv = bend_movie
    vox = float(mv.voxel_size.max())
    res, wrapped = _run_truth_movie(mv, tmp_path / regime, regime, report=False)
    err = mv.material_error(wrapped) / vox
    for i, fr in enumerate(res.frames[1:], 1):
        # measured: shrinkwrap 0.28 / 0.78, 0.36 / 1.14; moebius 0.29 / 0.83, 0.38 / 1.29
        assert np.median(err[i]) <= 0.6 and np.percentile(err[i], 95) <= 1.8, \
            (regime, i, np.median(err[i]), np.percentile(err[i], 95))
        assert "track" in fr["steps"], fr["steps"]
        if regime == "moebius":
            # the frame's own Moebius wrap slides to 2.7 / 4.0 voxels off (measured), the
            # neighbour followed into it to 0.3: they do not agree, and the image chooses
            tr = fr["step"]["track"]
            assert tr["apart_voxels"] > FOLLOW_AGREE and tr["chosen_by"] == "residual", tr
            assert tr["chosen"], tr
