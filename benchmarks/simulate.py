"""Benchmark: the time-domain rig, batched over delay pairs (vmap) against a per-pair loop.

What it compares: ``jaxctcr.simulate`` on P delay pairs x D seconds at 1 kHz (the
nonlinear rig with its digital controller, a motor impulse at 1 s, the undisturbed twin run
alongside), once as ONE batched call (vmap over the pairs) and once as a Python loop of
one-pair calls. Both paths are compiled before timing (a short run each, same static shapes,
``max_delay`` shared so that the loop compiles once), then timed end to end (half the looped pairs
before the batched call, half after, against drifting load on a shared machine); the script checks
that the two agree pair by pair and prints the side-by-side table with the ratio.

The default is the issue's size, 1000 pairs x 20 s; the loop is timed on ``--loop-pairs`` of them
(50 by default) and its time for all pairs extrapolated linearly (each one-pair call does the same
work), said so in the table; ``--loop-pairs 1000`` times the full loop (about ten minutes on two
cores).

    python benchmarks/simulate.py                      # 1000 x 20 s, loop on 50 pairs
    python benchmarks/simulate.py --pairs 100 --duration 5 --loop-pairs 100
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=1000, help="delay pairs (default 1000)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    ap.add_argument("--loop-pairs", type=int, default=50,
                    help="pairs timed in the per-pair loop (default 50; the rest extrapolated)")
    ap.add_argument("--record-every", type=int, default=10,
                    help="keep every n-th sample in the time series (default 10: 1000 x 20 s x 10 ms)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.loop_pairs < 1 or args.duration <= 1.0:
        ap.error("--pairs and --loop-pairs must be >= 1 and --duration > 1 s")

    import jax
    from jaxctcr._sim.simulate import simulate

    rng = np.random.default_rng(args.seed)
    # whole milliseconds over the paper's window, the 7 ms inherent delay as the floor
    taus = np.stack([rng.integers(7, 181, args.pairs), rng.integers(7, 171, args.pairs)], axis=1) * 1e-3
    max_delay = float(taus.max())
    kw = dict(disturbances=["motor@1.0"], record_every=args.record_every, max_delay=max_delay, progress=False)
    n_loop = min(args.loop_pairs, args.pairs)

    # compile both paths (a 1 s run has the same static shapes as the timed ones)
    t0 = time.perf_counter()
    simulate(taus, 1.5, **kw)
    t_compile_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate(taus[0], 1.5, **kw)
    t_compile_one = time.perf_counter() - t0

    # Half of the looped pairs before the batched call and half after it, so that a change in the
    # machine's load during the run (a shared machine) biases the ratio less.
    singles = {}

    def loop(indices):
        t0 = time.perf_counter()
        for i in indices:
            singles[i] = simulate(taus[i], args.duration, **kw)
        return time.perf_counter() - t0

    first = list(range(0, n_loop, 2))
    second = list(range(1, n_loop, 2))
    t_loop_part = loop(first)
    t0 = time.perf_counter()
    batch = simulate(taus, args.duration, **{**kw, "progress": None})
    t_batch = time.perf_counter() - t0
    t_loop_part += loop(second)
    t_loop = t_loop_part * args.pairs / n_loop

    worst = 0.0
    for i, one in singles.items():
        worst = max(worst, float(np.max(np.abs(one.state - batch.state[i]))))
        if one.stable != batch.stable[i]:
            raise SystemExit(f"pair {taus[i]}: batched and looped runs disagree on stability")

    samples = args.pairs * round(args.duration / 1e-3)
    print(f"jaxctcr simulate: {args.pairs} delay pairs x {args.duration:g} s at 1 kHz "
          f"(nonlinear rig, digital loop, RK4 x 10 per sample, twin run for the decay rate)")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}")
    print(f"compile: batched {t_compile_batch:.1f} s, one pair {t_compile_one:.1f} s (not in the times below)")
    print()
    print(f"{'path':<28}{'pairs timed':>12}{'wall (s)':>12}{'per pair (ms)':>16}{'all pairs (s)':>16}")
    print(f"{'batched (vmap, one call)':<28}{args.pairs:>12d}{t_batch:>12.2f}{1e3 * t_batch / args.pairs:>16.2f}"
          f"{t_batch:>16.2f}")
    label = "" if n_loop == args.pairs else "  (extrapolated)"
    print(f"{'per-pair loop':<28}{n_loop:>12d}{t_loop_part:>12.2f}{1e3 * t_loop_part / n_loop:>16.2f}"
          f"{t_loop:>16.2f}{label}")
    print()
    print(f"ratio loop / batched: {t_loop / t_batch:.1f}x   "
          f"({samples / t_batch / 1e6:.2f} M pair-samples/s batched)")
    print(f"agreement over the {n_loop} looped pairs: max |state difference| = {worst:.1e}")
    print(f"stable pairs: {int(np.sum(batch.stable))} of {args.pairs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
