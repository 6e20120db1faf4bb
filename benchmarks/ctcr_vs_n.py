"""CTCR cost against the number of states n, on the matrices (no determinant expansion) beside the
quasi-polynomial expansion path where it still runs (n <= 10 here: 23 s of expansion at n = 12),
in one run: crossing_curves of a window and the NU map of a grid (stability_map, which reuses the
traced kernel curves of the same system), dense random two-delay systems and the built-in platoon.

    .venv/bin/python benchmarks/ctcr_vs_n.py [--sizes 4 8 16 32] [--grid 41] [--platoon 10]

Prints per size and path: the crossing set + kernel curves + offspring in the window (curves),
the NU map (map), the number of curve points, and that the two paths' NU maps are identical where
both ran; then the fitted growth exponent (slope of log cost against log n) of the matrix path.
Timings are whole calls in one warm process (both paths are compiled first on another system of
the first size; the curve caches are cleared before every timed call; the map reuses the curves
traced by the crossing_curves call just before it, as a user's session would).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import jaxctcr
from jaxctcr import DelaySystem


def dense(n, seed=0):
    """x' = A0 x + A1 x(t - tau1) + A2 x(t - tau2) with A0 = -0.5 I + E0, A_j = -I + E_j, E dense
    N(0, 0.3^2/n): stable at zero delay (eigenvalues near -2.5), losing stability inside the window
    (each mode is near x' = -0.5 x - x(t - tau1) - x(t - tau2), which has crossing curves)."""
    rng = np.random.default_rng(seed)
    E = 0.3 / np.sqrt(n) * rng.normal(size=(3, n, n))
    return DelaySystem(-0.5 * np.eye(n) + E[0], np.stack([-np.eye(n) + E[1], -np.eye(n) + E[2]]))


def run(system, window, grid, method):
    from jaxctcr import _cross_loops, _cross_set

    _cross_loops._LOOP_CACHE.clear()       # every timed call traces its curves itself
    _cross_set._SET_CACHE.clear()
    t0 = time.perf_counter()
    c = jaxctcr.crossing_curves(system, window, method=method)
    t1 = time.perf_counter()
    g = [np.linspace(lo, hi, grid) for lo, hi in window]
    smap = jaxctcr.stability_map(system, g[0], g[1], method=method)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, sum(len(k) for k in c.curves), smap.nu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--grid", type=int, default=41)
    ap.add_argument("--window", type=float, default=2.0)
    ap.add_argument("--platoon", type=int, default=10, help="followers of the platoon example (0: skip)")
    args = ap.parse_args()
    win = [(0.0, args.window), (0.0, args.window)]
    print(f"machine: {os.cpu_count()} cores; window {win} s; NU grid {args.grid} x {args.grid}")
    print(f"{'system':>14} {'path':>8} {'curves s':>9} {'map s':>8} {'points':>7}  check")
    rows = []
    first = True
    for n in args.sizes:
        sysm = dense(n)
        if first:                                # compile once, on another system
            run(dense(n, seed=99), win, 5, "matrix")
            run(DelaySystem(dense(n, seed=99).A0, dense(n, seed=99).delayed), win, 5, "general")
            first = False
        tc, tm, pts, nu_m = run(sysm, win, args.grid, "matrix")
        check = ""
        if n <= 10:
            tcq, tmq, ptsq, nu_q = run(DelaySystem(sysm.A0, sysm.delayed), win, args.grid, "general")
            print(f"{'dense n=%d' % n:>14} {'qp':>8} {tcq:9.1f} {tmq:8.1f} {ptsq:7d}")
            check = "NU maps identical" if np.array_equal(nu_m, nu_q) else "NU MAPS DIFFER"
        print(f"{'dense n=%d' % n:>14} {'matrix':>8} {tc:9.1f} {tm:8.1f} {pts:7d}  {check}  NU max {int(nu_m.max())}",
              flush=True)
        rows.append((n, tc, tm))
    if args.platoon:
        sysp = jaxctcr.platoon(args.platoon)
        tc, tm, pts, nu = run(sysp, [(0.0, 1.5), (0.0, 1.5)], args.grid, "auto")
        print(f"{'platoon n=%d' % sysp.n_states:>14} {'matrix':>8} {tc:9.1f} {tm:8.1f} {pts:7d}  NU max {int(nu.max())}")
    if len(rows) >= 2:
        n, tc, tm = (np.array(v, dtype=float) for v in zip(*rows))
        for name, t in (("curves", tc), ("map", tm)):
            slope = np.polyfit(np.log(n), np.log(t), 1)[0]
            print(f"growth exponent ({name}, matrix path): {slope:.2f}")


if __name__ == "__main__":
    main()
