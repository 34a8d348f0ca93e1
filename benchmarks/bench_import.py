"""Start-up time of ``import tissuecarto`` and ``tissuecarto --help``, in fresh interpreters.

Each case is run ``--repeats`` times as a new process (``python -c ...``, the CLI through
``python -m tissuecarto --help``, which is what the console script runs); prints the median
wall time and CPU time of each, absolute and minus the median of a bare ``python -c pass`` (the
interpreter's own start), alternating the cases so that a changing machine load hits them
alike. The load average is printed alongside, since other jobs share the CPUs. The target
(issue 13) is <= 0.15 s for each, absolute.

Two settings: with compiled bytecode cached (as after ``pip install``, which compiles the
package; here the cache goes to a temporary ``PYTHONPYCACHEPREFIX`` after one warm-up run),
and without (``PYTHONDONTWRITEBYTECODE=1`` and no cache: every start compiles the sources,
as in a checkout run with that variable set).

Usage::

    python benchmarks/bench_import.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

CASES = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "import tissuecarto": [sys.executable, "-c", "import tissuecarto"],
    "tissuecarto --help": [sys.executable, "-m", "tissuecarto", "--help"],
    "import tissuecarto; tissuecarto.Mesh": [sys.executable, "-c",
                                             "import tissuecarto; tissuecarto.Mesh"],
}


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _median_times(repeats: int, env: dict) -> tuple[dict[str, float], dict[str, float]]:
    """Median wall and CPU (user + system) seconds of each case."""
    wall: dict[str, list[float]] = {k: [] for k in CASES}
    cpu: dict[str, list[float]] = {k: [] for k in CASES}
    for _ in range(repeats):
        for name, cmd in CASES.items():
            c0, t0 = _cpu(), time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(_cpu() - c0)
    return ({k: statistics.median(t) for k, t in wall.items()},
            {k: statistics.median(t) for k, t in cpu.items()})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        cached = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        cached["PYTHONPYCACHEPREFIX"] = cache
        for cmd in CASES.values():  # warm-up: write the bytecode cache
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=cached)
        with_cache = _median_times(args.repeats, cached)
    uncached = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    uncached.pop("PYTHONPYCACHEPREFIX", None)
    without = _median_times(args.repeats, uncached)
    print(f"{args.repeats} fresh interpreters per case, {sys.executable}; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; seconds, medians (wall, and the "
          f"process's CPU time, less sensitive to the load)")
    bare = "python -c pass"
    for title, (wall, cpu) in (("bytecode cached", with_cache),
                               ("no bytecode cache", without)):
        print(f"\n{title}")
        print(f"{'case':40s} {'wall':>8s} {'- bare':>8s} {'cpu':>8s} {'- bare':>8s}")
        for name in CASES:
            print(f"{name:40s} {wall[name]:8.3f} {wall[name] - wall[bare]:8.3f} "
                  f"{cpu[name]:8.3f} {cpu[name] - cpu[bare]:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
