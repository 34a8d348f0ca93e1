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

from .io.atomic import atomic_write_bytes, atomic_write_text
from .mesh import Mesh

__all__ = [
    "plot_metrics",
    "projection_montage",
    "render_uv_grid",
    "summarize",
    "write_report",
]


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


def projection_montage(stack: np.ndarray, times: list[int], max_frames: int = 10,
                       layer: int | None = None) -> bytes:
    """PNG montage of the projections: one row per channel, one column per (sampled) frame.

    Parameters
    ----------
    stack : (T, Z, C, Y, X) float32
        The movie hyperstack.
    times : list of int
        Time index of each frame.
    layer : int, optional
        Which layer to show (default: the middle one).
    """
    T, Z, C = stack.shape[:3]
    cols = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    z = Z // 2 if layer is None else layer
    fig = _figure(1.6 * len(cols), 1.7 * C)
    axs = np.asarray(fig.subplots(C, len(cols), squeeze=False))
    for c in range(C):
        vals = stack[cols, z, c]
        fin = vals[np.isfinite(vals)]
        lo, hi = (np.percentile(fin, [1, 99.5]) if fin.size else (0.0, 1.0))
        for j, ti in enumerate(cols):
            ax = axs[c, j]
            ax.imshow(np.nan_to_num(stack[ti, z, c], nan=lo), cmap="magma", vmin=lo,
                      vmax=hi if hi > lo else lo + 1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_title(f"t={times[ti]}", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"channel {c}", fontsize=8)
    fig.subplots_adjust(wspace=0.03, hspace=0.03)
    return _png(fig)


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


def write_report(run, cfg=None, extra: dict | None = None) -> dict[str, Path]:
    """Write OUT/report.json, OUT/plots/*.png and OUT/report.html for a finished run.

    Parameters
    ----------
    run : tissuecarto.movie.MovieRun
        The run (its ``frames`` entries, ``wrapped`` meshes and ``output`` folder).
    cfg : MovieConfig, optional
        Recorded in the page.
    extra : dict, optional
        More movie-level numbers to record (e.g. ground-truth drift of a synthetic movie).

    Returns
    -------
    dict of Path
        ``json``, ``html`` and the plots.
    """
    from . import __version__
    from .io.runfolder import RunFolder, RunFolderError

    out = Path(run.output)
    frames = run.frames
    summary = summarize(frames)
    if extra:
        summary.update(extra)
    doc = {"version": __version__, "summary": summary, "frames": frames}
    paths = {"json": atomic_write_text(out / "report.json", json.dumps(doc, indent=1,
                                                                        default=str))}
    plots: dict[str, bytes] = {"metrics": plot_metrics(frames)}
    times = [f["t"] for f in frames]
    try:  # (T, Z, C, Y, X) true values; movie.tif drops a channel axis of one
        stack = np.stack([RunFolder(out).read_projection(t) for t in times])
    except (RunFolderError, ValueError) as exc:
        import warnings

        warnings.warn(f"report: no projection montage: {exc}", UserWarning, stacklevel=2)
    else:
        plots["montage"] = projection_montage(stack, times)
    wrapped = [run.wrapped[t] for t in times if t in run.wrapped]
    if wrapped:
        pick = sorted(set(np.linspace(0, len(wrapped) - 1, min(3, len(wrapped)))
                          .round().astype(int).tolist()))
        plots["uv_grid"] = render_uv_grid([wrapped[i] for i in pick],
                                          [f"t={times[i]}" for i in pick])
    for name, png in plots.items():
        paths[name] = atomic_write_bytes(out / "plots" / f"{name}.png", png)

    rows = []
    for f in frames:
        fid = f.get("fidelity") or {}
        rows.append("<tr>" + "".join(f"<td>{html.escape(str(x))}</td>" for x in (
            f["t"], f.get("regime"), f.get("keyframe"), f.get("source"),
            _fmt(_get(fid, "wrapped_to_target", "p95")), _fmt(_get(fid, "wrapped_to_target",
                                                                      "max")),
            _fmt(_get(fid, "target_to_wrapped", "p95")), _fmt(_get(fid, "target_to_wrapped",
                                                                      "max")),
            f.get("flipped_uv"), _fmt(_get(f, "distortion", "median")),
            _fmt(_get(f, "timings", "wrap")), _fmt(_get(f, "timings", "project")))) + "</tr>")
    head = ("t", "regime", "keyframe", "from", "w→t p95 µm", "w→t max µm", "t→w p95 µm",
            "t→w max µm", "flipped UV", "distortion", "wrap s", "project s")
    sections = [f"<h2>{html.escape(k)}</h2><img src='{_b64(v)}' alt='{k}'>"
                for k, v in plots.items()]
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>tissuecarto movie report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}
table{{border-collapse:collapse;font-size:13px}}td,th{{border:1px solid #ccc;padding:3px 6px}}
img{{max-width:100%}}pre{{background:#f4f4f4;padding:1em;overflow:auto}}</style></head><body>
<h1>tissuecarto movie report</h1>
<p>tissuecarto {html.escape(__version__)} — {len(frames)} frames, output
<code>{html.escape(str(out))}</code>.</p>
<h2>Summary</h2><pre>{html.escape(json.dumps(summary, indent=1, default=str))}</pre>
<h2>Frames</h2><table><tr>{''.join(f'<th>{h}</th>' for h in head)}</tr>{''.join(rows)}</table>
{''.join(sections)}
<h2>Configuration</h2><pre>{html.escape(json.dumps(cfg.to_dict() if cfg is not None else {},
                                                   indent=1, default=str))}</pre>
</body></html>"""
    paths["html"] = atomic_write_text(out / "report.html", page)
    return paths


def _fmt(x) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "–"
    return "–" if not np.isfinite(x) else f"{x:.3g}"
