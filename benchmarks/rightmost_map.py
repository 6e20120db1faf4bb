"""Per-point cost of jaxctcr's rightmost-root engine against a per-point numpy/LAPACK loop at the
same verified accuracy, side by side in one run, on the rig's window (0-180 ms x 0-170 ms).

Baseline: for each point, build the collocation matrix with numpy at N = 32 (the order at which
raw eigenvalues reach ~1e-9 on this window) and call numpy.linalg.eigvals; its rightmost
eigenvalue is compared with the engine's certified, Newton-polished root.

    python benchmarks/rightmost_map.py [--n 40] [--baseline-points 300]
"""

import argparse
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np

import jaxctcr
from jaxctcr._roots.spectral import numpy_generator_matrix


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=40, help="grid is n x n")
    ap.add_argument("--baseline-points", type=int, default=300)
    ap.add_argument("--order", type=int, default=32, help="baseline collocation order")
    args = ap.parse_args()
    rig = jaxctcr.cart_pendulum()
    dde = jaxctcr.as_linear_dde(rig)
    g1, g2 = np.linspace(0, 0.18, args.n), np.linspace(0, 0.17, args.n)
    pts = np.stack(np.meshgrid(g1, g2, indexing="ij"), -1).reshape(-1, 2)

    jaxctcr.rightmost_roots(rig, pts[:64])            # compile
    t0 = time.perf_counter()
    res = jaxctcr.rightmost_roots(rig, pts, progress=False)
    t_engine = (time.perf_counter() - t0) / len(pts)

    rng = np.random.default_rng(0)
    sample = rng.choice(len(pts), size=min(args.baseline_points, len(pts)), replace=False)
    t0 = time.perf_counter()
    base = []
    for i in sample:
        ev = np.linalg.eigvals(numpy_generator_matrix(dde, pts[i], args.order))
        base.append(ev[np.argmax(ev.real)])
    t_base = (time.perf_counter() - t0) / len(sample)
    base = np.array(base)
    err = np.abs(base.real - res.roots[sample, 0].real)

    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus, {platform.processor() or platform.platform()}")
    print(f"grid {args.n}x{args.n} = {len(pts)} points of the rig window; certified: {res.verified.mean():.4f}; "
          f"orders used: {sorted(set(res.order.tolist()))}")
    print(f"engine (collocation N=16+ ladder, Newton polish, argument-principle certificate): "
          f"{t_engine * 1e3:.3f} ms/point")
    print(f"numpy loop (N={args.order} eigvals, no certificate), {len(sample)} points: {t_base * 1e3:.3f} ms/point")
    print(f"ratio numpy/engine: {t_base / t_engine:.2f}x")
    print(f"max |Re difference| engine vs numpy N={args.order}: {err.max():.2e} (median {np.median(err):.1e})")


if __name__ == "__main__":
    main()
