"""Cost against the number of states n: the matrix path (det Delta by LU, no expansion) beside the
quasi-polynomial expansion where it still runs, and a plain numpy loop (collocation N = 24 +
Newton on det via LU, no certificate), in one run. Dense random two-delay systems.

    .venv/bin/python benchmarks/matrix_path.py [--sizes 4 8 16 32 50] [--points 4] [--map 10]

Prints per size: the expansion (to_quasi_polynomial) time, certified rightmost_roots per point
(all points in one batched call), the certificate walk per point (count_right_roots on Re s = 0),
with ``--map G`` a certified dominant_map of a G x G grid of (0.05, 0.5)^2 s per point (after the
same call once: compilation excluded; ``--map-cold``: the first call, compilation included; wall
and CPU time; ``--skip-roots``: the map only; ``--save FILE.npz``: its roots, to compare trees), the numpy
loop per point, the machine's load, and the fitted growth exponent of each (slope of log cost
against log n, over the sizes on the matrix path, n >= 7).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import jaxctcr  # noqa: E402
from jaxctcr import DelaySystem  # noqa: E402


def dense(n, seed=0):
    rng = np.random.default_rng(seed)
    return DelaySystem(rng.normal(size=(n, n)) / np.sqrt(n) - 1.5 * np.eye(n),
                       0.5 / np.sqrt(n) * rng.normal(size=(2, n, n)))


def numpy_loop(sysm, taus, N=24):
    from test_certified import _numpy_rightmost
    return [_numpy_rightmost(sysm.A0, sysm.delayed, t, N=N)[0] for t in taus]


def timed(fn, *a, **k):
    t = time.perf_counter()
    out = fn(*a, **k)
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--points", type=int, default=4)
    ap.add_argument("--map", type=int, default=0, help="G: also time a certified G x G dominant_map")
    ap.add_argument("--map-cold", action="store_true",
                    help="time the map's first call (compilation included) instead of a second one")
    ap.add_argument("--skip-roots", action="store_true", help="time only the map (no roots, walk or numpy loop)")
    ap.add_argument("--save", default=None, help="write the map's rightmost roots and verified flags to this .npz")
    ap.add_argument("--numpy-max", type=int, default=50, help="skip the numpy loop above this n")
    args = ap.parse_args()
    print(f"load {os.getloadavg()}", flush=True)
    rows = []
    for n in args.sizes:
        sysm = dense(n)
        taus = np.random.default_rng(n).uniform(0.05, 0.5, (args.points, 2))
        exp_t = np.nan
        if n <= jaxctcr._core.system.max_expansion_states():
            exp_t, _ = timed(jaxctcr.to_quasi_polynomial, DelaySystem(sysm.A0, sysm.delayed))
        t_roots = t_walk = np.nan
        r = None
        if not args.skip_roots:
            jaxctcr.rightmost_roots(sysm, taus[:1])                     # compile
            t_roots, r = timed(jaxctcr.rightmost_roots, sysm, taus)
            jaxctcr.count_right_roots(sysm, taus[:1], 0.0)
            t_walk, _ = timed(jaxctcr.count_right_roots, sysm, taus, 0.0)
        t_map, map_ok = np.nan, ""
        if args.map:
            import warnings
            g = np.linspace(0.05, 0.5, args.map)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                if not args.map_cold:
                    jaxctcr.dominant_map(sysm, g, g, mode="certified", progress=False)   # compile
                cpu = time.process_time()
                t_map, d = timed(jaxctcr.dominant_map, sysm, g, g, mode="certified", progress=False)
                cpu = time.process_time() - cpu
            print(f"n = {n}: certified {args.map} x {args.map} dominant_map {t_map:.1f} s wall, {cpu:.1f} s CPU "
                  f"({'compilation included' if args.map_cold else 'after a first call'}), "
                  f"{int(d.verified.sum())}/{d.verified.size} certified, load {os.getloadavg()[0]:.1f}", flush=True)
            if args.save:
                np.savez(args.save, rightmost=d.rightmost, verified=d.verified, order=d.order)
            t_map /= args.map ** 2
            map_ok = f" ({int(d.verified.sum())}/{d.verified.size} certified)"
        if args.skip_roots:
            continue
        if n <= args.numpy_max:
            t_np, ref = timed(numpy_loop, sysm, taus)
            err = float(np.max(np.abs(np.array(ref).real - r.roots[:, 0].real)))
        else:
            t_np, err = np.nan, np.nan
        rows.append((n, exp_t, t_roots / args.points, t_walk / args.points, t_np / args.points, err,
                     bool(r.verified.all()), t_map))
        print(f"n = {n:3d}: expansion {exp_t:8.3f} s | certified roots {1e3 * rows[-1][2]:9.1f} ms/pt "
              f"(verified {rows[-1][6]}) | walk {1e3 * rows[-1][3]:9.1f} ms/pt | map "
              f"{1e3 * t_map:9.1f} ms/pt{map_ok} | numpy loop "
              f"{1e3 * rows[-1][4]:9.1f} ms/pt (no certificate) | ratio roots/numpy "
              f"{rows[-1][2] / rows[-1][4]:.2f} | max |dRe| {err:.1e} | load {os.getloadavg()[0]:.1f}",
              flush=True)
    ns = np.array([r[0] for r in rows], dtype=float)
    for name, col in (("certified roots", 2), ("walk", 3), ("map", 7), ("numpy loop", 4), ("expansion", 1)):
        y = np.array([r[col] for r in rows], dtype=float)
        ok = np.isfinite(y) & (y > 0) & ((ns >= 7) | (col in (1, 4)))
        if ok.sum() >= 2:
            slope = np.polyfit(np.log(ns[ok]), np.log(y[ok]), 1)[0]
            print(f"growth exponent ({name}): {slope:.2f}")


if __name__ == "__main__":
    main()
