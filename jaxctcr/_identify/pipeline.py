"""The componentwise identification of the paper's Section I.A, experiment by experiment.

Order (each step uses what the earlier ones found): the geometry (M, m, l, n, r, g, measured);
stall -> alpha; emf -> R, K_e, so K_t = alpha R r / n and beta = K_t K_e n^2 / (R r^2); steps ->
k = b + beta (so b); ramp -> b_0 (eq. (9)); swing -> c, c_0 (eqs. (13)-(14) and the fitted
simulation); impulse (optional) -> the validation of Fig. 2. Standard errors are propagated to
first order, the experiments taken as independent.
"""

from __future__ import annotations

import math
import os
import os as _os
from typing import TYPE_CHECKING, Mapping, Sequence, Union

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

#: a recording: a CSV path or a {column: array} mapping
Recording = Union[str, _os.PathLike, Mapping]

import numpy as np

from .._examples.rig import RigParams
from .cart import combine_steps, fit_ramp, fit_step
from .errors import IdentificationError
from .estimate import Estimate, measured
from .impulse import validate_impulse
from .motor import fit_emf, fit_stall
from .recordings import read_geometry, read_recording
from .result import PAPER_Q, PAPER_R, UNITS, IdentificationResult
from .swing import fit_swing


def _rel(*pairs):
    return math.sqrt(sum((se / v) ** 2 for v, se in pairs))


def _name(src, fallback):
    return os.fspath(src) if isinstance(src, (str, os.PathLike)) else fallback


def _lqr_weights(lqr_Q, lqr_R):
    """The LQR weights of the redesign: eq. (17)'s by default, else checked."""
    Q = PAPER_Q if lqr_Q is None else np.asarray(lqr_Q, dtype=np.float64)
    R_w = PAPER_R if lqr_R is None else float(lqr_R)
    if Q.shape != (4, 4) or not np.all(np.isfinite(Q)) or not np.allclose(Q, Q.T) or \
            np.any(np.linalg.eigvalsh(Q) < 0):
        raise IdentificationError(f"lqr_Q must be a symmetric positive semi-definite 4 x 4 matrix; got {Q.tolist()}")
    if not (math.isfinite(R_w) and R_w > 0):
        raise IdentificationError(f"lqr_R must be a positive number; got {lqr_R!r}")
    return Q, R_w


def identify(geometry: Recording, stall: Recording, emf: Recording, ramp: Recording, steps: Sequence[Recording],
             swing: Recording, impulse: Recording | None = None, *, lqr_Q: ArrayLike | None = None,
             lqr_R: float | None = None) -> IdentificationResult:
    """Identify the cart-pendulum rig from its recordings (Section I.A of the CTCR paper).

    Arguments:
        geometry: a JSON path or a mapping {"M": kg, "m": kg, "l": m, "n": gear ratio, "r": m, "g": m/s^2}.
        stall, emf, ramp, swing, impulse: each a CSV path or a {column: array} mapping (columns:
            stall t, V, F; emf t, V, I, x; ramp t, V, x; swing t, theta; impulse t, V, x, theta).
        steps: a sequence of recordings (t, V, x), one voltage step each.
        lqr_Q, lqr_R: the LQR weights (default eq. (17): diag(4500, 3000, 30, 30) and 1).

    Returns an :class:`IdentificationResult`. Raises :class:`IdentificationError` (a ValueError)
    naming the file at fault for a recording or geometry that cannot be identified from. A fit that
    did not converge, or a parameter whose standard error is at least its size, is marked in the
    result (``status``, ``problems``, ``confident`` False), never given as a confident number.
    """
    geo = read_geometry(geometry)
    if isinstance(steps, (str, os.PathLike)) or hasattr(steps, "keys"):
        steps = [steps]
    if not steps:
        raise IdentificationError("steps: give at least one step recording")
    recs = {"stall": read_recording(stall, "stall"), "emf": read_recording(emf, "emf"),
            "ramp": read_recording(ramp, "ramp"), "swing": read_recording(swing, "swing")}
    step_recs = [read_recording(s, "steps", name=f"steps recording {i + 1}") for i, s in enumerate(steps)]
    imp = read_recording(impulse, "impulse") if impulse is not None else None
    Q, R_w = _lqr_weights(lqr_Q, lqr_R)

    M, n, r = geo["M"], geo["n"], geo["r"]
    problems = []
    est = {k: measured(geo[k], UNITS[k]) for k in ("M", "m", "l", "n", "r", "g")}

    st = fit_stall(recs["stall"])
    alpha, s_alpha = st["alpha"], st["alpha_se"]
    em = fit_emf(recs["emf"], n, r)
    R, K_e = em["R"], em["K_e"]
    if not K_e > 0:
        raise IdentificationError(f"{recs['emf'].name}: the current does not fall with the cart's speed (K_e = "
                                  f"{K_e:.3g} Vs); check the sign of x against V")
    K_t = alpha * R * r / n
    beta = alpha * K_e * n / r
    s_beta = beta * _rel((alpha, s_alpha), (K_e, em["K_e_se"]))
    est["R"] = Estimate(R, em["R_se"], UNITS["R"], "eq. (10) regression (emf)")
    est["K_e"] = Estimate(K_e, em["K_e_se"], UNITS["K_e"], "eq. (10) regression (emf)")
    est["K_t"] = Estimate(K_t, K_t * _rel((alpha, s_alpha), (R, em["R_se"])), UNITS["K_t"],
                          "alpha R r / n (stall, emf)")

    fits = [fit_step(s, M) for s in step_recs]
    for s, f in zip(step_recs, fits):
        if not f["converged"]:
            problems.append(f"{s.name}: the step-response fit did not converge")
    tau = float(np.mean([f["tau"] for f in fits]))
    k_tau = M / tau
    several = len({round(abs(f["V"]), 6) for f in fits}) >= 2
    comb = combine_steps(fits, alpha, s_alpha) if several else None
    rp = fit_ramp(recs["ramp"], alpha, comb["k"] if comb else k_tau, M)
    if not rp["converged"]:
        problems.append(f"{recs['ramp'].name}: the breakaway fit did not converge")
    b0 = rp["b_0"]
    s_b0 = math.hypot(abs(rp["V_b"]) * s_alpha, alpha * rp["V_b_se"])
    if comb is not None:
        k, s_k = comb["k"], comb["k_se"]
        k_method = "regression of the steps' steady velocities"
    else:
        f = fits[0]
        k = (alpha * abs(f["V"]) - b0) / abs(f["v_ss"])
        s_k = math.hypot(abs(f["V"]) * s_alpha, s_b0) / abs(f["v_ss"])
        k_method = "the step's steady velocity with the ramp's b_0"
    b = k - beta
    est["b"] = Estimate(b, math.hypot(s_k, s_beta), UNITS["b"], f"b + beta from {k_method}, less beta",
                        "ok" if all(f["converged"] for f in fits) else "not-converged")
    est["b_0"] = Estimate(b0, s_b0, UNITS["b_0"], "eq. (9) at the fitted breakaway (ramp)",
                          "ok" if rp["converged"] else "not-converged")

    sw = fit_swing(recs["swing"], geo["m"], geo["l"], geo["g"])
    sw_status = "ok" if sw["converged"] else "not-converged"
    if not sw["converged"]:
        problems.append(f"{recs['swing'].name}: the swing fit did not converge (RMS residual "
                        f"{sw['rms']:.3g} rad, {sw['rms'] / sw['quantum']:.1f} encoder counts)")
    est["c"] = Estimate(sw["c"], sw["c_se"], UNITS["c"], "simulated swing fitted to the recorded one", sw_status)
    est["c_0"] = Estimate(sw["c_0"], sw["c_0_se"], UNITS["c_0"], "simulated swing fitted to the recorded one",
                          sw_status)
    for k_, e in est.items():
        if e.status == "uncertain":
            problems.append(f"{k_}: standard error {e.stderr:.3g} is not below the value {e.value:.3g} {e.unit}")

    experiments = {
        "stall": {"alpha_N_per_V": alpha, "alpha_se": s_alpha, "offset_N": st["offset"], "rms_N": st["rms"],
                  "samples": st["n"]},
        "emf": {"R_ohm": R, "K_e_Vs": K_e, "offset_A": em["offset"], "rms_A": em["rms"], "samples": em["n"],
                "beta_Ns_per_m": beta},
        "steps": {"volts": [f["V"] for f in fits], "v_ss_m_per_s": [f["v_ss"] for f in fits],
                  "tau_s": [f["tau"] for f in fits], "rms_m": [f["rms"] for f in fits],
                  "b_plus_beta_Ns_per_m": k, "b_plus_beta_from_tau": k_tau,
                  "b_0_from_steps_N": comb["b_0"] if comb else None,
                  "b_0_from_steps_se": comb["b_0_se"] if comb else None},
        "ramp": {"t_breakaway_s": rp["t_b"], "V_breakaway": rp["V_b"], "b_0_at_first_count_N": rp["b_0_first_count"],
                 "rms_m": rp["rms"], "samples": rp["n"]},
        "swing": {"omega_d_rad_per_s": sw["omega_d"], "omega_n_rad_per_s": sw["omega_n"], "zeta": sw["zeta"],
                  "c_envelope": sw["c_envelope"], "c_0_envelope": sw["c_0_envelope"], "rms_rad": sw["rms"],
                  "encoder_count_rad": sw["quantum"], "samples": sw["n"], "half_swings": sw["half_swings"],
                  "evaluations": sw["nfev"]},
    }
    plots = {"stall": st["fit"], "emf": em["fit"], "ramp": rp["fit"], "steps": [f["fit"] for f in fits],
             "swing": sw["fit"]}
    params = RigParams(**{k_: e.value for k_, e in est.items()})
    validation = None
    if imp is not None:
        v = validate_impulse(imp, params)
        plots["impulse"] = v.pop("fit")
        validation = v
    sources = {"geometry": _name(geometry, "mapping"), "stall": recs["stall"].name, "emf": recs["emf"].name,
               "ramp": recs["ramp"].name, "steps": [s.name for s in step_recs], "swing": recs["swing"].name}
    if imp is not None:
        sources["impulse"] = imp.name
    return IdentificationResult(est, experiments, validation, Q, R_w, tuple(problems), sources, plots)
