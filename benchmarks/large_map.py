"""The rig's certified map of 10^7 points through `jaxctcr map`, whole process: wall time and peak
resident memory, side by side per source tree.

    python benchmarks/large_map.py [--trees DIR [DIR ...]] [--n1 3163 --n2 3162] [--no-regions]
                                   [--json FILE]

Each run is a fresh `jaxctcr map cart-pendulum --tau1 0:0.18:N1 --tau2 0:0.17:N2` process (the
default tiles, CTCR regions and NU cross-check unless --no-regions), with one compile cache per tree
warmed by a 400 x 400 map first (over 2^17 points: the large runs' chunk sizes), so the figures
are the map's, not the compiler's. Peak memory is the child's own maximum resident set size
(`getrusage` in the child), wall time from spawn to exit. With --trees the trees alternate:
`--trees /path/to/base .` compares a change with its base.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--trees", nargs="+", default=[os.path.dirname(os.path.dirname(os.path.abspath(__file__)))],
                help="source trees to compare (PYTHONPATH)")
ap.add_argument("--n1", type=int, default=3163, help="tau1 grid points (default 3163: 10^7 points with --n2)")
ap.add_argument("--n2", type=int, default=3162, help="tau2 grid points")
ap.add_argument("--no-regions", action="store_true", help="map without the CTCR regions and cross-check")
ap.add_argument("--json", default=None, help="write every number to this JSON file")
args = ap.parse_args()
trees = [os.path.abspath(t) for t in args.trees]


# main() without arguments reads sys.argv and runs as the `jaxctcr` program does (its allocator
# settings and the kernel preload thread), unlike main(argv) called inside someone's process
CHILD = ("import resource, sys\nfrom jaxctcr.cli import main\nrc = main()\n"
         "print('peak_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\nsys.exit(rc)")


def run(tree, n1, n2, out, cache):
    """(wall seconds, the child's peak resident GB, its stdout) of one `jaxctcr map` process."""
    env = dict(os.environ, PYTHONPATH=tree, JAXCTCR_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1")
    cmd = [sys.executable, "-c", CHILD, "map", "cart-pendulum", "--tau1", f"0:0.18:{n1}",
           "--tau2", f"0:0.17:{n2}", "--out", out, "--overwrite"] + (["--no-regions"] if args.no_regions else [])
    t0 = time.perf_counter()
    # cwd: `python -c` puts the working folder first on sys.path, ahead of PYTHONPATH
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
    wall = time.perf_counter() - t0
    peak = [line.split()[1] for line in p.stderr.splitlines() if line.startswith("peak_kb ")]
    if p.returncode != 0 or not peak:
        sys.exit(f"jaxctcr map {n1} x {n2} failed ({p.returncode}) in {tree}:\n{p.stderr[-2000:]}")
    return wall, int(peak[-1]) / 1e6, p.stdout        # ru_maxrss is in KiB on Linux


tmp = tempfile.mkdtemp(prefix="jaxctcr-large-")
results = {}
print(f"load average {os.getloadavg()[0]:.2f}; {args.n1} x {args.n2} = {args.n1 * args.n2} points"
      f"{' without regions' if args.no_regions else ''}; trees: {', '.join(trees)}", flush=True)
for i, t in enumerate(trees):
    run(t, 400, 400, os.path.join(tmp, f"warm{i}.h5"), os.path.join(tmp, f"cache{i}"))
for i, t in enumerate(trees):
    wall, peak, stdout = run(t, args.n1, args.n2, os.path.join(tmp, f"map{i}.h5"), os.path.join(tmp, f"cache{i}"))
    results[t] = {"wall_s": wall, "peak_gb": peak, "report": stdout.strip().splitlines()[:1]}
    print(f"{t}: {wall:6.1f} s whole process, peak resident {peak:.2f} GB", flush=True)
if len(trees) > 1:
    base, new = results[trees[0]], results[trees[-1]]
    print(f"ratios base / new: time {base['wall_s'] / new['wall_s']:.2f}x"
          + f", peak memory {base['peak_gb'] / new['peak_gb']:.2f}x")
print(f"load average {os.getloadavg()[0]:.2f}")
if args.json:
    with open(args.json, "w") as fh:
        json.dump(results, fh, indent=1)
