"""The result of :func:`jaxctcr.schedule`: the chosen delays, their decay and robustness, and how
the search found them."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from .._core.results import json_number, jsonable



@dataclasses.dataclass(frozen=True, eq=False)
class ScheduleResult:
    """The scheduled delays and the evidence for them.

    Attributes:
        tau: (m,) the chosen delays, seconds (each >= its inherent value, inside the window).
        rightmost: s_dom at tau, 1/s (Im >= 0), certified by the argument principle.
        objective, model: as requested. inherent (m,), window (m, 2): seconds.
        uncertainty: (m,) the +/- half-widths (seconds) of the robust box, or None.
        worst_case_re: max of Re s_dom over the box (1/s; None without a box); worst_case_tau where.
        margin: L-inf distance (seconds) from tau to the nearest crossing curve (a root on the
            imaginary axis); margin_method: "crossing-curves" (CTCR curves) or "spectral-rays".
        box_margin: the same distance measured in units of the box half-widths (> 1: the box
            touches no crossing curve), None without a box.
        box_check: the dense check of the box (grid, max NU by the argument principle, max Re s_dom).
        nonsmooth: at tau the objective is a max of several pieces that tie (two roots, or two
            points of the box, share the worst real part): no gradient exists there.
        active_roots: the roots of the tied pieces (complex, 1/s); active_offsets their box points.
        stationarity: steepest L-inf descent rate of the active pieces' max at the continuous
            optimum, (1/s)/s; 0 at a Clarke-stationary point.
        active_bounds: per delay -1 (at its inherent value), +1 (at the window's upper end), 0.
        continuous_tau, continuous_value: the optimum before snapping (value: Re s_dom or W).
        step: the snapping grid (seconds) or None; sampled_rate: ln(rho)/h of the digital loop at
            tau (1/s; model="sampled"), sampled_worst_rate: its max over the box's grid points.
        pockets: stable pockets found in the admissible set by the global grid; candidates: one
            dict per refined start (pocket, start, tau, value).
        global_map: the global stage's DominantMap (two delays) for :meth:`plot`.
        notes: what ran and what to know about the answer.
    """

    system: Any
    tau: np.ndarray
    rightmost: complex
    objective: str
    model: str
    inherent: np.ndarray
    window: np.ndarray
    uncertainty: np.ndarray | None
    worst_case_re: float | None
    worst_case_tau: np.ndarray | None
    margin: float
    margin_method: str
    margin_point: np.ndarray | None
    box_margin: float | None
    box_check: dict | None
    nonsmooth: bool
    active_roots: np.ndarray
    active_offsets: np.ndarray
    stationarity: float
    active_bounds: np.ndarray
    continuous_tau: np.ndarray
    continuous_value: float
    step: float | None
    sampled_rate: float | None
    sampled_worst_rate: float | None
    pockets: int
    candidates: tuple
    global_map: Any
    evaluations: int
    notes: tuple

    @property
    def gamma(self) -> float:
        """Dominant time constant gamma = -1/Re(s_dom), seconds (eq. (25))."""
        re = float(np.real(self.rightmost))
        return -1.0 / re if re < 0 else math.inf

    @property
    def stable(self) -> bool:
        return float(np.real(self.rightmost)) < 0

    # The flat fields grouped by what they answer (views; the fields stay the contract).
    @property
    def settings(self) -> dict:
        """What was asked: objective, model, inherent delays and window (s), the uncertainty box's
        half-widths (s) and the snapping step (s)."""
        return {"objective": self.objective, "model": self.model, "inherent": self.inherent,
                "window": self.window, "uncertainty": self.uncertainty, "step": self.step}

    @property
    def robustness(self) -> dict:
        """How far the answer is from instability: margin (+ method and nearest point), the box's
        worst case, box margin and dense box check, the sampled-data rates."""
        return {"margin": self.margin, "margin_method": self.margin_method, "margin_point": self.margin_point,
                "worst_case_re": self.worst_case_re, "worst_case_tau": self.worst_case_tau,
                "box_margin": self.box_margin, "box_check": self.box_check,
                "sampled_rate": self.sampled_rate, "sampled_worst_rate": self.sampled_worst_rate}

    @property
    def optimality(self) -> dict:
        """Why the point is a local optimum: the continuous optimum before snapping, nonsmoothness,
        active roots/offsets/bounds, stationarity."""
        return {"continuous_tau": self.continuous_tau, "continuous_value": self.continuous_value,
                "nonsmooth": self.nonsmooth, "active_roots": self.active_roots,
                "active_offsets": self.active_offsets, "active_bounds": self.active_bounds,
                "stationarity": self.stationarity}

    @property
    def search(self) -> dict:
        """What the global stage saw: stable pockets, refined candidates, evaluations."""
        return {"pockets": self.pockets, "candidates": self.candidates, "evaluations": self.evaluations}

    def to_json(self) -> dict:
        """The JSON of ``jaxctcr schedule --json`` (seconds, 1/s): tau, rightmost, gamma, margin
        (and worst_case_re with a box), then the groups settings, robustness, optimality, search
        and the notes."""
        out = {"tau": [float(v) for v in self.tau],
               "rightmost": {"re": float(np.real(self.rightmost)), "im": float(abs(np.imag(self.rightmost)))},
               "gamma": json_number(self.gamma), "margin": float(self.margin)}
        if self.uncertainty is not None:
            out["worst_case_re"] = float(self.worst_case_re)
        for group in ("settings", "robustness", "optimality", "search"):
            out[group] = jsonable(getattr(self, group))
        out["notes"] = list(self.notes)
        return out

    def describe(self) -> str:
        ms = lambda v: "(" + ", ".join(f"{x * 1e3:.4g}" for x in v) + ") ms"
        lines = [f"tau = {ms(self.tau)}   Re(s_dom) = {np.real(self.rightmost):.6f} 1/s   "
                 f"(Im {abs(np.imag(self.rightmost)):.4f} rad/s)   gamma = {self.gamma:.6f} s",
                 f"margin = {self.margin * 1e3:.4g} ms to the nearest crossing curve ({self.margin_method})"]
        if self.uncertainty is not None:
            lines.append(f"worst case over the +/- {ms(self.uncertainty)} box: Re(s_dom) = {self.worst_case_re:.6f} 1/s"
                         f" at {ms(self.worst_case_tau)}")
        if self.sampled_rate is not None:
            lines.append(f"sampled-data loop: rate ln(rho)/h = {self.sampled_rate:.6f} 1/s")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)

    def plot(self, ax=None, quantity: str = "gamma", **kwargs):
        """The global map with the admissible quadrant, the chosen point and its box (two delays)."""
        from .._plot.schedule import plot_schedule
        return plot_schedule(self, ax=ax, quantity=quantity, **kwargs)
