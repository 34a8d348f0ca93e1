"""Every regime on a movie with the defects of real inputs, against the true correspondence.

The movie (``tissuecarto.synthetic``): a nearly axisymmetric textured body (an ellipsoid with
semi-axes 30, 15, 14 µm), rolled 5° a frame about its long axis and shifted; every frame
remeshed independently and wound opposite to the keyframe, whose file has one unused vertex.
README's movie TOML (``register = "affine"``) is run with each regime; per frame the true
correspondence error (:func:`tissuecarto.synthetic.correspondence_error`) in voxels (of the
smallest voxel side), the steps that ran and whether the report says the wrap fits.

Usage: ``python benchmarks/bench_real_inputs.py [--frames 4] [--vertices 1500]
[--regimes fixed,rigid,shrinkwrap,moebius,auto] [--workers 1]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from tissuecarto.config import load_config
from tissuecarto.hygiene import drop_unused_vertices
from tissuecarto.io import read_mesh, write_mesh
from tissuecarto.movie import run_movie
from tissuecarto.synthetic import (
    Rigid,
    correspondence_error,
    ellipsoid,
    load_ground_truth,
    synthetic_movie,
    write_synthetic_movie,
)

REGIMES = ("fixed", "rigid", "shrinkwrap", "moebius", "auto")
VOXEL = (1.5, 1.0, 1.0)

TOML = """[frames]
mesh = "meshes/mesh_{{t:04d}}.obj"
image = "volumes/volume_{{t:04d}}.tif"
times = [0, {last}]

[[keyframes]]
t = 0
mesh = "keyframe_0000.obj"

[wrapping]
regime = "{regime}"
direction = "forward"
fidelity_threshold = 1.0
register = "affine"

[projection]
grid = {grid}
offsets = [-1.0, 0.0, 1.0]
normalize = "quantiles"

[output]
folder = "out_{regime}"

[run]
workers = {workers}
"""


def defective_movie(folder: Path, n_frames: int = 4, n_vertices: int = 1500,
                    seed: int = 0) -> Path:
    """Write the movie folder (meshes wound opposite, keyframe with an unused vertex)."""
    mv = synthetic_movie(shape=ellipsoid((30.0, 15.0, 14.0), subdivisions=5),
                         deformation=[Rigid(axis=(1.0, 0.0, 0.0), angle=5.0 * (n_frames - 1),
                                            translation=(1.5 * (n_frames - 1), 1.0, -0.5))],
                         n_frames=n_frames, n_vertices=n_vertices, n_spots=120,
                         voxel_size=VOXEL, seed=seed)
    write_synthetic_movie(folder, movie=mv)
    for t in range(n_frames):  # every frame wound opposite to the keyframe
        p = folder / "meshes" / f"mesh_{t:04d}.obj"
        m = read_mesh(p)
        write_mesh(m.replace(faces=m.faces[:, ::-1].copy()), p)
    key = read_mesh(folder / "keyframe_0000.obj")  # one unused vertex, as Blender writes
    stray = key.vertices.mean(axis=0, keepdims=True)
    write_mesh(key.replace(vertices=np.vstack([key.vertices, stray])),
               folder / "keyframe_0000.obj")
    return folder


def run_regime(folder: Path, regime: str, n_frames: int, grid: int = 64,
               workers: int = 1) -> dict:
    toml = folder / f"{regime}.toml"
    toml.write_text(TOML.format(last=n_frames - 1, regime=regime, grid=grid, workers=workers))
    cfg = load_config(toml)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_movie(cfg, progress=False, report=False)
    seconds = time.perf_counter() - t0
    truth = load_ground_truth(folder / "ground_truth.npz")
    key = read_mesh(cfg.keyframes[0].mesh)
    wrapped = [res.wrapped[t] for t in cfg.times]
    assert all(w.n_vertices == key.n_vertices for w in wrapped)  # the keyframe's indexing
    err = correspondence_error([drop_unused_vertices(w)[0] for w in wrapped],
                               truth) / min(VOXEL)
    return {"regime": regime, "seconds": seconds, "frames": res.frames, "error_voxels": err,
            "warnings": res.warnings,
            "caught": sorted({w.category.__name__ for w in caught})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--vertices", type=int, default=1500)
    ap.add_argument("--regimes", default=",".join(REGIMES))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--grid", type=int, default=64)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = defective_movie(Path(tmp), args.frames, args.vertices)
        print(f"{'regime':10s} {'t':>3s} {'used':10s} {'median':>7s} {'p95':>7s} {'max':>7s} "
              f"{'fits':>5s}  steps (error in voxels of {min(VOXEL)} µm)")
        for regime in args.regimes.split(","):
            r = run_regime(folder, regime, args.frames, args.grid, args.workers)
            for t, (f, e) in enumerate(zip(r["frames"], r["error_voxels"])):
                print(f"{regime:10s} {t:3d} {f['regime']:10s} {np.median(e):7.3f} "
                      f"{np.percentile(e, 95):7.3f} {e.max():7.3f} {f.get('fits', '-')!s:>5s}"
                      f"  {','.join(f.get('steps') or [])}"
                      + (f"  skipped {f['skipped']}" if f.get("skipped") else ""))
            print(f"{regime:10s} {r['seconds']:.1f} s; warnings: "
                  + (", ".join(f"{k} x{v['count']}" for k, v in r["warnings"].items())
                     or "none"))


if __name__ == "__main__":
    main()
