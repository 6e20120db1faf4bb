"""CTCR, step 1: the crossing set, the kernel (Proposition 1) and its offspring (eq. (21)).

An imaginary characteristic root s = i omega (omega > 0, rad/s) of CE(s; tau) (eq. (20)) depends on
the delays only through the phases theta_j = omega tau_j mod 2 pi, because
exp(-i omega k.tau) = exp(-i k.theta). So with z_j = e^{-i theta_j} on the unit circle,

    CE(i omega; tau) = sum_k p_k(i omega) prod_j z_j^{k_j} = 0                        (*)

is an algebraic condition on the torus: for each omega its solutions theta in [0, 2 pi)^m are the
*kernel* points (the paper's minimal delays tau_j0 = theta_j / omega < 2 pi / omega), and every delay
point that puts a root at i omega is an *offspring*

    tau_j = (theta_j + 2 pi k_j) / omega,   k_j = 0, 1, 2, ...                        (eq. (21))

(j and k start at 0: an offspring may be shifted in one delay only; the paper prints 1, 2, ...).

The *crossing set* is the set of omega for which (*) has a solution. It is bounded by a proven
omega_max (:func:`omega_bound`) and is found by a dense jit+vmap sweep of [0, omega_max] followed by
bisection of every interval end and golden-section refinement of every near-tangency, so that no
short interval is lost between two samples.

Two ways to solve (*), both Newton-refined to a relative residual |CE| / sum_k |p_k e^{-s h_k}| < 1e-10:

* **Closed form** (Gu, Niculescu and Chen, law of cosines) where CE is affine in each exponential,
  CE = a0 + a1 z1 + a2 z2 (single-input state feedback, such as the rig): with two free delays the
  three phasors form a triangle, so the crossing set is where the triangle inequalities hold and the
  two orientations of the triangle give the two kernel branches; with more delays a polygon.
* **General path** (cross terms such as e^{-(tau1 + tau2) s}, powers, multi-input systems with
  full-rank delayed matrices): sweep (omega, theta1), solve the polynomial in z2 = e^{-i theta2}
  (closed form up to degree 2, companion eigenvalues beyond), seed every kernel curve from the points
  where a root crosses the unit circle (or nearly touches it), and trace each curve by pseudo-arclength
  continuation of (*) in (omega, theta1, theta2) (a jitted predictor-corrector loop).

Three or more delays: fix all but two (``fix={J: seconds}``, 1-based J) and map 2-D slices through
the same machinery; the crossing set of the full system comes from the polygon inequality (affine
CE) or a sampled torus sweep. One free delay: the crossings are points tau = (theta + 2 pi k)/omega.

Units: delays in seconds, omega in rad/s. Everything is float64/complex128 (``jax.enable_x64``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import warnings
from typing import NamedTuple, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._charfun import with_x64
from ._errors import JaxctcrError
from ._pencil import (MatrixReduced, PencilArrays, absent_matrix_delays, pencil_ce, reduce_matrix,
                      state_space_omega_bound, unit_margin)
from ._system import DelaySystem, QuasiPolynomial, as_linear_dde, max_expansion_states, to_quasi_polynomial

TWO_PI = 2.0 * math.pi
#: Relative residual |CE| / sum_k |p_k(i omega) e^{-i omega h_k}| every reported point satisfies.
RESIDUAL_TOL = 1e-10
#: Default number of omega samples of the dense crossing-set sweep over [0, omega_max].
N_OMEGA = 1 << 17
#: The sweep with one free delay (isolated crossing frequencies), unless n_omega is given.
N_OMEGA_1D = 1 << 13


class WindowError(JaxctcrError, ValueError):
    """A delay window that is empty, negative, not finite, or of the wrong size."""


#: State-space systems with at least this many states run CTCR on the matrices (:mod:`jaxctcr._pencil`);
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

def check_fix(fix: Mapping[int, float] | None, m: int) -> dict[int, float]:
    """``fix`` as {J: seconds} with 1-based J; validated."""
    out: dict[int, float] = {}
    for j, v in dict(fix or {}).items():
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 1 <= int(j) <= m:
            raise WindowError(f"fix: delay index {j!r} must be an integer in 1..{m} (1-based, as in --fix J=VALUE)")
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise WindowError(f"fix: tau{j} = {v!r} must be a number of seconds") from None
        if not math.isfinite(v) or v < 0:
            raise WindowError(f"fix: tau{j} = {v!r} must be a finite delay >= 0 seconds")
        out[int(j)] = v
    if len(out) >= m:
        raise WindowError(f"fix: at most {m - 1} of the {m} delays may be fixed; leave at least one free")
    return out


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

def omega_bound(system) -> float:
    """A proven bound: CE(i omega; tau) != 0 for every delay point when omega > omega_max (rad/s).

    Quasi-polynomial bound: on |s| = r, |p_0(s)| >= |a_n| r^n - sum_{i<n} |a_i| r^i and
    |p_k(s) e^{-s h_k}| <= sum_i |b_{k,i}| r^i on the imaginary axis, so CE != 0 once
    q(r) = |a_n| r^n - sum_{i<n} (|a_i| + sum_{k>0} |b_{k,i}|) r^i > 0; q has one sign change, hence
    (Descartes) one positive root R, and q > 0 beyond it. For a state-space system an imaginary root
    i omega is an eigenvalue of A0 + sum_j A_j z_j with |z_j| = 1, so also
    |omega| <= ||A0||_2 + sum_j ||A_j||_2. The smaller bound is returned (with a 1e-9 relative margin).
    A system on the matrix CTCR path gets the state-space bound alone (no expansion).
    """
    from ._neutral import refuse as _refuse_neutral
    _refuse_neutral(system, "omega_bound")
    if uses_matrix_ctcr(system):
        return float(state_space_omega_bound(as_linear_dde(system)) * (1 + 1e-9) + 1e-12)
    qp = to_quasi_polynomial(system)
    C = np.abs(qp.coeffs)
    n = qp.degree
    c = C[0, 1:] + C[1:, 1:].sum(axis=0)        # degrees n-1 .. 0
    q = np.concatenate([[C[0, 0]], -c])
    if np.all(c == 0):
        R = 0.0
    else:
        r = np.roots(q)
        r = r[(np.abs(r.imag) <= 1e-9 * np.maximum(1.0, np.abs(r))) & (r.real > 0)].real
        R = float(r.max()) if r.size else 0.0
        # the root is simple; make sure q > 0 just past it (guards a rounding of np.roots)
        while np.polyval(q, R * (1 + 1e-9) + 1e-12) <= 0:
            R = R * 1.001 + 1e-9
    bound = R
    if isinstance(system, DelaySystem):
        ss = float(np.linalg.norm(system.A0, 2) + sum(np.linalg.norm(a, 2) for a in system.delayed))
        bound = min(bound, ss)
    return float(bound * (1 + 1e-9) + 1e-12)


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
        return (jnp.asarray(self.coeffs, dtype=jnp.float64), jnp.asarray(self.exps, dtype=jnp.float64),
                jnp.asarray(self.hfix, dtype=jnp.float64))

    def key(self) -> tuple:
        return (self.coeffs.tobytes(), self.exps.tobytes(), self.hfix.tobytes(), self.exps.shape)

    def tendency_arrays(self):
        from ._charfun import qp_arrays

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
        omega = np.asarray(omega, dtype=np.float64)
        out = np.zeros(omega.shape + (self.m,))
        for i, j in enumerate(self.free):
            out[..., j] = np.asarray(phi)[..., i] / omega
        for j, v in self.fix.items():
            out[..., j - 1] = v
        return out


def reduce_system(system, fix: Mapping[int, float] | None = None, free: Sequence[int] | None = None,
                  method: str = "auto"):
    """The quasi-polynomial of ``system`` with the delays in ``fix`` ({J: s}, 1-based) held fixed; a
    :class:`jaxctcr._pencil.MatrixReduced` (the same interface, on the matrices) where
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


def _extrude(curves, j_abs: int, lo: float, hi: float) -> list:
    """Crossing points of a one-delay problem as lines tau_{j_abs} in [lo, hi] (the delay that CE
    does not depend on): RT_{j_abs} = 0, ``kernel`` where every tau_j < 2 pi / omega."""
    out = []
    for c in curves:
        for i in range(len(c)):
            w = float(c.omega[i])
            ts = [lo, hi]
            period = TWO_PI / w
            if lo < period < hi:
                ts = [lo, period, hi]
            P = len(ts)
            tau = np.repeat(c.tau[i:i + 1], P, axis=0)
            tau[:, j_abs] = ts
            rt = np.repeat(c.rt[i:i + 1], P, axis=0)
            rt[:, j_abs] = 0
            sens = np.repeat(c.sensitivity[i:i + 1], P, axis=0)
            sens[:, j_abs] = 0.0
            out.append(Curve(omega=np.full(P, w), tau=tau, rt=rt,
                             kernel=np.all(tau < period, axis=1),
                             degenerate=np.repeat(c.degenerate[i:i + 1], P),
                             residual=np.repeat(c.residual[i:i + 1], P), sensitivity=sens,
                             loop=c.loop, phi=None))
    return out


# --------------------------------------------------------------------------------------------
# Single-point JAX kernels (vmapped once at the boundary)
# --------------------------------------------------------------------------------------------

def _coef(arrs, w):
    """c_k(omega) = p_k(i omega) e^{-i omega hfix_k}, shape (K,)."""
    coeffs, _, hfix = arrs
    s = 1j * jnp.asarray(w, dtype=jnp.float64)
    p = jnp.zeros(coeffs.shape[0], dtype=jnp.complex128)
    for i in range(coeffs.shape[1]):
        p = p * s + coeffs[:, i]
    return p * jnp.exp(-s * hfix)


def _ce(arrs, w, phi):
    """(CE(i omega; phi), scale = sum_k |term_k|) at one kernel-coordinate point (on the matrix path
    the scaled determinant, scale 1: :func:`jaxctcr._pencil.pencil_ce`)."""
    if isinstance(arrs, PencilArrays):
        return pencil_ce(arrs, w, phi)
    _, exps, _ = arrs
    t = _coef(arrs, w) * jnp.exp(-1j * (exps @ phi))
    return jnp.sum(t), jnp.sum(jnp.abs(t))


def _F(arrs, x):
    """(Re CE, Im CE) at x = (omega, phi_1..phi_mf)."""
    v, _ = _ce(arrs, x[0], x[1:])
    return jnp.stack([v.real, v.imag])


def _scaled_jac(arrs, x, wscale):
    J = jax.jacfwd(lambda y: _F(arrs, y))(x)
    D = jnp.concatenate([jnp.reshape(wscale, (1,)), jnp.ones(x.shape[0] - 1)])
    return J * D[None, :], D


def _project_point(arrs, x0, wscale, iterations: int = 8):
    """Minimum-norm Gauss-Newton onto the curve CE = 0 in scaled (omega/wscale, phi) coordinates.

    Returns (x, relative residual, sigma_min(J)/scale): the last is small at a singular point of the
    curve (a self-intersection or a multiple root) and, for one free delay (square J), at a tangency.
    """

    def body(_, x):
        F = _F(arrs, x)
        J, D = _scaled_jac(arrs, x, wscale)
        dy = -J.T @ _solve2(J @ J.T, F)
        dx = D * dy
        ok = jnp.all(jnp.isfinite(dx))
        lim = 0.5
        nrm = jnp.linalg.norm(dy)
        dx = jnp.where(nrm > lim, dx * lim / jnp.maximum(nrm, 1e-300), dx)
        return jnp.where(ok, x + dx, x)

    x = jax.lax.fori_loop(0, iterations, body, x0)
    res, sing = _residual_point(arrs, x, wscale)
    return x, res, sing


def _solve2(M, F):
    """M^{-1} F for a 2x2 M (explicit; inf/nan where M is singular, caught by the callers)."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.stack([M[1, 1] * F[0] - M[0, 1] * F[1], M[0, 0] * F[1] - M[1, 0] * F[0]]) / det


def _project_on_face(arrs, x0, wscale, face, bound, iterations: int = 10):
    """Newton onto CE = 0 with the extra condition tau_face = phi_face / omega = bound (square system).

    Used for the points where a curve meets a window edge or a grid line. Returns
    (x, relative residual, |det| indicator).
    """
    mf = x0.shape[0] - 1
    sel = jax.nn.one_hot(face + 1, mf + 1, dtype=jnp.float64)
    cons = sel - bound * jax.nn.one_hot(0, mf + 1, dtype=jnp.float64)   # phi_face - bound*omega

    def G(x):
        return jnp.concatenate([_F(arrs, x), jnp.reshape(cons @ x, (1,))])

    def body(_, x):
        g = G(x)
        J = jax.jacfwd(G)(x)
        dx = -jnp.linalg.solve(J, g)
        ok = jnp.all(jnp.isfinite(dx))
        # keep the step modest (scaled): omega by < wscale/2, phases by < 0.5 rad
        D = jnp.concatenate([jnp.reshape(wscale, (1,)), jnp.ones(mf)])
        nrm = jnp.linalg.norm(dx / D)
        dx = jnp.where(nrm > 0.5, dx * 0.5 / jnp.maximum(nrm, 1e-300), dx)
        return jnp.where(ok, x + dx, x)

    x = jax.lax.fori_loop(0, iterations, body, x0)
    v, scale = _ce(arrs, x[0], x[1:])
    return x, jnp.abs(v) / jnp.maximum(scale, 1e-300), jnp.abs(cons @ x) / jnp.maximum(jnp.abs(x[0]), 1e-300)


def _affine_margin(arrs, G, w):
    """Polygon margin of CE = a_0 + sum_j a_j z_j: (sum|a| - 2 max|a|) / sum|a|, >= 0 exactly where
    the phasors |a_0|, |a_1|, ... close a polygon, i.e. where (*) has a solution (the crossing set).
    For one free delay it is (|a_1| - |a_0|)/(|a_0| + |a_1|) up to sign: zero at the crossings."""
    a = G @ _coef(arrs, w)
    A = jnp.abs(a)
    tot = jnp.maximum(jnp.sum(A), 1e-300)
    return (tot - 2.0 * jnp.max(A)) / tot


def _affine_kernel2(arrs, G, w):
    """Closed form (law of cosines) for two free delays: the kernel phases of both branches.

    With c = -a_0, a_1 z_1 = u and a_2 z_2 = c - u: |u| = |a_1|, |c - u| = |a_2|, so u makes the angle
    phi with c, cos phi = (|a_0|^2 + |a_1|^2 - |a_2|^2) / (2 |a_0| |a_1|), phi in [0, pi], and the two
    signs of phi are the two branches. Returns (margin, theta (2 branches, 2) in [0, 2 pi)).
    """
    a = G @ _coef(arrs, w)
    A = jnp.abs(a)
    tot = jnp.maximum(jnp.sum(A), 1e-300)
    margin = (tot - 2.0 * jnp.max(A)) / tot
    cphi = (A[0] ** 2 + A[1] ** 2 - A[2] ** 2) / jnp.maximum(2.0 * A[0] * A[1], 1e-300)
    phi = jnp.arccos(jnp.clip(cphi, -1.0, 1.0))
    chat = -a[0] / jnp.maximum(A[0], 1e-300)
    sgn = jnp.array([1.0, -1.0])
    u = chat * A[1] * jnp.exp(1j * sgn * phi)
    v = -a[0] - u
    z1 = u / a[1]
    z2 = v / a[2]
    th = jnp.stack([jnp.mod(-jnp.angle(z1), TWO_PI), jnp.mod(-jnp.angle(z2), TWO_PI)], axis=-1)
    return margin, th


def _residual_point(arrs, x, wscale):
    """(relative residual, sigma_min of the scaled Jacobian / scale) at a kernel-coordinate point."""
    v, scale = _ce(arrs, x[0], x[1:])
    scale = jnp.maximum(scale, 1e-300)
    J, _ = _scaled_jac(arrs, x, wscale)
    M = J @ J.T
    tr, det = M[0, 0] + M[1, 1], M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    lmin = 0.5 * (tr - jnp.sqrt(jnp.maximum(tr * tr - 4.0 * det, 0.0)))
    return jnp.abs(v) / scale, jnp.sqrt(jnp.maximum(lmin, 0.0)) / scale


# jitted, vmapped entry points (arrays as arguments: one compilation per shape)
_residual_batch = jax.jit(jax.vmap(_residual_point, in_axes=(None, 0, None)))
_project_batch = jax.jit(jax.vmap(_project_point, in_axes=(None, 0, None)))
_project_face_batch = jax.jit(jax.vmap(_project_on_face, in_axes=(None, 0, None, 0, 0)))
_affine_margin_batch = jax.jit(jax.vmap(_affine_margin, in_axes=(None, None, 0)))
_affine_kernel2_batch = jax.jit(jax.vmap(_affine_kernel2, in_axes=(None, None, 0)))


#: Static batch sizes of the vmapped kernels (few shapes, so few compilations); larger batches are
#: processed in chunks of the largest.
BUCKETS = (256, 2048, 16384)


def _bucket(n: int) -> int:
    for b in BUCKETS:
        if n <= b:
            return b
    return BUCKETS[-1]


def _padded(fn, n, consts, batched):
    """Call a jitted vmapped ``fn(*consts, *batched)`` on batches padded to a static size (chunks of
    the largest bucket beyond it); returns numpy outputs cut back to n rows."""
    if n == 0:
        return None
    big = BUCKETS[-1]
    outs = []
    for c0 in range(0, n, big):
        c1 = min(n, c0 + big)
        k = c1 - c0
        N = _bucket(k)
        padded = []
        for b in batched:
            b = np.asarray(b)[c0:c1]
            if N > k:
                b = np.concatenate([b, np.repeat(b[-1:], N - k, axis=0)], axis=0)
            padded.append(jnp.asarray(b))
        out = fn(*consts, *padded)
        outs.append(tuple(np.asarray(o)[:k] for o in out) if isinstance(out, tuple) else np.asarray(out)[:k])
    if len(outs) == 1:
        return outs[0]
    if isinstance(outs[0], tuple):
        return tuple(np.concatenate([o[i] for o in outs]) for i in range(len(outs[0])))
    return np.concatenate(outs)


def _project(red_arrs, X, wscale):
    """Project kernel-coordinate points X (P, 1+mf) onto CE = 0. Returns (X, residual, sing)."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] == 0:
        return X, np.zeros(0), np.zeros(0)
    return _padded(lambda a, x: _project_batch(a, x, jnp.float64(wscale)), X.shape[0], (red_arrs,), (X,))


def _project_face(red_arrs, X, wscale, face, bound):
    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] == 0:
        return X, np.zeros(0), np.zeros(0)
    face = np.broadcast_to(np.asarray(face, dtype=np.int32), (X.shape[0],))
    bound = np.broadcast_to(np.asarray(bound, dtype=np.float64), (X.shape[0],))
    return _padded(lambda a, x, f, b: _project_face_batch(a, x, jnp.float64(wscale), f, b),
                   X.shape[0], (red_arrs,), (X, face, bound))


# --------------------------------------------------------------------------------------------
# 1-D zero finding on a dense grid: sign changes (bisection) and near-tangencies (golden section)
# --------------------------------------------------------------------------------------------

def _zeros_1d(kind, params, grid, vals, touch_tol=1e-12):
    """Zeros of a continuous function sampled on ``grid`` (values ``vals``).

    Returns (crossings (sorted, sign changes refined by bisection), touches (near-tangencies whose
    golden-section extremum reaches 0 within ``touch_tol``, with no sign change)). A local extremum
    of the samples on the wrong side of zero is refined: if the true extremum crosses zero between
    two samples (a short interval the grid missed) both of its zeros are returned as crossings.
    """
    bisect, golden, _ = _root_tools(kind)
    pos = vals >= 0
    idx = np.flatnonzero(pos[1:] != pos[:-1])
    a_list, b_list = [grid[idx]], [grid[idx + 1]]
    # local extrema of the samples: max of negative runs, min of positive runs
    v = vals
    inner = np.arange(1, v.size - 1)
    is_max = (v[inner] >= v[inner - 1]) & (v[inner] >= v[inner + 1]) & (v[inner] < 0)
    is_min = (v[inner] <= v[inner - 1]) & (v[inner] <= v[inner + 1]) & (v[inner] >= 0)
    cand = inner[is_max | is_min]
    # skip flat stretches (equal neighbours everywhere) and extrema far from zero relative to the
    # local variation (a zero pair between samples needs |v| < |dv| around it)
    if cand.size:
        dv = np.maximum(np.abs(v[cand + 1] - v[cand]), np.abs(v[cand] - v[cand - 1]))
        keep = np.abs(v[cand]) <= 8.0 * dv + touch_tol
        cand = cand[keep]
    touches = []
    if cand.size:
        sign = np.where(v[cand] < 0, 1.0, -1.0)      # maximise f on negative, minimise on positive
        n = cand.size
        xs, fx = _padded(lambda p, a, b, s: golden(p, a, b, s), n, (params,),
                         (grid[cand - 1], grid[cand + 1], sign))
        crossed = np.sign(fx) != np.sign(v[cand])
        crossed &= np.abs(fx) > touch_tol
        for c, x, f, cr in zip(cand, xs, fx, crossed):
            if cr:
                a_list.append(np.array([grid[c - 1], x]))
                b_list.append(np.array([x, grid[c + 1]]))
            elif abs(f) <= touch_tol:
                touches.append(float(x))
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    zs = np.sort(_padded(lambda p, a_, b_: bisect(p, a_, b_), a.size, (params,), (a, b))) if a.size else np.zeros(0)
    return zs, np.array(sorted(touches))


def _intervals_from_zeros(kind, params, zeros, touches, lo, hi):
    """Intervals [a, b] of lo..hi where the margin is >= 0, from its refined zeros."""
    _, _, fun = _root_tools(kind)
    edges = np.concatenate([[lo], zeros, [hi]])
    mids = 0.5 * (edges[:-1] + edges[1:])
    vals = _padded(lambda p, w: fun(p, w), mids.size, (params,), (mids,))
    out = []
    for a, b, v in zip(edges[:-1], edges[1:], vals):
        if v >= 0:
            if out and abs(out[-1][1] - a) <= 0:
                out[-1][1] = b
            else:
                out.append([a, b])
    for t in touches:
        if not any(a <= t <= b for a, b in out):
            out.append([t, t])
    out.sort()
    return np.array(out, dtype=np.float64).reshape(-1, 2)


# --------------------------------------------------------------------------------------------
# General path: polynomial in the last free exponential
# --------------------------------------------------------------------------------------------

def _poly_roots(q):
    """Roots of sum_b q_b z^b (q in increasing degree, static length D+1); inf where the degree drops."""
    D = q.shape[0] - 1
    tiny = 1e-300
    if D == 1:
        return jnp.reshape(-q[0] / jnp.where(jnp.abs(q[1]) > tiny, q[1], tiny), (1,))
    if D == 2:
        a, b, c = q[2], q[1], q[0]
        disc = jnp.sqrt(b * b - 4 * a * c)
        sgn = jnp.where(jnp.real(jnp.conj(b) * disc) >= 0, 1.0, -1.0)
        t = -(b + sgn * disc) / 2.0
        t = jnp.where(jnp.abs(t) > tiny, t, tiny)
        a = jnp.where(jnp.abs(a) > tiny, a, tiny)
        return jnp.stack([t / a, c / t])
    lead = jnp.where(jnp.abs(q[-1]) > tiny, q[-1], tiny)
    comp = jnp.zeros((D, D), dtype=jnp.complex128)
    comp = comp.at[0, :].set(-q[::-1][1:] / lead)
    comp = comp.at[jnp.arange(1, D), jnp.arange(D - 1)].set(1.0)
    return jnp.linalg.eigvals(comp)


def _unit_product(z):
    """prod_r (|z_r|^2 - 1)/(|z_r|^2 + 1): continuous in the coefficients, zero exactly when a root is
    on the unit circle, and its sign flips when one root crosses it."""
    a = jnp.abs(z) ** 2
    f = jnp.where(jnp.isfinite(a), (a - 1.0) / (a + 1.0), 1.0)
    return jnp.prod(f)


def _scatter(red: Reduced):
    """One-hot (K, D_1+1, ..., D_mf+1) tensor placing term k at its free-exponent position."""
    dims = tuple(d + 1 for d in red.degrees)
    S = np.zeros((red.exps.shape[0],) + dims)
    for k, e in enumerate(red.exps):
        S[(k,) + tuple(e)] = 1.0
    return jnp.asarray(S)


def _general1_margin(arrs, S, w):
    """One free delay, general CE = sum_a c_a(omega) z^a: the unit-circle product of its z-roots."""
    c = _coef(arrs, w)
    q = jnp.tensordot(c, S, axes=1)            # (D+1,) increasing degree
    return _unit_product(_poly_roots(q))


def _z_last_roots(arrs, S, w, theta_head):
    """Two or more free delays: roots in z_last of CE at (omega, theta_1..theta_{mf-1})."""
    c = _coef(arrs, w)
    C = jnp.tensordot(c, S, axes=1)            # (D_1+1, ..., D_mf+1)
    for th in theta_head:
        D = C.shape[0] - 1
        C = jnp.tensordot(jnp.exp(-1j * jnp.arange(D + 1) * th), C, axes=1)
    return _poly_roots(C)


def _seed_grid_fn(arrs, S, w, th1):
    """z_2-roots at one (omega, theta_1) of the seed grid."""
    return _z_last_roots(arrs, S, w, (th1,))


_seed_grid = jax.jit(jax.vmap(jax.vmap(_seed_grid_fn, in_axes=(None, None, None, 0)), in_axes=(None, None, 0, None)))


# --------------------------------------------------------------------------------------------
# Pseudo-arclength continuation of a kernel curve (two free delays, general path)
# --------------------------------------------------------------------------------------------

def _tangent(arrs, x, wscale, tref):
    J, D = _scaled_jac(arrs, x, wscale)
    t = jnp.cross(J[0], J[1])
    t = t / jnp.maximum(jnp.linalg.norm(t), 1e-300)
    return jnp.where(jnp.dot(t, tref) < 0, -t, t)


@functools.partial(jax.jit, static_argnames=("maxp",))
def _trace(arrs, x0, tdir, wscale, hmax, maxp: int):
    """Trace the curve CE(i omega; phi) = 0 in (omega, phi1, phi2) from x0 in direction tdir (scaled
    coordinates) until it closes on the torus (phases mod 2 pi), the step collapses, or maxp points.

    Returns (points (maxp, 3), count, status): status 1 = closed, 2 = step collapsed, 0 = buffer full.
    """
    D = jnp.array([wscale, 1.0, 1.0])
    t0 = _tangent(arrs, x0, wscale, tdir)
    buf = jnp.zeros((maxp, 3)).at[0].set(x0)
    hmin = hmax * 1e-6

    def correct(y):
        def body(_, y):
            F = _F(arrs, y)
            J, _ = _scaled_jac(arrs, y, wscale)
            dy = -J.T @ _solve2(J @ J.T, F)
            return jnp.where(jnp.all(jnp.isfinite(dy)), y + D * dy, y)

        y = jax.lax.fori_loop(0, 6, body, y)
        v, scale = _ce(arrs, y[0], y[1:])
        return y, jnp.abs(v) / jnp.maximum(scale, 1e-300)

    def cond(st):
        i, x, t, h, steps, status, buf = st
        return (status < 0) & (i < maxp - 1) & (steps < 8 * maxp)

    def body(st):
        i, x, t, h, steps, status, buf = st
        y0 = x + h * D * t
        y, res = correct(y0)
        tn = _tangent(arrs, y, wscale, t)
        moved = jnp.linalg.norm((y - y0) / D)
        ok = (res < 1e-12) & (moved < 0.3 * h) & (jnp.dot(tn, t) > 0.97) & jnp.all(jnp.isfinite(y))
        ok &= y[0] > 0
        d = (y - x0) / D
        d = d.at[1:].set(jnp.mod(d[1:] + jnp.pi, TWO_PI) - jnp.pi)
        closed = ok & (i >= 8) & (jnp.linalg.norm(d) < 1.5 * h) & (jnp.dot(tn, t0) > 0.5)
        buf = jax.lax.dynamic_update_slice(buf, y[None, :], (i + 1, jnp.int32(0)))
        i = jnp.where(ok, i + 1, i)
        x = jnp.where(ok, y, x)
        t = jnp.where(ok, tn, t)
        h = jnp.where(ok, jnp.minimum(1.3 * h, hmax), 0.5 * h)
        status = jnp.where(closed, 1, jnp.where(h < hmin, 2, status))
        return i, x, t, h, steps + 1, status, buf

    st = (jnp.int32(0), x0, t0, hmax * 0.25, jnp.int32(0), jnp.int32(-1), buf)
    i, x, t, h, steps, status, buf = jax.lax.while_loop(cond, body, st)
    status = jnp.where(status < 0, 0, status)
    return buf, i + 1, status


# --------------------------------------------------------------------------------------------
# Result objects
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(eq=False)
class Curve:
    """One crossing curve inside the window: an ordered polyline (P points).

    omega (P,) rad/s, tau (P, m) seconds (fixed delays constant), rt (P, m) int8 root tendencies
    RT_j = sgn Re(ds/dtau_j) (eq. (23), with the sign of eq. (22) restored), kernel (P,) bool (every
    free tau_j < 2 pi / omega: Proposition 1's kernel), degenerate (P,) bool (tangency, multiple root,
    Proposition 2 violated, or a point that did not converge), residual (P,) relative |CE|.
    """

    omega: np.ndarray
    tau: np.ndarray
    rt: np.ndarray
    kernel: np.ndarray
    degenerate: np.ndarray
    residual: np.ndarray
    sensitivity: np.ndarray          # (P, m) complex ds/dtau_j at s = i omega
    loop: int = 0                    # index of the kernel curve it descends from
    phi: np.ndarray | None = None    # (P, mf) kernel coordinates omega*tau_free (lifted)

    def __len__(self):
        return int(self.omega.size)

    def to_json(self) -> dict:
        m = self.tau.shape[1]
        out = {"omega": [float(v) for v in self.omega]}
        for j in range(m):
            out[f"tau{j + 1}"] = [float(v) for v in self.tau[:, j]]
        for j in range(m):
            out[f"rt{j + 1}"] = [int(v) for v in self.rt[:, j]]
        out["kernel"] = [bool(v) for v in self.kernel]
        out["degenerate"] = [bool(v) for v in self.degenerate]
        return out


@dataclasses.dataclass(eq=False)
class CrossingCurves:
    """Every crossing curve of a system inside a delay window (CTCR, Proposition 1 and eq. (21)).

    Attributes:
        system: the system.
        window: (m, 2) seconds; a fixed delay J has (v, v).
        fix: {J: seconds} (1-based) for the delays held fixed (2-D slices of m >= 3 systems).
        free: 0-based indices of the free delays.
        omega_max: the proven bound on every crossing frequency (rad/s), :func:`omega_bound`.
        crossing_frequencies: (I, 2) rad/s, the whole crossing set of the system (independent of the
            window); one delay: degenerate intervals [omega_c, omega_c].
        slice_frequencies: (I', 2) the crossing set with the fixed delays held (= the above if none).
        crossing_set_exact: False where the full set of an m >= 3 non-affine system was sampled.
        curves: list of :class:`Curve` (the pieces inside the window).
        kernel_loops: the kernel curves in (omega, phi_free) lifted coordinates, each (L, 1+mf).
        method: "closed-form" (law of cosines / polygon) or "general" (z-polynomial + continuation).
        zero_root: True if s = 0 is a root for every delay (CE(0) = sum_k p_k(0) = 0).
    """

    system: object
    window: np.ndarray
    fix: dict
    free: tuple
    omega_max: float
    crossing_frequencies: np.ndarray
    slice_frequencies: np.ndarray
    crossing_set_exact: bool
    curves: list
    kernel_loops: list
    method: str
    zero_root: bool
    settings: dict = dataclasses.field(default_factory=dict)

    @property
    def n_delays(self) -> int:
        return int(self.window.shape[0])

    def points(self):
        """All curve points concatenated: (omega (P,), tau (P, m), rt (P, m), kernel, degenerate)."""
        if not self.curves:
            m = self.n_delays
            return (np.zeros(0), np.zeros((0, m)), np.zeros((0, m), np.int8), np.zeros(0, bool), np.zeros(0, bool))
        cat = lambda name: np.concatenate([getattr(c, name) for c in self.curves])
        return cat("omega"), cat("tau"), cat("rt"), cat("kernel"), cat("degenerate")

    def to_json(self) -> dict:
        """The JSON of ``jaxctcr curves --json``."""
        return {"crossing_frequencies": [[float(a), float(b)] for a, b in self.crossing_frequencies],
                "curves": [c.to_json() for c in self.curves]}

    def plot(self, ax=None, **kwargs):
        """Kernel and offspring curves with root-tendency arrows; axes in ms. Returns the handles."""
        from ._plot_ctcr import plot_crossing_curves
        return plot_crossing_curves(self, ax=ax, **kwargs)


# --------------------------------------------------------------------------------------------
# The crossing set
# --------------------------------------------------------------------------------------------

def _zero_root(red: Reduced) -> bool:
    return red.zero_root()


def _omega_grid(omega_max, n):
    return np.linspace(0.0, omega_max, int(n))


def _crossing_set_affine(red: Reduced, omega_max, n_omega):
    """Affine CE: the crossing set from the polygon margin (exact up to bisection)."""
    arrs = red.arrays()
    G = jnp.asarray(red.group())
    grid = _omega_grid(omega_max, n_omega)
    vals = np.asarray(_affine_margin_batch(arrs, G, jnp.asarray(grid)))
    if red.mf == 1:
        # one free delay: crossings are the zeros of (|a_1| - |a_0|) / (|a_0| + |a_1|)
        _, _, fun = _root_tools("affine1")
        params = (arrs, G)
        vals = _padded(lambda p, w: fun(p, w), grid.size, (params,), (grid,))
        zs, touches = _zeros_1d("affine1", params, grid, vals)
        pts = np.sort(np.concatenate([zs, touches]))
        return np.stack([pts, pts], axis=1), grid, vals, touches
    zs, touches = _zeros_1d("affine", (arrs, G), grid, vals)
    iv = _intervals_from_zeros("affine", (arrs, G), zs, touches, 0.0, omega_max)
    return iv, grid, vals, touches


def _crossing_points_general1(red: Reduced, omega_max, n_omega):
    """One free delay, general CE: zeros of the unit-circle product of the z-roots (of the pencil's
    eigenvalues on the matrix path)."""
    arrs = red.arrays()
    if isinstance(red, MatrixReduced):
        red.check_linear_last()
        kind, params = "pencil1", (arrs,)
    else:
        kind, params = "general1", (arrs, _scatter(red))
    grid = _omega_grid(omega_max, n_omega)
    _, _, fun = _root_tools(kind)
    vals = _padded(lambda p, w: fun(p, w), grid.size, (params,), (grid,))
    zs, touches = _zeros_1d(kind, params, grid, vals)
    pts = np.sort(np.concatenate([zs, touches]))
    return np.stack([pts, pts], axis=1), touches


def _affine_margin1(arrs, G, w):
    """One free delay, CE = a_0 + a_1 z: (|a_1| - |a_0|) / (|a_0| + |a_1|), zero exactly at the
    crossing frequencies (|z| = |a_0 / a_1| = 1) and changing sign there."""
    a = G @ _coef(arrs, w)
    A = jnp.abs(a)
    return (A[1] - A[0]) / jnp.maximum(A[0] + A[1], 1e-300)


def _tools_fun(kind):
    return {"affine": _affine_margin, "affine1": _affine_margin1, "general1": _general1_margin,
            "pencil1": unit_margin}[kind]


@functools.lru_cache(maxsize=None)
def _root_tools(kind: str):
    """Jitted vmapped (bisection, golden-section extremum, evaluation) of a scalar margin f(params, w)."""
    f = _tools_fun(kind)

    def fun(params, w):
        return f(*params, w)

    def bisect(params, a, b):
        fa = fun(params, a)

        def body(_, ab):
            a, b, fa = ab
            mid = 0.5 * (a + b)
            fm = fun(params, mid)
            same = (fm >= 0) == (fa >= 0)
            return jnp.where(same, mid, a), jnp.where(same, b, mid), jnp.where(same, fm, fa)

        a, b, _ = jax.lax.fori_loop(0, 64, body, (a, b, fa))
        return 0.5 * (a + b)

    def golden(params, a, b, sign):
        gr = (math.sqrt(5.0) - 1.0) / 2.0

        def body(_, st):
            a, b = st
            c = b - gr * (b - a)
            d = a + gr * (b - a)
            left = sign * fun(params, c) > sign * fun(params, d)
            return jnp.where(left, a, c), jnp.where(left, d, b)

        a, b = jax.lax.fori_loop(0, 80, body, (a, b))
        x = 0.5 * (a + b)
        return x, fun(params, x)

    return (jax.jit(jax.vmap(bisect, in_axes=(None, 0, 0))),
            jax.jit(jax.vmap(golden, in_axes=(None, 0, 0, 0))),
            jax.jit(jax.vmap(fun, in_axes=(None, 0))))


# --------------------------------------------------------------------------------------------
# Kernel loops (two free delays)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Loop:
    """A kernel curve in lifted kernel coordinates X = (omega, phi_1, phi_2) (phases unwrapped).

    ``closed``: the curve closes on the torus; X[-1] is then X[0] + (0, 2 pi w) for the integer
    winding w. Open curves (a crossing interval reaching omega -> 0, or a trace that failed) end
    where they end.
    """

    X: np.ndarray
    closed: bool
    winding: np.ndarray
    bad: np.ndarray          # (L,) bool: points whose refinement failed


def _close_lifted(X):
    """Append the closing point of a loop given by its distinct points (phases mod 2 pi ok)."""
    Xc = np.concatenate([X, X[:1]], axis=0)
    Xc[:, 1:] = np.unwrap(Xc[:, 1:], axis=0)
    w = np.round((Xc[-1, 1:] - Xc[0, 1:]) / TWO_PI).astype(np.int64)
    Xc[-1, 1:] = Xc[0, 1:] + TWO_PI * w
    return Xc, w


def _loops_affine(red: Reduced, intervals, n_cheb: int = 1024):
    """Closed-form kernel loops: for each crossing interval, branch + from the lower end to the upper
    end, then branch - back (the branches meet at the ends, where the triangle degenerates)."""
    arrs = red.arrays()
    G = jnp.asarray(red.group())
    loops = []
    for a, b in intervals:
        if b - a <= 1e-12 * max(1.0, b):                     # a tangency: one point
            _, th = (np.asarray(v) for v in _affine_kernel2_batch(arrs, G, jnp.asarray([a])))
            X = np.array([[a, th[0, 0, 0], th[0, 0, 1]]])
            loops.append(_Loop(X, False, np.zeros(2, np.int64), np.ones(1, bool)))
            continue
        open_low = a <= 0.0
        if open_low:
            # the interval reaches omega -> 0+: no fold there, curves escape to tau -> infinity
            a = b * 1e-6
        n = n_cheb
        for _ in range(4):
            # Chebyshev spacing: dense near the folds, where theta ~ sqrt(omega - omega_end)
            t = np.arange(n + 1) / n
            w = 0.5 * (a + b) - 0.5 * (b - a) * np.cos(np.pi * t)
            w[0], w[-1] = a, b
            _, th = (np.asarray(v) for v in _padded(lambda p, g, x: _affine_kernel2_batch(p, g, x), w.size,
                                                     (arrs, G), (w,)))
            step = np.abs(np.mod(np.diff(th, axis=0) + np.pi, TWO_PI) - np.pi).max()
            if step < 0.5:          # phases resolved: the unwrapping below is unambiguous
                break
            n *= 4
        plus = np.column_stack([w, th[:, 0, :]])
        minus = np.column_stack([w, th[:, 1, :]])[::-1]
        if open_low:
            X = np.concatenate([plus, minus], axis=0)
            X[:, 1:] = np.unwrap(X[:, 1:], axis=0)
            loops.append(_Loop(X, False, np.zeros(2, np.int64), np.zeros(X.shape[0], bool)))
        else:
            X = np.concatenate([plus, minus[1:-1]], axis=0)
            Xc, wnd = _close_lifted(X)
            loops.append(_Loop(Xc, True, wnd, np.zeros(Xc.shape[0], bool)))
    return loops


def _seeds_general(red: Reduced, omega_max, n_omega: int, n_theta: int, wscale):
    """Seeds of every kernel curve on an (omega, theta_1) grid: where a z_2-root crosses the unit
    circle along theta_1, and where one nearly touches it (a local minimum of min_r |log|z_r||)."""
    arrs = red.arrays()
    w = np.linspace(omega_max / n_omega, omega_max, n_omega)
    th = np.linspace(0.0, TWO_PI, n_theta, endpoint=False)
    Z = red.seed_roots(w, th)                           # (nw, nth, D)
    with np.errstate(divide="ignore", invalid="ignore"):
        ell = np.log(np.abs(Z))
    ell = np.where(np.isfinite(ell), ell, np.where(np.isnan(ell), 50.0, np.sign(ell) * 50.0))
    neg = np.sum(ell < 0, axis=-1)                      # roots inside the unit disk
    nxt = np.roll(neg, -1, axis=1)
    ii, jj = np.nonzero(neg != nxt)
    seeds = []
    if ii.size:
        j2 = (jj + 1) % n_theta
        l1 = ell[ii, jj]
        l2 = ell[ii, j2]
        r = np.argmin(np.abs(l1) + np.abs(l2), axis=-1)
        a = l1[np.arange(r.size), r]
        b = l2[np.arange(r.size), r]
        frac = np.clip(a / np.where(a - b == 0, 1, a - b), 0, 1)
        t1 = th[jj] + frac * (TWO_PI / n_theta)
        z1 = Z[ii, jj, r]
        seeds.append(np.column_stack([w[ii], t1, np.mod(-np.angle(z1), TWO_PI)]))
    # near misses: local minima (4-neighbour, periodic in theta) of d = min_r |ell|
    d = np.min(np.abs(ell), axis=-1)
    inner = (d < np.roll(d, 1, 1)) & (d <= np.roll(d, -1, 1))
    inner[1:-1] &= (d[1:-1] <= d[:-2]) & (d[1:-1] <= d[2:])
    inner &= d < 0.05
    ii, jj = np.nonzero(inner)
    if ii.size:
        r = np.argmin(np.abs(ell[ii, jj]), axis=-1)
        z = Z[ii, jj, r]
        seeds.append(np.column_stack([w[ii], th[jj], np.mod(-np.angle(z), TWO_PI)]))
    if not seeds:
        return np.zeros((0, 3)), w, (neg.min(axis=1) != neg.max(axis=1))
    X0 = np.concatenate(seeds, axis=0)
    X, res, _ = _project(arrs, X0, wscale)
    ok = (res < 1e-11) & np.all(np.isfinite(X), axis=1) & (X[:, 0] > 0) & (X[:, 0] <= omega_max)
    column_has = neg.min(axis=1) != neg.max(axis=1)
    return X[ok], w, column_has


_LOOP_CACHE: dict = {}


def _loops_general(red: Reduced, omega_max, n_omega: int = 768, n_theta: int = 256,
                   hmax: float = 0.02, maxp: int = 16384):
    """General path (memoised on the reduced coefficients): see :func:`_loops_general_uncached`."""
    key = red.key() + (float(omega_max), n_omega, n_theta, hmax, maxp)
    if key not in _LOOP_CACHE:
        if len(_LOOP_CACHE) > 64:
            _LOOP_CACHE.clear()
        _LOOP_CACHE[key] = _loops_general_uncached(red, omega_max, n_omega, n_theta, hmax, maxp)
    loops, wscale = _LOOP_CACHE[key]
    return [_Loop(L.X.copy(), L.closed, L.winding.copy(), L.bad.copy()) for L in loops], wscale


def _loops_general_uncached(red: Reduced, omega_max, n_omega: int, n_theta: int, hmax: float, maxp: int):
    """General path: trace every kernel curve by continuation from the seeds of the (omega, theta_1)
    sweep; a seed on (within 1e-3, scaled, of) a traced curve is covered."""
    arrs = red.arrays()
    wscale = omega_max / TWO_PI
    seeds, _, _ = _seeds_general(red, omega_max, n_omega, n_theta, wscale)
    loops = []
    if seeds.shape[0] == 0:
        return loops, wscale
    covered = np.zeros(seeds.shape[0], bool)
    cov_r = 1e-3          # seeds lie on their curve; traced chords deviate from it by ~1e-6
    for _ in range(256):
        todo = np.flatnonzero(~covered)
        if todo.size == 0:
            break
        x0 = seeds[todo[0]]
        buf, cnt, status = _trace(arrs, jnp.asarray(x0), jnp.array([1.0, 0.3, 0.2]), jnp.float64(wscale),
                                  jnp.float64(hmax), maxp=maxp)
        F = np.asarray(buf)[: int(cnt)]
        status = int(status)
        if status == 1:
            Xc, wnd = _close_lifted(F)
            loop = _Loop(Xc, True, wnd, np.zeros(Xc.shape[0], bool))
        else:
            bufb, cntb, _ = _trace(arrs, jnp.asarray(x0), jnp.array([-1.0, -0.3, -0.2]), jnp.float64(wscale),
                                   jnp.float64(hmax), maxp=maxp)
            B = np.asarray(bufb)[: int(cntb)]
            X = np.concatenate([B[::-1], F[1:]], axis=0)
            bad = np.zeros(X.shape[0], bool)
            bad[[0, -1]] = True
            loop = _Loop(X, False, np.zeros(2, np.int64), bad)
        if loops and _polyline_distance(loops, loop.X[loop.X.shape[0] // 2][None], wscale)[0] < cov_r:
            covered[todo[0]] = True       # a second trace of a known curve (not expected): dropped
            continue
        loops.append(loop)
        dist = _polyline_distance([loop], seeds[todo], wscale)
        covered[todo[dist < cov_r]] = True
        covered[todo[0]] = True
    else:
        warnings.warn("kernel tracing stopped after 256 curves; some seeds were left", RuntimeWarning)
    return loops, wscale


def _polyline_distance(loops, P, wscale):
    """Distance (scaled omega/wscale, phases mod 2 pi) from points P to the nearest segment of the
    lifted polylines of ``loops``."""
    from scipy.spatial import cKDTree

    V = np.concatenate([L.X for L in loops])
    nxt = np.concatenate([np.concatenate([L.X[1:], L.X[-1:]]) for L in loops])
    prv = np.concatenate([np.concatenate([L.X[:1], L.X[:-1]]) for L in loops])
    sc = np.array([wscale, 1.0, 1.0])
    wmax = max(float(V[:, 0].max()), float(np.max(P[:, 0]))) / wscale
    box = np.array([4.0 * wmax + 10.0, TWO_PI, TWO_PI])

    def keyed(X):
        K = X / sc
        K[:, 1:] = np.mod(K[:, 1:], TWO_PI)
        return np.minimum(K, np.nextafter(box, 0))

    _, idx = cKDTree(keyed(V), boxsize=box).query(keyed(P))
    best = np.full(P.shape[0], np.inf)
    for Q in (nxt[idx], prv[idx]):
        a = V[idx] / sc
        b = Q / sc
        d = P / sc - a
        d[:, 1:] = np.mod(d[:, 1:] + np.pi, TWO_PI) - np.pi
        e = b - a
        t = np.clip(np.sum(d * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0, 1)
        best = np.minimum(best, np.linalg.norm(d - t[:, None] * e, axis=1))
    return best


# --------------------------------------------------------------------------------------------
# Offspring (eq. (21)) inside a window; densification; clipping
# --------------------------------------------------------------------------------------------

def _shift_range(X, lo, hi):
    """Per free delay, the integer shifts k with (phi + 2 pi k)/omega in [lo, hi] for some point."""
    w = X[:, :1]
    klo = np.ceil((lo[None, :] * w - X[:, 1:]) / TWO_PI)
    khi = np.floor((hi[None, :] * w - X[:, 1:]) / TWO_PI)
    return klo, khi


def _densify(arrs, X, lo, hi, wscale, ndiv: int, bad, rounds: int = 30):
    """Insert Newton-projected midpoints until every segment that can appear in the window is
    shorter than 1/ndiv of the window (in tau, for the largest relevant offspring shift) and short in
    kernel coordinates."""
    span = hi - lo
    for _ in range(rounds):
        if X.shape[0] < 2:
            break
        klo, khi = _shift_range(X, lo, hi)
        a, b = X[:-1], X[1:]
        kl = np.minimum(klo[:-1], klo[1:])
        kh = np.maximum(khi[:-1], khi[1:])
        relevant = np.all(kl <= kh, axis=1)
        L2 = np.zeros(a.shape[0])
        for k in (kl, kh):
            ta = (a[:, 1:] + TWO_PI * k) / a[:, :1]
            tb = (b[:, 1:] + TWO_PI * k) / b[:, :1]
            L2 = np.maximum(L2, np.sum(((tb - ta) / span) ** 2, axis=1))
        kern = np.sqrt(((b[:, 0] - a[:, 0]) / wscale) ** 2 + np.sum((b[:, 1:] - a[:, 1:]) ** 2, axis=1))
        need = (relevant & (L2 > (1.0 / ndiv) ** 2)) | (kern > 0.05)
        need &= ~(bad[:-1] & bad[1:])
        idx = np.flatnonzero(need)
        if idx.size == 0:
            break
        mid = 0.5 * (a[idx] + b[idx])
        P, res, _ = _project(arrs, mid, wscale)
        seg = np.sqrt(((b[idx, 0] - a[idx, 0]) / wscale) ** 2 + np.sum((b[idx, 1:] - a[idx, 1:]) ** 2, axis=1))
        moved = np.sqrt(((P[:, 0] - mid[:, 0]) / wscale) ** 2 + np.sum((P[:, 1:] - mid[:, 1:]) ** 2, axis=1))
        good = (res < RESIDUAL_TOL) & (moved <= seg) & np.all(np.isfinite(P), axis=1)
        P = np.where(good[:, None], P, mid)
        X = np.insert(X, idx + 1, P, axis=0)
        bad = np.insert(bad, idx + 1, ~good)
    return X, bad


def _offspring_polylines(loop: _Loop, lo, hi):
    """The shifted copies (eq. (21), all integer shifts that reach the window) of a lifted loop,
    as polylines in (omega, Phi) with tau = Phi / omega; copies of a winding loop that continue each
    other are concatenated into one polyline."""
    X = loop.X
    klo, khi = _shift_range(X, lo, hi)
    kmin = klo.min(axis=0).astype(np.int64)
    kmax = khi.max(axis=0).astype(np.int64)
    if np.any(kmin > kmax):
        return []
    n_shift = int(np.prod(kmax - kmin + 1))
    if n_shift > 200000:
        raise WindowError(
            f"the window needs {n_shift} offspring copies of a kernel curve (delays far beyond 2 pi/omega); "
            "give a smaller window (seconds, not milliseconds?)")
    shifts = np.array(list(itertools.product(*[range(a, b + 1) for a, b in zip(kmin, kmax)])), dtype=np.int64)
    out = []
    w = loop.winding
    if not loop.closed or not np.any(w):
        for k in shifts:
            Y = X.copy()
            Y[:, 1:] += TWO_PI * k
            out.append((Y, loop.bad))
        return out
    # a loop that winds around the torus: its copies chain into infinite curves
    X = X.copy()
    bad = loop.bad
    j0 = int(np.flatnonzero(w)[0])
    if w[j0] < 0:
        X = X[::-1].copy()
        bad = bad[::-1]
        w = -w
    classes: dict = {}
    for k in shifts:
        n = int(k[j0] // w[j0])
        rep = tuple(int(v) for v in (k - n * w))
        classes.setdefault(rep, []).append(n)
    body, bbody = X[:-1], bad[:-1]
    for rep, ns in classes.items():
        n0, n1 = min(ns) - 1, max(ns) + 1
        parts, bparts = [], []
        for n in range(n0, n1 + 1):
            Y = body.copy()
            Y[:, 1:] += TWO_PI * (np.asarray(rep) + n * w)
            parts.append(Y)
            bparts.append(bbody)
        last = X[-1:].copy()
        last[:, 1:] += TWO_PI * (np.asarray(rep) + n1 * w)
        parts.append(last)
        bparts.append(bad[-1:])
        out.append((np.concatenate(parts), np.concatenate(bparts)))
    return out


def _clip(Y, lo, hi):
    """Runs of a polyline (omega, Phi) inside the window lo <= Phi/omega <= hi: (start, end, the
    outside neighbour before or None, the outside neighbour after or None). The edge points are
    refined by the caller, all in one batch."""
    tau = Y[:, 1:] / Y[:, :1]
    tol = 1e-12 * (hi - lo)
    inside = np.all((tau >= lo - tol) & (tau <= hi + tol), axis=1)
    if not inside.any():
        return []
    d = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    pieces = []
    for s, e in zip(starts, ends):
        pre = s - 1 if s > 0 else None
        post = e + 1 if e + 1 < Y.shape[0] else None
        pieces.append((s, e, pre, post))
    return pieces


def _edge_point(Yin, Yout, lo, hi):
    """Where the chord from an inside point to an outside point leaves the window: (x0, face, bound)."""
    best_t, face, bound = 2.0, 0, lo[0]
    dY = Yout - Yin
    for j in range(lo.size):
        for b in (lo[j], hi[j]):
            den = dY[1 + j] - b * dY[0]
            if den == 0:
                continue
            t = (b * Yin[0] - Yin[1 + j]) / den
            if 0 <= t <= 1 and t < best_t:
                best_t, face, bound = t, j, b
    if best_t > 1:
        best_t = 0.0
    return Yin + best_t * dY, face, bound


# --------------------------------------------------------------------------------------------
# Assembly: pieces -> curves with root tendencies and flags
# --------------------------------------------------------------------------------------------

def _pieces_2d(red: Reduced, loops, win_free_lo, win_free_hi, wscale, ndiv):
    """All offspring pieces inside the window: list of (X (Q, 3) kernel coords, bad (Q,), loop id)."""
    arrs = red.arrays()
    lo, hi = np.asarray(win_free_lo, float), np.asarray(win_free_hi, float)
    raw = []          # (Y, bad, loop, s, e, pre, post)
    for li, loop in enumerate(loops):
        X, bad = loop.X, loop.bad
        if X.shape[0] >= 2:
            X, bad = _densify(arrs, X, lo, hi, wscale, ndiv, bad)
        dense = _Loop(X, loop.closed, loop.winding, bad)
        for Y, b in _offspring_polylines(dense, lo, hi):
            for s, e, pre, post in _clip(Y, lo, hi):
                raw.append((Y, b, li, s, e, pre, post))
    # edge points, refined in one batch
    reqs = []
    for r, (Y, b, li, s, e, pre, post) in enumerate(raw):
        if pre is not None:
            reqs.append((r, 0) + _edge_point(Y[s], Y[pre], lo, hi))
        if post is not None:
            reqs.append((r, 1) + _edge_point(Y[e], Y[post], lo, hi))
    edge = {}
    if reqs:
        X0 = np.array([q[2] for q in reqs])
        faces = np.array([q[3] for q in reqs])
        bounds = np.array([q[4] for q in reqs])
        Xr, res, cres = _project_face(arrs, X0, wscale, faces, bounds)
        for q, x, rr, cr, x0 in zip(reqs, Xr, res, cres, X0):
            good = rr < RESIDUAL_TOL and cr < 1e-12 and np.all(np.isfinite(x))
            tau = x[1:] / x[0]
            good = good and np.all((tau >= lo - 1e-9 * (hi - lo)) & (tau <= hi + 1e-9 * (hi - lo)))
            edge[(q[0], q[1])] = (x if good else x0, not good)
    pieces = []
    for r, (Y, b, li, s, e, pre, post) in enumerate(raw):
        Xs, bs = [Y[s:e + 1]], [b[s:e + 1]]
        if (r, 0) in edge:
            x, bd = edge[(r, 0)]
            Xs.insert(0, x[None])
            bs.insert(0, np.array([bd]))
        if (r, 1) in edge:
            x, bd = edge[(r, 1)]
            Xs.append(x[None])
            bs.append(np.array([bd]))
        X = np.concatenate(Xs)
        B = np.concatenate(bs)
        # drop zero-length duplicates at the ends (an edge point equal to its neighbour)
        keep = np.ones(X.shape[0], bool)
        dup = np.all(np.abs(np.diff(X, axis=0)) <= 1e-15 * np.maximum(1, np.abs(X[1:])), axis=1)
        keep[1:] &= ~dup
        pieces.append((X[keep], B[keep], li))
    return pieces


def _finalize(red: Reduced, pieces, wscale):
    """Curves from pieces: Newton-certified residuals, root tendencies, kernel/degenerate flags."""
    from ._tendency import proposition2, tendencies

    if not pieces:
        return []
    arrs = red.arrays()
    X = np.concatenate([p[0] for p in pieces])
    bad = np.concatenate([p[1] for p in pieces])
    sizes = [p[0].shape[0] for p in pieces]
    # residual and singularity at every point; points above the tolerance get a Newton polish
    res, sing = _padded(lambda a, x: _residual_batch(a, x, jnp.float64(wscale)), X.shape[0], (arrs,), (X,))
    moved = np.ones(X.shape[0], bool)
    redo = np.flatnonzero(~(res < RESIDUAL_TOL))
    if redo.size:
        Xp, rp, sp = _project(arrs, X[redo], wscale)
        close = np.abs(Xp - X[redo]).max(axis=1) <= 1e-6 * np.maximum(1.0, np.abs(X[redo]).max(axis=1))
        X[redo] = np.where(close[:, None], Xp, X[redo])
        res[redo] = np.where(close, rp, res[redo])
        sing[redo] = np.where(close, sp, sing[redo])
        moved[redo] = close
    omega = X[:, 0]
    tau = red.full_taus(omega, X[:, 1:])
    qpa = red.tendency_arrays()
    T = tendencies(qpa, omega, tau)
    P2 = proposition2(qpa, omega, tau, red.free, rt=T.rt)
    free = list(red.free)
    kernel = np.all(tau[:, free] * omega[:, None] < TWO_PI, axis=1)
    degenerate = bad | ~moved | (T.residual >= RESIDUAL_TOL) | T.multiple
    degenerate |= np.any(T.rt[:, free] == 0, axis=1)
    degenerate |= ~np.all(P2.consistent[:, free], axis=1)
    if red.mf == 2:
        degenerate |= sing < 1e-8
    out = []
    o = 0
    for (Xi, _, li), n in zip(pieces, sizes):
        sl = slice(o, o + n)
        o += n
        out.append(Curve(omega=omega[sl], tau=tau[sl], rt=T.rt[sl].astype(np.int8), kernel=kernel[sl],
                         degenerate=degenerate[sl], residual=T.residual[sl], sensitivity=T.sensitivity[sl],
                         loop=li, phi=X[sl, 1:]))
    return out


def _points_1d(red: Reduced, points, lo, hi, wscale):
    """One free delay: crossing frequencies -> Newton-refined (omega, theta) -> offspring points."""
    arrs = red.arrays()
    om = points[:, 0]
    if om.size == 0:
        return []
    if red.affine:
        G = red.group()
        c = np.array([_np_coef(red, w) for w in om])                # (P, K)
        a = c @ G.T
        z = -a[:, 0] / a[:, 1]
        cand = [(w, np.mod(-np.angle(zz), TWO_PI)) for w, zz in zip(om, z)]
    elif isinstance(red, MatrixReduced):
        Z = red.points_1d_roots(om)
        cand = []
        for w, zz in zip(om, Z):
            zz = zz[np.isfinite(zz) & (np.abs(np.abs(zz) - 1) < 1e-5)]
            cand += [(w, np.mod(-np.angle(z), TWO_PI)) for z in zz]
    else:
        cand = []
        for w in om:
            cc = _np_coef(red, w)
            q = np.zeros(red.degrees[0] + 1, complex)
            for ck, e in zip(cc, red.exps[:, 0]):
                q[e] += ck
            r = np.roots(np.trim_zeros(q[::-1], "f"))
            r = r[np.abs(np.abs(r) - 1) < 1e-5]
            cand += [(w, np.mod(-np.angle(zz), TWO_PI)) for zz in r]
    X0 = np.array(cand, dtype=np.float64).reshape(-1, 2)
    X, res, sing = _project(arrs, X0, wscale)
    pieces = []
    for x, r, sg in zip(X, res, sing):
        w, th = x[0], np.mod(x[1], TWO_PI)
        k0 = math.ceil((lo[0] * w - th) / TWO_PI - 1e-12)
        k1 = math.floor((hi[0] * w - th) / TWO_PI + 1e-12)
        ks = np.arange(max(k0, 0 if lo[0] >= 0 else k0), k1 + 1)
        if ks.size == 0:
            continue
        Xk = np.column_stack([np.full(ks.size, w), th + TWO_PI * ks])
        pieces.append((Xk, np.full(ks.size, not (r < RESIDUAL_TOL)), len(pieces)))
    return pieces


def _np_coef(red: Reduced, w):
    s = 1j * w
    return np.array([np.polyval(c, s) for c in red.coeffs]) * np.exp(-s * red.hfix)


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------

_SET_CACHE: dict = {}


def _slice_crossing_set(red: Reduced, omega_max, n_omega, method):
    """Crossing set of the reduced problem (memoised on its coefficients). Returns (intervals, exact)."""
    key = red.key() + (float(omega_max), int(n_omega), method if method == "general" else "auto")
    if key not in _SET_CACHE:
        if len(_SET_CACHE) > 256:
            _SET_CACHE.clear()
        _SET_CACHE[key] = _slice_crossing_set_uncached(red, omega_max, n_omega, method)
    iv, exact = _SET_CACHE[key]
    return (None if iv is None else iv.copy()), exact


def _slice_crossing_set_uncached(red: Reduced, omega_max, n_omega, method):
    if red.mf == 1:
        # one free delay: the crossings are isolated zeros of a smooth 1-D function; the default
        # two-delay sweep is 16x denser than they need (the zeros are refined by bisection and
        # touches are caught by the local-minimum test)
        if n_omega == N_OMEGA:
            n_omega = N_OMEGA_1D
        if red.affine:
            pts, *_ = _crossing_set_affine(red, omega_max, n_omega)
        else:
            pts, _ = _crossing_points_general1(red, omega_max, n_omega)
        return pts, True
    if red.affine and method != "general":
        iv, *_ = _crossing_set_affine(red, omega_max, n_omega)
        return iv, True
    return None, red.mf == 2


def _merge_intervals(iv):
    iv = sorted([list(map(float, r)) for r in iv])
    out = []
    for a, b in iv:
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def _fold_point(arrs, x):
    """Newton on (CE = 0, det dCE/dphi = 0): an omega-extremum (fold) of a kernel curve."""

    def G(y):
        F = _F(arrs, y)
        J = jax.jacfwd(lambda u: _F(arrs, u))(y)
        return jnp.concatenate([F, jnp.reshape(jnp.linalg.det(J[:, 1:]), (1,))])

    def body(_, y):
        dy = -jnp.linalg.solve(jax.jacfwd(G)(y), G(y))
        return jnp.where(jnp.all(jnp.isfinite(dy)), y + dy, y)

    y = jax.lax.fori_loop(0, 12, body, x)
    v, scale = _ce(arrs, y[0], y[1:])
    return y, jnp.abs(v) / jnp.maximum(scale, 1e-300)


_fold_batch = jax.jit(jax.vmap(_fold_point, in_axes=(None, 0)))


def _fold_refine(red: Reduced, X0, wscale):
    """Refine the omega-extrema of traced kernel curves to the folds (the crossing-interval ends)."""
    X0 = np.asarray(X0, dtype=np.float64)
    Y, res = _padded(lambda a, x: _fold_batch(a, x), X0.shape[0], (red.arrays(),), (X0,))
    ok = (res < RESIDUAL_TOL) & (np.abs(Y[:, 0] - X0[:, 0]) < 0.05 * np.maximum(1.0, X0[:, 0]))
    return np.where(ok, Y[:, 0], X0[:, 0])


def _loop_intervals(red: Reduced, loops, wscale):
    if not loops:
        return np.zeros((0, 2))
    ext = []
    for L in loops:
        ext.append(L.X[np.argmin(L.X[:, 0])])
        ext.append(L.X[np.argmax(L.X[:, 0])])
    w = _fold_refine(red, np.array(ext), wscale)
    return _merge_intervals([[w[2 * i], w[2 * i + 1]] for i in range(len(loops))])


def _sampled_full_set(red_full: Reduced, omega_max, n_omega=512, n_theta=64, n_head=16):
    """m >= 3, non-affine: crossing evidence on a sampled torus (theta_1..theta_{m-2} on a grid)."""
    m = red_full.mf
    w = np.linspace(omega_max / n_omega, omega_max, n_omega)
    th = np.linspace(0, TWO_PI, n_theta, endpoint=False)
    heads = np.array(list(itertools.product(*[np.linspace(0, TWO_PI, n_head, endpoint=False)] * (m - 2))))
    if isinstance(red_full, MatrixReduced):
        H = np.array([np.concatenate([h, [t]]) for h in heads for t in th])       # (nh*nth, m-1)

        def f(_a, _s, ww, _h, _t):
            ww = np.asarray(ww)
            Zf = red_full.last_roots(np.repeat(ww, H.shape[0]), np.tile(H, (ww.size, 1)))
            return Zf.reshape(ww.size, heads.shape[0], th.size, -1)

        arrs = S = None
    else:
        arrs = red_full.arrays()
        S = _scatter(red_full)

        def fn(a, s, ww, hh, t):
            return _z_last_roots(a, s, ww, tuple(hh) + (t,))

        f = jax.jit(jax.vmap(jax.vmap(jax.vmap(fn, in_axes=(None, None, None, None, 0)),
                                      in_axes=(None, None, None, 0, None)), in_axes=(None, None, 0, None, None)))
    has = np.zeros(n_omega, bool)
    for c0 in range(0, n_omega, 64):
        Z = np.asarray(f(arrs, S, jnp.asarray(w[c0:c0 + 64]), jnp.asarray(heads), jnp.asarray(th)))
        inside = np.sum(np.abs(Z) < 1, axis=-1).reshape(Z.shape[0], -1)
        near = np.min(np.abs(np.log(np.abs(Z) + 1e-300)), axis=-1).reshape(Z.shape[0], -1).min(axis=1) < 1e-3
        has[c0:c0 + 64] = (inside.min(axis=1) != inside.max(axis=1)) | near
    if not has.any():
        return np.zeros((0, 2))
    d = np.diff(np.concatenate([[0], has.astype(np.int8), [0]]))
    s = np.flatnonzero(d == 1)
    e = np.flatnonzero(d == -1) - 1
    step = w[1] - w[0]
    return np.column_stack([np.maximum(w[s] - step, 0), np.minimum(w[e] + step, omega_max)])


@with_x64
class CrossingSet(NamedTuple):
    """The crossing set: ``intervals`` (I, 2) rad/s, the proven bound ``omega_max`` (rad/s) on every
    crossing frequency, and ``exact`` (False where an m >= 3 non-affine set was sampled). A
    NamedTuple: ``intervals, omega_max, exact = crossing_set(...)`` keeps working."""

    intervals: np.ndarray
    omega_max: float
    exact: bool

    def to_json(self) -> dict:
        return {"crossing_frequencies": [[float(a), float(b)] for a, b in self.intervals],
                "omega_max": float(self.omega_max), "exact": bool(self.exact)}


@with_x64
def crossing_set(system, *, n_omega: int = N_OMEGA, method: str = "auto") -> CrossingSet:
    """The crossing set of ``system``: every omega > 0 (rad/s) with CE(i omega; tau) = 0 for some delays.

    Returns a :class:`CrossingSet` (intervals (I, 2) rad/s, omega_max, exact). One delay: degenerate intervals
    [omega_c, omega_c] (the crossings are isolated frequencies). exact is False only for a non-affine
    system with three or more delays, whose set is sampled on a torus grid (resolution about
    omega_max / 512).
    """
    from ._neutral import refuse as _refuse_neutral
    _refuse_neutral(system, "crossing_set")
    absent = absent_delays(system)
    m = n_delays_of(system)
    wmax = omega_bound(system)
    if len(absent) == m:
        return CrossingSet(np.zeros((0, 2)), wmax, True)
    # a delay CE does not depend on is held at 0: it changes no crossing frequency
    red = reduce_system(system, {j + 1: 0.0 for j in absent}, method=method)
    iv, exact = _slice_crossing_set(red, wmax, n_omega, method)
    if iv is not None:
        return CrossingSet(iv, wmax, exact)
    if red.mf == 2:
        loops, wscale = _loops_general(red, wmax)
        return CrossingSet(_loop_intervals(red, loops, wscale), wmax, True)
    return CrossingSet(_sampled_full_set(red, wmax), wmax, False)


def _curves_with_absent(system, win, free, fix, gone, full, exact, wmax, n_omega, ndiv, method):
    """Two free delays, CE independent of one (or both): the crossings are those of the one-delay
    problem in the other delay, extruded as straight lines across the absent delay's window."""
    if len(gone) == 2:
        curves, slice_set, used = [], np.zeros((0, 2)), "closed-form"
    else:
        a = gone[0]
        ja, jp = free[a], free[1 - a]
        sub = crossing_curves(system, [tuple(win[jp])], fix={**fix, ja + 1: float(win[ja, 0])},
                              n_omega=n_omega, ndiv=ndiv, method=method)
        curves = _extrude(sub.curves, ja, float(win[ja, 0]), float(win[ja, 1]))
        slice_set, used = sub.slice_frequencies, sub.method
    red = reduce_system(system, fix, method=method)
    return CrossingCurves(system=system, window=win, fix=fix, free=free, omega_max=wmax,
                          crossing_frequencies=np.asarray(full).reshape(-1, 2),
                          slice_frequencies=np.asarray(slice_set).reshape(-1, 2),
                          crossing_set_exact=bool(exact), curves=curves, kernel_loops=[], method=used,
                          zero_root=_zero_root(red),
                          settings={"n_omega": int(n_omega), "ndiv": int(ndiv),
                                    "absent_delays": [free[i] + 1 for i in gone]})


@with_x64
def crossing_curves(system, window, *, fix: Mapping[int, float] | None = None, n_omega: int = N_OMEGA,
                    ndiv: int = 1000, method: str = "auto") -> CrossingCurves:
    """Every crossing curve of ``system`` inside a delay window (CTCR: Proposition 1, eq. (21)).

    Arguments:
        system: DelaySystem or QuasiPolynomial (retarded), m delays.
        window: one (lo, hi) pair per free delay, seconds (lo < hi, lo >= 0); or one per delay.
        fix: {J: seconds} (1-based J) delays held fixed; two free delays give curves, one gives
            points tau = (theta + 2 pi k)/omega. With m >= 3, fix all but two (2-D slices).
        n_omega: samples of the dense crossing-set sweep of [0, omega_max].
        ndiv: every curve segment is shorter than 1/ndiv of the window (in tau).
        method: "auto" (closed form where CE is affine in each exponential; the matrices for
            state-space systems with n >= CTCR_MATRIX_MIN_STATES), "closed-form", "general"
            (z-polynomial sweep and continuation, for any CE) or "matrix" (the same on the
            matrices, without the determinant expansion: :mod:`jaxctcr._pencil`); the last three
            force a path, e.g. for cross-checks.

    Returns a :class:`CrossingCurves`: the crossing set, the curve pieces in the window with omega,
    tau, RT_j = sgn Re(ds/dtau_j) per point and delay, and the kernel / degenerate flags.
    """
    from ._neutral import refuse as _refuse_neutral
    _refuse_neutral(system, "crossing_curves")
    if method not in ("auto", "closed-form", "general", "matrix"):
        raise ValueError(f"method must be 'auto', 'closed-form', 'general' or 'matrix'; got {method!r}")
    m = n_delays_of(system)
    win, free, fix = check_window(window, m, fix)
    if len(free) > 2:
        raise WindowError(
            f"crossing_curves maps at most two free delays; this system has {m}: fix {m - 2} of them with "
            f"fix={{J: seconds}} (--fix J=VALUE) to map a 2-D slice (crossing_set() gives the full crossing set)")
    wmax = omega_bound(system)
    red = reduce_system(system, fix, method=method)
    if method == "closed-form" and not red.affine:
        raise ValueError("method='closed-form' needs a CE affine in each free exponential "
                         "(a0 + a1 e^{-tau1 s} + a2 e^{-tau2 s}); use 'auto' or 'general'")
    set_method = method if method == "matrix" or (method == "general" and m == 2) else "auto"
    full, _, exact = crossing_set(system, n_omega=n_omega, method=set_method)
    matrix = isinstance(red, MatrixReduced)
    lo, hi = win[list(free), 0], win[list(free), 1]
    gone = [i for i, j in enumerate(free) if j in absent_delays(system)]
    if red.mf == 2 and gone:
        return _curves_with_absent(system, win, free, fix, gone, full, exact, wmax, n_omega, ndiv, method)
    wscale = wmax / TWO_PI
    loops = []
    if red.mf == 1:
        pts, _ = _slice_crossing_set(red, wmax, n_omega, method)
        slice_set = pts
        pieces = _points_1d(red, pts, lo, hi, wscale)
        used = "closed-form" if red.affine else ("matrix" if matrix else "general")
    else:
        if red.affine and method != "general":
            slice_set, _ = _slice_crossing_set(red, wmax, n_omega, method)
            loops = _loops_affine(red, slice_set)
            used = "closed-form"
        else:
            loops, wscale = _loops_general(red, wmax)
            slice_set = _loop_intervals(red, loops, wscale)
            used = "matrix" if matrix else "general"
        pieces = _pieces_2d(red, loops, lo, hi, wscale, ndiv)
    curves = _finalize(red, pieces, wscale)
    if not fix:
        full = slice_set if (m == red.mf and used == "closed-form") or m == 1 else full
    return CrossingCurves(system=system, window=win, fix=fix, free=free, omega_max=wmax,
                          crossing_frequencies=np.asarray(full).reshape(-1, 2),
                          slice_frequencies=np.asarray(slice_set).reshape(-1, 2),
                          crossing_set_exact=bool(exact), curves=curves,
                          kernel_loops=[L.X for L in loops], method=used, zero_root=_zero_root(red),
                          settings={"n_omega": int(n_omega), "ndiv": int(ndiv)})
