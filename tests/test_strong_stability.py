"""The rigorous closed-polydisc strong-stability test of a quasi-polynomial's difference operator
(jaxctcr._ctcr.neutral.polydisc_test, strong_stability). References are independent of the code:

* P = 1 - a z1 - b z2 (real a, b): zero-free on the closed bidisc iff |a| + |b| < 1 (|a z1 + b z2| <= |a| + |b|
  with equality at z = (sgn a, sgn b)).
* P = 1 - a z1 - b z2 - c z1 z2, a, b, c > 0: iff a + b + c < 1 (the same, equality at z = (1, 1)).
* P = 1 + 0.5 z1 - 2 z2: |P| >= 2 - 1.5 > 0 on the torus and P(z1, 1) = -1 + 0.5 z1 has its zero at 2, yet
  P(0, z2) = 1 - 2 z2 vanishes at 1/2 (and P = 0 at z2 = (1 + 0.5 z1) / 2 for every |z1| <= 1): the third
  check matters. P = 1 - 2 z1 z2: |P| >= 1 on the torus, P(z, 1) = 1 - 2 z vanishes at 1/2.
* state space (n = 2, two delays): gamma0 = max_theta rho(E1 e^{i theta1} + E2 e^{i theta2}) by numpy eigvals on
  a 400 x 400 grid (rho(E1 + E2 e^{i(theta2 - theta1)}) up to the phase: one angle suffices).
* univariate counts against numpy roots of polynomials with known roots.
"""

import math

import numpy as np
import pytest

from jaxctcr import DelaySystem, NeutralSystemError, to_quasi_polynomial
from jaxctcr._ctcr.neutral import disc_zero_count, polydisc_test, strong_stability, fan
from jaxctcr._core.system import QuasiPolynomial

K2 = [[0, 0], [1, 0], [0, 1]]


@pytest.mark.parametrize("a,b", [(0.45, 0.5), (0.55, 0.5), (-0.45, 0.5), (0.3, -0.69), (0.3, -0.72),
                                 (-0.2, -0.79), (-0.2, -0.81)])
def test_linear_bidisc_closed_form(a, b):
    r = polydisc_test([1.0, -a, -b], K2)
    expect = abs(a) + abs(b) < 1
    assert (r.zero_free is True) == expect
    if expect:
        assert r.torus_min == pytest.approx(1 - abs(a) - abs(b), abs=1e-9) or 0 < r.torus_min <= 1 - abs(a) - abs(b)


@pytest.mark.parametrize("a,b,c", [(0.3, 0.3, 0.39), (0.3, 0.3, 0.41), (0.1, 0.6, 0.28), (0.1, 0.6, 0.31)])
def test_cross_term_closed_form(a, b, c):
    r = polydisc_test([1.0, -a, -b, -c], [[0, 0], [1, 0], [0, 1], [1, 1]])
    assert (r.zero_free is True) == (a + b + c < 1)
    if a + b + c < 1:
        assert 0 < r.torus_min <= 1 - a - b - c + 1e-12


def test_torus_passes_but_interior_zero():
    from jaxctcr._ctcr.neutral import torus_min_lower
    for a, K in [([1.0, 0.5, -2.0], K2), ([1.0, -2.0], [[0, 0], [1, 1]])]:
        assert torus_min_lower(a, K)[0] > 0.4                   # zero-free on T^2
        r = polydisc_test(a, K)
        assert r.zero_free is False and "|z| < 1" in r.reason
    # the second univariate check (P(0, z2)) is the one that catches 1 + 0.5 z1 - 2 z2
    assert "P(0, z)" in polydisc_test([1.0, 0.5, -2.0], K2).reason


def test_disc_zero_count_against_known_roots():
    rng = np.random.default_rng(3)
    for _ in range(20):
        roots = rng.uniform(0.1, 1.9, 5) * np.exp(1j * rng.uniform(0, 2 * np.pi, 5))
        roots = roots[np.abs(np.abs(roots) - 1) > 0.05]
        c = np.poly(roots)[::-1]                                  # ascending powers
        count, lower, why = disc_zero_count(c)
        assert count == int(np.sum(np.abs(roots) < 1)) and lower > 0, why
        zs = np.exp(1j * np.linspace(0, 2 * np.pi, 20001))
        assert lower <= np.abs(np.polyval(c[::-1], zs)).min()
    assert disc_zero_count([1.0, -1.0])[0] is None             # zero at z = 1 on the circle


def test_zero_columns_one_delay_and_many():
    # a delay absent from D (zero column) is dropped; m = 1 is |roots| of a univariate
    r = polydisc_test([1.0, -0.4, 0.3], [[0, 0, 0], [2, 0, 0], [0, 0, 3]])
    assert r.zero_free is True and r.delays == (1, 3)
    c = np.array([1.0, 0.3, -0.4, 0.2])                           # 1 + 0.3 z - 0.4 z^2 + 0.2 z^3
    expect = bool(np.all(np.abs(np.roots(c[::-1])) > 1))
    assert (polydisc_test(c, [[0], [1], [2], [3]]).zero_free is True) == expect
    c2 = np.array([1.0, 0.3, -1.6, 0.2])                          # a root inside the disc
    assert not np.all(np.abs(np.roots(c2[::-1])) > 1)
    assert polydisc_test(c2, [[0], [1], [2], [3]]).zero_free is False
    with pytest.raises(NeutralSystemError, match="ill-posed"):
        polydisc_test([0.0, 1.0], [[0, 0], [1, 0]])
    # four delays: 1 - sum a_j z_j, closed form sum |a_j| < 1
    K4 = np.vstack([np.zeros(4, int), np.eye(4, dtype=int)])
    assert polydisc_test([1.0, -0.2, 0.25, -0.2, 0.3], K4).zero_free is True
    assert polydisc_test([1.0, -0.2, 0.25, -0.3, 0.3], K4).zero_free is not True
    r5 = polydisc_test([1.0] + [0.1] * 5, np.vstack([np.zeros(5, int), np.eye(5, dtype=int)]))
    assert r5.zero_free is None and "at most 4" in r5.reason


def _gamma0_ref(E1, E2, G=400):
    th = np.linspace(0, 2 * np.pi, G, endpoint=False)
    return max(np.abs(np.linalg.eigvals(E1 + E2 * np.exp(1j * t))).max() for t in th)


def test_agrees_with_state_space_gamma0():
    rng = np.random.default_rng(11)
    seen = {True: 0, False: 0}
    for _ in range(40):
        E1, E2 = rng.normal(0, 0.35, (2, 2, 2))
        g = _gamma0_ref(E1, E2)
        if abs(g - 1) < 1e-3:
            continue
        qp = to_quasi_polynomial(DelaySystem(-np.eye(2), [np.zeros((2, 2))] * 2, neutral=[E1, E2]))
        r = polydisc_test(qp.coeffs[:, 0], qp.exponents)
        assert (r.zero_free is True) == (g < 1), (g, r)         # the verdict: proven iff gamma0 < 1
        if g < 1:
            assert r.torus_min > 0
        seen[g < 1] += 1
    assert seen[True] >= 5 and seen[False] >= 5


def test_strong_stability_quasi_polynomial_verdict():
    ok = QuasiPolynomial(np.array(K2), np.array([[1.0, 1.0], [-0.45, 0.0], [-0.5, 0.0]]))
    bad = QuasiPolynomial(np.array([[0, 0], [1, 0], [0, 1]]), np.array([[1.0, 1.0], [0.5, 0.0], [-2.0, 0.0]]))
    pts = fan(2, [0, 1], {}, np.array([1.0, 1.0]), n=5)
    s = strong_stability(ok, pts)
    assert s.strongly_stable and s.method == "polydisc" and s.polydisc is True
    assert s.reason.startswith("strongly stable (proven: P(z) != 0 on the closed unit polydisc, min |P| on the torus >=")
    assert s.torus_min == pytest.approx(0.05, abs=1e-9) and s.worst < 0
    s = strong_stability(bad, pts)
    assert not s.strongly_stable and s.reason.startswith("not proven strongly stable:") and s.polydisc is False


def test_stability_map_of_quasi_polynomials():
    """End to end: the map of a quasi-polynomial counts NU only with the proof, and marks the area where
    P(0, z2) = 1 - 2 z2 vanishes at 1/2 (D = 1 + 0.5 e^{-s tau1} - 2 e^{-s tau2})."""
    import jaxctcr
    good = to_quasi_polynomial(DelaySystem([[-1.0]], [[[0.0]], [[-0.5]]], neutral=[[[0.3]], [[0.2]]]))
    sm = jaxctcr.stability_map(good, [0.5, 1.0], [0.5, 1.0])
    assert sm.strongly_stable is True and sm.strong_stability.startswith("strongly stable (proven:")
    bad = QuasiPolynomial(np.array(K2), np.array([[1.0, 1.0], [0.5, 0.0], [-2.0, -0.5]]))
    sm = jaxctcr.stability_map(bad, [0.5, 1.0], [0.5, 1.0])
    assert sm.strongly_stable is False and (sm.nu == -1).all()
    assert sm.strong_stability.startswith("not proven strongly stable:")
