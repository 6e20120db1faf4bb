"""The rig's identification (Section I.A) from recordings made on the emulator.

The recordings come from ``jaxctcr_rig.experiments`` (its own integrators: the exact piecewise
solution of the cart, DOP853 between reversals for the swing, pure-Python RK4 on the emulator's
plant for the impulse), with the encoders' quantisation and the sensors' noise, on a rig that is
not Table I; the estimator (``jaxctcr._identify``) is checked against the values the recordings
were made with.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

import jaxctcr
from jaxctcr._identify import (IdentificationError, IdentificationWarning, identify, read_recording,
                               rig_system_from_json)
from jaxctcr import cli
from jaxctcr._identify.estimate import Estimate
from jaxctcr._identify.swing import simulate_swing
from jaxctcr_rig import experiments

#: A rig that is not Table I (another motor, cart, pendulum, worn bearings).
TRUE = jaxctcr.RigParams(M=1.35, m=0.28, l=0.26, K_t=0.0074, K_e=0.0081, b=5.9, b_0=0.27, c=0.0011,
                         c_0=0.0005, n=4.5, R=3.6, r=0.0065, g=9.81)
#: The issue's tolerances (relative).
TOL = {"K_t": 0.03, "K_e": 0.03, "R": 0.03, "b": 0.05, "b_0": 0.10, "c": 0.15, "c_0": 0.30}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recordings")
    recs = experiments.run_experiments(TRUE, seed=3)
    paths = experiments.write_recordings(recs, folder)
    return recs, paths


def _args(paths, impulse=True):
    steps = [paths[k] for k in sorted(paths) if k.startswith("step_")]
    return (paths["geometry"], paths["stall"], paths["emf"], paths["ramp"], steps, paths["swing"],
            paths["impulse"] if impulse else None)


@pytest.fixture(scope="module")
def identified(recorded):
    return identify(*_args(recorded[1]))


def test_parameters_recovered_within_the_issue_tolerances(identified):
    res = identified
    assert res.confident, res.problems
    for name, tol in TOL.items():
        e = res.estimates[name]
        true = getattr(TRUE, name)
        assert abs(e.value - true) <= tol * true, (name, e.value, true)
        assert e.status == "ok" and 0 < e.stderr < abs(e.value)
    for name in ("M", "m", "l", "n", "r", "g"):
        assert res.estimates[name].value == getattr(TRUE, name) and res.estimates[name].status == "measured"
    # eq. (5)'s alpha and beta follow (the motor as a whole)
    np.testing.assert_allclose(res.params.alpha, TRUE.alpha, rtol=0.01)
    np.testing.assert_allclose(res.params.beta, TRUE.beta, rtol=0.02)


def test_standard_errors_are_honest(identified):
    # the recovered values lie within a few standard errors of the truth (the errors are neither
    # overconfident nor vacuous: each well below the issue's tolerance)
    for name, tol in TOL.items():
        e = identified.estimates[name]
        true = getattr(TRUE, name)
        assert abs(e.value - true) < 5 * e.stderr, (name, e.value, true, e.stderr)
        assert e.stderr < 0.2 * tol * true, (name, e.stderr)


def test_breakaway_corrected_for_the_first_encoder_count(identified):
    # eq. (9) at the first count overestimates b_0; the fitted breakaway is closer
    ramp = identified.experiments["ramp"]
    first = ramp["b_0_at_first_count_N"]
    fitted = identified.estimates["b_0"].value
    assert first > TRUE.b_0
    assert abs(fitted - TRUE.b_0) < 0.5 * abs(first - TRUE.b_0)
    # the steps give b_0 a second way (their regression's intercept)
    assert abs(identified.experiments["steps"]["b_0_from_steps_N"] - TRUE.b_0) < 0.10 * TRUE.b_0


def test_swing_separates_viscous_and_coulomb_hub_friction(identified, recorded):
    sw = identified.experiments["swing"]
    # eq. (14): omega_d from the crossings against omega_n sqrt(1 - zeta^2) of the geometry
    wn = math.sqrt(3 * TRUE.g / (4 * TRUE.l))
    assert abs(sw["omega_d_rad_per_s"] - wn) < 0.01 * wn
    # a plain log decrement (Coulomb damping read as viscous) misreads c by far more than the fit
    th = recorded[0]["swing"]["theta"] - math.pi
    peaks = [np.max(np.abs(th[i:i + 650])) for i in range(200, 30000, 1310)]
    dec = math.log(peaks[0] / peaks[-1]) / (len(peaks) - 1)
    zeta = dec / math.sqrt(4 * math.pi ** 2 + dec ** 2)
    c_logdec = 8 * wn * zeta * TRUE.m * TRUE.l ** 2 / 3
    assert abs(c_logdec - TRUE.c) > 0.3 * TRUE.c
    assert abs(identified.estimates["c"].value - TRUE.c) < 0.05 * TRUE.c


def test_estimator_swing_agrees_with_the_recorders_integrator():
    # the estimator's JAX RK4 against the recorder's DOP853-between-reversals, exact parameters
    t = np.arange(20000) * 1e-3
    ref = experiments._swing_truth(TRUE, 0.2, t)
    J = 4 * TRUE.m * TRUE.l ** 2 / 3
    sim = simulate_swing([TRUE.c, TRUE.c_0, 0.2, 0.0], [J, TRUE.m * TRUE.g * TRUE.l, 1e-3], t.size)
    assert np.max(np.abs(sim - ref)) < 1e-5


def test_recorders_cart_agrees_with_the_emulators_plant():
    # the recorder's exact piecewise solution (stiction, reversals) against RK4 on the emulator's
    # plant equations with a vanishing pendulum (Karnopp stiction): within a tenth of a count
    from jaxctcr_rig._plant import NonlinearPlant

    p = dataclasses.replace(TRUE, m=1e-7, c=0.0, c_0=0.0)
    V = np.concatenate([np.zeros(100), np.full(300, 3.0), np.full(300, -2.0), np.full(200, 0.1), np.zeros(200)])
    x, _, n = experiments._cart_run(p, V)
    plant = NonlinearPlant(p, 1e-3, 10)
    q, ref = [0.0, math.pi, 0.0, 0.0], []
    for Vk in V[:n]:
        ref.append(q[0])
        for _ in range(10):
            h = plant.h
            k1 = plant.rhs(q, Vk)
            k2 = plant.rhs([q[j] + 0.5 * h * k1[j] for j in range(4)], Vk)
            k3 = plant.rhs([q[j] + 0.5 * h * k2[j] for j in range(4)], Vk)
            k4 = plant.rhs([q[j] + h * k3[j] for j in range(4)], Vk)
            q = [q[j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(4)]
    assert np.ptp(x) > 0.05
    assert np.max(np.abs(np.array(ref) - x)) < 0.1 * experiments.X_RES


def test_impulse_validation_at_the_encoder_level(identified):
    v = identified.validation
    count = 2 * math.pi / 4096
    assert v["rms_theta_rad"] < 2 * count and v["rms_x_m"] < 10 * 23e-6
    assert v["peak_theta_rad"] > 10 * count        # the pulse moved the pendulum visibly


def test_rightmost_root_of_the_identified_loop(identified):
    """The chain: recordings -> identified rig -> LQR gain -> rightmost root at (54, 48) ms, within
    2 % of the true rig's (its own gain designed on the true model)."""
    taus = np.array([0.054, 0.048])
    s_id = jaxctcr.rightmost_roots(identified.system(), taus).roots[..., 0]
    s_true = jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(TRUE), taus).roots[..., 0]
    assert abs(s_id - s_true) < 0.02 * abs(s_true)
    assert abs(s_id.real - s_true.real) < 0.02 * abs(s_true.real)
    # the identified K is the identified rig's, not eq. (18)'s
    assert np.max(np.abs(identified.system().K - jaxctcr.PRINTED_K)) > 1.0


def test_rig_file_round_trip(identified, tmp_path):
    obj = json.loads(json.dumps(identified.to_json()))
    assert obj["kind"] == "identified-rig" and obj["confident"] is True
    assert set(obj["parameters"]) == {"M", "m", "l", "K_t", "K_e", "R", "b", "b_0", "c", "c_0", "n", "r", "g"}
    rig = rig_system_from_json(obj)
    np.testing.assert_array_equal(rig.K, identified.system().K)
    assert rig.params == identified.params
    assert {"rms_theta_rad", "rms_x_m"} <= set(obj["validation"]["impulse"])
    # an edited gain is refused
    obj["lqr"]["K"][0] += 1.0
    with pytest.raises(ValueError, match="lqr.K"):
        rig_system_from_json(obj)


def test_rig_file_of_table_one_gives_eq18():
    # a rig file carrying Table I: the recomputed gain is eq. (18) as published
    est = {f.name: Estimate(getattr(jaxctcr.RigParams(), f.name), 0.0, "", "given", "measured")
           for f in dataclasses.fields(jaxctcr.RigParams)}
    from jaxctcr._identify.result import PAPER_Q, IdentificationResult
    obj = IdentificationResult(est, {}, None, PAPER_Q, 1.0).to_json()
    np.testing.assert_allclose(rig_system_from_json(obj).K, jaxctcr.PRINTED_K, rtol=1e-3)


def test_not_confident_is_marked(recorded, tmp_path, capsys):
    # a pendulum length 8 % off: the simulated swing cannot follow the recorded one; the rig file
    # is written, marked, and the command exits 1 with the reason
    geo = tmp_path / "geometry.json"
    geo.write_text(json.dumps(dict(recorded[0]["geometry"], l=TRUE.l * 1.08)))
    out = tmp_path / "RIG.json"
    assert _cli(_argv(recorded[1], out, geometry=str(geo))) == 1
    assert "not confident" in capsys.readouterr().err
    obj = json.loads(out.read_text())
    assert obj["confident"] is False and obj["problems"]
    assert obj["parameters"]["c"]["status"] == obj["parameters"]["c_0"]["status"] == "not-converged"
    assert obj["parameters"]["K_t"]["status"] == "ok"
    with pytest.warns(IdentificationWarning, match="not confident"):
        rig_system_from_json(obj)
    assert Estimate(1.0, 2.0, "N", "x").status == "uncertain"
    assert Estimate(1.0, float("nan"), "N", "x").status == "uncertain"


def test_lqr_design_on_the_identified_model(identified):
    # K of eqs. (16)-(17) with other weights: the zero-delay closed loop A - B K has the stable
    # eigenvalues of the Hamiltonian matrix (an independent characterisation of the LQR optimum)
    Q = np.diag([1000.0, 2000.0, 10.0, 5.0])
    res = dataclasses.replace(identified, lqr_Q=Q, lqr_R=2.0)
    obj = json.loads(json.dumps(res.to_json()))
    assert obj["lqr"]["Q"] == Q.tolist() and obj["lqr"]["R"] == 2.0
    rig = rig_system_from_json(obj)
    A, B = jaxctcr.linear_model(identified.params)
    H = np.block([[A, -np.outer(B, B) / 2.0], [-Q, -A.T]])
    ham = np.linalg.eigvals(H)
    ham = np.sort_complex(ham[ham.real < 0])
    closed = np.sort_complex(np.linalg.eigvals(rig.A - np.outer(rig.B, rig.K)))
    np.testing.assert_allclose(closed, ham, rtol=1e-8)
    stored = np.sort_complex(np.array([complex(*z) for z in obj["lqr"]["zero_delay_eigenvalues"]]))
    np.testing.assert_allclose(stored, closed, rtol=1e-12)


# --------------------------------------------------------------------------------------------
# The command line and bad input
# --------------------------------------------------------------------------------------------

def _cli(argv):
    return cli.main(["identify", *argv])


def _argv(paths, out, **replace):
    p = {**{k: paths[k] for k in ("geometry", "stall", "emf", "ramp", "swing", "impulse")}, **replace}
    steps = replace.get("steps", [paths[k] for k in sorted(paths) if k.startswith("step_")])
    return ["--geometry", p["geometry"], "--stall", p["stall"], "--emf", p["emf"], "--ramp", p["ramp"],
            "--steps", *steps, "--swing", p["swing"], "--impulse", p["impulse"], "--out", str(out)]


def test_cli_writes_the_rig_file_and_figure(recorded, tmp_path, capsys):
    out, fig = tmp_path / "RIG.json", tmp_path / "fig.png"
    assert _cli(_argv(recorded[1], out) + ["--plot", str(fig), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert abs(printed["K_t"]["value"] - TRUE.K_t) < 0.03 * TRUE.K_t and printed["K_t"]["stderr"] > 0
    rig = rig_system_from_json(json.loads(out.read_text()))
    assert rig.params.b == pytest.approx(TRUE.b, rel=0.05)
    assert fig.read_bytes()[:4] == b"\x89PNG"
    # an existing rig file is replaced only with --overwrite
    assert _cli(_argv(recorded[1], out)) == 2
    assert "--overwrite" in capsys.readouterr().err


def _write(path, text):
    path.write_text(text)
    return str(path)


def _csv(cols):
    keys = list(cols)
    return ",".join(keys) + "\n" + "\n".join(",".join(repr(float(cols[k][i])) for k in keys)
                                            for i in range(len(cols[keys[0]]))) + "\n"


BAD = {
    "missing column": ("stall", lambda r: _csv({"t": r["stall"]["t"], "V": r["stall"]["V"]}), "missing column F"),
    "time not increasing": ("emf", lambda r: _csv({**r["emf"], "t": np.r_[r["emf"]["t"][:10], r["emf"]["t"][5:]][
        :r["emf"]["t"].size]}), "strictly increasing"),
    "NaN row": ("steps", lambda r: _csv({**r["step_1"], "x": np.r_[r["step_1"]["x"][:50], np.nan,
                                                                       r["step_1"]["x"][51:]]}), "nan in column x"),
    "theta in degrees": ("swing", lambda r: _csv({"t": r["swing"]["t"], "theta": np.degrees(r["swing"]["theta"])}),
                         "degrees"),
    "too short": ("swing", lambda r: _csv({k: v[:500] for k, v in r["swing"].items()}), "too short"),
    "no breakaway": ("ramp", lambda r: _csv({**{k: v[:1500] for k, v in r["ramp"].items()},
                                             "x": np.zeros(1500)}), "never broke away"),
    "empty file": ("stall", lambda r: "", "empty file"),
    "theta zero hanging": ("swing", lambda r: _csv({"t": r["swing"]["t"], "theta": r["swing"]["theta"] - math.pi}),
                           "not near the downward position"),
    "header only": ("emf", lambda r: "t,V,I,x\n", "no samples"),
    "not a number": ("ramp", lambda r: _csv(r["ramp"]).replace("\n0.5,", "\nabc,", 1), "is not a number"),
    "negative mass": ("geometry", lambda r: json.dumps({**r["geometry"], "M": -1.35}), "M must be a positive"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_refused_in_one_line(case, recorded, tmp_path, capsys):
    which, make, message = BAD[case]
    bad = _write(tmp_path / ("bad.json" if which == "geometry" else "bad.csv"), make(recorded[0]))
    out = tmp_path / "RIG.json"
    replace = {"steps": [bad]} if which == "steps" else {which: bad}
    assert _cli(_argv(recorded[1], out, **replace)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert bad in err and message.lower() in err.lower(), err
    assert not out.exists() and not any(p.name.startswith("RIG.json") for p in tmp_path.iterdir())


def test_recording_from_arrays_checks_the_same(recorded):
    r = dict(recorded[0]["swing"])
    with pytest.raises(IdentificationError, match="swing: missing column theta"):
        read_recording({"t": r["t"]}, "swing", name="swing")


def test_one_step_uses_the_ramps_breakaway(recorded):
    # with a single step, k = b + beta comes from its steady velocity and the ramp's b_0
    recs = recorded[0]
    res = identify(recs["geometry"], recs["stall"], recs["emf"], recs["ramp"], recs["step_2"], recs["swing"])
    assert abs(res.estimates["b"].value - TRUE.b) < 0.05 * TRUE.b
    assert res.experiments["steps"]["b_0_from_steps_N"] is None and res.validation is None
    assert "ramp's b_0" in res.estimates["b"].method


def test_recorder_command_line_refuses_a_bad_parameter_file(tmp_path, capsys):
    bad = tmp_path / "p.json"
    bad.write_text(json.dumps({"M": -1.0}))
    assert experiments.main(["--params", str(bad), "--out", str(tmp_path / "rec")]) == 2
    assert "M must be > 0" in capsys.readouterr().err and not (tmp_path / "rec").exists()


def test_plant_parameter_file(tmp_path):
    p = tmp_path / "plant.json"
    p.write_text(json.dumps({"M": 1.35, "b_0": 0.27}))
    params = experiments.load_plant_params(p)
    assert params.M == 1.35 and params.b_0 == 0.27 and params.K_t == jaxctcr.RigParams().K_t
    plant = experiments.plant_from_file(p)
    assert plant.M == 1.35 and plant.b0 == 0.27
    p.write_text(json.dumps({"mass": 1.0}))
    with pytest.raises(ValueError, match="unknown parameter"):
        experiments.load_plant_params(p)


def test_emulator_runs_a_plant_and_a_controller_of_ones_choosing(identified):
    import jaxctcr_rig as hw
    from jaxctcr.hw.protocol import system_digest

    key = b"k" * 32
    r = hw.Rig(key, hw.RigConfig(system=identified.system(), plant_params=TRUE), log=None)
    try:
        assert r._plant.M == TRUE.M and r._plant.b0 == TRUE.b_0 and r._plant.alpha == TRUE.alpha
        assert r._K1 == [float(v) for v in identified.system().K1]
        assert r.system_digest == system_digest(identified.system())
    finally:
        r.stop()
    d = hw.Rig(key, hw.RigConfig(), log=None)
    try:                                   # unchanged by default: Table I, eq. (18)'s gain
        assert d._plant.M == jaxctcr.RigParams().M
        np.testing.assert_allclose(d._K1[0], jaxctcr.PRINTED_K[0], rtol=1e-3)
    finally:
        d.stop()
    with pytest.raises(ValueError, match="plant_params"):
        hw.RigConfig(plant_params={"M": 1.0})


def _decay_rate(t, y, start, guess):
    """The decay rate of a damped oscillation: y = a e^(sigma t) cos(omega t + phi) fitted to the
    signal after ``start`` (the faster modes gone), sigma free; ``guess`` = (sigma, omega) to start."""
    from scipy.optimize import curve_fit

    keep = t > start
    tt, yy = t[keep] - start, y[keep]

    def model(t, a, sigma, omega, phi):
        return a * np.exp(sigma * t) * np.cos(omega * t + phi)

    a0 = np.max(np.abs(yy[: max(1, yy.size // 10)]))
    best = None
    for phi in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        try:
            p, _ = curve_fit(model, tt, yy, p0=(a0, guess[0], guess[1], phi), maxfev=4000)
        except RuntimeError:
            continue
        r = np.sum((model(tt, *p) - yy) ** 2)
        if best is None or r < best[0]:
            best = (r, p)
    return best[1][1], best[1][2], np.sqrt(best[0] / yy.size) / np.max(np.abs(yy))


def test_chain_on_the_emulator_decays_at_the_predicted_rate(identified):
    """Record on the emulator -> identify -> push the pair -> the disturbance test on the emulator:
    the measured decay of the (true, not Table I) plant under the identified rig's controller is the
    rightmost root the identified model predicts. The emulator's linear plant (eq. (15), zero-order
    hold at 1 kHz, the delays in whole samples) is its own code, not the estimator's."""
    import secrets

    import jaxctcr.hw
    import jaxctcr_rig

    rig = identified.system()
    tau = (0.054, 0.048)
    key = secrets.token_bytes(32)
    live = jaxctcr_rig.Rig(key, jaxctcr_rig.RigConfig(system=rig, plant_params=TRUE, overrun_limit=5.0))
    try:
        url = f"tcp://127.0.0.1:{live.serve_tcp('127.0.0.1', 0)}"
        assert jaxctcr.hw.push_delays(url, tau, key)["applied"] == list(tau)
    finally:
        live.stop()
    # the disturbance test, off the clock: the pendulum released 0.02 rad off upright at the pushed pair
    emu = jaxctcr_rig.Rig(key, jaxctcr_rig.RigConfig(system=rig, plant_params=TRUE, plant="linear",
                                                     safe=tau, x0=(0.0, 0.02, 0.0, 0.0)))
    n = 8000
    theta = np.empty(n)
    for k in range(n):
        emu.advance(1)
        theta[k] = emu.state[1]
    t = np.arange(1, n + 1) * 1e-3
    s_dom = complex(jaxctcr.rightmost_roots(rig, np.array(tau)).roots[..., 0])
    # the fit starts from a guess 30 % off the prediction, so it cannot just return it
    sigma, omega, rel_rms = _decay_rate(t, theta, 1.5, (0.7 * s_dom.real, 1.3 * abs(s_dom.imag)))
    assert rel_rms < 0.02                                    # one damped pair is what remains
    assert s_dom.real < 0 and abs(sigma - s_dom.real) < 0.03 * abs(s_dom.real), (sigma, s_dom)
    assert abs(abs(omega) - s_dom.imag) < 0.03 * s_dom.imag, (omega, s_dom)
