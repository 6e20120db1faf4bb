"""CTCR single-point JAX kernels, vmapped and jitted once at the boundary: the curve equation
CE(i omega; phi) in kernel coordinates x = (omega, phi_1..phi_mf) and its Newton projections, the
closed form (law of cosines), the z-polynomial of the general path, the scalar margins of the 1-D
zero finder with their bisection / golden-section tools, the fold refinement, and the padded calls
(static batch sizes) that run them on numpy arrays. ``arrs`` is ``Reduced.arrays()`` or, on the
matrix path, a :class:`jaxctcr._ctcr.pencil.PencilArrays` (dispatched inside :func:`_ce`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import bucket, pad_rows, to_device
from .._runtime.cache import CachedKernel
from .pencil import PencilArrays, pencil_ce, unit_margin


TWO_PI = 2.0 * math.pi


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
    the scaled determinant, scale 1: :func:`jaxctcr._ctcr.pencil.pencil_ce`)."""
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


def _gauss_newton_step(arrs, x, wscale):
    """One minimum-norm Gauss-Newton step towards CE = 0 in scaled (omega/wscale, phi) coordinates,
    its scaled length capped at 0.5: (the new x, or x where the step is not finite; the step was
    finite; its scaled length before the cap; the scale D)."""
    F = _F(arrs, x)
    J, D = _scaled_jac(arrs, x, wscale)
    dy = -J.T @ _solve2(J @ J.T, F)
    dx = D * dy
    ok = jnp.all(jnp.isfinite(dx))
    lim = 0.5
    nrm = jnp.linalg.norm(dy)
    dx = jnp.where(nrm > lim, dx * lim / jnp.maximum(nrm, 1e-300), dx)
    return jnp.where(ok, x + dx, x), ok, nrm, D


def _project_point(arrs, x0, wscale, iterations: int = 8):
    """Minimum-norm Gauss-Newton onto the curve CE = 0 in scaled (omega/wscale, phi) coordinates.

    Returns (x, relative residual, sigma_min(J)/scale): the last is small at a singular point of the
    curve (a self-intersection or a multiple root) and, for one free delay (square J), at a tangency.
    """
    x = jax.lax.fori_loop(0, iterations, lambda _, x: _gauss_newton_step(arrs, x, wscale)[0], x0)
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


# jitted, vmapped entry points (arrays as arguments: one compilation per shape), traced and
# lowered once per argument signature across processes (:class:`jaxctcr._runtime.cache.CachedKernel`)

def _residual_arrays(arrs, X, wscale):
    return jax.vmap(_residual_point, in_axes=(None, 0, None))(arrs, X, wscale)


def _project_arrays(arrs, X, wscale):
    return jax.vmap(_project_point, in_axes=(None, 0, None))(arrs, X, wscale)


def _project_face_arrays(arrs, X, wscale, face, bound):
    return jax.vmap(_project_on_face, in_axes=(None, 0, None, 0, 0))(arrs, X, wscale, face, bound)


def _affine_margin_arrays(arrs, G, w):
    return jax.vmap(_affine_margin, in_axes=(None, None, 0))(arrs, G, w)


def _affine_kernel2_arrays(arrs, G, w):
    return jax.vmap(_affine_kernel2, in_axes=(None, None, 0))(arrs, G, w)


_residual_batch = CachedKernel(_residual_arrays)
_project_batch = CachedKernel(_project_arrays)
_project_face_batch = CachedKernel(_project_face_arrays)
_affine_margin_batch = CachedKernel(_affine_margin_arrays)
_affine_kernel2_batch = CachedKernel(_affine_kernel2_arrays)


#: Static batch sizes of the vmapped kernels (few shapes, so few compilations: a map's curves and
#: cross-check all fit the first, so each kernel compiles once); larger batches are processed in
#: chunks of the largest.
BUCKETS = (2048, 16384)


def _bucket(n: int) -> int:
    return bucket(n, BUCKETS, cap=True)


def _padded(fn, n, consts, batched, *, size=_bucket, big: int = BUCKETS[-1]):
    """Call a jitted vmapped ``fn(*consts, *batched)`` on batches padded to a static size
    (``size(k)``, the BUCKETS ladder by default; chunks of ``big`` rows beyond it); returns numpy
    outputs cut back to n rows."""
    if n == 0:
        return None
    outs = []
    for c0 in range(0, n, big):
        c1 = min(n, c0 + big)
        k = c1 - c0
        N = size(k)
        out = fn(*consts, *(to_device(pad_rows(np.asarray(b)[c0:c1], N)) for b in batched))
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


def _scatter(red):                    # red: a problem.Reduced (it imports this module)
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


def _seed_grid_arrays(arrs, S, w, th1):
    return jax.vmap(jax.vmap(_seed_grid_fn, in_axes=(None, None, None, 0)), in_axes=(None, None, 0, None))(
        arrs, S, w, th1)


_seed_grid = CachedKernel(_seed_grid_arrays)


def _affine_margin1(arrs, G, w):
    """One free delay, CE = a_0 + a_1 z: (|a_1| - |a_0|) / (|a_0| + |a_1|), zero exactly at the
    crossing frequencies (|z| = |a_0 / a_1| = 1) and changing sign there."""
    a = G @ _coef(arrs, w)
    A = jnp.abs(a)
    return (A[1] - A[0]) / jnp.maximum(A[0] + A[1], 1e-300)


def _tools_fun(kind):
    return {"affine": _affine_margin, "affine1": _affine_margin1, "general1": _general1_margin,
            "pencil1": unit_margin}[kind]


def _margin_fun(params, w, kind):
    return _tools_fun(kind)(*params, w)


def _bisect_point(params, a, b, kind):
    fa = _margin_fun(params, a, kind)

    def body(_, ab):
        a, b, fa = ab
        mid = 0.5 * (a + b)
        fm = _margin_fun(params, mid, kind)
        same = (fm >= 0) == (fa >= 0)
        return jnp.where(same, mid, a), jnp.where(same, b, mid), jnp.where(same, fm, fa)

    a, b, _ = jax.lax.fori_loop(0, 64, body, (a, b, fa))
    return 0.5 * (a + b)


def _golden_point(params, a, b, sign, kind):
    gr = (math.sqrt(5.0) - 1.0) / 2.0

    def body(_, st):
        a, b = st
        c = b - gr * (b - a)
        d = a + gr * (b - a)
        left = sign * _margin_fun(params, c, kind) > sign * _margin_fun(params, d, kind)
        return jnp.where(left, a, c), jnp.where(left, d, b)

    a, b = jax.lax.fori_loop(0, 80, body, (a, b))
    x = 0.5 * (a + b)
    return x, _margin_fun(params, x, kind)


def _bisect_arrays(params, a, b, *, kind):
    return jax.vmap(lambda lo, hi: _bisect_point(params, lo, hi, kind))(a, b)


def _golden_arrays(params, a, b, sign, *, kind):
    return jax.vmap(lambda lo, hi, sg: _golden_point(params, lo, hi, sg, kind))(a, b, sign)


def _margin_arrays(params, w, *, kind):
    return jax.vmap(lambda x: _margin_fun(params, x, kind))(w)


@functools.lru_cache(maxsize=None)
def _root_tools(kind: str):
    """Jitted vmapped (bisection, golden-section extremum, evaluation) of a scalar margin f(params, w)
    (exported once per signature: :class:`jaxctcr._runtime.cache.CachedKernel`)."""
    static = (("kind", str(kind)),)
    return (CachedKernel(_bisect_arrays, static), CachedKernel(_golden_arrays, static),
            CachedKernel(_margin_arrays, static))


# --------------------------------------------------------------------------------------------
# Folds of a kernel curve (the ends of a crossing interval)
# --------------------------------------------------------------------------------------------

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


def _fold_arrays(arrs, X):
    return jax.vmap(_fold_point, in_axes=(None, 0))(arrs, X)


_fold_batch = CachedKernel(_fold_arrays)
