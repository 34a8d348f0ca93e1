"""Verdicts on a movie run's frames, and advice where a better choice is measured.

:func:`frame_verdict` turns one frame's report entry (fidelity, drift, flipped UV triangles,
skipped steps, warnings) into ``good`` / ``check`` / ``bad`` with the reasons, against the
thresholds of :class:`Thresholds` (stated in the report). :func:`advice` reads the whole
movie's entries and says what to try, only from what the run measured (``auto``'s ``tried``
scores, frames of other regimes in the same movie, the drift and fidelity of each frame).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["Thresholds", "advice", "frame_ranges", "frame_verdict", "movie_verdict"]

VERDICTS = ("good", "check", "bad")


@dataclass(frozen=True)
class Thresholds:
    """What the verdicts compare with.

    Attributes
    ----------
    fidelity_um : float
        p95 distance (µm, the worse of both ways) over which a wrap does not fit its frame's
        surface: ``bad`` (the movie's ``fidelity_threshold``).
    fidelity_check : float
        Share of ``fidelity_um`` over which a frame is ``check``.
    drift_median_px, drift_max_px : float
        Median / largest patch shift (px, against the previous frame or the keyframe) over
        which a frame is ``check``.
    drift_bad_factor : float
        ... and ``bad`` over this multiple of them.
    """

    fidelity_um: float = 1.0
    fidelity_check: float = 0.5
    drift_median_px: float = 1.0
    drift_max_px: float = 3.0
    drift_bad_factor: float = 3.0

    def as_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """The thresholds in words (for the report)."""
        return [
            (f"bad: p95 distance to the frame's surface over {self.fidelity_um:g} µm (the "
             f"wrap does not fit), or drift median over "
             f"{self.drift_bad_factor * self.drift_median_px:g} px or max over "
             f"{self.drift_bad_factor * self.drift_max_px:g} px"),
            (f"check: p95 distance over {self.fidelity_check * self.fidelity_um:g} µm, drift "
             f"median over {self.drift_median_px:g} px or max over {self.drift_max_px:g} px, "
             "any flipped UV triangle, a skipped step, a warning, or drift not measured"),
            "good: none of these",
        ]


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) else None


def distance_p95(entry: dict) -> float | None:
    """The worse p95 distance (µm) of both ways between the wrap and its frame's surface."""
    fid = entry.get("fidelity") or {}
    vals = [_num((fid.get(w) or {}).get("p95")) for w in ("wrapped_to_target",
                                                          "target_to_wrapped")]
    vals = [v for v in vals if v is not None]
    return max(vals) if vals else None


def drift_worst(entry: dict, stat: str) -> tuple[float | None, str | None]:
    """The larger of a frame's drift ``stat`` (``median_px``, ``max_px``) against the previous
    frame and the keyframe, and against which; a drift marked ``reliable: false`` (too little
    of the map matched) is not a drift figure and is left out."""
    d = entry.get("drift") or {}
    best, which = None, None
    for kind in ("previous", "keyframe"):
        s = d.get(kind) or {}
        if s.get("reliable") is False:
            continue
        v = _num(s.get(stat))
        if v is not None and (best is None or v > best):
            best, which = v, kind
    return best, which


def frame_verdict(entry: dict, th: Thresholds, voxel_um: float | None = None) -> dict:
    """One frame's verdict.

    Parameters
    ----------
    entry : dict
        The frame's report entry (``fidelity``, ``drift``, ``flipped_uv``, ``skipped``,
        ``warnings``).
    th : Thresholds
    voxel_um : float, optional
        The smallest voxel side (µm), to state distances in voxels too.

    Returns
    -------
    dict
        ``verdict`` (good / check / bad), ``reasons`` (list of str, worst first),
        ``distance_p95_um``, ``distance_p95_voxels``.

    Examples
    --------
    >>> v = frame_verdict({"fidelity": {"wrapped_to_target": {"p95": 2.0}}}, Thresholds())
    >>> v["verdict"], v["reasons"][0]
    ('bad', 'p95 distance 2 µm > 1 µm: the wrap does not fit its surface')
    """
    bad: list[str] = []
    check: list[str] = []
    p95 = distance_p95(entry)
    vox = None if p95 is None or not voxel_um else p95 / voxel_um
    if p95 is None:
        check.append("distance to the surface not measured")
    else:
        txt = f"p95 distance {p95:.3g} µm" + (f" ({vox:.2g} voxels)" if vox is not None else "")
        if p95 > th.fidelity_um:
            bad.append(f"{txt} > {th.fidelity_um:g} µm: the wrap does not fit its surface")
        elif p95 > th.fidelity_check * th.fidelity_um:
            check.append(f"{txt} > {th.fidelity_check * th.fidelity_um:.3g} µm")
    d = entry.get("drift")
    if isinstance(d, dict) and "error" in d:
        check.append("drift not measured")
    elif isinstance(d, dict):
        for kind in ("previous", "keyframe"):
            s = d.get(kind) or {}
            if s.get("reliable") is False:
                what = "the previous frame" if kind == "previous" else "the keyframe"
                share = _num(s.get("matched_share", s.get("measured_share")))
                check.append(f"drift vs {what} unreliable"
                             + (f" ({share:.0%} of the map matched)" if share is not None
                                else "") + ": not a drift figure")
        for stat, lim, name in (("median_px", th.drift_median_px, "median"),
                                ("max_px", th.drift_max_px, "max")):
            v, kind = drift_worst(entry, stat)
            if v is None:
                continue
            what = "the previous frame" if kind == "previous" else "the keyframe"
            if v > th.drift_bad_factor * lim:
                bad.append(f"drift {name} {v:.2f} px vs {what} > "
                           f"{th.drift_bad_factor * lim:g}")
            elif v > lim:
                check.append(f"drift {name} {v:.2f} px vs {what} > {lim:g}")
    flips = entry.get("flipped_uv")
    if isinstance(flips, (int, float)) and flips > 0:
        check.append(f"{int(flips)} flipped UV triangle(s)")
    for step, why in (entry.get("skipped") or {}).items():
        check.append(f"step {step} skipped ({why})")
    cats: dict[str, int] = {}
    for w in entry.get("warnings") or []:
        c = w.get("category", "warning") if isinstance(w, dict) else "warning"
        if c == "FlippedUVWarning" and flips:
            continue  # counted above
        cats[c] = cats.get(c, 0) + 1
    for c, n in cats.items():
        check.append(f"{c}" + (f" x{n}" if n > 1 else ""))
    verdict = "bad" if bad else ("check" if check else "good")
    return {"verdict": verdict, "reasons": bad + check, "distance_p95_um": p95,
            "distance_p95_voxels": vox}


def movie_verdict(verdicts: list[dict]) -> dict:
    """The movie's verdict: the worst frame's, with the count of each."""
    counts = {v: sum(1 for x in verdicts if x["verdict"] == v) for v in VERDICTS}
    worst = "bad" if counts["bad"] else ("check" if counts["check"] else "good")
    return {"verdict": worst, "counts": counts}


def frame_ranges(times: list[int]) -> str:
    """``[1, 2, 3, 5]`` -> ``"1–3, 5"``."""
    times = sorted(times)
    parts: list[str] = []
    i = 0
    while i < len(times):
        j = i
        while j + 1 < len(times) and times[j + 1] == times[j] + 1:
            j += 1
        parts.append(str(times[i]) if i == j else f"{times[i]}–{times[j]}")
        i = j + 1
    return ", ".join(parts)


def _frames_word(times: list[int]) -> str:
    return ("frame " if len(times) == 1 else "frames ") + frame_ranges(times)


def advice(frames: list[dict], th: Thresholds, keyframe_paths: dict[int, str] | None = None
           ) -> list[str]:
    """What to try, where the run measured a better choice (or says what was not measured).

    Parameters
    ----------
    frames : list of dict
        The report's frame entries, each with its ``verdict`` (:func:`frame_verdict`).
    th : Thresholds
    keyframe_paths : dict, optional
        Keyframe time -> its mesh file (for commands in the advice).

    Returns
    -------
    list of str
        Plain sentences; empty when every frame is good and nothing cheaper was measured.
    """
    out: list[str] = []
    keyframe_paths = keyframe_paths or {}
    by_regime: dict[str, list[dict]] = {}
    for f in frames:
        by_regime.setdefault(str(f.get("regime")), []).append(f)

    def drift_max(f: dict) -> float | None:
        return drift_worst(f, "max_px")[0]

    # 1. frames that slide, against frames of another regime in the same movie that do not
    sliding = [f for f in frames if any("drift" in r for r in f["verdict"]["reasons"])
               and f.get("t") != f.get("keyframe")]
    for regime in sorted({str(f.get("regime")) for f in sliding}):
        fr = [f for f in sliding if str(f.get("regime")) == regime]
        worst = max((drift_max(f) or 0.0) for f in fr)
        msg = (f"{_frames_word([f['t'] for f in fr])} slide in {regime} (drift up to "
               f"{worst:.1f} px)")
        better = []
        for other, ofr in by_regime.items():
            if other == regime:
                continue
            ok = [f for f in ofr if f["verdict"]["verdict"] == "good"
                  and drift_max(f) is not None]
            if ok:
                better.append((max(drift_max(f) for f in ok), other, ok))
        if better:
            d, other, ok = min(better)
            out.append(f"{msg}; {other} fits {_frames_word([f['t'] for f in ok])} with at "
                       f"most {d:.1f} px drift: try regime = \"{other}\" (or a "
                       f"[[wrapping.stretch]] with regime = \"{other}\" for these frames).")
        else:
            alt = "moebius" if regime != "moebius" else "shrinkwrap"
            out.append(f"{msg}; no other regime was measured on this movie: try regime = "
                       f"\"auto\" (it tries fixed, rigid, shrinkwrap and moebius and keeps "
                       f"the first that fits) or \"{alt}\", and compare the drift here.")
    # 2. auto: what it measured
    auto = [f for f in frames if isinstance(f.get("tried"), dict) and f["tried"]]
    if auto:
        chosen = {str(f.get("regime")) for f in auto}
        spent = sum(sum(_num(v.get("seconds")) or 0.0 for k, v in f["tried"].items()
                        if k != f.get("regime")) for f in auto)
        if len(chosen) == 1 and all(f["verdict"]["verdict"] != "bad" for f in auto):
            r = chosen.pop()
            worst = max((distance_p95(f) or 0.0) for f in auto)
            out.append(f"auto chose {r} on every frame it wrapped ({_frames_word([f['t'] for f in auto])}, "
                       f"p95 distance at most {worst:.2g} µm): regime = \"{r}\" gives the "
                       f"same and saves the {spent:.1f} s spent trying the others.")
        for f in auto:
            if f["verdict"]["verdict"] == "bad":
                scores = {k: _num(v.get("score")) for k, v in f["tried"].items()}
                scores = {k: v for k, v in scores.items() if v is not None}
                if scores:
                    k = min(scores, key=scores.get)
                    out.append(f"frame {f['t']}: no regime fits (auto measured "
                               + ", ".join(f"{r} {s:.2g} µm" for r, s in scores.items())
                               + f"; best {k}); add a keyframe near it.")
    # 3. frames that do not fit
    nofit = [f for f in frames if any("does not fit" in r for r in f["verdict"]["reasons"])
             and not isinstance(f.get("tried"), dict)]
    if nofit:
        out.append(f"{_frames_word([f['t'] for f in nofit])} do not fit their surfaces: try "
                   "regime = \"auto\" (it measures each regime) or \"moebius\" for large "
                   "deformations, or add a keyframe near them.")
    # 4. the keyframe far from its own surface (units)
    for f in frames:
        if f.get("t") == f.get("keyframe"):
            vox = f["verdict"].get("distance_p95_voxels")
            if vox is not None and vox > 5:
                out.append(f"the keyframe of t={f['t']} lies {f['verdict']['distance_p95_um']:.3g} "
                           f"µm ({vox:.0f} voxels, p95) from its own frame's surface: are "
                           "its coordinates in voxels, or its axes in another order? Check "
                           "frames.voxel_size and frames.axes.")
    # 5. flipped UV triangles
    flipped = [f for f in frames if (f.get("flipped_uv") or 0) > 0]
    if flipped:
        keys = sorted({f.get("keyframe") for f in flipped if f.get("keyframe") is not None})
        paths = [keyframe_paths.get(k) for k in keys]
        cmd = " ".join(f"`tissuecarto uv {p} --repair --out {p}`" for p in paths if p) or \
            "`tissuecarto uv KEYFRAME --repair --out KEYFRAME`"
        out.append(f"{_frames_word([f['t'] for f in flipped])} have flipped UV triangles "
                   f"(up to {max(f['flipped_uv'] for f in flipped)}): the map folds over "
                   f"there; repair the keyframe's map with {cmd} and run again.")
    # 6. skipped steps
    skipped: dict[str, list[int]] = {}
    why: dict[str, Any] = {}
    for f in frames:
        for step, reason in (f.get("skipped") or {}).items():
            skipped.setdefault(step, []).append(f["t"])
            why.setdefault(step, reason)
    for step, ts in skipped.items():
        out.append(f"step {step} did not run on {_frames_word(ts)}: {why[step]}.")
    return out
