"""The rig's two plant models agree. The simulation's (``jaxctcr._sim.kernel._rhs``, JAX, for
whole runs) and the rig emulator's (``jaxctcr_rig._plant``, plain floats, one sample at a time) are
written twice on purpose (one JAX dispatch per 1 ms sample would be too slow for the emulator);
this test holds them to the same equations: eqs. (1)-(2) with the motor eq. (5), viscous and Coulomb
friction and the Karnopp stiction band, and eq. (15) for the linear plant."""

from __future__ import annotations

import numpy as np
import pytest

from jaxctcr._sim import kernel as K
from jaxctcr._sim import simulate as S
from jaxctcr import cart_pendulum
from jaxctcr._charfun.quasipoly import x64
from jaxctcr_rig import _plant as P

RIG = cart_pendulum()


def _params(dt, tau_stick):
    import jax.numpy as jnp

    p = RIG.params
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)
    given = dict(M=p.M, m=p.m, l=p.l, J=p.I + p.m * p.l ** 2, g=p.g, alpha=p.alpha, beta=p.beta, b=p.b,
                 b0=p.b_0, c=p.c, c0=p.c_0, A=RIG.A, B=RIG.B, dt=dt, h=dt, veps=S.STICK_VELOCITY,
                 tau_stick=tau_stick)
    return K._Params(**{k: f(given.get(k, 0.0)) for k in K._Params._fields})


def _config(linear):
    return K._Config(linear=linear, digital=True, substeps=1, record_every=1, seg_blocks=1, buffer=1,
                     n_dist=0, runs=1, filtered=False, limited=False, friction=not linear, stiction=True)


def _states(rng, n):
    """Random states, a third of them inside the stiction band and some at theta' = 0 exactly."""
    q = rng.uniform([-0.4, -1.2, -1.0, -4.0], [0.4, 1.2, 1.0, 4.0], size=(n, 4))
    q[: n // 3, 2] = rng.uniform(-S.STICK_VELOCITY, S.STICK_VELOCITY, n // 3)
    q[n // 3: n // 3 + 5, 2] = 0.0
    q[-5:, 3] = 0.0
    return q


def test_the_plants_share_their_constants():
    assert P.STICK_VELOCITY == S.STICK_VELOCITY and P.V_MAX == S.VOLTAGE_LIMIT


@pytest.mark.parametrize("dt", [1e-3, 1e-4])
def test_nonlinear_plant_derivative_and_step_agree(dt):
    import jax.numpy as jnp

    rng = np.random.default_rng(15)
    q = _states(rng, 300)
    V = rng.uniform(-12.0, 12.0, len(q))
    V[::7] = 0.0
    plant = P.NonlinearPlant(RIG.params, dt)
    with x64():
        prm = _params(dt, plant.tau_stick)
        cfg = _config(linear=False)
        d_sim = np.asarray(K._rhs(cfg, prm, jnp.asarray(q), jnp.asarray(V)))
        step_sim = np.asarray(K._rk4(cfg, prm, jnp.asarray(q), lambda frac, qs: jnp.asarray(V)))
    d_rig = np.array([plant.rhs(list(qi), float(vi)) for qi, vi in zip(q, V)])
    np.testing.assert_allclose(d_rig, d_sim, rtol=1e-12, atol=1e-12)
    # one RK4 step with the voltage held (the rig clips at the stops; these states stay inside them)
    step_rig = np.array([plant.step(list(qi), float(vi)) for qi, vi in zip(q, V)])
    inside = (np.abs(step_sim[:, 0]) < P.TRACK) & (np.abs(step_sim[:, 1]) < P.ANGLE)
    assert inside.mean() > 0.9
    np.testing.assert_allclose(step_rig[inside], step_sim[inside], rtol=1e-11, atol=1e-13)


def test_linear_plant_step_is_the_simulations_linear_model():
    """The emulator's exact ZOH step of eq. (15) against ten RK4 steps of the simulation's."""
    import jax.numpy as jnp

    rng = np.random.default_rng(16)
    q = 0.01 * _states(rng, 50)
    V = rng.uniform(-10.0, 10.0, len(q))
    h, sub = 1e-3, 10
    plant = P.LinearPlant(RIG.A, RIG.B, h)
    with x64():
        prm = _params(h / sub, 1.0)
        cfg = _config(linear=True)
        qs = jnp.asarray(q)
        np.testing.assert_allclose(np.asarray(K._rhs(cfg, prm, qs, jnp.asarray(V))),
                                   q @ RIG.A.T + V[:, None] * RIG.B, rtol=1e-13, atol=1e-15)
        for _ in range(sub):
            qs = K._rk4(cfg, prm, qs, lambda frac, qq: jnp.asarray(V))
    step_rig = np.array([plant.step(list(qi), float(vi)) for qi, vi in zip(q, V)])
    np.testing.assert_allclose(step_rig, np.asarray(qs), rtol=1e-9, atol=1e-12)
