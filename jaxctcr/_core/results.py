"""The conventions every result object follows, and the JSON writers they share.

Every result (``RightmostRoots``, ``DominantMap``, ``StabilityMap``, ``CrossingCurves``,
``StabilityIntervals``, ``ScheduleResult``, ``SimulationResult``, ...) is an immutable value, in the
manner of diffrax's ``Solution`` and scipy's ``OptimizeResult``:

* a frozen dataclass (or a NamedTuple for the small tuples ``CrossingSet`` and ``DecayGradient``);
  a changed copy is made with :func:`dataclasses.replace`;
* ``to_json()``: a dict (``RightmostRoots``: a list of one dict per point) that :func:`json.dumps`
  writes with ``allow_nan=False`` (NaN and inf become ``null``), the very object the command line
  prints with ``--json``; ``summary()`` is the older name
  where it existed and returns the same;
* ``settings`` where the computation has options worth recording (what ran); ``notes`` (a tuple of
  sentences) where the answer comes with something to know;
* one name for one thing, the name the files use (the table on the results page of the
  documentation); an older attribute name stays as a property that warns (:func:`renamed`);
* ``plot()`` where a figure exists. Files are written and read by the free functions of
  :mod:`jaxctcr._maps.io` (``write_map``/``read_map``, ``write_stability``/``read_stability``): I/O in its
  own module, which imports the result classes to read them back (a ``to_hdf5`` method on a map would
  make the two modules import each other). ``SimulationResult.to_hdf5`` / ``load_simulation`` predate
  this and stay.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np

from .errors import reason_summary


def renamed(new: str, old: str) -> property:
    """A read-only property ``old`` that returns attribute ``new`` (the same object) and warns
    :class:`DeprecationWarning` naming the new name."""

    def get(self):
        warnings.warn(f"{type(self).__name__}.{old} is deprecated; use .{new} (the same value, the name "
                      "the files use)", DeprecationWarning, stacklevel=2)
        return getattr(self, new)

    return property(get, doc=f"Deprecated alias of ``{new}``.")


def json_number(v):
    """A float for JSON: None for NaN and +/- inf (JSON has neither)."""
    v = float(v)
    return v if math.isfinite(v) else None


def root_json(z) -> dict:
    """One root of a conjugate pair, as the CLI prints it: {"re", "im"} with im >= 0."""
    return {"re": float(z.real), "im": float(abs(z.imag))}


def roots_json(res) -> list:
    """The JSON of ``jaxctcr roots --json``: one dict per delay point of a ``RightmostRoots`` or a
    ``NeutralRightmostRoots`` (flattened in C order).

    Keys: tau, roots, nu (null where unknown or infinite), verified, multiple, diagnosis,
    candidates (unknown points only), essential_spectrum_bound (null for a retarded system) and
    essential_spectrum; for a neutral system also essential_spectrum_nominal, certificate_line,
    rightmost_attained, chain_side and, where C_D >= 0, nu_infinite (why NU is infinite).
    """
    neutral = hasattr(res, "essential_spectrum_bound")
    taus = np.asarray(res.taus, dtype=np.float64)
    taus = taus.reshape(-1, taus.shape[-1])
    k = res.roots.shape[-1]
    roots_all = np.asarray(res.roots).reshape(-1, k)
    cand_all = np.asarray(res.candidates).reshape(-1, k) if res.candidates is not None else roots_all
    mult_all = np.asarray(res.multiple).reshape(-1, k)
    flat = lambda a: np.ravel(np.asarray(a))                        # noqa: E731
    verified, nu, diagnosis = flat(res.verified), flat(res.nu), flat(res.diagnosis)
    if neutral:
        cd_all, cn_all = flat(res.essential_spectrum_bound), flat(res.essential_spectrum_nominal)
        line_all, att_all = flat(res.certificate_line), flat(res.rightmost_attained)
        side_all, inf_all = flat(res.chain_side), flat(res.nu_infinite)
    out = []
    for i in range(taus.shape[0]):
        ok = bool(verified[i])
        roots = [root_json(z) for z in roots_all[i] if np.isfinite(z)]
        infinite = neutral and bool(inf_all[i])
        o = {"tau": [float(v) for v in taus[i]], "roots": roots,
             "nu": int(nu[i]) if ok and not infinite else None,
             "verified": ok, "multiple": [bool(v) for v in mult_all[i][:len(roots)]] if ok else [],
             "diagnosis": str(diagnosis[i])}
        if not ok:
            o["candidates"] = [root_json(z) for z in cand_all[i] if np.isfinite(z)]
        # the essential spectrum: null for a retarded system (none), else C_D (robust bound)
        cd = float(cd_all[i]) if neutral else -np.inf
        o["essential_spectrum_bound"] = json_number(cd)
        if not neutral:
            o["essential_spectrum"] = "none (retarded system)"
        else:
            o["essential_spectrum"] = ("none at this point (no neutral term with a delay > 0)" if not np.isfinite(cd)
                                       else "strongly stable (C_D < 0)" if cd < 0 else "not strongly stable (C_D >= 0)")
            o["essential_spectrum_nominal"] = json_number(cn_all[i])
            o["certificate_line"] = float(line_all[i]) if ok and not infinite else None
            o["rightmost_attained"] = bool(att_all[i])
            o["chain_side"] = str(side_all[i]) or None
            if infinite:
                o["nu_infinite"] = (f"the essential spectrum bound C_D = {cd:.6g} >= 0: infinitely many roots with "
                                    "Re s >= 0 (NU is infinite, the point is not stable)")
        out.append(o)
    return out


def jsonable(v):
    """``v`` as JSON values: arrays to nested lists, complex numbers to {"re", "im"}, NaN/inf to
    None, numpy scalars to Python ones, dicts/tuples/lists element by element."""
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return [jsonable(x) for x in v] if v.ndim else jsonable(v[()])
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return json_number(v)
    if isinstance(v, (complex, np.complexfloating)):
        return {"re": json_number(v.real), "im": json_number(v.imag)}
    if v is None or isinstance(v, str):
        return v
    return str(v)


class FieldsJson:
    """``to_json()`` for a small result dataclass: every field (the ``system`` aside) through
    :func:`jsonable`."""

    def to_json(self) -> dict:
        return {f.name: jsonable(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "system"}


# --------------------------------------------------------------------------------------------
# Per-point certified results: the common base and the rightmost-roots value
# --------------------------------------------------------------------------------------------

def _gamma(re, verified):
    re = np.asarray(re, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(re < 0, -1.0 / np.where(re < 0, re, -1.0), np.inf)
    return np.where(np.asarray(verified, dtype=bool) & np.isfinite(re), g, np.nan)


def freeze_arrays(obj) -> None:
    """Replace every ndarray field of the frozen dataclass ``obj`` by a read-only view of it (the
    caller's arrays stay writable; the result's cannot be changed in place)."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, np.ndarray) and v.flags.writeable:
            v = v.view()
            v.flags.writeable = False
            object.__setattr__(obj, f.name, v)


class CertifiedPoints:
    """What every result with per-point certificates shares (needs ``rightmost``, ``verified``
    and ``diagnosis``): nothing uncertified looks certified."""

    @property
    def gamma(self) -> np.ndarray:
        """Dominant time constant -1/Re(s_dom) (eq. (25)), seconds: +inf where a certified point is
        not asymptotically stable, NaN where unknown."""
        return _gamma(self.rightmost.real, self.verified)

    @property
    def stable(self) -> np.ndarray:
        """True only where certified with NU = 0 and Re(s_dom) < 0 (an unknown point is never
        stable; NU is the proven count, :mod:`jaxctcr._roots.axis`, so a root whose error bound reaches
        Re s = 0 never makes a point stable by its sign alone)."""
        nu = getattr(self, "nu", None)
        if nu is None:
            nu = getattr(self, "nu_spectral", None)
        with np.errstate(invalid="ignore"):
            st = np.asarray(self.verified, dtype=bool) & (self.rightmost.real < 0)
            return st if nu is None else st & (np.asarray(nu) == 0)

    @property
    def n_unknown(self) -> int:
        return int(np.size(self.verified) - np.count_nonzero(self.verified))

    def reasons(self) -> dict:
        """{reason: number of unknown points}."""
        return reason_summary(self.diagnosis)


@dataclasses.dataclass(frozen=True, eq=False)
class RightmostRoots(CertifiedPoints):
    """The k rightmost characteristic roots at every delay point.

    Every point is either **certified** (``verified``) or **unknown**: at an unknown point
    ``roots``, ``nu`` and ``gamma`` are NaN and ``stable`` is False; ``diagnosis`` says why.

    Attributes:
        taus: (..., m) delays, seconds.
        roots: (..., k) complex128, rightmost first, one member of each conjugate pair (Im >= 0);
            NaN where fewer than k distinct roots were found, and at unknown points.
        nu: (...) float64: the number of roots with Re s > 0 (both members of a pair, with
            multiplicity), an exact integer where verified, NaN where unknown.
        verified: (...) the argument-principle count right of the certificate line agreed with
            the polished roots (no root lies right of the k-th one that is not listed).
        multiple: (..., k) the root is numerically multiple (Newton loses half the digits there;
            its accuracy is then about sqrt(eps) rather than 1e-8 relative).
        residual: (..., k) backward error |CE| / sum_k sum_i |c_ki| |s|^i |e^{-s h_k}|.
        order: (...) collocation order N of the last level the point went through (a point
            started from a neighbour's roots, see :data:`WARM_STRIDE`: its seed's).
        certificate_line: (...) the abscissa sigma of the certificate (NaN where unknown).
        candidates: (..., k) the polished roots found at every point, certified or not (at an
            unknown point: the best guess, which may miss roots further right).
        diagnosis: (...) '' where certified, else ``'<reason>: <detail>'`` with reason one of
            line, missed-root, cluster, overflow, residual, no-candidate, not-verified, on-axis.
    """

    taus: np.ndarray
    roots: np.ndarray
    nu: np.ndarray
    verified: np.ndarray
    multiple: np.ndarray
    residual: np.ndarray
    order: np.ndarray
    certificate_line: np.ndarray
    candidates: np.ndarray = None
    diagnosis: np.ndarray = None

    def __post_init__(self):
        freeze_arrays(self)

    def to_json(self) -> list:
        """A list (not a dict, unlike the other results) of one dict per point, in C order over the
        points: what ``jaxctcr roots --json`` prints; see :func:`jaxctcr._core.results.roots_json`."""
        return roots_json(self)

    @property
    def rightmost(self) -> np.ndarray:
        return self.roots[..., 0]

    def plot(self, index: int = 0, ax=None):
        """The roots of one point (``index``, C order over the points) in the complex plane: see
        :func:`jaxctcr._plot.spectrum.plot_spectrum`."""
        from .._plot.spectrum import plot_spectrum
        return plot_spectrum(self, index=index, ax=ax)
