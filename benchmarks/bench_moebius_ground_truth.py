"""Moebius wrapping against a known deformation: how close can any conformal (Moebius) map get?

A genus-0 "egg" (an ellipsoid 90 x 50 x 40 µm with a taper and a bump, so that it has no
symmetry) is deformed by known smooth maps (a bend of the long axis, a ring constriction, a
random rotation), the target is remeshed independently, and each method's wrap is compared with
the deformed source vertices: the mean and max correspondence error, in % of the target's
bounding-box diagonal (the issue's bounds: mean <= 2 %, max <= 6 %).

Rows per case:

* ``ours conformal``: :func:`tissuecarto.moebius.wrap_via_sphere` without the equalizing flow;
* ``ours (default)``: with the density-equalizing flow (the default);
* ``ours + ARAP relax 10``: then 10 rounds of :func:`tissuecarto.relax.relax_on_surface` towards
  the source (as-rigid-as-possible, on the target);
* ``oracle best Moebius``: the Moebius transformation of the sphere (rotation + hyperbolic
  translation, 6 parameters) fitted by least squares to the TRUE correspondence on the two
  spherical maps -- a lower bound for every method that pairs the two conformal maps by a
  Moebius transformation, whatever criterion chooses it;
* ``truth, then equalize`` / ``truth, then ARAP relax 10``: the exact correspondence moved by
  the flow / the relaxation -- how far the truth is from what these energies prefer;
* ``reference``: blender-tissue-cartography's ``wrap_coords_via_sphere`` (its own venv).

Usage: ``python benchmarks/bench_moebius_ground_truth.py [--refvenv /work/refvenv]``
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tissuecarto import write_mesh
from tissuecarto.geometry import SurfaceLocator, bounding_box_diagonal
from tissuecarto.moebius import _lookup_3d, equalize_area, wrap_via_sphere
from tissuecarto.parametrize import map_to_sphere, moebius_sphere
from tissuecarto.relax import relax_on_surface
from tissuecarto.rotation import random_rotation
from tissuecarto.synthetic import Bend, Constriction, ellipsoid, remesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_moebius import run_reference


def egg():
    """The tests' egg (tests/test_moebius.py): tapered ellipsoid with a bump."""
    e = ellipsoid((45.0, 25.0, 20.0), 4)
    v = e.vertices.copy()
    v[:, 1:] *= 1 + 0.25 * v[:, :1] / 45.0
    g = np.exp(-np.sum((v - [15.0, 25.0, 0.0]) ** 2, axis=1) / (2 * 10.0 ** 2))
    v[:, 1] += 8.0 * g
    return e.with_vertices(v)


CASES = {
    # name: (bend angle in degrees over the 90 µm axis, constriction depth, rotation seed)
    "bend 20 + rotation (test)": (20.0, 0.0, 5),
    "constriction 0.25 + rotation (test)": (0.0, 0.25, 8),
    "bend 90 + rotation": (90.0, 0.0, 5),
    "constriction 0.5 + rotation": (0.0, 0.5, 8),
    "bend 90 + constriction 0.5 + rotation (issue)": (90.0, 0.5, 11),
}


def errors(x, truth, target):
    e = np.linalg.norm(x - truth, axis=1) / bounding_box_diagonal(target.vertices) * 100
    return e.mean(), e.max()


def oracle_moebius(src, tgt, sm, tm, truth):
    """Best Moebius transformation (least squares on the sphere) for the true correspondence."""
    q = _lookup_3d(tgt.vertices, tgt.faces, truth, tm.points)
    q /= np.linalg.norm(q, axis=1, keepdims=True)

    def residual(x):
        m = moebius_sphere(sm.points, x[3:]) @ Rotation.from_rotvec(x[:3]).as_matrix().T
        return (m - q).ravel()

    r0 = Rotation.align_vectors(q, sm.points)[0].as_rotvec()
    fit = least_squares(residual, np.r_[r0, 0.0, 0.0, 0.0])
    moved = residual(fit.x).reshape(-1, 3) + q
    return _lookup_3d(tm.points, tgt.faces, moved, tgt.vertices)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refvenv", type=Path, default=Path("/work/refvenv"))
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    print(f"load: {os.getloadavg()[0]:.2f}; errors in % of the target's bounding-box diagonal "
          "(mean / max); bounds 2 / 6")
    src = egg()
    for name, (bend, depth, seed) in CASES.items():
        p = Bend(math.radians(bend) / 90.0)(src.vertices, 1.0)
        p = Constriction(-10.0, 8.0, depth)(p, 1.0)
        truth = p @ random_rotation(seed).T
        tgt = remesh(src.with_vertices(truth), 2.5)
        sm, tm = map_to_sphere(src), map_to_sphere(tgt)
        rows = {}
        w0, _ = wrap_via_sphere(src, tgt, equalize=False, measure=False, source_map=sm,
                                target_map=tm)
        rows["ours conformal"] = w0.vertices
        w1, _ = wrap_via_sphere(src, tgt, measure=False, source_map=sm, target_map=tm)
        rows["ours (default)"] = w1.vertices
        rows["ours + ARAP relax 10"] = relax_on_surface(w1, src, tgt, iterations=10,
                                                        anchor=1e-4)[0].vertices
        rows["oracle best Moebius"] = oracle_moebius(src, tgt, sm, tm, truth)
        on_target = SurfaceLocator(tgt.vertices, tgt.faces).query(truth)[2]
        rows["truth, then equalize"] = equalize_area(src, tgt, on_target)
        rows["truth, then ARAP relax 10"] = relax_on_surface(
            src.with_vertices(on_target), src, tgt, iterations=10, anchor=1e-4)[0].vertices
        if not args.no_reference:
            with tempfile.TemporaryDirectory() as tmp:
                a, b = Path(tmp) / "source.obj", Path(tmp) / "target.obj"
                write_mesh(src, a)
                write_mesh(tgt, b)
                ref = run_reference(args.refvenv, a, b, src, tgt, coords=True)
            if ref is not None:
                rows["reference"] = ref
        print(f"{name}  ({src.n_vertices} -> {tgt.n_vertices} vertices)")
        for row, x in rows.items():
            mean, mx = errors(x, truth, tgt)
            ok = "meets" if mean <= 2 and mx <= 6 else ""
            print(f"    {row:<28} {mean:6.2f} % {mx:7.2f} %  {ok}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
