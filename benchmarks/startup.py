"""Whole-process timings of the command line, cold (a fresh, empty compilation cache) and warm (the
same cache, second run), side by side in one run, with a verified per-point numpy loop as the
baseline of the map.

    python benchmarks/startup.py [--n 1000] [--sample 200] [--warm-runs 2] [--json FILE]
                                 [--trees DIR [DIR ...]] [--only help,error,roots,map]

With --trees, each command runs from each source tree in turn (PYTHONPATH=DIR, a cache folder
per tree), cold runs first and then the warm runs interleaved (tree A, tree B, tree A, ...), so
that a loaded machine slows both alike: e.g. `--trees /path/to/main .` compares a branch with main.

Commands (each a fresh `jaxctcr` process, wall clock from spawn to exit):
  help     jaxctcr --help
  error    jaxctcr map cart-pendulum --tau1 0:0.18:x ...   (an argument error after loading the system)
  roots    jaxctcr roots cart-pendulum --tau ... (4 rig points)
  map      jaxctcr map cart-pendulum --tau1 0:0.18:N --tau2 0:0.17:N --out FILE.h5   (the default
           mode, CTCR regions and curves, the cross-check and the HDF5 write included)

Baseline: per point, the numpy collocation matrix at N = 32 (the order at which its raw rightmost
eigenvalue agrees with the certified root to ~1e-10 on this window) and numpy.linalg.eigvals, on a
random sample of the map's points; "verified": its Re s_dom is checked against the map file's
certified value at every sampled point (max difference printed). The loop's time per point times the
map's points, divided by the whole warm map process, is the ratio.

Cold runs use a new JAXCTCR_CACHE_DIR in a temporary folder; warm runs reuse it. Nothing else is
shared between the processes (the OS file cache aside). The load average is printed: the machine
may be shared.
"""

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=1000, help="the map is n x n over 0:0.18 x 0:0.17 s")
ap.add_argument("--sample", type=int, default=200, help="points of the numpy baseline loop")
ap.add_argument("--warm-runs", type=int, default=2, help="warm runs per command (best is reported)")
ap.add_argument("--order", type=int, default=32, help="collocation order of the numpy baseline")
ap.add_argument("--json", default=None, help="write every number to this JSON file")
ap.add_argument("--trees", nargs="+", default=None, help="source trees to compare side by side (PYTHONPATH)")
ap.add_argument("--only", default=None, help="comma-separated commands to run (default all)")
args = ap.parse_args()

BIN = os.path.join(os.path.dirname(sys.executable), "jaxctcr")
CMD = [BIN] if os.path.exists(BIN) else [sys.executable, "-m", "jaxctcr.cli"]
POINTS = ["0.007 0.007", "0.054 0.048", "0.1 0.05", "0.18 0.17"]


def commands(out):
    n = args.n
    roots = ["roots", "cart-pendulum", "--json"]
    for p in POINTS:
        roots += ["--tau", *p.split()]
    return {
        "help": ["--help"],
        "error": ["map", "cart-pendulum", "--tau1", "0:0.18:x", "--tau2", "0:0.17:5", "--out", out],
        "roots": roots,
        "map": ["map", "cart-pendulum", "--tau1", f"0:0.18:{n}", "--tau2", f"0:0.17:{n}", "--out", out,
                "--overwrite", "--json"],
    }


def run(argv, cache, tree=None):
    env = dict(os.environ, JAXCTCR_CACHE_DIR=cache, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"),
               JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cmd, cwd = CMD, None
    if tree is not None:
        # `python -m` puts the working directory first on sys.path: run from the cache's folder,
        # so that the tree on PYTHONPATH is the jaxctcr imported
        env["PYTHONPATH"] = os.path.abspath(tree)
        cmd, cwd = [sys.executable, "-m", "jaxctcr.cli"], os.path.dirname(cache)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd + argv, env=env, capture_output=True, text=True, cwd=cwd)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "rc": proc.returncode, "stdout": proc.stdout, "stderr": proc.stderr[-2000:],
            "load_1min": load}


def cache_size(path):
    total = files = 0
    for root, _, names in os.walk(path):
        for f in names:
            files += 1
            total += os.path.getsize(os.path.join(root, f))
    return files, total


def compare(trees):
    """Each command from each tree, cold then warm runs interleaved; a side-by-side table."""
    work = tempfile.mkdtemp(prefix="jaxctcr-startup-")
    out = os.path.join(work, "map.h5")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or platform.platform()}, "
          f"python {platform.python_version()}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    results = {}
    for t in trees:
        env = dict(os.environ, PYTHONPATH=os.path.abspath(t))
        got = subprocess.run([sys.executable, "-c", "import jaxctcr; print(jaxctcr.__file__)"], env=env,
                             capture_output=True, text=True, cwd=work).stdout.strip()
        print(f"tree {t}: imports {got}")
    try:
        cmds = commands(out)
        only = set(args.only.split(",")) if args.only else set(cmds)
        for name, argv in cmds.items():
            if name not in only:
                continue
            expect = 2 if name == "error" else 0
            caches = {t: os.path.join(work, f"cache{i}") for i, t in enumerate(trees)}
            runs = {t: {"cold": None, "warm": []} for t in trees}
            for t in trees:
                shutil.rmtree(caches[t], ignore_errors=True)
                os.makedirs(caches[t])
                runs[t]["cold"] = run(argv, caches[t], t)
            for _ in range(max(1, args.warm_runs)):
                for t in trees:
                    runs[t]["warm"].append(run(argv, caches[t], t))
            results[name] = {}
            for t in trees:
                for r in [runs[t]["cold"], *runs[t]["warm"]]:
                    if r["rc"] != expect:
                        raise SystemExit(f"{name} ({t}): exit status {r['rc']} (expected {expect}):\n{r['stderr']}")
                best = min(runs[t]["warm"], key=lambda r: r["wall_s"])
                files, size = cache_size(caches[t])
                results[name][t] = {"cold_s": runs[t]["cold"]["wall_s"], "warm_s": best["wall_s"],
                                    "warm_all_s": [r["wall_s"] for r in runs[t]["warm"]],
                                    "cold_cpu_s": runs[t]["cold"]["cpu_s"], "warm_cpu_s": best["cpu_s"],
                                    "load_1min": [runs[t]["cold"]["load_1min"]] + [r["load_1min"] for r in runs[t]["warm"]],
                                    "cache_files": files, "cache_bytes": size}
                if name == "map":
                    results[name][t]["summary"] = json.loads(best["stdout"].strip().splitlines()[-1])
                r = results[name][t]
                print(f"  {name:6s} {t:32s} cold {r['cold_s']:7.2f} s   warm {r['warm_s']:7.2f} s "
                      f"(all {', '.join(f'{v:.2f}' for v in r['warm_all_s'])})   cpu cold {r['cold_cpu_s']:.2f} "
                      f"warm {r['warm_cpu_s']:.2f} s   load {', '.join(f'{v:.1f}' for v in r['load_1min'])}", flush=True)
        if "map" in results:
            for t in trees:
                _print_summary(f"map summary ({t})", results["map"][t]["summary"])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _finish(results)


def main():
    if args.trees:
        return compare(args.trees)
    work = tempfile.mkdtemp(prefix="jaxctcr-startup-")
    cache = os.path.join(work, "cache")
    out = os.path.join(work, "map.h5")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or platform.platform()}, "
          f"python {platform.python_version()}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"command: {' '.join(CMD)}")
    results = {}
    try:
        cmds = commands(out)
        for name, argv in cmds.items():           # cold: each command starts from an empty cache
            shutil.rmtree(cache, ignore_errors=True)
            os.makedirs(cache)
            cold = run(argv, cache)
            files, size = cache_size(cache)
            warm = [run(argv, cache) for _ in range(max(1, args.warm_runs))]
            best = min(warm, key=lambda r: r["wall_s"])
            expect = 2 if name == "error" else 0
            for r in [cold, *warm]:
                if r["rc"] != expect:
                    raise SystemExit(f"{name}: exit status {r['rc']} (expected {expect}):\n{r['stderr']}")
            results[name] = {"cold_s": cold["wall_s"], "warm_s": best["wall_s"], "cold_cpu_s": cold["cpu_s"],
                             "warm_cpu_s": best["cpu_s"], "warm_all_s": [r["wall_s"] for r in warm],
                             "cache_files": files, "cache_bytes": size}
            if name == "map":
                results[name]["summary"] = json.loads(best["stdout"].strip().splitlines()[-1])
            print(f"  {name:6s} cold {cold['wall_s']:7.2f} s   warm {best['wall_s']:7.2f} s   "
                  f"cold/warm {cold['wall_s'] / best['wall_s']:5.1f}x   (cache after the cold run: {files} files, "
                  f"{size / 2**20:.1f} MiB)", flush=True)
        base = baseline(out)
        results["baseline"] = base
        m = results["map"]
        pts = args.n * args.n
        loop = base["s_per_point"] * pts
        print(f"\nnumpy loop N = {args.order} (eigvals per point), {base['points']} random points of the map: "
              f"{base['s_per_point'] * 1e3:.2f} ms/point -> {loop:.0f} s for {pts} points; verified against the "
              f"map's certified Re s_dom: max |difference| {base['max_re_diff']:.1e}")
        print(f"map of {pts} points, whole process: warm {m['warm_s']:.2f} s ({m['warm_s'] / pts * 1e6:.2f} us/point), "
              f"cold {m['cold_s']:.2f} s; numpy loop / map: warm {loop / m['warm_s']:.0f}x, cold {loop / m['cold_s']:.0f}x")
        _print_summary("map summary", m["summary"])
        results["ratio_warm"] = loop / m["warm_s"]
        results["ratio_cold"] = loop / m["cold_s"]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    _finish(results)


def _print_summary(head, s):
    print(f"{head}: mode {s['mode']} (requested {s.get('requested_mode', s['mode'])}), "
          f"{s['uncertified_points']} unknown, {s['recomputed_points']} recomputed, "
          f"NU cross-check disagreements {s['nu_cross_check']['disagreements']}")


def _finish(results):
    """The machine and its load into the results, and the JSON file if asked for."""
    results["machine"] = {"machine": platform.machine(), "cores": os.cpu_count(),
                          "processor": platform.processor(), "load_average": os.getloadavg()}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1, default=str)


def baseline(path):
    """The numpy loop on a random sample of the map's points, checked against the map file."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import h5py
    import numpy as np

    import jaxctcr
    from jaxctcr._roots.spectral import numpy_generator_matrix

    dde = jaxctcr.as_linear_dde(jaxctcr.cart_pendulum())
    with h5py.File(path, "r") as fh:
        tau1, tau2 = fh["tau1"][()], fh["tau2"][()]
        re = fh["rightmost_re"][()]
    rng = np.random.default_rng(0)
    ii = rng.integers(0, tau1.size, args.sample)
    jj = rng.integers(0, tau2.size, args.sample)
    t0 = time.perf_counter()
    got = []
    for i, j in zip(ii, jj):
        ev = np.linalg.eigvals(numpy_generator_matrix(dde, np.array([tau1[i], tau2[j]]), args.order))
        got.append(ev.real.max())
    dt = time.perf_counter() - t0
    diff = np.abs(np.array(got) - re[ii, jj])
    return {"points": int(args.sample), "s_per_point": dt / args.sample, "max_re_diff": float(np.nanmax(diff)),
            "order": args.order}


if __name__ == "__main__":
    main()
