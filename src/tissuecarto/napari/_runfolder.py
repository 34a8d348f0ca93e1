"""Read the output folder of ``tissuecarto movie run`` and projection TIFFs, without napari.

The run folder layout (agreed with the movie pipeline)::

    OUT/run.json                        configuration, version, frames, keyframes
    OUT/meshes/frame_{t:04d}.obj        wrapped mesh per frame (keyframe connectivity and UV)
    OUT/projections/frame_{t:04d}.tif   ImageJ hyperstack (Z=layers, C=channels, Y, X) float32
    OUT/movie.tif, OUT/report.json, ...

``run.json`` lists the frames as objects with the time index (``t``), the frame's own mesh
(``mesh``), its image (``image``) and its voxel size in µm (``voxel_size``, z y x); relative
paths are taken relative to the run folder, then to the folder of the movie's TOML file
(``config_path`` or ``config_dir`` when present). Volumes are read from those paths; they are
not copied into the run folder.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TissuecartoError
from ..io import read_mesh
from ..mesh import Mesh

__all__ = [
    "MovieRun",
    "RunFolderError",
    "read_movie_run",
    "read_projection_tiff",
    "read_volume_file",
]


class RunFolderError(TissuecartoError):
    """A movie run folder or one of its files is missing or malformed."""


class RunFolderWarning(UserWarning):
    """Part of a run folder is missing; the rest is shown."""


_T_KEYS = ("t", "time", "index", "frame")
_MESH_KEYS = ("mesh", "mesh_path", "surface")
_IMAGE_KEYS = ("image", "image_path", "volume", "volume_path")
_VOXEL_KEYS = ("voxel_size", "resolution", "spacing")
_OFFSET_KEYS = ("normal_offsets_um", "offsets")


def _get(d: dict, keys: tuple[str, ...], default=None):
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return default


@dataclass
class MovieRun:
    """The contents of a run folder.

    Attributes
    ----------
    path : Path
        The run folder.
    config : dict
        ``run.json`` as read.
    times : list of int
        Time index of each frame, in order.
    wrapped : list of Mesh
        The wrapped mesh of each frame (``meshes/frame_{t:04d}.obj``): the keyframe's
        connectivity and UV map, or a refinement of them where a wrap subdivided triangles.
    keyframe_times : list of int
        Time indices of the keyframes.
    voxel_size : (3,) float
        µm per voxel (z, y, x) of the first frame with one (ones if none is given).
    image_paths, mesh_paths : list of Path or None
        Each frame's volume and own surface, from ``run.json`` (None where absent).
    projections : (T, C, L, Y, X) float32 or None
        The projections, NaN outside the UV layout.
    projection_meta : dict
        ``scale`` (layer step, row and column step), ``offsets`` (µm), ``channels``.
    """

    path: Path
    config: dict
    times: list[int]
    wrapped: list[Mesh]
    keyframe_times: list[int] = field(default_factory=list)
    voxel_size: np.ndarray = field(default_factory=lambda: np.ones(3))
    image_paths: list[Path | None] = field(default_factory=list)
    mesh_paths: list[Path | None] = field(default_factory=list)
    projections: np.ndarray | None = None
    projection_meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def keyframe(self) -> Mesh:
        """The wrapped mesh of the first keyframe (the first frame if none is listed)."""
        if self.keyframe_times and self.keyframe_times[0] in self.times:
            return self.wrapped[self.times.index(self.keyframe_times[0])]
        return self.wrapped[0]

    def target(self, i: int) -> Mesh | None:
        """Frame ``i``'s own surface (the mesh the keyframe was wrapped onto), or None."""
        p = self.mesh_paths[i] if i < len(self.mesh_paths) else None
        if p is None or not p.exists():
            return None
        return read_mesh(p)

    def volumes(self, lazy: bool = True):
        """The volumes stacked over time: (T, C, Z, Y, X), lazily (dask) where dask is installed.

        Raises
        ------
        RunFolderError
            If a frame has no image path, a file is missing, or frames differ in shape.
        """
        missing = [t for t, p in zip(self.times, self.image_paths) if p is None or not p.exists()]
        if missing:
            raise RunFolderError(f"{self.path / 'run.json'}: no image file for frames {missing}")
        first = read_volume_file(self.image_paths[0], self.voxel_size)
        try:
            import dask
            import dask.array as da
        except ImportError:
            lazy = False
        if not lazy:
            vols = [first] + [read_volume_file(p, self.voxel_size) for p in self.image_paths[1:]]
            shapes = {v.shape for v in vols}
            if len(shapes) > 1:
                raise RunFolderError(f"{self.path}: frame volumes differ in shape: {shapes}")
            return np.stack(vols)
        parts = [da.from_array(first, chunks=first.shape)]
        for p in self.image_paths[1:]:
            d = dask.delayed(read_volume_file)(p, self.voxel_size)
            parts.append(da.from_delayed(d, shape=first.shape, dtype=first.dtype))
        return da.stack(parts)


def _resolve(p, bases: list[Path]) -> Path | None:
    if p is None:
        return None
    p = Path(os.path.expanduser(str(p)))
    if p.is_absolute():
        return p
    for b in bases:
        if (b / p).exists():
            return b / p
    return bases[0] / p


def read_movie_run(path: str | os.PathLike, projections: bool = True) -> MovieRun:
    """Read a run folder written by ``tissuecarto movie run``.

    Parameters
    ----------
    path : path-like
        The output folder (holding ``run.json``), or the ``run.json`` file itself.
    projections : bool
        Read ``projections/frame_*.tif`` too.

    Returns
    -------
    MovieRun

    Raises
    ------
    RunFolderError
        If ``run.json`` is missing or malformed, or a listed frame has no wrapped mesh.
    """
    path = Path(path)
    if path.is_file() and path.name == "run.json":
        path = path.parent
    cfg_file = path / "run.json"
    if not cfg_file.exists():
        raise RunFolderError(f"{path}: not a movie run folder (no run.json)")
    try:
        cfg = json.loads(cfg_file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{cfg_file}: cannot read run.json: {exc}") from None
    frames = cfg.get("frames")
    if not isinstance(frames, list) or not frames:
        raise RunFolderError(f"{cfg_file}: 'frames' must be a non-empty list")
    bases = [path]
    for key in ("config_dir", "config_path", "config_file"):
        if isinstance(cfg.get(key), str):
            b = Path(cfg[key])
            bases.append(b if key == "config_dir" else b.parent)
    times: list[int] = []
    image_paths: list[Path | None] = []
    mesh_paths: list[Path | None] = []
    voxel = None
    for i, fr in enumerate(frames):
        if isinstance(fr, (int, np.integer)):
            fr = {"t": int(fr)}
        if not isinstance(fr, dict):
            raise RunFolderError(f"{cfg_file}: frames[{i}] must be an object, got {fr!r}")
        t = _get(fr, _T_KEYS)
        if not isinstance(t, (int, float)) or int(t) != t:
            raise RunFolderError(f"{cfg_file}: frames[{i}] needs an integer time index 't'")
        times.append(int(t))
        image_paths.append(_resolve(_get(fr, _IMAGE_KEYS), bases))
        mesh_paths.append(_resolve(_get(fr, _MESH_KEYS), bases))
        vs = _get(fr, _VOXEL_KEYS)
        if vs is not None and voxel is None:
            vs = np.asarray(vs, dtype=np.float64).reshape(-1)
            if vs.size == 1:
                vs = np.repeat(vs, 3)
            if vs.shape != (3,) or np.any(vs <= 0):
                raise RunFolderError(f"{cfg_file}: frames[{i}].voxel_size must be 3 positive "
                                     f"numbers (z, y, x) in µm, got {fr.get('voxel_size')!r}")
            voxel = vs
    if voxel is None:
        vs = _get(cfg, _VOXEL_KEYS) or _get(cfg.get("config", {}) or {}, _VOXEL_KEYS)
        voxel = np.ones(3) if vs is None else np.broadcast_to(
            np.asarray(vs, dtype=np.float64).reshape(-1), (3,)).copy()
    keys = []
    for k in cfg.get("keyframes", []) or []:
        kt = _get(k, _T_KEYS) if isinstance(k, dict) else k
        if isinstance(kt, (int, float)):
            keys.append(int(kt))
    wrapped = []
    for t in times:
        f = path / "meshes" / f"frame_{t:04d}.obj"
        if not f.exists():
            raise RunFolderError(f"{path}: frame {t} is listed in run.json but {f} is missing")
        wrapped.append(read_mesh(f).replace(name=f"frame_{t:04d}"))
    run = MovieRun(path, cfg, times, wrapped, keys, voxel, image_paths, mesh_paths)
    if projections:
        files = [path / "projections" / f"frame_{t:04d}.tif" for t in times]
        have = [f.exists() for f in files]
        if all(have):
            stack, metas = [], []
            for f in files:
                d, meta = read_projection_tiff(f)
                stack.append(d)
                metas.append(meta)
            if len({d.shape for d in stack}) > 1:
                raise RunFolderError(f"{path}/projections: frames differ in shape")
            run.projections = np.stack(stack)
            run.projection_meta = metas[0]
        elif any(have):
            warnings.warn(f"{path}/projections: only {sum(have)} of {len(files)} frames have a "
                          "projection; projections not shown", RunFolderWarning, stacklevel=2)
    return run


def _imagej_scale(tf) -> tuple[np.ndarray, str]:
    """(z, y, x) pixel size and unit from an ImageJ TIFF's tags and metadata."""
    page = tf.pages[0]
    scale = np.ones(3)
    ij = tf.imagej_metadata or {}
    for i, tag in ((1, "YResolution"), (2, "XResolution")):
        t = page.tags.get(tag)
        if t is not None:
            num, den = t.value
            if num:
                scale[i] = den / num
    if "spacing" in ij:
        scale[0] = float(ij["spacing"])
    return scale, str(ij.get("unit", ""))


def read_projection_tiff(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read a projection TIFF (ImageJ hyperstack, Z=layers, C=channels, Y, X).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    data : (C, L, Y, X) float32
        The package's projection order (channels, layers, rows, cols).
    meta : dict
        ``scale`` (layer step, row step, column step; µm from the file's calibration),
        ``unit``, ``offsets`` (µm, from the JSON sidecar ``<stem>.json`` or the ImageJ
        metadata, else None), ``sidecar`` (the sidecar dict or None), ``axes`` (file axes).

    Raises
    ------
    RunFolderError
        If the file cannot be read or has axes other than Z, C, Y, X (and T of size 1).
    """
    import tifffile

    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tf:
            series = tf.series[0]
            axes = series.axes.upper()
            data = series.asarray()
            scale, unit = _imagej_scale(tf)
            ij = dict(tf.imagej_metadata or {})
    except (OSError, ValueError, KeyError, IndexError, tifffile.TiffFileError) as exc:
        raise RunFolderError(f"{path}: cannot read projection TIFF: {exc}") from None
    axes = axes.replace("S", "C")
    for a in axes:
        if a not in "TZCYXQI":
            raise RunFolderError(f"{path}: unexpected axis {a!r} in {axes!r}")
    axes = axes.replace("Q", "Z").replace("I", "Z")
    if "T" in axes:
        ti = axes.index("T")
        if data.shape[ti] != 1:
            raise RunFolderError(f"{path}: a projection has no time axis (got {axes!r} with "
                                 f"{data.shape[ti]} frames); open movie.tif as an image")
        data = np.take(data, 0, axis=ti)
        axes = axes.replace("T", "")
    for a in "CZ":
        if a not in axes:
            data = data[None]
            axes = a + axes
    if sorted(axes) != sorted("CZYX") or len(axes) != 4:
        raise RunFolderError(f"{path}: cannot read axes {axes!r} as Z, C, Y, X")
    data = np.transpose(data, [axes.index(a) for a in "CZYX"]).astype(np.float32, copy=False)
    sidecar = None
    side = path.with_suffix(".json")
    if side.exists():
        try:
            sidecar = json.loads(side.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            warnings.warn(f"{side}: unreadable sidecar ({exc}); using the TIFF's calibration",
                          RunFolderWarning, stacklevel=2)
    offsets = None
    info = {}
    if isinstance(ij.get("Info"), str):  # write_projection puts the offsets there as JSON
        try:
            info = json.loads(ij["Info"])
        except json.JSONDecodeError:
            info = {}
    sources = (sidecar or {}, (sidecar or {}).get("params", {}) or {}, info, ij)
    for src in sources:
        if not isinstance(src, dict):
            continue
        off = next((src[k] for k in _OFFSET_KEYS if src.get(k) is not None), None)
        if off is not None:
            if isinstance(off, str):
                off = [float(x) for x in off.replace(",", " ").split()]
            offsets = np.asarray(off, dtype=np.float64).reshape(-1)
            break
    if offsets is not None and len(offsets) == data.shape[1] and len(offsets) > 1:
        steps = np.diff(offsets)
        if np.allclose(steps, steps[0]) and steps[0] > 0:
            scale[0] = steps[0]
    return data, {"scale": scale, "unit": unit, "offsets": offsets, "sidecar": sidecar,
                  "axes": axes}


def _reader_for_volumes() -> Callable[..., Any] | None:
    try:
        from ..io import volumes  # engineer A's module, when it exists
    except ImportError:
        return None
    return getattr(volumes, "read_volume", None)


def read_volume_file(path: str | os.PathLike, voxel_size=None) -> np.ndarray:
    """One frame's volume as (C, Z, Y, X) float32.

    Uses :func:`tissuecarto.io.volumes.read_volume` where the package has it (TIFF, HDF5,
    Zarr); otherwise reads TIFF with tifffile (ZYX, CZYX or ImageJ ZCYX).
    """
    path = Path(path)
    reader = _reader_for_volumes()
    if reader is not None:
        try:
            res = reader(path, voxel_size=None if voxel_size is None else tuple(voxel_size))
        except TypeError:
            res = reader(path)
        data = getattr(res, "data", res[0] if isinstance(res, tuple) else res)
        data = np.asarray(data, dtype=np.float32)
    else:
        import tifffile

        try:
            with tifffile.TiffFile(path) as tf:
                series = tf.series[0]
                axes = series.axes.upper()
                data = series.asarray()
        except (OSError, ValueError, IndexError, tifffile.TiffFileError) as exc:
            raise RunFolderError(f"{path}: cannot read volume: {exc}") from None
        if "C" in axes and len(axes) == data.ndim:
            data = np.moveaxis(data, axes.index("C"), 0)
        data = np.asarray(data, dtype=np.float32)
    if data.ndim == 3:
        data = data[None]
    if data.ndim != 4:
        raise RunFolderError(f"{path}: a volume must be (z, y, x) or (c, z, y, x), got shape "
                             f"{data.shape}")
    return data
