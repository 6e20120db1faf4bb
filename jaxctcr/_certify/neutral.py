"""Neutral systems: the difference operator, its essential spectrum, and certified roots right of it.

A neutral system x'(t) - sum_j E_j x'(t - tau_j) = A0 x(t) + sum_j A_j x(t - tau_j) (or a
quasi-polynomial whose delayed terms reach the delay-free degree n) has the characteristic
function

    CE(s) = s^n D(s) + R(s),   D(s) = sum_k a_k e^{-s h_k},   deg R's polynomials < n,

where a_k are the leading (degree-n) coefficients of the terms and h_k = k . tau; for a state-space
system D(s) = det(I - sum_j E_j e^{-s tau_j}), cross terms e^{-(tau1 + tau2) s} included. The roots
of CE form chains whose real parts tend to those of the roots of D (Hale & Verduyn Lunel 1993,
ch. 9; Michiels & Niculescu 2007, ch. 1).

**The essential spectrum bound.** With P(w) = sum_k a_k w^k (w_j = e^{-s tau_j}),

    C_D(tau) = sup { c : P(e^{-c tau_1 + i theta_1}, ..., e^{-c tau_m + i theta_m}) = 0 for some theta }

is the *robust* bound: the supremum of Re over the roots of D under arbitrarily small delay
perturbations (for rationally independent delays it is the nominal bound itself, by Kronecker's
theorem; for one delay the two agree). For commensurate delays the nominal
c_D(tau) = sup Re {s : D(s) = 0} may be smaller; :func:`essential_spectrum_bound` reports both. The
difference operator is *strongly stable* at tau when C_D(tau) < 0; for the state-space form this is
gamma_0 = max_theta rho(sum_j E_j e^{i theta_j}) < 1, independent of tau (Hale & Verduyn Lunel;
Michiels & Niculescu ch. 1). Where C_D >= 0 there are infinitely many roots with Re s >= 0 (under
arbitrarily small delay perturbations): NU is infinite, the point is not stable, gamma is +inf.

**The certificate right of C_D** (used by :func:`walk_counts`). On Re s >= sigma with
sigma > C_D, mu = inf_{Re s >= sigma} |D(s)| > 0 (bounded below rigorously by :func:`mu_lower`), and

    |CE(s) - s^n D(s)| <= sum_{i<n} a_i |s|^i,   a_i = sum_k |c_{k,i}| e^{-sigma h_k},

so for |s| >= R, mu R^n > sum_{i<n} a_i R^i (R >= 1), CE = s^n D (1 + eps) with |eps| < 1: no root
there. Unlike the retarded case the delayed terms do not vanish against s^n, so the tail is not the
phase of a polynomial: the argument principle on the rectangle [sigma, X] x [-Omega, Omega]
(Omega >= R, X -> oo; conjugate symmetry halves it) gives, with the unwrapped phase changes
Delta_CE and Delta_D of CE and D along s = sigma + i w, w: 0 -> Omega, and s_e = sigma + i Omega,

    Z(sigma) = [ n Arg(s_e) + Delta_D + Arg(CE(s_e) / (s_e^n D(s_e))) - Delta_CE ] / pi.

Proof sketch: along the top side x + i Omega (x from X down to sigma), CE = s^n D (1 + eps); the
phase of s^n moves by n Arg(s_e) (from 0 at X = oo), that of 1 + eps stays within pi/2 and ends at
its principal value, and that of D equals its change along the real axis from +oo to sigma (zero:
D is real and nonzero there) followed by the line from sigma to s_e, because D has no zero in
Re s >= sigma. The right side contributes nothing as X -> oo (CE ~ a_0 s^n). For a retarded system
D = a_0 and the formula is the usual n/2 - Delta/pi. Both phase changes come from the rigorous
adaptive walk of :mod:`jaxctcr._certify.certificate` (D is walked as a quasi-polynomial of degree 0).
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .._core.system import NeutralSystemError, QuasiPolynomial, as_linear_dde, is_neutral, to_quasi_polynomial
from .._core.validate import check_taus
from .._core.results import FieldsJson
from .walk import AP_PASS_CAP, AP_STEPS, _abs_polys, _walk_batch

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem

#: Distance of the lowest certificate line right of C_D, in units of 1/h_max (and at most |C_D|/2).
NEUTRAL_MARGIN = 0.05
#: Torus grid sizes of the C_D estimate (per theta dimension, by the number of other delays).
THETA_GRID = {1: 512, 2: 48}
#: Evaluations allowed for the rigorous lower bound mu of |D| on Re s >= sigma (per point).
MU_BUDGET = 2_000_000


def difference_operator(system):
    """(a, K): D(s) = sum_k a_k e^{-s K[k] . tau}, the leading coefficients of the quasi-polynomial
    (a_0, of the delay-free term, first)."""
    qp = to_quasi_polynomial(system)
    return np.asarray(qp.coeffs[:, 0], dtype=np.float64), np.asarray(qp.exponents, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# The difference operator at one delay point
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Operator:
    """P restricted to the delays that are > 0 and appear: a0 (merged constant), a (K,), K (K, v)
    exponents on those delays, tau_v (v,) their delays, h (K,)."""

    a0: float
    a: np.ndarray
    K: np.ndarray
    tau_v: np.ndarray

    @property
    def h(self):
        return self.K @ self.tau_v


def _operator(a, K, tau) -> _Operator:
    tau = np.asarray(tau, dtype=np.float64)
    pos = tau > 0
    Kp = K[:, pos]
    const = ~np.any(Kp > 0, axis=1)
    a0 = float(np.sum(a[const]))
    scale = float(np.sum(np.abs(a)))
    if abs(a0) <= 1e-12 * scale:
        zero = [f"tau{j + 1}" for j in np.nonzero(~pos)[0]]
        raise NeutralSystemError(
            f"the neutral system is ill-posed at tau = {tau.tolist()}: with {', '.join(zero) or 'these delays'} = 0 "
            "the leading coefficient of the characteristic function vanishes (I - sum of the E_j of the zero "
            "delays is singular: the difference operator is not atomic at zero); use delays > 0 there")
    keep = ~const & (a != 0)
    Kk = Kp[keep]
    used = np.any(Kk > 0, axis=0) if Kk.size else np.zeros(Kp.shape[1], bool)
    return _Operator(a0, a[keep], Kk[:, used], tau[pos][used])


def _sum_abs(op: _Operator, c):
    return float(np.sum(np.abs(op.a) * np.exp(-c * op.h))) if op.a.size else 0.0


def _dominance_bound(op: _Operator) -> float:
    """The c with sum_k |a_k| e^{-c h_k} = |a0| (no zero of D right of it; -inf if none)."""
    if op.a.size == 0:
        return -math.inf
    target = abs(op.a0)
    lo, hi = -1.0, 1.0
    while _sum_abs(op, hi) >= target:
        hi = 2 * hi + 1
    while _sum_abs(op, lo) < target:
        lo = 2 * lo - 1
        if lo < -1e12:
            return -math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _sum_abs(op, mid) >= target:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * max(1.0, abs(hi)):
            break
    return hi


def one_delay_zeros(op: _Operator) -> np.ndarray:
    """One delay: D(s) = a0 + sum_k a_k z^k is a polynomial in z = e^{-s tau}; its zeros z (the
    chains of zeros of D lie at Re s = -ln|z| / tau)."""
    deg = int(op.K[:, 0].max())
    c = np.zeros(deg + 1)
    c[0] += op.a0
    for ak, k in zip(op.a, op.K[:, 0]):
        c[k] += ak
    return np.roots(c[::-1])


def _one_delay_bound(op: _Operator) -> float:
    """Exact for one delay: the rightmost chain, Re s = max -ln|z| / tau over the zeros z of D."""
    z = one_delay_zeros(op)
    if z.size == 0:
        return -math.inf
    return float(np.max(-np.log(np.abs(z)))) / float(op.tau_v[0])


def _smallest_root_modulus(coef):
    """min |w| over the roots of sum_d coef[..., d] w^d (batched companion eigenvalues)."""
    deg = coef.shape[-1] - 1
    lead = coef[..., -1]
    scale = np.max(np.abs(coef), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mon = coef[..., :-1] / np.where(np.abs(lead) > 1e-14 * scale, lead, np.nan)[..., None]
    C = np.zeros(coef.shape[:-1] + (deg, deg), dtype=np.complex128)
    C[..., 0, :] = -mon[..., ::-1]
    if deg > 1:
        idx = np.arange(deg - 1)
        C[..., idx + 1, idx] = 1.0
    ok = np.all(np.isfinite(C), axis=(-2, -1))
    out = np.full(coef.shape[:-1], np.inf)
    if np.any(ok):
        ev = np.linalg.eigvals(C[ok])
        out[ok] = np.min(np.abs(ev), axis=-1)
    # a vanishing constant term is a root w = 0
    out = np.where(np.abs(coef[..., 0]) <= 1e-300, 0.0, out)
    return out


def _robust_bound(op: _Operator) -> float:
    """C_D for two or three delays: eliminate w_1 (roots of P in w_1) on a torus grid of the other
    phases; scan c down from the dominance bound to the first c where the smallest |w_1| reaches
    e^{-c tau_1}, then bisect. A zero is found exactly at the returned c (up to rounding), so it is
    a lower estimate of C_D; the certificate never relies on it (see :func:`mu_lower`)."""
    v = op.K.shape[1]
    j1 = int(np.argmax(op.K.max(axis=0)))
    others = [j for j in range(v) if j != j1]
    G = THETA_GRID.get(len(others))
    top = _dominance_bound(op)
    if G is None:
        return top                                          # four or more delays: the dominance bound
    th = np.stack(np.meshgrid(*([np.linspace(0, 2 * np.pi, G, endpoint=False)] * len(others)),
                              indexing="ij"), -1).reshape(-1, len(others))
    deg = int(op.K[:, j1].max())

    def H(c):
        w = np.exp(-c * op.tau_v[others][None, :] + 1j * th)        # (T, v-1)
        mon = np.prod(w[:, None, :] ** op.K[None, :, others], axis=-1)  # (T, K)
        coef = np.zeros((th.shape[0], deg + 1), dtype=np.complex128)
        coef[:, 0] += op.a0
        for d in range(deg + 1):
            sel = op.K[:, j1] == d
            if np.any(sel):
                coef[:, d] += mon[:, sel] @ op.a[sel]
        r = _smallest_root_modulus(coef)
        with np.errstate(divide="ignore"):
            g = -np.log(r) / op.tau_v[j1] - c
        return float(np.nanmax(g))

    span = 1.0 / float(np.min(op.tau_v))
    step = 0.02 * span
    hi = top
    c = hi
    for _ in range(2000):
        c = hi - step
        if H(c) >= 0:
            break
        hi = c
        step *= 1.1
    else:
        return top
    lo = c
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if H(mid) >= 0:
            lo = mid
        else:
            hi = mid
    return lo


def _commensurate_base(tau_v, max_den: int = 12):
    r = tau_v / tau_v.min()
    fr = [Fraction(float(x)).limit_denominator(max_den) for x in r]
    if any(abs(float(f) - x) > 1e-12 * x for f, x in zip(fr, r)):
        return None
    den = math.lcm(*[f.denominator for f in fr])
    return float(tau_v.min()) / den, [int(f * den) for f in fr]


def _nominal_bound(op: _Operator, robust: float) -> float:
    """sup Re of the roots of D at exactly these delays: for commensurate delays (ratios p/q, q <= 12)
    D is a polynomial in z = e^{-s b}; otherwise the robust bound (rationally independent delays)."""
    if op.K.shape[1] <= 1:
        return robust
    cb = _commensurate_base(op.tau_v)
    if cb is None:
        return robust
    base, mult = cb
    degs = op.K @ np.asarray(mult, dtype=np.int64)
    if degs.max() > 600:
        return robust
    c = np.zeros(int(degs.max()) + 1)
    c[0] += op.a0
    np.add.at(c, degs, op.a)
    z = np.roots(np.trim_zeros(c[::-1], "f"))
    return float(np.max(-np.log(np.abs(z)))) / base if z.size else -math.inf


def _bounds_point(a, K, tau):
    op = _operator(a, K, tau)
    if op.a.size == 0:
        return -math.inf, -math.inf
    if op.K.shape[1] == 1:
        b = _one_delay_bound(op)
        return b, b
    rob = _robust_bound(op)
    return rob, _nominal_bound(op, rob)


# --------------------------------------------------------------------------------------------
# A rigorous lower bound of |D| on a half-plane
# --------------------------------------------------------------------------------------------

def mu_lower(a, K, tau, sigma) -> float:
    """A rigorous lower bound of inf { |D(s)| : Re s >= sigma } (0 where none could be shown).

    |D(x + i y)| >= min over the torus of |P(e^{-x tau + i theta})| (the phases y tau_j mod 2 pi
    lie on the torus); that minimum over x in [sigma, x_half] is bounded from a grid in (x, theta)
    minus the Lipschitz slack L_x dx/2 + sum_j L_j dtheta/2, L_x = sum_k |a_k| h_k e^{-sigma h_k},
    L_j = sum_k |a_k| k_j e^{-sigma h_k}; past x_half, |D| >= |a0| - sum_k |a_k| e^{-x h_k} >= |a0|/2.
    The plain dominance bound |a0| - sum_k |a_k| e^{-sigma h_k} is taken where it is larger."""
    op = _operator(a, K, tau)
    if op.a.size == 0:
        return abs(op.a0)
    dom = abs(op.a0) - _sum_abs(op, sigma)
    if dom >= 0.5 * abs(op.a0):
        return dom
    # x_half: sum |a_k| e^{-x h_k} = |a0| / 2
    lo, hi = sigma, sigma + 1.0
    while _sum_abs(op, hi) > 0.5 * abs(op.a0):
        hi = sigma + 2 * (hi - sigma)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _sum_abs(op, mid) > 0.5 * abs(op.a0):
            lo = mid
        else:
            hi = mid
    x_half = hi
    h = op.h
    w_ = np.abs(op.a) * np.exp(-sigma * h)
    Lx = float(np.sum(w_ * h))
    Lt = op.K.T.astype(np.float64) @ w_                     # (v,)
    v = op.K.shape[1]
    G, X = 64, 16
    best = max(dom, 0.0)
    while True:
        if G ** v * X > MU_BUDGET:
            return best
        th = np.linspace(0, 2 * np.pi, G, endpoint=False)
        xs = np.linspace(sigma, x_half, X)
        grids = np.stack(np.meshgrid(*([th] * v), indexing="ij"), -1).reshape(-1, v)
        phase = np.exp(1j * (grids @ op.K.T.astype(np.float64)))          # (T, K)
        mags = np.exp(-xs[:, None] * h[None, :]) * op.a[None, :]          # (X, K)
        vals = np.abs(op.a0 + mags @ phase.T)                              # (X, T)
        mn = float(vals.min())
        slack = Lx * (x_half - sigma) / (2 * max(X - 1, 1)) + float(np.sum(Lt)) * np.pi / G
        if mn - slack > 0:
            return max(best, mn - slack)
        if mn <= 1e-12 * abs(op.a0):
            return best                                      # a (near) zero of D on Re s >= sigma
        # refine so the slack is about mn / 2
        f = 2.0 * slack / mn
        G = int(math.ceil(G * f)) + 1
        X = int(math.ceil(X * f)) + 1


# --------------------------------------------------------------------------------------------
# Public: the essential spectrum
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class EssentialSpectrum(FieldsJson):
    """The essential spectrum bounds of a system at delay points.

    Attributes:
        taus: (..., m) delays, seconds.
        bound: (...) the robust bound C_D(tau) (sup Re of the roots of the difference operator under
            arbitrarily small delay perturbations); -inf for a retarded system or a point where no
            neutral term survives (e.g. its delays are 0).
        nominal: (...) sup Re of the roots of D at exactly these delays (< bound possible only for
            commensurate delays).
        strongly_stable: (...) bound < 0.
        gamma0: max_theta rho(sum_j E_j e^{i theta_j}) for a state-space system (NaN otherwise):
            < 1 iff strongly stable at every delay point with all delays > 0.
    """

    taus: np.ndarray
    bound: np.ndarray
    nominal: np.ndarray
    strongly_stable: np.ndarray
    gamma0: float = math.nan


def _gamma0(E) -> float:
    m = E.shape[0]
    if m == 1:
        return float(np.max(np.abs(np.linalg.eigvals(E[0]))))
    G = {2: 720, 3: 96}.get(m, 24)
    th = np.stack(np.meshgrid(*([np.linspace(0, 2 * np.pi, G, endpoint=False)] * (m - 1)), indexing="ij"),
                  -1).reshape(-1, m - 1)
    M = E[0][None] + np.einsum("tj,jab->tab", np.exp(1j * th), E[1:])
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def essential_spectrum_bound(system: DelaySystem | QuasiPolynomial, taus: ArrayLike) -> EssentialSpectrum:
    """C_D(tau) and the nominal c_D(tau) of a (neutral) system at delay points (..., m); see the
    module docstring. A retarded system has no essential spectrum: -inf everywhere."""
    dde = as_linear_dde(system)
    taus = check_taus(taus, dde.n_delays)
    batch = taus.shape[:-1]
    flat = taus.reshape(-1, dde.n_delays)
    rob = np.full(flat.shape[0], -np.inf)
    nom = np.full(flat.shape[0], -np.inf)
    g0 = math.nan
    if is_neutral(system):
        a, K = difference_operator(system)
        cache = {}
        for p, t in enumerate(flat):
            key = tuple(t)
            if key not in cache:
                cache[key] = _bounds_point(a, K, t)
            rob[p], nom[p] = cache[key]
        if getattr(system, "neutral", None) is not None:
            g0 = _gamma0(np.asarray(system.neutral))
    return EssentialSpectrum(taus=taus, bound=rob.reshape(batch), nominal=nom.reshape(batch),
                             strongly_stable=(rob < 0).reshape(batch), gamma0=g0)


# --------------------------------------------------------------------------------------------
# The certificate right of the essential spectrum
# --------------------------------------------------------------------------------------------

def _radius(qp: QuasiPolynomial, tau, sigma, mu) -> float:
    """The smallest R >= 1 (to 1e-10, upper end) with mu R^n > sum_{i<n} a_i R^i."""
    h = qp.exponents @ np.asarray(tau, dtype=np.float64)
    a = np.sum(np.abs(qp.coeffs[:, 1:]) * np.exp(-sigma * h)[:, None], axis=0)    # degrees n-1 .. 0
    n = qp.degree

    def g(R):
        return mu - float(np.sum(a * R ** (np.arange(n - 1, -1, -1) - n)))

    if g(1.0) > 0:
        return 1.0
    hi = 2.0 * max(1.0, float(np.sum(a)) / mu)
    lo = 1.0
    for _ in range(80):
        mid = math.sqrt(lo * hi)
        if g(mid) > 0:
            hi = mid
        else:
            lo = mid
        if hi / lo < 1 + 1e-10:
            break
    return hi


def _ce_ds_real_axis(coeffs, h, x):
    """CE and dCE/ds at the real points s = x[p] (P,) for the term delays h (P, K), in numpy: the
    starting values of the walk (as :func:`jaxctcr._charfun.realce._ce_ds` at y = 0, term 0 delay-free),
    batched instead of one eager JAX call per point."""
    c = np.asarray(coeffs, dtype=np.float64)                       # (K, n+1) highest degree first
    n1 = c.shape[1]
    powers = x[:, None] ** np.arange(n1 - 1, -1, -1)[None, :]       # (P, n+1)
    p = powers @ c.T                                                # (P, K) p_k(x)
    dc = c[:, :-1] * np.arange(n1 - 1, 0, -1)[None, :]             # derivative coefficients
    dp = (powers[:, 1:] @ dc.T) if n1 > 1 else np.zeros_like(p)     # (P, K) p_k'(x)
    e = np.exp(-x[:, None] * h)
    e[:, 0] = 1.0
    hk = np.array(h, dtype=np.float64, copy=True)
    hk[:, 0] = 0.0
    f = np.sum(p * e, axis=1)
    g = np.sum((dp - hk * p) * e, axis=1)
    return f.astype(np.complex128), g.astype(np.complex128)


def _walk_phase(coeffs, exponents, taus, sigma, omega_max, max_steps):
    """Rigorous unwrapped phase change of sum_k p_k(s) e^{-s h_k} along s = sigma + i w,
    w: 0 -> omega_max, per point (the walk of :mod:`jaxctcr._certify.certificate`). Returns (phase change,
    value at the end) with NaN phase where the walk failed or ran out of steps."""
    from .._runtime.batching import Runner

    coeffs = np.asarray(coeffs, dtype=np.float64)
    exps = np.asarray(exponents, dtype=np.float64)
    absp = jnp.asarray(_abs_polys(coeffs))
    runner = Runner(None, 64)
    P = taus.shape[0]
    h = taus @ exps.T                                               # (P, K)
    f0, g0 = _ce_ds_real_axis(coeffs, h, np.asarray(sigma, dtype=np.float64))
    z = np.zeros(P, dtype=np.complex128)
    f, g = f0.copy(), g0.copy()
    active = np.arange(P)
    used, length, k = 0, AP_STEPS, 0
    while used < max_steps and active.size:
        length = min(length, max_steps - used)
        zn, fn, gn = runner.run(_walk_batch, (coeffs, exps, absp, np.int32(length)),
                                (taus[active], sigma[active], omega_max[active], z[active], f[active], g[active]))
        used += length
        k += 1
        if k % 2 == 0:
            length = min(4 * length, AP_PASS_CAP)
        z[active], f[active], g[active] = zn, fn, gn
        w = zn.real
        active = active[np.isfinite(w) & (w < omega_max[active])]
    done = np.isfinite(z.real) & (z.real >= omega_max)

    def arg(v):
        return np.arctan2(np.where(v.imag == 0, 0.0, v.imag), v.real)

    phase = arg(f) - arg(f0) + 2.0 * np.pi * z.imag
    return np.where(done, phase, np.nan), f


def walk_counts(qp: QuasiPolynomial, taus, sigma, *, max_steps: int = 16 * 512):
    """Rigorous number of roots with Re s > sigma of a neutral quasi-polynomial at each point
    (P, m) (the formula of the module docstring); -1 where it cannot be shown: sigma not provably
    right of the essential spectrum (mu = 0), a root on or very near the line, or -2 where the
    walk did not finish in max_steps adaptive steps."""
    taus = np.asarray(taus, dtype=np.float64).reshape(-1, qp.n_delays)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), taus.shape[:1]).copy()
    P = taus.shape[0]
    out = np.full(P, -1, dtype=np.int64)
    a, K = qp.coeffs[:, 0], qp.exponents
    mu = np.array([mu_lower(a, K, t, sg) if np.isfinite(sg) else 0.0 for t, sg in zip(taus, sigma)])
    ok = mu > 0
    if not np.any(ok):
        return out
    idx = np.nonzero(ok)[0]
    om = np.array([1.05 * _radius(qp, taus[p], sigma[p], mu[p]) for p in idx])
    with jax.enable_x64(True):
        dce, fce = _walk_phase(qp.coeffs, qp.exponents, taus[idx], sigma[idx], om, max_steps)
        dd, fd = _walk_phase(qp.coeffs[:, :1], qp.exponents, taus[idx], sigma[idx], om, max_steps)
    n = qp.degree
    se = sigma[idx] + 1j * om
    with np.errstate(invalid="ignore", divide="ignore"):
        zc = (n * np.angle(se) + dd + np.angle(fce / (se ** n * fd)) - dce) / np.pi
    good = np.isfinite(zc) & (np.abs(zc - np.round(zc)) < 1e-3) & (np.round(zc) >= 0)
    res = np.where(good, np.round(np.where(np.isfinite(zc), zc, -1)), -1).astype(np.int64)
    budget = ~np.isfinite(dce) | ~np.isfinite(dd)
    out[idx] = res
    return out


