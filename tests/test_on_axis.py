"""NU is certified only by a count on the right line; roots on the imaginary axis give `on-axis`.

References (closed forms): s + e^{-s tau} has its only roots on the axis at s = +-i for
tau = pi/2 + 2 k pi and is stable for tau < pi/2 (Hayes), so (s + e^{-s tau})^2 - the same as
det(sI - A1 e^{-s tau}) for the Jordan block A1 = -[[1, 1], [0, 1]] - has NU = 0 below pi/2 and
two double roots +-i on the axis at pi/2 (NU = 4 just above); fl(pi/2) lies 6e-17 below pi/2, no
float64 count can separate a double root that close (nor at 1e-9: its Newton accuracy is ~1e-8),
so at all three the honest answer is `on-axis` with the strip's counts 4 and 0. The rig with
tau2 = 0 has one delay: CE = p0(s) + p1(s) e^{-s tau1}, and its crossing is where
|p0(i w)| = |p1(i w)| (a polynomial in w) with e^{-i w tau} = -p0/p1 there.
"""

import re
import warnings

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem, QuasiPolynomial
from jaxctcr._roots import axis as _axis
from jaxctcr._core.errors import REASON_CODES, reason_codes

JORDAN = DelaySystem(np.zeros((2, 2)), [-np.array([[1.0, 1.0], [0.0, 1.0]])])
SQUARE = QuasiPolynomial([[0], [1], [2]], [[1.0, 0.0, 0.0], [2.0, 0.0], [1.0]])   # (s + e^{-s tau})^2
HALF_PI = np.pi / 2                                                                 # fl(pi/2) < pi/2


def _strip(diag):
    """(roots in the strip, count right of it, count right of its left edge) of an on-axis diagnosis."""
    m = re.match(r"on-axis: (\d+) roots in the strip .*?\((\d+) right of Re s = \S+, (\d+) right of", diag)
    assert m, diag
    return int(m.group(1)), int(m.group(3)), int(m.group(2))


def _roots(system, tau, count=2):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return jaxctcr.rightmost_roots(system, np.atleast_2d(tau), count=count)


@pytest.mark.parametrize("system", [JORDAN, SQUARE], ids=["jordan", "quasi-polynomial"])
@pytest.mark.parametrize("tau", [HALF_PI - 1e-9, HALF_PI, HALF_PI + 1e-9])
def test_double_root_on_the_axis_is_on_axis(system, tau):
    r = _roots(system, [tau])
    # the true NU is 0 (below pi/2) or 4 (above); a count cannot tell at 1e-9: never certified
    assert not r.verified[0] and not r.stable[0] and np.isnan(r.nu[0]) and np.isnan(r.roots[0]).all()
    assert r.diagnosis[0].startswith("on-axis:")
    assert _strip(r.diagnosis[0]) == (4, 0, 4)            # the two double roots +-i, nothing right
    assert abs(r.candidates[0, 0] - 1j) < 1e-6
    assert reason_codes(r.diagnosis)[0] == REASON_CODES["on-axis"] == 9


@pytest.mark.parametrize("system", [JORDAN, SQUARE], ids=["jordan", "quasi-polynomial"])
def test_double_root_away_from_the_axis_is_certified(system):
    r = _roots(system, [[1.0], [2.0]])
    assert r.verified.all()
    assert list(r.nu) == [0.0, 4.0]                      # Hayes: one crossing of each factor at pi/2
    assert list(r.stable) == [True, False]


def _rig_crossing():
    rig = jaxctcr.cart_pendulum()
    A0 = rig.A - np.outer(rig.B, rig.K2)                 # tau2 = 0
    p0 = np.poly(A0)
    p1 = np.trim_zeros(np.poly(A0 - np.outer(rig.B, rig.K1)) - p0, "f")

    def on_axis(p):                                       # |p(i w)|^2 as a polynomial in w
        n = len(p) - 1
        c = np.array([p[k] * 1j ** (n - k) for k in range(n + 1)])
        return np.polymul(c, np.conj(c)).real

    ws = [w.real for w in np.roots(np.polysub(on_axis(p0), on_axis(p1))) if abs(w.imag) < 1e-9 and w.real > 0]
    assert len(ws) == 1
    w = ws[0]
    tau = np.mod(-np.angle(-np.polyval(p0, 1j * w) / np.polyval(p1, 1j * w)), 2 * np.pi) / w
    return rig, w, tau


def test_a_point_on_a_crossing_curve_is_on_axis():
    rig, w, tau = _rig_crossing()
    r = _roots(rig, [[tau, 0.0], [tau - 1e-3, 0.0], [tau + 1e-3, 0.0]])
    assert not r.verified[0] and not r.stable[0] and r.diagnosis[0].startswith("on-axis:")
    assert abs(r.candidates[0, 0].imag - w) < 1e-6 and abs(r.candidates[0, 0].real) < 1e-9
    n_strip, lo, hi = _strip(r.diagnosis[0])
    assert n_strip == 2                                   # the crossing pair +-i w
    assert r.verified[1:].all()
    assert (r.nu[1], r.nu[2]) == (lo, hi)                 # the sides' NU are the strip's two counts
    assert hi == lo + 2


def test_the_certified_grid_sends_a_crossing_point_to_the_axis_rule():
    rig, _, tau = _rig_crossing()
    t1 = tau + 1e-3 * np.arange(-2, 3)
    t2 = np.array([0.0, 1e-3, 2e-3, 3e-3, 4e-3])
    pts = np.stack(np.meshgrid(t1, t2, indexing="ij"), axis=-1)
    g = jaxctcr.fast_rightmost_grid(rig, pts, mode="certified", progress=False)
    assert not g.verified[2, 0] and g.diagnosis[2, 0].startswith("on-axis:")
    assert np.isnan(g.nu[2, 0])
    ok = np.ones(pts.shape[:2], bool)
    ok[2, 0] = False
    ref = _roots(rig, pts[ok], count=4)
    assert g.verified[ok].all() and ref.verified.all()
    np.testing.assert_array_equal(g.nu[ok], ref.nu)


def test_root_radii_and_the_grid_trigger():
    roots = np.array([[1e-10 + 5j, -1.0 + 0j], [-1e-3 + 2j, np.nan + 0j]])
    rad = _axis.root_radii(roots, np.array([[False, False], [True, False]]),
                           np.array([[1e-16, 1e-16], [1e-16, np.nan]]))
    # simple: backward error (floored at 1e-15) / MULTIPLE_TOL x max(1, |r|); multiple: 1e-4 x max(1, |r|)
    np.testing.assert_allclose(rad[0], [1e-15 / 1e-6 * 5.0, 1e-9])
    np.testing.assert_allclose(rad[1, 0], 1e-4 * abs(roots[1, 0]))
    assert np.isnan(rad[1, 1])
    assert list(_axis.near_axis(roots, rad)) == [True, False]   # 1e-10 < 5e-9; 1e-3 > 2.2e-4
    from jaxctcr._maps.grid_kernels import _grid_near_axis
    tracked = np.array([[1e-7 + 5j, -1.0 + 0j], [2e-5 + 1j, 2e-5 + 1.00001j], [1e-3 + 1j, -2 + 0j]])
    assert list(_grid_near_axis(tracked)) == [True, True, False]   # the second: a cluster


def test_neutral_driver_tries_lines_above_the_floor():
    # a two-state neutral system whose walk on the floor C_D + margin fails (mu not provably > 0)
    A0 = np.array([[0.775, 0.194], [-1.631, -1.195]])
    A1 = np.array([[0.442, 0.34], [-0.32, -0.001]])
    A2 = np.array([[0.223, 0.234], [0.438, 0.128]])
    E1 = np.array([[-0.028, -0.078], [0.317, -0.675]])
    E2 = np.array([[-0.042, 0.01], [-0.428, 0.1]])
    sysn = DelaySystem(A0, [A1, A2], neutral=[E1, E2])
    taus = np.array([[0.7, 1.3]])
    r = _roots(sysn, taus)
    assert r.verified[0], r.diagnosis[0]
    floor = r.essential_spectrum_bound[0]
    assert r.certificate_line[0] > floor
    # the roots are zeros of det(s (I - E1 e^{-s t1} - E2 e^{-s t2}) - A0 - A1 e^{-s t1} - A2 e^{-s t2})
    for s in r.roots[0][np.isfinite(r.roots[0])]:
        e1, e2 = np.exp(-s * taus[0])
        M = s * (np.eye(2) - E1 * e1 - E2 * e2) - A0 - A1 * e1 - A2 * e2
        assert abs(np.linalg.det(M)) < 1e-9 * (1 + abs(s)) ** 2
    # NU against the count on Re s = 0 and the roots right of 0 against the count on a line near 0
    assert r.nu[0] == jaxctcr.count_right_roots(sysn, taus, 0.0)[0] == 1
    assert r.roots[0, 0].real > 0


def test_on_axis_in_the_map_file(tmp_path):
    import h5py
    import json
    rig, _, tau = _rig_crossing()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        d = jaxctcr.dominant_map(rig, [tau, tau + 1e-3], [0.0, 1e-3], progress=False)
    assert d.diagnosis[0, 0].startswith("on-axis:") and not d.stable[0, 0] and np.isnan(d.nu_spectral[0, 0])
    assert d.verified[1].all() and d.verified[0, 1]
    jaxctcr.write_map(tmp_path / "m.h5", d)
    with h5py.File(tmp_path / "m.h5") as fh:
        codes = json.loads(fh["unknown_reason"].attrs["codes"])
        assert codes["on-axis"] == 9
        assert fh["unknown_reason"][0, 0] == 9 and fh["unknown_reason"][1, 1] == 0
