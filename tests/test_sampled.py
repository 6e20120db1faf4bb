"""Sampled-data stability (jaxctcr._schedule.sampled) against independent references.

* the lifted state matrix of the digital loop, built here from its one-step map (no polynomial);
* the discrete closed loop Ad - Bd K at zero delay;
* the sampled-model numbers quoted for the rig (T1, T2, (30, 7) ms) and the continuous map of the rightmost-root
  engine, with the half-sample explanation of where they differ;
* a long time-domain simulation of the same digital loop (RK4 plant, ring buffers).
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxctcr import cart_pendulum, rightmost_roots
from jaxctcr._schedule.sampled import (
    sampled_characteristic_polynomial,
    sampled_map,
    sampled_spectral_radius,
    zoh_discretise,
)
from jaxctcr._sim.simulate import simulate

H = 1e-3
RIG = cart_pendulum()


def lifted_matrix(d1, d2, bandwidth=None):
    """The digital loop's one-step map z[k] -> z[k+1] as a matrix, applied to basis vectors.

    z = (x[k], p[k-1], v[k-1], u1[k-1..k-D], u2[k-1..k-D]) with u_j[k] = -K_j y[k], y the
    measured positions and velocities (exact, or the backward-Euler filtered differentiator),
    V[k] = u1[k - d1] + u2[k - d2] held over the sample, x[k+1] = Ad x[k] + Bd V[k].
    """
    Ad, Bd = zoh_discretise(RIG.A, RIG.B, H)
    D = max(d1, d2, 1)
    n = 4 + 2 + 2 + 2 * D

    def step(z):
        x, p_prev, v_prev = z[:4], z[4:6], z[6:8]
        hist = z[8:].reshape(2, D)                      # hist[j, i] = u_j[k-1-i]
        p = x[:2]
        if bandwidth is None:
            v = x[2:]
        else:
            v = (v_prev + bandwidth * (p - p_prev)) / (1 + bandwidth * H)
        y = np.concatenate([p, v])
        u = np.array([-RIG.K1 @ y, -RIG.K2 @ y])
        full = np.concatenate([u[:, None], hist], axis=1)   # full[j, i] = u_j[k-i]
        V = full[0, d1] + full[1, d2]
        x_next = Ad @ x + Bd * V
        return np.concatenate([x_next, p, v, full[:, :D].reshape(-1)])

    return np.stack([step(e) for e in np.eye(n)], axis=1)


POINTS_MS = [(0, 0), (7, 7), (54, 48), (30, 7), (100, 100), (150, 3), (3, 60)]


@pytest.mark.parametrize("bandwidth", [None, 200.0])
def test_polynomial_matches_the_lifted_state_matrix(bandwidth):
    taus = np.array(POINTS_MS) * H
    res = sampled_spectral_radius(taus, velocity_bandwidth=bandwidth)
    for i, (d1, d2) in enumerate(POINTS_MS):
        M = lifted_matrix(d1, d2, bandwidth)
        rho_ref = np.max(np.abs(np.linalg.eigvals(M)))
        assert res.rate[i] == pytest.approx(np.log(rho_ref) / H, abs=2e-5)
    np.testing.assert_array_equal(res.delays, np.array(POINTS_MS))
    np.testing.assert_array_equal(res.stable, res.rho < 1)


def test_zero_delay_is_the_discrete_closed_loop():
    Ad, Bd = zoh_discretise(RIG.A, RIG.B, H)
    rho = np.max(np.abs(np.linalg.eigvals(Ad - np.outer(Bd, RIG.K))))
    assert sampled_spectral_radius([0.0, 0.0]).rho == pytest.approx(rho, rel=1e-12)
    # Not the continuous zero-delay loop (-2.7346): the hold alone delays by about half a sample,
    # and the continuous loop at (0.5, 0.5) ms has the digital rate (-2.7363) to 1e-5.
    rate = sampled_spectral_radius([0.0, 0.0]).rate
    assert rate < np.max(np.linalg.eigvals(RIG.A - np.outer(RIG.B, RIG.K)).real) - 1e-3
    half = rightmost_roots(RIG, np.array([H / 2, H / 2]), count=1).roots[0].real
    assert rate == pytest.approx(half, abs=1e-5)
    p = sampled_characteristic_polynomial(0, 0)
    np.testing.assert_allclose(p, np.poly(Ad - np.outer(Bd, RIG.K)), atol=1e-12)


def test_issue_numbers_and_where_the_maps_differ():
    pts = np.array([[0.007, 0.007], [0.054, 0.048], [0.030, 0.007]])
    digital = sampled_spectral_radius(pts).rate
    # -2.760, -2.979, -0.81 (1 kHz ZOH model)
    np.testing.assert_allclose(digital, [-2.760, -2.979, -0.812], atol=1.5e-3)
    cont = rightmost_roots(RIG, pts, count=1).roots[:, 0].real
    np.testing.assert_allclose(cont, [-2.758, -2.978, -3.080], atol=1.5e-3)
    assert np.all(np.abs(digital[:2] - cont[:2]) < 3e-3)
    assert cont[2] - digital[2] < -2.0                       # continuous: -3.08; digital: -0.81
    # Why: the hold adds about half a sample of delay. The continuous map half a sample later
    # reproduces the digital rates: near-exactly at T1, T2 and to 0.06 /s at the fast root of (30, 7).
    shifted = rightmost_roots(RIG, pts + H / 2, count=1).roots[:, 0]
    np.testing.assert_allclose(shifted.real[:2], digital[:2], atol=2e-5)
    assert shifted.real[2] == pytest.approx(digital[2], abs=0.06)
    dom = sampled_spectral_radius(pts).equivalent_root
    assert dom[2].imag == pytest.approx(shifted[2].imag, rel=1e-3)     # the same 171 rad/s root


def test_sampled_rate_against_a_long_simulation():
    # The same digital loop in the time domain: linear plant integrated by RK4, ring buffers,
    # exact sensors; the envelope's decay rate after an impulse is ln(rho) / h.
    exact = dict(linear=True, controller="digital", x_resolution=0.0, theta_resolution=0.0,
                 velocity_bandwidth=None, voltage_limit=None)
    r = simulate((0.030, 0.007), 16.0, disturbances=["pendulum@1"], **exact)
    want = sampled_spectral_radius([0.030, 0.007]).rate
    assert r.decay_rate == pytest.approx(want, rel=0.04)                  # -0.81, not -3.08
    # with the filtered differentiator at T1 (-3.10, where ideal velocities give -2.76)
    exact["velocity_bandwidth"] = 200.0
    r = simulate((0.007, 0.007), 8.0, disturbances=["pendulum@1"], **exact)
    want = sampled_spectral_radius([0.007, 0.007], velocity_bandwidth=200.0).rate
    assert r.decay_rate == pytest.approx(want, rel=0.04)


def test_sampled_map_grid():
    m = sampled_map(0.012, 0.010, step=0.002)
    assert m.rho.shape == (7, 6)
    np.testing.assert_allclose(m.taus[3, 2], [0.006, 0.004])
    np.testing.assert_allclose(m.rho[3, 2], sampled_spectral_radius([0.006, 0.004]).rho, rtol=1e-12)
    assert np.all(m.stable)                                   # small delays: all stable
    assert not sampled_spectral_radius([0.1, 0.1]).stable


def test_bad_input_names_the_fix():
    with pytest.raises(ValueError, match="whole number of samples.*0.007 or 0.008"):
        sampled_spectral_radius([0.0075, 0.007])
    with pytest.raises(ValueError, match="negative"):
        sampled_spectral_radius([-0.001, 0.007])
    with pytest.raises(ValueError, match="NaN"):
        sampled_spectral_radius([np.nan, 0.007])
    with pytest.raises(ValueError, match="velocity_bandwidth"):
        sampled_spectral_radius([0.007, 0.007], velocity_bandwidth=-5)
    with pytest.raises(ValueError, match="step"):
        sampled_map(step=0.0015)
    with pytest.raises(TypeError, match="CartPendulum"):
        sampled_spectral_radius([0.007, 0.007], rig=object())


def test_compare_with_continuous():
    from jaxctcr._schedule.sampled import compare_with_continuous

    pts = np.array([[0.007, 0.007], [0.030, 0.007], [0.030, 0.009]])
    cmp = compare_with_continuous(sampled_spectral_radius(pts))
    np.testing.assert_allclose(cmp.continuous_rate[:2], [-2.758, -3.080], atol=1.5e-3)
    np.testing.assert_allclose(cmp.half_sample_rate, cmp.sampled_rate, atol=0.06)
    # (30, 9) ms: continuous unstable (the fast root crossed near tau2 = 8 ms); digital too
    assert cmp.continuous_rate[2] > 0 and cmp.sampled_rate[2] > 0
    assert not np.any(cmp.disagree)
    # Where the maps disagree: along the tau2 ~ 7-8 ms boundary of the fast root, e.g. (35, 7) ms is
    # stable in the continuous map (-1.83) and unstable in the digital loop (+0.17); half a sample
    # later the continuous map agrees (+0.13).
    cmp = compare_with_continuous(sampled_spectral_radius([[0.035, 0.007], [0.054, 0.008]]))
    assert np.all(cmp.disagree)
    assert np.all(cmp.continuous_rate < -0.3) and np.all(cmp.sampled_rate > 0.1)
    assert np.all(cmp.half_sample_rate > 0.1)
