"""Real-arithmetic single-point kernels of the characteristic quasi-polynomial (eq. (20)).

CE(s; tau) = sum_k p_k(s) e^{-s h_k} and dCE/ds at s = x + iy in real arithmetic, Horner form:
the form the grid continuation (:mod:`jaxctcr._maps.fastgrid`) and the rigorous argument-principle
walk (:mod:`jaxctcr._certify.certificate`) evaluate millions of times. The complex twin used by the
per-point path is :mod:`jaxctcr._charfun.quasipoly`; tests check that the two agree.

The sum over the terms (:func:`over_terms`) is unrolled for up to TERM_UNROLL delayed terms (one
fused loop body: the fastest code for the rig's 3 terms or an 8-state chain's 6) and a ``lax``
loop beyond: the traced size, and so the compile time, then no longer grows with the number of
terms, and for many terms (a dense 8-state two-delay system has 45) the loop also runs faster than
the unrolled body (figures: ``benchmarks/README.md``, any_system.py).
Each term's accumulation is a jitted function (``_*_term``): JAX traces it once and every term's
call reuses that trace (under the kernels' ``vmap``, tracing each term's few hundred operations
anew cost as much as compiling the kernel), and XLA inlines the calls, so the compiled code is
that of the unrolled sum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

#: Delayed terms summed in unrolled code; more are summed by a loop (module docstring).
TERM_UNROLL = 8
#: Terms per iteration of that loop. One: each further copy of the term's body grew the kernels'
#: compile time in proportion and bought little speed (figures: ``benchmarks/README.md``).
LOOP_UNROLL = 1


def over_terms(K: int, body, acc):
    """``acc = body(k, acc)`` for the delayed terms k = 1..K-1, in order: unrolled (k a Python int)
    for up to TERM_UNROLL of them, else a ``lax.fori_loop`` (k traced, LOOP_UNROLL terms per pass)."""
    if K - 1 <= TERM_UNROLL:
        for k in range(1, K):
            acc = body(k, acc)
        return acc
    return jax.lax.fori_loop(1, K, body, acc, unroll=LOOP_UNROLL)

# sin and cos together (fdlibm's Cody-Waite reduction by pi/2 in three parts and its kernel
# polynomials on [-pi/4, pi/4]): within 1 ulp of libm for |x| < 1e6, ~10x cheaper than XLA's
# separate sin and cos on CPU, which dominated every evaluation of CE.
_PIO2 = (1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _sincos(x):
    """(sin x, cos x) for float64 x."""
    k = jnp.round(x * (2.0 / np.pi))
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    ps = _SIN[5]
    for c in _SIN[4::-1]:
        ps = ps * z + c
    pc = _COS[5]
    for c in _COS[4::-1]:
        pc = pc * z + c
    sr = r + r * z * ps
    cr = 1.0 - 0.5 * z + z * z * pc
    q = k - 4.0 * jnp.floor(k * 0.25)
    s = jnp.where(q == 0, sr, jnp.where(q == 1, cr, jnp.where(q == 2, -sr, -cr)))
    c = jnp.where(q == 0, cr, jnp.where(q == 1, -sr, jnp.where(q == 2, -cr, sr)))
    return s, c


def _horner_real(row, x, y):
    """p(s) and p'(s) at s = x + iy in real arithmetic (Horner); row: coefficients, highest first.
    Returns (pr, pi, dr, di) (:func:`_horner_real2` without the second derivative, which the
    compiler drops: the same operations)."""
    return _horner_real2(row, x, y)[:4]


def _ce_ds(coeffs, h, x, y):
    """CE, dCE/ds and the backward-error scale sum_k sum_i |c_ki| |s|^i |e^{-s h_k}| at s = x + iy
    for one delay point.

    coeffs (K, n+1) highest degree first, term 0 delay-free; h (K,) the term delays.
    Returns (fr, fi, gr, gi, scale)."""
    K, n1 = coeffs.shape
    r = jnp.sqrt(x * x + y * y)
    # term 0 (delay-free); the backward-error scale of a term: sum_i |c_ki| |s|^i |e^{-s h_k}| (see
    # jaxctcr._charfun.quasipoly.characteristic_and_ds)
    pr, pi, dr, di = _horner_real([coeffs[0, i] for i in range(n1)], x, y)
    acc = (pr, pi, dr, di, _hpoly(jnp.abs(coeffs[0]), r))
    return over_terms(K, lambda k, acc: _ce_ds_term(coeffs[k], h[k], x, y, r, acc), acc)


@jax.jit
def _ce_ds_term(row, hk, x, y, r, acc):
    """:func:`_ce_ds`'s accumulation of one delayed term (row: its coefficients, hk: its delay):
    :func:`_ce_ds_line_term` at mag = e^{-x h_k}, and the term's backward-error scale."""
    mag = jnp.exp(-x * hk)
    fr, fi, gr, gi = _ce_ds_line_term(row, hk, mag, x, y, acc[:4])
    return fr, fi, gr, gi, acc[4] + _hpoly(jnp.abs(row), r) * mag


def _ce_ds_line(coeffs, h, mags, scale_poly, x, y):
    """:func:`_ce_ds` on a vertical line Re s = x where the per-line factors are known:
    mags (K,) = e^{-x h_k} (mags[0] unused) and scale_poly (n+1,) = sum_k |c_k| mags_k (so the
    scale is one Horner). CE and dCE/ds are computed exactly as by :func:`_ce_ds` (the same
    operations); the scale may differ from it by rounding."""
    K, n1 = coeffs.shape
    pr, pi, dr, di = _horner_real([coeffs[0, i] for i in range(n1)], x, y)
    fr, fi, gr, gi = over_terms(K, lambda k, acc: _ce_ds_line_term(coeffs[k], h[k], mags[k], x, y, acc),
                                (pr, pi, dr, di))
    return fr, fi, gr, gi, _hpoly(scale_poly, jnp.sqrt(x * x + y * y))


@jax.jit
def _ce_ds_line_term(row, hk, mag, x, y, acc):
    """:func:`_ce_ds_line`'s accumulation of one delayed term (mag = e^{-x h_k})."""
    fr, fi, gr, gi = acc
    pr, pi, dr, di = _horner_real([row[i] for i in range(row.shape[0])], x, y)
    sn, cs = _sincos(y * hk)
    er, ei = mag * cs, -mag * sn
    tr, ti = pr * er - pi * ei, pr * ei + pi * er
    ur, ui = dr - hk * pr, di - hk * pi
    qr, qi = ur * er - ui * ei, ur * ei + ui * er
    return fr + tr, fi + ti, gr + qr, gi + qi


def _horner_real2(row, x, y):
    """:func:`_horner_real` with the second derivative: (pr, pi, dr, di, d2r, d2i), p'' = 2 * the
    third accumulator of the Horner scheme."""
    pr = jnp.zeros_like(x)
    pi = jnp.zeros_like(x)
    dr = jnp.zeros_like(x)
    di = jnp.zeros_like(x)
    er = jnp.zeros_like(x)
    ei = jnp.zeros_like(x)
    for c in row:
        er, ei = er * x - ei * y + dr, er * y + ei * x + di
        dr, di = dr * x - di * y + pr, dr * y + di * x + pi
        pr, pi = pr * x - pi * y + c, pr * y + pi * x
    return pr, pi, dr, di, 2.0 * er, 2.0 * ei


def _ce_ds2_line(coeffs, h, mags, scale_poly, x, y):
    """:func:`_ce_ds_line` with the second derivative: (fr, fi, gr, gi, g2r, g2i, scale), where
    d^2 CE / ds^2 = sum_k (p_k'' - 2 h_k p_k' + h_k^2 p_k) e^{-s h_k}."""
    K, n1 = coeffs.shape
    first = _horner_real2([coeffs[0, i] for i in range(n1)], x, y)
    fr, fi, gr, gi, qr, qi = over_terms(
        K, lambda k, acc: _ce_ds2_line_term(coeffs[k], h[k], mags[k], x, y, acc), first)
    return fr, fi, gr, gi, qr, qi, _hpoly(scale_poly, jnp.sqrt(x * x + y * y))


@jax.jit
def _ce_ds2_line_term(row, hk, mag, x, y, acc):
    """:func:`_ce_ds2_line`'s accumulation of one delayed term (mag = e^{-x h_k})."""
    fr, fi, gr, gi, qr, qi = acc
    pr, pi, dr, di, er, ei = _horner_real2([row[i] for i in range(row.shape[0])], x, y)
    sn, cs = _sincos(y * hk)
    cr, ci = mag * cs, -mag * sn
    ur, ui = dr - hk * pr, di - hk * pi
    vr, vi = er - 2.0 * hk * dr + hk * hk * pr, ei - 2.0 * hk * di + hk * hk * pi
    return (fr + pr * cr - pi * ci, fi + pr * ci + pi * cr,
            gr + ur * cr - ui * ci, gi + ur * ci + ui * cr,
            qr + vr * cr - vi * ci, qi + vr * ci + vi * cr)


def _hpoly(c, r):
    """Horner evaluation of a real polynomial (coefficients c, highest first) at real r."""
    v = jnp.zeros_like(r)
    for i in range(c.shape[0]):
        v = v * r + c[i]
    return v
