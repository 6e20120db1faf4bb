"""Figures for maps. Plot functions take ``ax=``, return their handles, and never compute."""

from __future__ import annotations

import numpy as np

MS = 1e3  # delays are seconds everywhere; plots label milliseconds


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    return ax


def _axis_labels(ax, dmap):
    a0, a1 = dmap.axes
    ax.set_xlabel(rf"$\tau_{a0}$ (ms)")
    ax.set_ylabel(rf"$\tau_{a1}$ (ms)")
    if dmap.fixed:
        fixed = ", ".join(rf"$\tau_{k}$ = {v * MS:g} ms" for k, v in sorted(dmap.fixed.items()))
        ax.set_title(fixed, fontsize=9)


def mark_points(ax, points, labels=None, **kwargs):
    """Mark delay points (seconds, (x, y) pairs) with labels, e.g. the paper's T1 and T2."""
    handles = []
    style = dict(marker="o", color="k", ms=5, ls="none")
    style.update(kwargs)
    for i, p in enumerate(points or []):
        (h,) = ax.plot(p[0] * MS, p[1] * MS, **style)
        handles.append(h)
        if labels is not None:
            ax.annotate(labels[i], (p[0] * MS, p[1] * MS), xytext=(4, 4), textcoords="offset points")
    return handles


def plot_dominant_map(dmap, ax=None, quantity: str = "gamma", points=None, labels=None,
                      cmap: str = "viridis"):
    """Heatmap of gamma = -1/Re(s_dom) (s) or of Re(s_dom), unstable points grey, the stability
    boundary Re(s_dom) = 0 drawn over it, and points that could not be certified hatched red
    ("unknown": never shown as a value). Axis 0 of the map runs along x."""
    import matplotlib.colors as mcolors

    if quantity not in ("gamma", "re"):
        raise ValueError(f"quantity must be 'gamma' or 're'; got {quantity!r}")
    ax = _axes(ax)
    x, y = dmap.tau1 * MS, dmap.tau2 * MS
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
    if est_mode:
        n_est = int(np.count_nonzero(bad & np.isfinite(re)))
        ax.set_title(f"fast mode: {n_est} of {bad.size} points are uncertified estimates", fontsize=9)
        bad = bad & ~np.isfinite(re)            # only the points with no estimate at all
    if bad.any():
        bi, bj = np.nonzero(bad)
        unknown = ax.scatter(x[bi], y[bj], marker="x", s=12 if bad.sum() < 2000 else 2, color="tab:red",
                             linewidths=0.8, label=f"unknown (not certified): {int(bad.sum())}")
        ax.legend(loc="upper right", fontsize=8)
    marks = mark_points(ax, points, labels)
    _axis_labels(ax, dmap)
    return {"ax": ax, "mesh": mesh, "contour": cont, "colorbar": cbar, "points": marks, "unknown": unknown}
