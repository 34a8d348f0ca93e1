"""Movie pipeline on synthetic ground-truth movies: pattern drift (UV pixels), correspondence
error (µm) and timings.

For each case a 10-frame synthetic movie is generated (``tissuecarto.synthetic``), written
as a movie folder and run with ``tissuecarto.movie.run_movie`` (grid 512). The wrapped meshes
are compared with the ground truth:

* drift: for every spot (material point) its UV position in each frame's projection; the
  distance in pixels at grid 512 between any two frames (all pairs), over all spots and over
  the spots where the keyframe's UV map is well conditioned (``well_mapped``: UV scale within
  2x the median, i.e. away from the poles of the cylindrical map, where one µm spans many
  pixels);
* correspondence error: distance in µm between each wrapped vertex and its material point;
* reported vs true drift per frame: the report's image-based drift (report.json ``drift``,
  median of the patch shifts of the projection, :mod:`tissuecarto.drift`) against the previous
  frame and the keyframe, beside the true drift of the spots over the same pair of frames
  (median over spots, all and well-mapped). The two are medians over different samples: the
  report's over patches spread evenly in UV (where the projection has texture and no holes),
  the truth's over spots spread evenly on the surface, so where the drift varies over the map
  (largest near the poles of the map, where the UV scale is large) they can differ by more
  than the measurement error.

Usage: ``python benchmarks/bench_movie.py [--frames 10] [--workers 2] [--cases a,b]
[--seeds 0,1,2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from tissuecarto.config import load_config
from tissuecarto.io import read_mesh
from tissuecarto.movie import run_movie
from tissuecarto.synthetic import (
    correspondence_error,
    keyframe_uv,
    synthetic_movie,
    uv_drift,
    well_mapped,
    write_synthetic_movie,
)

CASES = {
    # name: (shape, deformation preset, regime)
    "moderate-shrinkwrap": ("egg", "moderate", "shrinkwrap"),
    "large-moebius": ("egg", "large", "moebius"),
    "large-shrinkwrap": ("egg", "large", "shrinkwrap"),
    "large_anisotropic-moebius": ("egg", "large_anisotropic", "moebius"),
    "moderate-auto": ("egg", "moderate", "auto"),
}


def run_case(name: str, frames: int, workers: int, grid: int, folder: Path,
             seed: int = 0) -> dict:
    shape, deformation, regime = CASES[name]
    t0 = time.perf_counter()
    mv = synthetic_movie(shape=shape, deformation=deformation, n_frames=frames,
                         n_vertices=3000, seed=seed)
    t_gen = time.perf_counter() - t0
    toml = write_synthetic_movie(folder, movie=mv, regime=regime, grid=grid)
    cfg = load_config(toml)
    t0 = time.perf_counter()
    res = run_movie(cfg, workers=workers, progress=False, report=True)
    t_run = time.perf_counter() - t0
    wrapped = [read_mesh(cfg.output / "meshes" / f"frame_{t:04d}.obj") for t in cfg.times]
    key = keyframe_uv(mv, 0)
    ok = well_mapped(mv.spots, mv, key)
    from tissuecarto.synthetic import MaterialPoints

    sel = MaterialPoints(mv.spots.face[ok], mv.spots.bary[ok])
    d_all = uv_drift(wrapped, mv, grid, periodic=(True, False))
    d_ok = uv_drift(wrapped, mv, grid, material=sel, periodic=(True, False))
    err = correspondence_error(wrapped, mv)
    regimes = sorted({f["regime"] for f in res.frames})
    key_t = cfg.times.index(res.frames[0]["keyframe"]) if res.frames else 0
    per_frame = []
    for i, f in enumerate(res.frames):  # reported (report.json) vs true drift, per frame
        d = f.get("drift") or {}
        row = {"t": f["t"]}
        for kind, j in (("previous", i - 1), ("keyframe", key_t)):
            rep = d.get(kind) or {}
            row[kind] = {"reported_median_px": rep.get("median_px"),
                         "reported_max_px": rep.get("max_px"),
                         "true_median_px": float(d_all.pairwise_median[j, i])
                         if j >= 0 and j != i else None,
                         "true_median_well_mapped_px": float(d_ok.pairwise_median[j, i])
                         if j >= 0 and j != i else None}
        row["flagged"] = bool(d.get("flagged"))
        per_frame.append(row)
    fid = max(max(f["fidelity"]["wrapped_to_target"]["p95"],
                  f["fidelity"]["target_to_wrapped"]["p95"]) for f in res.frames)
    return {
        "case": name, "seed": seed, "frames": frames, "grid": grid, "regimes": regimes,
        "spots": len(mv.spots), "well_mapped_spots": int(ok.sum()),
        "drift_all_px": d_all.as_dict(), "drift_well_mapped_px": d_ok.as_dict(),
        "corr_err_um": {"median": float(np.median(err[1:])),
                        "p95": float(np.percentile(err[1:], 95)),
                        "max": float(err[1:].max()),
                        "median_last_frame": float(np.median(err[-1]))},
        "fidelity_p95_worst_um": fid,
        "flipped_uv": int(sum(f["flipped_uv"] for f in res.frames)),
        "drift_per_frame": per_frame,
        "seconds": {"generate": t_gen, "run": t_run,
                    "wrap_sum": float(sum(f["timings"]["wrap"] or 0 for f in res.frames)),
                    "project_sum": float(sum(f["timings"]["project"] or 0
                                             for f in res.frames))},
    }


def _f(x) -> str:
    return "  –  " if x is None else f"{x:5.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", type=int, default=512)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seeds", default="0", help="comma-separated movie seeds")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"load: {os.getloadavg()[0]:.2f} (2 cores)")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, seed in ((c, int(s)) for c in args.cases.split(",")
                           for s in args.seeds.split(",")):
            r = run_case(name, args.frames, args.workers, args.grid,
                         Path(tmp) / f"{name}-{seed}", seed)
            results.append(r)
            da, dw, ce = r["drift_all_px"], r["drift_well_mapped_px"], r["corr_err_um"]
            print(f"{name:28s} seed {seed} regimes={','.join(r['regimes'])}\n"
                  f"    drift px (grid {r['grid']}), well-mapped {r['well_mapped_spots']}/"
                  f"{r['spots']} spots: median {dw['median']:.2f}  p95 {dw['p95']:.2f}  "
                  f"max {dw['max']:.2f}\n"
                  f"    drift px, all spots: median {da['median']:.2f}  p95 {da['p95']:.2f}  "
                  f"max {da['max']:.2f}\n"
                  f"    correspondence error µm: median {ce['median']:.3f}  p95 "
                  f"{ce['p95']:.3f}  max {ce['max']:.3f} (last frame median "
                  f"{ce['median_last_frame']:.3f})\n"
                  f"    fidelity p95 worst {r['fidelity_p95_worst_um']:.3f} µm, flipped UV "
                  f"{r['flipped_uv']}; seconds: generate {r['seconds']['generate']:.1f}, run "
                  f"{r['seconds']['run']:.1f} (wrap {r['seconds']['wrap_sum']:.1f}, project "
                  f"{r['seconds']['project_sum']:.1f})", flush=True)
            print("    drift per frame, px: reported (median of patch shifts; max) / true "
                  "(median over all spots; well-mapped spots)")
            for row in r["drift_per_frame"]:
                print(f"      t={row['t']:<3d}" + "   ".join(
                    f"vs {kind[:4]}: {_f(row[kind]['reported_median_px'])} "
                    f"(max {_f(row[kind]['reported_max_px'])}) / "
                    f"{_f(row[kind]['true_median_px'])}; "
                    f"{_f(row[kind]['true_median_well_mapped_px'])}"
                    for kind in ("previous", "keyframe"))
                    + ("   FLAGGED" if row["flagged"] else ""), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
