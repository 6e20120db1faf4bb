"""Figures of the CTCR results (Fig. 3 of the paper). Plotting never computes: every function draws
what a :class:`~jaxctcr._ctcr.curves.CrossingCurves` or :class:`~jaxctcr._ctcr.regions.StabilityMap` holds.

Every function takes ``ax=`` (a new figure when None) and returns a dict of the artists it made.
Delays are stored in seconds and drawn in milliseconds.
"""

from __future__ import annotations

import numpy as np

MS = 1e3
KERNEL_STYLE = dict(color="#1f3b73", lw=2.0, ls="-", zorder=4)
OFFSPRING_STYLE = dict(color="#c0392b", lw=0.9, ls="--", zorder=3)
POCKET_COLOR = "#b9d7b0"
UNSTABLE_INF_COLOR = "tab:red"


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(6.4, 5.6))
    return ax


def _runs(mask):
    """(start, stop) index pairs of the maximal runs where mask is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def plot_crossing_curves(curves, ax=None, *, axes=None, arrows: bool = True, arrows_per_curve: int = 3,
                         arrow_length: float = 0.035, legend: bool = True, title: str | None = None,
                         scale: float | None = None):
    """Draw the crossing curves: kernel (Proposition 1, every tau_j < 2 pi/omega) solid, offspring
    (eq. (21)) dashed, and root-tendency arrows normal to the curves pointing to the side where NU is
    larger by 2 (the direction of grad Re s = (Re ds/dtau_1, Re ds/dtau_2), eqs. (22)-(23)).

    ``axes``: the two delays (0-based) on x and y, default the free delays of the result.
    One free delay: the crossing points on the tau axis (x) against omega (y). Delays in ms for
    windows under 1 s, else in s (``scale``: 1e3 or 1 forces one). ``title``: default the
    system and what is shown, when ``legend`` (a figure of its own); "" for none.
    """
    from .units import delay_unit, system_title

    ax = _axes(ax)
    MS, unit = delay_unit(np.asarray(curves.window, dtype=np.float64)[np.isfinite(curves.window)])
    if scale is not None:
        MS, unit = float(scale), ("ms" if float(scale) == 1e3 else "s")
    free = tuple(axes) if axes is not None else tuple(curves.free)
    out = {"ax": ax, "kernel": [], "offspring": [], "arrows": None, "points": []}
    if len(free) == 1:
        j = free[0]
        for c in curves.curves:
            h = ax.plot(c.tau[:, j] * MS, c.omega, "o", color=KERNEL_STYLE["color"], ms=4)
            out["points"] += h
        ax.set_xlabel(f"$\\tau_{j + 1}$ ({unit})")
        ax.set_ylabel("$\\omega_c$ (rad/s)")
        return out
    a, b = free[:2]
    X, Y, U, V = [], [], [], []
    for c in curves.curves:
        x, y = c.tau[:, a] * MS, c.tau[:, b] * MS
        for s, e in _runs(c.kernel):
            out["kernel"] += ax.plot(x[max(s - 1, 0):e], y[max(s - 1, 0):e], **KERNEL_STYLE)
        for s, e in _runs(~c.kernel):
            out["offspring"] += ax.plot(x[max(s - 1, 0):e + 1], y[max(s - 1, 0):e + 1], **OFFSPRING_STYLE)
        if arrows and len(c) >= 3:
            ok = ~c.degenerate
            idx = np.flatnonzero(ok)
            if idx.size:
                pick = idx[np.linspace(0, idx.size - 1, arrows_per_curve + 2)[1:-1].round().astype(int)]
                g = np.stack([c.sensitivity[pick, a].real, c.sensitivity[pick, b].real], axis=1)
                g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
                X.append(x[pick]); Y.append(y[pick]); U.append(g[:, 0]); V.append(g[:, 1])
    if X:
        wa, wb = curves.window[a], curves.window[b]
        span = max((wa[1] - wa[0]), (wb[1] - wb[0])) * MS
        X, Y, U, V = (np.concatenate(v) for v in (X, Y, U, V))
        out["arrows"] = ax.quiver(X, Y, U * arrow_length * span, V * arrow_length * span, angles="xy",
                                  scale_units="xy", scale=1.0, width=0.004, color="k", zorder=5)
    wa, wb = curves.window[a], curves.window[b]
    ax.set_xlim(wa[0] * MS, wa[1] * MS)
    ax.set_ylim(wb[0] * MS, wb[1] * MS)
    ax.set_xlabel(f"$\\tau_{a + 1}$ ({unit})")
    ax.set_ylabel(f"$\\tau_{b + 1}$ ({unit})")
    if title is None and legend:
        title = f"{system_title(curves.system)}: CTCR crossing curves ({len(curves.curves)})"
    if title:
        ax.set_title(title, fontsize=10)
    if legend:
        from matplotlib.lines import Line2D
        hs = [Line2D([], [], **KERNEL_STYLE, label="kernel (solid)"),
              Line2D([], [], **OFFSPRING_STYLE, label="offspring (dashed)")]
        if out["arrows"] is not None:
            hs.append(Line2D([], [], color="k", marker=r"$\rightarrow$", ls="", ms=10, label="RT: toward NU + 2"))
        out["legend"] = ax.legend(handles=hs, loc="upper right", fontsize=8, framealpha=0.9)
    return out


def plot_stability_map(smap, ax=None, *, points=None, labels=None, arrows: bool = True, show_nu: bool = False,
                       legend: bool = True, title: str | None = None):
    """Fig. 3: the stable pockets (NU = 0) shaded, kernel and offspring curves drawn distinctly,
    root-tendency arrows across the curves, and chosen delay points (e.g. T1, T2) marked; axes in ms.

    ``points``: delay points (seconds; pairs of the free delays, or full m-vectors) to mark, with
    ``labels``. ``show_nu``: also colour every region by its NU.
    """
    from .units import delay_unit

    ax = _axes(ax)
    MS, unit = delay_unit(smap.tau1, smap.tau2)
    t1, t2 = smap.tau1 * MS, smap.tau2 * MS
    out = {"ax": ax}
    if show_nu:
        out["nu"] = ax.pcolormesh(t1, t2, smap.nu.T, shading="nearest", cmap="Greys", alpha=0.35, zorder=1)
    stable = smap.stable.astype(float)
    if stable.shape[0] >= 2 and stable.shape[1] >= 2 and np.any(stable):
        out["pockets"] = ax.contourf(t1, t2, stable.T, levels=[0.5, 1.5], colors=[POCKET_COLOR], zorder=2)
    else:
        out["pockets"] = None
    # a neutral map that is not strongly stable: no NU was counted; hatch the whole grid, and mark in
    # red the points whose nominal c_D >= 0 (infinitely many roots in Re s >= 0 at those delays)
    out["not_strongly_stable"] = None
    if getattr(smap, "strongly_stable", None) is False:
        unknown = np.ones((t1.size, t2.size))
        mark = smap.nu_infinite_nominal if smap.nu_infinite_nominal is not None else smap.nu_infinite
        inf = np.asarray(mark, dtype=float) if mark is not None else np.zeros_like(unknown)
        if unknown.shape[0] >= 2 and unknown.shape[1] >= 2:
            out["not_strongly_stable"] = ax.contourf(t1, t2, unknown.T, levels=[0.5, 1.5], colors="none",
                                                     hatches=["//"], zorder=2)
            if np.any(inf):
                out["nu_infinite"] = ax.contourf(t1, t2, inf.T, levels=[0.5, 1.5], colors=[UNSTABLE_INF_COLOR],
                                                 alpha=0.3, zorder=2)
    cur = plot_crossing_curves(smap.curves, ax=ax, arrows=arrows, legend=False, scale=MS)
    out.update({k: cur[k] for k in ("kernel", "offspring", "arrows")})
    out["marks"] = []
    if points is not None:
        a, b = (j - 1 for j in smap.axes)
        labels = list(labels) if labels is not None else [None] * len(points)
        for p, lab in zip(points, labels):
            p = np.asarray(p, dtype=np.float64).reshape(-1)
            x, y = (p[a], p[b]) if p.size > 2 else (p[0], p[1])
            h = ax.plot(x * MS, y * MS, marker="*", ms=12, color="gold", mec="k", ls="", zorder=6,
                        label=f"chosen point {lab}" if lab else "chosen point")
            out["marks"] += h
            if lab:
                out["marks"].append(ax.annotate(lab, (x * MS, y * MS), xytext=(6, 6), textcoords="offset points",
                                                fontsize=10, weight="bold", zorder=7))
    ax.set_xlim(t1.min(), t1.max() if t1.max() > t1.min() else t1.min() + 1)
    ax.set_ylim(t2.min(), t2.max() if t2.max() > t2.min() else t2.min() + 1)
    a, b = smap.axes
    ax.set_xlabel(f"$\\tau_{a}$ ({unit})")
    ax.set_ylabel(f"$\\tau_{b}$ ({unit})")
    if title is None:
        title = "CTCR stability map: shaded = stable (NU = 0)"
        if getattr(smap, "strongly_stable", None) is False:
            title = "neutral system, not strongly stable: NU not counted (hatched)"
        if smap.fixed:
            title += "  (" + ", ".join(f"$\\tau_{j}$ = {v * MS:g} {unit}" for j, v in sorted(smap.fixed.items())) + ")"
    ax.set_title(title, fontsize=10)
    if legend:
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch
        hs = [Patch(color=POCKET_COLOR, label="stable pocket (NU = 0)"),
              Line2D([], [], **KERNEL_STYLE, label="kernel (solid)"),
              Line2D([], [], **OFFSPRING_STYLE, label="offspring (dashed)")]
        hs += [h for h in out["marks"] if hasattr(h, "get_marker") and not str(h.get_label()).startswith("_")]
        if out["not_strongly_stable"] is not None:
            hs.append(Patch(facecolor="none", hatch="//", label="not strongly stable: NU not counted"))
            if out.get("nu_infinite") is not None:
                hs.append(Patch(color=UNSTABLE_INF_COLOR, alpha=0.3, label="c_D >= 0: NU infinite"))
        if out["arrows"] is not None:
            hs.append(Line2D([], [], color="k", marker=r"$\rightarrow$", ls="", ms=10, label="RT: toward NU + 2"))
        out["legend"] = ax.legend(handles=hs, loc="upper right", fontsize=8, framealpha=0.9)
    return out
