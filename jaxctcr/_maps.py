"""Result objects for delay-plane maps. They hold arrays and own a ``.plot()``; plotting is in
:mod:`jaxctcr._plot` and never computes."""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from ._roots import ORDER_LADDER, rightmost_roots
from ._system import as_linear_dde, check_taus


def delay_grid(n_delays: int, tau1, tau2, fix: Mapping[int, float] | None = None):
    """Delay points (n1, n2, m) for a 2-D map, and the 1-based indices of its two axes.

    ``tau1``/``tau2`` are the grids of the first and second *free* delay; ``fix`` maps a 1-based
    delay index J to its fixed value (seconds), e.g. ``{3: 0.05}`` maps (tau1, tau2) at tau3 = 50 ms.
    """
    fix = dict(fix or {})
    for j, v in fix.items():
        if not isinstance(j, (int, np.integer)) or not 1 <= j <= n_delays:
            raise ValueError(f"fix: delay index {j!r} must be an integer in 1..{n_delays} (1-based)")
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"fix: tau{j} = {v!r} must be a finite delay >= 0 seconds")
    free = [j for j in range(1, n_delays + 1) if j not in fix]
    if len(free) != 2:
        raise ValueError(
            f"a 2-D map needs exactly two free delays; the system has {n_delays} and "
            f"{len(fix)} are fixed: fix {n_delays - 2} of them with fix={{J: VALUE}} (--fix J=VALUE)"
        )
    g1 = np.asarray(tau1, dtype=np.float64).reshape(-1)
    g2 = np.asarray(tau2, dtype=np.float64).reshape(-1)
    for name, g in (("tau1", g1), ("tau2", g2)):
        if g.size == 0:
            raise ValueError(f"{name} grid is empty; give at least one delay (START:STOP:NUM with NUM >= 1)")
        check_taus(g[:, None], 1, name)
    pts = np.empty((g1.size, g2.size, n_delays))
    for j, v in fix.items():
        pts[..., j - 1] = v
    pts[..., free[0] - 1] = g1[:, None]
    pts[..., free[1] - 1] = g2[None, :]
    return pts, tuple(free)


@dataclasses.dataclass(frozen=True, eq=False)
class DominantMap:
    """Rightmost root s_dom and dominant time constant gamma = -1/Re(s_dom) (eq. (25)) on a grid.

    Attributes:
        system: the system mapped.
        tau1, tau2: grids (seconds) of the two free delays (axis 0, axis 1).
        axes: 1-based indices of the delays along axis 0 and 1; ``fixed`` the others' values.
        rightmost: (n1, n2) complex128 rightmost root (Im >= 0).
        gamma: (n1, n2) seconds; +inf where Re(s_dom) >= 0.
        nu_spectral: (n1, n2) unstable roots counted by the certified spectral path.
        verified, order: per point, from :func:`rightmost_roots`.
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

    @property
    def gamma(self) -> np.ndarray:
        re = self.rightmost.real
        with np.errstate(divide="ignore"):
            return np.where(re < 0, -1.0 / np.where(re < 0, re, -1.0), np.inf)

    @property
    def stable(self) -> np.ndarray:
        return self.rightmost.real < 0

    def best(self):
        """(tau point (m,), rightmost root) of the grid point with the smallest Re(s_dom)."""
        i = np.unravel_index(np.nanargmin(self.rightmost.real), self.rightmost.shape)
        return self.point(*i), self.rightmost[i]

    def point(self, i: int, j: int) -> np.ndarray:
        m = len(self.axes) + len(self.fixed)
        tau = np.empty(m)
        for k, v in self.fixed.items():
            tau[int(k) - 1] = v
        tau[self.axes[0] - 1] = self.tau1[i]
        tau[self.axes[1] - 1] = self.tau2[j]
        return tau

    def plot(self, ax=None, quantity: str = "gamma", points=None, **kwargs):
        from ._plot import plot_dominant_map
        return plot_dominant_map(self, ax=ax, quantity=quantity, points=points, **kwargs)


def dominant_map(system, tau1, tau2, *, fix=None, order: int | None = None, chunk: int = 1024,
                 progress: bool | None = None, mode: str = "robust", mesh=None) -> DominantMap:
    """Rightmost-root / dominant time-constant map on the grid tau1 x tau2 (seconds).

    mode:
        "robust" (default): every point by :func:`rightmost_roots` (Newton-polished collocation
            eigenvalues, argument-principle count), ~1 ms a point.
        "fast": collocation eig on a coarse sub-grid only, Newton continuation from the
            neighbours' roots everywhere else (:func:`jaxctcr._fastgrid.fast_rightmost_grid`),
            a few microseconds a point; not certified (``verified`` is False off the coarse nodes).
        "certified": "fast" plus a rigorous argument-principle count at every point that no root
            lies right of the one found (and that NU is exact); points it does not confirm are
            recomputed on the robust path (``settings["recomputed_points"]``).
    mesh: a :class:`jax.sharding.Mesh` ("fast"/"certified"): the per-point kernels are split
        over its devices (shard_map); the result is the same as without.
    order: first collocation order N of the robust path; in "fast"/"certified" the order of the
        coarse eig. A progress bar (rate, ETA) shows on long grids.
    """
    if mode not in ("robust", "fast", "certified"):
        raise ValueError(f"mode must be 'robust', 'fast' or 'certified'; got {mode!r}")
    dde = as_linear_dde(system)
    pts, axes = delay_grid(dde.n_delays, tau1, tau2, fix)
    if mode == "robust":
        if mesh is not None:
            raise ValueError("mesh= needs mode='fast' or 'certified' (the robust path runs per point "
                             "on the default device)")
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
    else:
        from ._fastgrid import COARSE_ORDER, fast_rightmost_grid
        fg = fast_rightmost_grid(system, pts, mode=mode, mesh=mesh, progress=progress,
                                 coarse_order=COARSE_ORDER if order is None else int(order),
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
    return DominantMap(system=system, tau1=np.asarray(tau1, dtype=np.float64).reshape(-1),
                       tau2=np.asarray(tau2, dtype=np.float64).reshape(-1),
                       rightmost=rightmost, nu_spectral=nu, verified=verified,
                       order=orders, axes=axes, fixed=dict(fix or {}), settings=settings)
