"""The motor, eq. (5): alpha = K_t n / (R r) from the stall experiment (i), and R and K_e from
eq. (10), experiment (ii).

* stall: the cart held against a force transducer (x = x' = 0), so eq. (5) is F = alpha V;
  regression F = alpha V + F_0 (F_0 the transducer's offset).
* emf: eq. (10), I = V / R - x' K_e n / (R r), regressed as I = a_1 V + a_2 x' + I_0, so
  R = 1 / a_1 and K_e = -a_2 r / (n a_1). The velocity is the encoder's, through the filtered
  differentiator of Section IV, omega_c / (s + omega_c) applied to the central difference
  (x[k+1] - x[k-1]) / (2 h); V and I pass through the same low-pass filter, so that eq. (10), being
  linear, holds between the filtered signals without the filter's lag.
"""

from __future__ import annotations

import numpy as np
import scipy.signal

from .errors import IdentificationError
from .estimate import ols, rms

#: Filtered-differentiator bandwidth omega_c, rad/s (Section IV's, as the simulation).
VELOCITY_BANDWIDTH = 200.0


def lowpass(y, h, wc=VELOCITY_BANDWIDTH):
    """Backward-Euler omega_c / (s + omega_c): y_f[k] = (y_f[k-1] + omega_c h y[k]) / (1 + omega_c h),
    started at y[0]."""
    a = 1.0 / (1.0 + wc * h)
    y = np.asarray(y, dtype=np.float64)
    zi = scipy.signal.lfilter_zi([1.0 - a], [1.0, -a]) * y[0]
    return scipy.signal.lfilter([1.0 - a], [1.0, -a], y, zi=zi)[0]


def encoder_velocity(x, h, wc=VELOCITY_BANDWIDTH):
    """The filtered differentiator on the central difference of the encoder positions x."""
    v = np.gradient(np.asarray(x, dtype=np.float64), h)
    return lowpass(v, h, wc)


def fit_stall(rec) -> dict:
    V, F = rec["V"], rec["F"]
    if np.ptp(V) <= 0 or np.unique(np.round(V, 6)).size < 2:
        raise IdentificationError(f"{rec.name}: V never changes; the stall experiment needs a voltage staircase")
    X = np.column_stack([V, np.ones_like(V)])
    beta, cov, e = ols(X, F)
    alpha, sa = float(beta[0]), float(np.sqrt(cov[0, 0]))
    if not alpha > 0:
        raise IdentificationError(f"{rec.name}: the force does not grow with V (slope {alpha:.3g} N/V); check the "
                                  "sign of F and V and that the cart pushes the transducer")
    return {"alpha": alpha, "alpha_se": sa, "offset": float(beta[1]), "rms": rms(e), "n": V.size,
            "fit": {"V": V, "F": F, "F_fit": X @ beta}}


def fit_emf(rec, n, r) -> dict:
    V, I, x, h = rec["V"], rec["I"], rec["x"], rec.h
    if np.ptp(x) < 100 * 23e-6:
        raise IdentificationError(f"{rec.name}: the cart hardly moves (x spans {np.ptp(x) * 1e3:.3g} mm); the emf "
                                  "experiment needs the free cart driven back and forth")
    v = encoder_velocity(x, h)
    Vf, If = lowpass(V, h), lowpass(I, h)
    skip = int(5.0 / (VELOCITY_BANDWIDTH * h)) + 1     # the filters' start
    X = np.column_stack([Vf, v, np.ones_like(v)])[skip:-1]
    y = If[skip:-1]
    lags = int(3.0 / (VELOCITY_BANDWIDTH * h)) + 1
    beta, cov, e = ols(X, y, lags=lags)
    a1, a2 = float(beta[0]), float(beta[1])
    if not a1 > 0:
        raise IdentificationError(f"{rec.name}: the current does not grow with V (1/R = {a1:.3g}); check the signs "
                                  "of I and V")
    R = 1.0 / a1
    Ke = -a2 * r / (n * a1)
    g_R = np.array([-1.0 / a1 ** 2, 0.0, 0.0])
    g_K = np.array([a2 * r / (n * a1 ** 2), -r / (n * a1), 0.0])
    return {"R": R, "R_se": float(np.sqrt(g_R @ cov @ g_R)), "K_e": Ke, "K_e_se": float(np.sqrt(g_K @ cov @ g_K)),
            "offset": float(beta[2]), "rms": rms(e), "n": y.size,
            "fit": {"t": rec["t"][skip:-1], "I": y, "I_fit": X @ beta}}
