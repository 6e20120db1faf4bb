"""Where the certified fast grid overtakes the robust per-point path: the crossover behind
``dominant_map(mode="auto")`` (jaxctcr._maps.results.AUTO_ROBUST_MAX_POINTS).

    python benchmarks/mode_crossover.py [--sizes 2,3,4,6,8,11,16,23,32] [--repeat 2] [--json FILE]
    python benchmarks/mode_crossover.py --fresh cold|warm [--sizes 1,2,3,4,6,10]

For each n x n grid of the rig window (0-180 ms x 0-170 ms) both certified paths are run in this
process: the first call (compilation included, or loaded from the persistent cache) and the best
of --repeat calls after it. Prints the times side by side and the ratio robust / certified.

--fresh: each (grid, path) in a fresh process instead, timing the dominant_map call (what a CLI run
pays after its imports): "cold" with an empty compilation cache each time, "warm" with a cache the
same call filled just before. A 1 x 1 "grid" is the point (0.12, 0.085) s.
"""

import argparse
import json
import os
import platform
import time
import warnings

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--sizes", default="2,3,4,6,8,11,16,23,32")
ap.add_argument("--repeat", type=int, default=2)
ap.add_argument("--json", default=None)
ap.add_argument("--fresh", choices=("cold", "warm"), default=None)
ap.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)     # internal: MODE N
args = ap.parse_args()
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

import jaxctcr  # noqa: E402

RIG = jaxctcr.cart_pendulum()


def grid(n):
    return (np.linspace(0, 0.18, n), np.linspace(0, 0.17, n)) if n > 1 else ([0.12], [0.085])


if args.child:
    mode, n = args.child[0], int(args.child[1])
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        jaxctcr.dominant_map(RIG, *grid(n), mode=mode, progress=False)
    print(f"SECONDS {time.perf_counter() - t0}")
    raise SystemExit(0)

print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load average "
      f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")


def run(mode, n):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dm = jaxctcr.dominant_map(RIG, *grid(n), mode=mode, progress=False)
    return time.perf_counter() - t0, dm


def fresh(mode, n, cache):
    import subprocess
    import sys

    env = dict(os.environ, JAXCTCR_CACHE_DIR=cache)
    out = subprocess.run([sys.executable, __file__, "--child", mode, str(n)], env=env, capture_output=True,
                         text=True, check=True).stdout
    return float([ln for ln in out.splitlines() if ln.startswith("SECONDS ")][-1].split()[1])


if args.fresh:
    import shutil
    import tempfile

    print(f"fresh processes, {args.fresh} compilation cache; seconds of the dominant_map call")
    print(f"{'grid':>9} {'points':>7} | {'robust':>8} | {'certified':>9} | {'robust/certified':>16}")
    rows = []
    for n in (int(v) for v in args.sizes.split(",")):
        out = {"n": n, "points": n * n}
        for mode in ("robust", "certified"):
            cache = tempfile.mkdtemp(prefix="jaxctcr-crossover-")
            try:
                t = fresh(mode, n, cache)
                out[mode] = fresh(mode, n, cache) if args.fresh == "warm" else t
            finally:
                shutil.rmtree(cache, ignore_errors=True)
        out["ratio"] = out["robust"] / out["certified"]
        rows.append(out)
        print(f"{n:>4} x {n:<3} {n * n:>7} | {out['robust']:>8.2f} | {out['certified']:>9.2f} | {out['ratio']:>16.2f}",
              flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    raise SystemExit(0)

rows = []
print(f"{'grid':>9} {'points':>7} | {'robust first':>12} {'best':>8} | {'certified first':>15} {'best':>8} | "
      f"{'robust/certified':>16}")
for n in (int(v) for v in args.sizes.split(",")):
    out = {"n": n, "points": n * n}
    for mode in ("robust", "certified"):
        first, dm = run(mode, n)
        best = min(run(mode, n)[0] for _ in range(args.repeat))
        out[mode] = {"first_s": first, "best_s": best, "unknown": int(dm.n_unknown)}
    out["ratio"] = out["robust"]["best_s"] / out["certified"]["best_s"]
    rows.append(out)
    print(f"{n:>4} x {n:<3} {n * n:>7} | {out['robust']['first_s']:>12.3f} {out['robust']['best_s']:>8.3f} | "
          f"{out['certified']['first_s']:>15.3f} {out['certified']['best_s']:>8.3f} | {out['ratio']:>16.2f}",
          flush=True)
if args.json:
    with open(args.json, "w") as fh:
        json.dump(rows, fh, indent=1)
