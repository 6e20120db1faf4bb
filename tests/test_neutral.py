"""Neutral systems: inputs, the essential spectrum, certified roots right of it, the CLI.

References, each independent of the code under test:

* the scalar neutral equation x'(t) - c x'(t - tau) = a x(t) + b x(t - tau): its roots form a chain
  with Re s -> ln|c| / tau (Bellman & Cooke, *Differential-Difference Equations*, 1963, ch. 6;
  Hale & Verduyn Lunel 1993, ch. 9); the side from which the chain is approached follows from the
  expansion e^{-s tau} = (1/c)(1 - kappa/s + beta kappa/s^2 + ...), beta = b/c, kappa = a + beta:
  Re s - ln|c|/tau ~ kappa (ln|c|/tau + (beta - a)/2) / (tau w^2) (derived in _chain_side_closed_form);
* the robust bound of D(s) = 1 - sum_j c_j e^{-s tau_j} with phases free: sum_j |c_j| e^{-C tau_j} = 1
  (solved by scipy's brentq), and the classical non-robust case (Hale & Verduyn Lunel 1993,
  ch. 9.6; Michiels & Niculescu 2007, ch. 1): D = 1 - 0.6 z1 + 0.6 z2 at tau1 = tau2 is D = 1 (no
  chain), yet C_D = ln 1.2 > 0 for any perturbation of the delays;
* roots and counts from plain numpy: the argument principle on a rectangle that provably holds every
  root right of sigma (|s| <= (|a| + |b| e^{-sigma tau}) / (1 - |c| e^{-sigma tau})), sampled densely,
  and Newton from a grid of seeds in that rectangle.
"""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.optimize import brentq

import jaxctcr
from conftest import newton_roots, rectangle_count
from jaxctcr import DelaySystem, NeutralSystemError, QuasiPolynomial, SystemFileError, to_quasi_polynomial


def scalar(a, b, c):
    return DelaySystem([[a]], [[[b]]], neutral=[[[c]]])


def _ce(a, b, c, tau, s):
    return s - a - (b + c * s) * np.exp(-s * tau)


def _ce_ds(a, b, c, tau, s):
    e = np.exp(-s * tau)
    return 1.0 - c * e + tau * (b + c * s) * e


def _root_disc(a, b, c, tau, sigma):
    q = abs(c) * math.exp(-sigma * tau)
    assert q < 1
    return (abs(a) + abs(b) * math.exp(-sigma * tau)) / (1 - q)


def numpy_count(a, b, c, tau, sigma, samples=400_000):
    """Roots with Re s > sigma by the argument principle on [sigma, R+1] x [-R-1, R+1] in numpy."""
    R = _root_disc(a, b, c, tau, sigma) + 1.0
    return rectangle_count(lambda s: _ce(a, b, c, tau, s), sigma, R + sigma + 1, R, samples)


def numpy_roots(a, b, c, tau, sigma):
    """Every root with Re s > sigma, Im >= 0: Newton from a dense grid of seeds in the rectangle."""
    R = _root_disc(a, b, c, tau, sigma) + 1.0
    return newton_roots(lambda s: _ce(a, b, c, tau, s), lambda s: _ce_ds(a, b, c, tau, s), sigma, R, R, 80, 200, 100)


def _chain_side_closed_form(a, b, c, tau):
    cd = math.log(abs(c)) / tau
    beta = b / c
    kappa = a + beta
    v = kappa * (cd + (beta - a) / 2)
    return "right" if v > 0 else "left"


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

def test_neutral_inputs_and_expansion_with_cross_terms():
    rng = np.random.default_rng(3)
    A0, A, E = rng.normal(size=(2, 2)), rng.normal(size=(2, 2, 2)), 0.2 * rng.normal(size=(2, 2, 2))
    sys_ = DelaySystem(A0, A, neutral=E)
    qp = to_quasi_polynomial(sys_)
    assert qp.is_neutral and sys_.is_neutral
    assert [1, 1] in qp.exponents.tolist()                       # the cross term e^{-(tau1 + tau2) s}
    tau = np.array([0.7, 1.3])
    for s in (0.3 + 2j, -1.1 + 0.4j, 5j):
        z = np.exp(-s * tau)
        M = s * (np.eye(2) - np.einsum("j,jab->ab", z, E)) - A0 - np.einsum("j,jab->ab", z, A)
        assert abs(qp(s, tau) - np.linalg.det(M)) < 1e-12 * max(1, abs(np.linalg.det(M)))
    # round trip through the system file
    again = jaxctcr.system_from_json(json.loads(json.dumps(sys_.to_json())))
    np.testing.assert_array_equal(again.neutral, E)
    # all-zero E: exactly the retarded system
    assert DelaySystem(A0, A, neutral=np.zeros((2, 2, 2))).neutral is None


@pytest.mark.parametrize("neutral,msg", [
    (np.zeros((1, 2, 2)), r"shape \(2, 2, 2\)"),
    (np.zeros((2, 3, 3)), r"shape \(2, 2, 2\)"),
    (np.full((2, 2, 2), np.nan), "NaN"),
    ([[["a", 1], [1, 1]]] * 2, "neutral"),
])
def test_bad_neutral_matrices(neutral, msg):
    with pytest.raises(jaxctcr.SystemFileError.__mro__[1], match=msg):
        DelaySystem(np.eye(2), np.zeros((2, 2, 2)), neutral=neutral)


def test_advanced_refused_and_neutral_file(tmp_path):
    with pytest.raises(NeutralSystemError, match="advanced"):
        QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5, 0.0, 0.0]])
    p = tmp_path / "n.json"
    p.write_text('{"kind": "state-space", "A0": [[1]], "delayed": [[[1]]], "neutral": [[[0.5]], [[0.1]]]}')
    with pytest.raises(SystemFileError, match="neutral"):
        jaxctcr.load_system(p)


def test_ill_posed_at_zero_delay():
    with pytest.raises(NeutralSystemError, match="ill-posed"):
        jaxctcr.rightmost_roots(scalar(-1.0, 0.5, 1.0), [[0.0]])


# --------------------------------------------------------------------------------------------
# The essential spectrum
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("c", [0.3, -0.3, 0.9, 1.5])
def test_scalar_chain_bound(c):
    from jaxctcr._certify.neutral import essential_spectrum_bound
    taus = np.array([[0.5], [1.0], [2.7]])
    ess = essential_spectrum_bound(scalar(-1.0, 0.5, c), taus)
    np.testing.assert_allclose(ess.bound, np.log(abs(c)) / taus[:, 0], rtol=1e-12)
    np.testing.assert_allclose(ess.nominal, ess.bound)
    assert ess.gamma0 == pytest.approx(abs(c))
    assert list(ess.strongly_stable) == [abs(c) < 1] * 3


def test_one_delay_zeros_of_the_difference_operator():
    """D(s) = 1 - 0.25 e^{-2 s tau} + 0.1 e^{-s tau}: a polynomial in z = e^{-s tau} (numpy's roots of
    the same quadratic, written out here); the chain bound is max -ln|z| / tau."""
    from jaxctcr._certify.neutral import _one_delay_bound, _operator, one_delay_zeros

    op = _operator(np.array([1.0, 0.1, -0.25]), np.array([[0], [1], [2]]), [0.4])
    z = np.sort_complex(one_delay_zeros(op))
    ref = np.sort_complex((-0.1 + np.array([-1.0, 1.0]) * np.sqrt(0.01 + 1.0)) / (2 * -0.25))
    np.testing.assert_allclose(z, ref, rtol=1e-14)
    assert np.allclose(1.0 + 0.1 * z - 0.25 * z ** 2, 0.0, atol=1e-14)
    assert _one_delay_bound(op) == pytest.approx(np.max(-np.log(np.abs(ref))) / 0.4, rel=1e-13)


def test_two_delay_robust_and_nominal_bounds():
    from jaxctcr._certify.neutral import essential_spectrum_bound
    sys_ = DelaySystem([[-1.0]], [[[0.2]], [[0.1]]], neutral=[[[0.6]], [[-0.6]]])
    t_irr = [1.0, math.sqrt(2.0)]
    ref = brentq(lambda C: 0.6 * math.exp(-C) + 0.6 * math.exp(-C * math.sqrt(2)) - 1, -5, 5)
    ess = essential_spectrum_bound(sys_, [t_irr, [1.0, 1.0], [1.0, 2.0]])
    assert ess.bound[0] == pytest.approx(ref, abs=1e-6)
    # tau1 = tau2: D = 1 exactly (nominal: no chain), robust C_D = ln 1.2 (Hale's non-robustness)
    assert ess.nominal[1] == -np.inf
    assert ess.bound[1] == pytest.approx(math.log(1.2), abs=1e-6)
    # tau = (1, 2): D = 1 - 0.6 z + 0.6 z^2, nominal from its roots; robust from the free phases
    z = np.roots([0.6, -0.6, 1.0])
    assert ess.nominal[2] == pytest.approx(max(-np.log(np.abs(z))), abs=1e-9)
    ref2 = brentq(lambda C: 0.6 * math.exp(-C) + 0.6 * math.exp(-2 * C) - 1, -5, 5)
    assert ess.bound[2] == pytest.approx(ref2, abs=1e-6)
    assert ess.nominal[2] < ess.bound[2]
    assert ess.gamma0 == pytest.approx(1.2, rel=1e-6)        # |0.6| + |-0.6|: not strongly stable


def test_mu_lower_is_a_lower_bound():
    from jaxctcr._certify.neutral import difference_operator, mu_lower
    sys_ = DelaySystem(-np.eye(2), np.zeros((2, 2, 2)),
                       neutral=[[[0.3, 0.2], [-0.1, 0.1]], [[0.0, 0.25], [0.2, -0.2]]])
    a, K = difference_operator(sys_)
    tau = np.array([1.0, math.pi / 2])
    rng = np.random.default_rng(0)
    for sigma in (-0.5, -0.2, 0.0):
        mu = mu_lower(a, K, tau, sigma)
        s = sigma + rng.uniform(0, 3, 20000) + 1j * rng.uniform(0, 400, 20000)
        D = np.array([np.sum(a * np.exp(-z * (K @ tau))) for z in s])
        assert 0 <= mu <= np.abs(D).min()


# --------------------------------------------------------------------------------------------
# Roots and counts
# --------------------------------------------------------------------------------------------

CASES = [(-1.0, 0.5, 0.3, 1.0), (-1.0, 0.5, 0.3, 3.0), (0.2, 0.5, 0.3, 1.0), (-2.0, 1.0, -0.5, 2.0),
         (-0.5, -1.5, 0.8, 1.5)]


@pytest.mark.parametrize("a,b,c,tau", CASES)
def test_scalar_roots_against_numpy(a, b, c, tau):
    res = jaxctcr.rightmost_roots(scalar(a, b, c), [[tau]], count=4)
    assert res.verified[0], res.diagnosis[0]
    cd = math.log(abs(c)) / tau
    assert res.essential_spectrum_bound[0] == pytest.approx(cd)
    line = res.certificate_line[0]
    assert cd < line
    ref = numpy_roots(a, b, c, tau, line)
    got = [z for z in res.roots[0] if np.isfinite(z)]
    assert len(got) == min(4, len(ref))
    for z, r in zip(got, ref):
        assert abs(z - r) < 1e-9 * (1 + abs(r))
    nu_ref = numpy_count(a, b, c, tau, 0.0) if line < 0 else None
    assert res.nu[0] == nu_ref
    assert bool(res.stable[0]) == (nu_ref == 0 and (got[0].real < 0 if got else line < 0))
    assert res.chain_side[0] == _chain_side_closed_form(a, b, c, tau)
    assert res.rightmost_attained[0] == bool(got)


@pytest.mark.parametrize("a,b,c,tau", CASES[:3])
def test_count_right_roots_against_numpy(a, b, c, tau):
    cd = math.log(abs(c)) / tau
    sig = np.array([cd + 0.1, 0.5 * cd, -0.05, 0.4])
    got = jaxctcr.count_right_roots(scalar(a, b, c), np.full((4, 1), tau), sig)
    assert got.tolist() == [numpy_count(a, b, c, tau, s) for s in sig]
    # left of the essential spectrum nothing is counted: NaN, never a number
    assert np.isnan(jaxctcr.count_right_roots(scalar(a, b, c), [[tau]], cd - 0.1)).all()


def test_nu_infinite_where_the_chain_is_right_of_zero():
    res = jaxctcr.rightmost_roots(scalar(-1.0, 0.5, -2.0), [[1.0], [0.5]])
    assert res.verified.all() and res.nu_infinite.all()
    assert np.isinf(res.nu).all() and not res.stable.any() and np.isinf(res.gamma).all()
    np.testing.assert_allclose(res.essential_spectrum_bound, np.log(2.0) / np.array([1.0, 0.5]))


def test_retarded_unchanged_and_neutral_quasi_polynomial_agrees():
    # the same system as a quasi-polynomial s + 1 - (0.3 s + 0.5) e^{-s tau}
    qp = QuasiPolynomial([[0], [1]], [[1.0, 1.0], [-0.3, -0.5]])
    r1 = jaxctcr.rightmost_roots(qp, [[1.0]], count=2)
    r2 = jaxctcr.rightmost_roots(scalar(-1.0, 0.5, 0.3), [[1.0]], count=2)
    np.testing.assert_allclose(r1.roots, r2.roots, rtol=1e-10)
    ret = jaxctcr.rightmost_roots(DelaySystem([[-1.0]], [[[0.5]]]), [[1.0]])
    assert type(ret).__name__ == "RightmostRoots"


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------

def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return subprocess.run([sys.executable, "-m", "jaxctcr.cli", *args], capture_output=True, text=True, env=env)


def test_cli_roots_essential_spectrum_bound(tmp_path):
    p = tmp_path / "n.json"
    p.write_text(json.dumps(scalar(-1.0, 0.5, 0.3).to_json()))
    u = tmp_path / "u.json"
    u.write_text(json.dumps(scalar(-1.0, 0.5, -2.0).to_json()))
    r = _cli("roots", str(p), "--tau", "1", "--tau", "3", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [o["essential_spectrum_bound"] for o in out] == pytest.approx([math.log(0.3), math.log(0.3) / 3])
    assert all(o["verified"] and o["nu"] == 0 for o in out)
    r = _cli("roots", str(u), "--tau", "1", "--json")
    o = json.loads(r.stdout)[0]
    assert o["nu"] is None and "infinite" in o["nu_infinite"] and o["essential_spectrum_bound"] == pytest.approx(math.log(2))
    r = _cli("roots", "cart-pendulum", "--tau", "0.1", "0.05", "--json")
    o = json.loads(r.stdout)[0]
    assert o["essential_spectrum_bound"] is None and "retarded" in o["essential_spectrum"]


def test_retarded_only_computations_refuse_neutral_systems():
    """CTCR (crossing_set, crossing_curves, stability_map, stability_intervals, omega_bound) and schedule
    accept neutral systems now (tests/test_neutral_ctcr.py); the fast grid continuation still refuses."""
    sys2 = DelaySystem([[-1.0]], [[[0.2]], [[0.1]]], neutral=[[[0.3]], [[0.1]]])
    with pytest.raises(NeutralSystemError, match="neutral systems yet"):
        jaxctcr.fast_rightmost_grid(sys2, [[0.1, 0.2]])


def test_public_surface():
    assert jaxctcr.essential_spectrum_bound(scalar(-1.0, 0.5, 0.3), [[2.0]]).bound[0] == pytest.approx(math.log(0.3) / 2)
    assert isinstance(jaxctcr.rightmost_roots(scalar(-1.0, 0.5, 0.3), [[1.0]]), jaxctcr.NeutralRightmostRoots)


def test_two_state_two_delay_system_against_numpy_det():
    """A 2-state system with two delays and neutral matrices in both (cross terms in D): roots are
    zeros of the numpy determinant, and the count right of a line just left of the rightmost pair
    matches a plain-numpy argument principle on a rectangle that holds every root right of it
    (|det - s^2 D| <= a_1 |s| + a_0 and |D| >= 1 - sum_k |d_k| e^{-sigma h_k}, by hand below)."""
    A0 = np.array([[0, 1.0], [-2, -1.5]])
    A = np.array([[[0, 0], [0.5, 0.0]], [[0, 0], [-0.3, 0.2]]])
    E = np.array([[[0, 0], [0, 0.3]], [[0.1, 0], [0, -0.2]]])
    sys_ = DelaySystem(A0, A, neutral=E)
    tau = np.array([1.0, math.sqrt(2.0)])

    def det(s):
        z = np.exp(-np.multiply.outer(s, tau))
        M = (s[..., None, None] * (np.eye(2) - np.einsum("...j,jab->...ab", z, E)) - A0
             - np.einsum("...j,jab->...ab", z, A))
        return M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]

    res = jaxctcr.rightmost_roots(sys_, [tau], count=2)
    assert res.verified[0]
    z0 = res.roots[0, 0]
    assert abs(det(np.array([z0]))[0]) < 1e-10
    sigma = z0.real - 0.02
    # D(s) = (1 - 0.1 z2)(1 - 0.3 z1 + 0.2 z2): |D| >= 1 - sum |d_k| e^{-sigma h_k} on Re s >= sigma
    d = [(0.3, 1.0), (0.1, tau[1]), (0.03, tau[0] + tau[1]), (0.02, 2 * tau[1])]
    mu = 1 - sum(c * math.exp(-sigma * h) for c, h in d)
    assert mu > 0
    # the lower-degree terms of det are bounded by a_1 |s| + a_0 with a_1, a_0 <= 50 here (every
    # entry of A0, A_j, E_j is at most 2 in modulus, at most 4 terms, e^{-sigma h} <= 5): |s| <= R
    assert max(math.exp(-sigma * h) for _, h in d) < 5
    R = max(1.0, 100.0 / mu) + 1.0
    # sampled on the rectangle's boundary (the bound above is generous; the count is checked stable)
    counts = []
    for Rr in (R, 1.5 * R):
        corners = [sigma - 1j * Rr, sigma + Rr - 1j * Rr, sigma + Rr + 1j * Rr, sigma + 1j * Rr, sigma - 1j * Rr]
        st = []
        for p, q in zip(corners[:-1], corners[1:]):
            v = det(np.linspace(p, q, 1_000_001))
            st.append(np.angle(v[1:] / v[:-1]))
        st = np.concatenate(st)
        assert np.max(np.abs(st)) < 1.0           # every phase step well below pi: unwrapped correctly
        counts.append(round(float(np.sum(st)) / (2 * np.pi)))
    assert counts[0] == counts[1]
    assert jaxctcr.count_right_roots(sys_, [tau], sigma)[0] == counts[0] == 2
