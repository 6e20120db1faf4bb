"""Delay grids of 2-D maps and the choice of a map's path, without JAX (the command line checks a
request with these before anything heavy is imported)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping

import numpy as np

from .system import as_linear_dde, max_expansion_states
from .validate import MAP_MODES, check_fix, check_mode, check_taus  # noqa: F401  (re-exported)

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike


#: mode="auto" runs the robust per-point path on grids of at most this many points and the fast
#: grid plus its certificate ("certified") on larger ones: where the two cost the same on the rig's
#: window (benchmarks/mode_crossover.py measures it; current figures in benchmarks/README.md).
AUTO_ROBUST_MAX_POINTS = 64


def delay_axes(n_delays: int, tau1: ArrayLike, tau2: ArrayLike,
               fix: Mapping[int, float] | None = None) -> tuple[int, int]:
    """The 1-based indices of a 2-D map's two free delays, once its grids and ``fix`` are valid
    (:func:`delay_grid` without the points: nothing of the grid's size is made)."""
    return _axes_and_fix(n_delays, tau1, tau2, fix)[0]


def _axes_and_fix(n_delays, tau1, tau2, fix):
    fix = check_fix(fix, n_delays) if fix else {}
    free = [j for j in range(1, n_delays + 1) if j not in fix]
    if len(free) != 2:
        raise ValueError(
            f"a 2-D map needs exactly two free delays; the system has {n_delays} and "
            f"{len(fix)} are fixed: fix {n_delays - 2} of them with fix={{J: VALUE}} (--fix J=VALUE)"
        )
    from .validate import real_delays

    real_delays(tau1, "tau1")
    real_delays(tau2, "tau2")
    for name, g in (("tau1", tau1), ("tau2", tau2)):
        g = np.asarray(g, dtype=np.float64).reshape(-1)
        if g.size == 0:
            raise ValueError(f"{name} grid is empty; give at least one delay (START:STOP:NUM with NUM >= 1)")
        check_taus(g[:, None], 1, name)
    return tuple(free), fix


def delay_grid(n_delays: int, tau1: ArrayLike, tau2: ArrayLike,
               fix: Mapping[int, float] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
    """Delay points (n1, n2, m) for a 2-D map, and the 1-based indices of its two axes.

    ``tau1``/``tau2`` are the grids of the first and second *free* delay; ``fix`` maps a 1-based
    delay index J to its fixed value (seconds), e.g. ``{3: 0.05}`` maps (tau1, tau2) at tau3 = 50 ms.
    """
    free, fix = _axes_and_fix(n_delays, tau1, tau2, fix)
    g1 = np.asarray(tau1, dtype=np.float64).reshape(-1)
    g2 = np.asarray(tau2, dtype=np.float64).reshape(-1)
    pts = np.empty((g1.size, g2.size, n_delays))
    for j, v in fix.items():
        pts[..., j - 1] = v
    pts[..., free[0] - 1] = g1[:, None]
    pts[..., free[1] - 1] = g2[None, :]
    return pts, free


def needs_matrix_path(system) -> bool:
    """A state-space system too large for the quasi-polynomial expansion: its maps run robust."""
    dde = as_linear_dde(system)
    return bool(dde.is_state_space and dde.n > max_expansion_states())


def is_neutral_system(system) -> bool:
    """A neutral system (its maps run robust: the grid continuation assumes a retarded system)."""
    return bool(as_linear_dde(system).is_neutral)


def resolve_mode(mode: str, system, n_points: int, mesh=None) -> str:
    """The path a map of ``n_points`` points runs for the requested ``mode``: "robust",
    "certified" or "fast" ("auto" picks robust or certified; a state-space system beyond the
    expansion limit, and a neutral system, run robust whatever the request)."""
    check_mode(mode)
    if mode != "robust" and (needs_matrix_path(system) or is_neutral_system(system)):
        return "robust"
    if mode == "auto":
        return "certified" if mesh is not None or int(n_points) > AUTO_ROBUST_MAX_POINTS else "robust"
    return mode
