"""Segmentation and meshing for movies: shared normalization, seeded active contours, meshes.

The path from a movie of volumes to one closed surface mesh per frame:

1. :func:`movie_limits` / :func:`normalize_movie` rescale intensities with quantiles *shared by
   all frames* (pooled from a random subsample of every frame), so that a threshold means the
   same in every frame. The per-volume rescaling is :func:`tissuecarto.io.volumes.
   normalize_quantiles`.
2. :func:`segment_frame` runs scikit-image's morphological Chan-Vese
   (:func:`skimage.segmentation.morphological_chan_vese`) or morphological geodesic active
   contour (:func:`skimage.segmentation.morphological_geodesic_active_contour`), started from
   a threshold, an ellipsoid or a given mask (the previous frame's segmentation), and stops when
   the level set stops changing; it reports the iterations used. Large volumes are segmented
   on a block-averaged *working grid* (at most ``max_voxels`` voxels, near-isotropic) and the
   boundary is then placed at full resolution by the Chan-Vese region test in a thin band.
3. :func:`segment_movie` goes through a movie, seeding each frame with the previous frame's
   result, with a progress bar.
4. :func:`mesh_from_segmentation` turns a mask into a mesh in µm: largest component, holes
   filled, a lightly blurred indicator meshed by marching cubes with the voxel size as spacing,
   isotropic remeshing to a target edge length (pymeshlab, the ``remesh`` extra), Taubin
   smoothing, and a check that the result is a closed manifold of the expected genus.

Two kinds of target are supported. ``target="solid"``: the foreground is the object itself
(a filled stain, or an ilastik "inside" probability map); the mesh is its boundary.
``target="sheet"``: the foreground is a thin bright layer (a membrane or tissue sheet, as in
the stained surfaces of tissue cartography); the mask is closed to bridge small gaps, filled,
and the mesh is the *mid-surface* of the layer, half-way between its outer boundary and the
boundary of the enclosed cavity. A sheet whose signal has gaps wider than twice the closing
radius (dark stripes, or caps facing the long axis of an elongated point spread function that
come out much dimmer than the walls) does not enclose a cavity and raises
:class:`SegmentationError`; segment an "inside" probability map (ilastik) as a solid instead,
or raise ``sigma`` / ``closing`` / ``lambda2``.

Coordinates follow the package convention: a mesh coordinate column ``k`` pairs with volume
axis ``k`` of (z, y, x), and ``position = origin + index * voxel_size`` in µm.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage as ndi

from ..core.errors import ConfigError, TissuecartoError
from ..core.mesh import Mesh
from ..io.volumes import Volume, normalize_quantiles, read_volume, subsample

__all__ = [
    "Segmentation",
    "SegmentationError",
    "TopologyWarning",
    "border_contact",
    "closing_radii",
    "iter_segment_movie",
    "mask_pieces",
    "mesh_from_segmentation",
    "movie_frames",
    "movie_limits",
    "normalize_movie",
    "segment_frame",
    "segment_movie",
    "topology_problems",
    "working_factors",
]


Target = Literal["solid", "sheet"]
Method = Literal["chan_vese", "geodesic"]


class SegmentationError(TissuecartoError):
    """A segmentation or its mesh is unusable (empty, open, wrong genus...).

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import SegmentationError, mesh_from_segmentation
    >>> try:
    ...     mesh_from_segmentation(np.zeros((8, 8, 8), bool), voxel_size=(1.0, 1.0, 1.0))
    ... except SegmentationError as err:
    ...     print(err)
    mask: the segmentation is empty
    """


class TopologyWarning(UserWarning):
    """A mesh from a segmentation is not a closed manifold of the expected genus.

    Examples
    --------
    >>> import warnings
    >>> import numpy as np
    >>> from tissuecarto import TopologyWarning, mesh_from_segmentation
    >>> zyx = np.indices((32, 32, 32))
    >>> r = np.linalg.norm(zyx[1:] - 16.0, axis=0)
    >>> ring = (np.abs(r - 9) < 4) & (np.abs(zyx[0] - 16) < 4)
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     torus = mesh_from_segmentation(ring, voxel_size=(1.0, 1.0, 1.0), edge_length=2.0,
    ...                                    check="warn")
    >>> torus.genus(), [w.category.__name__ for w in caught]
    (1, ['TopologyWarning'])
    """


# --------------------------------------------------------------------------------------------
# Input and normalization over a movie
# --------------------------------------------------------------------------------------------

def _as_volume(item, voxel_size=None, axes: str | None = None, dataset: str | None = None,
               time: int | None = None) -> Volume:
    """A :class:`Volume` from a Volume, a (z, y, x) / (c, z, y, x) array, a file path, or a
    (path, time index) pair."""
    if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], (str, os.PathLike)):
        item, time = item
    if isinstance(item, Volume):
        return item if voxel_size is None else item.replace(voxel_size=voxel_size)
    if isinstance(item, (str, os.PathLike)):
        return read_volume(item, axes=axes, voxel_size=voxel_size, dataset=dataset, time=time)
    arr = np.asarray(item)
    if arr.ndim not in (3, 4):
        raise ConfigError(f"a volume must be (z, y, x) or (c, z, y, x), got shape {arr.shape}")
    if voxel_size is None:
        raise ConfigError("voxel_size (z, y, x in µm) is required when a volume is a plain array")
    return Volume(data=arr, voxel_size=voxel_size)


def movie_frames(paths: Sequence[str | os.PathLike], axes: str | None = None,
                 dataset: str | None = None, voxel_size=None) -> list:
    """The frames of a movie stored as files: one per file, or one per time point of a file
    with a ``T`` axis (e.g. an ilastik export of a whole movie).

    Parameters
    ----------
    paths : sequence of path
        Volume files in time order.
    axes, dataset, voxel_size
        As for :func:`~tissuecarto.io.volumes.read_volume`.

    Returns
    -------
    list of path or (path, int)
        Items for :func:`segment_movie`: a path, or (path, time index) for files with a time
        axis longer than one.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> import tifffile
    >>> from tissuecarto import movie_frames
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = Path(tmp) / "movie.tif"
    ...     tifffile.imwrite(path, np.zeros((3, 4, 8, 8), np.uint8), imagej=True,
    ...                      metadata={"axes": "TZYX"})
    ...     frames = movie_frames([path], voxel_size=1.0)
    >>> [(p.name, t) for p, t in frames]
    [('movie.tif', 0), ('movie.tif', 1), ('movie.tif', 2)]
    """
    out: list = []
    for p in paths:
        vol = read_volume(p, axes=axes, voxel_size=voxel_size, dataset=dataset, time=0)
        ax = vol.metadata.get("axes", "")
        n = int(vol.metadata["shape"][ax.index("T")]) if "T" in ax else 1
        if n > 1:
            out.extend((Path(p), t) for t in range(n))
        else:
            out.append(Path(p))
    return out


def _channel(volume: Volume, channel: int) -> np.ndarray:
    if not -volume.n_channels <= channel < volume.n_channels:
        raise ConfigError(f"{volume.name or 'volume'}: channel {channel} out of range "
                          f"(it has {volume.n_channels})")
    return np.asarray(volume.data[channel], dtype=np.float32)


def movie_limits(volumes: Iterable, quantiles: tuple[float, float] = (0.01, 0.99),
                 samples_per_frame: int = 200_000, voxel_size=None, axes: str | None = None,
                 dataset: str | None = None, seed: int = 0) -> np.ndarray:
    """Intensity limits shared by all frames of a movie, from pooled random voxel samples.

    Parameters
    ----------
    volumes : iterable of Volume, array or path
        The frames; files are read one at a time.
    quantiles : (2,) float
        Lower and upper quantile in [0, 1] of the pooled samples.
    samples_per_frame : int
        Voxels drawn (uniformly, with replacement) from each frame and channel.
    voxel_size, axes, dataset
        Passed to :func:`~tissuecarto.io.volumes.read_volume` for paths (voxel_size also for
        plain arrays).
    seed : int
        Seed of the voxel sampling.

    Returns
    -------
    (c, 2) float64
        (low, high) intensity per channel, to pass as ``limits`` to
        :func:`~tissuecarto.io.volumes.normalize_quantiles`.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import movie_limits
    >>> frames = [np.full((4, 4, 4), v, np.float32) for v in (10, 30)]
    >>> movie_limits(frames, quantiles=(0.0, 1.0), voxel_size=(1.0, 1.0, 1.0))
    array([[10., 30.]])
    """
    q = np.asarray(quantiles, dtype=np.float64)
    if q.shape != (2,) or not (0 <= q[0] < q[1] <= 1):
        raise ValueError(f"quantiles must be two increasing numbers in [0, 1], got {quantiles!r}")
    rng = np.random.default_rng(seed)
    pooled: list[np.ndarray] = []
    for item in volumes:
        vol = _as_volume(item, voxel_size, axes, dataset)
        flat = vol.data.reshape(vol.n_channels, -1)
        n = min(int(samples_per_frame), flat.shape[1])
        idx = rng.integers(0, flat.shape[1], size=n)
        pooled.append(np.asarray(flat[:, idx], dtype=np.float64))
        if len(pooled) > 1 and pooled[-1].shape[0] != pooled[0].shape[0]:
            raise ConfigError(f"{vol.name or 'frame'}: has {pooled[-1].shape[0]} channels, the "
                              f"first frame has {pooled[0].shape[0]}")
    if not pooled:
        raise ConfigError("movie_limits needs at least one frame")
    samples = np.concatenate(pooled, axis=1)
    ok = np.isfinite(samples)
    limits = np.empty((samples.shape[0], 2))
    for c in range(samples.shape[0]):  # channels, not voxels
        vals = samples[c][ok[c]]
        limits[c] = np.quantile(vals, q) if vals.size else (0.0, 1.0)
    return limits


def normalize_movie(volumes: Sequence, quantiles: tuple[float, float] = (0.01, 0.99),
                    shared: bool = True, samples_per_frame: int = 200_000, voxel_size=None,
                    axes: str | None = None, dataset: str | None = None, seed: int = 0,
                    ) -> list[Volume]:
    """Normalize every frame of a movie to [0, 1] with quantile limits.

    Parameters
    ----------
    volumes : sequence of Volume, array or path
    quantiles : (2,) float
        Quantiles mapped to 0 and 1.
    shared : bool
        True: one set of limits for the whole movie (:func:`movie_limits`), so an intensity
        means the same in every frame. False: each frame's own quantiles.
    samples_per_frame, voxel_size, axes, dataset, seed
        See :func:`movie_limits`.

    Returns
    -------
    list of Volume
        float32 frames; each one's ``metadata["normalized_limits"]`` holds the limits used.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import normalize_movie
    >>> ramp = np.arange(64, dtype=np.float32).reshape(4, 4, 4)
    >>> frames = [ramp, ramp + 100]
    >>> normalized = normalize_movie(frames, quantiles=(0.0, 1.0), voxel_size=(1.0, 1.0, 1.0))
    >>> [round(float(v.data.mean()), 3) for v in normalized]
    [0.193, 0.807]
    """
    limits = None
    if shared:
        limits = movie_limits(volumes, quantiles, samples_per_frame, voxel_size, axes, dataset,
                              seed)
    out = []
    for item in volumes:
        vol = _as_volume(item, voxel_size, axes, dataset)
        out.append(normalize_quantiles(vol, quantiles, limits=limits)[0])
    return out


# --------------------------------------------------------------------------------------------
# Working grid
# --------------------------------------------------------------------------------------------

def working_factors(shape: Sequence[int], voxel_size: Sequence[float],
                    max_voxels: int | None) -> tuple[int, int, int]:
    """Integer block sizes (z, y, x) that bring a volume under ``max_voxels`` voxels.

    The blocks make the working voxels as close to isotropic as integer factors allow: the
    smallest working voxel size ``h`` (µm) is found such that factors ``max(1, round(h / v))``
    give at most ``max_voxels`` blocks.

    Parameters
    ----------
    shape : (3,) int
        Volume shape in voxels.
    voxel_size : (3,) float
        Voxel size in µm.
    max_voxels : int or None
        Budget of working voxels; None means no downsampling.

    Returns
    -------
    (3,) tuple of int
    """
    shape = np.asarray(shape, dtype=np.int64)
    vs = np.asarray(voxel_size, dtype=np.float64)
    if max_voxels is None or int(np.prod(shape)) <= int(max_voxels):
        return (1, 1, 1)
    h = float(vs.min())
    for _ in range(400):  # geometric search over one scalar
        f = np.maximum(1, np.round(h / vs)).astype(np.int64)
        if int(np.prod(-(-shape // f))) <= int(max_voxels):
            return tuple(int(x) for x in f)  # type: ignore[return-value]
        h *= 1.02
    f = np.maximum(1, shape // 2)
    return tuple(int(x) for x in f)  # type: ignore[return-value]


def _block_mean(img: np.ndarray, factors: tuple[int, int, int]) -> np.ndarray:
    """Block-average with edge padding so that every voxel belongs to a block."""
    f = np.asarray(factors)
    if np.all(f == 1):
        return np.asarray(img, dtype=np.float32)
    n = -(-np.asarray(img.shape) // f)
    pad = [(0, int(p)) for p in n * f - np.asarray(img.shape)]
    padded = np.pad(img, pad, mode="edge") if any(p[1] for p in pad) else img
    return subsample(Volume(data=padded, voxel_size=(1.0, 1.0, 1.0)), tuple(f)).data[0]


def _upsample_mask(mask: np.ndarray, factors: tuple[int, int, int],
                   shape: tuple[int, int, int]) -> np.ndarray:
    out = mask
    for axis, f in enumerate(factors):
        if f > 1:
            out = np.repeat(out, f, axis=axis)
    return np.ascontiguousarray(out[: shape[0], : shape[1], : shape[2]])


def _downsample_mask(mask: np.ndarray, factors: tuple[int, int, int]) -> np.ndarray:
    if all(f == 1 for f in factors):
        return np.asarray(mask, dtype=bool)
    return _block_mean(np.asarray(mask, dtype=np.float32), factors) >= 0.5


def _drop_small_components(mask: np.ndarray, fraction: float) -> np.ndarray:
    """Keep the connected components with at least ``fraction`` of the largest one's voxels."""
    lab, n = ndi.label(mask)
    if n <= 1:
        return mask.astype(bool, copy=True)
    counts = np.bincount(lab.ravel())
    counts[0] = 0
    keep = counts >= fraction * counts.max()
    keep[0] = False
    return keep[lab]


def _largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndi.label(mask)
    if n <= 1:
        return mask.astype(bool, copy=True)
    counts = np.bincount(lab.ravel())
    counts[0] = 0
    return lab == int(np.argmax(counts))


# --------------------------------------------------------------------------------------------
# Active contours
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Segmentation:
    """The result of :func:`segment_frame`.

    Attributes
    ----------
    mask : (z, y, x) bool
        Foreground at the volume's full resolution (the object for ``target="solid"``, the
        bright layer for ``target="sheet"``).
    voxel_size : (3,) float
        Voxel size in µm (z, y, x) of ``mask``.
    origin : (3,) float
        Position in µm of voxel (0, 0, 0).
    iterations : int
        Active-contour iterations run (on the working grid).
    converged : bool
        True when the level set stopped changing before ``max_iter``.
    changes : (iterations,) int64
        Working voxels that changed at each iteration.
    factors : (3,) int
        Block sizes of the working grid.
    working_mask : (z', y', x') bool
        The active contour's final level set on the working grid (the seed for the next
        frame).
    method, target : str
    means : (2,) float
        Mean working intensity (outside, inside): Chan-Vese's c0 and c1.
    name : str

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import segment_frame
    >>> zyx = np.indices((24, 24, 24))
    >>> ball = (np.linalg.norm(zyx - 12.0, axis=0) < 7).astype(np.float32)
    >>> seg = segment_frame(ball, voxel_size=(2.0, 1.0, 1.0), max_iter=20)
    >>> seg.voxel_size, seg.method, seg.target, seg.converged
    ((2.0, 1.0, 1.0), 'chan_vese', 'solid', True)
    """

    mask: np.ndarray
    voxel_size: tuple[float, float, float]
    origin: tuple[float, float, float]
    iterations: int
    converged: bool
    changes: np.ndarray
    factors: tuple[int, int, int]
    working_mask: np.ndarray
    method: str
    target: str
    means: tuple[float, float] = (0.0, 0.0)
    name: str = ""
    info: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return (f"<Segmentation {self.name!r}: {self.method}/{self.target}, zyx "
                f"{self.mask.shape}, {int(self.mask.sum())} voxels, {self.iterations} iterations"
                f"{'' if self.converged else ' (not converged)'}>")


class _Converged(Exception):
    pass


class _Monitor:
    """iter_callback for scikit-image's morphological snakes: counts iterations and stops the
    evolution (by raising) once few voxels change, compared with one and with two iterations
    before (the smoothing operator alternates, so a converged level set may flicker)."""

    def __init__(self, tol: float, patience: int):
        self.tol = float(tol)
        self.patience = int(patience)
        self.calls = 0
        self.quiet = 0
        self.changes: list[int] = []
        self.prev: np.ndarray | None = None
        self.prev2: np.ndarray | None = None
        self.last: np.ndarray | None = None

    def __call__(self, u: np.ndarray) -> None:
        u = np.array(u, dtype=np.int8, copy=True)
        self.calls += 1
        if self.prev is not None:
            changed = int(np.count_nonzero(u != self.prev))
            self.changes.append(changed)
            if self.prev2 is not None:
                changed = min(changed, int(np.count_nonzero(u != self.prev2)))
            boundary = sum(int(np.count_nonzero(np.diff(u, axis=a))) for a in range(u.ndim))
            if changed <= max(1.0, self.tol * boundary):
                self.quiet += 1
            else:
                self.quiet = 0
        self.prev2, self.prev, self.last = self.prev, u, u
        if self.quiet >= self.patience:
            raise _Converged

    @property
    def iterations(self) -> int:
        return max(0, self.calls - 1)


def _seeded_update(prev: np.ndarray, work: np.ndarray, means: np.ndarray, wvs: np.ndarray,
                   margin: float, target: str, lambda1: float, lambda2: float) -> np.ndarray:
    """The previous frame's mask with the voxels within ``margin`` µm of its boundary (of the
    whole layer, for sheets) re-decided by the region test with the previous means (c0, c1)
    in working-image units."""
    c0, c1 = float(means[0]), float(means[1])
    inside = lambda1 * (work - c1) ** 2 < lambda2 * (work - c0) ** 2
    if margin <= 0:
        return prev
    st = _ellipsoid_struct(margin, wvs)
    grown = ndi.binary_dilation(prev, st)
    if target == "sheet":
        out = _drop_small_components(grown & inside, 0.001)
    else:
        core = ndi.binary_erosion(prev, st, border_value=1)
        out = ndi.binary_fill_holes(_largest_component(core | (grown & inside)))
    return out if np.any(out) else prev


def _reset_smoothing_phase() -> None:
    """Make scikit-image's morphological snakes reproducible from call to call.

    scikit-image alternates its two curvature operators (SI o IS, IS o SI) through one
    module-level cycle, so a run's result depends on how many steps earlier runs took. Start
    every run at the same phase (a fresh cycle of the same two operators); a no-op if the
    private names change in a later scikit-image.
    """
    from skimage.segmentation import morphsnakes as ms

    if hasattr(ms, "_fcycle") and hasattr(ms, "_curvop") and hasattr(ms, "sup_inf") and \
            hasattr(ms, "inf_sup"):
        ms._curvop = ms._fcycle([lambda u: ms.sup_inf(ms.inf_sup(u)),
                                 lambda u: ms.inf_sup(ms.sup_inf(u))])


def _voxel_centres(shape, factors, voxel_size, origin):
    """Per-axis µm coordinates of the working voxel centres."""
    vs = np.asarray(voxel_size)
    return [origin[a] + (np.arange(shape[a]) * factors[a] + (factors[a] - 1) / 2.0) * vs[a]
            for a in range(3)]


def _initial_mask(init, work: np.ndarray, full_shape, factors, voxel_size, origin, target,
                  threshold, ellipsoid, probability: bool) -> np.ndarray:
    if isinstance(init, Segmentation):
        if init.working_mask.shape == work.shape:
            return init.working_mask.astype(np.int8)
        init = init.mask
    if isinstance(init, np.ndarray):
        m = np.asarray(init)
        if m.shape == tuple(full_shape):
            m = _downsample_mask(m > 0, factors)
        elif m.shape != work.shape:
            raise ConfigError(f"init mask has shape {m.shape}; expected the volume's "
                              f"{tuple(full_shape)} or the working grid's {work.shape}")
        if not np.any(m):
            raise ConfigError("init mask is empty")
        return (m > 0).astype(np.int8)
    if init == "threshold":
        if threshold is None:
            if probability:
                threshold = 0.5
            else:
                from skimage.filters import threshold_otsu

                threshold = float(threshold_otsu(work))
        m = work > threshold
        if not np.any(m):
            raise SegmentationError(f"no voxel above the threshold {threshold:g}")
        if target == "solid":
            m = ndi.binary_fill_holes(_largest_component(m))
        else:  # a sheet may be broken into pieces (dim stripes, anisotropic PSF): keep them
            m = _drop_small_components(m, 0.001)
        return m.astype(np.int8)
    if init == "ellipsoid":
        if target == "sheet":
            raise ConfigError("init='ellipsoid' needs target='solid' (a region model cannot move "
                              "a thin layer through dark space); use init='threshold'")
        z, y, x = _voxel_centres(work.shape, factors, voxel_size, origin)
        extent = np.asarray(full_shape) * np.asarray(voxel_size)
        if ellipsoid is None:
            centre = np.asarray(origin) + (np.asarray(full_shape) - 1) / 2.0 * np.asarray(
                voxel_size)
            semi = 0.3 * extent
        else:
            centre, semi = (np.asarray(a, dtype=np.float64) for a in ellipsoid)
        if semi.shape != (3,) or np.any(semi <= 0):
            raise ConfigError(f"ellipsoid semi-axes must be 3 positive numbers, got {semi!r}")
        r2 = (((z - centre[0]) / semi[0]) ** 2)[:, None, None] + \
            (((y - centre[1]) / semi[1]) ** 2)[None, :, None] + \
            (((x - centre[2]) / semi[2]) ** 2)[None, None, :]
        m = r2 <= 1.0
        if not np.any(m):
            raise ConfigError("the init ellipsoid contains no voxel of the volume")
        return m.astype(np.int8)
    raise ConfigError(f"init must be 'threshold', 'ellipsoid', a mask or a Segmentation, "
                      f"got {init!r}")


def segment_frame(volume, voxel_size=None, *, init="threshold", method: Method = "chan_vese",
                  target: Target = "solid", foreground: Literal["bright", "dark"] = "bright",
                  channel: int = 0, probability: bool = False, max_iter: int = 200,
                  smoothing: int = 1, lambda1: float = 1.0, lambda2: float = 1.0,
                  balloon: float | None = None, threshold: float | None = None,
                  ellipsoid: tuple | None = None, sigma: float = 1.0, tol: float = 0.002,
                  patience: int = 2, max_voxels: int | None = 1_000_000, refine: bool = True,
                  seed_margin: float | None = None) -> Segmentation:
    """Segment one volume with a morphological active contour of scikit-image.

    Parameters
    ----------
    volume : Volume, (z, y, x) or (c, z, y, x) array, or path
        The frame. Intensities are used as given (normalize the movie first,
        :func:`normalize_movie`); an ilastik probability map is read like any HDF5 volume.
    voxel_size : (3,) float, optional
        Voxel size in µm (z, y, x); required for arrays, overrides a Volume's.
    init : {'threshold', 'ellipsoid'}, (z, y, x) mask, or Segmentation
        Initial level set: the voxels above ``threshold`` (Otsu's by default, 0.5 for
        probabilities; for solids the largest region, holes filled; for sheets every piece
        of at least 0.1% of the largest); an ellipsoid (``ellipsoid``
        = (centre (3,), semi-axes (3,)) in µm, default centred with 0.3 of the extent);
        a mask at full or working resolution; or the previous frame's Segmentation.
    method : {'chan_vese', 'geodesic'}
        :func:`skimage.segmentation.morphological_chan_vese` (regions of different mean) or
        :func:`skimage.segmentation.morphological_geodesic_active_contour` on the inverse
        Gaussian gradient (stops at edges; give ``balloon`` > 0 to inflate a small seed).
    target : {'solid', 'sheet'}
        What the foreground is: the object itself, or a thin bright layer on its surface.
    foreground : {'bright', 'dark'}
        Whether the foreground is brighter or darker than the background.
    channel : int
        Channel of a multichannel volume.
    probability : bool
        The volume holds probabilities in [0, 1] (e.g. ilastik): threshold 0.5 by default.
    max_iter : int
        Most active-contour iterations.
    smoothing : int
        Smoothing steps per iteration (scikit-image's ``smoothing``).
    lambda1, lambda2 : float
        Chan-Vese weights of the outside / inside region.
    balloon : float, optional
        Geodesic balloon force; default 1 for an ellipsoid init, 0 otherwise.
    threshold : float, optional
        Threshold of the 'threshold' init (and the geodesic contour's edge threshold is
        scikit-image's 'auto').
    ellipsoid : ((3,), (3,)) float, optional
        Centre and semi-axes in µm of the 'ellipsoid' init.
    sigma : float
        Gaussian pre-smoothing in µm (0: none).
    tol : float
        Convergence: stop when fewer voxels than ``tol`` times the level set's boundary size
        change for ``patience`` consecutive iterations.
    patience : int
        See ``tol``.
    max_voxels : int or None
        Working-grid budget; larger volumes are block-averaged (:func:`working_factors`).
    refine : bool
        With a coarser working grid and Chan-Vese, place the boundary at full resolution with
        the region test ``lambda1 (I - c1)^2 < lambda2 (I - c0)^2`` in a band of one working
        voxel around the working boundary.
    seed_margin : float, optional
        How far in µm the surface may have moved since a mask or Segmentation ``init``.
        A Segmentation (Chan-Vese) seed is updated first: within ``seed_margin`` of its
        boundary, voxels are re-decided by its own region test (its means), so the contour
        starts close to this frame's surface yet stays on the tracked object. A plain mask is
        dilated by ``seed_margin`` (sheets only by default). Default 2.5 working voxels
        (largest side); 0 for plain masks of solids.

    Returns
    -------
    Segmentation
        Full-resolution mask, iterations used, convergence history.

    Raises
    ------
    SegmentationError
        The level set vanished or filled the whole volume.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import segment_frame
    >>> zyx = np.indices((24, 24, 24))
    >>> ball = (np.linalg.norm(zyx - 12.0, axis=0) < 7).astype(np.float32)
    >>> seg = segment_frame(ball, voxel_size=(1.0, 1.0, 1.0), max_iter=20)
    >>> seg.mask.shape, seg.converged, int((seg.mask != (ball > 0)).sum())  # voxels that differ
    ((24, 24, 24), True, 8)
    """
    from skimage import segmentation as sks

    if method not in ("chan_vese", "geodesic"):
        raise ConfigError(f"method must be 'chan_vese' or 'geodesic', got {method!r}")
    if target not in ("solid", "sheet"):
        raise ConfigError(f"target must be 'solid' or 'sheet', got {target!r}")
    if foreground not in ("bright", "dark"):
        raise ConfigError(f"foreground must be 'bright' or 'dark', got {foreground!r}")
    if max_iter < 1:
        raise ConfigError(f"max_iter must be >= 1, got {max_iter}")
    vol = _as_volume(volume, voxel_size)
    img = _channel(vol, channel)
    if not np.all(np.isfinite(img)):
        img = np.nan_to_num(img, nan=float(np.nanmin(img)) if np.any(np.isfinite(img)) else 0.0)
    sign = 1.0 if foreground == "bright" else -1.0
    vs = np.asarray(vol.voxel_size, dtype=np.float64)
    origin = np.asarray(vol.origin, dtype=np.float64)
    shape = img.shape
    factors = working_factors(shape, vs, max_voxels)
    wvs = vs * np.asarray(factors)
    work = _block_mean(img, factors)
    if sign < 0:
        work = -work
    if sigma > 0:
        work = ndi.gaussian_filter(work, sigma / wvs, mode="nearest")
    thr = None if threshold is None else sign * float(threshold)
    if probability and threshold is None:
        thr = 0.5 * sign
    u0 = _initial_mask(init, work, shape, factors, vs, origin, target, thr, ellipsoid,
                       probability)
    if isinstance(init, Segmentation) and init.method == "chan_vese" and \
            init.means[0] != init.means[1]:
        # seeded update: near the previous boundary, re-decide voxels by the previous frame's
        # region test (its means; meaningful because the movie shares one normalization)
        if seed_margin is None:
            seed_margin = 2.5 * float(wvs.max())
        u0 = _seeded_update(u0.astype(bool), work, sign * np.asarray(init.means), wvs,
                            seed_margin, target, lambda1, lambda2).astype(np.int8)
    elif not isinstance(init, str):
        if seed_margin is None:
            seed_margin = 2.5 * float(wvs.max()) if target == "sheet" else 0.0
        if seed_margin > 0:
            u0 = ndi.binary_dilation(u0, _ellipsoid_struct(seed_margin, wvs)).astype(np.int8)

    monitor = _Monitor(tol, patience)
    _reset_smoothing_phase()
    try:
        if method == "chan_vese":
            sks.morphological_chan_vese(work, max_iter, init_level_set=u0, smoothing=smoothing,
                                        lambda1=lambda1, lambda2=lambda2, iter_callback=monitor)
        else:
            gimage = sks.inverse_gaussian_gradient(work, alpha=100.0, sigma=1.0)
            if balloon is None:
                balloon = 1.0 if isinstance(init, str) and init == "ellipsoid" else 0.0
            sks.morphological_geodesic_active_contour(
                gimage, max_iter, init_level_set=u0, smoothing=smoothing, balloon=balloon,
                iter_callback=monitor)
    except _Converged:
        pass
    u = monitor.last.astype(bool)
    n_in = int(u.sum())
    if n_in == 0 or n_in == u.size:
        what = "vanished" if n_in == 0 else "filled the volume"
        raise SegmentationError(
            f"{vol.name or 'volume'}: the active contour {what} after {monitor.iterations} "
            f"iterations; check the init, foreground and normalization")
    c1 = float(work[u].mean())
    c0 = float(work[~u].mean())
    if method == "chan_vese" and monitor.prev2 is not None:
        # a converged level set may flicker between the two smoothing operators' results;
        # decide the flickering voxels by the region test instead of by the stopping parity
        flick = monitor.prev2.astype(bool) != u
        if np.any(flick):
            w = work[flick]
            u[flick] = lambda1 * (w - c1) ** 2 < lambda2 * (w - c0) ** 2

    mask = _upsample_mask(u, factors, shape)
    if mask is u:
        mask = u.copy()
    if refine and method == "chan_vese" and any(f > 1 for f in factors):
        band_w = ndi.binary_dilation(u) & ~ndi.binary_erosion(u, border_value=1)
        band = _upsample_mask(band_w, factors, shape)
        box = ndi.find_objects(band.astype(np.int8))[0]
        sub = img[box] * np.float32(sign)
        if sigma > 0:
            sub = ndi.gaussian_filter(sub, sigma / vs, mode="nearest")
        inside = lambda1 * (sub - c1) ** 2 < lambda2 * (sub - c0) ** 2
        bsub = band[box]
        region = mask[box]
        region[bsub] = inside[bsub]
        mask[box] = region
    return Segmentation(
        mask=mask, voxel_size=tuple(float(v) for v in vs),
        origin=tuple(float(o) for o in origin), iterations=monitor.iterations,
        converged=monitor.quiet >= monitor.patience,
        changes=np.asarray(monitor.changes, dtype=np.int64), factors=factors, working_mask=u,
        method=method, target=target, means=(sign * c0, sign * c1), name=vol.name,
        info={"working_shape": list(work.shape), "working_voxel_size": wvs.tolist()})


def iter_segment_movie(volumes: Iterable, voxel_size=None, *, init="threshold",
                       seed_from_previous: bool = True, normalize: str | None = "movie",
                       quantiles: tuple[float, float] = (0.01, 0.99), axes: str | None = None,
                       dataset: str | None = None, progress: bool = True,
                       **options) -> Iterator[Segmentation]:
    """Segment a movie frame by frame, yielding each :class:`Segmentation` as it is done.

    Parameters
    ----------
    volumes : sequence of Volume, array, path or (path, time index)
        The frames in time order (paths are read one at a time; see :func:`movie_frames` for
        files holding several time points).
    voxel_size : (3,) float, optional
        Voxel size in µm; required for arrays.
    init : see :func:`segment_frame`
        Initialization of the first frame (of every frame if ``seed_from_previous`` is False).
    seed_from_previous : bool
        Seed each frame with the previous frame's result.
    normalize : {'movie', 'frame', None}
        Quantile normalization with limits shared by the movie (:func:`movie_limits`), per
        frame, or none (e.g. for probability maps).
    quantiles : (2,) float
        Quantiles of the normalization.
    axes, dataset : str, optional
        Passed to :func:`~tissuecarto.io.volumes.read_volume` for paths.
    progress : bool
        Show a tqdm progress bar.
    **options
        Passed to :func:`segment_frame` (method, target, channel, max_iter, ...).

    Yields
    ------
    Segmentation
    """
    from tqdm.auto import tqdm

    if normalize not in ("movie", "frame", None):
        raise ConfigError(f"normalize must be 'movie', 'frame' or None, got {normalize!r}")
    volumes = list(volumes)
    limits = None
    if normalize == "movie":
        limits = movie_limits(volumes, quantiles, voxel_size=voxel_size, axes=axes,
                              dataset=dataset)
    previous: Segmentation | None = None
    for item in tqdm(volumes, desc="segment", unit="frame", disable=not progress):
        vol = _as_volume(item, voxel_size, axes, dataset)
        if normalize is not None:
            vol = normalize_quantiles(vol, quantiles, limits=limits)[0]
        seed = previous if (seed_from_previous and previous is not None) else init
        seg = segment_frame(vol, init=seed, **options)
        previous = seg
        yield seg


def segment_movie(volumes: Iterable, voxel_size=None, **options) -> list[Segmentation]:
    """Segment every frame of a movie, each seeded by the previous one; see
    :func:`iter_segment_movie` for the parameters. Returns one Segmentation per frame.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import segment_movie
    >>> zyx = np.indices((24, 24, 24))
    >>> frames = [(np.linalg.norm(zyx - 12.0, axis=0) < r).astype(np.float32) for r in (6, 7)]
    >>> segs = segment_movie(frames, voxel_size=(1.0, 1.0, 1.0), max_iter=20, progress=False)
    >>> [int((s.mask != (f > 0)).sum()) for s, f in zip(segs, frames)]  # voxels that differ
    [48, 8]
    """
    return list(iter_segment_movie(volumes, voxel_size, **options))


# --------------------------------------------------------------------------------------------
# Meshing
# --------------------------------------------------------------------------------------------

def _ellipsoid_struct(radius_um: float, voxel_size: np.ndarray) -> np.ndarray:
    r = np.maximum(0, np.floor(radius_um / voxel_size)).astype(int)
    z, y, x = np.ogrid[-r[0]:r[0] + 1, -r[1]:r[1] + 1, -r[2]:r[2] + 1]
    d2 = (z * voxel_size[0]) ** 2 + (y * voxel_size[1]) ** 2 + (x * voxel_size[2]) ** 2
    return d2 <= radius_um ** 2 + 1e-9


def _remesh_isotropic(vertices: np.ndarray, faces: np.ndarray, edge_length: float,
                      iterations: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        import pymeshlab
    except ImportError as exc:
        from ..core.errors import install_hint

        raise ConfigError(f"isotropic remeshing needs pymeshlab: {install_hint('remesh')} (or "
                          "pass remesh=False / --no-remesh)") from exc
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.ascontiguousarray(vertices, dtype=np.float64),
                               face_matrix=np.ascontiguousarray(faces, dtype=np.int32)))
    # all parameters given: pymeshlab keeps a filter's last values for those left out
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PureValue(float(edge_length)),
                                            iterations=int(iterations), featuredeg=30.0,
                                            checksurfdist=False,
                                            maxsurfdist=pymeshlab.PercentageValue(1.0))
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return (np.asarray(m.vertex_matrix(), dtype=np.float64),
            np.asarray(m.face_matrix(), dtype=np.int64))


def _largest_mesh_component(mesh: Mesh) -> Mesh:
    labels = mesh.connected_components()
    face_label = labels[mesh.faces[:, 0]]
    counts = np.bincount(face_label)
    if np.count_nonzero(counts) <= 1:
        return mesh
    return mesh.submesh(face_label == int(np.argmax(counts)))


def mesh_from_segmentation(mask, voxel_size: Sequence[float] | None = None, *,
                           target: Target | None = None, edge_length: float | None = None,
                           sigma: float | None = None, closing: float | None = None,
                           remesh: bool = True, remesh_iterations: int = 3,
                           smooth_iterations: int = 5, genus: int | None = 0,
                           check: Literal["raise", "warn", "ignore"] = "raise",
                           origin: Sequence[float] | None = None, name: str = "") -> Mesh:
    """A closed surface mesh in µm from a binary segmentation.

    Parameters
    ----------
    mask : (z, y, x) bool array or Segmentation
        The foreground (object, or bright layer for ``target="sheet"``).
    voxel_size : (3,) float, optional
        Voxel size in µm (z, y, x); taken from a Segmentation when not given.
    target : {'solid', 'sheet'}, optional
        'solid': mesh the boundary of the largest component, holes filled. 'sheet': close the
        layer (``closing``), fill it, and mesh the mid-surface between its outer boundary and
        the enclosed cavity. Default: the Segmentation's target, else 'solid'.
    edge_length : float, optional
        Target edge length in µm of the isotropic remeshing; default twice the largest voxel
        side.
    sigma : float, optional
        Gaussian blur in µm of the indicator before marching cubes (removes the voxel
        staircase); default half a cell of the meshing grid. Marching cubes runs on a grid of
        near-isotropic cells of about 3/4 ``edge_length`` (block means of the mask).
    closing : float, optional
        Radius in µm of the morphological closing that bridges gaps: in a sheet (default the
        largest voxel side), or the tunnels through a solid (default 0: none).
    remesh : bool
        Remesh isotropically with pymeshlab (the ``remesh`` extra).
    remesh_iterations : int
        Iterations of pymeshlab's isotropic explicit remeshing.
    smooth_iterations : int
        Taubin smoothing steps after remeshing (0: none).
    genus : int or None
        Expected genus (0 for a closed sac); None skips the genus check.
    check : {'raise', 'warn', 'ignore'}
        What to do when the mesh is not a closed manifold of the expected genus:
        raise :class:`SegmentationError`, warn :class:`TopologyWarning`, or nothing.
    origin : (3,) float, optional
        Position in µm of voxel (0, 0, 0); default the Segmentation's, else zero.
    name : str

    Returns
    -------
    Mesh
        Vertices in µm (column k along volume axis k), faces oriented outwards.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import mesh_from_segmentation
    >>> zyx = np.indices((24, 24, 24))
    >>> ball = np.linalg.norm(zyx - 12.0, axis=0) < 7
    >>> mesh = mesh_from_segmentation(ball, voxel_size=(1.0, 1.0, 1.0), edge_length=2.0)
    >>> mesh.is_closed(), mesh.genus()
    (True, 0)
    >>> radius = np.linalg.norm(mesh.vertices - 12.0, axis=1)
    >>> round(float(np.median(radius)))
    7
    """
    from skimage.measure import marching_cubes

    if isinstance(mask, Segmentation):
        seg = mask
        voxel_size = seg.voxel_size if voxel_size is None else voxel_size
        origin = seg.origin if origin is None else origin
        target = seg.target if target is None else target
        name = name or Path(seg.name).stem
        mask = seg.mask
    target = target or "solid"
    if target not in ("solid", "sheet"):
        raise ConfigError(f"target must be 'solid' or 'sheet', got {target!r}")
    if check not in ("raise", "warn", "ignore"):
        raise ConfigError(f"check must be 'raise', 'warn' or 'ignore', got {check!r}")
    if voxel_size is None:
        raise ConfigError("voxel_size (z, y, x in µm) is required for a plain mask")
    vs = np.asarray(voxel_size, dtype=np.float64).reshape(-1)
    if vs.size == 1:
        vs = np.repeat(vs, 3)
    if vs.shape != (3,) or np.any(vs <= 0):
        raise ConfigError(f"voxel_size must be 3 positive numbers, got {voxel_size!r}")
    org = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    m = np.asarray(mask)
    if m.ndim != 3:
        raise ConfigError(f"mask must be (z, y, x), got shape {m.shape}")
    m = m > 0
    if not np.any(m):
        raise SegmentationError(f"{name or 'mask'}: the segmentation is empty")
    if edge_length is None:
        edge_length = 2.0 * float(vs.max())
    if edge_length <= 0:
        raise ConfigError(f"edge_length must be positive, got {edge_length}")
    # meshing grid: near-isotropic cells of about 3/4 of the target edge length
    mf = np.maximum(1, np.round(0.75 * edge_length / vs)).astype(np.int64) if remesh else \
        np.ones(3, dtype=np.int64)
    mvs = vs * mf
    if sigma is None:
        sigma = 0.5 * float(mvs.min())
    if sigma < 0:
        raise ConfigError(f"sigma must be >= 0, got {sigma}")
    if closing is None:
        closing = float(vs.max()) if target == "sheet" else 0.0

    # crop to the object with a margin for the blur / closing and a zero border
    box = ndi.find_objects(m.astype(np.int8))[0]
    margin = np.ceil(3 * sigma / vs).astype(np.int64) + 2 * mf
    margin += np.ceil(closing / vs).astype(np.int64)
    lo = np.array([s.start for s in box])
    sub = np.pad(m[box], [(int(p), int(p)) for p in margin])
    offset = lo - margin

    def indicator_field(ind: np.ndarray) -> np.ndarray:
        c = _block_mean(ind.astype(np.float32), tuple(int(f) for f in mf))
        return ndi.gaussian_filter(c, sigma / mvs) if sigma > 0 else c

    if target == "sheet":
        closed = ndi.binary_closing(sub, _ellipsoid_struct(closing, vs)) if closing > 0 else sub
        closed = _largest_component(closed)
        solid = ndi.binary_fill_holes(closed)
        cavity = _largest_component(solid & ~closed)
        if not np.any(cavity):
            raise SegmentationError(
                f"{name or 'mask'}: the sheet does not enclose a cavity (gaps wider than the "
                f"closing radius {closing:g} µm?)")
        field_ = 0.5 * (indicator_field(solid) + indicator_field(cavity))
    else:
        if closing > 0:  # bridge gaps (tunnels through a tissue) before filling holes
            sub = ndi.binary_closing(sub, _ellipsoid_struct(closing, vs))
        solid = ndi.binary_fill_holes(_largest_component(sub))
        field_ = indicator_field(solid)
    field_ = np.pad(field_, 1)
    verts, faces, _, _ = marching_cubes(field_, 0.5, spacing=tuple(mvs), allow_degenerate=False)
    # block centres: coarse index k sits at full-resolution index k * f + (f - 1) / 2
    verts = verts.astype(np.float64) - mvs + (mf - 1) / 2.0 * vs + offset * vs + org
    faces = faces.astype(np.int64)
    out = _largest_mesh_component(Mesh(verts, faces, name=name))
    if remesh:
        v, f = _remesh_isotropic(out.vertices, out.faces, edge_length, remesh_iterations)
        out = Mesh(v, f, name=name)
    if smooth_iterations > 0:
        from ..surface.smoothing import smooth_taubin

        out = smooth_taubin(out, iterations=smooth_iterations)
    # orient outwards: positive enclosed volume
    a, b, c = (out.vertices[out.faces[:, k]] for k in range(3))
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        out = out.replace(faces=out.faces[:, [0, 2, 1]])
    _check_topology(out, genus, check)
    return out


def closing_radii(voxel_size: Sequence[float], target: Target = "solid") -> list[float]:
    """The closing radii (µm) to try, smallest first, when a segmentation's mesh has the wrong
    topology (tunnels through a solid, gaps in a sheet): 1-4 voxel sides for a solid, 2-6
    for a sheet, a hair more than whole voxels so that the ellipsoid holds that many voxels
    along the largest side.

    Examples
    --------
    >>> [round(r, 2) for r in closing_radii((2.0, 1.0, 1.0))]
    [2.02, 4.04, 6.06, 8.08]
    """
    v = 1.01 * float(max(voxel_size))
    return [k * v for k in ((1, 2, 3, 4) if target == "solid" else (2, 3, 4, 6))]


def topology_problems(mesh: Mesh, genus: int | None = 0) -> list[str]:
    """How a segmentation mesh differs from a closed manifold of the expected genus, in words
    (empty when it does not).

    Examples
    --------
    >>> from tissuecarto.synthetic import sphere                    # doctest: +SKIP
    >>> topology_problems(sphere(10.0))                             # doctest: +SKIP
    []
    """
    problems = []
    if not mesh.is_closed():
        problems.append(f"{len(mesh.boundary_loops())} boundary loop(s)")
    if not mesh.is_manifold():
        problems.append("non-manifold")
    if genus is not None and mesh.is_closed():
        g = mesh.genus()
        if g != genus:
            what = f"{g - genus} handle(s) too many" if g > genus else "too few handles"
            problems.append(f"genus {g} (expected {genus}: {what}, tunnels through the "
                            f"object)")
    return problems


def border_contact(mask: np.ndarray, min_voxels: int = 1) -> list[str]:
    """The faces of the volume that a segmentation touches, in words with their voxel counts
    (e.g. ``["z = 0 (2322 voxels)"]``): an object cut by the field of view.

    Parameters
    ----------
    mask : (z, y, x) bool
    min_voxels : int
        Fewest foreground voxels on a face for it to count.

    Examples
    --------
    >>> m = np.zeros((4, 5, 6), bool); m[0, 1:3, 1:3] = True
    >>> border_contact(m)
    ['z = 0 (4 voxels)']
    """
    m = np.asarray(mask, dtype=bool)
    out = []
    for ax, name in enumerate("zyx"):
        for index in (0, m.shape[ax] - 1):
            n = int(np.count_nonzero(m.take(index, axis=ax)))
            if n >= min_voxels:
                out.append(f"{name} = {index} ({n} voxels)")
    return out


def mask_pieces(mask: np.ndarray) -> int:
    """Connected pieces (26-connected) of a segmentation mask."""
    _, n = ndi.label(np.asarray(mask, dtype=bool), structure=np.ones((3, 3, 3)))
    return int(n)


def _check_topology(mesh: Mesh, genus: int | None, check: str) -> None:
    if check == "ignore":
        return
    problems = topology_problems(mesh, genus)
    if problems:
        msg = (f"{mesh.name or 'mesh'}: the segmentation mesh is not a closed manifold of the "
               f"expected genus: {', '.join(problems)}")
        if check == "raise":
            raise SegmentationError(msg)
        warnings.warn(msg, TopologyWarning, stacklevel=3)
