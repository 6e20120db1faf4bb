"""The certificate: rigorous argument-principle counts of the roots right of a vertical line.

Z(sigma) = the number of roots of CE(.; tau) with Re s > sigma, from the phase change of CE along
s = sigma + i w, w: 0 -> Omega, walked with *rigorous adaptive steps* (:mod:`jaxctcr._certify.walk`: each
step provably keeps CE off 0 and its phase change below pi, so the unwrapped phase is exact, not
sampled). Past the dominance radius Omega the delay-free term dominates every other term and the
rest of the phase change is closed-form (from the roots of p_0).

Both the per-point path (:func:`jaxctcr.rightmost_roots`) and the grid path
(:mod:`jaxctcr._maps.fastgrid`) certify with it; :func:`count_right_roots` is its public face.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import Runner, pad_rows, pow2_bucket, to_device
from .._runtime.cache import CachedKernel
from .._charfun.quasipoly import QPArrays, characteristic, qp_arrays, with_x64
from .._charfun.realce import _ce_ds
from .._charfun import matrix as _matrix
from . import neutral as _neutral
from .walk import (AP_PASS_CAP, AP_ROUND, AP_SAFETY, AP_STEPS, AP_TUBE_CAP, _abs_polys,  # noqa: F401
                    _line_factors, _step_length, _walk_ball_batch, _walk_batch, _walk_resume, _walk_step)
from .._core.system import as_linear_dde
from .._core.validate import check_taus, integer

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial

#: Certificate: adaptive steps in the first pass (later passes grow 4x every two passes, up to
#: AP_PASS_CAP steps), and the budget AP_STEPS x AP_MAX_PASSES steps before a point is given up
#: (a line close to a cluster of roots needs many small steps: ~2e4 for a 6-fold root 0.15 away).
AP_MAX_PASSES = 16384
#: The first AP_EVEN_PASSES passes all have AP_STEPS steps (finished walks leave after each, so a
#: point runs at most AP_STEPS - 1 steps more than it needs: most need 40-170 on the rig window).
AP_EVEN_PASSES = 8


def _p0_roots(qp_np) -> jnp.ndarray:
    """Roots of the delay-free polynomial p_0 (the tail of the phase past the dominance radius)."""
    c = np.trim_zeros(qp_np.coeffs[0], "f")
    return to_device(np.roots(c).astype(np.complex128))


def _dominance_radius(qp: QPArrays, tau, sigma, iterations: int = 60, delta=None):
    """A radius R >= 1 with |c_n| R^n > sum_{i<n} a_i R^i, where
    a_i = |c_{0,i}| + sum_{k>0} |c_{k,i}| e^{-sigma h_k}: for |s| >= R on Re s = sigma the
    delay-free term dominates every other term of CE. Bisection in log R (the upper end is
    returned, so any number of iterations gives a valid radius; 60 give the smallest to ~1e-12)
    with Horner in u = 1/R. ``delta`` (K,): the radius for every delay point of the box
    |h'_k - h_k| <= delta_k, h' >= 0 (the box's largest weights e^{-sigma h_k + |sigma| delta_k}
    >= e^{-sigma h'_k}; :mod:`jaxctcr._certify.walk`, "one walk for a box of delays")."""
    h = qp.exponents @ tau
    weights = jnp.exp(-sigma * h)                        # (K,), the k = 0 weight is 1
    if delta is not None:
        weights = jnp.exp(-sigma * h + jnp.abs(sigma) * delta).at[0].set(1.0)
    a = jnp.sum(jnp.abs(qp.coeffs[:, 1:]) * weights[:, None], axis=0)     # degrees n-1 .. 0
    cn = jnp.abs(qp.coeffs[0, 0])

    def g(R):                                            # |c_n| - sum_i a_i R^{i-n}
        u = 1.0 / R
        acc = jnp.zeros_like(R)
        for i in range(a.shape[0] - 1, -1, -1):
            acc = (acc + a[i]) * u
        return cn - acc

    hi = 2.0 * jnp.maximum(1.0, jnp.sum(a) / cn)          # g(hi) > 0 (sum a R^{i-n} <= sum a / R)
    lo = jnp.ones_like(hi)

    def body(_, lohi):
        lo, hi = lohi
        mid = jnp.sqrt(lo * hi)
        pos = g(mid) > 0
        return jnp.where(pos, lo, mid), jnp.where(pos, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iterations, body, (lo, hi))
    return jnp.where(g(jnp.ones_like(hi)) > 0, 1.0, hi)


def _walk_radius(coeffs, exponents, tau, sigma, iterations: int = 14, delta=None):
    """:func:`jaxctcr._roots.rightmost._dominance_radius` with 14 bisection steps (~0.3 % in R): any radius
    with the dominance property is valid, and the walk runs once per point."""
    return _dominance_radius(QPArrays(coeffs, exponents), tau, sigma, iterations, delta)


def _walk_start(coeffs, exponents, p0_roots, tau, sigma, delta=None):
    """Where the walk along Re s = sigma stops (past it the delay-free term dominates), and the
    walk's initial state (w = 0, phase 0, CE and dCE/ds at s = sigma). ``delta`` (K,): the box
    walk's end (past it the delay-free term dominates at every point of the box)."""
    R = _walk_radius(coeffs, exponents, tau, sigma, delta=delta)
    omega_max = jnp.maximum(1.05 * R, 1.05 * jnp.max(jnp.abs(p0_roots.imag), initial=0.0) + 1.0)
    fr, fi, gr, gi, _ = _ce_ds(coeffs, exponents @ tau, sigma, jnp.zeros_like(sigma))
    return omega_max, jnp.zeros((), jnp.complex128), jax.lax.complex(fr, fi), jax.lax.complex(gr, gi)


def _principal_arg(re, im):
    """The principal argument with Im = -0 read as +0 (the convention of the crossing count)."""
    return jnp.arctan2(jnp.where(im == 0, 0.0, im), re)


def _walk_transfer(coeffs, exponents, p0_roots, tau_c, tau_p, sigma, zc, fc):
    """A point tau_p's walk state on the line Re s = sigma at w = Re zc, from the state (zc, fc)
    of a box walk at its centre tau_c (the box holding tau_p) that got there without failing
    (:func:`_walk_counts` with ``states=``). Every step [w_i, w_i+1] of that walk
    put CE(.; tau') of every tau' of the box in one convex set that misses 0, so at each step's
    ends CE(tau_p) and CE(tau_c) differ in argument by less than pi, and the unwrapped phases
    (Phi(w) = arg CE(w) - arg CE(0) + 2 pi * crossings) of the two points differ by
    angle(CE_p / CE_c)(w) - angle(CE_p / CE_c)(0) (principal values; the sum over the steps
    telescopes). Hence tau_p's count of negative-real-axis crossings on [0, w], an integer:
    its walk resumes at w with the state this returns, (omega_max, z, CE, CE') as
    :func:`_walk_start` gives at w = 0; omega_max is tau_p's own, or w where that is less (any
    radius past the dominance radius closes the contour). NaN z where the crossing count is not
    within 1e-6 of an integer (never, but then the point walks from w = 0)."""
    w, wind_c = jnp.real(zc), jnp.imag(zc)
    om, _, f0p, _ = _walk_start(coeffs, exponents, p0_roots, tau_p, sigma)
    f0r, f0i, _, _, _ = _ce_ds(coeffs, exponents @ tau_c, sigma, jnp.zeros_like(sigma))
    fr, fi, gr, gi, _ = _ce_ds(coeffs, exponents @ tau_p, sigma, w)
    f0c, fp = jax.lax.complex(f0r, f0i), jax.lax.complex(fr, fi)
    arg = lambda c: _principal_arg(jnp.real(c), jnp.imag(c))
    phi_c = arg(fc) - arg(f0c) + 2.0 * jnp.pi * wind_c
    phi_p = phi_c + jnp.angle(fp * jnp.conj(fc)) - jnp.angle(f0p * jnp.conj(f0c))
    x = (phi_p - arg(fp) + arg(f0p)) / (2.0 * jnp.pi)
    ok = jnp.isfinite(x) & (jnp.abs(x - jnp.round(x)) < 1e-6)
    z = jax.lax.complex(jnp.where(ok, w, jnp.nan), jnp.round(x))
    return jnp.maximum(om, w), z, fp, jax.lax.complex(gr, gi)


def _walk_transfer_batch(coeffs, exponents, p0_roots, taus_c, taus_p, sigma, zc, fc):
    return jax.vmap(lambda a, b, sg, z, f: _walk_transfer(coeffs, exponents, p0_roots, a, b, sg, z, f))(
        taus_c, taus_p, sigma, zc, fc)


def _walk_count_point(coeffs, exponents, p0_roots, tau, sigma, omega_max, state):
    """Z = number of roots with Re s > sigma from a finished walk (-1 if it is not)."""
    z = state[0]
    w, winding = jnp.real(z), jnp.imag(z)
    h = exponents @ tau
    fr, fi, _, _, _ = _ce_ds(coeffs, h, sigma, omega_max)
    f0r, f0i, _, _, _ = _ce_ds(coeffs, h, sigma, jnp.zeros_like(sigma))
    # unwrapped phase change on [0, omega_max]: principal arguments (Im = -0 read as +0, the
    # convention of the crossing count) plus 2 pi per counter-clockwise crossing
    phase = _principal_arg(fr, fi) - _principal_arg(f0r, f0i) + 2.0 * jnp.pi * winding
    n = coeffs.shape[1] - 1
    s_end = sigma + 1j * omega_max
    p0_end = jnp.polyval(coeffs[0], s_end)
    tail = jnp.sum(jnp.pi / 2 - jnp.angle(s_end - p0_roots)) - jnp.angle((fr + 1j * fi) / p0_end)
    zc = n / 2.0 - (phase + tail) / jnp.pi
    ok = (w >= omega_max) & jnp.isfinite(zc) & (jnp.abs(zc - jnp.round(zc)) < 1e-3)
    return jnp.where(ok, jnp.round(zc), -1.0).astype(jnp.int64)


def _gap_line(roots, cut_at_zero: bool):
    """sigma in the gap below t = min(Re r_1, 0) (cut_at_zero) or t = Re r_1 among the tracked
    roots (K,) (a gap that straddles 0 is cut at 0), and the count expected right of it (complex
    roots count twice). Without a root below t: 1 or half |t| below the last tracked root."""
    K = roots.shape[0]
    re = jnp.real(roots)
    valid = jnp.isfinite(re)
    re_v = jnp.where(valid, re, -jnp.inf)
    nvalid = jnp.sum(valid)
    t = jnp.minimum(re_v[0], 0.0) if cut_at_zero else re_v[0]
    n_above = jnp.sum(valid & (re_v >= t))
    j = jnp.arange(1, K)
    upper = jnp.minimum(re_v[:-1], t)
    usable = (j == n_above) & (j < nvalid)                     # the first gap below t
    jb = jnp.argmax(usable)
    sigma_gap = 0.5 * (upper[jb] + re_v[jb + 1]) if K > 1 else jnp.nan
    last = jnp.minimum(re_v[jnp.maximum(nvalid - 1, 0)], t)
    sigma_last = last - jnp.maximum(1.0, 0.5 * jnp.abs(last))
    sigma = jnp.where(jnp.any(usable), sigma_gap, sigma_last)
    is_real = jnp.abs(jnp.imag(roots)) <= 1e-9 * jnp.maximum(1.0, jnp.abs(roots))
    expected = jnp.sum(jnp.where(valid & (re_v > sigma), jnp.where(is_real, 1, 2), 0))
    return jnp.where(valid[0], sigma, jnp.nan), expected


def _line_batch(roots, *, cut_at_zero):
    return jax.vmap(lambda r: _gap_line(r, cut_at_zero))(roots)


def _walk_start_batch(coeffs, exponents, p0_roots, taus, sigma):
    return jax.vmap(lambda t, sg: _walk_start(coeffs, exponents, p0_roots, t, sg))(taus, sigma)


def _walk_ball_start_batch(coeffs, exponents, p0_roots, taus, sigma, delta):
    return jax.vmap(lambda t, sg, d: _walk_start(coeffs, exponents, p0_roots, t, sg, d))(taus, sigma, delta)


def _walk_count_batch(coeffs, exponents, p0_roots, taus, sigma, omega_max, z):
    return jax.vmap(lambda t, sg, om, zz: _walk_count_point(coeffs, exponents, p0_roots, t, sg, om, (zz,)))(
        taus, sigma, omega_max, z)


def _walk_counts(qp_np, taus, sigma, *, mesh=None, chunk: int | None = None,
                 steps: int = AP_STEPS, max_passes: int = AP_MAX_PASSES, bar=None, ball=None, start=None,
                 states: bool = False):
    """Rigorous number of roots with Re s > sigma at each point (P, m); internal codes -1 where
    the walk failed (CE ~ 0 on the line) and -2 where it did not finish in `max_passes` x `steps`
    adaptive steps. Returns (counts int64, steps used). A neutral quasi-polynomial is counted by
    :func:`jaxctcr._certify.neutral.walk_counts` (a line right of the essential spectrum, another tail).

    ``ball`` (P, K) >= 0, K the quasi-polynomial's terms: each count holds for every delay point
    tau' with h' = E tau' >= 0 and |h'_k - h_k| <= ball_k, h = E tau (E the exponents; column 0,
    the delay-free term, is ignored); a walk that cannot prove it for the box fails (-1)
    (:mod:`jaxctcr._certify.walk`, "one walk for a box of delays"). Not for neutral quasi-polynomials
    (their roots come from infinity): every count is then -1.

    ``start`` (omega_max, z, CE, CE') (P,) each: the walks' states to go on from (e.g.
    :func:`_walk_transfer`'s) instead of w = 0; a NaN z is counted -1. ``states`` (with ``ball``):
    also return each walk's (omega_max, z, CE, CE'): where it failed, its state at the start of
    the pass it failed in (every step before held for the whole box); else its last state; NaN
    where the point did not walk."""
    if start is not None and (ball is not None or qp_np.is_neutral):
        raise ValueError("start= resumes the per-point walk of a retarded quasi-polynomial only")
    if states and ball is None:
        raise ValueError("states= keeps the box walks' states: it needs ball=")
    if ball is not None:
        ball = np.asarray(ball, dtype=np.float64)
        if ball.shape != (np.asarray(taus).shape[0], qp_np.coeffs.shape[0]):
            raise ValueError(f"ball must be (P, K) = {(np.asarray(taus).shape[0], qp_np.coeffs.shape[0])}; "
                             f"got {ball.shape}")
        if not np.all(np.isfinite(ball) & (ball >= 0)):
            raise ValueError("ball must be finite and >= 0")
        if np.any(np.asarray(qp_np.exponents)[0] != 0):
            raise ValueError("the quasi-polynomial's first term must be delay-free")
        if qp_np.is_neutral:
            fail = np.full(np.asarray(taus).shape[0], -1, dtype=np.int64)
            return (fail, 0, _no_states(fail.size)) if states else (fail, 0)
    if qp_np.is_neutral:
        return _neutral.walk_counts(qp_np, taus, sigma, max_steps=int(steps) * int(max_passes)), 0
    qp = qp_arrays(qp_np)
    runner = Runner(mesh, chunk)
    taus = np.asarray(taus, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    p0r = _p0_roots(qp_np)
    absp = to_device(_abs_polys(qp_np.coeffs))
    P = taus.shape[0]
    if start is not None and (len(start) != 4 or any(np.shape(a) != (P,) for a in start)):
        raise ValueError(f"start must be 4 arrays (omega_max, z, CE, CE') of shape ({P},)")
    counts = np.full(P, -1, dtype=np.int64)
    ok_in = np.isfinite(sigma)
    idx = np.nonzero(ok_in)[0]
    if bar is not None and idx.size < P:
        bar.update(int(P - idx.size))
    kept = _no_states(P) if states else None
    if idx.size == 0:
        return (counts, 0, kept) if states else (counts, 0)
    t_, s_ = taus[idx], sigma[idx]
    if start is not None:
        om, z, f, g = (np.array(np.asarray(a)[idx]) for a in start)
    elif ball is None:
        om, z, f, g = runner.run(_walk_start_batch, (qp.coeffs, qp.exponents, p0r), (t_, s_))
    else:
        d_ = ball[idx]
        om, z, f, g = runner.run(_walk_ball_start_batch, (qp.coeffs, qp.exponents, p0r), (t_, s_, d_))
    active = np.arange(idx.size)
    budget = int(steps) * int(max_passes)
    used, length, k = 0, int(steps), 0
    while used < budget:
        length = min(length, budget - used)
        if length > steps:
            # the walks least advanced first, so that a chunk's walks finish together and the
            # chunk stops early (:func:`_walk_batch`); points are independent, results unchanged
            active = active[np.argsort(z[active].real / om[active], kind="stable")]
        if ball is None:
            zn, fn, gn = runner.run(_walk_batch, (qp.coeffs, qp.exponents, absp, np.int32(length)),
                                    (t_[active], s_[active], om[active], z[active], f[active], g[active]))
        else:
            zn, fn, gn = runner.run(_walk_ball_batch, (qp.coeffs, qp.exponents, absp, np.int32(length)),
                                    (t_[active], s_[active], d_[active], om[active], z[active], f[active],
                                     g[active]))
        used += length
        k += 1
        if k % 2 == 0 and k >= AP_EVEN_PASSES:
            length = min(4 * length, AP_PASS_CAP)
        if states:
            # a walk that failed in this pass: its state at the pass's start (every step before
            # it held for the whole box)
            at = active[~np.isfinite(zn.real)]
            kept[1][idx[at]], kept[2][idx[at]], kept[3][idx[at]] = z[at], f[at], g[at]
        z[active], f[active], g[active] = zn, fn, gn
        w = zn.real
        still = np.isfinite(w) & (w < om[active])
        if bar is not None:
            bar.update(int(active.size - still.sum()))
        active = active[still]
        if active.size == 0:
            break
    if bar is not None and active.size:
        bar.update(int(active.size))
    res = runner.run(_walk_count_batch, (qp.coeffs, qp.exponents, p0r), (t_, s_, om, z))
    w = z.real
    res = np.where((res < 0) & np.isfinite(w) & (w < om), -2, res)     # -2: the budget ran out
    counts[idx] = res
    if not states:
        return counts, used
    kept[0][idx] = om
    alive = np.isfinite(w)                     # finished or out of steps: the state itself
    kept[1][idx[alive]], kept[2][idx[alive]], kept[3][idx[alive]] = z[alive], f[alive], g[alive]
    return counts, used, kept


def _no_states(P: int):
    """(omega_max, z, CE, CE') of P walks, all NaN (:func:`_walk_counts`, ``states=``)."""
    return (np.full(P, np.nan), np.full(P, np.nan + 0j), np.full(P, np.nan + 0j), np.full(P, np.nan + 0j))


@with_x64
def certify_counts(system, taus, sigma, *, mesh=None, chunk: int | None = None,
                   steps: int = AP_STEPS, max_passes: int = AP_MAX_PASSES, bar=None):
    """Rigorous number of roots with Re s > sigma at delay points taus (P, m).

    Returns (counts, steps used): counts is float64, an exact integer where the walk finished and
    NaN where it did not (a root on or extremely near the line, or more than ``max_passes`` x
    ``steps`` adaptive steps): never a number that could pass for a count."""
    dde = as_linear_dde(system)
    taus = check_taus(taus, dde.n_delays)
    if taus.ndim != 2:
        raise ValueError(f"taus must be (P, m) delay points; got shape {taus.shape}")
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), taus.shape[:1])
    if _matrix.uses_matrix_path(dde):
        counts, used = _matrix.walk_counts(_matrix.matrix_arrays(dde), taus, sigma)
    else:
        counts, used = _walk_counts(dde.qp, taus, sigma, mesh=mesh, chunk=chunk, steps=steps,
                                    max_passes=max_passes, bar=bar)
    return np.where(counts >= 0, counts.astype(np.float64), np.nan), used


@with_x64
def count_right_roots(system: DelaySystem | QuasiPolynomial, taus: ArrayLike, sigma: ArrayLike = 0.0, *,  # noqa: D417
                      max_passes: int | None = None) -> np.ndarray:
    """Number of characteristic roots with Re s > sigma at every delay point (argument principle,
    rigorous adaptive walk along Re s = sigma; see the module docstring).

    Arguments:
        system: DelaySystem or QuasiPolynomial.
        taus: (..., m) delays in seconds.
        sigma: the vertical line (scalar or broadcastable to taus.shape[:-1]).
        max_passes: the step budget, in units of 16 adaptive steps (default None: 2^18 steps on
            the quasi-polynomial path, 2^13 LU steps on the matrix path of large state-space
            systems, where a step costs an n x n LU).

    Returns a float64 array of shape taus.shape[:-1]: the exact count, or NaN where it could not
    be certified (a root on or extremely near the line: move sigma).
    """
    dde = as_linear_dde(system)
    taus = check_taus(taus, dde.n_delays)
    batch = taus.shape[:-1]
    flat = taus.reshape(-1, dde.n_delays)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), batch).reshape(-1)
    if not np.all(np.isfinite(sig)):
        raise ValueError("sigma must be finite (a vertical line Re s = sigma)")
    if flat.shape[0] == 0:
        return np.zeros(batch)
    if max_passes is not None:
        max_passes = integer(max_passes, "max_passes", 1, "units of 16 adaptive steps")
    if _matrix.uses_matrix_path(dde):             # det Delta by LU: no determinant expansion
        # (its passes are _matrix.AP_STEPS steps, ours AP_STEPS: the same step budget as asked)
        kw = {} if max_passes is None else {"max_passes": max(1, max_passes * AP_STEPS // _matrix.AP_STEPS)}
        counts, _ = _matrix.walk_counts(_matrix.matrix_arrays(dde), flat, sig, **kw)
    else:
        counts, _ = _walk_counts(dde.qp, flat, sig, max_passes=AP_MAX_PASSES if max_passes is None else max_passes)
    return np.where(counts >= 0, counts.astype(np.float64), np.nan).reshape(batch)


# --------------------------------------------------------------------------------------------
# A second, sampled count (independent of the walk; tests and cross-checks)
# --------------------------------------------------------------------------------------------

#: The former names of the shared padding helpers (:mod:`jaxctcr._runtime.batching`), still imported by
#: :mod:`jaxctcr._roots.rightmost` and :mod:`jaxctcr._roots.neutral`.
_pow2_bucket = pow2_bucket
_pad_rows = pad_rows


def _count_right_single(qp: QPArrays, p0_roots, tau, sigma, samples: int):
    """Number of roots of CE(.; tau) with Re s > sigma (float), and a quality flag.

    Z = n/2 - (1/pi) * Delta_{omega: 0 -> inf} arg CE(sigma + i omega). The phase is unwrapped on
    [0, Omega] from `samples` points; past Omega the delay-free term dominates, and the remaining
    change is exact: sum over roots r of p0 of (pi/2 - Arg(sigma + i Omega - r)) - Arg(CE/p0).
    ok is False when a phase step reaches pi/2 (under-resolved) or Z is not near an integer.
    """
    n = qp.coeffs.shape[1] - 1
    R = _dominance_radius(qp, tau, sigma)
    omega_max = jnp.maximum(1.05 * R, 1.05 * jnp.max(jnp.abs(p0_roots.imag), initial=0.0) + 1.0)
    # denser near 0 where the phase of low-frequency factors moves; uniform in sqrt spacing
    u = jnp.linspace(0.0, 1.0, samples)
    omegas = omega_max * u * (0.5 + 0.5 * u)
    vals = jax.vmap(lambda w: characteristic(qp, sigma + 1j * w, tau))(omegas)
    steps = jnp.angle(vals[1:] / vals[:-1])
    delta = jnp.sum(steps)
    s_end = sigma + 1j * omega_max
    p0_end = jnp.polyval(qp.coeffs[0], s_end)
    tail = jnp.sum(jnp.pi / 2 - jnp.angle(s_end - p0_roots)) - jnp.angle(vals[-1] / p0_end)
    z = n / 2.0 - (delta + tail) / jnp.pi
    ok = (jnp.max(jnp.abs(steps)) < jnp.pi / 2) & (jnp.abs(z - jnp.round(z)) < 0.1) & jnp.all(
        jnp.isfinite(vals))
    return z, ok


def _count_right_arrays(coeffs, exponents, p0_roots, taus, sigmas, *, samples: int):
    qp = QPArrays(coeffs, exponents)
    return jax.vmap(lambda t, sg: _count_right_single(qp, p0_roots, t, sg, samples))(taus, sigmas)


@functools.lru_cache(maxsize=None)
def _count_right_kernel(samples: int):
    return CachedKernel(_count_right_arrays, (("samples", int(samples)),))


def _count_right_batch(qp: QPArrays, p0_roots, taus, sigmas, samples: int):
    """The sampled count at points taus (P, m) (jitted; exported once per shape:
    :class:`jaxctcr._runtime.cache.CachedKernel`)."""
    return _count_right_kernel(samples)(jnp.asarray(qp.coeffs), jnp.asarray(qp.exponents), jnp.asarray(p0_roots),
                                        taus, sigmas)


def _sampled_counts(qp, roots0, flat, sig, samples: int = 2048, refinements: int = 3):
    """A second, independent count (for tests and cross-checks): the phase of CE sampled at
    `samples` points on [0, Omega], 4x more where a step reaches pi/2. Not rigorous (a fast
    rotation between samples can alias); -1 where it stays under-resolved."""
    out = np.full(flat.shape[0], -1, dtype=np.int64)
    todo = np.arange(flat.shape[0])
    m = samples
    for _ in range(refinements + 1):
        if todo.size == 0:
            break
        b = pow2_bucket(todo.size, 4096)
        z, ok = _count_right_batch(qp, roots0, to_device(pad_rows(flat[todo], b)),
                                   to_device(pad_rows(sig[todo], b)), m)
        z, ok = np.asarray(z)[:todo.size], np.asarray(ok)[:todo.size]
        out[todo[ok]] = np.round(z[ok]).astype(np.int64)
        todo = todo[~ok]
        m *= 4
    return out
