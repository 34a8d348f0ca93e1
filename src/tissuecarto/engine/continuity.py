"""Registration that follows time: a frame starts from its neighbour's pose.

A movie's frames move little from one to the next, while a restart from the principal axes
can turn a nearly round body anywhere about its long axis (the embryo's two short axes,
55.3 and 56.4 µm, swing 22° under a small bend; a restart every frame rolled its wrap 13.5°,
compounding). So a frame's registration is:

1. **continued**: from the neighbour's pose (the previous frame's wrap, or the keyframe's
   pose for the first frame), a point-to-plane ICP to the target's surface (closest points
   on its faces: the nearest *vertex* of a remeshed target would hold a turn of less than an
   edge back), once free and once damped towards that pose (:data:`DAMPING`): the damped one
   stays where the neighbour was in the directions the surfaces do not resist (the roll of a
   nearly round body under a bend, where the free one slides); and a point-to-point ICP to
   the nearest vertices from the same pose (it holds a growth along a smooth body); with
   images, the neighbour's pose itself (a bend the registration would turn the body for);
2. **failure test**: the continued pose fails when the smaller symmetric trimmed distance
   of the two to the target (:func:`~tissuecarto.engine.toolkit.trimmed_score`: the mean of
   the closest 70 % both ways) is above :data:`POSE_FAIL` voxels (the frame's own voxel
   size; without images the target's mean edge length);
3. **search**, only then: the inertia multi-start search
   (:func:`tissuecarto.registration.register`), each of its distinct candidates refined as
   the continued pose is;
4. **choice**: of the candidates (the continued pair, and the search's), those within
   :data:`TIE_RATIO` times the best distance plus :data:`POSE_TIE` voxels fit equally well;
   with images the one whose image matches the reference pattern best wins
   (:func:`tissuecarto.stabilize.pattern_mismatch`, coarsely smoothed), else the one nearest
   the neighbour's pose (rotation angle). Mismatches within :data:`MISMATCH_TIE` and turns
   within :data:`TURN_TIE_DEG` are ties, broken by :mod:`tissuecarto.core.ties`' rule (the
   smaller turn, then the candidates' order: the continued pose first), not by rounding. A motion the surfaces see (a roll of a body
   whose cross-section is not round) makes the free ICP fit clearly better, and it wins.

Every frame's report gets ``pose`` (what was tried, the scores in voxels, what chose).
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh
from ..core.ties import tie_break

__all__ = [
    "DAMPING",
    "POSE_FAIL",
    "POSE_TIE",
    "TIE_RATIO",
    "FrameContext",
    "current",
    "damped_icp",
    "follow_pose",
    "frame_context",
    "rigid_follow",
    "rotation_distance",
    "using",
]

POSE_FAIL = 1.0  # voxels: a continued pose whose trimmed distance is above this has failed
TIE_RATIO, POSE_TIE = 2.0, 0.02  # candidates within 2x the best's distance + 0.02 voxel tie
MISMATCH_TIE = 0.01  # image mismatches within 1 % of the best tell nothing apart
TURN_TIE_DEG = 0.05  # rotations within 0.05 degrees of each other are the same pose
DAMPING = 0.02  # weight of the pull towards the neighbour's pose, per point
_ITERATIONS, _TOLERANCE = 40, 1e-3  # damped ICP rounds; stop when the pose moves < tol voxel
_POINTS = 2000  # points matched by the damped ICP (an even subsample)
_COARSE_SIGMA = 1.0  # voxels: the smoothing of the images that tell near-tied poses apart
_KINDS = {"affine": (True, True), "similarity": (True, False), "rigid": (False, False)}


@dataclass(frozen=True)
class FrameContext:
    """What a frame's registration knows besides the meshes.

    Attributes
    ----------
    voxel : float
        µm: the frame's voxel size (the geometric mean of its volume's), or without images
        the target's mean edge length.
    voxel_from : str
        ``'image'`` or ``'mesh'``.
    pattern : tuple or None
        (this frame's volume, the reference wrap, the reference's volume), as
        :func:`~tissuecarto.engine.steps.align_pattern` takes it.
    """

    voxel: float
    voxel_from: str
    pattern: Any = None


_CURRENT: ContextVar[FrameContext | None] = ContextVar("tissuecarto_frame_context",
                                                      default=None)


def current() -> FrameContext | None:
    """The :class:`FrameContext` of the frame the engine is wrapping here (None outside
    :func:`tissuecarto.engine.steps.wrap_frame`): the registrations of its regimes follow
    time with it."""
    return _CURRENT.get()


@contextmanager
def using(context: FrameContext | None):
    """Make ``context`` :func:`current` within a ``with`` block (one frame's wrap).

    Examples
    --------
    >>> with using(FrameContext(4.2, "image")):
    ...     current().voxel
    4.2
    >>> current() is None
    True
    """
    token = _CURRENT.set(context)
    try:
        yield context
    finally:
        _CURRENT.reset(token)


def frame_context(target: Mesh, pattern: Any = None) -> FrameContext:
    """The :class:`FrameContext` of a frame: its voxel size from its volume when it has one
    (``pattern[0]``), else the target's mean edge length.

    Examples
    --------
    >>> from tissuecarto.synthetic import icosphere
    >>> ctx = frame_context(icosphere(10.0, 2))
    >>> ctx.voxel_from, round(ctx.voxel, 2)
    ('mesh', 2.98)
    """
    if pattern is not None and getattr(pattern[0], "voxel_size", None) is not None:
        vs = np.asarray(pattern[0].voxel_size, dtype=np.float64)
        return FrameContext(float(np.exp(np.log(vs).mean())), "image", pattern)
    from ..surface.hygiene import mean_edge_length

    return FrameContext(float(mean_edge_length(target)), "mesh", pattern)


def rotation_distance(T: np.ndarray, reference: np.ndarray | None = None) -> float:
    """Degrees between the rotation parts of two transforms (``reference``: the identity),
    each made a pure rotation by its polar decomposition.

    Examples
    --------
    >>> from scipy.spatial.transform import Rotation
    >>> T = np.eye(4); T[:3, :3] = Rotation.from_euler("x", 5, degrees=True).as_matrix()
    >>> round(rotation_distance(T), 6)
    5.0
    """
    def polar(A):
        U, _, Vt = np.linalg.svd(np.asarray(A, dtype=np.float64)[:3, :3])
        R = U @ Vt
        return R if np.linalg.det(R) > 0 else U @ np.diag([1, 1, -1]) @ Vt

    R = polar(T) @ (np.eye(3) if reference is None else polar(reference)).T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _skew(x: np.ndarray) -> np.ndarray:
    """(n, 3, 3): the cross-product matrices of (n, 3) vectors."""
    z = np.zeros(len(x))
    return np.stack([np.stack([z, -x[:, 2], x[:, 1]], -1), np.stack([x[:, 2], z, -x[:, 0]], -1),
                     np.stack([-x[:, 1], x[:, 0], z], -1)], 1)


def _jacobian(x: np.ndarray, kind: str) -> np.ndarray:
    """(n, 3, m): the displacement of points ``x`` per parameter of a small transform
    (rigid: rotation vector, translation; similarity: and a scale; affine: 9 + 3)."""
    n = len(x)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    if kind == "affine":
        lin = np.einsum("ij,nk->nijk", np.eye(3), x).reshape(n, 3, 9)
        return np.concatenate([lin, eye], axis=2)
    J = np.concatenate([-_skew(x), eye], axis=2)
    return np.concatenate([J, x[:, :, None]], axis=2) if kind == "similarity" else J


def _small_transform(p: np.ndarray, kind: str) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    if kind == "affine":
        T[:3, :3] += p[:9].reshape(3, 3)
        T[:3, 3] = p[9:12]
        return T
    T[:3, :3] = Rotation.from_rotvec(p[:3]).as_matrix() * (1.0 + (p[6] if kind == "similarity"
                                                                   else 0.0))
    T[:3, 3] = p[3:6]
    return T


def damped_icp(points: np.ndarray, locator: SurfaceLocator, kind: str = "rigid",
               initial: np.ndarray | None = None, damping: float = DAMPING,
               trim: float | None = None, scale: float = 1.0,
               iterations: int = _ITERATIONS, max_points: int = _POINTS
               ) -> tuple[np.ndarray, int]:
    """Point-to-plane ICP of ``points`` onto a surface (closest points on its faces), pulled
    towards the start pose.

    Each round solves, linearized, for the small transform (``kind``: rigid, similarity or
    affine) that minimizes the squared distances of the points to the tangent planes at their
    closest surface points plus ``damping`` times their squared distances to where the start
    pose puts them: a motion the surface does not resist (the roll of a nearly round body)
    stays at the start; one it does is fitted, short by about ``damping`` over the
    surface's stiffness in that direction.

    Parameters
    ----------
    points : (n, 3) float64
        µm.
    locator : SurfaceLocator
        The target surface.
    kind : {'rigid', 'similarity', 'affine'}
    initial : (4, 4) float64, optional
        The start pose (default the identity).
    damping : float
        Weight of the pull to the start, per point, against 1 for a closest-point pair.
    trim : float, optional
        Fraction of the farthest pairs left out each round.
    scale : float
        µm: the length the stopping test is measured in (a voxel).
    iterations : int
    max_points : int
        At most this many of the points (an even subsample) are matched.

    Returns
    -------
    T : (4, 4) float64
    rounds : int

    Examples
    --------
    >>> from tissuecarto.synthetic import ellipsoid
    >>> m = ellipsoid((30.0, 20.0, 15.0), 3)
    >>> moved = m.with_vertices(m.vertices + [1.0, 0.5, 0.0])
    >>> T, _ = damped_icp(m.vertices, SurfaceLocator(moved.vertices, moved.faces), damping=0)
    >>> np.round(T[:3, 3], 2).tolist() == [1.0, 0.5, 0.0]
    True
    """
    from ..surface.registration import _apply

    X = np.asarray(points, dtype=np.float64)
    if len(X) > max_points:  # an even subsample (every k-th point): deterministic
        X = X[np.linspace(0, len(X) - 1, max_points).astype(np.int64)]
    T0 = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
    anchor = _apply(T0, X)
    T = T0
    normals = locator_normals(locator)
    centre = anchor.mean(axis=0)
    C, Ci = np.eye(4), np.eye(4)
    C[:3, 3], Ci[:3, 3] = centre, -centre
    k = 0
    for k in range(1, iterations + 1):
        moved = _apply(T, X)
        d, face, q, _ = locator.query(moved)
        nrm = normals[face]
        w = np.ones(len(X))
        if trim:
            w[d > np.quantile(d, 1.0 - trim)] = 0.0
        J = _jacobian(moved - centre, kind)  # about the centre: well conditioned
        Jn = np.einsum("nim,ni->nm", J, nrm)
        r = np.einsum("ni,ni->n", moved - q, nrm)
        A = (Jn * w[:, None]).T @ Jn
        b = -(Jn * w[:, None]).T @ r
        if damping > 0:
            A += damping * np.einsum("nim,nil->ml", J, J)
            b -= damping * np.einsum("nim,ni->m", J, moved - anchor)
        A += 1e-12 * max(float(np.trace(A)), 1e-300) * np.eye(len(A))
        T = C @ _small_transform(np.linalg.solve(A, b), kind) @ Ci @ T
        step = float(np.abs(_apply(T, X) - moved).max())
        if step < _TOLERANCE * scale:
            break
    return T, k


def locator_normals(locator: SurfaceLocator) -> np.ndarray:
    """(f, 3) unit face normals of a locator's surface."""
    v, f = locator.vertices, locator.faces
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)


def _score(mesh: Mesh, target: Mesh, locator: SurfaceLocator, keep: float = 0.7) -> float:
    """Symmetric trimmed distance (µm), as :func:`tissuecarto.engine.toolkit.trimmed_score`:
    the mean of the smallest ``keep`` of the mesh->target distances plus the same the other
    way."""
    d1 = np.sort(locator.distance(mesh.vertices))
    d2 = np.sort(SurfaceLocator(mesh.vertices, mesh.faces).distance(target.vertices))
    return float(d1[:max(int(keep * len(d1)), 1)].mean() + d2[:max(int(keep * len(d2)), 1)].mean())


def follow_pose(start: Mesh, target: Mesh, kind: str, context: FrameContext, *,
                neighbour: np.ndarray | None = None, trim: float | None = None,
                locator: SurfaceLocator | None = None) -> tuple[np.ndarray, dict]:
    """The transform that takes ``start`` onto ``target``, following time (module doc).

    Parameters
    ----------
    start : Mesh
        The mesh registered (the neighbouring frame's wrap, or the keyframe).
    target : Mesh
        The frame's surface.
    kind : {'rigid', 'similarity', 'affine'}
    context : FrameContext
        The frame's voxel size and, with images, its pattern.
    neighbour : (4, 4) float64, optional
        The neighbour's pose relative to ``start`` (default the identity: ``start`` is the
        neighbour's wrap).
    trim : float, optional
        Fraction of the worst matches the ICPs leave out.
    locator : SurfaceLocator, optional
        The target's, when the caller has one.

    Returns
    -------
    T : (4, 4) float64
    report : dict
        ``chosen`` ('continued', or 'search' when the continued pose failed), ``chosen_by``
        ('fit': the best fit, alone; 'continuity': of near-tied candidates the nearest the
        neighbour's pose; 'pattern': the one whose image matched best), ``chosen_source``
        ('continued', 'damped', 'point', 'held' or 'inertia'), ``voxel_um``, ``voxel_from``,
        ``continued_voxels`` (the continued pose's trimmed distance, voxels),
        ``fail_voxels`` (the threshold), ``rounds`` and ``candidates`` (each one's
        ``source``, ``score_voxels``, ``rotation_deg`` from the neighbour's pose, ``tied``,
        ``mismatch`` with images).

    Examples
    --------
    >>> from tissuecarto.synthetic import ellipsoid
    >>> m = ellipsoid((30.0, 20.0, 15.0), 3)
    >>> moved = m.with_vertices(m.vertices + [2.0, 0.0, 0.0])
    >>> T, rep = follow_pose(m, moved, "rigid", frame_context(moved))
    >>> rep["chosen"], round(float(T[0, 3]), 1)
    ('continued', 2.0)
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {sorted(_KINDS)}, got {kind!r}")
    loc = locator or SurfaceLocator(target.vertices, target.faces)
    vox = max(float(context.voxel), 1e-12)
    N = np.eye(4) if neighbour is None else np.asarray(neighbour, dtype=np.float64)
    cands, rounds = [], {}
    for name, damping in (("continued", 0.0), ("damped", DAMPING)):
        T, rounds[name] = damped_icp(start.vertices, loc, kind, N, damping=damping, trim=trim,
                                     scale=vox)
        cands.append((name, T))
    if context.pattern is not None:  # with images, not moving at all competes too
        cands.append(("held", N))
    # and point to point to the nearest vertices from the same pose: it holds what the
    # nearest-vertex matches hold (a growth along a smooth body) and slides less there
    from ..surface.registration import register

    scale_, shear_ = _KINDS[kind]
    try:
        cands.append(("point", register(start, target, scale=scale_, shear=shear_, initial=N,
                                        point_to_plane=False, trim=trim)[0]))
    except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - degenerate input
        pass
    scores = [_score(start.transform(T), target, loc) / vox for _, T in cands]
    rep: dict = {"voxel_um": vox, "voxel_from": context.voxel_from, "fail_voxels": POSE_FAIL,
                 "continued_voxels": float(min(scores)), "rounds": rounds}
    failed = min(scores) > POSE_FAIL
    if failed:  # the continued pose failed: the inertia multi-start search
        scale = scale_
        try:
            T_best, info = register(start, target, scale=scale, shear=False, prealign=True,
                                    choose="best", point_to_plane=False, trim=trim)
            found = [np.asarray(c["transform"])
                     for c in (info.get("candidates") or [{"transform": T_best}])]
            found.append(register(start, target, scale=scale, shear=False, prealign=True,
                                  choose="minimal", point_to_plane=False, trim=trim)[0])
        except (ValueError, np.linalg.LinAlgError) as exc:  # degenerate: keep the continued
            rep["search_failed"] = str(exc)
            found = []
        for C in found:  # each refined like the continued pose (the affine part too)
            C = damped_icp(start.vertices, loc, kind, C, damping=0.0, trim=trim, scale=vox,
                           iterations=20)[0]
            cands.append(("inertia", C))
            scores.append(_score(start.transform(C), target, loc) / vox)
    scores = np.asarray(scores)
    turns = np.array([rotation_distance(C, N) for _, C in cands])
    best = float(scores.min())
    # near ties: the surfaces cannot tell these apart (a roll of a nearly round body)
    tied = np.flatnonzero(scores <= TIE_RATIO * best + POSE_TIE)
    mismatch = None
    if len(tied) > 1 and context.pattern is not None:
        mismatch = _mismatches([start.transform(cands[i][1]) for i in tied], loc, context)
    # near-equal mismatches or turns are rounding, not evidence: core.ties' rule (within the
    # tolerance the smaller turn, then the candidates' order: the continued pose first)
    if mismatch is not None and np.all(np.isfinite(mismatch)):
        pick = int(tied[tie_break(mismatch, turns[tied], rel_tol=MISMATCH_TIE,
                                  key_tol=TURN_TIE_DEG)])
        by = "pattern"
    elif len(tied) > 1:
        pick, by = int(tied[tie_break(turns[tied], rel_tol=0.0, abs_tol=TURN_TIE_DEG)]), \
            "continuity"
    else:
        pick, by = int(tie_break(scores, turns, rel_tol=1e-6, key_tol=TURN_TIE_DEG)), "fit"
    mm = dict(zip(tied.tolist(), [] if mismatch is None else mismatch.tolist()))
    rep["candidates"] = [{"source": name, "score_voxels": float(scores[i]),
                          "rotation_deg": float(turns[i]), "tied": bool(i in set(tied.tolist())),
                          "mismatch": mm.get(i)} for i, (name, _) in enumerate(cands)]
    return cands[pick][1], dict(rep, chosen="search" if failed else "continued",
                                chosen_by=by, chosen_source=cands[pick][0])


def _mismatches(meshes: list[Mesh], locator: SurfaceLocator, context: FrameContext
                ) -> np.ndarray | None:
    """How badly each candidate's image (snapped onto the target) matches the reference
    pattern, at a coarse smoothing; None where the reference has another connectivity."""
    from ..image.stabilize import pattern_mismatch

    volume, ref_mesh, ref_volume = context.pattern
    if any(m.faces.shape != ref_mesh.faces.shape or not np.array_equal(m.faces, ref_mesh.faces)
           for m in meshes):
        return None
    out = []
    for m in meshes:
        snapped = m.with_vertices(locator.query(m.vertices)[2])
        out.append(pattern_mismatch(snapped, volume, ref_mesh, ref_volume,
                                    sigma=_COARSE_SIGMA))
    return np.asarray(out, dtype=np.float64)


def rigid_follow(source: Mesh, target: Mesh, options, context: FrameContext
                 ) -> tuple[Mesh, dict]:
    """The ``rigid`` regime's step following time: ``source`` (the neighbouring frame's wrap)
    moved by :func:`follow_pose` (rigid; similarity with ``options.scale``, affine with
    ``options.shear``). Returns the moved mesh and the step's report, with the keys of
    :func:`tissuecarto.engine.bare_steps.rigid_step`'s (``transform``, ``residual_mean``,
    ``scale``, ``rotation_angle_deg``) and ``pose``.

    Examples
    --------
    >>> from tissuecarto.options import RigidOptions
    >>> from tissuecarto.synthetic import ellipsoid
    >>> m = ellipsoid((30.0, 20.0, 15.0), 3)
    >>> moved = m.with_vertices(m.vertices + [0.0, 1.5, 0.0])
    >>> out, rep = rigid_follow(m, moved, RigidOptions(), frame_context(moved))
    >>> round(float(np.abs(out.vertices - moved.vertices).max()), 3), rep["steps"]
    (0.0, ['rigid'])
    """
    kind = "affine" if options.shear else ("similarity" if options.scale else "rigid")
    loc = SurfaceLocator(target.vertices, target.faces)
    T, pose = follow_pose(source, target, kind, context, trim=options.trim, locator=loc)
    moved = source.transform(T)
    extra = {"transform": T.tolist(), "residual_mean": float(loc.distance(moved.vertices).mean()),
             "scale": float(np.cbrt(np.linalg.det(T[:3, :3]))),
             "rotation_angle_deg": rotation_distance(T), "pose": pose, "steps": ["rigid"]}
    return moved, extra
