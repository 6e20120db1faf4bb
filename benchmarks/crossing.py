"""CTCR on the rig's window (0-180 ms x 0-170 ms): the omega sweep, the exhaustive curves and the NU
map per grid point, with the spectral grid (certified rightmost roots, :func:`jaxctcr.rightmost_roots`)
as the baseline in the same run, and the ratios.

    python benchmarks/crossing.py [--sweep 1000000] [--n 1000] [--baseline-points 400] [--check 2000]

Every timing is taken after a warm-up call of the same shapes (compilation excluded, reported apart).
The NU map is checked against the spectral count on the baseline sample and against the
argument-principle count on ``--check`` further random grid points; a disagreement is reported.
"""

import argparse
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np

import jaxctcr
from jaxctcr._charfun.quasipoly import x64
from jaxctcr._ctcr.curves import (_affine_kernel2_batch, _residual_batch, crossing_curves, omega_bound,
                               reduce_system)
from jaxctcr._ctcr.regions import stability_map


def timed(fn, *a, repeat=3, **k):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*a, **k)
        best = min(best, time.perf_counter() - t0)
    return best, out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sweep", type=int, default=1_000_000, help="omega samples of the closed-form sweep")
    ap.add_argument("--n", type=int, default=1000, help="NU map is n x n")
    ap.add_argument("--baseline-points", type=int, default=400, help="spectral baseline sample")
    ap.add_argument("--check", type=int, default=2000, help="argument-principle check sample")
    args = ap.parse_args()
    rig = jaxctcr.cart_pendulum()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus, {platform.processor() or platform.platform()}")

    # 1. the omega sweep: closed-form kernel (law of cosines) at every omega, jit + vmap
    import jax
    import jax.numpy as jnp
    with x64():
        red = reduce_system(rig)
        arrs = red.arrays()
        G = jnp.asarray(red.group())
        w = jnp.asarray(np.linspace(0.0, omega_bound(rig), args.sweep))
        t0 = time.perf_counter()
        jax.block_until_ready(_affine_kernel2_batch(arrs, G, w))
        t_comp = time.perf_counter() - t0
        t_sweep, (g, th) = timed(lambda: jax.block_until_ready(_affine_kernel2_batch(arrs, G, w)))
        g, th = np.asarray(g), np.asarray(th)
        inside = np.flatnonzero(g >= 0)[::max(1, (g >= 0).sum() // 20000)]
        X = np.column_stack([np.asarray(w)[inside], th[inside, 0, :]])
        res, _ = (np.asarray(v) for v in _residual_batch(arrs, jnp.asarray(X), jnp.float64(1.0)))
    print(f"omega sweep, closed form, {args.sweep} omegas on [0, {omega_bound(rig):.2f}] rad/s: "
          f"{t_sweep * 1e3:.1f} ms ({t_sweep / args.sweep * 1e9:.0f} ns/omega; compile {t_comp:.1f} s); "
          f"crossing omegas {np.asarray(w)[g >= 0].min():.4f}..{np.asarray(w)[g >= 0].max():.4f}; "
          f"max relative |CE| of {inside.size} kernel points {res.max():.1e}")

    # 2. the exhaustive curves of the window
    t0 = time.perf_counter()
    crossing_curves(rig, jaxctcr.PAPER_WINDOW)
    t_comp = time.perf_counter() - t0
    t_curves, cc = timed(crossing_curves, rig, jaxctcr.PAPER_WINDOW)
    om, tau, rt, ker, deg = cc.points()
    print(f"crossing_curves(rig, paper window): {t_curves:.3f} s (first call {t_comp:.1f} s): "
          f"crossing set {cc.crossing_frequencies.round(4).tolist()} rad/s, {len(cc.curves)} curves, "
          f"{om.size} points, max residual {max(c.residual.max() for c in cc.curves):.1e}, {int(deg.sum())} degenerate")

    # 3. the NU map per grid point
    g1, g2 = np.linspace(0, 0.18, args.n), np.linspace(0, 0.17, args.n)
    t0 = time.perf_counter()
    stability_map(rig, g1, g2)
    t_comp = time.perf_counter() - t0
    t_map, sm = timed(stability_map, rig, g1, g2, repeat=2)
    npts = g1.size * g2.size
    print(f"stability_map {args.n}x{args.n} = {npts} points: {t_map:.3f} s = {t_map / npts * 1e9:.0f} ns/point "
          f"(first call {t_comp:.1f} s); {sm.crossings} path crossings, {sm.unresolved} unresolved; "
          f"stable fraction {sm.stable.mean():.4f}")

    # 4. the baseline: the certified spectral grid, per point, on a random sample of the same grid
    rng = np.random.default_rng(0)
    idx = np.column_stack([rng.integers(0, g1.size, args.baseline_points), rng.integers(0, g2.size, args.baseline_points)])
    pts = np.column_stack([g1[idx[:, 0]], g2[idx[:, 1]]])
    jaxctcr.rightmost_roots(rig, pts[:64], progress=False)
    t_spec, rr = timed(jaxctcr.rightmost_roots, rig, pts, progress=False, repeat=1)
    t_spec /= len(pts)
    near = np.abs(rr.roots[:, 0].real) < 1e-7
    mism = int(np.sum((rr.nu != sm.nu[idx[:, 0], idx[:, 1]]) & ~near))
    print(f"baseline rightmost_roots (certified spectral NU), {len(pts)} points: {t_spec * 1e3:.3f} ms/point; "
          f"NU mismatches vs CTCR: {mism}")
    print(f"ratio spectral/CTCR per grid point: {t_spec / (t_map / npts):.0f}x")

    # 5. more agreement: the argument-principle count on further points
    idx = np.column_stack([rng.integers(0, g1.size, args.check), rng.integers(0, g2.size, args.check)])
    pts = np.column_stack([g1[idx[:, 0]], g2[idx[:, 1]]])
    t_ap, ap = timed(jaxctcr.count_right_roots, rig, pts, repeat=1)
    mism = int(np.sum((ap != sm.nu[idx[:, 0], idx[:, 1]]) & (ap >= 0)))
    print(f"argument-principle count, {len(pts)} points: {t_ap / len(pts) * 1e3:.3f} ms/point; NU mismatches vs CTCR: "
          f"{mism} of {int(np.sum(ap >= 0))} certified counts ({int(np.sum(ap < 0))} uncertified: a root on the line)")
    print(f"ratio argument-principle/CTCR per grid point: {(t_ap / len(pts)) / (t_map / npts):.0f}x")


if __name__ == "__main__":
    main()
