"""The spectrum at one delay point: the rightmost roots in the complex plane. Plot functions take
``ax=``, return their handles, and never compute."""

from __future__ import annotations

import numpy as np


def _delays_text(tau) -> str:
    """(0.026, 0) s: seconds to 6 significant digits, no float noise."""
    return "(" + ", ".join(f"{float(v):.6g}" for v in np.ravel(tau)) + ") s"


def _both_members(z):
    """The roots of a conjugate pair are stored once (Im >= 0): draw both members."""
    z = np.asarray(z, dtype=np.complex128)
    z = z[np.isfinite(z)]
    return np.concatenate([z, np.conj(z[np.abs(z.imag) > 0])])


def plot_spectrum(res, index: int = 0, ax=None):
    """The roots of point ``index`` (C order over ``res.taus[..., :]``) of a ``RightmostRoots``.

    A certified point: its roots (filled circles), the certificate's line Re s = sigma (dashed; no
    root lies right of it that is not drawn) and NU in the title. An unknown point: its candidates
    (open red diamonds, labelled "not certified"), no line and "NU unknown" in the title. Re s = 0 is
    drawn solid grey; a neutral system's essential spectrum bound C_D dotted. Axes in 1/s."""
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(6.0, 4.8), constrained_layout=True)
    taus = np.asarray(res.taus, dtype=np.float64)
    taus = taus.reshape(-1, taus.shape[-1])
    n = taus.shape[0]
    if not -n <= int(index) < n:
        raise IndexError(f"index {index}: the result holds {n} delay points (0..{n - 1})")
    i = int(index) % n
    k = np.shape(res.roots)[-1]
    flat = lambda a: np.ravel(np.asarray(a))                        # noqa: E731
    ok = bool(flat(res.verified)[i])
    roots = np.asarray(res.roots).reshape(-1, k)[i]
    cand = (np.asarray(res.candidates).reshape(-1, k)[i] if res.candidates is not None
            else np.full(k, np.nan + 0j))
    line = float(flat(res.certificate_line)[i]) if res.certificate_line is not None else np.nan
    nu = flat(res.nu)[i]
    handles = {"ax": ax, "roots": None, "candidates": None, "certificate_line": None, "axis": None}
    handles["axis"] = ax.axvline(0.0, color="0.5", lw=1.0, label="Re s = 0")
    if ok:
        z = _both_members(roots)
        (handles["roots"],) = ax.plot(z.real, z.imag, "o", color="tab:blue", ms=6,
                                      label=f"certified roots ({z.size})")
        if np.isfinite(line):
            handles["certificate_line"] = ax.axvline(line, color="k", ls="--", lw=1.0,
                                                     label=f"certificate line Re s = {line:.4g}")
        nu_txt = "NU = infinite" if not np.isfinite(nu) else f"NU = {int(nu)}"
    else:
        z = _both_members(cand)
        (handles["candidates"],) = ax.plot(z.real, z.imag, "D", mfc="none", color="tab:red", ms=6,
                                           label=f"candidates, not certified ({z.size})")
        diag = str(flat(res.diagnosis)[i]).split(":")[0] if res.diagnosis is not None else "unknown"
        nu_txt = f"NU unknown (not certified: {diag})"
    cd = getattr(res, "essential_spectrum_bound", None)            # a neutral system's C_D
    handles["essential_spectrum_bound"] = None
    if cd is not None and np.isfinite(flat(cd)[i]):
        handles["essential_spectrum_bound"] = ax.axvline(
            float(flat(cd)[i]), color="tab:purple", ls=":", lw=1.2,
            label=f"essential spectrum bound C_D = {float(flat(cd)[i]):.4g}")
    ax.axhline(0.0, color="0.85", lw=0.8, zorder=0)
    ax.set_xlabel("Re s (1/s)")
    ax.set_ylabel("Im s (1/s)")
    ax.set_title(rf"rightmost roots at $\tau$ = {_delays_text(taus[i])}, {nu_txt}", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    return handles
