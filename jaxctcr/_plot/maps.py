"""Figures for maps. Plot functions take ``ax=``, return their handles, and never compute."""

from __future__ import annotations

import numpy as np

from .units import MS, delay_unit, system_title  # noqa: F401  (MS: delays are seconds, plots label ms)

UNREACHABLE_STYLE = dict(facecolor="0.55", alpha=0.45, hatch="\\\\", edgecolor="0.3", lw=0, zorder=3)


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    return ax


def _axis_labels(ax, dmap, unit="ms", scale=MS):
    a0, a1 = dmap.axes
    ax.set_xlabel(rf"$\tau_{a0}$ ({unit})")
    ax.set_ylabel(rf"$\tau_{a1}$ ({unit})")
    if dmap.fixed:
        return ", ".join(rf"$\tau_{k}$ = {v * scale:g} {unit}" for k, v in sorted(dmap.fixed.items()))
    return ""


def mark_points(ax, points, labels=None, scale=MS, **kwargs):
    """Mark delay points (seconds, (x, y) pairs) with labels, e.g. the paper's T1 and T2."""
    handles = []
    style = dict(marker="o", color="k", ms=5, ls="none")
    style.update(kwargs)
    for i, p in enumerate(points or []):
        (h,) = ax.plot(p[0] * scale, p[1] * scale, **style)
        handles.append(h)
        if labels is not None:
            ax.annotate(labels[i], (p[0] * scale, p[1] * scale), xytext=(4, 4), textcoords="offset points")
    return handles


def shade_unreachable(ax, inherent, xlim, ylim, scale=MS, unit="ms"):
    """Shade the delays below the inherent ones, ``tau1 < T1 or tau2 < T2`` (seconds): delays can
    only be added to a loop, so those points are unreachable. Returns the patches."""
    from matplotlib.patches import Rectangle

    t1, t2 = (float(v) * scale for v in inherent)
    (x0, x1), (y0, y1) = xlim, ylim
    out = []
    label = f"unreachable: below the inherent delays ({t1:g}, {t2:g}) {unit}"
    if t1 > x0:
        out.append(ax.add_patch(Rectangle((x0, y0), min(t1, x1) - x0, y1 - y0, label=label, **UNREACHABLE_STYLE)))
        label = "_nolegend_"
    if t2 > y0:
        lo = max(min(t1, x1), x0)
        if x1 > lo:
            out.append(ax.add_patch(Rectangle((lo, y0), x1 - lo, min(t2, y1) - y0, label=label, **UNREACHABLE_STYLE)))
    return out


def map_legend(ax, handles, curves: bool = False, arrows: bool = False):
    """The legend of a map figure: stable (the colour scale), unstable (grey), unknown, the marked
    points, unreachable delays, and (``curves``) the CTCR kernel (solid) / offspring (dashed) curves
    with (``arrows``) their root-tendency arrows. Returns the legend."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    cmap = handles["mesh"].get_cmap() if handles.get("mesh") is not None else None
    hs = [Patch(color=cmap(0.6) if cmap is not None else "C0", label="stable (colour scale)"),
          Patch(color="0.85", label="unstable or no value (grey)")]
    if handles.get("contour") is not None:
        hs.append(Line2D([], [], color="k", lw=1.0, label=r"Re$(s_\mathrm{dom})$ = 0"))
    if handles.get("unknown") is not None:
        hs.append(handles["unknown"])
    for h in handles.get("unreachable") or []:
        if not str(h.get_label()).startswith("_"):
            hs.append(h)
    for h in handles.get("points") or []:
        if not str(h.get_label()).startswith("_"):
            hs.append(h)
    if curves:
        from .ctcr import KERNEL_STYLE, OFFSPRING_STYLE
        hs += [Line2D([], [], **KERNEL_STYLE, label="kernel curve (solid)"),
               Line2D([], [], **OFFSPRING_STYLE, label="offspring curve (dashed)")]
        if arrows:
            hs.append(Line2D([], [], color="k", marker=r"$\rightarrow$", ls="", ms=10, label="RT: toward NU + 2"))
    legend = ax.legend(handles=hs, loc="upper right", fontsize=7, framealpha=0.85)
    handles["legend"] = legend
    return legend


def plot_dominant_map(dmap, ax=None, quantity: str = "gamma", points=None, labels=None,
                      cmap: str = "viridis", inherent=None, title: str | None = None):
    """Heatmap of gamma = -1/Re(s_dom) (s) or of Re(s_dom) (1/s), unstable points grey, the stability
    boundary Re(s_dom) = 0 drawn over it, and points that could not be certified hatched red
    ("unknown": never shown as a value). Axis 0 of the map runs along x, in ms for windows under
    1 s and in s otherwise. ``points`` (seconds, with ``labels``) are marked; ``inherent = (T1, T2)``
    (seconds) shades the unreachable delays below them. A title (the system, what is shown) and
    a legend make the figure stand alone; ``title`` replaces the first line of the title."""
    import matplotlib.colors as mcolors

    if quantity not in ("gamma", "re"):
        raise ValueError(f"quantity must be 'gamma' or 're'; got {quantity!r}")
    ax = _axes(ax)
    scale, unit = delay_unit(dmap.tau1, dmap.tau2)
    x, y = dmap.tau1 * scale, dmap.tau2 * scale
    verified = np.asarray(dmap.verified, dtype=bool)
    # a fast-mode map certifies nothing but the robust path's points: its estimates are drawn,
    # and labelled as such everywhere (colour bar, legend); elsewhere an unknown point is never a value
    est_mode = (getattr(dmap, "settings", None) or {}).get("mode") == "fast" and dmap.estimate is not None
    rm = np.where(verified, dmap.rightmost, dmap.estimate) if est_mode else dmap.rightmost
    re = rm.real
    gamma = dmap.gamma
    if est_mode:
        with np.errstate(invalid="ignore", divide="ignore"):
            gamma = np.where(verified, gamma, np.where(re < 0, -1.0 / np.where(re < 0, re, -1.0),
                                                       np.where(np.isfinite(re), np.inf, np.nan)))
    if quantity == "gamma":
        data = np.ma.masked_invalid(np.where(np.isfinite(gamma), gamma, np.nan))
        finite = data.compressed()
        # near the stability boundary gamma -> inf: clip the colour range at the 98th percentile
        top = np.percentile(finite, 98) if finite.size else 1.0
        norm = (mcolors.LogNorm(vmin=max(finite.min(), 1e-3), vmax=max(top, finite.min() * 1.01))
                if finite.size and finite.max() > finite.min() else None)
        label = r"dominant time constant $\gamma$ (s)"
    else:
        data = np.ma.masked_where(~np.isfinite(re) | (re >= 0), re)
        norm = None
        label = r"Re$(s_\mathrm{dom})$ (1/s)"
    import matplotlib
    cm = matplotlib.colormaps[cmap].with_extremes(bad="0.85")
    if x.size > 1 and y.size > 1:
        mesh = ax.pcolormesh(x, y, data.T, shading="nearest", cmap=cm, norm=norm)
        fin = re[np.isfinite(re)]
        cont = ax.contour(x, y, re.T, levels=[0.0], colors="k", linewidths=1.0) \
            if fin.size and fin.min() < 0 < fin.max() else None
    else:
        mesh = ax.scatter(np.repeat(x, y.size), np.tile(y, x.size), c=data.ravel(), cmap=cm, norm=norm)
        cont = None
    if est_mode:
        label = "estimate, not certified (fast mode): " + label
    cbar = ax.figure.colorbar(mesh, ax=ax, label=label, extend="max" if quantity == "gamma" else "neither")
    unknown = None
    bad = ~verified
    notes = []
    if est_mode:
        n_est = int(np.count_nonzero(bad & np.isfinite(re)))
        notes.append(f"fast mode: {n_est} of {bad.size} points are uncertified estimates")
        bad = bad & ~np.isfinite(re)            # only the points with no estimate at all
    if bad.any():
        bi, bj = np.nonzero(bad)
        unknown = ax.scatter(x[bi], y[bj], marker="x", s=12 if bad.sum() < 2000 else 2, color="tab:red",
                             linewidths=0.8, label=f"unknown (not certified): {int(bad.sum())}")
    unreachable = []
    if inherent is not None and any(float(v) > 0 for v in inherent):
        pad = lambda v: (v.min() - 0.5 * (v[1] - v[0]), v.max() + 0.5 * (v[1] - v[0])) if v.size > 1 \
            else (v.min() - 0.5, v.max() + 0.5)            # noqa: E731
        xlim, ylim = ax.get_xlim(), ax.get_ylim()
        unreachable = shade_unreachable(ax, inherent, (min(xlim[0], pad(x)[0]), max(xlim[1], pad(x)[1])),
                                        (min(ylim[0], pad(y)[0]), max(ylim[1], pad(y)[1])), scale, unit)
        ax.set_xlim(xlim)
        ax.set_ylim(ylim)
    if points is not None:
        labels = list(labels) if labels is not None else [None] * len(points)
        marks = []
        for p, lab in zip(points, labels):
            marks += mark_points(ax, [p], None if lab is None else [lab], scale=scale, marker="*", ms=11,
                                 color="gold", markeredgecolor="k", zorder=6,
                                 label=f"chosen point {lab}" if lab else "chosen point")
    else:
        marks = []
    fixed = _axis_labels(ax, dmap, unit, scale)
    what = (r"dominant time constant $\gamma$" if quantity == "gamma" else r"rightmost root Re$(s_\mathrm{dom})$")
    head = title if title is not None else f"{system_title(dmap.system)}: {what}"
    sub = "; ".join(v for v in [fixed, *notes] if v)
    ax.set_title(head + ("\n" + sub if sub else ""), fontsize=9)
    handles = {"ax": ax, "mesh": mesh, "contour": cont, "colorbar": cbar, "points": marks, "unknown": unknown,
               "unreachable": unreachable, "scale": scale, "unit": unit}
    map_legend(ax, handles)
    return handles
