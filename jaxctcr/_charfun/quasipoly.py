"""The characteristic quasi-polynomial as single-point JAX kernels.

CE(s; tau) = sum_k p_k(s) exp(-s h_k),  h_k = k . tau                     (eq. (20))
dCE/ds     = sum_k [p_k'(s) - h_k p_k(s)] exp(-s h_k)
dCE/dtau_j = -s sum_k k_j p_k(s) exp(-s h_k)
ds/dtau_j  = -(dCE/dtau_j) / (dCE/ds)     (implicit differentiation; eq. (22) with its sign)

Every kernel here works on ONE point (a scalar s, a delay vector tau of shape (m,)); callers vmap
once at their boundary. Kernels must run under float64 (see :func:`x64`): they check the dtype
of their inputs at trace time and refuse float32.
"""

from __future__ import annotations

import contextlib
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._core.system import QuasiPolynomial, to_quasi_polynomial
from .._runtime.memo import PerObject


@contextlib.contextmanager
def x64():
    """Enter JAX's float64 mode for the duration of a public call (no global side effect)."""
    with jax.enable_x64(True):
        yield


def with_x64(fn):
    """Decorator: run a public entry point under :func:`x64`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with x64():
            return fn(*args, **kwargs)

    return wrapper


def require_f64(*arrays):
    """Trace-time dtype guard: the numerics are float64/complex128 only."""
    for a in arrays:
        # (not jnp.asarray(a).dtype: under JAX 0.10 that compiles a `stage` for a numpy array)
        dt = a.dtype if isinstance(a, jax.Array) else jax.dtypes.canonicalize_dtype(np.result_type(a))
        if dt in (jnp.float32, jnp.complex64, jnp.float16, jnp.bfloat16):
            raise TypeError(
                f"jaxctcr kernels need float64/complex128 inputs, got {dt}; call them through the "
                "public API (which enters jax.enable_x64) or wrap the call in jaxctcr.x64()"
            )


class QPArrays(NamedTuple):
    """A quasi-polynomial as arrays: coeffs (K, n+1) highest degree first, exponents (K, m)."""

    coeffs: jax.Array
    exponents: jax.Array


_ARRAYS = PerObject()      # QuasiPolynomial -> its QPArrays (beside the user's object, never on it)


def qp_arrays(system) -> QPArrays:
    """The quasi-polynomial's kernel arrays (float64), made once per quasi-polynomial object (it is
    immutable) and shared by every layer that evaluates CE."""
    qp = to_quasi_polynomial(system)
    cached = _ARRAYS.get(qp)
    if cached is not None:
        return cached
    arrs = QPArrays(jnp.asarray(qp.coeffs, dtype=jnp.float64),
                    jnp.asarray(qp.exponents, dtype=jnp.float64))
    if arrs.coeffs.dtype == jnp.float64:      # (never keep a float32 copy made with x64 off)
        _ARRAYS.put(qp, arrs)
    return arrs


def _terms(qp: QPArrays, s, tau):
    """p_k(s), p_k'(s), exp(-s h_k), h_k and the backward-error scale of every term k
    (sum_i |c_ki| |s|^i |e^{-s h_k}|; Horner in s)."""
    require_f64(qp.coeffs, tau)
    s = jnp.asarray(s, dtype=jnp.complex128)
    n1 = qp.coeffs.shape[1]
    p = jnp.zeros(qp.coeffs.shape[0], dtype=jnp.complex128)
    dp = jnp.zeros_like(p)
    ap = jnp.zeros(qp.coeffs.shape[0], dtype=jnp.float64)
    r = jnp.abs(s)
    for i in range(n1):
        dp = dp * s + p
        p = p * s + qp.coeffs[:, i]
        ap = ap * r + jnp.abs(qp.coeffs[:, i])
    h = qp.exponents @ tau
    e = jnp.exp(-s * h)
    return p, dp, e, h, ap * jnp.abs(e)


def characteristic(qp: QPArrays, s, tau):
    """CE(s; tau) at one point."""
    p, _, e, _, _ = _terms(qp, s, tau)
    return jnp.sum(p * e)


def characteristic_and_ds(qp: QPArrays, s, tau):
    """(CE, dCE/ds, scale) at one point.

    scale = sum_k sum_i |c_ki| |s|^i |e^{-s h_k}| is the backward-error scale of the evaluation:
    |CE| / scale is the smallest relative perturbation of the coefficients that makes s an exact
    root, and the rounding error of evaluating CE is a small multiple of eps * scale. (The sum of
    the terms' moduli, sum_k |p_k(s) e^{-s h_k}|, collapses near a root of the delay-free
    polynomial when the delayed terms are exponentially small, and then rejected true roots.)"""
    p, dp, e, h, a = _terms(qp, s, tau)
    return jnp.sum(p * e), jnp.sum((dp - h * p) * e), jnp.sum(a)


def root_sensitivity(qp: QPArrays, s, tau):
    """ds/dtau_j = -(dCE/dtau_j)/(dCE/ds) at a root s of CE(.; tau), shape (m,).

    dCE/dtau is taken by JAX autodiff of :func:`characteristic` in tau (a real variable, complex
    output: forward mode), dCE/ds in closed form.
    """
    _, dce_ds, _ = characteristic_and_ds(qp, s, tau)
    dce_dtau = jax.jacfwd(lambda t: characteristic(qp, s, t))(tau)
    return -dce_dtau / dce_ds


def newton_polish(qp: QPArrays, s0, tau, iterations: int = 30):
    """Newton on CE(.; tau) from s0. Returns (s, relative residual |CE|/scale, |dCE/ds|*|s|/scale).

    The last value is small (<< 1) near a multiple root, where Newton converges only linearly and
    the root is accurate to about half the digits.
    """

    def body(_, s):
        f, df, _ = characteristic_and_ds(qp, s, tau)
        step = f / df
        step = jnp.where(jnp.isfinite(step), step, 0.0)
        # limit wild steps far from a root (keeps iterates bounded)
        lim = 10.0 * jnp.maximum(1.0, jnp.abs(s))
        step = jnp.where(jnp.abs(step) > lim, step * lim / jnp.abs(step), step)
        return s - step

    s = jax.lax.fori_loop(0, iterations, body, jnp.asarray(s0, dtype=jnp.complex128))
    f, df, scale = characteristic_and_ds(qp, s, tau)
    scale = jnp.maximum(scale, jnp.finfo(jnp.float64).tiny)
    return s, jnp.abs(f) / scale, jnp.abs(df) * jnp.maximum(1.0, jnp.abs(s)) / scale


def numpy_characteristic(system, s, tau):
    """Reference evaluation with numpy (independent of the JAX kernels; used by tests)."""
    qp: QuasiPolynomial = to_quasi_polynomial(system)
    return qp(s, np.asarray(tau, dtype=np.float64))
