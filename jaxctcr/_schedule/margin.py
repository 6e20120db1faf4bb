"""The margin of :func:`jaxctcr.schedule`'s result: the L-inf distance from the chosen delays to the
nearest crossing curve (from the CTCR curves where they exist, else along spectral rays)."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np

from .engine import _Engine


# --------------------------------------------------------------------------------------------
# Margin: L-inf distance to the nearest crossing curve
# --------------------------------------------------------------------------------------------

def _square_directions(p):
    """Points of the L-inf unit circle at perimeter parameter p in [0, 8) (corners at 0, 2, 4, 6)."""
    p = np.mod(np.asarray(p, dtype=np.float64), 8.0)
    side = np.minimum(np.floor(p / 2).astype(int), 3)
    a = p - 2 * side - 1
    d = np.empty(p.shape + (2,))
    for s, (x, y) in enumerate([(1 + 0 * a, a), (-a, 1 + 0 * a), (-1 + 0 * a, -a), (a, -1 + 0 * a)]):
        sel = side == s
        d[sel, 0], d[sel, 1] = x[sel], y[sel]
    return d


def _sphere_directions(m, per_side):
    if m == 1:
        return np.array([[1.0], [-1.0]])
    if m == 2:
        return _square_directions(np.arange(4 * per_side) * (8.0 / (4 * per_side)))
    g = np.linspace(-1, 1, max(3, per_side // 2 + 1))
    dirs = []
    for j in range(m):
        for sgn in (-1.0, 1.0):
            for rest in itertools.product(g, repeat=m - 1):
                d = np.insert(np.array(rest), j, sgn)
                dirs.append(d)
    return np.unique(np.round(np.array(dirs), 12), axis=0)


def _first_crossings(eng: _Engine, tau, dirs, scale, step, reach, tol, start=0.0):
    """Per ray tau + t * scale * d (|d|_inf = 1) the first t in (0, reach] with Re s_dom >= 0, to tol;
    inf where none (or where the ray leaves the orthant tau >= 0 first). Rays march in lockstep and
    stop at the first step where any ray hits (the smaller hits cannot lie on the others).

    ``start``: a proven lower bound of every hit (no point with Re s_dom >= 0 within L-inf distance
    ``start`` of tau, :func:`_margin`): the march begins at the last step k * step <= start, so the
    steps before it, whose values cannot hit, are not evaluated; the result is the full march's."""
    dirs = np.asarray(dirs, dtype=np.float64)
    vec = dirs * scale
    with np.errstate(divide="ignore", invalid="ignore"):
        exit_t = np.where(vec < 0, tau / -vec, np.inf).min(axis=1)
    limit = np.minimum(exit_t, reach)
    n_steps = int(math.ceil(reach / step))
    hit = np.full(dirs.shape[0], np.inf)
    lo = np.zeros(dirs.shape[0])
    k0 = max(0, int(math.floor(max(float(start), 0.0) / step)))
    for k in range(k0 + 1, n_steps + 1):
        t = np.minimum(k * step, limit)
        alive = (k - 1) * step < limit
        if not np.any(alive):
            break
        re = eng.rightmost_re(tau + t[alive, None] * vec[alive])
        hits = np.zeros(dirs.shape[0], bool)
        hits[alive] = re >= 0
        if np.any(hits):
            hi_t = t.copy()
            lo_t = np.full_like(t, (k - 1) * step)
            idx = np.nonzero(hits)[0]
            a, b = lo_t[idx], hi_t[idx]
            while np.max(b - a) > tol:
                mid = 0.5 * (a + b)
                r = eng.rightmost_re(tau + mid[:, None] * vec[idx])
                up = r >= 0
                b = np.where(up, mid, b)
                a = np.where(up, a, mid)
            hit[idx] = b
            return hit
        lo = t
    return hit


def _spectral_margin(eng: _Engine, tau, scale=None, step=5e-4, reach=None, tol=1e-7, per_side=8, start=0.0):
    """L-inf distance (scaled by `scale` per delay) from tau to the nearest point with
    Re s_dom >= 0, by ray marching and bisection, then a fan of rays around the nearest one.

    A fallback for the crossing curves: a crossing curve that only touches the imaginary axis
    (tangency) and pieces thinner than the ray spacing can be missed. ``start``: a proven lower
    bound of the distance (:func:`_first_crossings`)."""
    m = tau.size
    scale = np.ones(m) if scale is None else np.asarray(scale, dtype=np.float64)
    reach = 0.2 if reach is None else reach
    dirs = _sphere_directions(m, per_side)
    if start >= reach:          # no hit within reach is possible: what the full march finds
        return np.inf, None
    hits = _first_crossings(eng, tau, dirs, scale, step, reach, tol, start)
    if not np.any(np.isfinite(hits)):
        return np.inf, None
    best = int(np.argmin(hits))
    margin, where = hits[best], dirs[best]
    if m == 2:
        p_all = np.arange(4 * per_side) * (8.0 / (4 * per_side))
        dp = 8.0 / (4 * per_side)
        fan = p_all[best] + np.linspace(-dp, dp, 11)[1:-1]
        fan_dirs = _square_directions(fan)
        fh = _first_crossings(eng, tau, fan_dirs, scale, step / 2, min(reach, margin + step), tol, start)
        if np.any(fh < margin):
            k = int(np.argmin(fh))
            margin, where = fh[k], fan_dirs[k]
    return float(margin), tau + margin * scale * where


def _segment_linf_distance(p, a, b, scale):
    """Exact min over t in [0, 1] of max_j |a_j + t (b_j - a_j) - p_j| / scale_j for segments (S, m)."""
    c = (a - p) / scale
    e = (b - a) / scale
    S, m = c.shape
    cands = [np.zeros(S), np.ones(S)]
    with np.errstate(divide="ignore", invalid="ignore"):
        for j in range(m):
            cands.append(-c[:, j] / e[:, j])
            for k in range(j + 1, m):
                cands.append(-(c[:, j] - c[:, k]) / (e[:, j] - e[:, k]))
                cands.append(-(c[:, j] + c[:, k]) / (e[:, j] + e[:, k]))
    T = np.clip(np.nan_to_num(np.stack(cands, axis=1), nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
    vals = np.max(np.abs(c[:, None, :] + T[:, :, None] * e[:, None, :]), axis=2)
    k = np.argmin(vals, axis=1)
    return vals[np.arange(S), k], a + T[np.arange(S), k][:, None] * (b - a)


def _crossing_curves_fn():
    try:
        from .._ctcr.curves import crossing_curves
    except ImportError:
        return None
    return crossing_curves


def _curve_margin(curves_obj, tau, scale):
    best, where = np.inf, None
    for curve in curves_obj.curves:
        pts = np.asarray(curve.tau, dtype=np.float64)
        if pts.shape[0] == 0:
            continue
        if pts.shape[0] == 1:
            a = b = pts
        else:
            a, b = pts[:-1], pts[1:]
        d, w = _segment_linf_distance(tau[None], a, b, scale)
        k = int(np.argmin(d))
        if d[k] < best:
            best, where = float(d[k]), w[k]
    return best, where


#: Seconds given up below the proven crossing-free radius (the polylines' chords lie within ~1e-6 s
#: of the true curves; rounding).
CLEAR_SLACK = 1e-5


def _proven_clear(system, curves, d, inside, sc) -> float:
    """A lower bound (scaled L-inf distance) of the distance from tau to the nearest point with
    Re s_dom >= 0, from the crossing curves of a window that holds the ball of radius ``inside``
    around tau (clipped at tau = 0): no curve polyline lies within d > inside, the true curves lie
    within their chords' deviation (CLEAR_SLACK seconds) of the polylines, so no root reaches the imaginary
    axis in the ball; tau is stable, so every point of the ball is (roots move continuously with
    the delays of a retarded system and s = 0 is not a root everywhere: ``zero_root`` False).
    0 (no bound) for a neutral system (roots can come from infinity), a zero root, or a window
    whose curves are not complete (a non-exact crossing set)."""
    from .._core.system import is_neutral

    try:
        if is_neutral(system) or bool(curves.zero_root) or not bool(curves.crossing_set_exact):
            return 0.0
    except (AttributeError, TypeError, ValueError):  # curves or a system without these: no bound
        return 0.0                                   # (anything else reaches _margin's warning)
    if not (np.isfinite(inside) and d > inside):
        return 0.0
    return max(0.0, float(inside) * (1.0 - 1e-6) - CLEAR_SLACK / float(np.min(sc)))


def _margin(eng: _Engine, system, tau, win, scale=None, curves_cache=None):
    """(margin, nearest point, method). The crossing curves of :mod:`jaxctcr._ctcr.curves` give the
    exact distance when that module is present; otherwise the spectral ray fallback runs."""
    m = tau.size
    sc = np.ones(m) if scale is None else np.asarray(scale, dtype=np.float64)
    cc_fn = _crossing_curves_fn()
    start = 0.0
    reason = ("the CTCR crossing curves (jaxctcr._ctcr.curves) are not available" if cc_fn is None
              else "crossing curves are used for two free delays only")
    if cc_fn is not None and m == 2:
        try:
            if curves_cache is not None and "curves" in curves_cache:
                curves = curves_cache["curves"]
            else:
                ext = 0.25 * float(np.max(win[:, 1] - win[:, 0])) + float(np.max(sc)) * 0.01
                cwin = np.stack([np.maximum(win[:, 0] - ext, 0.0), win[:, 1] + ext], axis=1)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    curves = cc_fn(system, cwin)
                if curves_cache is not None:
                    curves_cache["curves"] = curves
            d, where = _curve_margin(curves, tau, sc)
            cwin = curves.window
            # a nearest curve beyond the searched window could be closer: then the rays decide
            below = np.where(cwin[:, 0] > 0, (tau - cwin[:, 0]) / sc, np.inf)
            inside = float(min(np.min(below), np.min((cwin[:, 1] - tau) / sc)))
            if np.isfinite(d) and d <= inside:
                return d, where, "crossing-curves", ""
            reason = (f"no crossing curve lies within {inside * 1e3:.3g} ms of tau inside the window searched "
                      "for curves, so the rays (not bounded by that window) measure it")
            start = _proven_clear(system, curves, d, inside, sc)
        except Exception as exc:  # the CTCR module is young; say so and fall back
            warnings.warn(f"crossing_curves failed ({exc}); margin from the spectral ray fallback",
                          RuntimeWarning, stacklevel=3)
            reason = f"crossing_curves failed ({exc})"
    reach = float(max(0.05, np.max(win[:, 1] - win[:, 0]))) / float(np.max(sc))
    step = 5e-4 / float(np.max(sc)) if scale is None else 0.125
    d, where = _spectral_margin(eng, tau, scale=sc, step=step, reach=reach,
                                tol=1e-7 / float(np.max(sc)), start=start)
    return d, where, "spectral-rays", reason
