"""Simulation of any linear delay system (jaxctcr._sim.linear) against closed forms, an independent
method-of-steps integrator (scipy.integrate.solve_ivp) and the rightmost characteristic root."""

import bisect
import json
import math
import os

import numpy as np
import pytest

import jaxctcr
from jaxctcr._core.feedback import feedback_from_json
from jaxctcr._sim.linear import (LinearSimulation, SimulationInputError, read_linear_simulation,
                                 simulate_linear, write_linear_simulation)

EXAMPLES = os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback")


def _example(name):
    with open(os.path.join(EXAMPLES, name + ".json"), encoding="utf-8") as fh:
        return feedback_from_json(json.load(fh), source=name)


def _closed_form(a, tau, t):
    """x' = -a x(t - tau), x = 1 for t <= 0: x(t) = sum_{k=0}^{floor(t/tau)+1} (-a)^k (t - (k-1) tau)^k / k!."""
    out = np.zeros_like(t)
    for i, ti in enumerate(t):
        out[i] = sum((-a) ** k * (ti - (k - 1) * tau) ** k / math.factorial(k)
                     for k in range(int(math.floor(ti / tau)) + 2) if ti - (k - 1) * tau >= 0)
    return out


def _method_of_steps(A0, As, hs, hist, x0, w, T):
    """An independent reference: x' = A0 x + sum_l A_l x(t - h_l) + w, x = hist(t) for t < 0, x(0) = x0,
    by solve_ivp (DOP853) on segments no longer than the shortest delay, delayed values from the
    dense output of the segments before."""
    from scipy.integrate import solve_ivp

    starts, sols = [], []

    def xat(t):
        if t < 0:
            return np.asarray(hist(t), dtype=float)
        if not sols:
            return np.asarray(x0, dtype=float)             # t = 0 (x(0+), after an impulse's jump)
        i = max(bisect.bisect_right(starts, t) - 1, 0)
        return sols[i].sol(t)

    hmin = min(h for h in hs if h > 0)
    # segment ends: every point where a kink or jump at t = 0 arrives (sums of delays), no segment longer
    # than the shortest delay
    ends = {T}
    frontier = {0.0}
    while frontier:
        frontier = {t + h for t in frontier for h in hs if h > 0 and t + h < T} - ends
        ends |= frontier
    ends = sorted(ends)
    t0, x = 0.0, np.asarray(x0, dtype=float)
    for end in ends:
        while t0 < end - 1e-12:
            t1 = min(t0 + hmin, end)
            f = lambda t, y: A0 @ y + sum(A @ xat(t - h) for A, h in zip(As, hs)) + w   # noqa: E731
            sol = solve_ivp(f, (t0, t1), x, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True)
            starts.append(t0)
            sols.append(sol)
            t0, x = t1, sol.y[:, -1]
    return lambda t: np.array([xat(ti) for ti in np.atleast_1d(t)])


def test_scalar_dde_matches_the_piecewise_polynomial():
    a, tau = 1.3, 0.4
    sys = jaxctcr.DelaySystem([[0.0]], [[[-a]]])
    sim = simulate_linear(sys, [tau], 3 * tau, history=[1.0], dt=tau / 200)
    exact = _closed_form(a, tau, sim.t)
    np.testing.assert_allclose(sim.x[0, :, 0], exact, rtol=0, atol=1e-9)
    # the quasi-polynomial s + a e^{-s tau} of the same equation, in its companion form
    qp = jaxctcr.QuasiPolynomial([[0], [1]], [[1.0, 0.0], [a]])
    sim_qp = simulate_linear(qp, [tau], 3 * tau, history=1.0, dt=tau / 200)
    np.testing.assert_allclose(sim_qp.x[0, :, 0], exact, rtol=0, atol=1e-9)
    assert sim_qp.labels == ("y",)


def test_fourth_order_in_the_step():
    a, tau = 1.3, 0.4
    sys = jaxctcr.DelaySystem([[-0.2]], [[[-a]]])
    errs = []
    for div in (8, 16):
        sim = simulate_linear(sys, [tau], 2.0, history=lambda t: [math.cos(3 * t)], dt=tau / div)
        ref = _method_of_steps(np.array([[-0.2]]), [np.array([[-a]])], [tau], lambda t: [math.cos(3 * t)],
                               [1.0], np.zeros(1), 2.0)
        errs.append(np.max(np.abs(sim.x[0, :, 0] - ref(sim.t)[:, 0])))
    # RK4 and cubic interpolation: 16x per halving where smooth; the stencils that straddle the kinks a delay
    # carries forward (t = tau, 2 tau: x'' jumps) make it 2^3 = 8x overall (measured 9.8x, 9.2x, 8.7x)
    assert errs[1] < errs[0] / 6 and errs[1] < 1e-6


def test_neutral_scalar_matches_its_closed_form():
    a, c, tau = 0.8, 0.5, 0.5
    sys = jaxctcr.DelaySystem([[-a]], [[[0.0]]], neutral=[[[c]]])
    sim = simulate_linear(sys, [tau], 2 * tau, history=[1.0], dt=tau / 400)
    t = sim.t
    # x' - c x'(t - tau) = -a x: e^{-a t} on [0, tau], e^{-a t} (1 - a c e^{a tau} (t - tau)) on [tau, 2 tau]
    exact = np.where(t <= tau, np.exp(-a * t), np.exp(-a * t) * (1 - a * c * np.exp(a * tau) * (t - tau)))
    np.testing.assert_allclose(sim.x[0, :, 0], exact, rtol=0, atol=2e-7)
    assert sim.notes and "neutral" in sim.notes[0]
    # the neutral quasi-polynomial s - c s e^{-s tau} + a of the same equation, in its companion form
    qp = jaxctcr.QuasiPolynomial([[0], [1]], [[1.0, a], [-c, 0.0]])
    sim_qp = simulate_linear(qp, [tau], 2 * tau, history=[1.0], dt=tau / 400)
    np.testing.assert_allclose(sim_qp.x[0, :, 0], exact, rtol=0, atol=2e-7)


@pytest.mark.parametrize("forcing", ["step", "impulse"])
def test_two_delay_loop_matches_method_of_steps(forcing):
    sys = _example("cross_term")
    taus = np.array([0.3, 0.45])
    hist = lambda t: [0.5 + 0.2 * t, -0.3 * math.sin(2 * t)]      # noqa: E731
    sim = simulate_linear(sys, taus, 3.0, history=hist, forcing=forcing, input=2, amplitude=0.7, dt=0.3 / 64)
    b = np.asarray(sys.B)[:, 1] * 0.7
    x0 = np.asarray(hist(0.0)) + (b if forcing == "impulse" else 0.0)
    w = b if forcing == "step" else np.zeros(2)
    ref = _method_of_steps(sys.A0, list(sys.delayed), list(taus), hist, x0, w, 3.0)
    # an impulse's jump at t = 0 leaves kinks of x at t = tau_j: the cubic stencils that straddle them later
    # are second order there (dt = 4.7 ms: 3e-6 measured); a step's kinks are one derivative higher
    np.testing.assert_allclose(sim.x[0], ref(sim.t), rtol=0, atol=2e-8 if forcing == "step" else 1e-5)


def test_batch_equals_single_points_and_delay_zero_is_instantaneous():
    sys = _example("cross_term")
    taus = np.array([[0.0, 0.2], [0.25, 0.1], [0.4, 0.4]])
    batch = simulate_linear(sys, taus, 2.0, history=[1.0, 0.0], dt=0.01)
    for p in range(3):
        one = simulate_linear(sys, taus[p], 2.0, history=[1.0, 0.0], dt=0.01)
        assert one.settings["dt"] == batch.settings["dt"]
        np.testing.assert_allclose(batch.x[p], one.x[0], rtol=0, atol=1e-13)
    # tau1 = 0: K1 acts instantaneously, i.e. the one-delay loop x' = (A + B K1) x + B K2 x(t - tau2)
    ref = _method_of_steps(sys.A0 + sys.delayed[0], [sys.delayed[1]], [0.2], lambda t: [1.0, 0.0], [1.0, 0.0],
                           np.zeros(2), 2.0)
    np.testing.assert_allclose(batch.x[0], ref(batch.t), rtol=0, atol=1e-7)


@pytest.mark.parametrize("name, taus, duration", [
    ("cart_pendulum_place", (0.02, 0.03), 6.0),
    ("oscillator_chain", (0.2, 0.3), 120.0),
])
def test_decay_rate_is_the_rightmost_roots(name, taus, duration):
    sys = _example(name)
    rr = jaxctcr.rightmost_roots(sys, np.array([taus]), count=2)
    assert rr.verified[0]
    rate = float(rr.roots[0, 0].real)
    assert rate < 0
    sim = simulate_linear(sys, taus, duration, history=np.linspace(1.0, -0.5, sys.n_states))
    fit = float(sim.decay_rate()[0])
    assert abs(fit - rate) < 1e-3 * abs(rate), (fit, rate)       # measured: 1e-8 relative
    # a step: the state settles at -(A + B sum K)^-1 B e_1, and the deviation decays at the same rate
    step = simulate_linear(sys, taus, duration, forcing="step", input=1)
    M = np.asarray(sys.A) + np.asarray(sys.B) @ sum(sys.gains)
    np.testing.assert_allclose(step.steady_state, -np.linalg.solve(M, np.asarray(sys.B)[:, 0]), rtol=1e-12)
    left = 100 * math.exp(rate * duration) * np.max(np.abs(step.x[0] - step.steady_state))   # the transient's rest
    np.testing.assert_allclose(step.x[0, -1], step.steady_state, rtol=0, atol=left)
    assert abs(float(step.decay_rate()[0]) - rate) < 1e-3 * abs(rate)


def test_eight_state_chain_step_matches_method_of_steps():
    sys = _example("oscillator_chain")
    taus = (0.2, 0.3)
    sim = simulate_linear(sys, taus, 3.0, forcing="step", input=2, amplitude=-0.4, dt=0.01)
    ref = _method_of_steps(sys.A0, list(sys.delayed), list(taus), lambda t: np.zeros(8), np.zeros(8),
                           -0.4 * np.asarray(sys.B)[:, 1], 3.0)
    np.testing.assert_allclose(sim.x[0], ref(sim.t), rtol=0, atol=2e-8)    # 5e-9 at the kink t = 0.6 s
    assert np.max(np.abs(sim.x[0, :, 3])) > 0.05          # mass 4, pushed, moved


def test_result_json_hdf5_and_plot(tmp_path):
    sys = _example("cross_term")
    sim = simulate_linear(sys, [[0.3, 0.45], [0.1, 0.2]], 1.0, forcing="step", dt=0.01)
    assert isinstance(sim, LinearSimulation)
    with pytest.raises(Exception):
        sim.t = None                                           # immutable
    js = json.loads(json.dumps(sim.to_json(), allow_nan=False))
    assert js["units"]["t"] == "s" and len(js["points"]) == 2 and len(js["x"]) == 2
    np.testing.assert_allclose(js["points"][1]["final_state"], sim.x[1, -1])
    h5 = write_linear_simulation(tmp_path / "s.h5", sim)
    back = read_linear_simulation(h5)
    np.testing.assert_array_equal(back.x, sim.x)
    np.testing.assert_array_equal(back.steady_state, sim.steady_state)
    np.testing.assert_array_equal(back.taus, sim.taus)
    assert back.settings == json.loads(json.dumps(sim.settings))
    assert jaxctcr.describe_file(h5)["kind"] == "simulation"
    text = sim.describe()
    assert text.startswith("step on input 1 (amplitude 1), 1 s in 100 steps of 0.01 s")
    assert f"{sim.decay_rate()[1]:.6g} 1/s" in text and "steady state after the step" in text
    write_linear_simulation(tmp_path / "s.json", sim)
    assert json.loads((tmp_path / "s.json").read_text())["format"] == "jaxctcr.linear-simulation/1"
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for s in (sim, simulate_linear(sys, [0.3, 0.45], 1.0, forcing="step", dt=0.01)):
        out = s.plot()
        assert out["ax"].get_xlabel() == "t (s)" and out["ax"].get_title()
        assert out["ax"].get_legend() is not None
        plt.close(out["fig"])


def test_nan_becomes_null_in_json():
    sys = jaxctcr.DelaySystem([[0.0]], [[[-1.0]]])
    sim = simulate_linear(sys, [0.5], 1.0, history=[1.0], dt=0.01)
    bad = LinearSimulation(system=sim.system, taus=sim.taus, t=sim.t, x=np.full_like(sim.x, np.nan),
                           labels=sim.labels, settings=sim.settings)
    js = bad.to_json(series=False)
    assert js["points"][0]["final_state"] == [None] and js["points"][0]["decay_rate_fit"] is None
    json.dumps(js, allow_nan=False)


def test_bad_requests_one_line():
    sys = _example("cross_term")
    cases = [
        (dict(taus=[0.1, 0.2], duration=1.0), "nothing to simulate"),
        (dict(taus=[0.1, 0.2], duration=1.0, forcing="step", input=3), "2 input channels"),
        (dict(taus=[0.1, 0.2], duration=1.0, forcing="ramp"), "forcing must be"),
        (dict(taus=[0.1], duration=1.0, history=[1.0, 0.0]), "last axis of length 2"),
        (dict(taus=[0.1, -0.2], duration=1.0, history=[1.0, 0.0]), "negative delay"),
        (dict(taus=[0.1, 0.2], duration=-1.0, history=[1.0, 0.0]), "duration must be a positive"),
        (dict(taus=[0.1, 0.2], duration=1.0, history=[1.0, 0.0, 3.0]), "2 values"),
        (dict(taus=[0.1, 0.2], duration=1.0, history=[np.nan, 0.0]), "NaN or inf"),
    ]
    for kw, match in cases:
        with pytest.raises(ValueError, match=match) as exc:
            simulate_linear(sys, **kw)
        assert "\n" not in str(exc.value)
    neutral = jaxctcr.DelaySystem([[-1.0]], [[[0.0]]], neutral=[[[0.5]]])
    with pytest.raises(SimulationInputError, match="neutral term .* delay 0"):
        simulate_linear(neutral, [0.0], 1.0, history=[1.0])


def test_neutral_decay_rate_is_the_rightmost_root():
    sys = jaxctcr.DelaySystem([[-1.0, 0.5], [0.0, -0.7]], [[[0.0, 0.0], [-0.6, -0.2]]],
                              neutral=[[[0.3, 0.0], [0.0, -0.2]]])
    rr = jaxctcr.rightmost_roots(sys, np.array([[0.8]]), count=2)
    assert rr.verified[0]
    rate = float(rr.roots[0, 0].real)
    sim = simulate_linear(sys, [0.8], 30.0, history=[1.0, -1.0], dt=0.01)
    fit = float(sim.decay_rate(window=(15.0, 30.0))[0])
    assert rate < 0 and abs(fit - rate) < 1e-4 * abs(rate), (fit, rate)        # measured: 5e-7 relative


def test_nearby_requests_share_one_compiled_kernel():
    from jaxctcr._sim import linear

    sys = _example("cross_term")
    linear._KERNELS.clear()
    a = simulate_linear(sys, [0.30, 0.45], 2.0, history=[1.0, 0.0], dt=0.01)
    b = simulate_linear(sys, [0.32, 0.47], 2.1, history=[1.0, 0.0], dt=0.01)
    assert len(linear._KERNELS) == 1
    (fn,) = linear._KERNELS.values()
    assert fn._cache_size() == 1                          # the second call did not recompile
    assert a.x.shape[1] == 201 and b.x.shape[1] == 211 and b.t[-1] == 2.1
    assert [linear._bucket(k) for k in (1, 8, 9, 10, 12, 17, 100, 1000)] == [8, 8, 10, 10, 12, 20, 108, 1024]


def test_quasi_polynomial_input_forces_its_equation():
    # 2 y' + 2 a y(t - tau) = w (a step of w): y = (w/2) t on [0, tau], (w/2) (t - a (t - tau)^2 / 2) on [tau, 2 tau]
    a, tau, w = 0.7, 0.5, 3.0
    qp = jaxctcr.QuasiPolynomial([[0], [1]], [[2.0, 0.0], [2.0 * a]])
    sim = simulate_linear(qp, [tau], 2 * tau, forcing="step", amplitude=w, dt=tau / 100)
    t = sim.t
    exact = np.where(t <= tau, w / 2 * t, w / 2 * (t - a * (t - tau) ** 2 / 2))
    # exact but for the last step, whose delayed values reach the kink of y' at t = tau (2e-9 measured)
    np.testing.assert_allclose(sim.x[0, :-1, 0], exact[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.x[0, -1, 0], exact[-1], rtol=0, atol=1e-8)
