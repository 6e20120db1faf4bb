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

The pieces (each imports only those above it):

* :mod:`jaxctcr._ctcr.kernels`: single-point JAX kernels, their padded batch calls, the z-polynomial;
* :mod:`jaxctcr._ctcr.problem`: window / fix checks, :func:`omega_bound`, :class:`Reduced`;
* :mod:`jaxctcr._ctcr.results`: :class:`Curve`, :class:`CrossingCurves`, :class:`CrossingSet`;
* :mod:`jaxctcr._ctcr.crossing_set`: the crossing set (1-D zero finding, folds, the sampled torus);
* :mod:`jaxctcr._ctcr.loops`: kernel loops (closed form; seeds and continuation);
* :mod:`jaxctcr._ctcr.offspring`: offspring, densification, clipping, assembly into curves;
* this module: the public drivers :func:`crossing_set` and :func:`crossing_curves`, and the names of
  the pieces that other modules use (re-exported, so ``from jaxctcr._ctcr.curves import ...`` keeps working).
"""

from __future__ import annotations

import dataclasses

from typing import TYPE_CHECKING, Mapping

import numpy as np

from .._charfun.quasipoly import with_x64
from .kernels import TWO_PI
from .loops import _loops_affine, _loops_general
from .offspring import _finalize, _pieces_2d, _points_1d
from .problem import (N_OMEGA, WindowError, absent_delays, check_window, n_delays_of, omega_bound,
                             reduce_system)
from .results import CrossingCurves, CrossingSet, Curve
from .crossing_set import _loop_intervals, _sampled_full_set, _slice_crossing_set, _zero_root
from .pencil import MatrixReduced

# names of the pieces that other modules, tests and benchmarks import from here (re-exported)
from .kernels import _affine_kernel2_batch, _project_face, _residual_batch  # noqa: E402,F401
from .problem import (  # noqa: E402,F401
    CTCR_MATRIX_MIN_STATES, N_OMEGA_1D, RESIDUAL_TOL, Reduced, check_fix, uses_matrix_ctcr)

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial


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
# Public entry points
# --------------------------------------------------------------------------------------------

@with_x64
def crossing_set(system: DelaySystem | QuasiPolynomial, *, n_omega: int = N_OMEGA, method: str = "auto") -> CrossingSet:
    """The crossing set of ``system``: every omega > 0 (rad/s) with CE(i omega; tau) = 0 for some delays.

    Returns a :class:`CrossingSet` (intervals (I, 2) rad/s, omega_max, exact). One delay: degenerate intervals
    [omega_c, omega_c] (the crossings are isolated frequencies). exact is False only for a non-affine
    system with three or more delays, whose set is sampled on a torus grid (resolution about
    omega_max / 512).

    A neutral system: omega_max from a proven lower bound of |D| on the torus (:func:`omega_bound`);
    refused (:class:`jaxctcr.NeutralSystemError`) where D vanishes there.
    """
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
    return CrossingCurves(system=system, window=win, fixed=fix, free=free, omega_max=wmax,
                          crossing_frequencies=np.asarray(full).reshape(-1, 2),
                          slice_frequencies=np.asarray(slice_set).reshape(-1, 2),
                          crossing_set_exact=bool(exact), curves=curves, kernel_loops=[], method=used,
                          zero_root=_zero_root(red),
                          settings={"n_omega": int(n_omega), "ndiv": int(ndiv),
                                    "absent_delays": [free[i] + 1 for i in gone]})


def _on_the_window(curves, lo, hi, free):
    """Edge points (Phi / omega) land within rounding of the window's faces, sometimes just outside
    (-3e-34 on a face at 0): put those on the face, so that every point lies in the window."""
    tol = 1e-9 * (np.asarray(hi) - np.asarray(lo))
    out = []
    for c in curves:
        tau = np.array(c.tau, dtype=np.float64)
        for k, j in enumerate(free):
            col = tau[:, j]
            col[(col < lo[k]) & (col >= lo[k] - tol[k])] = lo[k]
            col[(col > hi[k]) & (col <= hi[k] + tol[k])] = hi[k]
        out.append(dataclasses.replace(c, tau=tau) if not np.array_equal(tau, c.tau) else c)
    return out


@with_x64
def crossing_curves(system: DelaySystem | QuasiPolynomial, window: ArrayLike, *, fix: Mapping[int, float] | None = None, n_omega: int = N_OMEGA,
                    ndiv: int = 1000, method: str = "auto") -> CrossingCurves:
    """Every crossing curve of ``system`` inside a delay window (CTCR: Proposition 1, eq. (21)).

    Arguments:
        system: DelaySystem or QuasiPolynomial, m delays (retarded, or neutral with D nonzero on the
            torus: :func:`omega_bound`; the curves are true crossings whatever C_D, but NU counts need
            strong stability, see :func:`jaxctcr.stability_map`).
        window: one (lo, hi) pair per free delay, seconds (lo < hi, lo >= 0); or one per delay.
        fix: {J: seconds} (1-based J) delays held fixed; two free delays give curves, one gives
            points tau = (theta + 2 pi k)/omega. With m >= 3, fix all but two (2-D slices).
        n_omega: samples of the dense crossing-set sweep of [0, omega_max].
        ndiv: every curve segment is shorter than 1/ndiv of the window (in tau).
        method: "auto" (closed form where CE is affine in each exponential; the matrices for
            state-space systems with n >= CTCR_MATRIX_MIN_STATES), "closed-form", "general"
            (z-polynomial sweep and continuation, for any CE) or "matrix" (the same on the
            matrices, without the determinant expansion: :mod:`jaxctcr._ctcr.pencil`); the last three
            force a path, e.g. for cross-checks.

    Returns a :class:`CrossingCurves`: the crossing set, the curve pieces in the window with omega,
    tau, RT_j = sgn Re(ds/dtau_j) per point and delay, and the kernel / degenerate flags.
    """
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
    curves = _on_the_window(_finalize(red, pieces, wscale), lo, hi, free)
    if not fix:
        full = slice_set if (m == red.mf and used == "closed-form") or m == 1 else full
    return CrossingCurves(system=system, window=win, fixed=fix, free=free, omega_max=wmax,
                          crossing_frequencies=np.asarray(full).reshape(-1, 2),
                          slice_frequencies=np.asarray(slice_set).reshape(-1, 2),
                          crossing_set_exact=bool(exact), curves=curves,
                          kernel_loops=[L.X for L in loops], method=used, zero_root=_zero_root(red),
                          settings={"n_omega": int(n_omega), "ndiv": int(ndiv)})
