"""Tests of tissuecarto.drift (patch shifts between projections) and of the drift section of
the movie report, with a check against the ground truth of a synthetic movie."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
import tifffile

from tissuecarto.drift import image_drift, movie_drift, noise_sigma, patch_shifts


def texture(shape=(160, 160), sigma=2.0, seed=0, channels=None) -> np.ndarray:
    """A periodic blurred random texture (unit std), so that Fourier shifts are exact."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    full = shape if channels is None else (channels, *shape)
    img = rng.standard_normal(full)
    axes = (0, 1) if channels is None else (1, 2)
    img = np.real(np.fft.ifftn(ndimage.fourier_gaussian(np.fft.fftn(img, axes=axes),
                                                        [0] * (img.ndim - 2) + [sigma] * 2),
                               axes=axes))
    return img / img.std()


def fourier_shift(img: np.ndarray, shift) -> np.ndarray:
    """``img`` moved by ``shift`` (rows, cols) px, periodically: out(x) = img(x - shift)."""
    from scipy import ndimage

    axes = (-2, -1)
    f = np.fft.fftn(img, axes=axes)
    if img.ndim == 3:
        return np.stack([np.real(np.fft.ifftn(ndimage.fourier_shift(f[c], shift)))
                         for c in range(len(img))])
    return np.real(np.fft.ifftn(ndimage.fourier_shift(f, shift)))


@pytest.mark.parametrize("shift", [(0.0, 0.0), (1.3, -0.4), (3.7, 2.2), (-6.1, 0.5)])
def test_patch_shifts_recover_a_known_shift(shift):
    rng = np.random.default_rng(1)
    img = texture()
    ref = img + 0.05 * rng.standard_normal(img.shape)
    mov = fourier_shift(img, shift) + 0.05 * rng.standard_normal(img.shape)
    ps = patch_shifts(ref, mov)
    n = ps.counts()
    assert n["patches"] == 81  # 9 x 9 patches of 32, step 16
    # the patches whose content moves out of the image by more than a pixel are left out:
    # the edge row / column the shift points to
    out = np.zeros((9, 9), dtype=bool)
    for axis, d in enumerate(shift):
        if abs(round(d)) > 1:
            edge = [slice(None), slice(None)]
            edge[axis] = 0 if d < 0 else -1
            out[tuple(edge)] = True
    assert np.array_equal(ps.status.reshape(9, 9) == "incomplete", out)
    assert n["used"] == 81 - out.sum()
    err = np.abs(ps.shifts[ps.used] - np.asarray(shift))
    assert np.median(err) < 0.06
    assert err.max() < 0.6
    d = image_drift(ref, mov)
    assert d.median == pytest.approx(np.hypot(*shift), abs=0.08)
    assert d.mean_shift == pytest.approx(shift, abs=0.08)


def test_phase_correlation_and_no_recentring_are_options():
    img = texture(seed=2)
    mov = fourier_shift(img, (2.5, -1.5))
    for kw in ({"normalization": "phase"}, {"recentre": False}, {"upsample": 1}):
        ps = patch_shifts(img, mov, **kw)
        med = np.median(ps.shifts[ps.used], axis=0)
        assert med == pytest.approx((2.5, -1.5), abs=0.55), kw
    # the window pulls unrecentred shifts towards zero; recentring removes it
    biased = np.nanmedian(patch_shifts(img, mov, recentre=False).shifts, axis=0)
    exact = np.nanmedian(patch_shifts(img, mov).shifts, axis=0)
    assert np.abs(exact - (2.5, -1.5)).max() < np.abs(biased - (2.5, -1.5)).max()


def test_textureless_and_incomplete_patches_are_left_out_and_counted():
    rng = np.random.default_rng(3)
    img = texture((128, 128), seed=3)
    img[:, 64:] = 0.0  # right half flat
    noisy = [img + 0.01 * rng.standard_normal(img.shape) for _ in range(2)]
    noisy[0][:32, :32] = np.nan  # a hole in the layout
    ps = patch_shifts(noisy[0], noisy[1], patch=32, step=32)
    st = ps.status.reshape(4, 4)
    assert st[0, 0] == "incomplete"
    assert np.all(st[:, 2:] == "textureless")
    assert np.all(st[1:, :2] == "used") and st[0, 1] == "used"
    assert ps.counts() == {"used": 7, "incomplete": 1, "textureless": 8, "unmatched": 0,
                           "patches": 16}
    assert np.all(np.isnan(ps.shifts[~ps.used]))
    assert np.abs(ps.shifts[ps.used]).max() < 0.1
    # an image with no texture at all: nothing is measured, and the stats say so
    flat = np.full((64, 64), 1.0) + 0.01 * rng.standard_normal((64, 64))
    d = image_drift(flat, flat[::-1].copy())
    assert d.median is None and d.used == 0 and d.textureless == d.patches == 9


def test_unrelated_images_are_unmatched():
    a, b = texture((96, 96), seed=4), texture((96, 96), seed=5)
    n = patch_shifts(a, b).counts()
    assert n["used"] == 0 and n["unmatched"] >= 15


def test_channels_are_combined_and_a_flat_channel_ignored():
    img = texture((96, 96), seed=6)
    both = np.stack([img, np.zeros_like(img)])  # second channel without texture
    mov = fourier_shift(both, (0.8, 1.2))
    mov[1] = 0.0
    ps = patch_shifts(both + 1e-3 * np.random.default_rng(0).standard_normal(both.shape), mov)
    assert ps.counts()["used"] == ps.counts()["patches"]
    assert np.median(ps.shifts, axis=0) == pytest.approx((0.8, 1.2), abs=0.06)


def test_smoothing_outvotes_a_wrong_patch():
    from tissuecarto.drift import PatchShifts, summarize_shifts

    shifts = np.tile([0.3, -0.4], (25, 1))  # a uniform 0.5 px drift on 5 x 5 patches
    shifts[12] = (4.0, 3.0)  # one patch matched the wrong place
    status = np.full(25, "used", dtype="<U11")
    status[0] = "textureless"
    shifts[0] = np.nan
    ps = PatchShifts(np.zeros((25, 2)), shifts, np.ones(25), status, 32, (5, 5))
    assert np.allclose(ps.smoothed()[1:], (0.3, -0.4)) and np.isnan(ps.smoothed()[0]).all()
    s = summarize_shifts(ps)
    assert s.median == pytest.approx(0.5) and s.max == pytest.approx(0.5)
    assert s.raw_max == pytest.approx(5.0) and s.used == 24 and s.textureless == 1
    assert summarize_shifts(ps, smooth=False).max == pytest.approx(5.0)


def test_an_isolated_patch_has_no_vote():
    from tissuecarto.drift import PatchShifts, summarize_shifts

    # 5 x 5 patches: a uniform 0.5 px drift on the left three columns; the right two left out
    # but for one isolated patch that matched the wrong place (no used neighbour)
    shifts = np.tile([0.3, -0.4], (25, 1))
    status = np.full(25, "used", dtype="<U11")
    right = np.arange(25) % 5 >= 3
    status[right], shifts[right] = "unmatched", np.nan
    status[14], shifts[14] = "used", (18.0, 14.0)
    ps = PatchShifts(np.zeros((25, 2)), shifts, np.ones(25), status, 32, (5, 5))
    sm = ps.smoothed()
    others = (status == "used") & (np.arange(25) != 14)
    assert np.isnan(sm[14]).all() and np.allclose(sm[others], (0.3, -0.4))
    s = summarize_shifts(ps)
    assert s.max == pytest.approx(0.5) and s.used == 16 and s.raw_max == pytest.approx(np.hypot(18.0, 14.0))
    # with one used patch in all, it speaks for itself
    one = PatchShifts(np.zeros((4, 2)), np.array([[1.0, 0.0]] + [[np.nan] * 2] * 3),
                      np.ones(4), np.array(["used"] + ["unmatched"] * 3), 32, (2, 2))
    assert summarize_shifts(one).median == pytest.approx(1.0)


def test_noise_sigma_ignores_smooth_signal_and_stripes():
    rng = np.random.default_rng(7)
    y, x = np.mgrid[:128, :128]
    stripes = np.cos(2 * np.pi * x / 9.0) + 0.02 * y
    noisy = stripes + 0.03 * rng.standard_normal(stripes.shape)
    noisy[:10] = np.nan
    assert noise_sigma(noisy)[0] == pytest.approx(0.03, rel=0.15)
    assert np.isnan(noise_sigma(np.full((4, 4), np.nan))[0])


def test_bad_arguments_raise():
    a = np.zeros((64, 64))
    with pytest.raises(ValueError, match="shape"):
        patch_shifts(a, np.zeros((64, 32)))
    with pytest.raises(ValueError, match="patch"):
        patch_shifts(a, a, patch=7)
    with pytest.raises(ValueError, match="normalization"):
        patch_shifts(a, a, normalization="zncc")
    with pytest.raises(ValueError, match=r"\(rows, cols\)"):
        patch_shifts(np.zeros(5), np.zeros(5))


def test_movie_drift_previous_and_keyframe():
    img = texture((96, 96), seed=8)
    shifts = {0: 0.0, 1: 0.5, 2: 1.5, 3: 3.0}  # column shift of each frame
    calls = []

    def image(t):
        calls.append(t)
        return fourier_shift(img, (0.0, shifts[t]))

    # frame 3 is reached from keyframe 3, the others from keyframe 0
    keys = {0: 0, 1: 0, 2: 0, 3: 3}
    res = movie_drift([0, 1, 2, 3], keys, image)
    assert calls == [0, 1, 2, 3]
    assert res[0]["previous"] is None and res[0]["keyframe"] is None
    assert res[3]["keyframe"] is None and res[3]["previous_t"] == 2
    for t in (1, 2, 3):
        assert res[t]["previous"]["median_px"] == pytest.approx(shifts[t] - shifts[t - 1],
                                                                abs=0.06)
    for t in (1, 2):
        assert res[t]["keyframe_t"] == 0
        assert res[t]["keyframe"]["median_px"] == pytest.approx(shifts[t], abs=0.06)
    # a keyframe after its frames (direction "backward") is read when first needed
    calls.clear()
    res = movie_drift([0, 1], {0: 1, 1: 1}, image)
    assert calls == [0, 1, 1]
    assert res[0]["keyframe"]["median_px"] == pytest.approx(0.5, abs=0.06)


# ------------------------------------------------------------------------------- the report
def _fake_run(tmp_path, images: dict[int, np.ndarray], keyframes: dict[int, int]):
    """A run folder with per-frame projections (Z=3 layers, C, Y, X) and frame entries."""
    from tissuecarto.io.runfolder import RunFolder
    from tissuecarto.movie import MovieRun

    (tmp_path / "projections").mkdir()
    frames = []
    for t, img in images.items():
        stack = np.stack([np.full_like(img, np.nan), img, np.full_like(img, np.nan)])
        tifffile.imwrite(RunFolder(tmp_path).projection_paths(t)["projection"],
                         stack.astype(np.float32), imagej=True, metadata={"axes": "ZCYX"})
        frames.append({"t": t, "keyframe": keyframes[t], "regime": "shrinkwrap",
                       "fidelity": {}, "flipped_uv": 0, "timings": {}})
    return MovieRun(tmp_path, frames, {})


def test_report_records_plots_and_flags_drift(tmp_path):
    from tissuecarto.report import drift_summary, flagged_frames, write_report

    img = texture((128, 128), seed=9, channels=2)
    cols = {0: 0.0, 1: 0.3, 2: 0.6, 3: 2.1}
    run = _fake_run(tmp_path, {t: fourier_shift(img, (0.0, c)) for t, c in cols.items()},
                    {t: 0 for t in cols})
    paths = write_report(run)
    doc = json.loads(paths["json"].read_text())
    fr = {f["t"]: f for f in doc["frames"]}
    assert fr[0]["drift"]["keyframe"] is None and fr[0]["drift"]["previous"] is None
    for t in (1, 2, 3):
        d = fr[t]["drift"]
        assert d["keyframe"]["median_px"] == pytest.approx(cols[t], abs=0.06)
        assert d["previous"]["median_px"] == pytest.approx(cols[t] - cols[t - 1], abs=0.06)
        # refined on 14 x 14 patches of 24 px, step 8 (from 7 x 7 of 32 px, step 16); at
        # 2.1 px the right column's content leaves the image, but the texture is periodic (a
        # seam), so it is measured across the seam
        assert d["keyframe"]["patches"] == 196 and d["keyframe"]["refined_patch_px"] == 24
        assert d["keyframe"]["used"] == 196
        assert d["keyframe"]["measured_share"] == pytest.approx(1.0)
        assert d["keyframe"]["reliable"] is True and d["reliable"] is True
    # frame 3: 2.1 px from the keyframe and 1.5 px from frame 2, over the 1 px median limit
    assert [f["t"] for f in flagged_frames(run.frames)] == [3]
    assert doc["summary"]["drift"] == {"thresholds_px": {"median": 1.0, "max": 3.0},
                                       "flagged": [3]}
    assert len(fr[3]["drift"]["reasons"]) == 2
    assert paths["drift"].read_bytes()[:4] == b"\x89PNG"
    page = paths["html"].read_text()
    assert page.count("class='flagged'") == 1 and "<h2>Drift of the projected pattern</h2>" in page
    lines = drift_summary(run.frames)
    assert lines[1] == "drift: 1 frame(s) flagged: 3"
    assert re.fullmatch(r"  t=3: median 1\.(4|5)\d px vs previous \(t=2\) > 1; "
                        r"median 2\.(0|1)\d px vs keyframe \(t=0\) > 1", lines[2]), lines[2]
    # a stricter threshold flags frames 2 and 3, a looser one none
    write_report(run, drift_median_px=0.5)
    assert [f["t"] for f in flagged_frames(run.frames)] == [2, 3]
    write_report(run, drift_median_px=5.0, drift_max_px=5.0)
    assert flagged_frames(run.frames) == []
    assert drift_summary(run.frames)[-1] == "drift: no frame over the thresholds"
    with pytest.raises(ValueError, match="drift_max_px"):
        write_report(run, drift_max_px=-1)


def test_report_without_projections_warns_and_says_so(tmp_path):
    from tissuecarto.movie import MovieRun
    from tissuecarto.report import DriftWarning, drift_summary, write_report

    run = MovieRun(tmp_path, [{"t": 0, "keyframe": 0}, {"t": 1, "keyframe": 0}], {})
    with pytest.warns(DriftWarning, match="drift not measured"):
        paths = write_report(run)
    doc = json.loads(paths["json"].read_text())
    assert "error" in doc["frames"][1]["drift"]
    assert "Not measured" in paths["html"].read_text()
    assert drift_summary(run.frames)[0].startswith("drift: not measured")


# ------------------------------------------------------------------------- the ground truth
def _twist(mesh, centre, a_deg: float, b_deg_per_um: float):
    """Rotate the vertices about the long (first) axis through ``centre`` by
    ``a + b * x`` degrees: on a body of revolution about that axis they stay on the surface,
    and the map slides along it by a known, non-uniform amount."""
    v = mesh.vertices - centre
    ang = np.radians(a_deg + b_deg_per_um * v[:, 0])
    co, si = np.cos(ang), np.sin(ang)
    w = np.column_stack([v[:, 0], co * v[:, 1] - si * v[:, 2], si * v[:, 1] + co * v[:, 2]])
    return mesh.with_vertices(w + centre)


def test_reported_drift_matches_the_ground_truth(tmp_path):
    """Frames of a synthetic movie (a body of revolution, static) wrapped by the keyframe
    slid along the surface by known twists: the report's drift (median of the patch shifts)
    agrees with the true drift of the spots (median over spots, uv_drift) within 0.5 px, per
    frame, against the keyframe and against the previous frame."""
    from tissuecarto.io.volumes import Volume
    from tissuecarto.projection import project
    from tissuecarto.report import frame_drift
    from tissuecarto.synthetic import keyframe_uv, synthetic_movie, uv_drift

    grid = 256
    mv = synthetic_movie(shape="ellipsoid", deformation="static", n_frames=4, seed=1)
    key = keyframe_uv(mv, 0)
    twists = [(0.0, 0.0), (2.0, 0.0), (1.0, 0.06), (-3.0, 0.03)]  # degrees, degrees per µm
    wrapped = [_twist(key, mv.offset, a, b) for a, b in twists]
    true = uv_drift(wrapped, mv, grid, periodic=(True, False))
    images = {}
    for t, w in enumerate(wrapped):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p = project(w, Volume(mv.volumes[t], voxel_size=tuple(mv.voxel_size)), grid=grid)
        images[t] = p.data[:, 0]
    run = _fake_run(tmp_path, images, {t: 0 for t in images})
    frame_drift(tmp_path, run.frames, layer=1)
    for f in run.frames[1:]:
        t, d = f["t"], f["drift"]
        assert d["keyframe"]["used"] >= 30
        assert d["keyframe"]["median_px"] == pytest.approx(true.pairwise_median[0, t], abs=0.5)
        assert d["previous"]["median_px"] == pytest.approx(true.pairwise_median[t - 1, t],
                                                           abs=0.5)
    # the drifts differ enough between frames for the comparison to mean something
    assert true.pairwise_median[0, 3] > 1.5 and true.pairwise_median[0, 2] < 1.0


def test_cli_prints_the_drift_of_a_map_that_does_not_follow(tmp_path):
    """`tissuecarto movie run`: a body of revolution rolls about its long axis under a fixed
    map (regime fixed): the pattern drifts in the projection, and the summary flags it."""
    import subprocess
    import sys

    from tissuecarto.synthetic import Rigid, ellipsoid, synthetic_movie, write_synthetic_movie

    mv = synthetic_movie(shape=ellipsoid((26.0, 15.0, 15.0), subdivisions=4),
                         deformation=(Rigid(axis=(1.0, 0.0, 0.0), angle=24.0),), n_frames=3,
                         n_vertices=600, n_spots=60, voxel_size=(1.5, 1.0, 1.0), seed=0)
    toml = write_synthetic_movie(tmp_path, movie=mv, regime="fixed", grid=128)
    r = subprocess.run([sys.executable, "-m", "tissuecarto", "movie", "run", str(toml),
                        "--workers", "1"], check=False, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    key = [f["drift"]["keyframe"] for f in doc["frames"]]
    # 12 and 24 degrees of roll: 4.2 and 8.5 px in u at grid 128, wherever the map is good
    assert key[0] is None
    assert 3.0 < key[1]["median_px"] < 5.5 and 6.5 < key[2]["median_px"] < 10.5
    assert doc["summary"]["drift"]["flagged"] == [1, 2]
    assert "drift: 2 frame(s) flagged: 1, 2" in r.stdout


def test_report_measures_a_non_uniform_drift_off_the_surface_layer(tmp_path):
    """A bend-like movie: the tissue's pattern (the layers a voxel inside and outside the
    surface) slides by a non-uniform field (a shear that grows along the axis, 3 to 12 px, and
    a sinusoidal compression across it), while the surface layer, where the intensity changes
    fastest along the normal, shows mostly a pattern that changes from frame to frame (as
    sub-voxel offsets of a per-frame segmentation do). The report measures on the layers off
    the surface and reads the true median and max; measured on the surface layer alone (as
    before) the median was 5.11 px against 2.41 true and 5.00 against 8.02."""
    from types import SimpleNamespace

    from scipy import ndimage

    from tissuecarto.io.runfolder import RunFolder
    from tissuecarto.movie import MovieRun
    from tissuecarto.pipeline.report import _drift_layers, write_report

    h = w = 160
    rows, cols = np.mgrid[:h, :w].astype(np.float64)

    def warp(img, dr, dc):  # out(x) = img(x - d), periodic
        return ndimage.map_coordinates(img, [rows - dr, cols - dc], order=3, mode="grid-wrap")

    def field(s):
        return s * 4.0 * np.sin(2 * np.pi * cols / w), s * (3.0 + 9.0 * rows / (h - 1))

    rng = np.random.default_rng(0)
    inner, outer = texture((h, w), seed=11), texture((h, w), seed=12)
    sizes = {0: 0.0, 1: 0.3, 2: 1.0}
    (tmp_path / "projections").mkdir()
    frames = []
    for t, s in sizes.items():
        dr, dc = field(s)
        surface = 0.4 * warp(inner, dr, dc) + texture((h, w), seed=20 + t)
        stack = np.stack([warp(inner, dr, dc), surface, warp(outer, dr, dc)])[:, None]
        stack += 0.03 * rng.standard_normal(stack.shape)
        tifffile.imwrite(RunFolder(tmp_path).projection_paths(t)["projection"],
                         stack.astype(np.float32), imagej=True, metadata={"axes": "ZCYX"})
        frames.append({"t": t, "keyframe": 0, "regime": "shrinkwrap", "fidelity": {},
                       "flipped_uv": 0, "timings": {}})
    cfg = SimpleNamespace(offsets=(-1.0, 0.0, 1.0), output=tmp_path, to_dict=dict)
    assert _drift_layers(cfg) == [0, 2]
    assert _drift_layers(SimpleNamespace(offsets=(0.0,))) is None
    # a sheet whose signal is on the surface alone (flat, noisy layers off it) keeps it
    sheet = rng.standard_normal((3, 1, h, w)) * 0.01
    sheet[1, 0] += inner
    assert _drift_layers(cfg, sheet) == [1]
    sheet[0, 0, :, : w // 2] = np.nan  # a layer that covers half the map does not count
    sheet[2, 0] += outer
    assert _drift_layers(cfg, sheet) == [2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_report(MovieRun(tmp_path, frames, {}), cfg)
    # the truth where the patches (32 px, step 16) are centred
    inside = (rows >= 15.5) & (rows <= h - 16.5) & (cols >= 15.5) & (cols <= w - 16.5)
    tol = lambda x: max(0.5, 0.15 * x)
    for f in frames[1:]:
        true = np.hypot(*field(sizes[f["t"]]))[inside]
        d = f["drift"]["keyframe"]
        # measured: 2.44 / 3.34 px against 2.41 / 3.65; 8.01 / 11.45 against 8.02 / 11.80
        assert abs(d["median_px"] - np.median(true)) <= tol(np.median(true)), (f["t"], d)
        assert abs(d["max_px"] - true.max()) <= tol(true.max()), (f["t"], d)
        assert d["measured_share"] > 0.9
        assert f["drift"]["layers"] == [0, 2]
    assert "Measured on projection layer(s) 0, 2" in (tmp_path / "report.html").read_text()


def test_drift_reads_a_large_non_uniform_field_median_and_robust_max():
    """Issue 21: the drift of a map pair whose slide varies from 2 to 48 px (11 px within one
    32-px patch near the bottom) across a cut (periodic columns) and edges: the reported
    median and robust max (the 99th percentile of the field over the map) agree with the true
    field's median and 99th percentile within max(0.5 px, 15 %), and the map is measured
    nearly to its edges. Measured: median 12.93 / robust max 41.69 px against 13.66 / 45.23
    true, 95 % of the map measured (refinement: 24-px patches, step 8, three rounds); before
    (the coarse-to-fine 32-px patches alone, max of the patches) 10.80 / 31.12 px, 77 % of the
    map: the max 31 % low."""
    from tissuecarto.drift import image_drift
    from tissuecarto.synthetic.drift_pairs import sheared_pair

    a, b, true, mask = sheared_pair()
    length = np.hypot(*true)[mask]
    t_med, t_p99 = np.median(length), np.percentile(length, 99)
    assert 12.0 < t_med < 17.0 and t_p99 > 45.0  # the case is what it says
    d = image_drift(a, b, patch=32, step=16)
    tol = lambda x: max(0.5, 0.15 * x)
    assert abs(d.median - t_med) <= tol(t_med), (d.median, t_med)
    assert abs(d.max - t_p99) <= tol(t_p99), (d.max, t_p99)
    assert d.over == "pixels" and d.refined_patch == 24
    assert d.measured_share > 0.9 and d.reliable is True and d.unreliable_reason is None
    # the stats are the field's, pixel by pixel: the p95 too
    t_p95 = np.percentile(length, 95)
    assert abs(d.p95 - t_p95) <= tol(t_p95), (d.p95, t_p95)


def test_a_drift_measured_on_too_little_of_the_map_is_unreliable():
    """Issue 21: where only part of the map matches (here 30 % of it; on the truth movies the
    fixed map lying 7-19 voxels off the tissue matched 35-65 %), the figure is not a drift of
    the map: ``reliable`` is False with the reason, while a pair that matches everywhere is
    reliable."""
    from tissuecarto.drift import MIN_SHARE, drift_verdict, image_drift
    from tissuecarto.synthetic.drift_pairs import partly_matching_pair

    a, b = partly_matching_pair()
    d = image_drift(a, b, periodic=(False, False))
    assert d.used > 0 and d.matched_share < MIN_SHARE
    assert d.reliable is False and "of the map matched" in d.unreliable_reason
    assert d.as_dict()["reliable"] is False
    whole = image_drift(a, fourier_shift(a, (0.0, 2.0)), periodic=(False, False))
    assert whole.reliable is True and whole.measured_share > 0.9
    assert whole.median == pytest.approx(2.0, abs=0.1)
    assert drift_verdict(None, 5) == (None, None)
    assert drift_verdict(0.9, 0)[0] is False


def test_report_marks_an_unreliable_drift_everywhere_it_shows(tmp_path):
    """The report never shows an unreliable drift as a drift figure: the frame entry says
    ``reliable: false`` with the reason, it is not compared with the thresholds (its numbers
    stay, marked), the verdict and the command-line summary warn, and the HTML marks the
    figures (unreliable) with a warning; the plot is drawn."""
    from tissuecarto.pipeline.verdicts import Thresholds, drift_worst, frame_verdict
    from tissuecarto.report import drift_summary, write_report
    from tissuecarto.synthetic.drift_pairs import partly_matching_pair

    a, b = partly_matching_pair()
    run = _fake_run(tmp_path, {0: a, 1: fourier_shift(a, (0.0, 0.4)), 2: b}, {0: 0, 1: 0, 2: 0})
    paths = write_report(run)
    doc = json.loads(paths["json"].read_text())
    fr = {f["t"]: f for f in doc["frames"]}
    assert fr[1]["drift"]["reliable"] is True and fr[1]["drift"]["unreliable"] == []
    d2 = fr[2]["drift"]
    assert d2["reliable"] is False and d2["keyframe"]["reliable"] is False
    assert d2["flagged"] is True
    assert any("vs keyframe (t=0) unreliable" in r for r in d2["reasons"])
    assert not any(r.startswith(("median", "max")) and "keyframe" in r for r in d2["reasons"])
    # backwards compatible: the numbers are still there, under their old names
    assert d2["keyframe"]["median_px"] is not None and "max_px" in d2["keyframe"]
    v = frame_verdict(fr[2], Thresholds())
    assert v["verdict"] == "check"
    assert any(r.startswith("drift vs the keyframe unreliable") for r in v["reasons"])
    assert drift_worst(fr[2], "median_px")[1] != "keyframe"
    lines = drift_summary(run.frames)
    assert any(ln.startswith("drift: WARNING: 1 frame(s) with an unreliable drift") and
               ln.endswith(": 2") for ln in lines), lines
    page = paths["html"].read_text()
    assert "(unreliable)" in page and "Warning: the drift of frame(s) 2 is unreliable" in page
    assert paths["drift"].read_bytes()[:4] == b"\x89PNG"
