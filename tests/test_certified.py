"""Never a wrong "stable": every point certified or marked unknown.

References: closed forms (s = 1 - 0.5 e^{-20 s} by fixed-point iteration; NU = 1 everywhere for
x' = x - 0.3 x(t - tau1) - 0.3 x(t - tau2) because |i w - 1| >= 1 > 0.6 on the axis; roots +-i
of x' = -x(t - pi/2); the crossings of s + e^{-s tau} and s^2 + 0.1 s + 2 + e^{-s tau} from
|p0(i w)| = |p1(i w)|), an independent numpy collocation at 1.5 N with Newton on det(Delta(s))
by LU, the sampled-phase argument-principle count, and the CTCR NU map.
"""

import json
import re

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem, QuasiPolynomial
from jaxctcr._certify import certificate as C
from jaxctcr._roots import rightmost as R
from jaxctcr._charfun.quasipoly import qp_arrays, x64

LONG = QuasiPolynomial([[0], [1]], [[1.0, -1.0], [0.5]])                        # s - 1 + 0.5 e^{-20 s}
TWO = QuasiPolynomial([[0, 0], [1, 0], [0, 1]], [[1.0, -1.0], [0.3], [0.3]])    # NU = 1 everywhere


def _long_root(tau=20.0):
    s = 1.0
    for _ in range(50):                       # contraction: |d/ds 0.5 e^{-20 s}| ~ 2e-8 near s = 1
        s = 1.0 - 0.5 * np.exp(-tau * s)
    return s


def test_long_delay_exponentially_small_term():
    r = jaxctcr.rightmost_roots(LONG, [[20.0]], count=2)
    assert r.verified.all()
    assert abs(r.roots[0, 0] - _long_root()) < 1e-12
    assert r.nu[0] == 1 and not r.stable[0] and r.gamma[0] == np.inf
    assert r.diagnosis[0] == ""


@pytest.mark.parametrize("mode", ["robust", "certified"])
def test_nu_one_everywhere(mode):
    g = np.linspace(0.0, 40.0, 3)
    d = jaxctcr.dominant_map(TWO, g, g, mode=mode)
    assert d.verified.all()
    assert np.all(d.nu_spectral == 1) and not d.stable.any()
    assert np.all(d.rightmost.real > 0)
    sm = jaxctcr.stability_map(TWO, g, g)
    assert np.all(sm.nu == 1)


def test_dense_state_space_against_numpy_collocation():
    """n = 8, random dense system at random delays: the rightmost roots agree with an independent
    numpy Chebyshev collocation at N = 48 (1.5 x 32) polished by Newton on det via LU."""
    rng = np.random.default_rng(8)
    n = 8
    A0 = rng.normal(size=(n, n)) - 3 * np.eye(n)
    As = 0.5 * rng.normal(size=(2, n, n))
    sysm = DelaySystem(A0, As)
    taus = rng.uniform(0.05, 0.8, (3, 2))
    r = jaxctcr.rightmost_roots(sysm, taus, count=2)
    assert r.verified.all()
    for t, got in zip(taus, r.roots):
        ref = _numpy_rightmost(A0, As, t, N=48)
        assert abs(got[0] - ref[0]) < 1e-9 * max(1.0, abs(ref[0]))


def _numpy_rightmost(A0, As, tau, N):
    n = A0.shape[0]
    hmax = max(tau)
    j = np.arange(N + 1)
    x = np.cos(np.pi * j / N)
    c = np.where((j == 0) | (j == N), 2.0, 1.0) * (-1.0) ** j
    X = x[:, None] - x[None, :]
    D = np.outer(c, 1 / c) / (X + np.eye(N + 1))
    D -= np.diag(D.sum(1))
    w = (-1.0) ** j * np.where((j == 0) | (j == N), 0.5, 1.0)
    M = np.kron((2 / hmax) * D, np.eye(n))
    first = np.zeros((n, n * (N + 1)))
    first[:, :n] = A0
    for A, h in zip(As, tau):
        d = (1 - 2 * h / hmax) - x
        row = (np.abs(d) < 1e-14).astype(float) if np.any(np.abs(d) < 1e-14) else (w / d) / (w / d).sum()
        first += np.kron(row[None, :], A)
    M[:n, :] = first
    ev = np.linalg.eigvals(M)
    ev = ev[np.argsort(-ev.real)][:10]
    out = []
    for s in ev:
        for _ in range(40):
            Dl = s * np.eye(n) - A0 - sum(A * np.exp(-s * h) for A, h in zip(As, tau))
            dD = np.eye(n) + sum(A * h * np.exp(-s * h) for A, h in zip(As, tau))
            try:
                step = 1.0 / np.trace(np.linalg.solve(Dl, dD))
            except np.linalg.LinAlgError:       # landed on the root exactly
                break
            s = s - step
            if abs(step) < 1e-15 * max(1.0, abs(s)):
                break
        out.append(s.real + 1j * abs(s.imag))
    out = np.array(out)
    return out[np.argsort(-out.real)]


def test_the_count_finds_a_root_the_collocation_missed():
    """Remove the rightmost root from the candidates: the certificate sees the count exceed the
    roots found, locates the missing root by bisection of the line and Newton, and certifies."""
    taus = np.array([[20.0], [5.0]])
    full = jaxctcr.rightmost_roots(LONG, taus, count=3)
    s = np.concatenate([full.roots[:, 1:], full.roots[:, 1:].conj()], axis=1)
    resid, d = np.zeros(s.shape), np.ones(s.shape)
    roots, mult, flag, rres = R._fold_and_dedupe(s, resid, d, 1)
    assert np.all(roots[:, 0].real < 0)                       # the unstable root is gone
    with x64():
        be = R.characteristic_backend(jaxctcr.as_linear_dde(LONG))
        good, roots2, *_, reason = R._certify(be, taus, roots, mult, flag, rres, 1, s, resid, d)
    assert good.all() and list(reason) == ["", ""]
    assert np.allclose(roots2[:, 0], full.roots[:, 0], rtol=1e-12)


def test_unknown_points_never_look_certified(monkeypatch, tmp_path):
    """With the certificate made to fail everywhere, every result marks every point unknown."""
    def failing(qp_np, taus, sigma, **kw):
        return np.full(np.asarray(taus).shape[0], -1, dtype=np.int64), 0

    monkeypatch.setattr(R, "_walk_counts", failing)
    rig = jaxctcr.cart_pendulum()
    with pytest.warns(RuntimeWarning, match="could not be certified"):
        r = jaxctcr.rightmost_roots(rig, [jaxctcr.T1, jaxctcr.T2], count=2, order=64)
    assert not r.verified.any()
    assert np.isnan(r.roots).all() and np.isnan(r.nu).all() and np.isnan(r.gamma).all()
    assert not r.stable.any()
    assert all(d.startswith("line:") for d in r.diagnosis)
    assert np.isfinite(r.candidates[:, 0]).all()            # the guesses are kept, apart
    assert r.reasons() == {"line": 2}
    with pytest.raises(jaxctcr.UncertifiedError) as err:
        jaxctcr.rightmost_roots(rig, [jaxctcr.T1], order=64, strict=True)
    assert err.value.count == 1 and err.value.result.diagnosis[0].startswith("line")
    assert isinstance(err.value, RuntimeError) and isinstance(err.value, jaxctcr.JaxctcrError)

    g = np.linspace(0.0, 0.02, 2)
    with pytest.warns(RuntimeWarning):
        d = jaxctcr.dominant_map(rig, g, g, order=64)
    assert np.isnan(d.gamma).all() and not d.stable.any() and np.isnan(d.nu_spectral).all()
    assert d.nu_spectral.dtype == np.float64
    with pytest.raises(jaxctcr.UncertifiedError):
        jaxctcr.dominant_map(rig, g, g, order=64, strict=True)

    # the CLI: counts the unknown points, --strict exits non-zero, the file marks them
    from jaxctcr import cli
    out = tmp_path / "m.h5"
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.02:2", "--tau2", "0:0.02:2", "--order", "64",
                   "--out", str(out), "--strict"])
    assert rc == 3
    with h5py.File(out) as fh:
        assert fh.attrs["uncertified_points"] == 4
        assert not fh["verified"][()].any()
        assert np.isnan(fh["gamma"][()]).all() and np.isnan(fh["nu_spectral"][()]).all()
        codes = json.loads(fh["unknown_reason"].attrs["codes"])
        assert np.all(fh["unknown_reason"][()] == codes["line"])
    rc = cli.main(["roots", "cart-pendulum", "--tau", "0.007", "0.007", "--order", "64", "--strict", "--json"])
    assert rc == 3


def test_cli_roots_reports_unknown_in_json(monkeypatch, capsys):
    def failing(qp_np, taus, sigma, **kw):
        return np.full(np.asarray(taus).shape[0], -1, dtype=np.int64), 0

    monkeypatch.setattr(R, "_walk_counts", failing)
    from jaxctcr import cli
    assert cli.main(["roots", "cart-pendulum", "--tau", "0.007", "0.007", "--order", "64", "--json"]) == 0
    captured = capsys.readouterr()
    o = json.loads(captured.out)[0]
    assert o["verified"] is False and o["nu"] is None and o["roots"] == []
    assert o["diagnosis"].startswith("line") and o["candidates"]
    assert "1 of 1 points could not be certified" in captured.err


def test_count_right_roots_says_unknown_not_minus_one():
    qp = QuasiPolynomial([[0], [1]], [[1.0, 0.0], [1.0]])           # s + e^{-s tau}: +-i at pi/2
    z = jaxctcr.count_right_roots(qp, [[np.pi / 2], [1.0], [2.0]], 0.0)
    assert np.isnan(z[0]) and z[1] == 0 and z[2] == 2
    zz, _ = jaxctcr.certify_counts(qp, [[np.pi / 2]], 0.0)
    assert np.isnan(zz[0])
    # the walk against the independent sampled-phase count
    rng = np.random.default_rng(1)
    taus = rng.uniform(0, 10, (40, 1))
    sig = rng.uniform(-1, 1, 40)
    with x64():
        ref = C._sampled_counts(qp_arrays(qp), C._p0_roots(qp), taus, sig)
    got = jaxctcr.count_right_roots(qp, taus, sig)
    ok = ref >= 0
    assert ok.mean() > 0.9 and np.array_equal(got[ok], ref[ok])


def test_cross_check_investigates_disagreements():
    rig = jaxctcr.cart_pendulum()
    g1, g2 = np.linspace(0.0, 0.1, 4), np.linspace(0.0, 0.1, 3)
    d = jaxctcr.dominant_map(rig, g1, g2)
    sm = jaxctcr.stability_map(rig, g1, g2)
    same, check = jaxctcr.cross_check_nu(d, sm.nu)
    assert check.n_disagreements == 0 and np.array_equal(same.nu_spectral, d.nu_spectral)
    # nothing to investigate: the checked map says so in its settings, the original is unchanged
    assert same.settings["nu_cross_check"] == check.summary() and "nu_cross_check" not in d.settings
    assert not same.rightmost.flags.writeable and not same.nu_spectral.flags.writeable
    # a wrong CTCR value: the argument principle sides with the spectral count
    wrong = sm.nu.copy()
    wrong[1, 1] += 2
    _, check = jaxctcr.cross_check_nu(d, wrong)
    assert check.ctcr_contradicted[1, 1] and check.n_disagreements == 1
    # a wrong spectral value: it sides with CTCR, the point is recomputed and certified again
    import dataclasses
    bad = dataclasses.replace(d, nu_spectral=np.where(np.arange(12).reshape(4, 3) == 4, d.nu_spectral + 2,
                                                      d.nu_spectral))
    fixed, check = jaxctcr.cross_check_nu(bad, sm.nu)
    assert check.spectral_contradicted[1, 1] and check.n_disagreements == 0
    assert fixed.verified[1, 1] and fixed.nu_spectral[1, 1] == sm.nu[1, 1]


def test_crossing_set_is_an_object_that_still_unpacks(rig):
    cs = jaxctcr.crossing_set(rig)
    iv, wmax, exact = cs
    assert cs.intervals is iv and cs.omega_max == wmax and cs.exact is exact
    assert cs.to_json()["crossing_frequencies"]


def test_stability_intervals_closed_forms():
    # s + e^{-s tau}: omega = 1, tau_k = pi/2 + 2 pi k, RT = +1 each
    qp = QuasiPolynomial([[0], [1]], [[1.0, 0.0], [1.0]])
    r = jaxctcr.stability_intervals(qp, (0.0, 10.0))
    assert np.allclose(r.edges[1:-1], [np.pi / 2, np.pi / 2 + 2 * np.pi], rtol=1e-9)
    assert list(r.nu) == [0, 2, 4]
    assert abs(r.delay_margin - np.pi / 2) < 1e-9
    assert r.stable_intervals == [(0.0, pytest.approx(np.pi / 2, rel=1e-9))]
    assert np.isnan(r.nu_at(np.pi / 2)) and r.nu_at(1.0) == 0 and r.nu_at(3.0) == 2
    # s^2 + 0.1 s + 2 + e^{-s tau}: stability switches. |p0(i w)| = 1 gives w^4 - 3.99 w^2 + 3 = 0
    qp2 = QuasiPolynomial([[0], [1]], [[1.0, 0.1, 2.0], [1.0]])
    r2 = jaxctcr.stability_intervals(qp2, (0.0, 12.0))
    ref = []
    for w2, rt in (((3.99 + np.sqrt(3.99 ** 2 - 12)) / 2, +1), ((3.99 - np.sqrt(3.99 ** 2 - 12)) / 2, -1)):
        w = np.sqrt(w2)
        theta = np.angle(-(2 - w2 + 0.1j * w))       # e^{-i w tau} = -p0(i w)
        base = (-theta) % (2 * np.pi) / w
        ref += [(base + 2 * np.pi * k / w, rt) for k in range(10) if base + 2 * np.pi * k / w <= 12.0]
    ref.sort()
    got = [(sw["tau"], sw["rt"]) for sw in r2.switches]
    assert len(got) == len(ref)
    for (t, rt), (tr, rtr) in zip(got, ref):
        assert abs(t - tr) < 1e-8 and rt == rtr
    assert r2.delay_margin == pytest.approx(ref[0][0], rel=1e-9)
    assert len(r2.stable_intervals) >= 2                 # stable, unstable, stable again
    for c in r2.checks:
        assert c["nu_spectral"] == c["nu_ctcr"]
    with pytest.raises(jaxctcr.WindowError, match="one free delay"):
        jaxctcr.stability_intervals(TWO, (0.0, 1.0))
    with pytest.raises(jaxctcr.WindowError):
        jaxctcr.stability_intervals(qp, (1.0, 0.5))


def _lambert_counts(a, tau, sigmas, branches=400):
    """Roots of s + a e^{-s tau}: s_k = W_k(-a tau) / tau for every branch k (Lambert W, scipy):
    the number with Re s > sigma for each sigma (the branches' real parts decrease with |k|)."""
    import scipy.special

    re = np.array([scipy.special.lambertw(-a * tau, k).real / tau for k in range(-branches, branches + 1)])
    return np.array([int(np.sum(re > sg)) for sg in sigmas]), np.sort(re)[::-1]


@pytest.mark.parametrize("a,tau", [(1.0, 0.5), (1.0, 2.0), (3.0, 1.3), (-0.5, 0.8), (20.0, 0.05)])
def test_walk_counts_equal_lambert_w_near_every_root(a, tau):
    """The adaptive walk's counts (both step rules of the module docstring, the chord's crossing
    test) against the exact count from the Lambert W branches, on lines 1e-3 above and below each
    of the 12 rightmost root real parts (hard lines: a root almost on them, many short steps) and
    between them."""
    _, re = _lambert_counts(a, tau, [0.0])
    tops = np.unique(np.round(re, 9))[::-1][:12]       # distinct real parts (a pair shares one)
    sig = np.concatenate([tops + 1e-3, tops - 1e-3, 0.5 * (tops[:-1] + tops[1:])])
    want, _ = _lambert_counts(a, tau, sig)
    qp = QuasiPolynomial([[0], [1]], [[1.0, 0.0], [a]])
    with x64():
        got, _ = C._walk_counts(qp, np.full((sig.size, 1), tau), sig)
    assert np.array_equal(got, want), (got, want)


def test_second_derivative_of_the_line_kernel_against_numpy():
    """_realce._ce_ds2_line's CE, CE', CE'' against numpy (np.polyder, complex exponentials) for a
    random three-term quasi-polynomial of degree 4 at points on a line."""
    from jaxctcr._charfun.realce import _ce_ds2_line

    rng = np.random.default_rng(11)
    c = rng.normal(size=(3, 5))
    c[1:, 0] = 0.0
    h = np.array([0.0, 0.37, 1.21])
    x, ys = -0.4, np.linspace(-3.0, 25.0, 57)
    s = x + 1j * ys
    want = [sum(np.polyval(np.polyder(np.poly1d(c[k]), 0).c, s) * np.exp(-s * h[k]) for k in range(3))]
    d = [np.poly1d(c[k]) for k in range(3)]
    f1 = sum((np.polyval(d[k].deriv(1).c, s) - h[k] * np.polyval(d[k].c, s)) * np.exp(-s * h[k]) for k in range(3))
    f2 = sum((np.polyval(d[k].deriv(2).c, s) - 2 * h[k] * np.polyval(d[k].deriv(1).c, s)
              + h[k] ** 2 * np.polyval(d[k].c, s)) * np.exp(-s * h[k]) for k in range(3))
    with x64():
        mags = np.exp(-x * h)
        fr, fi, gr, gi, qr, qi, _ = _ce_ds2_line(c, h, mags, np.abs(c).sum(axis=0), np.full(ys.size, x), ys)
    for got, ref in ((np.asarray(fr) + 1j * np.asarray(fi), want[0]), (np.asarray(gr) + 1j * np.asarray(gi), f1),
                     (np.asarray(qr) + 1j * np.asarray(qi), f2)):
        np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-11 * np.abs(ref).max())


def test_cluster_diagnosis_names_the_count_and_the_disc():
    # (s + 1)^2 + 1e-12 e^{-s tau}: a pair -1 +- i 1e-6 e^{tau/2} (to first order) that Newton
    # scatters into many near-copies; the diagnosis says what was counted and where they crowd
    qp = QuasiPolynomial([[0], [1]], [[1.0, 2.0, 1.0], [1e-12]])
    with pytest.warns(RuntimeWarning):
        r = jaxctcr.rightmost_roots(qp, [[0.5]], count=2)
    if r.verified[0]:                     # certified: the pair itself, to its cluster accuracy
        assert abs(r.roots[0, 0] - (-1 + 1e-6j * np.exp(0.25))) < 1e-5
        return
    m = re.match(r"cluster: the argument principle counts (\d+) roots right of Re s = (\S+), the polished "
                 r"candidates there are (\d+), (\d+) of them \(with multiplicity\) within (\S+) of (\S+?)([+-]\S+)i:",
                 r.diagnosis[0])
    assert m, r.diagnosis[0]
    counted, line, found, crowd, spread = int(m[1]), float(m[2]), int(m[3]), int(m[4]), float(m[5])
    centre = complex(float(m[6]), float(m[7]))
    # the pair is all there is right of Re s = -1.5 (elsewhere |s + 1|^2 = 1e-12 |e^{-s tau}| needs Re s << -1)
    assert counted == jaxctcr.count_right_roots(qp, [[0.5]], -1.5)[0] == 2 and abs(line + 1) < 1e-5
    assert found > counted and 1 < crowd <= found
    assert abs(centre + 1) < 1e-5 and spread < 1e-4     # the disc holds the true pair
