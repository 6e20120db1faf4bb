"""A million-point rightmost-root map of the rig window, fast and certified, side by side with
the robust per-point path, a per-point numpy/LAPACK loop and (where installed) tdcpy and qpmr.

    python benchmarks/fast_map.py [--n 1000] [--sample 10000] [--devices 2] [--others DIR]
                                  [--quick] [--json FILE]

--devices D    also run with mesh= over D host CPU devices (sets XLA_FLAGS before jax starts).
--others DIR   a folder with tdcpy and qpmr (e.g. `pip install --no-deps --target DIR tdcpy qpmr`);
               without it they are used only if importable.
--quick        small sizes (a smoke run: 200 x 200, 500-point sample).

Timings are wall-clock seconds after compilation (best of several runs; the first run of each
configuration is reported separately as "first call", compile included). The machine may be
shared with other jobs: the load average at the start is printed with the machine.
"""

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=1000, help="headline grid is n x n")
ap.add_argument("--sample", type=int, default=10000, help="random points checked on the robust path")
ap.add_argument("--devices", type=int, default=2, help="host CPU devices for the mesh= runs (1: none)")
ap.add_argument("--others", default=None, help="folder holding tdcpy and qpmr")
ap.add_argument("--quick", action="store_true", help="small sizes")
ap.add_argument("--json", default=None, help="write every number to this JSON file")
ap.add_argument("--peak-child", default=None, help=argparse.SUPPRESS)   # internal: peak-memory run
args = ap.parse_args()
if args.devices > 1:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={args.devices}").strip()
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402

import jax  # noqa: E402
import jaxctcr  # noqa: E402
from jaxctcr._maps.fastgrid import fast_rightmost_grid  # noqa: E402
from jaxctcr._roots.spectral import numpy_generator_matrix  # noqa: E402

WINDOW = (0.18, 0.17)
RIG = jaxctcr.cart_pendulum()


def grid(n1, n2=None, scale=1.0):
    n2 = n1 if n2 is None else n2
    return jaxctcr.delay_grid(2, np.linspace(0, WINDOW[0] * scale, n1), np.linspace(0, WINDOW[1] * scale, n2))[0]


def cpu_time():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn, reps):
    """(first-call wall, best later wall, cpu of the best, last result)."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    best, best_cpu = first, None
    for _ in range(reps):
        c0, t0 = cpu_time(), time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t0
        if best_cpu is None or wall < best:
            best, best_cpu = wall, cpu_time() - c0
    return first, best, best_cpu, out


if args.peak_child:
    # a fresh process: one map, then its peak resident memory
    mode, n = args.peak_child.split(":")
    pts = grid(int(n))
    fg = fast_rightmost_grid(RIG, pts, mode=mode, progress=False)
    print(json.dumps({"maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "recomputed": fg.info["recomputed_points"]}))
    sys.exit(0)

results = {}
N = 200 if args.quick else args.n
SAMPLE = 500 if args.quick else args.sample
REPS = 2 if args.quick else 3


def machine():
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{platform.machine()}, {os.cpu_count()} cores, {model}; jax {jax.__version__}, "
            f"devices {len(jax.devices())} x {jax.devices()[0].platform}; load average at start "
            f"{os.getloadavg()[0]:.1f} (shared machine)")


print("machine:", machine())
results["machine"] = machine()
pts = grid(N)
P = N * N
mesh = None
if len(jax.devices()) > 1:
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("points",))

# --- headline: fast and certified on N x N ---------------------------------------------------
rows = []
for mode in ("fast", "certified"):
    for m, label in ((None, "1 device"), (mesh, f"mesh {len(jax.devices())} devices")):
        if label != "1 device" and m is None:
            continue
        first, best, cpu, fg = timed(lambda: fast_rightmost_grid(RIG, pts, mode=mode, mesh=m, progress=False),
                                     REPS if mode == "fast" else max(1, REPS - 1))
        rows.append(dict(mode=mode, devices=label, first=first, wall=best, cpu=cpu, points=P,
                         recomputed=fg.info["recomputed_points"], info=fg.info))
        print(f"{mode:9s} {label:16s} {N}x{N}: first call {first:6.2f} s, best {best:6.2f} s "
              f"(cpu {cpu:.2f} s), {P / best / 1e3:8.1f} kpt/s, recomputed {fg.info['recomputed_points']}",
              flush=True)
        if m is None:
            results[f"grid_{mode}"] = fg
results["headline"] = rows

# --- correctness on a random sample: the robust path -----------------------------------------
rng = np.random.default_rng(12345)
sample = rng.choice(P, size=min(SAMPLE, P), replace=False)
ref = jaxctcr.rightmost_roots(RIG, pts.reshape(-1, 2)[sample], count=1, progress=False)
sub_r = sample[:min(1024, sample.size)]              # timed again, compiled by the call above
t0 = time.perf_counter()
jaxctcr.rightmost_roots(RIG, pts.reshape(-1, 2)[sub_r], count=1, progress=False)
t_robust = (time.perf_counter() - t0) / sub_r.size
check = {}
for mode in ("fast", "certified"):
    got = results[f"grid_{mode}"].rightmost.reshape(-1)[sample]
    err = np.abs(got.real - ref.roots[:, 0].real)
    check[mode] = dict(max_err=float(err.max()), misses=int(np.sum(err > 1e-8)),
                       nu_agree=float(np.mean(results[f"grid_{mode}"].nu.reshape(-1)[sample] == ref.nu)))
    print(f"{mode:9s} vs robust on {sample.size} random points: max |dRe| {err.max():.2e}, "
          f"misses (> 1e-8) {check[mode]['misses']}, NU agrees {check[mode]['nu_agree']:.4f}")
print(f"robust path (rightmost_roots, certified): {t_robust * 1e3:.3f} ms/point -> "
      f"{t_robust * P:.0f} s for the {N}x{N} map")
results["sample_check"] = dict(points=int(sample.size), robust_ms_per_point=t_robust * 1e3, **check)

# --- per-point numpy/LAPACK loop at several orders -------------------------------------------
dde = jaxctcr.as_linear_dde(RIG)
loop = {}
sub = sample[:100 if args.quick else 300]
np.linalg.eigvals(numpy_generator_matrix(dde, pts.reshape(-1, 2)[0], 16))     # warm LAPACK
for order in (16, 24, 32):
    t0 = time.perf_counter()
    vals = []
    for i in sub:
        ev = np.linalg.eigvals(numpy_generator_matrix(dde, pts.reshape(-1, 2)[i], order))
        vals.append(ev[np.argmax(ev.real)])
    dt = (time.perf_counter() - t0) / sub.size
    err = np.abs(np.array(vals).real - ref.roots[: sub.size, 0].real)      # sub = sample[:k]
    loop[order] = dict(ms_per_point=dt * 1e3, max_err=float(err.max()))
    print(f"numpy loop N={order}: {dt * 1e3:.3f} ms/point -> {dt * P:.0f} s for {N}x{N}; "
          f"max |dRe| vs robust {err.max():.1e} (no certificate)")
results["numpy_loop"] = loop

# --- other packages on the same points -------------------------------------------------------
others = {}
if args.others:
    sys.path.insert(0, args.others)
import logging  # noqa: E402
logging.disable(logging.WARNING)
few = sample[:10 if args.quick else 30]
try:
    import tdcpy
    from tdcpy.rdde import RDDE
    A = np.stack([RIG.A0, RIG.delayed[0], RIG.delayed[1]], axis=2)
    t0 = time.perf_counter()
    sa = [tdcpy.spectral_abscissa(RDDE(A=A, hA=np.array([0.0, *pts.reshape(-1, 2)[i]])), r=-15.0) for i in few]
    dt = (time.perf_counter() - t0) / few.size
    err = np.abs(np.array(sa) - ref.roots[: few.size, 0].real)
    others["tdcpy"] = dict(ms_per_point=dt * 1e3, max_err=float(err.max()), points=int(few.size))
    print(f"tdcpy.spectral_abscissa(r=-15): {dt * 1e3:.1f} ms/point; max |dRe| vs robust {err.max():.1e}")
except ImportError:
    print("tdcpy: not installed (pass --others DIR)")
try:
    import qpmr
    qp = jaxctcr.to_quasi_polynomial(RIG)
    t0 = time.perf_counter()
    best_re = []
    for i in few:
        r, _ = qpmr.qpmr(qp.coeffs[:, ::-1].copy(), qp.exponents @ pts.reshape(-1, 2)[i], region=[-20, 80, 0, 400])
        best_re.append(np.max(r.real) if r is not None and len(r) else np.nan)
    dt = (time.perf_counter() - t0) / few.size
    err = np.abs(np.array(best_re) - ref.roots[: few.size, 0].real)
    others["qpmr"] = dict(ms_per_point=dt * 1e3, max_err=float(np.nanmax(err)), points=int(few.size))
    print(f"qpmr(region [-20, 80] x [0, 400]): {dt * 1e3:.1f} ms/point; max |dRe| vs robust {np.nanmax(err):.1e}")
except ImportError:
    print("qpmr: not installed (pass --others DIR)")
results["others"] = others

# --- throughput against grid size ------------------------------------------------------------
sizes = []
for n in ((50, 100) if args.quick else (100, 316)):
    g = grid(n)
    for mode in ("fast", "certified"):
        first, best, cpu, fg = timed(lambda: fast_rightmost_grid(RIG, g, mode=mode, progress=False), 2)
        sizes.append(dict(n=n, points=n * n, mode=mode, first=first, wall=best, cpu=cpu,
                          recomputed=fg.info["recomputed_points"]))
        print(f"size {n}x{n} {mode:9s}: {best:.3f} s, {n * n / best / 1e3:.1f} kpt/s, recomputed "
              f"{fg.info['recomputed_points']}", flush=True)
for r in rows:
    if r["devices"] == "1 device":
        sizes.append(dict(n=N, points=P, mode=r["mode"], first=r["first"], wall=r["wall"], cpu=r["cpu"],
                          recomputed=r["recomputed"]))
results["sizes"] = sizes

# --- against window size ---------------------------------------------------------------------
windows = []
nw = 100 if args.quick else 500
for scale in (0.5, 1.0, 2.0):
    g = grid(nw, scale=scale)
    sm = rng.choice(nw * nw, size=200 if args.quick else 1000, replace=False)
    rr = jaxctcr.rightmost_roots(RIG, g.reshape(-1, 2)[sm], count=1, progress=False)
    for mode in ("fast", "certified"):
        _, best, _, fg = timed(lambda: fast_rightmost_grid(RIG, g, mode=mode, progress=False), 1)
        err = np.abs(fg.rightmost.reshape(-1)[sm].real - rr.roots[:, 0].real)
        windows.append(dict(scale=scale, n=nw, mode=mode, wall=best, misses=int(np.sum(err > 1e-8)),
                            sample=int(sm.size), recomputed=fg.info["recomputed_points"]))
        print(f"window x{scale} ({nw}x{nw}) {mode:9s}: {best:.2f} s, misses {windows[-1]['misses']}/{sm.size}, "
              f"recomputed {fg.info['recomputed_points']}", flush=True)
results["windows"] = windows

# --- against discretisation order (coarse eig) -----------------------------------------------
orders = []
for order in (12, 16, 20, 24):
    _, best, _, fg = timed(lambda: fast_rightmost_grid(RIG, pts, mode="fast", coarse_order=order, progress=False), 1)
    err = np.abs(fg.rightmost.reshape(-1)[sample].real - ref.roots[:, 0].real)
    orders.append(dict(order=order, wall=best, coarse_s=fg.info["timings_s"]["coarse_s"],
                       misses=int(np.sum(err > 1e-8)), max_err=float(err.max())))
    print(f"coarse order N={order}: fast {best:.2f} s (coarse eig {fg.info['timings_s']['coarse_s']:.2f} s), "
          f"misses {orders[-1]['misses']}/{sample.size}", flush=True)
results["orders"] = orders

# --- NU / stable map (CTCR, jaxctcr._ctcr.regions.stability_map) ----------------------------------
try:
    from jaxctcr._ctcr.regions import stability_map
    g1, g2 = np.linspace(0, WINDOW[0], N), np.linspace(0, WINDOW[1], N)
    first, best, cpu, smap = timed(lambda: stability_map(RIG, g1, g2), 2)
    gf = results["grid_certified"]
    agree = float(np.mean(smap.nu == gf.nu))
    results["nu_map"] = dict(first=first, wall=best, cpu=cpu, points=P, agree_with_certified=agree)
    print(f"NU map (stability_map) {N}x{N}: first call {first:.2f} s, best {best:.2f} s; "
          f"agrees with the certified NU on {agree:.5f} of the points", flush=True)
except ImportError as exc:
    print("stability_map unavailable:", exc)

# --- peak memory, each in a fresh process ----------------------------------------------------
peaks = {}
for mode in ("fast", "certified"):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, __file__, "--devices", "1", "--peak-child", f"{mode}:{N}"],
                          capture_output=True, text=True, env=env, timeout=1200)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode == 0 and line:
        peaks[mode] = json.loads(line[-1])["maxrss_mb"]
        print(f"peak resident memory, {mode} {N}x{N} (fresh process): {peaks[mode]:.0f} MB")
    else:
        print(f"peak memory run failed: {proc.stderr[-500:]}")
results["peak_mb"] = peaks

if args.json:
    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items() if not str(k).startswith("grid_")}
        if isinstance(o, list):
            return [clean(v) for v in o]
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        return o
    with open(args.json, "w") as fh:
        json.dump(clean(results), fh, indent=1, default=str)
