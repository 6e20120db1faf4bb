"""System definitions: state-space delay systems, quasi-polynomials, system files.

Two ways to state a linear time-invariant retarded multiple-delay system:

* :class:`DelaySystem`: x'(t) = A0 x(t) + sum_j A_j x(t - tau_j), j = 1..m.
* :class:`QuasiPolynomial`: CE(s) = sum_k p_k(s) exp(-s * sum_j k_j tau_j), integer k >= 0.

All delays are in seconds. Both are frozen dataclasses holding float64 numpy arrays; the
numerical kernels convert them once, at their entry, to a :class:`LinearDDE` (the common
"matrices + delay combination" form that the spectral engine discretises).
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from typing import Any, Sequence

import numpy as np

from .._runtime import config
from .._runtime.memo import PerObject
from .errors import JaxctcrError, JaxctcrWarning
from .validate import check_taus, did_you_mean, parse_grid, whole_steps  # noqa: F401  (re-exported)


class SystemError_(JaxctcrError, ValueError):
    """Base class for malformed system definitions (a ValueError)."""


class SystemFileError(SystemError_):
    """A system file does not parse or has a malformed field."""


class ExpansionTooLarge(SystemError_):
    """A state-space system too large for the determinant expansion into a quasi-polynomial."""


#: Largest state-space system expanded into a quasi-polynomial by default.
MAX_EXPANSION_STATES = 14


def max_expansion_states() -> int:
    """The expansion limit: JAXCTCR_MAX_EXPANSION_STATES if set, else MAX_EXPANSION_STATES."""
    v = config.read("JAXCTCR_MAX_EXPANSION_STATES")
    if v is None or not v.strip():
        return MAX_EXPANSION_STATES
    try:
        n = int(v.strip().replace("_", ""))
    except ValueError:
        raise SystemError_(f"JAXCTCR_MAX_EXPANSION_STATES={v!r} must be a positive integer number of states "
                           "(e.g. 14)") from None
    if n < 1:
        raise SystemError_(f"JAXCTCR_MAX_EXPANSION_STATES={v!r} must be a positive integer number of states "
                           "(e.g. 14)")
    return n


class NeutralSystemError(SystemError_):
    """A system of a kind jaxctcr refuses: an advanced quasi-polynomial (a delayed term of higher
    degree than the delay-free one), or a neutral system that is ill-posed at the requested delays
    (the difference operator is not atomic at zero: det(I - sum_{j: tau_j = 0} E_j) = 0)."""


def _as_real_matrix(value: Any, name: str, shape: tuple | None = None) -> np.ndarray:
    try:
        if np.iscomplexobj(np.asarray(value)):
            raise SystemError_(f"{name} must be real; complex entries are not supported")
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, SystemError_):
            raise
        raise SystemError_(f"{name} must be a real numeric array ({exc})") from None
    if shape is not None and arr.shape != shape:
        raise SystemError_(f"{name} must have shape {shape}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise SystemError_(f"{name} contains NaN or inf; every entry must be finite")
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class DelaySystem:
    """x'(t) - sum_j E_j x'(t - tau_j) = A0 x(t) + sum_j A_j x(t - tau_j), n states, m >= 1 delays.

    Arguments:
        A0: (n, n) real matrix of the delay-free part.
        delayed: (m, n, n) real matrices A_1..A_m, one per delay tau_j (seconds).
        neutral: optional (m, n, n) real matrices E_1..E_m of the difference operator
            D x_t = x(t) - sum_j E_j x(t - tau_j) (a neutral system; see :mod:`jaxctcr._roots.neutral`).
            None (the default) or all zeros: the retarded system x' = A0 x + sum_j A_j x(t - tau_j).
    """

    A0: np.ndarray
    delayed: np.ndarray
    neutral: Any = None

    def __post_init__(self):
        A0 = np.asarray(self.A0)
        if A0.ndim != 2 or A0.shape[0] != A0.shape[1] or A0.shape[0] == 0:
            raise SystemError_(f"A0 must be a non-empty square (n, n) matrix; got shape {A0.shape}")
        n = A0.shape[0]
        A0 = _as_real_matrix(A0, "A0", (n, n))
        try:
            delayed = np.asarray(self.delayed, dtype=np.float64)
        except (TypeError, ValueError):
            raise SystemError_(
                f"delayed must be a list of m real ({n}, {n}) matrices, one per delay"
            ) from None
        if delayed.ndim == 2:
            delayed = delayed[None]
        if delayed.ndim != 3 or delayed.shape[1:] != (n, n) or delayed.shape[0] < 1:
            raise SystemError_(
                f"delayed must have shape (m, {n}, {n}) with m >= 1 (one matrix per delay); "
                f"got {delayed.shape}"
            )
        delayed = _as_real_matrix(delayed, "delayed", delayed.shape)
        neutral = self.neutral
        if neutral is not None:
            m = delayed.shape[0]
            try:
                if np.iscomplexobj(np.asarray(neutral)):
                    raise SystemError_("neutral must be real; complex entries are not supported")
                neutral = np.asarray(neutral, dtype=np.float64)
            except (TypeError, ValueError):
                raise SystemError_(
                    f"neutral must be a list of m = {m} real ({n}, {n}) matrices E_j, one per delay "
                    "(x'(t) - sum_j E_j x'(t - tau_j) = ...)") from None
            if neutral.ndim == 2 and m == 1:
                neutral = neutral[None]
            if neutral.shape != (m, n, n):
                raise SystemError_(
                    f"neutral must have shape ({m}, {n}, {n}): one ({n}, {n}) matrix E_j per delay, as many as "
                    f"'delayed' has; got {neutral.shape}")
            neutral = _as_real_matrix(neutral, "neutral", neutral.shape)
            if not np.any(neutral):
                neutral = None                   # all zeros: the retarded system, exactly as before
            else:
                neutral.setflags(write=False)
        A0.setflags(write=False)
        delayed.setflags(write=False)
        object.__setattr__(self, "A0", A0)
        object.__setattr__(self, "delayed", delayed)
        object.__setattr__(self, "neutral", neutral)

    @property
    def is_neutral(self) -> bool:
        return self.neutral is not None

    @property
    def n_states(self) -> int:
        return self.A0.shape[0]

    @property
    def n_delays(self) -> int:
        return self.delayed.shape[0]

    def to_json(self) -> dict:
        out = {"kind": "state-space", "A0": self.A0.tolist(), "delayed": self.delayed.tolist()}
        if self.neutral is not None:
            out["neutral"] = self.neutral.tolist()
        return out

    def to_quasi_polynomial(self) -> "QuasiPolynomial":
        return to_quasi_polynomial(self)


@dataclasses.dataclass(frozen=True, eq=False)
class QuasiPolynomial:
    """CE(s) = sum_k p_k(s) exp(-s * sum_j k_j tau_j).

    Arguments:
        exponents: (K, m) non-negative integers, one exponent vector k per term.
        coeffs: K real coefficient sequences (highest degree first), or a (K, D+1) array.
            Terms with the same exponent vector are summed.

    The delay-free term p_0 (k = 0) must have the highest degree n: delayed terms of lower degree
    only give a retarded quasi-polynomial, delayed terms of degree n a **neutral** one (its
    leading coefficients form the difference operator, :mod:`jaxctcr._roots.neutral`); a delayed term of
    higher degree (an advanced quasi-polynomial) is refused.
    After construction ``coeffs`` is a (K, n+1) array padded with leading zeros, where n is the
    principal degree, and the terms are sorted with the delay-free one first.
    """

    exponents: np.ndarray
    coeffs: np.ndarray

    def __post_init__(self):
        try:
            exps = np.asarray(self.exponents)
        except Exception:
            raise SystemError_("exponents must be a (K, m) array of non-negative integers") from None
        if exps.ndim != 2 or exps.shape[0] == 0 or exps.shape[1] == 0:
            raise SystemError_(
                f"exponents must be a (K, m) array of non-negative integers with K, m >= 1; "
                f"got shape {exps.shape}"
            )
        if not np.issubdtype(exps.dtype, np.integer):
            if not (np.issubdtype(exps.dtype, np.number) and np.all(np.isfinite(exps))
                    and np.all(exps == np.round(exps))):
                raise SystemError_("exponents must be integers (k_j in exp(-s sum_j k_j tau_j))")
        exps = exps.astype(np.int64)
        if np.any(exps < 0):
            raise SystemError_("exponents must be non-negative (retarded delays only)")
        raw = self.coeffs
        try:
            rows = list(raw)
        except TypeError:
            raise SystemError_("coeffs must be a list of coefficient lists, one per term") from None
        if len(rows) != exps.shape[0]:
            raise SystemError_(
                f"coeffs must hold one coefficient list per exponent vector: "
                f"{exps.shape[0]} exponents but {len(rows)} coefficient lists"
            )
        polys: dict[tuple, np.ndarray] = {}
        for i, row in enumerate(rows):
            c = _as_real_matrix(row, f"coeffs[{i}]")
            if c.ndim != 1 or c.size == 0:
                raise SystemError_(f"coeffs[{i}] must be a non-empty 1-D list (highest degree first)")
            key = tuple(int(v) for v in exps[i])
            prev = polys.get(key)
            polys[key] = c if prev is None else np.polyadd(prev, c)
        m = exps.shape[1]
        zero = (0,) * m
        polys = {k: np.trim_zeros(v, "f") for k, v in polys.items()}
        polys = {k: v for k, v in polys.items() if v.size}
        if zero not in polys:
            raise SystemError_(
                "the quasi-polynomial needs a delay-free term (exponents all 0) of highest degree"
            )
        n = polys[zero].size - 1
        if n < 1:
            raise SystemError_("the delay-free term must have degree >= 1 (a characteristic polynomial)")
        for k, v in polys.items():
            if k != zero and v.size - 1 > n:
                raise NeutralSystemError(
                    f"term with exponents {list(k)} has degree {v.size - 1} > the delay-free degree {n}: "
                    "this is an advanced quasi-polynomial (infinitely many roots far right), which has no "
                    "stability to map; delayed terms may reach degree n (neutral) but not exceed it"
                )
        keys = [zero] + sorted(k for k in polys if k != zero)
        C = np.zeros((len(keys), n + 1))
        for i, k in enumerate(keys):
            C[i, n + 1 - polys[k].size:] = polys[k]
        E = np.array(keys, dtype=np.int64).reshape(len(keys), m)
        C.setflags(write=False)
        E.setflags(write=False)
        object.__setattr__(self, "exponents", E)
        object.__setattr__(self, "coeffs", C)

    @property
    def n_delays(self) -> int:
        return self.exponents.shape[1]

    @property
    def degree(self) -> int:
        return self.coeffs.shape[1] - 1

    @property
    def is_neutral(self) -> bool:
        """A delayed term reaches the delay-free degree (its leading coefficient is nonzero)."""
        return bool(np.any(self.coeffs[1:, 0] != 0))

    def to_json(self) -> dict:
        return {
            "kind": "quasi-polynomial",
            "terms": [
                {"exponents": [int(v) for v in k], "coeffs": np.trim_zeros(c, "f").tolist() or [0.0]}
                for k, c in zip(self.exponents, self.coeffs)
            ],
        }

    def to_quasi_polynomial(self) -> "QuasiPolynomial":
        return self

    def __call__(self, s, taus):
        """CE(s; tau) evaluated with numpy (reference path; the kernels use JAX)."""
        s = np.asarray(s, dtype=np.complex128)
        taus = np.asarray(taus, dtype=np.float64)
        h = self.exponents @ taus
        total = 0
        for c, hk in zip(self.coeffs, h):
            total = total + np.polyval(c, s) * np.exp(-s * hk)
        return total


System = DelaySystem | QuasiPolynomial


# --------------------------------------------------------------------------------------------
# Exact conversion DelaySystem -> QuasiPolynomial: det(sI - A0 - sum_j A_j z_j), z_j = e^{-s tau_j}
# --------------------------------------------------------------------------------------------

def _poly_mul(a: dict, b: dict) -> dict:
    out: dict = {}
    for ka, va in a.items():
        for kb, vb in b.items():
            k = tuple(x + y for x, y in zip(ka, kb))
            out[k] = out.get(k, 0.0) + va * vb
    return out


def _poly_add(a: dict, b: dict, sign: float = 1.0) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = out.get(k, 0.0) + sign * v
    return out


def _determinant_expansion(entries, absolute: bool = False) -> dict:
    """Laplace expansion along rows with memoised column subsets: O(n 2^n) polynomial products.

    With ``absolute`` every cofactor sign is +1: applied to |entries| this bounds each coefficient's
    sum of absolute products, the scale of its rounding error."""
    n = len(entries)
    memo: dict = {}

    def minor(row: int, cols: tuple) -> dict:
        if row == n:
            return {None: 1.0}
        key = (row, cols)
        if key in memo:
            return memo[key]
        acc: dict = {}
        for pos, col in enumerate(cols):
            e = entries[row][col]
            if not e:
                continue
            sub = minor(row + 1, cols[:pos] + cols[pos + 1:])
            if not sub:
                continue
            if None in sub:
                prod = {k: v * sub[None] for k, v in e.items()}
            else:
                prod = _poly_mul(e, sub)
            acc = _poly_add(acc, prod, -1.0 if (pos % 2 and not absolute) else 1.0)
        memo[key] = acc
        return acc

    return minor(0, tuple(range(n)))


_EXPANDED = PerObject()                        # DelaySystem -> its QuasiPolynomial
_PREPARED = PerObject(weak_values=True)       # system -> its LinearDDE (which refers to the system)


def to_quasi_polynomial(system: System) -> QuasiPolynomial:
    """Exact characteristic quasi-polynomial CE(s) = det(s (I - sum_j E_j e^{-s tau_j}) - A0 - sum_j A_j e^{-s tau_j})
    (E_j = 0 for a retarded system).

    The determinant is expanded symbolically in s and z_j = e^{-s tau_j} (eq. (20) of the CTCR
    paper); the same expansion in absolute values bounds each coefficient's rounding error, and a
    coefficient below that bound is an exact cancellation and is dropped.
    """
    if isinstance(system, QuasiPolynomial):
        return system
    if not isinstance(system, DelaySystem):
        raise TypeError(f"expected a DelaySystem or QuasiPolynomial, got {type(system).__name__}")
    cached = _EXPANDED.get(system)
    if cached is not None:              # the system is immutable: expand once per object
        return cached
    limit = max_expansion_states()
    if system.n_states > limit:
        raise ExpansionTooLarge(
            f"the characteristic quasi-polynomial of a {system.n_states}-state system needs a determinant "
            f"expansion of O(n 2^n) work (about {system.n_states * 2.0 ** system.n_states:.2g} polynomial "
            f"products), beyond the limit of {limit} states: the matrix path (rightmost_roots, "
            "dominant_map, count_right_roots) works without it; CTCR curves and NU maps still need it. "
            "Raise the limit with the environment variable JAXCTCR_MAX_EXPANSION_STATES if you accept the cost")
    return _EXPANDED.put(system, _expand(system))


def is_expanded(system) -> bool:
    """Whether the quasi-polynomial of this system object has been expanded already."""
    return isinstance(system, QuasiPolynomial) or system in _EXPANDED


def _expand(system: DelaySystem) -> QuasiPolynomial:
    n, m = system.n_states, system.n_delays
    # monomial key: (deg_s, k_1, ..., k_m)
    def entry(i, k, absval):
        f = abs if absval else (lambda v: v)
        e: dict = {}
        if i == k:
            e[(1,) + (0,) * m] = 1.0
        if system.A0[i, k] != 0:
            e[(0,) + (0,) * m] = -f(system.A0[i, k]) if not absval else f(system.A0[i, k])
        for j in range(m):
            a = system.delayed[j, i, k]
            if a != 0:
                key = (0,) + tuple(1 if q == j else 0 for q in range(m))
                e[key] = -a if not absval else abs(a)
            if system.neutral is not None and system.neutral[j, i, k] != 0:
                # the difference operator: s (I - sum_j E_j z_j) - A0 - sum_j A_j z_j
                b = system.neutral[j, i, k]
                key = (1,) + tuple(1 if q == j else 0 for q in range(m))
                e[key] = -b if not absval else abs(b)
        return e

    vals = _determinant_expansion([[entry(i, k, False) for k in range(n)] for i in range(n)])
    bounds = _determinant_expansion([[entry(i, k, True) for k in range(n)] for i in range(n)], absolute=True)
    eps = 64 * n * np.finfo(np.float64).eps
    terms: dict[tuple, np.ndarray] = {}
    for key, v in vals.items():
        if abs(v) <= eps * bounds.get(key, 0.0):
            continue
        deg, kz = key[0], key[1:]
        poly = terms.setdefault(kz, np.zeros(n + 1))
        poly[n - deg] += v
    exps = np.array(list(terms.keys()), dtype=np.int64).reshape(-1, m)
    return QuasiPolynomial(exps, [terms[tuple(k)] for k in exps])


# --------------------------------------------------------------------------------------------
# The common numerical form: x' = A0 x + sum_l A_l x(t - E_l . tau)
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class LinearDDE:
    """x' = A0 x + sum_l A_l x(t - h_l), h_l = E[l] . tau (an integer combination of the delays).

    A state-space system has E = I. A retarded quasi-polynomial becomes its companion form, with
    one delayed matrix per distinct exponent vector (e.g. tau1, tau2 and tau1 + tau2).
    """

    A0: np.ndarray          # (n, n)
    A: np.ndarray           # (L, n, n)
    E: np.ndarray           # (L, m) int
    _qp: Any = None         # the characteristic quasi-polynomial (computed on first use)
    source: Any = None      # the DelaySystem it came from (for the lazy expansion)
    N: Any = None           # (L, n, n) neutral matrices of x'(t - h_l) (None: retarded)

    @property
    def is_neutral(self) -> bool:
        return self.N is not None

    @property
    def qp(self) -> QuasiPolynomial:
        """The characteristic quasi-polynomial, expanded on first use (exponential in n for a
        dense state-space system: the matrix path of :mod:`jaxctcr._charfun.matrix` avoids it)."""
        if self._qp is None:
            object.__setattr__(self, "_qp", to_quasi_polynomial(self.source))
        return self._qp

    @property
    def is_state_space(self) -> bool:
        return isinstance(self.source, DelaySystem)

    @property
    def n(self) -> int:
        return self.A0.shape[0]

    @property
    def n_delays(self) -> int:
        return self.E.shape[1]


def as_linear_dde(system: System) -> LinearDDE:
    """The prepared problem every layer works on: the system as x' = A0 x + sum_l A_l x(t - E_l . tau)
    (its quasi-polynomial, kernel arrays and bounds are computed on first use and kept on it).

    Normalised once per system object (systems are immutable): while the LinearDDE is in use, every
    call on the same object returns it, and what one layer derived (the expansion, the JAX arrays,
    kept per user object) the next layer reuses; a LinearDDE is returned as it is. Nothing is stored
    on the user's object (the LinearDDE refers to it, so it is held weakly here)."""
    if isinstance(system, LinearDDE):
        return system
    if not isinstance(system, (DelaySystem, QuasiPolynomial)):
        return _linear_dde(system)          # (raises the TypeError)
    return _PREPARED.get_or_make(system, _linear_dde)


def _linear_dde(system: System) -> LinearDDE:
    if isinstance(system, DelaySystem):
        m = system.n_delays
        return LinearDDE(system.A0, np.asarray(system.delayed), np.eye(m, dtype=np.int64), None, system,
                         None if system.neutral is None else np.asarray(system.neutral))
    if isinstance(system, QuasiPolynomial):
        C = system.coeffs
        n = system.degree
        lead = C[0, 0]
        rows = C[:, 1:] / lead       # s^n + sum_i c_i s^i: coefficients of s^{n-1} .. s^0
        def companion_last_row(r):
            M = np.zeros((n, n))
            M[-1, :] = -r[::-1]
            return M
        A0 = companion_last_row(rows[0])
        A0[np.arange(n - 1), np.arange(1, n)] = 1.0
        A = np.stack([companion_last_row(r) for r in rows[1:]]) if len(rows) > 1 else np.zeros((0, n, n))
        E = system.exponents[1:]
        N = None
        if system.is_neutral:
            # y = (x, ..., x^(n-1)): y' - sum_k N_k y'(t - h_k) = A0 y + sum_k A_k y(t - h_k), with
            # N_k = -lead_k / lead_0 in the last row and column
            N = np.zeros((len(rows) - 1, n, n))
            N[:, -1, -1] = -C[1:, 0] / lead
        return LinearDDE(A0, A, E.reshape(-1, system.n_delays), system, None, N)
    raise TypeError(f"expected a DelaySystem or QuasiPolynomial, got {type(system).__name__}")


def zero_delay_matrix(system: System) -> np.ndarray:
    """The delay-free state matrix A0 + sum_j A_j (its eigenvalues are the roots at tau = 0); for a
    neutral system (I - sum_j E_j)^{-1} (A0 + sum_j A_j), refused where I - sum_j E_j is singular."""
    dde = as_linear_dde(system)
    M = dde.A0 + dde.A.sum(axis=0)
    if dde.N is None:
        return M
    G = np.eye(dde.n) - dde.N.sum(axis=0)
    if np.linalg.cond(G) > 1e12:
        raise NeutralSystemError(
            "at zero delays this neutral system is ill-posed: I - sum_j E_j is singular (the difference "
            "operator is not atomic at zero); use delays > 0, or a difference operator with I - sum_j E_j "
            "invertible")
    return np.linalg.solve(G, M)


# --------------------------------------------------------------------------------------------
# System files (JSON, seconds)
# --------------------------------------------------------------------------------------------
#
# Parsing is strict: a duplicate key, a numeric string or a boolean where a number belongs, an
# integer beyond the float range, NaN/Infinity, nesting deeper than the schema, or a file too big
# for a system are refused with one line naming the field; an unknown field is a warning.

#: System files larger than this are refused (a 1000-state system is ~40 MB of JSON).
MAX_SYSTEM_FILE_BYTES = 64 * 2**20
#: Free-text fields any system file may carry.
METADATA_FIELDS = ("name", "description", "comment")
#: The largest exponent k_j of a quasi-polynomial term.
MAX_EXPONENT = 10**6


class SystemFileWarning(JaxctcrWarning):
    """A system file parsed, but with something the user should look at (e.g. an unknown field)."""


class _BigInt:
    """An integer literal too long for a float, kept for the field check to name."""

    def __init__(self, text):
        self.digits = len(text.lstrip("-"))


class _Duplicate(Exception):
    def __init__(self, key):
        super().__init__(key)
        self.key = key


def _parse_int(text):
    if len(text.lstrip("-")) > 308:          # |v| >= 1e308: no float holds it (and int() may refuse)
        return _BigInt(text)
    return int(text)


def _pairs(pairs):
    seen = set()
    for k, _ in pairs:
        if k in seen:
            raise _Duplicate(k)
        seen.add(k)
    return dict(pairs)


def _describe(v) -> str:
    if isinstance(v, bool):
        return f"the boolean {json.dumps(v)}"
    if isinstance(v, str):
        return f"the string {json.dumps(v[:40])}" + (" (write numbers without quotes)" if _numeric_string(v) else "")
    if v is None:
        return "null"
    if isinstance(v, list):
        return "a list"
    if isinstance(v, dict):
        return "an object"
    if isinstance(v, _BigInt):
        return f"an integer of {v.digits} digits"
    return repr(v)[:40]


def _numeric_string(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def _number(v, where: str, source: str) -> float:
    if isinstance(v, _BigInt):
        raise SystemFileError(f"{source}: {where} is an integer of {v.digits} digits, beyond the float range "
                              "(|x| < 1.8e308)")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SystemFileError(f"{source}: {where} must be a number; got {_describe(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise SystemFileError(f"{source}: {where} is an integer beyond the float range (|x| < 1.8e308)") from None
    if not math.isfinite(x):
        raise SystemFileError(f"{source}: {where} must be a finite number; got {v!r} (beyond the float range?)")
    return x


def _vector(v, where: str, source: str, what: str = "numbers") -> list:
    if not isinstance(v, list):
        raise SystemFileError(f"{source}: {where} must be a list of {what}; got {_describe(v)}")
    return [_number(x, f"{where}[{i}]", source) for i, x in enumerate(v)]


def _matrix(v, where: str, source: str, n: int | None = None) -> np.ndarray:
    """A square n x n matrix of numbers (n from the first row when None)."""
    if not isinstance(v, list) or not v:
        raise SystemFileError(f"{source}: {where} must be a non-empty (n, n) list of lists of numbers; got "
                              f"{_describe(v) if v != [] else 'an empty list'}")
    n = len(v) if n is None else n
    if len(v) != n:
        raise SystemFileError(f"{source}: {where} must have {n} rows (an ({n}, {n}) matrix); got {len(v)}")
    rows = []
    for i, row in enumerate(v):
        if not isinstance(row, list):
            raise SystemFileError(f"{source}: {where}[{i}] must be a row (a list of {n} numbers); got {_describe(row)}")
        if len(row) != n:
            raise SystemFileError(f"{source}: {where}[{i}] must have {n} entries (an ({n}, {n}) matrix, "
                                  f"square); got {len(row)}")
        rows.append([_number(x, f"{where}[{i}][{k}]", source) for k, x in enumerate(row)])
    return np.array(rows, dtype=np.float64).reshape(n, n)


def _matrices(items, field: str, n: int, source, role) -> list:
    """The (n, n) matrices of a list field (``delayed``, ``neutral``); ``role(j)`` says what item j is."""
    out = []
    for j, mat in enumerate(items):
        if not isinstance(mat, list):
            raise SystemFileError(f"{source}: {field}[{j}] must be an ({n}, {n}) matrix ({role(j)}); got {_describe(mat)}")
        out.append(_matrix(mat, f"{field}[{j}]", source, n))
    return out


def _missing(data: dict, field: str, needs: str, source: str):
    """The error for a missing field, naming a misspelt one that is there."""
    typo = next((f"; '{k}' is there: did you mean '{field}'?" for k in data if did_you_mean(k, (field,))), "")
    return SystemFileError(f"{source}: missing field '{field}' ({needs}){typo}")


def _warn_unknown(data: dict, known, where: str, source: str) -> None:
    for key in data:
        if key not in known and key not in METADATA_FIELDS:
            hint = ", ".join(known)
            warnings.warn(f"{source}: unknown field '{where}{key}'{did_you_mean(key, known)} is ignored (the "
                          f"fields here are {hint}; free text: {', '.join(METADATA_FIELDS)})", SystemFileWarning,
                          stacklevel=4)


def system_from_json(data: Any, source: str = "system") -> System:
    """Build a system from the JSON object of a system file (see the README for the schema)."""
    if not isinstance(data, dict):
        raise SystemFileError(f"{source}: the top level must be a JSON object with a 'kind' field; got "
                              f"{_describe(data)}")
    kind = data.get("kind")
    if kind == "state-space":
        for field in ("A0", "delayed"):
            if field not in data:
                raise _missing(data, field, "kind 'state-space' needs A0 and delayed", source)
        _warn_unknown(data, ("kind", "A0", "delayed", "neutral"), "", source)
        A0 = data["A0"]
        if not isinstance(A0, list):
            raise SystemFileError(f"{source}: field 'A0' must be an (n, n) list of lists of numbers; got {_describe(A0)}")
        A0 = _matrix(A0, "A0", source)
        n = A0.shape[0]
        delayed = data["delayed"]
        if not isinstance(delayed, list) or not delayed:
            raise SystemFileError(
                f"{source}: field 'delayed' must be a non-empty list of ({n}, {n}) matrices, one per delay; got "
                f"{_describe(delayed) if delayed != [] else 'an empty list'}")
        mats = _matrices(delayed, "delayed", n, source, lambda j: f"the one of delay tau{j + 1}")
        neutral = None
        if "neutral" in data:
            raw = data["neutral"]
            if not isinstance(raw, list) or len(raw) != len(mats):
                raise SystemFileError(
                    f"{source}: field 'neutral' must be a list of {len(mats)} ({n}, {n}) matrices E_j, one per delay "
                    f"as in 'delayed' (x'(t) - sum_j E_j x'(t - tau_j) = ...); got "
                    f"{_describe(raw) if not isinstance(raw, list) else f'{len(raw)} matrices'}")
            neutral = np.stack(_matrices(raw, "neutral", n, source, lambda j: f"E_{j + 1}, of x'(t - tau{j + 1})"))
        try:
            return DelaySystem(A0, np.stack(mats), neutral)
        except SystemError_ as exc:
            raise SystemFileError(f"{source}: {exc}") from None
    if kind == "quasi-polynomial":
        terms = data.get("terms")
        if not isinstance(terms, list) or not terms:
            raise SystemFileError(
                f"{source}: field 'terms' must be a non-empty list of {{'exponents': [...], 'coeffs': [...]}}"
            )
        _warn_unknown(data, ("kind", "terms"), "", source)
        exps, coeffs = [], []
        for i, t in enumerate(terms):
            if not isinstance(t, dict) or "exponents" not in t or "coeffs" not in t:
                raise SystemFileError(f"{source}: terms[{i}] must be an object with 'exponents' and 'coeffs'")
            _warn_unknown(t, ("exponents", "coeffs"), f"terms[{i}].", source)
            e, c = t["exponents"], t["coeffs"]
            if not isinstance(e, list) or not e:
                raise SystemFileError(f"{source}: terms[{i}].exponents must be a non-empty list of non-negative "
                                      f"integers (one per delay); got {_describe(e) if e != [] else 'an empty list'}")
            for k, v in enumerate(e):
                if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_EXPONENT:
                    raise SystemFileError(
                        f"{source}: terms[{i}].exponents[{k}] must be an integer in 0..{MAX_EXPONENT} "
                        f"(k_j in exp(-s sum_j k_j tau_j)); got {_describe(v)}")
            if not isinstance(c, list) or not c:
                raise SystemFileError(
                    f"{source}: terms[{i}].coeffs must be a non-empty list of real numbers, highest degree first; "
                    f"got {_describe(c) if c != [] else 'an empty list'}")
            coeffs.append(_vector(c, f"terms[{i}].coeffs", source, "real numbers, highest degree first"))
            exps.append(e)
        if len({len(e) for e in exps}) != 1:
            raise SystemFileError(f"{source}: every terms[i].exponents must have the same length m (one per delay)")
        try:
            return QuasiPolynomial(np.array(exps, dtype=np.int64), coeffs)
        except SystemError_ as exc:
            raise SystemFileError(f"{source}: {exc}") from None
    raise SystemFileError(
        f"{source}: field 'kind' must be 'state-space' or 'quasi-polynomial' (a system file may also be "
        "'feedback' or 'identified-rig'); got "
        f"{json.dumps(kind)[:60] if isinstance(kind, (str, int, float, bool)) or kind is None else _describe(kind)}"
    )


def system_to_json(system: System) -> dict:
    return system.to_json()


def _deep_field(text: str) -> str:
    """The top-level field that holds the deepest nesting of a JSON text ('' if none found)."""
    import re

    depth, key, best, best_key = 0, "", -1, ""
    for m in re.finditer(r'"((?:[^"\\]|\\.)*)"\s*(:)?|[\[\]{}]', text):
        tok = m.group(0)
        if tok in "[{":
            depth += 1
            if depth > best:
                best, best_key = depth, key
        elif tok in "]}":
            depth -= 1
        elif m.group(2) and depth == 1:
            key = m.group(1)
    return best_key


def parse_system_text(text: str, source: str = "system") -> System:
    """A system from the text of a JSON system file (strict: see the section comment) of the kinds
    this module knows, ``state-space`` and ``quasi-polynomial``; :func:`jaxctcr.load_system` reads
    every kind (``feedback`` and ``identified-rig`` too)."""
    return system_from_json(read_system_json(text, source), source=source)


def read_system_json(text: str, source: str = "system") -> Any:
    """The JSON value of a system file's text, read strictly (duplicate keys, NaN/Infinity, numbers
    beyond the float range and absurd nesting refused with one line naming the field): what every
    kind's parser starts from."""
    def constant(name):
        raise SystemFileError(f"{source}: {name} is not a number a system file may hold (every entry must be "
                              "finite; JSON has no NaN or Infinity)")

    try:
        data = json.loads(text, object_pairs_hook=_pairs, parse_int=_parse_int, parse_constant=constant)
    except _Duplicate as exc:
        raise SystemFileError(f"{source}: field {exc.key!r} appears more than once in one object (a JSON "
                              "reader would silently keep the last); keep exactly one") from None
    except json.JSONDecodeError as exc:
        raise SystemFileError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        field = _deep_field(text)
        raise SystemFileError(f"{source}: " + (f"field {field!r} is" if field else "the file is")
                              + " nested far deeper than a system file's matrices (3 levels)") from None
    except ValueError as exc:      # e.g. an integer literal beyond Python's digit limit
        raise SystemFileError(f"{source}: not a valid system file ({str(exc).splitlines()[0]})") from None
    return data


# Neutral-system guards: here, at the bottom of the import graph, so that every retarded-only
# computation can refuse a neutral system without importing jaxctcr._roots.neutral (no cycle).

def is_neutral(system) -> bool:
    if isinstance(system, QuasiPolynomial):
        return system.is_neutral
    return bool(getattr(system, "is_neutral", False))


def refuse_neutral(system, what: str) -> None:
    """Raise NeutralSystemError for a neutral system in a retarded-only computation (cheap: no
    determinant expansion)."""
    if is_neutral(system):
        raise NeutralSystemError(
            f"{what} does not support neutral systems yet: its bounds and continuation assume delayed terms of "
            "lower degree. For a neutral system use rightmost_roots (certified roots right of the essential "
            "spectrum, NU, C_D), count_right_roots and essential_spectrum_bound")
