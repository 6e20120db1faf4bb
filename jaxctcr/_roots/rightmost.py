"""Rightmost characteristic roots: spectral candidates, Newton polish, and a certificate.

Pipeline per delay point (all batched, float64/complex128):

1. eigenvalues of the Chebyshev collocation of the infinitesimal generator
   (:mod:`jaxctcr._roots.spectral`), order N from a small static ladder;
2. Newton polish of the rightmost candidates on CE(s; tau) (eq. (20)), accepted when the
   backward error |CE| / sum_k sum_i |c_ki| |s|^i |e^{-s h_k}| is below RESIDUAL_TOL;
   deduplication, conjugate folding (one member per pair, Im >= 0);
3. a certificate: the rigorous argument-principle walk of :mod:`jaxctcr._certify.certificate` counts the
   roots right of a vertical line placed in the gap below the k-th root (and below Re s = 0, so
   that NU is exact). A point whose count differs from the polished roots found there is
   diagnosed and escalated before it climbs the order ladder:

   * ``line``: the walk could not pass the line (a root on or very near it) -> shifted lines;
   * ``missed-root``: more roots counted than found -> the count itself locates the missing
     root (bisection of the line's abscissa until the count changes, then Newton from the
     minima of |CE| on that line), then a higher order with more candidates;
   * ``cluster``: fewer counted than found (a multiple root split by rounding, or a cluster);
   * ``overflow``: CE is not finite on the line; ``residual``: the rightmost candidates were
     rejected by the backward-error test; ``no-candidate``: nothing converged;
   * ``on-axis``: a certified root's error bound reaches Re s = 0 and neither the count on the
     axis nor those either side of it prove NU (:mod:`jaxctcr._roots.axis`): a stability boundary.

   A point that no level certifies is returned as **unknown**: its roots, ``nu`` and ``gamma``
   are NaN, ``stable`` is False, ``verified`` False, and ``diagnosis`` says why (the polished
   but uncertified candidates stay in ``candidates``). ``strict=True`` raises instead.

The argument-principle count is independent of the spectral method: it only evaluates CE along
the line Re s = sigma, with a provable bound past which the delay-free term dominates.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import pad_rows, pow2_bucket, to_device
from .._runtime.cache import CachedKernel
from .._certify.certificate import (_dominance_radius, _p0_roots, _sampled_counts,  # noqa: F401
                           _walk_counts, count_right_roots)
from .axis import settle
from .._charfun.quasipoly import QPArrays, characteristic_and_ds, qp_arrays, with_x64
from .._core import limits as _limits
from .._charfun import matrix as _matrix
from .._core.errors import reason_summary
from .._runtime.progress import progress_bar
from .._core.results import CertifiedPoints, RightmostRoots, _gamma, roots_json  # noqa: F401
from .polish import (MULTIPLE_TOL, ORDER_LADDER, RESIDUAL_TOL, _fold_and_dedupe, _is_real,  # noqa: F401
                      _polish_arrays, _polish_batch, _polish_kernel, _weights, cluster_detail,
                      report_uncertified)
from .spectral import rightmost_eigenvalues
from .._core.system import as_linear_dde
from .._core.validate import check_taus, integer

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial

#: The matrix path (state-space systems of >= MATRIX_MIN_STATES states, where the eig of the
#: n(N+1) collocation matrix dominates a point's cost) first tries this order when no order is
#: given: the eig only proposes candidates, Newton on det Delta polishes them and the certificate
#: decides, so a point whose count disagrees (or that finds fewer than k roots) just goes on to
#: the ladder's first order as before. Measured at n = 20 (2-core machine): eig 10 ms/pt at N = 8
#: against 45 ms/pt at N = 16.
MATRIX_CANDIDATE_ORDER = 8
#: Continuation on the matrix path: with at least WARM_MIN_POINTS points (and no order given),
#: one point in WARM_STRIDE (a fixed random draw) goes through the ladder, and the others start
#: Newton (WARM_ITERATIONS steps) from the count + WARM_EXTRA rightmost certified roots of the
#: nearest such seed (in tau), instead of an eig; the certificate decides as everywhere, and a
#: point it does not certify is tried again from the points certified meanwhile (up to
#: WARM_ROUNDS rounds), then climbs the ladder from the start. ``order`` of such a point is its
#: seed's.
WARM_MIN_POINTS = 64
WARM_STRIDE = 16
WARM_ITERATIONS = 10
WARM_ROUNDS = 3
WARM_EXTRA = 2
#: Batches of more than WARM_LARGE points draw max(WARM_SEEDS_LARGE, P / WARM_STRIDE^2) seeds for
#: the ladder; one point in WARM_STRIDE continues from them before the rest (a 200 x 200 grid:
#: 256 seeds, 2244 points from them, 37500 points from those 2500). A seed count above 8 is
#: rounded down to a power of two (the eig batch's size: 2500 points draw 128 seeds, not 157
#: padded to 256).
WARM_LARGE = 4096
WARM_SEEDS_LARGE = 256
#: Newton steps the whole batch takes together (the continuation's, and the matrix path's polish
#: of eig candidates), then the lanes still moving, gathered, and so on to the iteration limit
#: (:func:`jaxctcr._charfun.matrix.polish_lanes`).
WARM_PHASES = (4, 2, 4)
POLISH_PHASES = (8, 8)
#: The matrix path's polish stops a lane once a Newton step is below this (relative to
#: max(1, |s|)); at most its iterations (30) as before.
POLISH_STOP = 1e-14
#: The continuation's certificate walks once per box of BALL_CELLS x BALL_CELLS nearby points
#: (the median nearest-neighbour distance per cell; a 3 x 3 block of a grid) where a chunk has at
#: least BALL_MIN_POINTS points (:func:`_ball_certify`).
BALL_CELLS = 3
BALL_MIN_POINTS = 16
#: Bisection steps of the missing-root search, and the relative width at which it stops (Newton
#: needs a line near the root, not through it: a walk along a line through a root never ends).
HUNT_BISECTIONS = 24
HUNT_WIDTH = 1e-4
#: Step budget (units of 16 steps) of each walk of the search, and of the certificate's walks (a
#: line with thousands of roots right of it - a chain of a long delay - is hopeless: give up fast).
HUNT_PASSES = 256
CERTIFICATE_PASSES = 512
#: The walks of the cheap tries (the N = 8 pre-level, the continuation): a point they do not
#: certify quickly goes on to the ladder, which walks with the full budget.
QUICK_PASSES = 64
#: More roots (by the fast sampled precount) right of a line than found plus this: no walk, no search.
HOPELESS_EXCESS = 8
#: Samples of |CE| on the located line, and Newton starts from its deepest minima.
HUNT_SAMPLES = 4096
HUNT_STARTS = 8


# (The result, RightmostRoots, and its base CertifiedPoints live in jaxctcr._core.results: the neutral
# driver's NeutralRightmostRoots extends it there without importing this module.)


# --------------------------------------------------------------------------------------------
# Candidates: collocation eigenvalues, Newton polish, folding
# --------------------------------------------------------------------------------------------

def _certificate_lines(roots, mult, count, first_gap: bool = False):
    """sigma per point: in the gap below min(Re s_k, 0), and the expected count right of it.
    ``first_gap``: the closest gap below instead of the first wide one."""
    P, C = roots.shape
    re = roots.real
    k_idx = min(count, C) - 1
    sig_k = np.where(np.isfinite(re[:, k_idx]), re[:, k_idx], np.nanmin(np.where(np.isfinite(re), re, np.nan), axis=1))
    target = np.minimum(sig_k, 0.0)
    lines = np.empty(P)
    expected = np.zeros(P, dtype=np.int64)
    for p in range(P):
        r = re[p][np.isfinite(re[p])]
        t = target[p]
        n_above = int(np.sum(r >= t - 1e-9 * max(1.0, abs(t))))
        if n_above == 0:
            lines[p] = t - max(1.0, 0.5 * abs(t))
        elif n_above == r.size:
            lines[p] = r[-1] - max(1.0, 0.5 * abs(r[-1]))
        else:
            # the first of the next gaps that is wide (>= 1/4 of the widest of them): far enough
            # from every root to keep the walk short, past a cluster of nearly equal roots, yet
            # not so deep that many roots must be found right of it
            hi = min(r.size, n_above + 10)
            upper = np.minimum(r[n_above - 1:hi - 1], t)      # never above min(Re s_k, 0)
            gaps = upper - r[n_above:hi]
            i = 0 if first_gap else int(np.argmax(gaps >= 0.25 * np.max(gaps)))
            lines[p] = 0.5 * (upper[i] + r[n_above + i])
        rr = roots[p, : r.size]
        sel = rr.real > lines[p]
        is_real = np.abs(rr.imag) <= 1e-9 * np.maximum(1.0, np.abs(rr))
        expected[p] = int(np.sum(np.where(is_real, 1, 2)[sel] * mult[p, : r.size][sel]))
    return lines, expected


# --------------------------------------------------------------------------------------------
# The characteristic function: the quasi-polynomial, or det Delta for large state-space systems
# --------------------------------------------------------------------------------------------

def _radius_arrays(coeffs, exponents, taus, sigma):
    qp = QPArrays(coeffs, exponents)
    return jax.vmap(lambda t, s: _dominance_radius(qp, t, s))(taus, sigma)


_RADIUS_KERNEL = CachedKernel(_radius_arrays)


def _radius_batch(qp, taus, sigma):
    return _RADIUS_KERNEL(to_device(qp.coeffs), to_device(qp.exponents), to_device(taus), to_device(sigma))


class _QPBackend:
    """CE as the expanded quasi-polynomial (scalar kernels, :mod:`jaxctcr._certify.certificate`)."""

    kind = "quasi-polynomial"

    def __init__(self, dde):
        self.qp_np = dde.qp
        self.qp = qp_arrays(self.qp_np)
        self.p0r = _p0_roots(self.qp_np)

    def polish(self, cands, pts, iterations: int = 30):
        return _polish_batch(self.qp, cands, pts, iterations)

    def counts(self, taus, sigma, max_passes=None):
        if max_passes is None:
            return _walk_counts(self.qp_np, taus, sigma)
        return _walk_counts(self.qp_np, taus, sigma, max_passes=max_passes)

    def scan(self, taus, sigma, omegas):
        return _line_scan(self.qp, taus, sigma, omegas)

    def precount(self, taus, sigma):
        """A fast sampled count (never used to certify: only to skip a walk that cannot
        certify because far more roots lie right of the line than were found); -1 = unknown."""
        return _sampled_counts(self.qp, self.p0r, np.asarray(taus), np.asarray(sigma), 1024, refinements=0)

    def radius(self, taus, sigma):
        taus = np.asarray(taus, dtype=np.float64)
        sigma = np.asarray(sigma, dtype=np.float64)
        b = pow2_bucket(taus.shape[0], 4096)
        R = np.asarray(_radius_batch(self.qp, to_device(pad_rows(taus, b)), to_device(pad_rows(sigma, b))))
        R = R[:taus.shape[0]]
        p0 = np.roots(np.trim_zeros(self.qp_np.coeffs[0], "f"))
        return np.maximum(1.05 * R, 1.05 * np.max(np.abs(p0.imag), initial=0.0) + 1.0)


class _MatrixBackend:
    """CE = det Delta(s) by LU, never expanded (:mod:`jaxctcr._charfun.matrix`)."""

    kind = "matrix"

    def __init__(self, dde):
        self.M = _matrix.matrix_arrays(dde)

    def polish(self, cands, pts, iterations: int = 30):
        # lanes stop once converged (a step below POLISH_STOP, O(POLISH_STOP^2) from the fixed
        # number of steps); the few slow ones go on alone
        return _matrix.polish_lanes(self.M, cands, pts, iterations, tol=POLISH_STOP, phases=POLISH_PHASES,
                                    converged=False)

    def counts(self, taus, sigma, max_passes=None):
        if max_passes is None:
            return _matrix.walk_counts(self.M, taus, sigma)
        return _matrix.walk_counts(self.M, taus, sigma, max_passes=max(1, max_passes // 2))

    def scan(self, taus, sigma, omegas):
        return _matrix.scan_batch(self.M, taus, sigma, omegas)

    def ball_counts(self, taus, sigma, delta, max_passes):
        return _matrix.walk_counts(self.M, taus, sigma, max_passes=max(1, max_passes // 2), ball=delta)

    def precount(self, taus, sigma):
        return np.full(np.asarray(taus).shape[0], -1, dtype=np.int64)

    def radius(self, taus, sigma):
        return _matrix.omega_radius(self.M, taus, sigma)


def characteristic_backend(dde):
    """The matrix path for state-space systems with >= MATRIX_MIN_STATES states (unless the
    quasi-polynomial is already expanded), the quasi-polynomial otherwise."""
    return _MatrixBackend(dde) if _matrix.uses_matrix_path(dde) else _QPBackend(dde)


# --------------------------------------------------------------------------------------------
# Certification with diagnosis and escalation
# --------------------------------------------------------------------------------------------

def _found_right(roots, mult, sigma):
    """Polished roots right of sigma (P,), with multiplicity."""
    with np.errstate(invalid="ignore"):
        return np.sum(np.where(roots.real > sigma[:, None], _weights(roots, mult), 0), axis=1)


def _shifted_lines(roots, lines):
    """Alternative certificate lines in the same gaps: a quarter of the way to the roots just
    below and just above (a walk that failed passed too close to a root)."""
    with np.errstate(invalid="ignore"):
        re = np.where(np.isfinite(roots.real), roots.real, np.nan)
        below = np.where(re < lines[:, None], re, -np.inf).max(axis=1, initial=-np.inf)
        above = np.where(re > lines[:, None], re, np.inf).min(axis=1, initial=np.inf)
    span = np.maximum(1.0, np.abs(lines))
    lo = np.where(np.isfinite(below), lines - 0.25 * (lines - below), lines - 0.05 * span)
    hi = np.where(np.isfinite(above), lines + 0.25 * (above - lines), lines + 0.05 * span)
    hi = np.minimum(hi, np.where(lines < 0, 0.5 * lines, hi))     # stay below 0 (NU exact)
    return lo, hi


@functools.partial(jax.jit, static_argnames=())
def _line_scan(qp: QPArrays, taus, sigmas, omegas):
    """|CE| / scale on s = sigma + i w for every w of omegas (F, S), per point (F,)."""
    def one(t, sg, ws):
        def at(w):
            f, _, sc = characteristic_and_ds(qp, sg + 1j * w, t)
            return jnp.abs(f) / jnp.maximum(sc, 1e-300)
        return jax.vmap(at)(ws)
    return jax.vmap(one)(taus, sigmas, omegas)


def _hunt(be, taus, roots, mult, lines):
    """Find roots the collocation missed, from the argument principle itself.

    miss(sigma) = count(sigma) - found(sigma) is > 0 at the certificate line. Bisection on sigma
    locates the abscissa where the rightmost missing root sits (miss drops to 0 above it); Newton
    from the deepest minima of |CE| on that line then converges to the root. Returns new roots
    (F, HUNT_STARTS) (NaN where none), polished and distinct from those known."""
    F = taus.shape[0]
    lo = lines.copy()
    with np.errstate(invalid="ignore"):
        top = np.nanmax(np.where(np.isfinite(roots.real), roots.real, -np.inf), axis=1, initial=-np.inf)
    d = np.maximum(1.0, np.abs(lo))
    hi = np.maximum(lo, np.where(np.isfinite(top), top, lo)) + d
    ok_hi = np.zeros(F, dtype=bool)
    for _ in range(12):                              # an upper end with nothing missing above
        todo = np.nonzero(~ok_hi)[0]
        if todo.size == 0:
            break
        z, _ = be.counts(taus[todo], hi[todo], HUNT_PASSES)
        fine = (z >= 0) & (z == _found_right(roots[todo], mult[todo], hi[todo]))
        ok_hi[todo[fine]] = True
        grow = todo[~fine]
        lo[grow] = np.where(z[~fine] >= 0, hi[grow], lo[grow])
        d[grow] *= 2.0
        hi[grow] = hi[grow] + d[grow]
    for _ in range(HUNT_BISECTIONS):
        act = np.nonzero(ok_hi & (hi - lo > HUNT_WIDTH * np.maximum(1.0, np.abs(hi))))[0]
        if act.size == 0:
            break
        mid = 0.5 * (lo[act] + hi[act])
        z, _ = be.counts(taus[act], mid, HUNT_PASSES)
        bad = z < 0                                   # a root on the mid line: nudge and retry
        if bad.any():
            mid2 = mid[bad] + 1e-3 * (hi[act][bad] - lo[act][bad])
            z2, _ = be.counts(taus[act][bad], mid2, HUNT_PASSES)
            mid[bad], z[bad] = mid2, z2
        missing = (z >= 0) & (z > _found_right(roots[act], mult[act], mid))
        lo[act] = np.where(missing, mid, lo[act])
        hi[act] = np.where(missing | (z < 0), hi[act], mid)
    sig = 0.5 * (lo + hi)
    # the frequency: minima of |CE| / scale on the located line, up to the dominance radius
    wmax = be.radius(taus, sig)
    u = np.linspace(0.0, 1.0, HUNT_SAMPLES)
    omegas = wmax[:, None] * u[None, :]
    b = pow2_bucket(F, 256)
    vals = np.asarray(be.scan(to_device(pad_rows(taus, b)), to_device(pad_rows(sig, b)),
                              to_device(pad_rows(omegas, b))))[:F]
    vals = np.where(np.isfinite(vals), vals, np.inf)
    interior = np.ones_like(vals, dtype=bool)
    interior[:, 1:] &= vals[:, 1:] <= vals[:, :-1]
    interior[:, :-1] &= vals[:, :-1] <= vals[:, 1:]
    score = np.where(interior, vals, np.inf)
    pick = np.argsort(score, axis=1)[:, :HUNT_STARTS]
    starts = sig[:, None] + 1j * np.take_along_axis(omegas, pick, axis=1)
    starts = np.where(np.isfinite(np.take_along_axis(score, pick, axis=1)) & ok_hi[:, None], starts, 0.0)
    s, resid, dmeas = (np.asarray(v)[:F] for v in be.polish(
        to_device(pad_rows(starts, b)), to_device(pad_rows(taus, b)), 60))
    s = np.where(ok_hi[:, None], s, np.nan)
    return s, resid, dmeas


def _pick_lines(be, taus, roots, mult, count):
    """The certificate line per point and the count expected right of it."""
    lines, expected = _certificate_lines(roots, mult, count)
    # a deep line costs walking (the walk runs up to the dominance radius, which grows like
    # e^{-sigma h_max} for long delays, and passes every root of the chains right of it): where
    # the closest gap's line needs a 4x shorter walk, take it
    near, exp_near = _certificate_lines(roots, mult, count, first_gap=True)
    differ = np.nonzero(np.isfinite(near) & np.isfinite(lines) & (near != lines))[0]
    if differ.size:
        Rw = be.radius(taus[differ], lines[differ])
        Rn = be.radius(taus[differ], near[differ])
        take = differ[4.0 * Rn < Rw]
        lines[take], expected[take] = near[take], exp_near[take]
    return lines, expected


def _ball_certify(be, taus, roots, mult, count, E, passes: int = CERTIFICATE_PASSES):
    """One walk for a box of nearby points (matrix path, :func:`jaxctcr._charfun.matrix.walk_counts`
    with ``ball=``): the points (F, m) are cut into boxes of BALL_CELLS x their median
    nearest-neighbour distance per axis; each box's walk runs at its point nearest the box's
    centre, on that point's certificate line, and proves the count right of the line for every
    delay point within delta_l = max over the box of |h'_l - h_l| (h = E tau). A point of the box
    is certified when that count equals its own polished roots right of the line and its k-th root
    lies right of it (the line is below 0 and below the centre's k-th root). Returns (certified
    (F,), line (F,), NaN where not certified); the others go the usual way."""
    F = taus.shape[0]
    good = np.zeros(F, dtype=bool)
    out_lines = np.full(F, np.nan)
    if F < BALL_MIN_POINTS:
        return good, out_lines
    from scipy.spatial import cKDTree
    d, _ = cKDTree(taus).query(taus, k=2)
    spacing = float(np.median(d[:, 1]))
    if not (np.isfinite(spacing) and spacing > 0):
        return good, out_lines
    lines, expected = _pick_lines(be, taus, roots, mult, count)
    side = BALL_CELLS * spacing
    key = np.floor((taus - taus.min(axis=0) + 0.5 * spacing) / side).astype(np.int64)
    _, grp = np.unique(key, axis=0, return_inverse=True)
    grp = grp.reshape(-1)
    G = int(grp.max()) + 1
    cnt = np.bincount(grp, minlength=G)
    cen = np.stack([np.bincount(grp, weights=taus[:, j], minlength=G) for j in range(taus.shape[1])], 1) / cnt[:, None]
    dist = np.linalg.norm(taus - cen[grp], axis=1)
    order = np.lexsort((dist, grp))
    first = np.ones(F, dtype=bool)
    first[1:] = grp[order][1:] != grp[order][:-1]
    centre = np.empty(G, dtype=np.int64)
    centre[grp[order][first]] = order[first]
    c_of = centre[grp]                                           # each point's box centre
    h = taus @ E.T
    delta = np.zeros((G, E.shape[0]))
    np.maximum.at(delta, grp, np.abs(h - h[c_of]))
    sig = lines[centre]
    ok_c = np.isfinite(sig)
    z = np.full(G, -1, dtype=np.int64)
    if ok_c.any():
        z[ok_c], _ = be.ball_counts(taus[centre[ok_c]], sig[ok_c], delta[ok_c], passes)
    line_p = sig[grp]
    with np.errstate(invalid="ignore"):
        kth = roots[:, min(count, roots.shape[1]) - 1].real
        exp_p = _found_right(roots, mult, np.where(np.isfinite(line_p), line_p, np.inf))
        good = (z[grp] >= 0) & (exp_p == z[grp]) & np.isfinite(kth) & (kth > line_p) & (line_p < 0)
    out_lines[good] = line_p[good]
    return good, out_lines


def _certify(be, taus, roots, mult, flag, rres, count, cand_s, cand_r, cand_d, hunt: bool = True,
             passes: int = CERTIFICATE_PASSES):
    """Certify every point (F,); escalate failures (shifted lines, missing-root search).

    Returns (good, roots, mult, flag, rres, lines, reason strings)."""
    F = taus.shape[0]
    lines, expected = _pick_lines(be, taus, roots, mult, count)
    # a line with far more roots right of it than were found cannot certify: skip its walk (the
    # sampled precount only ever prevents a certificate, it never grants one)
    pre = np.asarray(be.precount(taus, lines))
    hopeless = (pre >= 0) & (pre > expected + HOPELESS_EXCESS)
    z = np.where(hopeless, pre, -1).astype(np.int64)
    walk = np.nonzero(~hopeless)[0]
    if walk.size:
        z[walk], _ = be.counts(taus[walk], lines[walk], passes)
    reason = np.full(F, "", dtype=object)
    # 1. the walk could not pass the line: shifted lines in the same gap
    fail = np.nonzero(z == -1)[0]           # -2 (budget): the same gap's other lines are no better
    if fail.size:
        lo, hi = _shifted_lines(roots[fail], lines[fail])
        for alt in (lo, hi):
            still = fail[z[fail] < 0]
            if still.size == 0:
                break
            sel = np.isin(fail, still)
            zz, _ = be.counts(taus[still], alt[sel], passes)
            exp2 = _found_right(roots[still], mult[still], alt[sel])
            took = zz >= 0
            z[still[took]], lines[still[took]], expected[still[took]] = zz[took], alt[sel][took], exp2[took]
    # 2. more roots counted than found: let the count find them
    # the search finds a few missing roots; thousands (a chain the collocation missed) need orders
    miss = (np.nonzero((z >= 0) & (z > expected) & (z <= expected + HOPELESS_EXCESS) & ~hopeless)[0]
            if hunt else np.zeros(0, dtype=np.int64))
    if miss.size:
        new_s, new_r, new_d = _hunt(be, taus[miss], roots[miss], mult[miss], lines[miss])
        allc_s = np.concatenate([cand_s[miss], new_s], axis=1)
        allc_r = np.concatenate([cand_r[miss], new_r], axis=1)
        allc_d = np.concatenate([cand_d[miss], new_d], axis=1)
        r2, m2, f2, res2 = _fold_and_dedupe(allc_s, allc_r, allc_d, count)
        C = roots.shape[1]
        if r2.shape[1] > C:                          # widen the per-point arrays
            pad = r2.shape[1] - C
            roots = np.concatenate([roots, np.full((F, pad), np.nan + 0j)], axis=1)
            mult = np.concatenate([mult, np.zeros((F, pad), mult.dtype)], axis=1)
            flag = np.concatenate([flag, np.zeros((F, pad), bool)], axis=1)
            rres = np.concatenate([rres, np.full((F, pad), np.nan)], axis=1)
        roots[miss], mult[miss], flag[miss], rres[miss] = (np.nan + 0j), 0, False, np.nan
        roots[miss, :r2.shape[1]], mult[miss, :r2.shape[1]] = r2, m2
        flag[miss, :r2.shape[1]], rres[miss, :r2.shape[1]] = f2, res2
        l2, e2 = _certificate_lines(roots[miss], mult[miss], count)
        z2, _ = be.counts(taus[miss], l2, CERTIFICATE_PASSES)
        lines[miss], expected[miss], z[miss] = l2, e2, z2
    good = (z >= 0) & (z == expected)
    # diagnosis of what is left
    nofound = ~np.isfinite(roots[:, 0])
    with np.errstate(invalid="ignore"):
        rejected = np.isfinite(cand_s) & ~(cand_r < RESIDUAL_TOL) & np.isfinite(cand_r)
        worst = np.where(rejected & (cand_s.real > lines[:, None]), cand_r, -np.inf).max(axis=1, initial=-np.inf)
    for p in np.nonzero(~good)[0]:
        if nofound[p]:
            reason[p] = "no-candidate: no collocation eigenvalue converged under Newton"
        elif not np.all(np.isfinite(roots[p][np.isfinite(roots[p])])) or not np.isfinite(lines[p]):
            reason[p] = "overflow: CE is not finite where the certificate must evaluate it"
        elif z[p] == -2:
            reason[p] = (f"line: the argument-principle walk along Re s = {lines[p]:.6g} did not finish "
                         "within its step budget (very many roots right of the line, or a cluster near it)")
        elif z[p] < 0:
            reason[p] = (f"line: the argument-principle walk could not pass Re s = {lines[p]:.6g} "
                         "(a root on or very near the line; shifted lines tried)")
        elif z[p] > expected[p]:
            reason[p] = (f"missed-root: {int(z[p])} roots right of Re s = {lines[p]:.6g} by the argument "
                         f"principle, {int(expected[p])} found (collocation and the count-guided search)")
            if np.isfinite(worst[p]):
                reason[p] += f"; residual: a candidate there was rejected (backward error {worst[p]:.2g})"
        else:
            detail = cluster_detail(roots[p], mult[p], lines[p])
            reason[p] = (f"cluster: the argument principle counts {int(z[p])} roots right of Re s = {lines[p]:.6g}, "
                         f"the polished candidates there are {int(expected[p])}" + (f", {detail}" if detail else "")
                         + ": one multiple root or a tight cluster that rounding splits into near-copies "
                         "Newton cannot tell apart")
    return good, roots, mult, flag, rres, lines, reason


# --------------------------------------------------------------------------------------------
# The public driver
# --------------------------------------------------------------------------------------------

def _ladder_plan(dde, be, order, verify: bool, chunk: int):
    """The order ladder of one call, cut to the memory limit before anything runs: each order's
    LAPACK batch is cut to what fits (the results do not depend on it); the first order must fit
    in a batch of 8, orders that do not are dropped. Returns (ladder, levels, fits, dropped):
    ``levels`` are (level, N) pairs, the matrix path's cheap candidate eig as level -1."""
    ladder = [N for N in ORDER_LADDER if order is None or N >= order]
    if order is not None and order not in ladder:
        ladder = [int(order)] + ladder
    if not verify:
        ladder = ladder[:1]
    lim = _limits.resolve()
    fits = {N: _limits.fit_eig_chunk(dde.n, N, chunk, lim) for N in ladder + [MATRIX_CANDIDATE_ORDER]}
    if fits[ladder[0]] == 0:
        raise _limits.LimitError("rightmost_roots: " + _limits.eig_refusal(dde.n, ladder[0], lim))
    dropped = [N for N in ladder if fits[N] == 0]
    ladder = [N for N in ladder if fits[N] > 0]
    levels = list(enumerate(ladder))
    if verify and order is None and be.kind == "matrix":
        levels.insert(0, (-1, MATRIX_CANDIDATE_ORDER))      # a cheap first try (pre-level)
    return ladder, levels, fits, dropped


class _RootsRun:
    """One :func:`rightmost_roots` call, staged: the **ladder** (eig -> polish -> certificate,
    climbing the orders with the failures) and, on the matrix path for many points, the
    **continuation** (the ladder on seed points, Newton from the nearest certified seed for the
    others, one walk per box of points). Each stage fills the result arrays in place through
    :meth:`store`; :meth:`result` assembles the :class:`RightmostRoots`."""

    def __init__(self, dde, be, flat, count, *, order, candidates, verify, chunk, bar):
        self.dde, self.be, self.flat, self.count = dde, be, flat, count
        self.verify, self.chunk, self.bar = verify, chunk, bar
        self.ladder, self.levels, self.fits, self.dropped = _ladder_plan(dde, be, order, verify, chunk)
        self.n_cand0 = int(candidates) if candidates is not None else 2 * count + 10
        self.A0, self.A = to_device(dde.A0), to_device(dde.A)
        self.E = to_device(np.asarray(dde.E, dtype=np.float64))
        self.E_np = np.asarray(dde.E, dtype=np.float64)
        P = flat.shape[0]
        self.cand = np.full((P, count), np.nan + 0j)
        self.nu = np.full(P, np.nan)
        self.ver = np.zeros(P, dtype=bool)
        self.mult = np.zeros((P, count), dtype=bool)
        self.resid = np.full((P, count), np.nan)
        self.order = np.zeros(P, dtype=np.int64)
        self.line = np.full(P, np.nan)
        self.diag = np.full(P, "" if verify else "not-verified: verify=False", dtype=object)
        # continuation (matrix path, many points): the ladder runs on a subset of seed points;
        # every other point starts Newton from its nearest certified seed's roots and is
        # certified as usual; what that does not certify climbs the ladder like any point
        self.warm = verify and order is None and be.kind == "matrix" and P >= WARM_MIN_POINTS
        self.n_warm = count + WARM_EXTRA
        self.seed_roots = np.full((P, self.n_warm), np.nan + 0j) if self.warm else None

    def store(self, idx, roots, mult, flag, rres, good, lines, reason, accept, orders):
        """Write the accepted points' results (certified or, at the last level, unknown)."""
        kk = min(self.count, roots.shape[1])
        sel = idx[accept]
        self.cand[sel, :kk] = roots[accept, :kk]
        self.mult[sel, :kk] = flag[accept, :kk]
        self.resid[sel, :kk] = rres[accept, :kk]
        self.order[sel] = orders[accept] if np.ndim(orders) else orders
        # NU from the roots' signs only where their error bounds exclude Re s = 0; else counted
        # on (or either side of) the axis, and unknown ('on-axis') where neither side is proven
        be = self.be
        nu, ok, axis_reason = settle(lambda t, sg: be.counts(t, sg, CERTIFICATE_PASSES)[0], self.flat[idx[accept]],
                                     roots[accept], mult[accept], flag[accept], rres[accept], good[accept])
        self.ver[sel] = ok
        self.diag[sel] = np.where(ok, "", np.where(axis_reason != "", axis_reason, reason[accept]))
        self.nu[sel] = np.where(ok, nu, np.nan)
        self.line[sel] = np.where(ok, lines[accept], np.nan)
        if self.seed_roots is not None:
            w = min(self.n_warm, roots.shape[1])
            self.seed_roots[idx[good], :w] = roots[good, :w]
        self.bar.update(int(accept.sum()))

    def _level(self, idx, level, N, pre: bool, last: bool):
        """One chunk at one order: eig candidates, polish, certificate; stores what it accepts
        and returns the points left for the next order."""
        be, count = self.be, self.count
        ck = max(1, min(self.chunk, self.fits[N]))
        n_cand = min(self.n_cand0 * (1 + level), self.dde.n * (N + 1))
        pts = to_device(pad_rows(self.flat[idx], pow2_bucket(idx.size, ck)))
        ev = rightmost_eigenvalues(self.A0, self.A, self.E, pts, N, n_cand)
        s, resid, dmeas = (np.asarray(v)[:idx.size] for v in be.polish(ev, pts))
        roots, mult, flag, rres = _fold_and_dedupe(s, resid, dmeas, count)
        if self.verify:
            # a missed root is first looked for at higher orders (cheap); the count-guided
            # search joins from the third level on, and always at the last
            good, roots, mult, flag, rres, lines, reason = _certify(
                be, self.flat[idx], roots, mult, flag, rres, count, s, resid, dmeas,
                hunt=(level >= 2 or last) and not pre, passes=QUICK_PASSES if pre else CERTIFICATE_PASSES)
        else:
            good = np.zeros(idx.size, dtype=bool)
            lines = np.full(idx.size, np.nan)
            reason = np.full(idx.size, "not-verified: verify=False", dtype=object)
        kk = min(count, roots.shape[1])
        if pre:                     # the pre-level keeps only complete certified answers
            good = good & (kk == count) & np.isfinite(roots[:, kk - 1])
        accept = good | last | (not self.verify)
        if self.dropped and last:
            reason = np.array([r + f"; orders N >= {self.dropped[0]} do not fit in the memory limit "
                               f"({_limits.ENV_MEMORY})" if r else r for r in reason], dtype=object)
        self.store(idx, roots, mult, flag, rres, good, lines, reason, accept, N)
        return idx[~accept]

    def run_ladder(self, todo):
        """Every point of ``todo`` up the order ladder until certified (or unknown at the top)."""
        for level, N in self.levels:
            if todo.size == 0:
                break
            pre = level < 0
            level = max(level, 0)
            last = level == len(self.ladder) - 1 and not pre
            ck = max(1, min(self.chunk, self.fits[N]))
            failed = [self._level(todo[start:start + ck], level, N, pre, last)
                      for start in range(0, todo.size, ck)]
            todo = np.concatenate(failed) if failed else np.array([], dtype=np.int64)

    def run_warm(self, rest):
        """Newton from the nearest certified seed's roots, then the certificate; returns the
        points it did not certify."""
        be, count, flat, chunk = self.be, self.count, self.flat, self.chunk
        seeds = np.nonzero(self.ver)[0]
        if seeds.size == 0 or rest.size == 0:
            return rest
        from scipy.spatial import cKDTree
        _, nn = cKDTree(flat[seeds]).query(flat[rest])
        src = seeds[np.asarray(nn, dtype=np.int64)]
        failed = []
        for start in range(0, rest.size, chunk):
            idx, sx = rest[start:start + chunk], src[start:start + chunk]
            b = pow2_bucket(idx.size, chunk)
            pts = to_device(pad_rows(flat[idx], b))
            cands = to_device(pad_rows(self.seed_roots[sx], b))
            s, resid, dmeas = (np.asarray(v)[:idx.size] for v in _matrix.polish_lanes(
                be.M, cands, pts, WARM_ITERATIONS, tol=_matrix.CONVERGED_STEP, phases=WARM_PHASES, converged=True))
            roots, mult, flag, rres = _fold_and_dedupe(s, resid, dmeas, count)
            # one walk for each box of nearby points, then the usual certificate for the rest
            good, lines = _ball_certify(be, flat[idx], roots, mult, count, self.E_np, passes=QUICK_PASSES)
            reason = np.full(idx.size, "", dtype=object)
            rest_b = np.nonzero(~good)[0]
            if rest_b.size:
                g2, r2, m2, f2, q2, l2, reason2 = _certify(
                    be, flat[idx[rest_b]], roots[rest_b], mult[rest_b], flag[rest_b], rres[rest_b], count,
                    s[rest_b], resid[rest_b], dmeas[rest_b], hunt=False, passes=QUICK_PASSES)
                good[rest_b], lines[rest_b], reason[rest_b] = g2, l2, reason2
            kk = min(count, roots.shape[1])
            good = good & (kk == count) & np.isfinite(roots[:, kk - 1])
            self.store(idx, roots, mult, flag, rres, good, lines, reason, good, self.order[sx])
            failed.append(idx[~good])
        return np.concatenate(failed) if failed else np.array([], dtype=np.int64)

    def run_continuation(self):
        """Seeds spread over the batch whatever its layout (a fixed draw: reproducible) through the
        ladder; a large batch has fewer (WARM_SEEDS_LARGE), and one point in WARM_STRIDE (the next
        of the draw) continues from them first, so that the others start next to a certified
        point; points certified in a round seed the next; the rest climb the ladder."""
        P = self.flat.shape[0]
        perm = np.random.default_rng(0).permutation(P)
        n1 = -(-P // WARM_STRIDE)
        n0 = n1 if P <= WARM_LARGE else max(WARM_SEEDS_LARGE, -(-P // WARM_STRIDE ** 2))
        if n0 > 8:          # a power of two: the eig batch is not padded with repeated points
            n0 = 1 << (n0.bit_length() - 1)
        self.run_ladder(np.sort(perm[:n0]))
        stages = [np.sort(perm[n0:n1])] if n1 > n0 else []
        stages.append(np.sort(perm[n1:]))
        left = np.array([], dtype=np.int64)
        for stage in stages:
            rest = np.union1d(left, stage)
            for _ in range(WARM_ROUNDS):
                left = self.run_warm(rest)
                if left.size == rest.size:
                    break
                rest = left
            left = rest
        self.run_ladder(left)

    def run(self):
        if self.warm:
            self.run_continuation()
        else:
            self.run_ladder(np.arange(self.flat.shape[0]))

    def result(self, taus, batch) -> RightmostRoots:
        roots = np.where(self.ver[:, None] | (not self.verify), self.cand, np.nan + 0j)
        shape = lambda a, extra=(): a.reshape(batch + extra)  # noqa: E731
        return RightmostRoots(
            taus=taus, roots=shape(roots, (self.count,)), nu=shape(self.nu), verified=shape(self.ver),
            multiple=shape(self.mult, (self.count,)), residual=shape(self.resid, (self.count,)),
            order=shape(self.order), certificate_line=shape(self.line),
            candidates=shape(self.cand, (self.count,)), diagnosis=shape(self.diag))


@with_x64
def rightmost_roots(system: DelaySystem | QuasiPolynomial, taus: ArrayLike, count: int = 1, *, order: int | None = None,
                    candidates: int | None = None, verify: bool = True, chunk: int = 1024,
                    progress: bool | None = None, strict: bool = False) -> RightmostRoots:
    """The `count` rightmost characteristic roots at delay points of any batch shape.

    Arguments:
        system: DelaySystem or QuasiPolynomial (retarded).
        taus: (..., m) delays in seconds (m = the system's number of delays).
        count: k, the number of roots per point (a conjugate pair counts once).
        order: first collocation order N (default: the ladder's first, 16; on the matrix path a
            cheap candidate eig at :data:`MATRIX_CANDIDATE_ORDER` is tried first, kept only where
            certified); points that fail the certificate are diagnosed, escalated, and climb
            :data:`ORDER_LADDER`.
        candidates: eigenvalues polished per point (default 2k + 10).
        verify: run the certificate (default True). With False nothing is certified: ``roots``
            hold the polished candidates, ``verified`` is False, ``nu``/``gamma`` NaN.
        chunk: points per LAPACK batch (bounds memory: the CPU eig allocates work space per matrix).
        progress: show a progress bar (default: when there are more than 20 chunks).
        strict: raise :class:`jaxctcr.UncertifiedError` (carrying the result) if any point is
            unknown, instead of returning it marked unknown with a warning.

    Every returned root has a backward error below 1e-10 after Newton polish (accurate to ~1e-12
    relative away from multiple roots; `multiple` flags the rest).
    """
    count = integer(count, "count")
    if order is not None:
        order = integer(order, "order", 4)
    dde = as_linear_dde(system)
    if dde.is_neutral:                  # the essential spectrum first: jaxctcr._roots.neutral
        from . import neutral as _neutral
        return _neutral.rightmost_roots(system, taus, count, order=order, candidates=candidates, verify=verify,
                                        chunk=chunk, progress=progress, strict=strict)
    taus = check_taus(taus, dde.n_delays)
    flat = taus.reshape(-1, dde.n_delays)
    P = flat.shape[0]
    bar = progress_bar(progress, -(-P // chunk) > 20, total=P, desc="rightmost roots", unit="pt", unit_scale=True)
    try:
        run = _RootsRun(dde, characteristic_backend(dde), flat, count, order=order, candidates=candidates,
                        verify=verify, chunk=chunk, bar=bar)
        run.run()
    finally:
        bar.close()
    result = run.result(taus, taus.shape[:-1])
    if verify:
        report_uncertified(result, run.ver, run.diag, run.ladder[-1], strict, stacklevel=2)
    return result
