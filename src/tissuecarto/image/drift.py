"""Image-based drift between two projections of the same UV map.

A map that follows the tissue keeps the tissue's pattern at the same place of the projection in
every frame; where it does not, the pattern *drifts*. :func:`patch_shifts` measures the drift as
local shifts of the projected image: both images are cut into a grid of square patches, and
each patch's shift is found by correlation (Hann-windowed, channels combined; windowed
cross-correlation by default, phase correlation on request), measured again with the moving
patch cut at the first whole-pixel estimate (so that the window does not pull the shift towards
zero), and refined to ``1 / upsample`` pixel by a matrix-multiply DFT around the correlation
peak, in the manner of Guizar-Sicairos et al. (2008). All patches and channels are handled in
batched FFTs: no Python loop over patches or pixels.

Patches are left out, and counted, when

* more than a tenth of the patch (``min_finite``) lies outside the UV layout or the volume in
  either image (NaN pixels), or its content moves out of the image by more than a pixel:
  ``incomplete``;
* no channel has texture above the noise in both images (the patch's standard deviation is
  below ``min_texture`` times the image noise, estimated from the finest diagonal Haar wavelet
  coefficients, which smooth signals and stripes along either axis leave at zero):
  ``textureless``;
* the correlation peak is too weak to trust (below ``min_peak``): ``unmatched``.

:func:`image_drift` summarises the shift lengths (px) of the patches used as median, p95 and
max, after a 3 x 3 median over neighbouring patches (a patch with fewer than two used
neighbours is left out: it has no vote): a map's drift varies smoothly over the map, while
single patches can match the wrong place (noise, repeating texture, or stripes,
which leave the shift along them open), and each patch's measurement error would otherwise
add to the length of a small drift. :func:`movie_drift` does so for every frame of a movie
against its previous frame and against its keyframe.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import fft as scipy_fft  # batched small FFTs: several times numpy's speed

__all__ = ["MIN_SHARE", "DriftStats", "PatchShifts", "coarse_to_fine_shifts", "drift_verdict",
           "global_shift", "image_drift", "measured_share", "movie_drift", "noise_sigma",
           "patch_shifts", "refine_shifts", "seam_periodic", "summarize_shifts"]


@dataclass(frozen=True, eq=False)
class PatchShifts:
    """Local shifts between two images, one per patch of a regular grid.

    Attributes
    ----------
    centers : (n, 2) float64
        Patch centres (row, col) in pixels of the images.
    shifts : (n, 2) float64
        Displacement (rows, cols) in pixels of the pattern from the reference image to the
        moving image (``moving(x) ≈ reference(x - shift)``); NaN for patches left out.
    peak : (n,) float64
        Correlation peak score (1: identical up to the shift); NaN where not measured.
    status : (n,) <U11
        ``"used"``, ``"incomplete"``, ``"textureless"`` or ``"unmatched"``.
    patch : int
        Patch side in pixels.
    grid_shape : (int, int)
        Patches per column and per row (``n = rows * cols``, row-major).
    """

    centers: np.ndarray
    shifts: np.ndarray
    peak: np.ndarray
    status: np.ndarray
    patch: int
    grid_shape: tuple[int, int] = (0, 0)

    def smoothed(self, min_votes: int = 3) -> np.ndarray:
        """(n, 2) shifts after a 3 x 3 median over the neighbouring used patches (per
        component; NaN for patches left out).

        A map's drift varies smoothly from patch to patch; a single patch that matched the
        wrong place (noise, a texture that repeats, or stripes along one direction only,
        which leave the shift along them open) stands out from its neighbours and is
        outvoted. A patch with fewer than ``min_votes`` used patches in its 3 x 3 window
        (itself included; at most the number of used patches) has no vote to speak of: NaN.
        On the truth movies such isolated patches, at the map's edges, gave the largest
        shift of a frame: 23.7 px where the true p99 was 6.5."""
        from numpy.lib.stride_tricks import sliding_window_view

        nr, nc = self.grid_shape
        if nr * nc != len(self.shifts) or not len(self.shifts):
            return self.shifts.copy()
        f = np.where(self.used[:, None], self.shifts, np.nan).reshape(nr, nc, 2)
        pad = np.pad(f, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
        win = sliding_window_view(pad, (3, 3), axis=(0, 1)).reshape(nr, nc, 2, 9)
        out = np.full((nr * nc, 2), np.nan)
        used = self.used
        if used.any():
            win = win.reshape(nr * nc, 2, 9)
            votes = np.isfinite(win[:, 0]).sum(axis=1)
            ok = used & (votes >= min(int(min_votes), int(used.sum())))
            with np.errstate(all="ignore"):
                out[ok] = np.nanmedian(win[ok], axis=-1)
        return out

    @property
    def used(self) -> np.ndarray:
        """(n,) bool, the patches whose shift is measured."""
        return self.status == "used"

    @property
    def lengths(self) -> np.ndarray:
        """(k,) float64, shift lengths in px of the used patches."""
        return np.linalg.norm(self.shifts[self.used], axis=1)

    def field_at(self, points: np.ndarray, smooth: bool = True) -> np.ndarray:
        """(k, 2) displacement (rows, cols) px read at ``points`` (k, 2) (row, col px) by
        bilinear interpolation on the patch grid, of the 3 x 3 median field
        (:meth:`smoothed`; the patches' own shifts if not ``smooth``); patches left out take
        the nearest measured patch's value, points beyond the outer patch centres the outer
        ones'. All NaN when no patch was measured.

        Examples
        --------
        >>> import numpy as np
        >>> c = np.array([[7.5, 7.5], [7.5, 15.5], [15.5, 7.5], [15.5, 15.5]])
        >>> ps = PatchShifts(c, np.array([[0., 0.], [0., 2.], [0., 0.], [0., 2.]]),
        ...                  np.ones(4), np.full(4, "used"), 16, (2, 2))
        >>> ps.field_at(np.array([[9.0, 11.5]]), smooth=False)
        array([[0., 1.]])
        """
        from scipy import ndimage

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        nr, nc = self.grid_shape
        raw = np.where(self.used[:, None], self.shifts, np.nan)
        f = (self.smoothed() if smooth else raw).reshape(nr, nc, 2)
        ok = np.isfinite(f).all(axis=-1)
        if nr * nc == 0 or not ok.any():
            return np.full((len(pts), 2), np.nan)
        idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
        f = f[idx[0], idx[1]]
        grid = self.centers.reshape(nr, nc, 2)
        r0, c0 = grid[0, 0]
        dr = grid[1, 0, 0] - r0 if nr > 1 else 1.0
        dc = grid[0, 1, 1] - c0 if nc > 1 else 1.0
        gi = np.clip((pts[:, 0] - r0) / dr, 0, nr - 1)
        gj = np.clip((pts[:, 1] - c0) / dc, 0, nc - 1)
        return np.stack([ndimage.map_coordinates(f[..., k], [gi, gj], order=1, mode="nearest")
                         for k in range(2)], axis=1)

    def counts(self) -> dict[str, int]:
        """Number of patches per status, and ``patches`` in all."""
        out = {s: int(np.count_nonzero(self.status == s))
               for s in ("used", "incomplete", "textureless", "unmatched")}
        out["patches"] = len(self.status)
        return out


@dataclass(frozen=True)
class DriftStats:
    """Summary of the patch shifts between two projections, in pixels.

    Attributes
    ----------
    median, p95, max : float or None
        Of the drift's length. With ``over == "pixels"`` (what :func:`image_drift` gives):
        over the measured pixels of the map (those inside a used patch), the field of the 3 x 3
        median over neighbouring patches read at each pixel (:meth:`PatchShifts.field_at`),
        and ``max`` is the robust max, the 99th percentile (a handful of patches that matched
        the wrong place move it little). With ``over == "patches"``: of the used patches,
        after the 3 x 3 median (:meth:`PatchShifts.smoothed`; a patch with fewer than two used
        neighbours is left out) unless ``smoothed`` is False, and ``max`` is their largest.
        None when no patch could be used.
    raw_median, raw_max : float or None
        The same of the patches' own shifts. Each patch's measurement error adds to its
        length, so these read higher than the drift where it is small.
    mean_shift : (float, float) or None
        Mean displacement (rows, cols) px: a uniform slide of the map shows here.
    patches, used, incomplete, textureless, unmatched : int
        Patch counts.
    patch : int
        Patch side in pixels.
    smoothed : bool
    measured_share : float or None
        Share (0-1) of the map's pixels inside a used patch (:func:`measured_share`).
    reliable : bool or None
        False when the drift does not stand for the map: less than ``min_share`` of it was
        matched (``matched_share``, else ``measured_share``; :func:`drift_verdict`; e.g. a map
        that lies off the tissue, whose pattern matches nowhere), or nothing was. None when
        the share is not known.
    unreliable_reason : str or None
        Why not reliable, in words.
    over : str
        ``"pixels"`` or ``"patches"``: what the median, p95 and max are taken over.
    patch_max : float or None
        The largest length of the used patches after the 3 x 3 median (the old ``max``).
    refined_patch : int or None
        Patch side (px) of the refinement level (:func:`refine_shifts`), None without one.
    matched_share : float or None
        Share (0-1) of the map inside a used patch of the coarse-to-fine level (before the
        refinement; what ``measured_share`` was without it): what the verdict rests on.
    """

    median: float | None
    p95: float | None
    max: float | None
    raw_median: float | None
    raw_max: float | None
    mean_shift: tuple[float, float] | None
    patches: int
    used: int
    incomplete: int
    textureless: int
    unmatched: int
    patch: int
    smoothed: bool = True
    measured_share: float | None = None
    reliable: bool | None = None
    unreliable_reason: str | None = None
    over: str = "patches"
    patch_max: float | None = None
    refined_patch: int | None = None
    matched_share: float | None = None

    def as_dict(self) -> dict:
        return {"median_px": self.median, "p95_px": self.p95, "max_px": self.max,
                "measured_share": self.measured_share, "reliable": self.reliable,
                "unreliable_reason": self.unreliable_reason, "over": self.over,
                "patch_max_px": self.patch_max, "refined_patch_px": self.refined_patch,
                "matched_share": self.matched_share,
                "raw_median_px": self.raw_median, "raw_max_px": self.raw_max,
                "mean_shift_px": None if self.mean_shift is None else list(self.mean_shift),
                "patches": self.patches, "used": self.used, "incomplete": self.incomplete,
                "textureless": self.textureless, "unmatched": self.unmatched,
                "patch_px": self.patch, "smoothed": self.smoothed}


def _as_cyx(image: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(image, dtype=np.float32)  # float32 FFTs: half the memory traffic
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise ValueError(f"{name} must be (rows, cols) or (channels, rows, cols), got shape "
                         f"{np.shape(image)}")
    return arr


def noise_sigma(image: np.ndarray) -> np.ndarray:
    """Robust per-channel noise standard deviation of an image with NaN holes.

    From the finest diagonal Haar wavelet coefficients ``(a - b - c + d) / 2`` of the 2x2 pixel
    blocks (zero for any signal that is linear, or varies along one axis only; the noise's
    standard deviation for white noise), by their median absolute value / 0.6745. Blocks with
    NaN pixels are left out.

    Parameters
    ----------
    image : (rows, cols) or (channels, rows, cols) array

    Returns
    -------
    (channels,) float64
        NaN for a channel without a complete 2x2 block.
    """
    arr = _as_cyx(image, "image")
    c, h, w = arr.shape
    h2, w2 = h // 2 * 2, w // 2 * 2
    a = arr[:, 0:h2:2, 0:w2:2]
    b = arr[:, 0:h2:2, 1:w2:2]
    cc = arr[:, 1:h2:2, 0:w2:2]
    d = arr[:, 1:h2:2, 1:w2:2]
    hh = np.abs(a - b - cc + d).reshape(c, -1) / 2.0
    out = np.full(c, np.nan)
    for k in range(c):  # a loop over channels (a handful)
        v = hh[k][np.isfinite(hh[k])]
        if v.size:
            out[k] = np.median(v) / 0.6745
    return out


def _patch_starts(n: int, patch: int, step: int) -> np.ndarray:
    if n < patch:
        return np.zeros(0, dtype=np.int64)
    starts = np.arange(0, n - patch + 1, step)
    return starts


def _upsampled_corr(spec: np.ndarray, up: int, region: int, offsets: np.ndarray) -> np.ndarray:
    """Batched upsampled inverse DFT of a Hermitian spectrum given by its half ``spec``
    (n, p, p // 2 + 1) (``rfft2`` layout) on a (region, region) grid of step ``1 / up`` px
    whose first sample is ``-offsets / up`` px (n, 2): the matrix-multiply DFT of
    Guizar-Sicairos et al. (2008). Returns the real correlation (n, region, region)."""
    _n, p, q = spec.shape
    fr = np.fft.fftfreq(p, 1.0 / p)  # (p,) row frequencies, fft order
    fc = np.arange(q, dtype=np.float64)  # (q,) column frequencies 0..p/2
    mult = np.full(q, 2.0)  # the half spectrum stands for both halves
    mult[0] = 1.0
    if p % 2 == 0:
        mult[-1] = 1.0
    grid = np.arange(region, dtype=np.float64)
    x_r = (grid[None, :] - offsets[:, 0, None]) / up  # (n, region) px
    x_c = (grid[None, :] - offsets[:, 1, None]) / up
    row = np.exp((2j * np.pi / p) * x_r[:, :, None] * fr[None, None, :])  # (n, region, p)
    col = np.exp((2j * np.pi / p) * x_c[:, :, None] * fc[None, None, :]) * mult  # (n, reg, q)
    row, col = row.astype(spec.dtype), col.astype(spec.dtype)
    return np.matmul(np.matmul(row, spec), col.transpose(0, 2, 1)).real.astype(np.float64)


def _cut(img: np.ndarray, rows: np.ndarray, cols: np.ndarray, patch: int) -> np.ndarray:
    """(n, c, p, p) patches of a (c, h, w) image at origins (rows, cols) (inside the image)."""
    from numpy.lib.stride_tricks import sliding_window_view

    win = sliding_window_view(img, (patch, patch), axis=(1, 2))  # (c, h-p+1, w-p+1, p, p)
    return np.ascontiguousarray(win[:, rows, cols].transpose(1, 0, 2, 3))


def _centred(x: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Patches (n, c, p, p) with NaN holes set to the patch mean, the mean removed and scaled
    by the channel noise; with their standard deviation in noise units (n, c) and their
    finite share (n,) (all channels)."""
    p2 = x.shape[2] * x.shape[3]
    fin = np.isfinite(x)
    if fin.all():  # the usual case: no holes
        y = x - x.mean(axis=(2, 3), keepdims=True)
        cnt = np.full(x.shape[:2], float(p2))
        share = np.ones(len(x))
    else:
        cnt = np.maximum(fin.sum(axis=(2, 3)), 1)
        y = np.where(fin, x, 0.0)
        y -= (y.sum(axis=(2, 3)) / cnt)[..., None, None]
        y[~fin] = 0.0
        share = fin.all(axis=1).sum(axis=(1, 2)) / p2
    std = np.sqrt(np.einsum("ncij,ncij->nc", y, y) / cnt)
    y *= (1.0 / sigma).astype(y.dtype)[None, :, None, None]
    return y, std / sigma[None, :], share


def _spectra(y: np.ndarray) -> np.ndarray:
    """Half spectra (``rfft2``) of Hann-windowed patches (n, c, p, p)."""
    p = y.shape[-1]
    hann = np.hanning(p + 2)[1:-1].astype(y.dtype)
    return scipy_fft.rfft2(y * np.outer(hann, hann))


def _cross(fa: np.ndarray, fb: np.ndarray, weight: np.ndarray, normalization: str | None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Cross-power half spectrum (k, p, q) of two sets of patch spectra (k, c, p, q),
    channels combined with ``weight`` (k, c), and the factor (k,) that turns its correlation
    peak into a score (1: a perfect match)."""
    p = fa.shape[2]
    w = weight[:, :, None, None].astype(np.float32)
    cross = (fa * np.conj(fb) * w).sum(axis=1)
    if normalization == "phase":
        mag = np.abs(cross)
        return cross / np.where(mag > 1e-30, mag, 1.0), np.full(len(fa), 1.0 / (p * p))
    # plain cross-correlation, scored as a correlation coefficient (Parseval on the half
    # spectrum: inner columns count twice)
    mult = np.full(fa.shape[-1], 2.0)
    mult[0] = 1.0
    if p % 2 == 0:
        mult[-1] = 1.0
    ea = (np.abs(fa) ** 2 * w * mult).sum(axis=(1, 2, 3), dtype=np.float64)
    eb = (np.abs(fb) ** 2 * w * mult).sum(axis=(1, 2, 3), dtype=np.float64)
    return cross, 1.0 / np.sqrt(np.maximum(ea * eb, 1e-300))


def _coarse_peak(spec: np.ndarray, p: int, reach: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Integer correlation peak (k, 2) (signed) of half spectra (k, p, q) and its value;
    with ``reach``, only peaks within that many px (either axis) of zero are considered."""
    k = len(spec)
    corr = scipy_fft.irfft2(spec, s=(p, p)).reshape(k, -1) * (p * p)
    if reach is not None:
        f = np.abs(np.fft.fftfreq(p, 1.0 / p))
        far = ((f[:, None] > reach) | (f[None, :] > reach)).ravel()
        corr[:, far] = -np.inf
    best = corr.argmax(axis=1)
    loc = np.column_stack(np.unravel_index(best, (p, p))).astype(np.float64)
    return np.where(loc > p // 2, loc - p, loc), corr[np.arange(k), best]


def _fine_peak(spec: np.ndarray, p: int, upsample: int, reach: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Correlation peak (k, 2) px to ``1 / upsample`` px, and its value."""
    loc, val = _coarse_peak(spec, p, reach)
    # refine on an upsampled grid of 1.5 px around the coarse peak; with ``reach`` (the
    # refinement level's many patches) in two stages, a quarter pixel over 1.5 px and then
    # the full factor over 0.6 px: a sixth of the samples, the same peak
    stages = [(upsample, 1.5)] if reach is None or upsample <= 4 else [(4, 1.5),
                                                                       (upsample, 0.6)]
    for up_f, span in (stages if upsample > 1 else []):
        region = int(np.ceil(span * up_f))
        centre = region // 2
        up = _upsampled_corr(spec, up_f, region, centre - loc * up_f)
        flat = up.reshape(len(spec), -1)
        ub = flat.argmax(axis=1)
        fine = np.column_stack(np.unravel_index(ub, (region, region))).astype(np.float64)
        loc = loc + (fine - centre) / up_f
        val = flat[np.arange(len(spec)), ub]
    return loc, val


def patch_shifts(reference: np.ndarray, moving: np.ndarray, *, patch: int = 32,
                 step: int | None = None, upsample: int = 20, min_texture: float = 2.0,
                 min_peak: float | None = None, min_finite: float = 0.9,
                 normalization: str | None = None, recentre: bool = True,
                 prior: np.ndarray | Sequence[float] | None = None,
                 periodic: tuple[bool, bool] = (False, False),
                 reach: float | None = None, select: np.ndarray | None = None
                 ) -> PatchShifts:
    """Local shifts of ``moving`` against ``reference`` by correlation on patches.

    Parameters
    ----------
    reference, moving : (rows, cols) or (channels, rows, cols) array
        Two projections (one layer) of the same UV map, same shape; NaN outside the map.
    patch : int
        Patch side in px (even, >= 8). Shifts up to about a quarter of it are measured
        reliably.
    step : int, optional
        Distance between patch origins, px (default ``patch // 2``).
    upsample : int
        Subpixel precision ``1 / upsample`` px.
    min_texture : float
        A channel counts in a patch when its standard deviation there is at least this many
        times the image noise (:func:`noise_sigma`) in both images.
    min_peak : float, optional
        Smallest correlation peak to trust: with ``normalization="phase"`` a fraction of a
        perfect match, default ``6 / patch`` (pure noise gives about ``3.5 / patch``); without,
        a correlation coefficient, default 0.6 (a blurred texture matched under 30 % noise
        scores about 0.93, unrelated patches of it 0.35-0.55; a few sparse blobs can match
        unrelated ones better than that, so this catches weak matches, not every wrong one).
    min_finite : float
        Share of finite pixels a patch needs in both images (default 0.9); its holes are
        filled with the patch mean. The edge of the UV layout does not move with the pattern,
        so patches with large holes would be pulled towards zero shift.
    normalization : {None, 'phase'}
        None (default): windowed cross-correlation, scored as a correlation coefficient;
        ``'phase'``: phase correlation (the cross-power spectrum normalized to unit modulus).
        On blurred, noisy microscopy textures the plain correlation is the more precise: phase
        correlation weighs the noise-only high frequencies as much as the signal (on a
        Gaussian-blurred random texture with 5 % noise, 0.05 px vs 0.5 px median error).
    recentre : bool
        Measure again with each moving patch cut at the first estimate (rounded to a pixel),
        which removes the window's pull towards zero shift.
    prior : (2,) or (n, 2) float, optional
        A first estimate of the displacement (rows, cols) px, one for all patches or one per
        patch (row-major grid): each moving patch is cut there first, so that a shift far
        larger than a quarter of the patch is measured as a small correction to it
        (:func:`coarse_to_fine_shifts` gives it from coarser levels).
    periodic : (bool, bool)
        Whether the rows / cols of the map wrap around (a cylindrical map's azimuth): moving
        patches are then cut across the seam instead of being left out.
    reach : float, optional
        Largest correction (px, along either axis) of each cut: the correlation peak is
        looked for only that near the prior (at each of the two measurements), so that a
        refinement of a known field cannot jump to a far, wrong match (default: anywhere in
        the patch).
    select : (n,) bool, optional
        Measure only these patches of the grid (the others are returned ``"incomplete"``).

    Returns
    -------
    PatchShifts
    """
    ref = _as_cyx(reference, "reference")
    mov = _as_cyx(moving, "moving")
    if ref.shape != mov.shape:
        raise ValueError(f"reference and moving differ in shape: {ref.shape} vs {mov.shape}")
    patch = int(patch)
    if patch < 8 or patch % 2:
        raise ValueError(f"patch must be an even number >= 8, got {patch}")
    step = patch // 2 if step is None else int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    upsample = int(upsample)
    if upsample < 1:
        raise ValueError(f"upsample must be >= 1, got {upsample}")
    if not 0.0 < min_finite <= 1.0:
        raise ValueError(f"min_finite must be in (0, 1], got {min_finite}")
    if normalization not in ("phase", None):
        raise ValueError(f"normalization must be 'phase' or None, got {normalization!r}")
    if min_peak is None:
        min_peak = 6.0 / patch if normalization == "phase" else 0.6
    _c, h, w = ref.shape
    rr, cc = np.meshgrid(_patch_starts(h, patch, step), _patch_starts(w, patch, step),
                         indexing="ij")
    grid_shape = (int(rr.shape[0]), int(rr.shape[1]))
    rr, cc = rr.ravel(), cc.ravel()
    n = len(rr)
    centers = np.column_stack([rr + (patch - 1) / 2.0, cc + (patch - 1) / 2.0])
    pick = None  # with ``select``, only those patches are cut and measured
    if select is not None:
        pick = np.flatnonzero(np.broadcast_to(np.asarray(select, dtype=bool), (n,)))
        if prior is not None:
            prior = np.broadcast_to(np.asarray(prior, dtype=np.float64), (n, 2))[pick]
        rr, cc, n = rr[pick], cc[pick], len(pick)
    shifts = np.full((n, 2), np.nan)
    peak = np.full(n, np.nan)
    status = np.full(n, "used", dtype="<U11")

    def result() -> PatchShifts:
        if pick is None:
            return PatchShifts(centers, shifts, peak, status, patch, grid_shape)
        m = len(centers)
        out_s, out_p = np.full((m, 2), np.nan), np.full(m, np.nan)
        out_st = np.full(m, "incomplete", dtype="<U11")
        out_s[pick], out_p[pick], out_st[pick] = shifts, peak, status
        return PatchShifts(centers, out_s, out_p, out_st, patch, grid_shape)

    if n == 0:
        return result()

    def sigma(img):
        s = noise_sigma(img)
        return np.where(np.isfinite(s) & (s > 0), s, 1.0)

    sig_a, sig_b = sigma(ref), sigma(mov)
    # periodic axes: the moving image is extended by wrapping, so cuts may cross the seam
    pad = (h // 2 if periodic[0] else 0, w // 2 if periodic[1] else 0)
    movp = np.pad(mov, ((0, 0), (pad[0], pad[0]), (pad[1], pad[1])), mode="wrap") \
        if any(pad) else mov
    hp, wp = movp.shape[1:]
    origin = np.column_stack([rr, cc])

    def place(idx: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Moving cut origins (padded image) of patches ``idx`` displaced by ``offset``
        (k, 2) int, kept inside it; and the offsets actually used."""
        r2 = np.clip(rr[idx] + pad[0] + offset[:, 0], 0, hp - patch)
        c2 = np.clip(cc[idx] + pad[1] + offset[:, 1], 0, wp - patch)
        return np.column_stack([r2, c2]), np.column_stack([r2, c2]) - origin[idx] - pad

    start = np.zeros((n, 2), dtype=np.int64)
    if prior is not None:
        pr = np.broadcast_to(np.asarray(prior, dtype=np.float64), (n, 2))
        start = np.where(np.isfinite(pr), np.round(pr), 0.0).astype(np.int64)
    cut_at, used_start = place(np.arange(n), start)
    ya, snr_a, fin_a = _centred(_cut(ref, rr, cc, patch), sig_a)
    yb, snr_b, fin_b = _centred(_cut(movp, cut_at[:, 0], cut_at[:, 1], patch), sig_b)
    complete = np.minimum(fin_a, fin_b) >= min_finite - 1e-12
    # a prior that points out of the image by more than a pixel: that content is not there
    complete &= np.abs(used_start - start).max(axis=1) <= 1
    start = used_start
    textured = (snr_a >= min_texture) & (snr_b >= min_texture)  # (n, c)
    status[~complete] = "incomplete"
    status[complete & ~textured.any(axis=1)] = "textureless"
    todo = np.flatnonzero(status == "used")
    if len(todo) == 0:
        return result()
    weight = textured[todo].astype(np.float64)
    fa, fb = _spectra(ya[todo]), _spectra(yb[todo])
    whole = start[todo]
    if recentre:
        # a first, whole-pixel estimate; then each moving patch is cut where it puts it, so
        # that the window does not pull the measured shift towards zero
        spec, _ = _cross(fa, fb, weight, normalization)
        want = whole - _coarse_peak(spec, patch, reach)[0].astype(np.int64)
        # cuts kept inside the image; a patch whose content has moved out of it by more
        # than a pixel, or out of the map, or whose cut has no texture, is left out
        at, got = place(todo, want)
        lost = np.zeros(len(todo), dtype="<U11")
        lost[np.abs(got - want).max(axis=1) > 1] = "incomplete"
        moved = np.flatnonzero(np.any(got != whole, axis=1) & (lost == ""))
        whole = got
        if len(moved):
            yb2, snr_b2, fin_b2 = _centred(_cut(movp, at[moved, 0], at[moved, 1], patch),
                                           sig_b)
            w2 = weight[moved] * (snr_b2 >= min_texture)
            lost[moved[~w2.any(axis=1)]] = "textureless"
            lost[moved[fin_b2 < min_finite - 1e-12]] = "incomplete"
            fb[moved] = _spectra(yb2)
            weight[moved] = w2
        gone = lost != ""
        status[todo[gone]] = lost[gone]
        todo, fa, fb, weight, whole = (x[~gone] for x in (todo, fa, fb, weight, whole))
        if len(todo) == 0:
            return result()
    spec, score = _cross(fa, fb, weight, normalization)
    loc, val = _fine_peak(spec, patch, upsample, reach)
    disp = whole - loc  # the correlation of fa * conj(fb) peaks at minus the displacement
    pk = val * score
    ok = pk >= min_peak
    peak[todo] = pk
    shifts[todo[ok]] = disp[ok]
    status[todo[~ok]] = "unmatched"
    return result()


def _downsample(img: np.ndarray, f: int) -> np.ndarray:
    """(c, h // f, w // f) block means of a (c, h, w) image; a block with any NaN is NaN."""
    c, h, w = img.shape
    h2, w2 = h // f * f, w // f * f
    return img[:, :h2, :w2].reshape(c, h2 // f, f, w2 // f, f).mean(axis=(2, 4))


def seam_periodic(image: np.ndarray, *, min_rows: int = 16) -> tuple[bool, bool]:
    """Whether an image wraps around along rows / cols, as a cylindrical map's azimuth does.

    An axis is periodic when its first and last lines (the outermost at least half finite;
    compared where both are finite) correlate with
    each other at least 0.7 times as well as each correlates with its own neighbour: across
    the seam the pattern goes on.

    Parameters
    ----------
    image : (rows, cols) or (channels, rows, cols) array, NaN outside the map
    min_rows : int
        Fewest finite pixels shared by the edge lines to decide (else not periodic).

    Returns
    -------
    (bool, bool)

    Examples
    --------
    >>> import numpy as np
    >>> x = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    >>> img = np.cos(3 * x)[None, :] * np.cos(np.linspace(0, 9, 48))[:, None]
    >>> seam_periodic(img)
    (False, True)
    """
    arr = _as_cyx(image, "image").astype(np.float64)
    out = []
    for axis in (1, 2):  # a loop over the two axes
        a = np.moveaxis(arr, axis, 0)  # (n, c, m)
        # the map's first and last lines: empty border lines (pixel centres outside the
        # layout) are skipped
        cnt = np.isfinite(a).all(axis=1).sum(axis=1)
        full = np.flatnonzero(cnt >= 0.5 * max(int(cnt.max()), 1))
        a = a[full[0]:full[-1] + 1] if len(full) else a[:0]
        if a.shape[0] < 4:
            out.append(False)
            continue

        def corr(u: np.ndarray, v: np.ndarray) -> float:
            ok = np.isfinite(u) & np.isfinite(v)
            if ok.sum() < min_rows:
                return float("nan")
            uu, vv = u[ok] - u[ok].mean(), v[ok] - v[ok].mean()
            den = np.sqrt((uu * uu).sum() * (vv * vv).sum())
            return float((uu * vv).sum() / den) if den > 0 else float("nan")

        across = corr(a[0], a[-1])
        pair = [corr(a[0], a[1]), corr(a[-1], a[-2])]
        inner = float(np.nanmean(pair)) if np.isfinite(pair).any() else float("nan")
        out.append(bool(np.isfinite(across) and np.isfinite(inner) and inner > 0
                        and across >= 0.7 * inner))
    return out[0], out[1]


def global_shift(reference: np.ndarray, moving: np.ndarray, *,
                 periodic: tuple[bool, bool] = (False, False), min_overlap: float = 0.25,
                 return_score: bool = False):
    """The one displacement (rows, cols) px that best matches ``moving`` to ``reference``,
    up to half the map along each axis: masked normalized cross-correlation by FFT (the
    correlation divided by the overlap of the finite pixels, so that large shifts with less
    overlap are not penalized), periodic along the axes that wrap, zero-padded along the
    others; shifts whose overlap is below ``min_overlap`` of the map are not considered.
    Whole pixels; with ``return_score`` also the correlation there and at zero shift.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a = rng.standard_normal((64, 64))
    >>> global_shift(a, np.roll(a, (5, -20), axis=(0, 1)), periodic=(True, True))
    array([  5., -20.])
    """
    a = _as_cyx(reference, "reference").astype(np.float64)
    b = _as_cyx(moving, "moving").astype(np.float64)
    _c, h, w = a.shape
    shape = (h if periodic[0] else 2 * h, w if periodic[1] else 2 * w)

    def prep(x):
        m = np.isfinite(x).all(axis=0).astype(np.float64)
        y = np.where(np.isfinite(x), x, 0.0)
        mu = (y * m).sum(axis=(1, 2)) / max(m.sum(), 1.0)
        sd = np.sqrt((((y - mu[:, None, None]) * m) ** 2).sum(axis=(1, 2)) / max(m.sum(), 1.0))
        y = (y - mu[:, None, None]) * m / np.where(sd > 0, sd, 1.0)[:, None, None]
        return y, m

    ya, ma = prep(a)
    yb, mb = prep(b)
    fa = np.fft.rfft2(ya, s=shape)
    fb = np.fft.rfft2(yb, s=shape)
    # moving(x) = reference(x - d): the correlation sum_x ref(x) mov(x + d) peaks at d
    corr = np.fft.irfft2((np.conj(fa) * fb).sum(axis=0), s=shape)
    overlap = np.fft.irfft2(np.conj(np.fft.rfft2(ma, s=shape)) * np.fft.rfft2(mb, s=shape),
                            s=shape)
    total = max(float(ma.sum()), 1.0)
    score = np.where(overlap >= min_overlap * total, corr / np.maximum(overlap, 1.0), -np.inf)
    # only shifts up to half the map
    dr = np.fft.fftfreq(shape[0], 1.0 / shape[0])
    dc = np.fft.fftfreq(shape[1], 1.0 / shape[1])
    far = (np.abs(dr)[:, None] > h / 2) | (np.abs(dc)[None, :] > w / 2)
    score[far] = -np.inf
    best = np.unravel_index(int(np.argmax(score)), shape)
    out = np.array([dr[best[0]], dc[best[1]]])
    if return_score:
        return out, float(score[best]), float(score[0, 0])
    return out


def _interp_field(field: np.ndarray, grid_shape: tuple[int, int], centers: np.ndarray,
                  new_centers: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Patch field (n, 2) (NaN where unmeasured) of a coarser level, read at ``new_centers``
    (k, 2) by the nearest measured patch; ``fallback`` (2,) where none was."""
    ok = np.isfinite(field).all(axis=1)
    if not ok.any():
        return np.tile(fallback, (len(new_centers), 1))
    from scipy.spatial import cKDTree

    _, j = cKDTree(centers[ok]).query(new_centers)
    return field[ok][j]


def coarse_to_fine_shifts(reference: np.ndarray, moving: np.ndarray, *, patch: int = 32,
                          step: int | None = None, periodic: tuple[bool, bool] | str = "auto",
                          levels: int | None = None, **kwargs) -> PatchShifts:
    """Local shifts of any size, coarse to fine.

    1. A global shift (:func:`global_shift`, up to half the map, at least half of the map
       overlapping) from images downsampled to about 128 px.
    2. Patch shifts on an image pyramid (halvings while the image keeps at least two patches
       a side), from the coarsest level to full size: each level's patches start from the
       coarser level's 3 x 3 median field (or the global shift where it measured nothing),
       so a shift far beyond a quarter of the patch is captured, and a smooth drift field
       that varies over the map is followed.
    3. At full size, :func:`patch_shifts` with that prior.

    Parameters
    ----------
    reference, moving : (rows, cols) or (channels, rows, cols) array
        NaN outside the map.
    patch, step : int
        Patch side and step at every level (px of that level).
    periodic : (bool, bool) or 'auto'
        Axes that wrap around; 'auto' asks :func:`seam_periodic` of the reference.
    levels : int, optional
        Pyramid levels above full size (default: as many as keep two patches a side).
    **kwargs
        Passed to :func:`patch_shifts` at every level.

    Returns
    -------
    PatchShifts
        Of the full-size level.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import ndimage
    >>> rng = np.random.default_rng(0)
    >>> a = ndimage.gaussian_filter(rng.standard_normal((128, 128)), 2.0, mode="wrap")
    >>> ps = coarse_to_fine_shifts(a, np.roll(a, 30, axis=1), periodic=(False, True))
    >>> np.round(np.median(ps.shifts[ps.used], axis=0), 1)
    array([ 0., 30.])
    """
    ref = _as_cyx(reference, "reference")
    mov = _as_cyx(moving, "moving")
    if ref.shape != mov.shape:
        raise ValueError(f"reference and moving differ in shape: {ref.shape} vs {mov.shape}")
    if isinstance(periodic, str):
        if periodic != "auto":
            raise ValueError(f"periodic must be 'auto' or (bool, bool), got {periodic!r}")
        periodic = seam_periodic(ref)
    periodic = (bool(periodic[0]), bool(periodic[1]))
    _c, h, w = ref.shape
    f0 = max(1, int(min(h, w) // 128))
    g, best, zero = global_shift(_downsample(ref, f0), _downsample(mov, f0),
                                 periodic=periodic, min_overlap=0.5, return_score=True)
    if not (best >= 0.12 and best - zero >= 0.06):  # no clear match: start from no shift
        g = np.zeros(2)
    g = g * f0
    if levels is None:
        levels = 0
        while min(h, w) // 2 ** (levels + 1) >= 2 * patch:
            levels += 1

    def pyramid(g: np.ndarray) -> PatchShifts:
        field, fcenters = None, None
        for lev in range(levels, -1, -1):  # coarse to fine: a handful of levels
            f = 2 ** lev
            a = ref if f == 1 else _downsample(ref, f)
            b = mov if f == 1 else _downsample(mov, f)
            st = (patch // 2 if step is None else step) if f == 1 else patch // 2
            # the patch grid of this level, to read the coarser field at its centres
            rr, cc = np.meshgrid(_patch_starts(a.shape[1], patch, st),
                                 _patch_starts(a.shape[2], patch, st), indexing="ij")
            centers = (np.column_stack([rr.ravel(), cc.ravel()]) + (patch - 1) / 2.0
                       + 0.5) * f - 0.5
            if field is None:
                prior = np.tile(g, (len(centers), 1))
            else:
                prior = _interp_field(field, (0, 0), fcenters, centers, g)
            ps = patch_shifts(a, b, patch=patch, step=st, prior=prior / f, periodic=periodic,
                              **kwargs)
            if f == 1:
                return ps
            sm = ps.smoothed() * f
            # where this level measured nothing, keep what the coarser level knew
            keep = ~np.isfinite(sm).all(axis=1)
            sm[keep] = prior[keep]
            field, fcenters = sm, centers
        raise AssertionError("unreachable")  # pragma: no cover

    def support(ps: PatchShifts) -> float:
        return float(np.nansum(np.where(ps.used, ps.peak, 0.0)))

    # the global shift can pick a wrong peak (a pattern that repeats, or a map whose image
    # changed): the pyramid from no shift is run too, and the one whose patches match
    # better (the sum of their correlation peaks) is kept
    best = pyramid(g)
    if np.any(g != 0):
        other = pyramid(np.zeros(2))
        if support(other) > support(best):
            best = other
    return best


def _covered(shifts: PatchShifts, shape: tuple[int, int], which: np.ndarray | None = None
             ) -> np.ndarray:
    """(h, w) bool: the pixels inside a used patch (or inside the patches ``which``)."""
    h, w = shape
    p = shifts.patch
    sel = shifts.used if which is None else which
    o = np.round(shifts.centers[sel] - (p - 1) / 2.0).astype(np.int64)
    r0, c0 = np.clip(o[:, 0], 0, h), np.clip(o[:, 1], 0, w)
    r1, c1 = np.clip(o[:, 0] + p, 0, h), np.clip(o[:, 1] + p, 0, w)
    # each patch adds +1 inside its square: corners of a 2-D difference array, then sums
    d = np.zeros((h + 1, w + 1), dtype=np.int64)
    np.add.at(d, (r0, c0), 1)
    np.add.at(d, (r0, c1), -1)
    np.add.at(d, (r1, c0), -1)
    np.add.at(d, (r1, c1), 1)
    return np.cumsum(np.cumsum(d, axis=0), axis=1)[:h, :w] > 0


def measured_share(shifts: PatchShifts, image: np.ndarray) -> float:
    """Share (0-1) of the map (the finite pixels of ``image``, one layer) that lies in a used
    patch: how much of the map the drift speaks for."""
    arr = _as_cyx(image, "image")
    fin = np.isfinite(arr).all(axis=0)
    covered = _covered(shifts, fin.shape)
    total = int(fin.sum())
    return float((covered & fin).sum() / total) if total else 0.0


MIN_SHARE = 0.5  # of the map matched by the coarse-to-fine patches (32 px, 90 % finite)


def drift_verdict(share: float | None, used: int, min_share: float = MIN_SHARE
                  ) -> tuple[bool | None, str | None]:
    """Whether a drift measured on ``share`` (0-1) of the map stands for the map.

    A map that follows the tissue shows the keyframe's pattern nearly everywhere, shifted:
    its patches match. Where most of the map matches nowhere (a map that lies off the tissue,
    a frame whose image changed), the patches that do match are a few places, or chance
    matches, and their shifts are not the map's drift. :func:`image_drift` asks this of the
    share matched by the patches of :func:`coarse_to_fine_shifts` (32 px, 90 % finite), before
    the refinement, whose smaller patches near edges and later rounds also match where the map
    does not follow. Measured on the truth movies (benchmarks/bench_truth.py): every map on
    the tissue (shrinkwrap with and without pattern alignment, a rigid roll under the fixed
    map; drifts of 0-40 px) matched at least 57 % of the map; the fixed map on a turn and on a
    bend (the keyframe's surface up to 7-19 voxels off the tissue) at most 48 % from the frame
    where its figures read 20-80 % off the truth (at a bend's frame 2, 60 %, with a median
    30 % off, passes).

    Parameters
    ----------
    share : float or None
        :func:`measured_share` (None: not known, no verdict).
    used : int
        Patches used.
    min_share : float
        Smallest share that stands for the map.

    Returns
    -------
    reliable : bool or None
    reason : str or None
        Why not reliable.

    Examples
    --------
    >>> drift_verdict(0.2, 12)
    (False, 'only 20% of the map matched the other image (< 50%): not a drift of the map')
    >>> drift_verdict(0.9, 200)
    (True, None)
    """
    if share is None:
        return None, None
    if used == 0:
        return False, "no patch of the map matched the other image: drift not measured"
    if share < min_share:
        return False, (f"only {share:.0%} of the map matched the other image "
                       f"(< {min_share:.0%}): not a drift of the map")
    return True, None


def summarize_shifts(shifts: PatchShifts, *, smooth: bool = True,
                     share: float | None = None, image: np.ndarray | None = None,
                     min_share: float = MIN_SHARE) -> DriftStats:
    """:class:`DriftStats` of a :class:`PatchShifts`.

    Without ``image``: median, p95 and max of the shift lengths of the used patches, of the
    3 x 3 median field (:meth:`PatchShifts.smoothed`) when ``smooth`` (default), else of the
    patches' own shifts. With ``image`` (the reference, (rows, cols) or (channels, rows, cols),
    NaN outside the map): median, p95 and 99th percentile (``max``, a robust max) of the
    field read at every measured pixel of the map (inside a used patch;
    :meth:`PatchShifts.field_at`), so that each part of the map counts by its area, whatever
    the patch grid; ``share`` then defaults to :func:`measured_share` and the verdict
    (:func:`drift_verdict`) is given.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import ndimage
    >>> rng = np.random.default_rng(0)
    >>> a = ndimage.gaussian_filter(rng.standard_normal((96, 96)), 2.0, mode="wrap")
    >>> ps = patch_shifts(a, np.roll(a, 3, axis=1), periodic=(False, True))
    >>> st = summarize_shifts(ps, image=a)
    >>> round(st.median, 1), st.reliable
    (3.0, True)
    """
    cnt = shifts.counts()
    used = shifts.used
    raw = np.linalg.norm(shifts.shifts[used], axis=1)
    sm = shifts.smoothed() if smooth else shifts.shifts
    lengths = np.linalg.norm(sm[used], axis=1)
    lengths = lengths[np.isfinite(lengths)]  # isolated patches have no smoothed value
    over = "patches"
    if lengths.size:
        med, p95, mx = (float(np.median(lengths)), float(np.percentile(lengths, 95)),
                        float(lengths.max()))
        patch_max = mx
        raw_med, raw_max = float(np.median(raw)), float(raw.max())
        ms = shifts.shifts[used].mean(axis=0)
        mean = (float(ms[0]), float(ms[1]))
    else:
        med = p95 = mx = raw_med = raw_max = patch_max = None
        mean = None
    if image is not None:
        arr = _as_cyx(image, "image")
        fin = np.isfinite(arr).all(axis=0)
        if share is None:
            share = measured_share(shifts, arr)
        if lengths.size:
            has = used & np.isfinite(sm).all(axis=1)
            px = np.argwhere(_covered(shifts, fin.shape, has) & fin).astype(np.float64)
            if len(px):
                over = "pixels"
                lp = np.linalg.norm(shifts.field_at(px, smooth=smooth), axis=1)
                med, p95, mx = (float(x) for x in np.percentile(lp, [50, 95, 99]))
    reliable, why = drift_verdict(share, cnt["used"] if lengths.size else 0, min_share)
    return DriftStats(median=med, p95=p95, max=mx, raw_median=raw_med, raw_max=raw_max,
                      mean_shift=mean, patches=cnt["patches"], used=cnt["used"],
                      incomplete=cnt["incomplete"], textureless=cnt["textureless"],
                      unmatched=cnt["unmatched"], patch=shifts.patch, smoothed=bool(smooth),
                      measured_share=share, reliable=reliable, unreliable_reason=why,
                      over=over, patch_max=patch_max)


def refine_shifts(reference: np.ndarray, moving: np.ndarray, coarse: PatchShifts, *,
                  patch: int | None = None, step: int | None = None,
                  reach: float | None = None, min_finite: float = 0.5,
                  periodic: tuple[bool, bool] = (False, False), rounds: int = 3,
                  **kwargs) -> PatchShifts:
    """Local shifts on a finer grid of smaller patches, each starting from a known field.

    Every patch is cut at the displacement that ``coarse`` (e.g.
    :func:`coarse_to_fine_shifts`) gives at its centre (:meth:`PatchShifts.field_at`) and
    corrected by at most ``reach`` px: a drift that varies within one coarse patch (the
    shear of a bend, a slide that differs across a cut of the map) is followed at the finer
    resolution, while the small patch cannot jump to a far, wrong match. Patches need only
    ``min_finite`` of finite pixels, so that the map's edges and cuts are measured too.

    Parameters
    ----------
    reference, moving : (rows, cols) or (channels, rows, cols) array
        NaN outside the map.
    coarse : PatchShifts
        The known field (from the same images).
    patch : int, optional
        Patch side (default three quarters of ``coarse.patch``, even, >= 8).
    step : int, optional
        Default a quarter of ``coarse.patch``.
    reach : float, optional
        Largest correction (px, along either axis; default a quarter of ``patch``).
    min_finite : float
        Share of finite pixels a patch needs (default 0.5).
    periodic : (bool, bool)
    rounds : int
        Measurements: after the first, the patches left out are measured again from the field
        of their measured neighbours (at most ``rounds - 1`` times, while some are gained).
    **kwargs
        Passed to :func:`patch_shifts`.

    Returns
    -------
    PatchShifts

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import ndimage
    >>> rng = np.random.default_rng(0)
    >>> a = ndimage.gaussian_filter(rng.standard_normal((128, 128)), 2.0, mode="wrap")
    >>> b = np.roll(a, 20, axis=1)
    >>> fine = refine_shifts(a, b, coarse_to_fine_shifts(a, b, periodic=(False, True)),
    ...                      periodic=(False, True))
    >>> fine.patch, np.round(np.median(fine.shifts[fine.used], axis=0), 1)
    (24, array([ 0., 20.]))
    """
    ref = _as_cyx(reference, "reference")
    p = max(8, int(coarse.patch) * 3 // 8 * 2) if patch is None else int(patch)
    st = max(1, int(coarse.patch) // 4) if step is None else int(step)
    reach = max(2.0, p / 4.0) if reach is None else float(reach)
    _c, h, w = ref.shape
    rr, cc = np.meshgrid(_patch_starts(h, p, st), _patch_starts(w, p, st), indexing="ij")
    centers = np.column_stack([rr.ravel(), cc.ravel()]) + (p - 1) / 2.0
    prior = coarse.field_at(centers) if len(centers) else np.zeros((0, 2))
    out = patch_shifts(reference, moving, patch=p, step=st, prior=prior, periodic=periodic,
                       reach=reach, min_finite=min_finite, **kwargs)
    for _ in range(int(rounds) - 1):
        # patches that did not match start again from the field of their measured
        # neighbours, a fine step away instead of a coarse patch: where the drift changes
        # fast (a shear at the map's edge), the coarse field read there was off by more than
        # the reach
        todo = out.status != "used"
        if not todo.any() or not out.used.any():
            break
        again = patch_shifts(reference, moving, patch=p, step=st, prior=out.field_at(centers),
                             periodic=periodic, reach=reach, min_finite=min_finite,
                             select=todo, **kwargs)
        new = todo & again.used
        if not new.any():
            break
        out = PatchShifts(out.centers, np.where(new[:, None], again.shifts, out.shifts),
                          np.where(new, again.peak, out.peak),
                          np.where(new, again.status, out.status), p, out.grid_shape)
    return out


def image_drift(reference: np.ndarray, moving: np.ndarray, *, smooth: bool = True,
                coarse: bool = True, refine: bool = True, min_share: float | None = None,
                **kwargs) -> DriftStats:
    """Drift of ``moving`` against ``reference`` (px).

    1. :func:`coarse_to_fine_shifts` (shifts up to half the map, on patches of ``patch``
       px); with ``coarse=False``, :func:`patch_shifts` alone, which sees shifts up to about
       a quarter of the patch.
    2. With ``refine`` (default), :func:`refine_shifts`: patches of three quarters the size
       on a grid of a quarter-patch step, each corrected from that field by at most a
       quarter of its side, with the map's edges measured (half the patch finite suffices).
       On the truth movies (bench_truth), the robust max read 20-50 % low without it where
       the drift varies within one patch (the caps and the seam of a cylindrical map).
    3. :func:`summarize_shifts` over the measured pixels of the map (median, p95, and the
       99th percentile as the robust max), with the share of the map measured and the
       verdict (:func:`drift_verdict` of the share the coarse-to-fine patches matched,
       ``matched_share``: ``reliable`` False below ``min_share``, default :data:`MIN_SHARE`).

    Other keyword arguments go to :func:`coarse_to_fine_shifts` / :func:`patch_shifts`
    (``periodic`` may be 'auto' in both).

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import ndimage
    >>> rng = np.random.default_rng(0)
    >>> a = ndimage.gaussian_filter(rng.standard_normal((128, 128)), 2.0, mode="wrap")
    >>> d = image_drift(a, np.roll(a, 30, axis=1), periodic=(False, True))
    >>> round(d.median, 1), round(d.max, 1), d.reliable
    (30.0, 30.0, True)
    """
    periodic = kwargs.pop("periodic", "auto")
    if isinstance(periodic, str):
        if periodic != "auto":
            raise ValueError(f"periodic must be 'auto' or (bool, bool), got {periodic!r}")
        periodic = seam_periodic(reference)
    if coarse:
        ps = coarse_to_fine_shifts(reference, moving, periodic=periodic, **kwargs)
    else:
        ps = patch_shifts(reference, moving, periodic=periodic, **kwargs)
    matched = measured_share(ps, _as_cyx(reference, "reference"))
    fine_patch, final = None, ps
    if refine:
        fine_kw = {k: v for k, v in kwargs.items() if k not in ("patch", "step", "levels")}
        fine = refine_shifts(reference, moving, ps, periodic=periodic, **fine_kw)
        if fine.used.any():  # else the coarse level's counts say why nothing was measured
            final, fine_patch = fine, fine.patch
    st = summarize_shifts(final, smooth=smooth, image=reference)
    reliable, why = drift_verdict(matched, int(ps.used.sum()) if st.median is not None else 0,
                                  MIN_SHARE if min_share is None else min_share)
    return dataclasses.replace(st, refined_patch=fine_patch, matched_share=matched,
                               reliable=reliable, unreliable_reason=why)


def movie_drift(times: Sequence[int], keyframes: Mapping[int, int],
                image: Callable[[int], np.ndarray], **kwargs) -> dict[int, dict]:
    """Per frame, the drift of its projection against the previous frame and against its
    keyframe.

    Parameters
    ----------
    times : sequence of int
        The frames in movie order.
    keyframes : mapping
        Frame -> the keyframe it was reached from.
    image : callable
        Frame -> its projection (rows, cols) or (channels, rows, cols) (one layer). Called
        once per frame, in ``times`` order; keyframe images are kept while needed.
    **kwargs
        Passed to :func:`image_drift` (``smooth``) and :func:`patch_shifts`.

    Returns
    -------
    dict
        Frame -> ``{"previous": DriftStats.as_dict() | None, "previous_t": int | None,
        "keyframe": DriftStats.as_dict() | None, "keyframe_t": int}``; ``None`` for the first
        frame's previous and for a keyframe against itself.
    """
    times = list(times)
    keys = {int(keyframes[t]) for t in times}
    needed_until = {k: max((i for i, t in enumerate(times) if keyframes[t] == k), default=-1)
                    for k in keys}
    kept: dict[int, np.ndarray] = {}
    out: dict[int, dict] = {}
    prev_t, prev_img = None, None
    for i, t in enumerate(times):  # a loop over frames
        img = image(t)
        k = int(keyframes[t])
        entry: dict = {"previous_t": prev_t, "keyframe_t": k, "previous": None,
                       "keyframe": None}
        if prev_img is not None:
            entry["previous"] = image_drift(prev_img, img, **kwargs).as_dict()
        if t in keys:
            kept[t] = img
        if k != t:
            if k not in kept:  # a keyframe after its frames (direction backward/both)
                kept[k] = image(k)
            entry["keyframe"] = image_drift(kept[k], img, **kwargs).as_dict()
        out[t] = entry
        for kk in [kk for kk in kept if needed_until[kk] <= i and kk != t]:
            del kept[kk]
        prev_t, prev_img = t, img
    return out
