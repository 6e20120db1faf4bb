"""Emulated plants for the rig loop, in plain Python floats (one sample costs a few microseconds).

* :class:`NonlinearPlant`: the same equations as the simulation (:mod:`jaxctcr._sim.simulate`): eqs.
  (1)-(2) with the motor eq. (5), F = alpha V - beta x', cart friction b x' + Coulomb b_0 with a
  Karnopp stiction band, hub friction c theta' + c_0 sgn(theta'); RK4, one step per
  sample. (The simulation itself is JAX, built for whole runs, too slow to dispatch once per sample.)
* :class:`LinearPlant`: eq. (15), exact zero-order-hold discretisation.

Both hold the voltage constant over the sample and clip the state at the physical stops: the cart at
the ends of its track (+/- 0.5 m), the pendulum lying at +/- 90 degrees, with the velocity zeroed.
"""

from __future__ import annotations

import math

import numpy as np

TRACK = 0.5  # m
ANGLE = math.pi / 2  # rad
#: The +/- 10 V analogue output (the simulation's default voltage_limit).
V_MAX = 10.0
STICK_VELOCITY = 1e-4  # m/s, as the simulation


def _sign(v: float) -> float:
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


def _clip(y):
    if y[0] > TRACK or y[0] < -TRACK:
        y[0] = math.copysign(TRACK, y[0])
        y[2] = 0.0
    if y[1] > ANGLE or y[1] < -ANGLE:
        y[1] = math.copysign(ANGLE, y[1])
        y[3] = 0.0
    return y


class LinearPlant:
    name = "linear"

    def __init__(self, A, B, dt: float):
        from jaxctcr._schedule.sampled import zoh_discretise

        Ad, Bd = zoh_discretise(A, B, dt)
        self._A = [[float(v) for v in row] for row in Ad]
        self._B = [float(v) for v in Bd]

    def step(self, x, V: float):
        A, B = self._A, self._B
        return _clip([A[r][0] * x[0] + A[r][1] * x[1] + A[r][2] * x[2] + A[r][3] * x[3] + B[r] * V
                      for r in range(4)])


class NonlinearPlant:
    name = "nonlinear"

    def __init__(self, params, dt: float, substeps: int = 1):
        p = params
        self.M, self.m, self.l, self.g = p.M, p.m, p.l, p.g
        self.J = p.I + p.m * p.l ** 2
        self.alpha, self.beta = p.alpha, p.beta
        self.b, self.b0, self.c, self.c0 = p.b, p.b_0, p.c, p.c_0
        self.h = dt / substeps
        self.substeps = substeps
        self.tau_stick = 5 * self.h

    def rhs(self, q, V: float):
        x, th, v, w = q
        m, l = self.m, self.l
        s, co = math.sin(th), math.cos(th)
        mlc = m * l * co
        a11 = self.M + m
        Q1 = self.alpha * V - self.beta * v + m * l * w * w * s - self.b * v
        Q2 = m * self.g * l * s - self.c * w - self.c0 * _sign(w)
        # Karnopp stiction: inside the band the cart sticks if the holding force is below b_0
        xdd_s = -v / self.tau_stick
        thdd_s = (Q2 - mlc * xdd_s) / self.J
        F_hold = Q1 - a11 * xdd_s - mlc * thdd_s
        if abs(v) <= STICK_VELOCITY:
            Fc = F_hold if abs(F_hold) <= self.b0 else self.b0 * _sign(F_hold)
        else:
            Fc = self.b0 * _sign(v)
        Q1 -= Fc
        det = a11 * self.J - mlc * mlc
        return (v, w, (self.J * Q1 - mlc * Q2) / det, (a11 * Q2 - mlc * Q1) / det)

    def step(self, x, V: float):
        h = self.h
        q = list(x)
        for _ in range(self.substeps):
            k1 = self.rhs(q, V)
            q2 = [q[i] + 0.5 * h * k1[i] for i in range(4)]
            k2 = self.rhs(q2, V)
            q3 = [q[i] + 0.5 * h * k2[i] for i in range(4)]
            k3 = self.rhs(q3, V)
            q4 = [q[i] + h * k3[i] for i in range(4)]
            k4 = self.rhs(q4, V)
            q = [q[i] + (h / 6.0) * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(4)]
        return _clip(q)


def make_plant(kind: str, system, dt: float):
    if kind == "nonlinear":
        return NonlinearPlant(system.params, dt)
    if kind == "linear":
        return LinearPlant(system.A, system.B, dt)
    raise ValueError(f"plant must be 'nonlinear' or 'linear'; got {kind!r}")
