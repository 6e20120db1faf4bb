"""Systems that are not the rig: whole-process certified maps with an empty compilation cache and
warm, and warm per-point roots, side by side per source tree, against a numpy baseline.

    python benchmarks/any_system.py [--trees DIR [DIR ...]] [--only chain,dense8,roots] [--json FILE]

Cases (each map a fresh `jaxctcr` process, wall clock from spawn to exit, a new JAXCTCR_CACHE_DIR
per tree for the cold run, the same folder for the warm ones):
  chain    the 8-state oscillator chain (examples/feedback/oscillator_chain.json, 6 terms of degree 8):
           `map --mode certified` 100 x 100 cold, then warm; 400 x 400 first (it compiles the large
           runs' chunk sizes) and warm (0-1 s x 0-1 s)
  dense8   tests/reference_cases/dense_n8_m2.json (8 dense states, 45 terms of degree 8): certified
           60 x 54 over 0-1.3 s x 0-1.21 s without the CTCR regions (`--no-regions`), cold and warm;
           cold - warm is what compiling costs
  roots    `rightmost_roots` of 40 random rig points and of 40 points of a dense n = 20 system (warm,
           in one process per tree), against a numpy loop (collocation N = 32, numpy.linalg.eigvals)
           and, where it imports, tdcpy's `spectral_abscissa(r=-15)` on the same points

With --trees, every case runs from each source tree in turn (PYTHONPATH=DIR), the trees interleaved,
so that a loaded machine slows them alike: `--trees /path/to/old .` compares a change with its base.
The load average is printed: the machine may be shared.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--trees", nargs="+", default=[ROOT], help="source trees to compare (PYTHONPATH)")
ap.add_argument("--only", default="chain,dense8,roots", help="comma-separated cases")
ap.add_argument("--json", default=None, help="write every number to this JSON file")
ap.add_argument("--others", default=None, help="a folder with tdcpy (`pip install --no-deps --target DIR tdcpy`); "
                "without it tdcpy is used only if importable")
args = ap.parse_args()
only = set(args.only.split(","))
trees = [os.path.abspath(t) for t in args.trees]
CHAIN = os.path.join(ROOT, "jaxctcr", "_examples", "feedback", "oscillator_chain.json")
DENSE8 = os.path.join(ROOT, "tests", "reference_cases", "dense_n8_m2.json")

ROOTS_SCRIPT = r"""
import json, sys, time
import numpy as np
import jaxctcr
from jaxctcr import DelaySystem

from jaxctcr._roots.spectral import numpy_generator_matrix   # the numpy reference collocation


def numpy_rightmost(dde, tau, N=32):
    ev = np.linalg.eigvals(numpy_generator_matrix(dde, tau, N))
    return ev[np.argmax(ev.real)]

rng = np.random.default_rng(0)
rig = jaxctcr.cart_pendulum()
E = 0.3 / np.sqrt(20) * rng.normal(size=(3, 20, 20))
dense = DelaySystem(-0.5 * np.eye(20) + E[0], np.stack([-np.eye(20) + E[1], -np.eye(20) + E[2]]))
out = {}
for name, system, taus in [("rig", rig, rng.uniform(0.0, [0.18, 0.17], (40, 2))),
                           ("dense20", dense, rng.uniform(0.05, 0.6, (40, 2)))]:
    jaxctcr.rightmost_roots(system, taus, count=1)               # compile (warm afterwards)
    t0 = time.perf_counter(); r = jaxctcr.rightmost_roots(system, taus, count=1); t = time.perf_counter() - t0
    dde = jaxctcr.as_linear_dde(system)
    t0 = time.perf_counter(); ref = [numpy_rightmost(dde, tau) for tau in taus]; tb = time.perf_counter() - t0
    diff = float(np.nanmax(np.abs(np.asarray(r.roots)[:, 0].real - np.real(ref))))
    out[name] = {"ms_per_point": 1e3 * t / 40, "numpy_ms_per_point": 1e3 * tb / 40,
                 "verified": int(np.sum(r.verified)), "max_re_diff_vs_numpy": diff}
    try:
        import logging
        logging.disable(logging.WARNING)
        import tdcpy
        from tdcpy.rdde import RDDE
        A = np.stack([np.asarray(system.A0), *np.asarray(system.delayed)], axis=2)
        t0 = time.perf_counter()
        sa = []
        for tau in taus:
            try:
                sa.append(tdcpy.spectral_abscissa(RDDE(A=A, hA=np.array([0.0, *tau])), r=-15.0))
            except Exception:
                sa.append(np.nan)
        out[name]["tdcpy_ms_per_point"] = 1e3 * (time.perf_counter() - t0) / 40
        out[name]["tdcpy_max_re_diff"] = float(np.nanmax(np.abs(np.asarray(sa, dtype=float)
                                                                - np.asarray(r.roots)[:, 0].real), initial=np.nan))
        out[name]["tdcpy_answered"] = int(np.isfinite(np.asarray(sa, dtype=float)).sum())
    except ImportError:
        pass
print(json.dumps(out))
"""


def run(tree, cmd, cache):
    path = tree + (os.pathsep + os.path.abspath(args.others) if args.others else "")
    env = dict(os.environ, PYTHONPATH=path, JAXCTCR_CACHE_DIR=cache, OPENBLAS_NUM_THREADS="1")
    t0 = time.perf_counter()
    # cwd: `python -m`/`-c` put the working folder first on sys.path, ahead of PYTHONPATH
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
    wall = time.perf_counter() - t0
    if p.returncode not in (0, 1):
        sys.exit(f"{' '.join(cmd)} failed ({p.returncode}) in {tree}:\n{p.stderr[-2000:]}")
    return wall, p.stdout


def jx(*a):
    return [sys.executable, "-m", "jaxctcr.cli", *a]


results = {t: {} for t in trees}
tmp = tempfile.mkdtemp(prefix="jaxctcr-any-")
caches = {t: os.path.join(tmp, f"cache{i}") for i, t in enumerate(trees)}
out = os.path.join(tmp, "map.h5")
print(f"load average {os.getloadavg()[0]:.2f}; trees: {', '.join(trees)}", flush=True)
if "chain" in only:
    # 400 x 400 (over 2^17 points) runs on chunk sizes of its own: its first run compiles them
    for label, n in [("chain 100x100 cold", 100), ("chain 100x100 warm", 100), ("chain 400x400 first", 400),
                     ("chain 400x400 warm", 400)]:
        for t in trees:
            wall, _ = run(t, jx("map", CHAIN, "--tau1", f"0:1:{n}", "--tau2", f"0:1:{n}", "--mode", "certified",
                                "--out", out, "--overwrite"), caches[t])
            results[t][label] = wall
            print(f"{label:28s} {t}: {wall:7.2f} s", flush=True)
if "dense8" in only:
    for label in ["dense_n8_m2 60x54 cold", "dense_n8_m2 60x54 warm"]:
        for t in trees:
            wall, _ = run(t, jx("map", DENSE8, "--tau1", "0:1.3:60", "--tau2", "0:1.21:54", "--mode", "certified",
                                "--no-regions", "--out", out, "--overwrite"), caches[t])
            results[t][label] = wall
            print(f"{label:28s} {t}: {wall:7.2f} s", flush=True)
if "roots" in only:
    for t in trees:
        _, text = run(t, [sys.executable, "-c", ROOTS_SCRIPT], caches[t])
        r = json.loads(text.strip().splitlines()[-1])
        results[t]["roots"] = r
        for name, v in r.items():
            print(f"rightmost_roots 40 {name:9s} {t}: {v['ms_per_point']:7.2f} ms/pt, numpy loop "
                  f"{v['numpy_ms_per_point']:.2f} ms/pt ({v['numpy_ms_per_point'] / v['ms_per_point']:.1f}x), "
                  f"verified {v['verified']}/40, max |dRe| vs numpy {v['max_re_diff_vs_numpy']:.1e}", flush=True)
            if "tdcpy_ms_per_point" in v:
                print(f"{'':28s} tdcpy {v['tdcpy_ms_per_point']:.2f} ms/pt "
                      f"({v['tdcpy_ms_per_point'] / v['ms_per_point']:.1f}x slower), answered {v['tdcpy_answered']}/40, "
                      f"max |dRe| {v['tdcpy_max_re_diff']:.1e}", flush=True)
if len(trees) > 1:
    base, new = trees[0], trees[-1]
    print(f"\nratios {base} / {new}:")
    for k, v in results[base].items():
        if isinstance(v, float):
            print(f"  {k:28s} {v / results[new][k]:6.2f}x")
print(f"load average {os.getloadavg()[0]:.2f}")
if args.json:
    with open(args.json, "w") as fh:
        json.dump(results, fh, indent=1)
