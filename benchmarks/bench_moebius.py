"""Moebius wrapping of the full-resolution midgut, frame 1 -> 20 and 20 -> 1, side by side
with the reference library (blender-tissue-cartography, in its own venv, via subprocess).

Usage: .venv/bin/python benchmarks/bench_moebius.py [--repeats 3] [--refvenv /work/refvenv]

Prints median timings (s), the overlap of the aligned signals, fidelity both ways (µm) for the
conformal wrap alone, with the density-equalizing flow, and with the fitting step, flipped faces,
and the ratio of the reference's time to ours.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from tissuecarto import read_mesh
from tissuecarto.metrics import fidelity
from tissuecarto.moebius import wrap_via_sphere
from tissuecarto.wrapping import flipped_faces

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "midgut"

REF_SCRIPT = r"""
import sys, time, json, warnings
import numpy as np
warnings.simplefilter("ignore")
from blender_tissue_cartography import mesh as tcmesh, harmonic as tcharm
src, tgt, out = sys.argv[1], sys.argv[2], sys.argv[3]
ms, mt = tcmesh.ObjMesh.read_obj(src), tcmesh.ObjMesh.read_obj(tgt)
t0, c0 = time.perf_counter(), time.process_time()
coords, overlap = tcharm.wrap_coords_via_sphere(ms, mt)
dt, dc = time.perf_counter() - t0, time.process_time() - c0
np.save(out, np.asarray(coords, dtype=np.float64))
print(json.dumps({"seconds": dt, "cpu": dc, "overlap": float(overlap)}))
"""


def _row(name, sec, cpu, overlap, fid, flips):
    t2w, w2t = fid.target_to_wrapped, fid.wrapped_to_target
    print(f"  {name:<28} {sec:6.2f} s (cpu {cpu:6.2f} s)  overlap {overlap:5.3f}  t->w max {t2w.max:6.2f} "
          f"p95 {t2w.p95:5.3f} mean {t2w.mean:5.3f}  w->t max {w2t.max:6.2g}  flipped {flips}")


def run_reference(refvenv: Path, src: Path, tgt: Path, source_mesh, target_mesh,
                  coords: bool = False):
    """The reference's wrap of ``src`` onto ``tgt`` (OBJ files): (seconds, cpu, overlap,
    fidelity, flipped faces), or with ``coords`` the wrapped vertices; None if unavailable."""
    py = refvenv / "bin" / "python"
    if not py.exists():
        print(f"  reference: {py} not found, skipped")
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "coords.npy")
        res = subprocess.run([str(py), "-c", REF_SCRIPT, str(src), str(tgt), out],
                             check=False, capture_output=True, text=True, timeout=1800)
        if res.returncode != 0:
            print("  reference failed:", res.stderr.strip().splitlines()[-1:])
            return None
        info = json.loads(res.stdout.strip().splitlines()[-1])
        wrapped_vertices = np.load(out)
    if coords:
        return wrapped_vertices
    wrapped = source_mesh.with_vertices(wrapped_vertices)
    fid = fidelity(wrapped, target_mesh)
    flips = int(np.count_nonzero(flipped_faces(wrapped, target_mesh)))
    return info["seconds"], info["cpu"], info["overlap"], fid, flips


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--refvenv", type=Path, default=Path("/work/refvenv"))
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args()
    if not DATA.exists():
        print(f"midgut data not found at {DATA}")
        return 1
    print(f"load: {os.getloadavg()}")
    pairs = [(1, 20), (20, 1)]
    for a, b in pairs:
        src, tgt = DATA / f"mesh_{a:02d}.obj", DATA / f"mesh_{b:02d}.obj"
        s, t = read_mesh(src), read_mesh(tgt)
        print(f"midgut {a} -> {b}: {s.n_vertices} -> {t.n_vertices} vertices")
        configs = [("conformal only", {"equalize": False, "fit": False}),
                   ("+ equalize", {"equalize": True, "fit": False}),
                   ("+ equalize + fit", {"equalize": True, "fit": True})]
        medians = {}
        for name, kw in configs:
            times, cpus, last = [], [], None
            for _ in range(args.repeats):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0, c0 = time.perf_counter(), time.process_time()
                    w, rep = wrap_via_sphere(s, t, measure=False, **kw)
                    times.append(time.perf_counter() - t0)
                    cpus.append(time.process_time() - c0)
                last = (w, rep)
            w, rep = last
            fid = fidelity(w, t)
            flips = int(np.count_nonzero(flipped_faces(w, t)))
            medians[name] = float(np.median(times)), float(np.median(cpus))
            _row(f"tissuecarto {name}", *medians[name], rep["overlap"], fid, flips)
        ours_unfitted = medians["+ equalize"]
        ours_fitted = medians["+ equalize + fit"]
        if not args.no_reference:
            ref = run_reference(args.refvenv, src, tgt, s, t)
            if ref is not None:
                _row("reference (unfitted)", *ref)
                print(f"  reference / ours, wall (cpu): unfitted {ref[0] / ours_unfitted[0]:.1f}x "
                      f"({ref[1] / ours_unfitted[1]:.1f}x), fitted {ref[0] / ours_fitted[0]:.1f}x "
                      f"({ref[1] / ours_fitted[1]:.1f}x)")
    print(f"load: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
