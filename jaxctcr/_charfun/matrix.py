"""The matrix path: det Delta(s) of a state-space system without expanding the determinant.

Delta(s; tau) = s I - A0 - sum_l A_l e^{-s h_l},  h = E tau,  Delta'(s) = I + sum_l h_l A_l e^{-s h_l}.

Expanding det Delta into a quasi-polynomial (:func:`jaxctcr.to_quasi_polynomial`) costs O(n 2^n);
here every quantity comes from an LU factorisation of the n x n matrix, O(n^3) a point:

* **Newton** on det Delta: d/ds log det Delta = tr(Delta^{-1} Delta'), so the step is
  1 / tr(Delta^{-1} Delta') (the "trace" Newton method for nonlinear eigenvalue problems).
* **Backward error** of a root s (Tisseur 2000): sigma_min(Delta(s)) / (|s| + ||A0||_2 +
  sum_l ||A_l||_2 |e^{-s h_l}|), the smallest relative perturbation of the matrices that makes s
  an exact eigenvalue; a multiple root shows as |w^H Delta'(s) v| ~ 0 (v, w the singular vectors;
  a Jordan block) or as a second singular value ~ 0 (a semisimple one).
* **The certificate**: the number of roots right of Re s = sigma by the argument principle on
  det Delta(sigma + i w), w: 0 -> Omega, with rigorous steps. On [w, w + t],
  X(t) = Delta(s)^{-1} (Delta(s + i t) - Delta(s)) has nuclear norm
      ||X||_* <= t sqrt(max(n, 4)) (||Delta^{-1}||_F + sum_l h_l e^{-sigma h_l} ||Delta^{-1} A_l||_F),
  and a step keeps it <= AP_SAFETY < 2. Then (mu_i the eigenvalues of X(t'), 0 <= t' <= t)
  every |mu_i| <= ||X||_2 <= ||X||_F <= AP_SAFETY / 2 < 1 (the rate is sqrt(max(n, 4))
  times a bound on ||X||_F / t), so det(I + X) = prod (1 + mu_i) never vanishes, and
  |Arg det(I + X)| <= sum_i asin|mu_i| <= pi/2 + asin(AP_SAFETY - 1) < pi (asin is convex on
  [0, 1] and sum |mu_i| <= ||X||_* < 2): det(I + X(t')) never crosses the negative real axis,
  so the phase of the next LU determinant is unwrapped exactly (AP_SAFETY = 1.8: at most
  pi/2 + asin(0.8) = 0.80 pi).
  A second proof of a step, often longer (where Delta ~ i w I the phase hardly moves while the
  nuclear bound still allows only ~ 1.8 w / n): arg det(I + X) = Im tr X + Im sum_i (log(1 + mu_i)
  - mu_i) while every |mu_i| < 1 (then Log det(I + X(t')) = tr Log(I + X(t')) is continuous in t',
  Log(1 + mu) being analytic on |mu| < 1), and |log(1 + mu) - mu| <= sum_{k>=2} |mu|^k / k <=
  |mu|^2 / (2 (1 - |mu|)), so the sum is at most sum |mu_i|^2 / (2 (1 - max |mu_i|)) <=
  ||X||_F^2 / (2 (1 - ||X||_F)) (Schur's inequality sum |mu_i|^2 <= ||X||_F^2, and |mu_i| <=
  ||X||_2 <= ||X||_F; before, ||X||_2 ||X||_* >= ||X||_F^2 was used here, a factor up to
  sqrt(n) larger); tr X(t') = i t' tr G - sum_l (e^{-i t' h_l} - 1) e^{-s h_l} tr(G A_l)
  (G = Delta^{-1}) gives |Im tr X(t')| <= t' tau_1, tau_1 = |Re tr G| + sum_l h_l e^{-sigma h_l}
  |tr(G A_l)|. With r_2 = ||G||_F + sum_l h_l e^{-sigma h_l} ||G A_l||_F (>= ||X(t')||_F / t'), any t
  with t r_2 < 1 and t tau_1 + (t r_2)^2 / (2 (1 - t r_2)) <= AP_PHASE < pi keeps every
  |mu_i| < 1 and |arg det(I + X(t'))| < pi on [0, t] (each term grows with t'): the step is the
  larger of the two. Past
  Omega = mu / TAIL_NUCLEAR, mu = ||A0||_* + sum_l ||A_l||_* e^{-sigma h_l} (and >= 1),
  det Delta = s^n det(I - M/s) with ||M/s||_* <= mu / |s| <= TAIL_NUCLEAR = 0.9 < 1: the eigenvalues
  nu_i of M/s have sum |nu_i| <= 0.9, so det(I - M/s) = prod (1 - nu_i) never vanishes, its phase
  Im tr Log(I - M/s) (continuous while ||M/s||_2 < 1) is at most sum asin|nu_i| <= asin(0.9) < pi/2
  (asin convex on [0, 1], asin 0 = 0: superadditive) and tends to 0 as |s| -> inf: the rest of the
  change is closed-form, n (pi/2 - arg s_Omega) - Arg det(I - M/s_Omega) (the principal Arg is the
  continuous one).
* **One walk for a ball of delays** (``ball=``): the count right of Re s = sigma is the same at
  every delay point of the ball B = {tau' : h' = E tau' >= 0, |h'_l - h_l| <= delta_l} (convex,
  so connected) if det Delta(s; tau') != 0 on the line for every tau' in B. On the contour made of
  the line segment |Im s| <= R and the arc |s| = R, Re s >= sigma (R >= Omega_B), this holds on the
  arc and on the line past Omega_B = mu_B / TAIL_NUCLEAR, mu_B = ||A0||_* + sum_l ||A_l||_*
  e^{-sigma h_l + |sigma| delta_l} >= ||M(s; tau')||_* for Re s >= sigma (|e^{-s h'}| <=
  e^{-sigma h'}), and it holds on |Im s| <= Omega_B by the walk at the centre tau: from a walk
  point s (Re s = sigma), for s' = s + i t', t' <= t, and tau' in B, X = G (Delta(s'; tau') -
  Delta(s; tau)) = i t' G - sum_l e^{-s h_l} (e^{-(s' (h'_l - h_l) + i t' h_l)} - 1) G A_l has
  ||X||_F <= t ||G||_F + sum_l e^{-sigma h_l} ||G A_l||_F (e^{(|sigma| + w + t) delta_l + t h_l} - 1)
  (|e^z - 1| <= e^{|z|} - 1, |s'| <= |sigma| + w + t), and a step keeps this <= BALL_NORM < 1, so
  I + X, hence Delta(s'; tau') = Delta(s; tau) (I + X), is nonsingular (conjugate symmetry covers
  Im s < 0). The count itself is the centre's walk (its steps are also the usual proven ones; its
  tail starts at Omega_B >= Omega). The argument principle on the contour is an integer continuous
  in tau' while no zero meets the contour: constant on B.

Every kernel is a single-point function vmapped once; float64/complex128 only.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._core.system import is_expanded
from .._runtime.batching import bucket, pad_rows, pow2_bucket
from .._runtime.cache import CachedKernel
from .quasipoly import require_f64

#: State-space systems with at least this many states use the matrix path (below it the
#: quasi-polynomial expansion is cheap and its scalar kernels are faster).
MATRIX_MIN_STATES = 7
#: Certificate: ||X||_* per step (< 2, see the module docstring; 0.9 before, which took twice the
#: steps), adaptive steps per pass, passes before a point is given up.
AP_SAFETY = 1.8
#: The second-order step: the phase bound |Im tr X| + ||X||_F^2 / (2 (1 - ||X||_F)) stays
#: below this (< pi; the margin covers the rounding of the LU phases).
AP_PHASE = 2.5
AP_STEPS = 32
#: The walk ends at Omega = mu / TAIL_NUCLEAR (mu bounds ||M(s)||_* on the line; < 1, see the
#: module docstring; 1/2 before, which walked 2.2x further along the geometric tail).
TAIL_NUCLEAR = 0.9
#: The ball walk (one count for all delays near a point): ||X||_F stays below this (< 1).
BALL_NORM = 0.9
#: Steps of one pass of walk_counts' batch (a lane whose walk ended is refilled between passes).
WALK_PASS = 16
AP_MAX_PASSES = 256
#: A Newton run from a nearby start counts as converged when its last step is below this
#: (relative to max(1, |s|)).
CONVERGED_STEP = 1e-12


class MatrixArrays(NamedTuple):
    """The system's matrices and the norms the bounds need (float64)."""

    A0: jax.Array          # (n, n)
    A: jax.Array           # (L, n, n)
    E: jax.Array           # (L, m)
    norm2_A0: jax.Array    # ||A0||_2
    norm2_A: jax.Array     # (L,) ||A_l||_2
    nuc_A0: jax.Array      # ||A0||_*
    nuc_A: jax.Array       # (L,) ||A_l||_*


def matrix_arrays(dde) -> MatrixArrays:
    A0 = np.asarray(dde.A0, dtype=np.float64)
    A = np.asarray(dde.A, dtype=np.float64).reshape(-1, *A0.shape)
    sv0 = np.linalg.svd(A0, compute_uv=False)
    svA = np.linalg.svd(A, compute_uv=False) if A.shape[0] else np.zeros((0, A0.shape[0]))
    return MatrixArrays(jnp.asarray(A0), jnp.asarray(A), jnp.asarray(np.asarray(dde.E, dtype=np.float64)),
                        jnp.asarray(sv0.max(initial=0.0)), jnp.asarray(svA.max(axis=1, initial=0.0)),
                        jnp.asarray(sv0.sum()), jnp.asarray(svA.sum(axis=1)))


def uses_matrix_path(dde) -> bool:
    """A state-space system large enough that the determinant expansion would dominate (and
    whose quasi-polynomial has not been expanded already, e.g. by a CTCR call)."""
    if not getattr(dde, "is_state_space", False) or dde.n < MATRIX_MIN_STATES:
        return False
    if getattr(dde, "N", None) is not None:        # neutral: the quasi-polynomial path (jaxctcr._roots.neutral)
        return False
    return dde._qp is None and not is_expanded(dde.source)


# --------------------------------------------------------------------------------------------
# Single-point kernels
# --------------------------------------------------------------------------------------------

def _delta(M: MatrixArrays, s, tau):
    """Delta(s), Delta'(s), e^{-s h_l}, h_l at one point."""
    n = M.A0.shape[0]
    h = M.E @ tau
    e = jnp.exp(-s * h)
    eye = jnp.eye(n, dtype=jnp.complex128)
    D = s * eye - M.A0 - jnp.einsum("l,lij->ij", e, M.A)
    dD = eye + jnp.einsum("l,lij->ij", h * e, M.A)
    return D, dD, e, h


def _scale(M: MatrixArrays, s, e):
    return jnp.abs(s) + M.norm2_A0 + jnp.sum(M.norm2_A * jnp.abs(e))


def _newton_step(M: MatrixArrays, s, tau):
    D, dD, _, _ = _delta(M, s, tau)
    tr = jnp.trace(jnp.linalg.solve(D, dD))
    step = 1.0 / tr
    step = jnp.where(jnp.isfinite(step), step, 0.0)
    lim = 10.0 * jnp.maximum(1.0, jnp.abs(s))
    return jnp.where(jnp.abs(step) > lim, step * lim / jnp.abs(step), step)


def newton_point(M: MatrixArrays, s0, tau, iterations: int = 30):
    """Newton on det Delta(.; tau) from s0. Returns (s, backward error, multiplicity measure
    |w^H Delta' v| max(1, |s|) / scale: small (<< 1) near a multiple root)."""
    require_f64(M.A0, tau)
    s = jax.lax.fori_loop(0, iterations, lambda _, s: s - _newton_step(M, s, tau),
                          jnp.asarray(s0, dtype=jnp.complex128))
    return _finish(M, s, tau)


def newton_point_converged(M: MatrixArrays, s0, tau, iterations: int):
    """:func:`newton_point` that also demands convergence: the backward error is +inf unless
    the last step moved s by at most CONVERGED_STEP max(1, |s|) (a start near the root, e.g. a
    neighbouring point's root, converges in a few steps; one that has not is rejected, not
    returned half-polished)."""
    require_f64(M.A0, tau)
    # stops at convergence (a batch runs until its last lane has converged or run out; a lane
    # gone non-finite stops too, and is rejected below)
    s, last = _newton_until(M, s0, tau, iterations, CONVERGED_STEP)
    s, resid, mult = _finish(M, s, tau)
    done = last <= CONVERGED_STEP * jnp.maximum(1.0, jnp.abs(s))
    return s, jnp.where(done, resid, jnp.inf), mult


def _newton_until(M: MatrixArrays, s0, tau, iterations: int, tol):
    """Newton from s0 until a step moves s by at most tol max(1, |s|) (or ``iterations`` steps):
    (s, the last step's size). A non-finite s stops at once (it stays non-finite: no root).
    Stopping at a step of tol changes s by O(tol^2) at a simple root (quadratic convergence);
    where convergence is slower (a multiple root) it runs on, to ``iterations``."""
    def small(s, last):
        return (last <= tol * jnp.maximum(1.0, jnp.abs(s))) | ~jnp.isfinite(s)

    def body(c):
        i, s, _ = c
        st = _newton_step(M, s, tau)
        return i + 1, s - st, jnp.abs(st)

    _, s, last = jax.lax.while_loop(
        lambda c: (c[0] < iterations) & ~small(c[1], c[2]), body,
        (jnp.asarray(0), jnp.asarray(s0, dtype=jnp.complex128), jnp.asarray(jnp.inf, dtype=jnp.float64)))
    return s, last


def _finish(M: MatrixArrays, s, tau):
    D, dD, e, _ = _delta(M, s, tau)
    U, S, Vh = jnp.linalg.svd(D)
    scale = jnp.maximum(_scale(M, s, e), jnp.finfo(jnp.float64).tiny)
    v = jnp.conj(Vh[-1])
    w = U[:, -1]
    mult = jnp.abs(jnp.vdot(w, dD @ v)) * jnp.maximum(1.0, jnp.abs(s)) / scale
    if S.shape[0] > 1:          # a second singular value ~ 0: a semisimple multiple eigenvalue
        mult = jnp.minimum(mult, S[-2] / scale)
    resid = S[-1] / scale
    ok = jnp.isfinite(resid)
    return s, jnp.where(ok, resid, jnp.inf), jnp.where(ok, mult, jnp.inf)


def backward_error(M: MatrixArrays, s, tau):
    D, _, e, _ = _delta(M, s, tau)
    S = jnp.linalg.svd(D, compute_uv=False)
    return S[-1] / jnp.maximum(_scale(M, s, e), 1e-300)


def _lu_sign_and_inverse(D):
    """(det D / |det D|, D^{-1}) from one LU factorisation."""
    lu, piv = jax.scipy.linalg.lu_factor(D)
    d = jnp.diag(lu)
    swaps = jnp.sum(piv != jnp.arange(piv.shape[0]))
    sign = jnp.prod(d / jnp.abs(d)) * jnp.where(swaps % 2 == 1, -1.0, 1.0)
    inv = jax.scipy.linalg.lu_solve((lu, piv), jnp.eye(D.shape[0], dtype=D.dtype))
    return sign, inv


def _step(M: MatrixArrays, inv, h, weights, ball=None):
    """A proven step length t from the current point (see the module docstring): the larger of
    the nuclear-norm step AP_SAFETY / r_* and the second-order step (the largest t with
    t r_2 < 1 and t tau_1 + (t r_2)^2 / (2 (1 - t r_2)) <= AP_PHASE, by bisection).
    ``ball`` = (sigma, w, delta): also at most the ball step (:func:`_ball_step`)."""
    n = M.A0.shape[0]
    fro = jnp.sqrt(jnp.sum(jnp.abs(inv) ** 2))
    # Delta^{-1} A_l with A_l real: one real product [Re G; Im G] [A_1 ... A_L] (2 L n^3 flops,
    # a quarter of the complex products)
    L = M.A.shape[0]
    G2 = jnp.concatenate([inv.real, inv.imag], axis=0)                     # (2n, n)
    prods = (G2 @ jnp.transpose(M.A, (1, 0, 2)).reshape(n, L * n)).reshape(2 * n, L, n)
    fro_l = jnp.sqrt(jnp.sum(prods ** 2, axis=(0, 2)))
    r2 = fro + jnp.sum(h * weights * fro_l)                  # ||X(t)||_F / t <=
    # sqrt(max(n, 4)) >= sqrt(n) bounds ||.||_* / ||.||_F and keeps ||X||_2 <= AP_SAFETY / 2 < 1
    rnuc = jnp.sqrt(float(max(n, 4))) * r2                    # ||X(t)||_* / t <=
    ii = jnp.arange(n)
    tr_l = jnp.abs(prods[ii, :, ii].sum(axis=0) + 1j * prods[n + ii, :, ii].sum(axis=0))  # |tr(G A_l)|
    tau1 = jnp.abs(jnp.trace(inv).real) + jnp.sum(h * weights * tr_l)   # |Im tr X(t)| / t <=
    t_nuc = AP_SAFETY / rnuc

    def excess(t):
        x = t * r2
        return jnp.where(x < 1.0, t * tau1 + x * x / (2.0 * jnp.maximum(1.0 - x, 1e-300)), jnp.inf)

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        ok = excess(mid) <= AP_PHASE
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, 30, bisect, (jnp.zeros_like(r2), 1.0 / r2))
    t = jnp.maximum(t_nuc, lo)
    if ball is not None:
        t = jnp.minimum(t, _ball_step(fro, fro_l, h, weights, *ball))
    return t


def _ball_step(fro, fro_l, h, weights, sigma, w, delta):
    """The ball step (module docstring, "one walk for a ball of delays"): the largest t with
    t ||G||_F + sum_l e^{-sigma h_l} ||G A_l||_F (exp((|sigma| + w + t) delta_l + t h_l) - 1)
    <= BALL_NORM (by bisection; 0 where not even t = 0 satisfies it: the walk then fails)."""
    a = jnp.abs(sigma) + w

    def bound(t):
        return t * fro + jnp.sum(weights * fro_l * jnp.expm1((a + t) * delta + t * h))

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        ok = bound(mid) <= BALL_NORM
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, 40, bisect, (jnp.zeros_like(fro), BALL_NORM / fro))
    return jnp.where(bound(lo) <= BALL_NORM, lo, 0.0)


def walk_start(M: MatrixArrays, tau, sigma, delta=None):
    """(Omega, state) of the walk along Re s = sigma: state = (w, phase, sign, next step).
    ``delta`` (L,): the walk for the ball |h' - h| <= delta (its Omega and steps)."""
    h = M.E @ tau
    weights = jnp.exp(-sigma * h)
    if delta is None:
        mu = M.nuc_A0 + jnp.sum(M.nuc_A * weights)
    else:
        mu = M.nuc_A0 + jnp.sum(M.nuc_A * jnp.exp(-sigma * h + jnp.abs(sigma) * delta))
    omega_max = jnp.maximum(mu / TAIL_NUCLEAR, 1.0)
    D, _, _, _ = _delta(M, sigma + 0j, tau)
    sign, inv = _lu_sign_and_inverse(D)
    ball = None if delta is None else (sigma, jnp.zeros(()), delta)
    return omega_max, (jnp.zeros(()), jnp.zeros(()), sign, _step(M, inv, h, weights, ball))


def walk_steps(M: MatrixArrays, tau, sigma, omega_max, state, steps: int, delta=None):
    """`steps` rigorous steps; w becomes NaN where the walk failed (det Delta ~ 0 on the line)."""
    h = M.E @ tau
    weights = jnp.exp(-sigma * h)

    def body(_, st):
        w, ph, sign, t = st
        running = w < omega_max
        w_new = jnp.minimum(w + t, omega_max)
        D, _, _, _ = _delta(M, sigma + 1j * w_new, tau)
        sign_new, inv = _lu_sign_and_inverse(D)
        t_new = _step(M, inv, h, weights, None if delta is None else (sigma, w_new, delta))
        dph = jnp.angle(sign_new / sign)
        bad = ~(jnp.isfinite(dph) & jnp.isfinite(t_new) & jnp.isfinite(t)) | (
            running & (t <= 1e-13 * jnp.maximum(1.0, w)))
        w_out = jnp.where(running, jnp.where(bad, jnp.nan, w_new), w)
        return (w_out, ph + jnp.where(running, dph, 0.0), jnp.where(running, sign_new, sign),
                jnp.where(running, t_new, t))

    return jax.lax.fori_loop(0, steps, body, tuple(state))


def walk_count(M: MatrixArrays, tau, sigma, omega_max, state):
    """Z = roots with Re s > sigma from a finished walk; -1 if it is not finished."""
    w, ph, sign, _ = state
    n = M.A0.shape[0]
    s_end = sigma + 1j * omega_max
    arg_end = jnp.angle(s_end)
    tail_det = jnp.angle(sign * jnp.exp(-1j * n * arg_end))        # Arg det(I - M/s_Omega)
    tail = n * (jnp.pi / 2 - arg_end) - tail_det
    z = n / 2.0 - (ph + tail) / jnp.pi
    ok = (w >= omega_max) & jnp.isfinite(z) & (jnp.abs(z - jnp.round(z)) < 1e-3)
    return jnp.where(ok, jnp.round(z), -1.0).astype(jnp.int64)


# --------------------------------------------------------------------------------------------
# Batched entry points
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _kernel(fn, static: tuple = ()):
    """One :class:`~jaxctcr._runtime.cache.CachedKernel` per (array function, static arguments): traced,
    lowered and exported once across processes (they were plain ``jax.jit``, traced per process)."""
    return CachedKernel(fn, static)


def _polish_arrays(M, cands, taus, *, iterations: int):
    f = jax.vmap(jax.vmap(lambda s, t: newton_point(M, s, t, iterations), in_axes=(0, None)))
    return f(cands, taus)


def _polish_converged_arrays(M, cands, taus, *, iterations: int):
    f = jax.vmap(jax.vmap(lambda s, t: newton_point_converged(M, s, t, iterations), in_axes=(0, None)))
    return f(cands, taus)


def _until_arrays(M, cands, taus, tol, *, iterations: int):
    f = jax.vmap(jax.vmap(lambda s, t: _newton_until(M, s, t, iterations, tol), in_axes=(0, None)))
    return f(cands, taus)


def _until_flat_arrays(M, s, taus, tol, *, iterations: int):
    return jax.vmap(lambda s, t: _newton_until(M, s, t, iterations, tol))(s, taus)


def _finish_arrays(M, s, taus):
    return jax.vmap(jax.vmap(lambda s, t: _finish(M, s, t), in_axes=(0, None)))(s, taus)


def polish_batch(M: MatrixArrays, cands, taus, iterations: int = 30):
    """Newton from every candidate (P, C) at its point (P, m), ``iterations`` steps."""
    return _kernel(_polish_arrays, (("iterations", int(iterations)),))(M, cands, taus)


def polish_converged_batch(M: MatrixArrays, cands, taus, iterations: int = 10):
    """As :func:`polish_batch`, the backward error +inf where the last step did not converge."""
    return _kernel(_polish_converged_arrays, (("iterations", int(iterations)),))(M, cands, taus)


def _until_batch(M: MatrixArrays, cands, taus, tol, iterations: int):
    return _kernel(_until_arrays, (("iterations", int(iterations)),))(M, cands, taus, jnp.float64(tol))


def _until_flat(M: MatrixArrays, s, taus, tol, iterations: int):
    return _kernel(_until_flat_arrays, (("iterations", int(iterations)),))(M, s, taus, jnp.float64(tol))


def _finish_batch(M: MatrixArrays, s, taus):
    return _kernel(_finish_arrays)(M, s, taus)


#: Newton lanes (one candidate at one point) still moving after the first steps are gathered into
#: batches of these sizes for the rest (a batch steps until its last lane stops).
LANE_BUCKETS = (64, 512, 4096)


def polish_lanes(M: MatrixArrays, cands, taus, iterations: int, *, tol: float, phases=(8,),
                 converged: bool):
    """Newton from every candidate (P, C) at its point (P, m), at most ``iterations`` steps, each
    lane stopping once a step is below tol max(1, |s|): the batch takes ``phases[0]`` steps
    together, then only the lanes still moving go on (gathered), ``phases[1]`` steps, and so on
    (the last phase to ``iterations``), so that a few slow lanes do not keep the whole batch
    stepping. Returns numpy (s, backward error, multiplicity measure) as :func:`newton_point`;
    ``converged``: the backward error is +inf where the last step was not below the tolerance
    (:func:`newton_point_converged`, whose result this is, lane by lane)."""
    cands = jnp.asarray(cands)
    taus = jnp.asarray(taus)
    done_it = min(int(phases[0]), iterations)
    s, last = (np.array(v) for v in _until_batch(M, cands, taus, tol, done_it))
    taus_np = np.asarray(taus)
    for k, ph in enumerate(list(phases[1:]) + [iterations]):
        ph = iterations - done_it if k == len(phases) - 1 else min(int(ph), iterations - done_it)
        if ph <= 0:
            break
        with np.errstate(invalid="ignore"):
            moving = np.isfinite(s) & ~(last <= tol * np.maximum(1.0, np.abs(s)))
        if not moving.any():
            break
        pi, ci = np.nonzero(moving)
        K = pi.size
        b = bucket(K, LANE_BUCKETS)
        s2, last2 = _until_flat(M, jnp.asarray(pad_rows(s[pi, ci], b)), jnp.asarray(pad_rows(taus_np[pi], b)),
                                tol, ph)
        s[pi, ci] = np.asarray(s2)[:K]
        last[pi, ci] = np.asarray(last2)[:K]
        done_it += ph
    s_out, resid, mult = (np.asarray(v) for v in _finish_batch(M, jnp.asarray(s), taus))
    if converged:
        with np.errstate(invalid="ignore"):
            done = last <= tol * np.maximum(1.0, np.abs(s_out))
        resid = np.where(done, resid, np.inf)
    return s_out, resid, mult


def _start_arrays(M, taus, sigma):
    return jax.vmap(lambda t, sg: walk_start(M, t, sg))(taus, sigma)


def _steps_arrays(M, taus, sigma, omega_max, state, *, steps: int):
    return jax.vmap(lambda t, sg, om, *st: walk_steps(M, t, sg, om, st, steps))(taus, sigma, omega_max, *state)


def _ball_start_arrays(M, taus, sigma, delta):
    return jax.vmap(lambda t, sg, d: walk_start(M, t, sg, d))(taus, sigma, delta)


def _ball_steps_arrays(M, taus, sigma, omega_max, state, delta, *, steps: int):
    return jax.vmap(lambda t, sg, om, d, *st: walk_steps(M, t, sg, om, st, steps, d))(
        taus, sigma, omega_max, delta, *state)


def _count_arrays(M, taus, sigma, omega_max, state):
    return jax.vmap(lambda t, sg, om, *st: walk_count(M, t, sg, om, st))(taus, sigma, omega_max, *state)


def _scan_arrays(M, taus, sigmas, omegas):
    return jax.vmap(lambda t, sg, ws: jax.vmap(lambda w: backward_error(M, sg + 1j * w, t))(ws))(
        taus, sigmas, omegas)


def _start_batch(M, taus, sigma):
    return _kernel(_start_arrays)(M, taus, sigma)


def _steps_batch(M, taus, sigma, omega_max, state, steps: int):
    return _kernel(_steps_arrays, (("steps", int(steps)),))(M, taus, sigma, omega_max, tuple(state))


def _ball_start_batch(M, taus, sigma, delta):
    return _kernel(_ball_start_arrays)(M, taus, sigma, delta)


def _ball_steps_batch(M, taus, sigma, omega_max, state, delta, steps: int):
    return _kernel(_ball_steps_arrays, (("steps", int(steps)),))(M, taus, sigma, omega_max, tuple(state), delta)


def _count_batch(M, taus, sigma, omega_max, state):
    return _kernel(_count_arrays)(M, taus, sigma, omega_max, tuple(state))


def scan_batch(M, taus, sigmas, omegas):
    """Backward error on s = sigma + i w for every w of omegas (F, S), per point (F,)."""
    return _kernel(_scan_arrays)(M, jnp.asarray(taus), jnp.asarray(sigmas), jnp.asarray(omegas))


def walk_counts(M: MatrixArrays, taus, sigma, *, max_passes: int = AP_MAX_PASSES, chunk: int = 256,
                ball=None):
    """Rigorous counts of the roots with Re s > sigma at points taus (P, m); -1 where the walk
    failed, -2 where it did not finish in max_passes x AP_STEPS steps. Returns (counts int64, steps).
    ``ball`` (P, L) >= 0: each count holds for every delay point whose h' = E tau' has
    |h'_l - h_l| <= ball_l (module docstring); a walk that cannot prove it for the ball fails (-1).

    One batch of B lanes (B = chunk, or the points' power-of-two bucket) walks WALK_PASS steps a
    pass; a lane whose walk has ended (or run out of passes) is counted and refilled with the next
    point's start, so that no lane idles while points wait (each lane's walk is the same as in a
    batch of its own: every kernel is vmapped per point)."""
    taus = np.asarray(taus, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    P = taus.shape[0]
    out = np.full(P, -1, dtype=np.int64)
    ok_in = np.nonzero(np.isfinite(sigma))[0]
    Q = ok_in.size
    if Q == 0:
        return out, 0
    B = pow2_bucket(min(Q, chunk))
    # every point's start (Omega and the first LU) in batches of B
    om_all = np.empty(Q)
    st_all = [np.empty(Q), np.empty(Q), np.empty(Q, dtype=np.complex128), np.empty(Q)]
    for start in range(0, Q, B):
        idx = ok_in[start:start + B]
        if ball is None:
            om, st = _start_batch(M, jnp.asarray(pad_rows(taus[idx], B)), jnp.asarray(pad_rows(sigma[idx], B)))
        else:
            om, st = _ball_start_batch(M, jnp.asarray(pad_rows(taus[idx], B)), jnp.asarray(pad_rows(sigma[idx], B)),
                                       jnp.asarray(pad_rows(ball[idx], B)))
        om_all[start:start + idx.size] = np.asarray(om)[:idx.size]
        for a, v in zip(st_all, st):
            a[start:start + idx.size] = np.asarray(v)[:idx.size]
    # lanes: lane_q[b] = the point (index into ok_in) lane b walks, -1 when idle (an idle lane
    # repeats a finished walk: w = Omega, nothing moves)
    first = min(B, Q)
    lane_q = np.full(B, -1, dtype=np.int64)
    lane_q[:first] = np.arange(first)
    src = np.where(lane_q >= 0, lane_q, first - 1)
    t_l, s_l, om_l = taus[ok_in[src]], sigma[ok_in[src]], om_all[src].copy()
    if ball is not None:
        ball = np.asarray(ball, dtype=np.float64)
        d_l = ball[ok_in[src]]
    st_l = [a[src].copy() for a in st_all]
    st_l[0][lane_q < 0] = om_l[lane_q < 0]
    passes = np.zeros(B, dtype=np.int64)
    lane_passes = max(1, max_passes * AP_STEPS // WALK_PASS)      # the same step budget
    nxt = first
    used = 0
    while True:
        if ball is None:
            st = _steps_batch(M, jnp.asarray(t_l), jnp.asarray(s_l), jnp.asarray(om_l),
                              tuple(jnp.asarray(a) for a in st_l), WALK_PASS)
        else:
            st = _ball_steps_batch(M, jnp.asarray(t_l), jnp.asarray(s_l), jnp.asarray(om_l),
                                   tuple(jnp.asarray(a) for a in st_l), jnp.asarray(d_l), WALK_PASS)
        active = lane_q >= 0
        passes[active] += 1
        used = max(used, int(passes[active].max(initial=0)) * WALK_PASS)
        w = np.asarray(st[0])
        running = np.isfinite(w) & (w < om_l)
        ended = active & ~running
        over = active & running & (passes >= lane_passes)
        st_l = [np.array(a) for a in st]
        if ended.any():
            res = np.asarray(_count_batch(M, jnp.asarray(t_l), jnp.asarray(s_l), jnp.asarray(om_l), st))
            out[ok_in[lane_q[ended]]] = res[ended]
        out[ok_in[lane_q[over]]] = -2
        free = np.nonzero(ended | over)[0]
        if free.size:
            take = free[:max(0, min(free.size, Q - nxt))]
            q = np.arange(nxt, nxt + take.size)
            nxt += take.size
            lane_q[take] = q
            t_l[take], s_l[take], om_l[take] = taus[ok_in[q]], sigma[ok_in[q]], om_all[q]
            if ball is not None:
                d_l[take] = ball[ok_in[q]]
            for a, b in zip(st_l, st_all):
                a[take] = b[q]
            passes[take] = 0
            idle = free[take.size:]
            lane_q[idle] = -1
            st_l[0][idle] = om_l[idle]
        if not np.any(lane_q >= 0):
            break
    return out, used


def omega_radius(M: MatrixArrays, taus, sigma) -> np.ndarray:
    """2 mu (mu bounds ||M(s)||_* on Re s = sigma): no root on the line beyond it (the walk's own
    end, mu / TAIL_NUCLEAR, is below it; the hunt scans up to this radius)."""
    taus = np.asarray(taus, dtype=np.float64)
    h = taus @ np.asarray(M.E).T
    w = np.exp(-np.asarray(sigma)[:, None] * h)
    mu = float(M.nuc_A0) + np.sum(np.asarray(M.nuc_A)[None, :] * w, axis=1)
    return np.maximum(2.0 * mu, 1.0)


def sensitivity_point(M: MatrixArrays, s, tau):
    """ds/dtau_j = -(w^H dDelta/dtau_j v) / (w^H Delta'(s) v) at a simple root s (shape (m,)),
    with v, w the right and left singular vectors of sigma_min(Delta(s)) (eq. (22) with its sign);
    dDelta/dtau_j = s sum_l E_lj A_l e^{-s h_l}."""
    D, dD, e, _ = _delta(M, s, tau)
    U, _, Vh = jnp.linalg.svd(D)
    v = jnp.conj(Vh[-1])
    w = U[:, -1]
    den = jnp.vdot(w, dD @ v)
    Av = jnp.einsum("lij,j->li", M.A, v)                     # (L, n)
    wAv = jnp.einsum("i,li->l", jnp.conj(w), Av) * e * s      # (L,)
    num = wAv @ M.E                                            # (m,)
    return -num / den


def _sensitivity_arrays(M: MatrixArrays, roots, taus):
    per_point = jax.vmap(sensitivity_point, in_axes=(None, 0, None))
    return jax.vmap(per_point, in_axes=(None, 0, 0))(M, roots, taus)


_SENSITIVITY_KERNEL = CachedKernel(_sensitivity_arrays)


def sensitivity_batch(M: MatrixArrays, roots, taus):
    """ds_i/dtau_j at roots (P, K) of det Delta(.; taus[p]) -> (P, K, m), compiled once per shape
    (it ran op by op before: the schedule's LP gradients at large n)."""
    return _SENSITIVITY_KERNEL(M, jnp.asarray(roots, dtype=jnp.complex128), jnp.asarray(taus, dtype=jnp.float64))


def tendency_point(M: MatrixArrays, w, tau):
    """At s = i w (a crossing point): (ds/dtau (m,), multiplicity measure, backward error), the
    matrix twin of the quasi-polynomial kernel of :mod:`jaxctcr._ctcr.tendency`."""
    s = 1j * jnp.asarray(w, dtype=jnp.float64)
    D, dD, e, _ = _delta(M, s, tau)
    U, S, Vh = jnp.linalg.svd(D)
    v = jnp.conj(Vh[-1])
    u = U[:, -1]
    scale = jnp.maximum(_scale(M, s, e), jnp.finfo(jnp.float64).tiny)
    den = jnp.vdot(u, dD @ v)
    mult = jnp.abs(den) * jnp.maximum(1.0, jnp.abs(s)) / scale
    if S.shape[0] > 1:
        mult = jnp.minimum(mult, S[-2] / scale)
    Av = jnp.einsum("lij,j->li", M.A, v)
    num = (jnp.einsum("i,li->l", jnp.conj(u), Av) * e * s) @ M.E
    return -num / den, mult, S[-1] / scale


def _tendency_arrays(M, omega, taus):
    return jax.vmap(tendency_point, in_axes=(None, 0, 0))(M, omega, taus)


_tendency_jit = CachedKernel(_tendency_arrays)


def tendency_batch(M: MatrixArrays, omega, taus):
    """Root tendencies at crossing points omega (P,), taus (P, m): numpy (S (P, m), mult, residual)."""
    omega = np.asarray(omega, dtype=np.float64)
    taus = np.asarray(taus, dtype=np.float64)
    P = omega.size
    B = pow2_bucket(P)
    out = _tendency_jit(M, jnp.asarray(pad_rows(omega, B)), jnp.asarray(pad_rows(taus, B)))
    return tuple(np.asarray(o)[:P] for o in out)
