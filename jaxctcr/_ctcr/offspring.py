"""CTCR offspring (eq. (21)): the shifted copies of each kernel loop that reach the window, densified
by Newton-projected midpoints, clipped to the window with refined edge points, and assembled into
:class:`~jaxctcr._ctcr.results.Curve` objects with certified residuals, root tendencies and
kernel / degenerate flags; with one free delay the offspring points of the crossing frequencies.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import jax.numpy as jnp
import numpy as np

from .kernels import TWO_PI, _padded, _project_face, _residual_batch
from .loops import _Loop, _project_converged
from .problem import RESIDUAL_TOL, Reduced, WindowError
from .results import Curve
from .._runtime.memo import Memo
from .pencil import MatrixReduced
from .tendency import proposition2, tendencies


# --------------------------------------------------------------------------------------------
# Offspring (eq. (21)) inside a window; densification; clipping
# --------------------------------------------------------------------------------------------

def _shift_range(X, lo, hi):
    """Per free delay, the integer shifts k with (phi + 2 pi k)/omega in [lo, hi] for some point."""
    w = X[:, :1]
    klo = np.ceil((lo[None, :] * w - X[:, 1:]) / TWO_PI)
    khi = np.floor((hi[None, :] * w - X[:, 1:]) / TWO_PI)
    return klo, khi


#: Rows of one projection call (the first bucket of :data:`jaxctcr._ctcr.kernels.BUCKETS`):
#: small enough that the padding of a batch wastes little and that n = 50 matrices fit in memory.
PROJECT_CHUNK = 2048


def _chunk_cuts(n: int) -> list:
    """Row ranges for padded kernel calls: PROJECT_CHUNK rows each, the remainder in calls of 256
    (padded to that bucket) unless it is large."""
    small = 256
    cuts = list(range(0, n - n % PROJECT_CHUNK, PROJECT_CHUNK))
    rest = n % PROJECT_CHUNK
    if rest:
        start = n - rest
        if rest > 4 * small:
            cuts.append(start)
        else:
            cuts += list(range(start, n, small))
    cuts.append(n)
    return list(zip(cuts[:-1], cuts[1:]))


def _project_chunked(arrs, X, wscale):
    """:func:`jaxctcr._ctcr.loops._project_converged` (Gauss-Newton until converged, at most 8
    steps) in calls of at most PROJECT_CHUNK rows, the remainder in
    calls of 256 (instead of one call padded to the next bucket: 300 rows ran as 2048). Each row's
    projection is the same single-point kernel, so the result does not depend on the chunking."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] == 0:
        return _project_converged(arrs, X, wscale)
    outs = [_project_converged(arrs, X[c0:c1], wscale) for c0, c1 in _chunk_cuts(X.shape[0])]
    return tuple(np.concatenate([o[i] for o in outs]) for i in range(3))


def _residual_chunked(arrs, X, wscale):
    """(residual, sing) of :func:`jaxctcr._ctcr.kernels._residual_point` at the rows of X, chunked
    as :func:`_project_chunked` (bounded memory at n = 50)."""
    outs = [_padded(lambda a, x: _residual_batch(a, x, jnp.float64(wscale)), c1 - c0, (arrs,), (X[c0:c1],))
            for c0, c1 in _chunk_cuts(X.shape[0])]
    return tuple(np.concatenate([o[i] for o in outs]) for i in range(2))


def _densify(arrs, X, lo, hi, wscale, ndiv: int, bad, rounds: int = 30):
    """Insert Newton-projected midpoints until every segment that can appear in the window is
    shorter than 1/ndiv of the window (in tau, for the largest relevant offspring shift) and short in
    kernel coordinates (one polyline: :func:`_densify_many`)."""
    (X,), (bad,) = _densify_many(arrs, [X], [bad], lo, hi, wscale, ndiv, rounds)
    return X, bad


def _project_memo(arrs, M, wscale, memo):
    """:func:`_project_chunked` of the rows of M, through ``memo`` (a dict from a row's bytes to its
    projected row and residual): rows seen before are not projected again. A projection is a
    function of its start row alone (each row the same single-point Newton, whatever the batch),
    so a remembered row is the one a new projection would give."""
    if memo is None:
        P, res, _ = _project_chunked(arrs, M, wscale)
        return P, res
    M = np.ascontiguousarray(M, dtype=np.float64)
    keys = [M[i].tobytes() for i in range(M.shape[0])]
    new = [i for i, k in enumerate(keys) if k not in memo]
    if new:
        Pn, rn, _ = _project_chunked(arrs, M[new], wscale)
        for j, i in enumerate(new):
            memo[keys[i]] = (Pn[j], rn[j])
    P = np.array([memo[k][0] for k in keys]).reshape(M.shape)
    res = np.array([memo[k][1] for k in keys], dtype=np.float64)
    return P, res


def _densify_many(arrs, Xs, bads, lo, hi, wscale, ndiv: int, rounds: int = 30, memo=None):
    """:func:`_densify` of several polylines at once: each round projects the midpoints of all of
    them in one batch (the same rule, rounds and projections per polyline as one at a time).

    ``memo``: a dict of projected midpoints (:func:`_project_memo`) shared by the windows of one
    problem (a stability map densifies the loops again for a window slightly larger than its
    grid's, a schedule for two more): a midpoint met before, the same bytes, is not projected
    again, and the result is the one without the memo."""
    span = hi - lo
    Xs, bads = list(Xs), list(bads)
    active = [i for i, X in enumerate(Xs) if X.shape[0] >= 2]
    for _ in range(rounds):
        jobs = []
        for i in active:
            X, bad = Xs[i], bads[i]
            if X.shape[0] < 2:
                continue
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
            if idx.size:
                jobs.append((i, idx, 0.5 * (a[idx] + b[idx])))
        if not jobs:
            break
        active = [i for i, _, _ in jobs]
        P_all, res_all = _project_memo(arrs, np.concatenate([m for _, _, m in jobs]), wscale, memo)
        o = 0
        for i, idx, mid in jobs:
            X, bad = Xs[i], bads[i]
            P, res = P_all[o:o + idx.size], res_all[o:o + idx.size]
            o += idx.size
            a, b = X[:-1], X[1:]
            seg = np.sqrt(((b[idx, 0] - a[idx, 0]) / wscale) ** 2 + np.sum((b[idx, 1:] - a[idx, 1:]) ** 2, axis=1))
            moved = np.sqrt(((P[:, 0] - mid[:, 0]) / wscale) ** 2 + np.sum((P[:, 1:] - mid[:, 1:]) ** 2, axis=1))
            good = (res < RESIDUAL_TOL) & (moved <= seg) & np.all(np.isfinite(P), axis=1)
            P = np.where(good[:, None], P, mid)
            Xs[i] = np.insert(X, idx + 1, P, axis=0)
            bads[i] = np.insert(bad, idx + 1, ~good)
    return Xs, bads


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
_CACHE_MAX = 8
_FINAL_CACHE = Memo(4 * _CACHE_MAX)
_PIECES_CACHE = Memo(_CACHE_MAX, on_full=_FINAL_CACHE.clear)    # finished curves hang off their pieces


#: Projected densification midpoints per problem (:func:`_project_memo`), a few problems at a time.
_MIDPOINTS = Memo(4)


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

    def make():
        pieces = _pieces_2d_uncached(red, loops, lo, hi, wscale, ndiv)
        for X, B, _ in pieces:
            X.setflags(write=False)
            B.setflags(write=False)
        return pieces

    return _PIECES_CACHE.get_or_make(key, make)


def _pieces_2d_uncached(red: Reduced, loops, win_free_lo, win_free_hi, wscale, ndiv):
    arrs = red.arrays()
    lo, hi = np.asarray(win_free_lo, float), np.asarray(win_free_hi, float)
    raw = []          # (Y, bad, loop, s, e, pre, post)
    memo = _MIDPOINTS.get_or_make(red.key() + (float(wscale),), dict)
    Xd, Bd = _densify_many(arrs, [L.X for L in loops], [L.bad for L in loops], lo, hi, wscale, ndiv, memo=memo)
    for li, loop in enumerate(loops):
        dense = _Loop(Xd[li], loop.closed, loop.winding, Bd[li])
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
    final = _FINAL_CACHE.get_or_make(key, lambda: _finalize_uncached(red, pieces, wscale))
    return [dataclasses.replace(c, **{f.name: np.array(getattr(c, f.name), copy=True)
                                      for f in dataclasses.fields(c)
                                      if isinstance(getattr(c, f.name), np.ndarray)})
            for c in final]


def _finalize_key(red) -> tuple:
    """What the curves depend on beyond the pieces: the free and fixed delays (delay points from
    kernel coordinates) and the full system of the root tendencies."""
    if isinstance(red, MatrixReduced):
        full = (np.asarray(red.dde.E).tobytes(), np.shape(red.dde.E))
    else:
        full = (np.asarray(red.qp.exponents).tobytes(), np.asarray(red.qp.coeffs).tobytes(), np.shape(red.qp.exponents))
    return (tuple(red.free), tuple(sorted(red.fix.items())), int(red.m)) + full


def _finalize_uncached(red: Reduced, pieces, wscale):
    from .tendency import tendencies_and_proposition2

    arrs = red.arrays()
    X = np.concatenate([p[0] for p in pieces])
    bad = np.concatenate([p[1] for p in pieces])
    sizes = [p[0].shape[0] for p in pieces]
    # residual and singularity at every point; points above the tolerance get a Newton polish
    res, sing = _residual_chunked(arrs, X, wscale)
    moved = np.ones(X.shape[0], bool)
    redo = np.flatnonzero(~(res < RESIDUAL_TOL))
    if redo.size:
        Xp, rp, sp = _project_chunked(arrs, X[redo], wscale)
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
    X, res, sing = _project_chunked(arrs, X0, wscale)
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
