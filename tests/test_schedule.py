"""Delay scheduling: schedule(), decay_gradient(), ScheduleResult, the schedule CLI verb.

References:
* the paper, Section IV-B: Re(s_dom) = -2.75 at T1 = (7, 7) ms and -3 at T2 = (54, 48) ms, so adding
  delay to the inherent 7 ms improves the decay (T2 better than T1);
* x' = -k x(t - tau) (Lambert W: s = W(-k tau) / tau): the rightmost root is leftmost at
  k tau = 1/e, where it is the double root s = -1/tau = -k e (the branch point W = -1);
* independent evaluations: a dense grid of :func:`jaxctcr.dominant_map`, the argument-principle count
  :func:`jaxctcr.count_right_roots`, numpy.linalg.det of the characteristic matrix (conftest).
"""

import json
import math

import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli
from jaxctcr._schedule.margin import _spectral_margin
from jaxctcr._schedule.engine import _Engine
from jaxctcr._schedule.gradient import decay_gradient
from jaxctcr._schedule.schedule import SampledModelUnavailable, ScheduleError, SnapError, schedule

from conftest import det_characteristic

T1, T2 = jaxctcr.T1, jaxctcr.T2
WINDOW = jaxctcr.PAPER_WINDOW
#: a window around the decay optimum (fast: for snapping, the sampled model and the CLI)
SMALL = ((0.0, 0.040), (0.0, 0.030))


@pytest.fixture(scope="module")
def decay(rig):
    return schedule(rig, T1, WINDOW)


@pytest.fixture(scope="module")
def robust(rig):
    return schedule(rig, T1, WINDOW, objective="robust", uncertainty=(2e-3, 2e-3))


def _re(system, taus):
    return jaxctcr.rightmost_roots(system, np.asarray(taus, dtype=float)).roots[..., 0].real


# ------------------------------------------------------------------------------------------------
# decay
# ------------------------------------------------------------------------------------------------

def test_decay_is_admissible_stable_and_certified(rig, decay):
    tau = decay.tau
    assert np.all(tau >= np.asarray(T1)) and np.all(tau <= np.array(WINDOW)[:, 1])
    assert decay.rightmost.real < 0 and decay.stable
    assert decay.gamma == pytest.approx(-1.0 / decay.rightmost.real)
    # independent: no root right of the imaginary axis (argument principle), and s_dom is a root of
    # det(sI - A0 - sum_j A_j e^{-s tau_j}) by numpy
    assert int(jaxctcr.count_right_roots(rig, tau, 0.0)) == 0
    s = decay.rightmost
    scale = abs(np.linalg.det(s * np.eye(4)))
    assert abs(det_characteristic(rig, s, tau)) < 1e-9 * scale
    # nothing right of s_dom; just left of it lie the two pairs that share Re(s_dom) (4 roots)
    assert int(jaxctcr.count_right_roots(rig, tau, s.real + 0.05)) == 0
    assert int(jaxctcr.count_right_roots(rig, tau, s.real - 0.05)) == 4


def test_paper_ordering_T2_beats_T1_and_schedule_beats_both(rig, decay):
    re1, re2 = _re(rig, [T1, T2])
    assert re1 == pytest.approx(-2.75, abs=0.02)     # paper: -2.75
    assert re2 == pytest.approx(-3.0, abs=0.03)      # paper: -3
    assert re2 < re1
    assert decay.rightmost.real < re2 < re1
    # the schedule from the inherent (7, 7) ms: measured (29.73, 7) ms, Re(s_dom) = -3.2054 1/s
    assert decay.rightmost.real == pytest.approx(-3.2054, abs=2e-3)
    np.testing.assert_allclose(decay.tau, [0.02973, 0.007], atol=5e-5)


def test_decay_is_at_least_as_good_as_every_point_of_a_fine_grid(rig, decay):
    # independent dense grids: 2 ms over the admissible part of the window where the stable band
    # lies (beyond it Re(s_dom) > -2.6), and 0.1 ms around the optimum (its tau2 = 7 ms edge included)
    fine = jaxctcr.dominant_map(rig, np.arange(7, 101, 2) * 1e-3, np.arange(7, 96, 2) * 1e-3,
                                mode="robust", progress=False)
    zoom = jaxctcr.dominant_map(rig, np.linspace(0.027, 0.032, 51), np.linspace(0.007, 0.008, 11),
                                mode="robust", progress=False)
    best = min(np.nanmin(fine.rightmost.real), np.nanmin(zoom.rightmost.real))
    assert decay.rightmost.real <= best + 1e-9
    # and the grid cannot be far better than the optimiser found: the optimum is resolved
    assert best - decay.rightmost.real < 5e-3


def test_decay_optimum_is_a_nonsmooth_kink_and_said_so(rig, decay):
    # at the optimum the slow pair (about 1 rad/s) and a fast pair (about 176 rad/s) share Re(s_dom)
    assert decay.nonsmooth
    assert len(decay.active_roots) == 2
    re = np.real(decay.active_roots)
    assert abs(re[0] - re[1]) < 1e-8
    im = np.sort(np.abs(np.imag(decay.active_roots)))
    assert im[0] < 2 and 150 < im[1] < 200
    assert decay.active_bounds.tolist() == [0, -1]      # tau2 sits on its inherent value
    assert decay.stationarity < 1e-6
    assert any("non-smooth" in n for n in decay.notes)
    # independent check of the kink: Re(s_dom) rises on both sides along tau1 (a V, not a slope)
    h = 2e-5
    left, mid, right = _re(rig, [decay.tau - [h, 0], decay.tau, decay.tau + [h, 0]])
    assert left > mid + 1e-4 and right > mid + 1e-4
    # and rises when delay is added to tau2 (the only admissible direction)
    assert _re(rig, decay.tau + [0, h]) > mid


def _lumped(k=100.0):
    """CE = s + k e^{-s (tau1 + tau2)}: x' = -k x(t - h), h = tau1 + tau2 (stable iff k h < pi/2)."""
    return jaxctcr.QuasiPolynomial([[0, 0], [1, 1]], [[1.0, 0.0], [k]])


def test_lambert_w_reference_optimum_at_a_double_root():
    # Re(s_dom) is least at k h = 1/e, where s = -k e is a double root (W(-1/e) = -1)
    k = 100.0
    res = schedule(_lumped(k), (0.002, 0.0), ((0.0, 0.01), (0.0, 0.001)), grid=30)
    assert res.tau.sum() == pytest.approx(1 / (k * math.e), rel=1e-3)
    assert res.rightmost.real == pytest.approx(-k * math.e, rel=1e-3)
    assert res.tau[0] >= 0.002
    assert any("multiple root" in n for n in res.notes)
    # the crossing line k h = pi/2 is at L-inf distance (pi/(2k) - h)/2 (both delays move)
    assert res.margin_method == "crossing-curves"
    assert res.margin == pytest.approx((math.pi / (2 * k) - res.tau.sum()) / 2, abs=1e-7)


# ------------------------------------------------------------------------------------------------
# gradient
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("tau", [T1, T2, (0.030, 0.020), (0.090, 0.010)])
def test_gradient_matches_finite_differences(rig, tau):
    g = decay_gradient(rig, tau)
    assert not g.nonsmooth and not g.multiple
    h = 1e-6
    fd = []
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        plus, minus = _re(rig, [np.add(tau, e), np.subtract(tau, e)])
        fd.append((plus - minus) / (2 * h))
    np.testing.assert_allclose(g.gradient, fd, rtol=1e-5, atol=1e-3)
    assert g.rightmost == pytest.approx(jaxctcr.rightmost_roots(rig, tau).roots[0], abs=1e-10)


def test_gradient_reports_a_tie(rig, decay):
    g = decay_gradient(rig, decay.tau, tie=1e-6)
    assert g.nonsmooth


# ------------------------------------------------------------------------------------------------
# robust
# ------------------------------------------------------------------------------------------------

def test_robust_box_lies_in_one_pocket(rig, robust):
    d = robust.uncertainty
    np.testing.assert_array_equal(d, [2e-3, 2e-3])
    assert np.all(robust.tau >= np.asarray(T1))
    lo, hi = np.maximum(robust.tau - d, 0.0), robust.tau + d
    g1, g2 = np.linspace(lo[0], hi[0], 21), np.linspace(lo[1], hi[1], 21)
    pts = np.stack(np.meshgrid(g1, g2, indexing="ij"), -1)
    # NU = 0 over the box by the argument principle ...
    assert np.all(jaxctcr.count_right_roots(rig, pts, 0.0) == 0)
    # ... and by the CTCR NU map (D-subdivision over the crossing curves)
    from jaxctcr._ctcr.regions import stability_map
    smap = stability_map(rig, g1, g2)
    assert np.all(smap.nu == 0)
    # the reported worst case is not optimistic: no grid point of the box is worse
    dense = _re(rig, pts)
    assert robust.worst_case_re >= dense.max() - 1e-6
    assert robust.worst_case_re < 0
    assert robust.rightmost.real <= robust.worst_case_re
    # the box is clear of every crossing curve
    assert robust.margin > 2e-3 and robust.box_margin > 1
    assert robust.box_check["nu_max"] == 0


def test_robust_point_differs_from_the_fragile_decay_optimum(rig, decay, robust):
    # the decay optimum sits 0.74 ms from a crossing curve: +/- 2 ms around it reaches instability
    assert decay.margin < 1e-3
    box = decay.tau + np.array([[0, 2e-3], [2e-3, 2e-3], [-2e-3, 2e-3]])
    assert np.max(jaxctcr.count_right_roots(rig, box, 0.0)) > 0
    # measured: (22.49, 7) ms, worst case -3.0244 1/s over the box, nominal -3.0984 1/s
    assert robust.worst_case_re == pytest.approx(-3.0244, abs=5e-3)
    assert robust.worst_case_re < _re(rig, T2)    # still better than the paper's T2 nominally is


def test_margin_agrees_with_the_spectral_fallback(rig, decay):
    # two independent measures of the L-inf distance to the nearest crossing curve
    assert decay.margin_method == "crossing-curves"
    eng = _Engine(rig)
    with jaxctcr.x64():
        m_rays, _ = _spectral_margin(eng, decay.tau, reach=0.05)
    assert m_rays == pytest.approx(decay.margin, abs=2e-7)
    # the nearest curve point is at that distance, and Re(s_dom) is about 0 there
    assert np.max(np.abs(decay.margin_point - decay.tau)) == pytest.approx(decay.margin, rel=1e-9)
    assert abs(_re(rig, decay.margin_point)) < 1e-2


# ------------------------------------------------------------------------------------------------
# snapping, sampled model
# ------------------------------------------------------------------------------------------------

def test_snapping_keeps_stability_on_the_sample_grid(rig):
    res = schedule(rig, T1, SMALL, step=1e-3, grid=30)
    ms = res.tau * 1e3
    np.testing.assert_allclose(ms, np.round(ms), atol=1e-9)
    assert np.all(res.tau >= np.asarray(T1)) and res.stable
    assert int(jaxctcr.count_right_roots(rig, res.tau, 0.0)) == 0
    # the best grid point near the continuous optimum (29.73, 7) ms, evaluated independently
    near = np.array([[a, b] for a in range(27, 33) for b in range(7, 10)]) * 1e-3
    re = _re(rig, near)
    re = np.where(re < 0, re, np.inf)
    np.testing.assert_allclose(res.tau, near[np.argmin(re)], atol=1e-12)
    assert res.rightmost.real == pytest.approx(re.min(), abs=1e-9)


def test_snapping_says_when_it_cannot():
    # stable only for tau1 + tau2 < 15.7 ms; the window's only 4 ms grid point is (16, 0) ms
    with pytest.raises(SnapError, match="finer step") as info:
        schedule(_lumped(), (0.015, 0.0), ((0.015, 0.0165), (0.0, 0.0005)), step=0.004, grid=20)
    assert info.value.result is not None and info.value.result.stable


def test_sampled_model_reselects_on_the_digital_loop(rig):
    try:
        from jaxctcr._schedule.sampled import sampled_spectral_radius
    except ImportError:
        with pytest.raises(SampledModelUnavailable, match="sampled"):
            schedule(rig, T1, SMALL, model="sampled", grid=30)
        return
    res = schedule(rig, T1, SMALL, model="sampled", grid=30)
    assert res.step == pytest.approx(1e-3)
    ms = res.tau * 1e3
    np.testing.assert_allclose(ms, np.round(ms), atol=1e-9)
    ref = sampled_spectral_radius(res.tau[None], rig=rig)
    assert res.sampled_rate == pytest.approx(float(ref.rate[0]), abs=1e-9)
    assert ref.stable[0] and res.stable
    # the continuous optimum (29.73, 7) ms snaps to points where the 1 kHz loop is slow
    # (measured -0.81 at (30, 7) ms); the re-selection does much better
    slow = sampled_spectral_radius(np.array([[0.029, 0.007], [0.030, 0.007]]), rig=rig).rate
    assert res.sampled_rate < np.min(slow) - 1.0
    assert slow[1] == pytest.approx(-0.81, abs=0.01)


def test_sampled_model_needs_the_rig():
    with pytest.raises(SampledModelUnavailable, match="model='continuous'"):
        schedule(_lumped(), (0.0, 0.0), ((0.0, 0.01), (0.0, 0.002)), model="sampled")


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(inherent=(0.2, 0.007)), "outside its window"),
    (dict(inherent=(-0.001, 0.007)), "negative"),
    (dict(inherent=(math.nan, 0.007)), "NaN"),
    (dict(inherent=(0.007,)), "one delay per tau_j"),
    (dict(window=((0.0, 0.18), (0.17, 0.0))), "empty"),
    (dict(window=((0.0, 0.18), (-0.01, 0.17))), "negative"),
    (dict(window=((0.0, math.nan), (0.0, 0.17))), "finite"),
    (dict(window=((0.0, 0.18),)), r"\(lo, hi\) pairs"),
    (dict(objective="robust", uncertainty=(-1e-3, 1e-3)), ">= 0"),
    (dict(objective="robust", uncertainty=(math.nan, 1e-3)), "NaN"),
    (dict(objective="robust"), "needs uncertainty"),
    (dict(uncertainty=(1e-3, 1e-3)), "objective='robust'"),
    (dict(objective="fastest"), "objective must be one of"),
    (dict(model="digital"), "model must be one of"),
    (dict(step=0.0), "positive number of seconds"),
    (dict(step=math.nan), "positive number of seconds"),
    (dict(step=0.5), "finer step"),
])
def test_bad_input_names_the_fix(rig, kwargs, match):
    args = dict(inherent=T1, window=WINDOW)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        schedule(rig, **args)


def test_no_stable_admissible_point_is_an_error():
    # unstable for every tau1 + tau2 > 15.7 ms
    with pytest.raises(ScheduleError, match="no stable point"):
        schedule(_lumped(), (0.02, 0.0), ((0.0, 0.03), (0.0, 0.001)), grid=10)


def test_robust_box_too_large_is_an_error(rig):
    with pytest.raises(ScheduleError, match="reduce the uncertainty"):
        schedule(rig, T1, SMALL, objective="robust", uncertainty=(0.02, 0.02), grid=20)


# ------------------------------------------------------------------------------------------------
# result object: JSON, plot; CLI
# ------------------------------------------------------------------------------------------------

def test_json_and_plot(robust):
    out = robust.to_json()
    # the contract's keys (more may follow: the grouped views and the notes)
    assert set(out) >= {"tau", "rightmost", "gamma", "margin", "worst_case_re"}
    assert out["robustness"]["margin"] == robust.margin and out["notes"] == list(robust.notes)
    assert out["settings"]["uncertainty"] == pytest.approx(robust.uncertainty.tolist())
    assert out["optimality"]["continuous_tau"] == pytest.approx(robust.continuous_tau.tolist())
    assert out["search"]["pockets"] == robust.pockets
    json.dumps(out, allow_nan=False)
    assert out["tau"] == pytest.approx(robust.tau.tolist())
    assert out["gamma"] == pytest.approx(-1 / out["rightmost"]["re"])
    h = robust.plot()
    (star,) = h["chosen"]
    np.testing.assert_allclose(np.ravel(star.get_data()), robust.tau * 1e3)
    assert h["box"].get_width() == pytest.approx(4.0) and h["box"].get_height() == pytest.approx(4.0)
    assert h["box"].get_x() == pytest.approx(robust.tau[0] * 1e3 - 2.0)
    assert h["admissible"].get_x() == pytest.approx(7.0) and h["admissible"].get_y() == pytest.approx(7.0)
    assert h["admissible"].get_width() == pytest.approx(173.0)


def test_cli_schedule_json(capsys):
    rc = cli.main(["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0:0.04", "0:0.03",
                   "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"tau", "rightmost", "gamma", "margin"} and "worst_case_re" not in out
    assert out["tau"] == pytest.approx([0.02973, 0.007], abs=5e-5)
    assert out["rightmost"]["re"] == pytest.approx(-3.2054, abs=2e-3)



def test_cli_uncertainty_selects_robust(capsys, monkeypatch, robust):
    import jaxctcr._schedule.schedule as sched
    seen = {}

    def fake(system, inherent, window, **kwargs):
        seen.update(kwargs, inherent=inherent, window=window)
        return robust

    monkeypatch.setattr(sched, "schedule", fake)
    rc = cli.main(["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0:0.18", "0:0.17",
                   "--uncertainty", "0.002", "0.002", "--step", "0.001", "--model", "sampled", "--json"])
    assert rc == 0
    assert seen["objective"] == "robust" and seen["uncertainty"] == [0.002, 0.002]
    assert seen["step"] == 0.001 and seen["model"] == "sampled"
    assert seen["window"] == [(0.0, 0.18), (0.0, 0.17)] and seen["inherent"] == [0.007, 0.007]
    out = json.loads(capsys.readouterr().out)
    assert out == json.loads(json.dumps(robust.to_json()))
    assert set(out) >= {"tau", "rightmost", "gamma", "margin", "worst_case_re"}


def test_cli_schedule_bad_input(capsys):
    rc = cli.main(["schedule", "cart-pendulum", "--inherent", "0.2", "0.007", "--window", "0:0.18", "0:0.17"])
    assert rc == 2
    assert "outside its window" in capsys.readouterr().err
    rc = cli.main(["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0-0.18", "0:0.17"])
    assert rc == 2
    assert "LO:HI" in capsys.readouterr().err
    rc = cli.main(["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0:0.18", "0:0.17",
                   "--uncertainty", "-0.001", "0.001"])
    assert rc == 2
    assert ">= 0" in capsys.readouterr().err


@pytest.mark.slow
def test_schedule_on_the_matrix_path_equals_the_expansion_path():
    """A state-space system past MATRIX_MIN_STATES (the platoon, N = 4, n = 8) schedules on the
    matrix path (det Delta by LU, no expansion; the engine sends its points unpadded there): the
    same delay and the same certified Re(s_dom) as the same system given as its expanded
    quasi-polynomial (the second method)."""
    from jaxctcr._charfun import matrix as _matrix
    from jaxctcr._core.system import as_linear_dde, to_quasi_polynomial

    plat = jaxctcr.platoon(4)
    assert _matrix.uses_matrix_path(as_linear_dde(plat))
    kw = dict(inherent=(0.1, 0.1), window=[(0.1, 0.5), (0.1, 0.5)], step=0.01, grid=8, starts=1)
    a = jaxctcr.schedule(plat, **kw)
    b = jaxctcr.schedule(to_quasi_polynomial(jaxctcr.platoon(4)), **kw)
    np.testing.assert_allclose(a.tau, b.tau, atol=1e-12)
    assert abs(a.rightmost.real - b.rightmost.real) < 1e-9 and a.rightmost.real < 0


def test_nonsmooth_note_lists_only_the_tied_roots():
    # a local model whose active tolerance (2 |grad| radius) takes in a root far below the tie: the
    # note, nonsmooth and active_roots name only the two pieces that share the worst real part
    from jaxctcr._schedule.local import _Model
    from jaxctcr._schedule.schedule import _optimum
    roots = np.array([-2.2518321 + 0.0016j, -2.2518319 + 0.0j, -5.83607 + 0.0j])
    grads = np.array([[40.0, -3.0], [-25.0, 8.0], [90.0, 60.0]])
    mdl = _Model(tau=np.array([0.03, 0.02]), value=-2.2518319, values=roots.real, grads=grads, roots=roots,
                 offsets=np.zeros((3, 2)), verified=True, worst=np.array([0.03, 0.02]))
    opt = _optimum({"model": mdl, "radius": 0.05}, "decay", np.zeros(2), np.ones(2), 1e-6)
    assert opt.nonsmooth
    np.testing.assert_array_equal(np.sort(opt.active_roots.real), np.sort(roots[:2].real))
    note = next(n for n in opt.notes if n.startswith("non-smooth"))
    assert "2 roots share the worst real part" in note and "-5.83607" not in note
