"""Writing projections: ImageJ hyperstack TIFFs (Fiji opens them with the right axes) + JSON.

For a ``prefix`` such as ``out/frame_0001`` :func:`write_projection` writes

- ``out/frame_0001_projection.tif``: the data as an ImageJ hyperstack, axes ``ZCYX`` with the
  normal layers as Z and the channels as C, float32, NaN outside the map. The Z spacing is the
  layer step in µm when the offsets are evenly spaced; the X/Y calibration is the median
  physical size of one UV pixel on the surface (µm), an estimate since a UV map does not have
  one scale everywhere. Each slice is labelled with its offset, and the offsets are in the
  ImageJ ``Info`` property as JSON.
- ``out/frame_0001_positions.tif`` and ``out/frame_0001_normals.tif``: (3, grid, grid) float32
  ImageJ stacks, axes ``CYX`` (the layout of the reference tissue-cartography outputs),
  positions in µm in mesh coordinates.
- ``out/frame_0001_projection.json``: every parameter (grid, offsets, voxel size, order,
  margin, mesh and volume names), the file names, and the package version.

All files are written atomically (temporary file, then rename).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_path, atomic_write_text

__all__ = ["projection_paths", "uv_pixel_size", "write_projection"]


def projection_paths(prefix: str | os.PathLike) -> dict[str, Path]:
    """The files :func:`write_projection` writes for ``prefix``."""
    prefix = Path(prefix)
    stem = prefix.name
    return {
        "projection": prefix.with_name(f"{stem}_projection.tif"),
        "positions": prefix.with_name(f"{stem}_positions.tif"),
        "normals": prefix.with_name(f"{stem}_normals.tif"),
        "json": prefix.with_name(f"{stem}_projection.json"),
    }


def uv_pixel_size(positions: np.ndarray) -> tuple[float, float]:
    """Median physical size (µm) of one UV pixel along rows (y) and columns (x).

    Parameters
    ----------
    positions : (3, n, n) array
        Surface positions per pixel (NaN outside the map).

    Returns
    -------
    (dy, dx) : float
        Median distance in µm between vertically and horizontally adjacent valid pixels; 1.0
        where there are none.
    """
    p = np.asarray(positions, dtype=np.float64)
    dy = np.linalg.norm(np.diff(p, axis=1), axis=0)
    dx = np.linalg.norm(np.diff(p, axis=2), axis=0)
    out = []
    for d in (dy, dx):
        d = d[np.isfinite(d)]
        out.append(float(np.median(d)) if d.size else 1.0)
    return out[0], out[1]


def _imagej_write(path: Path, data: np.ndarray, axes: str, spacing: float, px: tuple[float, float],
                  labels: list[str] | None = None, info: str | None = None) -> Path:
    import tifffile

    meta: dict = {"axes": axes, "unit": "um"}
    if "Z" in axes:
        meta["spacing"] = float(spacing)
    if labels is not None:
        meta["Labels"] = labels
    if info is not None:
        meta["Info"] = info
    finite = data[np.isfinite(data)]
    if finite.size:
        meta["min"], meta["max"] = float(finite.min()), float(finite.max())
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, np.ascontiguousarray(data, dtype=np.float32), imagej=True,
                         resolution=(1.0 / px[1], 1.0 / px[0]), metadata=meta)
    return path


def write_projection(projection, prefix: str | os.PathLike, extra: dict | None = None
                     ) -> dict[str, Path]:
    """Write a :class:`~tissuecarto.projection.Projection` as TIFFs and a JSON sidecar.

    Parameters
    ----------
    projection : Projection
        ``data`` (channels, layers, n, n), ``positions`` and ``normals`` (3, n, n).
    prefix : path
        Output path prefix, e.g. ``out/frame_0001``; folders are created.
    extra : dict, optional
        More JSON-serializable parameters to record (e.g. the command line).

    Returns
    -------
    dict of Path
        ``projection``, ``positions``, ``normals`` and ``json`` paths.
    """
    from .. import __version__

    paths = projection_paths(prefix)
    data = np.asarray(projection.data, dtype=np.float32)
    n_c, n_l = data.shape[:2]
    offsets = np.asarray(projection.offsets, dtype=np.float64)
    steps = np.diff(offsets)
    even = len(offsets) > 1 and np.allclose(steps, steps[0]) and steps[0] > 0
    spacing = float(steps[0]) if even else 1.0
    px = uv_pixel_size(projection.positions)
    labels = [f"offset {o:g} um, channel {c}" for o in offsets for c in range(n_c)]
    info = json.dumps({"normal_offsets_um": offsets.tolist(), "axes": "ZCYX (Z = normal layers)"})
    # ImageJ order is TZCYXS: layers as Z, channels as C
    _imagej_write(paths["projection"], np.moveaxis(data, 1, 0), "ZCYX", spacing, px, labels, info)
    _imagej_write(paths["positions"], np.asarray(projection.positions), "CYX", 1.0, px,
                  ["x0 (um)", "x1 (um)", "x2 (um)"])
    _imagej_write(paths["normals"], np.asarray(projection.normals), "CYX", 1.0, px,
                  ["n0", "n1", "n2"])
    sidecar = {
        "tissuecarto_version": __version__,
        "files": {k: v.name for k, v in paths.items() if k != "json"},
        "projection_axes": "ZCYX",
        "shape": {"channels": int(n_c), "layers": int(n_l), "grid": int(data.shape[-1])},
        "normal_offsets_um": offsets.tolist(),
        "layer_spacing_um": spacing if even else None,
        "voxel_size_um_zyx": [float(v) for v in projection.voxel_size],
        "order": int(projection.order),
        "uv_pixel_size_um_yx": list(px),
        "covered_pixels": int(np.count_nonzero(projection.mask)),
        "uv_grid_convention": "pixel (i, j) samples uv = (j/(n-1), 1 - i/(n-1))",
        "params": _jsonable(dict(projection.params)),
    }
    if extra:
        sidecar["extra"] = _jsonable(extra)
    atomic_write_text(paths["json"], json.dumps(sidecar, indent=2) + "\n")
    return paths


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj
