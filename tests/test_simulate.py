"""The time-domain rig (jaxctcr._sim.simulate): physics sanity, model agreement, the paper's claims.

References, each independent of the simulator:
* the Lagrangian of eqs. (1)-(2): energy and horizontal momentum are conserved without friction,
  motor and control; small oscillations about theta = pi have omega^2 = 3 g (M + m) / (l (4M + m));
* the linearisation eqs. (3)-(4): the nonlinear model departs from it as the amplitude cubed;
* the rightmost-root engine (spectral collocation + Newton on eq. (20)): Re(s_dom) at T2, T1 and
  at the unstable (100, 100) ms;
* Section IV-A of the paper: stick-slip at the trajectory's peaks with stiction.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from jaxctcr import RigParams, cart_pendulum, rightmost_roots
from jaxctcr._sim.simulate import (
    BOUNDS,
    DISTURBANCE_SIZES,
    STICK_VELOCITY,
    Disturbance,
    SimulationResult,
    _compiled,
    load_simulation,
    parse_disturbance,
    simulate,
)

T1 = (0.007, 0.007)
T2 = (0.054, 0.048)
EXACT = dict(x_resolution=0.0, theta_resolution=0.0, velocity_bandwidth=None, voltage_limit=None)


@pytest.fixture(scope="module")
def frictionless():
    """The rig without any dissipation: b = c = 0 and no back-emf (K_e = 0)."""
    return cart_pendulum(RigParams(b=0.0, c=0.0, K_e=0.0, b_0=0.0, c_0=0.0))


@pytest.fixture(scope="module")
def engine_roots():
    taus = np.array([T1, T2, (0.1, 0.1)])
    return rightmost_roots(cart_pendulum(), taus, count=1).roots[:, 0]


# ---------------------------------------------------------------------------------------------
# Equilibria and invariants of eqs. (1)-(2)
# ---------------------------------------------------------------------------------------------

def test_upright_equilibrium_stays_put_exactly():
    # At rest upright with x_d = 0, friction and quantisation on: nothing may move (sin 0 = 0,
    # round(0) = 0, zero error, zero voltage).
    r = simulate(T2, 1.0, amplitude=0.0)
    assert np.all(r.state == 0.0) and np.all(r.V == 0.0)
    assert r.stable and r.max_abs_theta_rad == 0.0
    assert math.isnan(r.decay_rate)          # nothing to decay


def test_energy_and_momentum_conserved_without_friction(frictionless):
    p = frictionless.params
    # Open loop from a tilted start: the pendulum falls through the bottom and swings over the top.
    r = simulate((0.0, 0.0), 3.0, rig=frictionless, control=False, friction=False, amplitude=0.0,
                 x0=[0.0, 0.5, 0.2, 0.0], **EXACT)
    x, th, v, w = (r.state[:, i] for i in range(4))
    assert np.ptp(th) > 3.0                  # a large, fully nonlinear motion
    J = p.I + p.m * p.l ** 2
    E = 0.5 * (p.M + p.m) * v ** 2 + p.m * p.l * v * w * np.cos(th) + 0.5 * J * w ** 2 \
        + p.m * p.g * p.l * np.cos(th)
    P = (p.M + p.m) * v + p.m * p.l * w * np.cos(th)
    assert np.max(np.abs(E - E[0])) < 1e-9 * p.m * p.g * p.l
    assert np.max(np.abs(P - P[0])) < 1e-10


def test_small_oscillation_about_the_hanging_equilibrium(frictionless):
    p = frictionless.params
    r = simulate((0.0, 0.0), 4.0, rig=frictionless, control=False, friction=False, amplitude=0.0,
                 x0=[0.0, math.pi + 1e-3, 0.0, 0.0], **EXACT)
    dth = r.theta - math.pi
    up = np.nonzero((dth[:-1] < 0) & (dth[1:] >= 0))[0]
    # Sub-sample crossing times by linear interpolation.
    tc = r.t[up] + (0 - dth[up]) / (dth[up + 1] - dth[up]) * (r.t[1] - r.t[0])
    period = np.mean(np.diff(tc))
    omega = math.sqrt(3 * p.g * (p.M + p.m) / (p.l * (4 * p.M + p.m)))   # cart free, eqs. (3)-(4) at pi
    assert 2 * math.pi / period == pytest.approx(omega, rel=1e-5)


# ---------------------------------------------------------------------------------------------
# Nonlinear against linear; linear against the rightmost roots
# ---------------------------------------------------------------------------------------------

def test_nonlinear_tends_to_linear_as_amplitude_cubed():
    # Same digital loop, exact sensors, no Coulomb terms: the difference is the nonlinearity only,
    # which is O(amplitude^3) (sin, cos and theta'^2 terms).
    diffs = []
    for amp in (0.005, 0.01):
        kw = dict(amplitude=amp, friction=False, controller="digital", disturbances=[f"pendulum@1:{amp / 10}"],
                  **EXACT)
        nl = simulate(T2, 4.0, **kw)
        li = simulate(T2, 4.0, linear=True, **kw)
        diffs.append(np.max(np.abs(nl.state[:, :2] - li.state[:, :2])))
        assert diffs[-1] < 1e-3 * amp
    assert diffs[1] / diffs[0] == pytest.approx(8.0, rel=0.15)


def test_linear_decay_rate_matches_the_rightmost_root(engine_roots):
    # eq. (19) after a pendulum impulse: the deviation decays at Re(s_dom) (-2.978 at T2, -2.758 at
    # T1; measured: -3.005 and -2.72).
    r2 = simulate(T2, 8.5, linear=True, disturbances=["pendulum@0.5"])
    r1 = simulate(T1, 8.5, linear=True, disturbances=["pendulum@0.5"])
    assert r2.decay_rate == pytest.approx(engine_roots[1].real, rel=0.03)
    assert r1.decay_rate == pytest.approx(engine_roots[0].real, rel=0.03)
    assert r1.stable and r2.stable
    # the paper's point: T2 rejects a disturbance faster than T1
    assert r2.decay_rate < r1.decay_rate


def test_divergence_at_100_100_ms(engine_roots):
    assert engine_roots[2].real > 3.5
    lin = simulate((0.1, 0.1), 4.0, linear=True, disturbances=["pendulum@0.5"])
    assert not lin.stable
    assert lin.decay_rate == pytest.approx(engine_roots[2].real, rel=0.05)
    # the rig itself: the 10 V limit turns the divergence into a large limit cycle outside the bounds
    nl = simulate((0.1, 0.1), 4.0)
    assert not nl.stable
    assert nl.max_abs_theta_rad > BOUNDS["theta_rad"]
    assert nl.saturation > 0.01
    # while the stable T2 stays well inside them
    ok = simulate(T2, 4.0)
    assert ok.stable and ok.max_abs_theta_rad < 0.3 * BOUNDS["theta_rad"] and ok.saturation == 0


# ---------------------------------------------------------------------------------------------
# Friction: stick-slip at the peaks (Section IV-A, Fig. 4a)
# ---------------------------------------------------------------------------------------------

def _stuck_intervals(r, min_len=10):
    stuck = np.abs(r.x_dot) <= STICK_VELOCITY
    edges = np.diff(np.concatenate([[0], stuck.astype(int), [0]]))
    starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    keep = stops - starts >= min_len
    return starts[keep], stops[keep]


def test_stick_slip_at_the_trajectory_peak():
    # x_d = 10 sin(0.1 pi t) cm peaks at t = 5 s, where the cart must stop and reverse.
    r = simulate(T1, 6.5)
    starts, stops = _stuck_intervals(r)
    t_stuck = r.t[starts]
    assert starts.size >= 1
    assert np.all(np.abs(t_stuck - 5.0) < 1.5)             # only around the peak ...
    assert np.any(np.abs(t_stuck - 5.0) < 0.6)
    for a, b in zip(starts, stops):                         # ... and truly stuck: x does not move
        assert np.ptp(r.x[a:b]) < 1e-6
    # Without the Coulomb terms the cart passes through zero velocity without stopping.
    smooth = simulate(T1, 6.5, friction=False)
    assert _stuck_intervals(smooth)[0].size == 0


# ---------------------------------------------------------------------------------------------
# Batching, compilation, result object, I/O
# ---------------------------------------------------------------------------------------------

def test_batch_equals_one_at_a_time():
    taus = np.array([[0.007, 0.007], [0.054, 0.048], [0.030, 0.012]])
    dist = ["motor@0.4:0.05"]
    batch = simulate(taus, 1.0, disturbances=dist)
    for i, tau in enumerate(taus):
        one = simulate(tau, 1.0, disturbances=dist, max_delay=0.054)
        np.testing.assert_allclose(batch.state[i], one.state, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batch.V[i], one.V, rtol=0, atol=1e-9)
        assert batch.summary()[i]["tau"] == one.summary()["tau"]
        assert batch.stable[i] == one.stable
        for key in ("rms_tracking_error_m", "max_abs_theta_rad", "settling_time_s", "decay_rate"):
            assert getattr(batch, key)[i] == pytest.approx(getattr(one, key), rel=1e-9, nan_ok=True)
    np.testing.assert_array_equal(batch[1].state, batch.state[1])


def test_second_call_does_not_recompile(caplog):
    import jax

    simulate(T2, 1.0, disturbances=["pendulum@0.1"])
    before = _compiled.cache_info()
    with jax.log_compiles(True), caplog.at_level("DEBUG"):
        r = simulate((0.030, 0.020), 1.0, disturbances=["pendulum@0.2:0.01"])
    after = _compiled.cache_info()
    assert after.misses == before.misses and after.hits > before.hits
    assert not [rec for rec in caplog.records if "_segment" in rec.getMessage()]
    assert r.t.size == 1000


def test_summary_fields_and_hdf5_round_trip(tmp_path):
    r = simulate(T2, 3.0, disturbances=["pendulum@1"])
    s = r.summary()
    assert list(s) == ["tau", "stable", "rms_tracking_error_m", "max_abs_theta_rad", "settling_time_s",
                       "decay_rate"]
    json.dumps(s, allow_nan=False)
    assert s["tau"] == [0.054, 0.048]
    # rms over t >= 2 s, from the stored series
    sel = r.t >= 2.0
    assert s["rms_tracking_error_m"] == pytest.approx(np.sqrt(np.mean((r.x_d - r.x)[sel] ** 2)), rel=1e-12)
    assert s["max_abs_theta_rad"] == pytest.approx(np.max(np.abs(r.theta)), rel=1e-12)
    path = tmp_path / "run.h5"
    r.to_hdf5(path)
    assert sorted(os.listdir(tmp_path)) == ["run.h5"]       # the temporary name is gone
    back = load_simulation(path)
    assert isinstance(back, SimulationResult)
    for name in ("t", "x_d", "state", "V", "deviation", "taus"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
    assert back.summary() == s
    assert back.disturbances == (Disturbance("pendulum", 1.0, DISTURBANCE_SIZES["pendulum"]),)


def test_plot_returns_handles(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = simulate(np.array([T1, T2, (0.030, 0.012)]), 1.0, disturbances=["motor@0.4:0.05"])
    with pytest.raises(ValueError, match="index="):
        r.plot()
    h = r.plot(index=1)
    assert len(h["disturbances"]) == 1
    assert h["tracking"]["actual"].get_ydata().size == r.t.size
    np.testing.assert_allclose(h["tracking"]["desired"].get_ydata(), r.x_d * 100)
    np.testing.assert_allclose(h["angle"]["angle"].get_ydata(), np.rad2deg(r.theta[1]))
    h["fig"].savefig(tmp_path / "fig.png")
    plt.close(h["fig"])
    with pytest.raises(TypeError):
        r[0].plot(colour="red")


# ---------------------------------------------------------------------------------------------
# Bad input names the fix
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("taus, match", [
    ((-0.007, 0.007), "negative"),
    ((float("nan"), 0.007), "NaN"),
    ((0.0075, 0.007), "whole number of samples.*0.007 or 0.008"),
])
def test_bad_delays(taus, match):
    with pytest.raises(ValueError, match=match):
        simulate(taus, 1.0)


def test_continuous_delays_need_whole_integration_steps():
    r = simulate((0.0071, 0.007), 1.0, linear=True, disturbances=["pendulum@0.5"])   # 71 steps of 0.1 ms
    assert r.stable
    with pytest.raises(ValueError, match="whole number of integration steps"):
        simulate((0.00705, 0.007), 1.0, linear=True)          # 70.5 steps


@pytest.mark.parametrize("spec", ["kick@1", "motor", "motor@", "motor@x", "motor@1:", "motor@1:big",
                                  "pendulum@-1", "motor@1:nan"])
def test_bad_disturbance_spec(spec):
    with pytest.raises(ValueError, match="KIND@TIME|disturbance"):
        parse_disturbance(spec)


def test_other_bad_input():
    with pytest.raises(ValueError, match="after the end"):
        simulate(T2, 1.0, disturbances=["motor@2"])
    with pytest.raises(ValueError, match="controller='digital'"):
        simulate(T2, 1.0, linear=True, theta_resolution=0.01)
    with pytest.raises(ValueError, match="whole number of samples"):
        simulate(T2, 1.0005)
    with pytest.raises(ValueError, match="controller"):
        simulate(T2, 1.0, controller="analog")
    with pytest.raises(TypeError, match="CartPendulum"):
        simulate(T2, 1.0, rig="rig")
    assert parse_disturbance("pendulum@12.5:0.03") == Disturbance("pendulum", 12.5, 0.03)
    assert parse_disturbance("motor@3").size == DISTURBANCE_SIZES["motor"]


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------

def test_cli_json_out_plot(tmp_path, capsys):
    from jaxctcr.cli import main

    out, png = tmp_path / "sim.h5", tmp_path / "sim.png"
    rc = main(["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--duration", "3",
               "--disturbance", "pendulum@1:0.01", "--out", str(out), "--plot", str(png), "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info) == {"tau", "stable", "rms_tracking_error_m", "max_abs_theta_rad", "settling_time_s",
                         "decay_rate"}
    assert info["tau"] == [0.054, 0.048] and info["stable"] is True
    assert load_simulation(out).summary() == info
    assert png.stat().st_size > 10_000
    rc = main(["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--disturbance", "motor@x"])
    assert rc == 2
    assert "KIND@TIME" in capsys.readouterr().err
