"""Run the reference library's tutorial shrink-wrap pipeline over a movie (run in the reference's
own virtual environment; called by bench_shrinkwrap.py through a subprocess).

Usage: python _ref_shrinkwrap.py KEYFRAME_OBJ OUT_DIR MESH_OBJ...

Per frame, from the previous frame's result: centroid and inertia alignment, ICP, shrink-wrap
with Taubin smoothing, on-surface Laplacian smoothing. Writes OUT_DIR/wrapped_XX.obj and
OUT_DIR/timings.json (seconds per frame, not counting file I/O).
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
from blender_tissue_cartography import mesh as tcmesh
from blender_tissue_cartography import registration as tcreg
from blender_tissue_cartography import smoothing as tcsmooth
from blender_tissue_cartography import wrapping as tcwrap


def main() -> None:
    key, out = sys.argv[1], Path(sys.argv[2])
    targets = sys.argv[3:]
    out.mkdir(parents=True, exist_ok=True)
    source = tcmesh.ObjMesh.read_obj(key)
    meshes = [tcmesh.ObjMesh.read_obj(p) for p in targets]
    for m in [source, *meshes]:  # the reference needs vertex normals on its meshes
        if m.normals is None or len(np.shape(m.normals)) != 2:
            m.set_normals()
    times = []
    for i, target in enumerate(meshes):
        t0 = time.perf_counter()
        trafo, _ = tcreg.align_by_centroid_and_intertia(source.vertices, target.vertices,
                                                         scale=True, shear=False)
        trafo, _, _ = tcreg.icp(source.vertices, target.vertices, initial=trafo,
                                threshold=1e-4, max_iterations=100, include_scaling=True,
                                n_samples=5000)
        aligned = source.apply_affine_to_mesh(trafo)
        wrapped = tcwrap.shrinkwrap_igl(aligned, target, n_iter_smooth_target=10,
                                        n_iter_smooth_wrapped=10)
        wrapped = tcsmooth.smooth_laplacian_on_surface(wrapped, n_iter=5, lamb=0.5,
                                                       n_iter_laplace=10)
        times.append(time.perf_counter() - t0)
        wrapped.write_obj(str(out / f"wrapped_{i:02d}.obj"))
        source = wrapped
        print(f"reference frame {i}: {times[-1]:.2f} s", flush=True)
    (out / "timings.json").write_text(json.dumps({"seconds": times}))


if __name__ == "__main__":
    np.random.seed(0)
    main()
