"""Benchmark: multilayer cartographic projection, grid 1024, 5 layers, one channel.

The full-resolution midgut mesh (../shared/data/midgut/mesh_01.obj, ~20k vertices; the
embedded 5k-vertex copy when ../shared is absent) with a cylindrical UV map, scaled so that it
fills a 500-voxel-long float32 volume of (z, y, x) = (300, 500, 300) voxels of 1 µm.
Prints the median wall and CPU time of rasterization + ``project`` (and of the rasterization
part) with the default threads and with one thread, the peak memory measured by tracemalloc
against the budget "volume + 4x the output arrays", and, when the reference venv
($TISSUECARTO_REFVENV, /work/refvenv or /work/wt/ref-venv, with blender-tissue-cartography)
exists, the reference's ``create_cartographic_projections`` on the same mesh and volume side
by side: a reference process stays up, and each round runs ours (default threads, then one
thread) and then the reference once, so both see the same machine load. Ratios are of the
medians (wall and CPU) and the median of the per-round ratios.

Run:  .venv/bin/python benchmarks/bench_projection.py [--repeats 5] [--ref-rounds 3]
      [--no-reference]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np

from tissuecarto import read_mesh, write_mesh
from tissuecarto.datasets import midgut_mesh
from tissuecarto.io.volumes import Volume
from tissuecarto.projection import FlippedUVWarning, project, rasterize_uv
from tissuecarto.uv import cylindrical_uv

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "midgut" / "mesh_01.obj"
# the reference library's own venv (numpy<2, scipy<1.15, blender-tissue-cartography 0.0.5):
# $TISSUECARTO_REFVENV, else the first of these that exists
REFVENV = next((p for p in [Path(os.environ.get("TISSUECARTO_REFVENV", "/nonexistent")) / "bin"
                            / "python", Path("/work/refvenv/bin/python"),
                            Path("/work/wt/ref-venv/bin/python")] if p.is_file()),
               Path("/work/refvenv/bin/python"))
SHAPE = (300, 500, 300)
OFFSETS = (-2.0, -1.0, 0.0, 1.0, 2.0)
GRID = 1024

# loads the mesh and volume once; runs the projection for each stdin line and answers
# "T wall cpu" (seconds); the first run also saves layer 2 (offset 0) for the comparison
REF_WORKER = r"""
import sys, time, numpy as np
from blender_tissue_cartography import mesh as tcmesh, interpolation as tcinterp
mesh = tcmesh.ObjMesh.read_obj(sys.argv[1])
image = np.ascontiguousarray(np.load(sys.argv[2], mmap_mode="r")[None])
print("READY", flush=True)
saved = False
for line in sys.stdin:
    t, c = time.perf_counter(), time.process_time()
    data, pos, nrm = tcinterp.create_cartographic_projections(
        image, mesh, resolution=np.array([1.0, 1.0, 1.0]), normal_offsets=np.array(%s),
        uv_grid_steps=%d)
    print("T", time.perf_counter() - t, time.process_time() - c, flush=True)
    if not saved:
        np.save(sys.argv[3], data[0, 2])
        saved = True
"""


def build_inputs():
    mesh = read_mesh(SHARED) if SHARED.is_file() else midgut_mesh(1)
    v = mesh.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    # scale the long axis (mesh axis 1 = volume y) to ~480 voxels, centre in the volume
    scale = 480.0 / (hi[1] - lo[1])
    centre = (lo + hi) / 2
    verts = (v - centre) * scale + (np.asarray(SHAPE) - 1) / 2.0
    if np.any(verts.min(axis=0) < 5) or np.any(verts.max(axis=0) > np.asarray(SHAPE) - 6):
        scale_fit = min(((np.asarray(SHAPE) - 12) / (hi - lo) / scale).min(), 1.0)
        verts = (verts - (np.asarray(SHAPE) - 1) / 2.0) * scale_fit + (np.asarray(SHAPE) - 1) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        uv_mesh = cylindrical_uv(mesh.replace(vertices=verts))
    rng = np.random.default_rng(0)
    data = rng.random(SHAPE, dtype=np.float32)
    return uv_mesh, Volume(data, voxel_size=(1.0, 1.0, 1.0), name="random")


def timed_project(mesh, vol, workers=None) -> tuple[float, float, float]:
    """Wall time of rasterization + projection, of the rasterization alone, and the CPU time
    of the process (all threads), one run."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    r = rasterize_uv(mesh, GRID, workers=workers)
    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlippedUVWarning)
        project(mesh, vol, offsets=OFFSETS, grid=GRID, raster=r, workers=workers)
    t2 = time.perf_counter()
    return t2 - t0, t1 - t0, time.process_time() - c0


def peak_memory(mesh, vol):
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlippedUVWarning)
        proj = project(mesh, vol, offsets=OFFSETS, grid=GRID)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    out_bytes = sum(a.nbytes for a in (proj.data, proj.positions, proj.normals, proj.mask))
    return peak - base, out_bytes, proj


class Reference:
    """The reference implementation in its own venv, kept running between rounds."""

    def __init__(self, mesh, vol, tmp: Path):
        obj = tmp / "mesh.obj"
        npy = tmp / "vol.npy"
        self.res = tmp / "ref.npy"
        # the reference needs vn normals in the OBJ: write our vertex normals per corner
        write_mesh(mesh.replace(normals=mesh.vertex_normals, normal_faces=mesh.faces), obj)
        np.save(npy, vol.data[0])
        script = REF_WORKER % (list(OFFSETS), GRID)
        self.proc = subprocess.Popen([str(REFVENV), "-c", script, str(obj), str(npy),
                                      str(self.res)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        if not self._line().startswith("READY"):
            raise RuntimeError("reference worker did not start")

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("reference worker died")
        return line

    def run(self) -> tuple[float, float]:
        """Wall and CPU seconds of one ``create_cartographic_projections``."""
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        while True:
            line = self._line()
            if line.startswith("T "):
                return float(line.split()[1]), float(line.split()[2])

    def compare(self, ours) -> None:
        ref_layer = np.load(self.res)
        both = np.isfinite(ref_layer) & np.isfinite(ours.data[0, 2])
        diff = np.abs(ref_layer[both] - ours.data[0, 2][both])
        print(f"reference layer 0 vs ours: {both.sum()} pixels valid in both, "
              f"median |diff| {np.median(diff):.2e}, p99 {np.quantile(diff, 0.99):.2e}")

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="rounds of our runs")
    ap.add_argument("--ref-rounds", type=int, default=3,
                    help="of those rounds, how many also run the reference")
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args(argv)
    print(f"load average: {os.getloadavg()[0]:.2f} (machine has {os.cpu_count()} cores)")
    mesh, vol = build_inputs()
    print(f"mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces, UV {len(mesh.uv)}; volume "
          f"zyx {vol.shape} float32 ({vol.data.nbytes / 2**20:.0f} MiB)")
    with warnings.catch_warnings():  # warm-up (imports, caches)
        warnings.simplefilter("ignore", FlippedUVWarning)
        project(mesh, vol, offsets=OFFSETS, grid=256)
    use_ref = not args.no_reference and REFVENV.is_file() and args.ref_rounds > 0
    if not args.no_reference and not REFVENV.is_file():
        print(f"reference venv {REFVENV} not found; skipping the side-by-side run")
    runs = {None: [], 1: []}  # workers -> [(wall, raster wall, cpu)]
    ref_runs = []  # (wall, cpu, our default-thread wall and cpu of the same round)
    with tempfile.TemporaryDirectory() as tmp:
        ref = None
        if use_ref:
            try:
                ref = Reference(mesh, vol, Path(tmp))
            except (RuntimeError, OSError) as exc:
                print("reference failed:", exc)
        try:
            for k in range(args.repeats):
                for workers in (None, 1):
                    runs[workers].append(timed_project(mesh, vol, workers))
                if ref is not None and k < args.ref_rounds:
                    ref_runs.append(ref.run() + runs[None][-1][::2])
        except RuntimeError as exc:
            print("reference failed:", exc)
            ref_runs = ref_runs[:0]
        med = statistics.median
        for workers, rs in runs.items():
            label = "default threads" if workers is None else "1 thread"
            print(f"project grid {GRID}, {len(OFFSETS)} layers, 1 channel ({label}): median "
                  f"{med(r[0] for r in rs):.3f} s wall (rasterization "
                  f"{med(r[1] for r in rs):.3f} s), CPU {med(r[2] for r in rs):.3f} s, over "
                  f"{len(rs)} runs [{', '.join(f'{r[0]:.3f}' for r in rs)}]; target <= 0.5 s")
        print(f"  load average now {os.getloadavg()[0]:.2f}")
        extra, out_bytes, proj = peak_memory(mesh, vol)
        budget = 4 * out_bytes
        print(f"peak memory above the volume: {extra / 2**20:.1f} MiB; outputs "
              f"{out_bytes / 2**20:.1f} MiB; budget 4x outputs = {budget / 2**20:.1f} MiB -> "
              f"{'OK' if extra <= budget else 'OVER'} (peak / outputs = {extra / out_bytes:.2f})")
        print(f"covered pixels: {int(proj.mask.sum())} of {GRID * GRID}")
        if ref is not None:
            if ref_runs:
                ref.compare(proj)
                rw, rc = med(r[0] for r in ref_runs), med(r[1] for r in ref_runs)
                ow = med(r[0] for r in runs[None])
                oc = med(r[2] for r in runs[None])
                paired = med(r[0] / r[2] for r in ref_runs)
                print(f"reference create_cartographic_projections, {len(ref_runs)} runs side by "
                      f"side: median {rw:.2f} s wall, {rc:.2f} s CPU "
                      f"[{', '.join(f'{r[0]:.2f}' for r in ref_runs)}]")
                print(f"ratio reference / ours (default threads): wall {rw / ow:.1f}x, CPU "
                      f"{rc / oc:.1f}x, median per round (wall) {paired:.1f}x; load average "
                      f"now {os.getloadavg()[0]:.2f}")
                # a movie's frames share the keyframe's UV map: projection caches its raster
                # (keyed by the UV map), so every frame after a worker's first skips it
                of = med(r[0] - r[1] for r in runs[None])
                print(f"per movie frame (the UV raster cached, as for every frame after a "
                      f"worker's first): ours {of:.3f} s wall, ratio reference / ours "
                      f"{rw / of:.1f}x (the reference redoes its UV interpolation every call)")
            ref.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
