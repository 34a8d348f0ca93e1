"""The movie pipeline: wrap every frame from a keyframe, project every frame, write a report.

``tissuecarto movie run MOVIE.toml`` (or :func:`run`) reads a movie description
(:mod:`tissuecarto.config`), checks everything it can before any work starts (files exist,
keyframes carry a UV map, every mesh overlaps its volume, channels exist), then

1. **wraps** each frame: a copy of a keyframe's connectivity and UV map moved onto the frame's
   surface by the frame's regime (``fixed``, ``rigid``, ``shrinkwrap``, ``moebius`` or ``auto``,
   see :mod:`tissuecarto.propagation`). Each frame is reached from its keyframe: with
   ``direction = "both"`` the nearer keyframe (ties to the earlier), with ``"forward"`` the
   nearest keyframe at or before it (frames before the first keyframe: the first), with
   ``"backward"`` the nearest at or after it. Chained regimes (rigid, shrinkwrap) start from the
   neighbouring frame's result on the way from the keyframe, the others (fixed, moebius) from
   the keyframe itself, which makes them independent and parallel (``shrinkwrap`` relaxes
   its wrap along the surface towards the previous frame's, ``moebius`` also tries
   registering the keyframe and relaxing it towards it, see :func:`_run_regime`; the option
   ``relax = "membrane" | "arap" | "none"`` under ``[wrapping.options.shrinkwrap]`` or
   ``[wrapping.options.moebius]`` chooses that relaxation; ``shrinkwrap`` and ``auto``
   frames are then slid along the surface until the image pattern matches the previous
   frame's, :func:`tissuecarto.stabilize.align_to_pattern`, options ``pattern = "previous" |
   "keyframe" | "none"`` and ``pattern_smoothness`` in µm under
   ``[wrapping.options.shrinkwrap]``; ``moebius`` frames are aligned to the keyframe's image
   pattern in the same way, ``pattern = "keyframe" | "none"`` under
   ``[wrapping.options.moebius]``: their wraps are independent and parallel, their
   alignments by default run in turn, each starting from the correction its neighbour
   needed, ``pattern_start = "neighbour" | "wrap"``, see :func:`pattern_start`). ``auto`` tries
   ``fixed, rigid, shrinkwrap, moebius`` in that order and keeps the first whose fidelity
   (p95 distance in µm, both ways) is within ``fidelity_threshold``, else the best one;
2. **projects** each frame's volume onto its wrapped mesh (independent, parallel: local worker
   processes or a dask.distributed cluster; each task reads its own volume lazily);
3. writes the **movie** hyperstack, the OME-Zarr and the **report**.

Resumable: every per-frame output has a sidecar JSON with a hash of everything it depends on
(input file digests, keyframe, regime and options, for chained frames the hash of the frame it
started from, projection parameters). A re-run skips frames whose outputs exist with the same
hash; ``force`` redoes them. All files are written atomically (temporary file, then rename), so
an interrupted run leaves no half-written file and keeps every frame already finished.

The run folder
--------------
The output folder's layout (run.json, meshes/, projections/, movie.tif, movie.ome.zarr,
report) belongs to :class:`tissuecarto.io.RunFolder`; every file here is written and read
through it. The image of each frame is read from the path in run.json (volumes are not
copied).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import AUTO_ORDER, MovieConfig, load_config
from .errors import ConfigError, TissuecartoError
from .geometry import SurfaceLocator
from .io import read_mesh
from .io.runfolder import RunFolder
from .mesh import Mesh

__all__ = [
    "MovieOverlapWarning",
    "MovieRun",
    "align_frame",
    "pattern_start",
    "plan_sources",
    "preflight",
    "project_frame",
    "run",
    "run_movie",
    "wrap_frame",
]

_CHAINED = {"rigid": True, "shrinkwrap": True, "fixed": False, "moebius": False}


class MovieOverlapWarning(UserWarning):
    """Part of a frame's mesh lies outside its volume (those pixels will be NaN)."""


# ------------------------------------------------------------------------------------ hashing
def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:32]


def _image_identity(path: Path) -> dict:
    st = os.stat(path)
    return {"path": str(Path(path).resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist() if x.size <= 64 else f"<array {x.shape}>"
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)


# ------------------------------------------------------------------------------------ planning
def plan_sources(times: list[int], keys: list[int], regimes: dict[int, str],
                 direction: str = "both") -> dict[int, tuple[int, int | None]]:
    """For every time index: (keyframe time, source time) where source is the neighbouring
    frame a chained regime starts from (None: start from the keyframe).

    Parameters
    ----------
    times : list of int
        Frame time indices, increasing.
    keys : list of int
        Keyframe time indices (a subset of ``times``).
    regimes : dict
        Regime per time index.
    direction : {'forward', 'backward', 'both'}
        Which keyframes may reach a frame (see the module docstring).
    """
    keys = sorted(keys)
    pos = {t: i for i, t in enumerate(times)}
    out: dict[int, tuple[int, int | None]] = {}
    for t in times:
        if t in keys:
            out[t] = (t, None)
            continue
        before = [k for k in keys if k < t]
        after = [k for k in keys if k > t]
        if direction == "forward":
            k = before[-1] if before else after[0]
        elif direction == "backward":
            k = after[0] if after else before[-1]
        else:
            cands = ([before[-1]] if before else []) + ([after[0]] if after else [])
            k = min(cands, key=lambda c: (abs(pos[c] - pos[t]), c))
        step = 1 if k < t else -1
        src = times[pos[t] - step]
        out[t] = (k, src if _CHAINED.get(regimes[t], True) else None)
    return out


@dataclass
class FramePlan:
    t: int
    mesh_path: Path
    image_path: Path
    keyframe: int
    source: int | None
    regime: str
    voxel_size: tuple[float, float, float]
    n_channels: int


@dataclass
class Preflight:
    frames: list[FramePlan]
    keyframes: dict[int, Mesh]
    meshes: dict[int, Mesh]


def preflight(cfg: MovieConfig) -> Preflight:
    """Check everything that can be checked before work starts; raise one clear error.

    Reads every mesh and keyframe, opens every volume lazily (shape, voxel size, channels), and
    checks that keyframes carry a UV map, that each mesh overlaps its volume (its bounding box
    in µm against the volume's extent) and that the requested channels exist.
    """
    from .io.volumes import read_volume

    meshes: dict[int, Mesh] = {}
    for t, p in zip(cfg.times, cfg.meshes):
        if not p.exists():
            raise ConfigError(f"frames mesh of t={t}: no such file: {p}")
        meshes[t] = read_mesh(p)
    keyframes: dict[int, Mesh] = {}
    for k in cfg.keyframes:
        if not k.mesh.exists():
            raise ConfigError(f"keyframes mesh of t={k.t}: no such file: {k.mesh}")
        km = read_mesh(k.mesh)
        if not km.has_uv:
            raise ConfigError(f"keyframes mesh of t={k.t}: {k.mesh} has no UV map (vt)")
        keyframes[k.t] = km
    regimes = {t: cfg.regime_of(t) for t in cfg.times}
    plan = plan_sources(cfg.times, list(keyframes), regimes, cfg.direction)
    frames = []
    for t, mp, ip in zip(cfg.times, cfg.meshes, cfg.images):
        vol = read_volume(ip, axes=cfg.axes, voxel_size=cfg.voxel_size)
        lo = np.asarray(vol.origin)
        hi = lo + vol.extent
        for what, m in (("mesh", meshes[t]),) + ((("keyframe", keyframes[t]),)
                                                   if t in keyframes else ()):
            inside = np.all((m.vertices >= lo) & (m.vertices <= hi), axis=1)
            if inside.mean() < 0.5:
                bb = np.round(np.stack([m.vertices.min(0), m.vertices.max(0)]), 1).tolist()
                raise ConfigError(
                    f"frame t={t}: the {what} {mp if what == 'mesh' else ''} (bounding box "
                    f"{bb[0]}..{bb[1]} µm) does not overlap the volume {ip} (extent "
                    f"{np.round(lo, 1).tolist()}..{np.round(hi, 1).tolist()} µm, z y x); "
                    f"check voxel_size and axis order")
            if not inside.all():
                warnings.warn(f"frame t={t}: {100 * (1 - inside.mean()):.1f}% of the {what} "
                              f"vertices lie outside the volume {ip}", MovieOverlapWarning,
                              stacklevel=2)
        bad = [c for c in cfg.channels if c >= vol.n_channels]
        if bad:
            raise ConfigError(f"projection.channels: channel {bad[0]} does not exist in {ip} "
                              f"({vol.n_channels} channel(s))")
        k, src = plan[t]
        frames.append(FramePlan(t, mp, ip, k, src, regimes[t], tuple(vol.voxel_size),
                                vol.n_channels))
    return Preflight(frames, keyframes, meshes)


# ------------------------------------------------------------------------------------ wrapping
def _fidelity_score(fid: dict) -> float:
    return max(fid["target_to_wrapped"]["p95"], fid["wrapped_to_target"]["p95"])


def _step_options(step: Callable, regime: str, options: dict) -> dict:
    """The keyword options of a regime's step. A movie needs the keyframe's connectivity in
    every frame, so a step's adaptive refinement (``max_edge``) and vertex insertion
    (``cover_threshold``) are off unless asked for."""
    import inspect

    opts = dict(options.get(regime, {}))
    for k in _MOVIE_OPTIONS:  # the movie's own options (see _run_regime), not the step's
        opts.pop(k, None)
    try:
        sig = inspect.signature(step).parameters
    except (TypeError, ValueError):  # pragma: no cover
        sig = {}
    if "max_edge" in sig and "max_edge" not in opts:
        opts["max_edge"] = float("inf")
    if "cover_threshold" in sig and "cover_threshold" not in opts:
        opts["cover_threshold"] = None
    return opts


_MOVIE_OPTIONS = ("relax", "pattern", "pattern_smoothness", "pattern_iterations",
                  "pattern_start", "pattern_intensity")
# per regime: the default pattern reference, the references allowed, Gauss-Newton rounds and
# smoothness (µm). A Moebius frame starts further from its reference, the keyframe, than a
# chained frame from the previous one, and what is left to correct (where the deformation is
# far from conformal, a constriction) is more local: benchmarks/bench_movie.py, large-moebius:
# max drift 3.01 px with 16 µm, 2.49 px with 12 µm
PATTERN_CHOICES = {"shrinkwrap": ("previous", ("previous", "keyframe", "none"), 3, 16.0),
                   "moebius": ("keyframe", ("keyframe", "none"), 6, 12.0)}


PATTERN_STARTS = ("neighbour", "wrap")


def pattern_start(options: dict) -> str:
    """Where a Moebius frame's alignment to the keyframe's pattern starts: ``"neighbour"``
    (default): from what the neighbouring frame (on the way from the keyframe) found, so each
    frame starts close to its answer and the alignments run one after another (the best
    matching of three candidates, see :func:`_alignment_start`); ``"wrap"``: its own wrap, so
    frames stay independent (in parallel), but a frame far from its keyframe may start
    outside the capture range of the pattern."""
    kind = str(options.get("moebius", {}).get("pattern_start", PATTERN_STARTS[0]))
    if kind not in PATTERN_STARTS:
        raise ValueError(f"wrapping.options.moebius.pattern_start: expected "
                         f"{' or '.join(repr(a) for a in PATTERN_STARTS)}, got {kind!r}")
    return kind


def _options_regime(regime: str) -> str | None:
    """Whose ``[wrapping.options.<regime>]`` table holds a regime's pattern options (``auto``
    frames use the shrinkwrap one's)."""
    return {"shrinkwrap": "shrinkwrap", "auto": "shrinkwrap", "moebius": "moebius"}.get(regime)


def pattern_reference(options: dict, regime: str) -> str:
    """A regime's ``pattern`` option: which frame's image the wrap is aligned to ('previous',
    'keyframe' or 'none'; the moebius regime: 'keyframe' or 'none', so that its frames stay
    independent); ``auto`` frames use the shrinkwrap options, other regimes have none."""
    name = _options_regime(regime)
    if name is None:
        return "none"
    default, allowed = PATTERN_CHOICES[name][:2]
    kind = options.get(name, {}).get("pattern", default)
    kind = "none" if kind in (None, False) else str(kind)
    if kind not in allowed:
        raise ValueError(f"wrapping.options.{name}.pattern: expected "
                         f"{', '.join(repr(a) for a in allowed)}, got {kind!r}")
    return kind


_ICP_TIE = 1.02  # chained ICP: residuals this close fit equally well (see _register_then_wrap)
_REGISTER_KINDS = {"affine": (True, True), "similarity": (True, False), "rigid": (False, False)}
# moebius regime: fractions of worst ICP matches ignored, tried in turn (see _run_regime)
_PREALIGN_TRIMS = (0.2, 0.3, 0.4)
_SCORE_KEEP = 0.7  # the fraction of closest distances that scores a trimmed registration


def _trimmed_score(mesh: Mesh, target: Mesh, locator: SurfaceLocator,
                   keep: float = _SCORE_KEEP) -> float:
    """Symmetric trimmed distance (µm): the mean of the smallest ``keep`` fraction of the
    mesh->target distances plus the same for target->mesh. The parts that changed shape most
    (a deep constriction) are left out both ways, so it compares registrations made with
    different trims on an equal footing."""
    d1 = np.sort(locator.distance(mesh.vertices))
    d2 = np.sort(SurfaceLocator(mesh.vertices, mesh.faces).distance(target.vertices))
    return float(d1[:max(int(keep * len(d1)), 1)].mean() + d2[:max(int(keep * len(d2)), 1)].mean())


def _trimmed_registration(keyframe: Mesh, target: Mesh, scale: bool, shear: bool
                          ) -> tuple[np.ndarray, float]:
    """Trimmed ICP of the keyframe onto the target from the inertia prealignment, for each trim
    of ``_PREALIGN_TRIMS``; the transform with the lowest :func:`_trimmed_score` is kept (a
    trim that suits the frame's change of shape, and a guard against an ICP that ends in a
    wrong local minimum, e.g. turned about the long axis of a nearly symmetric shape).

    Returns
    -------
    T : (4, 4) float64
    trim : float
        The trim that produced it.
    """
    from .registration import register as register_fn

    locator = SurfaceLocator(target.vertices, target.faces)
    best = None
    for trim in _PREALIGN_TRIMS:
        T, _ = register_fn(keyframe, target, scale=scale, shear=shear, prealign=True,
                           point_to_plane=False, trim=trim)
        score = _trimmed_score(keyframe.transform(T), target, locator)
        if best is None or score < best[0]:
            best = (score, np.asarray(T, dtype=np.float64), float(trim))
    return best[1], best[2]


def _register_then_wrap(start: Mesh, target: Mesh, keyframe: Mesh, kind: str,
                        initial: np.ndarray | None, options: dict,
                        trim: float | None = None) -> tuple[Mesh, dict]:
    """Register ``start`` onto ``target`` (ICP from ``initial``, default the identity; ``trim``:
    the fraction of worst matches ignored), then shrink-wrap the registered mesh onto the
    target."""
    from .propagation import _resolve
    from .registration import register

    scale, shear = _REGISTER_KINDS[kind]
    # point-to-point ICP: point-to-plane leaves sliding along the surface unconstrained, and
    # that sliding is exactly the drift of the pattern that a movie must avoid
    if initial is None:
        # consecutive frames are close: ICP from the identity, and from the inertia alignment
        # nearest the identity (a fast turn); the identity's where both fit equally well: about
        # the long axis of a nearly axisymmetric shape the inertia axes are arbitrary, and the
        # roll that comes with them is invisible to the surfaces (the pattern turns instead)
        T, info = register(start, target, scale=scale, shear=shear, initial=np.eye(4),
                           point_to_plane=False)
        T2, info2 = register(start, target, scale=scale, shear=shear, prealign=True,
                             choose="minimal", point_to_plane=False)
        if info["residual_mean"] > _ICP_TIE * info2["residual_mean"]:
            T, info = T2, info2
    else:
        T, info = register(start, target, scale=scale, shear=shear, initial=initial,
                           point_to_plane=False, trim=trim)
    step, _ = _resolve("shrinkwrap")
    wrapped, extra = step(start.transform(T), target, keyframe=keyframe,
                          **_step_options(step, "shrinkwrap", options))
    extra = dict(extra, registration={"kind": kind, "transform": np.asarray(T).tolist(),
                                      "residual_mean": info.get("residual_mean")})
    return wrapped, extra


def _distortion_p95(mesh: Mesh, keyframe: Mesh) -> float:
    from .metrics import area_distortion

    if mesh.faces.shape != keyframe.faces.shape:
        return float("inf")
    d = np.abs(area_distortion(mesh, keyframe))
    d = d[np.isfinite(d)]
    return float(np.percentile(d, 95)) if d.size else 0.0


def _run_regime(r: str, source: Mesh, target: Mesh, keyframe: Mesh, options: dict,
                register: str) -> tuple[Mesh, dict]:
    """One regime on one frame, with the movie's registration around it.

    ``shrinkwrap``: register the previous frame's result onto the target (``register`` kind,
    ICP from the identity since consecutive frames are close), shrink-wrap, then relax
    tangentially towards the registered previous result (the regime's ``relax`` option,
    :func:`_relax`); :func:`wrap_frame` then aligns it to the image pattern.
    ``moebius``: the Moebius map from the keyframe; then, unless ``register == 'none'``, two
    registered alternatives: a transform fitted to its correspondences seeds an ICP of the
    keyframe onto the target and a shrink-wrap; and a trimmed ICP from the inertia prealignment, a
    shrink-wrap and a tangential relaxation towards the registered keyframe (the regime's
    ``relax`` option, :func:`_relax`), considered only where its fidelity is within 1.5x
    (+ 0.05 µm) of the Moebius wrap's. Of these the one with the lowest area distortion (p95
    of the |log2 area ratio| to the keyframe) is kept — the material moves smoothly. Every
    candidate starts from the keyframe, so frames stay independent.
    """
    from .propagation import _resolve

    if r == "shrinkwrap" and register != "none":
        wrapped, extra = _register_then_wrap(source, target, keyframe, register, None, options)
        return _relax(wrapped, extra, source, keyframe, target, options, "shrinkwrap")
    step, _ = _resolve(r)
    src = source if _CHAINED[r] else keyframe
    wrapped, extra = step(src, target, keyframe=keyframe, **_step_options(step, r, options))
    if r == "moebius" and register != "none" and wrapped.n_vertices == keyframe.n_vertices:
        from .registration import procrustes

        scale, shear = _REGISTER_KINDS[register]
        T0 = procrustes(keyframe.vertices, wrapped.vertices, scale=scale, shear=shear)
        alt, alt_extra = _register_then_wrap(keyframe, target, keyframe, register, T0, options)
        # also from the inertia prealignment (the Moebius map leaves a residual even for a
        # rigid turn; a registration recovers rigid and affine motion almost exactly), then a
        # tangential relaxation towards the registered keyframe; it competes only where it
        # fits the target about as well as the Moebius wrap (a wrong inertia alignment of a
        # nearly symmetric shape, or a bend, leaves it off the surface)
        from .metrics import fidelity

        # trimmed: the parts that changed shape most (a deep constriction) do not pull the
        # global transform
        T1, trim1 = _trimmed_registration(keyframe, target, scale, shear)
        alt1, alt1_extra = _register_then_wrap(keyframe, target, keyframe, register, T1,
                                               options, trim=trim1)
        alt1, alt1_extra = _relax(alt1, alt1_extra, keyframe, keyframe, target, options,
                                  "moebius")
        f0 = _fidelity_score(fidelity(wrapped, target).as_dict())
        f2 = _fidelity_score(fidelity(alt1, target).as_dict())
        d0, d1 = _distortion_p95(wrapped, keyframe), _distortion_p95(alt, keyframe)
        d2 = _distortion_p95(alt1, keyframe) if f2 <= 1.5 * f0 + 0.05 else float("inf")
        best = int(np.argmin([d0, d1, d2]))
        extra = dict(extra, refined_by_registration=bool(best > 0),
                     fidelity_p95={"moebius": f0, "prealigned": f2},
                     registration_start=["moebius", "moebius_fit", "prealign"][best],
                     distortion_p95={"moebius": d0, "registered": d1, "prealigned": d2})
        if best:
            a, a_extra = (alt, alt_extra) if best == 1 else (alt1, alt1_extra)
            wrapped, extra = a, dict(a_extra, **{k: v for k, v in extra.items()
                                                 if k not in a_extra})
    return wrapped, extra


_RELAX_ANCHOR = 0.03


def _relax(mesh: Mesh, extra: dict, start: Mesh, keyframe: Mesh, target: Mesh, options: dict,
           regime: str) -> tuple[Mesh, dict]:
    """Tangential relaxation of a registered-then-wrapped mesh:
    :func:`tissuecarto.relax.relax_on_surface` with the registered ``start`` as rest shape
    (``moebius``: the keyframe, so the distortion is minimized relative to the keyframe and
    frames stay independent; ``shrinkwrap``: the previous frame's wrap), which undoes part of
    the tangential sliding of closest-point fitting. The ``relax`` option of the regime:
    ``'membrane'`` (default), ``'arap'`` or ``'none'``."""
    kind = options.get(regime, {}).get("relax", "membrane")
    if kind in (None, "none", False) or mesh.faces.shape != keyframe.faces.shape \
            or mesh.faces.shape != start.faces.shape or "registration" not in extra:
        return mesh, extra
    from .relax import relax_on_surface

    T = np.asarray(extra["registration"]["transform"], dtype=np.float64)
    # anchor: a pull towards the wrap, so the relaxation corrects where the wrap slid (a
    # constriction) without spreading that correction over the whole surface
    relaxed, rep = relax_on_surface(mesh, start.transform(T), target, iterations=2,
                                    anchor=_RELAX_ANCHOR, energy=str(kind))
    return relaxed, dict(extra, relax=dict(rep, energy=str(kind)))


def _align_pattern(mesh: Mesh, extra: dict, target: Mesh, options: dict,
                   pattern: tuple | None, regime: str = "shrinkwrap",
                   start: Mesh | None = None) -> tuple[Mesh, dict]:
    """A regime's pattern stabilization (see :func:`_run_regime`), with the options of
    ``[wrapping.options.<regime>]`` (``auto``: the shrinkwrap ones); from ``start`` (same
    connectivity) instead of ``mesh`` when given."""
    if pattern is None:
        return mesh, extra
    volume, ref_mesh, ref_volume = pattern
    if mesh.faces.shape != ref_mesh.faces.shape or not np.array_equal(mesh.faces,
                                                                      ref_mesh.faces):
        return mesh, extra
    from .stabilize import align_to_pattern

    name = _options_regime(regime) or "shrinkwrap"
    opts = options.get(name, {})
    kw = {"iterations": int(opts.get("pattern_iterations", PATTERN_CHOICES[name][2])),
          "smoothness": float(opts.get("pattern_smoothness", PATTERN_CHOICES[name][3]))}
    if "pattern_intensity" in opts:
        kw["intensity_smoothness"] = (None if opts["pattern_intensity"] == "global"
                                      else float(opts["pattern_intensity"]))
    aligned, rep = align_to_pattern(mesh if start is None else start, volume, ref_mesh,
                                    ref_volume, target, **kw)
    if start is not None:
        rep = dict(rep, start="neighbour")
    return aligned, dict(extra, pattern=rep)


def wrap_frame(source: Mesh, target: Mesh, keyframe: Mesh, regime: str,
               options: dict | None = None, threshold: float = 1.0,
               register: str = "affine", pattern: tuple | None = None) -> tuple[Mesh, dict]:
    """Wrap one frame: run the regime's step and measure the result.

    Parameters
    ----------
    source : Mesh
        Where a chained regime starts (the neighbouring frame's result, or the keyframe).
    target : Mesh
        The frame's surface.
    keyframe : Mesh
        The keyframe (UV map); unchained regimes start from it.
    regime : {'fixed', 'rigid', 'shrinkwrap', 'moebius', 'auto'}
    options : dict
        Regime name -> keyword options of its step.
    threshold : float
        µm; ``auto`` accepts the first regime whose p95 distance both ways is within it.
    register : {'affine', 'similarity', 'rigid', 'none'}
        Registration around the shrinkwrap and moebius regimes (see :func:`_run_regime`).
    pattern : (Volume, Mesh, Volume), optional
        This frame's volume, a reference wrap (same connectivity: the previous frame's result
        or the keyframe) and the reference frame's volume: the wrap the regime gives (``auto``:
        the one it chose, unless Moebius) is then slid along the target until the image
        pattern matches the reference's (:func:`tissuecarto.stabilize.align_to_pattern`).

    Returns
    -------
    mesh : Mesh
        The wrapped mesh (keyframe connectivity and UV map).
    report : dict
        ``regime`` (the one used), ``tried`` (auto: each regime's score), ``fidelity``
        (both ways, µm), ``flipped_uv``, ``distortion`` (log2 area ratio to the keyframe:
        median and p95 of its absolute value), ``seconds``, ``step`` (the step's own report).
    """
    from .metrics import fidelity

    options = options or {}
    candidates = list(AUTO_ORDER) if regime == "auto" else [regime]
    best = None
    tried = {}
    t0 = time.perf_counter()
    for r in candidates:
        t1 = time.perf_counter()
        wrapped, extra = _run_regime(r, source, target, keyframe, options, register)
        fid = fidelity(wrapped, target).as_dict()
        score = _fidelity_score(fid)
        tried[r] = {"score": score, "seconds": time.perf_counter() - t1}
        if best is None or score < best[2]:
            best = (r, wrapped, score, fid, extra)
        if score <= threshold:
            break
    r, wrapped, score, fid, extra = best  # type: ignore[misc]
    align = pattern is not None and (r != "moebius" or regime == "moebius")
    # the surfaces leave the tangential part of a non-rigid motion undetermined (and a chain
    # adds that error up); the image pattern does not. (An auto frame that fell back to
    # Moebius has the previous frame, not the keyframe, as its reference.)
    wrapped, report = _frame_report(wrapped, extra, r, target, keyframe, options,
                                    pattern if align else None, regime, fid, t0)
    if regime == "auto":
        report["tried"] = tried
    return wrapped, report


def _frame_report(wrapped: Mesh, extra: dict, r: str, target: Mesh, keyframe: Mesh,
                  options: dict, pattern: tuple | None, regime: str, fid: dict | None,
                  t0: float, start: Mesh | None = None) -> tuple[Mesh, dict]:
    """The end of :func:`wrap_frame`: the pattern alignment (from ``start`` if given), then
    the frame's measures and report."""
    from .metrics import area_distortion, fidelity, flipped_uv_triangles

    if pattern is not None:
        wrapped, extra = _align_pattern(wrapped, extra, target, options, pattern, regime,
                                        start)
    if fid is None or "pattern" in extra:
        fid = fidelity(wrapped, target).as_dict()
    score = _fidelity_score(fid)
    wrapped = wrapped.replace(uv=keyframe.uv, uv_faces=keyframe.uv_faces) \
        if wrapped.uv is None else wrapped
    distortion = None  # a step that refined the mesh has no face-to-face reference
    if wrapped.faces.shape == keyframe.faces.shape and np.array_equal(wrapped.faces,
                                                                       keyframe.faces):
        dist = np.abs(area_distortion(wrapped, keyframe))
        dist = dist[np.isfinite(dist)]
        if dist.size:
            distortion = {"median": float(np.median(dist)),
                          "p95": float(np.percentile(dist, 95))}
    report = {"regime": r, "fidelity": fid, "score": score,
              "flipped_uv": int(np.count_nonzero(flipped_uv_triangles(wrapped))),
              "distortion": distortion, "n_vertices": int(wrapped.n_vertices),
              "seconds": time.perf_counter() - t0, "step": _jsonable(extra)}
    return wrapped, report


def _alignment_start(own: Mesh, aligned: Mesh, unaligned: Mesh, target: Mesh,
                     pattern: tuple) -> tuple[Mesh | None, dict]:
    """Where a warm-started Moebius frame's alignment starts (see :func:`pattern_start`).

    Candidates: the frame's own wrap ``own``; the neighbour's correction carried over by the
    two frames' wraps (:func:`tissuecarto.stabilize.carry_alignment`), as good as those two
    wraps agree; the neighbour's aligned wrap ``aligned`` registered (similarity) onto
    ``target``, as good as the motion between the frames is rigid. The one whose image
    matches the keyframe's best (:func:`tissuecarto.stabilize.pattern_mismatch`) is kept.

    Returns
    -------
    start : Mesh or None
        None: the frame's own wrap.
    report : dict
        ``chosen`` and each candidate's ``mismatch``.
    """
    from .registration import rigid_step
    from .stabilize import carry_alignment, pattern_mismatch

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
    chosen = min(mismatch, key=lambda k: (mismatch[k], k != "own"))
    return (None if chosen == "own" else cands[chosen]), {"chosen": chosen,
                                                          "mismatch": mismatch}


def align_frame(wrapped: Mesh, report: dict, target: Mesh, keyframe: Mesh, options: dict,
                pattern: tuple, start: Mesh | None = None) -> tuple[Mesh, dict]:
    """The pattern alignment of a frame already wrapped by :func:`wrap_frame` without one
    (a Moebius frame whose alignment starts from its neighbour's, see :func:`pattern_start`).

    Parameters
    ----------
    wrapped : Mesh
        The frame's wrap.
    report : dict
        Its report from :func:`wrap_frame`.
    target : Mesh
        The frame's surface.
    keyframe : Mesh
    options : dict
        Regime name -> options.
    pattern : (Volume, Mesh, Volume)
        As for :func:`wrap_frame`.
    start : Mesh, optional
        Where the alignment starts (default: ``wrapped``).

    Returns
    -------
    mesh, report
        As :func:`wrap_frame` returns them; the seconds add up both steps.
    """
    t0 = time.perf_counter() - float(report.get("seconds") or 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _frame_report(wrapped, dict(report.get("step") or {}), report["regime"],
                             target, keyframe, options, pattern, "moebius", None, t0, start)


def _read_pattern_volume(path: str, axes: str | None, voxel_size, channels: list):
    """One frame's volume for pattern alignment: the movie's channels, in memory."""
    from .io.volumes import read_volume

    v = read_volume(path, axes=axes, voxel_size=voxel_size)
    data = np.asarray(v.data)
    return v.replace(data=data[list(channels)] if channels else data)


def _wrap_task(source: Mesh, target: Mesh, keyframe: Mesh, regime: str, options: dict,
               threshold: float, register: str, pattern: tuple | dict | None = None
               ) -> tuple[Mesh, dict]:
    """One frame's wrap in a worker. ``pattern``: as for :func:`wrap_frame`, or, for an
    independent frame, ``{"image", "reference_image", "axes", "voxel_size", "channels"}``:
    the two volumes are read here (the keyframe is the reference wrap), so a task carries
    file names, not images."""
    if isinstance(pattern, dict):
        pattern = (_read_pattern_volume(pattern["image"], pattern["axes"],
                                        pattern["voxel_size"], pattern["channels"]),
                   keyframe,
                   _read_pattern_volume(pattern["reference_image"], pattern["axes"],
                                        pattern["voxel_size"], pattern["channels"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wrap_frame(source, target, keyframe, regime, options, threshold, register,
                          pattern)


# ------------------------------------------------------------------------------------ projecting
def project_frame(mesh: Mesh, image_path: str, voxel_size, axes: str | None, params: dict,
                  limits: list | None) -> tuple[Any, float]:
    """Read one frame's volume (lazily) and project it onto the wrapped mesh.

    Returns the :class:`tissuecarto.projection.Projection` and the seconds it took. Runs in a
    worker; writes nothing.
    """
    from .io.volumes import normalize_quantiles, read_volume
    from .projection import project

    t0 = time.perf_counter()
    vol = read_volume(image_path, axes=axes, voxel_size=voxel_size)
    if params["channels"]:
        vol = vol.replace(data=vol.data[list(params["channels"])])
    if params["normalize"] == "quantiles":
        lim = None if limits is None else np.asarray(limits, dtype=np.float64)
        vol, _ = normalize_quantiles(vol, tuple(params["quantiles"]), limits=lim)
    else:
        vol = vol.replace(data=np.asarray(vol.data, dtype=np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        proj = project(mesh, vol, offsets=params["offsets"], grid=params["grid"],
                       order=params["order"])
    return proj, time.perf_counter() - t0


# ------------------------------------------------------------------------------------ the run
@dataclass
class MovieRun:
    """What a run did.

    Attributes
    ----------
    output : Path
    frames : list of dict
        The per-frame report entries (as in report.json).
    wrapped : dict
        Time index -> wrapped Mesh.
    done, skipped : dict
        Stage ('wrap', 'project') -> list of time indices computed / reused.
    seconds : float
    """

    output: Path
    frames: list[dict]
    wrapped: dict[int, Mesh]
    done: dict[str, list[int]] = field(default_factory=dict)
    skipped: dict[str, list[int]] = field(default_factory=dict)
    seconds: float = 0.0


def run_movie(cfg: MovieConfig, force: bool = False, workers: int | None = None,
              scheduler: Any = None, progress: bool = True, report: bool = True,
              log: Callable[[str], None] | None = None) -> MovieRun:
    """Run the movie pipeline for a validated configuration; see the module docstring.

    Parameters
    ----------
    cfg : MovieConfig
    force : bool
        Redo every frame even when its outputs are up to date.
    workers : int, optional
        Local worker processes (default: ``cfg.workers``); 1 runs serially.
    scheduler : str or distributed.Client, optional
        Run the independent work on dask.distributed (default: ``cfg.scheduler``).
    progress : bool
        Show progress bars.
    report : bool
        Write report.json / report.html / plots.
    log : callable, optional
        Where to print stage messages (default: nothing when ``progress`` is False).
    """
    from tqdm.auto import tqdm

    from . import __version__
    from .parallel import make_executor

    t_start = time.perf_counter()
    say = log or ((lambda s: print(s, file=sys.stderr)) if progress else (lambda s: None))
    pre = preflight(cfg)
    out = Path(cfg.output)
    rf = RunFolder(out).create()
    frames = {f.t: f for f in pre.frames}
    workers = cfg.workers if workers is None else workers
    scheduler = cfg.scheduler if scheduler is None else scheduler
    run_info = {
        "version": __version__, "config": cfg.to_dict(),
        "frames": [{"t": f.t, "mesh": str(f.mesh_path), "image": str(f.image_path),
                    "voxel_size": list(f.voxel_size), "keyframe": f.keyframe,
                    "source": f.source, "regime": f.regime} for f in pre.frames],
        "keyframes": [{"t": k.t, "mesh": str(k.mesh)} for k in cfg.keyframes],
    }
    rf.write_run_info(run_info)

    digests = {t: _file_digest(frames[t].mesh_path) for t in frames}
    key_digest = {k.t: _file_digest(k.mesh) for k in cfg.keyframes}
    done: dict[str, list[int]] = {"wrap": [], "project": []}
    skipped: dict[str, list[int]] = {"wrap": [], "project": []}
    wrapped: dict[int, Mesh] = {}
    wrap_reports: dict[int, dict] = {}
    wrap_hash: dict[int, str] = {}

    # Moebius frames whose alignment to the keyframe's pattern starts from the neighbouring
    # frame's (see pattern_start): frame -> that neighbour (on the way from the keyframe)
    pos = {t: i for i, t in enumerate(cfg.times)}
    warm: dict[int, int] = {}
    if pattern_start(cfg.options) == "neighbour":
        for t, f in frames.items():
            if (f.regime == "moebius" and t != f.keyframe
                    and pattern_reference(cfg.options, "moebius") == "keyframe"):
                warm[t] = cfg.times[pos[t] - (1 if f.keyframe < t else -1)]

    def whash(t: int) -> str:
        if t not in wrap_hash:
            f = frames[t]
            src = None
            if f.source is not None and f.t != f.keyframe:
                src = whash(f.source)
            key = {
                "mesh": digests[t], "keyframe": key_digest[f.keyframe], "key_t": f.keyframe,
                "regime": "keyframe" if t == f.keyframe else f.regime, "source": src,
                "options": cfg.options if f.regime == "auto" else cfg.options.get(f.regime, {}),
                "threshold": cfg.fidelity_threshold if f.regime == "auto" else None,
                "register": cfg.register}
            pat = None if t == f.keyframe else pattern_inputs(t)
            if pat is not None:  # the wrap depends on the images too
                key["pattern"] = pat
                if t in warm:  # and on the neighbour its alignment starts from
                    key["pattern_from"] = whash(warm[t]) if warm[t] in warm else None
            wrap_hash[t] = _hash(key)
        return wrap_hash[t]

    def pattern_frame(t: int) -> tuple[str, int] | None:
        """(kind, the frame whose image frame t is aligned to), or None."""
        f = frames[t]
        kind = pattern_reference(cfg.options, f.regime)
        if kind == "none" or (kind == "previous" and f.source is None):
            return None
        return kind, (f.source if kind == "previous" else f.keyframe)

    def pattern_inputs(t: int) -> dict | None:
        if (choice := pattern_frame(t)) is None:
            return None
        kind, ref = choice
        return {"kind": kind, "image": _image_identity(frames[t].image_path),
                "reference_image": _image_identity(frames[ref].image_path),
                "channels": list(cfg.channels)}

    volumes: dict[int, Any] = {}

    def volume(t: int):
        """Frame t's volume (the projected channels) in memory; the last few are kept."""
        if t not in volumes:
            v = _read_pattern_volume(str(frames[t].image_path), cfg.axes, cfg.voxel_size,
                                     list(cfg.channels))
            while len(volumes) >= 3:  # this frame, its reference, the keyframe
                volumes.pop(next(iter(volumes)))
            volumes[t] = v
        return volumes[t]

    def pattern_args(t: int) -> tuple | None:
        if (choice := pattern_frame(t)) is None:
            return None
        ref = choice[1]
        return volume(t), wrapped[ref], volume(ref)

    def up_to_date(t: int) -> bool:
        return not force and rf.wrap_hash(t) == whash(t)

    def save_wrap(t: int, mesh: Mesh, rep: dict) -> None:
        rep = dict(rep, t=t, keyframe=frames[t].keyframe, source=frames[t].source)
        rf.write_wrap(t, mesh, _jsonable(rep), whash(t))
        wrapped[t], wrap_reports[t] = mesh, rep

    def load_wrap(t: int) -> None:
        wrapped[t], wrap_reports[t] = rf.read_wrap(t)

    executor = make_executor(workers, scheduler)
    try:
        # ---- stage 1: wrapping
        todo = []
        for t in cfg.times:
            if up_to_date(t):
                load_wrap(t)
                skipped["wrap"].append(t)
            else:
                todo.append(t)
        bar = tqdm(total=len(todo), desc="wrap", unit="frame", disable=not progress)
        # keyframes themselves
        for t in [t for t in todo if t == frames[t].keyframe]:
            from .metrics import fidelity, flipped_uv_triangles

            fid = fidelity(pre.keyframes[t], pre.meshes[t]).as_dict()
            flips = int(np.count_nonzero(flipped_uv_triangles(pre.keyframes[t])))
            save_wrap(t, pre.keyframes[t], {"regime": "keyframe", "fidelity": fid,
                                            "score": _fidelity_score(fid), "flipped_uv": flips,
                                            "distortion": {"median": 0.0, "p95": 0.0},
                                            "seconds": 0.0})
            done["wrap"].append(t)
            bar.update()
        # independent frames (start from the keyframe) in parallel; the warm-started Moebius
        # frames without their alignment, and with them the neighbours they start from whose
        # own wraps were loaded (their unaligned wraps are needed again)
        indep = [t for t in todo if t not in wrapped and frames[t].source is None]
        need = {warm[t] for t in indep if t in warm and warm[t] in warm} - set(indep)
        indep += sorted(need)

        def pattern_spec(t: int) -> dict | None:  # read in the worker (see _wrap_task)
            if pattern_inputs(t) is None or t in warm:
                return None
            return {"image": str(frames[t].image_path),
                    "reference_image": str(frames[frames[t].keyframe].image_path),
                    "axes": cfg.axes, "voxel_size": cfg.voxel_size,
                    "channels": list(cfg.channels)}

        tasks = [(pre.keyframes[frames[t].keyframe], pre.meshes[t],
                  pre.keyframes[frames[t].keyframe], frames[t].regime, cfg.options,
                  cfg.fidelity_threshold, cfg.register, pattern_spec(t)) for t in indep]
        unaligned: dict[int, tuple[Mesh, dict]] = {}
        for i, (mesh, rep) in executor.run(_wrap_task, tasks):
            t = indep[i]
            if t in warm:
                unaligned[t] = (mesh, rep)
                continue
            save_wrap(t, mesh, rep)
            done["wrap"].append(t)
            bar.update()
        # warm-started alignments, walking away from the keyframe
        for t in sorted((t for t in unaligned if t not in need),
                        key=lambda t: abs(pos[t] - pos[frames[t].keyframe])):
            f, (mesh, rep) = frames[t], unaligned[t]
            n, pat = warm[t], pattern_args(t)
            start, choice = None, None
            if n in unaligned and n in wrapped:
                start, choice = _alignment_start(mesh, wrapped[n], unaligned[n][0],
                                                 pre.meshes[t], pat)
                rep = dict(rep, step=dict(rep.get("step") or {}, pattern_start=choice))
            mesh, rep = align_frame(mesh, rep, pre.meshes[t], pre.keyframes[f.keyframe],
                                    cfg.options, pat, start)
            save_wrap(t, mesh, rep)
            done["wrap"].append(t)
            bar.update()
        # chained frames, walking away from the keyframe
        chained = sorted([t for t in todo if t not in wrapped],
                         key=lambda t: abs(pos[t] - pos[frames[t].keyframe]))
        for t in chained:
            f = frames[t]
            if f.source not in wrapped:  # pragma: no cover - plan guarantees order
                raise TissuecartoError(f"frame t={t}: its source frame {f.source} is missing")
            mesh, rep = _wrap_task(wrapped[f.source], pre.meshes[t], pre.keyframes[f.keyframe],
                                   f.regime, cfg.options, cfg.fidelity_threshold,
                                   cfg.register, pattern_args(t))
            save_wrap(t, mesh, rep)
            done["wrap"].append(t)
            bar.update()
        bar.close()

        # ---- stage 2: projections
        params = cfg.projection_params()
        limits = None
        if cfg.normalize == "quantiles":
            from .io.volumes import normalize_quantiles, read_volume

            k0 = cfg.keyframes[0].t
            v0 = read_volume(frames[k0].image_path, axes=cfg.axes, voxel_size=cfg.voxel_size)
            if cfg.channels:
                v0 = v0.replace(data=v0.data[list(cfg.channels)])
            _, lim = normalize_quantiles(v0, cfg.quantiles)
            limits = np.asarray(lim).tolist()
        phash = {t: _hash({"wrap": whash(t), "image": _image_identity(frames[t].image_path),
                           "voxel_size": cfg.voxel_size, "axes": cfg.axes, "params": params,
                           "limits": limits}) for t in cfg.times}

        ptodo, proj_seconds = [], {}
        for t in cfg.times:
            if not force and rf.projection_hash(t) == phash[t]:
                skipped["project"].append(t)
                proj_seconds[t] = rf.projection_seconds(t)
            else:
                ptodo.append(t)
        tasks = [(wrapped[t], str(frames[t].image_path), cfg.voxel_size, cfg.axes, params,
                  limits) for t in ptodo]
        bar = tqdm(total=len(ptodo), desc="project", unit="frame", disable=not progress)
        for i, (proj, secs) in executor.run(project_frame, tasks):
            t = ptodo[i]
            rf.write_projection(t, proj, {"tissuecarto_hash": phash[t], "t": t,
                                          "seconds": secs})
            proj_seconds[t] = secs
            done["project"].append(t)
            bar.update()
        bar.close()
    finally:
        executor.close()

    # ---- stage 3: movie hyperstack and OME-Zarr
    movie_hash = _hash([phash[t] for t in cfg.times])
    if force or rf.movie_hash() != movie_hash:
        say("writing movie.tif and movie.ome.zarr")
        stack = np.stack([rf.read_projection(t) for t in cfg.times])  # (T, Z, C, Y, X)
        rf.write_movie(stack, offsets=cfg.offsets, hash=movie_hash,
                       pixel_size_um=rf.projection_pixel_size(cfg.times))

    entries = []
    for t in cfg.times:
        rep = dict(wrap_reports[t])
        rep["t"] = t
        rep["timings"] = {"wrap": rep.pop("seconds", None), "project": proj_seconds.get(t)}
        entries.append(rep)
    res = MovieRun(out, entries, wrapped, done, skipped, time.perf_counter() - t_start)
    if report:
        from .report import write_report

        write_report(res, cfg)
    return res


def run(toml_path: str | os.PathLike, **kwargs) -> MovieRun:
    """Load a movie TOML and run it: ``run_movie(load_config(toml_path), **kwargs)``."""
    return run_movie(load_config(toml_path), **kwargs)
