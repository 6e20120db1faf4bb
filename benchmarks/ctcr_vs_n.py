"""CTCR cost against the number of states n, on the matrices (no determinant expansion) beside the
quasi-polynomial expansion path where it still runs (n <= 10 here: 23 s of expansion at n = 12),
in one run: crossing_curves of a window and the NU map of a grid (stability_map, which reuses the
traced kernel curves of the same system), dense random two-delay systems and the built-in platoon.

    .venv/bin/python benchmarks/ctcr_vs_n.py [--sizes 4 8 16 32] [--grid 41] [--platoon 10]
        [--save FILE.npz] [--sigma 400]
    .venv/bin/python benchmarks/ctcr_vs_n.py --compare A.npz B.npz     # two trees' saved runs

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


def clear_caches():
    """Every timed crossing_curves call traces its curves itself (the caches of whichever tree runs)."""
    from jaxctcr._ctcr import loops as _cross_loops
    from jaxctcr._ctcr import offspring as _cross_offspring
    from jaxctcr._ctcr import crossing_set as _cross_set

    _cross_loops._LOOP_CACHE.clear()
    _cross_set._SET_CACHE.clear()
    for name in ("_PIECES_CACHE", "_FINAL_CACHE", "_MIDPOINTS"):
        getattr(_cross_offspring, name, {}).clear()
    getattr(_cross_set, "_FULL_SET_CACHE", {}).clear()
    getattr(_cross_set, "_INTERVALS_CACHE", {}).clear()


def dense3(n, seed=0):
    """Three delays: A0 = -0.5 I + E0, A1 = -I + E1, A2 = -0.7 I + E2, A3 = -0.4 I + E3."""
    rng = np.random.default_rng(seed)
    E = 0.3 / np.sqrt(n) * rng.normal(size=(4, n, n))
    return DelaySystem(-0.5 * np.eye(n) + E[0], np.stack([-np.eye(n) + E[1], -0.7 * np.eye(n) + E[2],
                                                          -0.4 * np.eye(n) + E[3]]))


def run(system, window, grid, method, fix=None):
    clear_caches()
    t0 = time.perf_counter()
    c = jaxctcr.crossing_curves(system, window, method=method, fix=fix)
    t1 = time.perf_counter()
    g = [np.linspace(lo, hi, grid) for lo, hi in window]
    smap = jaxctcr.stability_map(system, g[0], g[1], method=method, fix=fix)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, sum(len(k) for k in c.curves), smap.nu, c


def sigma_rel(system, omega, tau):
    """Independent numpy: sigma_min(Delta(i omega; tau)) / (omega + ||A0|| + sum ||A_j||)."""
    A0, A = np.asarray(system.A0), np.asarray(system.delayed)
    base = np.linalg.norm(A0, 2) + sum(np.linalg.norm(a, 2) for a in A)
    out = []
    for w, t in zip(omega, tau):
        s = 1j * w
        D = s * np.eye(A0.shape[0]) - A0 - sum(a * np.exp(-s * tj) for a, tj in zip(A, t))
        out.append(np.linalg.svd(D, compute_uv=False)[-1] / (w + base))
    return np.array(out)


def curve_arrays(c):
    if not c.curves:
        return np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2), np.int8), np.zeros(0, bool)
    return (np.concatenate([k.omega for k in c.curves]), np.concatenate([k.tau for k in c.curves]),
            np.concatenate([k.rt for k in c.curves]), np.concatenate([k.degenerate for k in c.curves]))


def _to_polylines(ta, tb, lens_b):
    """Largest distance from the points ta to the polylines tb (curves of lengths lens_b, points
    concatenated): the nearest vertices first, then the segments at them."""
    from scipy.spatial import cKDTree

    ends = np.cumsum(lens_b)
    starts = ends - lens_b
    curve = np.repeat(np.arange(lens_b.size), lens_b)
    k = min(8, tb.shape[0])
    _, idx = cKDTree(tb).query(ta, k=k)
    idx = idx.reshape(ta.shape[0], k)
    best = np.full(ta.shape[0], np.inf)
    for col in range(k):
        v = idx[:, col]
        for nb in (v - 1, v + 1):
            same = (nb >= 0) & (nb < tb.shape[0])
            nbc = np.clip(nb, 0, tb.shape[0] - 1)
            same &= curve[nbc] == curve[v]
            a, b = tb[v], np.where(same[:, None], tb[nbc], tb[v])
            e = b - a
            t = np.clip(np.sum((ta - a) * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0, 1)
            best = np.minimum(best, np.linalg.norm(ta - a - t[:, None] * e, axis=1))
    return best.max()


def compare(fa, fb):
    """NU maps equal? Curve point sets: the largest distance (s) from a point of one run to the other
    run's polylines (to its nearest point where the file has no curve lengths)."""
    from scipy.spatial import cKDTree

    A, B = np.load(fa), np.load(fb)
    for key in sorted(k for k in A.files if k.startswith("nu_")):
        name = key[3:]
        same = key in B.files and np.array_equal(A[key], B[key])
        line = f"{name:>14}: NU maps {'identical' if same else 'DIFFER'}"
        if "tau_" + name in B.files:
            ta, tb = A["tau_" + name], B["tau_" + name]
            if ta.size and tb.size:
                if "len_" + name in A.files and "len_" + name in B.files:
                    d_ab = _to_polylines(ta, tb, B["len_" + name])
                    d_ba = _to_polylines(tb, ta, A["len_" + name])
                    what = "polylines"
                else:
                    d_ab = cKDTree(tb).query(ta)[0].max()
                    d_ba = cKDTree(ta).query(tb)[0].max()
                    what = "nearest point"
                line += (f"; points {ta.shape[0]} / {tb.shape[0]}, max distance to the other run's {what} "
                         f"{d_ab:.2e} / {d_ba:.2e} s")
        print(line)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="*", default=[4, 8, 16, 32])
    ap.add_argument("--grid", type=int, default=41)
    ap.add_argument("--window", type=float, default=2.0)
    ap.add_argument("--platoon", type=int, default=10, help="followers of the platoon example (0: skip)")
    ap.add_argument("--three", type=int, nargs="*", default=[],
                    help="sizes of three-delay systems (dense3) mapped as the 2-D slice tau3 = 0.4 s")
    ap.add_argument("--save", default=None, help="write NU maps and curve points to this .npz")
    ap.add_argument("--sigma", type=int, default=400, help="curve points checked by an independent SVD")
    ap.add_argument("--compare", nargs=2, default=None, metavar=("A", "B"))
    ap.add_argument("--no-warmup", action="store_true",
                    help="skip the untimed first run on another system (compilation then counts in the first size)")
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
        return
    saved = {}
    win = [(0.0, args.window), (0.0, args.window)]
    print(f"jaxctcr from {os.path.dirname(jaxctcr.__file__)}")
    print(f"machine: {os.cpu_count()} cores; window {win} s; NU grid {args.grid} x {args.grid}")
    print(f"{'system':>14} {'path':>8} {'curves s':>9} {'map s':>8} {'points':>7}  check")
    rows = []
    first = True
    for n in args.sizes:
        sysm = dense(n)
        if first and not args.no_warmup:         # compile once, on another system
            run(dense(n, seed=99), win, 5, "matrix")
            if n <= 10:
                run(DelaySystem(dense(n, seed=99).A0, dense(n, seed=99).delayed), win, 5, "general")
            first = False
        load = os.getloadavg()[0]
        tc, tm, pts, nu_m, cm = run(sysm, win, args.grid, "matrix")
        check = ""
        if n <= 10:
            tcq, tmq, ptsq, nu_q, _ = run(DelaySystem(sysm.A0, sysm.delayed), win, args.grid, "general")
            print(f"{'dense n=%d' % n:>14} {'qp':>8} {tcq:9.1f} {tmq:8.1f} {ptsq:7d}")
            check = "NU maps identical" if np.array_equal(nu_m, nu_q) else "NU MAPS DIFFER"
        om, tau, rt, deg = curve_arrays(cm)
        if args.sigma and om.size:
            sel = np.flatnonzero(~deg)
            sel = sel[np.linspace(0, sel.size - 1, min(args.sigma, sel.size)).astype(int)] if sel.size else sel
            check += f"  max sigma_rel {sigma_rel(sysm, om[sel], tau[sel]).max():.1e} ({sel.size} pts)"
        saved[f"nu_dense{n}"], saved[f"tau_dense{n}"], saved[f"rt_dense{n}"] = nu_m, tau, rt
        saved[f"len_dense{n}"] = np.array([len(k) for k in cm.curves], dtype=np.int64)
        print(f"{'dense n=%d' % n:>14} {'matrix':>8} {tc:9.1f} {tm:8.1f} {pts:7d}  NU max {int(nu_m.max())}  "
              f"load {load:.1f}  {check}", flush=True)
        rows.append((n, tc, tm))
    for n in args.three:
        s3 = dense3(n)
        load = os.getloadavg()[0]
        tc, tm, pts, nu3, c3 = run(s3, win, args.grid, "matrix", fix={3: 0.4})
        check = ""
        if n <= 10:
            _, _, _, nu3q, _ = run(DelaySystem(s3.A0, s3.delayed), win, args.grid, "general", fix={3: 0.4})
            check = "  NU maps identical" if np.array_equal(nu3, nu3q) else "  NU MAPS DIFFER"
        om, tau, rt, deg = curve_arrays(c3)
        if args.sigma and om.size:
            sel = np.flatnonzero(~deg)
            sel = sel[np.linspace(0, sel.size - 1, min(args.sigma, sel.size)).astype(int)] if sel.size else sel
            check += f"  max sigma_rel {sigma_rel(s3, om[sel], tau[sel]).max():.1e} ({sel.size} pts)"
        saved[f"nu_three{n}"], saved[f"tau_three{n}"] = nu3, tau[:, :2]
        saved[f"len_three{n}"] = np.array([len(k) for k in c3.curves], dtype=np.int64)
        print(f"{'3 delays n=%d' % n:>14} {'matrix':>8} {tc:9.1f} {tm:8.1f} {pts:7d}  NU max {int(nu3.max())}  "
              f"load {load:.1f}  {check}", flush=True)
    if args.platoon:
        sysp = jaxctcr.platoon(args.platoon)
        load = os.getloadavg()[0]
        tc, tm, pts, nu, cp = run(sysp, [(0.0, 1.5), (0.0, 1.5)], args.grid, "auto")
        saved[f"nu_platoon{args.platoon}"], saved[f"tau_platoon{args.platoon}"] = nu, curve_arrays(cp)[1]
        saved[f"len_platoon{args.platoon}"] = np.array([len(k) for k in cp.curves], dtype=np.int64)
        print(f"{'platoon n=%d' % sysp.n_states:>14} {'matrix':>8} {tc:9.1f} {tm:8.1f} {pts:7d}  NU max {int(nu.max())}"
              f"  load {load:.1f}", flush=True)
    if len(rows) >= 2:
        n, tc, tm = (np.array(v, dtype=float) for v in zip(*rows))
        for name, t in (("curves", tc), ("map", tm)):
            slope = np.polyfit(np.log(n), np.log(t), 1)[0]
            print(f"growth exponent ({name}, matrix path): {slope:.2f}")
    if args.save:
        np.savez_compressed(args.save, **saved)


if __name__ == "__main__":
    main()
