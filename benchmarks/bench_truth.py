"""Truth suite at full size: movies of the real embryo stack with known motions, every regime.

Movies (``tissuecarto.synthetic.truth``, 8 frames of ``../shared/data/real/embryo_tiny.tif``,
4.2 µm voxels; targets segmented and remeshed per frame; keyframe UV cylindrical):

* ``roll``: a roll about the long axis, 5° a frame (rigid);
* ``turn``: a turn in the image plane, 5° a frame (rigid);
* ``jump``: ``roll`` plus 30° more of roll arriving in one frame (frame 4 of 8; rigid);
* ``bend``: a bend to 60° and a 35 % waist at frame 7, 1°/frame roll, small drift;
* ``growth``: anisotropic growth (+3 %/frame along the long axis, +1 % across);
* ``holes``: ``roll`` with two holes cut in the targets of frames 2 and 5;
* ``jump_round``: ``jump`` on a synthetic spotted ellipsoid round in cross-section (1 µm
  voxels), whose surface cannot show the roll (the embryo's can: its registration already
  catches the 30° jump);
* ``organoid``: the organoid stack (``organoid_small.tif``, beta-catenin, every other plane:
  6.7 µm planes against 3.4 µm pixels) rolled 5° a frame, 5 frames; errors in its coarsest
  voxel (6.7 µm).

Each movie is written as a movie folder with README's TOML and run with ``run_movie`` for
each regime (fixed, rigid, shrinkwrap, moebius, auto). Printed per frame: the true material
error (the distance of each wrapped vertex from the forward image of its keyframe vertex),
median and p95 in voxels; the report's drift against the keyframe (median, p95, max, px) beside
the true UV drift of the well-mapped vertices (median, p95, p99), with the share of the map the
drift measured, the share its coarse patches matched and its verdict (UNRELIABLE where too
little of the map matched: not a drift figure). The reported robust max (p99 of the field over
the measured map) is compared with the true p99 of the well-mapped vertices (issue 21:
within max(0.5 px, 15 %)). With ``--reference`` (and a venv
holding blender-tissue-cartography at ``--refvenv``) the reference library's tutorial chain
(benchmarks/_ref_shrinkwrap.py) runs on the same meshes.

Usage: ``python benchmarks/bench_truth.py [--frames 8] [--movies roll,bend] [--regimes ...]
[--reference] [--json out.json]``. Targets (issue 21): rigid movies, every regime but fixed:
median <= 0.5 voxel and p95 <= 1.5 voxels at every frame; bend, auto and moebius: median <= 1
and p95 <= 3 voxels; no crash with holes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from tissuecarto.config import load_config
from tissuecarto.io import read_mesh
from tissuecarto.movie import run_movie
from tissuecarto.synthetic.truth import load_organoid, truth_movie

MOVIES = {"roll": ("roll", ()), "jump": ("jump", ()), "turn": ("turn", ()), "bend": ("bend", ()),
          "growth": ("growth", ()), "holes": ("roll", (2, 5)), "organoid": ("roll", ()),
          "jump_round": ("jump", ())}
#: The organoid (anisotropic voxels) keeps to 5 frames: its thin disk, rolled further, no
#: longer segments as one closed surface of genus 0 (a tunnel opens through it)
ORGANOID_FRAMES = 5
def round_body():
    """A spotted ellipsoid round in cross-section (90 x 50 x 50 µm, long axis y, 1 µm voxels),
    filled so that it segments as a solid: a roll about its long axis leaves its surface as it
    was (synthetic, not real data)."""
    from scipy import ndimage

    from tissuecarto.synthetic import Rigid, synthetic_movie

    sm = synthetic_movie(shape="ellipsoid", deformation=[Rigid(angle=0.0)], n_frames=1,
                         n_vertices=2000, channels=("spots",), n_spots=300,
                         voxel_size=(1.0, 1.0, 1.0), seed=3)
    v0 = sm.volumes[0][0]
    c = sm.meshes[0].vertices.mean(axis=0)
    z, y, x = np.indices(v0.shape).astype(float)
    inside = ((z - c[0]) / 44.0) ** 2 + ((y - c[1]) / 24.0) ** 2 + ((x - c[2]) / 24.0) ** 2 < 1
    v0 = v0 + 0.4 * ndimage.gaussian_filter(inside.astype(np.float32), 1.0)
    return np.ascontiguousarray(v0.transpose(1, 0, 2))


REGIMES = ("fixed", "rigid", "shrinkwrap", "moebius", "auto")
GRID = 256


def evaluate(mv, wrapped, frames, voxel):
    err = mv.material_error(wrapped) / voxel
    ok = mv.well_mapped()
    rows = []
    for i, fr in enumerate(frames):
        d = (fr.get("drift") or {}).get("keyframe") or {} if fr is not None else {}
        td = mv.true_uv_drift(wrapped[i], i, GRID)[ok] if i else np.zeros(1)
        rows.append({"t": i, "regime": fr.get("regime") if fr else None,
                     "median_vox": float(np.median(err[i])),
                     "p95_vox": float(np.percentile(err[i], 95)),
                     "drift_reported_median_px": d.get("median_px"),
                     "drift_reported_p95_px": d.get("p95_px"),
                     "drift_reported_max_px": d.get("max_px"),
                     "drift_measured_share": d.get("measured_share"),
                     "drift_matched_share": d.get("matched_share"),
                     "drift_reliable": d.get("reliable"),
                     "drift_true_median_px": float(np.median(td)),
                     "drift_true_p95_px": float(np.percentile(td, 95)),
                     "drift_true_p99_px": float(np.percentile(td, 99))})
    return rows


def run_reference(mv, folder: Path, refvenv: str):
    py = Path(refvenv) / "bin" / "python"
    if not py.is_file():
        raise FileNotFoundError(f"{py}: no reference venv")
    out = folder / "ref"
    meshes = [str(folder / "meshes" / f"mesh_{t:04d}.obj") for t in range(mv.n_frames)]
    subprocess.run([str(py), str(Path(__file__).parent / "_ref_shrinkwrap.py"),
                    str(folder / "keyframe_0000.obj"), str(out), *meshes[1:]], check=True,
                   capture_output=True, timeout=1800)
    return [mv.keyframe] + [read_mesh(out / f"wrapped_{i:02d}.obj")
                            for i in range(mv.n_frames - 1)]


def _fmt(x, w=5):
    return " " * (w - 1) + "–" if x is None else f"{x:{w}.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--movies", default=",".join(MOVIES))
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--reference", action="store_true")
    ap.add_argument("--refvenv", default=os.environ.get("TISSUECARTO_REFVENV", "/work/refvenv"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"load: {os.getloadavg()[0]:.2f} (2 cores); grid {GRID}", flush=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.movies.split(","):
            kind, holes = MOVIES[name]
            t0 = time.perf_counter()
            if name == "organoid":  # every other plane: 6.7 µm planes, 3.4 µm pixels
                vol, vs = load_organoid(z_step=2)
                mv = truth_movie(kind, n_frames=min(args.frames, ORGANOID_FRAMES), rate=5.0,
                                 volume=vol, voxel_size=vs, long_axis=1)
            elif name == "jump_round":  # a body whose surface cannot show the roll at all
                mv = truth_movie(kind, n_frames=args.frames, rate=5.0, volume=round_body(),
                                 voxel_size=(1.0, 1.0, 1.0), long_axis=1)
            else:
                mv = truth_movie(kind, n_frames=args.frames, rate=5.0, holes=holes)
            voxel = float(mv.voxel_size.max())
            print(f"\n== {name}: {kind}, {mv.n_frames} frames, holes in {list(holes)}, "
                  f"built in {time.perf_counter() - t0:.1f} s; vertices "
                  f"{[m.n_vertices for m in mv.meshes]}", flush=True)
            regimes = [r for r in args.regimes.split(",") if r] + (["reference"] if args.reference else [])
            for regime in regimes:
                folder = Path(tmp) / f"{name}-{regime}"
                toml = mv.write(folder, regime="shrinkwrap" if regime == "reference"
                                else regime, grid=GRID)
                t0 = time.perf_counter()
                try:
                    if regime == "reference":
                        wrapped = run_reference(mv, folder, args.refvenv)
                        frames = [None] * mv.n_frames
                    else:
                        cfg = load_config(toml)
                        res = run_movie(cfg, workers=args.workers, progress=False, report=True)
                        wrapped = [read_mesh(cfg.output / "meshes" / f"frame_{t:04d}.obj")
                                   for t in cfg.times]
                        frames = res.frames
                except Exception as exc:  # noqa: BLE001 - a crash is a result here
                    line = traceback.format_exception_only(type(exc), exc)[-1].strip()
                    print(f"  {regime:10s} CRASH after {time.perf_counter() - t0:.1f} s: "
                          f"{line[:200]}", flush=True)
                    results.append({"movie": name, "regime": regime, "crash": line})
                    continue
                secs = time.perf_counter() - t0
                rows = evaluate(mv, wrapped, frames, voxel)
                results.append({"movie": name, "regime": regime, "seconds": secs, "rows": rows})
                worst_med = max(r["median_vox"] for r in rows)
                worst_p95 = max(r["p95_vox"] for r in rows)
                print(f"  {regime:10s} {secs:6.1f} s  worst median {worst_med:5.2f} vox, "
                      f"worst p95 {worst_p95:5.2f} vox; regimes "
                      f"{','.join(str(r['regime']) for r in rows[1:])}", flush=True)
                print("     t  median  p95 (vox) | drift vs key px: reported med (p95, robust "
                      "max) share / true med (p95, p99) | matched share, verdict", flush=True)
                for r in rows[1:]:
                    print(f"    {r['t']:2d}  {r['median_vox']:5.2f} {r['p95_vox']:5.2f}       | "
                          f"{_fmt(r['drift_reported_median_px'])} "
                          f"({_fmt(r['drift_reported_p95_px'])}, "
                          f"{_fmt(r['drift_reported_max_px'])}) "
                          f"{_fmt(r['drift_measured_share'], 4)} / "
                          f"{_fmt(r['drift_true_median_px'])} "
                          f"({_fmt(r['drift_true_p95_px'])}, "
                          f"{_fmt(r['drift_true_p99_px'])}) | "
                          f"{_fmt(r['drift_matched_share'], 4)} "
                          f"{'UNRELIABLE' if r['drift_reliable'] is False else ''}",
                          flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
