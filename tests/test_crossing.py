"""CTCR crossing set, kernel and offspring curves, each against an independent reference."""

import json
import subprocess
import sys

import numpy as np
import pytest

import jaxctcr
from jaxctcr._ctcr.curves import WindowError, crossing_curves, crossing_set, omega_bound

from conftest import det_characteristic

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def rig_curves(rig):
    return crossing_curves(rig, jaxctcr.PAPER_WINDOW)


def _polyabs2(c):
    """|p(i w)|^2 as a real polynomial in w (numpy poly1d), p real, highest degree first."""
    c = np.trim_zeros(np.asarray(c, float), "f")
    n = c.size - 1
    # p(i w) = sum_k c_k (i w)^(n-k): real and imaginary parts as polynomials in w
    re = np.zeros(n + 1)
    im = np.zeros(n + 1)
    for k, ck in enumerate(c):
        d = n - k
        ph = (1j) ** d
        re[n - d] += ck * ph.real
        im[n - d] += ck * ph.imag
    return np.poly1d(re) ** 2 + np.poly1d(im) ** 2


# ----------------------------------------------------------------------------------------------
# The rig
# ----------------------------------------------------------------------------------------------

def test_rig_crossing_set_matches_published_and_polynomial_roots(rig, rig_curves):
    iv = rig_curves.crossing_frequencies
    assert iv.shape == (1, 2)
    lo, hi = iv[0]
    # the measured facts: crossings only for omega in [3.951, 181.62] rad/s
    assert round(lo, 3) == 3.951 and round(hi, 2) == 181.62
    # independent: the ends are where the triangle degenerates, |a0| = |a1| + |a2| (or a permutation);
    # squaring twice, (A0 - A1 - A2)^2 = 4 A1 A2 with A_k = |p_k(i w)|^2, a polynomial in w
    qp = jaxctcr.to_quasi_polynomial(rig)
    A = [_polyabs2(c) for c in qp.coeffs]
    cands = []
    for a, b, c in ((A[0], A[1], A[2]), (A[1], A[0], A[2]), (A[2], A[0], A[1])):
        r = ((a - b - c) ** 2 - 4 * b * c).roots
        cands += [z.real for z in r if abs(z.imag) < 1e-6 * max(1, abs(z)) and z.real > 0]
    cands = np.array(cands)
    for end in (lo, hi):
        assert np.min(np.abs(cands - end)) < 1e-9 * end
    # the proven bound lies above the set, and past it no crossing: the delay-free term dominates
    wmax = omega_bound(rig)
    assert hi < wmax <= np.linalg.norm(rig.A0, 2) + sum(np.linalg.norm(a, 2) for a in rig.delayed)
    w = np.linspace(wmax, 20 * wmax, 20001)
    mags = [np.abs(np.polyval(c, 1j * w)) for c in qp.coeffs]
    assert np.all(mags[0] > mags[1] + mags[2])


def test_rig_curve_points_are_roots_by_numpy_det(rig, rig_curves):
    om, tau, rt, ker, deg = rig_curves.points()
    assert om.size > 10000 and not deg.any()
    assert np.all((om >= 3.95) & (om <= 181.63))
    sub = np.arange(0, om.size, 37)
    for i in sub:
        s = 1j * om[i]
        val = det_characteristic(rig, s, tau[i])
        # the scale of the terms: det of |.| entries bounds the cancellation
        n = rig.n_states
        M = np.abs(s) * np.eye(n) + np.abs(rig.A0) + sum(np.abs(a) for a in rig.delayed)
        assert abs(val) <= 1e-11 * np.prod(np.linalg.norm(M, axis=1))
    assert max(c.residual.max() for c in rig_curves.curves) < 1e-10
    # kernel flag: every tau_j < 2 pi / omega, and every kernel point is in the window
    assert np.array_equal(ker, np.all(tau * om[:, None] < TWO_PI, axis=1))
    assert ker.any() and (~ker).any()


def test_rig_curves_against_spectral_map(rig, rig_curves):
    """Every grid edge where the spectral NU changes is crossed by a curve; curve points carry an
    imaginary root at i omega (spectral roots, independent of the CTCR solver)."""
    g1 = np.linspace(0, 0.18, 25)
    g2 = np.linspace(0, 0.17, 23)
    T = np.stack(np.meshgrid(g1, g2, indexing="ij"), -1)
    nu = jaxctcr.rightmost_roots(rig, T, progress=False).nu
    om, tau, *_ = rig_curves.points()
    from scipy.spatial import cKDTree
    step = np.array([g1[1] - g1[0], g2[1] - g2[0]])
    tree = cKDTree(tau / step)
    edges = 0
    for (di, dj) in ((1, 0), (0, 1)):
        a = nu[: nu.shape[0] - di, : nu.shape[1] - dj]
        b = nu[di:, dj:]
        ii, jj = np.nonzero(a != b)
        for i, j in zip(ii, jj):
            mid = (T[i, j] + T[i + di, j + dj]) / 2 / step
            d, _ = tree.query(mid)
            assert d <= 0.5 + 1e-9, (T[i, j], T[i + di, j + dj])
            edges += 1
    assert edges > 50
    # curve points: i omega is a characteristic root by the spectral engine, so the point lies on a
    # stability boundary: NU is not proven either way (on-axis), the roots stay in the candidates
    rng = np.random.default_rng(1)
    pick = rng.choice(om.size, 12, replace=False)
    rr = jaxctcr.rightmost_roots(rig, tau[pick], count=6, progress=False)
    for k, (p, roots) in enumerate(zip(pick, rr.candidates)):
        assert np.min(np.abs(roots - 1j * om[p])) < 1e-6 * om[p]
        assert rr.verified[k] or str(rr.diagnosis[k]).startswith("on-axis")


def test_general_path_reproduces_the_closed_form_on_the_rig(rig, rig_curves):
    gen = crossing_curves(rig, jaxctcr.PAPER_WINDOW, method="general")
    assert gen.method == "general" and rig_curves.method == "closed-form"
    np.testing.assert_allclose(gen.slice_frequencies, rig_curves.crossing_frequencies, rtol=1e-9)
    assert len(gen.curves) == len(rig_curves.curves)
    from scipy.spatial import cKDTree
    A = rig_curves.points()[1]
    B = gen.points()[1]
    span = np.array([0.18, 0.17])
    d1, _ = cKDTree(A / span).query(B / span)
    d2, _ = cKDTree(B / span).query(A / span)
    assert max(d1.max(), d2.max()) < 1.0 / 1000          # within one segment length (ndiv = 1000)


def test_offspring_start_at_zero_shift(rig_curves):
    """eq. (21) with j, k = 0, 1, ...: curves shifted in one delay only are present."""
    om, tau, rt, ker, deg = rig_curves.points()
    k = np.floor(tau * om[:, None] / TWO_PI + 1e-9).astype(int)
    pairs = {tuple(v) for v in k}
    assert (0, 0) in pairs and any(a == 0 and b > 0 for a, b in pairs) and any(a > 0 and b == 0 for a, b in pairs)


def test_curves_leave_and_reenter_the_window(rig, rig_curves):
    win = ((0.03, 0.12), (0.0, 0.17))
    sub = crossing_curves(rig, win)
    lo = np.array([0.03, 0.0])
    hi = np.array([0.12, 0.17])
    # some curve of the larger window is split into several pieces by the smaller one
    split = 0
    for c in rig_curves.curves:
        ins = np.all((c.tau >= lo) & (c.tau <= hi), axis=1)
        split += int(np.sum(np.diff(np.concatenate([[0], ins.astype(int)])) == 1) >= 2)
    assert split >= 1
    # every piece end that is not the end of the full curve lies exactly on the sub-window edge
    for c in sub.curves:
        for p in (0, -1):
            t = c.tau[p]
            on_edge = np.min(np.abs(np.concatenate([t - lo, t - hi]))) < 1e-12
            assert on_edge
            assert c.residual[p] < 1e-10
        assert np.all((c.tau >= lo - 1e-12) & (c.tau <= hi + 1e-12))
    # the same point set: full-window points inside the sub-window lie on the sub-window pieces
    from scipy.spatial import cKDTree
    A = rig_curves.points()[1]
    A = A[np.all((A >= lo + 1e-4) & (A <= hi - 1e-4), axis=1)]
    B = sub.points()[1]
    d, _ = cKDTree(B / (hi - lo)).query(A / (hi - lo))
    assert d.max() < 2e-3
    # the crossing set is a property of the system, not of the window
    np.testing.assert_array_equal(sub.crossing_frequencies, rig_curves.crossing_frequencies)


# ----------------------------------------------------------------------------------------------
# Closed-form systems
# ----------------------------------------------------------------------------------------------

def test_one_delay_scalar_closed_form():
    """x' = -x(t - tau): crossings at omega = 1, tau = pi/2 + 2 pi k, RT = +1 (the root crosses right)."""
    sys1 = jaxctcr.DelaySystem([[0.0]], [[[-1.0]]])
    res = crossing_curves(sys1, [(0.0, 20.0)])
    np.testing.assert_allclose(res.crossing_frequencies, [[1.0, 1.0]], rtol=1e-12)
    assert len(res.curves) == 1
    c = res.curves[0]
    np.testing.assert_allclose(c.omega, 1.0, rtol=1e-12)
    np.testing.assert_allclose(c.tau[:, 0], np.pi / 2 + TWO_PI * np.arange(3), rtol=1e-12)
    assert np.all(c.rt[:, 0] == 1)
    assert c.kernel.tolist() == [True, False, False]
    assert not c.degenerate.any()
    # scaled: x' = -a x(t - tau) crosses at omega = a, tau = pi/(2a)
    res = crossing_curves(jaxctcr.DelaySystem([[0.0]], [[[-3.0]]]), [(0.0, 1.0)])
    np.testing.assert_allclose(res.curves[0].omega[0], 3.0, rtol=1e-12)
    np.testing.assert_allclose(res.curves[0].tau[0, 0], np.pi / 6, rtol=1e-12)


def test_cross_term_quasi_polynomial_closed_form():
    """CE = s^2 + s + 3 + 1.5 e^{-tau1 s} + e^{-(tau1 + tau2) s}: a cross term, so the general path.

    Independent closed form: CE = p0 + z1 (c + d z2), so i omega is a root iff
    |c - d| <= |p0(i omega)| <= c + d; the interval ends are real roots of |p0(i w)|^2 = (c +- d)^2."""
    c, d = 1.5, 1.0
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [1, 1]], [[1, 1, 3], [c], [d]])
    res = crossing_curves(qp, [(0.0, 6.0), (0.0, 6.0)])
    assert res.method == "general"
    P = _polyabs2([1, 1, 3])
    ends = []
    for r in (c - d, c + d):
        ends += [z.real for z in (P - r * r).roots if abs(z.imag) < 1e-9 and z.real > 0]
    ends = np.sort(ends)
    inside = lambda w: abs(c - d) <= abs(np.polyval([1, 1, 3], 1j * w)) <= c + d  # noqa: E731
    want = [[a, b] for a, b in zip(np.concatenate([[0], ends]), np.concatenate([ends, [50]]))
            if inside(0.5 * (a + b))]
    np.testing.assert_allclose(res.crossing_frequencies, want, rtol=1e-9)
    om, tau, rt, ker, deg = res.points()
    assert om.size > 100 and not deg.any()
    vals = np.array([qp(1j * w, t) for w, t in zip(om, tau)])
    scale = np.abs(np.polyval([1, 1, 3], 1j * om)) + c + d
    assert np.max(np.abs(vals) / scale) < 1e-10
    # the curve points solve the closed form: |c + d e^{-i w tau2}| = |p0(i w)|
    lhs = np.abs(c + d * np.exp(-1j * om * tau[:, 1]))
    np.testing.assert_allclose(lhs, np.abs(np.polyval([1, 1, 3], 1j * om)), rtol=1e-9)


def test_multi_input_full_rank_system():
    """Two inputs, full-rank delayed matrices: CE has z1^a z2^b up to a + b = 2 (general path)."""
    A0 = np.array([[-1.0, 0.5], [0.2, -2.0]])
    A1 = np.array([[-1.0, 0.3], [0.2, -0.8]])
    A2 = np.array([[0.5, -1.0], [1.0, 0.4]])
    assert np.linalg.matrix_rank(A1) == 2 and np.linalg.matrix_rank(A2) == 2
    mi = jaxctcr.DelaySystem(A0, [A1, A2])
    res = crossing_curves(mi, [(0.0, 5.0), (0.0, 5.0)])
    assert res.method == "general"
    assert res.crossing_frequencies.shape[0] >= 1
    assert res.crossing_frequencies.max() <= omega_bound(mi)
    om, tau, rt, ker, deg = res.points()
    assert om.size > 100
    # independent: i omega I - A0 - A1 e^{-i w tau1} - A2 e^{-i w tau2} is singular (numpy SVD)
    for i in range(0, om.size, 7):
        M = 1j * om[i] * np.eye(2) - A0 - A1 * np.exp(-1j * om[i] * tau[i, 0]) - A2 * np.exp(-1j * om[i] * tau[i, 1])
        sv = np.linalg.svd(M, compute_uv=False)
        assert sv[-1] <= 1e-9 * sv[0]
    assert deg.mean() < 0.01


def test_three_delay_slice_and_full_crossing_set():
    """s^2 + 2s + 4 + 1.2 e^{-tau1 s} + s e^{-tau2 s} + 0.8 e^{-tau3 s}, tau3 fixed: a 2-D slice."""
    q3 = jaxctcr.QuasiPolynomial([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                                 [[1, 2, 4], [1.2], [1.0, 0.0], [0.8]])
    full, wmax, exact = crossing_set(q3)
    assert exact
    # independent: the full set is where the four phasors close a polygon (numpy, dense)
    w = np.linspace(1e-6, wmax, 400001)
    A = np.stack([np.abs(-w ** 2 + 2j * w + 4), np.full_like(w, 1.2), w, np.full_like(w, 0.8)])
    ok = A.sum(0) - 2 * A.max(0) >= 0
    np.testing.assert_allclose(full[:, 0], w[np.flatnonzero(np.diff(ok.astype(int)) == 1) + 1], atol=2 * (w[1] - w[0]))
    res = crossing_curves(q3, [(0.0, 4.0), (0.0, 4.0)], fix={3: 0.7})
    assert res.fixed == {3: 0.7} and res.free == (0, 1)
    np.testing.assert_array_equal(res.crossing_frequencies, full)
    sl = res.slice_frequencies
    assert np.all((sl[:, 0] >= full[0, 0] - 1e-9) & (sl[:, 1] <= full[-1, 1] + 1e-9))
    om, tau, rt, ker, deg = res.points()
    assert om.size > 50 and np.all(tau[:, 2] == 0.7)
    vals = np.array([q3(1j * x, t) for x, t in zip(om, tau)])
    assert np.max(np.abs(vals) / (np.abs(-om ** 2 + 2j * om + 4) + 2.0 + om)) < 1e-10
    # JSON: one tauJ / rtJ per delay
    js = res.to_json()["curves"][0]
    assert set(js) == {"omega", "tau1", "tau2", "tau3", "rt1", "rt2", "rt3", "kernel", "degenerate"}
    with pytest.raises(WindowError, match="fix"):
        crossing_curves(q3, [(0, 1), (0, 1), (0, 1)])


def test_crossing_set_reaching_omega_zero():
    """s + 1 + 1.5 e^{-tau1 s} + e^{-tau2 s}: the triangle (|i w + 1|, 1.5, 1) closes for every
    omega <= sqrt(2.5^2 - 1): the set reaches omega -> 0+ (curves escape to tau -> infinity there,
    no fold), and s = 0 itself is never a root (CE(0) = 3.5)."""
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [0, 1]], [[1, 1], [1.5], [1.0]])
    res = crossing_curves(qp, [(0, 8), (0, 8)])
    np.testing.assert_allclose(res.crossing_frequencies, [[0.0, np.sqrt(5.25)]], rtol=1e-12, atol=0)
    assert not res.zero_root and res.curves
    gen = crossing_curves(qp, [(0, 8), (0, 8)], method="general")
    assert gen.slice_frequencies[0, 0] < 1e-6
    np.testing.assert_allclose(gen.slice_frequencies[0, 1], np.sqrt(5.25), rtol=1e-10)
    assert len(gen.curves) == len(res.curves)
    om, tau, *_ = res.points()
    np.testing.assert_allclose(np.abs(1j * om + 1 + 1.5 * np.exp(-1j * om * tau[:, 0]) + np.exp(-1j * om * tau[:, 1])),
                               0, atol=1e-12)


def test_zero_root_for_every_delay_is_reported():
    """CE(0) = sum_k p_k(0) = 0: s = 0 is a root whatever the delays (omega = 0 handled explicitly)."""
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [0, 1]], [[1, 3, 1], [0.5], [-1.5]])
    res = crossing_curves(qp, [(0, 2), (0, 2)])
    assert res.zero_root
    from jaxctcr._ctcr.regions import stability_map
    with pytest.warns(RuntimeWarning, match="s = 0 is a characteristic root for every delay"):
        sm = stability_map(qp, np.linspace(0.1, 2, 5), np.linspace(0.1, 2, 5))
    assert sm.zero_root and not sm.stable.any()
    assert not crossing_curves(jaxctcr.cart_pendulum(), jaxctcr.PAPER_WINDOW).zero_root


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("window, match", [
    ([(0.1, 0.1), (0, 0.17)], "empty; give LO < HI"),
    ([(0.2, 0.1), (0, 0.17)], "empty; give LO < HI"),
    ([(-0.01, 0.1), (0, 0.17)], "negative delay"),
    ([(0, float("nan")), (0, 0.17)], "finite"),
    ([(0, float("inf")), (0, 0.17)], "finite"),
    ([(0, 0.1)], "one per free delay"),
    ([(0, 0.1, 0.2), (0, 0.1, 0.2)], "one per free delay"),
    ("0:0.18", "pairs in seconds"),
])
def test_bad_windows(rig, window, match):
    with pytest.raises(WindowError, match=match):
        crossing_curves(rig, window)


def test_bad_fix_and_method(rig):
    with pytest.raises(WindowError, match="1..2"):
        crossing_curves(rig, [(0, 0.1), (0, 0.1)], fix={3: 0.1})
    with pytest.raises(WindowError, match=">= 0"):
        crossing_curves(rig, [(0, 0.1)], fix={1: -0.1})
    with pytest.raises(WindowError, match="at least one free"):
        crossing_curves(rig, [(0, 0.1)], fix={1: 0.1, 2: 0.1})
    with pytest.raises(ValueError, match="method"):
        crossing_curves(rig, jaxctcr.PAPER_WINDOW, method="guess")
    q = jaxctcr.QuasiPolynomial([[0, 0], [1, 1]], [[1, 2], [1]])
    with pytest.raises(ValueError, match="affine"):
        crossing_curves(q, [(0, 1), (0, 1)], method="closed-form")


def test_one_fixed_delay_gives_points(rig):
    """The rig with tau2 fixed: the crossings are points tau1 = (theta + 2 pi k)/omega."""
    res = crossing_curves(rig, [(0, 0.18)], fix={2: 0.048})
    assert res.crossing_frequencies.shape == (1, 2)        # the system's set, unchanged
    for c in res.curves:
        assert np.ptp(c.omega) == 0
        np.testing.assert_allclose(np.diff(c.tau[:, 0]), TWO_PI / c.omega[0], rtol=1e-9) if len(c) > 1 else None
        assert np.all(c.tau[:, 1] == 0.048)
        assert np.all(c.rt[:, 0] == c.rt[0, 0])            # Proposition 2 along tau1 alone


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------

def _cli(capsys, *args):
    """The CLI in-process (its compiled kernels are shared with the other tests)."""
    from jaxctcr.cli import main
    rc = main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_curves_json_schema(rig_curves, capsys):
    rc, out, err = _cli(capsys, "curves", "cart-pendulum", "--window", "0:0.18", "0:0.17", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert set(d) == {"crossing_frequencies", "curves"}
    np.testing.assert_allclose(d["crossing_frequencies"], rig_curves.crossing_frequencies, rtol=1e-12)
    assert len(d["curves"]) == len(rig_curves.curves)
    for c in d["curves"]:
        assert set(c) == {"omega", "tau1", "tau2", "rt1", "rt2", "kernel", "degenerate"}
        n = len(c["omega"])
        assert all(len(c[k]) == n for k in c)
        assert all(v in (-1, 0, 1) for v in c["rt1"] + c["rt2"])
        assert all(isinstance(v, bool) for v in c["kernel"] + c["degenerate"])
        assert all(0 <= v <= 0.18 + 1e-12 for v in c["tau1"])
    rc, out, err = _cli(capsys, "curves", "cart-pendulum", "--window", "0:0.1", "0.2:0.1")
    assert rc == 2 and "LO < HI" in err
    rc, out, err = _cli(capsys, "curves", "cart-pendulum", "--window", "0:0.1", "0:0.1")
    assert rc == 0 and "crossing set (rad/s): [3.95138, 181.621]" in out


def test_cli_curves_entry_point():
    """The installed console script (one subprocess, the small window of a one-delay slice)."""
    r = subprocess.run([sys.executable, "-m", "jaxctcr.cli", "curves", "cart-pendulum", "--window", "0:0.18",
                        "--fix", "2=0.048", "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["curves"] and all(set(c) == {"omega", "tau1", "tau2", "rt1", "rt2", "kernel", "degenerate"}
                               for c in d["curves"])
    assert all(v == 0.048 for c in d["curves"] for v in c["tau2"])
