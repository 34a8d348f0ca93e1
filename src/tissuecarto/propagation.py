"""Carry one keyframe UV map through a movie: ``propagate`` and its registry of methods.

A *method* wraps a source mesh (the keyframe, or the previous frame's result) onto a target
frame's surface and returns a mesh with the source's connectivity and UV map:

    step(source: Mesh, target: Mesh, keyframe: Mesh, **options) -> (Mesh, dict)

Methods live beside the algorithms they use and are looked up lazily by name, so importing
this module stays cheap. ``chained`` methods start each frame from the previous result
(shrink-wrapping); the others start every frame from the keyframe (fixed, Moebius), which makes
frames independent and parallelizable. Rigid registration can be chained or not.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from .mesh import Mesh
from .metrics import Fidelity, fidelity

__all__ = ["METHODS", "PropagationResult", "propagate", "register_method"]


@dataclass(frozen=True)
class _MethodSpec:
    target: str  # "module:function"
    chained: bool


METHODS: dict[str, _MethodSpec] = {
    "fixed": _MethodSpec("tissuecarto.propagation:fixed_step", chained=False),
    "rigid": _MethodSpec("tissuecarto.registration:rigid_step", chained=True),
    "shrinkwrap": _MethodSpec("tissuecarto.wrapping:shrinkwrap_step", chained=True),
    "moebius": _MethodSpec("tissuecarto.moebius:moebius_step", chained=False),
}


def register_method(name: str, target: str, chained: bool) -> None:
    """Add a propagation method (``target`` is ``"module:function"``)."""
    METHODS[name] = _MethodSpec(target, chained)


def _resolve(name: str) -> tuple[Callable, bool]:
    if name not in METHODS:
        raise ValueError(f"unknown propagation method {name!r}; choose from {sorted(METHODS)}")
    spec = METHODS[name]
    mod, fn = spec.target.split(":")
    return getattr(importlib.import_module(mod), fn), spec.chained


def fixed_step(source: Mesh, target: Mesh, keyframe: Mesh, **_) -> tuple[Mesh, dict]:
    """The fixed-surface regime: every frame reuses the keyframe mesh unchanged."""
    return keyframe, {}


@dataclass
class PropagationResult:
    """Wrapped meshes (one per input frame, the keyframe's connectivity and UV map) and a
    report per frame (method, source frame, fidelity, timings and method-specific entries)."""

    meshes: list[Mesh]
    reports: list[dict] = field(default_factory=list)

    def __iter__(self):  # allows ``meshes, reports = propagate(...)``
        return iter((self.meshes, self.reports))


def propagate(keyframe: Mesh, meshes: Sequence[Mesh], method: str = "fixed",
              direction: str = "forward", key_index: int | None = None,
              progress: bool = True, measure: bool = True, **options) -> PropagationResult:
    """Carry the keyframe's UV map onto every frame of a movie.

    Parameters
    ----------
    keyframe : Mesh
        The mesh with the UV map, lying on the surface of frame ``key_index``.
    meshes : sequence of Mesh
        One target surface per frame (any connectivity).
    method : {'fixed', 'rigid', 'shrinkwrap', 'moebius'}
        The regime; see the module docstring.
    direction : {'forward', 'backward', 'both'}
        The order in which chained methods walk away from the keyframe. 'forward' walks to later
        frames, 'backward' to earlier ones, 'both' does both (frames on either side of the
        keyframe). ``key_index`` defaults to the first frame for 'forward', the last for
        'backward'. For unchained methods the direction only orders the work.
    key_index : int, optional
        The frame the keyframe belongs to; it is returned as is.
    progress : bool
        Show a progress bar.
    measure : bool
        Compute fidelity both ways for every frame (costs two AABB queries per frame).
    **options
        Passed to the method's step function.

    Returns
    -------
    PropagationResult
        ``meshes[i]`` lies on ``meshes[i]``'s surface with the keyframe's connectivity and UV.
    """
    from tqdm.auto import tqdm

    n = len(meshes)
    if n == 0:
        return PropagationResult([], [])
    if direction not in ("forward", "backward", "both"):
        raise ValueError(f"direction must be 'forward', 'backward' or 'both', got {direction!r}")
    if key_index is None:
        key_index = n - 1 if direction == "backward" else 0
    if not 0 <= key_index < n:
        raise ValueError(f"key_index {key_index} outside 0..{n - 1}")
    step, chained = _resolve(method)
    order: list[tuple[int, int]] = []  # (frame, source frame)
    if direction in ("forward", "both"):
        order += [(i, i - 1) for i in range(key_index + 1, n)]
    if direction in ("backward", "both"):
        order += [(i, i + 1) for i in range(key_index - 1, -1, -1)]
    if direction == "forward" and key_index > 0:
        order += [(i, i + 1) for i in range(key_index - 1, -1, -1)]
    if direction == "backward" and key_index < n - 1:
        order += [(i, i - 1) for i in range(key_index + 1, n)]
    out: list[Mesh | None] = [None] * n
    reports: list[dict | None] = [None] * n
    out[key_index] = keyframe
    reports[key_index] = {"frame": key_index, "method": "keyframe", "source": key_index,
                          "seconds": 0.0}
    if measure:
        reports[key_index]["fidelity"] = fidelity(keyframe, meshes[key_index]).as_dict()
    bar = tqdm(order, desc=f"propagate ({method})", disable=not progress, unit="frame")
    for frame, src in bar:
        source = out[src] if chained else keyframe
        t0 = time.perf_counter()
        wrapped, extra = step(source, meshes[frame], keyframe=keyframe, **options)
        dt = time.perf_counter() - t0
        rep = {"frame": frame, "method": method, "source": src if chained else key_index,
               "seconds": dt}
        rep.update(extra)
        if measure:
            fid: Fidelity = fidelity(wrapped, meshes[frame])
            rep["fidelity"] = fid.as_dict()
        out[frame] = wrapped
        reports[frame] = rep
    return PropagationResult(out, reports)  # type: ignore[arg-type]
