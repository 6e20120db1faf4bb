"""Delay scheduling: choose delays tau_j >= the inherent ones for the fastest disturbance rejection,
optionally robust to uncertain delays (Section IV-B of the paper, eq. (25)).

The rig's loop has an unavoidable delay (7 ms in both channels: T1, Re(s_dom) = -2.758 1/s); adding
artificial delay can move it to a faster-settling point (T2 = (54, 48) ms, Re(s_dom) = -2.978 1/s).
:func:`schedule` turns that into a search over the admissible set

    A = {tau : inherent_j <= tau_j <= hi_j}          (delays can only be added; seconds)

for one of two objectives:

* ``"decay"``:  minimise Re s_dom(tau), i.e. the dominant time constant gamma = -1/Re(s_dom)
  (eq. (25)), s_dom the rightmost root of CE(s; tau) = 0 (eq. (20));
* ``"robust"``: minimise the worst case W(tau) = max_{|u_j| <= delta_j} Re s_dom(tau + u) over the
  uncertainty box around the chosen point (it models the real delays, so it may reach below the
  inherent values; it is clipped at 0 s), which must lie entirely in one stable pocket (W < 0).

Stages:

1. **global**: certified rightmost roots (:func:`jaxctcr.dominant_map`) on a grid anchored on the
   inherent point, cross-checked by the CTCR NU map (:func:`jaxctcr.stability_map`, where present);
   the stable admissible grid points split into pockets (connected components) and every pocket
   contributes its best local minima as starts;
2. **local**: a trust-region sequence of linear programs on the max of the linearised real parts of
   the k rightmost roots (for ``"robust"``, of the roots at the worst points of the box). The
   gradient of each root is the implicit derivative of CE(s; tau) = 0,
   ds/dtau_j = -(dCE/dtau_j) / (dCE/ds)  (eq. (22) with its sign), dCE/dtau_j by JAX autodiff
   (:func:`jaxctcr._charfun.quasipoly.root_sensitivity`). Where two roots share the rightmost real part
   Re s_dom is not differentiable; the LP over the bundle of their linearisations is the steepest
   descent of the max, and its value at the end (``stationarity``) certifies Clarke stationarity.
   A multiple root (infinite sensitivity) falls back to gradient sampling at nearby points.
   The result says which roots are active (``nonsmooth``, ``active_roots``);
3. **verification**: the chosen point is recomputed with its argument-principle certificate; its
   L-infinity distance to the nearest crossing curve (``margin``, seconds; exact on the CTCR
   curves of :func:`jaxctcr.crossing_curves`, else by spectral ray marching) is measured; the box is
   checked on a dense grid by the argument principle and the CTCR NU map (NU = 0 at every point);
   ``step`` snaps to the
   sample grid (k * step) and re-verifies; ``model="sampled"`` re-makes the choice on the
   sampled-data model of the digital loop (:mod:`jaxctcr._schedule.sampled`) among points that the
   continuous model also certifies.

All delays in seconds, roots in 1/s.

Layout: this module is the driver (validation, the global stage, snapping, the sampled-data
re-check, :class:`ScheduleResult`, :func:`schedule`, :func:`decay_gradient`); the spectral engine is
:mod:`jaxctcr._schedule.engine`, the trust-region LP and the two objectives :mod:`jaxctcr._schedule.local`,
the margin to the nearest crossing curve :mod:`jaxctcr._schedule.margin`.
"""

from __future__ import annotations

import itertools
import math
import warnings
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import scipy.ndimage

from .._charfun.quasipoly import with_x64
from .._certify.certificate import count_right_roots
from .._core.errors import JaxctcrError
from .._roots.rightmost import rightmost_roots

from .engine import _Engine
from .result import ScheduleResult
from .local import (_active_set, _box_grid, _decay_model_fn, _distinct_pieces, _robust_model_fn,
                           _trust_region, _worst_case)
from .margin import _margin
from .._core.system import as_linear_dde
from .._core.validate import check_taus, integer
from .._core.tolerances import steps_from, steps_up_to, whole_multiple

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial

OBJECTIVES = ("decay", "robust")
MODELS = ("continuous", "sampled")
#: Grid points per axis of the box check (NU and Re s_dom on an n^m grid over the box).
BOX_CHECK_POINTS = 11
#: Pieces of the objective whose values lie within this (relative to max(1, |value|)) of the worst
#: share it (a non-smooth optimum's tie, what its note lists).
SCHEDULE_TIE = 1e-4


class ScheduleError(JaxctcrError, ValueError):
    """No admissible point meets the request (no stable pocket, no stable box, ...)."""


class SnapError(ScheduleError):
    """Snapping to the sample grid cannot keep the point stable. ``.result`` holds the unsnapped
    (continuous) :class:`ScheduleResult`."""

    def __init__(self, message, result=None):
        super().__init__(message)
        self.result = result


class SampledModelUnavailable(JaxctcrError, NotImplementedError):
    """``model="sampled"`` needs the sampled-data model (:mod:`jaxctcr._schedule.sampled`) and the rig."""


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

def _check_inputs(system, inherent, window, objective, uncertainty, step, model):
    m = as_linear_dde(system).n_delays
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}; got {objective!r}")
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}; got {model!r}")
    inh = check_taus(inherent, m, "inherent")
    if inh.shape != (m,):
        raise ValueError(f"inherent must hold one delay per tau_j, shape ({m},) in seconds; got shape {inh.shape}")
    try:
        win = np.asarray(window, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"window must be {m} (lo, hi) pairs in seconds, one per delay; got {window!r:.80}") from None
    if win.shape != (m, 2):
        raise ValueError(f"window must be {m} (lo, hi) pairs in seconds, one per delay (shape ({m}, 2)); "
                         f"got shape {win.shape}")
    for j in range(m):
        lo, hi = win[j]
        name = f"window for tau{j + 1}"
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{name} = ({lo}, {hi}) must be finite numbers of seconds (no NaN or inf)")
        if lo < 0 or hi < 0:
            raise ValueError(f"{name} = ({lo:g}, {hi:g}) s has a negative delay; delays are >= 0 s")
        if hi < lo:
            raise ValueError(f"{name} = ({lo:g}, {hi:g}) s is empty; give LO <= HI (seconds)")
        if not lo <= inh[j] <= hi:
            raise ValueError(
                f"inherent tau{j + 1} = {inh[j]:g} s lies outside its window [{lo:g}, {hi:g}] s: the schedule "
                f"can only add delay to the inherent one, so the window must contain it (widen the window)")
    delta = None
    if uncertainty is not None:
        try:
            delta = np.broadcast_to(np.asarray(uncertainty, dtype=np.float64), (m,)).copy()
        except (TypeError, ValueError):
            raise ValueError(f"uncertainty must be {m} +/- half-widths in seconds (one per delay); "
                             f"got {uncertainty!r:.80}") from None
        if not np.all(np.isfinite(delta)):
            raise ValueError("uncertainty contains NaN or inf; give finite +/- half-widths in seconds")
        if np.any(delta < 0):
            raise ValueError(f"uncertainty must be >= 0 (a +/- half-width per delay, seconds); got {delta.tolist()}")
    if objective == "robust" and delta is None:
        raise ValueError("objective='robust' needs uncertainty=(d1, ..., dm): the +/- bound on each delay, seconds")
    if objective == "decay" and delta is not None:
        raise ValueError("an uncertainty box is optimised by objective='robust'; pass objective='robust' "
                         "(or drop uncertainty for the nominal decay objective)")
    if step is not None:
        try:
            step = float(step)
        except (TypeError, ValueError):
            raise ValueError(f"step must be a positive number of seconds (the sample grid, e.g. 0.001); got {step!r}") from None
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"step must be a positive number of seconds (the sample grid, e.g. 0.001); got {step!r}")
        for j in range(m):
            if _grid_values(inh[j], win[j, 1], step).size == 0:
                raise ValueError(
                    f"no multiple of step = {step:g} s lies in [{inh[j]:g}, {win[j, 1]:g}] s for tau{j + 1}: "
                    f"use a finer step or a wider window")
    return m, inh, win, delta, step


def _grid_values(lo, hi, step):
    """The multiples k * step in [lo, hi] (rounded to 1e-12 s so that 7 * 1 ms is 7 ms)."""
    k0, k1 = steps_from(lo, step), steps_up_to(hi, step)
    vals = np.round(np.arange(k0, k1 + 1) * step, 12)
    return vals[(vals >= lo - 1e-12) & (vals <= hi + 1e-12)]


# --------------------------------------------------------------------------------------------
# Global stage
# --------------------------------------------------------------------------------------------

def _global_axes(inh, win, delta, grid):
    """Per delay a uniform grid anchored on the inherent value: `grid` points over [inherent, hi],
    extended with the same spacing down to the window's lower end (and the box's reach)."""
    axes, spacing = [], []
    for j in range(inh.size):
        lo, hi = win[j]
        d = 0.0 if delta is None else delta[j]
        low = max(0.0, min(lo, inh[j] - d))
        if hi > inh[j]:
            h = (hi - inh[j]) / (grid - 1)
        elif inh[j] - low > 0:
            h = (inh[j] - low) / max(2, grid // 4)
        else:
            h = max(d / 2, 1e-3)
        k_lo = -steps_up_to(inh[j] - low, h)
        k_hi = steps_from(hi + d - inh[j], h)
        ax = inh[j] + h * np.arange(k_lo, k_hi + 1)
        ax = ax[ax >= -1e-15]
        axes.append(np.maximum(ax, 0.0))
        spacing.append(h)
    return axes, np.array(spacing)


def _global_map(system, axes, m):
    """Rightmost roots on the product grid: a DominantMap for two delays (plotted by the result)."""
    from .._maps.results import dominant_map

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if m == 2:
            dmap = dominant_map(system, axes[0], axes[1], progress=False)
            if getattr(dmap, "is_neutral", False):
                return dmap, _neutral_values(dmap.rightmost.real, dmap.nu_infinite, dmap.rightmost_attained), dmap.verified
            return dmap, dmap.estimate.real, dmap.verified
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        res = rightmost_roots(system, pts, count=1, progress=False)
        if hasattr(res, "rightmost_attained"):
            return None, _neutral_values(res.rightmost.real, res.nu_infinite, res.rightmost_attained), res.verified
        return None, res.candidates[..., 0].real, res.verified


def _neutral_values(re, nu_infinite, attained):
    """Re(s_dom) of a neutral system's points where a certified root attains the spectral abscissa;
    +inf (infeasible) where C_D >= 0 (infinitely many roots in Re s >= 0) and where no root attains
    it (the abscissa may be the supremum C_D: no rightmost root, no gradient, only a bound)."""
    with np.errstate(invalid="ignore"):
        return np.where(np.asarray(attained, bool) & ~np.asarray(nu_infinite, bool), re, np.inf)


def _local_minima_starts(values, candidates, labels, starts, grid_shape):
    """Per pocket (label) up to `starts` grid local minima of `values` among `candidates`, best
    first, at least 3 cells apart. Returns [(pocket, index tuple, value)], pockets best first."""
    F = np.where(candidates, values, np.inf)
    m = F.ndim
    locmin = candidates & (F <= scipy.ndimage.minimum_filter(F, size=3, mode="constant", cval=np.inf))
    out = []
    pockets = [lab for lab in np.unique(labels[candidates]) if lab > 0]
    best_of = {lab: float(np.min(F[(labels == lab) & candidates])) for lab in pockets}
    for lab in sorted(pockets, key=best_of.get):
        idx = np.argwhere(locmin & (labels == lab))
        idx = idx[np.argsort(F[tuple(idx.T)])]
        chosen = []
        for ix in idx:
            if all(np.max(np.abs(ix - c)) >= 3 for c in chosen):
                chosen.append(ix)
            if len(chosen) >= starts:
                break
        out += [(int(lab), tuple(int(v) for v in c), float(F[tuple(c)])) for c in chosen]
    return out, len(pockets)


# --------------------------------------------------------------------------------------------
# Snapping and the sampled-data model
# --------------------------------------------------------------------------------------------

def _neighbour_grid(tau, step, lower, upper, reach=2):
    axes = []
    for j in range(tau.size):
        vals = _grid_values(max(lower[j], tau[j] - reach * step), min(upper[j], tau[j] + reach * step), step)
        if vals.size == 0:   # the neighbourhood lies between grid points at a window end
            vals = _grid_values(lower[j], upper[j], step)
            vals = vals[np.argsort(np.abs(vals - tau[j]))[:2]]
        axes.append(vals)
    return np.array(list(itertools.product(*axes)), dtype=np.float64).reshape(-1, tau.size)


def _sampled_module():
    try:
        from .sampled import sampled_spectral_radius
    except ImportError as exc:
        raise SampledModelUnavailable(
            "model='sampled' needs the sampled-data model of the digital loop (jaxctcr._schedule.sampled, "
            f"sampled_spectral_radius), which is not installed in this build ({exc}); use model='continuous'"
        ) from None
    return sampled_spectral_radius


def _check_sampled(system, step):
    from .._examples.rig import SAMPLE_PERIOD, CartPendulum

    fn = _sampled_module()
    if not isinstance(system, CartPendulum):
        raise SampledModelUnavailable(
            f"model='sampled' models the rig's digital loop (plant A, B and gains K1, K2 of a CartPendulum); "
            f"a {type(system).__name__} has no sampled-data model: use model='continuous'")
    if step is None:
        step = SAMPLE_PERIOD
    k, whole = whole_multiple(step, SAMPLE_PERIOD)
    if not whole or k < 1:
        raise ValueError(f"model='sampled' needs step to be a whole number of samples "
                         f"(h = {SAMPLE_PERIOD * 1e3:g} ms); got {step:g} s")
    return fn, float(step)


# --------------------------------------------------------------------------------------------
# schedule
# --------------------------------------------------------------------------------------------

def _stability_map_fn():
    try:
        from .._ctcr.regions import stability_map
    except ImportError:
        return None
    return stability_map


def _ctcr_nu(system, axes):
    """NU by CTCR (D-subdivision, :func:`jaxctcr.stability_map`) on the grid axes, or None."""
    fn = _stability_map_fn()
    if fn is None or len(axes) != 2:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            smap = fn(system, axes[0], axes[1])
        if smap.strongly_stable is False:      # a neutral map without a count (NU = -1): no evidence
            return None
        return np.asarray(smap.nu)
    except Exception:   # the CTCR map is an extra check: a failure leaves the spectral evidence
        return None


def _box_dense_check(eng: _Engine, system, tau, delta, n=BOX_CHECK_POINTS):
    """NU (argument principle, and CTCR's exact NU map where present) and Re(s_dom) on an n^m grid
    over the box tau +/- delta (clipped at 0 s)."""
    axes = [np.unique(np.maximum(t + (np.linspace(-d, d, n) if d > 0 else np.zeros(1)), 0.0))
            for t, d in zip(tau, delta)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, tau.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        nu = np.asarray(count_right_roots(system, pts, 0.0))
    re = eng.rightmost_re(pts)
    k = int(np.argmax(re))
    out = {"grid": [int(a.size) for a in axes], "points": int(pts.shape[0]),
           # an unknown count (NaN) leaves NU unknown: None, which no robustness check accepts
           "nu_max": int(np.max(nu)) if np.all(np.isfinite(nu)) else None,
           "uncertified": int((~np.isfinite(nu)).sum()), "re_max": float(re[k]),
           "re_max_tau": pts[k].tolist(),
           "method": "argument-principle NU and certified Re(s_dom) on a grid over the box"}
    nu_c = _ctcr_nu(system, axes)
    if nu_c is not None:
        out["nu_ctcr_max"] = int(nu_c.max())
        out["nu_max"] = None if out["nu_max"] is None else max(out["nu_max"], out["nu_ctcr_max"])
        out["method"] += "; CTCR NU map (stability_map) on the same grid"
    return out


class _Global(NamedTuple):
    """The global stage on its grid: axes and spacing, the map, the mesh of points, the certified
    stable points, the objective's values, the admissible start candidates and the pocket labels."""

    axes: list
    spacing: np.ndarray
    dmap: Any
    mesh: np.ndarray
    stable: np.ndarray
    values: np.ndarray
    candidates: np.ndarray
    labels: np.ndarray


def _global_stage(system, objective, inh, win, delta, grid, lower, upper):
    """Stage 1: the certified map on the global grid, its stable pockets and the start candidates;
    returns (:class:`_Global`, notes). Raises ScheduleError when nothing admissible is stable."""
    notes = []
    m = inh.size
    axes, spacing = _global_axes(inh, win, delta, grid)
    dmap, re_grid, ver_grid = _global_map(system, axes, m)
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    admissible = np.all((mesh >= lower - 1e-12) & (mesh <= upper + 1e-12), axis=-1)
    stable = np.isfinite(re_grid) & (re_grid < 0) & np.asarray(ver_grid, dtype=bool)   # certified only
    if dmap is not None and getattr(dmap, "is_neutral", False):
        inf_pts = int(np.count_nonzero(dmap.verified & dmap.nu_infinite))
        bound_only = int(np.count_nonzero(dmap.stable & ~dmap.rightmost_attained))
        if inf_pts:
            notes.append(f"{inf_pts} global grid points have C_D >= 0 (infinitely many roots with Re s >= 0): "
                         "infeasible")
        if bound_only:
            notes.append(f"{bound_only} global grid points are stable but no root attains their spectral abscissa "
                         "(it may be the supremum C_D, with no gradient): excluded from the search")
    nu_grid = _ctcr_nu(system, axes)
    if nu_grid is not None:
        disagree = int(np.sum(stable != (nu_grid == 0)))
        if disagree:
            notes.append(f"the spectral map and the CTCR NU map disagree on stability at {disagree} of "
                         f"{stable.size} global grid points; only points stable in both are used")
        stable &= nu_grid == 0
    labels, _ = scipy.ndimage.label(stable & admissible, structure=np.ones((3,) * m))
    if objective == "robust":
        size = tuple(2 * steps_from(d, h) + 1 if d > 0 else 1 for d, h in zip(delta, spacing))
        values = scipy.ndimage.maximum_filter(np.where(np.isfinite(re_grid), re_grid, np.inf), size=size,
                                              mode="nearest")
        candidates = admissible & (values < 0)
        if not candidates.any():
            values = scipy.ndimage.maximum_filter(np.where(np.isfinite(re_grid), re_grid, np.inf),
                                                  size=tuple(max(1, s - 2) for s in size), mode="nearest")
            candidates = admissible & (values < 0) & stable
            notes.append("no grid box was stable with the outer grid hull; starts from the inner hull")
    else:
        values = re_grid
        candidates = admissible & stable
    if not (admissible & stable).any():
        raise ScheduleError(
            f"no stable point in the admissible set (tau_j >= inherent {inh.tolist()} s, inside the window) on the "
            f"{'x'.join(str(a.size) for a in axes)} global grid: widen the window or refine it (grid=)")
    if not candidates.any():
        cheb = scipy.ndimage.distance_transform_cdt(stable, metric="chessboard")
        widest = float(np.max(cheb[admissible]) * np.min(spacing)) if admissible.any() else 0.0
        raise ScheduleError(
            f"no admissible point has its +/- {np.asarray(delta).tolist()} s box inside a stable pocket on the global grid "
            f"(the widest stable L-inf half-width there is about {widest * 1e3:.3g} ms): reduce the uncertainty, "
            "widen the window, or refine the grid (grid=)")
    return _Global(axes, spacing, dmap, mesh, stable, values, candidates, labels), notes


def _first_verified(eng, system, refined, objective, delta):
    """Stage 3: the best refined candidate that is stable (and, robust, whose box passes the dense
    check and the finer worst case); returns (candidate or None, box check or None, notes)."""
    notes = []
    for cand in refined:
        mdl = cand["model"]
        if not mdl.value < 0:
            continue
        box_check = None
        if objective == "robust":
            bc = _box_dense_check(eng, system, mdl.tau, delta)
            if bc["nu_max"] != 0 or not bc["re_max"] < 0:
                notes.append(f"candidate {np.round(mdl.tau * 1e3, 4).tolist()} ms rejected: its box is not clear "
                             f"on the dense check (NU max {bc['nu_max']}, Re max {bc['re_max']:.4g})")
                continue
            W_fine, worst_fine, *_ = _worst_case(eng, mdl.tau, delta, 5, 3)
            if not W_fine < 0:
                continue
            box_check = bc
            if W_fine > mdl.value:
                mdl.value, mdl.worst = W_fine, worst_fine
        return cand, box_check, notes
    return None, None, notes


def _local_stage(eng, objective, glob, starts, lower, upper, delta, tol, max_iter):
    """Stage 2: a trust-region refinement from each pocket's best grid local minima; returns the
    refined candidates, best first, and the number of pockets."""
    start_list, n_pockets = _local_minima_starts(glob.values, glob.candidates, glob.labels, starts,
                                                 glob.values.shape)
    model_at = _decay_model_fn(eng, lower, upper) if objective == "decay" else _robust_model_fn(eng, delta)
    refined = []
    for pocket, ix, v in start_list:
        tau0 = glob.mesh[ix]
        mdl, radius, hist, nev = _trust_region(model_at, tau0, lower, upper, 0.5 * float(np.min(glob.spacing)),
                                               tol, max_iter)
        refined.append({"pocket": pocket, "start": tau0, "start_value": v, "model": mdl, "radius": radius,
                        "steps": len(hist) - 1, "evaluations": nev})
    refined.sort(key=lambda r: r["model"].value)
    return refined, n_pockets


class _Optimum(NamedTuple):
    """What the chosen candidate's model says about the optimum (its active pieces and bounds)."""

    nonsmooth: bool
    active_roots: np.ndarray
    active_offsets: np.ndarray
    active_bounds: np.ndarray
    slope: float
    notes: list


def _optimum(chosen, objective, lower, upper, tol) -> _Optimum:
    """The active set at the chosen optimum (the roots or (root, box point) pieces that share the
    worst real part), the steepest descent rate left, and the notes a user should read."""
    notes = []
    best = chosen["model"]
    gmax = float(np.max(np.abs(best.grads))) if best.grads.size else 0.0
    eps = 2.0 * gmax * max(chosen["radius"], tol) + 1e-9 * max(1.0, abs(best.value))
    near, slope, duals = _active_set(best, lower, upper, eps)
    distinct = _distinct_pieces(best, near, duals)
    # the pieces that share the worst real part (to SCHEDULE_TIE relative): the local model keeps
    # more active (every piece within eps, which the gradients make wide), but only these tie
    tie = SCHEDULE_TIE * max(1.0, abs(best.value))
    kept = distinct[np.abs(best.values[distinct] - best.value) <= tie] if distinct.size else distinct
    distinct = kept if kept.size else distinct
    nonsmooth = bool(distinct.size > 1)
    active_roots = best.roots[distinct]
    active_bounds = np.where(best.tau <= lower + 1e-10, -1, np.where(best.tau >= upper - 1e-10, 1, 0))
    if nonsmooth:
        what = "roots" if objective == "decay" else "pieces (root, box point)"
        notes.append(
            f"non-smooth optimum: {distinct.size} {what} share the worst real part "
            f"{best.value:.6f} 1/s (to {tie:.1e} 1/s; spread {np.ptp(best.values[distinct]):.1e} 1/s; "
            f"{np.round(best.tau * 1e3, 4).tolist()} ms): ("
            + ", ".join(f"{z.real:.5f}{z.imag:+.4f}i" for z in active_roots)
            + "); Re(s_dom) has no gradient there, so the local stage minimised the max of their "
              f"linearisations (trust-region LP bundle steps); steepest descent rate left {slope:.3g} (1/s)/s")
    if best.sampling:
        notes.append("s_dom is a multiple root at the optimum: the local stage used gradient sampling there")
    others = np.concatenate([best.roots, np.conj(best.roots)])
    gap = np.abs(others - best.roots[0]) if best.roots.size else np.zeros(0)
    gap = gap[gap > 0]
    near_multiple = bool(best.roots.size and gap.size and gap.min() < 0.05 * abs(best.roots[0]))
    if near_multiple:
        notes.append(f"s_dom = {best.roots[0]:.5g} is nearly a multiple root at the optimum (nearest other root "
                     f"{gap.min():.3g} 1/s away): Re(s_dom) is not Lipschitz there (a root pair splits), so "
                     "its sensitivities are large and the optimum is located to about sqrt(eps) relative")
    if slope > 1e-3 * max(1.0, gmax) and not near_multiple:
        notes.append(f"the local stage stopped before stationarity (descent rate {slope:.3g} (1/s)/s); "
                     f"raise max_iter or lower tol")
    return _Optimum(nonsmooth, active_roots, best.offsets[distinct], active_bounds, float(slope), notes)


def _final_margins(eng, system, tau_final, win, delta, m, notes):
    """The final certification at the chosen point and its distance to the nearest crossing
    (the margin, and the box margin with an uncertainty); appends notes. Raises ScheduleError
    when the point is not stable on re-verification. Returns (s_dom, margin, point, method,
    box margin)."""
    roots, ver = eng.roots(tau_final[None])
    s_dom = complex(roots[0, 0])
    if not ver[0]:
        notes.append("the argument-principle certificate did not confirm the rightmost root at tau")
    if not s_dom.real < 0:
        raise ScheduleError(f"the chosen point {tau_final.tolist()} s is not stable on re-verification "
                            f"(Re s_dom = {s_dom.real:.6g}); refine the global grid (grid=)")
    cache = {}
    margin, mpoint, mmethod, mreason = _margin(eng, system, tau_final, win, None, cache)
    box_margin = None
    if delta is not None and np.any(delta > 0):
        if np.all(delta > 0) and np.allclose(delta, delta[0]):
            box_margin = margin / delta[0]
        elif np.all(delta > 0):
            box_margin = _margin(eng, system, tau_final, win, delta, cache)[0]
        if box_margin is not None and not box_margin > 1:
            notes.append(f"the box touches a crossing curve ({mmethod}: box margin {box_margin:.3f} <= 1) although "
                         "the dense grid check passed: a thin sliver of instability lies inside it")
    if mmethod == "spectral-rays":
        notes.append("margin from the spectral ray fallback (distance to the nearest Re(s_dom) >= 0 along "
                     f"{4 * 8 if m == 2 else 'face'} rays plus a fan, bisected to 1e-7 s): {mreason}")
    return s_dom, margin, mpoint, mmethod, box_margin


@with_x64
def schedule(system: DelaySystem | QuasiPolynomial, inherent: ArrayLike, window: ArrayLike, objective: str = "decay",
             uncertainty: ArrayLike | None = None, step: float | None = None,
             model: str = "continuous", *, grid: int = 60, starts: int = 2, tol: float = 1e-7,
             max_iter: int = 80) -> ScheduleResult:
    """Delay scheduling: the delays tau_j >= inherent_j (seconds) in the window that settle fastest.

    Arguments:
        system: DelaySystem or QuasiPolynomial (e.g. :func:`jaxctcr.cart_pendulum`).
        inherent: (m,) the unavoidable delays, seconds (7 ms each on the rig); delays can only be added.
        window: m (lo, hi) pairs, seconds; it must contain the inherent point.
        objective: "decay" minimises Re(s_dom) (gamma = -1/Re(s_dom), eq. (25)); "robust" minimises
            the worst Re(s_dom) over the box tau +/- uncertainty, which must lie in one stable pocket
            (default "decay").
        uncertainty: (m,) +/- half-widths of the real delays around the chosen ones, seconds
            (a scalar is broadcast); required by, and only by, "robust" (default None).
        step: snap the result to the grid k * step (seconds; the rig samples at 1 ms) and re-verify
            (default None).
        model: "continuous" (eq. (20)) or "sampled": re-make the choice on the sampled-data model of
            the rig's digital loop (step defaults to the 1 ms sample period), among points that the
            continuous model also certifies (default "continuous").
        grid: global-stage grid points per axis over [inherent, hi] (default 60: about 3 ms on the
            paper's window).
        starts: local refinements per pocket (from its best grid local minima) (default 2).
        tol: trust-region radius (seconds) at which the local refinement stops (default 1e-07).
        max_iter: trust-region steps per start (default 80).

    Raises ScheduleError when no admissible point is stable (or no box fits a pocket), SnapError
    when no grid point near the optimum keeps stability, SampledModelUnavailable for
    model="sampled" without the sampled-data model.
    """
    m, inh, win, delta, step = _check_inputs(system, inherent, window, objective, uncertainty, step, model)
    grid = integer(grid, "grid", 3, "points per axis of the global stage")
    starts = integer(starts, "starts", 1, "local refinements per pocket")
    sampled_fn = None
    if model == "sampled":
        sampled_fn, step = _check_sampled(system, step)
    lower, upper = inh.copy(), win[:, 1].copy()
    notes = []
    eng = _Engine(system)

    # ---- 1. global, 2. local, 3. verification of the best refined candidates
    glob, glob_notes = _global_stage(system, objective, inh, win, delta, grid, lower, upper)
    notes += glob_notes
    dmap = glob.dmap
    refined, n_pockets = _local_stage(eng, objective, glob, starts, lower, upper, delta, tol, max_iter)
    chosen, box_check, verify_notes = _first_verified(eng, system, refined, objective, delta)
    notes += verify_notes
    if chosen is None:
        what = "box" if objective == "robust" else "point"
        raise ScheduleError(f"no refined {what} is stable and certified; refine the global grid (grid=) or widen the window")
    best = chosen["model"]
    opt = _optimum(chosen, objective, lower, upper, tol)
    notes += opt.notes
    cont_tau, cont_value = best.tau.copy(), best.value
    worst_tau = best.worst.copy()

    # ---- snapping (continuous model) / re-selection (sampled model)
    sampled_rate = sampled_worst = None
    tau_final, value_final = cont_tau, cont_value
    partial = dict(objective=objective, model=model, inherent=inh, window=win, uncertainty=delta,
                   continuous_tau=cont_tau, continuous_value=cont_value, pockets=n_pockets, global_map=dmap)
    if step is not None and model == "continuous":
        tau_final, value_final, worst_tau, bc2 = _snap_continuous(
            eng, system, objective, cont_tau, step, lower, upper, delta, partial)
        if bc2 is not None:
            box_check = bc2
        notes.append(f"snapped to the {step * 1e3:g} ms grid from {np.round(cont_tau * 1e3, 4).tolist()} ms "
                     f"(continuous optimum {cont_value:.6f} 1/s)")
    elif model == "sampled":
        tau_final, value_final, worst_tau, sampled_rate, sampled_worst, bc2, note = _sampled_selection(
            eng, system, sampled_fn, objective, cont_tau, step, lower, upper, delta, glob.axes, glob.stable, partial)
        if bc2 is not None:
            box_check = bc2
        notes.append(note)

    # ---- final certification and margin
    s_dom, margin, mpoint, mmethod, box_margin = _final_margins(eng, system, tau_final, win, delta, m, notes)
    if eng.uncertified:
        notes.append(f"{eng.uncertified} of {eng.points} local evaluations could not be certified by the "
                     "argument principle (their values were used as computed)")
    worst_re = None
    if delta is not None:
        worst_re = float(value_final)
        if box_check is not None and box_check["re_max"] > worst_re:
            worst_re = box_check["re_max"]
            worst_tau = np.asarray(box_check["re_max_tau"])
    cands = tuple({"pocket": r["pocket"], "start": r["start"].tolist(), "tau": r["model"].tau.tolist(),
                   "value": float(r["model"].value), "steps": r["steps"]} for r in refined)
    return ScheduleResult(
        system=system, tau=tau_final, rightmost=s_dom, objective=objective, model=model, inherent=inh,
        window=win, uncertainty=delta, worst_case_re=worst_re,
        worst_case_tau=None if delta is None else np.asarray(worst_tau),
        margin=float(margin), margin_method=mmethod, margin_point=mpoint, box_margin=box_margin,
        box_check=box_check, nonsmooth=opt.nonsmooth, active_roots=opt.active_roots,
        active_offsets=opt.active_offsets, stationarity=opt.slope, active_bounds=opt.active_bounds, continuous_tau=cont_tau,
        continuous_value=float(cont_value), step=step, sampled_rate=sampled_rate,
        sampled_worst_rate=sampled_worst, pockets=n_pockets, candidates=cands, global_map=dmap,
        evaluations=eng.points, notes=tuple(notes))


def _partial_result(eng, system, tau, value, partial, notes):
    roots, _ = eng.roots(np.asarray(tau)[None])
    d = partial
    return ScheduleResult(
        system=system, tau=np.asarray(tau), rightmost=complex(roots[0, 0]), objective=d["objective"],
        model=d["model"], inherent=d["inherent"], window=d["window"], uncertainty=d["uncertainty"],
        worst_case_re=None if d["uncertainty"] is None else float(value), worst_case_tau=None,
        margin=math.nan, margin_method="not computed", margin_point=None, box_margin=None, box_check=None,
        nonsmooth=False, active_roots=np.zeros(0, complex), active_offsets=np.zeros((0, tau.size)),
        stationarity=math.nan, active_bounds=np.zeros(tau.size, int), continuous_tau=d["continuous_tau"],
        continuous_value=d["continuous_value"], step=None, sampled_rate=None, sampled_worst_rate=None,
        pockets=d["pockets"], candidates=(), global_map=d["global_map"], evaluations=eng.points,
        notes=tuple(notes))


def _snap_continuous(eng, system, objective, tau_c, step, lower, upper, delta, partial):
    """The best grid point k * step within two steps of the continuous optimum that stays stable
    (for "robust": whose box stays clear). Raises SnapError when none does."""
    cands = _neighbour_grid(tau_c, step, lower, upper)
    if objective == "decay":
        roots, ver = eng.roots(cands)
        re = roots[:, 0].real
        ok = (re < 0) & ver
        if not ok.any():
            k = int(np.argmin(re))
            raise SnapError(
                f"snapping to the {step:g} s grid cannot keep stability: no grid point within two steps of "
                f"{np.round(tau_c, 7).tolist()} s is stable (best Re(s_dom) = {re[k]:.4g} 1/s at "
                f"{cands[k].tolist()} s); the pocket is narrower than the step there: use a finer step",
                _partial_result(eng, system, tau_c, partial["continuous_value"], partial,
                                ["unsnapped: snapping failed"]))
        k = int(np.argmin(np.where(ok, re, np.inf)))
        return cands[k], float(re[k]), cands[k], None
    # robust: rank by a coarse worst case (3^m box samples per candidate, one batch), then refine
    U = _box_grid(delta, 3)
    pts = np.maximum(cands[:, None, :] + U[None], 0.0).reshape(-1, tau_c.size)
    coarse = eng.rightmost_re(pts).reshape(cands.shape[0], -1).max(axis=1)
    order = np.argsort(coarse)
    best = None
    for k in order[:4]:
        if not coarse[k] < 0:
            break
        W, worst, *_ = _worst_case(eng, cands[k], delta)
        if not W < 0:
            continue
        bc = _box_dense_check(eng, system, cands[k], delta)
        if bc["nu_max"] != 0 or not bc["re_max"] < 0:
            continue
        val = max(W, bc["re_max"])
        if best is None or val < best[1]:
            best = (cands[k], val, worst, bc)
    if best is None:
        raise SnapError(
            f"snapping to the {step:g} s grid cannot keep the +/- {delta.tolist()} s box stable: no grid point within "
            f"two steps of {np.round(tau_c, 7).tolist()} s has a clear box (best coarse worst case "
            f"{coarse[order[0]]:.4g} 1/s); use a finer step or a smaller uncertainty",
            _partial_result(eng, system, tau_c, partial["continuous_value"], partial, ["unsnapped: snapping failed"]))
    return best


def _sampled_selection(eng, system, sampled_fn, objective, tau_c, step, lower, upper, delta, axes, stable,
                       partial):
    """Re-make the choice on the sampled-data model: its rate ln(rho)/h on the step grid over the
    neighbourhood of the continuous stable set, ranked; the best points that the continuous model
    also certifies (stable; for "robust" a clear box) win."""
    m = tau_c.size
    d = np.zeros(m) if delta is None else delta
    g_axes = [_grid_values(max(0.0, lower[j] - d[j]), upper[j] + d[j], step) for j in range(m)]
    mesh = np.stack(np.meshgrid(*g_axes, indexing="ij"), axis=-1)
    # the continuous stable set (global grid), dilated by one cell, decides where to evaluate
    near = scipy.ndimage.binary_dilation(stable, structure=np.ones((3,) * m))
    idx = [np.clip(np.searchsorted(a, g) - 1, 0, a.size - 1) for a, g in zip(axes, g_axes)]
    idx2 = [np.clip(i + 1, 0, a.size - 1) for i, a in zip(idx, axes)]
    sel = np.zeros(mesh.shape[:-1], bool)
    for combo in itertools.product(*[(a, b) for a, b in zip(idx, idx2)]):
        sel |= near[np.ix_(*combo)]
    rate = np.full(mesh.shape[:-1], np.inf)
    if sel.any():
        rate[sel] = np.asarray(sampled_fn(mesh[sel], rig=system, progress=False).rate)
    admissible = np.all((mesh >= lower - 1e-12) & (mesh <= upper + 1e-12), axis=-1)
    if objective == "robust":
        size = tuple(2 * steps_up_to(dj, step) + 1 for dj in d)
        obj = scipy.ndimage.maximum_filter(rate, size=size, mode="nearest")
    else:
        obj = rate
    order = np.argsort(np.where(admissible & (obj < 0), obj, np.inf), axis=None)
    n_ok = int(np.sum(admissible & (obj < 0)))
    if n_ok == 0:
        raise ScheduleError("the sampled-data model has no stable admissible grid point "
                            + ("with a stable box " if objective == "robust" else "")
                            + f"near the continuous pockets (step {step:g} s): use model='continuous' or a wider window")
    # where the continuous choice lands on the sampled grid (for the note)
    snap_c = _neighbour_grid(tau_c, step, lower, upper, reach=1)
    cont_rate = np.asarray(sampled_fn(snap_c, rig=system, progress=False).rate)
    kc = int(np.argmin(cont_rate))
    flat = mesh.reshape(-1, m)
    objf, ratef = obj.reshape(-1), rate.reshape(-1)
    if objective == "decay":
        top = order[:min(32, n_ok)]
        roots, ver = eng.roots(flat[top])
        ok = (roots[:, 0].real < 0) & ver
        if not ok.any():
            raise ScheduleError("none of the best sampled-data grid points is stable in the continuous model")
        k = top[int(np.argmax(ok))]
        tau = flat[k]
        value, worst, bc = float(roots[int(np.argmax(ok)), 0].real), tau, None
        s_worst = None
    else:
        found = None
        for k in order[:min(8, n_ok)]:
            W, worst, *_ = _worst_case(eng, flat[k], delta)
            if not W < 0:
                continue
            bc = _box_dense_check(eng, system, flat[k], delta)
            if bc["nu_max"] == 0 and bc["re_max"] < 0:
                found = (flat[k], max(W, bc["re_max"]), worst, bc, float(objf[k]))
                break
        if found is None:
            raise ScheduleError("none of the best sampled-data grid boxes is clear in the continuous model")
        tau, value, worst, bc, s_worst = found
        k = int(np.flatnonzero(np.all(np.abs(flat - tau) < 1e-12, axis=1))[0])
    note = (f"chosen on the sampled-data model ({step * 1e3:g} ms grid, {int(sel.sum())} points near the continuous "
            f"pockets): rate {ratef[k]:.4f} 1/s at {np.round(tau * 1e3, 4).tolist()} ms; the continuous optimum "
            f"{np.round(tau_c * 1e3, 4).tolist()} ms ({partial['continuous_value']:.4f}) snaps to "
            f"{np.round(snap_c[kc] * 1e3, 4).tolist()} ms, where the digital loop decays at {cont_rate[kc]:.4f} 1/s")
    return tau, value, worst, float(ratef[k]), s_worst, bc, note
