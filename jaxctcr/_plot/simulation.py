"""Figures of a :class:`~jaxctcr.SimulationResult`, in the manner of the paper's Figs. 4-7.

Figures only: nothing here computes a result (units are converted for display: cm, mm,
degrees). Every function takes ``ax=`` (or ``fig=``) and returns its handles.

* :func:`plot_tracking`: desired (blue), actual (red) and tracking error (green) of the cart,
  Figs. 4a / 5a.
* :func:`plot_angle`: the pendulum angle during tracking, Figs. 4b / 5b.
* :func:`plot_disturbance`: angle and tracking error around one disturbance, Figs. 6 / 7.
* :func:`plot_simulation`: all of them on one figure (what ``SimulationResult.plot()`` draws).
"""

from __future__ import annotations

import numpy as np

__all__ = ["plot_tracking", "plot_angle", "plot_disturbance", "plot_simulation"]


def _single(result):
    if result.batch_shape:
        raise ValueError(f"a batched result ({result.batch_shape} pairs): pick one with result[i] first")
    return result


def _title(result) -> str:
    t1, t2 = (float(v) * 1e3 for v in result.taus)
    model = result.settings.get("model", "nonlinear")
    ctrl = result.settings.get("controller", "digital")
    return f"tau1 = {t1:g} ms, tau2 = {t2:g} ms ({model} model, {ctrl} controller)"


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots()
    return ax


def plot_tracking(result, ax=None, *, error_scale: float = 10.0):
    """Figs. 4a/5a: x_d (blue), x (red), and the tracking error x_d - x (green), in cm.

    The error is drawn magnified ``error_scale`` times (labelled) so that it reads on the same
    axes, as in the paper. Returns ``{"ax", "desired", "actual", "error"}``.
    """
    r = _single(result)
    ax = _axes(ax)
    desired, = ax.plot(r.t, r.x_d * 100, color="tab:blue", lw=1.2, label="desired $x_d$")
    actual, = ax.plot(r.t, r.x * 100, color="tab:red", lw=1.0, label="actual $x$")
    label = "error $x_d - x$" + (f" (x{error_scale:g})" if error_scale != 1 else "")
    error, = ax.plot(r.t, r.tracking_error * 100 * error_scale, color="tab:green", lw=0.8, label=label)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cart position (cm)")
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, alpha=0.3)
    return {"ax": ax, "desired": desired, "actual": actual, "error": error}


def plot_angle(result, ax=None):
    """Figs. 4b/5b: theta (degrees) during tracking, with +-2 encoder counts shaded.

    Returns ``{"ax", "angle", "band"}`` (band None with exact sensors)."""
    r = _single(result)
    ax = _axes(ax)
    angle, = ax.plot(r.t, np.rad2deg(r.theta), color="tab:red", lw=0.8, label=r"$\theta$")
    band = None
    res = float(r.settings.get("theta_resolution") or 0.0)
    if res > 0:
        band = ax.axhspan(-2 * np.rad2deg(res), 2 * np.rad2deg(res), color="0.85", zorder=0,
                          label="$\\pm$2 encoder counts")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$\theta$ (deg)")
    ax.legend(loc="upper right", fontsize="small")
    ax.grid(True, alpha=0.3)
    return {"ax": ax, "angle": angle, "band": band}


def plot_disturbance(result, which: int = -1, *, axes=None, fig=None, window=(-1.0, 4.0)):
    """Figs. 6/7: the angle (left) and the tracking error (right) around one disturbance.

    Arguments:
        which: index into ``result.disturbances`` (the last by default).
        axes: two axes (angle, error); else new ones on ``fig`` (or a new figure).
        window: seconds before and after the disturbance.

    Returns ``{"fig", "axes", "angle", "error", "marks"}``.
    """
    r = _single(result)
    dists = r.disturbances
    if not dists:
        raise ValueError("this run has no disturbance; simulate with disturbances=[...] first")
    d = dists[which]
    if axes is None:
        import matplotlib.pyplot as plt

        if fig is None:
            fig = plt.figure(figsize=(9, 3.2))
        axes = fig.subplots(1, 2)
    else:
        fig = axes[0].figure
    lo, hi = d.time + window[0], d.time + window[1]
    sel = (r.t >= lo) & (r.t <= hi)
    kind = "1st type (motor torque)" if d.kind == "motor" else "2nd type (pendulum force)"
    angle, = axes[0].plot(r.t[sel], np.rad2deg(r.theta[sel]), color="tab:red", lw=0.9)
    axes[0].set_ylabel(r"$\theta$ (deg)")
    error, = axes[1].plot(r.t[sel], r.tracking_error[sel] * 1e3, color="tab:green", lw=0.9)
    axes[1].set_ylabel("tracking error $x_d - x$ (mm)")
    marks = []
    for ax in axes:
        marks.append(ax.axvline(d.time, color="0.4", ls=":", lw=1))
        ax.set_xlabel("t (s)")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"{kind}, {d.size:g} N s at {d.time:g} s", fontsize="small")
    return {"fig": fig, "axes": axes, "angle": angle, "error": error, "marks": marks}


def plot_simulation(result, fig=None, *, window=(-1.0, 4.0)):
    """Tracking (Figs. 4a/5a) and angle (4b/5b), then one row per disturbance (Figs. 6/7).

    Returns ``{"fig", "tracking", "angle", "disturbances"}`` with the handles of each part.
    """
    r = _single(result)
    import matplotlib.pyplot as plt

    n_dist = len(r.disturbances)
    rows = 2 + n_dist
    if fig is None:
        fig = plt.figure(figsize=(10, 2.9 * rows), constrained_layout=True)
    grid = fig.add_gridspec(rows, 2)
    tracking = plot_tracking(r, ax=fig.add_subplot(grid[0, :]))
    angle = plot_angle(r, ax=fig.add_subplot(grid[1, :]))
    dist = []
    for i in range(n_dist):
        axes = [fig.add_subplot(grid[2 + i, 0]), fig.add_subplot(grid[2 + i, 1])]
        dist.append(plot_disturbance(r, i, axes=axes, window=window))
    fig.suptitle(_title(r), fontsize="medium")
    return {"fig": fig, "tracking": tracking, "angle": angle, "disturbances": dist}
