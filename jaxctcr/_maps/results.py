"""Result objects for delay-plane maps. They hold arrays and own a ``.plot()``; plotting is in
:mod:`jaxctcr._plot.maps` and never computes."""

from __future__ import annotations

import copy
import dataclasses
from typing import TYPE_CHECKING
import numpy as np

import warnings

from .._core.errors import raise_if_uncertified, reason_summary
from .._core.results import freeze_arrays, root_json
from .._roots.rightmost import MATRIX_CANDIDATE_ORDER, ORDER_LADDER, CertifiedPoints, rightmost_roots
from .._charfun import matrix as _matrix
# delay_grid, AUTO_ROBUST_MAX_POINTS and resolve_mode live in the JAX-free _grid (the CLI's checks)
from .._core.grid import AUTO_ROBUST_MAX_POINTS, check_mode, delay_grid, resolve_mode  # noqa: F401
from .._core.system import as_linear_dde, max_expansion_states

if TYPE_CHECKING:  # annotations only
    import jax
    from numpy.typing import ArrayLike
    from typing import Mapping
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial


@dataclasses.dataclass(frozen=True, eq=False)
class DominantMap(CertifiedPoints):
    """Rightmost root s_dom and dominant time constant gamma = -1/Re(s_dom) (eq. (25)) on a grid.

    Every point is certified (``verified``) or unknown. At an unknown point ``rightmost``,
    ``gamma`` and ``nu_spectral`` are NaN, ``stable`` is False and ``diagnosis`` says why; the
    uncertified best guess is kept in ``estimate``.

    Attributes:
        system: the system mapped.
        tau1, tau2: grids (seconds) of the two free delays (axis 0, axis 1).
        axes: 1-based indices of the delays along axis 0 and 1; ``fixed`` the others' values.
        rightmost: (n1, n2) complex128 certified rightmost root (Im >= 0); NaN where unknown.
        gamma: (n1, n2) seconds; +inf where a certified Re(s_dom) >= 0; NaN where unknown.
        nu_spectral: (n1, n2) float64 unstable roots counted by the certified spectral path (an
            exact integer where verified, NaN where unknown).
        verified, order: per point, from :func:`rightmost_roots`.
        estimate: (n1, n2) the rightmost root found at every point, certified or not.
        diagnosis: (n1, n2) '' where certified, else the reason (see :class:`RightmostRoots`).

    A neutral system's map (``is_neutral``) also holds, per point (see
    :class:`jaxctcr.NeutralRightmostRoots`):

        essential_spectrum_bound: (n1, n2) C_D(tau), the robust essential spectrum bound (-inf where
            no neutral term has a delay > 0). Where C_D >= 0 (``nu_infinite``) infinitely many roots
            have Re s >= 0: ``nu_spectral`` is +inf, ``gamma`` +inf, ``stable`` False and
            ``rightmost`` NaN (there is no rightmost root), yet the point is ``verified``.
        rightmost_attained: (n1, n2) a certified root lies right of the certificate line, so
            ``rightmost`` attains the spectral abscissa. Where False at a verified point no root lies
            right of ``certificate_line``: ``rightmost`` is NaN, the abscissa lies in
            [C_D, certificate_line], and ``gamma`` is the upper bound -1/certificate_line (stable
            where certificate_line < 0).
        certificate_line: (n1, n2) the abscissa of the neutral certificate (NaN where unknown or
            C_D >= 0).
    Retarded maps leave the three None.
    """

    system: object
    tau1: np.ndarray
    tau2: np.ndarray
    rightmost: np.ndarray
    nu_spectral: np.ndarray
    verified: np.ndarray
    order: np.ndarray
    axes: tuple = (1, 2)
    fixed: dict = dataclasses.field(default_factory=dict)
    settings: dict = dataclasses.field(default_factory=dict)
    estimate: np.ndarray = None
    diagnosis: np.ndarray = None
    essential_spectrum_bound: np.ndarray = None
    rightmost_attained: np.ndarray = None
    certificate_line: np.ndarray = None

    def __post_init__(self):
        verified = np.asarray(self.verified, dtype=bool)
        rm = np.asarray(self.rightmost, dtype=np.complex128)
        if self.estimate is None:
            object.__setattr__(self, "estimate", rm.copy())
        # the contract: nothing uncertified looks certified
        object.__setattr__(self, "verified", verified)
        object.__setattr__(self, "rightmost", np.where(verified, rm, np.nan + 0j))
        nu = np.asarray(self.nu_spectral, dtype=np.float64)
        object.__setattr__(self, "nu_spectral", np.where(verified, nu, np.nan))
        if self.diagnosis is None:
            diag = np.full(verified.shape, "", dtype=object)
            diag[~verified] = "not-verified"
            object.__setattr__(self, "diagnosis", diag)
        if self.essential_spectrum_bound is not None:
            cd = np.broadcast_to(np.asarray(self.essential_spectrum_bound, dtype=np.float64), verified.shape).copy()
            object.__setattr__(self, "essential_spectrum_bound", cd)
            att = (verified & np.isfinite(self.rightmost) if self.rightmost_attained is None
                   else np.asarray(self.rightmost_attained, dtype=bool) & verified)
            object.__setattr__(self, "rightmost_attained", att)
            line = (np.full(verified.shape, np.nan) if self.certificate_line is None
                    else np.asarray(self.certificate_line, dtype=np.float64))
            with np.errstate(invalid="ignore"):
                line = np.where(verified & ~(cd >= 0), line, np.nan)
            object.__setattr__(self, "certificate_line", line)
            # NU is infinite where C_D >= 0 (certified there: nothing else is claimed)
            with np.errstate(invalid="ignore"):
                nu = np.where(verified & (cd >= 0), np.inf, self.nu_spectral)
            object.__setattr__(self, "nu_spectral", nu)
        freeze_arrays(self)                     # a result is immutable: its arrays are read-only

    @property
    def is_neutral(self) -> bool:
        return self.essential_spectrum_bound is not None

    @property
    def nu_infinite(self) -> np.ndarray:
        """C_D >= 0: infinitely many roots with Re s >= 0 (False everywhere for a retarded map)."""
        if not self.is_neutral:
            return np.zeros(np.shape(self.verified), dtype=bool)
        with np.errstate(invalid="ignore"):
            return self.essential_spectrum_bound >= 0

    def _abscissa_bound(self):
        """Re of the rightmost root where attained, else the certificate line (a neutral map)."""
        with np.errstate(invalid="ignore"):
            return np.where(self.rightmost_attained, self.rightmost.real, self.certificate_line)

    @property
    def gamma(self) -> np.ndarray:
        """Dominant time constant -1/Re(s_dom), seconds: +inf where a certified point is not
        asymptotically stable (and where C_D >= 0), NaN where unknown. For a neutral map at a point
        where no root attains the abscissa: the upper bound -1/certificate_line."""
        if not self.is_neutral:
            return super().gamma
        re = self._abscissa_bound()
        with np.errstate(invalid="ignore", divide="ignore"):
            g = np.where(re < 0, -1.0 / np.where(re < 0, re, -1.0), np.inf)
        g = np.where(self.nu_infinite, np.inf, g)
        return np.where(self.verified, g, np.nan)

    @property
    def stable(self) -> np.ndarray:
        """True only where certified and Re(s_dom) < 0 (an unknown point is never stable; for a
        neutral map also never where C_D >= 0)."""
        if not self.is_neutral:
            return super().stable
        with np.errstate(invalid="ignore"):
            return self.verified & ~self.nu_infinite & (self._abscissa_bound() < 0)

    def reachable(self, inherent=None) -> np.ndarray:
        """(n1, n2) True where the grid point can be reached by adding delay to the loop's inherent
        delays ``inherent = (T1, T2)`` (seconds, of the two map axes): tau1 >= T1 and tau2 >= T2.
        All True for ``inherent=None``."""
        shape = np.shape(self.rightmost)
        if inherent is None:
            return np.ones(shape, dtype=bool)
        t1, t2 = (float(v) for v in inherent)
        return (np.asarray(self.tau1)[:, None] >= t1) & (np.asarray(self.tau2)[None, :] >= t2)

    def best(self, inherent=None):
        """(tau point (m,), rightmost root) of the certified grid point with the smallest Re(s_dom),
        among the points reachable with the inherent delays ``inherent = (T1, T2)`` (seconds, of the
        two map axes; :meth:`reachable`) when given."""
        re = np.where(self.reachable(inherent), self.rightmost.real, np.nan)
        if not np.any(np.isfinite(re)):
            where = "" if inherent is None else " reachable with the inherent delays"
            raise ValueError(f"no certified point{where} in the map: best() has nothing to choose from "
                             f"({self.n_unknown} unknown points; see DominantMap.diagnosis)")
        i = np.unravel_index(np.nanargmin(re), self.rightmost.shape)
        return self.point(*i), self.rightmost[i]

    def point(self, i: int, j: int) -> np.ndarray:
        m = len(self.axes) + len(self.fixed)
        tau = np.empty(m)
        for k, v in self.fixed.items():
            tau[int(k) - 1] = v
        tau[self.axes[0] - 1] = self.tau1[i]
        tau[self.axes[1] - 1] = self.tau2[j]
        return tau

    def to_json(self) -> dict:
        """A summary of the map (the grid itself goes to HDF5: :func:`jaxctcr.write_map`): points,
        stable_fraction (certified stable), best ({tau, rightmost} of the certified point with the
        smallest Re s_dom, null if none), uncertified_points, unknown_reasons, mode (the path that
        ran), recomputed_points; for a neutral map also ``neutral`` (the range of C_D, the points
        with NU infinite and those whose abscissa no root attains)."""
        try:
            tau, root = self.best()
            best = {"tau": [float(v) for v in tau], "rightmost": root_json(root)}
        except ValueError:
            best = None
        out = {"points": int(self.rightmost.size), "stable_fraction": float(np.mean(self.stable)),
               "best": best, "uncertified_points": int(self.n_unknown), "unknown_reasons": self.reasons(),
               "mode": self.settings.get("mode"),
               "recomputed_points": int(self.settings.get("recomputed_points", 0))}
        if self.settings.get("mode") == "fast" and self.estimate is not None:
            # the fast map's answer is an estimate: counted apart, never as certified
            est = np.where(self.verified, self.rightmost, self.estimate)
            fin = np.isfinite(est.real)
            out["estimate"] = {
                "stable_fraction": float(np.mean(fin & (est.real < 0))) if est.size else 0.0,
                "points": int(np.count_nonzero(fin & ~self.verified)),
                "note": "not certified: Newton continuation from a coarse eig grid (mode fast); the "
                        "certified figures are stable_fraction and best"}
        if self.is_neutral:
            cd = self.essential_spectrum_bound
            fin = cd[np.isfinite(cd)]
            out["neutral"] = {
                "essential_spectrum_bound": [float(fin.min()), float(fin.max())] if fin.size else None,
                "nu_infinite_points": int(np.count_nonzero(self.nu_infinite & self.verified)),
                "rightmost_not_attained_points": int(np.count_nonzero(self.verified & ~self.nu_infinite
                                                                      & ~self.rightmost_attained))}
        return out

    def plot(self, ax=None, quantity: str = "gamma", points=None, **kwargs):
        from .._plot.maps import plot_dominant_map
        return plot_dominant_map(self, ax=ax, quantity=quantity, points=points, **kwargs)


def dominant_map(system: DelaySystem | QuasiPolynomial, tau1: ArrayLike, tau2: ArrayLike, *,
                 fix: Mapping[int, float] | None = None, order: int | None = None, chunk: int = 1024,
                 progress: bool | None = None, mode: str = "auto", mesh: jax.sharding.Mesh | None = None,
                 strict: bool = False) -> DominantMap:
    """Rightmost-root / dominant time-constant map on the grid tau1 x tau2 (seconds).

    mode:
        "auto" (the default, here and on the command line): certified, on the cheaper path:
            "robust" on grids of at most ``AUTO_ROBUST_MAX_POINTS`` (64) points, "certified" on
            larger ones (and with ``mesh=``); ``settings["mode"]`` names the path that ran,
            ``settings["requested_mode"]`` is "auto".
        "robust": every point by :func:`rightmost_roots` (Newton-polished collocation
            eigenvalues, argument-principle count), ~1 ms a point.
        "fast": collocation eig on a coarse sub-grid only, Newton continuation from the
            neighbours' roots everywhere else (:func:`jaxctcr._maps.fastgrid.fast_rightmost_grid`),
            a few microseconds a point; not certified (``verified`` is False off the coarse nodes).
        "certified": "fast" plus a rigorous argument-principle count at every point that no root
            lies right of the one found (and that NU is exact); points it does not confirm are
            recomputed on the robust path (``settings["recomputed_points"]``).
    mesh: a :class:`jax.sharding.Mesh` ("fast"/"certified"/"auto"): the per-point kernels are split
        over its devices (shard_map); the result is the same as without.
    order: first collocation order N of the robust path; in "fast"/"certified" the order of the
        coarse eig. A progress bar (rate, ETA) shows on long grids.
    strict: raise :class:`jaxctcr.UncertifiedError` (carrying the map) if any point is unknown
        ("fast" mode certifies nothing, so strict needs "robust" or "certified").
    """
    check_mode(mode)
    dde = as_linear_dde(system)
    neutral = bool(dde.is_neutral)
    pts, axes = delay_grid(dde.n_delays, tau1, tau2, fix)
    requested = mode
    # the grid continuation runs on the expanded quasi-polynomial: a state-space system too large
    # for it runs point by point on the matrix path (certified); settings say so
    mode = resolve_mode(mode, system, pts.shape[0] * pts.shape[1], mesh)
    if mode == "robust" and requested != "robust":
        mesh = None
    if mode == "robust":
        if mesh is not None:
            raise ValueError("mesh= needs mode='fast' or 'certified' (the robust path runs per point "
                             "on the default device)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)       # reported once, below
            res = rightmost_roots(system, pts, count=1, order=order, chunk=chunk, progress=progress)
        settings = {
            "mode": "robust",
            "method": "chebyshev-collocation+newton+argument-principle",
            "order_ladder": [int(N) for N in ORDER_LADDER if order is None or N >= order],
            "orders_used": sorted({int(v) for v in np.unique(res.order)}),
            "uncertified_points": int((~res.verified).sum()),
            "recomputed_points": 0,
        }
        rightmost, nu, verified, orders = res.roots[..., 0], res.nu, res.verified, res.order
        estimate, diagnosis = res.candidates[..., 0], res.diagnosis
        if neutral:
            neutral_fields = dict(essential_spectrum_bound=res.essential_spectrum_bound,
                                  rightmost_attained=res.rightmost_attained,
                                  certificate_line=res.certificate_line)
            settings["method"] = ("chebyshev-collocation+newton+neutral argument-principle right of the "
                                  "essential spectrum")
            settings["neutral"] = True
    else:
        from .fastgrid import fast_rightmost_grid
        fg = fast_rightmost_grid(system, pts, mode=mode, mesh=mesh, progress=progress,
                                 coarse_order=None if order is None else int(order),
                                 robust_chunk=chunk)
        info = fg.info
        settings = {
            "mode": mode,
            "method": ("chebyshev-collocation on a coarse grid+hierarchical newton continuation"
                       + ("+adaptive argument-principle certificate" if mode == "certified" else "")),
            "coarse_nodes": info["coarse_nodes"],
            "coarse_order": info["coarse_order"],
            "tracked_roots": info["tracked_roots"],
            "newton_iterations": info["newton_iterations"],
            "order_ladder": [int(N) for N in ORDER_LADDER],
            "orders_used": sorted({int(v) for v in np.unique(fg.order)}),
            "uncertified_points": int((~fg.verified).sum()),
            "recomputed_points": int(info["recomputed_points"]),
            "devices": info["devices"],
        }
        rightmost, nu, verified, orders = fg.rightmost, fg.nu, fg.verified, fg.order
        estimate, diagnosis = fg.candidates[..., 0], fg.diagnosis
    settings["unknown_reasons"] = reason_summary(diagnosis)
    if requested != mode:
        settings["requested_mode"] = requested
        if requested != "auto" and neutral:
            settings["note"] = (f"mode {requested!r} (the grid continuation) does not support neutral systems "
                                "yet; the map ran on the robust path, point by point")
        elif requested != "auto":
            settings["note"] = (f"mode {requested!r} needs the quasi-polynomial expansion, beyond "
                                f"{max_expansion_states()} states; the map ran on the robust matrix path")
    if mode == "robust" and not neutral and _matrix.uses_matrix_path(dde):
        settings["characteristic"] = "det Delta(s) by LU (matrix path)"
        if order is None:       # the matrix path's cheap first try before the ladder (jaxctcr._roots.rightmost)
            settings["order_ladder"] = [int(MATRIX_CANDIDATE_ORDER)] + settings["order_ladder"]
    dmap = DominantMap(system=system, tau1=np.asarray(tau1, dtype=np.float64).reshape(-1),
                       tau2=np.asarray(tau2, dtype=np.float64).reshape(-1),
                       rightmost=rightmost, nu_spectral=nu, verified=verified,
                       order=orders, axes=axes, fixed=dict(fix or {}), settings=settings,
                       estimate=estimate, diagnosis=diagnosis, **(neutral_fields if neutral else {}))
    if dmap.n_unknown:
        if strict:
            raise_if_uncertified(dmap, dmap.verified, dmap.diagnosis, f"{mode} map")
        if mode != "fast":
            reasons = ", ".join(f"{k}: {v}" for k, v in sorted(settings["unknown_reasons"].items()))
            warnings.warn(f"{dmap.n_unknown} of {dmap.verified.size} map points could not be certified "
                          f"({reasons}); they are unknown (NaN rightmost, gamma, nu_spectral; see "
                          "DominantMap.diagnosis). strict=True makes this an error", RuntimeWarning,
                          stacklevel=2)
    return dmap


# --------------------------------------------------------------------------------------------
# Cross-check: the certified spectral NU against the CTCR NU map
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class NuCrossCheck:
    """The outcome of :func:`cross_check_nu` on one map.

    Attributes:
        disagreement: (n1, n2) bool, points where CTCR and the certified spectral NU disagreed
            after investigation (neither was confirmed, or CTCR was contradicted).
        ctcr_contradicted: (n1, n2) bool, points where the argument principle on Re s = 0 sided with
            the spectral count against CTCR (the CTCR ``nu``/``stable`` there are wrong).
        spectral_contradicted: (n1, n2) bool, points where it sided with CTCR; they are recomputed
            and stay unknown unless the recomputation agrees.
        checked: points compared; skipped_near_axis: points with |Re s_dom| below the margin.
    """

    disagreement: np.ndarray
    ctcr_contradicted: np.ndarray
    spectral_contradicted: np.ndarray
    checked: int
    skipped_near_axis: int

    @property
    def n_disagreements(self) -> int:
        return int(self.disagreement.sum())

    def summary(self) -> dict:
        return {"checked": self.checked, "skipped_near_axis": self.skipped_near_axis,
                "disagreements": self.n_disagreements,
                "ctcr_contradicted": int(self.ctcr_contradicted.sum()),
                "spectral_contradicted": int(self.spectral_contradicted.sum())}

    to_json = summary


def cross_check_nu(dmap: DominantMap, nu_ctcr: ArrayLike, *, margin: float = 1e-7) -> NuCrossCheck:
    """Compare the certified spectral NU of ``dmap`` with a CTCR NU map on the same grid, and
    investigate every disagreement instead of averaging it away.

    At a disagreeing point NU is counted a third way, by the rigorous argument-principle walk on
    Re s = 0 (:func:`jaxctcr.count_right_roots`). If it sides with CTCR the spectral point is
    recomputed from a higher collocation order; a point that still disagrees becomes unknown
    (``diagnosis`` 'nu-disagreement: ...'). If it sides with the spectral count, CTCR is wrong
    there: the point is reported (``ctcr_contradicted``) and counted as a disagreement.

    Returns (DominantMap with the investigated points updated, :class:`NuCrossCheck`).
    """
    from .._certify.certificate import count_right_roots

    nu_ctcr = np.asarray(nu_ctcr)
    if nu_ctcr.shape != dmap.verified.shape:
        raise ValueError(f"the CTCR NU map has shape {nu_ctcr.shape}, the dominant map {dmap.verified.shape}")
    with np.errstate(invalid="ignore"):
        near = np.abs(dmap.estimate.real) < margin
        dis = dmap.verified & ~near & (nu_ctcr != dmap.nu_spectral)
    n1, n2 = dis.shape
    ii, jj = np.nonzero(dis)
    # copies only where a point will change (most maps have no disagreement: six 10^6 copies saved)
    own = (lambda a: a.copy()) if ii.size else (lambda a: a)
    rightmost = own(dmap.rightmost)
    nu = own(dmap.nu_spectral)
    verified = own(dmap.verified)
    diagnosis = own(dmap.diagnosis)
    estimate = own(dmap.estimate)
    order = own(dmap.order)
    ctcr_bad = np.zeros(dis.shape, dtype=bool)
    spec_bad = np.zeros(dis.shape, dtype=bool)
    unresolved = np.zeros(dis.shape, dtype=bool)
    if ii.size:
        pts = np.stack([dmap.point(i, j) for i, j in zip(ii, jj)])
        ap = count_right_roots(dmap.system, pts, 0.0)
        side_ctcr = np.isfinite(ap) & (ap == nu_ctcr[ii, jj])
        side_spec = np.isfinite(ap) & (ap == nu[ii, jj])
        ctcr_bad[ii[side_spec], jj[side_spec]] = True
        redo = np.nonzero(~side_spec)[0]
        if redo.size:
            spec_bad[ii[side_ctcr], jj[side_ctcr]] = True
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                rr = rightmost_roots(dmap.system, pts[redo], count=1, order=ORDER_LADDER[2], progress=False)
            fixed = rr.verified & np.isfinite(ap[redo]) & (rr.nu == ap[redo]) & (rr.nu == nu_ctcr[ii[redo], jj[redo]])
            ri, rj = ii[redo], jj[redo]
            rightmost[ri, rj] = np.where(fixed, rr.roots[:, 0], np.nan + 0j)
            estimate[ri, rj] = rr.candidates[:, 0]
            nu[ri, rj] = np.where(fixed, rr.nu, np.nan)
            verified[ri, rj] = fixed
            order[ri, rj] = rr.order
            for k in np.nonzero(~fixed)[0]:
                i, j, a = ri[k], rj[k], ap[redo][k]
                diagnosis[i, j] = (f"nu-disagreement: CTCR {int(nu_ctcr[i, j])}, spectral "
                                   f"{int(dmap.nu_spectral[i, j])}, argument principle on Re s = 0 "
                                   f"{'unknown' if not np.isfinite(a) else int(a)}")
                unresolved[i, j] = True
    check = NuCrossCheck(disagreement=ctcr_bad | unresolved, ctcr_contradicted=ctcr_bad,
                         spectral_contradicted=spec_bad, checked=int((dmap.verified & ~near).sum()),
                         skipped_near_axis=int(near.sum()))
    settings = dict(dmap.settings)
    settings["nu_cross_check"] = check.summary()
    settings["uncertified_points"] = int(verified.size - np.count_nonzero(verified))
    settings["unknown_reasons"] = reason_summary(diagnosis)
    if ii.size:
        out = dataclasses.replace(dmap, rightmost=rightmost, nu_spectral=nu, verified=verified,
                                  diagnosis=diagnosis, estimate=estimate, order=order, settings=settings)
    else:           # only the settings change: the new result shares the (read-only) arrays
        out = copy.copy(dmap)
        object.__setattr__(out, "settings", settings)
    return out, check
