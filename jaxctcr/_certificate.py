"""The certificate: rigorous argument-principle counts of the roots right of a vertical line.

Z(sigma) = the number of roots of CE(.; tau) with Re s > sigma, from the phase change of CE along
s = sigma + i w, w: 0 -> Omega, walked with *rigorous adaptive steps*. On a step [w, w + t] (with
f = CE, v = dCE/dw = i CE', q = |CE''| at w, and M3 a bound on |CE'''| over |s| <= |sigma + i (w + t)|
from the absolute values of the coefficients) Taylor's theorem gives

    CE(w + u) = f + v u + R(u),   |R(u)| <= (q + M3 t / 3) u^2 / 2 =: Mp u^2 / 2   (0 <= u <= t),

so the values of CE on the step lie in the convex set T = {f + v u : 0 <= u <= t} + disc(Mp t^2 / 2).
A step is taken when T provably misses 0, by either of two closed-form rules (the longer step):
the *disc rule* |v| t + Mp t^2 / 2 <= c |f| (T inside the disc of radius c |f| about f), or the
*ray rule* Mp t^2 / 2 <= c d, d the distance from 0 to the ray f + v u, u >= 0 (T inside the
d-neighbourhood of the ray), c = AP_SAFETY < 1. Either way CE has no zero on the step, and since
both end values lie in a convex set that misses 0, the phase change over the step is the
principal argument of CE(w + t) / CE(w) (|.| < pi): the unwrapped phase is exact, not sampled;
where it crosses the negative real axis is decided by the chord (it crosses the real axis on the
same side as the curve). Past the dominance radius Omega the delay-free term dominates every other
term and the rest of the phase change is closed-form (from the roots of p_0). (Against the
first-order rule |v| t + M t^2 / 2 <= c |f| with M a global bound of |CE''|, this takes ~45 %
fewer steps on the rig's window.)

Both the per-point path (:func:`jaxctcr.rightmost_roots`) and the grid path
(:mod:`jaxctcr._fastgrid`) certify with it; :func:`count_right_roots` is its public face.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ._batching import Runner, pad_rows, pow2_bucket, to_device
from ._cache import CachedKernel
from ._charfun import QPArrays, characteristic, qp_arrays, with_x64
from ._realce import _ce_ds, _ce_ds2_line, _hpoly
from . import _matrix
from ._system import as_linear_dde, check_taus

#: Certificate: adaptive steps in the first pass (later passes grow 4x every two passes, up to
#: AP_PASS_CAP steps), and the budget AP_STEPS x AP_MAX_PASSES steps before a point is given up
#: (a line close to a cluster of roots needs many small steps: ~2e4 for a 6-fold root 0.15 away).
AP_STEPS = 16
AP_MAX_PASSES = 16384
AP_PASS_CAP = 4096
#: The first AP_EVEN_PASSES passes all have AP_STEPS steps (finished walks leave after each, so a
#: point runs at most AP_STEPS - 1 steps more than it needs: most need 40-170 on the rig window).
AP_EVEN_PASSES = 8
#: Certificate: |CE| may change by at most AP_SAFETY |CE| on one step (its phase by less than
#: asin(AP_SAFETY) = 64 degrees).
AP_SAFETY = 0.9
#: A step's bound M3 on |CE'''| is taken on [w, w + AP_TUBE_CAP |CE| / |CE'|] first, then on the
#: geometric mean of that and the step it allows (a shorter segment, a smaller bound).
AP_TUBE_CAP = 3.0
#: The ray rule's distance is reduced by AP_ROUND times the point's backward-error scale
#: sum_k |p_k(s)| |e^{-s h_k}| (a margin far above the rounding error of CE and CE').
AP_ROUND = 1e-12
#: Points per kernel call (static shape; padded).
DEFAULT_CHUNK = 16384


def _p0_roots(qp_np) -> jnp.ndarray:
    """Roots of the delay-free polynomial p_0 (the tail of the phase past the dominance radius)."""
    c = np.trim_zeros(qp_np.coeffs[0], "f")
    return to_device(np.roots(c).astype(np.complex128))


def _dominance_radius(qp: QPArrays, tau, sigma, iterations: int = 60):
    """A radius R >= 1 with |c_n| R^n > sum_{i<n} a_i R^i, where
    a_i = |c_{0,i}| + sum_{k>0} |c_{k,i}| e^{-sigma h_k}: for |s| >= R on Re s = sigma the
    delay-free term dominates every other term of CE. Bisection in log R (the upper end is
    returned, so any number of iterations gives a valid radius; 60 give the smallest to ~1e-12)
    with Horner in u = 1/R."""
    h = qp.exponents @ tau
    weights = jnp.exp(-sigma * h)                        # (K,), the k = 0 weight is 1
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


def _abs_polys(coeffs):
    """|coefficients| of p_k, p_k', p_k'' and p_k''' (4, K, n+1), highest degree first, zero-padded."""
    c = np.asarray(coeffs, dtype=np.float64)
    n = c.shape[1] - 1
    deg = np.arange(n, -1, -1, dtype=np.float64)
    d1 = np.zeros_like(c)
    d1[:, 1:] = c[:, :-1] * deg[:-1]
    d2 = np.zeros_like(c)
    d2[:, 2:] = c[:, :-2] * (deg[:-2] * (deg[:-2] - 1))
    d3 = np.zeros_like(c)
    d3[:, 3:] = c[:, :-3] * (deg[:-3] * (deg[:-3] - 1) * (deg[:-3] - 2))
    return np.abs(np.stack([c, d1, d2, d3]))


def _walk_radius(coeffs, exponents, tau, sigma, iterations: int = 14):
    """:func:`jaxctcr._roots._dominance_radius` with 14 bisection steps (~0.3 % in R): any radius
    with the dominance property is valid, and the walk runs once per point."""
    return _dominance_radius(QPArrays(coeffs, exponents), tau, sigma, iterations)


def _walk_start(coeffs, exponents, p0_roots, tau, sigma):
    """Where the walk along Re s = sigma stops (past it the delay-free term dominates), and the
    walk's initial state (w = 0, phase 0, CE and dCE/ds at s = sigma)."""
    R = _walk_radius(coeffs, exponents, tau, sigma)
    omega_max = jnp.maximum(1.05 * R, 1.05 * jnp.max(jnp.abs(p0_roots.imag), initial=0.0) + 1.0)
    fr, fi, gr, gi, _ = _ce_ds(coeffs, exponents @ tau, sigma, jnp.zeros_like(sigma))
    return omega_max, jnp.zeros((), jnp.complex128), jax.lax.complex(fr, fi), jax.lax.complex(gr, gi)


def _line_factors(coeffs, absp, h, weights):
    """What a walk along Re s = sigma needs once per point (weights = e^{-sigma h}): the scale
    polynomial sum_k |c_k| weights_k and the |CE'''| bound polynomial
    sum_k weights_k (|p_k'''| + 3 h_k |p_k''| + 3 h_k^2 |p_k'| + h_k^3 |p_k|) (absolute coefficients:
    a bound over |s| <= r on the line when evaluated at r), summed over the terms (one Horner per
    step instead of one per term and derivative)."""
    scale = jnp.abs(coeffs[0])
    third = absp[3, 0]
    for k in range(1, coeffs.shape[0]):
        hk = h[k]
        scale = scale + jnp.abs(coeffs[k]) * weights[k]
        third = third + weights[k] * (absp[3, k] + 3.0 * hk * absp[2, k] + 3.0 * hk * hk * absp[1, k]
                                      + hk * hk * hk * absp[0, k])
    return scale, third


def _step_length(third, sigma, w, a, b, q, dray):
    """The longer of the disc-rule and ray-rule steps of the module docstring (a = |CE|, b = |CE'|,
    q = |CE''| at w, dray the distance from 0 to the tangent ray less the rounding margin), each
    with M3 taken on [w, w + cap] and the step capped there (valid for any cap): first the cap
    AP_TUBE_CAP a / b, then the geometric mean of that cap and the step it gave."""
    c = AP_SAFETY

    def rules(cap):
        M3 = _hpoly(third, jnp.sqrt(sigma * sigma + (w + cap) * (w + cap)))
        Mp = q + M3 * cap / 3.0
        t_disc = 2.0 * c * a / (b + jnp.sqrt(b * b + 2.0 * c * a * Mp))
        t_ray = jnp.sqrt(2.0 * c * dray / Mp)
        return jnp.minimum(jnp.maximum(t_disc, t_ray), cap)

    cap = jnp.minimum(AP_TUBE_CAP * a / b, 0.5 * (1.0 + jnp.abs(sigma) + w))
    t = rules(cap)
    return jnp.maximum(t, rules(jnp.sqrt(t * cap)))


def _walk_step(coeffs, h, weights, factors, sigma, omega_max, st):
    """One rigorous adaptive step of the phase walk (module docstring; h: the term delays,
    weights: e^{-sigma h}, factors: :func:`_line_factors`); st = (z, CE, CE', CE'', scale) at w,
    z = w + i * (signed crossings of the negative real axis so far). A finished walk
    (w = omega_max) or a failed one (w NaN) is left as it is."""
    scale_poly, third = factors
    z, f, g, f2, sc = st
    w, ph = jnp.real(z), jnp.imag(z)
    fr, fi, gr, gi = jnp.real(f), jnp.imag(f), jnp.real(g), jnp.imag(g)
    a = jnp.sqrt(fr * fr + fi * fi)
    b = jnp.sqrt(gr * gr + gi * gi)
    # v = i CE' = dCE/dw; the ray f + v u comes closest to 0 at u = -Re(conj(v) f) / |v|^2
    vr, vi = -gi, gr
    ahead = vr * fr + vi * fi
    dray = jnp.where(ahead >= 0, a, jnp.abs(vr * fi - vi * fr) / b)
    dray = jnp.maximum(dray - AP_ROUND * sc, 0.0)
    t = _step_length(third, sigma, w, a, b, jnp.abs(f2), dray)
    running = w < omega_max
    w_new = jnp.minimum(w + t, omega_max)
    nfr, nfi, ngr, ngi, nqr, nqi, nscale = _ce_ds2_line(coeffs, h, weights, scale_poly, sigma, w_new)
    # the phase moves by less than pi on a step and the chord crosses the real axis on the side
    # the curve does (both lie in a convex set that misses 0): the principal argument jumps by
    # 2 pi exactly when the chord crosses the negative real axis
    up, up_new = fi >= 0, nfi >= 0
    side = (fr * nfi - fi * nfr) * jnp.where(nfi >= fi, 1.0, -1.0)
    cross = (up != up_new) & (side < 0)
    wind = jnp.where(cross, jnp.where(up, 1.0, -1.0), 0.0)
    bad = ~(jnp.isfinite(nfr) & jnp.isfinite(nfi) & jnp.isfinite(t)) | (
        jnp.sqrt(nfr * nfr + nfi * nfi) <= 1e-13 * nscale) | (
        running & (t <= 1e-12 * jnp.maximum(1.0, w)))
    z = jax.lax.complex(jnp.where(bad, jnp.nan, w_new), ph + jnp.where(running, wind, 0.0))
    return z, jax.lax.complex(nfr, nfi), jax.lax.complex(ngr, ngi), jax.lax.complex(nqr, nqi), nscale


def _walk_resume(coeffs, h, weights, factors, sigma, z, f, g):
    """The walk's full step state at a stored (z, CE, CE'): CE'' and the scale at w, computed again
    at the start of every pass (the stored CE and CE' are kept as they are)."""
    _, _, _, _, qr, qi, sc = _ce_ds2_line(coeffs, h, weights, factors[0], sigma, jnp.real(z))
    return z, f, g, jax.lax.complex(qr, qi), sc


def _walk_count_point(coeffs, exponents, p0_roots, tau, sigma, omega_max, state):
    """Z = number of roots with Re s > sigma from a finished walk (-1 if it is not)."""
    z = state[0]
    w, winding = jnp.real(z), jnp.imag(z)
    h = exponents @ tau
    fr, fi, _, _, _ = _ce_ds(coeffs, h, sigma, omega_max)
    f0r, f0i, _, _, _ = _ce_ds(coeffs, h, sigma, jnp.zeros_like(sigma))
    # unwrapped phase change on [0, omega_max]: principal arguments (Im = -0 read as +0, the
    # convention of the crossing count) plus 2 pi per counter-clockwise crossing
    arg = lambda re, im: jnp.arctan2(jnp.where(im == 0, 0.0, im), re)
    phase = arg(fr, fi) - arg(f0r, f0i) + 2.0 * jnp.pi * winding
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


def _walk_batch(coeffs, exponents, absp, steps, taus, sigma, omega_max, z, f, g):
    """`steps` steps of :func:`_walk_step` at every point of the batch, stopping early once every
    walk of the batch is finished or failed (the steps left would not change any state: the same
    result as running them). steps is a traced scalar: one compilation serves every pass length."""
    h = jax.vmap(lambda t: exponents @ t)(taus)
    weights = jnp.exp(-sigma[:, None] * h)
    factors = jax.vmap(lambda hh, ww: _line_factors(coeffs, absp, hh, ww))(h, weights)
    step = jax.vmap(lambda hh, ww, fa, sg, om, *st: _walk_step(coeffs, hh, ww, fa, sg, om, st))
    resume = jax.vmap(lambda hh, ww, fa, sg, zz, ff, gg: _walk_resume(coeffs, hh, ww, fa, sg, zz, ff, gg))

    def walking(c):
        w = jnp.real(c[1])
        return (c[0] < steps) & jnp.any(jnp.isfinite(w) & (w < omega_max))

    def body(c):
        return (c[0] + 1, *step(h, weights, factors, sigma, omega_max, *c[1:]))

    st = resume(h, weights, factors, sigma, z, f, g)
    _, z, f, g, _, _ = jax.lax.while_loop(walking, body, (jnp.zeros((), jnp.asarray(steps).dtype), *st))
    return z, f, g


def _walk_count_batch(coeffs, exponents, p0_roots, taus, sigma, omega_max, z):
    return jax.vmap(lambda t, sg, om, zz: _walk_count_point(coeffs, exponents, p0_roots, t, sg, om, (zz,)))(
        taus, sigma, omega_max, z)


def _walk_counts(qp_np, taus, sigma, *, mesh=None, chunk: int = DEFAULT_CHUNK,
                 steps: int = AP_STEPS, max_passes: int = AP_MAX_PASSES, bar=None):
    """Rigorous number of roots with Re s > sigma at each point (P, m); internal codes -1 where
    the walk failed (CE ~ 0 on the line) and -2 where it did not finish in `max_passes` x `steps`
    adaptive steps. Returns (counts int64, steps used). A neutral quasi-polynomial is counted by
    :func:`jaxctcr._neutral.walk_counts` (a line right of the essential spectrum, another tail)."""
    if qp_np.is_neutral:
        from . import _neutral
        return _neutral.walk_counts(qp_np, taus, sigma, max_steps=int(steps) * int(max_passes)), 0
    qp = qp_arrays(qp_np)
    runner = Runner(mesh, chunk)
    taus = np.asarray(taus, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    p0r = _p0_roots(qp_np)
    absp = to_device(_abs_polys(qp_np.coeffs))
    P = taus.shape[0]
    counts = np.full(P, -1, dtype=np.int64)
    ok_in = np.isfinite(sigma)
    idx = np.nonzero(ok_in)[0]
    if bar is not None and idx.size < P:
        bar.update(int(P - idx.size))
    if idx.size == 0:
        return counts, 0
    t_, s_ = taus[idx], sigma[idx]
    om, z, f, g = runner.run(_walk_start_batch, (qp.coeffs, qp.exponents, p0r), (t_, s_))
    active = np.arange(idx.size)
    budget = int(steps) * int(max_passes)
    used, length, k = 0, int(steps), 0
    while used < budget:
        length = min(length, budget - used)
        if length > steps:
            # the walks least advanced first, so that a chunk's walks finish together and the
            # chunk stops early (:func:`_walk_batch`); points are independent, results unchanged
            active = active[np.argsort(z[active].real / om[active], kind="stable")]
        zn, fn, gn = runner.run(_walk_batch, (qp.coeffs, qp.exponents, absp, np.int32(length)),
                                (t_[active], s_[active], om[active], z[active], f[active], g[active]))
        used += length
        k += 1
        if k % 2 == 0 and k >= AP_EVEN_PASSES:
            length = min(4 * length, AP_PASS_CAP)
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
    return counts, used


@with_x64
def certify_counts(system, taus, sigma, *, mesh=None, chunk: int = DEFAULT_CHUNK,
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
def count_right_roots(system, taus, sigma=0.0, *, max_passes: int = AP_MAX_PASSES):  # noqa: D417
    """Number of characteristic roots with Re s > sigma at every delay point (argument principle,
    rigorous adaptive walk along Re s = sigma; see the module docstring).

    Arguments:
        system: DelaySystem or QuasiPolynomial.
        taus: (..., m) delays in seconds.
        sigma: the vertical line (scalar or broadcastable to taus.shape[:-1]).
        max_passes: the step budget, in units of 16 adaptive steps (default 2^18 steps).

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
    if _matrix.uses_matrix_path(dde):             # det Delta by LU: no determinant expansion
        counts, _ = _matrix.walk_counts(_matrix.matrix_arrays(dde), flat, sig)
    else:
        counts, _ = _walk_counts(dde.qp, flat, sig, max_passes=max_passes)
    return np.where(counts >= 0, counts.astype(np.float64), np.nan).reshape(batch)


# --------------------------------------------------------------------------------------------
# A second, sampled count (independent of the walk; tests and cross-checks)
# --------------------------------------------------------------------------------------------

#: The former names of the shared padding helpers (:mod:`jaxctcr._batching`), still imported by
#: :mod:`jaxctcr._roots` and :mod:`jaxctcr._neutral`.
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
    :class:`jaxctcr._cache.CachedKernel`)."""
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
