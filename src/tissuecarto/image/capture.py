"""A global step before the dense tracking: the rigid turn of the wrap that best matches the
reference's surface pattern.

The dense registration of :mod:`tissuecarto.image.tracking` starts from a warm start and
captures about a frame's motion (a few voxels). A slide that arrives in one frame, a roll of a
nearly round body by 30° or a large turn, is more than that, and geometry alone cannot show
it. :func:`rotation_search` looks for it first: the wrap is turned about its centroid, about
its long axis and two axes across it, and put back on the frame's surface; each candidate is scored by the
normalized cross-correlation of the image sampled on it (a few layers along the normals)
against the reference's image sampled on the reference's vertices. A coarse scan of rolls
about the long axis comes first (the motion the surface cannot see), then a compass search
over the three axes with halving steps. The best candidate is returned with its mismatch; the
caller decides whether to adopt it (:func:`tissuecarto.image.tracking.track_in_volume` does so
only when it clearly lowers the mismatch).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh

__all__ = ["rotation_search", "surface_mismatch"]

#: Layers along the normal where the pattern is sampled (working-grid voxels).
LAYERS = (-2.0, -1.0, 0.0, 1.0, 2.0)


def _sample_layers(image: np.ndarray, origin: np.ndarray, h: float, points: np.ndarray,
                   normals: np.ndarray) -> np.ndarray:
    """(layers * n,) trilinear samples of a grid image at ``points`` (n, 3) µm and their
    offsets along ``normals`` (n, 3), :data:`LAYERS` grid voxels apart."""
    off = np.asarray(LAYERS, dtype=np.float64)[:, None, None] * h
    pts = (points[None] + off * normals[None] - origin) / h
    return ndimage.map_coordinates(image, pts.reshape(-1, 3).T, order=1, mode="nearest")


def _centred(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    return a - a.mean()


def surface_mismatch(reference: Mesh, ref_image: np.ndarray, ref_origin: np.ndarray,
                     image: np.ndarray, origin: np.ndarray, h: float,
                     index: np.ndarray | None = None
                     ) -> Callable[[np.ndarray, np.ndarray], float]:
    """A scorer of wraps: ``score(x, normals)`` is 1 - the normalized cross-correlation
    between the reference's pattern (``ref_image`` sampled at ``reference``'s vertices
    ``index`` and along their normals) and ``image`` sampled the same way at ``x`` along
    ``normals`` (both (len(index), 3), µm and unit vectors).

    Parameters
    ----------
    reference : Mesh
        The reference wrap (µm).
    ref_image, image : (z, y, x) arrays
        The two frames' images on isotropic grids of spacing ``h`` µm, with their first voxels'
        centres at ``ref_origin`` and ``origin`` (3,) µm.
    h : float
        Grid spacing, µm.
    index : (k,) int, optional
        The vertices scored (default all).

    Returns
    -------
    callable
        ``(x (k, 3), normals (k, 3)) -> float`` in [0, 2] (0: the patterns match up to gain
        and offset).

    Examples
    --------
    >>> import numpy as np
    >>> from tissuecarto.synthetic import icosphere
    >>> img = np.random.default_rng(0).random((30, 30, 30)).astype(np.float32)
    >>> ref = icosphere(8.0, 2)
    >>> ref = ref.with_vertices(ref.vertices + 15.0)
    >>> score = surface_mismatch(ref, img, np.zeros(3), img, np.zeros(3), 1.0)
    >>> round(score(ref.vertices, ref.vertex_normals), 6)
    0.0
    """
    idx = np.arange(reference.n_vertices) if index is None else np.asarray(index)
    a = _centred(_sample_layers(ref_image, ref_origin, h, reference.vertices[idx],
                                reference.vertex_normals[idx]))
    aa = float(a @ a)

    def score(x: np.ndarray, normals: np.ndarray) -> float:
        b = _centred(_sample_layers(image, origin, h, x, normals))
        den = math.sqrt(aa * float(b @ b))
        return 1.0 if den <= 0 else round(1.0 - float(a @ b) / den, 9)

    return score


def _axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) rows: the long axis of centred ``points`` (the principal axis of largest
    extent, its largest component positive), then two axes across it fixed by the
    coordinate axes, not by the principal axes, which are arbitrary in a round cross-section
    (so the search does not depend on the LAPACK kernel)."""
    vals, vecs = np.linalg.eigh(np.cov(points.T))
    long = vecs[:, int(np.argmax(vals))]
    long = long * np.sign(long[int(np.argmax(np.abs(long)))])
    across = np.cross(long, np.eye(3)[int(np.argmin(np.abs(long)))])
    across /= np.linalg.norm(across)
    return np.stack([long, across, np.cross(long, across)])


def rotation_search(bases: Sequence[np.ndarray], score: Callable, target: Mesh | None = None,
                    *, normals: Sequence[np.ndarray] | None = None,
                    index: np.ndarray | None = None,
                    locator: SurfaceLocator | None = None, roll_range: float = 60.0,
                    roll_step: float = 5.0, turn_range: float = 30.0, step: float = 4.0,
                    min_step: float = 1.0) -> dict:
    """The rigid turn of a wrap about its centroid that best matches the pattern.

    Candidates are a base wrap (``bases[0]``, the start itself, or another guess of the same
    wrap, e.g. the reference rigidly fitted onto it) turned about its centroid and, with
    ``target``, put on ``target``'s surface (closest points); their normals are the base's
    turned. For each base: a scan of rolls about its long axis (the principal axis of largest
    extent), ``-roll_range`` to ``roll_range`` degrees every ``roll_step``, and of turns about
    two axes across it, ``-turn_range`` to ``turn_range``. Then, from the best
    candidate so far, a compass search over the three axes: the best of the six moves by
    ``step`` degrees is taken while it lowers the score, else the step is halved, down to
    ``min_step``.

    Parameters
    ----------
    bases : sequence of (n, 3) float
        The wrap's vertices, µm, one array per base; ``bases[0]`` unturned is the start.
    score : callable
        ``(x (k, 3), normals (k, 3)) -> float``, lower is better (:func:`surface_mismatch`).
    target : Mesh, optional
        The frame's surface; candidates are projected onto it.
    normals : sequence of (n, 3) float, optional
        The bases' unit normals (default: zero, for a ``score`` that ignores them).
    index : (k,) int, optional
        The vertices scored (default all): ``score`` gets ``x[index]``.
    locator : SurfaceLocator, optional
        Of ``target``, if already built.
    roll_range, roll_step, turn_range, step, min_step : float
        Degrees.

    Returns
    -------
    dict
        ``vertices`` (n, 3) µm (the best candidate; ``bases[0]`` itself when nothing beat
        it), ``base`` (which base), ``rotvec_deg`` (3,) (the turn of that base, a rotation
        vector in degrees), ``mismatch_start`` (of ``bases[0]``), ``mismatch`` (the best
        candidate's), ``evaluations``, ``seconds``.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(1).normal(size=(200, 3)) * (1.0, 3.0, 1.0)
    >>> turn = Rotation.from_rotvec(np.radians(25.0) * np.array([0.0, 1.0, 0.0]))
    >>> truth = turn.apply(x - x.mean(0)) + x.mean(0)
    >>> res = rotation_search([x], lambda v, n: float(np.abs(v - truth).mean()))
    >>> round(float(np.abs(res["rotvec_deg"]).max()))
    25
    """
    t0 = time.perf_counter()
    loc = None
    if target is not None:
        loc = locator or SurfaceLocator(target.vertices, target.faces)
    n_all = len(bases[0])
    idx = np.arange(n_all) if index is None else np.asarray(index)
    frames = []
    for b, base in enumerate(bases):
        x0 = np.asarray(base, dtype=np.float64)
        c = x0.mean(axis=0)
        axes = _axes(x0 - c)
        nb = np.zeros((n_all, 3)) if normals is None else np.asarray(normals[b], float)
        frames.append((x0, c, axes, nb))
    cache: dict[tuple, float] = {}

    def rotation(b: int, angles: np.ndarray) -> Rotation:
        return Rotation.from_rotvec(np.radians(angles) @ frames[b][2])

    def place(b: int, angles: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0, c, _, nb = frames[b]
        rot = rotation(b, angles)
        x = rot.apply(x0[rows] - c) + c
        if loc is not None:
            x = loc.closest(x)[2]
        return x, rot.apply(nb[rows])

    def evaluate(b: int, angles) -> float:
        key = (b,) + tuple(np.round(np.asarray(angles, float), 6))
        if key not in cache:
            cache[key] = float(score(*place(b, np.asarray(angles, float), idx)))
        return cache[key]

    zero = (0.0, 0.0, 0.0)
    s0 = evaluate(0, zero)
    best, s_best = (0,) + zero, s0
    for b in range(len(bases)):
        scans = [(a, 0.0, 0.0) for a in np.arange(-roll_range, roll_range + 1e-9, roll_step)]
        for ax in (1, 2):
            for a in np.arange(-turn_range, turn_range + 1e-9, roll_step):
                scans.append(tuple(a if i == ax else 0.0 for i in range(3)))
        for cand in scans:
            s = evaluate(b, cand)
            if s < s_best:
                best, s_best = (b,) + tuple(float(v) for v in cand), s
    b = best[0]
    ang = np.asarray(best[1:], float)
    st = float(step)
    while st >= min_step - 1e-9:
        trial = [(evaluate(b, ang + sign * st * np.eye(3)[i]), i, sign)
                 for i in range(3) for sign in (1.0, -1.0)]
        s, i, sign = min(trial)
        if s < s_best:
            ang, s_best = ang + sign * st * np.eye(3)[i], s
        else:
            st /= 2.0
    if s_best < s0:
        x = place(b, ang, np.arange(n_all))[0]
    else:
        b, ang, x = 0, np.zeros(3), np.asarray(bases[0], float)
    return {"vertices": x, "base": int(b),
            "rotvec_deg": rotation(b, ang).as_rotvec(degrees=True),
            "mismatch_start": s0, "mismatch": s_best, "evaluations": len(cache),
            "seconds": time.perf_counter() - t0}
