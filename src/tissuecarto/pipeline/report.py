"""The report of a movie run: report.json, plots over time, a projection montage, renders of
the UV grid on wrapped meshes, and one self-contained HTML page embedding them.

Figures are drawn headless (matplotlib ``Figure`` with the Agg canvas, no pyplot state) and
every file is written atomically.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core.mesh import Mesh
from ..io.atomic import atomic_write_bytes, atomic_write_text

__all__ = [
    "DRIFT_MAX_PX",
    "DRIFT_MEDIAN_PX",
    "DriftWarning",
    "default_drift_options",
    "drift_plot_top",
    "drift_summary",
    "flagged_frames",
    "frame_drift",
    "montage_title",
    "plot_drift",
    "plot_metrics",
    "projection_montage",
    "render_uv_grid",
    "summarize",
    "write_report",
]

DRIFT_MEDIAN_PX = 1.0
"""Default threshold (px) on a frame's median patch shift (:func:`write_report`)."""
DRIFT_MAX_PX = 3.0
"""Default threshold (px) on a frame's largest patch shift (:func:`write_report`)."""


def _figure(w: float, h: float, dpi: int = 110):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def _get(entry: dict, *keys, default=np.nan):
    cur: Any = entry
    for k in keys:
        if not isinstance(cur, dict) or cur.get(k) is None:
            return default
        cur = cur[k]
    return cur


def plot_metrics(frames: list[dict]) -> bytes:
    """PNG of per-frame fidelity (µm, both ways), flipped UV triangles, area distortion and
    timings over time."""
    t = np.array([f["t"] for f in frames])
    fig = _figure(10, 6.5)
    axs = fig.subplots(2, 2)
    ax = axs[0, 0]
    for way, style in (("wrapped_to_target", "-"), ("target_to_wrapped", "--")):
        for stat, color in (("p95", "C0"), ("max", "C3")):
            ax.plot(t, [_get(f, "fidelity", way, stat) for f in frames], style, color=color,
                    marker=".", label=f"{stat} {way.replace('_', ' ')}")
    ax.set_title("fidelity (distance to the frame's surface)")
    ax.set_ylabel("µm")
    ax.legend(fontsize=7)
    _draw_flips(axs[0, 1], frames)
    ax = axs[1, 0]
    ax.plot(t, [_get(f, "distortion", "median") for f in frames], marker=".", label="median")
    ax.plot(t, [_get(f, "distortion", "p95") for f in frames], marker=".", label="p95")
    ax.set_title("area distortion vs keyframe, |log2 area ratio|")
    ax.legend(fontsize=7)
    ax = axs[1, 1]
    w = np.array([_get(f, "timings", "wrap", default=0.0) or 0.0 for f in frames], float)
    p = np.array([_get(f, "timings", "project", default=0.0) or 0.0 for f in frames], float)
    ax.bar(t, w, label="wrap", color="C2")
    ax.bar(t, p, bottom=w, label="project", color="C4")
    ax.set_title("time per frame")
    ax.set_ylabel("s")
    ax.legend(fontsize=7)
    for a in axs.ravel():
        a.set_xlabel("frame t")
    fig.tight_layout()
    return _png(fig)


def _draw_flips(ax, frames: list[dict]) -> str:
    """The flipped-UV-triangles panel: bars with their counts where any frame has some
    (``"bars"``), else a line saying there are none (``"none"``) or that no frame measured
    them (``"unmeasured"``); an all-zero bar chart would look empty."""
    t = np.array([f["t"] for f in frames])
    n = np.array([_get(f, "flipped_uv", default=np.nan) for f in frames], dtype=float)
    ax.set_title("flipped UV triangles")
    if np.nansum(n) > 0:
        bars = ax.bar(t, np.nan_to_num(n), color="C1")
        ax.bar_label(bars, labels=[("" if not np.isfinite(v) else f"{int(v)}") for v in n],
                     fontsize=7)
        ax.set_ylabel("triangles")
        return "bars"
    kind = "none" if np.isfinite(n).any() else "unmeasured"
    msg = ("no flipped UV triangles in any frame" if kind == "none"
           else "flipped UV triangles not measured")
    ax.text(0.5, 0.5, msg, ha="center", va="center", transform=ax.transAxes)
    ax.set_yticks([])
    return kind


def projection_montage(stack, times: list[int], max_frames: int = 10,
                       layer: int | None = None, offsets=None) -> bytes:
    """PNG montage of the projections: one row per channel, one column per (sampled) frame.

    Parameters
    ----------
    stack : (T, Z, C, Y, X) float32 array, or a sequence of T (Z, C, Y, X) frames
        The movie hyperstack; only the sampled frames are indexed (a sequence that reads
        them from disk, :meth:`tissuecarto.io.RunFolder.projections`, reads those alone).
    times : list of int
        Time index of each frame.
    max_frames : int
        At most this many frames (evenly spaced) are shown.
    layer : int, optional
        Which layer to show (default: the middle one).
    offsets : sequence of float, optional
        The layers' normal offsets (µm), for the title naming the layer shown.
    """
    T = len(stack)
    cols = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    first = np.asarray(stack[cols[0]])
    Z, C = first.shape[:2]
    z = Z // 2 if layer is None else layer
    shown = np.stack([first[z]] + [np.asarray(stack[i])[z] for i in cols[1:]])  # (n, C, Y, X)
    fig = _figure(1.6 * len(cols), 1.7 * C)
    axs = np.asarray(fig.subplots(C, len(cols), squeeze=False))
    for c in range(C):
        vals = shown[:, c]
        fin = vals[np.isfinite(vals)]
        lo, hi = (np.percentile(fin, [1, 99.5]) if fin.size else (0.0, 1.0))
        for j, ti in enumerate(cols):
            ax = axs[c, j]
            ax.imshow(np.nan_to_num(shown[j, c], nan=lo), cmap="magma", vmin=lo,
                      vmax=hi if hi > lo else lo + 1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_title(f"t={times[ti]}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"channel {c}", fontsize=8)
    fig.suptitle(montage_title(z, Z, offsets), fontsize=9)
    fig.subplots_adjust(wspace=0.03, hspace=0.03)
    return _png(fig)


def montage_title(layer: int, n_layers: int, offsets=None) -> str:
    """``"layer 2 of 3, offset +0 µm along the normal"``: which layer a montage shows."""
    txt = f"layer {layer + 1} of {n_layers}"
    if offsets is not None and len(offsets) == n_layers:
        txt += f", offset {float(offsets[layer]):+g} µm along the outward normal"
    return txt


def render_uv_grid(meshes: list[Mesh], titles: list[str], checks: int = 12) -> bytes:
    """PNG renders of wrapped meshes coloured by a UV checkerboard (``checks`` squares per
    side), so that one can see the map moving with the tissue. Flat shading by the face
    normal; one panel per mesh."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = _figure(3.6 * len(meshes), 3.6)
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    lo = np.min([m.vertices.min(0) for m in meshes], axis=0)
    hi = np.max([m.vertices.max(0) for m in meshes], axis=0)
    for i, (m, title) in enumerate(zip(meshes, titles)):
        ax = fig.add_subplot(1, len(meshes), i + 1, projection="3d")
        uvc = m.uv[m.uv_faces].mean(axis=1) % 1.0
        check = (np.floor(uvc[:, 0] * checks) + np.floor(uvc[:, 1] * checks)) % 2
        base = np.where(check[:, None] > 0, [0.95, 0.75, 0.2], [0.2, 0.35, 0.8])
        shade = 0.45 + 0.55 * np.abs(m.face_normals @ light)
        poly = Poly3DCollection(m.vertices[m.faces], facecolors=base * shade[:, None],
                                edgecolors="none")
        ax.add_collection3d(poly)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.set_axis_off()
        ax.set_title(title, fontsize=9)
    return _png(fig)


def summarize(frames: list[dict]) -> dict:
    """Movie-level numbers: worst fidelity both ways, total flipped triangles, regimes used,
    keyframes used, total timings."""
    def worst(way, stat):
        v = [_get(f, "fidelity", way, stat) for f in frames]
        v = [x for x in v if np.isfinite(x)]
        return float(max(v)) if v else None

    regimes: dict[str, int] = {}
    for f in frames:
        regimes[f.get("regime", "?")] = regimes.get(f.get("regime", "?"), 0) + 1
    return {
        "n_frames": len(frames),
        "fidelity_max_um": {"wrapped_to_target": worst("wrapped_to_target", "max"),
                            "target_to_wrapped": worst("target_to_wrapped", "max")},
        "fidelity_p95_um": {"wrapped_to_target": worst("wrapped_to_target", "p95"),
                            "target_to_wrapped": worst("target_to_wrapped", "p95")},
        "flipped_uv_total": int(sum(f.get("flipped_uv") or 0 for f in frames)),
        "regimes": regimes,
        "keyframes": sorted({f.get("keyframe") for f in frames if f.get("keyframe") is not None}),
        "seconds": {"wrap": float(sum((_get(f, "timings", "wrap", default=0) or 0)
                                      for f in frames)),
                    "project": float(sum((_get(f, "timings", "project", default=0) or 0)
                                         for f in frames))},
    }


def _b64(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def write_report(run, cfg=None, extra: dict | None = None, *,
                 drift_median_px: float = DRIFT_MEDIAN_PX,
                 drift_max_px: float = DRIFT_MAX_PX,
                 drift_options: dict | None = None) -> dict[str, Path]:
    """Write OUT/report.json, OUT/plots/*.png and OUT/report.html for a finished run.

    Each frame entry of ``run.frames`` gets a ``drift`` entry (see :func:`frame_drift`):
    the image-based drift of its projection against the previous frame and against its
    keyframe, flagged over the thresholds.

    Parameters
    ----------
    run : tissuecarto.movie.MovieRun
        The run (its ``frames`` entries, ``wrapped`` meshes and ``output`` folder).
    cfg : MovieConfig, optional
        Recorded in the page.
    extra : dict, optional
        More movie-level numbers to record (e.g. ground-truth drift of a synthetic movie).
    drift_median_px, drift_max_px : float
        A frame is flagged when the median or the max of its patch shifts, against the
        previous frame or against its keyframe, is over these (px).
    drift_options : dict, optional
        Passed to :func:`tissuecarto.drift.patch_shifts` (default: :func:`default_drift_options`).

    Returns
    -------
    dict of Path
        ``json``, ``html`` and the plots.
    """
    from .. import __version__
    from ..io.runfolder import RunFolder, RunFolderError

    out = Path(run.output)
    frames = run.frames
    drift_med, drift_max = _check_threshold(drift_median_px, "drift_median_px"), \
        _check_threshold(drift_max_px, "drift_max_px")
    try:  # the layers are chosen from the first frame's projection
        first = _read_frame_projection(out, int(frames[0]["t"])) if frames else None
    except (OSError, ValueError, RunFolderError):
        first = None  # frame_drift says why
    frame_drift(out, frames, median_px=drift_med, max_px=drift_max,
                layer=_drift_layers(cfg, first), options=drift_options)
    from .verdicts import Thresholds, frame_verdict, movie_verdict

    th = Thresholds(fidelity_um=float(getattr(getattr(cfg, "options", None),
                                              "fidelity_threshold", 1.0)),
                    drift_median_px=drift_med, drift_max_px=drift_max)
    voxel_um = _smallest_voxel(out, cfg)
    for f in frames:
        f["verdict"] = frame_verdict(f, th, voxel_um)
    summary = summarize(frames)
    summary["drift"] = {"thresholds_px": {"median": drift_med, "max": drift_max},
                        "flagged": [f["t"] for f in flagged_frames(frames)]}
    summary["verdict"] = dict(movie_verdict([f["verdict"] for f in frames]),
                              thresholds=th.as_dict())
    if extra:
        summary.update(extra)
    doc = {"version": __version__, "summary": summary, "frames": frames}
    paths = {"json": atomic_write_text(out / "report.json", json.dumps(doc, indent=1,
                                                                        default=str))}
    plots: dict[str, bytes] = {"metrics": plot_metrics(frames),
                               "drift": plot_drift(frames, median_px=drift_med,
                                                   max_px=drift_max)}
    times = [f["t"] for f in frames]
    try:  # the sampled frames' projections alone are read (true values)
        plots["montage"] = projection_montage(
            RunFolder(out).projections(times), times, layer=_surface_layer(cfg),
            offsets=getattr(cfg, "offsets", None))
    except (RunFolderError, ValueError) as exc:
        import warnings

        warnings.warn(f"report: no projection montage: {exc}", UserWarning, stacklevel=2)
    have = [t for t in times if t in run.wrapped]
    if have:  # three of them, read alone
        pick = sorted(set(np.linspace(0, len(have) - 1, min(3, len(have)))
                          .round().astype(int).tolist()))
        plots["uv_grid"] = render_uv_grid([run.wrapped[have[i]] for i in pick],
                                          [f"t={have[i]}" for i in pick])
    for name, png in plots.items():
        paths[name] = atomic_write_bytes(out / "plots" / f"{name}.png", png)

    info = _run_facts(out, cfg, frames, getattr(run, "seconds", None))
    page = _page(__version__, out, frames, summary, plots, cfg, info, th, drift_med, drift_max)
    paths["html"] = atomic_write_text(out / "report.html", page)
    return paths


def _fmt(x) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "–"
    return "–" if not np.isfinite(x) else f"{x:.3g}"


# ------------------------------------------------------------------------------------ drift


def default_drift_options(grid: int) -> dict:
    """The report's default :func:`tissuecarto.drift.patch_shifts` options for a projection
    grid: patches of 32 px up to grid 256, else of grid / 8 px (64 at 512: more texture per
    patch, half the per-patch error on the synthetic movies), overlapping by half."""
    patch = 32 if grid <= 256 else int(grid // 8) // 2 * 2
    return {"patch": patch, "step": patch // 2}


def _check_threshold(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        v = float("nan")
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a number >= 0, got {x!r}")
    return v


def _surface_layer(cfg) -> int | None:
    """The layer whose offset is closest to the surface (None: the middle one)."""
    offsets = getattr(cfg, "offsets", None)
    if offsets is None or not len(offsets):
        return None
    return int(np.argmin(np.abs(np.asarray(offsets, dtype=np.float64))))


def _read_frame_projection(out: Path, t: int) -> np.ndarray:
    """Frame ``t``'s projection (Z=layers, C, Y, X) float32 from the run folder.

    The one place the report's drift reads projections."""
    from ..io.runfolder import RunFolder

    return RunFolder(out).read_projection(t)


def _drift_layers(cfg, first: np.ndarray | None = None, min_snr: float = 4.0
                  ) -> list[int] | None:
    """The layers the drift is measured on: all but the one closest to the surface, where
    there are others and they show the pattern (None: the middle one).

    The surface itself lies where the intensity changes fastest along the normal (it was
    segmented there), so its layer's pattern changes with any sub-voxel offset of the wrap
    from the tissue's boundary (per-frame segmentation, remeshing): contour-like patterns that
    do not move with the tissue. A layer a voxel inside or outside shows the tissue's own
    texture. Measured on the bend truth movie (shrinkwrap, frame 7): patch correlation at the
    true drift 0.53 on the surface layer, 0.81 and 0.82 at -4.2 and +4.2 µm.

    With ``first`` (a projection (layers, channels, rows, cols), e.g. the first frame's), a
    layer off the surface counts only where it covers at least 90 % of the surface layer's
    pixels and its standard deviation is at least ``min_snr`` times its noise
    (:func:`tissuecarto.image.drift.noise_sigma`) in some channel: a thin sheet whose signal
    lies on the surface alone keeps the surface layer.
    """
    offsets = getattr(cfg, "offsets", None)
    if offsets is None or len(offsets) < 2:
        return None
    surface = _surface_layer(cfg)
    others = [i for i in range(len(offsets)) if i != surface]
    if first is not None and first.ndim == 4 and first.shape[0] == len(offsets):
        from ..image.drift import noise_sigma

        def covered(x):
            return int(np.isfinite(x).all(axis=0).sum())

        need = 0.9 * covered(first[surface])
        with np.errstate(all="ignore"):
            others = [i for i in others if covered(first[i]) >= need and np.any(
                np.nanstd(first[i], axis=(1, 2)) >= min_snr * noise_sigma(first[i]))]
        if not others:
            return [surface]
    return others


def frame_drift(out, frames: list[dict], *, median_px: float = DRIFT_MEDIAN_PX,
                max_px: float = DRIFT_MAX_PX, layer: int | list[int] | None = None,
                options: dict | None = None) -> list[dict]:
    """Measure each frame's drift and store it as the frame entry's ``drift``.

    For each frame, its projection (layer ``layer``, default the middle one, or several
    layers, taken together as channels; all channels) is compared with the previous frame's and with its keyframe's by
    :func:`tissuecarto.drift.movie_drift`. Where a projection cannot be read, nothing is
    measured: every frame gets ``drift = {"error": ...}``, with a :class:`DriftWarning`.

    Parameters
    ----------
    out : path
        The run folder (``projections/frame_{t:04d}.tif``).
    frames : list of dict
        The report's frame entries (``t``, ``keyframe``), in movie order; changed in place.
    median_px, max_px : float
        Flag thresholds (px): ``drift["flagged"]`` is True when the median or the (robust)
        max of the drift against the previous frame or the keyframe is over them, and
        ``drift["reasons"]`` says which. A drift that does not stand for the map (its
        ``reliable`` False: too little of the map matched,
        :func:`tissuecarto.image.drift.drift_verdict`) is not compared with them: it flags
        the frame with its reason, also listed in ``drift["unreliable"]``, and
        ``drift["reliable"]`` is False.
    layer : int or list of int, optional
        The layer (default the middle one) or layers (taken together as channels) compared;
        :func:`write_report` measures on all but the surface layer (:func:`_drift_layers`). The
        layers used are recorded as ``drift["layers"]``.
    options : dict, optional
        Passed to :func:`tissuecarto.drift.image_drift` and
        :func:`tissuecarto.drift.patch_shifts`; unset keys from
        :func:`default_drift_options`.

    Returns
    -------
    list of dict
        ``frames``.
    """
    import warnings

    from ..image.drift import movie_drift
    from ..io.runfolder import RunFolderError

    out = Path(out)
    times = [int(f["t"]) for f in frames]
    keys = {t: int(f["keyframe"]) if f.get("keyframe") is not None else t
            for t, f in zip(times, frames)}

    first: dict[int, np.ndarray] = {}
    used_layers = None if layer is None else (
        [int(layer)] if isinstance(layer, (int, np.integer)) else [int(i) for i in layer])

    def image(t: int) -> np.ndarray:
        if t in first:
            return first.pop(t)
        stack = _read_frame_projection(out, t)
        if layer is None:
            return stack[stack.shape[0] // 2]
        if isinstance(layer, (int, np.integer)):
            return stack[int(layer)]
        sel = stack[list(layer)]  # (layers, channels, rows, cols): layers x channels
        return sel.reshape(-1, *sel.shape[-2:])

    try:
        if times:
            first[times[0]] = image(times[0])
            grid = first[times[0]].shape[-1]
        opts = dict(default_drift_options(grid) if times else {}, **(options or {}))
        res = movie_drift(times, keys, image, **opts)
    except (OSError, ValueError, RunFolderError) as exc:
        warnings.warn(f"report: drift not measured ({exc})", DriftWarning, stacklevel=2)
        for f in frames:
            f["drift"] = {"error": str(exc)}
        return frames
    for f in frames:
        d = res[int(f["t"])]
        reasons, unreliable = [], []
        for kind in ("previous", "keyframe"):
            s = d[kind]
            if s is not None and s.get("reliable") is False:
                # not a drift of the map: said so, never compared with the thresholds
                unreliable.append(f"drift vs {kind} (t={d[kind + '_t']}) unreliable: "
                                  f"{s.get('unreliable_reason')}")
                continue
            if s is None or s["median_px"] is None:
                continue
            if s["median_px"] > median_px:
                reasons.append(f"median {s['median_px']:.2f} px vs {kind} "
                               f"(t={d[kind + '_t']}) > {median_px:g}")
            if s["max_px"] > max_px:
                reasons.append(f"max {s['max_px']:.2f} px vs {kind} "
                               f"(t={d[kind + '_t']}) > {max_px:g}")
        f["drift"] = dict(d, flagged=bool(reasons or unreliable), reasons=reasons + unreliable,
                          layers=used_layers, reliable=not unreliable, unreliable=unreliable)
    return frames


class DriftWarning(UserWarning):
    """The report could not measure the drift of the projections (files missing or
    unreadable)."""


def _drift_reliable(entry: dict, kind: str) -> bool:
    """Whether a frame entry's drift against ``kind`` (previous / keyframe) may be shown as a
    drift figure: not marked ``reliable: false`` (older reports, without the field, are)."""
    s = (entry.get("drift") or {}).get(kind)
    return not (isinstance(s, dict) and s.get("reliable") is False)


def flagged_frames(frames: list[dict]) -> list[dict]:
    """The frame entries whose ``drift`` is flagged (see :func:`frame_drift`)."""
    return [f for f in frames if (f.get("drift") or {}).get("flagged")]


def drift_summary(frames: list[dict]) -> list[str]:
    """Lines for the command line: the worst drift, and each flagged frame with its reasons.
    Empty when no drift was measured."""
    measured = [f for f in frames if isinstance(f.get("drift"), dict)
                and "error" not in f["drift"]]
    if not measured:
        errs = [f["drift"]["error"] for f in frames if isinstance(f.get("drift"), dict)]
        return [f"drift: not measured ({errs[0]})"] if errs else []

    def worst(kind: str, stat: str) -> float | None:
        v = [(f["drift"].get(kind) or {}).get(stat) for f in measured
             if _drift_reliable(f, kind)]
        v = [x for x in v if x is not None]
        return max(v) if v else None

    def f2(x) -> str:
        return "–" if x is None else f"{x:.2f}"

    lines = [(f"drift (px, median / robust max, worst reliable frame): vs previous "
             f"{f2(worst('previous', 'median_px'))} / {f2(worst('previous', 'max_px'))}, vs "
             f"keyframe {f2(worst('keyframe', 'median_px'))} / "
             f"{f2(worst('keyframe', 'max_px'))}")]
    doubt = [f for f in measured if f["drift"].get("unreliable")]
    if doubt:
        lines.append(f"drift: WARNING: {len(doubt)} frame(s) with an unreliable drift (too "
                     f"little of the map matched; not a drift figure): "
                     + ", ".join(str(f["t"]) for f in doubt))
    bad = flagged_frames(measured)
    if bad:
        lines.append(f"drift: {len(bad)} frame(s) flagged: "
                     + ", ".join(str(f["t"]) for f in bad))
        lines += [f"  t={f['t']}: " + "; ".join(f["drift"]["reasons"]) for f in bad]
    else:
        lines.append("drift: no frame over the thresholds")
    return lines


def plot_drift(frames: list[dict], *, median_px: float = DRIFT_MEDIAN_PX,
               max_px: float = DRIFT_MAX_PX) -> bytes:
    """PNG of each frame's drift (px): median, p95 and robust max against the previous frame
    (left) and against its keyframe (right), with the flag thresholds; flagged frames are
    marked, and an unreliable drift (``reliable`` False) is drawn off the lines, as grey
    crosses on a hatched band, labelled so."""
    from matplotlib.ticker import MaxNLocator

    t = np.array([f["t"] for f in frames])
    fig = _figure(10, 3.4)
    axs = fig.subplots(1, 2, sharey=True)
    for ax, kind in zip(axs, ("previous", "keyframe")):
        ok = np.array([_drift_reliable(f, kind) for f in frames], dtype=bool)
        for stat, color in (("median_px", "C0"), ("p95_px", "C1"), ("max_px", "C3")):
            v = np.array([_get(f, "drift", kind, stat) for f in frames], dtype=np.float64)
            ax.plot(t, np.where(ok, v, np.nan), marker=".", color=color,
                    label=stat.replace("_px", "").replace("max", "robust max"))
            if not ok.all():  # not a drift of the map: grey crosses, off the lines
                ax.plot(t[~ok], v[~ok], ls="none", marker="x", color="0.55",
                        label="unreliable (too little of the map matched)"
                        if stat == "median_px" else None)
        for i, ft in enumerate(t[~ok]):
            ax.axvspan(ft - 0.4, ft + 0.4, color="0.5", alpha=0.15, lw=0,
                       hatch="//", label=None)
        ax.axhline(median_px, color="C0", ls=":", lw=1, label=f"median limit {median_px:g}")
        ax.axhline(max_px, color="C3", ls=":", lw=1, label=f"max limit {max_px:g}")
        flag = [f["t"] for f in flagged_frames(frames)]
        for i, ft in enumerate(flag):
            ax.axvspan(ft - 0.4, ft + 0.4, color="red", alpha=0.12, lw=0,
                       label="flagged frame" if i == 0 else None)
        ax.set_title("drift vs the previous frame" if kind == "previous"
                     else "drift vs the keyframe")
        ax.set_xlabel("frame t")
        ax.set_ylim(0, drift_plot_top(frames, median_px, max_px))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=7)
    axs[0].set_ylabel("px")
    fig.tight_layout()
    return _png(fig)


def drift_plot_top(frames: list[dict], median_px: float, max_px: float) -> float:
    """The drift plot's y limit (px): above every plotted value and both thresholds, so that
    every flagged value is on the plot."""
    vals = [median_px, max_px]
    for f in frames:
        for kind in ("previous", "keyframe"):
            for stat in ("median_px", "p95_px", "max_px"):
                v = _get(f, "drift", kind, stat)
                if isinstance(v, (int, float)) and np.isfinite(v):
                    vals.append(float(v))
    return 1.08 * max(vals) + 0.05


def _drift_html(frames: list[dict], median_px: float, max_px: float) -> str:
    """The report's drift section: one row per frame, flagged rows highlighted."""
    if not any(isinstance(f.get("drift"), dict) for f in frames):
        return ""
    errs = [f["drift"]["error"] for f in frames if "error" in (f.get("drift") or {})]
    if errs:
        return f"<h2>Drift</h2><p>Not measured: {html.escape(errs[0])}</p>"
    rows = []
    for f in frames:
        d = f["drift"]
        cells = [f["t"], d.get("keyframe_t")]
        for kind in ("previous", "keyframe"):
            s = d.get(kind) or {}
            mark = "" if _drift_reliable(f, kind) else " (unreliable)"
            share = s.get("measured_share")
            cells += [_fmt(s.get("median_px")) + mark, _fmt(s.get("p95_px")) + mark,
                      _fmt(s.get("max_px")) + mark,
                      (f"{s['used']}/{s['patches']}"
                       + ("" if share is None else f" ({share:.0%} of the map)")) if s else "–"]
        cells.append("; ".join(d.get("reasons") or []) or "")
        cls = " class='flagged'" if d.get("flagged") else ""
        rows.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in cells)
                    + "</tr>")
    head = ("t", "keyframe", "prev median px", "prev p95", "prev robust max",
            "prev patches used", "key median px", "key p95", "key robust max",
            "key patches used", "flagged")
    bad = [str(f["t"]) for f in flagged_frames(frames)]
    lay = next((f["drift"].get("layers") for f in frames
                if isinstance(f.get("drift"), dict) and f["drift"].get("layers")), None)
    layers = (f" Measured on projection layer(s) {', '.join(str(i) for i in lay)} (the layers "
              f"off the surface are preferred where they show texture: the surface's own layer "
              f"shows the wrap's depth more than the tissue's pattern)." if lay else "")
    note = (f"<p><b>{len(bad)} frame(s) over the thresholds</b> (median &gt; {median_px:g} px "
            f"or max &gt; {max_px:g} px): t = {', '.join(bad)}.</p>" if bad else
            f"<p>No frame over the thresholds (median {median_px:g} px, max {max_px:g} px).</p>")
    doubt = [str(f["t"]) for f in frames if (f.get("drift") or {}).get("unreliable")]
    if doubt:
        note += (f"<p class='unreliable'><span class='bad'>Warning: the drift of frame(s) "
                 f"{', '.join(doubt)} is unreliable</span>: too little of the map matched the "
                 f"other image (the map may lie off the tissue), so the figures marked "
                 f"(unreliable) are not a drift of the map and are not compared with the "
                 f"thresholds.</p>")
    return (f"<h2>Drift</h2><p>Shifts of the projection's pattern (px), measured by correlation "
            f"on a grid of patches, against the previous frame and against the keyframe; a map "
            f"that follows the tissue keeps them near 0. Patches outside the map or without "
            f"texture are left out (used/all, and the share of the map they cover). The "
            f"median, p95 and robust max (99th percentile) are over the measured pixels of the "
            f"map.{layers}</p>{note}<table><tr>"
            + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + "".join(rows) + "</table>")


# ------------------------------------------------------------------------------------ the page
_CSS = """body{font-family:sans-serif;margin:2em;max-width:1250px;color:#222}
table{border-collapse:collapse;font-size:13px;margin:0.5em 0}
td,th{border:1px solid #ccc;padding:3px 6px;text-align:left;vertical-align:top}
th{background:#f0f0f0}img{max-width:100%}
tr.bad td.verdict,span.bad{background:#f8c9c4;font-weight:bold}
tr.check td.verdict,span.check{background:#fbe8b0}
tr.good td.verdict,span.good{background:#cdeccd}
tr.flagged td{background:#fde0dc}td.num{text-align:right}ul.advice li{margin:0.3em 0}"""


def _e(x) -> str:
    return html.escape("–" if x is None else str(x))


def _smallest_voxel(out: Path, cfg) -> float | None:
    """The smallest voxel side (µm) of the run's frames (run.json), or of the configuration."""
    from ..io.runfolder import RunFolder, RunFolderError

    sizes = []
    try:
        sizes = [min(fr["voxel_size"]) for fr in RunFolder(out).read_run_info()["frames"]
                 if isinstance(fr.get("voxel_size"), list) and fr["voxel_size"]]
    except (RunFolderError, TypeError, ValueError):
        sizes = []
    if not sizes and getattr(cfg, "voxel_size", None):
        sizes = [min(cfg.voxel_size)]
    return float(min(sizes)) if sizes else None


def _run_facts(out: Path, cfg, frames: list[dict], seconds: float | None) -> dict:
    """The summary table's facts: voxel sizes, grid and its pixel size in µm, layers."""
    from ..io.runfolder import RunFolder, RunFolderError

    rf = RunFolder(out)
    voxels: list = []
    try:
        voxels = sorted({tuple(fr["voxel_size"]) for fr in rf.read_run_info()["frames"]
                         if isinstance(fr.get("voxel_size"), list)})
    except (RunFolderError, TypeError, ValueError):
        pass
    px = None
    try:
        px = rf.projection_pixel_size([f["t"] for f in frames])
    except (RunFolderError, TypeError, ValueError):
        pass
    return {"voxels": voxels, "pixel_um": px, "seconds": seconds}


def _config_rows(d: dict, prefix: str = "") -> list[tuple[str, str]]:
    """A resolved configuration as (field, value) rows: nested tables flattened with dots,
    long lists of paths shortened to their first and last."""
    rows: list[tuple[str, str]] = []
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            if v:
                rows += _config_rows(v, name + ".")
            continue
        if isinstance(v, list) and v and isinstance(v[0], dict):
            for i, item in enumerate(v):
                rows += _config_rows(item, f"{name}[{i}].")
            continue
        if isinstance(v, list) and len(v) > 4 and all(isinstance(x, str) for x in v):
            txt = f"{v[0]} … {v[-1]} ({len(v)} files)"
        elif isinstance(v, list) and len(v) > 12:
            txt = f"{v[0]} … {v[-1]} ({len(v)} values)"
        elif isinstance(v, list):
            txt = ", ".join(str(x) for x in v) if v else "(none)"
        elif v is None or v == "":
            txt = "(none)"
        else:
            txt = str(v)
        rows.append((name.replace("_", " "), txt))
    return rows


def _fmt_size(v) -> str:
    return " × ".join(f"{float(x):g}" for x in v)


def _page(version: str, out: Path, frames: list[dict], summary: dict, plots: dict,
          cfg, info: dict, th, drift_med: float, drift_max: float) -> str:
    """report.html: summary table, advice, per-frame verdicts, plots, configuration."""
    from .verdicts import advice, frame_ranges

    times = [f["t"] for f in frames]
    mv = summary["verdict"]
    regimes = ", ".join(f"{r} ({n} frame{'s' if n != 1 else ''})"
                        for r, n in summary["regimes"].items())
    voxels = "; ".join(f"{_fmt_size(v)} µm" for v in info["voxels"]) or "–"
    grid = getattr(cfg, "grid", None)
    px = info["pixel_um"]
    grid_txt = (f"{grid} × {grid} pixels over the UV square" if grid else "–")
    if px is not None:
        grid_txt += (f"; a pixel is {px[1]:.3g} µm along u × {px[0]:.3g} µm along v "
                     "(median over frames; square in UV, not in µm)")
    offsets = getattr(cfg, "offsets", None)
    layers = (f"{len(offsets)}: " + ", ".join(f"{o:+g}" for o in offsets)
              + " µm along the outward normal (positive: outside the surface)"
              if offsets is not None else "–")
    secs = info["seconds"]
    t_txt = (f"{secs:.1f} s in all; " if secs else "") + (
        f"wrapping {summary['seconds']['wrap']:.1f} s, projecting "
        f"{summary['seconds']['project']:.1f} s (sum over frames)")
    counts = mv["counts"]
    verdict_txt = (f"<span class='{mv['verdict']}'>{mv['verdict']}</span> — "
                   + ", ".join(f"{counts[k]} {k}" for k in ("good", "check", "bad")))
    keys = summary.get("keyframes") or []
    key_paths = {k.t: str(k.mesh) for k in getattr(cfg, "keyframes", [])}
    key_txt = ", ".join(f"t = {k}" + (f" ({html.escape(Path(key_paths[k]).name)})"
                                      if k in key_paths else "") for k in keys) or "–"
    rows = [("Frames", f"{len(frames)} (t = {_e(frame_ranges(times))})"),
            ("Regimes", _e(regimes)), ("Keyframe", key_txt), ("Voxel size (z × y × x)",
                                                            _e(voxels)),
            ("Projection grid", _e(grid_txt)), ("Layers", _e(layers)),
            ("Worst p95 distance to the surface",
             _e(_fmt(max([v for v in summary["fidelity_p95_um"].values() if v is not None],
                         default=None))) + " µm"),
            ("Flipped UV triangles (all frames)", _e(summary["flipped_uv_total"])),
            ("Overall verdict", verdict_txt), ("Time", _e(t_txt)),
            ("Output folder", f"<code>{_e(out)}</code>")]
    summary_html = "<table>" + "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows) \
        + "</table>"
    tips = advice(frames, th, key_paths)
    advice_html = ("<h2>What to try</h2><ul class='advice'>"
                   + "".join(f"<li>{_e(a)}</li>" for a in tips) + "</ul>") if tips else (
        "<h2>What to try</h2><p>Nothing: no frame is flagged and no cheaper choice was "
        "measured.</p>")

    frame_rows = []
    for f in frames:
        v = f["verdict"]
        dk = (f.get("drift") or {}).get("keyframe") or {}
        dp = (f.get("drift") or {}).get("previous") or {}
        skipped = "; ".join(f"{k}: {r}" for k, r in (f.get("skipped") or {}).items())
        warns = sorted({w.get("category", "") for w in f.get("warnings") or []
                        if isinstance(w, dict)})
        cells = [
            (f["t"], "num"), (f.get("regime"), ""), (f.get("source"), "num"),
            (v["verdict"] + ("" if not v["reasons"] else ": " + "; ".join(v["reasons"])),
             "verdict"),
            (f"{_fmt(dk.get('median_px'))} / {_fmt(dk.get('max_px'))}"
             + ("" if _drift_reliable(f, "keyframe") else " (unreliable)"), "num"),
            (f"{_fmt(dp.get('median_px'))} / {_fmt(dp.get('max_px'))}"
             + ("" if _drift_reliable(f, "previous") else " (unreliable)"), "num"),
            (_fmt(v.get("distance_p95_um")), "num"), (_fmt(v.get("distance_p95_voxels")), "num"),
            (f.get("flipped_uv"), "num"), (skipped or "–", ""), (", ".join(warns) or "–", ""),
            (_fmt(_get(f, "distortion", "median")), "num"),
            (_fmt(_get(f, "timings", "wrap")), "num"), (_fmt(_get(f, "timings", "project")),
                                                        "num")]
        frame_rows.append(f"<tr class='{v['verdict']}'>" + "".join(
            f"<td class='{c}'>{_e(x)}</td>" for x, c in cells) + "</tr>")
    head = ("t", "regime", "from frame", "verdict", "drift vs keyframe px (median / robust max)",
            "drift vs previous px (median / robust max)", "p95 distance µm", "p95 distance voxels",
            "flipped UV triangles", "skipped steps", "warnings",
            "area distortion (median |log2|)", "wrap s", "project s")
    frames_html = ("<h2>Frames</h2><p>Thresholds of the verdicts:</p><ul>"
                   + "".join(f"<li>{_e(x)}</li>" for x in th.lines()) + "</ul>"
                   "<p>The distance is the p95 of the closest-point distances between the "
                   "wrapped mesh and the frame's own surface, the worse of both ways; in "
                   "voxels of the smallest voxel side.</p><table><tr>"
                   + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + "".join(frame_rows)
                   + "</table>")
    warn = summary.get("warnings") or {}
    warn_html = ""
    if warn:
        warn_html = ("<h2>Warnings</h2><table><tr><th>kind</th><th>frames</th><th>first "
                     "(frame)</th></tr>" + "".join(
                         f"<tr><td>{_e(c)}</td><td class='num'>{_e(w.get('count'))}</td>"
                         f"<td>{_e(w.get('first'))} (t = {_e(w.get('first_t'))})</td></tr>"
                         for c, w in warn.items()) + "</table>")
    defects = summary.get("input_defects") or {}
    if defects:
        warn_html += ("<h2>Input meshes</h2><p>Defects found in the input meshes (the "
                      "pipeline handles them):</p><ul>" + "".join(
                          f"<li>{_e(k)}: {_e('; '.join(v))}</li>" for k, v in defects.items())
                      + "</ul>")
    gt = summary.get("ground_truth_drift_px")
    if isinstance(gt, dict):
        warn_html += ("<h2>Drift against the ground truth</h2><table>" + "".join(
            f"<tr><th>{_e(k)}</th><td>{_e(_fmt(v) if isinstance(v, float) else v)}</td></tr>"
            for k, v in gt.items()) + "</table>")

    def img(key: str, alt: str) -> str:
        return f"<img src='{_b64(plots[key])}' alt='{alt}'>" if key in plots else ""

    titles = {"metrics": "Quality over time: distance to the surface, flipped UV triangles, "
                         "area distortion, time",
              "montage": "Projections over time: " + (
                  montage_title(_surface_layer(cfg) if _surface_layer(cfg) is not None
                                else len(offsets) // 2, len(offsets), offsets)
                  if offsets is not None else "the middle layer"),
              "uv_grid": "The UV map on the wrapped surfaces (a checkerboard in UV)"}
    plot_html = ""
    for key in ("metrics", "montage", "uv_grid"):
        if key in plots:
            plot_html += f"<h2>{_e(titles[key])}</h2>{img(key, titles[key])}"
    drift_html = _drift_html(frames, drift_med, drift_max).replace(
        "<h2>Drift</h2>", "<h2>Drift of the projected pattern</h2>" + img("drift", "drift"), 1)
    cfg_rows = _config_rows(cfg.to_dict()) if cfg is not None else []
    cfg_html = ("<h2>Configuration</h2><table><tr><th>field</th><th>value</th></tr>"
                + "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in cfg_rows)
                + "</table>") if cfg_rows else ""
    return f"""<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>tissuecarto movie report</title><style>{_CSS}</style></head><body>
<h1>Movie report</h1>
<p>tissuecarto {_e(version)}.</p>
<h2>Summary</h2>{summary_html}
{advice_html}
{frames_html}
{drift_html}
{plot_html}
{warn_html}
{cfg_html}
</body></html>"""
