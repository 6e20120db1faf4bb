"""The real-arithmetic kernels sum the terms in unrolled code for few terms and in a loop beyond
TERM_UNROLL: both give CE and dCE/ds of the quasi-polynomial (against numpy's complex evaluation),
agree with each other, and the loop's traced size does not grow with the number of terms."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jaxctcr import QuasiPolynomial
from jaxctcr._charfun import realce
from jaxctcr._charfun.quasipoly import x64


def _qp(K, n=5, seed=0, span=6):
    rng = np.random.default_rng(seed)
    exps = [[0, 0]] + [[int(a), int(b)] for a, b in rng.integers(0, span, (K - 1, 2)) if (a, b) != (0, 0)]
    coeffs = [rng.normal(size=n + 1)] + [rng.normal(size=int(rng.integers(1, n + 1))) for _ in exps[1:]]
    coeffs[0][0] = 1.0
    return QuasiPolynomial(exps, coeffs)


def _numpy_ce_ds(qp, s, tau):
    h = qp.exponents @ tau
    f = sum(np.polyval(c, s) * np.exp(-s * hk) for c, hk in zip(qp.coeffs, h))
    g = sum((np.polyval(np.polyder(c), s) - hk * np.polyval(c, s)) * np.exp(-s * hk)
            for c, hk in zip(qp.coeffs, h))
    return f, g


@pytest.mark.parametrize("K", [4, 30])
def test_ce_and_derivative_against_numpy(K):
    qp = _qp(K)
    assert (qp.coeffs.shape[0] - 1 > realce.TERM_UNROLL) == (K == 30)      # both branches covered
    tau = np.array([0.3, 0.7])
    s = np.array([0.2 + 1.3j, -1.0 + 4.0j, 2.5 - 0.5j])
    with x64():
        C, h = jnp.asarray(qp.coeffs), jnp.asarray(qp.exponents @ tau, dtype=jnp.float64)
        fr, fi, gr, gi, scale = jax.vmap(lambda z: realce._ce_ds(C, h, jnp.real(z), jnp.imag(z)))(jnp.asarray(s))
        mags = jnp.exp(-0.2 * h)
        line = realce._ce_ds_line(C, h, mags, jnp.zeros(C.shape[1]), 0.2, 1.3)
        line2 = realce._ce_ds2_line(C, h, mags, jnp.zeros(C.shape[1]), 0.2, 1.3)
    f_ref, g_ref = _numpy_ce_ds(qp, s, tau)
    bound = 1e-13 * np.asarray(scale)
    assert np.all(np.abs(np.asarray(fr) + 1j * np.asarray(fi) - f_ref) < bound)
    assert np.all(np.abs(np.asarray(gr) + 1j * np.asarray(gi) - g_ref) < 1e-12 * np.asarray(scale) * 10)
    # the line variants compute CE and CE' by the same operations as _ce_ds (their e^{-x h_k}
    # come from the caller: to rounding)
    tiny = 1e-15 * float(scale[0])
    assert np.isclose(float(line[0]), float(fr[0]), rtol=1e-15, atol=tiny)
    assert np.isclose(float(line[3]), float(gi[0]), rtol=1e-15, atol=10 * tiny)
    assert np.isclose(float(line2[0]), float(fr[0]), rtol=1e-14, atol=1e-15 * float(scale[0]))
    assert np.isclose(float(line2[2]), float(gr[0]), rtol=1e-14, atol=1e-14 * float(scale[0]))
    # the second derivative against a central difference of CE'
    eps = 1e-6
    d2 = (_numpy_ce_ds(qp, s[0] + eps, tau)[1] - _numpy_ce_ds(qp, s[0] - eps, tau)[1]) / (2 * eps)
    assert abs(complex(float(line2[4]), float(line2[5])) - d2) < 1e-6 * max(1.0, abs(d2))


def test_the_loop_equals_the_unrolled_sum(monkeypatch):
    qp = _qp(30, seed=3)
    tau = np.array([0.11, 0.05])
    with x64():
        C, h = jnp.asarray(qp.coeffs), jnp.asarray(qp.exponents @ tau, dtype=jnp.float64)
        loop = [float(v) for v in realce._ce_ds(C, h, jnp.float64(-0.4), jnp.float64(2.2))]
        monkeypatch.setattr(realce, "TERM_UNROLL", 1000)
        unrolled = [float(v) for v in realce._ce_ds(C, h, jnp.float64(-0.4), jnp.float64(2.2))]
    assert np.allclose(loop, unrolled, rtol=1e-14, atol=1e-14 * unrolled[-1])


def test_traced_size_does_not_grow_with_the_terms():
    def size(K):
        qp = _qp(K, seed=1, span=12)
        with x64():
            C = jax.ShapeDtypeStruct(qp.coeffs.shape, jnp.float64)
            h = jax.ShapeDtypeStruct((qp.coeffs.shape[0],), jnp.float64)
            x = jax.ShapeDtypeStruct((), jnp.float64)
            return len(jax.jit(realce._ce_ds).lower(C, h, x, x).as_text())

    k_small, k_large = (_qp(K, seed=1, span=12).coeffs.shape[0] for K in (20, 80))
    assert k_small > 12 and k_large > 2 * k_small
    small, large = size(20), size(80)
    assert abs(large - small) < 0.05 * small, (small, large)
