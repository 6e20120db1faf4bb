"""Reading and checking the recordings (CSV, one experiment per file) and the geometry file.

A recording is a CSV file with a header row naming its columns, comma-separated, SI units (t in s,
V in V, F in N, I in A, x in m, theta in rad with theta = 0 upright and pi hanging), one row per
sample, the time strictly increasing and (nearly) uniformly sampled. Extra columns are ignored.
A recording may also be given as a mapping {column: array}. Every problem raises
:class:`IdentificationError` with one line naming the file and what is wrong.
"""

from __future__ import annotations

import json
import math
import os
from typing import Mapping

import numpy as np

from .errors import IdentificationError

#: Columns each experiment needs.
COLUMNS = {"stall": ("t", "V", "F"), "emf": ("t", "V", "I", "x"), "ramp": ("t", "V", "x"),
           "steps": ("t", "V", "x"), "swing": ("t", "theta"), "impulse": ("t", "V", "x", "theta")}
#: Fewest samples an experiment can be identified from.
MIN_SAMPLES = {"stall": 50, "emf": 200, "ramp": 50, "steps": 100, "swing": 2000, "impulse": 200}
#: What the geometry file gives: name -> unit.
GEOMETRY = {"M": "kg", "m": "kg", "l": "m", "n": "(gear ratio)", "r": "m", "g": "m/s^2"}
#: Free-text fields a geometry file may carry besides.
GEOMETRY_TEXT = ("name", "comment", "description")
#: Largest relative spread of the sampling step accepted.
STEP_SPREAD = 0.05


class Recording(dict):
    """{column: float64 array} of one experiment, with ``name`` (the file, for messages) and ``h``
    (the sampling step, s)."""

    def __init__(self, columns: Mapping, name: str, h: float):
        super().__init__(columns)
        self.name = name
        self.h = h


def _fail(name, what):
    raise IdentificationError(f"{name}: {what}")


def _read_csv(path: str) -> tuple:
    try:
        with open(path, "r", encoding="utf-8-sig") as fh:
            text = fh.read()
    except FileNotFoundError:
        _fail(path, "no such file; give the path of a CSV recording")
    except IsADirectoryError:
        _fail(path, "is a folder; give the path of a CSV recording")
    except UnicodeDecodeError:
        _fail(path, "not a text file; a recording is CSV with a header row")
    except OSError as exc:
        _fail(path, f"cannot be read ({exc.strerror or exc})")
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    if not lines:
        _fail(path, "empty file; a recording is CSV with a header row (e.g. t,V,x) and one row per sample")
    header = [h.strip() for h in lines[0][1].split(",")]
    if any(not h for h in header):
        _fail(path, f"line {lines[0][0]}: an empty column name in the header {lines[0][1].strip()!r}")
    try:
        [float(h) for h in header]
        _fail(path, "the first line is numbers, not a header; add a header row naming the columns (e.g. t,V,x)")
    except ValueError:
        pass
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        _fail(path, f"column {dup[0]!r} appears twice in the header")
    rows = []
    for lineno, ln in lines[1:]:
        cells = ln.split(",")
        if len(cells) != len(header):
            _fail(path, f"line {lineno} has {len(cells)} fields, the header has {len(header)}")
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            bad = next(c for c in cells if not _is_float(c))
            _fail(path, f"line {lineno}: {bad.strip()[:30]!r} is not a number")
    data = np.array(rows, dtype=np.float64).reshape(-1, len(header))
    lines_of_rows = [lineno for lineno, _ in lines[1:]]
    return header, data, lines_of_rows


def _is_float(c):
    try:
        float(c)
        return True
    except ValueError:
        return False


def read_recording(source, experiment: str, name: str | None = None) -> Recording:
    """Read and check one recording (a CSV path or a {column: array} mapping) of ``experiment``
    (a key of :data:`COLUMNS`)."""
    need = COLUMNS[experiment]
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        header, data, lines = _read_csv(name)
        cols = {h: data[:, i] for i, h in enumerate(header)}
    elif isinstance(source, Mapping):
        name = name or f"the {experiment} recording"
        cols = {}
        for k, v in source.items():
            try:
                cols[str(k)] = np.asarray(v, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                _fail(name, f"column {k!r} is not an array of numbers")
        lines = None
        if len({v.size for v in cols.values()}) > 1:
            _fail(name, "its columns have different lengths")
    else:
        raise TypeError(f"{experiment}: give a CSV path or a {{column: array}} mapping; got {type(source).__name__}")
    missing = [c for c in need if c not in cols]
    if missing:
        _fail(name, f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} (the {experiment} "
                    f"recording needs {', '.join(need)}; found {', '.join(cols) or 'none'})")
    cols = {c: cols[c] for c in need}
    n = cols["t"].size

    def where(i):
        return f"line {lines[i]}" if lines is not None else f"row {i}"

    if n == 0:
        _fail(name, "no samples (only a header); record the experiment first")
    for c in need:
        bad = ~np.isfinite(cols[c])
        if bad.any():
            i = int(np.argmax(bad))
            _fail(name, f"{where(i)}: {cols[c][i]} in column {c}; every sample must be a finite number "
                        "(remove or repair the row)")
    t = cols["t"]
    if n > 1:
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.argmax(dt <= 0)) + 1
            _fail(name, f"{where(i)}: time {t[i]:g} s is not after the previous {t[i - 1]:g} s; t must be strictly "
                        "increasing")
    if n < MIN_SAMPLES[experiment]:
        _fail(name, f"too short to identify from: {n} samples (the {experiment} experiment needs at least "
                    f"{MIN_SAMPLES[experiment]} samples)")
    dt = np.diff(t)
    h = float(np.median(dt))
    if np.max(np.abs(dt - h)) > STEP_SPREAD * h:
        i = int(np.argmax(np.abs(dt - h))) + 1
        _fail(name, f"{where(i)}: the sampling step {dt[i - 1]:g} s differs from the recording's {h:g} s; give "
                    "uniformly sampled data (the rig samples at 1 kHz)")
    if "theta" in cols:
        th = cols["theta"]
        if np.max(np.abs(th)) > 2 * math.pi + 0.5:
            _fail(name, f"theta reaches {np.max(np.abs(th)):.1f}: that looks like degrees; give theta in radians "
                        "(0 upright, pi hanging)")
        hang = np.median(np.mod(th, 2 * math.pi))
        if not 0.5 * math.pi < hang < 1.5 * math.pi:
            _fail(name, f"theta stays near {hang:.2f} rad, not near the downward position pi; theta is 0 upright, "
                        "pi hanging (the experiment starts at pi)")
    return Recording(cols, name, h)


def read_geometry(source) -> dict:
    """The geometry {M, m, l, n, r, g} (kg, kg, m, -, m, m/s^2) from a JSON path or a mapping."""
    if isinstance(source, (str, os.PathLike)):
        name = os.fspath(source)
        try:
            with open(name, "r", encoding="utf-8-sig") as fh:
                text = fh.read()
        except FileNotFoundError:
            _fail(name, "no such file; give the geometry JSON {\"M\": kg, \"m\": kg, \"l\": m, \"n\": ..., \"r\": m, \"g\": m/s^2}")
        except (OSError, UnicodeDecodeError) as exc:
            _fail(name, f"cannot be read ({getattr(exc, 'strerror', None) or exc})")
        if not text.strip():
            _fail(name, "empty file; the geometry is a JSON object {\"M\", \"m\", \"l\", \"n\", \"r\", \"g\"}")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            _fail(name, f"not JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})")
    elif isinstance(source, Mapping):
        name, data = "the geometry", dict(source)
    else:
        raise TypeError(f"geometry: give a JSON path or a mapping; got {type(source).__name__}")
    if not isinstance(data, dict):
        _fail(name, "the top level must be a JSON object {\"M\", \"m\", \"l\", \"n\", \"r\", \"g\"}")
    unknown = sorted(set(data) - set(GEOMETRY) - set(GEOMETRY_TEXT))
    if unknown:
        _fail(name, f"unknown field {unknown[0]!r}; the geometry fields are {', '.join(GEOMETRY)} "
                    "(the rest is identified from the recordings)")
    out = {}
    for key, unit in GEOMETRY.items():
        if key not in data:
            _fail(name, f"missing field {key!r} ({unit}); the geometry needs {', '.join(GEOMETRY)}")
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            _fail(name, f"{key} must be a positive number ({unit}); got {json.dumps(v)[:40]}")
        out[key] = float(v)
    return out
