"""Follow the tissue through the volume: a dense 3D registration carries the wrap.

A wrap that only fits the frame's surface can slide along it: a bend shears the tissue along
the surface, a nearly round body rolls, and geometry alone sees neither. The volume sees both.
:func:`track_in_volume` registers this frame's volume onto the reference frame's (the
keyframe's), a displacement field ``D`` on the reference's grid such that

    V_t(x + D(x)) ≈ V_ref(x)   (x in µm, the reference frame's coordinates),

so that the material at ``x`` in the reference frame is at ``x + D(x)`` in frame ``t``. A
keyframe vertex ``X`` is then carried to ``X + D(X)`` and put on the frame's surface.

How ``D`` is found:

1. **Warm start from time.** ``D`` starts as the displacement the frame's wrap already gives
   (its vertices minus the reference's), spread to the grid: its best affine motion
   everywhere plus the vertices' residual from it, spread by normalized Gaussian convolution,
   so that the layers beside the surface move with it and the inside moves smoothly. A chained wrap starts from the previous frame's result, so what is left to
   find is one frame's motion, not the whole movie's.
2. **A global turn first** (``search``): the flow's capture range is a few voxels, about a
   frame's motion, and a slide that arrives in one frame (a roll of a nearly round body by
   30°, a large turn) is more. :func:`tissuecarto.image.capture.rotation_search` turns the
   wrap (and the reference rigidly fitted onto it) about its centroid, puts it on the
   frame's surface and scores the image sampled on it against the reference's surface
   pattern; the best turn becomes the flow's start when it at least halves that mismatch
   (:data:`ADOPT`), so a right warm start is left alone.
3. **Residual flow against the reference.** The frame's volume is pulled back through ``D``
   and the residual motion between it and the reference's volume is found by iterative
   Lucas–Kanade optical flow in 3D (:func:`skimage.registration.optical_flow_ilk`, coarse to
   fine, Gaussian windows), then composed into ``D``: ``D <- r + D(x + r)``. Each frame is
   registered against the reference itself, not the previous frame, so errors do not add up
   along the movie.
4. **On the surface.** A vertex moved more than three times the median move (at least two
   grid voxels) is held back to that bound; carried vertices are projected onto the frame's
   surface; the
   registration is kept only if it lowers the image mismatch in a band around the surface
   (else the wrap is returned as it was, with the reason).

Both volumes are resampled onto one isotropic working grid over the reference mesh's box
(voxel size at least the coarser volume's, coarser when the box would exceed ``max_voxels``),
each channel normalized to its 1–99.5 % quantiles and the channels averaged.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy import ndimage

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh
from ..io.volumes import Volume, normalize_quantiles

__all__ = ["track_in_volume"]

#: A vertex moved more than this many times the median move (and two grid voxels) is held back.
HOLD = 3.0

#: The global turn (:func:`tissuecarto.image.capture.rotation_search`) is adopted as the flow's
#: start only when its surface-pattern mismatch is below this share of the warm start's.
ADOPT = 0.5

#: Vertices scored in the global turn's search at most (every k-th vertex).
SEARCH_VERTICES = 2000

#: Working-grid voxels at most (about 12 bytes of fields and images each, times a few copies).
MAX_VOXELS = 2_500_000


def _working_grid(reference: Mesh, mesh: Mesh, volumes, margin_vox: float, max_voxels: int):
    """(origin (3,) µm, spacing µm, shape (3,) int) of the isotropic grid over both meshes'
    box plus a margin.

    The spacing is the volumes' coarsest voxel side (the flow's window and smoothing are in
    grid voxels). A finer grid was measured: on the organoid stack (6.7 µm planes, 3.4 µm
    pixels) the finest spacing halves the error of a 6° turn (1.03 / 3.60 against 1.93 / 6.56
    µm median / p95), but on the synthetic movies (2 x 1 x 1 µm voxels, spots) it costs the
    Moebius frames' p95 (0.72 -> 1.24 µm), and so does the geometric mean."""
    pts = np.concatenate([np.asarray(reference.vertices, float), np.asarray(mesh.vertices,
                                                                           float)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    h = max(float(np.max(np.asarray(v.voxel_size, float))) for v in volumes)
    for _ in range(8):  # a coarser spacing until the grid fits
        pad = margin_vox * h
        shape = np.ceil((hi - lo + 2 * pad) / h).astype(int) + 1
        if int(np.prod(shape)) <= max_voxels:
            break
        h *= (np.prod(shape) / max_voxels) ** (1.0 / 3.0) * 1.01
    pad = margin_vox * h
    shape = np.ceil((hi - lo + 2 * pad) / h).astype(int) + 1
    return lo - pad, h, shape


def _resampled(volume, origin: np.ndarray, h: float, shape: np.ndarray,
               channels=None) -> np.ndarray:
    """``volume`` on the working grid (float32 (z, y, x)): its channels (all, or
    ``channels``) normalized to [0, 1] by their 1 and 99.5 % quantiles and averaged, smoothed
    against aliasing where the grid is coarser than the volume, trilinear."""
    vs = np.asarray(volume.voxel_size, dtype=np.float64)
    org = np.asarray(volume.origin, dtype=np.float64)
    n = np.asarray(volume.shape)
    # the volume's voxels under the grid's box (one voxel more each side)
    lo_v = np.clip(np.floor((origin - org) / vs).astype(int) - 2, 0, n)
    hi_v = np.clip(np.ceil((origin + (shape - 1) * h - org) / vs).astype(int) + 3, 0, n)
    chans = range(int(volume.data.shape[0])) if channels is None or not len(channels) \
        else channels
    sl = tuple(slice(int(a), int(b)) for a, b in zip(lo_v, hi_v))
    out = np.zeros(tuple(int(s) for s in shape), dtype=np.float32)
    if np.any(hi_v - lo_v < 2):  # the box misses the volume
        return out
    coords = [(origin[d] + h * np.arange(shape[d]) - org[d]) / vs[d] - lo_v[d]
              for d in range(3)]
    sigma = np.maximum(0.0, 0.5 * (h / vs) ** 2 - 0.25) ** 0.5  # antialiasing (voxels)
    box = np.stack([np.asarray(volume.data[(int(c),) + sl]) for c in chans])
    normed = normalize_quantiles(Volume(box, tuple(vs)), (0.01, 0.995))[0].data
    for crop in normed:
        if np.any(sigma > 0.3):
            crop = ndimage.gaussian_filter(crop, sigma, mode="nearest")
        # separable trilinear resampling onto the grid (one axis at a time)
        for d in range(3):
            crop = _interp_axis(crop, coords[d], d)
        out += crop
    return out / len(normed)


def _interp_axis(a: np.ndarray, x: np.ndarray, axis: int) -> np.ndarray:
    """Linear interpolation of ``a`` along ``axis`` at fractional indices ``x`` (clamped)."""
    n = a.shape[axis]
    x = np.clip(x, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(x).astype(int), max(n - 2, 0))
    w = (x - i0).astype(np.float32)
    i1 = np.minimum(i0 + 1, n - 1)
    shape = [1] * a.ndim
    shape[axis] = len(x)
    w = w.reshape(shape)
    return np.take(a, i0, axis=axis) * (1 - w) + np.take(a, i1, axis=axis) * w


def _extend(points_vox: np.ndarray, values: np.ndarray, shape: np.ndarray,
            sigma: float = 1.5, fill_sigma: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Point displacements spread to the whole grid as the tissue carries them.

    The field is the points' best affine motion (least squares) everywhere, plus their
    residual from it spread by normalized Gaussian convolution: the points' own residual
    within ``sigma`` voxels, a wider local average (``fill_sigma`` voxels) beyond. So the
    layers beside a surface move with it, and the inside of the tissue moves smoothly with
    the motion as a whole: a turn or a roll is not torn apart, a bend is followed locally.

    Returns ``(field (3, z, y, x), weight (z, y, x))``: the field (grid voxels) and the
    points' density at ``sigma`` (high near the points)."""
    shp = tuple(int(s) for s in shape)
    ph = np.column_stack([points_vox, np.ones(len(points_vox))])
    affine = np.linalg.lstsq(ph, values, rcond=None)[0]  # (4, 3)
    resid = values - ph @ affine
    idx = np.clip(np.rint(points_vox).astype(int), 0, np.asarray(shp) - 1)
    flat = np.ravel_multi_index(idx.T, shp)
    count = np.bincount(flat, minlength=int(np.prod(shp))).reshape(shp).astype(np.float32)
    w_near = ndimage.gaussian_filter(count, sigma, mode="constant")
    w_far = ndimage.gaussian_filter(count, fill_sigma, mode="constant")
    eps = 1e-3 * float(w_near.max())
    grid = np.indices(shp, dtype=np.float32)
    out = np.empty((3,) + shp, dtype=np.float32)
    for m in range(3):
        s = np.bincount(flat, weights=resid[:, m], minlength=count.size).reshape(shp)
        s = s.astype(np.float32)
        near = ndimage.gaussian_filter(s, sigma, mode="constant")
        far = ndimage.gaussian_filter(s, fill_sigma, mode="constant")
        out[m] = (near + eps * far / np.maximum(w_far, 1e-30)) / (w_near + eps)
        out[m] += affine[3, m] + np.tensordot(affine[:3, m].astype(np.float32), grid,
                                              axes=(0, 0))
    return out, w_near


def _sample_field(field: np.ndarray, vox: np.ndarray) -> np.ndarray:
    """Trilinear samples (n, k) of a (k, z, y, x) field at (n, 3) grid coordinates."""
    return np.stack([ndimage.map_coordinates(f, vox.T, order=1, mode="nearest")
                     for f in field], axis=1)


def _band_mismatch(ref: np.ndarray, moved: np.ndarray, band: np.ndarray) -> float:
    """1 - the normalized cross-correlation of two grids inside ``band``."""
    a, b = ref[band].astype(np.float64), moved[band].astype(np.float64)
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return 1.0 if den <= 0 else 1.0 - float(a @ b) / den


def track_in_volume(mesh: Mesh, volume, reference: Mesh, reference_volume,
                    target: Mesh | None = None, *, passes: int = 2, window: float = 4.0,
                    max_voxels: int = MAX_VOXELS, channels=None,
                    locator: SurfaceLocator | None = None, search: bool = True
                    ) -> tuple[Mesh, dict]:
    """Carry ``reference``'s vertices into this frame by a 3D registration of the volumes,
    starting from ``mesh``; see the module's docstring.

    Parameters
    ----------
    mesh : Mesh
        This frame's wrap (the start), with ``reference``'s connectivity, on or near
        ``target``.
    volume : Volume
        This frame's image (:class:`tissuecarto.io.volumes.Volume`, µm).
    reference : Mesh
        The wrap of the reference frame (the keyframe): its vertices are material points in
        ``reference_volume``'s coordinates.
    reference_volume : Volume
        The reference frame's image (same channels).
    target : Mesh, optional
        This frame's surface: carried vertices are projected onto it.
    passes : int
        Residual-flow rounds (each a pull-back, an optical flow and a composition).
    window : float
        Working voxels: the radius of the optical flow's Gaussian window (larger is smoother
        and less noisy, smaller follows sharper changes of the motion).
    max_voxels : int
        The working grid's size at most (a coarser spacing beyond).
    channels : sequence of int, optional
        The channels used (default all, averaged after normalization).
    locator : SurfaceLocator, optional
        Of ``target``, if already built.
    search : bool
        Look for a global turn before the flow (step 2 of the module's docstring).

    Returns
    -------
    mesh : Mesh
        The carried wrap (same connectivity and UV map), on ``target``; ``mesh`` itself when
        the registration did not lower the mismatch.
    report : dict
        ``spacing_um`` (the working grid's), ``grid`` (its shape), ``passes``,
        ``mismatch_start`` / ``mismatch_end`` (1 - NCC in the band around the surface),
        ``moved_median`` / ``moved_max`` (µm, from the start), ``held`` (vertices the flow
        took more than three times the median move, at least two grid voxels, held back to
        that bound), ``kept`` (True: the carried
        wrap; False: the start, with ``reason``), ``seconds``; with ``search``, ``search``:
        the global turn's ``rotvec_deg``, ``base`` (0: the start turned, 1: the reference
        fitted onto it), ``mismatch_start`` / ``mismatch`` (its surface-pattern mismatch
        before and after), ``evaluations``, ``seconds``, ``adopted``.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy import ndimage
    >>> from tissuecarto.io.volumes import Volume
    >>> from tissuecarto.synthetic import icosphere
    >>> rng = np.random.default_rng(0)
    >>> z, y, x = np.mgrid[:48, :48, :48].astype(float)
    >>> blob = ((z - 24) ** 2 + (y - 24) ** 2 + (x - 24) ** 2 < 14 ** 2).astype(np.float32)
    >>> data = ndimage.gaussian_filter(blob + 0.5 * rng.random((48, 48, 48)), 1.0)
    >>> ref_vol = Volume(data.astype(np.float32), (1.0, 1.0, 1.0))
    >>> vol = Volume(np.roll(data, 2, axis=2).astype(np.float32), (1.0, 1.0, 1.0))
    >>> ref = icosphere(14.0, 3)
    >>> ref = ref.with_vertices(ref.vertices + 24.0)
    >>> moved, rep = track_in_volume(ref, vol, ref, ref_vol)
    >>> bool(rep["kept"]), round(float(np.median(moved.vertices[:, 2] - ref.vertices[:, 2])))
    (True, 2)
    """
    t0 = time.perf_counter()
    x_ref = np.asarray(reference.vertices, dtype=np.float64)
    x_start = np.asarray(mesh.vertices, dtype=np.float64)
    if x_ref.shape != x_start.shape:
        raise ValueError("track_in_volume: mesh and reference need the same vertices")
    origin, h, shape = _working_grid(reference, mesh, (volume, reference_volume), 6.0,
                                     int(max_voxels))
    ref_img = _resampled(reference_volume, origin, h, shape, channels)
    vox_ref = (x_ref - origin) / h  # the reference vertices in grid coordinates
    field, weight = _extend(vox_ref, (x_start - x_ref) / h, shape)
    # the layer around the surface (a few voxels), where the mismatch is measured
    band = weight > 0.05 * float(np.median(weight[weight > 0]))
    loc = None
    if target is not None:
        loc = locator or SurfaceLocator(target.vertices, target.faces)

    def frame_image(x: np.ndarray):
        # the frame's volume, on a grid that holds the box displaced by the wrap ``x`` (and
        # the target's box, where a turned wrap may go)
        shift = x - x_ref
        lo_m = np.minimum(origin, origin + shift.min(axis=0) - 2 * h)
        hi_m = np.maximum(origin + (shape - 1) * h,
                          origin + (shape - 1) * h + shift.max(axis=0) + 2 * h)
        if target is not None:
            lo_m = np.minimum(lo_m, np.asarray(target.vertices).min(axis=0) - 2 * h)
            hi_m = np.maximum(hi_m, np.asarray(target.vertices).max(axis=0) + 2 * h)
        shape_m = np.ceil((hi_m - lo_m) / h).astype(int) + 1
        return lo_m, _resampled(volume, lo_m, h, shape_m, channels)

    lo_m, cur_img = frame_image(x_start)
    grid = np.indices(tuple(int(s) for s in shape), dtype=np.float32)
    off = ((origin - lo_m) / h).astype(np.float32)[:, None, None, None]

    def pulled_back(D: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(cur_img, grid + D + off, order=1, mode="nearest")

    from skimage.registration import optical_flow_ilk

    start_mis = _band_mismatch(ref_img, pulled_back(field), band)
    D = field
    x_begin = x_start  # where the flow starts (the turned wrap when the search found one)
    report: dict = {}
    if search:
        # a global step first: the rigid turn of the wrap that best matches the reference's
        # surface pattern (a slide of more than the flow's capture range, e.g. a roll that
        # arrived in one frame), adopted only when it clearly lowers the mismatch
        from ..surface.registration import procrustes
        from .capture import rotation_search, surface_mismatch

        # scored on at most SEARCH_VERTICES vertices, spread over the wrap
        index = np.arange(0, len(x_ref), max(1, -(-len(x_ref) // SEARCH_VERTICES)))
        score = surface_mismatch(reference, ref_img, origin, cur_img, lo_m, h, index)
        # two bases: the start itself (its own shape) and the reference rigidly fitted onto
        # it (the reference's shape, where the start was put on the surface from a wrong pose)
        T = procrustes(x_ref, x_start, scale=False)
        rot = T[:3, :3]
        fitted = x_ref @ rot.T + T[:3, 3]
        n_ref = reference.vertex_normals
        same = np.array_equal(np.asarray(mesh.faces), np.asarray(reference.faces))
        bases = [x_start, fitted]
        normals = [mesh.vertex_normals if same else n_ref @ rot.T, n_ref @ rot.T]
        found = rotation_search(bases, score, target, normals=normals, index=index,
                                locator=loc)
        adopted = found["mismatch"] < ADOPT * found["mismatch_start"]
        report["search"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                            for k, v in found.items() if k != "vertices"}
        report["search"]["adopted"] = bool(adopted)
        if adopted:
            x_begin = found["vertices"]
            D = _extend(vox_ref, (x_begin - x_ref) / h, shape)[0]
            lo_new, img_new = frame_image(x_begin)
            if not np.array_equal(lo_new, lo_m) or img_new.shape != cur_img.shape:
                lo_m, cur_img = lo_new, img_new
                off = ((origin - lo_m) / h).astype(np.float32)[:, None, None, None]
                start_mis = _band_mismatch(ref_img, pulled_back(field), band)
    for _ in range(max(int(passes), 1)):
        r = optical_flow_ilk(ref_img, pulled_back(D), radius=max(round(window), 1),
                             num_warp=10, gaussian=True, prefilter=False).astype(np.float32)
        D = r + np.stack([ndimage.map_coordinates(D[k], grid + r, order=1, mode="nearest")
                          for k in range(3)])
    end_mis = _band_mismatch(ref_img, pulled_back(D), band)
    x = x_ref + _sample_field(D, vox_ref) * h
    # a vertex the flow took much further than the others (a place without texture, an
    # image edge) is held back to that bound
    step = x - x_begin
    length = np.linalg.norm(step, axis=1)
    bound = max(2.0 * h, HOLD * float(np.median(length)))
    over = length > bound
    x[over] = x_begin[over] + step[over] * (bound / length[over])[:, None]
    if loc is not None:
        x = loc.query(x)[2]
    moved = np.linalg.norm(x - x_start, axis=1)
    report.update({"spacing_um": float(h), "grid": [int(s) for s in shape],
                   "passes": int(passes), "mismatch_start": float(start_mis),
                   "mismatch_end": float(end_mis), "moved_median": float(np.median(moved)),
                   "moved_max": float(moved.max()), "held": int(np.count_nonzero(over))})
    kept = end_mis < start_mis
    report["kept"] = bool(kept)
    if not kept:
        report["reason"] = (f"the registration did not lower the image mismatch "
                            f"({start_mis:.4f} -> {end_mis:.4f})")
    report["seconds"] = time.perf_counter() - t0
    return (mesh.replace(vertices=x) if kept else mesh), report
