"""The gradient of Re s_dom with respect to the delays (eq. (22) with its sign), by implicit
differentiation of the characteristic function at the certified rightmost root."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .._charfun.quasipoly import with_x64
from .._core.system import as_linear_dde
from .._core.validate import check_taus
from .engine import ROOTS_PER_POINT, _Engine

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial



class DecayGradient(NamedTuple):
    """The rightmost root and its delay gradient at one point.

    rightmost: s_dom (1/s, Im >= 0). gradient: (m,) d Re(s_dom) / d tau_j, 1/s^2 (the real part
    of eq. (22) with its sign). roots: the k rightmost roots; sensitivities: (k, m) complex
    ds_i/dtau_j. nonsmooth: another root shares Re(s_dom) (within ``tie``), so Re s_dom has no
    gradient there and ``gradient`` is that of the first listed root only. multiple: s_dom is a
    multiple root (the sensitivity is infinite; ``gradient`` is NaN).
    """

    rightmost: complex
    gradient: np.ndarray
    roots: np.ndarray
    sensitivities: np.ndarray
    nonsmooth: bool
    multiple: bool


@with_x64
def decay_gradient(system: DelaySystem | QuasiPolynomial, tau: ArrayLike, count: int = ROOTS_PER_POINT,
                   tie: float = 1e-8) -> DecayGradient:
    """Gradient of Re(s_dom) with respect to the delays at one point tau (seconds).

    By implicit differentiation of CE(s; tau) = 0 at s = s_dom: ds/dtau_j = -(dCE/dtau_j)/(dCE/ds),
    dCE/dtau_j from JAX autodiff of the characteristic function (eq. (20)), dCE/ds in closed form.
    ``tie`` (relative) decides when two roots share the rightmost real part.

    A neutral system: the certified roots right of its essential spectrum bound C_D; refused
    (NeutralSystemError, with the reason) where C_D >= 0, where no root attains the spectral
    abscissa, or where the roots could not be certified: Re s_dom has no gradient there.
    """
    m = as_linear_dde(system).n_delays
    t = check_taus(tau, m, "tau")
    if t.ndim != 1:
        raise ValueError(f"tau must be one delay point of shape ({m},); got shape {t.shape}")
    if as_linear_dde(system).is_neutral:
        return _neutral_decay_gradient(system, t, count, tie)
    eng = _Engine(system, count)
    roots, _ = eng.roots(t[None])
    S = eng.sensitivities(t[None], roots)[0]
    r = roots[0]
    s_dom = complex(r[0])
    second = r[1].real if r.size > 1 and np.isfinite(r[1]) else -np.inf
    nonsmooth = bool(second >= s_dom.real - tie * max(1.0, abs(s_dom.real)))
    grad = S[0].real
    multiple = not bool(np.all(np.isfinite(grad)))
    return DecayGradient(s_dom, grad, r, S, nonsmooth, multiple)


def _neutral_decay_gradient(system, tau, count: int, tie: float):
    """:func:`jaxctcr.decay_gradient` for a neutral system (called by it; here, not in _neutral, so that
    _neutral never imports the scheduler): the certified rightmost
    roots right of C_D (:func:`rightmost_roots`) and their delay sensitivities ds/dtau_j =
    -(dCE/dtau_j)/(dCE/ds) of the neutral characteristic function. Refused (NeutralSystemError,
    naming the reason) where Re s_dom has no gradient: C_D >= 0 (infinitely many roots with
    Re s >= 0, no rightmost root), no root attains the spectral abscissa (it may be the supremum
    C_D), or the point could not be certified."""
    import warnings

    import jax.numpy as jnp

    from .._charfun.quasipoly import qp_arrays, x64
    from .._roots.neutral import rightmost_roots
    from .engine import _sensitivity_batch
    from .._core.system import NeutralSystemError

    t = np.asarray(tau, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = rightmost_roots(system, t[None], count)
    where = f"decay_gradient at tau = {t.tolist()} s"
    cd = float(res.essential_spectrum_bound[0])
    if res.nu_infinite[0]:
        raise NeutralSystemError(
            f"{where}: the essential spectrum bound C_D = {cd:.6g} >= 0, so infinitely many roots have Re s >= 0 "
            "and there is no rightmost root to differentiate; choose delays where the difference operator is "
            "strongly stable (C_D < 0, see essential_spectrum_bound)")
    if not res.verified[0]:
        raise NeutralSystemError(
            f"{where}: the rightmost roots could not be certified ({res.diagnosis[0]}); a gradient of an "
            "uncertified root is not reported. Try a higher order via rightmost_roots(order=...) to see why")
    if not res.rightmost_attained[0]:
        line = float(res.certificate_line[0])
        raise NeutralSystemError(
            f"{where}: no root lies right of the certificate line Re s = {line:.6g} (C_D = {cd:.6g}): the spectral "
            "abscissa lies in [C_D, line] and may be the supremum C_D, attained by no root, so Re s_dom has no "
            "gradient here; the essential spectrum bound C_D(tau) is what limits the decay at this point")
    r = np.asarray(res.roots[0])
    good = np.isfinite(r)
    with x64():
        qpa = qp_arrays(system)
        S = np.array(_sensitivity_batch(qpa, jnp.asarray(np.where(good, r, 0.0)[None]), jnp.asarray(t[None])))[0]
    S[~good] = np.nan
    s_dom = complex(r[0])
    second = r[1].real if r.size > 1 and np.isfinite(r[1]) else -np.inf
    nonsmooth = bool(second >= s_dom.real - tie * max(1.0, abs(s_dom.real)))
    grad = S[0].real
    multiple = bool(res.multiple[0, 0]) or not bool(np.all(np.isfinite(grad)))
    return DecayGradient(s_dom, grad, r, S, nonsmooth, multiple)
