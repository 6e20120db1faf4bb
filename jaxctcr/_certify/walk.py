"""The certificate's phase walk: rigorous adaptive steps along a vertical line s = sigma + i w.

The number of roots right of the line comes from the phase change of CE along it
(:mod:`jaxctcr._certify.certificate`, and the neutral count of :mod:`jaxctcr._roots.neutral`). On a step
[w, w + t] (with f = CE, v = dCE/dw = i CE', q = |CE''| at w, and M3 a bound on |CE'''| over |s| <= |sigma + i (w + t)|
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
same side as the curve). (Against the first-order rule |v| t + M t^2 / 2 <= c |f| with M a global
bound of |CE''|, this takes ~45 % fewer steps on the rig's window.)

The batch kernel :func:`_walk_batch` runs a pass of steps at every point of a batch; the state
between passes is (z, CE, CE') with z = w + i * (signed crossings of the negative real axis).

**One walk for a box of delays** (:func:`_walk_ball_batch`, ``ball=`` of
:func:`jaxctcr._certify.certificate._walk_counts`). Let h = E tau be the term delays at the walk's point
(E = the exponents, h_0 = 0: the term p_0 is delay-free) and
B = {tau' : h' = E tau' >= 0, |h'_k - h_k| <= delta_k (k >= 1)}, a convex (so connected) set of
delay points. At s' = sigma + i w' and tau' in B, with d_k = h'_k - h_k,

    CE(s'; tau') - CE(s'; tau) = sum_{k>=1} p_k(s') e^{-s' h_k} (e^{-s' d_k} - 1),

and |e^{-s' h_k}| = e^{-sigma h_k} exactly (whatever the sign of sigma), |e^z - 1| <= e^{|z|} - 1,
|p_k(s')| <= |p_k|(|s'|) (the polynomial of the absolute coefficients): on a step [w, w + t]
(|s'| <= r = |sigma + i (w + t)|)

    |CE(s'; tau') - CE(s'; tau)| <= E(r) := sum_{k>=1} e^{-sigma h_k} |p_k|(r) (e^{r delta_k} - 1),

increasing in r. So CE(s'; tau') lies in the convex set T_B = T + disc(E(r)), T the set of the
centre's step above. The box walk takes a step only when T_B misses 0, by the same two rules with
the perturbation added: the disc rule |v| t + Mp t^2 / 2 + E(r) <= c |f| (T_B inside the disc of
radius c |f| about f) or the ray rule Mp t^2 / 2 + E(r) <= c d (T_B inside the c d-neighbourhood
of the ray f + v u, u >= 0, which misses 0 by d); the steps are computed as before with the budgets
c |f| - E(r_cap) and c d - E(r_cap) at the step's cap (a step never passes its cap, so E(r) <=
E(r_cap)); a budget <= 0 gives t = 0 and the walk fails (-1). T subset of T_B, so the centre's own
phase is unwrapped exactly as before: the box walk's count is the centre's count.
The walk ends at Omega_B >= 1.05 R_B, R_B the dominance radius with the box's largest weights
e^{-sigma h'_k} <= e^{-sigma h_k + |sigma| delta_k} (from -sigma d_k <= |sigma| delta_k) in the
coefficients a_i: for |s| >= R_B and Re s >= sigma, |e^{-s h'_k}| = e^{-Re s h'_k} <=
e^{-sigma h'_k} (h'_k >= 0), so |p_0(s)| > sum_{k>=1} |p_k(s) e^{-s h'_k}| and CE(s; tau') != 0
there, for every tau' in B (no root of any tau' in B lies right of the line beyond R_B: a retarded
quasi-polynomial has no roots coming from infinity there). Hence on the contour made of the segment
Re s = sigma, |Im s| <= R (R >= Omega_B), and the arc |s| = R, Re s >= sigma, CE(.; tau') != 0 for
every tau' in B (the walk covers 0 <= Im s <= Omega_B, conjugate symmetry Im s < 0 - real
coefficients, real delays - and dominance the rest). The argument-principle count on that contour
is an integer, continuous in tau' (CE is continuous in (s, tau') and bounded away from 0 on the
compact contour x B), so constant on the connected B: every delay point of B has the centre's
number of roots right of the line. (Neutral quasi-polynomials are not covered: their roots do
come from infinity; they stay on the per-point path.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._charfun.realce import _ce_ds2_line, _hpoly, over_terms

#: Adaptive steps in a walk's first pass (later passes grow 4x every two passes, up to
#: AP_PASS_CAP steps).
AP_STEPS = 16
AP_PASS_CAP = 4096
#: The step rules' safety factor c < 1 (module docstring): the set the step's values lie in stays
#: within c times the distance that keeps it off 0.
AP_SAFETY = 0.9
#: A step's bound M3 on |CE'''| is taken on [w, w + AP_TUBE_CAP |CE| / |CE'|] first, then on the
#: geometric mean of that and the step it allows (a shorter segment, a smaller bound).
AP_TUBE_CAP = 3.0
#: The ray rule's distance is reduced by AP_ROUND times the point's backward-error scale
#: sum_k |p_k(s)| |e^{-s h_k}| (a margin far above the rounding error of CE and CE').
AP_ROUND = 1e-12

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


def _line_factors(coeffs, absp, h, weights):
    """What a walk along Re s = sigma needs once per point (weights = e^{-sigma h}): the scale
    polynomial sum_k |c_k| weights_k and the |CE'''| bound polynomial
    sum_k weights_k (|p_k'''| + 3 h_k |p_k''| + 3 h_k^2 |p_k'| + h_k^3 |p_k|) (absolute coefficients:
    a bound over |s| <= r on the line when evaluated at r), summed over the terms (one Horner per
    step instead of one per term and derivative)."""
    def term(k, acc):
        scale, third = acc
        hk = h[k]
        return (scale + jnp.abs(coeffs[k]) * weights[k],
                third + weights[k] * (absp[3, k] + 3.0 * hk * absp[2, k] + 3.0 * hk * hk * absp[1, k]
                                      + hk * hk * hk * absp[0, k]))

    return over_terms(coeffs.shape[0], term, (jnp.abs(coeffs[0]), absp[3, 0]))


def _expm1_bound(x):
    """An upper bound of e^x - 1 for x >= 0 without a transcendental: x (1 + x/2 + (e/6) x^2) for
    x <= 1 (the Taylor remainder x^3 e^xi / 6 <= e x^3 / 6; e/6 = 0.45305 taken as 0.4531), +inf
    beyond (a box that wide in its term delays at this |s| fails anyway); times 1 + 2e-15 for the
    rounding of its own evaluation (a few ulp), so that it stays above the correctly rounded
    e^x - 1 for small x too."""
    return jnp.where(x <= 1.0, x * (1.0 + x * (0.5 + 0.4531 * x)) * (1.0 + 2e-15), jnp.inf)


def _box_perturbation(absp, weights, delta, r):
    """E(r) = sum_{k>=1} e^{-sigma h_k} |p_k|(r) (e^{r delta_k} - 1) (module docstring, "one walk
    for a box of delays"): a bound on |CE(s'; tau') - CE(s'; tau)| over |s'| <= r on the line and
    every tau' of the box |h'_k - h_k| <= delta_k (weights = e^{-sigma h})."""
    def term(k, e):
        return e + weights[k] * _hpoly(absp[0, k], r) * _expm1_bound(r * delta[k])

    return over_terms(absp.shape[1], term, jnp.zeros_like(r))


def _step_length(third, sigma, w, a, b, q, dray, box=None):
    """The longer of the disc-rule and ray-rule steps of the module docstring (a = |CE|, b = |CE'|,
    q = |CE''| at w, dray the distance from 0 to the tangent ray less the rounding margin), each
    with M3 taken on [w, w + cap] and the step capped there (valid for any cap): first the cap
    AP_TUBE_CAP a / b, then the geometric mean of that cap and the step it gave.
    ``box`` = (absp, weights, delta): the box walk's steps (module docstring): both budgets less
    the perturbation bound E at the cap's |s| (0 where nothing is left: the walk then fails); a
    third try at an 8x shorter cap (a smaller E)."""
    c = AP_SAFETY

    def rules(cap):
        r = jnp.sqrt(sigma * sigma + (w + cap) * (w + cap))
        M3 = _hpoly(third, r)
        Mp = q + M3 * cap / 3.0
        ca, cd = c * a, c * dray
        if box is not None:
            e = _box_perturbation(*box, r)
            ca, cd = jnp.maximum(ca - e, 0.0), jnp.maximum(cd - e, 0.0)
        t_disc = 2.0 * ca / (b + jnp.sqrt(b * b + 2.0 * ca * Mp))
        t_ray = jnp.sqrt(2.0 * cd / Mp)
        return jnp.minimum(jnp.maximum(t_disc, t_ray), cap)

    cap = jnp.minimum(AP_TUBE_CAP * a / b, 0.5 * (1.0 + jnp.abs(sigma) + w))
    t = rules(cap)
    t = jnp.maximum(t, rules(jnp.sqrt(t * cap)))
    if box is not None:
        t = jnp.maximum(t, rules(0.125 * cap))
    return t


def _walk_step(coeffs, h, weights, factors, sigma, omega_max, st, box=None):
    """One rigorous adaptive step of the phase walk (module docstring; h: the term delays,
    weights: e^{-sigma h}, factors: :func:`_line_factors`); st = (z, CE, CE', CE'', scale) at w,
    z = w + i * (signed crossings of the negative real axis so far). A finished walk
    (w = omega_max) or a failed one (w NaN) is left as it is. ``box`` = (absp, delta): the box
    walk's step (valid for every delay point of the box, module docstring)."""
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
    t = _step_length(third, sigma, w, a, b, jnp.abs(f2), dray,
                     None if box is None else (box[0], weights, box[1]))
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


def _walk_passes(coeffs, exponents, absp, steps, taus, sigma, omega_max, z, f, g, delta=None):
    h = jax.vmap(lambda t: exponents @ t)(taus)
    weights = jnp.exp(-sigma[:, None] * h)
    factors = jax.vmap(lambda hh, ww: _line_factors(coeffs, absp, hh, ww))(h, weights)
    if delta is None:
        step = jax.vmap(lambda hh, ww, fa, sg, om, *st: _walk_step(coeffs, hh, ww, fa, sg, om, st))
        extra = ()
    else:
        step = jax.vmap(lambda hh, ww, fa, sg, om, dd, *st: _walk_step(coeffs, hh, ww, fa, sg, om, st, (absp, dd)))
        extra = (delta,)
    resume = jax.vmap(lambda hh, ww, fa, sg, zz, ff, gg: _walk_resume(coeffs, hh, ww, fa, sg, zz, ff, gg))

    def walking(c):
        w = jnp.real(c[1])
        return (c[0] < steps) & jnp.any(jnp.isfinite(w) & (w < omega_max))

    def body(c):
        return (c[0] + 1, *step(h, weights, factors, sigma, omega_max, *extra, *c[1:]))

    st = resume(h, weights, factors, sigma, z, f, g)
    _, z, f, g, _, _ = jax.lax.while_loop(walking, body, (jnp.zeros((), jnp.asarray(steps).dtype), *st))
    return z, f, g


def _walk_batch(coeffs, exponents, absp, steps, taus, sigma, omega_max, z, f, g):
    """`steps` steps of :func:`_walk_step` at every point of the batch, stopping early once every
    walk of the batch is finished or failed (the steps left would not change any state: the same
    result as running them). steps is a traced scalar: one compilation serves every pass length."""
    return _walk_passes(coeffs, exponents, absp, steps, taus, sigma, omega_max, z, f, g)


def _walk_ball_batch(coeffs, exponents, absp, steps, taus, sigma, delta, omega_max, z, f, g):
    """:func:`_walk_batch` for the box walk (module docstring, "one walk for a box of delays"):
    delta (P, K) the box's half-widths in the term delays h_k (delta[:, 0] unused)."""
    return _walk_passes(coeffs, exponents, absp, steps, taus, sigma, omega_max, z, f, g, delta)
