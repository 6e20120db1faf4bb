"""Rightmost characteristic roots: spectral candidates, Newton polish, and a certificate.

Pipeline per delay point (all batched, float64/complex128):

1. eigenvalues of the Chebyshev collocation of the infinitesimal generator
   (:mod:`jaxctcr._spectral`), order N from a small static ladder;
2. Newton polish of the rightmost candidates on CE(s; tau) (eq. (20)), deduplication, conjugate
   folding (one member per pair, Im >= 0);
3. a certificate: the argument principle counts the roots right of a vertical line placed in the
   gap below the k-th root (and below Re s = 0, so that NU is exact); when the count differs from
   the polished roots found there, the point is recomputed at the next order with more candidates.

The argument-principle count is independent of the spectral method: it only evaluates CE along
the line Re s = sigma, with a provable bound past which the delay-free term dominates.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._charfun import QPArrays, newton_polish, qp_arrays, require_f64, with_x64
from ._spectral import rightmost_eigenvalues
from ._system import as_linear_dde, check_taus, to_quasi_polynomial

#: The ladder of collocation orders N tried per point (bucketed static shapes).
ORDER_LADDER = (16, 24, 32, 48, 64, 96)
#: Relative residual |CE| / sum_k |p_k e^{-s h_k}| accepted for a polished root.
RESIDUAL_TOL = 1e-10
#: |dCE/ds| |s| / scale below this flags a (numerically) multiple root.
MULTIPLE_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# Argument principle along Re s = sigma
# --------------------------------------------------------------------------------------------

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


def _count_right_single(qp: QPArrays, p0_roots, tau, sigma, samples: int):
    """Number of roots of CE(.; tau) with Re s > sigma (float), and a quality flag.

    Z = n/2 - (1/pi) * Delta_{omega: 0 -> inf} arg CE(sigma + i omega). The phase is unwrapped on
    [0, Omega] from `samples` points; past Omega the delay-free term dominates, and the remaining
    change is exact: sum over roots r of p0 of (pi/2 - Arg(sigma + i Omega - r)) - Arg(CE/p0).
    ok is False when a phase step reaches pi/2 (under-resolved) or Z is not near an integer.
    """
    from ._charfun import characteristic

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


@functools.partial(jax.jit, static_argnames=("samples",))
def _count_right_batch(qp: QPArrays, p0_roots, taus, sigmas, samples: int):
    return jax.vmap(lambda t, sg: _count_right_single(qp, p0_roots, t, sg, samples))(taus, sigmas)


def _bucket(k: int, cap: int) -> int:
    """Static batch size for k points: the next power of two (>= 8, <= max(cap, k)). Padding the
    batches to a few sizes keeps jit from compiling once per subset size."""
    b = 8
    while b < k:
        b *= 2
    return max(min(b, max(cap, 8)), k)


def _padded(arr, size):
    """Pad along axis 0 to `size` rows by repeating the first row."""
    arr = np.asarray(arr)
    if arr.shape[0] == size:
        return arr
    pad = np.repeat(arr[:1], size - arr.shape[0], axis=0)
    return np.concatenate([arr, pad], axis=0)


def _p0_roots(qp_np) -> jnp.ndarray:
    c = np.trim_zeros(qp_np.coeffs[0], "f")
    return jnp.asarray(np.roots(c).astype(np.complex128))


@with_x64
def count_right_roots(system, taus, sigma=0.0, samples: int = 2048):
    """Number of characteristic roots with Re s > sigma at every delay point (argument principle).

    Arguments:
        system: DelaySystem or QuasiPolynomial.
        taus: (..., m) delays in seconds.
        sigma: the vertical line (scalar or broadcastable to taus.shape[:-1]); it must not pass
            through a root.
        samples: phase samples on [0, Omega]; points whose phase steps are under-resolved are
            recomputed with 4x the samples (up to 3 times).

    Returns an int array of shape taus.shape[:-1]; -1 where the count could not be certified.
    """
    qp_np = to_quasi_polynomial(system)
    taus = check_taus(taus, qp_np.n_delays)
    batch = taus.shape[:-1]
    flat = taus.reshape(-1, qp_np.n_delays)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), batch).reshape(-1)
    if not np.all(np.isfinite(sig)):
        raise ValueError("sigma must be finite")
    qp = qp_arrays(qp_np)
    roots0 = _p0_roots(qp_np)
    return _certified_counts(qp, roots0, flat, sig, samples).reshape(batch)


def _certified_counts(qp, roots0, flat, sig, samples: int = 2048, refinements: int = 3):
    """Argument-principle counts with 4x more samples where the phase is under-resolved; -1 where
    it stays under-resolved (a root on or very near the line)."""
    out = np.full(flat.shape[0], -1, dtype=np.int64)
    todo = np.arange(flat.shape[0])
    m = samples
    for _ in range(refinements + 1):
        if todo.size == 0:
            break
        b = _bucket(todo.size, 4096)
        z, ok = _count_right_batch(qp, roots0, jnp.asarray(_padded(flat[todo], b)),
                                   jnp.asarray(_padded(sig[todo], b)), m)
        z, ok = np.asarray(z)[:todo.size], np.asarray(ok)[:todo.size]
        out[todo[ok]] = np.round(z[ok]).astype(np.int64)
        todo = todo[~ok]
        m *= 4
    return out


# --------------------------------------------------------------------------------------------
# Rightmost roots
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class RightmostRoots:
    """The k rightmost characteristic roots at every delay point.

    Attributes:
        taus: (..., m) delays, seconds.
        roots: (..., k) complex128, rightmost first, one member of each conjugate pair (Im >= 0);
            NaN where fewer than k distinct roots were found among the candidates.
        nu: (...) number of roots with Re s > 0 (both members of a pair, with multiplicity).
        verified: (...) the argument-principle count right of the certificate line agreed with
            the polished roots (no root lies right of the k-th one that is not listed).
        multiple: (..., k) the root is numerically multiple (Newton loses half the digits there;
            its accuracy is then about sqrt(eps) rather than 1e-8 relative).
        residual: (..., k) relative residual |CE| / sum_k |p_k e^{-s h_k}| after polish.
        order: (...) collocation order N that produced the certified result.
        certificate_line: (...) the abscissa sigma of the certificate.
    """

    taus: np.ndarray
    roots: np.ndarray
    nu: np.ndarray
    verified: np.ndarray
    multiple: np.ndarray
    residual: np.ndarray
    order: np.ndarray
    certificate_line: np.ndarray

    @property
    def rightmost(self) -> np.ndarray:
        return self.roots[..., 0]


@functools.partial(jax.jit, static_argnames=("iterations",))
def _polish_batch(qp: QPArrays, cands, taus, iterations: int = 30):
    f = jax.vmap(jax.vmap(lambda s, t: newton_polish(qp, s, t, iterations), in_axes=(0, None)))
    return f(cands, taus)


def _fold_and_dedupe(s, resid, mult, count):
    """Per point: keep converged candidates, fold conjugates, merge duplicates, sort by Re desc.

    Returns roots (P, C) sorted with NaN padding, multiplicity (P, C) int, flags, residuals."""
    P, C = s.shape
    good = np.isfinite(s) & (resid < RESIDUAL_TOL)
    folded = np.where(good, s.real + 1j * np.abs(s.imag), np.nan + 0j)
    order = np.argsort(-np.where(good, folded.real, -np.inf), axis=1, kind="stable")
    folded = np.take_along_axis(folded, order, 1)
    resid = np.take_along_axis(np.where(good, resid, np.inf), order, 1)
    mult = np.take_along_axis(np.where(good, mult, np.inf), order, 1)
    tol = 1e-7 * np.maximum(1.0, np.abs(folded))
    close = np.abs(folded[:, :, None] - folded[:, None, :]) < np.maximum(tol[:, :, None], tol[:, None, :])
    earlier = np.tril(np.ones((C, C), dtype=bool), -1)           # [i, j]: j < i
    dup = np.any(close & earlier[None], axis=2)
    keep = ~dup & np.isfinite(folded)
    # multiplicity: how many candidates (counting a conjugate pair's two members once) merged
    merged = np.sum(close & np.isfinite(folded)[:, None, :], axis=2)
    out_roots = np.full((P, C), np.nan + 0j)
    out_mult = np.zeros((P, C), dtype=np.int64)
    out_flag = np.zeros((P, C), dtype=bool)
    out_res = np.full((P, C), np.nan)
    for p in range(P):  # C is small (~20): a short loop per point over compacted rows
        idx = np.nonzero(keep[p])[0]
        k = idx.size
        out_roots[p, :k] = folded[p, idx]
        out_res[p, :k] = resid[p, idx]
        flag = mult[p, idx] < MULTIPLE_TOL
        out_flag[p, :k] = flag
        real = np.abs(folded[p, idx].imag) <= 1e-9 * np.maximum(1.0, np.abs(folded[p, idx]))
        # a complex pair's members both fold onto one entry: divide by 2 for complex roots
        mcount = np.where(real, merged[p, idx], np.maximum(1, merged[p, idx] // 2))
        out_mult[p, :k] = np.where(flag, np.maximum(mcount, 1), 1)
    return out_roots, out_mult, out_flag, out_res


def _certificate_lines(roots, mult, count):
    """sigma per point: in the gap below min(Re s_k, 0), and the expected count right of it."""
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
            # the widest of the next few gaps: a line far from every root keeps the phase smooth
            hi = min(r.size, n_above + 3)
            upper = np.minimum(r[n_above - 1:hi - 1], t)      # never above min(Re s_k, 0)
            gaps = upper - r[n_above:hi]
            i = int(np.argmax(gaps))
            lines[p] = 0.5 * (upper[i] + r[n_above + i])
        rr = roots[p, : r.size]
        sel = rr.real > lines[p]
        is_real = np.abs(rr.imag) <= 1e-9 * np.maximum(1.0, np.abs(rr))
        expected[p] = int(np.sum(np.where(is_real, 1, 2)[sel] * mult[p, : r.size][sel]))
    return lines, expected


@with_x64
def rightmost_roots(system, taus, count: int = 1, *, order: int | None = None,
                    candidates: int | None = None, verify: bool = True, chunk: int = 1024,
                    progress: bool | None = None) -> RightmostRoots:
    """The `count` rightmost characteristic roots at delay points of any batch shape.

    Arguments:
        system: DelaySystem or QuasiPolynomial (retarded).
        taus: (..., m) delays in seconds (m = the system's number of delays).
        count: k, the number of roots per point (a conjugate pair counts once).
        order: first collocation order N (default: the ladder's first, 16); points that fail the
            certificate climb :data:`ORDER_LADDER`.
        candidates: eigenvalues polished per point (default 2k + 10).
        verify: run the argument-principle certificate (default True).
        chunk: points per LAPACK batch (bounds memory: the CPU eig allocates work space per matrix).
        progress: show a progress bar (default: when there are more than 20 chunks).

    Every returned root satisfies |CE| / scale < 1e-10 after Newton polish (accurate to ~1e-12
    relative away from multiple roots; `multiple` flags the rest).
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a positive integer; got {count!r}")
    dde = as_linear_dde(system)
    qp_np = dde.qp
    taus = check_taus(taus, dde.n_delays)
    batch = taus.shape[:-1]
    flat = taus.reshape(-1, dde.n_delays)
    P = flat.shape[0]
    ladder = [N for N in ORDER_LADDER if order is None or N >= order]
    if order is not None and order not in ladder:
        ladder = [int(order)] + ladder
    if order is not None and (not isinstance(order, (int, np.integer)) or order < 4):
        raise ValueError(f"order must be an integer >= 4; got {order!r}")
    n_cand0 = int(candidates) if candidates is not None else 2 * count + 10
    qp = qp_arrays(qp_np)
    A0 = jnp.asarray(dde.A0)
    A = jnp.asarray(dde.A)
    E = jnp.asarray(dde.E, dtype=jnp.float64)
    roots0 = _p0_roots(qp_np)

    res_roots = np.full((P, count), np.nan + 0j)
    res_nu = np.zeros(P, dtype=np.int64)
    res_ver = np.zeros(P, dtype=bool)
    res_mult = np.zeros((P, count), dtype=bool)
    res_resid = np.full((P, count), np.nan)
    res_order = np.zeros(P, dtype=np.int64)
    res_line = np.full(P, np.nan)

    todo = np.arange(P)
    n_chunks = max(1, -(-P // chunk))
    show = progress if progress is not None else n_chunks > 20
    bar = None
    if show:
        from tqdm.auto import tqdm
        bar = tqdm(total=P, desc="rightmost roots", unit="pt", unit_scale=True)
    try:
        for level, N in enumerate(ladder):
            if todo.size == 0:
                break
            n_cand = min(n_cand0 * (1 + level), dde.n * (N + 1))
            last = level == len(ladder) - 1
            failed = []
            for start in range(0, todo.size, chunk):
                idx = todo[start:start + chunk]
                pts = jnp.asarray(_padded(flat[idx], _bucket(idx.size, chunk)))
                ev = rightmost_eigenvalues(A0, A, E, pts, N, n_cand)
                s, resid, dmeas = (np.asarray(v)[:idx.size] for v in _polish_batch(qp, ev, pts))
                roots, mult, flag, rres = _fold_and_dedupe(s, resid, dmeas, count)
                lines, expected = _certificate_lines(roots, mult, count)
                if verify:
                    z = _certified_counts(qp, roots0, flat[idx], lines, 1024, refinements=2)
                    good = z == expected
                else:
                    good = np.ones(idx.size, dtype=bool)
                kk = min(count, roots.shape[1])
                accept = good | last
                sel = idx[accept]
                res_roots[sel, :kk] = roots[accept, :kk]
                res_mult[sel, :kk] = flag[accept, :kk]
                res_resid[sel, :kk] = rres[accept, :kk]
                pos = roots.real > 0
                is_real = np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))
                nu = np.sum(np.where(pos, np.where(is_real, 1, 2) * mult, 0), axis=1)
                res_nu[sel] = nu[accept]
                res_ver[sel] = good[accept]
                res_order[sel] = N
                res_line[sel] = lines[accept]
                failed.append(idx[~accept])
                if bar is not None:
                    bar.update(int(accept.sum()))
            todo = np.concatenate(failed) if failed else np.array([], dtype=np.int64)
    finally:
        if bar is not None:
            bar.close()
    if verify and not res_ver.all():
        warnings.warn(
            f"{int((~res_ver).sum())} of {P} delay points could not be certified up to order "
            f"N = {ladder[-1]}; see RightmostRoots.verified", RuntimeWarning, stacklevel=2)
    shape = lambda a, extra=(): a.reshape(batch + extra)
    return RightmostRoots(
        taus=taus, roots=shape(res_roots, (count,)), nu=shape(res_nu), verified=shape(res_ver),
        multiple=shape(res_mult, (count,)), residual=shape(res_resid, (count,)),
        order=shape(res_order), certificate_line=shape(res_line))
