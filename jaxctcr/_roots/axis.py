"""NU on the right line: the count that proves NU where a root's error bound reaches Re s = 0.

A certificate line below every tracked root proves *how many* roots lie right of it, not on which
side of Re s = 0 each of them is: NU read from the signs of the polished roots' real parts is
proven only where every root's error bound excludes Re s = 0. Each polished root r gets a radius:

* a simple root (|CE'| |s| / scale >= MULTIPLE_TOL, scale the backward-error scale): Newton's
  forward error is |CE| / |CE'| <= (backward error) |s| / MULTIPLE_TOL to first order; the
  radius is that with the backward error floored at AXIS_ROUNDING (the rounding of CE itself),
  times max(1, |r|) / |s| (never below the absolute floor near s = 0);
* a numerically multiple root (a cluster): AXIS_CLUSTER * max(1, |r|) (the cluster's radius: a
  double root's Newton accuracy is about sqrt(eps) relative, a triple one's eps^(1/3)).

Where no root's disc meets Re s = 0, the signs decide NU. Elsewhere NU is counted on Re s = 0
itself (a rigorous argument-principle walk: its count is NU, whatever the roots' signs); where
that walk cannot pass (a root on, or within rounding of, the axis) the lines Re s = -e and
Re s = +e (e from twice the widest radius up, x16 per try) are counted: equal counts prove the
strip -e < Re s <= e empty and NU is the count; different counts prove that many roots in the
strip, so NU is only known to lie between them: the point is **on-axis** (on a stability
boundary within the roots' error bounds), unknown rather than certified.
"""

from __future__ import annotations

import numpy as np

from .polish import MULTIPLE_TOL, _weights

#: The backward error below which a root's is taken as this (the rounding of CE itself).
AXIS_ROUNDING = 1e-15
#: The radius of a numerically multiple root (a cluster), relative to max(1, |r|).
AXIS_CLUSTER = 1e-4
#: Tries of the strip lines Re s = -e, +e (e grows AXIS_GROWTH-fold per try).
AXIS_TRIES = 3
AXIS_GROWTH = 16.0


def root_radii(roots, multiple, residual):
    """Error bound of every polished root (P, C) (module docstring); NaN where no root."""
    roots = np.asarray(roots)
    scale = np.maximum(1.0, np.abs(roots))
    be = np.maximum(np.where(np.isfinite(residual), residual, AXIS_ROUNDING), AXIS_ROUNDING)
    simple = be / MULTIPLE_TOL * scale
    r = np.where(np.asarray(multiple, dtype=bool), AXIS_CLUSTER * scale, simple)
    return np.where(np.isfinite(roots), r, np.nan)


def near_axis(roots, radii):
    """(P,) True where some root's disc of its radius meets Re s = 0."""
    with np.errstate(invalid="ignore"):
        return np.any(np.isfinite(roots) & (np.abs(np.real(roots)) <= radii), axis=1)


def _fmt_roots(rr):
    return ", ".join(f"{z.real:.3g}{z.imag:+.6g}i" for z in rr)


def axis_nu(counts, taus, roots, multiple, radii):
    """NU at points whose roots' discs reach Re s = 0 (module docstring).

    ``counts(taus, sigma)`` -> int counts (negative where the walk failed), rigorous. Returns
    (nu (P,) float, NaN where not proven; reason (P,) strings, '' where proven)."""
    P = taus.shape[0]
    nu = np.full(P, np.nan)
    reason = np.full(P, "", dtype=object)
    if P == 0:
        return nu, reason
    z0 = np.asarray(counts(taus, np.zeros(P)))
    ok0 = z0 >= 0
    nu[ok0] = z0[ok0]
    todo = np.nonzero(~ok0)[0]
    with np.errstate(invalid="ignore"):
        near = np.isfinite(roots) & (np.abs(np.real(roots)) <= radii)
        widest = np.nanmax(np.where(near, radii, np.nan), axis=1)
    scale = np.maximum(1.0, np.nanmax(np.where(near, np.abs(roots), np.nan), axis=1))
    eps = np.maximum(2.0 * np.where(np.isfinite(widest), widest, 0.0), 1e-6 * scale)
    last = {}
    for _ in range(AXIS_TRIES):
        if todo.size == 0:
            break
        e = eps[todo]
        a = np.asarray(counts(taus[todo], -e))
        b = np.asarray(counts(taus[todo], e))
        both = (a >= 0) & (b >= 0)
        for i in np.nonzero(both)[0]:
            p = todo[i]
            if a[i] == b[i]:
                nu[p] = b[i]
            else:
                rr = roots[p][near[p]]
                reason[p] = (f"on-axis: {int(a[i] - b[i])} roots in the strip {-e[i]:.3g} < Re s <= {e[i]:.3g} "
                             f"({int(a[i])} right of Re s = {-e[i]:.3g}, {int(b[i])} right of Re s = {e[i]:.3g}, "
                             f"argument principle; the walk along Re s = 0 could not pass); NU is between "
                             f"{int(b[i])} and {int(a[i])}: the point is on a stability boundary within the "
                             f"roots' error bounds (polished roots there: {_fmt_roots(rr)})")
        for i in np.nonzero(~both)[0]:
            last[todo[i]] = e[i]
        todo = todo[~both]
        eps[todo] *= AXIS_GROWTH
    for p in todo:
        rr = roots[p][near[p]]
        reason[p] = (f"on-axis: polished roots within their error bounds of Re s = 0 ({_fmt_roots(rr)}); "
                     f"the walks along Re s = 0 and Re s = +/-{last.get(p, eps[p]):.3g} could not pass, so "
                     "neither side is proven: the point is on a stability boundary")
    return nu, reason


def settle(counts, taus, roots, mult, flag, resid, ok):
    """NU of certified points ``ok`` (P,) of a driver (roots (P, C) polished, with multiplicity
    ``mult``, multiple flags ``flag`` and backward errors ``resid``): from the roots' signs where
    their discs miss Re s = 0, else :func:`axis_nu`. Returns (nu (P,), still certified (P,),
    reasons (P,) strings: the on-axis diagnosis where NU is not proven)."""
    with np.errstate(invalid="ignore"):
        nu = np.sum(np.where(roots.real > 0, _weights(roots, mult), 0), axis=1).astype(np.float64)
    radii = root_radii(roots, flag, resid)
    check = np.nonzero(np.asarray(ok, dtype=bool) & near_axis(roots, radii))[0]
    good = np.asarray(ok, dtype=bool).copy()
    reason = np.full(roots.shape[0], "", dtype=object)
    if check.size:
        n2, r2 = axis_nu(counts, taus[check], roots[check], flag[check], radii[check])
        nu[check] = n2
        good[check] = np.isfinite(n2)
        reason[check] = r2
    return nu, good, reason
