"""Benchmark: OBJ read and write of a midgut mesh with a UV map, side by side with the reference.

The full-resolution midgut mesh (../shared/data/midgut/mesh_01.obj: 20212 vertices, 40420
faces; the embedded 5k-vertex copy when ../shared is absent) gets a cylindrical UV map with a
seam (``tissuecarto.uv.cylindrical_uv``) and is written with ``write_mesh`` (shortest digits
that read back bit-exactly). Prints the median wall-clock and CPU time of ``read_mesh`` and
``write_mesh`` over repeats, for the file with UVs and for the original file without UVs, the
targets (read <= 0.05 s, write <= 0.1 s), and, when the reference venv
($TISSUECARTO_REFVENV, /work/refvenv or /work/wt/ref-venv, with blender-tissue-cartography
0.0.5) exists, the reference's ``ObjMesh.read_obj`` on the same files, side by side: a
reference process stays up and each round reads the file once with ours, then once with the
reference, so both see the same machine load. The ratios are of the medians (wall and CPU)
and the median of the per-round ratios. The machine is shared: the load average is printed
before and after.

Run:  .venv/bin/python benchmarks/bench_obj_io.py [--repeats 15] [--no-reference]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tissuecarto import read_mesh, write_mesh
from tissuecarto.datasets import midgut_mesh
from tissuecarto.uv import cylindrical_uv

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "midgut" / "mesh_01.obj"
# the reference library's own venv (numpy<2, scipy<1.15, blender-tissue-cartography 0.0.5):
# $TISSUECARTO_REFVENV, else the first of these that exists
REFVENV = next((p for p in [Path(os.environ.get("TISSUECARTO_REFVENV", "/nonexistent")) / "bin"
                            / "python", Path("/work/refvenv/bin/python"),
                            Path("/work/wt/ref-venv/bin/python")] if p.is_file()),
               Path("/work/refvenv/bin/python"))

# reads the file named on each stdin line, answers "T wall cpu" (seconds)
REF_WORKER = r"""
import sys, time
from blender_tissue_cartography import mesh as tcmesh
print("READY", flush=True)
for line in sys.stdin:
    t, c = time.perf_counter(), time.process_time()
    tcmesh.ObjMesh.read_obj(line.strip())
    print("T", time.perf_counter() - t, time.process_time() - c, flush=True)
"""


def side_by_side(paths, rounds: int) -> dict | None:
    """Per path: (our wall, our CPU, reference wall, reference CPU) lists, one entry a round,
    ours and the reference's read alternating (after one warm-up read each)."""
    proc = subprocess.Popen([str(REFVENV), "-c", REF_WORKER], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    def ref_read(p) -> tuple[float, float]:
        proc.stdin.write(f"{p}\n")
        proc.stdin.flush()
        while True:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError("reference worker died")
            if line.startswith("T "):
                return float(line.split()[1]), float(line.split()[2])

    try:
        if not proc.stdout.readline().startswith("READY"):
            raise RuntimeError("reference worker did not start")
        out = {p: ([], [], [], []) for p in paths}
        for p in paths:
            read_mesh(p)
            ref_read(p)
        for _ in range(rounds):
            for p in paths:
                t, c = time.perf_counter(), time.process_time()
                read_mesh(p)
                w_ours, c_ours = time.perf_counter() - t, time.process_time() - c
                w_ref, c_ref = ref_read(p)
                for lst, x in zip(out[p], (w_ours, c_ours, w_ref, c_ref)):
                    lst.append(x)
        return out
    except (RuntimeError, OSError) as exc:
        print("reference failed:", exc)
        return None
    finally:
        proc.kill()
        proc.wait()


def timed(fn, repeats: int) -> tuple[float, float, float]:
    """Median wall-clock, median CPU and minimum wall-clock seconds of ``fn()`` over ``repeats``
    calls (after one warm-up). On a loaded machine the minimum is the closest to an idle run."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu), min(wall)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args()

    if SHARED.exists():
        plain_path = SHARED
        mesh = read_mesh(SHARED)
    else:
        print("../shared absent: using the embedded 5k-vertex midgut frame")
        mesh = midgut_mesh(1)
        plain_path = None
    mesh_uv = cylindrical_uv(mesh)
    print(f"load average: {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} CPUs")
    print(f"mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces; with UV: {len(mesh_uv.uv)} "
          f"UV vertices, {len(mesh_uv.seam_edges())} seam edges")
    with tempfile.TemporaryDirectory() as tmp:
        uv_path = Path(tmp) / "midgut_uv.obj"
        write_mesh(mesh_uv, uv_path)
        if plain_path is None:
            plain_path = Path(tmp) / "midgut.obj"
            write_mesh(mesh, plain_path)
        back = read_mesh(uv_path)
        exact = all(np.array_equal(getattr(back, f), getattr(mesh_uv, f))
                    for f in ("vertices", "faces", "uv", "uv_faces"))
        rows = []
        r_uv = timed(lambda: read_mesh(uv_path), args.repeats)
        rows.append(("read  OBJ with UVs", r_uv, 0.05))
        r_plain = timed(lambda: read_mesh(plain_path), args.repeats)
        rows.append(("read  OBJ without UVs", r_plain, None))
        out = Path(tmp) / "out.obj"
        w_uv = timed(lambda: write_mesh(mesh_uv, out), args.repeats)
        rows.append(("write OBJ with UVs", w_uv, 0.1))
        w_plain = timed(lambda: write_mesh(mesh, out), args.repeats)
        rows.append(("write OBJ without UVs", w_plain, None))
        print(f"file with UVs: {uv_path.stat().st_size / 1e6:.2f} MB; round trip bit-exact: "
              f"{exact}")
        print(f"{'tissuecarto':24s} {'median wall':>12s} {'median CPU':>11s} {'min wall':>10s}"
              "  target (median wall)")
        for name, (w, c, lo), target in rows:
            tgt = f"<= {target:.2f} s {'ok' if w <= target else 'MISSED'}" if target else ""
            print(f"{name:24s} {w * 1e3:9.1f} ms {c * 1e3:8.1f} ms {lo * 1e3:7.1f} ms  {tgt}")

        if args.no_reference or not REFVENV.exists():
            print("reference: skipped" + ("" if args.no_reference else f" ({REFVENV} absent)"))
            return 0
        res = side_by_side([uv_path, plain_path], max(5, args.repeats))
        if res is None:
            return 0
        med = statistics.median
        print(f"side by side, {len(res[uv_path][0])} alternating rounds (load average now "
              f"{os.getloadavg()[0]:.2f}):")
        print(f"  {'file':12s} {'ours wall':>10s} {'ours CPU':>9s} {'ref wall':>9s} "
              f"{'ref CPU':>9s}   ratio ref/ours: wall, CPU, median of per-round (wall)")
        for label, p in (("with UVs", uv_path), ("without UVs", plain_path)):
            wo, co, wr, cr = res[p]
            paired = med([r / o for r, o in zip(wr, wo)])
            print(f"  {label:12s} {med(wo) * 1e3:7.1f} ms {med(co) * 1e3:6.1f} ms "
                  f"{med(wr) * 1e3:6.1f} ms {med(cr) * 1e3:6.1f} ms   {med(wr) / med(wo):5.1f}x "
                  f"{med(cr) / med(co):5.1f}x {paired:5.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
