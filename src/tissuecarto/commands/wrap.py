"""``tissuecarto wrap``: carry a keyframe's UV map onto every frame of a movie of meshes."""

from __future__ import annotations

import argparse

from ..cli import LazyChoices


def _methods() -> list[str]:
    from ..propagation import METHODS

    return sorted(METHODS)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "wrap",
        help="wrap a keyframe mesh (with its UV map) onto every frame's mesh",
        description="Propagate KEYFRAME's connectivity and UV map onto each of MESHES (one "
                    "surface per frame, in frame order), frame after frame from the keyframe, "
                    "with the chosen method. Writes DIR/<frame name>_wrapped.obj per frame (with "
                    "the UV map) and prints a per-frame table: distances target->wrapped and "
                    "wrapped->target in µm (max, 95th percentile, mean), flipped triangles, "
                    "vertices added, seconds.",
    )
    p.add_argument("keyframe", metavar="KEYFRAME",
                   help="mesh carrying the UV map (OBJ with vt), lying on one frame's surface")
    p.add_argument("meshes", metavar="MESHES", nargs="+", help="one mesh per frame, in order")
    p.add_argument("--method", choices=LazyChoices(_methods), default="shrinkwrap",
                   metavar="METHOD", help="propagation method: %(choices)s (default "
                                          "%(default)s)")
    p.add_argument("--direction", choices=("forward", "backward", "both"), default="backward",
                   help="walk to later frames, earlier frames, or both (default backward)")
    p.add_argument("--key-index", type=int, default=None, metavar="I",
                   help="index (0-based, in MESHES) of the keyframe's frame (default: first "
                        "for forward, last for backward)")
    p.add_argument("--uv", choices=("keep", "cylindrical", "spherical", "planar"),
                   default="keep",
                   help="UV map of the keyframe: keep the file's (default) or make a new one")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write the per-frame reports as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=_run)


def _fmt_row(i: int, name: str, rep: dict, flips: int) -> str:
    f = rep.get("fidelity", {})
    t2w, w2t = f.get("target_to_wrapped", {}), f.get("wrapped_to_target", {})
    return (f"{i:5d}  {name[:18]:18s} {t2w.get('max', float('nan')):8.3f} "
            f"{t2w.get('p95', float('nan')):8.3f} {t2w.get('mean', float('nan')):8.3f} "
            f"{w2t.get('max', float('nan')):9.4f} {flips:6d} "
            f"{rep.get('refined_vertices', 0) + rep.get('inserted_vertices', 0):6d} "
            f"{rep.get('seconds', 0.0):7.2f}")


def _run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from ..errors import ConfigError
    from ..io import read_mesh, write_mesh
    from ..io.atomic import atomic_write_text
    from ..propagation import propagate
    from ..wrapping import flipped_faces

    key = read_mesh(args.keyframe)
    meshes = [read_mesh(p) for p in args.meshes]
    if args.uv != "keep":
        from ..uv import make_uv

        key = make_uv(key, args.uv)
    elif key.uv is None:
        raise ConfigError(f"{args.keyframe}: the keyframe has no UV map (no 'vt' lines); "
                          f"give one or pass --uv cylindrical|spherical|planar")
    n = len(meshes)
    if args.key_index is not None and not 0 <= args.key_index < n:
        raise ConfigError(f"--key-index must be in 0..{n - 1}, got {args.key_index}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = propagate(key, meshes, method=args.method, direction=args.direction,
                    key_index=args.key_index, progress=not args.quiet)
    names = [Path(p).stem for p in args.meshes]
    if not args.quiet:
        print(f"{'frame':>5s}  {'mesh':18s} {'t2w max':>8s} {'t2w p95':>8s} {'t2w mean':>8s} "
              f"{'w2t max':>9s} {'flips':>6s} {'added':>6s} {'seconds':>7s}")
    reports = []
    for i, (m, rep, name) in enumerate(zip(res.meshes, res.reports, names)):
        path = out / f"{name}_wrapped.obj"
        write_mesh(m.replace(name=f"{name}_wrapped"), path)
        flips = int(flipped_faces(m, meshes[i]).sum())
        rep = dict(rep, flipped_faces=flips, path=str(path))
        reports.append(rep)
        if not args.quiet:
            print(_fmt_row(i, name, rep, flips))
    if args.json:
        atomic_write_text(args.json, json.dumps(reports, indent=2, default=float) + "\n")
    if not args.quiet:
        total = sum(r.get("seconds", 0.0) for r in reports)
        print(f"wrote {n} meshes to {out}  ({args.method}, {args.direction}, {total:.1f} s)")
    return 0
