"""The hub friction, eqs. (11)-(14): the cart locked, the pendulum released near theta = pi.

With theta~ = theta - pi, eq. (2) with the cart locked is (4/3) m l^2 theta~'' + c theta~' +
c_0 sgn(theta~') + m g l sin(theta~) = 0 (eq. (13) before it is linearised). Two steps:

1. The envelope (an initial estimate, and the paper's eq. (14)): the half-cycle amplitudes A_k of
   a linear oscillator with viscous and Coulomb damping obey A_{k+1} + delta = q (A_k - delta),
   q = exp(-pi zeta / sqrt(1 - zeta^2)), delta = c_0 / (m g l): a regression of A_{k+1} on A_k gives
   q and delta, so zeta, c = 8 omega_n zeta m l^2 / 3 (eq. (14), omega_n = sqrt(3 g / (4 l))) and
   c_0. A plain log decrement would read the Coulomb decay as viscous: both are fitted together.
   The damped frequency omega_d comes from the zero crossings.
2. The fit (the paper's "iterative numerical tool"): the simulated swing (RK4, the nonlinear
   equation above) fitted to the recorded one by least squares in (c, c_0, theta~_0, theta~'_0),
   with the Jacobian by JAX forward differentiation through the simulation (jax.jacfwd of a
   lax.scan), scipy's trust-region least squares, standard errors from the Jacobian.
   The fit stops where the amplitude falls below ``TAIL_COUNTS`` encoder counts (there the
   encoder, not the hub, shapes the recording).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from .._charfun.quasipoly import x64
from .errors import IdentificationError
from .estimate import jacobian_cov, ols, rms

#: The fit ends where the half-cycle amplitude falls below this many encoder counts.
TAIL_COUNTS = 12
#: RK4 steps per sample of the simulated swing.
SUBSTEPS = 2


def _wrap(th):
    return np.mod(th + math.pi, 2 * math.pi) - math.pi


def _half_cycles(th, q):
    """Zero crossings (with a one-count hysteresis) and the half-cycle amplitudes between them."""
    hyst = max(q, 1e-12)
    state = 0
    cross = []
    for i in np.flatnonzero(np.abs(th) > hyst):
        s = 1 if th[i] > 0 else -1
        if state != 0 and s != state:
            j = i - 1
            while j > 0 and abs(th[j]) <= hyst:
                j -= 1
            cross.append(0.5 * (j + i))
        state = s
    cross = np.array(cross)
    amps = []
    for a, b in zip(cross[:-1], cross[1:]):
        seg = th[int(math.ceil(a)):int(b) + 1]
        amps.append(float(np.max(np.abs(seg))) if seg.size else 0.0)
    return cross, np.array(amps)


@functools.lru_cache(maxsize=8)
def _simulator(n: int, substeps: int):
    """jit(jacfwd) of the swing: params (c, c_0, th0, w0), constants (J, mgl, h) -> theta~ (n,)."""

    def swing(p, const):
        c, c0, th0, w0 = p[0], p[1], p[2], p[3]
        J, mgl, h = const[0], const[1], const[2] / substeps

        def f(y):
            return jnp.stack([y[1], (-mgl * jnp.sin(y[0]) - c * y[1] - c0 * jnp.sign(y[1])) / J])

        def rk4(y, _):
            k1 = f(y)
            k2 = f(y + 0.5 * h * k1)
            k3 = f(y + 0.5 * h * k2)
            k4 = f(y + h * k3)
            return y + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), None

        def sample(y, _):
            yn, _ = jax.lax.scan(rk4, y, None, length=substeps)
            return yn, y[0]

        _, th = jax.lax.scan(sample, jnp.stack([th0, w0]), None, length=n)
        return th

    return jax.jit(swing), jax.jit(jax.jacfwd(swing))


def simulate_swing(params, const, n):
    """theta~ at n samples (numpy), for params (c, c_0, theta~_0, theta~'_0) and const (J, m g l, h)."""
    with x64():
        fn, _ = _simulator(int(n), SUBSTEPS)
        return np.asarray(fn(jnp.asarray(params, jnp.float64), jnp.asarray(const, jnp.float64)))


def fit_swing(rec, m, l, g) -> dict:
    t, h = rec["t"], rec.h
    th = _wrap(rec["theta"] - math.pi)
    d = np.abs(np.diff(th))
    d = d[d > 0]
    if d.size == 0:
        raise IdentificationError(f"{rec.name}: theta never changes; release the pendulum and record its swing")
    q = float(d.min())
    moving = np.abs(th - th[0]) > 3 * q
    if not moving.any():
        raise IdentificationError(f"{rec.name}: the pendulum hardly moves (theta within 3 encoder counts); release "
                                  "it further from the downward position")
    i0 = int(np.argmax(moving))
    thr = th[i0:]
    cross, amps = _half_cycles(thr, q)
    if amps.size < 6:
        raise IdentificationError(f"{rec.name}: too short to identify from: {amps.size} half swings (at least 6 are "
                                  "needed); record the swing for longer or release it further")
    # omega_d from the crossing times (half periods), eq. (14)
    kk = np.arange(cross.size)
    cT, cov_T, _ = ols(np.column_stack([kk, np.ones_like(kk)]), cross * h)
    wd = math.pi / cT[0]
    wn = math.sqrt(3 * g / (4 * l))
    J = 4.0 * m * l * l / 3.0
    mgl = m * g * l
    # envelope: A_{k+1} = q A_k - delta (1 + q)
    big = amps > TAIL_COUNTS * q
    n_env = int(np.argmin(big)) if not big.all() else amps.size
    if n_env < 6:
        raise IdentificationError(f"{rec.name}: the swing decays below {TAIL_COUNTS} encoder counts within "
                                  f"{n_env} half swings; release the pendulum further from theta = pi")
    A = amps[:n_env]
    be, cov_e, _ = ols(np.column_stack([A[:-1], np.ones(A.size - 1)]), A[1:])
    qd = float(np.clip(be[0], 1e-6, 1 - 1e-9))
    delta = float(-be[1] / (1 + qd))
    zeta = -math.log(qd) / math.sqrt(math.pi ** 2 + math.log(qd) ** 2)
    c_env = 8.0 * wn * zeta * m * l * l / 3.0
    c0_env = max(delta, 0.0) * mgl
    # the fit, over the half swings above the tail
    end = int(cross[min(n_env, cross.size - 1)]) + 1
    n = min(end, thr.size)
    y = thr[:n]
    w0 = float(np.gradient(thr[:5], h)[0])
    const = np.array([J, mgl, h])
    scale = np.array([max(c_env, 1e-3 * J * wn), max(c0_env, 1e-3 * mgl * q), q, q / h])
    with x64():
        fn, jac = _simulator(int(n), SUBSTEPS)
        cj = jnp.asarray(const)

        def resid(z):
            return np.asarray(fn(jnp.asarray(z * scale), cj)) - y

        def jacobian(z):
            return np.asarray(jac(jnp.asarray(z * scale), cj)) * scale[None, :]

        z0 = np.array([max(c_env, 0.0), max(c0_env, 0.0), thr[0], w0]) / scale
        sol = scipy.optimize.least_squares(resid, z0, jac=jacobian, method="lm", xtol=1e-12, ftol=1e-12,
                                           max_nfev=200)
    p = sol.x * scale
    with x64():
        cov = jacobian_cov(jacobian(sol.x) / scale[None, :], sol.fun)
    fit_rms = rms(sol.fun)
    converged = bool(sol.success) and fit_rms < 3.0 * q
    fit_full = np.full(th.size, np.nan)
    fit_full[i0:i0 + n] = y + sol.fun
    return {"c": float(p[0]), "c_se": float(np.sqrt(cov[0, 0])), "c_0": float(p[1]),
            "c_0_se": float(np.sqrt(cov[1, 1])), "c_envelope": c_env, "c_0_envelope": c0_env,
            "omega_d": wd, "omega_n": wn, "zeta": zeta, "converged": converged, "rms": fit_rms,
            "quantum": q, "n": n, "half_swings": n_env, "nfev": int(sol.nfev),
            "fit": {"t": t, "theta": th, "theta_fit": fit_full}}
