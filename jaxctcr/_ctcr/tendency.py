"""CTCR, step 2: root tendencies (eqs. (22)-(23)) and Proposition 2.

At a crossing point (omega, tau), s = i omega is a root of CE(s; tau) (eq. (20)). Implicit
differentiation of CE(s(tau), tau) = 0 gives the root sensitivity

    ds/dtau_j = -(dCE/dtau_j) / (dCE/ds)   at s = i omega                  (eq. (22), sign restored)

(the paper prints it without the minus sign; on x' = -x(t - tau), CE = s + e^{-s tau}, the root i
crosses to the right at tau = pi/2, where ds/dtau = 1/(1 + i pi/2) has a positive real part) and
the root tendency

    RT_j = sgn Re(ds/dtau_j)                                                 (eq. (23))

RT_j = +1: increasing tau_j alone pushes the pair +-i omega into the right half plane (NU += 2).

Proposition 2 (as the paper states it): RT_j is invariant when tau_j alone is shifted by multiples
of 2 pi / omega (the other delays fixed). Proof: with D_l = sum_k k_l p_k e^{-s h_k}, one has
dCE/dtau_j = -s D_j (invariant under every shift) and a shift of tau_l by 2 pi/omega changes dCE/ds
by -(2 pi/omega) D_l, so Re(ds/dtau_j) = Re(s D_j conj(dCE/ds)) / |dCE/ds|^2 changes by
-(2 pi/omega) Re(s |D_j|^2) = 0 for l = j (s is imaginary) but in general not for l != j: RT_j may
change under shifts of another delay. A violation therefore means a bug or a degenerate point
(tangency RT_j = 0, multiple root), which the crossing curves flag per point.

The derivative dCE/dtau_j is taken by JAX autodiff (:func:`jaxctcr._charfun.quasipoly.root_sensitivity`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import bucket, pad_rows, to_device
from .._runtime.cache import CachedKernel
from .._charfun.quasipoly import characteristic_and_ds, qp_arrays, root_sensitivity, with_x64
from .._core.results import FieldsJson
from .._core.system import to_quasi_polynomial

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike
    from typing import Sequence
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial

#: |Re(ds/dtau_j)| <= TANGENCY_TOL |ds/dtau_j| counts as RT_j = 0 (a tangential, non-crossing touch).
TANGENCY_TOL = 1e-9
#: |dCE/ds| max(1, |s|) / scale below this flags a (numerically) multiple imaginary root.
MULTIPLE_TOL = 1e-7


def _sens_single(qp, w, tau):
    s = 1j * w
    S = root_sensitivity(qp, s, tau)
    f, df, scale = characteristic_and_ds(qp, s, tau)
    scale = jnp.maximum(scale, 1e-300)
    return S, jnp.abs(df) * jnp.maximum(1.0, jnp.abs(s)) / scale, jnp.abs(f) / scale


def _sens_arrays(qp, w, taus):
    return jax.vmap(_sens_single, in_axes=(None, 0, 0))(qp, w, taus)


_sens_batch = CachedKernel(_sens_arrays)


#: Static batch sizes of the sensitivity kernel (the crossing sweep's; one compilation each).
_BUCKETS = (2048, 16384)


def _bucketed(qp, omega, taus):
    """The sensitivity kernel in chunks of one static size (beyond the largest bucket the points go
    in chunks of it: a curve set of any size compiles no new shape)."""
    n = omega.shape[0]
    N = bucket(n, _BUCKETS, cap=True)
    parts = []
    for a in range(0, n, N):
        o, t = omega[a:a + N], taus[a:a + N]
        S, mult, res = _sens_batch(qp, to_device(pad_rows(o, N)), to_device(pad_rows(t, N)))
        parts.append((np.asarray(S)[:o.shape[0]], np.asarray(mult)[:o.shape[0]], np.asarray(res)[:o.shape[0]]))
    return tuple(np.concatenate(p) for p in zip(*parts))


@dataclasses.dataclass(frozen=True, eq=False)
class RootTendency(FieldsJson):
    """Root tendencies at crossing points.

    rt (P, m) int8: RT_j = sgn Re(ds/dtau_j) (0 where |Re| <= TANGENCY_TOL |ds/dtau_j|);
    sensitivity (P, m) complex: ds/dtau_j at s = i omega (units 1/s^2);
    multiple (P,) bool: a (numerically) multiple root at i omega;
    residual (P,) relative |CE(i omega; tau)|.
    """

    rt: np.ndarray
    sensitivity: np.ndarray
    multiple: np.ndarray
    residual: np.ndarray


def tendencies(qp_arrs, omega, taus) -> RootTendency:
    """Internal batched kernel: omega (P,), taus (P, m) -> RootTendency (no validation)."""
    omega = np.asarray(omega, dtype=np.float64).reshape(-1)
    taus = np.asarray(taus, dtype=np.float64).reshape(omega.size, -1)
    if omega.size == 0:
        m = taus.shape[1]
        return RootTendency(np.zeros((0, m), np.int8), np.zeros((0, m), complex), np.zeros(0, bool), np.zeros(0))
    from .._charfun.matrix import MatrixArrays

    if isinstance(qp_arrs, MatrixArrays):
        from .._charfun.matrix import tendency_batch

        S, mult, res = tendency_batch(qp_arrs, omega, taus)
    else:
        S, mult, res = _bucketed(qp_arrs, omega, taus)
    re = S.real
    rt = np.where(np.abs(re) <= TANGENCY_TOL * np.abs(S), 0, np.sign(re)).astype(np.int8)
    return RootTendency(rt, S, mult < MULTIPLE_TOL, res)


@with_x64
def root_tendency(system: DelaySystem | QuasiPolynomial, omega: ArrayLike, taus: ArrayLike) -> RootTendency:
    """Root tendencies RT_j = sgn Re(ds/dtau_j) (eqs. (22)-(23)) at crossing points.

    Arguments:
        system: DelaySystem or QuasiPolynomial.
        omega: (P,) crossing frequencies, rad/s (s = i omega must be a root at taus).
        taus: (P, m) delays, seconds.
    """
    qp = to_quasi_polynomial(system)
    omega = np.asarray(omega, dtype=np.float64).reshape(-1)
    taus = np.asarray(taus, dtype=np.float64)
    if taus.ndim == 1:
        taus = taus[None] if omega.size == 1 else taus[:, None]
    if taus.shape != (omega.size, qp.n_delays):
        raise ValueError(f"taus must have shape ({omega.size}, {qp.n_delays}) (one delay point per omega); "
                         f"got {taus.shape}")
    if not (np.all(np.isfinite(omega)) and np.all(np.isfinite(taus))):
        raise ValueError("omega and taus must be finite")
    return tendencies(qp_arrays(qp), omega, taus)


@dataclasses.dataclass(frozen=True, eq=False)
class Proposition2Check(FieldsJson):
    """Proposition 2 at crossing points: ``consistent[p, j]`` is True where RT_j at the point equals
    RT_j at the point with tau_j alone moved back to its kernel value (theta_j / omega, theta_j in
    [0, 2 pi)); ``rt`` and ``rt_kernel`` are the two (P, m) tendencies compared."""

    consistent: np.ndarray
    rt: np.ndarray
    rt_kernel: np.ndarray

    @property
    def ok(self) -> bool:
        return bool(np.all(self.consistent))


def proposition2(qp_arrs, omega, taus, free=None, rt=None) -> Proposition2Check:
    """Internal: Proposition 2 check for the delays in ``free`` (0-based; default all)."""
    omega = np.asarray(omega, dtype=np.float64).reshape(-1)
    taus = np.asarray(taus, dtype=np.float64).reshape(omega.size, -1)
    m = taus.shape[1]
    free = tuple(range(m)) if free is None else tuple(free)
    if rt is None:
        rt = tendencies(qp_arrs, omega, taus).rt
    rt_k = np.array(rt, copy=True)
    consistent = np.ones(rt.shape, bool)
    period = 2 * np.pi / omega
    for j in free:
        t = taus.copy()
        t[:, j] = np.mod(taus[:, j], period)
        rk = tendencies(qp_arrs, omega, t).rt[:, j]
        rt_k[:, j] = rk
        consistent[:, j] = rk == rt[:, j]
    return Proposition2Check(consistent, np.asarray(rt), rt_k)


def tendencies_and_proposition2(qp_arrs, omega, taus, free=None):
    """Internal: (:func:`tendencies`, :func:`proposition2` with rt=its rt) at once. On the matrix
    path one SVD a point serves both (:func:`jaxctcr._ctcr.pencil.tendency_kernel_point`: the kernel
    points differ from the point by whole periods, where Delta(i omega) is the same matrix); the
    quasi-polynomial path calls the two."""
    from .._charfun.matrix import MatrixArrays

    omega = np.asarray(omega, dtype=np.float64).reshape(-1)
    taus = np.asarray(taus, dtype=np.float64).reshape(omega.size, -1)
    m = taus.shape[1]
    free = tuple(range(m)) if free is None else tuple(free)
    if not isinstance(qp_arrs, MatrixArrays) or omega.size == 0 or not free:
        T = tendencies(qp_arrs, omega, taus)
        return T, proposition2(qp_arrs, omega, taus, free, rt=T.rt)
    from .pencil import tendency_kernel_batch

    period = 2 * np.pi / omega
    tk = np.repeat(taus[:, None, :], len(free), axis=1)
    for i, j in enumerate(free):
        tk[:, i, j] = np.mod(taus[:, j], period)
    S, mult, res, Sk = tendency_kernel_batch(qp_arrs, omega, taus, tk)

    def sgn(z):
        return np.where(np.abs(z.real) <= TANGENCY_TOL * np.abs(z), 0, np.sign(z.real)).astype(np.int8)

    rt = sgn(S)
    T = RootTendency(rt, S, mult < MULTIPLE_TOL, res)
    rt_k = np.array(rt, copy=True)
    consistent = np.ones(rt.shape, bool)
    for i, j in enumerate(free):
        rt_k[:, j] = sgn(Sk[:, i, j])
        consistent[:, j] = rt_k[:, j] == rt[:, j]
    return T, Proposition2Check(consistent, np.asarray(rt), rt_k)


@with_x64
def check_proposition2(system: DelaySystem | QuasiPolynomial, omega: ArrayLike, taus: ArrayLike,
                       free: Sequence[int] | None = None) -> Proposition2Check:
    """Check Proposition 2 (RT_j invariant under shifts of tau_j alone by 2 pi/omega) at crossing points.

    Arguments: as :func:`root_tendency`; ``free`` the 0-based delays to check (default all).
    """
    qp = to_quasi_polynomial(system)
    omega = np.asarray(omega, dtype=np.float64).reshape(-1)
    taus = np.asarray(taus, dtype=np.float64).reshape(omega.size, qp.n_delays)
    return proposition2(qp_arrays(qp), omega, taus, free)
