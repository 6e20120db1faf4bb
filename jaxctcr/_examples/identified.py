"""The rig file (``RIG.json``, ``{"kind": "identified-rig", ...}``, written by ``jaxctcr identify``)
as a system: :func:`rig_system_from_json` rebuilds the rig's two-delay system from the identified
parameters and the LQR weights of eqs. (16)-(17), so that every verb takes a rig file as its SYSTEM.

It needs only the rig model (:mod:`jaxctcr._examples.rig`) and the core; the identification that
writes the file (:mod:`jaxctcr._identify`) re-exports it."""

from __future__ import annotations

import math
import warnings

import numpy as np

from .._core.errors import JaxctcrWarning
from .._core.system import SystemFileError
from .rig import RigParams, cart_pendulum

#: The nomenclature's names, in the order the rig file lists them.
NAMES = ("M", "m", "l", "K_t", "K_e", "R", "b", "b_0", "c", "c_0", "n", "r", "g")
UNITS = {"M": "kg", "m": "kg", "l": "m", "K_t": "Nm/A", "K_e": "Vs", "R": "Ohm", "b": "Ns/m", "b_0": "N",
         "c": "Nms/rad", "c_0": "Nm", "n": "", "r": "m", "g": "m/s^2"}
KIND = "identified-rig"
FORMAT = 1
#: eq. (17): the LQR weights as printed.
PAPER_Q = np.diag([4500.0, 3000.0, 30.0, 30.0])
PAPER_R = 1.0


class IdentificationWarning(JaxctcrWarning):
    """An identified parameter that is not confident (its fit did not converge, or its standard
    error is at least its size), or a rig file built from one."""


def rig_system_from_json(obj: dict, source: str = "rig file"):
    """The rig's system (:class:`jaxctcr.CartPendulum`) from the JSON object of a rig file.

    Layout (``RIG.json``, written by ``jaxctcr identify --out`` and :meth:`IdentificationResult.to_json`)::

        {"kind": "identified-rig", "format": 1, "jaxctcr_version": "...",
         "confident": true,              # every parameter converged, stderr < |value|
         "problems": [],                 # why not, one line each
         "parameters": {"M": {"value": 1.35, "stderr": 0.0, "unit": "kg", "status": "measured",
                              "method": "measured (geometry)"},
                        "K_t": {"value": ..., "stderr": ..., "unit": "Nm/A", "status": "ok", "method": "..."},
                        ...                # all of M, m, l, K_t, K_e, R, b, b_0, c, c_0, n, r, g (SI);
                                           # status: ok | measured | uncertain | not-converged
                       },
         "lqr": {"Q": 4 x 4, "R": 1.0,    # eqs. (16)-(17)'s weights (as printed unless given)
                 "K": [K_1, K_2, K_3, K_4],   # the gain on the identified model (V = K e)
                 "zero_delay_eigenvalues": [[re, im], ...]},
         "validation": {"impulse": {"rms_theta_rad": ..., "rms_x_m": ..., ...}} or null,
         "experiments": {...},           # residuals and intermediate quantities per experiment
         "sources": {...}}               # the recordings' file names

    Only ``kind``, ``parameters`` (their ``value``) and ``lqr`` (``Q``, ``R``) define the system; ``K``
    is checked against the gain recomputed from them (a file whose K does not match is refused). A
    file with parameters that are not confident is accepted with an :class:`IdentificationWarning`.
    Raises :class:`jaxctcr.SystemFileError` (a ValueError) naming the field at fault.
    """
    def fail(what):
        raise SystemFileError(f"{source}: {what}")

    if not isinstance(obj, dict) or obj.get("kind") != KIND:
        fail(f"not an identified rig (field 'kind' must be {KIND!r})")
    params = obj.get("parameters")
    if not isinstance(params, dict):
        fail("field 'parameters' must be an object {name: {\"value\": ...}}")
    values = {}
    for k in NAMES:
        entry = params.get(k)
        v = entry.get("value") if isinstance(entry, dict) else None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            fail(f"parameters.{k}.value must be a finite number ({UNITS[k] or 'dimensionless'}); got "
                 f"{'nothing' if v is None else repr(v)[:40]}")
        values[k] = float(v)
    unknown = sorted(set(params) - set(NAMES))
    if unknown:
        fail(f"unknown parameter {unknown[0]!r}; the names are {', '.join(NAMES)}")
    lqr = obj.get("lqr", {})
    if not isinstance(lqr, dict):
        fail("field 'lqr' must be an object {\"Q\": 4 x 4, \"R\": number}")
    try:
        Q = np.asarray(lqr.get("Q", PAPER_Q), dtype=np.float64)
        R = float(lqr.get("R", PAPER_R))
    except (TypeError, ValueError):
        fail("lqr.Q must be a 4 x 4 matrix of numbers and lqr.R a number")
    if Q.shape != (4, 4) or not np.all(np.isfinite(Q)) or not (math.isfinite(R) and R > 0):
        fail("lqr.Q must be a finite 4 x 4 matrix and lqr.R a positive number")
    try:
        rig = cart_pendulum(RigParams(**values), Q, R)
    except ValueError as exc:
        fail(str(exc))
    except np.linalg.LinAlgError:
        fail("no LQR gain for these parameters and weights (the Riccati equation has no stabilising solution)")
    if "K" in lqr:
        try:
            K = np.asarray(lqr["K"], dtype=np.float64).reshape(4)
        except (TypeError, ValueError):
            fail("lqr.K must be 4 numbers")
        if not np.allclose(K, rig.K, rtol=1e-6, atol=1e-9):
            fail(f"lqr.K {np.round(K, 4).tolist()} is not the LQR gain of its parameters and weights "
                 f"({np.round(rig.K, 4).tolist()}); the file was edited: remove lqr.K or re-run jaxctcr identify")
    shaky = [k for k in NAMES if isinstance(params[k], dict) and params[k].get("status") in ("uncertain", "not-converged")]
    if shaky or obj.get("confident") is False:
        warnings.warn(f"{source}: identified rig is not confident"
                      + (" (" + ", ".join(f"{k}: {params[k].get('status')}" for k in shaky) + ")" if shaky else ""),
                      IdentificationWarning, stacklevel=2)
    return rig
