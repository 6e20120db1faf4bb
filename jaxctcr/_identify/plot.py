"""The identification's figure: the paper's Fig. 2 for the identified rig (recorded vs simulated
impulse response, theta and x) and one panel per experiment, data and fit. Plots only: every
number comes from the :class:`IdentificationResult`."""

from __future__ import annotations

import math

import numpy as np

REC = dict(color="tab:blue", lw=1.0, label="recorded")
FIT = dict(color="tab:red", lw=1.0, ls="--", label="identified model")


def plot_identification(result, fig=None):
    import matplotlib.pyplot as plt

    f = result.fits
    has_imp = "impulse" in f
    rows = 4 if has_imp else 3
    if fig is None:
        fig = plt.figure(figsize=(11, 2.6 * rows), layout="constrained")
    gs = fig.add_gridspec(rows, 2)
    row = 0
    axes = {}
    if has_imp:
        d = f["impulse"]
        v = result.validation
        ax = axes["impulse_theta"] = fig.add_subplot(gs[0, 0])
        ax.plot(d["t"], np.degrees(d["theta"] - math.pi), **REC)
        ax.plot(d["t"], np.degrees(d["theta_sim"] - math.pi), **FIT)
        ax.set(xlabel="t (s)", ylabel="theta - pi (deg)",
               title=f"Fig. 2: impulse response, theta (RMS error {math.degrees(v['rms_theta_rad']):.3f} deg)")
        ax.legend(loc="upper right", fontsize=8)
        ax = axes["impulse_x"] = fig.add_subplot(gs[0, 1])
        ax.plot(d["t"], 1e3 * d["x"], **REC)
        ax.plot(d["t"], 1e3 * d["x_sim"], **FIT)
        ax.set(xlabel="t (s)", ylabel="x (mm)", title=f"impulse response, x (RMS error {1e3 * v['rms_x_m']:.3f} mm)")
        row = 1
    est = result.estimates
    d = f["stall"]
    ax = axes["stall"] = fig.add_subplot(gs[row, 0])
    ax.plot(d["V"], d["F"], ".", ms=1.5, color="tab:blue", label="recorded")
    o = np.argsort(d["V"])
    ax.plot(d["V"][o], d["F_fit"][o], **{**FIT, "ls": "-"})
    ax.set(xlabel="V (V)", ylabel="F (N)", title="stall (i): F = alpha V")
    d = f["emf"]
    ax = axes["emf"] = fig.add_subplot(gs[row, 1])
    ax.plot(d["t"], d["I"], **REC)
    ax.plot(d["t"], d["I_fit"], **FIT)
    ax.set(xlabel="t (s)", ylabel="I, filtered (A)",
           title=f"emf (ii), eq. (10): R = {est['R'].value:.4g} Ohm, K_e = {est['K_e'].value:.4g} Vs")
    d = f["ramp"]
    ax = axes["ramp"] = fig.add_subplot(gs[row + 1, 0])
    ax.plot(d["t"], 1e3 * d["x"], **REC)
    ax.plot(d["t"], 1e3 * d["x_fit"], **FIT)
    ax.axvline(d["t_b"], color="0.5", lw=0.8, ls=":")
    ax.set(xlabel="t (s)", ylabel="x (mm)", title=f"ramp, eq. (9): breakaway, b_0 = {est['b_0'].value:.4g} N",
           xlim=(d["t_b"] - 0.3 * (d["t"][-1] - d["t_b"]), d["t"][-1]))
    ax = axes["steps"] = fig.add_subplot(gs[row + 1, 1])
    for i, d in enumerate(f["steps"]):
        ax.plot(d["t"], 1e3 * d["x"], **{**REC, "label": "recorded" if i == 0 else None})
        ax.plot(d["t"], 1e3 * d["x_fit"], **{**FIT, "label": "fit" if i == 0 else None})
    ax.set(xlabel="t (s)", ylabel="x (mm)", title=f"steps (iii): b = {est['b'].value:.4g} Ns/m")
    d = f["swing"]
    ax = axes["swing"] = fig.add_subplot(gs[row + 2, :])
    ax.plot(d["t"], np.degrees(d["theta"]), **REC)
    ax.plot(d["t"], np.degrees(d["theta_fit"]), **{**FIT, "label": "fitted simulation"})
    ax.set(xlabel="t (s)", ylabel="theta - pi (deg)",
           title=f"swing, eqs. (13)-(14): c = {est['c'].value:.3g} Nms/rad, c_0 = {est['c_0'].value:.3g} Nm")
    ax.legend(loc="upper right", fontsize=8)
    if not result.confident:
        fig.suptitle("NOT CONFIDENT: " + "; ".join(result.problems)[:160], color="tab:red", fontsize=9)
    fig.axes_by_name = axes
    return fig
