"""Prepared check for a machine with an accelerator: correctness of the fast and certified grids
on the accelerator against the same grid on the CPU, then throughput.

    python benchmarks/gpu_check.py                 # 1000 x 1000 on the default backend (GPU)
    python benchmarks/gpu_check.py --n 40 --check-n 30   # tiny, runs anywhere (CPU smoke test)

On a GPU machine install the CUDA build of the pinned jax first, e.g.
``pip install "jax[cuda12]==$(python -c 'import jax; print(jax.__version__)')"``.

What runs where: the per-point kernels (Euler predictor + Newton continuation, the adaptive
argument-principle walks) run on the default device, or on every device of the default backend
with --mesh; the coarse-grid collocation eig runs on the CPU (LAPACK; jaxlib's CUDA eig loops
over matrices one at a time), as do the few points recomputed on the robust path.

Exit status 1 when the accelerator's result differs from the CPU's (Re(s_dom) by more than
1e-8 at any point, or NU / the certificate flags anywhere).
"""

import argparse
import json
import os
import sys
import time

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=1000, help="throughput grid n x n (rig window)")
ap.add_argument("--check-n", type=int, default=200, help="correctness grid n x n (both backends)")
ap.add_argument("--mesh", action="store_true", help="also spread the kernels over all devices")
ap.add_argument("--chunk", type=int, default=None, help="points per kernel call (default: 16384 on CPU, 262144 else)")
ap.add_argument("--json", default=None, help="write the numbers to this file")
args = ap.parse_args()
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import jax  # noqa: E402
import jaxctcr  # noqa: E402
from jaxctcr._maps.fastgrid import fast_rightmost_grid  # noqa: E402

RIG = jaxctcr.cart_pendulum()
out = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}
print(f"jax {jax.__version__}, default backend {jax.default_backend()}, devices {jax.devices()}")
accel = jax.default_backend() != "cpu"
chunk = args.chunk or (262144 if accel else 16384)
cpu_dev = jax.devices("cpu")[0]


def grid(n):
    return jaxctcr.delay_grid(2, np.linspace(0, 0.18, n), np.linspace(0, 0.17, n))[0]


# --- 1. correctness: accelerator against CPU on the same grid ---------------------------------
ok = True
pts = grid(args.check_n)
for mode in ("fast", "certified"):
    with jax.default_device(cpu_dev):
        ref = fast_rightmost_grid(RIG, pts, mode=mode, progress=False)
    got = fast_rightmost_grid(RIG, pts, mode=mode, chunk=chunk, progress=False)
    # the tracked roots (candidates): fast mode certifies nothing, so its rightmost/NU are NaN
    same_nan = bool(np.array_equal(np.isnan(got.candidates), np.isnan(ref.candidates)))
    d = float(np.nanmax(np.abs(got.candidates[..., 0].real - ref.candidates[..., 0].real))) if same_nan else np.inf
    same_nu = bool(np.array_equal(got.nu, ref.nu, equal_nan=True))
    same_ver = bool(np.array_equal(got.verified, ref.verified))
    print(f"{mode:9s} {args.check_n}x{args.check_n}: max |dRe| accelerator vs CPU {d:.2e}; NU equal {same_nu}; "
          f"verified equal {same_ver} (all verified: {bool(got.verified.all())}); recomputed "
          f"{got.info['recomputed_points']} vs {ref.info['recomputed_points']}")
    out[f"check_{mode}"] = dict(max_re_diff=d, nu_equal=same_nu, verified_equal=same_ver)
    ok &= d <= 1e-8 and same_nu and same_ver and (mode == "fast" or bool(got.verified.all()))

# --- 2. throughput -----------------------------------------------------------------------------
pts = grid(args.n)
meshes = [(None, "default device")]
if args.mesh and len(jax.devices()) > 1:
    meshes.append((jax.sharding.Mesh(np.array(jax.devices()), ("points",)), f"mesh {len(jax.devices())}"))
for mesh, label in meshes:
    for mode in ("fast", "certified"):
        t0 = time.perf_counter()
        fast_rightmost_grid(RIG, pts, mode=mode, mesh=mesh, chunk=chunk, progress=False)
        first = time.perf_counter() - t0
        best = np.inf
        for _ in range(2):
            t0 = time.perf_counter()
            fg = fast_rightmost_grid(RIG, pts, mode=mode, mesh=mesh, chunk=chunk, progress=False)
            best = min(best, time.perf_counter() - t0)
        P = args.n * args.n
        print(f"{mode:9s} {label:15s} {args.n}x{args.n}: first call {first:.2f} s, best {best:.3f} s, "
              f"{P / best / 1e3:.1f} kpt/s; stages {fg.info['timings_s']}; recomputed {fg.info['recomputed_points']}")
        out[f"{mode}_{label}"] = dict(first=first, wall=best, points=P, stages=fg.info["timings_s"],
                                      recomputed=fg.info["recomputed_points"])

if args.json:
    with open(args.json, "w") as fh:
        json.dump(out, fh, indent=1)
print("OK" if ok else "MISMATCH between the accelerator and the CPU")
sys.exit(0 if ok else 1)
