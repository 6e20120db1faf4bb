"""CTCR, step 3: the number of unstable roots NU on a delay grid, exactly (D-subdivision).

NU(tau) = the number of characteristic roots with Re s > 0, with multiplicity (both members of a
conjugate pair). It can change only where a root crosses the imaginary axis, i.e. on a crossing
curve (Proposition 1), and it changes there by 2 RT_j when the path crosses the curve in the +tau_j
direction (a pair +-i omega crosses; RT_j = sgn Re(ds/dtau_j), eqs. (22)-(23)). So

    NU(tau1_i, tau2_k) = NU(0) + sum over crossings of the path 0 -> (tau1_i, 0) of 2 RT_1
                               + sum over crossings of the path (tau1_i, 0) -> (tau1_i, tau2_k) of 2 RT_2

with NU(0) from the eigenvalues of the delay-free matrix A0 + sum_j A_j (or the delay-free
quasi-polynomial). The crossings of the paths are the intersections of the crossing curves (computed
in a window slightly larger than the grid, so that the paths along tau = 0 lie inside it) with the
lines tau2 = 0 and tau1 = tau1_i, each Newton-refined on the line. Fixed delays of a 2-D slice
(m >= 3) are reached first along one-delay paths (their crossings are the points
tau_J = (theta + 2 pi k)/omega).

Stable means NU = 0 (and no root at s = 0 for every delay, see ``zero_root``). The result can be
cross-validated on a sample of grid points against the spectral count of
:func:`jaxctcr.rightmost_roots` and the argument-principle count of :func:`jaxctcr.count_right_roots`;
a disagreement raises :class:`StabilityMapError`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Mapping

import numpy as np

from .._charfun.quasipoly import with_x64
from .._core.errors import JaxctcrError
from .._core.results import jsonable, renamed
from .curves import (
    N_OMEGA, RESIDUAL_TOL, TWO_PI, CrossingCurves, WindowError, _finalize, _loop_intervals, _loops_affine,
    _loops_general, _pieces_2d, _points_1d, _project_face, _slice_crossing_set, check_fix, n_delays_of,
    omega_bound, reduce_system,
)
from .._core.system import is_neutral, zero_delay_matrix

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial


class StabilityMapError(JaxctcrError, RuntimeError):
    """The CTCR count disagrees with an independent count (a bug or an unresolved degenerate point)."""


@dataclasses.dataclass(frozen=True, eq=False)
class StabilityMap:
    """NU on a grid of two free delays (axis 0: tau1 grid, axis 1: tau2 grid), seconds.

    Attributes:
        tau1, tau2: the grids (seconds) of the free delays ``axes`` (1-based indices); ``fixed``: the
            others {J: seconds} (``fix`` is a deprecated alias).
        nu: (n1, n2) int, unstable roots with multiplicity. stable: (n1, n2) bool, NU = 0 (and no
            persistent root at s = 0).
        nu0: NU at zero delay; nu_origin: NU at the slice origin (fixed delays at their values).
        curves: :class:`CrossingCurves` inside the grid's window (for plots and files).
        crossings: number of path crossings used; unresolved: those whose Newton refinement on the
            grid line failed (counted with the tendency of the nearest curve point).
        validation: None, or a dict with the sample checked and the counts that agreed.

    A neutral system (:mod:`jaxctcr._ctcr.neutral`) also sets:

        strongly_stable: True where the difference operator is strongly stable (robust C_D < 0 for
            every delay in the window: then the count above holds); False where it is not, and then
            ``nu`` is -1 (unknown) at every point: no NU is invented from a count from zero delay,
            which small delay changes would invalidate. None for a retarded system.
        strong_stability: one line saying why (gamma0, or the robust C_D found).
        gamma0: max_theta rho(sum_j E_j e^{i theta_j}) (state space; NaN otherwise).
        essential_spectrum_bound, essential_spectrum_nominal: (n1, n2) the robust C_D(tau) and the
            nominal c_D(tau) per point (1/s), where not strongly stable (None otherwise).
        nu_infinite: (n1, n2) bool, C_D >= 0 (robust, as :class:`jaxctcr.NeutralRightmostRoots`):
            infinitely many roots in Re s >= 0 under arbitrarily small delay changes (None where
            strongly stable).
        nu_infinite_nominal: (n1, n2) bool, nominal c_D >= 0: infinitely many roots in Re s >= 0 at
            exactly these delays (a subset of ``nu_infinite``; None where strongly stable).
    """

    system: object
    tau1: np.ndarray
    tau2: np.ndarray
    axes: tuple
    fixed: dict
    nu: np.ndarray
    nu0: int
    nu_origin: int
    curves: CrossingCurves
    zero_root: bool
    crossings: int = 0
    unresolved: int = 0
    validation: dict | None = None
    strongly_stable: bool | None = None
    strong_stability: str = ""
    gamma0: float = float("nan")
    essential_spectrum_bound: np.ndarray | None = None
    essential_spectrum_nominal: np.ndarray | None = None
    nu_infinite: np.ndarray | None = None
    nu_infinite_nominal: np.ndarray | None = None

    fix = renamed("fixed", "fix")

    @property
    def stable(self) -> np.ndarray:
        return (self.nu == 0) & (not self.zero_root)

    @property
    def nu_known(self) -> np.ndarray:
        """(n1, n2) bool: NU was counted (False everywhere on a neutral map that is not strongly stable)."""
        return np.asarray(self.nu) >= 0

    def to_json(self) -> dict:
        """A summary (the NU grid itself goes to HDF5: :func:`jaxctcr.write_stability`): the free
        delays ``axes`` and ``fixed`` ones (s), the grids' ranges and sizes, nu0, nu_origin, the
        fraction of stable points and the largest NU, the crossings used and unresolved, the number
        of curves, the validation if one ran; for a neutral system strongly_stable and why."""
        nu = np.asarray(self.nu)
        known = nu >= 0
        out = {"axes": [int(a) for a in self.axes], "fixed": {str(k): float(v) for k, v in self.fixed.items()},
               "tau1": [float(self.tau1[0]), float(self.tau1[-1]), int(self.tau1.size)],
               "tau2": [float(self.tau2[0]), float(self.tau2[-1]), int(self.tau2.size)],
               "nu0": int(self.nu0), "nu_origin": int(self.nu_origin),
               "stable_fraction": float(np.mean(self.stable)),
               "max_nu": int(nu[known].max()) if known.any() else None,
               "crossings": int(self.crossings), "unresolved": int(self.unresolved),
               "curves": len(self.curves.curves), "validation": jsonable(self.validation)}
        if self.strongly_stable is not None:
            out["strongly_stable"] = bool(self.strongly_stable)
            out["strong_stability"] = self.strong_stability
        return out

    def plot(self, ax=None, points=None, labels=None, **kwargs):
        """Fig. 3: stable pockets shaded, kernel and offspring curves, RT arrows, chosen points (ms).

        ``points`` default to the system's ``marked_points`` (T1 and T2 for the cart-pendulum rig)
        on a map without fixed delays. Returns a dict of handles."""
        from .._plot.ctcr import plot_stability_map
        if points is None and not self.fixed:
            points, labels = getattr(self.system, "marked_points", (None, labels))
        return plot_stability_map(self, ax=ax, points=points, labels=labels, **kwargs)


# --------------------------------------------------------------------------------------------
# NU at zero delay and along one-delay paths
# --------------------------------------------------------------------------------------------

def _nu_zero_delay(system, zero_root: bool = False) -> int:
    ev = np.linalg.eigvals(zero_delay_matrix(system))
    on_axis = np.abs(ev.real) <= 1e-10 * np.maximum(1.0, np.abs(ev))
    if zero_root:       # the persistent root s = 0 is not unstable and never crosses
        on_axis &= np.abs(ev) > 1e-8 * max(1.0, float(np.abs(ev).max()))
    if np.any(on_axis):
        raise StabilityMapError(
            f"the delay-free system has a root on the imaginary axis ({ev[on_axis][0]:.6g}); NU at zero "
            "delay is not defined and a D-subdivision from tau = 0 cannot start there")
    return int(np.sum(ev.real > 0))


def _one_delay_crossings(system, j: int, at: np.ndarray, upto: float, n_omega: int, method: str = "auto"):
    """Signed crossings of the path tau_j: 0 -> upto (others held at ``at``): sum of 2 RT_j."""
    m = at.size
    fix = {i + 1: float(at[i]) for i in range(m) if i != j}
    red = reduce_system(system, fix, free=(j,), method="matrix" if method == "matrix" else "auto")
    wmax = omega_bound(system)
    pts, _ = _slice_crossing_set(red, wmax, n_omega, "auto")
    pieces = _points_1d(red, pts, np.array([0.0]), np.array([upto]), wmax / TWO_PI)
    curves = _finalize(red, pieces, wmax / TWO_PI)
    total = 0
    for c in curves:
        sel = c.tau[:, j] > 0
        total += int(2 * c.rt[sel, j].astype(int).sum())
    return total


# --------------------------------------------------------------------------------------------
# Intersections of the curves with grid lines
# --------------------------------------------------------------------------------------------

def _line_crossings(red, pieces, wscale, face: int, values):
    """Crossings of the lines tau_face = v (v in ``values``, sorted) by the curve pieces.

    Returns (line index, position along the other free delay, curve point (omega, phi), ok) for
    every crossing, Newton-refined on the line."""
    values = np.asarray(values, dtype=np.float64)
    segs_a, segs_b = [], []
    for X, _, _ in pieces:
        if X.shape[0] >= 2:
            segs_a.append(X[:-1])
            segs_b.append(X[1:])
    if not segs_a:
        return np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool), np.zeros((0, 3)), np.zeros((0, 3))
    A = np.concatenate(segs_a)
    B = np.concatenate(segs_b)
    ta = A[:, 1 + face] / A[:, 0]
    tb = B[:, 1 + face] / B[:, 0]
    lo = np.minimum(ta, tb)
    hi = np.maximum(ta, tb)
    # line v is crossed by a segment when lo < v <= hi (half-open: each crossing counted once)
    i0 = np.searchsorted(values, lo, side="right")
    i1 = np.searchsorted(values, hi, side="right")
    cnt = np.maximum(i1 - i0, 0)
    seg = np.repeat(np.arange(A.shape[0]), cnt)
    if seg.size == 0:
        return np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool), np.zeros((0, 3)), np.zeros((0, 3))
    line = np.concatenate([np.arange(a, b) for a, b in zip(i0[cnt > 0], i1[cnt > 0])])
    v = values[line]
    a, b = A[seg], B[seg]
    # the chord in (omega, phi) meets phi_face = v omega at a linear parameter
    den = (b[:, 1 + face] - a[:, 1 + face]) - v * (b[:, 0] - a[:, 0])
    t = np.clip((v * a[:, 0] - a[:, 1 + face]) / np.where(den == 0, 1, den), 0, 1)
    X0 = a + t[:, None] * (b - a)
    X, res, cres = _project_face(red.arrays(), X0, wscale, np.full(seg.size, face), v)
    other = 1 - face
    pos = X[:, 1 + other] / X[:, 0]
    pos0 = X0[:, 1 + other] / X0[:, 0]
    seg_lo = np.minimum(a[:, 1 + other] / a[:, 0], b[:, 1 + other] / b[:, 0])
    seg_hi = np.maximum(a[:, 1 + other] / a[:, 0], b[:, 1 + other] / b[:, 0])
    width = np.maximum(seg_hi - seg_lo, 1e-12)
    ok = (res < RESIDUAL_TOL) & (cres < 1e-12) & (pos >= seg_lo - width) & (pos <= seg_hi + width)
    ok &= np.all(np.isfinite(X), axis=1)
    X = np.where(ok[:, None], X, X0)
    pos = np.where(ok, pos, pos0)
    return line, pos, X, ok, a, b


def _signed(red, X, a, b, ok, direction: int):
    """2 RT_direction at the refined crossing points; where the refinement failed, the tendency of the
    nearer segment end."""
    from .tendency import tendencies

    qpa = red.tendency_arrays()
    j = red.free[direction]
    T = tendencies(qpa, X[:, 0], red.full_taus(X[:, 0], X[:, 1:]))
    rt = T.rt[:, j].astype(int)
    bad = ~ok | (rt == 0)
    if np.any(bad):
        Ta = tendencies(qpa, a[bad, 0], red.full_taus(a[bad, 0], a[bad, 1:])).rt[:, j].astype(int)
        Tb = tendencies(qpa, b[bad, 0], red.full_taus(b[bad, 0], b[bad, 1:])).rt[:, j].astype(int)
        da = np.linalg.norm(X[bad] - a[bad], axis=1)
        db = np.linalg.norm(X[bad] - b[bad], axis=1)
        rt[bad] = np.where(da <= db, Ta, Tb)
    return 2 * rt, int(np.sum(bad))


def _check_grid(g, name):
    from .._core.validate import real_delays

    try:
        real_delays(g, f"{name} grid")
    except ValueError as exc:
        raise WindowError(str(exc)) from None
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    if g.size == 0:
        raise WindowError(f"{name} grid is empty; give at least one delay (seconds)")
    if not np.all(np.isfinite(g)):
        raise WindowError(f"{name} grid contains NaN or inf; every delay must be a finite number of seconds")
    if np.any(g < 0):
        raise WindowError(f"{name} grid contains a negative delay ({g.min():g} s); delays are >= 0 s")
    return g


# --------------------------------------------------------------------------------------------
# The map
# --------------------------------------------------------------------------------------------

@with_x64
def stability_map(system: DelaySystem | QuasiPolynomial, tau1: ArrayLike, tau2: ArrayLike, *, fix: Mapping[int, float] | None = None, validate: int = 0,
                  n_omega: int = N_OMEGA, ndiv: int = 1000, method: str = "auto", seed: int = 0) -> StabilityMap:
    """NU, the number of unstable roots, at every point of the grid tau1 x tau2 (seconds), exactly.

    D-subdivision: NU at zero delay plus the signed crossings (2 RT_j each, eqs. (22)-(23)) of the
    crossing curves along the paths 0 -> (tau1_i, 0) -> (tau1_i, tau2_k).

    Arguments:
        system: DelaySystem or QuasiPolynomial with two free delays (fix the others:
            ``fix={J: seconds}``, 1-based J).
        tau1, tau2: 1-D grids of the first and second free delay, seconds (any order; >= 0).
        validate: cross-check this many random grid points (plus the grid corners) against the
            spectral count (:func:`jaxctcr.rightmost_roots`) and the argument-principle count
            (:func:`jaxctcr.count_right_roots`); a disagreement raises :class:`StabilityMapError`.
        n_omega, ndiv, method: as in :func:`jaxctcr.crossing_curves`.

    A neutral system (:mod:`jaxctcr._ctcr.neutral`): the count holds where the difference operator is
    strongly stable over the grid's box (state space: gamma0 = max_theta rho(sum_j E_j e^{i theta_j})
    < 1; a quasi-polynomial: robust C_D < 0 on a fan of delay directions), NU at zero delay from
    (I - sum_j E_j)^{-1} (A0 + sum_j A_j). Where it is not, nothing is counted: ``nu`` is -1 everywhere,
    ``strongly_stable`` False with the reason, C_D per point and ``nu_infinite`` where C_D >= 0, and
    the crossing curves where a crossing-frequency bound exists.
    """
    m = n_delays_of(system)
    fix = check_fix(fix, m)
    free = tuple(j for j in range(m) if (j + 1) not in fix)
    if len(free) != 2:
        raise WindowError(
            f"a stability map needs exactly two free delays; the system has {m} and {len(fix)} are fixed"
            + (f": fix {m - 2} of them with fix={{J: seconds}} (--fix J=VALUE)" if m > 2 else
               ": for one delay use crossing_curves (the crossings are points)"))
    g1 = _check_grid(tau1, "tau1")
    g2 = _check_grid(tau2, "tau2")
    marks = {}
    if is_neutral(system):
        from .neutral import fan, strong_stability

        ss = strong_stability(system, fan(m, free, fix, np.array([g1.max(), g2.max()])))
        if not ss.strongly_stable:
            return _not_strongly_stable_map(system, g1, g2, free, fix, ss, n_omega, ndiv, method)
        marks = dict(strongly_stable=True, strong_stability=ss.reason, gamma0=ss.gamma0)
    red = reduce_system(system, fix, method=method)
    wmax = omega_bound(system)
    wscale = wmax / TWO_PI
    zero_root = reduce_system(system, {}, method=method).zero_root()

    # NU at zero delay, then along the fixed delays (one-delay paths), to the slice origin
    nu0 = _nu_zero_delay(system, zero_root)
    if zero_root:
        import warnings
        warnings.warn("s = 0 is a characteristic root for every delay (CE(0) = sum_k p_k(0) = 0): the system is "
                      "nowhere asymptotically stable (stable is False everywhere); NU counts Re s > 0 only and "
                      "real roots passing through s = 0 are not tracked", RuntimeWarning, stacklevel=2)
    at = np.zeros(m)
    nu_origin = nu0
    for J, v in sorted(fix.items()):
        if v > 0:
            nu_origin += _one_delay_crossings(system, J - 1, at, v, n_omega, method)
        at[J - 1] = v

    from .curves import absent_delays
    gone = [i for i, j in enumerate(free) if j in absent_delays(system)]
    if gone:
        out = _stability_map_absent(system, g1, g2, free, fix, gone, nu0, nu_origin, zero_root,
                                    n_omega, ndiv, method, validate, seed)
        return dataclasses.replace(out, **marks) if marks else out

    # curves in a window that contains the grid and the paths along tau = 0 strictly inside
    hi = np.array([g1.max(), g2.max()])
    pad = 0.01 * np.maximum(hi, 1e-3) + 1e-6
    lo_w, hi_w = -pad, hi + pad
    if red.affine and method != "general":
        iv, _ = _slice_crossing_set(red, wmax, n_omega, method)
        loops = _loops_affine(red, iv)
    else:
        loops, wscale = _loops_general(red, wmax)
    pieces = _pieces_2d(red, loops, lo_w, hi_w, wscale, ndiv)

    # path 1: tau2 = 0, tau1 from 0 up (the line tau_{free 2} = 0, moving +tau_{free 1})
    u1 = np.unique(g1)
    line, pos, X, ok, a, b = _line_crossings(red, pieces, wscale, face=1, values=np.array([0.0]))
    sel = pos > 0
    d1, bad1 = _signed(red, X[sel], a[sel], b[sel], ok[sel], direction=0) if sel.any() else (np.zeros(0, int), 0)
    # NU along the row at each tau1 grid value: crossings with 0 < tau1_c <= tau1_i
    order = np.argsort(pos[sel])
    cum = np.concatenate([[0], np.cumsum(d1[order])])
    row = cum[np.searchsorted(pos[sel][order], u1, side="right")]

    # path 2: columns tau1 = u1[i], tau2 from 0 up
    line2, pos2, X2, ok2, a2, b2 = _line_crossings(red, pieces, wscale, face=0, values=u1)
    sel2 = pos2 > 0
    d2, bad2 = _signed(red, X2[sel2], a2[sel2], b2[sel2], ok2[sel2], direction=1) if sel2.any() else (np.zeros(0, int), 0)
    u2 = np.unique(g2)
    acc = np.zeros((u1.size, u2.size + 1), dtype=np.int64)
    k = np.searchsorted(u2, pos2[sel2], side="left")
    np.add.at(acc, (line2[sel2], k), d2)
    col = np.cumsum(acc, axis=1)[:, :-1]
    nu_u = nu_origin + row[:, None] + col
    nu = nu_u[np.searchsorted(u1, g1)][:, np.searchsorted(u2, g2)]

    curves_win = _curves_for_grid(system, red, loops, g1, g2, wscale, ndiv, fix, free, wmax, n_omega, method)
    out = StabilityMap(system=system, tau1=g1, tau2=g2, axes=tuple(j + 1 for j in free), fixed=fix, nu=nu,
                       nu0=nu0, nu_origin=int(nu_origin), curves=curves_win, zero_root=zero_root,
                       crossings=int(d1.size + d2.size), unresolved=int(bad1 + bad2), **marks)
    if np.any(nu < 0):
        raise StabilityMapError(f"negative NU ({nu.min()}) from the crossing count: a curve was missed or "
                                "a tendency is wrong; rerun with a larger n_omega / ndiv")
    if validate and not zero_root:
        out = dataclasses.replace(out, validation=validate_map(out, validate, seed=seed))
    return out


def _stability_map_absent(system, g1, g2, free, fix, gone, nu0, nu_origin, zero_root, n_omega, ndiv,
                          method, validate, seed):
    """CE independent of one free delay (or both): NU varies along the other only, by the signed
    crossings 2 RT of the one-delay problem (the absent delay held at 0)."""
    from .curves import crossing_curves

    grids = (g1, g2)
    lo = np.array([g1.min(), g2.min()])
    hi = np.array([g1.max(), g2.max()])
    hi = np.where(hi > lo, hi, lo + 1e-9)
    win = [(float(a), float(b)) for a, b in zip(lo, hi)]
    curves_win = crossing_curves(system, win, fix=fix, n_omega=n_omega, ndiv=ndiv, method=method)
    nu = np.full((g1.size, g2.size), nu_origin, dtype=np.int64)
    crossings = 0
    if len(gone) == 1:
        p = 1 - gone[0]
        jp = free[p]
        at = np.zeros(len(free) + len(fix))
        for J, v in fix.items():
            at[J - 1] = v
        # signed crossings along tau_jp from 0 to the largest grid value
        sub = crossing_curves(system, [(0.0, float(max(hi[p], 1e-9)) * 1.001 + 1e-9)],
                              fix={**fix, free[gone[0]] + 1: 0.0}, n_omega=n_omega, ndiv=ndiv, method=method)
        pos = np.concatenate([c.tau[:, jp] for c in sub.curves]) if sub.curves else np.zeros(0)
        sgn = np.concatenate([2 * c.rt[:, jp].astype(int) for c in sub.curves]) if sub.curves else np.zeros(0, int)
        sel = pos > 0
        pos, sgn = pos[sel], sgn[sel]
        order = np.argsort(pos)
        cum = np.concatenate([[0], np.cumsum(sgn[order])])
        line = nu_origin + cum[np.searchsorted(pos[order], grids[p], side="right")]
        nu = np.broadcast_to(line[:, None] if p == 0 else line[None, :], nu.shape).astype(np.int64)
        crossings = int(pos.size)
    out = StabilityMap(system=system, tau1=g1, tau2=g2, axes=tuple(j + 1 for j in free), fixed=fix, nu=nu,
                       nu0=nu0, nu_origin=int(nu_origin), curves=curves_win, zero_root=zero_root,
                       crossings=crossings, unresolved=0)
    if np.any(nu < 0):
        raise StabilityMapError(f"negative NU ({nu.min()}) from the crossing count: a crossing was missed")
    if validate and not zero_root:
        out = dataclasses.replace(out, validation=validate_map(out, validate, seed=seed))
    return out


def _not_strongly_stable_map(system, g1, g2, free, fix, ss, n_omega, ndiv, method):
    """A neutral system whose difference operator is not strongly stable on the window: NU = -1 (unknown)
    everywhere, C_D per point, ``nu_infinite`` where C_D >= 0 (``nu_infinite_nominal`` where the
    nominal c_D >= 0); the crossing curves where a
    crossing-frequency bound exists (they are true crossings), none where D vanishes on the torus."""
    import math

    from .curves import crossing_curves
    from .._certify.neutral import essential_spectrum_bound
    from .._core.system import NeutralSystemError

    m = n_delays_of(system)
    pts = np.zeros((g1.size, g2.size, m))
    for J, v in fix.items():
        pts[..., J - 1] = v
    pts[..., free[0]] = g1[:, None]
    pts[..., free[1]] = g2[None, :]
    flat = pts.reshape(-1, m)
    rob = np.full(flat.shape[0], -np.inf)
    nom = np.full(flat.shape[0], -np.inf)
    cache = {}
    for p, t in enumerate(flat):
        scale = float(np.max(t))
        if scale <= 0:
            continue
        key = tuple(np.round(t / scale, 12))
        if key not in cache:            # C_D(lambda tau) = C_D(tau) / lambda (robust and nominal)
            try:
                with np.errstate(over="ignore", invalid="ignore"):
                    e = essential_spectrum_bound(system, (t / scale)[None])
                cache[key] = (float(e.bound[0]), float(e.nominal[0]))
            except NeutralSystemError:  # ill-posed at this point (a zero delay with I - sum E_j singular)
                cache[key] = (math.nan, math.nan)
        rob[p], nom[p] = (v / scale for v in cache[key])
    win = [(float(g1.min()), float(max(g1.max(), g1.min() + 1e-9))),
           (float(g2.min()), float(max(g2.max(), g2.min() + 1e-9)))]
    try:
        curves = crossing_curves(system, win, fix=fix, n_omega=n_omega, ndiv=ndiv, method=method)
    except NeutralSystemError as exc:
        curves = _empty_curves(system, win, free, fix, str(exc))
    try:
        nu0 = _nu_zero_delay(system)
    except (NeutralSystemError, StabilityMapError):
        nu0 = -1
    zero_root = reduce_system(system, {}, method=method).zero_root()
    shape = (g1.size, g2.size)
    with np.errstate(invalid="ignore"):
        inf, inf_nom = rob >= 0, nom >= 0
    return StabilityMap(system=system, tau1=g1, tau2=g2, axes=tuple(j + 1 for j in free), fixed=dict(fix),
                        nu=np.full(shape, -1, dtype=np.int64), nu0=int(nu0), nu_origin=-1, curves=curves,
                        zero_root=bool(zero_root), strongly_stable=False, strong_stability=ss.reason,
                        gamma0=ss.gamma0, essential_spectrum_bound=rob.reshape(shape),
                        essential_spectrum_nominal=nom.reshape(shape), nu_infinite=inf.reshape(shape),
                        nu_infinite_nominal=inf_nom.reshape(shape))


def _empty_curves(system, win, free, fix, why):
    from .curves import CrossingCurves

    m = n_delays_of(system)
    w = np.zeros((m, 2))
    w[list(free)] = np.asarray(win)
    for J, v in fix.items():
        w[J - 1] = v, v
    return CrossingCurves(system=system, window=w, fixed=dict(fix), free=tuple(free), omega_max=float("inf"),
                          crossing_frequencies=np.zeros((0, 2)), slice_frequencies=np.zeros((0, 2)),
                          crossing_set_exact=False, curves=[], kernel_loops=[], method="none",
                          zero_root=False, settings={"skipped": why})


def _curves_for_grid(system, red, loops, g1, g2, wscale, ndiv, fix, free, wmax, n_omega, method):
    """The crossing curves clipped to the grid's own window, reusing the kernel loops."""
    from .curves import CrossingCurves, crossing_set, _zero_root

    lo = np.array([g1.min(), g2.min()])
    hi = np.array([g1.max(), g2.max()])
    hi = np.where(hi > lo, hi, lo + 1e-9)
    pieces = _pieces_2d(red, loops, lo, hi, wscale, ndiv)
    curves = _finalize(red, pieces, wscale)
    m = red.m
    win = np.zeros((m, 2))
    win[list(free), 0], win[list(free), 1] = lo, hi
    for J, v in fix.items():
        win[J - 1] = v, v
    full, _, exact = crossing_set(system, n_omega=n_omega, method="matrix" if method == "matrix" else "auto")
    if red.affine and method != "general":
        sl, _ = _slice_crossing_set(red, wmax, n_omega, method)
    else:
        sl = _loop_intervals(red, loops, wscale)
    return CrossingCurves(system=system, window=win, fixed=dict(fix), free=tuple(free), omega_max=wmax,
                          crossing_frequencies=np.asarray(full).reshape(-1, 2), slice_frequencies=np.asarray(sl).reshape(-1, 2),
                          crossing_set_exact=bool(exact), curves=curves, kernel_loops=[L.X for L in loops],
                          method="closed-form" if (red.affine and method != "general") else
                          ("matrix" if red.qp is None else "general"),
                          zero_root=_zero_root(red), settings={"n_omega": int(n_omega), "ndiv": int(ndiv)})


def validate_map(smap: StabilityMap, n: int = 32, seed: int = 0, margin: float = 1e-7) -> dict:
    """Cross-validate NU on ``n`` random grid points (and the four corners) against the spectral count
    (rightmost_roots(...).nu) and the argument-principle count (count_right_roots). Points whose
    rightmost root lies within ``margin`` of the imaginary axis (on a curve, to rounding) are skipped.
    Raises StabilityMapError on any disagreement; returns a summary."""
    from .._certify.certificate import count_right_roots
    from .._roots.rightmost import rightmost_roots

    n1, n2 = smap.nu.shape
    rng = np.random.default_rng(seed)
    idx = {(0, 0), (0, n2 - 1), (n1 - 1, 0), (n1 - 1, n2 - 1)}
    while len(idx) < min(n + 4, n1 * n2):
        idx.add((int(rng.integers(n1)), int(rng.integers(n2))))
    idx = np.array(sorted(idx))
    m = smap.curves.n_delays
    pts = np.zeros((idx.shape[0], m))
    for J, v in smap.fixed.items():
        pts[:, J - 1] = v
    pts[:, smap.axes[0] - 1] = smap.tau1[idx[:, 0]]
    pts[:, smap.axes[1] - 1] = smap.tau2[idx[:, 1]]
    rr = rightmost_roots(smap.system, pts, count=1, progress=False)
    ap = count_right_roots(smap.system, pts)
    ctcr = smap.nu[idx[:, 0], idx[:, 1]]
    with np.errstate(invalid="ignore"):
        near = np.abs(rr.candidates[:, 0].real) < margin
    unknown = ~near & (~rr.verified | ~np.isfinite(ap))
    bad = (~near) & ~unknown & ((ctcr != rr.nu) | (ctcr != ap))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise StabilityMapError(
            f"NU disagrees at tau = {pts[i].tolist()} s: CTCR {int(ctcr[i])}, spectral {int(rr.nu[i])}, "
            f"argument principle {int(ap[i])} ({int(bad.sum())} of {bad.size} sampled points)")
    if np.any(unknown):
        i = int(np.flatnonzero(unknown)[0])
        raise StabilityMapError(
            f"NU could not be cross-checked at tau = {pts[i].tolist()} s: the spectral count is not "
            f"certified ({rr.diagnosis[i]}) or the argument-principle walk did not finish "
            f"({int(unknown.sum())} of {unknown.size} sampled points)")
    return {"points": int(idx.shape[0]), "checked": int((~near).sum()), "skipped_near_axis": int(near.sum()),
            "agree": True}
