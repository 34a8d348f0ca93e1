"""Benchmark: multilayer cartographic projection, grid 1024, 5 layers, one channel.

The full-resolution midgut mesh (../shared/data/midgut/mesh_01.obj, ~20k vertices; the
embedded 5k-vertex copy when ../shared is absent) with a cylindrical UV map, scaled so that it
fills a 500-voxel-long float32 volume of (z, y, x) = (300, 500, 300) voxels of 1 µm.
Prints the median wall time of ``project`` (and of its rasterization part) over repeats, the
peak memory measured by tracemalloc against the budget "volume + 4x the output arrays", and,
when the reference venv ($TISSUECARTO_REFVENV, /work/refvenv or /work/wt/ref-venv, with blender-tissue-cartography) exists, the time of the
reference's ``create_cartographic_projections`` on the same mesh and volume, and the ratio.

Run:  .venv/bin/python benchmarks/bench_projection.py [--repeats 5] [--no-reference]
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

REF_SCRIPT = r"""
import sys, time, numpy as np
from blender_tissue_cartography import mesh as tcmesh, interpolation as tcinterp
mesh = tcmesh.ObjMesh.read_obj(sys.argv[1])
image = np.load(sys.argv[2], mmap_mode="r")[None]
image = np.ascontiguousarray(image)
t = time.perf_counter()
data, pos, nrm = tcinterp.create_cartographic_projections(
    image, mesh, resolution=np.array([1.0, 1.0, 1.0]), normal_offsets=np.array(%s),
    uv_grid_steps=%d)
print("REFTIME", time.perf_counter() - t)
np.save(sys.argv[3], data[0, 2])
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


def timed_project(mesh, vol, repeats, workers=None):
    """Median wall time of rasterization + projection, of the rasterization alone, all wall
    times, and the median CPU time of the process (all threads)."""
    times, raster_times, cpu = [], [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        r = rasterize_uv(mesh, GRID, workers=workers)
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FlippedUVWarning)
            project(mesh, vol, offsets=OFFSETS, grid=GRID, raster=r, workers=workers)
        t2 = time.perf_counter()
        cpu.append(time.process_time() - c0)
        raster_times.append(t1 - t0)
        times.append(t2 - t0)
    return statistics.median(times), statistics.median(raster_times), times, statistics.median(cpu)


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


def run_reference(mesh, vol, ours):
    with tempfile.TemporaryDirectory() as tmp:
        obj = Path(tmp) / "mesh.obj"
        npy = Path(tmp) / "vol.npy"
        res = Path(tmp) / "ref.npy"
        # the reference needs vn normals in the OBJ: write our vertex normals per corner
        write_mesh(mesh.replace(normals=mesh.vertex_normals, normal_faces=mesh.faces), obj)
        np.save(npy, vol.data[0])
        script = REF_SCRIPT % (list(OFFSETS), GRID)
        proc = subprocess.run([str(REFVENV), "-c", script, str(obj), str(npy), str(res)],
                              check=False, capture_output=True, text=True, timeout=3000)
        line = [s for s in proc.stdout.splitlines() if s.startswith("REFTIME")]
        if proc.returncode != 0 or not line:
            print("reference failed:", proc.stderr.strip().splitlines()[-3:])
            return None
        ref_layer = np.load(res)
        both = np.isfinite(ref_layer) & np.isfinite(ours.data[0, 2])
        diff = np.abs(ref_layer[both] - ours.data[0, 2][both])
        print(f"reference layer 0 vs ours: {both.sum()} pixels valid in both, "
              f"median |diff| {np.median(diff):.2e}, p99 {np.quantile(diff, 0.99):.2e}")
        return float(line[0].split()[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args(argv)
    print(f"load average: {os.getloadavg()[0]:.2f} (machine has {os.cpu_count()} cores)")
    mesh, vol = build_inputs()
    print(f"mesh: {mesh.n_vertices} vertices, {mesh.n_faces} faces, UV {len(mesh.uv)}; volume "
          f"zyx {vol.shape} float32 ({vol.data.nbytes / 2**20:.0f} MiB)")
    with warnings.catch_warnings():  # warm-up (imports, caches)
        warnings.simplefilter("ignore", FlippedUVWarning)
        project(mesh, vol, offsets=OFFSETS, grid=256)
    for workers in (None, 1):
        med, med_r, times, cpu = timed_project(mesh, vol, args.repeats, workers)
        label = "default threads" if workers is None else "1 thread"
        print(f"project grid {GRID}, {len(OFFSETS)} layers, 1 channel ({label}): median "
              f"{med:.3f} s wall (rasterization {med_r:.3f} s), CPU {cpu:.3f} s, over "
              f"{args.repeats} runs [{', '.join(f'{t:.3f}' for t in times)}]; target <= 0.5 s")
        if workers is None:
            med_default = med
        print(f"  load average now {os.getloadavg()[0]:.2f}")
    med = med_default
    extra, out_bytes, proj = peak_memory(mesh, vol)
    budget = 4 * out_bytes
    print(f"peak memory above the volume: {extra / 2**20:.1f} MiB; outputs {out_bytes / 2**20:.1f} "
          f"MiB; budget 4x outputs = {budget / 2**20:.1f} MiB -> "
          f"{'OK' if extra <= budget else 'OVER'} (peak / outputs = {extra / out_bytes:.2f})")
    print(f"covered pixels: {int(proj.mask.sum())} of {GRID * GRID}")
    if not args.no_reference and REFVENV.is_file():
        ref = run_reference(mesh, vol, proj)
        if ref is not None:
            print(f"reference create_cartographic_projections: {ref:.2f} s (one run); "
                  f"ratio reference / ours = {ref / med:.1f}x")
    elif not args.no_reference:
        print(f"reference venv {REFVENV} not found; skipping the side-by-side run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
