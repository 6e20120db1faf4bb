"""The local stage of :func:`jaxctcr.schedule`: a trust-region LP on the max of linearised root real
parts (a bundle step), and the two objectives ("decay", "robust") as models for it."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import scipy.optimize

from .engine import _Engine


# --------------------------------------------------------------------------------------------
# Local refinement: trust-region LP on the max of linearised root real parts (bundle step)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Model:
    """The objective at one point and the pieces of its max: value_i + grad_i . d."""

    tau: np.ndarray
    value: float
    values: np.ndarray        # (n,)
    grads: np.ndarray         # (n, m)
    roots: np.ndarray         # (n,) the root behind each piece
    offsets: np.ndarray       # (n, m) the box point behind each piece (0 for "decay")
    verified: bool
    worst: np.ndarray         # the point of the box where the max is attained (= tau for "decay")
    sampling: bool = False    # the pieces come from gradient sampling (a multiple root)


def _lp_step(values, grads, tau, lower, upper, radius):
    """min_{d, t} t  s.t.  values_i + grads_i . d <= t,  lower <= tau + d <= upper,  |d|_inf <= radius."""
    n, m = grads.shape
    c = np.zeros(m + 1)
    c[-1] = 1.0
    A = np.hstack([grads, -np.ones((n, 1))])
    bounds = [(max(lower[j] - tau[j], -radius), min(upper[j] - tau[j], radius)) for j in range(m)]
    bounds = [(min(a, 0.0), max(b, 0.0)) for a, b in bounds] + [(None, None)]
    res = scipy.optimize.linprog(c, A_ub=A, b_ub=-values, bounds=bounds, method="highs")
    if res.status != 0:
        return np.zeros(m), float(np.max(values)), np.zeros(n)
    return res.x[:m], float(res.x[m]), -np.asarray(res.ineqlin.marginals)


def _active_set(model: _Model, lower, upper, eps):
    """Pieces within eps of the max, the steepest L-inf descent rate of their max at tau (1/s per s,
    >= 0; 0 at a Clarke-stationary point of the box-constrained problem), and the LP multipliers."""
    near = model.values >= model.value - eps
    g = model.grads[near]
    m = g.shape[1]
    lo = np.where(model.tau <= lower + 1e-12, 0.0, -1.0)
    hi = np.where(model.tau >= upper - 1e-12, 0.0, 1.0)
    c = np.zeros(m + 1)
    c[-1] = 1.0
    A = np.hstack([g, -np.ones((g.shape[0], 1))])
    res = scipy.optimize.linprog(c, A_ub=A, b_ub=np.zeros(g.shape[0]),
                                 bounds=[(lo[j], hi[j]) for j in range(m)] + [(None, None)], method="highs")
    if res.status != 0:
        return near, np.nan, np.zeros(int(near.sum()))
    return near, max(0.0, -float(res.x[m])), -np.asarray(res.ineqlin.marginals)


def _distinct_pieces(model: _Model, near, duals):
    """Active pieces with distinct gradients (one per root the max really switches between)."""
    idx = np.nonzero(near)[0]
    if idx.size == 0:
        return idx
    g = model.grads[idx]
    scale = max(1.0, float(np.max(np.abs(g))))
    order = np.argsort(-duals) if duals.size == idx.size else np.arange(idx.size)
    chosen = []
    for k in order:
        if all(np.max(np.abs(g[k] - g[c])) > 1e-3 * scale for c in chosen):
            chosen.append(k)
    return idx[np.array(chosen, dtype=int)]


def _trust_region(model_at, tau0, lower, upper, radius0, tol_tau, max_iter):
    """Minimise the max-of-smooth objective from tau0 by trust-region LPs (a bundle method).

    Each step solves the LP on the current model's pieces in the box |d|_inf <= radius; the step
    is accepted when the true (certified) objective falls by at least 10% of the LP's prediction.
    Stops when the radius falls below tol_tau (seconds) or the model predicts no decrease.
    """
    tau = np.clip(np.asarray(tau0, dtype=np.float64), lower, upper)
    model = model_at(tau)
    radius = float(radius0)
    history = [(tau.copy(), model.value)]
    evaluations = 1
    for _ in range(max_iter):
        if radius < tol_tau:
            break
        d, t, _ = _lp_step(model.values, model.grads, tau, lower, upper, radius)
        predicted = model.value - t
        if not predicted > 1e-13 * max(1.0, abs(model.value)) or not np.any(d):
            radius *= 0.25
            continue
        trial = model_at(np.clip(tau + d, lower, upper))
        evaluations += 1
        rho = (model.value - trial.value) / predicted
        if rho >= 0.1:
            tau, model = trial.tau, trial
            history.append((tau.copy(), model.value))
            if rho >= 0.75 and np.max(np.abs(d)) >= 0.99 * radius:
                radius *= 2.0
        else:
            radius = 0.25 * min(radius, float(np.max(np.abs(d))))
    return model, radius, history, evaluations


# --------------------------------------------------------------------------------------------
# The two objectives as models
# --------------------------------------------------------------------------------------------

def _sampling_pieces(eng: _Engine, tau, radius, lower, upper, rng):
    """Gradient sampling (Burke, Lewis & Overton) where s_dom is a multiple root: linearisations
    of Re s_dom at random points within radius, moved to tau (cutting planes of the max)."""
    m = tau.size
    pts = np.clip(tau + radius * rng.uniform(-1, 1, size=(2 * m + 2, m)), lower, upper)
    roots, _ = eng.roots(pts)
    S = eng.sensitivities(pts, roots[:, :1])[:, 0].real
    vals = roots[:, 0].real + np.sum(S * (tau - pts), axis=1)
    ok = np.all(np.isfinite(S), axis=1) & np.isfinite(vals)
    return vals[ok], S[ok], roots[ok, 0]


def _decay_model_fn(eng: _Engine, lower, upper, seed=0):
    rng = np.random.default_rng(seed)

    def model_at(tau):
        tau = np.asarray(tau, dtype=np.float64)
        roots, ver = eng.roots(tau[None])
        r = roots[0]
        S = eng.sensitivities(tau[None], roots)[0].real
        ok = np.isfinite(r) & np.all(np.isfinite(S), axis=1)
        vals, grads, rts = r.real[ok], S[ok], r[ok]
        sampling = not ok[0]
        if sampling:
            sv, sg, sr = _sampling_pieces(eng, tau, 1e-6, lower, upper, rng)   # within 1 us
            vals, grads, rts = np.concatenate([vals, sv]), np.concatenate([grads, sg]), np.concatenate([rts, sr])
        return _Model(tau=tau, value=float(r[0].real), values=vals, grads=grads, roots=rts,
                      offsets=np.zeros_like(grads), verified=bool(ver[0]), worst=tau, sampling=sampling)

    return model_at


def _box_grid(delta, n):
    axes = [np.linspace(-d, d, n) if d > 0 else np.zeros(1) for d in delta]
    return np.array(list(itertools.product(*axes)), dtype=np.float64).reshape(-1, len(delta))


def _worst_case(eng: _Engine, tau, delta, n_inner=5, rounds=3):
    """W(tau) = max_{|u| <= delta} Re s_dom(tau + u) (the box clipped at 0 s): an n^m grid over the
    box, then `rounds` of a 3^m stencil of halving spacing around the worst sample.

    Returns (W, worst point, offsets (P, m), points (P, m), roots (P, k), verified (P,))."""
    m = tau.size
    U = _box_grid(delta, n_inner)
    pts = np.maximum(tau + U, 0.0)
    roots, ver = eng.roots(pts)
    Us, Ps, Rs, Vs = [U], [pts], [roots], [ver]
    f = roots[:, 0].real
    best = int(np.nanargmax(f))
    u_best, f_best = U[best], f[best]
    spacing = np.where(delta > 0, 2 * delta / max(n_inner - 1, 1), 0.0)
    stencil = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=m)))
    stencil = stencil[np.any(stencil != 0, axis=1)]
    for _ in range(rounds):
        spacing = spacing / 2
        if not np.any(spacing > 0):
            break
        u = np.clip(u_best + stencil * spacing, -delta, delta)
        p = np.maximum(tau + u, 0.0)
        r, v = eng.roots(p)
        Us.append(u), Ps.append(p), Rs.append(r), Vs.append(v)
        fr = r[:, 0].real
        k = int(np.nanargmax(fr))
        if fr[k] > f_best:
            u_best, f_best = u[k], fr[k]
    U, P, R, V = (np.concatenate(a) for a in (Us, Ps, Rs, Vs))
    return float(f_best), np.maximum(tau + u_best, 0.0), U, P, R, V


def _robust_model_fn(eng: _Engine, delta, n_inner=3, rounds=1, top=16):
    def model_at(tau):
        tau = np.asarray(tau, dtype=np.float64)
        W, worst, U, P, R, V = _worst_case(eng, tau, delta, n_inner, rounds)
        f = R[:, 0].real
        sel = np.argsort(-np.where(np.isfinite(f), f, -np.inf))[:top]
        S = eng.sensitivities(P[sel], R[sel]).real                      # (top, k, m)
        clipped = (tau + U[sel]) < 0                                     # moving tau does not move a clipped delay
        S = np.where(clipped[:, None, :], 0.0, S)
        vals = R[sel].real.reshape(-1)
        grads = S.reshape(-1, tau.size)
        rts = R[sel].reshape(-1)
        offs = np.repeat(U[sel], R.shape[1], axis=0)
        ok = np.isfinite(vals) & np.all(np.isfinite(grads), axis=1)
        return _Model(tau=tau, value=W, values=vals[ok], grads=grads[ok], roots=rts[ok], offsets=offs[ok],
                      verified=bool(V.all()), worst=worst)

    return model_at
