"""An identified number with its standard error, and the regressions that make them.

Standard errors of a regression are heteroskedasticity- and autocorrelation-consistent
(Newey-West, Bartlett weights) when the residuals are filtered (``lags`` > 0), plain OLS otherwise;
standard errors of a nonlinear fit come from its Jacobian at the optimum (s^2 (J^T J)^-1).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

#: Status of an estimate: "ok", "measured" (geometry, given), "uncertain" (standard error at least
#: its size), "not-converged" (its fit did not converge).
STATUSES = ("ok", "measured", "uncertain", "not-converged")


@dataclasses.dataclass(frozen=True)
class Estimate:
    """value +/- stderr (one standard error, SI units), how it was obtained, and its status."""

    value: float
    stderr: float
    unit: str
    method: str
    status: str = "ok"

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"Estimate.status must be one of {STATUSES}; got {self.status!r}")
        if self.status == "ok" and not (math.isfinite(self.stderr) and self.stderr < abs(self.value)):
            object.__setattr__(self, "status", "uncertain")

    @property
    def confident(self) -> bool:
        return self.status in ("ok", "measured")

    def to_json(self) -> dict:
        return {"value": self.value, "stderr": self.stderr if math.isfinite(self.stderr) else None,
                "unit": self.unit, "status": self.status, "method": self.method}

    def __str__(self):
        flag = "" if self.confident else f"  [{self.status.upper()}]"
        return f"{self.value:.6g} +/- {self.stderr:.2g} {self.unit}{flag}"


def measured(value: float, unit: str) -> Estimate:
    return Estimate(float(value), 0.0, unit, "measured (geometry)", "measured")


def ols(X, y, lags: int = 0):
    """Least squares y = X beta: (beta, cov, residuals). ``lags`` > 0: Newey-West covariance."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    e = y - X @ beta
    n, p = X.shape
    XtX_inv = np.linalg.inv(X.T @ X)
    if lags <= 0:
        s2 = float(e @ e) / max(n - p, 1)
        cov = s2 * XtX_inv
    else:
        Xe = X * e[:, None]
        S = Xe.T @ Xe
        for L in range(1, lags + 1):
            w = 1.0 - L / (lags + 1.0)
            G = Xe[L:].T @ Xe[:-L]
            S += w * (G + G.T)
        cov = XtX_inv @ S @ XtX_inv * n / max(n - p, 1)
    return beta, cov, e


def jacobian_cov(jac, residuals):
    """s^2 (J^T J)^-1 of a least-squares fit at its optimum."""
    J = np.asarray(jac, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64)
    n, p = J.shape
    s2 = float(r @ r) / max(n - p, 1)
    try:
        return s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((p, p), np.inf)


def rms(r) -> float:
    r = np.asarray(r, dtype=np.float64)
    return float(np.sqrt(np.mean(r * r))) if r.size else float("nan")
