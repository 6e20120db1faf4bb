"""Rightmost roots: closed forms (Lambert W, Hayes), the paper's T1/T2, second methods
(numerical determinant, argument principle, a different discretisation), batching and errors."""

import numpy as np
import pytest
import scipy.special

import jaxctcr
from jaxctcr import DelaySystem, QuasiPolynomial, rightmost_roots, count_right_roots
from jaxctcr._roots.spectral import numpy_generator_matrix

from conftest import det_characteristic


def lambert_rightmost(a, tau):
    """x' = -a x(t - tau): rightmost root W_0(-a tau)/tau (principal branch is rightmost)."""
    return complex(scipy.special.lambertw(-a * tau, 0)) / tau


@pytest.mark.parametrize("tau", [0.1, 0.5, 1.0, 1.5, np.pi / 2 - 1e-3, np.pi / 2 + 1e-3, 2.5, 6.0])
def test_single_delay_lambert_w(tau):
    sys_ = DelaySystem([[0.0]], [[[-1.0]]])
    r = rightmost_roots(sys_, [tau], count=1)
    ref = lambert_rightmost(1.0, tau)
    assert r.verified
    assert abs(r.roots[0] - complex(ref.real, abs(ref.imag))) < 1e-10 * max(1, abs(ref))
    # stable iff tau < pi/2
    assert (r.nu == 0) == (tau < np.pi / 2)


def test_single_delay_crossing_at_pi_over_2():
    sys_ = DelaySystem([[0.0]], [[[-1.0]]])
    r = rightmost_roots(sys_, [np.pi / 2], count=1)
    # the root +-i sits on the axis (fl(pi/2) is 6e-17 from the crossing): on-axis, its candidate i
    assert not r.verified and str(r.diagnosis).startswith("on-axis: 2 roots in the strip")
    assert abs(r.candidates[0] - 1j) < 1e-10


def test_scalar_two_delay_equal_delays_reduce_to_lambert():
    a, b = 0.7, 1.3
    sys_ = DelaySystem([[0.0]], [[[-a]], [[-b]]])
    for tau in (0.2, 0.6, 1.1):
        r = rightmost_roots(sys_, [tau, tau])
        ref = lambert_rightmost(a + b, tau)
        assert abs(r.roots[0] - complex(ref.real, abs(ref.imag))) < 1e-10


def test_scalar_two_delay_hayes_crossing():
    # x' = -a x(t - tau1) - b x(t): for a > b > 0 the root crosses at omega = sqrt(a^2 - b^2),
    # tau1 = arccos(-b/a)/omega (Hayes 1950); stable below, unstable above.
    a, b = 2.0, 0.8
    sys_ = DelaySystem([[0.0]], [[[-a]], [[-b]]])
    omega = np.sqrt(a * a - b * b)
    tc = np.arccos(-b / a) / omega
    r = rightmost_roots(sys_, [[tc, 0.0], [tc - 1e-3, 0.0], [tc + 1e-3, 0.0]])
    assert not r.verified[0] and r.diagnosis[0].startswith("on-axis: 2 roots in the strip")   # on the curve
    assert abs(r.candidates[0, 0] - 1j * omega) < 1e-9
    assert r.nu[1] == 0 and r.nu[2] == 2


def test_rig_zero_delay_equals_eigenvalues(rig):
    r = rightmost_roots(rig, [0.0, 0.0], count=3)
    ev = np.linalg.eigvals(jaxctcr.zero_delay_matrix(rig))
    ev = ev[ev.imag >= 0]
    ev = ev[np.argsort(-ev.real)]
    np.testing.assert_allclose(r.roots, ev, rtol=1e-10)


@pytest.mark.parametrize("tau,printed", [(jaxctcr.T1, -2.75), (jaxctcr.T2, -3.0)])
def test_paper_rightmost_roots(rig, tau, printed):
    r = rightmost_roots(rig, np.array(tau), count=2)
    s = r.roots[0]
    # the paper prints Re(s_dom) rounded: -2.75 at T1, -3 at T2
    assert abs(s.real - printed) < 0.03
    assert r.verified and r.nu == 0
    # second method 1: the numerical determinant vanishes there (independent of the quasi-polynomial)
    scale = abs(det_characteristic(rig, s + 0.01, tau)) / 0.01
    assert abs(det_characteristic(rig, s, tau)) < 1e-9 * scale
    # second method 2: argument principle, one pair between Re s - 0.01 and Re s + 0.01, none right of it
    counts = count_right_roots(rig, np.array([tau, tau]), sigma=np.array([s.real + 0.01, s.real - 0.01]))
    assert counts.tolist() == [0, 2]
    # second method 3: raw collocation eigenvalues at a high order (numpy, N = 64)
    M = numpy_generator_matrix(jaxctcr.as_linear_dde(rig), tau, 64)
    ev = np.linalg.eigvals(M)
    top = ev[np.argmax(ev.real)]
    assert abs(top.real - s.real) < 1e-8 and abs(abs(top.imag) - s.imag) < 1e-8


def test_paper_values_to_more_digits(rig):
    # computed here (certified; cross-checked in test_paper_rightmost_roots); T2 settles faster
    r = rightmost_roots(rig, np.array([jaxctcr.T1, jaxctcr.T2]))
    np.testing.assert_allclose(r.roots[:, 0].real, [-2.757999863, -2.978096973], atol=2e-9)
    assert r.roots[1, 0].real < r.roots[0, 0].real


def random_stable_system(n, m, seed):
    rng = np.random.default_rng(seed)
    A0 = rng.normal(size=(n, n)) - 3.0 * np.eye(n)
    delayed = 0.5 * rng.normal(size=(m, n, n))
    return DelaySystem(A0, delayed)


@pytest.mark.parametrize("n,m,seed", [(3, 2, 1), (4, 3, 2), (2, 2, 3)])
def test_full_rank_multi_input_and_three_delays(n, m, seed):
    sys_ = random_stable_system(n, m, seed)
    rng = np.random.default_rng(seed + 10)
    taus = rng.uniform(0, 1.0, size=(6, m))
    r = rightmost_roots(sys_, taus, count=2)
    assert r.verified.all()
    for tau, roots in zip(taus, r.roots):
        for s in roots:
            scale = sum(abs(det_characteristic(sys_, s + d, tau)) for d in (1e-3, -1e-3, 1e-3j)) / 3e-3
            assert abs(det_characteristic(sys_, s, tau)) < 1e-8 * scale
        # nothing right of the rightmost root (argument principle with an independent line)
        assert count_right_roots(sys_, tau, sigma=roots[0].real + 1e-3) == 0


def test_state_space_and_companion_discretisations_agree():
    # the DelaySystem is collocated on (tau1, tau2); its quasi-polynomial's companion form on the
    # exponent combinations (tau1, tau2, tau1 + tau2, 2 tau1, ...): two different discretisations
    sys_ = random_stable_system(3, 2, 5)
    qp = sys_.to_quasi_polynomial()
    assert any(e.sum() > 1 for e in qp.exponents)   # cross terms present
    taus = np.array([[0.3, 0.2], [0.7, 0.1], [0.05, 0.9]])
    a = rightmost_roots(sys_, taus, count=2)
    b = rightmost_roots(qp, taus, count=2)
    np.testing.assert_allclose(a.roots, b.roots, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(a.nu, b.nu)


def test_quasi_polynomial_with_cross_term():
    # CE = s^2 + s + 2 + 0.5 e^{-s tau1} + 0.3 s e^{-s tau2} + 0.4 e^{-s (tau1 + tau2)}
    qp = QuasiPolynomial([[0, 0], [1, 0], [0, 1], [1, 1]],
                         [[1.0, 1.0, 2.0], [0.5], [0.3, 0.0], [0.4]])
    taus = np.array([[0.2, 0.5], [1.5, 2.5], [3.0, 0.1]])
    r = rightmost_roots(qp, taus, count=3)
    assert r.verified.all()
    for tau, roots in zip(taus, r.roots):
        for s in roots:
            assert abs(qp(s, tau)) < 1e-10 * max(1, abs(s)) ** 2
        assert count_right_roots(qp, tau, sigma=roots[0].real + 1e-4) == 0


def test_batched_equals_single_point(rig):
    rng = np.random.default_rng(3)
    taus = rng.uniform(0, 0.18, size=(3, 4, 2))
    batch = rightmost_roots(rig, taus, count=2)
    assert batch.roots.shape == (3, 4, 2) and batch.nu.shape == (3, 4)
    for idx in np.ndindex(3, 4):
        single = rightmost_roots(rig, taus[idx], count=2)
        np.testing.assert_allclose(single.roots, batch.roots[idx], rtol=1e-12, atol=1e-12)
        assert single.nu == batch.nu[idx]


def test_second_call_does_not_recompile(rig):
    from jaxctcr._roots.rightmost import _polish_kernel
    from jaxctcr._roots.spectral import rightmost_eigenvalues
    taus = np.array([[0.01, 0.02], [0.03, 0.04]])
    rightmost_roots(rig, taus)
    sizes = (_polish_kernel(30)._cache_size(), rightmost_eigenvalues._cache_size())
    assert sizes[0] >= 1                     # the polish ran through the (exported) kernel
    rightmost_roots(rig, taus + 0.001)
    assert (_polish_kernel(30)._cache_size(), rightmost_eigenvalues._cache_size()) == sizes


def test_float32_refused_by_kernels(rig):
    import jax.numpy as jnp
    from jaxctcr._charfun.quasipoly import characteristic, QPArrays
    qp32 = QPArrays(jnp.ones((2, 3), dtype=jnp.float32), jnp.zeros((2, 2), dtype=jnp.float32))
    with pytest.raises(TypeError, match="float64"):
        characteristic(qp32, 1.0 + 0j, jnp.zeros(2, dtype=jnp.float32))


def test_results_are_float64(rig):
    r = rightmost_roots(rig, [0.05, 0.05])
    assert r.roots.dtype == np.complex128


@pytest.mark.parametrize("taus,msg", [
    ([0.1], "last axis of length 2"),
    ([[0.1, 0.2, 0.3]], "last axis"),
    ([np.nan, 0.1], "NaN"),
    ([np.inf, 0.1], "NaN or inf"),
    ([-0.01, 0.1], "negative"),
    ("abc", "numeric"),
])
def test_bad_delays(rig, taus, msg):
    with pytest.raises(ValueError, match=msg):
        rightmost_roots(rig, taus)


def test_bad_count(rig):
    with pytest.raises(ValueError, match="count"):
        rightmost_roots(rig, [0.1, 0.1], count=0)


def test_double_root_is_flagged():
    # s + a e^{-s tau} with a tau = 1/e has the double root s = -1/tau (Lambert W branch point)
    sys_ = DelaySystem([[0.0]], [[[-np.exp(-1.0)]]])
    r = rightmost_roots(sys_, [1.0], count=2)
    assert r.multiple[0] and not r.multiple[1]
    assert abs(r.roots[0] + 1.0) < 1e-7          # Newton keeps about half the digits here
    assert r.verified and r.nu == 0


def test_certificate_line_never_above_zero_or_the_kth_root():
    # the line may sit in any gap below min(Re s_k, 0) (even one that straddles Re s = 0 must be cut
    # at 0, so that NU is covered by the count), away from every root, with a consistent count
    from jaxctcr._roots.rightmost import _certificate_lines
    mult = np.ones((1, 4), dtype=np.int64)
    for roots, bound in ((np.array([[5.0 + 0j, -0.1 + 0j, -3.0 + 1j, np.nan]]), 0.0),
                         (np.array([[5.0 + 0j, -3.0 + 1j, np.nan, np.nan]]), 0.0),
                         (np.array([[-1.0 + 2j, -1.5 + 0j, -4.0 + 0j, np.nan]]), -1.0)):
        lines, expected = _certificate_lines(roots, mult, 1)
        assert lines[0] <= bound
        finite = roots[0][np.isfinite(roots[0])]
        assert np.min(np.abs(finite.real - lines[0])) > 0.01
        right = finite[finite.real > lines[0]]
        assert expected[0] == sum(1 if z.imag == 0 else 2 for z in right)
