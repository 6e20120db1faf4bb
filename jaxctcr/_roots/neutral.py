"""Rightmost roots of a neutral system, certified right of its essential spectrum.

The difference operator, the essential spectrum bound C_D and the argument-principle count right of
it are in :mod:`jaxctcr._certify.neutral`; this driver places the certificate line between C_D and
the rightmost candidates (shifted lines where a walk cannot pass), polishes the roots, and settles
the ones whose error bounds reach Re s = 0.
"""

from __future__ import annotations

import dataclasses
import jax.numpy as jnp
import numpy as np

from .axis import settle
from .._core.system import as_linear_dde
from .._core.validate import check_taus
from .._core.system import is_neutral, refuse_neutral as refuse  # noqa: F401  (re-exported; they live low in the graph)
from .._runtime.batching import pad_rows as _pad_rows, pow2_bucket as _pow2_bucket
from .polish import ORDER_LADDER, _fold_and_dedupe, _polish_batch, _weights, cluster_detail, report_uncertified
from .._core.results import RightmostRoots
from .._certify.neutral import NEUTRAL_MARGIN, _operator, essential_spectrum_bound, one_delay_zeros, walk_counts


# --------------------------------------------------------------------------------------------
# Rightmost roots of a neutral system
# --------------------------------------------------------------------------------------------

def _margin(C, hmax):
    d = NEUTRAL_MARGIN / max(hmax, 1e-12)
    return min(d, 0.5 * abs(C)) if C < 0 else d


def _line(re_right, count, floor):
    """The certificate line: in the gap below min(Re s_k, 0) among the roots right of floor (sorted
    descending); at floor itself where fewer than k roots lie right of it (or none below that gap)."""
    r = re_right
    if r.size < count:
        return floor
    t = min(r[count - 1], 0.0)
    above = int(np.sum(r >= t))
    if above >= r.size:
        return floor
    upper = min(r[above - 1], t) if above else t
    return 0.5 * (upper + r[above])


def _shifted_neutral_lines(re_right, line, tries: int = 4):
    """Lines to try where the walk along ``line`` (at or above the floor) failed: between it and
    min(0, the rightmost candidate) - the midpoints of the gaps between the candidates' real parts
    (sorted descending, those right of the line) and ``tries`` equally spaced ones - each kept
    1e-3 (relative) away from every candidate, lowest first (the fewest roots to find right of
    it). None where no candidate lies right of the line."""
    r = np.sort(np.asarray(re_right, dtype=np.float64))[::-1]
    r = r[r > line]
    if r.size == 0:
        return []
    top = min(r[0], 0.0) if r[0] > line else r[0]
    if top <= line:
        top = r[0]
    alts = list(0.5 * (r[:-1] + r[1:])) + [line + (top - line) * k / (tries + 1) for k in range(1, tries + 1)]
    if r[0] < 0:
        alts.append(0.5 * r[0])                 # between the rightmost candidate and 0
    alts = sorted({float(v) for v in alts if line < v <= max(top, 0.5 * r[0] if r[0] < 0 else top)})
    return [v for v in alts if np.all(np.abs(r - v) > 1e-3 * max(1.0, abs(v)))]


def _count_on_lines(qp, tau, rr, line):
    """The neutral count right of ``line`` at tau, and where the walk cannot pass it (not provably
    right of the essential spectrum, or a root on it) right of the shifted lines up to the rightmost
    candidate (:func:`_shifted_neutral_lines`). Returns (count, -1 or -2 where none passed; the
    line counted on; the lines tried)."""
    z = int(walk_counts(qp, tau[None], np.array([line]))[0])
    tried = [line]
    if z == -1:
        for alt in _shifted_neutral_lines(rr.real, line):
            tried.append(alt)
            za = int(walk_counts(qp, tau[None], np.array([alt]))[0])
            if za >= 0:
                return za, alt, tried
    return z, line, tried


def _chain_side(qp, a, K, tau, C):
    """'right' or 'left': from which side the roots of CE approach the chain at Re s = C (one delay
    only, the rightmost chain): Newton on CE from zeros of D far up the chain. '' otherwise."""
    op = _operator(a, K, tau)
    if op.a.size == 0 or op.K.shape[1] != 1:
        return ""
    z = one_delay_zeros(op)
    zr = z[np.argmin(np.abs(z))]
    T = float(op.tau_v[0])
    h = qp.exponents @ np.asarray(tau, dtype=np.float64)
    dcoeffs = [np.polyder(ck) for ck in qp.coeffs]
    sides = []
    for big in (2e3, 4e3):
        kk = round(big * T / (2 * np.pi))
        s = -np.log(zr + 0j) / T + 2j * np.pi * kk / T
        zeta = s
        for _ in range(60):
            e = np.exp(-s * h)
            pv = np.array([np.polyval(ck, s) for ck in qp.coeffs])
            f = np.sum(pv * e)
            df = np.sum((np.array([np.polyval(dk, s) for dk in dcoeffs]) - h * pv) * e)
            step = f / df
            s = s - step
            if abs(step) <= 1e-15 * abs(s):     # converged: further steps change nothing
                break
        if abs(s - zeta) > 1.0:
            return ""
        sides.append(np.sign(s.real - zeta.real))
    if sides[0] == sides[1] != 0:
        return "right" if sides[0] > 0 else "left"
    return ""


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class NeutralRightmostRoots(RightmostRoots):
    """Rightmost roots of a neutral system, right of its essential spectrum.

    A :class:`jaxctcr.RightmostRoots` (its fields, and they come first), plus these (keyword-only):

    Attributes:
        essential_spectrum_bound: (...) C_D(tau), the robust bound (see :mod:`jaxctcr._roots.neutral`).
        essential_spectrum_nominal: (...) sup Re of the roots of D at exactly tau.
        nu_infinite: (...) C_D >= 0: infinitely many roots with Re s >= 0 (NU = inf, not stable).
        rightmost_attained: (...) a certified root lies right of the certificate line, so it is the
            rightmost root and attains the spectral abscissa. False where none does: the spectral
            abscissa then lies in [C_D, certificate_line] and may be the supremum C_D, which no root
            attains (chain_side 'left'); ``gamma`` is then the bound -1/certificate_line.
        chain_side: (...) 'right'/'left': the side from which roots approach the rightmost chain
            (one delay); '' where not determined.

    ``roots`` lists the certified roots right of ``certificate_line`` (rightmost first, at most
    ``count``); entries beyond them are NaN: the spectrum left of the line (within the margin of
    the essential spectrum) is not resolved.
    """

    essential_spectrum_bound: np.ndarray
    essential_spectrum_nominal: np.ndarray
    nu_infinite: np.ndarray
    rightmost_attained: np.ndarray
    chain_side: np.ndarray

    @property
    def stable(self):
        with np.errstate(invalid="ignore"):
            re = np.where(self.rightmost_attained, self.rightmost.real, self.certificate_line)
            return np.asarray(self.verified, bool) & ~self.nu_infinite & (re < 0)

    @property
    def gamma(self):
        """-1/Re(s_dom) (seconds) where a root attains the abscissa; -1/certificate_line (an upper
        bound) where none is right of the line; +inf where not stable; NaN where unknown."""
        with np.errstate(invalid="ignore", divide="ignore"):
            re = np.where(self.rightmost_attained, self.rightmost.real, self.certificate_line)
            g = np.where(re < 0, -1.0 / np.where(re < 0, re, -1.0), np.inf)
            g = np.where(self.nu_infinite, np.inf, g)
        return np.where(np.asarray(self.verified, bool), g, np.nan)


def rightmost_roots(system, taus, count, *, order=None, candidates=None, verify=True, chunk=1024,
                    progress=None, strict=False):
    """:func:`jaxctcr.rightmost_roots` for a neutral system (called by it; same arguments)."""
    from .._charfun.quasipoly import qp_arrays
    from .spectral import rightmost_eigenvalues

    dde = as_linear_dde(system)
    qp = dde.qp
    taus = check_taus(taus, dde.n_delays)
    batch = taus.shape[:-1]
    flat = taus.reshape(-1, dde.n_delays)
    P = flat.shape[0]
    a, K = qp.coeffs[:, 0], qp.exponents
    for t in flat:
        _operator(a, K, t)                       # ill-posed points are refused up front
    ess = essential_spectrum_bound(qp, flat)
    C, Cn = ess.bound, ess.nominal
    hmax = (flat @ dde.E.T).max(axis=1, initial=0.0) if dde.E.size else np.zeros(P)
    floor = np.array([c + _margin(c, hm) if np.isfinite(c) else -np.inf for c, hm in zip(C, hmax)])
    nu_inf = C >= 0
    ladder = [N for N in ORDER_LADDER if order is None or N >= order]
    if order is not None and order not in ladder:
        ladder = [int(order)] + ladder
    if not verify:
        ladder = ladder[:1]
    n_cand0 = int(candidates) if candidates is not None else 2 * count + 10
    qpa = qp_arrays(qp)
    A0, A, E = jnp.asarray(dde.A0), jnp.asarray(dde.A), jnp.asarray(dde.E, dtype=jnp.float64)
    Nm = jnp.asarray(dde.N)

    roots_out = np.full((P, count), np.nan + 0j)
    cand_out = np.full((P, count), np.nan + 0j)
    mult_out = np.zeros((P, count), bool)
    res_out = np.full((P, count), np.nan)
    nu = np.full(P, np.nan)
    ver = np.zeros(P, bool)
    orders = np.zeros(P, np.int64)
    lines = np.full(P, np.nan)
    diag = np.full(P, "" if verify else "not-verified: verify=False", dtype=object)
    attained = np.zeros(P, bool)
    nu[nu_inf] = np.inf
    ver[nu_inf] = verify
    for p in np.nonzero(nu_inf)[0]:
        diag[p] = "" if verify else diag[p]
    todo = np.nonzero(~nu_inf)[0]
    for level, N in enumerate(ladder):
        if todo.size == 0:
            break
        last = level == len(ladder) - 1
        n_cand = min(n_cand0 * (1 + level), dde.n * (N + 1))
        pts = jnp.asarray(_pad_rows(flat[todo], _pow2_bucket(todo.size, chunk)))
        ev = rightmost_eigenvalues(A0, A, E, pts, N, n_cand, Nm)
        s, resid, dmeas = (np.asarray(v)[:todo.size] for v in _polish_batch(qpa, ev, pts, 30))
        r, mlt, flag, rres = _fold_and_dedupe(s, resid, dmeas, count)
        failed = []
        for i, p in enumerate(todo):
            keep = np.isfinite(r[i]) & (r[i].real > floor[p])
            rr, mm, ff, re_ = r[i][keep], mlt[i][keep], flag[i][keep], rres[i][keep]
            line = _line(rr.real, count, floor[p])
            kk = min(count, rr.size)
            sel = rr.real > line
            nk = min(count, int(np.sum(sel)))
            w = _weights(rr, mm)
            if verify:
                z, line, tried = _count_on_lines(qp, flat[p], rr, line)
                sel = rr.real > line
                nk = min(count, int(np.sum(sel)))
                expected = int(np.sum(w[sel]))
                good = z >= 0 and z == expected
            else:
                good, z, expected = False, -1, 0
            if good or last or not verify:
                cand_out[p, :kk] = rr[:kk]
                orders[p] = N
                if good:
                    roots_out[p, :nk] = rr[:nk]
                    mult_out[p, :nk] = ff[:nk]
                    res_out[p, :nk] = re_[:nk]
                    ver[p] = True
                    lines[p] = line
                    attained[p] = nk > 0
                    nu[p], ok_axis, why = (v[0] for v in settle(
                        lambda t, sg: walk_counts(qp, t, sg), flat[p][None], rr[None], mm[None], ff[None],
                        re_[None], np.ones(1, bool)))
                    diag[p] = ""
                    if not ok_axis:            # NU not proven: the point is on-axis, unknown
                        roots_out[p], mult_out[p], res_out[p] = np.nan + 0j, False, np.nan
                        ver[p], lines[p], attained[p], nu[p], diag[p] = False, np.nan, False, np.nan, why
                elif verify:
                    if z == -1:
                        diag[p] = (f"line: the neutral argument-principle count along Re s = "
                                   f"{', '.join(f'{v:.6g}' for v in tried)} failed (not provably right of the "
                                   f"essential spectrum, C_D = {C[p]:.6g}, or a root on the line)")
                    elif z == -2:
                        diag[p] = f"line: the walk along Re s = {line:.6g} did not finish within its step budget"
                    elif z > expected:
                        diag[p] = (f"missed-root: {z} roots right of Re s = {line:.6g} by the argument principle, "
                                   f"{expected} found")
                    else:
                        detail = cluster_detail(rr, mm, line)
                        diag[p] = (f"cluster: the argument principle counts {z} roots right of Re s = {line:.6g}, "
                                   f"the polished candidates there are {expected}" + (f", {detail}" if detail else "")
                                   + ": one multiple root or a tight cluster split by rounding")
            else:
                failed.append(p)
        todo = np.array(failed, dtype=np.int64)
    if not verify:
        roots_out = cand_out.copy()
    side = np.array([_chain_side(qp, a, K, flat[p], C[p]) if np.isfinite(C[p]) else "" for p in range(P)],
                    dtype=object)
    shape = lambda v, extra=(): v.reshape(batch + extra)  # noqa: E731
    result = NeutralRightmostRoots(
        taus=taus, roots=shape(roots_out, (count,)), nu=shape(nu), verified=shape(ver),
        multiple=shape(mult_out, (count,)), residual=shape(res_out, (count,)), order=shape(orders),
        certificate_line=shape(lines), candidates=shape(cand_out, (count,)), diagnosis=shape(diag),
        essential_spectrum_bound=shape(C), essential_spectrum_nominal=shape(Cn), nu_infinite=shape(nu_inf),
        rightmost_attained=shape(attained), chain_side=shape(side))
    if verify:
        report_uncertified(result, ver, diag, ladder[-1], strict, stacklevel=3)
    return result


