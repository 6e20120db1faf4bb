"""The CTCR result objects: :class:`Curve` (one crossing curve in the window), :class:`CrossingCurves`
(every curve of a window with the crossing set) and :class:`CrossingSet`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .._core.results import renamed


@dataclasses.dataclass(frozen=True, eq=False)
class Curve:
    """One crossing curve inside the window: an ordered polyline (P points).

    omega (P,) rad/s, tau (P, m) seconds (fixed delays constant), rt (P, m) int8 root tendencies
    RT_j = sgn Re(ds/dtau_j) (eq. (23), with the sign of eq. (22) restored), kernel (P,) bool (every
    free tau_j < 2 pi / omega: Proposition 1's kernel), degenerate (P,) bool (tangency, multiple root,
    Proposition 2 violated, or a point that did not converge), residual (P,) relative |CE|.
    """

    omega: np.ndarray
    tau: np.ndarray
    rt: np.ndarray
    kernel: np.ndarray
    degenerate: np.ndarray
    residual: np.ndarray
    sensitivity: np.ndarray          # (P, m) complex ds/dtau_j at s = i omega
    loop: int = 0                    # index of the kernel curve it descends from
    phi: np.ndarray | None = None    # (P, mf) kernel coordinates omega*tau_free (lifted)

    def __len__(self):
        return int(self.omega.size)

    def to_json(self) -> dict:
        m = self.tau.shape[1]
        out = {"omega": [float(v) for v in self.omega]}
        for j in range(m):
            out[f"tau{j + 1}"] = [float(v) for v in self.tau[:, j]]
        for j in range(m):
            out[f"rt{j + 1}"] = [int(v) for v in self.rt[:, j]]
        out["kernel"] = [bool(v) for v in self.kernel]
        out["degenerate"] = [bool(v) for v in self.degenerate]
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class CrossingCurves:
    """Every crossing curve of a system inside a delay window (CTCR, Proposition 1 and eq. (21)).

    Attributes:
        system: the system.
        window: (m, 2) seconds; a fixed delay J has (v, v).
        fixed: {J: seconds} (1-based) for the delays held fixed (2-D slices of m >= 3 systems);
            ``fix`` is a deprecated alias.
        free: 0-based indices of the free delays.
        omega_max: the proven bound on every crossing frequency (rad/s), :func:`omega_bound`.
        crossing_frequencies: (I, 2) rad/s, the whole crossing set of the system (independent of the
            window); one delay: degenerate intervals [omega_c, omega_c].
        slice_frequencies: (I', 2) the crossing set with the fixed delays held (= the above if none).
        crossing_set_exact: False where the full set of an m >= 3 non-affine system was sampled.
        curves: list of :class:`Curve` (the pieces inside the window).
        kernel_loops: the kernel curves in (omega, phi_free) lifted coordinates, each (L, 1+mf).
        method: "closed-form" (law of cosines / polygon) or "general" (z-polynomial + continuation).
        zero_root: True if s = 0 is a root for every delay (CE(0) = sum_k p_k(0) = 0).
    """

    system: object
    window: np.ndarray
    fixed: dict
    free: tuple
    omega_max: float
    crossing_frequencies: np.ndarray
    slice_frequencies: np.ndarray
    crossing_set_exact: bool
    curves: list
    kernel_loops: list
    method: str
    zero_root: bool
    settings: dict = dataclasses.field(default_factory=dict)

    fix = renamed("fixed", "fix")

    @property
    def n_delays(self) -> int:
        return int(self.window.shape[0])

    def points(self):
        """All curve points concatenated: (omega (P,), tau (P, m), rt (P, m), kernel, degenerate)."""
        if not self.curves:
            m = self.n_delays
            return (np.zeros(0), np.zeros((0, m)), np.zeros((0, m), np.int8), np.zeros(0, bool), np.zeros(0, bool))
        cat = lambda name: np.concatenate([getattr(c, name) for c in self.curves])
        return cat("omega"), cat("tau"), cat("rt"), cat("kernel"), cat("degenerate")

    def to_json(self) -> dict:
        """The JSON of ``jaxctcr curves --json``."""
        return {"crossing_frequencies": [[float(a), float(b)] for a, b in self.crossing_frequencies],
                "curves": [c.to_json() for c in self.curves]}

    def plot(self, ax=None, **kwargs):
        """Kernel and offspring curves with root-tendency arrows; axes in ms. Returns the handles."""
        from .._plot.ctcr import plot_crossing_curves
        return plot_crossing_curves(self, ax=ax, **kwargs)


class CrossingSet(NamedTuple):
    """The crossing set: ``intervals`` (I, 2) rad/s, the proven bound ``omega_max`` (rad/s) on every
    crossing frequency, and ``exact`` (False where an m >= 3 non-affine set was sampled). A
    NamedTuple: ``intervals, omega_max, exact = crossing_set(...)`` keeps working."""

    intervals: np.ndarray
    omega_max: float
    exact: bool

    def to_json(self) -> dict:
        return {"crossing_frequencies": [[float(a), float(b)] for a, b in self.intervals],
                "omega_max": float(self.omega_max), "exact": bool(self.exact)}
