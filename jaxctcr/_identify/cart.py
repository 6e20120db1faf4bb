"""The rack-pinion friction, eqs. (6)-(9), with the pendulum removed: M x'' = alpha V - k x' - F_c,
k = b + beta (eq. (8) with the motor eq. (5)).

* steps, (iii): from rest, V steps to V_s at t_s; with |alpha V_s| > b_0 the cart moves at once and

      x(t) = x_s + v_ss (u - tau (1 - e^{-u / tau})),  u = t - t_s,  tau = M / k,

  fitted (v_ss, tau, x_s) to each recording. Over the steps alpha V_s = k v_ss + b_0 sgn(v_ss):
  k and a second b_0 from a weighted regression of V_s on v_ss (two steps or more); b = k - beta.
* ramp, eq. (9): V = V_0 + rho t ramps until the cart breaks away at t_b, where alpha V(t_b) = b_0;
  after it, F_net = alpha rho (t - t_b) - k x', so

      x(t) = x_0 + (alpha rho / k) (u^2 / 2 - tau u + tau^2 (1 - e^{-u / tau})),  u = t - t_b > 0.

  The encoder sees the motion only at its first count, some way after t_b (the displacement grows
  like u^3 at first); so t_b is not the time of the first count but the fit of this motion to the
  recorded counts (t_b and x_0 free), and b_0 = alpha V(t_b - h / 2) (V is held over each sample,
  which delays the ramp the cart feels by half a sample).
"""

from __future__ import annotations

import numpy as np
import scipy.optimize

from .errors import IdentificationError
from .estimate import jacobian_cov, rms


def _quantum(x):
    d = np.abs(np.diff(x))
    d = d[d > 0]
    return float(d.min()) if d.size else 0.0


def _step_shape(u, tau):
    return np.where(u > 0, u - tau * (1.0 - np.exp(-np.maximum(u, 0.0) / tau)), 0.0)


def fit_step(rec, M) -> dict:
    t, V, x = rec["t"], rec["V"], rec["x"]
    V0 = V[0]
    dv = np.abs(V - V0)
    if dv.max() <= 0:
        raise IdentificationError(f"{rec.name}: V never steps; each steps recording holds one voltage step")
    i_s = int(np.argmax(dv > 0.5 * dv.max()))
    Vs = float(np.median(V[i_s:]))
    if np.max(np.abs(V[i_s:] - Vs)) > 0.02 * abs(Vs - V0) + 1e-9 or abs(V0) > 0.02 * abs(Vs):
        raise IdentificationError(f"{rec.name}: V is not one step from 0 (it varies after t = {t[i_s]:g} s); "
                                  "record one voltage step from rest per file")
    q = _quantum(x)
    moved = np.abs(x[i_s:] - x[i_s]) > 1.5 * max(q, 1e-12)
    if q == 0.0 or not moved.any():
        raise IdentificationError(f"{rec.name}: the cart never moved after the step to {Vs:g} V (below "
                                  "breakaway?); use a larger step")
    ts = t[i_s]                         # V is held from the sample t[i_s] on
    u = t[i_s:] - ts
    xs = x[i_s:]
    tail = u > 0.7 * u[-1]
    v_guess = float(np.polyfit(u[tail], xs[tail], 1)[0]) if tail.sum() > 2 else float((xs[-1] - xs[0]) / u[-1])
    tau0 = 0.1 * u[-1]

    def resid(p):
        return xs - (p[2] + p[0] * _step_shape(u, p[1]))

    sol = scipy.optimize.least_squares(resid, [v_guess, tau0, xs[0]], x_scale=[abs(v_guess) + 1e-9, tau0, q],
                                       bounds=([-np.inf, 1e-5, -np.inf], [np.inf, 10.0 * u[-1], np.inf]))
    v_ss, tau, x_s = (float(z) for z in sol.x)
    cov = jacobian_cov(sol.jac, sol.fun)
    if u[-1] < 4.0 * tau:
        raise IdentificationError(f"{rec.name}: too short to reach the steady velocity ({u[-1]:.3g} s after the "
                                  f"step, the cart's time constant is {tau:.3g} s); record at least {5 * tau:.2g} s")
    return {"V": Vs, "v_ss": v_ss, "v_ss_se": float(np.sqrt(cov[0, 0])), "tau": tau,
            "tau_se": float(np.sqrt(cov[1, 1])), "converged": bool(sol.success), "rms": rms(sol.fun),
            "n": u.size, "fit": {"t": t, "x": x, "x_fit": np.concatenate([np.full(i_s, x_s), xs - sol.fun])},
            "name": rec.name}


def combine_steps(steps, alpha, alpha_se) -> dict:
    """k = b + beta (and a b_0) from the steady velocities of two or more steps: weighted regression
    V_s = (k / alpha) v_ss + (b_0 / alpha) sgn(v_ss)."""
    v = np.array([s["v_ss"] for s in steps])
    Vs = np.array([s["V"] for s in steps])
    if np.unique(np.round(np.abs(Vs), 6)).size < 2:
        raise IdentificationError(f"{steps[0]['name']}: the steps need two or more different voltages to separate "
                                  "b from b_0 (or give the ramp's b_0)")
    slope_guess = np.ptp(Vs) / max(np.ptp(v), 1e-12)
    w = 1.0 / np.maximum(np.array([s["v_ss_se"] for s in steps]) * slope_guess, 1e-9)
    X = np.column_stack([v, np.sign(v)])
    Xw, yw = X * w[:, None], Vs * w
    beta, *_ = np.linalg.lstsq(Xw, yw, rcond=None)
    cov = np.linalg.inv(Xw.T @ Xw)
    e = Vs - X @ beta
    dof = len(Vs) - 2
    if dof > 0:
        chi2 = float(np.sum((e * w) ** 2)) / dof
        cov = cov * max(1.0, chi2)
    s1, s0 = float(beta[0]), float(beta[1])
    k = alpha * s1
    k_se = float(np.hypot(s1 * alpha_se, alpha * np.sqrt(cov[0, 0])))
    b0 = alpha * s0
    b0_se = float(np.hypot(s0 * alpha_se, alpha * np.sqrt(cov[1, 1])))
    return {"k": k, "k_se": k_se, "b_0": b0, "b_0_se": b0_se, "rms_V": rms(e), "V": Vs, "v_ss": v}


def fit_ramp(rec, alpha, k, M) -> dict:
    t, V, x = rec["t"], rec["V"], rec["x"]
    dx = np.abs(x - x[0])
    if not (dx > 0).any():
        raise IdentificationError(f"{rec.name}: the cart never broke away (x never moved by one encoder count); "
                                  "ramp V higher or for longer")
    q = _quantum(x)
    i1 = int(np.argmax(dx > 0))
    reach = dx >= 20 * q
    if not reach.any():
        raise IdentificationError(f"{rec.name}: too short after breakaway (x moved {dx.max() / q:.0f} encoder "
                                  "counts); record until the cart has moved at least 20 counts")
    i2 = max(int(np.argmax(dx >= 200 * q)) if (dx >= 200 * q).any() else x.size - 1, int(np.argmax(reach)))
    tau = M / k
    # the ramp itself, over the second before the first count and the fitted motion
    lo = max(0, i1 - int(round(1.0 / rec.h)))
    cV = np.polyfit(t[lo:i2 + 1], V[lo:i2 + 1], 1)
    rho = float(cV[0])
    if abs(rho) * (t[i2] - t[lo]) <= 0 or np.max(np.abs(V[lo:i2 + 1] - np.polyval(cV, t[lo:i2 + 1]))) > \
            0.05 * abs(rho) * (t[i2] - t[lo]) + 1e-6:
        raise IdentificationError(f"{rec.name}: V does not ramp steadily around the breakaway (t = {t[i1]:g} s); "
                                  "ramp V slowly and linearly until the cart moves")
    sgn = np.sign(x[i2] - x[0])
    gain = alpha * abs(rho) / k
    tt, xx = t[i1:i2 + 1], x[i1:i2 + 1]

    def model(p):
        u = np.maximum(tt - p[0], 0.0)
        return p[1] + sgn * gain * (u * u / 2 - tau * u + tau * tau * (1.0 - np.exp(-u / tau)))

    # start: invert the motion for t_b from the midpoint of the window
    def resid(p):
        return xx - model(p)

    tb0 = t[i1] - 0.3 * (t[i2] - t[i1])
    sol = scipy.optimize.least_squares(resid, [tb0, x[0]], x_scale=[0.05, q],
                                       bounds=([t[0] - 10.0, -np.inf], [t[i1], np.inf]))
    tb = float(sol.x[0])
    cov = jacobian_cov(sol.jac, sol.fun)
    # the held samples lag the line through them by half a sample: the force alpha V_k - b_0 that
    # moves the cart after breakaway is alpha rho (t - h / 2 - t_c), t_c where that line crosses b_0 / alpha
    Vb = float(np.polyval(cV, tb - 0.5 * rec.h))
    # the cart breaks away at a sample boundary, anywhere within the sample after t_c
    Vb_se = abs(rho) * float(np.sqrt(cov[0, 0] + rec.h ** 2 / 12.0))
    b0 = alpha * abs(Vb)
    return {"t_b": tb, "V_b": Vb, "V_b_se": Vb_se, "b_0": b0,
            "b_0_first_count": alpha * abs(float(V[i1])), "converged": bool(sol.success), "rms": rms(sol.fun),
            "n": tt.size, "fit": {"t": t[:i2 + 1], "x": x[:i2 + 1], "V": V[:i2 + 1],
                                  "x_fit": np.concatenate([np.full(i1, np.nan), model(sol.x)]), "t_b": tb}}
