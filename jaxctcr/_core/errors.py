"""The package's exception base and the errors of certification.

Every public exception of jaxctcr derives from :class:`JaxctcrError` and from the builtin that fits
it (ValueError for bad input, RuntimeError for a computation that could not be completed), so
``except jaxctcr.JaxctcrError`` catches what the package raises on purpose (the rig side,
``jaxctcr_rig``, included); its warnings derive from :class:`JaxctcrWarning` (a ``UserWarning``).
"""

from __future__ import annotations

import enum


class JaxctcrError(Exception):
    """Base class of every exception jaxctcr raises on purpose."""


class JaxctcrWarning(UserWarning):
    """Base class of every warning jaxctcr issues on purpose."""


class UncertifiedError(JaxctcrError, RuntimeError):
    """``strict=True`` (``--strict``) and some points could not be certified.

    ``result`` holds the full result (uncertified points marked unknown), so nothing computed is
    lost; ``count`` is the number of unknown points and ``reasons`` a {reason: count} summary."""

    def __init__(self, message: str, result=None, count: int = 0, reasons=None):
        super().__init__(message)
        self.result = result
        self.count = int(count)
        self.reasons = dict(reasons or {})


def reason_summary(diagnosis) -> dict:
    """{reason code: number of points} for an array of diagnosis strings ('' = certified)."""
    import numpy as np

    out: dict = {}
    for d in np.asarray(diagnosis, dtype=object).reshape(-1):
        if d:
            code = str(d).split(":", 1)[0]
            out[code] = out.get(code, 0) + 1
    return out


def raise_if_uncertified(result, verified, diagnosis, what: str):
    """The strict check: raise :class:`UncertifiedError` if any point is not certified."""
    import numpy as np

    bad = int(np.size(verified) - np.count_nonzero(verified))
    if bad:
        reasons = reason_summary(diagnosis)
        detail = ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items()))
        raise UncertifiedError(
            f"{bad} of {np.size(verified)} points of the {what} could not be certified ({detail}); "
            "they are marked unknown in the result (err.result). Without strict=True (--strict) the "
            "result is returned with these points marked unknown", result=result, count=bad,
            reasons=reasons)


class Diagnosis(str, enum.Enum):
    """Why a point is unknown: the head of every diagnosis string (``"line: the walk ..."``), and the
    uint8 code a map file stores in ``unknown_reason`` (:attr:`code`; 0 = certified). Files and JSON
    keep the strings; code compares members (``Diagnosis.of(text) is Diagnosis.ON_AXIS``)."""

    CERTIFIED = ""
    LINE = "line"
    MISSED_ROOT = "missed-root"
    CLUSTER = "cluster"
    OVERFLOW = "overflow"
    RESIDUAL = "residual"
    NO_CANDIDATE = "no-candidate"
    NOT_VERIFIED = "not-verified"
    NU_DISAGREEMENT = "nu-disagreement"
    ON_AXIS = "on-axis"

    @property
    def code(self) -> int:
        return _CODES[self]

    @classmethod
    def of(cls, text) -> "Diagnosis":
        """The member a diagnosis string starts with (an unknown head reads as NOT_VERIFIED)."""
        head = str(text).split(":", 1)[0].strip() if text else ""
        try:
            return cls(head)
        except ValueError:
            return cls.NOT_VERIFIED


_CODES = {d: i for i, d in enumerate(Diagnosis)}
#: Codes of the per-point reason an HDF5 map stores in ``unknown_reason`` (0 = certified).
REASON_CODES = {d.value: d.code for d in Diagnosis}


def reason_codes(diagnosis):
    """uint8 codes (see :data:`REASON_CODES`) of an array of diagnosis strings."""
    import numpy as np

    d = np.asarray(diagnosis, dtype=object)
    flat = [Diagnosis.of(v).code for v in d.reshape(-1)]
    return np.asarray(flat, dtype=np.uint8).reshape(d.shape)


class WindowError(JaxctcrError, ValueError):
    """A delay window that is empty, negative, not finite, or of the wrong size."""
