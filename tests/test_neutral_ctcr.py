"""CTCR for neutral systems: the crossing-frequency bound, crossing points and
curves, NU by D-subdivision where the difference operator is strongly stable, the marks where it is
not, stability intervals along one delay, and scheduling.

Every number is checked against a reference written here in plain numpy, independent of the code
under test:

* the scalar x'(t) - c x'(t - tau) = a x(t) + b x(t - tau), |c| < 1: CE(s) = s - a - (c s + b) e^{-s tau}.
  A root s = i w needs |i w - a| = |c i w + b|, i.e. w^2 (1 - c^2) = b^2 - a^2 (one crossing frequency,
  where b^2 > a^2), and e^{-i w tau} = (i w - a) / (c i w + b), so tau_k = (theta + 2 pi k) / w with
  theta = -arg((i w - a) / (c i w + b)) mod 2 pi. RT = sgn Re(ds/dtau) with
  ds/dtau = -(dCE/dtau) / (dCE/ds) = -s (s - a) / (1 - c e^{-s tau} + tau (s - a)) at the crossing.
  At tau = 0 the root is (a + b) / (1 - c). Every root in Re s >= 0 satisfies
  |s| <= (|a| + |b|) / (1 - |c|) (|s| |1 - c e^{-s tau}| = |a + b e^{-s tau}|), so a plain argument
  principle on the rectangle [0, R] x [-R, R] counts NU;
* two delays: the same bound with D = 1 - c1 e^{-s tau1} - c2 e^{-s tau2}, |c1| + |c2| < 1, and the
  neutral argument-principle walk of jaxctcr._roots.neutral (walk_counts) as a second count;
* the crossing points: |CE(i w)| by a numpy determinant, relative to the size of its terms.

A not-strongly-stable system, E1 = E2 = 0.6 (|E1| + |E2| > 1): D = 1 - 0.6 z1 - 0.6 z2 vanishes on the
torus, so no crossing-frequency bound exists, and for tau1 = tau2 = tau the nominal essential bound is
ln(1.2) / tau > 0 (D = 1 - 1.2 e^{-s tau}).

Published example: Example 2.6 of P. Appeltans and W. Michiels, "Analysis and controller-design of
time-delay systems using TDS-CONTROL. A tutorial and manual", arXiv:2305.00341 (2023), Sect. 2.3.2:
x'(t) = x(t)/4 - x(t - tau1)/3 + (3/4) x'(t - tau1) - (1/2) x'(t - tau2), tau1 = 1, tau2 = 2 (the
equation as reproduced in tdcpy's documentation, auto_examples/09_tds_control_manual/example_2_06,
and its tests/examples.py). The manual shows (in a figure of the spectra at tau2 = 2, 2.05, 2.005)
that its exponential stability is fragile. No printed numbers of it could be read here, so the
values checked are closed forms: at tau = (1, 2), D = 1 - 0.75 z + 0.5 z^2 (z = e^{-s}) has |z| = sqrt 2,
so the nominal c_D = -ln(sqrt 2) < 0; but 0.75 + 0.5 > 1 (gamma0 = 1.25): with independent phases
the worst case 1 - 0.75 x - 0.5 x^2 = 0 (x = e^{-C_D}) gives the robust C_D = -ln((sqrt(0.75^2 + 2) - 0.75))
= 0.1616 > 0, and the nominal bound at tau2 = 2.05 (commensurate with base 0.05: 1 - 0.75 w^20 + 0.5 w^41)
is computed from numpy's roots; it lies near the robust value, as the manual's figure shows.
"""

import math

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem, NeutralSystemError
from jaxctcr._certify.neutral import walk_counts
from jaxctcr._core.system import to_quasi_polynomial


def one_delay(a, b, c):
    return DelaySystem([[a]], [[[b]]], neutral=[[[c]]])


def two_delay(a, b, c1, c2=0.0, b1=0.0):
    """x' - c1 x'(t - tau1) - c2 x'(t - tau2) = a x + b1 x(t - tau1) + b x(t - tau2)."""
    return DelaySystem([[a]], [[[b1]], [[b]]], neutral=[[[c1]], [[c2]]])


def crossing_closed_form(a, b, c, k_max=4):
    w = math.sqrt((b * b - a * a) / (1 - c * c))
    s = 1j * w
    theta = (-np.angle((s - a) / (c * s + b))) % (2 * np.pi)
    taus = [(theta + 2 * np.pi * k) / w for k in range(k_max)]
    rts = []
    for t in taus:
        ds = -s * (s - a) / (1 - c * np.exp(-s * t) + t * (s - a))
        rts.append(int(np.sign(ds.real)))
    return w, np.array(taus), np.array(rts)


def numpy_count(ce, R, samples=100_000):
    """Roots of ce in the rectangle [0, R] x [-R, R] by the argument principle (a plain phase sum)."""
    corners = [-1j * R, R - 1j * R, R + 1j * R, 1j * R, -1j * R]
    path = np.concatenate([np.linspace(p, q, samples, endpoint=False) for p, q in zip(corners[:-1], corners[1:])]
                          + [np.array([corners[0]])])
    v = ce(path)
    steps = np.angle(v[1:] / v[:-1])
    assert np.max(np.abs(steps)) < 0.5
    return round(float(np.sum(steps)) / (2 * np.pi))


A, B, C = -1.0, -2.0, 0.3          # one delay: stable at tau = 0 (root -3/0.7), b^2 > a^2: crossings


# --------------------------------------------------------------------------------------------
# The crossing-frequency bound
# --------------------------------------------------------------------------------------------

def test_omega_bound_closed_form_and_refusal():
    # one delay: min |1 - c z| on |z| = 1 is 1 - |c|; q(r) = (1 - |c|) r - (|a| + |b|)
    w = jaxctcr.omega_bound(one_delay(A, B, C))
    assert (abs(A) + abs(B)) / (1 - abs(C)) <= w <= (abs(A) + abs(B)) / (1 - abs(C)) * (1 + 2e-3)
    assert w >= crossing_closed_form(A, B, C)[0]
    # two delays: min |1 - 0.4 z1 - 0.3 z2| = 0.3 on the torus (z = 1); the proven lower bound of it is
    # within the grid's Lipschitz slack (the bound is valid, a little loose)
    w2 = jaxctcr.omega_bound(two_delay(-1.0, -2.0, 0.4, 0.3))
    assert (1.0 + 2.0) / 0.3 <= w2 <= (1.0 + 2.0) / 0.3 * 1.15
    # D = 1 - 0.6 z1 - 0.6 z2 vanishes on the torus: no bound exists
    with pytest.raises(NeutralSystemError, match="vanishes"):
        jaxctcr.omega_bound(two_delay(-1.0, -2.0, 0.6, 0.6))
    with pytest.raises(NeutralSystemError, match="method='matrix'"):
        jaxctcr.crossing_set(one_delay(A, B, C), method="matrix")


def test_torus_lower_bound_against_closed_forms():
    from jaxctcr._ctcr.neutral import torus_min_lower

    # 1 - sum_j c_j z_j with independent z_j: the phases align, min = 1 - sum |c_j| (4 delays)
    K4 = np.vstack([np.zeros(4, int), np.eye(4, dtype=int)])
    lo, _ = torus_min_lower([1, -0.2, 0.2, -0.2, -0.2], K4)
    assert lo == pytest.approx(0.2, abs=1e-12)
    lo, sampled = torus_min_lower([1, -0.3, -0.3, 0.3, -0.3], K4)
    assert lo <= 0 and sampled < 1e-12                      # 1.2 > 1: a zero on the torus, found
    # (1 - 0.3 z1)(1 - 0.2 z2): min = 0.7 * 0.8 = 0.56, where the dominance bound gives only 0.44
    lo, sampled = torus_min_lower([1, -0.3, -0.2, 0.06], [[0, 0], [1, 0], [0, 1], [1, 1]])
    assert 0.54 <= lo <= 0.56 <= sampled + 1e-12


# --------------------------------------------------------------------------------------------
# One delay: crossing points, RT, stability intervals
# --------------------------------------------------------------------------------------------

def test_one_delay_crossings_and_intervals_against_closed_form():
    sys1 = one_delay(A, B, C)
    w, taus, rts = crossing_closed_form(A, B, C)
    cs = jaxctcr.crossing_set(sys1)
    np.testing.assert_allclose(cs.intervals, [[w, w]], rtol=1e-10)
    cc = jaxctcr.crossing_curves(sys1, [(0.0, 12.0)])
    om, tau, rt, _, _ = cc.points()
    order = np.argsort(tau[:, 0])
    np.testing.assert_allclose(om[order], w, rtol=1e-10)
    np.testing.assert_allclose(tau[order, 0], taus, rtol=1e-10)
    np.testing.assert_array_equal(rt[order, 0], rts)
    assert (rts == 1).all()
    # root tendencies at the closed-form points, and Proposition 2 (RT invariant under tau -> tau + 2 pi/w)
    np.testing.assert_array_equal(jaxctcr.root_tendency(sys1, np.full(taus.size, w), taus[:, None]).rt[:, 0], rts)
    assert jaxctcr.check_proposition2(sys1, np.full(taus.size, w), taus[:, None]).consistent.all()

    si = jaxctcr.stability_intervals(sys1, (0.0, 12.0))
    np.testing.assert_allclose(si.edges[1:-1], taus, rtol=1e-10)
    assert si.delay_margin == pytest.approx(taus[0], rel=1e-10)
    assert si.stable_intervals == [(0.0, pytest.approx(taus[0], rel=1e-10))]
    assert "strongly stable" in si.strong_stability and "strong_stability" in si.to_json()
    # NU per interval: 0 at tau = 0 ((a + b)/(1 - c) < 0), then 2 per crossing (RT = +1) ...
    np.testing.assert_array_equal(si.nu, 2 * np.arange(taus.size + 1))
    # ... against a plain numpy argument principle and the neutral walk at the midpoints
    mids = 0.5 * (si.edges[:-1] + si.edges[1:])
    R = (abs(A) + abs(B)) / (1 - abs(C)) + 1.0
    ref = [numpy_count(lambda s, t=t: s - A - (C * s + B) * np.exp(-s * t), R) for t in mids]
    np.testing.assert_array_equal(si.nu, ref)
    walk = walk_counts(to_quasi_polynomial(sys1), mids[:, None], np.zeros(mids.size))
    np.testing.assert_array_equal(si.nu, walk)


def test_one_delay_not_strongly_stable_is_refused():
    with pytest.raises(NeutralSystemError, match="not strongly stable"):
        jaxctcr.stability_intervals(one_delay(A, B, -1.5), (0.0, 2.0))


# --------------------------------------------------------------------------------------------
# Two delays: NU map against two independent counts; true crossings
# --------------------------------------------------------------------------------------------

def test_two_delay_map_against_argument_principle():
    a, b, c1 = -1.0, -2.0, 0.4
    sys2 = two_delay(a, b, c1)
    g1 = np.linspace(0.05, 3.0, 6)
    g2 = np.linspace(0.05, 3.0, 6)
    # the crossing set by the triangle inequalities of |i w - a|, |c1 i w|, |b| (law of cosines):
    # sqrt(1 + w^2) + 0.4 w >= 2 and sqrt(1 + w^2) <= 0.4 w + 2
    lo = (-0.8 * 2 + math.sqrt((0.8 * 2) ** 2 + 4 * 0.84 * 3)) / (2 * 0.84)      # 0.84 w^2 + 1.6 w - 3 = 0
    hi = (1.6 + math.sqrt(1.6 ** 2 + 4 * 0.84 * 3)) / (2 * 0.84)                 # 0.84 w^2 - 1.6 w - 3 = 0
    np.testing.assert_allclose(jaxctcr.crossing_set(sys2).intervals, [[lo, hi]], rtol=1e-9)
    sm = jaxctcr.stability_map(sys2, g1, g2, validate=4)     # also against the certified spectral count
    assert sm.validation["agree"] and sm.validation["checked"] >= 4
    assert sm.strongly_stable is True and "gamma0" in sm.strong_stability and sm.gamma0 == pytest.approx(0.4)
    assert sm.nu0 == 0 and sm.nu_known.all() and sm.curves.method == "closed-form"
    assert sm.nu.max() > 0 and sm.stable.any()              # both kinds of region on the grid
    pts = np.stack(np.meshgrid(g1, g2, indexing="ij"), -1).reshape(-1, 2)
    walk = walk_counts(to_quasi_polynomial(sys2), pts, np.zeros(pts.shape[0])).reshape(sm.nu.shape)
    np.testing.assert_array_equal(sm.nu, walk)
    R = (abs(a) + abs(b)) / (1 - c1) + 1.0
    for (i, j) in [(0, 0), (2, 3), (5, 5), (4, 1)]:
        t1, t2 = g1[i], g2[j]
        ref = numpy_count(lambda s: s - a - c1 * s * np.exp(-s * t1) - b * np.exp(-s * t2), R)
        assert sm.nu[i, j] == ref
    # the curve points are imaginary roots: |CE(i w)| relative to its terms ~ 0 (numpy)
    om, tau, _, _, _ = sm.curves.points()
    s = 1j * om
    terms = np.stack([s, np.full_like(s, a), c1 * s * np.exp(-s * tau[:, 0]), b * np.exp(-s * tau[:, 1])])
    ce = terms[0] - terms[1] - terms[2] - terms[3]
    assert om.size > 100 and np.max(np.abs(ce) / np.sum(np.abs(terms), axis=0)) < 1e-10


def test_cross_terms_general_path_against_argument_principle():
    """Two states, neutral matrices on both delays (D = det(I - E1 z1 - E2 z2) has a z1 z2 term), CE not
    affine: the z-polynomial sweep and continuation. NU against the neutral walk; crossings against a
    numpy determinant."""
    A0 = np.array([[0, 1.0], [-2, -1.5]])
    Ad = np.array([[[0, 0], [0.5, -1.2]], [[0, 0], [-0.3, 0.9]]])
    E = np.array([[[0, 0], [0, 0.3]], [[0.1, 0], [0, -0.2]]])
    sys2 = DelaySystem(A0, Ad, neutral=E)
    g = np.linspace(0.0, 4.0, 5)
    sm = jaxctcr.stability_map(sys2, g, g)
    assert sm.strongly_stable is True and sm.curves.method == "general"
    pts = np.maximum(np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2), 1e-3)
    walk = walk_counts(to_quasi_polynomial(sys2), pts, np.zeros(pts.shape[0])).reshape(sm.nu.shape)
    np.testing.assert_array_equal(sm.nu, walk)
    assert sm.nu.max() == 2 and (sm.nu == 0).any()
    om, tau, _, _, _ = sm.curves.points()
    res = []
    for w, t in zip(om, tau):
        s = 1j * w
        z = np.exp(-s * t)
        M = s * (np.eye(2) - E[0] * z[0] - E[1] * z[1]) - A0 - Ad[0] * z[0] - Ad[1] * z[1]
        scale = np.linalg.norm(s * np.eye(2)) * np.linalg.norm(M) + 1.0
        res.append(abs(np.linalg.det(M)) / scale)
    assert om.size > 100 and max(res) < 1e-10


# --------------------------------------------------------------------------------------------
# Where strong stability fails: marked, not counted
# --------------------------------------------------------------------------------------------

def test_not_strongly_stable_map_is_marked(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys2 = two_delay(-1.0, -2.0, 0.6, 0.6)
    g = np.array([0.2, 0.5, 1.0])
    sm = jaxctcr.stability_map(sys2, g, g)
    assert sm.strongly_stable is False and "gamma0" in sm.strong_stability and sm.gamma0 == pytest.approx(1.2)
    assert (sm.nu == -1).all() and not sm.stable.any() and not sm.nu_known.any()
    assert sm.nu_infinite.all() and sm.curves.curves == [] and "vanishes" in sm.curves.settings["skipped"]
    # on the diagonal D = 1 - 1.2 e^{-s tau}: C_D = ln(1.2) / tau (nominal and robust)
    np.testing.assert_allclose(np.diag(sm.essential_spectrum_nominal), np.log(1.2) / g, rtol=1e-9)
    np.testing.assert_allclose(np.diag(sm.essential_spectrum_bound), np.log(1.2) / g, rtol=1e-6)
    out = sm.plot()
    assert out["not_strongly_stable"] is not None and out["nu_infinite"] is not None
    plt.close("all")
    import h5py
    with h5py.File(tmp_path / "s.h5", "w") as fh:
        jaxctcr.write_stability(fh, sm)
    with h5py.File(tmp_path / "s.h5", "r") as fh:
        back = jaxctcr.read_stability(fh)
    assert back.strongly_stable is False and (back.nu == -1).all()
    np.testing.assert_array_equal(back.nu_infinite, sm.nu_infinite)
    assert sm.nu_infinite_nominal.all()
    np.testing.assert_array_equal(back.nu_infinite_nominal, sm.nu_infinite_nominal)
    np.testing.assert_array_equal(back.essential_spectrum_bound, sm.essential_spectrum_bound)


def test_tds_control_example_2_6_nominally_stable_operator_not_strongly_stable():
    """TDS-CONTROL manual Example 2.6 (see the module docstring): c_D(1, 2) = -ln(sqrt 2) < 0, yet the map
    refuses to count NU from zero delay, because 0.75 + 0.5 > 1 (gamma0 = 1.25)."""
    sys2 = DelaySystem([[0.25]], [[[-1.0 / 3]], [[0.0]]], neutral=[[[0.75]], [[-0.5]]])
    ess = jaxctcr.essential_spectrum_bound(sys2, [[1.0, 2.0], [1.0, 2.05]])
    assert ess.nominal[0] == pytest.approx(-math.log(math.sqrt(2.0)), rel=1e-9)
    assert ess.gamma0 == pytest.approx(1.25, rel=1e-6)
    assert ess.bound[0] == pytest.approx(-math.log(math.sqrt(0.75 ** 2 + 2.0) - 0.75), rel=1e-6)
    c = np.zeros(42)
    c[[0, 20, 41]] = 1.0, -0.75, 0.5
    nominal_205 = float(np.max(-np.log(np.abs(np.roots(c[::-1]))))) / 0.05
    assert ess.nominal[1] == pytest.approx(nominal_205, rel=1e-9) and nominal_205 > 0
    assert (ess.bound >= 0).all() and not ess.strongly_stable.any()
    sm = jaxctcr.stability_map(sys2, [0.5, 1.0], [1.0, 2.0])
    assert sm.strongly_stable is False and (sm.nu == -1).all()
    assert sm.essential_spectrum_nominal[1, 1] == pytest.approx(-math.log(math.sqrt(2.0)), rel=1e-9)
    assert sm.nu_infinite[1, 1]          # robust C_D >= 0: infinitely many roots under small delay changes
    assert not sm.nu_infinite_nominal[1, 1]     # but not at exactly (1, 2): c_D = -ln(sqrt 2) there


# --------------------------------------------------------------------------------------------
# Scheduling
# --------------------------------------------------------------------------------------------

def test_schedule_neutral_gamma_from_certified_roots():
    sys2 = two_delay(-1.0, -2.0, 0.4)
    r = jaxctcr.schedule(sys2, [0.1, 0.1], [(0.1, 1.5), (0.1, 1.5)], grid=5)
    rr = jaxctcr.rightmost_roots(sys2, r.tau[None], count=2)
    assert rr.verified[0] and rr.rightmost_attained[0] and not rr.nu_infinite[0]
    assert r.rightmost == pytest.approx(complex(rr.rightmost[0]), rel=1e-9)
    assert r.rightmost.real < 0 and r.gamma == pytest.approx(-1.0 / r.rightmost.real)


def test_schedule_neutral_points_without_rightmost_root_are_infeasible():
    from jaxctcr._schedule.engine import _Engine
    from jaxctcr._schedule.schedule import ScheduleError

    eng = _Engine(one_delay(-1.0, 0.5, -1.5))                # C_D = ln(1.5) / tau > 0
    roots, ver = eng.roots(np.array([[0.5], [1.0]]))
    assert ver.all() and np.isposinf(roots[:, 0].real).all() and np.isnan(roots[:, 1:]).all()
    with pytest.raises(ScheduleError, match="no stable point"):
        jaxctcr.schedule(two_delay(-1.0, -2.0, 0.6, 0.6), [0.1, 0.1], [(0.1, 0.5), (0.1, 0.5)], grid=3)


def test_neutral_map_with_an_absent_delay_keeps_its_strong_stability_marks():
    """x'(t) - 0.3 x'(t - tau1) = -x(t) - 1.5 x(t - tau1), tau2 absent: strongly stable (|0.3| < 1),
    stable at zero delay, a pair crosses at s = i w with |1 + i w| = |1.5 - 0.3 i w|, i.e.
    w^2 = 1.25 / 0.91, at the first tau1 with e^{-i w tau1} = -(1 + i w) / (1.5 - 0.3 i w)."""
    s = DelaySystem([[-1.0]], [[[-1.5]], [[0.0]]], neutral=[[[0.3]], [[0.0]]])
    w = np.sqrt(1.25 / 0.91)
    z = -(1 + 1j * w) / (1.5 - 0.3j * w)
    tau_c = (-np.angle(z)) % (2 * np.pi) / w
    g1, g2 = np.linspace(0, 4, 9), np.linspace(0, 1, 3)
    sm = jaxctcr.stability_map(s, g1, g2)
    assert sm.strongly_stable and "0.3 < 1" in sm.strong_stability
    expect = np.where(g1 < tau_c, 0, 2)[:, None] * np.ones((1, g2.size), dtype=int)
    assert np.array_equal(sm.nu, expect), (tau_c, sm.nu)
