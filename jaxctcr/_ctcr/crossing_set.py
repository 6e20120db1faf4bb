"""The crossing set of a reduced problem: a dense omega sweep of a scalar margin (the polygon margin
of an affine CE, the unit-circle product of the z-roots with one free delay) refined by bisection
and golden section, the crossing intervals from traced kernel loops (folds), and the sampled torus
sweep of a non-affine system with three or more delays.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import to_device
from .kernels import (TWO_PI, _affine_margin_batch, _fold_batch, _padded, _root_tools, _scatter,
                             _z_last_roots)
from .problem import N_OMEGA, N_OMEGA_1D, RESIDUAL_TOL, Reduced
from .._runtime.memo import Memo
from .pencil import MatrixReduced


# --------------------------------------------------------------------------------------------
# 1-D zero finding on a dense grid: sign changes (bisection) and near-tangencies (golden section)
# --------------------------------------------------------------------------------------------

def _zeros_1d(kind, params, grid, vals, touch_tol=1e-12):
    """Zeros of a continuous function sampled on ``grid`` (values ``vals``).

    Returns (crossings (sorted, sign changes refined by bisection), touches (near-tangencies whose
    golden-section extremum reaches 0 within ``touch_tol``, with no sign change)). A local extremum
    of the samples on the wrong side of zero is refined: if the true extremum crosses zero between
    two samples (a short interval the grid missed) both of its zeros are returned as crossings.
    """
    bisect, golden, _ = _root_tools(kind)
    pos = vals >= 0
    idx = np.flatnonzero(pos[1:] != pos[:-1])
    a_list, b_list = [grid[idx]], [grid[idx + 1]]
    # local extrema of the samples: max of negative runs, min of positive runs
    v = vals
    inner = np.arange(1, v.size - 1)
    is_max = (v[inner] >= v[inner - 1]) & (v[inner] >= v[inner + 1]) & (v[inner] < 0)
    is_min = (v[inner] <= v[inner - 1]) & (v[inner] <= v[inner + 1]) & (v[inner] >= 0)
    cand = inner[is_max | is_min]
    # skip flat stretches (equal neighbours everywhere) and extrema far from zero relative to the
    # local variation (a zero pair between samples needs |v| < |dv| around it)
    if cand.size:
        dv = np.maximum(np.abs(v[cand + 1] - v[cand]), np.abs(v[cand] - v[cand - 1]))
        keep = np.abs(v[cand]) <= 8.0 * dv + touch_tol
        cand = cand[keep]
    touches = []
    if cand.size:
        sign = np.where(v[cand] < 0, 1.0, -1.0)      # maximise f on negative, minimise on positive
        n = cand.size
        xs, fx = _padded(lambda p, a, b, s: golden(p, a, b, s), n, (params,),
                         (grid[cand - 1], grid[cand + 1], sign))
        crossed = np.sign(fx) != np.sign(v[cand])
        crossed &= np.abs(fx) > touch_tol
        for c, x, f, cr in zip(cand, xs, fx, crossed):
            if cr:
                a_list.append(np.array([grid[c - 1], x]))
                b_list.append(np.array([x, grid[c + 1]]))
            elif abs(f) <= touch_tol:
                touches.append(float(x))
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    zs = np.sort(_padded(lambda p, a_, b_: bisect(p, a_, b_), a.size, (params,), (a, b))) if a.size else np.zeros(0)
    return zs, np.array(sorted(touches))


def _intervals_from_zeros(kind, params, zeros, touches, lo, hi):
    """Intervals [a, b] of lo..hi where the margin is >= 0, from its refined zeros."""
    _, _, fun = _root_tools(kind)
    edges = np.concatenate([[lo], zeros, [hi]])
    mids = 0.5 * (edges[:-1] + edges[1:])
    vals = _padded(lambda p, w: fun(p, w), mids.size, (params,), (mids,))
    out = []
    for a, b, v in zip(edges[:-1], edges[1:], vals):
        if v >= 0:
            if out and abs(out[-1][1] - a) <= 0:
                out[-1][1] = b
            else:
                out.append([a, b])
    for t in touches:
        if not any(a <= t <= b for a, b in out):
            out.append([t, t])
    out.sort()
    return np.array(out, dtype=np.float64).reshape(-1, 2)


# --------------------------------------------------------------------------------------------
# The crossing set of a reduced problem
# --------------------------------------------------------------------------------------------

def _zero_root(red: Reduced) -> bool:
    return red.zero_root()


def _omega_grid(omega_max, n):
    return np.linspace(0.0, omega_max, int(n))


def _crossing_set_affine(red: Reduced, omega_max, n_omega):
    """Affine CE: the crossing set from the polygon margin (exact up to bisection)."""
    arrs = red.arrays()
    G = to_device(np.asarray(red.group(), dtype=np.float64))
    grid = _omega_grid(omega_max, n_omega)
    vals = np.asarray(_affine_margin_batch(arrs, G, to_device(np.asarray(grid, dtype=np.float64))))
    if red.mf == 1:
        # one free delay: crossings are the zeros of (|a_1| - |a_0|) / (|a_0| + |a_1|)
        _, _, fun = _root_tools("affine1")
        params = (arrs, G)
        vals = _padded(lambda p, w: fun(p, w), grid.size, (params,), (grid,))
        zs, touches = _zeros_1d("affine1", params, grid, vals)
        pts = np.sort(np.concatenate([zs, touches]))
        return np.stack([pts, pts], axis=1), grid, vals, touches
    zs, touches = _zeros_1d("affine", (arrs, G), grid, vals)
    iv = _intervals_from_zeros("affine", (arrs, G), zs, touches, 0.0, omega_max)
    return iv, grid, vals, touches


def _crossing_points_general1(red: Reduced, omega_max, n_omega):
    """One free delay, general CE: zeros of the unit-circle product of the z-roots (of the pencil's
    eigenvalues on the matrix path)."""
    arrs = red.arrays()
    if isinstance(red, MatrixReduced):
        red.check_linear_last()
        kind, params = "pencil1", (arrs,)
    else:
        kind, params = "general1", (arrs, _scatter(red))
    grid = _omega_grid(omega_max, n_omega)
    _, _, fun = _root_tools(kind)
    vals = _padded(lambda p, w: fun(p, w), grid.size, (params,), (grid,))
    zs, touches = _zeros_1d(kind, params, grid, vals)
    pts = np.sort(np.concatenate([zs, touches]))
    return np.stack([pts, pts], axis=1), touches


_SET_CACHE = Memo(257)


def _slice_crossing_set(red: Reduced, omega_max, n_omega, method):
    """Crossing set of the reduced problem (memoised on its coefficients). Returns (intervals, exact)."""
    key = red.key() + (float(omega_max), int(n_omega), method if method == "general" else "auto")
    iv, exact = _SET_CACHE.get_or_make(key, lambda: _slice_crossing_set_uncached(red, omega_max, n_omega, method))
    return (None if iv is None else iv.copy()), exact


def _slice_crossing_set_uncached(red: Reduced, omega_max, n_omega, method):
    if red.mf == 1:
        # one free delay: the crossings are isolated zeros of a smooth 1-D function; the default
        # two-delay sweep is 16x denser than they need (the zeros are refined by bisection and
        # touches are caught by the local-minimum test)
        if n_omega == N_OMEGA:
            n_omega = N_OMEGA_1D
        if red.affine:
            pts, *_ = _crossing_set_affine(red, omega_max, n_omega)
        else:
            pts, _ = _crossing_points_general1(red, omega_max, n_omega)
        return pts, True
    if red.affine and method != "general":
        iv, *_ = _crossing_set_affine(red, omega_max, n_omega)
        return iv, True
    return None, red.mf == 2


def _merge_intervals(iv):
    iv = sorted([list(map(float, r)) for r in iv])
    out = []
    for a, b in iv:
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def _fold_refine(red: Reduced, X0, wscale):
    """Refine the omega-extrema of traced kernel curves to the folds (the crossing-interval ends)."""
    from .._runtime.batching import pow2_bucket

    X0 = np.asarray(X0, dtype=np.float64)
    # a few points (two per loop): padded on the power-of-two ladder, not to the 256-row bucket
    # (each row is the same single-point Newton, whatever the batch)
    cap = 2048
    Y, res = _padded(lambda a, x: _fold_batch(a, x), X0.shape[0], (red.arrays(),), (X0,),
                     size=lambda k: pow2_bucket(k, cap), big=cap)
    ok = (res < RESIDUAL_TOL) & (np.abs(Y[:, 0] - X0[:, 0]) < 0.05 * np.maximum(1.0, X0[:, 0]))
    return np.where(ok, Y[:, 0], X0[:, 0])


_INTERVALS_CACHE = Memo(65)


def _loop_intervals(red: Reduced, loops, wscale):
    """The crossing intervals of traced kernel loops: each loop's omega range, its ends refined to
    the folds (memoised on the problem and the loops' contents: crossing_set, crossing_curves and
    a stability map each ask for the same loops' intervals)."""
    if not loops:
        return np.zeros((0, 2))
    from .offspring import _loops_digest

    key = red.key() + (_loops_digest(loops), float(wscale))
    return _INTERVALS_CACHE.get_or_make(key, lambda: _loop_intervals_uncached(red, loops, wscale)).copy()


def _loop_intervals_uncached(red: Reduced, loops, wscale):
    ext = []
    for L in loops:
        ext.append(L.X[np.argmin(L.X[:, 0])])
        ext.append(L.X[np.argmax(L.X[:, 0])])
    w = _fold_refine(red, np.array(ext), wscale)
    return _merge_intervals([[w[2 * i], w[2 * i + 1]] for i in range(len(loops))])


_FULL_SET_CACHE = Memo(17)

#: The near-root test of the sampled torus sweep (min |log |z|| below it marks a frequency).
FULL_SET_NEAR = 1e-3


def _sampled_full_set(red_full: Reduced, omega_max, n_omega=512, n_theta=64, n_head=16):
    """m >= 3, non-affine: crossing evidence on a sampled torus (theta_1..theta_{m-2} on a grid);
    memoised on the reduced problem (a 2-D slice's curves and map both ask for it)."""
    key = red_full.key() + (float(omega_max), int(n_omega), int(n_theta), int(n_head))
    return _FULL_SET_CACHE.get_or_make(
        key, lambda: _sampled_full_set_uncached(red_full, omega_max, n_omega, n_theta, n_head)).copy()


def _sampled_full_set_uncached(red_full: Reduced, omega_max, n_omega, n_theta, n_head):
    """On the matrix path the torus points whose z_last all lie provably outside the circle by more
    than the near-root margin (:meth:`jaxctcr._ctcr.pencil.MatrixReduced.last_roots` with
    ``skip_outside``) are not solved: their inside count is exactly 0 and they are not near, which
    is all this sweep reads, so the marked frequencies are those of the full sweep."""
    m = red_full.mf
    w = np.linspace(omega_max / n_omega, omega_max, n_omega)
    th = np.linspace(0, TWO_PI, n_theta, endpoint=False)
    heads = np.array(list(itertools.product(*[np.linspace(0, TWO_PI, n_head, endpoint=False)] * (m - 2))))
    if isinstance(red_full, MatrixReduced):
        H = np.array([np.concatenate([h, [t]]) for h in heads for t in th])       # (nh*nth, m-1)

        def f(_a, _s, ww, _h, _t):
            ww = np.asarray(ww)
            Zf, _ = red_full.last_roots(np.repeat(ww, H.shape[0]), np.tile(H, (ww.size, 1)),
                                        skip_outside=FULL_SET_NEAR)
            return Zf.reshape(ww.size, heads.shape[0], th.size, -1)

        arrs = S = None
    else:
        arrs = red_full.arrays()
        S = _scatter(red_full)

        def fn(a, s, ww, hh, t):
            return _z_last_roots(a, s, ww, tuple(hh) + (t,))

        f = jax.jit(jax.vmap(jax.vmap(jax.vmap(fn, in_axes=(None, None, None, None, 0)),
                                      in_axes=(None, None, None, 0, None)), in_axes=(None, None, 0, None, None)))
    has = np.zeros(n_omega, bool)
    for c0 in range(0, n_omega, 64):
        Z = np.asarray(f(arrs, S, jnp.asarray(w[c0:c0 + 64]), jnp.asarray(heads), jnp.asarray(th)))
        inside = np.sum(np.abs(Z) < 1, axis=-1).reshape(Z.shape[0], -1)
        near = np.min(np.abs(np.log(np.abs(Z) + 1e-300)), axis=-1).reshape(Z.shape[0], -1).min(axis=1) < FULL_SET_NEAR
        has[c0:c0 + 64] = (inside.min(axis=1) != inside.max(axis=1)) | near
    if not has.any():
        return np.zeros((0, 2))
    d = np.diff(np.concatenate([[0], has.astype(np.int8), [0]]))
    s = np.flatnonzero(d == 1)
    e = np.flatnonzero(d == -1) - 1
    step = w[1] - w[0]
    return np.column_stack([np.maximum(w[s] - step, 0), np.minimum(w[e] + step, omega_max)])
