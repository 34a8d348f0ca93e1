"""Build the embedded example data (src/tissuecarto/data/midgut.npz) from ../shared/data/midgut.

The midgut meshes (courtesy of N. Mitchell; Mitchell et al. 2022, eLife, "Visceral organ
morphogenesis via calcium-patterned muscle constrictions"; distributed in the
blender-tissue-cartography repository under Apache-2.0) are decimated with pymeshlab's quadric
edge collapse (topology preserved) to about 5000 vertices each and stored as float32 vertices
and int32 faces in one compressed npz.

Run: python scripts/make_example_data.py [--source DIR] [--vertices N]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pymeshlab

from tissuecarto import read_mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path,
                    default=Path(__file__).resolve().parents[1].parent / "shared/data/midgut")
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1]
                    / "src/tissuecarto/data/midgut.npz")
    args = ap.parse_args()
    arrays = {}
    for i in range(1, 21):
        mesh = read_mesh(args.source / f"mesh_{i:02d}.obj")
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=2 * args.vertices - 4, preservetopology=True, preservenormal=True,
            qualitythr=0.5, optimalplacement=True, planarquadric=True)
        m = ms.current_mesh()
        v, f = m.vertex_matrix(), m.face_matrix()
        arrays[f"vertices_{i:02d}"] = v.astype(np.float32)
        arrays[f"faces_{i:02d}"] = f.astype(np.int32)
        print(f"frame {i:02d}: {len(mesh.vertices)} -> {len(v)} vertices")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
