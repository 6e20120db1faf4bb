"""Candidates into roots, shared by the retarded (:mod:`jaxctcr._roots.rightmost`) and the neutral
(:mod:`jaxctcr._roots.neutral`) rightmost-root drivers: the order ladder, the Newton polish of the
collocation's candidates, folding conjugates and merging duplicates, root weights, and the one
reporter of uncertified points. Below both drivers in the import graph (the neutral
driver no longer imports the retarded one).
"""

from __future__ import annotations

import functools
import warnings

import jax
import numpy as np

from .._runtime.batching import to_device
from .._runtime.cache import CachedKernel
from .._charfun.quasipoly import QPArrays, newton_polish
from .._core.errors import raise_if_uncertified, reason_summary

#: The ladder of collocation orders N tried per point (bucketed static shapes).
ORDER_LADDER = (16, 24, 32, 48, 64, 96)
#: Backward error |CE| / sum_k sum_i |c_ki| |s|^i |e^{-s h_k}| accepted for a polished root.
RESIDUAL_TOL = 1e-10
#: |dCE/ds| |s| / scale below this flags a (numerically) multiple root.
MULTIPLE_TOL = 1e-6

def _polish_arrays(coeffs, exponents, cands, taus, *, iterations: int):
    qp = QPArrays(coeffs, exponents)
    f = jax.vmap(jax.vmap(lambda s, t: newton_polish(qp, s, t, iterations), in_axes=(0, None)))
    return f(cands, taus)


@functools.lru_cache(maxsize=None)
def _polish_kernel(iterations: int):
    return CachedKernel(_polish_arrays, (("iterations", int(iterations)),))


def _polish_batch(qp: QPArrays, cands, taus, iterations: int = 30):
    """Newton from every candidate (P, C) at its point (P, m) (jitted; traced and lowered once
    per shape across processes: :class:`jaxctcr._runtime.cache.CachedKernel`)."""
    return _polish_kernel(int(iterations))(to_device(qp.coeffs), to_device(qp.exponents), to_device(cands),
                                           to_device(taus))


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


def _is_real(r):
    return np.abs(r.imag) <= 1e-9 * np.maximum(1.0, np.abs(r))


def _weights(roots, mult):
    """Roots counted with multiplicity, complex pairs twice; NaN entries count 0."""
    ok = np.isfinite(roots)
    w = np.where(_is_real(roots), 1, 2) * np.maximum(mult, 1)
    return np.where(ok, w, 0)


def cluster_detail(roots, mult, line) -> str:
    """What a 'cluster' diagnosis can tell the user about the polished roots (C,) right of ``line``
    (more of them, with multiplicity, than the argument principle counts): how many lie within
    which distance of which point (the largest group within 1e-4 max(1, |r|) of one of them)."""
    r = np.asarray(roots)
    keep = np.isfinite(r) & (r.real > line)
    r, w = r[keep], _weights(r[keep], np.asarray(mult)[keep])
    if r.size == 0:
        return ""
    tol = 1e-4 * np.maximum(1.0, np.abs(r))
    close = np.abs(r[:, None] - r[None, :]) <= tol[:, None]
    c = int(np.argmax(close.sum(axis=1)))
    members = close[c]
    spread = float(np.max(np.abs(r[members] - r[c])))
    return (f"{int(w[members].sum())} of them (with multiplicity) within {spread:.2g} of "
            f"{r[c].real:.8g}{r[c].imag:+.8g}i")


def report_uncertified(result, verified, diagnosis, top_order: int, strict: bool, stacklevel: int = 3) -> None:
    """Uncertified points of a rightmost-root result: UncertifiedError under ``strict``, else one
    warning naming the reasons (shared by the retarded and the neutral drivers)."""
    if verified.all():
        return
    if strict:
        raise_if_uncertified(result, verified, diagnosis, "rightmost-root computation")
    summary = reason_summary(diagnosis)
    reasons = ", ".join(f"{k}: {v}" for k, v in sorted(summary.items()))
    axis = (" (on-axis: on a stability boundary within the roots' error bounds, NU between the two "
            "counts its diagnosis names)" if "on-axis" in summary else "")
    warnings.warn(
        f"{int((~verified).sum())} of {verified.size} delay points could not be certified up to order "
        f"N = {top_order} ({reasons}){axis}; they are marked unknown (NaN roots, nu and gamma; "
        f"see {type(result).__name__}.diagnosis). strict=True makes this an error", RuntimeWarning,
        stacklevel=stacklevel + 1)
