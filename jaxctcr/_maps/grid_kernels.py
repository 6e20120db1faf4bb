"""The certified grid's per-point kernels: Newton on CE(s; tau) in real arithmetic (Horner form),
root prediction from a neighbour, the refinement of a point from its two known neighbours, the
box features and checks of the certificate stage, NU of the tracked roots. Single-point functions,
vmapped once and jitted (:mod:`jaxctcr._maps.fastgrid` drives them in fixed-size chunks)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._charfun.realce import _ce_ds, _horner_real, _sincos, over_terms
from .._roots.axis import AXIS_CLUSTER
from .._roots.rightmost import RESIDUAL_TOL

#: The error bound of a tracked root (relative to max(1, |r|)) below which NU is counted on
#: Re s = 0 rather than read from its sign (:func:`_grid_near_axis`).
GRID_AXIS_SIMPLE = 1e-6
#: Extra Newton iterations on the kept roots of every point.
POLISH_ITERATIONS = 2
#: Real predicted starts get this relative imaginary part (so Newton can leave the real axis).
IMAG_NUDGE = 1e-3
#: Neighbours "agree" when their predicted roots pair up within this (relative to max(1, |s|)).
PAIR_TOL = 0.02
#: Two roots closer than this (relative to max(1, |s|)) are the same root.
DEDUPE_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# Single-point kernels (real arithmetic, Horner; the terms summed by realce.over_terms)
# --------------------------------------------------------------------------------------------

def _newton(coeffs, h, s0, iterations: int):
    """Newton on CE(.; tau) from s0 (complex scalar). Returns (s folded to Im >= 0, relative
    residual). The loop carries one complex value, so XLA fuses each iteration into one loop."""

    def body(_, s):
        x, y = jnp.real(s), jnp.imag(s)
        fr, fi, gr, gi, _ = _ce_ds(coeffs, h, x, y)
        den = gr * gr + gi * gi
        sr = (fr * gr + fi * gi) / den
        si = (fi * gr - fr * gi) / den
        ok = jnp.isfinite(sr) & jnp.isfinite(si)
        sr = jnp.where(ok, sr, 0.0)
        si = jnp.where(ok, si, 0.0)
        # limit wild steps far from a root (keeps iterates bounded), as newton_polish does
        step = jnp.sqrt(sr * sr + si * si)
        lim = 10.0 * jnp.maximum(1.0, jnp.sqrt(x * x + y * y))
        fac = jnp.where(step > lim, lim / jnp.where(step > 0, step, 1.0), 1.0)
        return jax.lax.complex(x - sr * fac, y - si * fac)

    s = jax.lax.fori_loop(0, iterations, body, jnp.asarray(s0, jnp.complex128))
    x, y = jnp.real(s), jnp.imag(s)
    fr, fi, _, _, scale = _ce_ds(coeffs, h, x, y)
    resid = jnp.hypot(fr, fi) / jnp.maximum(scale, jnp.finfo(jnp.float64).tiny)
    return jax.lax.complex(x, jnp.abs(y)), resid


def _top_distinct(z, valid, keep: int):
    """The `keep` distinct values of z (S,) of largest real part, rightmost first, NaN-padded."""
    re = jnp.where(valid, jnp.real(z), -jnp.inf)
    out = []
    for _ in range(keep):
        i = jnp.argmax(re)
        zi = z[i]
        ok = re[i] > -jnp.inf
        out.append(jnp.where(ok, zi, jnp.nan + 0j))
        close = jnp.abs(z - zi) <= DEDUPE_TOL * jnp.maximum(1.0, jnp.abs(zi))
        re = jnp.where(close | ~ok, -jnp.inf, re)
    return jnp.stack(out)


def _pad4(z):
    """Pad the last axis with NaN to a multiple of 4: XLA's CPU loops vectorise along the minor
    axis, and a ragged one (e.g. 10 starts) ran 3x slower per start than 8 or 12."""
    extra = -z.shape[-1] % 4
    if not extra:
        return z
    return jnp.concatenate([z, jnp.full(z.shape[:-1] + (extra,), jnp.nan + 0j, z.dtype)], axis=-1)


def _select_roots(coeffs, h, starts, iterations, keep: int):
    """Newton from every start (S,), then the `keep` rightmost distinct converged roots, polished
    once more (full precision even where convergence was slow); NaN-padded."""
    starts = _pad4(starts)
    ok0 = jnp.isfinite(starts)
    s, resid = _newton(coeffs, h, jnp.where(ok0, starts, 0.0), iterations)
    valid = ok0 & jnp.isfinite(s) & (resid < RESIDUAL_TOL)
    top = _pad4(_top_distinct(s, valid, keep))
    ok = jnp.isfinite(top)
    sp, rp = _newton(coeffs, h, jnp.where(ok, top, 0.0), POLISH_ITERATIONS)
    good = ok & jnp.isfinite(sp) & (rp < RESIDUAL_TOL)
    return jnp.where(good, sp, jnp.where(ok, top, jnp.nan + 0j))[:keep]


def _predict(coeffs, exponents, z, tau_from, tau_to):
    """Euler predictor of a root z of CE(.; tau_from) at tau_to: z + ds/dtau . (tau_to - tau_from),
    ds/dtau . dtau = -(dCE/dtau . dtau) / (dCE/ds),  dCE/dtau . dtau = -s sum_k p_k e^{-s h_k} dh_k
    (eq. (22) with its sign). Real roots are nudged off the real axis, so that Newton (which
    stays on the axis from a real start) can follow a pair of real roots that merge."""
    h = exponents @ tau_from
    dh = exponents @ (tau_to - tau_from)
    x, y = jnp.real(z), jnp.imag(z)
    K, n1 = coeffs.shape
    pr, pi, gr, gi = _horner_real([coeffs[0, i] for i in range(n1)], x, y)
    dr_, di_, gr, gi = over_terms(K, lambda k, acc: _predict_term(coeffs[k], h[k], dh[k], x, y, acc),
                                  (pr * dh[0], pi * dh[0], gr, gi))
    # D = dCE/dtau . dtau = -z * sum_k p_k e_k dh_k ; step = -D / g = z * S / g
    nr, ni = x * dr_ - y * di_, x * di_ + y * dr_
    den = gr * gr + gi * gi
    sr = (nr * gr + ni * gi) / den
    si = (ni * gr - nr * gi) / den
    mod = jnp.sqrt(sr * sr + si * si)
    lim = 0.5 * jnp.maximum(1.0, jnp.sqrt(x * x + y * y))
    fac = jnp.where(mod > lim, lim / jnp.where(mod > 0, mod, 1.0), 1.0)
    ok = jnp.isfinite(sr) & jnp.isfinite(si)
    xn = x + jnp.where(ok, sr * fac, 0.0)
    yn = y + jnp.where(ok, si * fac, 0.0)
    scale = jnp.maximum(1.0, jnp.sqrt(xn * xn + yn * yn))
    yn = jnp.where(jnp.abs(yn) <= 1e-9 * scale, IMAG_NUDGE * scale, yn)
    return jax.lax.complex(xn, yn)


@jax.jit
def _predict_term(row, hk, dhk, x, y, acc):
    """:func:`_predict`'s accumulation of one delayed term (its coefficients, delay and delay step)."""
    dr_, di_, gr, gi = acc
    pr, pi, qr, qi = _horner_real([row[i] for i in range(row.shape[0])], x, y)
    mag = jnp.exp(-x * hk)
    sn, cs = _sincos(y * hk)
    er, ei = mag * cs, -mag * sn
    pr, pi = pr * er - pi * ei, pr * ei + pi * er          # p_k e_k
    ur, ui = qr * er - qi * ei, qr * ei + qi * er          # p_k' e_k
    qr, qi = ur - hk * pr, ui - hk * pi                    # (p_k' - h_k p_k) e_k
    return dr_ + pr * dhk, di_ + pi * dhk, gr + qr, gi + qi


def _refine_point(coeffs, exponents, starts_lo, starts_hi, tau_lo, tau_hi, tau, iterations, keep: int):
    """One grid point between two known neighbours: their roots, carried to tau by the Euler
    predictor, then Newton and the `keep` rightmost distinct roots."""
    ok = jnp.isfinite(starts_lo)
    p_lo = jnp.where(ok, _predict(coeffs, exponents, jnp.where(ok, starts_lo, 0.0), tau_lo, tau), jnp.nan + 0j)
    ok = jnp.isfinite(starts_hi)
    p_hi = jnp.where(ok, _predict(coeffs, exponents, jnp.where(ok, starts_hi, 0.0), tau_hi, tau), jnp.nan + 0j)
    # a complex rightmost pair x +- iy may split into two real roots near x +- y: Newton from
    # x + iy finds one of them; start both from x +- y (real)
    split = []
    for p in (p_lo, p_hi):
        x, y = jnp.real(p[0]), jnp.abs(jnp.imag(p[0]))
        real_top = y <= 2.0 * IMAG_NUDGE * jnp.maximum(1.0, jnp.abs(p[0]))
        split += [jnp.where(real_top, jnp.nan, x + y) + 0j, jnp.where(real_top, jnp.nan, x - y) + 0j]
    starts = jnp.concatenate([p_lo, p_hi, jnp.stack(split)])
    return _select_roots(coeffs, exponents @ tau, starts, iterations, keep)


def _refine_pair_point(coeffs, exponents, starts_lo, starts_hi, tau_lo, tau_hi, tau, iterations, keep: int):
    """The cheap refinement of a point whose two neighbours agree: every tracked root of one
    neighbour, carried to tau by the predictor, has a mutual nearest partner among the other's
    (within PAIR_TOL), the two predictions are averaged into one start per root, and Newton from
    it stays close (within PAIR_TOL) and converges to distinct roots. Returns (roots, ok); where
    ok is False the point goes to :func:`_refine_point` (all starts of both sides)."""
    okl = jnp.isfinite(starts_lo)
    okh = jnp.isfinite(starts_hi)
    p_lo = _predict(coeffs, exponents, jnp.where(okl, starts_lo, 0.0), tau_lo, tau)
    p_hi = _predict(coeffs, exponents, jnp.where(okh, starts_hi, 0.0), tau_hi, tau)
    d = jnp.abs(p_lo[:, None] - p_hi[None, :])
    d = jnp.where(okl[:, None] & okh[None, :], d, jnp.inf)
    j_of_i = jnp.argmin(d, axis=1)
    i_of_j = jnp.argmin(d, axis=0)
    mutual = i_of_j[j_of_i] == jnp.arange(starts_lo.shape[0])
    scale = jnp.maximum(1.0, jnp.abs(p_lo))
    close = jnp.take_along_axis(d, j_of_i[:, None], axis=1)[:, 0] <= PAIR_TOL * scale
    matched = ~okl | (mutual & close)
    start = jnp.where(okl, 0.5 * (p_lo + p_hi[j_of_i]), jnp.nan + 0j)
    start = jnp.where(jnp.abs(jnp.imag(start)) <= 1e-9 * scale, jnp.real(start) + 0j, start)
    h = exponents @ tau
    s, resid = _newton(coeffs, h, jnp.where(okl, start, 0.0), iterations)
    conv = ~okl | ((resid < RESIDUAL_TOL) & (jnp.abs(s - (jnp.real(start) + 1j * jnp.abs(jnp.imag(start))))
                                            <= PAIR_TOL * scale))
    top = _top_distinct(s, okl & jnp.isfinite(s), keep)
    n_distinct = jnp.sum(jnp.isfinite(top))
    ok = (jnp.all(matched) & jnp.all(conv) & (jnp.sum(okl) == jnp.sum(okh))
          & (n_distinct == jnp.minimum(jnp.sum(okl), keep)) & (jnp.sum(okl) > 0))
    return top, ok


def _nu_numpy(roots, block: int = 65536):
    """Roots with Re s > 0 among tracked roots (P, K): complex ones count twice (in blocks of rows:
    the temporaries stay a few MB)."""
    out = np.empty(roots.shape[0], dtype=np.int64)
    with np.errstate(invalid="ignore"):
        for b0 in range(0, roots.shape[0], block):
            r = roots[b0:b0 + block]
            re = r.real
            valid = np.isfinite(re)
            is_real = np.abs(r.imag) <= 1e-9 * np.maximum(1.0, np.abs(r))
            out[b0:b0 + block] = np.sum(np.where(valid & (re > 0), np.where(is_real, 1, 2), 0), axis=1)
    return out


def _grid_near_axis(roots, block: int = 65536):
    """(P,) True where a tracked root's error bound reaches Re s = 0 (:mod:`jaxctcr._roots.axis`):
    GRID_AXIS_SIMPLE * max(1, |r|) for a root, AXIS_CLUSTER * max(1, |r|) where two tracked roots
    lie that close together (a cluster). The tracked roots carry no backward error: the simple
    bound is the one of :func:`jaxctcr._roots.axis.root_radii` at a backward error of 1e-12."""
    out = np.zeros(roots.shape[0], dtype=bool)
    with np.errstate(invalid="ignore"):
        for b0 in range(0, roots.shape[0], block):
            r = roots[b0:b0 + block]
            sc = np.maximum(1.0, np.abs(r))
            d = np.abs(r[:, :, None] - r[:, None, :])
            k = np.arange(r.shape[1])
            d[:, k, k] = np.inf
            clustered = np.any(d <= AXIS_CLUSTER * np.maximum(sc[:, :, None], sc[:, None, :]), axis=2)
            rad = np.where(clustered, AXIS_CLUSTER, GRID_AXIS_SIMPLE) * sc
            out[b0:b0 + block] = np.any(np.isfinite(r) & (np.abs(r.real) <= rad), axis=1)
    return out


def _rows(a, idx):
    """a[idx] along axis 0, a view where idx is every row in order (the common case: no point
    was recomputed), else the gathered copy."""
    n = a.shape[0]
    if idx.size == n and (n == 0 or (idx[0] == 0 and idx[-1] == n - 1)):
        return a
    return a[idx]


# --------------------------------------------------------------------------------------------
# Batched, jitted entry points (vmapped once), optionally sharded over a mesh
# --------------------------------------------------------------------------------------------

def _refine_batch(coeffs, exponents, iterations, starts_lo, starts_hi, taus_lo, taus_hi, taus, *, keep):
    # iterations is a traced scalar: one compilation serves every refinement round
    return jax.vmap(lambda a, b, ta, tb, t: _refine_point(coeffs, exponents, a, b, ta, tb, t, iterations, keep))(
        starts_lo, starts_hi, taus_lo, taus_hi, taus)


def _refine_pair_batch(coeffs, exponents, iterations, starts_lo, starts_hi, taus_lo, taus_hi, taus, *, keep):
    return jax.vmap(lambda a, b, ta, tb, t: _refine_pair_point(coeffs, exponents, a, b, ta, tb, t, iterations, keep))(
        starts_lo, starts_hi, taus_lo, taus_hi, taus)


def _sort_descending(v):
    """v (N,) sorted descending by a bitonic network (padded with -inf to a power of two): the same
    values as ``-jnp.sort(-v)`` for inputs without NaN (the box features mask theirs to -inf), ~3x
    faster than XLA's sort on the CPU for the box's 37 values (14.7 against 45.8 ms per 16384
    rows)."""
    n = v.shape[0]
    size = 1 << max(0, (n - 1).bit_length())
    if size > n:
        v = jnp.concatenate([v, jnp.full((size - n,), -jnp.inf, dtype=v.dtype)])
    k = 2
    while k <= size:
        j = k // 2
        while j >= 1:
            # the pairs (i, i + j) of each block of 2 j as two halves (slices, no gathers: vmapped
            # gathers are ~25x slower); a block sorts descending where its start has bit k clear
            w = v.reshape(size // (2 * j), 2, j)
            a, b = w[:, 0, :], w[:, 1, :]
            hi, lo = jnp.maximum(a, b), jnp.minimum(a, b)
            desc = ((np.arange(size // (2 * j)) * 2 * j) & k == 0)[:, None]
            v = jnp.stack([jnp.where(desc, hi, lo), jnp.where(desc, lo, hi)], axis=1).reshape(size)
            j //= 2
        k *= 2
    return v[:n]


def _box_features_one(E, sg, re, pts, *, gmin):
    """One box of Q = GRID_BOX^2 grid points (:meth:`_GridRun.box_certify`): sg (Q,) their
    per-point lines (NaN: not walked), re (Q, K) their tracked roots' real parts (NaN: none),
    pts (Q, m) their delays. Returns the box's line, whether it walks, its centre (m,) and the
    half-widths (terms,) of its term delays h = E tau about the centre's."""
    use = jnp.isfinite(sg) & jnp.isfinite(re[:, 0])
    finite = jnp.where(jnp.isfinite(re), re, jnp.inf)
    lowest = jnp.min(finite, axis=1)
    L = jnp.max(jnp.where(use, lowest, -jnp.inf))           # above every point's lowest root
    smin = jnp.min(jnp.where(use, sg, jnp.inf))
    T = jnp.minimum(smin, 0.0)                 # the box's lowest line (each below 0 and its s_1)
    R = jnp.where(use[:, None] & (re < T) & (re >= L), re, -jnp.inf)
    # each point's lowest root is <= L, so it is a candidate only where it equals L: the box's
    # values are T, L (where below T) and each point's other K - 1 roots (its lowest dropped by
    # K - 1 selects, no gather): 1 + 1 + Q (K - 1) values, 32 for the 3 x 3 box of 4 roots (64
    # with every root); duplicates of L only add gaps of width 0, which never score
    first = jnp.argmin(finite, axis=1)
    R = jnp.stack([jnp.where(j < first, R[:, j], R[:, j + 1]) for j in range(re.shape[1] - 1)], axis=1)
    Lc = jnp.where(L < T, L, -jnp.inf)
    vals = _sort_descending(jnp.concatenate([T[None], Lc[None], R.reshape(-1)]))  # descending, T first
    gaps = vals[:-1] - vals[1:]
    mids = 0.5 * (vals[:-1] + vals[1:])
    # a gap's width over the square root of its depth below T (1 + T - mid >= 1)
    score = jnp.where(jnp.isfinite(gaps) & (gaps > 0), gaps / jnp.sqrt(1.0 + T - mids), -1.0)
    best = jnp.max(score)
    pick = jnp.argmax(score >= 0.9 * best)
    sig_b = jnp.where(best > 0, mids[pick], smin)
    walk = (jnp.sum(use) >= gmin) & jnp.isfinite(sig_b)
    h = pts @ E.T
    lo_p = jnp.min(jnp.where(use[:, None], pts, jnp.inf), axis=0)
    hi_p = jnp.max(jnp.where(use[:, None], pts, -jnp.inf), axis=0)
    lo_h = jnp.min(jnp.where(use[:, None], h, jnp.inf), axis=0)
    hi_h = jnp.max(jnp.where(use[:, None], h, -jnp.inf), axis=0)
    centre = jnp.where(walk, 0.5 * (lo_p + hi_p), 0.0)
    hc = centre @ E.T
    delta = jnp.where(walk, jnp.maximum(jnp.maximum(hi_h - hc, hc - lo_h), 0.0), 0.0)
    return sig_b, walk, centre, delta


def _box_features_batch(E, sg, re, pts, *, gmin):
    return jax.vmap(lambda a, b, c: _box_features_one(E, a, b, c, gmin=gmin))(sg, re, pts)


def _box_check_one(lb, zb, sg, roots):
    """One grid point against its box's walk (line lb, count zb; -1: none): certified where the
    count equals its tracked roots right of the line (complex ones twice, as in
    :func:`jaxctcr._certify.certificate._gap_line`), the line is below 0 and below its rightmost root,
    and the point was to be walked (a finite per-point line sg, a tracked root)."""
    re = roots.real
    is_real = jnp.abs(roots.imag) <= 1e-9 * jnp.maximum(1.0, jnp.abs(roots))
    right = jnp.isfinite(re) & (re > lb)
    expected = jnp.sum(jnp.where(right, jnp.where(is_real, 1, 2), 0))
    use = jnp.isfinite(sg) & jnp.isfinite(re[0])
    return use & (zb >= 0) & (zb == expected) & (lb < 0) & (lb < re[0])


def _box_check_batch(lb, zb, sg, roots):
    return jax.vmap(_box_check_one)(lb, zb, sg, roots)


