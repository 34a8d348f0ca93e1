"""Benchmark: rigid/similarity registration of midgut meshes, side by side with the reference.

Three figures, all on the full-resolution midgut frames of ``../shared/data/midgut`` (about 20k
vertices each; the embedded decimated movie is used when that folder is absent):

1. Recovery of a known transform: frame 1 against a copy of itself rotated by a random rotation
   (seeds 0..49), scaled by 1.1 and shifted by (100, 0, 0) µm (with ``scale``; without it the
   copy is only rotated and shifted). Figure: mean vertex distance after registration (µm).
2. Consecutive frames 1->2 ... 19->20: mean and 95th-percentile distance (µm) of the
   registered source vertices to the target *surface*, the same measure for both libraries.
3. Speed: median wall time of ``register`` on two ~20k-vertex meshes.

The reference (blender-tissue-cartography, ``align_by_centroid_and_intertia`` + ``icp``, as in
its registration tutorial) runs in its own virtual environment (``--ref-python``, default
/work/refvenv/bin/python); it is fed the same vertex arrays through an .npz file and its
matrices are scored here. Skip it with ``--no-reference``.

Run: ``.venv/bin/python benchmarks/bench_registration.py [--repeats 7]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tissuecarto import read_mesh
from tissuecarto.datasets import midgut_meshes
from tissuecarto.geometry import SurfaceLocator
from tissuecarto.registration import RegistrationWarning, register

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "midgut"

REFERENCE_SCRIPT = r"""
import sys, time
import numpy as np
from blender_tissue_cartography import registration as reg

data = np.load(sys.argv[1])
out = {}
for key in sorted({k.rsplit('_', 1)[0] for k in data.files}):
    src, tgt, scale = data[key + '_src'], data[key + '_tgt'], bool(data[key + '_scale'][0])
    np.random.seed(0)
    t0, c0 = time.perf_counter(), time.process_time()
    T0, _ = reg.align_by_centroid_and_intertia(src, tgt, scale=scale, shear=False,
                                               choose_minimal_rotation=False)
    T, _, _ = reg.icp(src, tgt, initial=T0, threshold=1e-4, max_iterations=100,
                      include_scaling=scale, n_samples=1000)
    out[key + '_T'] = T
    out[key + '_seconds'] = np.array([time.perf_counter() - t0, time.process_time() - c0])
np.savez(sys.argv[2], **out)
"""


def load_frames(data: Path) -> list:
    if data.is_dir() and (data / "mesh_01.obj").exists():
        return [read_mesh(data / f"mesh_{i:02d}.obj") for i in range(1, 21)]
    print(f"[{data} not found: using the embedded decimated midgut (5000 vertices)]")
    return midgut_meshes()


def run_reference(ref_python: str, cases: dict[str, tuple[np.ndarray, np.ndarray, bool]]):
    """Run the reference on ``{key: (source, target, scale)}``.

    Returns ``{key: (T, wall seconds, CPU seconds)}``.
    """
    with tempfile.TemporaryDirectory() as tmp:
        inp, outp = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        arrays = {}
        for key, (s, t, sc) in cases.items():
            arrays[key + "_src"], arrays[key + "_tgt"] = s, t
            arrays[key + "_scale"] = np.array([sc])
        np.savez(inp, **arrays)
        script = os.path.join(tmp, "ref.py")
        Path(script).write_text(REFERENCE_SCRIPT)
        subprocess.run([ref_python, script, inp, outp], check=True)
        with np.load(outp) as res:
            return {k: (res[k + "_T"], *map(float, res[k + "_seconds"])) for k in cases}


def transformed_copy(mesh, seed: int, scale: bool):
    R = Rotation.random(random_state=seed).as_matrix()
    T = np.eye(4)
    T[:3, :3] = (1.1 if scale else 1.0) * R
    T[:3, 3] = (100.0, 0.0, 0.0)
    return mesh.transform(T), float(np.degrees(Rotation.from_matrix(R).magnitude()))


def mean_vertex_distance(T: np.ndarray, src: np.ndarray, tgt: np.ndarray) -> float:
    return float(np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - tgt, axis=1).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--ref-python", default="/work/refvenv/bin/python")
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    use_ref = not args.no_reference and Path(args.ref_python).exists()
    if not args.no_reference and not use_ref:
        print(f"[reference python {args.ref_python} not found: reference skipped]")
    warnings.simplefilter("ignore", RegistrationWarning)
    frames = load_frames(args.data)
    print(f"load average: {os.getloadavg()}; {frames[0].n_vertices} vertices in frame 1")

    # 1. recovery of a known similarity / rigid transform --------------------------------
    m = frames[0]
    cases, ours, angles = {}, {}, {}
    for scale in (True, False):
        for seed in range(50):
            tgt, ang = transformed_copy(m, seed, scale)
            key = f"rec{int(scale)}s{seed}"
            cases[key] = (m.vertices, tgt.vertices, scale)
            angles[key] = ang
            t0 = time.perf_counter()
            T, _ = register(m, tgt, scale=scale, residual=None)
            ours[key] = (T, time.perf_counter() - t0)
    ref = run_reference(args.ref_python, cases) if use_ref else {}
    print("\n1. known transform (50 random rotations, seeds 0..49; "
          f"max angle {max(angles.values()):.1f} deg): mean vertex distance, µm")
    print(f"{'':14s}{'ours max':>12s}{'ours median':>13s}{'ref max':>12s}{'ref median':>12s}"
          f"{'ref >1e-3':>10s}")
    for scale in (True, False):
        keys = [k for k in cases if k.startswith(f"rec{int(scale)}")]
        d_o = [mean_vertex_distance(ours[k][0], *cases[k][:2]) for k in keys]
        line = f"{'scale=' + str(scale):14s}{max(d_o):12.2e}{np.median(d_o):13.2e}"
        if ref:
            d_r = [mean_vertex_distance(ref[k][0], *cases[k][:2]) for k in keys]
            line += f"{max(d_r):12.3g}{np.median(d_r):12.3g}{sum(d > 1e-3 for d in d_r):10d}"
        print(line)

    # 2. consecutive frames ------------------------------------------------------------
    print("\n2. consecutive frames: distance of registered source vertices to the target "
          "surface, µm (mean / p95)")
    for scale in (True, False):
        cases = {f"c{int(scale)}f{i}": (frames[i].vertices, frames[i + 1].vertices, scale)
                 for i in range(len(frames) - 1)}
        ours = {}
        for i in range(len(frames) - 1):
            T, _ = register(frames[i], frames[i + 1], scale=scale, residual=None)
            ours[f"c{int(scale)}f{i}"] = T
        ref = run_reference(args.ref_python, cases) if use_ref else {}
        rows = []
        for i in range(len(frames) - 1):
            key = f"c{int(scale)}f{i}"
            loc = SurfaceLocator(frames[i + 1].vertices, frames[i + 1].faces)
            src = frames[i].vertices
            d_o = loc.distance(src @ ours[key][:3, :3].T + ours[key][:3, 3])
            row = [d_o.mean(), np.percentile(d_o, 95)]
            if ref:
                Tr = ref[key][0]
                d_r = loc.distance(src @ Tr[:3, :3].T + Tr[:3, 3])
                row += [d_r.mean(), np.percentile(d_r, 95), np.cbrt(np.linalg.det(Tr[:3, :3]))]
            rows.append(row)
        rows = np.array(rows)
        print(f"  scale={scale}" + ("" if scale else "  (the reference's include_scaling=False "
                                     "still rescales by the ratio of point-set norms)"))
        print(f"  {'pair':>8s}{'ours mean':>11s}{'ours p95':>10s}" +
              (f"{'ref mean':>10s}{'ref p95':>10s}{'ratio':>8s}{'ref scale':>11s}" if ref else ""))
        for i, r in enumerate(rows):
            s = f"  {f'{i + 1}->{i + 2}':>8s}{r[0]:11.4f}{r[1]:10.4f}"
            if ref:
                s += f"{r[2]:10.4f}{r[3]:10.4f}{r[0] / r[2]:8.3f}{r[4]:11.5f}"
            print(s)
        med = np.median(rows, axis=0)
        s = f"  {'median':>8s}{med[0]:11.4f}{med[1]:10.4f}"
        if ref:
            s += f"{med[2]:10.4f}{med[3]:10.4f}{np.median(rows[:, 0] / rows[:, 2]):8.3f}"
            s += f"   ours worse on {int(np.sum(rows[:, 0] > rows[:, 2] + 1e-9))} of {len(rows)}"
        print(s)

    d_aff = []
    for i in range(len(frames) - 1):
        _, rep = register(frames[i], frames[i + 1], shear=True, residual="surface")
        d_aff.append(rep["residual_mean"])
    print(f"  ours shear=True (affine; the reference's ICP has no affine mode): median mean "
          f"distance {np.median(d_aff):.4f} µm, max {max(d_aff):.4f} µm")

    # 3. speed -------------------------------------------------------------------------
    print(f"\n3. speed: register, median of {args.repeats} runs (load {os.getloadavg()[0]:.2f})")
    speed_cases = [("frame 1 -> 2", frames[0], frames[1], True),
                   ("frame 1 -> 2, rigid", frames[0], frames[1], False),
                   ("frame 1 -> rotated copy (seed 7)", frames[0],
                    transformed_copy(frames[0], 7, True)[0], True)]
    print("  (wall time, and CPU time of the process, which a busy machine inflates less; "
          "fresh meshes each run, so cached normals/areas are recomputed)")
    ref_cases = {}
    for j, (name, a, b, sc) in enumerate(speed_cases):
        ts, cs = [], []
        for _ in range(args.repeats):
            a2, b2 = a.replace(), b.replace()  # new Mesh objects: no cached properties
            t0, c0 = time.perf_counter(), time.process_time()
            register(a2, b2, scale=sc)  # defaults, incl. the vertex residual
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
        print(f"  ours  {name:36s} {a.n_vertices}->{b.n_vertices} vertices: "
              f"wall median {np.median(ts) * 1e3:7.1f} ms (min {min(ts) * 1e3:6.1f})   "
              f"CPU median {np.median(cs) * 1e3:7.1f} ms")
        for r in range(args.repeats):
            ref_cases[f"s{j}r{r}"] = (a.vertices, b.vertices, sc)
        speed_cases[j] = (name, np.median(ts), np.median(cs))
    if use_ref:
        ref = run_reference(args.ref_python, ref_cases)
        for j, (name, ours_t, ours_c) in enumerate(speed_cases):
            ts = [ref[f"s{j}r{r}"][1] for r in range(args.repeats)]
            cs = [ref[f"s{j}r{r}"][2] for r in range(args.repeats)]
            print(f"  ref   {name:36s} wall median {np.median(ts) * 1e3:7.1f} ms   CPU median "
                  f"{np.median(cs) * 1e3:7.1f} ms   ref/ours (CPU) {np.median(cs) / ours_c:5.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
