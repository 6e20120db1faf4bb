"""The identified rig: an immutable :class:`IdentificationResult` (the parameters with their
standard errors, the fits' residuals, the impulse validation, the LQR design) and its JSON, the
rig file (``RIG.json``) that :func:`rig_system_from_json` turns back into the rig's system."""

from __future__ import annotations

import dataclasses
import math
import types
import warnings
from typing import Mapping

import numpy as np

from .._examples.rig import RigParams, cart_pendulum
from .._core.system import SystemFileError
from .errors import IdentificationWarning
from .estimate import Estimate

#: The nomenclature's names, in the order the rig file lists them.
NAMES = ("M", "m", "l", "K_t", "K_e", "R", "b", "b_0", "c", "c_0", "n", "r", "g")
UNITS = {"M": "kg", "m": "kg", "l": "m", "K_t": "Nm/A", "K_e": "Vs", "R": "Ohm", "b": "Ns/m", "b_0": "N",
         "c": "Nms/rad", "c_0": "Nm", "n": "", "r": "m", "g": "m/s^2"}
KIND = "identified-rig"
FORMAT = 1
#: eq. (17): the LQR weights as printed.
PAPER_Q = np.diag([4500.0, 3000.0, 30.0, 30.0])
PAPER_R = 1.0


def _frozen(a):
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class IdentificationResult:
    """What :func:`jaxctcr.identify` found (SI units).

    Attributes:
        estimates: {name: :class:`Estimate`} under the nomenclature's names (:data:`NAMES`).
        experiments: {experiment: summary} (residual RMS, samples, the intermediate quantities and
            the cross-checks), JSON-ready.
        validation: the impulse validation (``rms_theta_rad``, ``rms_x_m``, ...) or None.
        lqr_Q, lqr_R: the weights of eqs. (16)-(17) the gain is designed with.
        problems: why the result is not confident (empty when every parameter is).
        sources: {experiment: file name}.
        fits: {experiment: arrays of data and fit}, for :meth:`plot` (not in the JSON).
    """

    estimates: Mapping
    experiments: Mapping
    validation: Mapping | None
    lqr_Q: np.ndarray
    lqr_R: float
    problems: tuple = ()
    sources: Mapping = dataclasses.field(default_factory=dict)
    fits: Mapping = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        missing = [k for k in NAMES if k not in self.estimates]
        if missing:
            raise ValueError(f"IdentificationResult: estimates lack {', '.join(missing)}")
        object.__setattr__(self, "estimates", types.MappingProxyType({k: self.estimates[k] for k in NAMES}))
        object.__setattr__(self, "lqr_Q", _frozen(self.lqr_Q))
        object.__setattr__(self, "lqr_R", float(self.lqr_R))
        object.__setattr__(self, "problems", tuple(self.problems))

    @property
    def confident(self) -> bool:
        """True when every parameter converged with a standard error below its size."""
        return all(e.confident for e in self.estimates.values()) and not self.problems

    @property
    def params(self) -> RigParams:
        """The identified parameters as :class:`jaxctcr.RigParams`."""
        return RigParams(**{k: float(e.value) for k, e in self.estimates.items()})

    def system(self):
        """The identified rig's two-delay system, its K the LQR gain of eqs. (16)-(17) on the
        identified model (not eq. (18)'s)."""
        return cart_pendulum(self.params, self.lqr_Q, self.lqr_R)

    def to_json(self) -> dict:
        """The rig file's JSON object (see :func:`rig_system_from_json` for its layout)."""
        rig = self.system()
        from .. import __version__

        return {
            "kind": KIND, "format": FORMAT, "jaxctcr_version": __version__,
            "confident": self.confident, "problems": list(self.problems),
            "parameters": {k: e.to_json() for k, e in self.estimates.items()},
            "lqr": {"Q": self.lqr_Q.tolist(), "R": self.lqr_R, "K": [float(v) for v in rig.K],
                    "zero_delay_eigenvalues": [[float(z.real), float(z.imag)] for z in
                                               np.linalg.eigvals(rig.A - np.outer(rig.B, rig.K))]},
            "validation": None if self.validation is None else {"impulse": dict(self.validation)},
            "experiments": _jsonable(self.experiments),
            "sources": dict(self.sources),
        }

    def plot(self, fig=None, **kwargs):
        """Fig. 2 for this rig (recorded vs simulated impulse response, theta and x) and one panel
        per experiment (data and fit). Returns the figure."""
        from .plot import plot_identification

        return plot_identification(self, fig=fig, **kwargs)

    def summary(self) -> str:
        lines = [f"{k:>4} = {e}" for k, e in self.estimates.items()]
        if self.validation is not None:
            v = self.validation
            lines.append(f"impulse validation: RMS theta {v['rms_theta_rad']:.3g} rad, RMS x {v['rms_x_m']:.3g} m")
        lines += [f"NOT CONFIDENT: {p}" for p in self.problems]
        return "\n".join(lines)


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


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


def estimates_from_json(obj: dict) -> dict:
    """{name: Estimate} of a rig file's parameters (for reports)."""
    out = {}
    for k in NAMES:
        e = obj["parameters"][k]
        se = e.get("stderr")
        out[k] = Estimate(float(e["value"]), float("inf") if se is None else float(se), e.get("unit", UNITS[k]),
                          e.get("method", ""), e.get("status", "ok"))
    return out
