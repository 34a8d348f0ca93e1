"""The regime engine's steps on one frame: the regime (from the registry), the pattern
alignment and its start, the frame's report; ``auto``'s choice among the regimes.

See :mod:`tissuecarto.engine`. The building blocks (registration, the bare step, relaxation)
are in :mod:`.toolkit`, the regimes' runners in :mod:`.runners`.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np

from ..core.geometry import SurfaceLocator
from ..core.mesh import Mesh
from ..core.options import PatternOptions, WrapOptions
from ..core.ties import tie_break
from .registry import auto_order, get_regime, is_chained
from .results import FrameReport
from .runners import moebius_candidates
from .toolkit import (
    ICP_TIE,
    NUMERICAL_FAILURES,
    PREALIGN_TRIMS,
    SCORE_KEEP,
    StepSkippedWarning,
    _ran,
    _skip,
    fidelity_score,
    register_then_wrap,
    relax,
    run_step,
    same_faces,
    trimmed_registration,
    trimmed_score,
)

__all__ = [
    "ICP_TIE",
    "MISMATCH_TIE",
    "PREALIGN_TRIMS",
    "SCORE_KEEP",
    "FitWarning",
    "Pattern",
    "StepSkippedWarning",
    "align_frame",
    "align_pattern",
    "alignment_start",
    "fidelity_score",
    "frame_report",
    "is_chained",
    "jsonable",
    "moebius_ambiguous",
    "moebius_candidates",
    "moebius_prefer",
    "register_then_wrap",
    "relax",
    "run_regime",
    "run_step",
    "same_faces",
    "trimmed_registration",
    "trimmed_score",
    "wrap_frame",
]

#: Pattern mismatches within this fraction of the lowest are a tie: the same measure of
#: meshes that differ by rounding.
MISMATCH_TIE = 1e-6


class FitWarning(UserWarning):
    """A frame's wrap does not fit its surface within ``fidelity_threshold`` (the report's
    ``fits`` is False): e.g. the ``fixed`` regime on a moving surface."""


def moebius_ambiguous(report: FrameReport) -> bool:
    """Whether a frame's Moebius rotational alignment was ambiguous (its best two peaks
    within 1 %: :attr:`FrameReport.ambiguous`)."""
    return report.ambiguous


def moebius_prefer(report: FrameReport, neighbour: Mesh, neighbour_report: FrameReport | None,
                   keyframe: Mesh) -> dict | None:
    """The rotational alignment's ``prefer`` arguments that keep an ambiguous Moebius frame
    consistent with its neighbour: on the sphere ``prefer_positions``, the neighbour's wrapped
    vertices (in the keyframe's indexing); on a disk or annulus ``prefer``, the neighbour's
    alignment ``angle`` (radians; the keyframe's own: 0). None where the neighbour cannot say
    (another connectivity, no angle)."""
    domain = report.domain
    if domain == "sphere":
        if neighbour.vertices.shape != keyframe.vertices.shape:
            return None
        return {"prefer_positions": np.asarray(neighbour.vertices, dtype=np.float64)}
    if domain in ("disk", "annulus"):
        if neighbour_report is None or neighbour_report.regime == "keyframe":
            return {"prefer": 0.0}
        angle = neighbour_report.angle
        return None if angle is None else {"prefer": angle}
    return None


def run_regime(regime: str, source: Mesh, target: Mesh, keyframe: Mesh,
               options: WrapOptions, prefer: dict | None = None) -> tuple[Mesh, dict]:
    """One regime (not ``auto``) on one frame, with its registration and relaxation: the
    registry record's ``run``, else its bare step from the frame's start (the source for a
    chained regime, else the keyframe). The pattern alignment comes after
    (:func:`frame_report`). ``prefer``: see :func:`moebius_candidates` (moebius only)."""
    record = get_regime(regime)
    if record.run is not None:
        return record.run(source, target, keyframe, options, prefer)
    return run_step(regime, source if record.chained else keyframe, target, keyframe, options,
                    step=record.step)


# ------------------------------------------------------------------------------ pattern
Pattern = tuple  # (volume of this frame, reference wrap, reference frame's volume)
#: Pattern residuals (RMS of normalized intensity differences) this close, relative, are a tie
#: between the slides from the tracked and the untracked wrap; it goes to the tracked one (20x
#: the spread between BLAS kernels; on the real-embryo bend movie both rules chose the same).
TRACK_TIE = 0.01
#: Voxels (median over the vertices): a Moebius frame's slides from its own wrap and from its
#: followed neighbour that end this close agree, and the image cannot tell them apart (on
#: bench_movie's anisotropic egg their residuals differ by up to 3 % either way, and the own
#: one is closer to the truth at every frame but the first); the own one is kept, since the
#: followed one carries the neighbour's error on, frame after frame. Where the own slide
#: fails (the real-embryo bend: 2-4 voxels apart), the residual chooses.
FOLLOW_AGREE = 1.0


def align_pattern(mesh: Mesh, extra: dict, target: Mesh, options: PatternOptions,
                  pattern: Pattern | None, start: Mesh | None = None,
                  followed: Mesh | None = None, track: bool = True) -> tuple[Mesh, dict]:
    """Slide ``mesh`` (or ``start``, same connectivity) along ``target`` until this frame's
    image matches the reference's (:func:`tissuecarto.stabilize.align_to_pattern`).

    With ``options.track = 'volume'`` the wrap (or ``followed``, a Moebius frame's neighbour
    followed into it: :func:`followed_start`) is first carried through the volume
    (:func:`track_pattern`) and slid as well; of the two slides, the one whose image matches
    the reference's better is kept (within ``TRACK_TIE``, the tracked one). The tracking's
    capture range is about a frame's motion, so it needs a warm start: ``track`` False (a
    Moebius frame made from the keyframe alone, ``pattern_start = 'wrap'``) skips it. A
    followed neighbour's slide that ends within ``FOLLOW_AGREE`` voxels of the frame's own
    one is not kept: the two agree, and the own one does not carry the neighbour's error."""
    if pattern is None:
        return mesh, extra
    volume, ref_mesh, ref_volume = pattern  # ref_mesh / ref_volume: one, or a tuple of them
    refs = ref_mesh if isinstance(ref_mesh, tuple) else (ref_mesh,)
    if not all(same_faces(mesh, r) for r in refs):
        return mesh, _skip(extra, "pattern", "the wrap's faces differ from its reference's")
    from ..image.stabilize import align_to_pattern

    ref_vols = list(ref_volume) if isinstance(ref_volume, tuple) else [ref_volume]
    first = mesh if start is None else start
    tracked = None
    if options.track == "volume" and (track or followed is not None):  # through the volume
        src = first if followed is None else followed
        tracked, extra = track_pattern(src, extra, target, volume, refs[-1], ref_vols[-1])
        tracked = None if tracked is first else tracked

    def slide(s: Mesh) -> tuple[Mesh, dict]:
        return align_to_pattern(s, volume, list(refs), ref_vols, target,
                                iterations=options.iterations, smoothness=options.smoothness,
                                intensity_smoothness=options.intensity_smoothness,
                                schedule=options.schedule)

    try:
        aligned, rep = slide(first)
        if tracked is not None:
            # slid from the tracked wrap as well: the one whose image then matches the
            # reference's better wins (within TRACK_TIE, the tracked one), so a registration
            # that went wrong somewhere cannot make the frame worse than its own wrap's slide
            aligned_t, rep_t = slide(tracked)
            r_t, r_u = rep_t.get("residual_end"), rep.get("residual_end")
            chosen = r_t is None or r_u is None or r_t <= r_u * (1.0 + TRACK_TIE)
            how = {}
            if followed is not None:  # slides that agree: the one not carried from the neighbour
                voxel = float(np.max(np.asarray(volume.voxel_size, dtype=np.float64)))
                apart = float(np.median(np.linalg.norm(aligned_t.vertices - aligned.vertices,
                                                       axis=1))) / voxel
                how = {"apart_voxels": apart, "chosen_by": "agreement"
                       if apart <= FOLLOW_AGREE else "residual"}
                chosen = chosen and apart > FOLLOW_AGREE
            extra = dict(extra, track=dict(extra.get("track") or {}, chosen=bool(chosen),
                                           residual_tracked=r_t, residual_untracked=r_u, **how))
            if chosen:
                aligned, rep = aligned_t, rep_t
    except NUMERICAL_FAILURES as exc:  # an ill-posed system: the frame keeps its wrap
        return mesh, _skip(extra, "pattern", f"numerical failure in pattern alignment: {exc}")
    if start is not None:
        rep = dict(rep, start="neighbour")
    return aligned, _ran(dict(extra, pattern=rep), "pattern")


def track_pattern(mesh: Mesh, extra: dict, target: Mesh, volume, reference: Mesh,
                  reference_volume) -> tuple[Mesh, dict]:
    """Carry ``mesh`` into this frame by a 3D registration of its volume onto the
    reference's (:func:`tissuecarto.image.tracking.track_in_volume`), as the start of the
    pattern alignment. A failure leaves the wrap as it was, with the reason in ``skipped``; a
    registration that did not lower the image mismatch is not kept (``track.kept`` False,
    ``track.reason``)."""
    from ..image.tracking import track_in_volume

    try:
        tracked, rep = track_in_volume(mesh, volume, reference, reference_volume, target)
    except (*NUMERICAL_FAILURES, MemoryError) as exc:
        return mesh, _skip(extra, "track", f"the volume registration failed: {exc}")
    # a registration that did not lower the mismatch ran, and was not kept (its report says
    # why): the frame goes on from its own wrap
    return (tracked if rep["kept"] else mesh), _ran(dict(extra, track=rep), "track")


def followed_start(aligned: Mesh, target: Mesh, pattern: Pattern, neighbour_volume,
                   options: WrapOptions) -> Mesh | None:
    """A Moebius frame's neighbour followed into it: the neighbour's aligned wrap
    shrink-wrapped onto ``target`` (:func:`tissuecarto.engine.runners.run_shrinkwrap`, its
    registration starting from the neighbour's pose) and carried from the neighbour's image
    ``neighbour_volume`` to this frame's (:func:`tissuecarto.image.tracking.track_in_volume`:
    one frame's motion). So the frame's alignment need not restart from the keyframe's map.
    None where the tracking is off or fails."""
    if options.pattern_options("moebius").track != "volume" or neighbour_volume is None:
        return None
    from ..image.tracking import track_in_volume
    from .continuity import frame_context, using
    from .runners import run_shrinkwrap

    try:
        with using(frame_context(target, pattern)):  # registration from the neighbour's pose
            wrapped = run_shrinkwrap(aligned, target, pattern[1], options)[0]
        return track_in_volume(wrapped, pattern[0], aligned, neighbour_volume, target)[0]
    except (*NUMERICAL_FAILURES, ValueError, MemoryError):  # no candidate
        return None


def alignment_start(own: Mesh, aligned: Mesh, unaligned: Mesh, target: Mesh,
                    pattern: Pattern) -> tuple[Mesh | None, dict]:
    """Where a warm-started Moebius frame's alignment starts (``pattern_start =
    'neighbour'``).

    Candidates: the frame's own wrap ``own``; the neighbour's correction carried over by the
    two frames' wraps (:func:`tissuecarto.stabilize.carry_alignment`), as good as those two
    wraps agree; the neighbour's aligned wrap ``aligned`` registered (similarity) onto
    ``target``, as good as the motion between the frames is rigid. The one whose image
    matches the keyframe's best (:func:`tissuecarto.stabilize.pattern_mismatch`) is kept;
    mismatches within ``MISMATCH_TIE`` (1e-6 relative: rounding) of the lowest are a tie, kept
    by the earlier candidate (own, carried, registered).

    Returns
    -------
    start : Mesh or None
        None: the frame's own wrap.
    report : dict
        ``chosen`` and each candidate's ``mismatch``.
    """
    from ..image.stabilize import carry_alignment, pattern_mismatch
    from .bare_steps import rigid_step

    volume, ref_mesh, ref_volume = pattern
    cands: dict[str, Mesh] = {"own": own}
    if not all(np.array_equal(m.faces, own.faces) for m in (aligned, unaligned, ref_mesh)):
        return None, {"chosen": "own", "mismatch": {}}
    loc = SurfaceLocator(target.vertices, target.faces)
    cands["carried"] = carry_alignment(aligned, unaligned, own, target, locator=loc)
    try:
        moved = rigid_step(aligned, target, scale=True)[0]
        cands["registered"] = moved.with_vertices(loc.query(moved.vertices)[2])
    except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - degenerate input
        pass
    mismatch = {k: pattern_mismatch(m, volume, ref_mesh, ref_volume) for k, m in cands.items()}
    # mismatches within MISMATCH_TIE are a tie, which goes to the earlier candidate (own first)
    names = list(mismatch)
    chosen = names[tie_break([mismatch[k] for k in names], rel_tol=MISMATCH_TIE)]
    return (None if chosen == "own" else cands[chosen]), {"chosen": chosen,
                                                          "mismatch": mismatch}


# ------------------------------------------------------------------------------ one frame
def jsonable(x: Any) -> Any:
    """``x`` with numpy values as Python ones and large arrays as a short note."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist() if x.size <= 64 else f"<array {x.shape}>"
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


def frame_report(wrapped: Mesh, extra: dict, regime: str, target: Mesh, keyframe: Mesh,
                 fid: dict | None = None, t0: float | None = None
                 ) -> tuple[Mesh, FrameReport]:
    """A frame's measures and report (every frame's, the keyframe's too).

    Returns the mesh (with the keyframe's UV map where the step dropped it) and its
    :class:`~tissuecarto.engine.results.FrameReport`: ``regime``, ``fidelity`` (both ways,
    µm), ``score``, ``flipped_uv``, ``distortion`` (log2 area ratio to the keyframe: median
    and p95 of its absolute value; None where the faces differ), ``n_vertices``,
    ``seconds``, ``steps`` (those that ran), ``skipped`` (step -> reason) and ``step`` (the
    steps' own reports).
    """
    from ..surface.metrics import area_distortion, fidelity, flipped_uv_triangles

    if fid is None:
        fid = fidelity(wrapped, target).as_dict()
    if wrapped.uv is None:
        wrapped = wrapped.replace(uv=keyframe.uv, uv_faces=keyframe.uv_faces)
    distortion = None  # a step that refined the mesh has no face-to-face reference
    if same_faces(wrapped, keyframe):
        dist = np.abs(area_distortion(wrapped, keyframe))
        dist = dist[np.isfinite(dist)]
        if dist.size:
            distortion = {"median": float(np.median(dist)),
                          "p95": float(np.percentile(dist, 95))}
    extra = dict(extra)
    steps, skipped = extra.pop("steps", []), extra.pop("skipped", {})
    report = FrameReport(
        regime=regime, fidelity=fid, score=fidelity_score(fid),
        flipped_uv=(None if wrapped.uv is None
                    else int(np.count_nonzero(flipped_uv_triangles(wrapped)))),
        distortion=distortion, n_vertices=int(wrapped.n_vertices),
        seconds=0.0 if t0 is None else time.perf_counter() - t0,
        steps=tuple(steps), skipped=dict(skipped), step=jsonable(extra))
    return wrapped, report


def _choose_regime(regime: str, source: Mesh, target: Mesh, keyframe: Mesh,
                   options: WrapOptions, prefer: dict | None = None, context=None
                   ) -> tuple[str, Mesh, dict, dict, dict, str | None]:
    """The regime's wrap (``auto``: :func:`tissuecarto.engine.evidence.choose_auto`): (regime
    used, mesh, extra, fidelity, tried, auto's reason)."""
    from ..surface.metrics import fidelity
    from .evidence import choose_auto, fit_threshold

    def run(r: str) -> tuple:
        wrapped, extra = run_regime(r, source, target, keyframe, options,
                                    prefer if r == "moebius" else None)
        fid = fidelity(wrapped, target).as_dict()
        return wrapped, extra, fid, fidelity_score(fid)

    if regime != "auto":
        t1 = time.perf_counter()
        wrapped, extra, fid, score = run(regime)
        return regime, wrapped, extra, fid, {regime: {
            "score": score, "seconds": time.perf_counter() - t1}}, None
    thr, text = fit_threshold(options, context)
    r, (wrapped, extra, fid, _), tried, reason = choose_auto(run, auto_order(), thr, text,
                                                             context)
    return r, wrapped, extra, fid, tried, reason


def wrap_frame(source: Mesh, target: Mesh, keyframe: Mesh, regime: str,
               options: WrapOptions | None = None, pattern: Pattern | None = None,
               prefer: dict | None = None, images: Pattern | None = None
               ) -> tuple[Mesh, FrameReport]:
    """Wrap one frame: the regime's steps, its pattern alignment, its report.

    Parameters
    ----------
    source : Mesh
        Where a chained regime starts (the neighbouring frame's result, or the keyframe).
    target : Mesh
        The frame's surface.
    keyframe : Mesh
        The keyframe (UV map); unchained regimes start from it.
    regime : {'fixed', 'rigid', 'shrinkwrap', 'moebius', 'auto'}
    options : WrapOptions, optional
    pattern : (Volume, Mesh, Volume), optional
        This frame's volume, a reference wrap (same connectivity: the previous frame's result
        or the keyframe) and the reference frame's volume: the wrap (``auto``: the one it
        chose, when that regime has a pattern step and is not Moebius, whose reference is the
        keyframe) is then slid along the target until the image pattern matches the
        reference's.
    prefer : dict, optional
        The Moebius rotational alignment's choice among near-tied peaks
        (:func:`moebius_prefer`).
    images : (Volume, Mesh, Volume), optional
        This frame's volume, the keyframe, its volume: what the registration's choice among
        near-tied poses and ``auto``'s choice compare (:mod:`tissuecarto.engine.continuity`,
        :mod:`tissuecarto.engine.evidence`); default ``pattern``. A regime without a pattern
        step (rigid) has them too.

    Returns
    -------
    mesh : Mesh
        The wrapped mesh (keyframe connectivity and UV map).
    report : FrameReport
        :func:`frame_report`'s, with ``fits``, ``fit_threshold`` and, for auto, ``tried``
        and ``auto_reason``.
    """
    from .continuity import frame_context, using

    options = options or WrapOptions()
    t0 = time.perf_counter()
    context = frame_context(target, pattern if images is None else images)
    with using(context):
        r, wrapped, extra, fid, tried, reason = _choose_regime(regime, source, target,
                                                               keyframe, options, prefer,
                                                               context)
    # auto: the pattern step of the regime it chose, if that regime has one (fixed and rigid
    # have none) and chains (a moebius frame's reference is the keyframe, not auto's previous
    # frame)
    chosen = get_regime(r)
    if pattern is not None and chosen.pattern and (r == regime or chosen.chained):
        # tracked through the volume from a chained wrap (a warm start) only
        wrapped, extra = align_pattern(wrapped, extra, target, options.pattern_options(regime),
                                       pattern, track=chosen.chained)
        if "pattern" in extra:
            fid = None  # moved: measure again
    wrapped, report = frame_report(wrapped, extra, r, target, keyframe, fid, t0)
    if regime == "auto":
        report = report.with_(tried=tried, auto_reason=reason)
    return wrapped, _check_fit(report, options, context)


def _check_fit(report: FrameReport, options: WrapOptions, context=None) -> FrameReport:
    """``fits``: the wrap within the fit threshold of its surface (``fidelity_voxels`` of the
    frame's voxel size with images, else ``fidelity_threshold`` µm; else a FitWarning)."""
    from .evidence import fit_threshold

    thr, text = fit_threshold(options, context)
    fits = bool(report.score <= thr)
    if not fits:
        warnings.warn(f"the {report.regime} wrap does not fit the frame's surface: p95 "
                      f"distance {report.score:.3g} µm > {text}", FitWarning, stacklevel=3)
    return report.with_(fits=fits, fit_threshold=thr)


def align_frame(wrapped: Mesh, report: FrameReport, target: Mesh, keyframe: Mesh,
                options: WrapOptions, pattern: Pattern, start: Mesh | None = None,
                followed: Mesh | None = None) -> tuple[Mesh, FrameReport]:
    """The pattern alignment of a Moebius frame already wrapped by :func:`wrap_frame` without
    one (its alignment starts from its neighbour's: ``pattern_start = 'neighbour'``); from
    ``start`` when given. Returns the mesh and report as :func:`wrap_frame` does; the seconds
    add up both steps."""
    t0 = time.perf_counter() - report.seconds
    extra = dict(report.step, steps=list(report.steps), skipped=dict(report.skipped))
    wrapped, extra = align_pattern(wrapped, extra, target, options.pattern_options("moebius"),
                                   pattern, start, followed, track=False)
    from .continuity import frame_context

    wrapped, rep = frame_report(wrapped, extra, report.regime, target, keyframe, None, t0)
    return wrapped, _check_fit(rep, options, frame_context(target, pattern))


