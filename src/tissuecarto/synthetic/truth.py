"""Truth movies from a real volume: known motions with closed-form inverses, real pattern.

A *truth movie* starts from one real volume (e.g. the published embryo stack
``embryo_tiny.tif``, 4.2 µm voxels) taken as frame 0. Frame ``t`` is the same tissue moved by
a known map ``phi_t`` (µm to µm, volume coordinates): the volume is sampled by *pulling back*
through the closed-form inverse, ``V_t(x) = V_0(phi_t^{-1}(x))`` (cubic spline), so every
voxel of frame ``t`` shows the material that ``phi_t`` carried there. Each frame's target mesh
is segmented from its own volume (:func:`tissuecarto.segmentation.segment_frame`, what
``tissuecarto segment`` runs) and remeshed independently with a frame-specific edge length;
some frames can be left with holes. The keyframe is frame 0's mesh with a cylindrical UV map
about the long axis (what ``tissuecarto uv --method cylindrical`` writes).

The truth: a keyframe vertex is a material point ``X`` of frame 0. In frame ``t`` it is at
``phi_t(X)``. The *true material error* of a wrapped mesh is the distance between each of its
vertices and the forward image of the keyframe vertex it carries
(:meth:`TruthMovie.material_error`), a measure of sliding along the surface as well as off it
(not the distance to the surface).

Motions (:class:`Roll`, :class:`Turn`, :class:`Shift`, :class:`Growth`, :class:`Constrict`,
:class:`Bend`) act on coordinates centred on the tissue's centroid; each is linear in the
normalized time ``s`` in [0, 1] and has an exact inverse. :data:`KINDS` names the movies of the
truth suite: ``roll`` and ``turn`` (rigid), ``bend`` (a bend up to 60° with a 35 % waist, a
1°/frame roll and a small drift) and ``growth`` (anisotropic).

Conventions: mesh column ``i`` is volume axis ``i`` (z, y, x), coordinates in µm; the long axis
of the tissue is ``long_axis`` (1 = y for the embryo).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh

__all__ = [
    "KINDS",
    "Bend",
    "Constrict",
    "Growth",
    "Roll",
    "Shift",
    "TruthMovie",
    "Turn",
    "cut_holes",
    "load_embryo",
    "load_organoid",
    "truth_movie",
    "write_truth_movie",
]

EMBRYO = "embryo_tiny.tif"
EMBRYO_VOXEL_UM = 4.2
ORGANOID = "organoid_small.tif"


# --------------------------------------------------------------------------------------------
# Motions with closed-form inverses (centred coordinates, µm)
# --------------------------------------------------------------------------------------------

def _plane_rotation(q: np.ndarray, i: int, j: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = q.copy()
    out[:, i] = c * q[:, i] - s * q[:, j]
    out[:, j] = s * q[:, i] + c * q[:, j]
    return out


@dataclass(frozen=True)
class _PlaneRotation:
    """Rotation by ``degrees * s`` in the plane of columns (i, j)."""

    degrees: float
    i: int
    j: int

    def forward(self, q: np.ndarray, s: float) -> np.ndarray:
        return _plane_rotation(q, self.i, self.j, math.radians(self.degrees) * s)

    def inverse(self, q: np.ndarray, s: float) -> np.ndarray:
        return _plane_rotation(q, self.i, self.j, -math.radians(self.degrees) * s)


def Roll(degrees: float, long_axis: int = 1) -> _PlaneRotation:
    """A roll about the long axis by ``degrees`` at ``s = 1`` (rotation of the cross-section).

    Examples
    --------
    >>> import numpy as np
    >>> r = Roll(90.0)
    >>> np.round(r.forward(np.array([[1.0, 0.0, 0.0]]), 1.0), 6)
    array([[0., 0., 1.]])
    """
    i, j = [a for a in range(3) if a != long_axis]
    return _PlaneRotation(float(degrees), i, j)


def Turn(degrees: float) -> _PlaneRotation:
    """A turn in the image plane (y, x), about the z axis, by ``degrees`` at ``s = 1``."""
    return _PlaneRotation(float(degrees), 1, 2)


@dataclass(frozen=True)
class Shift:
    """A translation (µm, (z, y, x)) reached at ``s = 1``."""

    um: tuple[float, float, float]

    def forward(self, q, s):
        return q + s * np.asarray(self.um, dtype=np.float64)

    def inverse(self, q, s):
        return q - s * np.asarray(self.um, dtype=np.float64)


@dataclass(frozen=True)
class Growth:
    """Anisotropic growth: column ``i`` scaled by ``1 + (factors[i] - 1) s`` about the centre."""

    factors: tuple[float, float, float]

    def _f(self, s):
        return 1.0 + (np.asarray(self.factors, dtype=np.float64) - 1.0) * s

    def forward(self, q, s):
        return q * self._f(s)

    def inverse(self, q, s):
        return q / self._f(s)


@dataclass(frozen=True)
class Constrict:
    """A waist: the distance from the long axis scaled by
    ``1 - depth s exp(-(a - position)^2 / 2 width^2)``, ``a`` the long-axis coordinate (µm).
    ``a`` is unchanged, so the inverse divides by the same factor."""

    depth: float
    width: float
    position: float = 0.0
    long_axis: int = 1

    def _f(self, a, s):
        return 1.0 - self.depth * s * np.exp(-0.5 * ((a - self.position) / self.width) ** 2)

    def forward(self, q, s):
        f = self._f(q[:, self.long_axis], s)
        out = q * f[:, None]
        out[:, self.long_axis] = q[:, self.long_axis]
        return out

    def inverse(self, q, s):
        f = self._f(q[:, self.long_axis], s)
        out = q / f[:, None]
        out[:, self.long_axis] = q[:, self.long_axis]
        return out


@dataclass(frozen=True)
class Bend:
    """Bend the long axis into a circular arc in the plane of (long_axis, toward): the arc
    turns by ``degrees * s`` over ``length`` µm (curvature ``k = radians / length``), arc length
    along the axis is kept and the centre stays fixed. Inverse: polar coordinates about the
    centre of curvature ``(0, 1/k)``."""

    degrees: float
    length: float
    long_axis: int = 1
    toward: int = 2

    def _k(self, s):
        return math.radians(self.degrees) * s / self.length

    def forward(self, q, s):
        k = self._k(s)
        a, b = q[:, self.long_axis], q[:, self.toward]
        th = k * a
        sk = a * np.sinc(th / np.pi)  # sin(th) / k, exact as k -> 0
        ck = a * np.sin(th / 2) * np.sinc(th / (2 * np.pi))  # (1 - cos th) / k
        out = q.copy()
        out[:, self.long_axis] = sk - b * np.sin(th)
        out[:, self.toward] = ck + b * np.cos(th)
        return out

    def inverse(self, q, s):
        k = self._k(s)
        if k == 0.0:
            return q.copy()
        big_a, big_b = q[:, self.long_axis], q[:, self.toward]
        rho = np.hypot(big_a, 1.0 / k - big_b)
        th = np.arctan2(big_a, 1.0 / k - big_b)
        out = q.copy()
        out[:, self.long_axis] = th / k
        out[:, self.toward] = 1.0 / k - rho
        return out


def _forward(steps: Sequence, q: np.ndarray, s: float) -> np.ndarray:
    for step in steps:
        q = step.forward(q, s)
    return q


def _inverse(steps: Sequence, q: np.ndarray, s: float) -> np.ndarray:
    for step in reversed(steps):
        q = step.inverse(q, s)
    return q


# --------------------------------------------------------------------------------------------
# Movies
# --------------------------------------------------------------------------------------------

#: The truth suite's movies: name -> description (see :func:`truth_movie`).
KINDS: dict[str, str] = {
    "roll": "rigid: a roll about the long axis, `rate` degrees a frame",
    "turn": "rigid: a turn in the image plane, `rate` degrees a frame",
    "bend": "non-rigid: a bend to 60° and a 35 % waist at the last frame, a 1°/frame roll "
            "and a small drift",
    "growth": "anisotropic growth: the long axis +3 %, the cross-section +1 % a frame",
}


def _steps(kind: str, n_frames: int, rate: float, length: float) -> tuple:
    span = max(n_frames - 1, 1)  # s = t / span
    if kind == "roll":
        return (Roll(rate * span),)
    if kind == "turn":
        return (Turn(rate * span),)
    if kind == "bend":
        return (Constrict(0.35, 0.12 * length), Bend(60.0, length), Roll(1.0 * span),
                Shift((0.0, 0.5 * span, 0.3 * span)))
    if kind == "growth":
        return (Growth((1.0 + 0.01 * span, 1.0 + 0.03 * span, 1.0 + 0.01 * span)),)
    raise ValueError(f"unknown truth movie kind {kind!r}; choose from {sorted(KINDS)}")


def load_embryo(folder: str | os.PathLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The published embryo stack as float32 (z, y, x) and its voxel size (3,) µm.

    Looked up in ``folder`` or, by default, ``$TISSUECARTO_REAL_DATA`` or the repository's
    ``../shared/data/real``. Raises FileNotFoundError when absent.
    """
    import tifffile

    path = Path(folder) / EMBRYO if folder is not None else _real_data() / EMBRYO
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the embryo stack is not there (see "
                                "shared/data/real/README.md)")
    return (tifffile.imread(path).astype(np.float32),
            np.full(3, EMBRYO_VOXEL_UM, dtype=np.float64))


def load_organoid(folder: str | os.PathLike | None = None, channel: int = 1,
                  z_step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The published organoid stack, one channel as float32 (z, y, x), and its voxel size.

    ``organoid_small.tif`` is an ImageJ hyperstack (z, c, y, x) = (31, 2, 114, 114): channel 0
    DAPI, channel 1 beta-catenin (cell outlines, the default), 3.41 µm pixels and 3.34 µm
    planes, read from the file's own calibration. ``z_step`` keeps every ``z_step``-th plane,
    so that the voxels are anisotropic as in a light-sheet or a fast confocal movie (2: 6.7
    µm planes against 3.4 µm pixels). Looked up like :func:`load_embryo`.

    Returns
    -------
    volume : (z, y, x) float32
    voxel_size : (3,) float64
        µm, (z, y, x).
    """
    import tifffile

    path = Path(folder) / ORGANOID if folder is not None else _real_data() / ORGANOID
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the organoid stack is not there (see "
                                "shared/data/real/README.md)")
    with tifffile.TiffFile(path) as tif:
        data = tif.asarray()
        spacing = float(tif.imagej_metadata["spacing"])
        xres = tif.pages[0].tags["XResolution"].value
        yres = tif.pages[0].tags["YResolution"].value
    vs = np.array([spacing * z_step, yres[1] / yres[0], xres[1] / xres[0]], dtype=np.float64)
    return np.ascontiguousarray(data[::z_step, channel], dtype=np.float32), vs


def _real_data() -> Path:
    env = os.environ.get("TISSUECARTO_REAL_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3].parent / "shared" / "data" / "real"


def cut_holes(mesh: Mesh, n_holes: int, radius: float, rng: np.random.Generator) -> Mesh:
    """Remove the faces within ``radius`` µm of ``n_holes`` random vertices (far apart).

    Returns the mesh with holes (unreferenced vertices dropped), named like ``mesh``.
    """
    if n_holes <= 0:
        return mesh
    v = mesh.vertices
    centres: list[int] = []
    for _ in range(20 * n_holes):
        c = int(rng.integers(mesh.n_vertices))
        if all(np.linalg.norm(v[c] - v[o]) > 6 * radius for o in centres):
            centres.append(c)
        if len(centres) == n_holes:
            break
    fc = v[mesh.faces].mean(axis=1)
    drop = np.zeros(mesh.n_faces, dtype=bool)
    for c in centres:
        drop |= np.linalg.norm(fc - v[c], axis=1) < radius
    faces = mesh.faces[~drop]
    used = np.unique(faces)
    remap = np.full(mesh.n_vertices, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(v[used], remap[faces], name=mesh.name)


@dataclass
class TruthMovie:
    """A truth movie: volumes, target meshes, keyframe and the exact motion.

    Attributes
    ----------
    volumes : list of (1, z, y, x) float32
        Frame volumes (frame 0 is the padded original).
    voxel_size : (3,) float64
        µm, (z, y, x).
    meshes : list of Mesh
        Target meshes per frame (segmented, remeshed independently; some may have holes).
    keyframe : Mesh
        Frame 0's mesh with a UV map.
    steps : tuple
        The motions, composed in order, on coordinates centred at ``centre``.
    centre : (3,) float64
        µm.
    times : (T,) float64
        Normalized times ``s`` of the frames.
    kind : str
    holes : list of int
        Frames whose target has holes.
    """

    volumes: list[np.ndarray]
    voxel_size: np.ndarray
    meshes: list[Mesh]
    keyframe: Mesh
    steps: tuple
    centre: np.ndarray
    times: np.ndarray
    kind: str = ""
    holes: list[int] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.meshes)

    def forward(self, points: np.ndarray, t: int) -> np.ndarray:
        """Where the frame-0 material points ``points`` (n, 3) µm are at frame ``t`` (µm)."""
        q = np.asarray(points, dtype=np.float64) - self.centre
        return _forward(self.steps, q, float(self.times[t])) + self.centre

    def inverse(self, points: np.ndarray, t: int) -> np.ndarray:
        """The frame-0 material points that are at ``points`` (n, 3) µm in frame ``t``."""
        q = np.asarray(points, dtype=np.float64) - self.centre
        return _inverse(self.steps, q, float(self.times[t])) + self.centre

    def material_error(self, wrapped: Sequence[Mesh], key_vertices: np.ndarray | None = None
                       ) -> np.ndarray:
        """(T, n) µm: distance of each wrapped vertex from the true position of the material
        point it carries (the forward image of its keyframe vertex, ``key_vertices``, default
        the keyframe's vertices)."""
        x0 = self.keyframe.vertices if key_vertices is None else key_vertices
        return np.stack([np.linalg.norm(w.vertices - self.forward(x0, t), axis=1)
                         for t, w in enumerate(wrapped)])

    def well_mapped(self, max_stretch: float = 2.0) -> np.ndarray:
        """(n,) bool: keyframe vertices whose faces all have a UV stretch within
        ``max_stretch`` times the area-weighted median (away from the poles of the
        cylindrical map, where one µm spans many pixels; see :func:`well_mapped`)."""
        from .movies import uv_stretch

        key = self.keyframe
        scale = uv_stretch(key)
        order = np.argsort(scale)
        cum = np.cumsum(key.face_areas[order])
        median = scale[order][np.searchsorted(cum, cum[-1] / 2)]
        bad = np.zeros(key.n_vertices, dtype=bool)
        bad[key.faces[scale > max_stretch * median].ravel()] = True
        return ~bad

    def true_uv_drift(self, wrapped: Mesh, t: int, grid: int) -> np.ndarray:
        """(n,) px: how far each keyframe vertex's material has slid in ``wrapped``'s UV
        projection at frame ``t`` (grid ``grid``): the UV of the point of ``wrapped`` nearest
        the material's true position, against the keyframe's UV of that vertex; u is periodic
        (a cylindrical map). Restrict to :meth:`well_mapped` vertices for statistics."""
        key = self.keyframe
        true = self.forward(key.vertices, t)
        _, face, _, bary = SurfaceLocator(wrapped.vertices, wrapped.faces).query(true)
        uv_t = np.einsum("nk,nkd->nd", bary, wrapped.uv[wrapped.uv_faces[face]])
        owner = key.uv_to_vertex()
        uv0 = np.zeros((key.n_vertices, 2))
        uv0[owner[owner >= 0]] = key.uv[owner >= 0]  # one UV copy per vertex
        d = uv_t - uv0
        d[:, 0] = (d[:, 0] + 0.5) % 1.0 - 0.5
        return np.linalg.norm(d, axis=1) * (grid - 1)

    def write(self, folder: str | os.PathLike, regime: str = "shrinkwrap", grid: int = 256,
              offsets: Sequence[float] = (-4.2, 0.0, 4.2), extra_toml: str = "") -> Path:
        """Write the movie folder (meshes, ImageJ volumes, keyframe, ``movie.toml`` with
        ``regime``); returns the TOML path. Files are written atomically."""
        from ..io import write_mesh
        from ..io.atomic import atomic_write_text

        folder = Path(folder)
        (folder / "meshes").mkdir(parents=True, exist_ok=True)
        for t, m in enumerate(self.meshes):
            write_mesh(m, folder / "meshes" / f"mesh_{t:04d}.obj")
        _write_volumes(folder, self.volumes, self.voxel_size)
        write_mesh(self.keyframe, folder / "keyframe_0000.obj")
        text = _movie_toml(self.n_frames, regime, grid, offsets,
                           header=f"# A truth movie ({self.kind}) written by "
                                  "tissuecarto.synthetic.truth") + extra_toml
        return atomic_write_text(folder / "movie.toml", text)


def _write_volumes(folder: Path, volumes: Sequence[np.ndarray], vs: np.ndarray) -> None:
    import tifffile

    from ..io.atomic import atomic_path

    (folder / "volumes").mkdir(parents=True, exist_ok=True)
    for t, vol in enumerate(volumes):
        with atomic_path(folder / "volumes" / f"volume_{t:04d}.tif") as tmp:
            tifffile.imwrite(tmp, np.ascontiguousarray(vol.transpose(1, 0, 2, 3)), imagej=True,
                             resolution=(1.0 / vs[2], 1.0 / vs[1]),
                             metadata={"spacing": float(vs[0]), "unit": "um", "axes": "ZCYX"})


def _movie_toml(n: int, regime: str, grid: int, offsets: Sequence[float], header: str) -> str:
    return f"""{header}
[frames]
mesh = "meshes/mesh_{{t:04d}}.obj"
image = "volumes/volume_{{t:04d}}.tif"
times = [0, {n - 1}]

[[keyframes]]
t = 0
mesh = "keyframe_0000.obj"

[wrapping]
regime = "{regime}"
direction = "forward"

[projection]
grid = {int(grid)}
offsets = [{", ".join(f"{float(o):g}" for o in offsets)}]
normalize = "quantiles"

[output]
folder = "out"
"""


def _segment(volume: np.ndarray, vs: np.ndarray, edge: float, name: str) -> Mesh:
    from ..image.segmentation import mesh_from_segmentation, segment_frame

    seg = segment_frame(volume, vs, target="solid")
    return mesh_from_segmentation(seg, edge_length=edge, name=name)


def truth_movie(kind: str = "roll", n_frames: int = 8, rate: float = 5.0, *,
                volume: np.ndarray | None = None, voxel_size: Sequence[float] | None = None,
                long_axis: int = 1, holes: Sequence[int] = (), pad: Sequence[int] | None = None,
                edge_voxels: float = 2.0, seed: int = 0) -> TruthMovie:
    """Build a truth movie from a real volume.

    Parameters
    ----------
    kind : {'roll', 'turn', 'bend', 'growth'}
        The motion (:data:`KINDS`).
    n_frames : int
        Frames T (the motion's end is reached at frame T - 1).
    rate : float
        Degrees a frame of the rigid movies.
    volume : (z, y, x) array, optional
        Frame 0 (default: the embryo, :func:`load_embryo`).
    voxel_size : (3,) float, optional
        µm (default 4.2 for the embryo).
    long_axis : int
        Column of the tissue's long axis (cylindrical UV about it).
    holes : sequence of int
        Frames whose target gets two holes (about 1.5 edges in radius).
    pad : (3,) int, optional
        Voxels of background added on each side (default: enough for the motion).
    edge_voxels : float
        Mean target edge length in voxels (each frame's jittered by up to 10 %).
    seed : int

    Returns
    -------
    TruthMovie

    Examples
    --------
    >>> mv = truth_movie("roll", n_frames=3, rate=5.0)  # doctest: +SKIP
    >>> err = mv.material_error([mv.keyframe] * 3)  # doctest: +SKIP
    """
    from scipy import ndimage

    from ..image.segmentation import normalize_movie
    from ..maps.uv import cylindrical_uv

    if volume is None:
        volume, vs = load_embryo()
    else:
        vs = np.asarray(voxel_size, dtype=np.float64)
    volume = np.asarray(volume, dtype=np.float32)
    rng = np.random.default_rng(seed)
    length = volume.shape[long_axis] * vs[long_axis]
    if pad is None:
        extra = {"turn": (2, 2, 2 + int(0.5 * length * math.sin(math.radians(
            rate * (n_frames - 1))) / vs[2]))}
        pad = extra.get(kind, (8, 4, 16) if kind == "bend" else (6, 6, 6))
    pad = np.asarray(pad, dtype=int)
    border = np.concatenate([volume[[0, -1]].ravel(), volume[:, [0, -1]].ravel(),
                             volume[:, :, [0, -1]].ravel()])
    v0 = np.pad(volume, [(p, p) for p in pad], mode="constant",
                constant_values=float(np.median(border)))
    shape = v0.shape
    edge = edge_voxels * float(vs.max())
    # frame 0's surface gives the centre and the keyframe
    norm0 = normalize_movie([v0], voxel_size=vs)[0]
    m0 = _segment(norm0, vs, edge * (1.0 + 0.1 * rng.uniform(-1, 1)), "frame_0000")
    centre = m0.vertices.mean(axis=0)
    steps = _steps(kind, n_frames, rate, 0.9 * length)
    times = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    mv = TruthMovie(volumes=[], voxel_size=vs, meshes=[], keyframe=m0, steps=steps,
                    centre=centre, times=times, kind=kind, holes=sorted(set(holes)))
    grid_pts = np.indices(shape, dtype=np.float64).reshape(3, -1).T * vs  # voxel centres, µm
    coeffs = ndimage.spline_filter(v0, order=3, mode="nearest")
    raw = []
    for t in range(n_frames):
        if t == 0:
            vt = v0
        else:
            src = mv.inverse(grid_pts, t) / vs  # voxel coordinates in frame 0
            vt = ndimage.map_coordinates(coeffs, src.T, order=3, mode="nearest",
                                         prefilter=False).reshape(shape).astype(np.float32)
        raw.append(vt)
    normed = normalize_movie(raw, voxel_size=vs)
    for t in range(n_frames):
        m = m0 if t == 0 else _segment(normed[t], vs, edge * (1.0 + 0.1 * rng.uniform(-1, 1)),
                                       f"frame_{t:04d}")
        if t in mv.holes:
            m = cut_holes(m, 2, 1.5 * edge, rng)
        mv.meshes.append(m)
        mv.volumes.append(raw[t][None])
    mv.keyframe = cylindrical_uv(m0, axis=np.eye(3)[long_axis]).replace(name="keyframe")
    return mv


def write_truth_movie(folder: str | os.PathLike, movie: TruthMovie, regime: str = "shrinkwrap",
                      **kwargs) -> Path:
    """Write ``movie`` as a movie folder (see :meth:`TruthMovie.write`); returns the TOML."""
    return movie.write(folder, regime=regime, **kwargs)
