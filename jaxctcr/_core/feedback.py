"""The paper's own form of a delayed loop, eq. (19): a plant under state (or output) feedback
through one delay per gain.

    x'(t) = A x(t) + B u(t),    u(t) = sum_j K_j x(t - tau_j)          (state feedback)
                                u(t) = sum_j K_j y(t - tau_j),  y = C x (output feedback)

with A (n, n), B (n, p) and each K_j (p, n), or (p, q) with C (q, n). The loop is the delay system
x' = A x + sum_j (B K_j C) x(t - tau_j) (C = I for state feedback): :func:`feedback` returns it as a
:class:`FeedbackSystem`, a :class:`jaxctcr.DelaySystem` that also keeps A, B, C and the gains, so
every function that takes a DelaySystem takes it. The sign is the gains': the rig's error loop
x' = A x - B K1 x(t - tau1) - B K2 x(t - tau2) has gains [-K1, -K2].

The system-file kind ``"feedback"`` (:func:`feedback_from_json`) holds the same fields:
``{"kind": "feedback", "A": [[...]], "B": [[...]], "gains": [K_1, ..., K_m], "C": [[...]]}``
(C optional; a single-input B may be a list of n numbers, a single-input gain a list of its
entries). Parsing is strict: an unknown field is refused with the nearest known name.
"""

from __future__ import annotations

import dataclasses
import json
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

import numpy as np

# the private system layer, in one place
from . import system as _S
from .validate import did_you_mean

DelaySystem = _S.DelaySystem
SystemFileError = _S.SystemFileError

#: The fields of a ``"feedback"`` system file (besides the free-text ones, METADATA_FIELDS).
FEEDBACK_FIELDS = ("kind", "A", "B", "gains", "C")


class FeedbackError(_S.SystemError_):
    """Malformed plant matrices or gains of a feedback loop (a ValueError)."""


@dataclasses.dataclass(frozen=True, eq=False)
class FeedbackSystem(DelaySystem):
    """The loop x' = A x + sum_j B K_j C x(t - tau_j) as a :class:`jaxctcr.DelaySystem`
    (A0 = A, delayed[j] = B K_j C), with the plant and the gains it came from.

    ``to_json()`` is the state-space form (what result files store and read back);
    :meth:`to_feedback_json` is the feedback form of a system file.
    """

    A: np.ndarray = None
    B: np.ndarray = None
    C: Any = None           # (q, n) or None: state feedback
    gains: tuple = ()       # m arrays (p, n) or (p, q)

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    def to_feedback_json(self) -> dict:
        out = {"kind": "feedback", "A": self.A.tolist(), "B": self.B.tolist(),
               "gains": [K.tolist() for K in self.gains]}
        if self.C is not None:
            out["C"] = self.C.tolist()
        return out


# --------------------------------------------------------------------------------------------
# The API
# --------------------------------------------------------------------------------------------

def _is_state_space(obj) -> bool:
    """A python-control StateSpace (duck-typed: A, B, C, D and a dt; numpy arrays have none)."""
    return not isinstance(obj, (np.ndarray, list, tuple)) and all(hasattr(obj, k) for k in ("A", "B", "C", "D", "dt"))


def _real(value, name: str) -> np.ndarray:
    try:
        return np.array(_S._as_real_matrix(value, name), dtype=np.float64)
    except _S.SystemError_ as exc:
        raise FeedbackError(str(exc)) from None


def _plant(A, B, C):
    A = _real(A, "A")
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise FeedbackError(f"A must be a non-empty square (n, n) matrix (the plant's x' = A x + B u); got shape {A.shape}")
    n = A.shape[0]
    B = _real(B, "B")
    if B.ndim == 1 and B.shape[0] == n:
        B = B.reshape(n, 1)                       # one input: B as a column
    if B.ndim != 2 or B.shape[0] != n or B.shape[1] == 0:
        raise FeedbackError(f"B must be an ({n}, p) matrix (n = {n} rows like A, one column per input); "
                            f"got shape {B.shape}")
    if C is not None:
        C = _real(C, "C")
        if C.ndim == 1 and C.shape[0] == n:
            C = C.reshape(1, n)                   # one output: C as a row
        if C.ndim != 2 or C.shape[1] != n or C.shape[0] == 0:
            raise FeedbackError(f"C must be a (q, {n}) matrix (one row per output y = C x, n = {n} columns); "
                                f"got shape {C.shape}")
    return A, B, C


def _gains(gains, p: int, cols: int, what: str) -> tuple:
    if isinstance(gains, np.ndarray) and gains.ndim == 3:
        gains = list(gains)
    if isinstance(gains, np.ndarray) and gains.ndim == 2 and p == 1 and gains.shape[1] == cols:
        gains = list(gains)                       # an (m, cols) array: m single-input row gains
    if not isinstance(gains, (list, tuple)) or len(gains) == 0:
        raise FeedbackError(f"gains must be a non-empty list [K_1, ..., K_m] of ({p}, {cols}) matrices, one per "
                            f"delay tau_j; got {type(gains).__name__ if not isinstance(gains, (list, tuple)) else 'an empty list'}")
    out = []
    for j, K in enumerate(gains):
        K = _real(K, f"gains[{j}]")
        if K.ndim == 1 and p == 1 and K.shape[0] == cols:
            K = K.reshape(1, cols)                # one input: a gain row
        if K.shape != (p, cols):
            raise FeedbackError(f"gains[{j}] (K_{j + 1}, of delay tau{j + 1}) must be a ({p}, {cols}) matrix "
                                f"(p = {p} inputs like B's columns, {cols} {what}); got shape {K.shape}")
        K.setflags(write=False)
        out.append(K)
    return tuple(out)


def feedback(A: Any, B: ArrayLike | None = None, gains: Sequence[ArrayLike] | None = None,
             C: ArrayLike | None = None) -> FeedbackSystem:
    """The delayed loop of eq. (19): x' = A x + B u, u(t) = sum_j K_j x(t - tau_j) (or, with C,
    u(t) = sum_j K_j y(t - tau_j), y = C x), one delay tau_j (seconds) per gain.

    Arguments:
        A: (n, n) plant matrix, or a python-control ``StateSpace`` (continuous time, D = 0); then
            the second argument is the gains, A, B, C come from it and u = sum_j K_j y(t - tau_j)
            feeds back its outputs (for state feedback pass ``sys.A, sys.B`` instead).
        B: (n, p) input matrix (a single input may be a length-n vector).
        gains: [K_1, ..., K_m], each (p, n), or (p, q) with C; a single-input gain may be a
            length-n (or q) vector.
        C: optional (q, n) output matrix.

    Returns a :class:`FeedbackSystem` (a DelaySystem with A0 = A, delayed[j] = B K_j C).
    """
    if _is_state_space(A):
        plant = A
        if gains is None:
            gains, B = B, None
        if B is not None or C is not None:
            raise FeedbackError("feedback(sys, gains): with a StateSpace plant give only the gains; its A, B, C are "
                                "used (for other matrices call feedback(A, B, gains, C))")
        dt = getattr(plant, "dt", 0)
        if dt not in (0, None) and dt is not False:
            raise FeedbackError(f"the StateSpace plant is discrete-time (dt = {dt!r}); give a continuous-time plant "
                                "(dt = 0): the delays act in continuous time")
        D = _real(plant.D, "the StateSpace's D")
        if np.any(D != 0):
            raise FeedbackError("the StateSpace plant has a feedthrough D != 0, which makes u = K y(t - tau) an "
                                "implicit (neutral) loop; give a strictly proper plant (D = 0)")
        A, B, C = plant.A, plant.B, plant.C
    if B is None or gains is None:
        raise FeedbackError("feedback(A, B, gains, C=None) needs the plant's A and B and the gains [K_1, ..., K_m]")
    A, B, C = _plant(A, B, C)
    n, p = B.shape
    cols = n if C is None else C.shape[0]
    Ks = _gains(gains, p, cols, "states" if C is None else "outputs like C's rows")
    out = np.eye(n) if C is None else C
    delayed = np.stack([B @ K @ out for K in Ks])
    for arr in (A, B) + ((C,) if C is not None else ()):
        arr.setflags(write=False)
    return FeedbackSystem(A, delayed, None, A=A, B=B, C=C, gains=Ks)


# --------------------------------------------------------------------------------------------
# The system-file kind "feedback"
# --------------------------------------------------------------------------------------------

def _refuse_unknown(data: dict, source: str) -> None:
    known = FEEDBACK_FIELDS + tuple(_S.METADATA_FIELDS)
    for key in data:
        if key not in known:
            raise SystemFileError(f"{source}: unknown field '{key}' in a 'feedback' system{did_you_mean(key, known)}: "
                                  f"the fields are {', '.join(FEEDBACK_FIELDS)}; free text: "
                                  f"{', '.join(_S.METADATA_FIELDS)}")


def _rows(v, where: str, source: str, shape: str, cols: int | None = None, vector_ok: bool = False):
    """A rectangular list of lists of numbers (or, where ``vector_ok``, a flat list of numbers)."""
    if not isinstance(v, list) or not v:
        raise SystemFileError(f"{source}: {where} must be a non-empty {shape} list of lists of numbers; got "
                              f"{_S._describe(v) if v != [] else 'an empty list'}")
    if vector_ok and not any(isinstance(x, list) for x in v):
        return np.array([_S._number(x, f"{where}[{i}]", source) for i, x in enumerate(v)], dtype=np.float64)
    rows = []
    for i, row in enumerate(v):
        if not isinstance(row, list):
            raise SystemFileError(f"{source}: {where}[{i}] must be a row (a list of numbers) of the {shape} matrix; "
                                  f"got {_S._describe(row)}")
        width = len(v[0]) if cols is None else cols
        if len(row) != width or not row:
            raise SystemFileError(f"{source}: {where}[{i}] has {len(row)} entries, but {where} is {shape}: every row "
                                  f"needs {width}")
        rows.append([_S._number(x, f"{where}[{i}][{k}]", source) for k, x in enumerate(row)])
    return np.array(rows, dtype=np.float64)


def feedback_from_json(data: dict, source: str = "system") -> FeedbackSystem:
    """A :class:`FeedbackSystem` from the JSON object of a ``"feedback"`` system file (strict:
    unknown fields and malformed shapes are refused with one line naming the field)."""
    if not isinstance(data, dict):
        raise SystemFileError(f"{source}: a feedback system must be a JSON object; got {_S._describe(data)}")
    if data.get("kind") != "feedback":
        raise SystemFileError(f"{source}: field 'kind' must be 'feedback' here; got "
                              f"{json.dumps(data.get('kind'))[:60] if isinstance(data.get('kind'), str) else _S._describe(data.get('kind'))}")
    _refuse_unknown(data, source)
    for field in ("A", "B", "gains"):
        if field not in data:
            raise SystemFileError(f"{source}: missing field '{field}' (kind 'feedback' needs A, B and gains; C is "
                                  "optional)")
    A = _S._matrix(data["A"], "A", source)
    n = A.shape[0]
    B = _rows(data["B"], "B", source, f"({n}, p)", vector_ok=True)
    if B.ndim == 2 and B.shape[0] != n:
        raise SystemFileError(f"{source}: B must have {n} rows (one per state, like A), one column per input; got "
                              f"{B.shape[0]} rows")
    if B.ndim == 1 and B.shape[0] != n:
        raise SystemFileError(f"{source}: B as a flat list is the column of a single input and needs {n} entries; "
                              f"got {B.shape[0]}")
    p = 1 if B.ndim == 1 else B.shape[1]
    C = None
    if "C" in data:
        C = _rows(data["C"], "C", source, f"(q, {n})", cols=n, vector_ok=True)
        if C.ndim == 1 and C.shape[0] != n:
            raise SystemFileError(f"{source}: C as a flat list is the row of a single output and needs {n} entries; "
                                  f"got {C.shape[0]}")
    cols = n if C is None else (1 if C.ndim == 1 else C.shape[0])
    raw = data["gains"]
    if not isinstance(raw, list) or not raw:
        raise SystemFileError(f"{source}: field 'gains' must be a non-empty list [K_1, ..., K_m] of ({p}, {cols}) "
                              f"matrices, one per delay; got {_S._describe(raw) if raw != [] else 'an empty list'}")
    Ks = []
    for j, K in enumerate(raw):
        K = _rows(K, f"gains[{j}]", source, f"({p}, {cols})", cols=cols, vector_ok=(p == 1))
        if K.ndim == 1 and K.shape[0] != cols:
            raise SystemFileError(f"{source}: gains[{j}] as a flat list is the gain row of a single input and needs "
                                  f"{cols} entries; got {K.shape[0]}")
        if K.ndim == 2 and K.shape[0] != p:
            raise SystemFileError(f"{source}: gains[{j}] must have {p} rows (one per input, like B's columns); got "
                                  f"{K.shape[0]}")
        Ks.append(K)
    try:
        return feedback(A, B, Ks, C)
    except _S.SystemError_ as exc:
        raise SystemFileError(f"{source}: {exc}") from None


def parse_feedback_text(text: str, source: str = "system") -> FeedbackSystem:
    """A :class:`FeedbackSystem` from the text of a ``"feedback"`` system file, read as strictly as
    every system file (duplicate keys, NaN/Infinity, numbers beyond the float range refused)."""
    def constant(name):
        raise SystemFileError(f"{source}: {name} is not a number a system file may hold (every entry must be "
                              "finite; JSON has no NaN or Infinity)")

    try:
        data = json.loads(text, object_pairs_hook=_S._pairs, parse_int=_S._parse_int, parse_constant=constant)
    except _S._Duplicate as exc:
        raise SystemFileError(f"{source}: field {exc.key!r} appears more than once in one object (a JSON "
                              "reader would silently keep the last); keep exactly one") from None
    except json.JSONDecodeError as exc:
        raise SystemFileError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except (RecursionError, ValueError) as exc:
        raise SystemFileError(f"{source}: not a valid system file ({' '.join(str(exc).split())[:120]})") from None
    return feedback_from_json(data, source=source)
