"""The drift measurement's cost and accuracy on a map pair with a known non-uniform field.

``tissuecarto.synthetic.drift_pairs.sheared_pair`` (256 x 256 px, 2 channels, as the report's
two layers off the surface; the slide grows from 2 px to ``--top`` px along the map, with a
periodic cut and ragged edges) is measured by :func:`tissuecarto.image.drift.image_drift`
with the report's options (32-px patches, step 16) with the refinement (the default) and
without it (the coarse-to-fine patches alone, as before issue 21's refinement). Printed:
the median time per pair over ``--repeat`` runs, their ratio, and the reported median /
p95 / robust max against the true field's median / p95 / p99 over the map, with the share of
the map measured. The truth movies' figures come from ``benchmarks/bench_truth.py``.

Usage: ``python benchmarks/bench_drift.py [--repeat 7] [--top 48]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from tissuecarto.image.drift import image_drift
from tissuecarto.synthetic.drift_pairs import sheared_pair


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--top", type=float, default=48.0)
    args = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f}", flush=True)
    a, b, true, mask = sheared_pair(256, 256, top=args.top)
    length = np.hypot(*true)[mask]
    t_med, t_p95, t_p99 = np.percentile(length, [50, 95, 99])
    print(f"true field: median {t_med:.2f}, p95 {t_p95:.2f}, p99 {t_p99:.2f} px")
    times = {}
    for refine in (False, True):
        ts = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            d = image_drift(a, b, patch=32, step=16, refine=refine)
            ts.append(time.perf_counter() - t0)
        times[refine] = float(np.median(ts))
        tol = lambda x: max(0.5, 0.15 * x)
        print(f"refine={refine!s:5}: {1000 * times[refine]:6.0f} ms/pair; median {d.median:6.2f}"
              f" ({'ok' if abs(d.median - t_med) <= tol(t_med) else 'OFF'}), p95 {d.p95:6.2f},"
              f" robust max {d.max:6.2f} ({'ok' if abs(d.max - t_p99) <= tol(t_p99) else 'OFF'})"
              f", patch max {d.patch_max:6.2f}; measured {d.measured_share:.2f} of the map, "
              f"matched {d.matched_share:.2f}, reliable {d.reliable}", flush=True)
    print(f"cost ratio refined / coarse only: {times[True] / times[False]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
