"""Argument checks of the public API, in one place (numpy only: the command line checks a request
with these before JAX is imported).

Every check raises a ValueError (a :class:`~jaxctcr.WindowError` for ``fix=``) whose message
names the argument, says what it takes, and shows what it got. One rule for each kind of value:

* **integers** (:func:`integer`): a Python or numpy integer, never a bool (``True`` is not "1
  point"), at least the stated minimum;
* **numbers** (:func:`number`): a finite float (not a bool, not a string), optionally positive;
* **delays** (:func:`check_taus`): a float64 array (..., m) of finite real delays >= 0 seconds (complex
  and boolean values refused, never cast);
  :func:`whole_steps` turns checked delays into whole samples with the neighbouring grid values
  in its message; :func:`parse_grid` reads START:STOP:NUM;
* **fixed delays** (:func:`check_fix`): {1-based index: seconds}, at least one delay left free;
* **map modes** (:func:`check_mode`).

The modules that used to hold these (``_system``, ``_grid``) still re-export them.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from .errors import WindowError
from .tolerances import whole_multiple

#: The values of ``dominant_map(mode=...)`` / ``jaxctcr map --mode``.
MAP_MODES = ("auto", "robust", "fast", "certified")


def integer(value: Any, name: str, minimum: int = 1, hint: str = "") -> int:
    """``value`` as an int >= ``minimum`` (a bool is refused); ``hint`` says what it counts."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {what}{' (' + hint + ')' if hint else ''}; got {value!r}")
    return int(value)


def number(value: Any, name: str, *, positive: bool = False, unit: str = "") -> float:
    """``value`` as a finite float (positive where asked); a bool or a string is refused."""
    ok = not isinstance(value, (bool, np.bool_, str, bytes))
    if ok:
        try:
            v = float(value)
        except (TypeError, ValueError):
            ok = False
    if not ok or not math.isfinite(v) or (positive and not v > 0):
        what = "a positive number" if positive else "a finite number"
        raise ValueError(f"{name} must be {what}{' of ' + unit if unit else ''}; got {value!r}")
    return v


def real_delays(values: Any, name: str) -> None:
    """Refuse delays that a float64 cast would silently change: complex numbers (the imaginary part
    dropped) and booleans (taken as 1 s and 0 s)."""
    raw = values if isinstance(values, np.ndarray) else None
    if raw is None:
        try:
            raw = np.asarray(values)
        except (TypeError, ValueError):
            return
    kind = raw.dtype.kind
    if isinstance(values, (list, tuple)) and kind != "b":         # [0.05, True] casts to [0.05, 1.0]
        stack, seen = [values], 0
        while stack and seen < 1_000_000:
            v = stack.pop()
            seen += 1
            if isinstance(v, (list, tuple)):
                stack.extend(v)
            elif isinstance(v, (bool, np.bool_)):
                kind = "b"
                break
    if kind == "O" and raw.size <= 1_000_000:
        flat = raw.reshape(-1)
        if any(isinstance(v, (bool, np.bool_)) for v in flat):
            kind = "b"
        elif any(isinstance(v, (complex, np.complexfloating)) for v in flat):
            kind = "c"
    if kind == "b":
        raise ValueError(f"{name} must be delays in seconds (real numbers); got booleans, which are not delays")
    if kind == "c":
        raise ValueError(f"{name} must be real delays in seconds; got complex numbers (an imaginary part would be "
                         "dropped): give the real delays")


def check_taus(taus: Any, m: int, name: str = "taus") -> np.ndarray:
    """Delay points as a float64 array (..., m): real (not complex, not boolean), finite,
    non-negative, in seconds."""
    real_delays(taus, name)
    try:
        arr = np.asarray(taus, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of delays in seconds, shape (..., {m})") from None
    if arr.ndim == 0 or arr.shape[-1] != m:
        if m == 1 and arr.ndim == 0:
            arr = arr.reshape(1)
        else:
            raise ValueError(
                f"{name} must have a last axis of length {m} (one delay per tau_j); got shape {arr.shape}"
            )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; every delay must be a finite number of seconds")
    if np.any(arr < 0):
        raise ValueError(f"{name} contains a negative delay ({arr.min():g} s); delays must be >= 0")
    return arr


def whole_steps(taus, step: float, what: str = "samples", name: str = "taus") -> np.ndarray:
    """Delays (seconds, already checked) as whole numbers of ``step``; refuses off-grid delays with
    the two neighbouring grid values in the message."""
    taus = np.asarray(taus, dtype=np.float64)
    d, ok = whole_multiple(taus, step)
    bad = ~np.asarray(ok)
    if np.any(bad):
        t = float(taus[bad].flat[0])
        lo, hi = np.floor(t / step) * step, np.ceil(t / step) * step
        raise ValueError(
            f"{name} contains {t:.6g} s, which is not a whole number of {what} ({step * 1e3:g} ms): "
            f"delays are held in whole-{what.rstrip('s')} ring buffers; round it to {lo:.6g} or {hi:.6g} s"
        )
    return np.asarray(d, dtype=np.int64)


def parse_grid(text: str, name: str = "grid") -> np.ndarray:
    """START:STOP:NUM, both ends included (numpy.linspace), in seconds."""
    parts = str(text).split(":")
    if len(parts) != 3:
        raise ValueError(f"{name} must be START:STOP:NUM (seconds, both ends included); got {text!r}")
    try:
        start, stop = float(parts[0]), float(parts[1])
        num = int(parts[2])
    except ValueError:
        raise ValueError(f"{name} must be START:STOP:NUM with numbers, NUM an integer; got {text!r}") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"{name}: START and STOP must be finite; got {text!r}")
    if num < 1:
        raise ValueError(f"{name}: NUM must be >= 1; got {num}")
    if start < 0 or stop < 0:
        raise ValueError(f"{name}: delays must be >= 0 seconds; got {text!r}")
    if stop < start:
        raise ValueError(f"{name}: STOP must be >= START (an empty window); got {text!r}")
    return np.linspace(start, stop, num)


def check_fix(fix: Mapping[int, float] | None, m: int) -> dict[int, float]:
    """``fix`` as {J: seconds} with 1-based J; validated."""
    out: dict[int, float] = {}
    for j, v in dict(fix or {}).items():
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 1 <= int(j) <= m:
            raise WindowError(f"fix: delay index {j!r} must be an integer in 1..{m} (1-based, as in --fix J=VALUE)")
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise WindowError(f"fix: tau{j} = {v!r} must be a number of seconds") from None
        if not math.isfinite(v) or v < 0:
            raise WindowError(f"fix: tau{j} = {v!r} must be a finite delay >= 0 seconds")
        out[int(j)] = v
    if len(out) >= m:
        raise WindowError(f"fix: at most {m - 1} of the {m} delays may be fixed; leave at least one free")
    return out


def check_mode(mode) -> str:
    """A map's ``mode`` (one of :data:`MAP_MODES`)."""
    if mode not in MAP_MODES:
        raise ValueError(f"mode must be 'auto', 'robust', 'fast' or 'certified'; got {mode!r}")
    return mode


def did_you_mean(key, known) -> str:
    """" (did you mean 'delayed'?)" for a name one edit or so from a known one, else ""."""
    import difflib

    close = difflib.get_close_matches(str(key), [k for k in known if k != key], n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""
