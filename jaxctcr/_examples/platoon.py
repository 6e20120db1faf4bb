"""A built-in larger example: a platoon of N connected vehicles with two delays (n = 2N states).

Each follower i = 1..N has the headway h_i (distance to the vehicle ahead) and the velocity v_i;
the leader (i = 0) drives at a constant speed. Linearised about the uniform flow (headway h*,
speed V(h*)), with perturbations h_i, v_i,

    h_i'(t) = v_{i-1}(t) - v_i(t)                                              (v_0 = 0)
    v_i'(t) = alpha (kappa h_i(t - tau1) - v_i(t - tau1))                          own states, delay tau1
              + beta (v_{i-1}(t - tau2) - v_i(t - tau1))                          predecessor, delay tau2
              + gamma (v_{i+1}(t - tau2) - v_i(t - tau1))                         follower (i < N), delay tau2

The first two lines are the optimal-velocity car-following model with the driver's (or sensor's)
reaction delay tau1 on the vehicle's own states (Orosz, Wilson & Stepan 2010, "Traffic jams:
dynamics and control", Phil. Trans. R. Soc. A 368, 4455-4479, eq. (2.1) linearised; kappa = V'(h*)
of their range policy, pi/2 1/s at h* = 20 m with v_max = 30 m/s, h_st = 5 m, h_go = 35 m;
alpha = 0.6 1/s and beta = 0.9 1/s as in their figures), and the predecessor's velocity arrives
over a vehicle-to-vehicle link with the communication delay tau2 (connected cruise control: Ge &
Orosz 2014, "Dynamics of connected vehicle systems with delayed acceleration feedback", Transp.
Res. C 46, 46-64). The ``gamma`` term is bidirectional (look-behind) platooning (Barooah, Mehta &
Hespanha 2009, "Mistuning-based control design to improve closed-loop stability margin of vehicular
platoons", IEEE TAC 54(9), 2100-2113), here also over the link.

Why a look-behind term by default: with gamma = 0 the platoon is block lower-triangular, so
det Delta(s) = (s^2 + (alpha + beta) s e^{-s tau1} + alpha kappa e^{-s tau1})^N: every root is N-fold
and the internal stability does not depend on tau2 at all (tau2 only shapes string stability). That
is a faithful model, and jaxctcr handles it (tau2 is then an absent delay), but a poor large
example; gamma = 0.3 1/s couples the vehicles both ways and gives a generic spectrum.
"""

from __future__ import annotations

import math

import numpy as np

from .._core.system import DelaySystem
from .._core.validate import integer

#: Orosz, Wilson & Stepan (2010): kappa = V'(h*) = v_max pi / (2 (h_go - h_st)) at h* = (h_st + h_go)/2.
KAPPA = 30.0 * math.pi / (2.0 * 30.0)


def platoon(n_vehicles: int = 10, *, alpha: float = 0.6, beta: float = 0.9, gamma: float = 0.3,
            kappa: float = KAPPA) -> DelaySystem:
    """The linearised platoon of the module docstring: n = 2 n_vehicles states (h_1, v_1, h_2, ...),
    delays (tau1 = reaction/sensor delay on the own states, tau2 = communication delay), seconds.

    Arguments:
        n_vehicles: followers N >= 1 (N = 10 gives n = 20).
        alpha: gain on the own headway/velocity error, 1/s.
        beta: gain on the predecessor's velocity (look-ahead), 1/s.
        gamma: gain on the follower's velocity (look-behind, bidirectional), 1/s; 0 for pure
            predecessor following (tau2-independent internal stability).
        kappa: V'(h*), the slope of the range policy at the equilibrium headway, 1/s.
        Each gain is a number or one value per vehicle (heterogeneous drivers).
    """
    N = integer(n_vehicles, "n_vehicles")
    gains = {}
    for name, v in (("alpha", alpha), ("beta", beta), ("gamma", gamma), ("kappa", kappa)):
        try:
            arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (N,))
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a gain >= 0 (1/s) or {N} of them (one per vehicle); got {v!r}") from None
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{name} must be finite gains >= 0 (1/s); got {v!r}")
        gains[name] = arr
    al, be, ga, ka = gains["alpha"], gains["beta"], gains["gamma"], gains["kappa"]
    n = 2 * N
    A0 = np.zeros((n, n))
    A1 = np.zeros((n, n))
    A2 = np.zeros((n, n))
    for i in range(N):
        h, v = 2 * i, 2 * i + 1
        A0[h, v] = -1.0
        if i > 0:
            A0[h, 2 * (i - 1) + 1] = 1.0
            A2[v, 2 * (i - 1) + 1] = be[i]
        has_follower = i < N - 1
        A1[v, h] = al[i] * ka[i]
        A1[v, v] = -(al[i] + be[i] + (ga[i] if has_follower else 0.0))
        if has_follower:
            A2[v, 2 * (i + 1) + 1] = ga[i]
    return DelaySystem(A0, np.stack([A1, A2]))
