"""Benchmark: how time and peak memory grow with frames, volume size, vertices and grid x layers.

Each point runs in its own subprocess, so its peak memory (``ru_maxrss``, the resident set of
that one worker) is its own. Four axes, each stage its own line in ``docs/scaling.png``:

- ``frames``: the movie pipeline (shrink-wrap regime, 2000-vertex egg, grid 256, 3 layers) on
  10 / 50 / 100 synthetic frames, generated in one process and run in another: seconds per
  frame of each stage (plan, wrap, align, project, assemble, report) and the peak RSS.
- ``volume``: one frame of a synthetic uint16 volume from 128^3 up to 500x1000x1000 voxels,
  written lazily (OME-Zarr chunk by chunk, 64^3 chunks; TIFF page by page), read lazily
  (``read_volume(lazy=True)``), normalized with given limits and projected (an ellipsoid
  filling 80 % of the volume, grid 512, 5 layers); the quantiles of the keyframe (a full read,
  slab by slab) are timed apart.
- ``vertices``: a sphere whose radius grows with the vertex count (edge length ~1.5 µm, a
  real embryo's scale) carrying spots, turned by 2 degrees: wrap (``shrinkwrap``), align
  (``align_to_pattern``, wall and CPU seconds, and its correspondence error against the
  material points) and project (grid 512, 5 layers) at 5k .. 100k vertices (the count asked
  for is approximate: 100000 gives 86k vertices, 116000 gives 109k).
- ``dask`` (asked for by name): the overhead per task of 2 local processes and of a dask
  ``LocalCluster`` of 2 workers (no-op tasks, and tasks returning 0.8 MB), and a Moebius movie
  (independent frames) run with ``--workers 1`` against the cluster.
- ``grid``: projection of the 20k-vertex midgut (bench_projection's setup) at grid 256 .. 2048
  and 3 .. 9 layers: seconds per million (pixel x layer).
- ``bigmovie`` (asked for by name): ``--big-frames`` (100) frames of ``--big-volume``
  (500x1000x1000) uint16 OME-Zarr volumes, ``--big-distinct`` (4) distinct files that the
  frames link to in turn (disk: 4 of them), a 40k-vertex ellipsoid moving rigidly, rigid
  regime, grid 1024, 5 layers, uint16 output, ``--workers``: each stage's seconds, the main
  process's and the largest worker's peak RSS.

Run:  .venv/bin/python benchmarks/bench_scale.py [--quick] [--axes frames,volume,...]
      [--frames 10,50,100] [--volumes 128,256,...] [--vertices 5000,20000,100000]
      [--out docs/scaling.png] [--json FILE]
The data lives in a temporary folder (``--tmp``), deleted afterwards; the full run writes at
most ~3 GB at a time (the 1 GB volume as Zarr and as TIFF). Times are wall-clock seconds on a
shared machine: the load average is printed with every point.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
VOLUME_SIZES = {"128": (128, 128, 128), "256": (256, 256, 256), "256x512": (256, 512, 512),
                "500x1000": (500, 1000, 1000)}
CHUNK = 64
STAGES = ("plan", "wrap", "align", "project", "assemble", "report")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _children_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


class TreeMemory:
    """Samples the resident memory of this process and all its descendants (worker processes)
    every ``interval`` s in a thread: the peak of their sum, of this process alone and of the
    largest worker. (``ru_maxrss`` of children cannot say this: on Linux a child started by
    fork + exec inherits its parent's high-water mark at the fork.)"""

    def __init__(self, interval: float = 0.1):
        import threading

        import psutil

        self.me, self.interval = psutil.Process(), interval
        self.total = self.main = self.worker = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            try:
                main = self.me.memory_info().rss
                kids = []
                for c in self.me.children(recursive=True):
                    try:
                        kids.append(c.memory_info().rss)
                    except psutil.Error:
                        pass
            except psutil.Error:
                continue
            self.main = max(self.main, main)
            self.worker = max([self.worker, *kids])
            self.total = max(self.total, main + sum(kids))
            self._stop.wait(self.interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def as_dict(self) -> dict:
        return {"sampled_total_peak_mb": self.total / 2**20,
                "sampled_main_peak_mb": self.main / 2**20,
                "sampled_worker_peak_mb": self.worker / 2**20}


# ----------------------------------------------------------------------------- one point each
def gen_frames(n_frames: int, tmp: Path, n_vertices: int = 2000, grid: int = 256) -> dict:
    """Write the frames sweep's synthetic movie (run in its own process: the movie's run is
    measured in another, without the generator's memory)."""
    from tissuecarto.synthetic import synthetic_movie, write_synthetic_movie

    t0 = time.perf_counter()
    mv = synthetic_movie(shape="egg", deformation="moderate", n_frames=n_frames,
                         n_vertices=n_vertices, channels=("spots",), seed=0)
    toml = write_synthetic_movie(tmp / "movie", movie=mv, regime="shrinkwrap", grid=grid)
    return {"toml": str(toml), "generate_s": time.perf_counter() - t0}


def _run_stages(cfg, workers: int) -> dict:
    """Run a movie stage by stage (tissuecarto.movie's plan, wrap, align, project, assemble,
    report), timing each: seconds per stage."""
    from tissuecarto import movie
    from tissuecarto.parallel import make_executor

    out = {}
    t0 = time.perf_counter()
    state = movie.plan(cfg, progress=False)
    out["plan_s"] = time.perf_counter() - t0
    state.executor = make_executor(workers)
    try:
        for name, stage in (("wrap", movie.wrap), ("align", movie.align),
                            ("project", movie.project)):
            t0 = time.perf_counter()
            stage(state)
            out[f"{name}_s"] = time.perf_counter() - t0
    finally:
        state.executor.close()
        state.close()
    t0 = time.perf_counter()
    movie.assemble(state)
    out["assemble_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    movie.report(state)
    out["report_s"] = time.perf_counter() - t0
    out["total_s"] = sum(out.values())
    return out


def point_frames(toml: str, workers: int) -> dict:
    from tissuecarto.config import load_config

    cfg = load_config(toml)
    with TreeMemory() as mem:
        out = dict(_run_stages(cfg, workers), frames=len(cfg.times), workers=workers)
    return dict(out, **mem.as_dict())


def _shell_chunk(shape, box) -> np.ndarray:
    """uint16 values of a bright shell (an ellipsoid at 80 % of the volume) with texture, in a
    box ((z0, z1), (y0, y1), (x0, x1)) of the volume: computed box by box."""
    c = (np.asarray(shape) - 1) / 2.0
    r = 0.8 * c
    z, y, x = (np.arange(a, b, dtype=np.float32)[s] for (a, b), s in zip(
        box, (np.s_[:, None, None], np.s_[None, :, None], np.s_[None, None, :])))
    rho = np.sqrt(((z - c[0]) / r[0]) ** 2 + ((y - c[1]) / r[1]) ** 2
                  + ((x - c[2]) / r[2]) ** 2)
    tex = 1.0 + 0.5 * np.sin(0.3 * x) * np.cos(0.2 * y) * np.sin(0.25 * z)
    val = 200.0 + 3000.0 * np.exp(-((rho - 1.0) * r.min() / 4.0) ** 2) * tex
    return val.astype(np.uint16)


def write_volume(shape, fmt: str, folder: Path) -> Path:
    """Write the shell volume lazily: OME-Zarr chunk row by chunk row, TIFF page by page."""
    if fmt == "zarr":
        import zarr

        path = folder / f"vol_{'x'.join(map(str, shape))}.zarr"
        root = zarr.open_group(str(path), mode="w")
        arr = root.create_array("0", shape=shape, chunks=(CHUNK,) * 3, dtype="uint16")
        root.attrs["multiscales"] = [{"version": "0.4", "axes": [
            {"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"],
            "datasets": [{"path": "0", "coordinateTransformations": [
                {"type": "scale", "scale": [1.0, 1.0, 1.0]}]}]}]
        for z0 in range(0, shape[0], CHUNK):  # one row of chunks at a time
            z1 = min(z0 + CHUNK, shape[0])
            for y0 in range(0, shape[1], CHUNK):
                y1 = min(y0 + CHUNK, shape[1])
                arr[z0:z1, y0:y1] = _shell_chunk(shape, ((z0, z1), (y0, y1), (0, shape[2])))
        return path
    import tifffile

    path = folder / f"vol_{'x'.join(map(str, shape))}.tif"

    def pages():
        for z in range(shape[0]):
            yield _shell_chunk(shape, ((z, z + 1), (0, shape[1]), (0, shape[2])))[0]

    tifffile.imwrite(path, pages(), shape=shape, dtype="uint16", imagej=True,
                     resolution=(1.0, 1.0), metadata={"axes": "ZYX", "spacing": 1.0,
                                                      "unit": "um"})
    return path


def _ellipsoid_uv(shape, n_sub: int = 6):
    from tissuecarto.synthetic import ellipsoid
    from tissuecarto.uv import cylindrical_uv

    c = (np.asarray(shape) - 1) / 2.0
    m = ellipsoid(tuple(0.8 * c), subdivisions=n_sub)
    m = m.replace(vertices=m.vertices + c)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return cylindrical_uv(m)


def point_volume(path: Path, shape) -> dict:
    from tissuecarto.io.volumes import normalize_quantiles, read_volume
    from tissuecarto.projection import project

    mesh = _ellipsoid_uv(shape)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    vol = read_volume(path, lazy=True)
    _, limits = normalize_quantiles(vol)  # the keyframe's quantiles: a full read, by slabs
    t_quant = time.perf_counter() - t0
    rss_q = _rss_mb()
    t0 = time.perf_counter()
    vol = read_volume(path, lazy=True)
    vol, _ = normalize_quantiles(vol, limits=limits)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        proj = project(mesh, vol, offsets=(-2, -1, 0, 1, 2), grid=512)
    t_proj = time.perf_counter() - t0
    nb = int(np.prod([-(-s // vol.data.block[i]) for i, s in enumerate(shape)]))
    return {"shape": list(shape), "format": path.suffix.lstrip("."), "voxels": int(np.prod(shape)),
            "mesh_vertices": mesh.n_vertices, "quantiles_s": t_quant, "project_s": t_proj,
            "blocks_read": proj.params.get("blocks_read", [None])[0], "blocks_total": nb,
            "rss_start_mb": rss0, "rss_after_quantiles_mb": rss_q}


def write_big_movie(folder: Path, n_frames: int, shape, n_volumes: int, n_sub: int = 6,
                    grid: int = 1024) -> Path:
    """A movie of ``n_frames`` frames of ``shape`` uint16 OME-Zarr volumes (the shell volume,
    written lazily chunk row by chunk row): ``n_volumes`` distinct files, the frames' image
    entries links to them in turn (so the disk holds ``n_volumes`` of them), and per frame the
    ellipsoid of the shell moved rigidly (oscillating, up to 2 µm and 1 degree). Rigid regime,
    1024 grid, 5 layers, uint16 output."""
    from tissuecarto.io import write_mesh
    from tissuecarto.synthetic import _rotation_matrix

    (folder / "volumes").mkdir(parents=True)
    (folder / "meshes").mkdir()
    distinct = []
    for k in range(n_volumes):
        d = folder / f"distinct_{k}"
        d.mkdir()
        distinct.append(write_volume(shape, "zarr", d))
    key = _ellipsoid_uv(shape, n_sub)
    c = (np.asarray(shape) - 1) / 2.0
    for t in range(n_frames):
        os.symlink(distinct[t % n_volumes], folder / "volumes" / f"vol_{t:04d}.zarr")
        ph = 2 * np.pi * t / 25.0
        R = _rotation_matrix((0.3, 0.2, 1.0), np.sin(ph))  # degrees
        v = (key.vertices - c) @ R.T + c + 2.0 * np.array([np.sin(ph), np.cos(ph), 0.0])
        write_mesh(key.replace(vertices=v, uv=None, uv_faces=None),
                   folder / "meshes" / f"mesh_{t:04d}.obj")
    write_mesh(key, folder / "keyframe.obj")
    toml = folder / "movie.toml"
    toml.write_text(f"""[frames]
mesh = "meshes/mesh_{{t:04d}}.obj"
image = "volumes/vol_{{t:04d}}.zarr"
times = [0, {n_frames - 1}]

[[keyframes]]
t = 0
mesh = "keyframe.obj"

[wrapping]
regime = "rigid"

[projection]
grid = {grid}
offsets = [-2, -1, 0, 1, 2]
normalize = "quantiles"
dtype = "uint16"

[output]
folder = "out"
""")
    return toml


def point_bigmovie(toml: str, workers: int) -> dict:
    from tissuecarto.config import load_config

    cfg = load_config(toml)
    with TreeMemory() as mem:
        out = dict(_run_stages(cfg, workers), frames=len(cfg.times), workers=workers)
    out.update(mem.as_dict())
    mv = cfg.output / "movie.tif"
    out["movie_tif_gb"] = mv.stat().st_size / 2**30 if mv.exists() else None
    return out


def point_vertices(n: int) -> dict:
    from tissuecarto.io.volumes import Volume
    from tissuecarto.projection import project
    from tissuecarto.stabilize import align_to_pattern
    from tissuecarto.synthetic import Rigid, icosphere, synthetic_movie
    from tissuecarto.uv import cylindrical_uv
    from tissuecarto.wrapping import shrinkwrap

    # radius so that n vertices give edges of ~1.5 µm; the reference 4x finer
    radius = float(np.sqrt(n * 0.433 * 1.5 ** 2 * 2 / (4 * np.pi)))
    sub = int(np.ceil(np.log(4 * n / 10.0) / np.log(4.0)))
    t0 = time.perf_counter()
    mv = synthetic_movie(shape=icosphere(radius, sub), deformation=[Rigid(
        axis=(0, 0, 1), angle=2.0)], n_frames=2, n_vertices=n, channels=("spots",),
        n_spots=max(150, n // 20), voxel_size=(1.0, 1.0, 1.0), seed=1)
    gen = time.perf_counter() - t0
    key = mv.meshes[0]
    target = mv.reference_mesh(1)
    vols = [Volume(v, tuple(mv.voxel_size)) for v in mv.volumes]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        wrapped = shrinkwrap(key, mv.meshes[1])
        t_wrap = time.perf_counter() - t0
        mat = mv.material_points(key.vertices, 0)
        start = key.with_vertices(mv.positions(mat, 0))
        from tissuecarto.geometry import SurfaceLocator

        t0 = time.perf_counter()
        loc = SurfaceLocator(target.vertices, target.faces)  # the movie builds it for the wrap
        t_loc = time.perf_counter() - t0
        t0, c0 = time.perf_counter(), time.process_time()
        aligned, rep = align_to_pattern(start, vols[1], key, vols[0], target, locator=loc)
        t_align, c_align = time.perf_counter() - t0, time.process_time() - c0
        # correspondence error: each vertex against where its material point went
        truth = mv.positions(mat, 1)
        err0 = np.linalg.norm(start.vertices - truth, axis=1)
        err = np.linalg.norm(aligned.vertices - truth, axis=1)
        uvm = cylindrical_uv(wrapped)
        t0 = time.perf_counter()
        project(uvm, vols[1], offsets=(-2, -1, 0, 1, 2), grid=512)
        t_proj = time.perf_counter() - t0
    return {"vertices": key.n_vertices, "radius_um": radius, "volume_shape": list(
        mv.volumes[0].shape), "generate_s": gen, "wrap_s": t_wrap, "align_s": t_align,
        "project_s": t_proj, "align_samples": rep["samples"], "align_cpu_s": c_align,
        "align_locator_s": t_loc, "align_controls": rep.get("controls"),
        "align_start_err_median_um": float(np.median(err0)),
        "align_err_median_um": float(np.median(err)),
        "align_err_p95_um": float(np.percentile(err, 95)), "align_err_max_um": float(err.max()),
        "target_vertices": target.n_vertices}


def point_grid(grid: int, layers: int) -> dict:
    sys.path.insert(0, str(HERE))
    from bench_projection import build_inputs

    from tissuecarto.projection import project, rasterize_uv

    mesh, vol = build_inputs()
    offs = tuple(np.linspace(-2.0, 2.0, layers))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        r = rasterize_uv(mesh, grid)
        t_r = time.perf_counter() - t0
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            project(mesh, vol, offsets=offs, grid=grid, raster=r)
            times.append(time.perf_counter() - t0)
    return {"grid": grid, "layers": layers, "covered": len(r.pixels), "raster_s": t_r,
            "project_s": float(np.median(times))}


_SAVE: dict = {}


def _save(results: dict) -> None:
    if _SAVE.get("json"):
        Path(_SAVE["json"]).write_text(json.dumps(results, indent=1))


def _noop(x):
    return x


def point_dask(n_frames: int, tmp: Path) -> dict:
    """Per-task overhead and the movie's speed-up: serial against 2 local processes and
    against a dask LocalCluster of 2 single-threaded workers."""
    from distributed import Client, LocalCluster

    from tissuecarto.config import load_config
    from tissuecarto.movie import run_movie
    from tissuecarto.parallel import DaskExecutor, ProcessExecutor, SerialExecutor
    from tissuecarto.synthetic import synthetic_movie, write_synthetic_movie

    out: dict = {"frames": n_frames}
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    client = Client(cluster)
    try:
        payload = np.zeros((3, 256, 256), np.float32)  # ~0.8 MB back, like a small projection
        for name, ex in (("serial", SerialExecutor()), ("processes2", ProcessExecutor(2)),
                         ("dask2", DaskExecutor(client))):
            for what, arg in (("noop", 0), ("0.8MB", payload)):
                list(ex.run(_noop, [(arg,)] * 4))  # warm the workers
                t0 = time.perf_counter()
                list(ex.run(_noop, [(arg,)] * 100))
                out[f"{name}_{what}_ms_per_task"] = (time.perf_counter() - t0) * 10.0
            if name == "processes2":
                ex.close()
        mv = synthetic_movie(shape="egg", deformation="moderate", n_frames=n_frames,
                             n_vertices=3000, channels=("spots",), seed=0)
        for name, kw in (("serial", {"workers": 1}), ("dask2", {"scheduler": client})):
            toml = write_synthetic_movie(tmp / name, movie=mv, regime="moebius", grid=512)
            cfg = load_config(toml)
            marks: list[float] = []

            def mark(_msg, marks=marks):
                marks.append(time.perf_counter())

            t0 = time.perf_counter()
            res = run_movie(cfg, progress=False, report=True, log=mark, **kw)
            total = time.perf_counter() - t0
            assemble = total - ((marks[-1] - t0) if marks else total)
            out[name] = {"total_s": total, "assemble_s": assemble,
                         "wrap_project_s": total - assemble,
                         "wrap_sum_s": float(sum(f["timings"]["wrap"] or 0 for f in res.frames)),
                         "project_sum_s": float(sum(f["timings"]["project"] or 0
                                                    for f in res.frames))}
    finally:
        client.close()
        cluster.close()
    return out


def _run_point(args: list[str], timeout: float) -> dict | None:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--point", *args]
    load = os.getloadavg()[0]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        print(f"  {' '.join(args)}: timed out after {timeout:.0f} s", flush=True)
        return None
    line = [s for s in p.stdout.splitlines() if s.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        print(f"  {' '.join(args)} failed: {p.stderr.strip().splitlines()[-3:]}", flush=True)
        return None
    res = json.loads(line[-1][7:])
    res["load"] = round(load, 2)
    return res


def _point_main(argv: list[str]) -> int:
    warnings.simplefilter("ignore")
    kind = argv[0]
    if kind == "genframes":
        res = gen_frames(int(argv[1]), Path(argv[2]), *(int(a) for a in argv[3:5]))
    elif kind == "frames":
        res = point_frames(argv[1], int(argv[2]))
    elif kind == "bigmovie":
        res = point_bigmovie(argv[1], int(argv[2]))
    elif kind == "volume":
        res = point_volume(Path(argv[1]), tuple(int(s) for s in argv[2].split(",")))
    elif kind == "vertices":
        res = point_vertices(int(argv[1]))
    elif kind == "grid":
        res = point_grid(int(argv[1]), int(argv[2]))
    elif kind == "dask":
        res = point_dask(int(argv[1]), Path(argv[2]))
    else:
        raise SystemExit(f"unknown point {kind}")
    res["peak_rss_mb"] = _rss_mb()
    res["children_peak_rss_mb"] = _children_rss_mb()
    print("RESULT " + json.dumps(res), flush=True)
    return 0


# ----------------------------------------------------------------------------- plot
def plot(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(17, 7.5))
    # frames
    fr = results.get("frames", [])
    ax, axm = axes[0, 0], axes[1, 0]
    if fr:
        n = [r["frames"] for r in fr]
        for key, lab in [(f"{k}_s", k) for k in STAGES] + [("total_s", "total")]:
            if all(key in r for r in fr):
                ax.plot(n, [r[key] / r["frames"] for r in fr], "o-", label=lab)
        ax.legend(fontsize=7)
        axm.plot(n, [r.get("sampled_main_peak_mb", r["peak_rss_mb"]) for r in fr], "o-",
                 label="main process")
        if any(r.get("sampled_worker_peak_mb", 0) > 0 for r in fr):
            axm.plot(n, [r["sampled_worker_peak_mb"] for r in fr], "s--", label="largest worker")
            axm.plot(n, [r["sampled_total_peak_mb"] for r in fr], "^:", label="all together")
        axm.legend(fontsize=7)
    ax.set(title="movie: s per frame vs frames (wall, per stage)", xlabel="frames",
           ylabel="s / frame")
    axm.set(title="movie: peak RSS vs frames", xlabel="frames", ylabel="MB")
    # volume
    vo = results.get("volume", [])
    ax, axm = axes[0, 1], axes[1, 1]
    for fmt, mk in (("zarr", "o-"), ("tif", "s--")):
        rs = [r for r in vo if r["format"] == fmt]
        if not rs:
            continue
        gv = [r["voxels"] * 2 / 2**30 for r in rs]
        ax.plot(gv, [r["project_s"] for r in rs], mk, label=f"project ({fmt})")
        ax.plot(gv, [r["quantiles_s"] for r in rs], mk, alpha=0.5, label=f"quantiles ({fmt})")
        axm.plot(gv, [r["peak_rss_mb"] for r in rs], mk, label=f"peak RSS ({fmt})")
    if vo:
        gv = sorted({r["voxels"] * 2 / 2**30 for r in vo})
        axm.plot(gv, [g * 1024 for g in gv], ":", color="grey", label="uint16 volume")
    ax.set(title="one frame: s vs volume size", xlabel="GB (uint16)", ylabel="s",
           xscale="log", yscale="log")
    axm.set(title="one frame: peak RSS vs volume", xlabel="GB (uint16)", ylabel="MB",
            xscale="log", yscale="log")
    # vertices
    ve = results.get("vertices", [])
    ax, axm = axes[0, 2], axes[1, 2]
    if ve:
        n = [r["vertices"] for r in ve]
        for key in ("wrap_s", "align_s", "project_s"):
            ax.plot(n, [r[key] for r in ve], "o-", label=key[:-2])
        nn = np.array(n, dtype=float)
        ref = ve[0]["align_s"] * nn * np.log(nn) / (nn[0] * np.log(nn[0]))
        ax.plot(nn, ref, ":", color="grey", label="n log n (align)")
        axm.plot(n, [r["peak_rss_mb"] for r in ve], "o-", label="peak RSS")
    ax.set(title="s vs vertices", xlabel="vertices", ylabel="s", xscale="log", yscale="log")
    axm.set(title="peak RSS vs vertices", xlabel="vertices", ylabel="MB", xscale="log")
    # grid
    gr = results.get("grid", [])
    ax, axm = axes[0, 3], axes[1, 3]
    for layers in sorted({r["layers"] for r in gr}):
        rs = [r for r in gr if r["layers"] == layers]
        ax.plot([r["covered"] * layers / 1e6 for r in rs], [r["project_s"] for r in rs], "o-",
                label=f"project, {layers} layers")
        axm.plot([r["grid"] for r in rs], [r["peak_rss_mb"] for r in rs], "o-",
                 label=f"{layers} layers")
    if gr:
        ax.plot([r["covered"] / 1e6 for r in gr if r["layers"] == gr[0]["layers"]],
                [r["raster_s"] for r in gr if r["layers"] == gr[0]["layers"]], "k:",
                label="rasterize (x-axis: pixels)")
    ax.set(title="projection: s vs pixels x layers", xlabel="million samples", ylabel="s",
           xscale="log", yscale="log")
    axm.set(title="projection: peak RSS vs grid", xlabel="grid", ylabel="MB", xscale="log")
    for a in axes.ravel():
        if a.lines:
            a.legend(fontsize=7)
        a.grid(alpha=0.3)
    loads = [r.get("load", 0) for k, v in results.items() if k != "dask" for r in v]
    fig.suptitle(f"tissuecarto scaling (wall s on 2 shared cores, load average "
                 f"{min(loads, default=0):.1f}-{max(loads, default=0):.1f})")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--point":
        return _point_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes)")
    ap.add_argument("--axes", default="frames,volume,vertices,grid",
                    help="any of frames, volume, vertices, grid, dask (LocalCluster of 2 "
                         "workers against --workers 1 on the first --frames count), "
                         "bigmovie (--big-frames frames of --big-volume volumes, --workers)")
    ap.add_argument("--frames", default=None, help="e.g. 10,50,100")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--frame-vertices", type=int, default=2000,
                    help="mesh size of the frames sweep")
    ap.add_argument("--frame-grid", type=int, default=256, help="grid of the frames sweep")
    ap.add_argument("--volumes", default=None, help=f"from {','.join(VOLUME_SIZES)}")
    ap.add_argument("--formats", default="zarr,tif")
    ap.add_argument("--vertices", default=None, help="e.g. 5000,20000,100000")
    ap.add_argument("--grids", default=None, help="e.g. 256,512,1024,2048")
    ap.add_argument("--layers", default="3,5,9")
    ap.add_argument("--big-frames", type=int, default=100,
                    help="frames of the bigmovie axis (rigid, 1024 grid, 5 layers, uint16)")
    ap.add_argument("--big-volume", default="500x1000", help=f"from {','.join(VOLUME_SIZES)}")
    ap.add_argument("--big-distinct", type=int, default=4,
                    help="distinct volume files of the bigmovie (frames link to them in turn)")
    ap.add_argument("--timeout", type=float, default=1800)
    ap.add_argument("--tmp", default=None, help="folder for the data (default: a temp dir)")
    ap.add_argument("--out", default=str(HERE.parent / "docs" / "scaling.png"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    q = args.quick
    frames = [int(s) for s in (args.frames or ("5,10,20" if q else "10,50,100")).split(",")]
    volumes = (args.volumes or ("128,256" if q else ",".join(VOLUME_SIZES))).split(",")
    verts = [int(s) for s in (args.vertices or ("5000,10000" if q else
                                                "5000,20000,50000,100000")).split(",")]
    grids = [int(s) for s in (args.grids or ("256,512" if q else "256,512,1024,2048")).split(",")]
    layers = [int(s) for s in args.layers.split(",")]
    axes = args.axes.split(",")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; "
          f"disk free {shutil.disk_usage(tempfile.gettempdir()).free / 2**30:.0f} GB")
    tmp = Path(tempfile.mkdtemp(prefix="tc-scale-", dir=args.tmp))
    results: dict = {a: [] for a in axes}
    _SAVE["json"] = args.json
    try:
        if "frames" in axes:
            for n in frames:
                d = tmp / f"frames{n}"
                d.mkdir()
                g = _run_point(["genframes", str(n), str(d), str(args.frame_vertices),
                                str(args.frame_grid)], args.timeout)
                r = g and _run_point(["frames", g["toml"], str(args.workers)], args.timeout)
                shutil.rmtree(d, ignore_errors=True)
                if r:
                    results["frames"].append(r)
                    _save(results)
                    print(f"frames {n} (workers {r['workers']}): per frame "
                          + ", ".join(f"{k} {r[k + '_s'] / n:.3f} s" for k in STAGES)
                          + f"; total {r['total_s']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB; "
                          f"sampled: main {r['sampled_main_peak_mb']:.0f} MB, largest worker "
                          f"{r['sampled_worker_peak_mb']:.0f} MB, all "
                          f"{r['sampled_total_peak_mb']:.0f} MB (load {r['load']})",
                          flush=True)
        if len(results.get("frames", [])) >= 2:
            fr = results["frames"]
            nn = np.array([r["frames"] for r in fr], float)
            tt = np.array([r["total_s"] for r in fr])
            b, a = np.polyfit(nn, tt, 1)
            seg = np.diff(tt) / np.diff(nn)
            print(f"frames fit: total = {a:.1f} s + {b:.3f} s x frames (fixed start-up "
                  f"excluded); slopes between points {', '.join(f'{v:.3f}' for v in seg)} "
                  f"s/frame; last / first {seg[-1] / seg[0]:.2f}", flush=True)
        if "grid" in axes:
            for g in grids:
                for L in layers:
                    r = _run_point(["grid", str(g), str(L)], args.timeout)
                    if r:
                        results["grid"].append(r)
                        _save(results)
                        print(f"grid {g} x {L} layers: project {r['project_s']:.3f} s "
                              f"({r['project_s'] / (r['covered'] * L) * 1e9:.1f} ns a sample), "
                              f"rasterize {r['raster_s']:.3f} s, peak RSS "
                              f"{r['peak_rss_mb']:.0f} MB (load {r['load']})", flush=True)
        if "vertices" in axes:
            for n in verts:
                r = _run_point(["vertices", str(n)], args.timeout)
                if r:
                    results["vertices"].append(r)
                    _save(results)
                    print(f"vertices {r['vertices']}: wrap {r['wrap_s']:.2f} s, align "
                          f"{r['align_s']:.2f} s ({r['align_cpu_s']:.2f} s CPU, "
                          f"{r['align_controls']} controls; target's locator "
                          f"{r['align_locator_s']:.2f} s; error median / p95 / max "
                          f"{r['align_err_median_um']:.3f} / {r['align_err_p95_um']:.2f} / "
                          f"{r['align_err_max_um']:.2f} um from "
                          f"{r['align_start_err_median_um']:.2f}), project "
                          f"{r['project_s']:.2f} s, peak RSS "
                          f"{r['peak_rss_mb']:.0f} MB, volume {r['volume_shape']} (load "
                          f"{r['load']})", flush=True)
        if "volume" in axes:
            for name in volumes:
                shape = VOLUME_SIZES[name]
                for fmt in args.formats.split(","):
                    path = write_volume(shape, fmt, tmp)
                    r = _run_point(["volume", str(path), ",".join(map(str, shape))],
                                   args.timeout)
                    shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink()
                    if r:
                        results["volume"].append(r)
                        _save(results)
                        print(f"volume {shape} {fmt}: quantiles {r['quantiles_s']:.2f} s, "
                              f"project {r['project_s']:.2f} s, blocks read "
                              f"{r['blocks_read']}/{r['blocks_total']}, peak RSS "
                              f"{r['peak_rss_mb']:.0f} MB (uint16 volume "
                              f"{r['voxels'] * 2 / 2**20:.0f} MB; load {r['load']})",
                              flush=True)
        if "bigmovie" in axes:
            shape = VOLUME_SIZES[args.big_volume]
            d = tmp / "bigmovie"
            t0 = time.perf_counter()
            toml = write_big_movie(d, args.big_frames, shape, args.big_distinct)
            gen = time.perf_counter() - t0
            disk = sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
            r = _run_point(["bigmovie", str(toml), str(args.workers)], args.timeout)
            if r:
                r.update(generate_s=gen, disk_gb=disk / 2**30, volume=list(shape),
                         volume_gb=float(np.prod(shape)) * 2 / 2**30)
                results["bigmovie"].append(r)
                _save(results)
                print(f"big movie: {r['frames']} frames of {shape} uint16 "
                      f"({r['volume_gb']:.2f} GB each; {args.big_distinct} distinct files, "
                      f"{r['disk_gb']:.1f} GB on disk), --workers {r['workers']}: "
                      + ", ".join(f"{k} {r[k + '_s']:.1f} s" for k in STAGES)
                      + f"; total {r['total_s']:.0f} s; peak resident memory (sampled every "
                      f"0.1 s) of main + workers {r['sampled_total_peak_mb']:.0f} MB, main "
                      f"{r['sampled_main_peak_mb']:.0f} MB, largest worker "
                      f"{r['sampled_worker_peak_mb']:.0f} MB (ru_maxrss main "
                      f"{r['peak_rss_mb']:.0f} MB); movie.tif {r['movie_tif_gb']:.2f} GB (load "
                      f"{r['load']})", flush=True)
            shutil.rmtree(d, ignore_errors=True)
        if "dask" in axes:
            d = tmp / "dask"
            d.mkdir()
            r = _run_point(["dask", str(frames[0]), str(d)], args.timeout)
            if r:
                results["dask"].append(r)
                _save(results)
                for k, v in r.items():
                    print(f"dask {k}: {v}", flush=True)
                sr, dr = r["serial"], r["dask2"]
                print(f"dask LocalCluster(2) vs --workers 1, {r['frames']} frames: total "
                      f"{sr['total_s'] / dr['total_s']:.2f}x, wrap + project "
                      f"{sr['wrap_project_s'] / dr['wrap_project_s']:.2f}x, assemble "
                      f"{sr['assemble_s'] / max(dr['assemble_s'], 1e-9):.2f}x (load "
                      f"{r['load']})", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    plot(results, Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
