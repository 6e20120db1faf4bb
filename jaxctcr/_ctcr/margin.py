"""The delay margin along a ray of delays: the first imaginary-axis root met on tau = at + t d.

For a system at the delays ``at`` (seconds) and a direction d (seconds per unit of t, every d_j >= 0
when delays can only be added, but any real d is accepted), the margin is the smallest t >= 0 at
which the characteristic equation has a root s = i omega (omega > 0):

    CE(i omega; at + t d) = det M(i omega, t) = 0,
    M(s, t) = s (I - sum_l N_l z_l) - A0 - sum_l A_l z_l,   z_l = exp(-s h_l),  h_l = E_l . (at + t d)

(the system in the package's common form, :func:`jaxctcr.as_linear_dde`; N = 0 for a retarded one).
It is computed without the spectral engine: the (omega, t) rectangle [0, omega_max] x [0, t_max]
(omega_max the proven crossing-frequency bound :func:`jaxctcr.omega_bound`) is sampled on a grid fine
enough that every term's phase moves less than :data:`PHASE_STEP` rad from one sample to the next;
each cell around which the phase of det M winds is a candidate, refined by Newton's method on the
two real equations Re, Im det M = 0 in (omega, t) (the step solves tr(M^-1 dM) . delta = -1, free of
the determinant's scale) and accepted where the smallest singular value of M is below
:data:`ROOT_TOL` times the scale of its terms (|s| (1 + sum ||N_l||) + ||A0|| + sum ||A_l||). The root tendency along the ray, sgn Re(ds/dt) at the crossing,
comes from the singular vectors (ds/dt = -(y^H M_t x) / (y^H M_s x)): +1 the pair moves right.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial

import numpy as np

# the package's private layers, in one place
from .._core import system as _S
from .._core.results import FieldsJson

#: The largest phase change of any term between neighbouring grid samples (rad).
PHASE_STEP = 0.25
#: A crossing is accepted where sigma_min(M) <= ROOT_TOL * (the scale of M's terms).
ROOT_TOL = 1e-9
#: At least this many frequency samples.
MIN_OMEGA_SAMPLES = 1000
#: The largest number of grid cells searched (a larger request is refused with the fix).
MAX_CELLS = 2 * 10**7


class MarginError(_S.SystemError_):
    """A delay-margin request that cannot run (a ValueError)."""


@dataclasses.dataclass(frozen=True, eq=False)
class DelayMargin(FieldsJson):
    """The first crossing of the imaginary axis along tau = at + t d.

    Attributes:
        at: (m,) the start, seconds; direction: (m,) d, seconds per unit of t.
        margin: the smallest t >= 0 (in units of t: the delays move by t d seconds) with a root at
            i omega, or None where none lies in [0, t_max].
        tau: (m,) the delays of that crossing, seconds (None with the margin).
        omega: its frequency, rad/s (None with the margin).
        root_tendency: sgn Re(ds/dt) there: +1 the roots move into the right half plane as t grows.
        crossings: every crossing found on [0, t_max], by t: {t, tau, omega, root_tendency}.
        t_max, omega_max: the searched rectangle (omega_max: the proven bound).
        zero_root: s = 0 is a root at every delay point (then no point is asymptotically stable).
        stable_at_start: the certified spectral answer at ``at`` (rightmost root left of the
            axis), None where it could not be certified or was not asked for.
        grid: (omega samples, t samples) of the search.
    """

    system: Any
    at: np.ndarray
    direction: np.ndarray
    margin: float | None
    tau: Any
    omega: float | None
    root_tendency: int | None
    crossings: list
    t_max: float
    omega_max: float
    zero_root: bool
    stable_at_start: bool | None
    grid: tuple

    def describe(self) -> str:
        d = ", ".join(f"{v:g}" for v in self.direction)
        a = ", ".join(f"{v:g}" for v in self.at)
        if self.zero_root:
            return "s = 0 is a root at every delay point: no delay point of this system is asymptotically stable"
        if self.margin is None:
            return (f"no imaginary-axis root on tau = ({a}) + t ({d}) s for t in [0, {self.t_max:g}] "
                    f"(omega <= {self.omega_max:.6g} rad/s)")
        tau = ", ".join(f"{v:.6g}" for v in self.tau)
        move = {1: "destabilising", -1: "stabilising", 0: "tangent"}[self.root_tendency]
        what = {True: "delay margin", False: "first crossing (not a delay margin: the loop is not stable at the start)",
                None: "first crossing (a delay margin if the loop is stable at the start, which was not certified)"}
        return (f"{what[self.stable_at_start]} t* = {self.margin:.8g} along ({d}) s from ({a}) s: tau = ({tau}) s, "
                f"omega = {self.omega:.8g} rad/s, {move} (RT = {self.root_tendency:+d})")

    def plot(self, ax=None):
        """The ray and its crossings in the (tau1, tau2) plane (two delays) or against t (others),
        delays in seconds. Returns {"fig", "ax"}."""
        import matplotlib.pyplot as plt

        if ax is None:
            fig, ax = plt.subplots(figsize=(5.0, 4.0), constrained_layout=True)
        else:
            fig = ax.figure
        ts = np.array([c["t"] for c in self.crossings])
        if self.at.size == 2:
            end = self.at + self.t_max * self.direction
            ax.plot([self.at[0], end[0]], [self.at[1], end[1]], "k-", lw=1, label="ray")
            ax.plot(*self.at, "ko", label="start")
            if ts.size:
                pts = self.at + ts[:, None] * self.direction
                ax.plot(pts[:, 0], pts[:, 1], "x", color="tab:red", label="crossings")
            if self.margin is not None:
                ax.plot(*self.tau, "o", mfc="none", mec="tab:red", ms=10, label="margin")
            ax.set_xlabel(r"$\tau_1$ (s)")
            ax.set_ylabel(r"$\tau_2$ (s)")
        else:
            ax.axhline(0, color="k", lw=0.8)
            om = [c["omega"] for c in self.crossings]
            ax.plot(ts, om, "x", color="tab:red", label="crossings")
            ax.set_xlabel("t (delays = at + t d, s)")
            ax.set_ylabel(r"$\omega$ (rad/s)")
        ax.set_title("delay margin: " + ("none found" if self.margin is None else f"t* = {self.margin:.6g}"))
        ax.legend(loc="best", fontsize="small")
        return {"fig": fig, "ax": ax}


def _matrices(dde, at, d):
    A = np.asarray(dde.A).reshape(-1, dde.n, dde.n)
    E = np.asarray(dde.E).reshape(A.shape[0], -1).astype(np.float64)
    N = np.zeros_like(A) if dde.N is None else np.asarray(dde.N).reshape(A.shape)
    return A, N, E @ at, E @ d


def _M(dde, A, N, h0, c, s, t):
    """M(s, t) and its derivatives in s and t, for arrays s, t of one shape (..., n, n)."""
    s = np.asarray(s, dtype=np.complex128)[..., None, None]
    t = np.asarray(t, dtype=np.float64)[..., None, None]
    I = np.eye(dde.n)
    M = s * I - dde.A0
    Ms = np.broadcast_to(I, M.shape).astype(np.complex128)
    Mt = np.zeros_like(M)
    for l in range(A.shape[0]):
        h = h0[l] + t * c[l]
        z = np.exp(-s * h)
        P = s * N[l] + A[l]                   # the coefficient of z_l in -M (plus s N_l z_l)
        M = M - P * z
        Ms = Ms - N[l] * z + P * h * z
        Mt = Mt + P * s * c[l] * z
    return M, Ms, Mt


def _newton(dde, A, N, h0, c, w, t, iters=40):
    for _ in range(iters):
        M, Ms, Mt = _M(dde, A, N, h0, c, 1j * w, t)
        try:
            Ts = np.trace(np.linalg.solve(M, Ms))
            Tt = np.trace(np.linalg.solve(M, Mt))
        except np.linalg.LinAlgError:
            break
        Tw = 1j * Ts                            # d/d omega = i d/ds
        J = np.array([[Tw.real, Tt.real], [Tw.imag, Tt.imag]])
        try:
            dw, dt = np.linalg.solve(J, [-1.0, 0.0])
        except np.linalg.LinAlgError:
            break
        if not (np.isfinite(dw) and np.isfinite(dt)):
            break
        w, t = w + dw, t + dt
        if abs(dw) <= 1e-14 * max(abs(w), 1.0) and abs(dt) <= 1e-14 * max(abs(t), 1.0):
            break
    return w, t


def _tendency(dde, A, N, h0, c, w, t):
    """(sigma_min(M) / the scale of its terms, sgn Re ds/dt) at s = i w on the ray."""
    M, Ms, Mt = _M(dde, A, N, h0, c, 1j * w, t)
    U, S, Vh = np.linalg.svd(M)
    x, y = Vh[-1].conj(), U[:, -1]
    ds_dt = -(y.conj() @ Mt @ x) / (y.conj() @ Ms @ x)
    re = float(ds_dt.real)
    # the scale of M's terms: |s| + ||A0|| + sum_l ||s N_l + A_l|| (|z_l| = 1 on the axis)
    scale = abs(w) * (1 + sum(np.linalg.norm(Nl, 2) for Nl in N)) + np.linalg.norm(dde.A0, 2) \
        + sum(np.linalg.norm(Al, 2) for Al in A)
    return float(S[-1] / max(scale, 1e-300)), (0 if abs(re) <= 1e-9 * abs(ds_dt) else int(np.sign(re)))


def delay_margin(system: DelaySystem | QuasiPolynomial, at: ArrayLike, direction: ArrayLike, *, t_max: float | None = None, check_start: bool = True) -> DelayMargin:
    """The first t >= 0 at which tau = at + t * direction puts a root on the imaginary axis.

    Arguments:
        system: a DelaySystem (retarded or neutral; a feedback loop) or a QuasiPolynomial, m delays.
        at: (m,) the starting delays, seconds (>= 0).
        direction: (m,) d, not all 0; along it the delays are at + t d (>= 0 on the searched ray).
        t_max: the end of the search (default: the t at which the largest delay has grown by 1 s
            or doubled, whichever is more).
        check_start: ask the certified spectral engine whether ``at`` is stable (stable_at_start).

    Returns a :class:`DelayMargin` (margin, tau, omega, root_tendency, every crossing, ``to_json()``).
    """
    dde = _S.as_linear_dde(system)
    m = dde.n_delays
    at = _S.check_taus(at, m, "at").reshape(m)
    try:
        d = np.asarray(direction, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise MarginError(f"direction must be {m} numbers (seconds per unit of t, one per delay)") from None
    if d.shape != (m,) or not np.all(np.isfinite(d)):
        raise MarginError(f"direction must be {m} finite numbers (one per delay); got {np.asarray(direction).tolist()}")
    if not np.any(d != 0):
        raise MarginError("direction is all zeros: give the delays' rates of change along the ray, e.g. 1 0")
    growth = np.max(np.abs(d))
    if t_max is None:
        t_max = max(1.0, float(np.max(at))) / growth
    t_max = float(t_max)
    if not (math.isfinite(t_max) and t_max > 0):
        raise MarginError(f"t_max must be a positive finite number; got {t_max!r}")
    # the ray must stay in the delays' domain: t_max at most where a delay would reach 0
    neg = d < 0
    if np.any(neg):
        limit = float(np.min(at[neg] / -d[neg]))
        if limit <= 0:
            raise MarginError(f"direction {d.tolist()} makes a delay negative at once (at = {at.tolist()} s); "
                              "delays stay >= 0: give a direction with d_j >= 0 where at_j = 0")
        t_max = min(t_max, limit)
    A, N, h0, c = _matrices(dde, at, d)
    wmax = float(_omega_bound(system))
    zero_root = _zero_root(dde, A, N, h0, c)
    hmax = float(np.max(np.abs(h0) + t_max * np.abs(c), initial=0.0))
    cmax = float(np.max(np.abs(c), initial=0.0))
    nw = int(math.ceil(wmax * max(hmax, 1e-300) / PHASE_STEP)) + 1
    nw = max(nw, MIN_OMEGA_SAMPLES)                      # the delay-free part's phase, near lightly damped poles
    nt = max(int(math.ceil(wmax * cmax * t_max / PHASE_STEP)) + 1, 50)
    if nw * nt > MAX_CELLS:
        raise MarginError(f"the search grid ({nw} frequencies x {nt} steps along the ray) exceeds {MAX_CELLS:.2g} cells: "
                          f"give a smaller t_max (now {t_max:g}) or start closer to the crossing")
    ws = np.linspace(0.0, wmax * (1 + 2.0 / nw), nw + 2)   # past the bound: a root on it is inside a cell
    ts = np.linspace(0.0, t_max, nt)
    cand = _candidates(dde, A, N, h0, c, ws, ts)
    found = []
    for i, j in cand:
        w0, t0 = 0.5 * (ws[i] + ws[i + 1]), 0.5 * (ts[j] + ts[j + 1])
        w, t = _newton(dde, A, N, h0, c, w0, t0)
        if not (np.isfinite(w) and np.isfinite(t)):
            continue
        w = abs(w)
        if not (-1e-12 * max(t_max, 1) <= t <= t_max * (1 + 1e-12)) or w > wmax * (1 + 1e-9) or w <= 1e-9 * wmax:
            continue
        gap, rt = _tendency(dde, A, N, h0, c, w, t)
        if gap > ROOT_TOL:
            continue
        t = max(t, 0.0)
        if any(abs(t - f["t"]) <= 1e-9 * max(t_max, 1) and abs(w - f["omega"]) <= 1e-7 * max(w, 1) for f in found):
            continue
        found.append({"t": float(t), "tau": [float(v) for v in at + t * d], "omega": float(w), "root_tendency": rt})
    found.sort(key=lambda f: (f["t"], f["omega"]))
    first = found[0] if found and not zero_root else None
    stable = None
    if check_start:
        stable = _stable_at(system, at)
    return DelayMargin(system=system, at=at, direction=d, margin=None if first is None else first["t"],
                       tau=None if first is None else np.asarray(first["tau"]),
                       omega=None if first is None else first["omega"],
                       root_tendency=None if first is None else first["root_tendency"], crossings=found,
                       t_max=t_max, omega_max=wmax, zero_root=zero_root, stable_at_start=stable, grid=(nw, nt))


def _candidates(dde, A, N, h0, c, ws, ts, rows: int = 32):
    """Cells (i, j) of the (omega, t) grid around which the phase of det M winds (or on whose corner
    det M is exactly 0)."""
    out = set()
    for j0 in range(0, ts.size - 1, rows):
        tt = ts[j0:j0 + rows + 1]
        W, T = np.meshgrid(ws, tt, indexing="ij")
        M, _, _ = _M(dde, A, N, h0, c, 1j * W, T)
        sign, logdet = np.linalg.slogdet(M)
        ph = np.angle(sign)                                    # (nw, len(tt)) phases of det M
        bad = ~np.isfinite(logdet)
        wrap = lambda a, b: np.angle(np.exp(1j * (b - a)))     # noqa: E731  (the wrapped difference)
        wind = (wrap(ph[:-1, :-1], ph[1:, :-1]) + wrap(ph[1:, :-1], ph[1:, 1:])
                + wrap(ph[1:, 1:], ph[:-1, 1:]) + wrap(ph[:-1, 1:], ph[:-1, :-1]))
        hit = (np.abs(wind) > np.pi) | bad[:-1, :-1] | bad[1:, :-1] | bad[:-1, 1:] | bad[1:, 1:]
        out.update((int(i), int(j0 + j)) for i, j in zip(*np.nonzero(hit)))
    return sorted(out, key=lambda ij: (ij[1], ij[0]))


def _zero_root(dde, A, N, h0, c) -> bool:
    M, _, _ = _M(dde, A, N, h0, c, 0.0, 0.0)
    S = np.linalg.svd(M, compute_uv=False)
    scale = np.linalg.norm(dde.A0, 2) + sum(np.linalg.norm(Al, 2) for Al in A)
    return bool(S[-1] <= ROOT_TOL * max(scale, 1e-300))


def _omega_bound(system):
    from .problem import omega_bound

    return omega_bound(system)


def _stable_at(system, at):
    import warnings

    from .._roots.rightmost import rightmost_roots

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rr = rightmost_roots(system, at[None, :], count=1, progress=False)
    if not bool(np.asarray(rr.verified).reshape(-1)[0]):
        return None
    return bool(np.asarray(rr.stable).reshape(-1)[0])
