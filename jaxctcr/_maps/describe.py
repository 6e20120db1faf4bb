"""What a jaxctcr result file holds (``jaxctcr info FILE``, :func:`jaxctcr.describe_file`): above the
HDF5 storage (:mod:`jaxctcr._maps.io`) and the tiled sweep (:mod:`jaxctcr._maps.sweep`), whose checkpoint
ledger it reads, so that neither of them imports the other."""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .._core.files import lock_holder
from .h5read import int_attr, json_attr, read, system_attr, text_attr
from .io import ResultFileError, _open, checkpoint_progress, map_fields
from .sweep import checkpoint_status


def _system_summary(text):
    try:
        data = json.loads(text)
    except (TypeError, json.JSONDecodeError):
        return {"kind": "unreadable"}
    if data.get("kind") == "state-space":
        A0 = data.get("A0") or []
        return {"kind": "state-space", "states": len(A0), "delays": len(data.get("delayed") or [])}
    if data.get("kind") == "quasi-polynomial":
        terms = data.get("terms") or [{}]
        return {"kind": "quasi-polynomial", "terms": len(terms),
                "delays": len(terms[0].get("exponents", []))}
    return {"kind": str(data.get("kind"))}


def _shallow(obj, depth: int = 16) -> bool:
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list)):
            if d > depth:
                return False
            stack.extend((x, d + 1) for x in (o.values() if isinstance(o, dict) else o))
    return True


def _attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str):
        try:
            out = json.loads(v)
        except (ValueError, RecursionError):
            return v[:200]
        return out if _shallow(out) else v[:200]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _inherent_attr(fh, path):
    """The map's attribute ``inherent`` (``jaxctcr map --inherent``): the inherent delays of the two
    axes, seconds, as a list of two numbers >= 0; None where the file has none."""
    v = json_attr(fh, "inherent", path, ResultFileError, types=(list,), finite=True)
    if v is None:
        return None
    def seconds(t) -> bool:
        if isinstance(t, bool) or not isinstance(t, (int, float)):
            return False
        try:
            return math.isfinite(float(t)) and t >= 0
        except OverflowError:
            return False

    if len(v) != 2 or not all(seconds(t) for t in v):
        raise ResultFileError(f"{path}: attribute 'inherent' must be a list of the two axes' inherent delays "
                              f"(seconds >= 0), e.g. [0.007, 0.007]; got {json.dumps(v)[:80]}")
    return [float(t) for t in v]


def describe_file(path: str | os.PathLike) -> dict:
    """A JSON-able summary of a jaxctcr result file (map, sweep checkpoint, simulation, ...).

    Nothing in the file is believed: a map's attributes are parsed strictly and its datasets checked
    against its grid (:func:`jaxctcr._maps.io.map_fields`) before anything is summarised."""
    path = os.fspath(path)
    err = ResultFileError
    with _open(path) as fh:
        if "jaxctcr_version" not in fh.attrs and "sweep_signature" not in fh.attrs:
            raise ResultFileError(f"{path}: no jaxctcr_version attribute; not a jaxctcr result file")
        attrs = {k: _attr(v) for k, v in fh.attrs.items()
                 if k not in ("system", "settings", "fixed", "axes", "complete")}
        kind = text_attr(fh, "kind", path, err, default="unknown")
        info = {"file": path, "kind": kind, "jaxctcr_version": attrs.get("jaxctcr_version")}
        if "system" in fh.attrs:
            system_attr(fh, path, err)                  # parsed like a system file: refused if it is not one
            info["system"] = _system_summary(text_attr(fh, "system", path, err))
        progress = checkpoint_progress(fh)
        info["complete"] = progress is None
        if progress is not None:
            info["checkpoint"] = checkpoint_status(fh, path)
            holder = lock_holder(path[:-len(".partial")] if path.endswith(".partial") else path)
            if holder:
                info["checkpoint"]["running"] = holder
        if kind == "map" and "tau1" in fh and "rightmost_re" in fh:
            _, t1, t2, axes, fixed = map_fields(fh, path)
            info["grid"] = {"tau1": [float(t1.min()), float(t1.max()), int(t1.size)],
                            "tau2": [float(t2.min()), float(t2.max()), int(t2.size)],
                            "axes": list(axes), "fixed": {str(k): v for k, v in fixed.items()}}
            inherent = _inherent_attr(fh, path)
            if inherent is not None:
                info["inherent"] = inherent
        if kind == "map" and "tau1" in fh and "rightmost_re" in fh and progress is None:
            re = read(fh, "rightmost_re", path, err, kinds="f")
            im = read(fh, "rightmost_im", path, err, kinds="f")
            neutral = int_attr(fh, "neutral", path, err, default=0, allowed=(0, 1))
            if neutral and "gamma" in fh:
                # a neutral map: stable where gamma is finite (a point whose abscissa no root attains
                # may be stable with rightmost NaN; C_D >= 0 is never stable)
                stable = np.isfinite(read(fh, "gamma", path, err, kinds="f"))
                cd = read(fh, "essential_spectrum_bound", path, err, kinds="f") \
                    if "essential_spectrum_bound" in fh else None
                if cd is not None and np.isfinite(cd).any():
                    info["essential_spectrum_bound"] = [float(np.nanmin(cd)), float(np.nanmax(cd))]
            else:
                stable = (read(fh, "stable", path, err, kinds="biu").astype(bool) if "stable" in fh else re < 0)
            info["stable_fraction"] = float(np.mean(stable))
            if str(attrs.get("method_mode", "")) == "fast" and "estimate_re" in fh:
                # a fast map's answer is an estimate: counted apart and labelled, never as certified
                est = fh["estimate_re"][()]
                with np.errstate(invalid="ignore"):
                    info["estimate"] = {"stable_fraction": float(np.mean(np.isfinite(est) & (est < 0))),
                                        "note": "not certified: the fast mode's Newton continuation estimates"}
            if np.isfinite(re).any():
                i, j = np.unravel_index(np.nanargmin(re), re.shape)
                tau = [0.0] * (len(fixed) + 2)
                for k, v in fixed.items():
                    tau[k - 1] = v
                tau[axes[0] - 1], tau[axes[1] - 1] = float(t1[i]), float(t2[j])
                info["best"] = {"tau": tau, "rightmost": {"re": float(re[i, j]), "im": float(im[i, j])},
                                "gamma": float(-1.0 / re[i, j]) if re[i, j] < 0 else float("inf")}
            info["datasets"] = sorted(fh.keys())
            if "curves" in fh:
                info["curves"] = len(fh["curves"])
        elif kind == "simulation" and "summary" in fh:
            info["tau"] = fh["taus"][()].tolist() if "taus" in fh else None
            if "t" in fh:
                t = fh["t"][()]
                info["duration"] = float(t[-1] - t[0]) if t.size else 0.0
            info["summary"] = {k: np.asarray(v[()]).tolist() for k, v in fh["summary"].items()}
            info["datasets"] = sorted(fh.keys())
        else:
            info["datasets"] = sorted(fh.keys())
        settings = json_attr(fh, "settings", path, err, default=None)
        info["settings"] = settings if settings is not None else \
            {k[7:]: v for k, v in attrs.items() if k.startswith("method_")}
        return info


# --------------------------------------------------------------------------------------------
# CTCR regions and curves: /nu, /stable and /curves/ in the same map file
# --------------------------------------------------------------------------------------------
#
#   /nu                 (n1, n2) int32, unstable roots by CTCR (D-subdivision), axis 0 along tau1
#   /stable             (n1, n2) bool, NU = 0 (and no persistent root at s = 0)
#   /curves/            attrs: crossing_frequencies (I, 2) rad/s, omega_max, method, window (m, 2) s,
#                       free (1-based), fixed (JSON), nu0, nu_origin, zero_root
#                       a neutral system's map also: strongly_stable (0/1), strong_stability (why), gamma0;
#                       where not strongly stable (nu = -1 everywhere) /curves/not_strongly_stable/ with
#                       essential_spectrum_bound, essential_spectrum_nominal (n1, n2) 1/s,
#                       nu_infinite, nu_infinite_nominal (n1, n2) bool
#   /curves/curve_000/  tau (P, m) s, omega (P) rad/s, rt (P, m) int8, kernel (P) uint8,
#                       degenerate (P) uint8, re_ds_dtau (P, m) 1/s^2 (Re ds/dtau_j, for the arrows)
