"""Synthetic time-lapse movies with ground truth: shapes, known deformations, volumes, metrics.

A synthetic movie starts from a fine *reference* surface in its rest configuration (sphere,
ellipsoid, open cylinder, plane patch, or any given mesh). A *material point* is a point of that
surface, stored as (face, barycentric coordinates) on the reference mesh. At frame ``t`` every
reference vertex is moved by a known deformation (rigid motion, growth, bending, constriction;
composable), which gives the deformed reference ``R_t`` with the same connectivity; a material
point at frame ``t`` lies at the same face and barycentrics of ``R_t``. Each frame's surface mesh
is ``R_t`` remeshed independently (isotropic remeshing with a frame-specific target length), so
frames share no vertices and no connectivity, as segmented meshes of real data would.

A fluorescent pattern is attached to material points and rendered into one volume per frame:

* channel ``"spots"``: small blobs like nuclei at random, well-separated material points;
* channel ``"stripes"``: a thin fluorescent sheet on the surface, modulated by stripes of the rest
  configuration's long-axis coordinate.

Rendering splats material samples trilinearly into the voxel grid (anisotropic voxels), blurs
with a Gaussian point spread function (wider along z), adds a background and Gaussian noise.

Ground truth: :meth:`SyntheticMovie.ground_truth_map` sends points on frame ``s`` to their
material twins on frame ``t``; :func:`correspondence_error` measures, in µm, how far wrapped mesh
vertices are from where the material they carry has really moved; :func:`uv_drift` measures, in
pixels of a projection grid, how far the pattern drifts in UV between frames.

Conventions (see DESIGN.md): coordinates in µm; a mesh coordinate column ``i`` corresponds to
spatial volume axis ``i`` (so voxel index = position / voxel size, per axis); volumes are
(channels, z, y, x) float32 with ``voxel_size`` given in the same axis order; the rest shape's
long axis is the first coordinate.

Layout: this module builds a movie (:func:`synthetic_movie`) and writes it as a movie folder;
the parts live in modules of their own, whose names it re-exports: :mod:`.shapes` (base
surfaces), :mod:`.deformations`, :mod:`.rendering` (material points, remeshing, volumes),
:mod:`.ground_truth` (:class:`SyntheticMovie`) and :mod:`.metrics`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.mesh import Mesh
from .deformations import (  # noqa: F401 - re-exported: the former flat module's names
    PRESETS,
    Bend,
    Constriction,
    Deformation,
    Growth,
    Rigid,
    _compose,
    _rotation_matrix,
    preset,
)
from .ground_truth import SyntheticMovie
from .metrics import (  # noqa: F401 - re-exported
    DriftStats,
    _seam_period,
    correspondence_error,
    uv_drift,
    uv_stretch,
    well_mapped,
)
from .rendering import (
    MaterialPoints,
    _separated_spots,
    remesh,
    render_volume,
    sample_surface,
)
from .shapes import (
    _base_surface,
    cylinder,
    egg,
    ellipsoid,
    icosphere,
    plane_patch,
)

__all__ = [
    "PRESETS",
    "Bend",
    "Constriction",
    "Deformation",
    "DriftStats",
    "Growth",
    "MaterialPoints",
    "Rigid",
    "SyntheticMovie",
    "correspondence_error",
    "cylinder",
    "egg",
    "ellipsoid",
    "icosphere",
    "keyframe_uv",
    "load_ground_truth",
    "plane_patch",
    "preset",
    "render_volume",
    "save_ground_truth",
    "synthetic_movie",
    "uv_drift",
    "uv_stretch",
    "well_mapped",
    "write_synthetic_movie",
]


def synthetic_movie(shape: str | Mesh = "ellipsoid", deformation: str | Sequence[Deformation]
                    = "moderate", n_frames: int = 10, n_vertices: int = 3000,
                    voxel_size: Sequence[float] = (2.0, 1.0, 1.0),
                    channels: Sequence[str] = ("spots", "stripes"), n_spots: int = 250,
                    spot_size: float = 1.2, stripe_period: float = 12.0,
                    psf_sigma: Sequence[float] = (1.6, 0.6, 0.6), noise: float = 0.02,
                    margin: float = 8.0, remeshing: str = "isotropic", render: bool = True,
                    seed: int = 0) -> SyntheticMovie:
    """Generate a synthetic movie with ground truth.

    Parameters
    ----------
    shape : {'sphere', 'ellipsoid', 'cylinder', 'plane'} or Mesh
        The base surface in its rest configuration (a given mesh is centred; its first
        coordinate is taken as the long axis of bends and constrictions). It serves as the fine
        reference, so give a finer mesh than ``n_vertices``.
    deformation : str or sequence of Deformation
        A preset name ('static', 'rigid', 'moderate', 'large') or deformations composed in order.
    n_frames : int
        Number of frames T; frame ``t`` has normalized time ``t / (T - 1)``.
    n_vertices : int
        Approximate vertex count of each frame mesh.
    voxel_size : (3,) float
        Voxel size in µm per axis.
    channels : sequence of {'spots', 'stripes'}
        Channels to render.
    n_spots : int
        Number of spot material points (nuclei-like blobs).
    spot_size : float
        Gaussian sigma in µm of a spot.
    stripe_period : float
        Period in µm (rest configuration, along the long axis) of the stripes channel.
    psf_sigma : (3,) float
        Point spread function sigma in µm per axis.
    noise : float
        Noise standard deviation relative to the peak signal.
    margin : float
        Space in µm between the surfaces (of all frames) and the volume border.
    remeshing : {'isotropic', 'jitter'}
        How each frame is remeshed; see :func:`remesh`.
    render : bool
        Render the volumes (False: meshes and ground truth only).
    seed : int
        Seed of all random choices (spots, remeshing targets, noise).

    Returns
    -------
    SyntheticMovie

    Examples
    --------
    >>> from tissuecarto import synthetic_movie
    >>> from tissuecarto.synthetic.movies import egg
    >>> movie = synthetic_movie(egg(subdivisions=3), "rigid", n_frames=3, n_vertices=300,
    ...                         voxel_size=(2.0, 2.0, 2.0), n_spots=20)
    >>> movie.n_frames, movie.meshes[0].n_vertices > 200, movie.volumes[0].shape[0]
    (3, True, 2)
    >>> movie.channels
    ['spots', 'stripes']
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    for c in channels:
        if c not in ("spots", "stripes"):
            raise ValueError(f"unknown channel {c!r}; choose 'spots' or 'stripes'")
    deformations = preset(deformation) if isinstance(deformation, str) else tuple(deformation)
    rng = np.random.default_rng(seed)
    ref = _base_surface(shape)
    times = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    moved = [_compose(deformations, ref.vertices, float(s)) for s in times]
    lo = np.min([m.min(axis=0) for m in moved], axis=0)
    hi = np.max([m.max(axis=0) for m in moved], axis=0)
    offset = margin - lo
    moved = [m + offset for m in moved]
    vs = np.asarray(voxel_size, dtype=np.float64)
    vol_shape = tuple(math.ceil(x) for x in (hi - lo + 2 * margin) / vs)

    spots = _separated_spots(ref, n_spots, rng)
    meshes = []
    for t in range(n_frames):
        rt = ref.with_vertices(moved[t])
        length = math.sqrt(4.0 * rt.area / (math.sqrt(3.0) * 2.0 * n_vertices))
        length *= 1.0 + 0.08 * rng.uniform(-1.0, 1.0)
        m = remesh(rt, length, remeshing, seed=int(rng.integers(2**31)))
        meshes.append(m.replace(name=f"frame_{t:04d}"))

    volumes = None
    if render:
        density = 3.0 / float(np.min(vs[1:])) ** 2  # sheet samples per µm^2
        sheet = sample_surface(ref, int(ref.area * density), rng)
        x_rest = sheet.positions(ref.vertices, ref.faces)[:, 0]
        stripes_w = 0.5 + 0.5 * np.cos(2 * np.pi * x_rest / stripe_period)
        volumes = []
        for t in range(n_frames):
            src = {}
            for c in channels:
                if c == "spots":
                    src[c] = (spots.positions(moved[t], ref.faces), np.ones(len(spots)),
                              spot_size)
                else:
                    src[c] = (sheet.positions(moved[t], ref.faces), stripes_w, 0.0)
            volumes.append(render_volume(src, vol_shape, vs, psf_sigma, noise=noise,
                                         seed=seed * 1000 + t))
    return SyntheticMovie(meshes=meshes, volumes=volumes, voxel_size=vs, reference=ref,
                          reference_vertices=moved, spots=spots, channels=list(channels),
                          times=times, deformations=deformations, offset=offset)



# --------------------------------------------------------------------------------------------
# Files: a synthetic movie as a movie folder with a TOML, and its ground truth
# --------------------------------------------------------------------------------------------

def keyframe_uv(movie: SyntheticMovie, t: int = 0) -> Mesh:
    """Frame ``t``'s mesh with a UV map suited to the base shape: cylindrical about the long
    (first) axis for ellipsoids and tubes, spherical for spheres, planar for plane patches
    (at ``t = 0`` the frame is in its rest orientation)."""
    from ..maps import uv as uvmod

    mesh = movie.meshes[t]
    kind = movie.reference.name
    if kind == "plane":
        return uvmod.planar_uv(mesh, axis="z")
    if kind == "sphere":
        return uvmod.spherical_uv(mesh, axis="x")
    return uvmod.cylindrical_uv(mesh, axis="x")


def save_ground_truth(movie: SyntheticMovie, path: str | os.PathLike) -> Path:
    """Write the ground truth (reference mesh, its vertices per frame, spots, voxel size,
    offset, times) to an ``.npz`` file, atomically."""
    from ..io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(
            fh, reference_vertices=np.stack(movie.reference_vertices),
            rest_vertices=movie.reference.vertices, faces=movie.reference.faces,
            spot_face=movie.spots.face, spot_bary=movie.spots.bary,
            voxel_size=movie.voxel_size, offset=movie.offset, times=movie.times,
            shape=np.array(movie.reference.name), channels=np.array(movie.channels))
    return path


def load_ground_truth(path: str | os.PathLike,
                      meshes: Sequence[Mesh] | None = None) -> SyntheticMovie:
    """Read a ground truth written by :func:`save_ground_truth` as a :class:`SyntheticMovie`
    (without volumes; ``meshes`` are the frame meshes if given, else the exact deformed
    reference surfaces)."""
    z = np.load(path)
    ref = Mesh(z["rest_vertices"], z["faces"], name=str(z["shape"]))
    moved = list(z["reference_vertices"])
    frames = list(meshes) if meshes is not None else [ref.with_vertices(v) for v in moved]
    return SyntheticMovie(meshes=frames, volumes=None, voxel_size=z["voxel_size"],
                          reference=ref, reference_vertices=moved,
                          spots=MaterialPoints(z["spot_face"], z["spot_bary"]),
                          channels=[str(c) for c in z["channels"]], times=z["times"],
                          deformations=(), offset=z["offset"])


def write_synthetic_movie(folder: str | os.PathLike, regime: str = "shrinkwrap",
                          grid: int = 512, offsets: Sequence[float] = (-1.0, 0.0, 1.0),
                          movie: SyntheticMovie | None = None, dtype: str = "float32",
                          **kwargs) -> Path:
    """Generate (or take) a synthetic movie and write it as a movie folder.

    Writes ``meshes/mesh_{t:04d}.obj``, ``volumes/volume_{t:04d}.tif`` (ImageJ, voxel size in
    the metadata), ``keyframe_0000.obj`` (frame 0 with a UV map from :func:`keyframe_uv`),
    ``ground_truth.npz`` and ``movie.toml`` (output folder ``out``).

    Parameters
    ----------
    folder : path
    regime : str
        The wrapping regime written into the TOML.
    grid : int
        Projection grid of the TOML.
    offsets : sequence of float
        Normal offsets (µm) of the TOML's projection layers.
    movie : SyntheticMovie, optional
        A movie to write; default ``synthetic_movie(**kwargs)``.
    dtype : {'float32', 'uint16'}
        How the run stores its projections (``projection.dtype``).

    Returns
    -------
    Path
        The TOML file.
    """
    from ..io.movie_toml import write_movie_toml

    folder = Path(folder)
    movie = movie if movie is not None else synthetic_movie(**kwargs)
    key = keyframe_uv(movie, 0)
    movie.write(folder, keyframe=key, key_index=0)
    save_ground_truth(movie, folder / "ground_truth.npz")
    return write_movie_toml(
        folder / "movie.toml",
        header="A synthetic movie written by tissuecarto.synthetic (ground truth: "
               "ground_truth.npz)",
        frames={"mesh": "meshes/mesh_{t:04d}.obj", "image": "volumes/volume_{t:04d}.tif",
                "times": [0, movie.n_frames - 1]},
        keyframes=[{"t": 0, "mesh": "keyframe_0000.obj"}],
        wrapping={"regime": regime, "direction": "forward"},
        projection={"grid": int(grid), "offsets": [float(o) for o in offsets],
                    "normalize": "quantiles",
                    "dtype": None if dtype == "float32" else dtype},
        output={"folder": "out"})
