"""Volumes: reading TIFF / HDF5 / Zarr image stacks with their voxel size, normalizing, subsampling.

A :class:`Volume` holds ``data`` of shape (channels, z, y, x) and the voxel size in µm per axis
(z, y, x). Positions (µm) map to voxel indices as ``index = (position - origin) / voxel_size``,
per axis, where mesh coordinate k pairs with volume axis k of (z, y, x) (the convention of the
reference tissue-cartography tools, whose meshes come from marching cubes on the same arrays).

h5py and zarr are imported only when such a file is read (they are the ``distributed`` extra).
"""

from __future__ import annotations

import json
import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import VolumeFormatError

__all__ = [
    "Volume",
    "VolumeMetadataWarning",
    "normalize_quantiles",
    "read_volume",
    "subsample",
]

_AXES = "TCZYX"
_UNIT_TO_UM = {
    "um": 1.0, "µm": 1.0, "\u03bcm": 1.0, "micron": 1.0, "microns": 1.0, "micrometer": 1.0,
    "micrometre": 1.0, "nm": 1e-3, "nanometer": 1e-3, "nanometre": 1e-3, "mm": 1e3,
    "millimeter": 1e3, "millimetre": 1e3, "m": 1e6, "meter": 1e6, "metre": 1e6,
    "cm": 1e4, "centimeter": 1e4, "pm": 1e-6, "picometer": 1e-6, "a": 1e-4, "angstrom": 1e-4,
}


class VolumeMetadataWarning(UserWarning):
    """A volume file's metadata is odd but usable (unknown unit, voxel size overridden...)."""


@dataclass(frozen=True, eq=False)
class Volume:
    """A multichannel 3D image with its physical calibration.

    Parameters
    ----------
    data : (c, z, y, x) array
        Image data, float32 or the file's native dtype (e.g. uint16). A (z, y, x) array is
        taken as one channel.
    voxel_size : (3,) float
        Voxel size in µm along (z, y, x).
    origin : (3,) float, optional
        Position in µm of voxel index (0, 0, 0) along (z, y, x); default zero.
    name : str, optional
        A label (the file name).
    metadata : dict, optional
        Where things came from (file, axes, dataset, time index); JSON-serializable.
    """

    data: np.ndarray
    voxel_size: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        if data.ndim == 3:
            data = data[None]
        if data.ndim != 4:
            raise ValueError(f"volume data must be (c, z, y, x) or (z, y, x), got shape {data.shape}")
        if data.dtype == np.float64 or data.dtype == np.float16:
            data = data.astype(np.float32)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "voxel_size", _check_triple(self.voxel_size, "voxel_size", True))
        object.__setattr__(self, "origin", _check_triple(self.origin, "origin", False))

    @property
    def n_channels(self) -> int:
        return int(self.data.shape[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        """(z, y, x) number of voxels."""
        return tuple(int(s) for s in self.data.shape[1:])  # type: ignore[return-value]

    @property
    def extent(self) -> np.ndarray:
        """(3,) size of the volume in µm along (z, y, x)."""
        return np.asarray(self.shape) * np.asarray(self.voxel_size)

    def to_voxels(self, positions: np.ndarray) -> np.ndarray:
        """(..., 3) positions in µm -> (..., 3) fractional voxel indices (z, y, x)."""
        return (np.asarray(positions, dtype=np.float64) - np.asarray(self.origin)) / np.asarray(
            self.voxel_size)

    def replace(self, **changes) -> Volume:
        kw = {"data": self.data, "voxel_size": self.voxel_size, "origin": self.origin, "name": self.name,
                  "metadata": dict(self.metadata)}
        kw.update(changes)
        return Volume(**kw)

    def __repr__(self) -> str:
        vs = ", ".join(f"{v:g}" for v in self.voxel_size)
        return (f"<Volume {self.name!r}: {self.n_channels} channel(s), zyx {self.shape}, "
                f"{self.data.dtype}, voxel ({vs}) µm>")


def _check_triple(value, what: str, positive: bool) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3 or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be 3 finite numbers (z, y, x), got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{what} must be positive, got {value!r}")
    return tuple(float(a) for a in arr)  # type: ignore[return-value]


# ----------------------------------------------------------------------------- reading
def read_volume(path: str | os.PathLike, axes: str | None = None,
                voxel_size: Sequence[float] | float | None = None, dataset: str | None = None,
                time: int | None = None) -> Volume:
    """Read a 3D (multichannel) image and its voxel size.

    Parameters
    ----------
    path : path
        A TIFF (``.tif``/``.tiff``, incl. ImageJ hyperstacks and OME-TIFF), HDF5 (``.h5``,
        ``.hdf5``, ilastik output) or Zarr / OME-Zarr (``.zarr`` folder) file.
    axes : str, optional
        Axis order of the stored array, letters from ``TCZYX`` (``S`` counts as ``C``), e.g.
        ``"TZCYX"``. Default: from the file's metadata (ImageJ, OME, ilastik axistags, NGFF);
        a plain 3D array is taken as ``ZYX``.
    voxel_size : float or (3,) float, optional
        Voxel size in µm (z, y, x). Overrides the metadata. Required when the file has none.
    dataset : str, optional
        HDF5 dataset name or Zarr array path inside a group. Default: the only dataset, or
        ilastik's ``exported_data``, or the first OME-Zarr resolution level.
    time : int, optional
        Time index to read when the array has a ``T`` axis longer than one.

    Returns
    -------
    Volume
        ``data`` (channels, z, y, x) in the file's dtype (float64 becomes float32).

    Raises
    ------
    VolumeFormatError
        The file cannot be read, its axes are ambiguous, or no voxel size is known; the message
        names the file.
    """
    path = Path(path)
    if not path.exists():
        raise VolumeFormatError(f"{path}: no such file")
    low = path.name.lower().rstrip("/")
    try:
        if low.endswith((".tif", ".tiff")):
            arr, file_axes, file_vs, meta = _read_tiff(path, time)
        elif low.endswith((".h5", ".hdf5", ".hdf", ".he5", ".ilp")):
            arr, file_axes, file_vs, meta = _read_hdf5(path, dataset)
        elif low.endswith(".zarr") or path.is_dir():
            arr, file_axes, file_vs, meta = _read_zarr(path, dataset)
        else:
            raise VolumeFormatError(
                f"{path}: unknown volume format {path.suffix!r} (use .tif, .h5 or .zarr)")
    except VolumeFormatError:
        raise
    except ImportError as exc:
        raise VolumeFormatError(f"{path}: reading this format needs {exc.name}; install "
                                f"tissuecarto[distributed]") from exc
    except Exception as exc:
        raise VolumeFormatError(f"{path}: cannot read volume: {exc}") from exc

    # axes ----------------------------------------------------------------------------------
    if axes is not None:
        ax = _normalize_axes(axes, path)
        if len(ax) != arr.ndim:
            raise VolumeFormatError(
                f"{path}: axes {axes!r} has {len(ax)} letters but the array has {arr.ndim} "
                f"dimensions (shape {tuple(arr.shape)})")
    else:
        ax = file_axes
        if ax is None or not set(ax) <= set(_AXES):
            if arr.ndim == 3:
                ax = "ZYX"
            else:
                raise VolumeFormatError(
                    f"{path}: cannot tell the axis order of a {arr.ndim}D array of shape "
                    f"{tuple(arr.shape)} (file says {file_axes!r}); pass axes, e.g. 'ZCYX'")
    data, used_time = _to_czyx(arr, ax, time, path)
    meta.update(axes=ax, shape=[int(s) for s in np.shape(arr)])
    if used_time is not None:
        meta["time"] = used_time

    # voxel size ---------------------------------------------------------------------------
    if voxel_size is not None:
        vs = _check_triple(voxel_size, "voxel_size", True)
        if file_vs is not None and not np.allclose(vs, file_vs, rtol=1e-6):
            meta["file_voxel_size"] = list(file_vs)
        meta["voxel_size_from"] = "argument"
    elif file_vs is not None:
        vs = file_vs
        meta["voxel_size_from"] = "metadata"
    else:
        raise VolumeFormatError(
            f"{path}: no voxel size in the file's metadata; give it (z y x in µm), e.g. "
            f"voxel_size=(1, 0.36, 0.36) or --resolution 1 0.36 0.36")
    meta["file"] = str(path)
    return Volume(data=data, voxel_size=vs, name=path.name, metadata=meta)


def _normalize_axes(axes: str, path) -> str:
    ax = axes.upper().replace("S", "C")
    bad = set(ax) - set(_AXES)
    if bad or len(set(ax)) != len(ax):
        raise VolumeFormatError(
            f"{path}: axes {axes!r} must be distinct letters from TCZYX, e.g. 'TZCYX'")
    if not {"Z", "Y", "X"} <= set(ax):
        raise VolumeFormatError(f"{path}: axes {axes!r} must contain Z, Y and X")
    return ax


def _to_czyx(arr, ax: str, time: int | None, path):
    """Select the time point and order the axes as (C, Z, Y, X); reads only what is needed."""
    ax = _normalize_axes(ax, path)
    index: list = []
    kept = []
    used_time = None
    for i, a in enumerate(ax):
        n = arr.shape[i]
        if a == "T":
            if time is None:
                if n != 1:
                    raise VolumeFormatError(
                        f"{path}: the file holds {n} time points; choose one with time=INDEX "
                        f"(--time)")
                t = 0
            else:
                t = int(time)
                if not -n <= t < n:
                    raise VolumeFormatError(f"{path}: time {time} out of range 0..{n - 1}")
            used_time = t % n
            index.append(used_time)
        else:
            index.append(slice(None))
            kept.append(a)
    if "T" not in ax and time not in (None, 0):
        raise VolumeFormatError(f"{path}: time={time} given but the file has no T axis")
    sub = np.asarray(arr[tuple(index)])
    if "C" not in kept:
        sub = sub[None]
        kept = ["C"] + kept
    order = [kept.index(a) for a in "CZYX"]
    return np.ascontiguousarray(np.transpose(sub, order)), used_time


def _unit_factor(unit, path) -> float | None:
    if unit is None:
        return None
    u = str(unit).strip().lower().replace("\\u00b5", "µ")
    if u in _UNIT_TO_UM:
        return _UNIT_TO_UM[u]
    warnings.warn(f"{path}: unknown length unit {unit!r} in the metadata; voxel size ignored",
                  VolumeMetadataWarning, stacklevel=3)
    return None


def _read_tiff(path: Path, time):
    import tifffile

    with tifffile.TiffFile(path) as tif:
        series = tif.series[0]
        axes = series.axes.upper()
        meta: dict = {"format": "tiff"}
        vs = None
        if tif.is_ome and tif.ome_metadata:
            meta["format"] = "ome-tiff"
            vs = _ome_tiff_voxel_size(tif.ome_metadata, path)
        elif tif.is_imagej:
            meta["format"] = "imagej-tiff"
            vs = _imagej_voxel_size(tif, path)
        if meta["format"] == "tiff" or "Q" in axes or "I" in axes:
            # only ImageJ and OME metadata name the axes; tifffile's guesses for other files
            # (S for a short first axis, Q for unknown ones) are not trusted
            axes_out = "ZYX" if len(series.shape) == 3 else None
        else:
            axes_out = axes.replace("S", "C")
        meta["file_axes"] = series.axes
        try:
            arr = tifffile.memmap(path, series=0, mode="r")
            if arr.shape != tuple(series.shape):
                arr = arr.reshape(series.shape)
        except (ValueError, OSError, TypeError):
            arr = series.asarray()
    return arr, axes_out, vs, meta


def _imagej_voxel_size(tif, path):
    ij = tif.imagej_metadata or {}
    page = tif.pages[0]
    unit = ij.get("unit")
    factor = _unit_factor(unit, path) if unit else None
    if factor is None:
        return None
    try:
        xr = page.tags["XResolution"].value
        yr = page.tags["YResolution"].value
        px = xr[1] / xr[0]
        py = yr[1] / yr[0]
    except (KeyError, ZeroDivisionError, TypeError, IndexError):
        return None
    pz = float(ij.get("spacing", 1.0))
    return _check_triple((pz * factor, py * factor, px * factor), "voxel_size", True)


def _ome_tiff_voxel_size(xml: str, path):
    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return None
    pixels = None
    for el in root.iter():
        if el.tag.endswith("Pixels"):
            pixels = el
            break
    if pixels is None:
        return None
    out = []
    for a in "ZYX":
        val = pixels.get(f"PhysicalSize{a}")
        if val is None:
            if a == "Z" and int(pixels.get("SizeZ", "1")) == 1:
                val = "1"
            else:
                return None
        factor = _unit_factor(pixels.get(f"PhysicalSize{a}Unit", "µm"), path)
        if factor is None:
            return None
        out.append(float(val) * factor)
    return _check_triple(out, "voxel_size", True)


def _default_dataset(names: list[str], path: Path, what: str, prefer: str | None = None) -> str:
    """The dataset to read when none is named: ``prefer`` if present (ilastik's
    ``exported_data``), else the only one; several give an error listing them."""
    if prefer is not None and prefer in names:
        return prefer
    if len(names) == 1:
        return names[0]
    raise VolumeFormatError(
        f"{path}: holds {len(names)} {what} ({', '.join(names[:8])}); choose one with "
        f"dataset=NAME (--dataset)")


def _read_hdf5(path: Path, dataset):
    import h5py

    with h5py.File(path, "r") as f:
        names: list[str] = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        if dataset is None:
            dataset = _default_dataset(names, path, "datasets", prefer="exported_data")
        if dataset not in f or not isinstance(f[dataset], h5py.Dataset):
            raise VolumeFormatError(
                f"{path}: no dataset {dataset!r} (datasets: {', '.join(names[:8])})")
        ds = f[dataset]
        axes = None
        vs = None
        meta: dict = {"format": "hdf5", "dataset": dataset}
        tags = ds.attrs.get("axistags")
        if tags is not None:
            try:
                info = json.loads(tags if isinstance(tags, str) else tags.decode())
                keys = [a["key"].upper() for a in info["axes"]]
                axes = "".join("C" if k in ("C", "S") else k for k in keys)
                res = {a["key"].upper(): float(a.get("resolution", 0) or 0) for a in info["axes"]}
                if all(res.get(k, 0) > 0 for k in "ZYX"):
                    vs = (res["Z"], res["Y"], res["X"])
            except (ValueError, KeyError, TypeError, AttributeError):
                axes = None
        esu = ds.attrs.get("element_size_um")
        if esu is not None and vs is None:
            esu = np.asarray(esu, dtype=np.float64).ravel()
            if esu.size >= 3:
                vs = tuple(esu[-3:])
        arr = ds[()]
    return arr, axes, (None if vs is None else _check_triple(vs, "voxel_size", True)), meta


def _read_zarr(path: Path, dataset):
    import zarr

    node = zarr.open(str(path), mode="r")
    meta: dict = {"format": "zarr"}
    axes = None
    vs = None
    if isinstance(node, zarr.Group):
        attrs = dict(node.attrs)
        ome = attrs.get("ome", attrs)
        ms = ome.get("multiscales")
        if ms:
            meta["format"] = "ome-zarr"
            m0 = ms[0]
            datasets = m0.get("datasets", [])
            level = None
            if dataset is None:
                level = datasets[0] if datasets else None
                dataset = level["path"] if level else None
            else:
                level = next((d for d in datasets if d.get("path") == dataset), None)
            ax_info = m0.get("axes")
            if ax_info:
                letters = [(a["name"] if isinstance(a, dict) else str(a)).upper() for a in ax_info]
                axes = "".join("C" if k in ("C", "S") else k for k in letters)
                scale = None
                for tr in (level or {}).get("coordinateTransformations", []) + \
                        m0.get("coordinateTransformations", []):
                    if tr.get("type") == "scale":
                        s = np.asarray(tr["scale"], dtype=np.float64)
                        scale = s if scale is None else scale * s
                if scale is not None and len(scale) == len(axes):
                    out = []
                    for a in "ZYX":
                        i = axes.find(a)
                        if i < 0:
                            break
                        unit = ax_info[i].get("unit", "micrometer") if isinstance(
                            ax_info[i], dict) else "micrometer"
                        factor = _unit_factor(unit, path)
                        if factor is None:
                            break
                        out.append(scale[i] * factor)
                    if len(out) == 3:
                        vs = tuple(out)
        if dataset is None:
            dataset = _default_dataset([k for k, _ in node.arrays()], path, "Zarr arrays")
        try:
            arr = node[dataset]
        except KeyError as exc:
            raise VolumeFormatError(f"{path}: no array {dataset!r} in the Zarr group") from exc
        meta["dataset"] = dataset
    else:
        arr = node
    if axes is None:
        aattrs = dict(arr.attrs)
        names = aattrs.get("_ARRAY_DIMENSIONS") or getattr(arr.metadata, "dimension_names", None)
        if names and all(n for n in names):
            axes = "".join(str(n).upper()[:1] for n in names)
        esu = aattrs.get("element_size_um") or aattrs.get("voxel_size")
        if esu is not None and vs is None:
            esu = np.asarray(esu, dtype=np.float64).ravel()
            if esu.size >= 3:
                vs = tuple(esu[-3:])
    return arr, axes, (None if vs is None else _check_triple(vs, "voxel_size", True)), meta


# ----------------------------------------------------------------------------- processing
def normalize_quantiles(volume: Volume, quantiles: tuple[float, float] = (0.01, 0.99),
                        limits: np.ndarray | None = None, clip: bool = True,
                        ) -> tuple[Volume, np.ndarray]:
    """Rescale each channel so that its low/high quantiles map to 0 and 1.

    Parameters
    ----------
    volume : Volume
    quantiles : (2,) float
        Lower and upper quantile in [0, 1].
    limits : (c, 2) float, optional
        Intensities that map to 0 and 1 per channel, e.g. from an earlier frame of the movie;
        when given, ``quantiles`` are not computed, so all frames share one scale.
    clip : bool
        Clip the result to [0, 1].

    Returns
    -------
    normalized : Volume
        float32 data ``(v - low) / (high - low)``.
    limits : (c, 2) float64
        The (low, high) intensities used, to pass to the next frame.
    """
    q = np.asarray(quantiles, dtype=np.float64)
    if q.shape != (2,) or not (0 <= q[0] < q[1] <= 1):
        raise ValueError(f"quantiles must be two increasing numbers in [0, 1], got {quantiles!r}")
    data = volume.data
    if limits is None:
        limits = np.empty((volume.n_channels, 2))
        for c in range(volume.n_channels):
            ch = data[c]
            finite = ch[np.isfinite(ch)] if np.issubdtype(ch.dtype, np.floating) else ch
            limits[c] = np.quantile(finite, q) if finite.size else (0.0, 1.0)
    limits = np.asarray(limits, dtype=np.float64)
    if limits.shape != (volume.n_channels, 2):
        raise ValueError(f"limits must have shape ({volume.n_channels}, 2), got {limits.shape}")
    out = np.empty(data.shape, dtype=np.float32)
    for c in range(volume.n_channels):
        lo, hi = limits[c]
        scale = 1.0 / (hi - lo) if hi > lo else 1.0
        np.subtract(data[c], np.float32(lo), out=out[c], dtype=np.float32, casting="unsafe")
        out[c] *= np.float32(scale)
    if clip:
        np.clip(out, 0.0, 1.0, out=out)
    meta = dict(volume.metadata, normalized_limits=limits.tolist())
    return volume.replace(data=out, metadata=meta), limits


def subsample(volume: Volume, factor: int | Sequence[int]) -> Volume:
    """Block-mean downsampling by integer factors along (z, y, x).

    Trailing voxels that do not fill a whole block are dropped. The voxel size grows by the
    factor and the origin moves to the centre of the first block, so that positions in µm
    still index the same place: ``index = (position - origin) / voxel_size``.

    Parameters
    ----------
    volume : Volume
    factor : int or (3,) int
        Block size along (z, y, x), each >= 1.

    Returns
    -------
    Volume
        float32 data of shape (c, z // fz, y // fy, x // fx).
    """
    f = np.asarray(factor, dtype=np.int64).reshape(-1)
    if f.size == 1:
        f = np.repeat(f, 3)
    if f.size != 3 or np.any(f < 1):
        raise ValueError(f"subsample factor must be a positive integer or three, got {factor!r}")
    c = volume.n_channels
    n = np.asarray(volume.shape) // f
    if np.any(n == 0):
        raise ValueError(f"subsample factor {tuple(f)} is larger than the volume {volume.shape}")
    crop = volume.data[:, : n[0] * f[0], : n[1] * f[1], : n[2] * f[2]]
    blocks = crop.reshape(c, n[0], f[0], n[1], f[1], n[2], f[2])
    data = blocks.mean(axis=(2, 4, 6), dtype=np.float64).astype(np.float32)
    vs = np.asarray(volume.voxel_size)
    origin = np.asarray(volume.origin) + (f - 1) / 2.0 * vs
    meta = dict(volume.metadata, subsampled=[int(x) for x in f])
    return volume.replace(data=data, voxel_size=tuple(vs * f), origin=tuple(origin), metadata=meta)
