"""CTCR along one delay: stability intervals, every switch, and the delay margin.

For a system with one free delay tau_j (the others fixed, or m = 1) the crossings are isolated
points tau_c = (theta + 2 pi k) / omega_c (Proposition 1 and eq. (21) with one free delay), each
with a root tendency RT = sgn Re(ds/dtau_j) (eqs. (22)-(23)): a pair +-i omega_c moves right
(RT = +1, NU += 2) or left (RT = -1, NU -= 2) as tau_j grows past tau_c. NU on [0, hi] is then

    NU(tau_j) = NU(tau_j = 0) + sum_{tau_c <= tau_j} 2 RT(tau_c),

with NU(tau_j = 0) from the zero-delay eigenvalues and the one-delay paths of the fixed delays
(as in :func:`jaxctcr.stability_map`). Every interval's NU is cross-checked at its midpoint
against the certified spectral count (:func:`jaxctcr.rightmost_roots`) and, on disagreement, the
argument-principle count on Re s = 0 as a third method; a disagreement that survives raises.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import TYPE_CHECKING, Mapping

import numpy as np

from .._charfun.quasipoly import with_x64
from .curves import N_OMEGA, WindowError, check_fix, crossing_curves
from .._core.errors import JaxctcrError
from .._core.results import renamed
from .._core.system import NeutralSystemError, is_neutral, to_quasi_polynomial

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial


class IntervalError(JaxctcrError, RuntimeError):
    """The NU of an interval could not be confirmed by a second method."""


@dataclasses.dataclass(frozen=True, eq=False)
class StabilityIntervals:
    """NU along one delay tau_j on [0, hi] (seconds), split at every crossing (stability switch).

    Attributes:
        system: the system; ``delay``: the free delay's 1-based index; ``fixed``: the others
            ({J: seconds}; ``fix`` is a deprecated alias).
        window: (lo, hi) seconds asked for (the analysis always starts at tau_j = 0).
        edges: (I + 1,) seconds, interval boundaries 0 = e_0 < e_1 < ... < e_I = hi (the crossings).
        nu: (I,) int, roots with Re s > 0 on each open interval (with multiplicity).
        switches: list of dicts {tau, omega, rt, nu_before, nu_after, degenerate} in tau order.
        delay_margin: the smallest tau_j at which a system stable at tau_j = 0 becomes unstable
            (seconds), None if it is unstable at 0 or stays stable on the whole [0, hi].
        stable_at_zero: NU = 0 at tau_j = 0 (and no root at s = 0).
        zero_root: s = 0 is a root for every delay (then nothing is asymptotically stable).
        checks: the midpoint cross-checks {tau, nu_ctcr, nu_spectral, nu_argument_principle}.
        strong_stability: a neutral system: why the count holds (its difference operator is strongly
            stable: for one delay and state space rho(E) < 1, i.e. C_D(tau) = ln(rho(E)) / tau < 0 and
            the chains go to Re s -> -inf as tau -> 0+); "" for a retarded system.
    """

    system: object
    delay: int
    fixed: dict
    window: tuple
    edges: np.ndarray
    nu: np.ndarray
    switches: list
    delay_margin: float | None
    stable_at_zero: bool
    zero_root: bool
    checks: list
    strong_stability: str = ""

    fix = renamed("fixed", "fix")

    @property
    def stable_intervals(self) -> list:
        """[(a, b), ...] seconds, the open intervals with NU = 0, clipped to the window."""
        if self.zero_root:
            return []
        lo, hi = self.window
        out = []
        for a, b, n in zip(self.edges[:-1], self.edges[1:], self.nu):
            a, b = max(a, lo), min(b, hi)
            if n == 0 and b > a:
                if out and math.isclose(out[-1][1], a):
                    out[-1] = (out[-1][0], b)
                else:
                    out.append((float(a), float(b)))
        return out

    def nu_at(self, tau) -> np.ndarray:
        """NU at delays tau (seconds; a value on a switch is ambiguous and reported as NaN)."""
        t = np.asarray(tau, dtype=np.float64)
        idx = np.searchsorted(self.edges, t, side="right") - 1
        inside = (t >= 0) & (t <= self.edges[-1])
        on = np.isclose(t[..., None], self.edges[1:-1]).any(-1) if self.edges.size > 2 else np.zeros(t.shape, bool)
        val = self.nu[np.clip(idx, 0, self.nu.size - 1)].astype(np.float64)
        return np.where(inside & ~on, val, np.nan)

    def to_json(self) -> dict:
        return {"delay": self.delay, "fixed": {str(k): v for k, v in self.fixed.items()},
                "window": list(self.window), "edges": [float(v) for v in self.edges],
                "nu": [int(v) for v in self.nu], "stable_intervals": [list(p) for p in self.stable_intervals],
                "delay_margin": self.delay_margin, "stable_at_zero": self.stable_at_zero,
                "zero_root": self.zero_root, "switches": self.switches,
                **({"strong_stability": self.strong_stability} if self.strong_stability else {})}

    def plot(self, ax=None):
        """NU against tau_j (a step plot, ms), stable intervals shaded. Returns the handles."""
        if ax is None:
            import matplotlib.pyplot as plt
            _, ax = plt.subplots(figsize=(6.4, 3.2), constrained_layout=True)
        ms = 1e3
        x = np.repeat(self.edges * ms, 2)[1:-1]
        y = np.repeat(self.nu, 2)
        (line,) = ax.plot(x, y, color="k", lw=1.5)
        spans = [ax.axvspan(a * ms, b * ms, color="tab:green", alpha=0.2, lw=0) for a, b in self.stable_intervals]
        if self.delay_margin is not None:
            ax.axvline(self.delay_margin * ms, color="tab:red", ls="--", lw=1)
        ax.set_xlabel(rf"$\tau_{self.delay}$ (ms)")
        ax.set_ylabel("NU (roots with Re s > 0)")
        ax.set_xlim(self.window[0] * ms, self.window[1] * ms)
        return {"ax": ax, "line": line, "stable": spans}


def _nu_origin(system, qp, fix, m):
    """NU at tau_j = 0 with the fixed delays at their values (zero delay, then one-delay paths)."""
    from .regions import _nu_zero_delay, _one_delay_crossings

    zero_root = bool(abs(qp.coeffs[:, -1].sum()) <= 1e-12 * max(np.abs(qp.coeffs[:, -1]).sum(), 1e-300))
    nu = _nu_zero_delay(system, zero_root)
    at = np.zeros(m)
    for J, v in sorted(fix.items()):
        if v > 0:
            nu += _one_delay_crossings(system, J - 1, at, v, N_OMEGA)
        at[J - 1] = v
    return nu, zero_root


@with_x64
def stability_intervals(system: DelaySystem | QuasiPolynomial, window: ArrayLike, *, fix: Mapping[int, float] | None = None,
                        check: bool = True) -> StabilityIntervals:
    """Stability intervals along the one free delay of ``system`` (CTCR in one delay).

    Arguments:
        system: DelaySystem or QuasiPolynomial with m delays; all but one fixed by ``fix``
            ({J: seconds}, 1-based) unless m = 1.
        window: (lo, hi) seconds, 0 <= lo < hi: the delays to report (the analysis runs from 0).
        check: cross-check every interval's NU at its midpoint against the certified spectral
            count (and the argument principle where they differ); a confirmed disagreement raises
            :class:`IntervalError`.

    Returns a :class:`StabilityIntervals` (edges, NU per interval, switches with omega and RT,
    the delay margin, stable intervals, ``plot()``).

    A neutral system x' - E x'(t - tau) = ...: valid where its difference operator is strongly stable
    (one delay: rho(E) < 1, or the roots of D outside the unit disc); NU(0) is that of the delay-free
    limit (I - E)^{-1} (A0 + A1). Refused (:class:`jaxctcr.NeutralSystemError`) otherwise.
    """
    qp = to_quasi_polynomial(system)
    m = qp.n_delays
    fix = check_fix(fix, m)
    free = [j for j in range(m) if (j + 1) not in fix]
    if len(free) != 1:
        raise WindowError(f"stability_intervals needs exactly one free delay; the system has {m} and "
                          f"{len(fix)} are fixed: fix {m - 1} of them with fix={{J: seconds}} (--fix J=VALUE)"
                          + ("; for two free delays use stability_map" if len(free) == 2 else ""))
    j = free[0]
    try:
        lo, hi = (float(v) for v in np.asarray(window, dtype=np.float64).reshape(-1))
    except (TypeError, ValueError):
        raise WindowError(f"window must be one (lo, hi) pair in seconds; got {window!r:.80}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo < 0 or not hi > lo:
        raise WindowError(f"window ({lo:g}, {hi:g}) s must be finite with 0 <= lo < hi (seconds)")
    strong = ""
    if is_neutral(system):
        strong = _strongly_stable_or_refuse(system, m, j, fix, hi)
    curves = crossing_curves(system, [(0.0, hi)], fix=fix)
    omega, tau, rt, _, degen = curves.points()
    tc = tau[:, j] if tau.size else np.zeros(0)
    keep = (tc > 0) & (tc <= hi)
    order = np.argsort(tc[keep], kind="stable")
    tc, om, r, dg = tc[keep][order], omega[keep][order], rt[keep][order, j].astype(int), degen[keep][order]
    nu_start, zero_root = _nu_origin(system, qp, fix, m)

    # group crossings at the same delay (two frequencies crossing at one tau)
    edges = [0.0]
    nus = [nu_start]
    switches = []
    nu = nu_start
    i = 0
    while i < tc.size:
        k = i
        while k + 1 < tc.size and math.isclose(tc[k + 1], tc[i], rel_tol=1e-9, abs_tol=1e-12):
            k += 1
        step = int(2 * r[i:k + 1].sum())
        before = nu
        nu = nu + step
        for q in range(i, k + 1):
            switches.append({"tau": float(tc[q]), "omega": float(om[q]), "rt": int(r[q]),
                             "nu_before": int(before), "nu_after": int(nu), "degenerate": bool(dg[q])})
        if step != 0 or any(dg[i:k + 1]):
            edges.append(float(tc[i]))
            nus.append(nu)
        i = k + 1
    edges.append(hi)
    edges = np.asarray(edges)
    nus = np.asarray(nus, dtype=np.int64)
    if np.any(nus < 0):
        raise IntervalError(f"NU would be negative after a crossing ({nus.tolist()}): a root tendency is "
                            "wrong or a crossing was missed; rerun crossing_curves with a larger n_omega")

    checks = []
    if check:
        checks = _cross_check(system, j, fix, m, edges, nus)
    stable0 = bool(nus[0] == 0 and not zero_root)
    margin = None
    if stable0:
        bad = np.nonzero(nus > 0)[0]
        margin = float(edges[bad[0]]) if bad.size else None
    return StabilityIntervals(system=system, delay=j + 1, fixed=dict(fix), window=(lo, hi), edges=edges,
                              nu=nus, switches=switches, delay_margin=margin, stable_at_zero=stable0,
                              zero_root=zero_root, checks=checks, strong_stability=strong)


def _strongly_stable_or_refuse(system, m, j, fix, hi):
    """The reason the CTCR count of a neutral system holds on [0, hi], or NeutralSystemError naming why
    it does not (robust C_D >= 0: infinitely many roots in Re s >= 0 for delays near these; with one
    delay and rho(E) >= 1, for every tau > 0, so there is no stability interval at all)."""
    from .neutral import fan, strong_stability

    ss = strong_stability(system, fan(m, [j], fix, np.array([hi])))
    if not ss.strongly_stable:
        raise NeutralSystemError(
            f"stability_intervals: the difference operator is not strongly stable ({ss.reason}): infinitely many "
            "roots have Re s >= 0 under arbitrarily small delay changes (for one delay, at every tau > 0), so no "
            "stability interval exists and a count from tau = 0 is meaningless; see essential_spectrum_bound")
    return ss.reason


def _cross_check(system, j, fix, m, edges, nus):
    """The certified spectral NU (and the argument principle where they differ) at midpoints."""
    from .._certify.certificate import count_right_roots
    from .._roots.rightmost import rightmost_roots

    mids = 0.5 * (edges[:-1] + edges[1:])
    pts = np.zeros((mids.size, m))
    for J, v in fix.items():
        pts[:, J - 1] = v
    pts[:, j] = mids
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rr = rightmost_roots(system, pts, count=1, progress=False)
    out = []
    for i, t in enumerate(mids):
        rec = {"tau": float(t), "nu_ctcr": int(nus[i]),
               "nu_spectral": None if not rr.verified[i] else int(rr.nu[i])}
        if rec["nu_spectral"] != rec["nu_ctcr"]:
            ap = count_right_roots(system, pts[i:i + 1], 0.0)[0]
            rec["nu_argument_principle"] = None if not np.isfinite(ap) else int(ap)
            if rec["nu_argument_principle"] != rec["nu_ctcr"]:
                raise IntervalError(
                    f"NU on the interval around tau{j + 1} = {t:.6g} s: CTCR {int(nus[i])}, spectral "
                    f"{rec['nu_spectral']}, argument principle {rec['nu_argument_principle']}; a crossing was "
                    "missed or a tendency is wrong (rerun with check=True after raising n_omega)")
        out.append(rec)
    return out
