"""The CTCR problem: the method choice (expansion or matrices), the checks of a delay window and of
fixed delays, the proven crossing-frequency bound, and the reduced problem (free delays, fixed
delays absorbed into the coefficients) that the crossing set, the kernel loops and the offspring
work on (:class:`Reduced`; its matrix twin is :class:`jaxctcr._ctcr.pencil.MatrixReduced`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from .._charfun.quasipoly import qp_arrays
from .kernels import _scatter, _seed_grid
from .._core.grid import check_fix  # noqa: F401  (one check of fix=, shared with the delay grids)
from .._core.errors import JaxctcrError, WindowError  # noqa: F401  (WindowError re-exported)
from .pencil import absent_matrix_delays, full_taus, reduce_matrix, state_space_omega_bound
from .._core.system import (DelaySystem, NeutralSystemError, QuasiPolynomial, as_linear_dde, is_neutral, max_expansion_states,
                      to_quasi_polynomial)


#: Relative residual |CE| / sum_k |p_k(i omega) e^{-i omega h_k}| every reported point satisfies.
RESIDUAL_TOL = 1e-10
#: Default number of omega samples of the dense crossing-set sweep over [0, omega_max].
N_OMEGA = 1 << 17
#: The sweep with one free delay (isolated crossing frequencies), unless n_omega is given.
N_OMEGA_1D = 1 << 13


#: State-space systems with at least this many states run CTCR on the matrices (:mod:`jaxctcr._ctcr.pencil`);
#: past the expansion limit always.
CTCR_MATRIX_MIN_STATES = 11


def uses_matrix_ctcr(system, method: str = "auto") -> bool:
    """Whether CTCR runs on the matrices: ``method="matrix"``, or a state-space system whose
    determinant expansion is refused (n > JAXCTCR_MAX_EXPANSION_STATES) or costly
    (n >= CTCR_MATRIX_MIN_STATES). ``method="general"``/``"closed-form"`` force the expansion."""
    if not isinstance(system, DelaySystem):
        if method == "matrix":
            raise ValueError("method='matrix' needs a state-space system (DelaySystem); a quasi-polynomial "
                             "has no matrices: use 'auto' or 'general'")
        return False
    if system.is_neutral:
        if method == "matrix":
            raise NeutralSystemError("method='matrix' (CTCR on the matrices) does not support neutral systems: "
                                     "use 'auto' or 'general' (the determinant expansion)")
        return False
    if method == "matrix":
        return True
    if method != "auto":
        return False
    n = system.n_states
    return n > max_expansion_states() or n >= CTCR_MATRIX_MIN_STATES


def n_delays_of(system) -> int:
    return system.n_delays if isinstance(system, DelaySystem) else to_quasi_polynomial(system).n_delays


# --------------------------------------------------------------------------------------------
# Windows and fixed delays
# --------------------------------------------------------------------------------------------

def check_window(window, m: int, fix: Mapping[int, float] | None = None):
    """Validate a delay window. Returns (win (m, 2) seconds, free (0-based tuple), fix {J: s}).

    ``window`` holds one (lo, hi) pair per free delay (in order), or one per delay (the pairs of
    fixed delays are then ignored). lo < hi, both finite and >= 0 (seconds).
    """
    fix = check_fix(fix, m)
    free = tuple(j for j in range(m) if (j + 1) not in fix)
    try:
        arr = np.asarray(window, dtype=np.float64)
    except (TypeError, ValueError):
        raise WindowError(
            f"window must be a list of (lo, hi) pairs in seconds, one per free delay ({len(free)} here); "
            f"got {window!r:.80}") from None
    if arr.ndim == 1 and arr.size == 2 and len(free) == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] not in (len(free), m):
        raise WindowError(
            f"window must be {len(free)} (lo, hi) pairs in seconds, one per free delay "
            f"(tau{', tau'.join(str(j + 1) for j in free)}); got shape {arr.shape}")
    rows = arr if arr.shape[0] == m else None
    win = np.zeros((m, 2))
    for i, j in enumerate(free):
        lo, hi = (rows[j] if rows is not None else arr[i])
        name = f"window for tau{j + 1}"
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise WindowError(f"{name} = ({lo}, {hi}) must be finite numbers of seconds (no NaN or inf)")
        if lo < 0 or hi < 0:
            raise WindowError(f"{name} = ({lo:g}, {hi:g}) s has a negative delay; delays are >= 0 s")
        if not hi > lo:
            raise WindowError(f"{name} = ({lo:g}, {hi:g}) s is empty; give LO < HI (seconds)")
        win[j] = lo, hi
    for j, v in fix.items():
        win[j - 1] = v, v
    return win, free, fix


# --------------------------------------------------------------------------------------------
# The crossing-frequency bound
# --------------------------------------------------------------------------------------------

def omega_bound(system: DelaySystem | QuasiPolynomial) -> float:
    """A proven bound: CE(i omega; tau) != 0 for every delay point when omega > omega_max (rad/s).

    Quasi-polynomial bound: on |s| = r, |p_0(s)| >= |a_n| r^n - sum_{i<n} |a_i| r^i and
    |p_k(s) e^{-s h_k}| <= sum_i |b_{k,i}| r^i on the imaginary axis, so CE != 0 once
    q(r) = |a_n| r^n - sum_{i<n} (|a_i| + sum_{k>0} |b_{k,i}|) r^i > 0; q has one sign change, hence
    (Descartes) one positive root R, and q > 0 beyond it. For a state-space system an imaginary root
    i omega is an eigenvalue of A0 + sum_j A_j z_j with |z_j| = 1, so also
    |omega| <= ||A0||_2 + sum_j ||A_j||_2. The smaller bound is returned (with a 1e-9 relative margin).
    A system on the matrix CTCR path gets the state-space bound alone (no expansion).

    A neutral system: |a_n| becomes a proven lower bound d of |D| on the torus (the same argument,
    :func:`jaxctcr._ctcr.neutral.neutral_omega_bound`); the state-space bound does not hold there
    (i omega (I - sum_j E_j z_j) v = (A0 + sum_j A_j z_j) v) and is not used. Refused
    (:class:`jaxctcr.NeutralSystemError`) where D vanishes on the torus: no bound exists.
    """
    if is_neutral(system):
        from .neutral import neutral_omega_bound
        return neutral_omega_bound(system)
    if uses_matrix_ctcr(system):
        return float(state_space_omega_bound(as_linear_dde(system)) * (1 + 1e-9) + 1e-12)
    from .neutral import _descartes_radius
    qp = to_quasi_polynomial(system)
    C = np.abs(qp.coeffs)
    c = C[0, 1:] + C[1:, 1:].sum(axis=0)        # degrees n-1 .. 0
    R = _descartes_radius(C[0, 0], c)
    bound = R
    if isinstance(system, DelaySystem):
        ss = float(np.linalg.norm(system.A0, 2) + sum(np.linalg.norm(a, 2) for a in system.delayed))
        bound = min(bound, ss)
    return float(bound * (1 + 1e-9) + 1e-12)


def crossing_frequency_bound(system) -> float:
    """An upper bound on |omega| of any imaginary-axis root (rad/s), cheaply: the state-space
    norm bound, or the quasi-polynomial bound of :func:`omega_bound` where the exact
    conversion is cheap (for :func:`jaxctcr._core.limits.check_delays`)."""
    if hasattr(system, "A0"):
        bound = float(np.linalg.norm(system.A0, 2) + sum(np.linalg.norm(a, 2) for a in system.delayed))
        if system.A0.shape[0] > 8:
            return bound
    try:
        return min(float(omega_bound(system)), bound) if hasattr(system, "A0") else float(omega_bound(system))
    except Exception:       # an estimate only: fall back on the norm bound where there is one
        if hasattr(system, "A0"):
            return bound
        return 0.0


# --------------------------------------------------------------------------------------------
# The reduced problem: free delays, fixed delays absorbed into the coefficients
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class Reduced:
    """CE(i omega; phi) = sum_k p_k(i omega) e^{-i omega hfix_k} e^{-i E_k . phi}, phi_j = omega tau_j
    over the free delays. ``hfix_k`` = sum over the fixed delays of k_j tau_j (seconds)."""

    qp: QuasiPolynomial
    coeffs: np.ndarray       # (K, n+1) real, highest degree first
    exps: np.ndarray         # (K, mf) int: exponents of the free delays
    hfix: np.ndarray         # (K,) seconds
    free: tuple              # 0-based indices of the free delays
    fix: dict                # {J (1-based): seconds}
    m: int

    @property
    def mf(self) -> int:
        return len(self.free)

    @property
    def degrees(self) -> tuple:
        return tuple(int(d) for d in self.exps.max(axis=0))

    @property
    def affine(self) -> bool:
        """True where CE is affine in each free exponential: every term is delay-free or carries
        exactly one free delay with exponent 1 (the closed form applies)."""
        return bool(np.all(self.exps.sum(axis=1) <= 1))

    def group(self) -> np.ndarray:
        """(mf+1, K) 0/1 matrix: a_0 = sum of delay-free terms, a_j = terms in z_j (affine only)."""
        G = np.zeros((self.mf + 1, self.exps.shape[0]))
        for k, e in enumerate(self.exps):
            nz = np.flatnonzero(e)
            G[0 if nz.size == 0 else nz[0] + 1, k] = 1.0
        return G

    def arrays(self):
        from .._runtime.batching import to_device

        return tuple(to_device(np.asarray(a, dtype=np.float64)) for a in (self.coeffs, self.exps, self.hfix))

    def key(self) -> tuple:
        return (self.coeffs.tobytes(), self.exps.tobytes(), self.hfix.tobytes(), self.exps.shape)

    def tendency_arrays(self):
        from .._charfun.quasipoly import qp_arrays

        return qp_arrays(self.qp)

    def zero_root(self) -> bool:
        p0 = self.coeffs[:, -1]
        return bool(abs(p0.sum()) <= 1e-12 * max(np.abs(p0).sum(), 1e-300))

    def seed_roots(self, w, th) -> np.ndarray:
        """z_2-roots of the z-polynomial on the (omega, theta_1) seed grid: (nw, nth, D)."""
        arrs = self.arrays()
        S = _scatter(self)
        Z = []
        for c0 in range(0, w.size, 256):
            Z.append(np.asarray(_seed_grid(arrs, S, jnp.asarray(w[c0:c0 + 256]), jnp.asarray(th))))
        return np.concatenate(Z, axis=0)

    def full_taus(self, omega, phi) -> np.ndarray:
        """Delay points (P, m), seconds, from kernel coordinates (omega (P,), phi (P, mf))."""
        return full_taus(omega, phi, self.free, self.fix, self.m)


def reduce_system(system, fix: Mapping[int, float] | None = None, free: Sequence[int] | None = None,
                  method: str = "auto"):
    """The quasi-polynomial of ``system`` with the delays in ``fix`` ({J: s}, 1-based) held fixed; a
    :class:`jaxctcr._ctcr.pencil.MatrixReduced` (the same interface, on the matrices) where
    :func:`uses_matrix_ctcr` says so."""
    m = n_delays_of(system)
    fix = check_fix(fix, m) if free is None else dict(fix or {})
    if free is None:
        free = tuple(j for j in range(m) if (j + 1) not in fix)
    if uses_matrix_ctcr(system, method):
        return reduce_matrix(as_linear_dde(system), fix, free)
    qp = to_quasi_polynomial(system)
    E = qp.exponents
    hfix = np.zeros(E.shape[0])
    for j, v in fix.items():
        hfix = hfix + E[:, j - 1] * v
    exps = E[:, list(free)]
    return Reduced(qp=qp, coeffs=np.asarray(qp.coeffs), exps=exps, hfix=hfix, free=tuple(free),
                   fix=dict(fix), m=m)


def absent_delays(system) -> tuple:
    """0-based indices of the delays that do not appear in the characteristic quasi-polynomial
    (e.g. a feedback channel with a zero gain). CE does not depend on them: the crossing set and
    NU follow from the system with those delays held at any value. On the matrix path: the delays
    whose delayed matrices are all zero."""
    if uses_matrix_ctcr(system):
        return absent_matrix_delays(as_linear_dde(system))
    E = to_quasi_polynomial(system).exponents
    return tuple(j for j in range(E.shape[1]) if not E[:, j].any())
