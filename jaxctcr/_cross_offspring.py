"""CTCR offspring (eq. (21)): the shifted copies of each kernel loop that reach the window, densified
by Newton-projected midpoints, clipped to the window with refined edge points, and assembled into
:class:`~jaxctcr._cross_results.Curve` objects with certified residuals, root tendencies and
kernel / degenerate flags; with one free delay the offspring points of the crossing frequencies.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax.numpy as jnp
import numpy as np

from ._cross_kernels import TWO_PI, _padded, _project, _project_face, _residual_batch
from ._cross_loops import _Loop
from ._cross_problem import RESIDUAL_TOL, Reduced, WindowError
from ._cross_results import Curve
from ._pencil import MatrixReduced
from ._tendency import proposition2, tendencies


# --------------------------------------------------------------------------------------------
# Offspring (eq. (21)) inside a window; densification; clipping
# --------------------------------------------------------------------------------------------

def _shift_range(X, lo, hi):
    """Per free delay, the integer shifts k with (phi + 2 pi k)/omega in [lo, hi] for some point."""
    w = X[:, :1]
    klo = np.ceil((lo[None, :] * w - X[:, 1:]) / TWO_PI)
    khi = np.floor((hi[None, :] * w - X[:, 1:]) / TWO_PI)
    return klo, khi


def _densify(arrs, X, lo, hi, wscale, ndiv: int, bad, rounds: int = 30):
    """Insert Newton-projected midpoints until every segment that can appear in the window is
    shorter than 1/ndiv of the window (in tau, for the largest relevant offspring shift) and short in
    kernel coordinates."""
    span = hi - lo
    for _ in range(rounds):
        if X.shape[0] < 2:
            break
        klo, khi = _shift_range(X, lo, hi)
        a, b = X[:-1], X[1:]
        kl = np.minimum(klo[:-1], klo[1:])
        kh = np.maximum(khi[:-1], khi[1:])
        relevant = np.all(kl <= kh, axis=1)
        L2 = np.zeros(a.shape[0])
        for k in (kl, kh):
            ta = (a[:, 1:] + TWO_PI * k) / a[:, :1]
            tb = (b[:, 1:] + TWO_PI * k) / b[:, :1]
            L2 = np.maximum(L2, np.sum(((tb - ta) / span) ** 2, axis=1))
        kern = np.sqrt(((b[:, 0] - a[:, 0]) / wscale) ** 2 + np.sum((b[:, 1:] - a[:, 1:]) ** 2, axis=1))
        need = (relevant & (L2 > (1.0 / ndiv) ** 2)) | (kern > 0.05)
        need &= ~(bad[:-1] & bad[1:])
        idx = np.flatnonzero(need)
        if idx.size == 0:
            break
        mid = 0.5 * (a[idx] + b[idx])
        P, res, _ = _project(arrs, mid, wscale)
        seg = np.sqrt(((b[idx, 0] - a[idx, 0]) / wscale) ** 2 + np.sum((b[idx, 1:] - a[idx, 1:]) ** 2, axis=1))
        moved = np.sqrt(((P[:, 0] - mid[:, 0]) / wscale) ** 2 + np.sum((P[:, 1:] - mid[:, 1:]) ** 2, axis=1))
        good = (res < RESIDUAL_TOL) & (moved <= seg) & np.all(np.isfinite(P), axis=1)
        P = np.where(good[:, None], P, mid)
        X = np.insert(X, idx + 1, P, axis=0)
        bad = np.insert(bad, idx + 1, ~good)
    return X, bad


def _offspring_polylines(loop: _Loop, lo, hi):
    """The shifted copies (eq. (21), all integer shifts that reach the window) of a lifted loop,
    as polylines in (omega, Phi) with tau = Phi / omega; copies of a winding loop that continue each
    other are concatenated into one polyline."""
    X = loop.X
    klo, khi = _shift_range(X, lo, hi)
    kmin = klo.min(axis=0).astype(np.int64)
    kmax = khi.max(axis=0).astype(np.int64)
    if np.any(kmin > kmax):
        return []
    n_shift = int(np.prod(kmax - kmin + 1))
    if n_shift > 200000:
        raise WindowError(
            f"the window needs {n_shift} offspring copies of a kernel curve (delays far beyond 2 pi/omega); "
            "give a smaller window (seconds, not milliseconds?)")
    shifts = np.array(list(itertools.product(*[range(a, b + 1) for a, b in zip(kmin, kmax)])), dtype=np.int64)
    out = []
    w = loop.winding
    if not loop.closed or not np.any(w):
        for k in shifts:
            Y = X.copy()
            Y[:, 1:] += TWO_PI * k
            out.append((Y, loop.bad))
        return out
    # a loop that winds around the torus: its copies chain into infinite curves
    X = X.copy()
    bad = loop.bad
    j0 = int(np.flatnonzero(w)[0])
    if w[j0] < 0:
        X = X[::-1].copy()
        bad = bad[::-1]
        w = -w
    classes: dict = {}
    for k in shifts:
        n = int(k[j0] // w[j0])
        rep = tuple(int(v) for v in (k - n * w))
        classes.setdefault(rep, []).append(n)
    body, bbody = X[:-1], bad[:-1]
    for rep, ns in classes.items():
        n0, n1 = min(ns) - 1, max(ns) + 1
        parts, bparts = [], []
        for n in range(n0, n1 + 1):
            Y = body.copy()
            Y[:, 1:] += TWO_PI * (np.asarray(rep) + n * w)
            parts.append(Y)
            bparts.append(bbody)
        last = X[-1:].copy()
        last[:, 1:] += TWO_PI * (np.asarray(rep) + n1 * w)
        parts.append(last)
        bparts.append(bad[-1:])
        out.append((np.concatenate(parts), np.concatenate(bparts)))
    return out


def _clip(Y, lo, hi):
    """Runs of a polyline (omega, Phi) inside the window lo <= Phi/omega <= hi: (start, end, the
    outside neighbour before or None, the outside neighbour after or None). The edge points are
    refined by the caller, all in one batch."""
    tau = Y[:, 1:] / Y[:, :1]
    tol = 1e-12 * (hi - lo)
    inside = np.all((tau >= lo - tol) & (tau <= hi + tol), axis=1)
    if not inside.any():
        return []
    d = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    pieces = []
    for s, e in zip(starts, ends):
        pre = s - 1 if s > 0 else None
        post = e + 1 if e + 1 < Y.shape[0] else None
        pieces.append((s, e, pre, post))
    return pieces


def _edge_point(Yin, Yout, lo, hi):
    """Where the chord from an inside point to an outside point leaves the window: (x0, face, bound)."""
    best_t, face, bound = 2.0, 0, lo[0]
    dY = Yout - Yin
    for j in range(lo.size):
        for b in (lo[j], hi[j]):
            den = dY[1 + j] - b * dY[0]
            if den == 0:
                continue
            t = (b * Yin[0] - Yin[1 + j]) / den
            if 0 <= t <= 1 and t < best_t:
                best_t, face, bound = t, j, b
    if best_t > 1:
        best_t = 0.0
    return Yin + best_t * dY, face, bound


# --------------------------------------------------------------------------------------------
# Assembly: pieces -> curves with root tendencies and flags
# --------------------------------------------------------------------------------------------

#: Memo of :func:`_pieces_2d` and :func:`_finalize` (a stability map repeats the crossing_curves
#: call of the same window: the grid's own window, for its ``curves``); keyed by the reduced
#: problem, the loops' contents, the window and the settings. The cached pieces are read-only.
_PIECES_CACHE: dict = {}
_FINAL_CACHE: dict = {}
_CACHE_MAX = 8


def _loops_digest(loops) -> bytes:
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for L in loops:
        for a in (L.X, L.bad, L.winding):
            a = np.ascontiguousarray(a)
            h.update(str(a.shape).encode() + a.dtype.str.encode())
            h.update(a.tobytes())
        h.update(b"c" if L.closed else b"o")
    return h.digest()


def _pieces_2d(red: Reduced, loops, win_free_lo, win_free_hi, wscale, ndiv):
    """All offspring pieces inside the window: list of (X (Q, 3) kernel coords, bad (Q,), loop id)
    (memoised: :data:`_PIECES_CACHE`; the same list object for the same arguments)."""
    lo, hi = np.asarray(win_free_lo, float), np.asarray(win_free_hi, float)
    key = (red.key(), _loops_digest(loops), lo.tobytes(), hi.tobytes(), float(wscale), int(ndiv))
    if key not in _PIECES_CACHE:
        if len(_PIECES_CACHE) >= _CACHE_MAX:
            _PIECES_CACHE.clear()
            _FINAL_CACHE.clear()
        pieces = _pieces_2d_uncached(red, loops, lo, hi, wscale, ndiv)
        for X, B, _ in pieces:
            X.setflags(write=False)
            B.setflags(write=False)
        _PIECES_CACHE[key] = pieces
    return _PIECES_CACHE[key]


def _pieces_2d_uncached(red: Reduced, loops, win_free_lo, win_free_hi, wscale, ndiv):
    arrs = red.arrays()
    lo, hi = np.asarray(win_free_lo, float), np.asarray(win_free_hi, float)
    raw = []          # (Y, bad, loop, s, e, pre, post)
    for li, loop in enumerate(loops):
        X, bad = loop.X, loop.bad
        if X.shape[0] >= 2:
            X, bad = _densify(arrs, X, lo, hi, wscale, ndiv, bad)
        dense = _Loop(X, loop.closed, loop.winding, bad)
        for Y, b in _offspring_polylines(dense, lo, hi):
            for s, e, pre, post in _clip(Y, lo, hi):
                raw.append((Y, b, li, s, e, pre, post))
    # edge points, refined in one batch
    reqs = []
    for r, (Y, b, li, s, e, pre, post) in enumerate(raw):
        if pre is not None:
            reqs.append((r, 0) + _edge_point(Y[s], Y[pre], lo, hi))
        if post is not None:
            reqs.append((r, 1) + _edge_point(Y[e], Y[post], lo, hi))
    edge = {}
    if reqs:
        X0 = np.array([q[2] for q in reqs])
        faces = np.array([q[3] for q in reqs])
        bounds = np.array([q[4] for q in reqs])
        Xr, res, cres = _project_face(arrs, X0, wscale, faces, bounds)
        for q, x, rr, cr, x0 in zip(reqs, Xr, res, cres, X0):
            good = rr < RESIDUAL_TOL and cr < 1e-12 and np.all(np.isfinite(x))
            tau = x[1:] / x[0]
            good = good and np.all((tau >= lo - 1e-9 * (hi - lo)) & (tau <= hi + 1e-9 * (hi - lo)))
            edge[(q[0], q[1])] = (x if good else x0, not good)
    pieces = []
    for r, (Y, b, li, s, e, pre, post) in enumerate(raw):
        Xs, bs = [Y[s:e + 1]], [b[s:e + 1]]
        if (r, 0) in edge:
            x, bd = edge[(r, 0)]
            Xs.insert(0, x[None])
            bs.insert(0, np.array([bd]))
        if (r, 1) in edge:
            x, bd = edge[(r, 1)]
            Xs.append(x[None])
            bs.append(np.array([bd]))
        X = np.concatenate(Xs)
        B = np.concatenate(bs)
        # drop zero-length duplicates at the ends (an edge point equal to its neighbour)
        keep = np.ones(X.shape[0], bool)
        dup = np.all(np.abs(np.diff(X, axis=0)) <= 1e-15 * np.maximum(1, np.abs(X[1:])), axis=1)
        keep[1:] &= ~dup
        pieces.append((X[keep], B[keep], li))
    return pieces


def _finalize(red: Reduced, pieces, wscale):
    """Curves from pieces: Newton-certified residuals, root tendencies, kernel/degenerate flags
    (memoised for pieces that :func:`_pieces_2d` returned: copies of the same curves)."""
    if not pieces:
        return []
    key = next((k for k, v in _PIECES_CACHE.items() if v is pieces), None)
    if key is None:
        return _finalize_uncached(red, pieces, wscale)
    key = key + (float(wscale), _finalize_key(red))
    if key not in _FINAL_CACHE:
        _FINAL_CACHE[key] = _finalize_uncached(red, pieces, wscale)
    return [dataclasses.replace(c, **{f.name: np.array(getattr(c, f.name), copy=True)
                                      for f in dataclasses.fields(c)
                                      if isinstance(getattr(c, f.name), np.ndarray)})
            for c in _FINAL_CACHE[key]]


def _finalize_key(red) -> tuple:
    """What the curves depend on beyond the pieces: the free and fixed delays (delay points from
    kernel coordinates) and the full system of the root tendencies."""
    if isinstance(red, MatrixReduced):
        full = (np.asarray(red.dde.E).tobytes(), np.shape(red.dde.E))
    else:
        full = (np.asarray(red.qp.exponents).tobytes(), np.asarray(red.qp.coeffs).tobytes(), np.shape(red.qp.exponents))
    return (tuple(red.free), tuple(sorted(red.fix.items())), int(red.m)) + full


def _finalize_uncached(red: Reduced, pieces, wscale):
    from ._tendency import tendencies_and_proposition2

    arrs = red.arrays()
    X = np.concatenate([p[0] for p in pieces])
    bad = np.concatenate([p[1] for p in pieces])
    sizes = [p[0].shape[0] for p in pieces]
    # residual and singularity at every point; points above the tolerance get a Newton polish
    res, sing = _padded(lambda a, x: _residual_batch(a, x, jnp.float64(wscale)), X.shape[0], (arrs,), (X,))
    moved = np.ones(X.shape[0], bool)
    redo = np.flatnonzero(~(res < RESIDUAL_TOL))
    if redo.size:
        Xp, rp, sp = _project(arrs, X[redo], wscale)
        close = np.abs(Xp - X[redo]).max(axis=1) <= 1e-6 * np.maximum(1.0, np.abs(X[redo]).max(axis=1))
        X[redo] = np.where(close[:, None], Xp, X[redo])
        res[redo] = np.where(close, rp, res[redo])
        sing[redo] = np.where(close, sp, sing[redo])
        moved[redo] = close
    omega = X[:, 0]
    tau = red.full_taus(omega, X[:, 1:])
    qpa = red.tendency_arrays()
    T, P2 = tendencies_and_proposition2(qpa, omega, tau, red.free)
    free = list(red.free)
    kernel = np.all(tau[:, free] * omega[:, None] < TWO_PI, axis=1)
    degenerate = bad | ~moved | (T.residual >= RESIDUAL_TOL) | T.multiple
    degenerate |= np.any(T.rt[:, free] == 0, axis=1)
    degenerate |= ~np.all(P2.consistent[:, free], axis=1)
    if red.mf == 2:
        degenerate |= sing < 1e-8
    out = []
    o = 0
    for (Xi, _, li), n in zip(pieces, sizes):
        sl = slice(o, o + n)
        o += n
        out.append(Curve(omega=omega[sl], tau=tau[sl], rt=T.rt[sl].astype(np.int8), kernel=kernel[sl],
                         degenerate=degenerate[sl], residual=T.residual[sl], sensitivity=T.sensitivity[sl],
                         loop=li, phi=X[sl, 1:]))
    return out


def _points_1d(red: Reduced, points, lo, hi, wscale):
    """One free delay: crossing frequencies -> Newton-refined (omega, theta) -> offspring points."""
    arrs = red.arrays()
    om = points[:, 0]
    if om.size == 0:
        return []
    if red.affine:
        G = red.group()
        c = np.array([_np_coef(red, w) for w in om])                # (P, K)
        a = c @ G.T
        z = -a[:, 0] / a[:, 1]
        cand = [(w, np.mod(-np.angle(zz), TWO_PI)) for w, zz in zip(om, z)]
    elif isinstance(red, MatrixReduced):
        Z = red.points_1d_roots(om)
        cand = []
        for w, zz in zip(om, Z):
            zz = zz[np.isfinite(zz) & (np.abs(np.abs(zz) - 1) < 1e-5)]
            cand += [(w, np.mod(-np.angle(z), TWO_PI)) for z in zz]
    else:
        cand = []
        for w in om:
            cc = _np_coef(red, w)
            q = np.zeros(red.degrees[0] + 1, complex)
            for ck, e in zip(cc, red.exps[:, 0]):
                q[e] += ck
            r = np.roots(np.trim_zeros(q[::-1], "f"))
            r = r[np.abs(np.abs(r) - 1) < 1e-5]
            cand += [(w, np.mod(-np.angle(zz), TWO_PI)) for zz in r]
    X0 = np.array(cand, dtype=np.float64).reshape(-1, 2)
    X, res, sing = _project(arrs, X0, wscale)
    pieces = []
    for x, r, sg in zip(X, res, sing):
        w, th = x[0], np.mod(x[1], TWO_PI)
        k0 = math.ceil((lo[0] * w - th) / TWO_PI - 1e-12)
        k1 = math.floor((hi[0] * w - th) / TWO_PI + 1e-12)
        ks = np.arange(max(k0, 0 if lo[0] >= 0 else k0), k1 + 1)
        if ks.size == 0:
            continue
        Xk = np.column_stack([np.full(ks.size, w), th + TWO_PI * ks])
        pieces.append((Xk, np.full(ks.size, not (r < RESIDUAL_TOL)), len(pieces)))
    return pieces


def _np_coef(red: Reduced, w):
    s = 1j * w
    return np.array([np.polyval(c, s) for c in red.coeffs]) * np.exp(-s * red.hfix)
