"""Benchmark of tissuecarto.segmentation: speed on a large volume, accuracy on synthetic
movies, and iterations of seeded versus fresh active contours.

Run:  .venv/bin/python benchmarks/bench_segmentation.py [--repeat 3] [--frames 6] [--quick]

Prints medians. Parts:

1. A 200 x 400 x 250 voxel volume (voxel 1 x 0.5 x 0.5 µm) of a filled ellipsoid blurred by a
   1 µm PSF with noise (sd 0.15 of the contrast): time of segment_frame (fresh threshold init,
   fresh ellipsoid init, seeded by the previous frame) and of mesh_from_segmentation, the
   p95 distance to the true surface, and, for scale, the time of one morphological Chan-Vese
   iteration of scikit-image on the full-resolution volume.
2. Synthetic movies (tissuecarto.synthetic): a thin fluorescent sheet (the package's rendered
   volumes) and filled objects rendered from the same ground-truth surfaces; per frame the
   iterations of a fresh start (threshold, ellipsoid) and of a start from the previous frame,
   and the mesh-to-truth distances (95th percentile, in voxels along each axis and in µm).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi
from scipy.special import erfc

from tissuecarto.geometry import SurfaceLocator
from tissuecarto.segmentation import (
    _block_mean,
    mesh_from_segmentation,
    normalize_movie,
    segment_frame,
    working_factors,
)
from tissuecarto.synthetic import ellipsoid, synthetic_movie


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _voxel_error(mesh, truth, vs):
    d, _, cp, _ = SurfaceLocator(truth.vertices, truth.faces).query(mesh.vertices)
    return np.linalg.norm((mesh.vertices - cp) / np.asarray(vs), axis=1), np.asarray(d)


def _big_frame(shape, vs, centre, semi, noise, seed):
    """Filled ellipsoid, blurred step of 1 µm sigma along the (approximate) normal."""
    axes = [(np.arange(n) * v - c) / s for n, v, c, s in zip(shape, vs, centre, semi)]
    r = np.sqrt(axes[0][:, None, None] ** 2 + axes[1][None, :, None] ** 2
                + axes[2][None, None, :] ** 2)
    img = (0.5 * erfc((r - 1.0) * semi.min() / np.sqrt(2.0))).astype(np.float32)
    img += noise * np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
    return img


def _render_solid(mesh, shape, vs, psf=1.0, noise=0.1, seed=0):
    import igl

    grids = np.meshgrid(*[np.arange(n) * v for n, v in zip(shape, vs)], indexing="ij")
    pts = np.stack([g.ravel() for g in grids], axis=1)
    w = igl.fast_winding_number(mesh.vertices, mesh.faces, pts).reshape(shape)
    img = ndi.gaussian_filter((w > 0.5).astype(np.float64), psf / np.asarray(vs))
    img += noise * np.random.default_rng(seed).standard_normal(shape)
    return img.astype(np.float32)


def bench_large(repeat: int, quick: bool, reference: str | None) -> None:
    shape = (200, 400, 250)
    vs = np.array([1.0, 0.5, 0.5])
    semi = np.array([80.0, 85.0, 50.0])
    centre = np.asarray(shape) * vs / 2
    f0 = _big_frame(shape, vs, centre, semi, 0.15, 0)
    shift = np.array([3.0, 4.0, -2.0])  # µm, the motion to the next frame
    f1 = _big_frame(shape, vs, centre + shift, semi * 1.03, 0.15, 1)
    truth = ellipsoid(semi, subdivisions=6)
    truth1 = truth.with_vertices(truth.vertices * 1.03 + centre + shift)
    print(f"\n== large volume {shape} voxels, voxel {tuple(vs)} µm  (load {_load()})")
    prev = segment_frame(f0, vs, init="threshold")
    rows = {}
    for label, kw in [("fresh threshold", {"init": "threshold"}),
                      ("fresh ellipsoid", {"init": "ellipsoid"}),
                      ("seeded by previous", {"init": prev})]:
        ts, tm, cpu = [], [], []
        for _ in range(repeat):
            c0 = time.process_time()
            t0 = time.perf_counter()
            seg = segment_frame(f1, vs, **kw)
            t1 = time.perf_counter()
            mesh = mesh_from_segmentation(seg)
            t2 = time.perf_counter()
            ts.append(t1 - t0)
            tm.append(t2 - t1)
            cpu.append(time.process_time() - c0)
        ev, eu = _voxel_error(mesh, truth1, vs)
        rows[label] = (seg.iterations, statistics.median(ts), statistics.median(tm),
                       statistics.median(cpu), np.percentile(ev, 95), np.percentile(eu, 95),
                       mesh.n_vertices, seg.factors)
    print(f"{'init':22s} {'iters':>5s} {'segment s':>9s} {'mesh s':>7s} {'total s':>7s} "
          f"{'cpu s':>6s} {'p95 vox':>7s} {'p95 µm':>7s} {'verts':>6s}  working factors")
    for k, (it, ts, tm, cpu_s, ev, eu, nv, fac) in rows.items():
        print(f"{k:22s} {it:5d} {ts:9.2f} {tm:7.2f} {ts + tm:7.2f} {cpu_s:6.2f} {ev:7.3f} "
              f"{eu:7.3f} {nv:6d}  {fac}")
    print("(wall-clock medians; cpu s = process CPU time, less sensitive to other users' load)")
    if reference:
        bench_reference(reference, f1, vs, truth1, rows["fresh ellipsoid"][0], 2.0)
    if not quick:
        from skimage.segmentation import morphological_chan_vese

        init = prev.mask.astype(np.int8)
        t0 = time.perf_counter()
        morphological_chan_vese(f1, 1, init_level_set=init)
        dt = time.perf_counter() - t0
        it = rows["seeded by previous"][0]
        print(f"for scale: one scikit-image Chan-Vese iteration at full resolution takes "
              f"{dt:.2f} s ({it} iterations: ~{it * dt:.0f} s before meshing)")
    print(f"(load after: {_load()})")


# The reference's own segmentation path (its tutorials): Chan-Vese from an ellipsoid for a
# fixed number of iterations on a subsampled volume, igl marching cubes with Gaussian smoothing,
# scaled by the voxel size. Its pymeshlab remeshing step is left out (the reference venv has no
# pymeshlab; the step reprojects onto the marching-cubes surface, so accuracy is unchanged).
_REF_SCRIPT = r"""
import json, sys, time
import numpy as np
from blender_tissue_cartography import morphsnakes as ms, remesh as tcremesh
work = np.load(sys.argv[1]); a = json.loads(sys.argv[2])
wvs = np.array(a["wvs"]); off = np.array(a["offset"])
out = {}
for n_iter in a["iterations"]:
    c0 = time.process_time()
    t0 = time.perf_counter()
    ls = ms.ellipsoid_level_set(work.shape, semi_axis=[0.3 * s for s in work.shape])
    seg = ms.morphological_chan_vese(work, n_iter, init_level_set=ls, smoothing=1)
    t1 = time.perf_counter()
    # as float: the reference blurs in the array's dtype, an int8 mask would be truncated
    v, f = tcremesh.marching_cubes(seg.astype(np.float32), isovalue=0.5, sigma_smoothing=1)
    vv = np.asarray(v * wvs + off, dtype=float)
    t2 = time.perf_counter()
    np.save(a["out"] + f"_{n_iter}.npy", vv)
    out[n_iter] = [t1 - t0, t2 - t1, len(vv), time.process_time() - c0]
print(json.dumps(out))
"""


def bench_reference(python: str, img, vs, truth, our_iterations: int, edge: float) -> None:
    """Side by side with blender-tissue-cartography's segmentation path (run in its venv)."""
    f = working_factors(img.shape, vs, 1_000_000)
    work = _block_mean(img, f)
    wvs = np.asarray(vs) * np.asarray(f)
    offset = (np.asarray(f) - 1) / 2.0 * np.asarray(vs)  # block centres, as for ours
    iters = sorted({our_iterations, 50})
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "work.npy", work)
        args = {"wvs": wvs.tolist(), "offset": offset.tolist(), "iterations": iters,
                "edge": edge, "out": str(Path(tmp) / "verts")}
        res = subprocess.run([python, "-W", "ignore", "-c", _REF_SCRIPT,
                              str(Path(tmp) / "work.npy"), json.dumps(args)],
                             capture_output=True, text=True, check=False)
        if res.returncode != 0:
            print(f"reference run failed: {res.stderr.strip().splitlines()[-1:]}")
            return
        times = json.loads(res.stdout.strip().splitlines()[-1])
        print(f"reference (blender-tissue-cartography 0.0.5) on the same working grid {f}, "
              f"ellipsoid init, fixed iterations:")
        for n in iters:
            seg_t, mesh_t, nv, cpu_t = times[str(n)]
            v = np.load(Path(tmp) / f"verts_{n}.npy")
            d, _, cp, _ = SurfaceLocator(truth.vertices, truth.faces).query(v)
            ev = np.linalg.norm((v - cp) / np.asarray(vs), axis=1)
            print(f"  {n:3d} iterations: segment {seg_t:6.2f} s, marching cubes {mesh_t:6.2f} s, "
                  f"total {seg_t + mesh_t:6.2f} s (cpu {cpu_t:5.2f} s), "
                  f"p95 {np.percentile(ev, 95):.3f} vox ({np.percentile(d, 95):.3f} µm), "
                  f"{nv} vertices")


def bench_movies(n_frames: int) -> None:
    mv = synthetic_movie(n_frames=n_frames, deformation="moderate", channels=("stripes",),
                         stripe_period=1e9, n_vertices=3000, seed=3)
    vs = mv.voxel_size
    print(f"\n== synthetic movie: {n_frames} frames, 'moderate' deformation, volume "
          f"{mv.volume_shape}, voxel {tuple(vs)} µm")
    solids = normalize_movie([_render_solid(mv.reference_mesh(t), mv.volume_shape, vs, seed=t)
                              for t in range(n_frames)], voxel_size=vs)
    sheets = normalize_movie(list(mv.volumes), voxel_size=vs)
    for label, vols, target, fresh_inits in [
            ("filled object", solids, "solid", ("threshold", "ellipsoid")),
            ("thin sheet", sheets, "sheet", ("threshold",))]:
        print(f"\n-- {label} (target={target})")
        head = "frame " + " ".join(f"{'fresh ' + i:>16s}" for i in fresh_inits)
        print(head + f" {'seeded':>8s} {'p95 vox':>8s} {'p95 µm':>7s} {'max vox':>7s} "
              f"{'truth->mesh p95 vox':>20s}")
        prev = None
        tot = {i: [] for i in fresh_inits + ("seeded",)}
        p95s = []
        for t, vol in enumerate(vols):
            its = []
            for i in fresh_inits:
                s = segment_frame(vol, init=i, target=target)
                its.append(s.iterations)
                tot[i].append(s.iterations)
            seed = prev if prev is not None else fresh_inits[-1]
            seg = segment_frame(vol, init=seed, target=target)
            tot["seeded"].append(seg.iterations)
            mesh = mesh_from_segmentation(seg)
            ev, eu = _voxel_error(mesh, mv.reference_mesh(t), vs)
            back, _ = _voxel_error(mv.reference_mesh(t), mesh, vs)
            p95s.append(np.percentile(ev, 95))
            print(f"{t:5d} " + " ".join(f"{x:16d}" for x in its)
                  + f" {seg.iterations:8d} {np.percentile(ev, 95):8.3f} "
                  f"{np.percentile(eu, 95):7.3f} {ev.max():7.3f} {np.percentile(back, 95):20.3f}")
            prev = seg
        print("median iterations over frames 1..: " + ", ".join(
            f"{k} {statistics.median(v[1:]):g}" for k, v in tot.items()))
        print(f"worst frame p95: {max(p95s):.3f} voxels")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--quick", action="store_true", help="one repeat, no full-res baseline")
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--reference", default="/work/refvenv/bin/python", metavar="PYTHON",
                    help="python of a venv with blender-tissue-cartography for the side by "
                         "side ('' to skip)")
    a = ap.parse_args(argv)
    if a.quick:
        a.repeat = 1
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, load {_load()}")
    if not a.skip_large:
        ref = a.reference if a.reference and Path(a.reference).exists() else None
        bench_large(a.repeat, a.quick, ref)
    bench_movies(a.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
