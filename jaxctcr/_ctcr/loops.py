"""CTCR kernel loops with two free delays: the closed-form branches of an affine CE over each
crossing interval, and on the general path the seeds of an (omega, theta_1) sweep traced by
pseudo-arclength continuation (a jitted predictor-corrector loop) until each curve closes on the
torus. A loop is a polyline in lifted kernel coordinates (omega, phi_1, phi_2).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import to_device
from .kernels import (TWO_PI, _F, _affine_kernel2_batch, _ce, _gauss_newton_step, _padded, _residual_batch,
                             _residual_point, _scaled_jac, _solve2)
from .._runtime.cache import CachedKernel
from .problem import Reduced
from .._runtime.memo import Memo
from .pencil import SEED_NEAR_MISS


# --------------------------------------------------------------------------------------------
# Newton projection onto the curve, stopping once converged
# --------------------------------------------------------------------------------------------

#: The scaled Newton step below which :func:`_project_point_converged` stops.
CONVERGED_STEP = 1e-12


def _project_point_converged(arrs, x0, wscale, iterations: int = 8):
    """:func:`jaxctcr._ctcr.kernels._project_point` that stops once its scaled step is below
    CONVERGED_STEP (at most ``iterations`` steps, the same Gauss-Newton step). A converged Newton
    step is quadratically small, so the steps left out would move the point by rounding only; a
    vmapped batch runs until its slowest row is done, each row keeping its own result.
    Returns (x, relative residual, sigma_min(J)/scale) as the fixed-step kernel."""
    x, _, _ = _converged_steps(arrs, x0, wscale, jnp.int32(0), iterations)
    res, sing = _residual_point(arrs, x, wscale)
    return x, res, sing


def _converged_steps(arrs, x0, wscale, i0, iterations: int):
    """The Newton loop of :func:`_project_point_converged` from step i0 (steps i0 + 1 .. iterations):
    (x, done, steps taken so far). Run in phases (:func:`_project_converged`), a row continued from
    (x, i) after a phase takes exactly the steps it would have taken in one loop."""

    def step(x):
        x_new, ok, nrm, D = _gauss_newton_step(arrs, x, wscale)
        scale = jnp.maximum(1.0, jnp.linalg.norm(x / D))
        return x_new, ok & (nrm <= CONVERGED_STEP * scale)

    def cond(st):
        i, _, done = st
        return (i < iterations) & ~done

    def body(st):
        i, x, _ = st
        x, done = step(x)
        return i + 1, x, done

    i, x, done = jax.lax.while_loop(cond, body, (jnp.asarray(i0, dtype=jnp.int32), x0, jnp.bool_(False)))
    return x, done, i


def _project_converged_arrays(arrs, X, wscale):
    return jax.vmap(_project_point_converged, in_axes=(None, 0, None))(arrs, X, wscale)


_project_converged_batch = CachedKernel(_project_converged_arrays)


def _project_phase_arrays(arrs, X, i0, wscale, *, iterations: int):
    return jax.vmap(_converged_steps, in_axes=(None, 0, None, 0, None))(arrs, X, wscale, i0, iterations)


@functools.lru_cache(maxsize=None)
def _project_phase_kernel(iterations: int):
    return CachedKernel(_project_phase_arrays, (("iterations", int(iterations)),))


#: Newton steps of the first phase of :func:`_project_converged` (all rows); the rows not converged
#: by then go on, gathered, to the 8 steps of :func:`_project_point_converged`.
PROJECT_PHASES = (3, 8)


def _project_converged(red_arrs, X, wscale):
    """Project points X (P, 1+mf) onto CE = 0 with :func:`_project_point_converged` (padded batches,
    as :func:`jaxctcr._ctcr.kernels._project`). Returns (X, residual, sing).

    In phases (PROJECT_PHASES): a vmapped while loop costs its slowest row's steps on every row, so
    all rows take the first 3 steps together and only the rows not converged by then take the
    rest, gathered into a smaller batch; then the residuals of all rows. Each row takes the same
    steps from the same start as in the one-loop kernel, so its point is the same."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] == 0:
        return X, np.zeros(0), np.zeros(0)
    ws = jnp.float64(wscale)
    x = X.copy()
    done = np.zeros(X.shape[0], bool)
    steps = np.zeros(X.shape[0], np.int32)
    for it in PROJECT_PHASES:
        todo = np.flatnonzero(~done & (steps < it))
        if todo.size == 0:
            break
        kern = _project_phase_kernel(it)
        xo, do, io = _padded(lambda a, xx, ii: kern(a, xx, ii, ws), todo.size, (red_arrs,), (x[todo], steps[todo]))
        x[todo], done[todo], steps[todo] = xo, do, io
    res, sing = _padded(lambda a, xx: _residual_batch(a, xx, ws), x.shape[0], (red_arrs,), (x,))
    return x, res, sing


# --------------------------------------------------------------------------------------------
# Pseudo-arclength continuation of a kernel curve (two free delays, general path)
# --------------------------------------------------------------------------------------------

def _tangent(arrs, x, wscale, tref):
    J, D = _scaled_jac(arrs, x, wscale)
    return _tangent_of(J, tref)


def _tangent_of(J, tref):
    """The unit tangent (scaled coordinates) of the curve with scaled Jacobian J, oriented along tref."""
    t = jnp.cross(J[0], J[1])
    t = t / jnp.maximum(jnp.linalg.norm(t), 1e-300)
    return jnp.where(jnp.dot(t, tref) < 0, -t, t)


def _trace(arrs, x0, tdir, wscale, hmax, maxp: int):
    """:func:`_trace_arrays` under jit, traced and lowered once per signature and buffer size
    across processes (:class:`jaxctcr._runtime.cache.CachedKernel`)."""
    return _trace_kernel(int(maxp))(arrs, x0, tdir, wscale, hmax)


@functools.lru_cache(maxsize=None)
def _trace_kernel(maxp: int):
    return CachedKernel(_trace_arrays, (("maxp", maxp),))


def _trace_arrays(arrs, x0, tdir, wscale, hmax, *, maxp: int):
    """Trace the curve CE(i omega; phi) = 0 in (omega, phi1, phi2) from x0 in direction tdir (scaled
    coordinates) until it closes on the torus (phases mod 2 pi), the step collapses, or maxp points.

    Returns (points (maxp, 3), count, status): status 1 = closed, 2 = step collapsed, 0 = buffer full.
    """
    D = jnp.array([wscale, 1.0, 1.0])
    t0 = _tangent(arrs, x0, wscale, tdir)
    buf = jnp.zeros((maxp, 3)).at[0].set(x0)
    hmin = hmax * 1e-6

    def newton(y):
        F = _F(arrs, y)
        J, _ = _scaled_jac(arrs, y, wscale)
        return J, -J.T @ _solve2(J @ J.T, F)

    def correct(y):
        # at most 6 minimum-norm Newton steps, stopping once the step is below CONVERGED_STEP
        # (scaled, as _project_point_converged) or not finite; that last, quadratically small step
        # is taken too (as the projection does), and the tangent comes from the Jacobian it was
        # computed with (at a point CONVERGED_STEP away: the same direction to rounding)
        def cond(st):
            k, y, J, dy = st
            fin = jnp.all(jnp.isfinite(dy))
            small = jnp.linalg.norm(dy) <= CONVERGED_STEP * jnp.maximum(1.0, jnp.linalg.norm(y / D))
            return (k < 6) & fin & ~small

        def body(st):
            k, y, _, dy = st
            y = y + D * dy
            J, dy = newton(y)
            return k + 1, y, J, dy

        J0, dy0 = newton(y)
        k, y, J, dy = jax.lax.while_loop(cond, body, (jnp.int32(0), y, J0, dy0))
        y = jnp.where((k < 6) & jnp.all(jnp.isfinite(dy)), y + D * dy, y)
        v, scale = _ce(arrs, y[0], y[1:])
        return y, jnp.abs(v) / jnp.maximum(scale, 1e-300), J

    def cond(st):
        i, x, t, h, steps, status, buf = st
        return (status < 0) & (i < maxp - 1) & (steps < 8 * maxp)

    def body(st):
        i, x, t, h, steps, status, buf = st
        y0 = x + h * D * t
        y, res, Jy = correct(y0)
        tn = _tangent_of(Jy, t)
        moved = jnp.linalg.norm((y - y0) / D)
        ok = (res < 1e-12) & (moved < 0.3 * h) & (jnp.dot(tn, t) > 0.97) & jnp.all(jnp.isfinite(y))
        ok &= y[0] > 0
        d = (y - x0) / D
        d = d.at[1:].set(jnp.mod(d[1:] + jnp.pi, TWO_PI) - jnp.pi)
        closed = ok & (i >= 8) & (jnp.linalg.norm(d) < 1.5 * h) & (jnp.dot(tn, t0) > 0.5)
        buf = jax.lax.dynamic_update_slice(buf, y[None, :], (i + 1, jnp.int32(0)))
        i = jnp.where(ok, i + 1, i)
        x = jnp.where(ok, y, x)
        t = jnp.where(ok, tn, t)
        h = jnp.where(ok, jnp.minimum(1.3 * h, hmax), 0.5 * h)
        status = jnp.where(closed, 1, jnp.where(h < hmin, 2, status))
        return i, x, t, h, steps + 1, status, buf

    st = (jnp.int32(0), x0, t0, hmax * 0.25, jnp.int32(0), jnp.int32(-1), buf)
    i, x, t, h, steps, status, buf = jax.lax.while_loop(cond, body, st)
    status = jnp.where(status < 0, 0, status)
    return buf, i + 1, status


# --------------------------------------------------------------------------------------------
# Kernel loops (two free delays)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Loop:
    """A kernel curve in lifted kernel coordinates X = (omega, phi_1, phi_2) (phases unwrapped).

    ``closed``: the curve closes on the torus; X[-1] is then X[0] + (0, 2 pi w) for the integer
    winding w. Open curves (a crossing interval reaching omega -> 0, or a trace that failed) end
    where they end.
    """

    X: np.ndarray
    closed: bool
    winding: np.ndarray
    bad: np.ndarray          # (L,) bool: points whose refinement failed


def _close_lifted(X):
    """Append the closing point of a loop given by its distinct points (phases mod 2 pi ok)."""
    Xc = np.concatenate([X, X[:1]], axis=0)
    Xc[:, 1:] = np.unwrap(Xc[:, 1:], axis=0)
    w = np.round((Xc[-1, 1:] - Xc[0, 1:]) / TWO_PI).astype(np.int64)
    Xc[-1, 1:] = Xc[0, 1:] + TWO_PI * w
    return Xc, w


def _loops_affine(red: Reduced, intervals, n_cheb: int = 1024):
    """Closed-form kernel loops: for each crossing interval, branch + from the lower end to the upper
    end, then branch - back (the branches meet at the ends, where the triangle degenerates)."""
    arrs = red.arrays()
    G = to_device(np.asarray(red.group(), dtype=np.float64))
    loops = []
    for a, b in intervals:
        if b - a <= 1e-12 * max(1.0, b):                     # a tangency: one point
            _, th = (np.asarray(v) for v in _affine_kernel2_batch(arrs, G, jnp.asarray([a])))
            X = np.array([[a, th[0, 0, 0], th[0, 0, 1]]])
            loops.append(_Loop(X, False, np.zeros(2, np.int64), np.ones(1, bool)))
            continue
        open_low = a <= 0.0
        if open_low:
            # the interval reaches omega -> 0+: no fold there, curves escape to tau -> infinity
            a = b * 1e-6
        n = n_cheb
        for _ in range(4):
            # Chebyshev spacing: dense near the folds, where theta ~ sqrt(omega - omega_end)
            t = np.arange(n + 1) / n
            w = 0.5 * (a + b) - 0.5 * (b - a) * np.cos(np.pi * t)
            w[0], w[-1] = a, b
            _, th = (np.asarray(v) for v in _padded(lambda p, g, x: _affine_kernel2_batch(p, g, x), w.size,
                                                     (arrs, G), (w,)))
            step = np.abs(np.mod(np.diff(th, axis=0) + np.pi, TWO_PI) - np.pi).max()
            if step < 0.5:          # phases resolved: the unwrapping below is unambiguous
                break
            n *= 4
        plus = np.column_stack([w, th[:, 0, :]])
        minus = np.column_stack([w, th[:, 1, :]])[::-1]
        if open_low:
            X = np.concatenate([plus, minus], axis=0)
            X[:, 1:] = np.unwrap(X[:, 1:], axis=0)
            loops.append(_Loop(X, False, np.zeros(2, np.int64), np.zeros(X.shape[0], bool)))
        else:
            X = np.concatenate([plus, minus[1:-1]], axis=0)
            Xc, wnd = _close_lifted(X)
            loops.append(_Loop(Xc, True, wnd, np.zeros(Xc.shape[0], bool)))
    return loops


def _seeds_general(red: Reduced, omega_max, n_omega: int, n_theta: int, wscale):
    """Seeds of every kernel curve on an (omega, theta_1) grid: where a z_2-root crosses the unit
    circle along theta_1, and where one nearly touches it (a local minimum of min_r |log|z_r||)."""
    arrs = red.arrays()
    w = np.linspace(omega_max / n_omega, omega_max, n_omega)
    th = np.linspace(0.0, TWO_PI, n_theta, endpoint=False)
    Z = red.seed_roots(w, th)                           # (nw, nth, D)
    with np.errstate(divide="ignore", invalid="ignore"):
        ell = np.log(np.abs(Z))
    ell = np.where(np.isfinite(ell), ell, np.where(np.isnan(ell), 50.0, np.sign(ell) * 50.0))
    neg = np.sum(ell < 0, axis=-1)                      # roots inside the unit disk
    nxt = np.roll(neg, -1, axis=1)
    ii, jj = np.nonzero(neg != nxt)
    seeds = []
    if ii.size:
        j2 = (jj + 1) % n_theta
        l1 = ell[ii, jj]
        l2 = ell[ii, j2]
        r = np.argmin(np.abs(l1) + np.abs(l2), axis=-1)
        a = l1[np.arange(r.size), r]
        b = l2[np.arange(r.size), r]
        frac = np.clip(a / np.where(a - b == 0, 1, a - b), 0, 1)
        t1 = th[jj] + frac * (TWO_PI / n_theta)
        z1 = Z[ii, jj, r]
        seeds.append(np.column_stack([w[ii], t1, np.mod(-np.angle(z1), TWO_PI)]))
    # near misses: local minima (4-neighbour, periodic in theta) of d = min_r |ell|
    d = np.min(np.abs(ell), axis=-1)
    inner = (d < np.roll(d, 1, 1)) & (d <= np.roll(d, -1, 1))
    inner[1:-1] &= (d[1:-1] <= d[:-2]) & (d[1:-1] <= d[2:])
    inner &= d < SEED_NEAR_MISS
    ii, jj = np.nonzero(inner)
    if ii.size:
        r = np.argmin(np.abs(ell[ii, jj]), axis=-1)
        z = Z[ii, jj, r]
        seeds.append(np.column_stack([w[ii], th[jj], np.mod(-np.angle(z), TWO_PI)]))
    if not seeds:
        return np.zeros((0, 3)), w, (neg.min(axis=1) != neg.max(axis=1))
    X0 = np.concatenate(seeds, axis=0)
    parts = [_project_converged(arrs, X0[c0:c0 + 2048], wscale) for c0 in range(0, X0.shape[0], 2048)]
    X, res = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    ok = (res < 1e-11) & np.all(np.isfinite(X), axis=1) & (X[:, 0] > 0) & (X[:, 0] <= omega_max)
    column_has = neg.min(axis=1) != neg.max(axis=1)
    return X[ok], w, column_has


_LOOP_CACHE = Memo(65)


def _loops_general(red: Reduced, omega_max, n_omega: int = 768, n_theta: int = 256,
                   hmax: float = 0.02, maxp: int = 16384):
    """General path (memoised on the reduced coefficients): see :func:`_loops_general_uncached`."""
    key = red.key() + (float(omega_max), n_omega, n_theta, hmax, maxp)
    loops, wscale = _LOOP_CACHE.get_or_make(
        key, lambda: _loops_general_uncached(red, omega_max, n_omega, n_theta, hmax, maxp))
    return [_Loop(L.X.copy(), L.closed, L.winding.copy(), L.bad.copy()) for L in loops], wscale


def _loops_general_uncached(red: Reduced, omega_max, n_omega: int, n_theta: int, hmax: float, maxp: int):
    """General path: trace every kernel curve by continuation from the seeds of the (omega, theta_1)
    sweep; a seed on (within 1e-3, scaled, of) a traced curve is covered."""
    arrs = red.arrays()
    wscale = omega_max / TWO_PI
    seeds, _, _ = _seeds_general(red, omega_max, n_omega, n_theta, wscale)
    loops = []
    if seeds.shape[0] == 0:
        return loops, wscale
    covered = np.zeros(seeds.shape[0], bool)
    cov_r = 1e-3          # seeds lie on their curve; traced chords deviate from it by ~1e-6
    for _ in range(256):
        todo = np.flatnonzero(~covered)
        if todo.size == 0:
            break
        x0 = seeds[todo[0]]
        buf, cnt, status = _trace(arrs, jnp.asarray(x0), jnp.array([1.0, 0.3, 0.2]), jnp.float64(wscale),
                                  jnp.float64(hmax), maxp=maxp)
        F = np.asarray(buf)[: int(cnt)]
        status = int(status)
        if status == 1:
            Xc, wnd = _close_lifted(F)
            loop = _Loop(Xc, True, wnd, np.zeros(Xc.shape[0], bool))
        else:
            bufb, cntb, _ = _trace(arrs, jnp.asarray(x0), jnp.array([-1.0, -0.3, -0.2]), jnp.float64(wscale),
                                   jnp.float64(hmax), maxp=maxp)
            B = np.asarray(bufb)[: int(cntb)]
            X = np.concatenate([B[::-1], F[1:]], axis=0)
            bad = np.zeros(X.shape[0], bool)
            bad[[0, -1]] = True
            loop = _Loop(X, False, np.zeros(2, np.int64), bad)
        if loops and _polyline_distance(loops, loop.X[loop.X.shape[0] // 2][None], wscale)[0] < cov_r:
            covered[todo[0]] = True       # a second trace of a known curve (not expected): dropped
            continue
        loops.append(loop)
        dist = _polyline_distance([loop], seeds[todo], wscale)
        covered[todo[dist < cov_r]] = True
        covered[todo[0]] = True
    else:
        warnings.warn("kernel tracing stopped after 256 curves; some seeds were left", RuntimeWarning)
    return loops, wscale


def _polyline_distance(loops, P, wscale):
    """Distance (scaled omega/wscale, phases mod 2 pi) from points P to the nearest segment of the
    lifted polylines of ``loops``."""
    from scipy.spatial import cKDTree

    V = np.concatenate([L.X for L in loops])
    nxt = np.concatenate([np.concatenate([L.X[1:], L.X[-1:]]) for L in loops])
    prv = np.concatenate([np.concatenate([L.X[:1], L.X[:-1]]) for L in loops])
    sc = np.array([wscale, 1.0, 1.0])
    wmax = max(float(V[:, 0].max()), float(np.max(P[:, 0]))) / wscale
    box = np.array([4.0 * wmax + 10.0, TWO_PI, TWO_PI])

    def keyed(X):
        K = X / sc
        K[:, 1:] = np.mod(K[:, 1:], TWO_PI)
        return np.minimum(K, np.nextafter(box, 0))

    _, idx = cKDTree(keyed(V), boxsize=box).query(keyed(P))
    best = np.full(P.shape[0], np.inf)
    for Q in (nxt[idx], prv[idx]):
        a = V[idx] / sc
        b = Q / sc
        d = P / sc - a
        d[:, 1:] = np.mod(d[:, 1:] + np.pi, TWO_PI) - np.pi
        e = b - a
        t = np.clip(np.sum(d * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0, 1)
        best = np.minimum(best, np.linalg.norm(d - t[:, None] * e, axis=1))
    return best
