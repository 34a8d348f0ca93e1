"""A synthetic movie and its ground truth: the frames' meshes and volumes, the deformed
reference surface and the map that sends material points from one frame to another.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh
from .deformations import Deformation
from .rendering import MaterialPoints

__all__ = [
    "SyntheticMovie",
]


@dataclass
class SyntheticMovie:
    """A synthetic movie and its ground truth.

    Attributes
    ----------
    meshes : list of Mesh
        One independently remeshed surface per frame (µm, volume coordinates).
    volumes : list of (C, z, y, x) float32 arrays, or None when not rendered
        One rendered volume per frame.
    voxel_size : (3,) float64
        Voxel size in µm, same axis order as mesh coordinates and volume spatial axes.
    reference : Mesh
        The fine reference surface in rest coordinates (material configuration).
    reference_vertices : list of (n_ref, 3) float64
        The reference vertices moved to each frame (the exact deformed surface ``R_t``).
    spots : MaterialPoints
        The material points carrying the "spots" channel.
    channels : list of str
        Channel names of the volumes.
    times : (T,) float64
        Normalized time ``s`` of each frame in [0, 1].
    deformations : tuple of Deformation
        The deformation applied (composed in order), before the global offset.
    offset : (3,) float64
        Translation that puts every frame inside the volume with a margin.

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto import synthetic_movie
    >>> from tissuecarto.synthetic.movies import egg
    >>> movie = synthetic_movie(egg(subdivisions=3), "rigid", n_frames=2, n_vertices=300,
    ...                         render=False)
    >>> points = movie.meshes[0].vertices[:5]
    >>> material = movie.material_points(points, 0)
    >>> np.allclose(movie.positions(material, 0), points, atol=1e-6)
    True
    >>> movie.positions(material, 1).shape
    (5, 3)
    """

    meshes: list[Mesh]
    volumes: list[np.ndarray] | None
    voxel_size: np.ndarray
    reference: Mesh
    reference_vertices: list[np.ndarray]
    spots: MaterialPoints
    channels: list[str]
    times: np.ndarray
    deformations: tuple[Deformation, ...]
    offset: np.ndarray
    _locators: dict = field(default_factory=dict, repr=False)

    @property
    def n_frames(self) -> int:
        return len(self.meshes)

    @property
    def volume_shape(self) -> tuple[int, int, int] | None:
        return None if not self.volumes else tuple(self.volumes[0].shape[1:])

    def reference_mesh(self, t: int) -> Mesh:
        """The exact deformed reference surface ``R_t`` at frame ``t``."""
        return self.reference.with_vertices(self.reference_vertices[t])

    def _locator(self, t: int) -> SurfaceLocator:
        if t not in self._locators:
            self._locators[t] = SurfaceLocator(self.reference_vertices[t], self.reference.faces)
        return self._locators[t]

    def material_points(self, points: np.ndarray, t: int) -> MaterialPoints:
        """The material points at (or closest to) ``points`` (n, 3) µm on frame ``t``."""
        _, face, _, bary = self._locator(t).query(np.asarray(points, dtype=np.float64))
        return MaterialPoints(np.asarray(face, dtype=np.int64), np.asarray(bary))

    def positions(self, material: MaterialPoints, t: int) -> np.ndarray:
        """(n, 3) positions in µm of material points at frame ``t``."""
        return material.positions(self.reference_vertices[t], self.reference.faces)

    def ground_truth_map(self, points: np.ndarray, s: int, t: int) -> np.ndarray:
        """Map points (n, 3) on the surface of frame ``s`` to their material twins on frame
        ``t`` (µm). Points off the surface are first projected onto it."""
        return self.positions(self.material_points(points, s), t)

    def spot_positions(self, t: int) -> np.ndarray:
        """(n_spots, 3) µm positions of the spot centres at frame ``t``."""
        return self.positions(self.spots, t)

    def write(self, folder: str | os.PathLike, keyframe: Mesh | None = None,
              key_index: int = 0) -> dict:
        """Write meshes (OBJ), volumes (ImageJ TIFF with voxel size) and optionally a keyframe
        mesh into ``folder``; returns the paths written (``meshes``, ``volumes``,
        ``keyframe``). Every file is written atomically."""
        import tifffile

        from ..io import write_mesh
        from ..io.atomic import atomic_path

        folder = Path(folder)
        (folder / "meshes").mkdir(parents=True, exist_ok=True)
        out: dict = {"meshes": [], "volumes": []}
        for t, m in enumerate(self.meshes):
            p = folder / "meshes" / f"mesh_{t:04d}.obj"
            write_mesh(m, p)
            out["meshes"].append(p)
        if self.volumes:
            (folder / "volumes").mkdir(exist_ok=True)
            vz, vy, vx = (float(v) for v in self.voxel_size)
            for t, vol in enumerate(self.volumes):
                p = folder / "volumes" / f"volume_{t:04d}.tif"
                with atomic_path(p) as tmp:
                    # ImageJ hyperstack order (Z, C, Y, X)
                    tifffile.imwrite(tmp, np.ascontiguousarray(vol.transpose(1, 0, 2, 3)),
                                     imagej=True, resolution=(1.0 / vx, 1.0 / vy),
                                     metadata={"spacing": vz, "unit": "um", "axes": "ZCYX"})
                out["volumes"].append(p)
        if keyframe is not None:
            p = folder / f"keyframe_{key_index:04d}.obj"
            write_mesh(keyframe, p)
            out["keyframe"] = p
        return out
