"""Fig. 2's validation: the identified model's response to the recorded voltage, against the
recorded impulse response of the whole uncontrolled rig (from rest at theta = pi).

The model is the simulation's plant (:mod:`jaxctcr._sim.kernel`: eqs. (1)-(2), the motor eq. (5),
the cart's Coulomb friction with Karnopp stiction, eq. (7), and the hub's eqs. (11)-(12)), the
recorded V held over each sample, RK4 at h / ``SUBSTEPS``, started from the first recorded sample
at rest. The validation error is the RMS difference of x and of theta over the recording.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._charfun.quasipoly import x64
from .._sim.kernel import _Config, _Params, _rhs
from .._sim.simulate import STICK_VELOCITY
from .estimate import rms

SUBSTEPS = 10
_CFG = _Config(linear=False, digital=True, substeps=SUBSTEPS, record_every=1, seg_blocks=1, buffer=1, n_dist=0,
               runs=1, filtered=False, limited=False, friction=True, stiction=True)


def _plant_params(p, h) -> _Params:
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    z = f(0.0)
    dt = h / SUBSTEPS
    return _Params(M=f(p.M), m=f(p.m), l=f(p.l), J=f(p.I + p.m * p.l ** 2), g=f(p.g), alpha=f(p.alpha),
                   beta=f(p.beta), b=f(p.b), b0=f(p.b_0), c=f(p.c), c0=f(p.c_0), A=jnp.zeros((4, 4)),
                   B=jnp.zeros(4), K=jnp.zeros((2, 4)), h=f(h), dt=f(dt), amp=z, omega=z, res=jnp.zeros(2),
                   wc=z, vlim=f(np.inf), veps=f(STICK_VELOCITY), tau_stick=f(5 * dt),
                   dist_k=jnp.zeros(0, jnp.int64), dist_pend=jnp.zeros(0), dist_size=jnp.zeros(0),
                   k_rms0=jnp.asarray(0, jnp.int64), n_total=jnp.asarray(0, jnp.int64), x_bound=z, th_bound=z)


@functools.lru_cache(maxsize=1)
def _runner():
    def run(prm, q0, V):
        def rk4(q, Vk):
            dt = prm.dt
            Vv = jnp.reshape(Vk, (1,))
            k1 = _rhs(_CFG, prm, q, Vv)
            k2 = _rhs(_CFG, prm, q + 0.5 * dt * k1, Vv)
            k3 = _rhs(_CFG, prm, q + 0.5 * dt * k2, Vv)
            k4 = _rhs(_CFG, prm, q + dt * k3, Vv)
            return q + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

        def sample(q, Vk):
            qn = jax.lax.fori_loop(0, SUBSTEPS, lambda _, qq: rk4(qq, Vk), q)
            return qn, q[0]

        _, qs = jax.lax.scan(sample, q0[None, :], V)
        return qs

    return jax.jit(run)


def simulate_impulse(params, t, V, x0: float = 0.0, theta0: float = math.pi) -> np.ndarray:
    """(n, 4) states (x, theta, x', theta') of the model at the samples t, driven by V (held)."""
    h = float(np.median(np.diff(t)))
    with x64():
        prm = _plant_params(params, h)
        q0 = jnp.asarray([x0, theta0, 0.0, 0.0], jnp.float64)
        return np.asarray(_runner()(prm, q0, jnp.asarray(V, jnp.float64)))


def validate_impulse(rec, params) -> dict:
    t, V, x, th = rec["t"], rec["V"], rec["x"], rec["theta"]
    sim = simulate_impulse(params, t, V, x0=float(x[0]), theta0=float(th[0]))
    ex, eth = sim[:, 0] - x, sim[:, 1] - th
    return {"rms_x_m": rms(ex), "rms_theta_rad": rms(eth), "n": int(t.size),
            "peak_x_m": float(np.max(np.abs(x - x[0]))), "peak_theta_rad": float(np.max(np.abs(th - th[0]))),
            "fit": {"t": t, "V": V, "x": x, "theta": th, "x_sim": sim[:, 0], "theta_sim": sim[:, 1]}}
