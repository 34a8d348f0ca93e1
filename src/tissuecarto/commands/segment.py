"""``tissuecarto segment``: segment a movie of volumes and write one closed mesh per frame."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "segment", help="segment volumes (one per frame) and write one surface mesh per frame",
        description="Normalize the frames with shared quantiles, segment each with a "
                    "morphological active contour seeded by the previous frame, and mesh the "
                    "result (marching cubes in µm, isotropic remeshing). Writes "
                    "DIR/mesh_{t:04d}.obj (t = position in IMAGES) and DIR/segmentation.json, "
                    "ready for a movie TOML with mesh = \"DIR/mesh_{t:04d}.obj\".")
    p.add_argument("images", nargs="+", metavar="IMAGES",
                   help="volumes in time order (TIFF, HDF5 incl. ilastik probabilities, Zarr), "
                        "or one file with a time axis")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--voxel-size", "--resolution", dest="resolution", type=float, nargs=3,
                   metavar=("Z", "Y", "X"), default=None,
                   help="voxel size in µm (default: from the files' metadata; --resolution is "
                        "its old name)")
    p.add_argument("--channel", type=int, default=0, help="channel to segment (default 0)")
    p.add_argument("--axes", default=None,
                   help="axis order of the stored arrays, e.g. ZYXC (default: from metadata)")
    p.add_argument("--dataset", default=None, help="HDF5 dataset / Zarr array inside the file")
    p.add_argument("--probability", action="store_true",
                   help="the images are probability maps in [0, 1] (ilastik); no normalization")
    p.add_argument("--method", default="chan_vese", choices=["chan_vese", "geodesic"])
    p.add_argument("--target", default="solid", choices=["solid", "sheet"],
                   help="the foreground is the object (solid) or a thin layer on its surface")
    p.add_argument("--foreground", default="bright", choices=["bright", "dark"])
    p.add_argument("--init", default="threshold", choices=["threshold", "ellipsoid"],
                   help="initialization of the first frame (default threshold)")
    p.add_argument("--no-seed", action="store_true",
                   help="initialize every frame afresh instead of from the previous frame")
    p.add_argument("--normalize", default="movie", choices=["movie", "frame", "none"],
                   help="quantile normalization shared by the movie (default), per frame, none")
    p.add_argument("--max-iter", type=int, default=200, help="most iterations per frame")
    p.add_argument("--smoothing", type=int, default=1, help="smoothing steps per iteration")
    p.add_argument("--sigma", type=float, default=1.0, metavar="UM",
                   help="Gaussian pre-smoothing in µm (default 1; 0 for none)")
    p.add_argument("--lambda1", type=float, default=1.0,
                   help="Chan-Vese weight of the outside region (default 1)")
    p.add_argument("--lambda2", type=float, default=1.0,
                   help="Chan-Vese weight of the inside region (default 1; larger takes in "
                        "dimmer voxels)")
    p.add_argument("--closing", type=float, default=None, metavar="UM",
                   help="closing radius in µm that bridges gaps: in a sheet (default: the "
                        "largest voxel side) or tunnels through a solid (default: none, and "
                        "when the mesh has handles, the smallest of 1-4 voxel sides that "
                        "removes them)")
    p.add_argument("--max-voxels", type=int, default=1_000_000,
                   help="working-grid budget (larger volumes are block-averaged)")
    p.add_argument("--edge-length", type=float, default=None, metavar="UM",
                   help="target edge length of the meshes in µm (default 2 voxel sides)")
    p.add_argument("--genus", type=int, default=0, help="expected genus (default 0)")
    p.add_argument("--no-remesh", action="store_true", help="skip the isotropic remeshing")
    p.add_argument("--pattern", default="mesh_{t:04d}.obj",
                   help="output file name pattern with the time index {t}")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ..core.errors import ConfigError
    from ..image.segmentation import iter_segment_movie, movie_frames
    from ..io import write_mesh
    from ..io.atomic import atomic_write_text

    if args.sigma < 0:
        raise ConfigError(f"--sigma must be >= 0, got {args.sigma}")
    if args.closing is not None and args.closing < 0:
        raise ConfigError(f"--closing must be >= 0, got {args.closing}")
    if args.max_iter < 1:
        raise ConfigError(f"--max-iter must be >= 1, got {args.max_iter}")
    if args.edge_length is not None and args.edge_length <= 0:
        raise ConfigError(f"--edge-length must be positive, got {args.edge_length}")
    if args.resolution is not None and min(args.resolution) <= 0:
        raise ConfigError(f"--voxel-size must be positive, got {args.resolution}")
    try:
        args.pattern.format(t=0)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"--pattern must contain the time index {{t}}, got {args.pattern!r}"
                          ) from exc
    if args.pattern.format(t=0) == args.pattern.format(t=1):
        raise ConfigError(f"--pattern must contain the time index {{t}}, got {args.pattern!r}")
    paths = [Path(p) for p in args.images]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(2, "no such file", str(p))
    # one file may hold the whole movie (a T axis, e.g. an ilastik export)
    items = movie_frames(paths, args.axes, args.dataset, args.resolution) if len(paths) == 1 \
        else list(paths)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    normalize = None if (args.normalize == "none" or args.probability) else args.normalize
    frames = iter_segment_movie(
        items, args.resolution, init=args.init, seed_from_previous=not args.no_seed,
        normalize=normalize, axes=args.axes, dataset=args.dataset, progress=not args.quiet,
        method=args.method, target=args.target, foreground=args.foreground,
        channel=args.channel, probability=args.probability, max_iter=args.max_iter,
        smoothing=args.smoothing, max_voxels=args.max_voxels, sigma=args.sigma,
        lambda1=args.lambda1, lambda2=args.lambda2)
    report = []
    t0 = time.perf_counter()
    for t, seg in enumerate(frames):
        item = items[t]
        path, time_index = item if isinstance(item, tuple) else (item, None)
        name = path.stem if time_index is None else f"{path.stem}_t{time_index:04d}"
        target = out / args.pattern.format(t=t)
        mesh, closing, problems = _mesh(seg, args, name, args.closing)
        if problems:
            _unexpected(args, t, seg, mesh, problems, target, items)
        if closing and args.closing is None:
            print(f"tissuecarto segment: warning: frame t={t}: tunnels through the object "
                  f"closed with --closing {closing:.3g} (µm; the smallest that gives genus "
                  f"{args.genus}); set --closing to choose", file=sys.stderr)
        write_mesh(mesh, target)
        report.append({"t": t, "image": str(path), "time_index": time_index, "mesh": str(target),
                       "closing_um": closing,
                       "iterations": seg.iterations, "converged": seg.converged,
                       "working_factors": list(seg.factors), "vertices": mesh.n_vertices,
                       "faces": mesh.n_faces, "genus": mesh.genus()})
    atomic_write_text(out / "segmentation.json", json.dumps(
        {"frames": report, "seconds": round(time.perf_counter() - t0, 3)}, indent=2))
    if not args.quiet:
        its = [r["iterations"] for r in report]
        print(f"segmented {len(report)} frame(s) into {out} (iterations per frame: "
              f"{', '.join(map(str, its))})", file=sys.stderr)
    return 0


def _closings(seg, target: str) -> list[float]:
    """The closing radii (µm) tried when a mesh has the wrong topology
    (:func:`tissuecarto.image.segmentation.closing_radii`)."""
    from ..image.segmentation import closing_radii

    return closing_radii(seg.voxel_size, target)


def _mesh(seg, args, name: str, closing, target: str | None = None):
    """The mesh of a segmentation, the closing used and its topology problems. Without an
    explicit closing, a mesh with the wrong topology is retried with the closings of
    :func:`_closings` and the first that fixes it is kept."""
    from ..image.segmentation import SegmentationError, mesh_from_segmentation, topology_problems

    target = target or args.target

    def make(c):
        try:
            m = mesh_from_segmentation(seg, edge_length=args.edge_length, genus=args.genus,
                                       closing=c, remesh=not args.no_remesh, name=name,
                                       target=target, check="ignore")
        except SegmentationError as exc:  # e.g. a sheet that encloses no cavity
            return None, [str(exc).split(": ", 1)[-1]]
        return m, topology_problems(m, args.genus)

    mesh, problems = make(closing)
    first = (mesh, problems)
    if problems and closing is None:
        for c in _closings(seg, target):
            m, p = make(c)
            if m is not None and not p:
                return m, c, []
    mesh, problems = first
    return mesh, (closing or 0.0), problems


def _unexpected(args, t: int, seg, mesh, problems: list[str], target: Path, items) -> None:
    """A frame's mesh has the wrong topology: write it for inspection (marked), say why
    (touching the volume's border, handles, several pieces) and which one flag fixes it,
    then stop with a SegmentationError."""
    from ..image.segmentation import SegmentationError, border_contact, mask_pieces
    from ..io import write_mesh

    why = list(problems)
    touch = border_contact(seg.mask)
    if touch:
        why.append("the segmentation touches the volume's border at " + ", ".join(touch)
                   + " (the object is cut by the field of view)")
    pieces = mask_pieces(seg.mask)
    if pieces > 1:
        why.append(f"the segmentation has {pieces} pieces (the largest is meshed)")
    if args.closing is None and args.target == "solid":
        why.append(f"closing up to {_closings(seg, 'solid')[-1]:.3g} µm did not fix it")
    kept = ""
    if mesh is not None:
        look = target.with_name(target.stem + "_unexpected_topology" + target.suffix)
        write_mesh(mesh, look)
        kept = f"; wrote {look} to look at"
    fix = _one_flag(args, t, seg, items)
    advice = (f"; {fix} fixes it" if fix else
              "; no single flag fixed it (try --channel, --target sheet with --closing, "
              "--sigma, or --genus for an object with handles)")
    raise SegmentationError(f"frame t={t} ({target.name}): the mesh is not a closed surface "
                            f"of genus {args.genus}: " + "; ".join(why) + kept + advice)


def _one_flag(args, t: int, seg, items) -> str:
    """The one flag (with its value) that gives frame t the expected topology, if one of a
    few does: another channel, a sheet target, an explicit closing. '' otherwise."""
    from ..core.errors import TissuecartoError
    from ..io.volumes import read_volume

    name = "probe"
    tries: list[tuple[str, dict]] = []
    if args.closing is not None and args.target == "solid":
        tries += [(f"--closing {c:.3g}", {"closing": c}) for c in _closings(seg, "solid")]
    if args.target == "solid":
        tries.append(("--target sheet", {"target": "sheet"}))
    item = items[t]
    path = item[0] if isinstance(item, tuple) else item
    try:
        n_channels = read_volume(path, axes=args.axes, voxel_size=args.resolution,
                                 dataset=args.dataset, lazy=True,
                                 time=item[1] if isinstance(item, tuple) else None).n_channels
    except (TissuecartoError, OSError, ValueError):  # the probe is advice only
        n_channels = 1
    tries += [(f"--channel {c}", {"channel": c}) for c in range(n_channels)
              if c != args.channel]
    for flag, change in tries:
        if "channel" in change:
            other = _segment_again(args, item, channel=change["channel"])
            if other is None:
                continue
            m, _, p = _mesh(other, args, name, args.closing)
        else:
            m, _, p = _mesh(seg, args, name, change.get("closing", args.closing),
                            change.get("target"))
        if m is not None and not p:
            return flag
    return ""


def _segment_again(args, item, **change):
    """Segment one frame again with one option changed (for :func:`_one_flag`); None when it
    fails."""
    from ..core.errors import TissuecartoError
    from ..image.segmentation import iter_segment_movie

    normalize = None if (args.normalize == "none" or args.probability) else args.normalize
    options = {"method": args.method, "target": args.target, "foreground": args.foreground,
               "channel": args.channel, "probability": args.probability,
               "max_iter": args.max_iter, "smoothing": args.smoothing,
               "max_voxels": args.max_voxels, "sigma": args.sigma, "lambda1": args.lambda1,
               "lambda2": args.lambda2}
    options.update(change)
    try:
        return next(iter(iter_segment_movie(
            [item], args.resolution, init=args.init, seed_from_previous=False,
            normalize=normalize, axes=args.axes, dataset=args.dataset, progress=False,
            **options)))
    except (TissuecartoError, ValueError):
        return None
