"""The identified rig: an immutable :class:`IdentificationResult` (the parameters with their
standard errors, the fits' residuals, the impulse validation, the LQR design) and its JSON, the
rig file (``RIG.json``) that :func:`rig_system_from_json` turns back into the rig's system."""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Mapping

import numpy as np

from .._examples.identified import FORMAT, KIND, NAMES, PAPER_Q, PAPER_R, UNITS
from .._examples.identified import rig_system_from_json as rig_system_from_json
from .._examples.rig import RigParams, cart_pendulum
from .estimate import Estimate

__all__ = ["FORMAT", "KIND", "NAMES", "PAPER_Q", "PAPER_R", "UNITS", "IdentificationResult", "rig_system_from_json",
           "estimates_from_json"]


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
        from .._core.version import __version__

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


def estimates_from_json(obj: dict) -> dict:
    """{name: Estimate} of a rig file's parameters (for reports)."""
    out = {}
    for k in NAMES:
        e = obj["parameters"][k]
        se = e.get("stderr")
        out[k] = Estimate(float(e["value"]), float("inf") if se is None else float(se), e.get("unit", UNITS[k]),
                          e.get("method", ""), e.get("status", "ok"))
    return out
