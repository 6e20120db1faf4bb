"""Time-domain simulation of any linear delay system, retarded or neutral, batched over delay points.

The system is taken in the common form of the package (:func:`jaxctcr.as_linear_dde`):

    x'(t) - sum_l N_l x'(t - h_l) = A0 x(t) + sum_l A_l x(t - h_l) + B w(t),   h_l = E_l . tau,

a state-space :class:`jaxctcr.DelaySystem` (E = I; N_l = E_l of a neutral one), a feedback loop
(:func:`jaxctcr._core.feedback.feedback`: A0 = A, A_l = B K_l C, its inputs B), or a quasi-polynomial
in its companion form (x = (y, y', ..., y^(n-1)), the input forcing sum_k p_k(D) y(t - h_k) = w).
The inputs B: a feedback loop's own B; a plain state-space system's states (B = I, input j pushes
state j); a quasi-polynomial's single input.

The method: the difference form z = x - sum_l N_l x(t - h_l) obeys z' = A0 x + sum_l A_l x(t - h_l) +
B w with x = z + sum_l N_l x(t - h_l), so classical fourth-order Runge-Kutta on a fixed step dt
advances z and the delayed values come from a buffer of x by cubic Lagrange interpolation on four
grid points (fourth order where x is smooth; the stencils that straddle the kinks a delay carries
forward, x'' jumping at t = h_l, make the whole third order in the step, second order after an
impulse, whose jump leaves kinks of x at t = h_l); the history is sampled on the same grid (queries before t = 0 use it,
those after use the solution only, so a jump or kink at t = 0, e.g. an impulse, costs no accuracy).
Every positive delay is at least 4 dt (the step is shortened to fit), so the interpolation never
reaches into the step being taken; a delay of exactly 0 is an instantaneous term (retarded only).
A neutral system carries its discontinuities forward to t = h_l, 2 h_l, ...; across them the
interpolation is first order. One ``lax.scan`` over the steps, ``vmap`` over the delay points,
float64 throughout.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

    from .._core.system import DelaySystem, QuasiPolynomial

import numpy as np

# the package's private layers, in one place
from .._core import system as _S
from .._core.results import json_number
from .._core.validate import check_taus, integer, number

#: The forcings of :func:`simulate_linear`.
FORCINGS = (None, "step", "impulse")
#: Refuse simulations whose trajectories would take more memory than this (bytes).
MAX_TRAJECTORY_BYTES = 2 * 2**30
#: The default step: 0.1 / (||A0|| + sum_l ||A_l||) (RK4's accuracy scale), at most duration / 500.
STEP_SCALE = 0.1
#: The file format of :func:`write_linear_simulation` (HDF5 attribute / JSON field ``format``).
FORMAT = "jaxctcr.linear-simulation/1"


class SimulationInputError(_S.SystemError_):
    """A simulation request that cannot run (a ValueError)."""


# --------------------------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class LinearSimulation:
    """Trajectories of a linear delay system at P delay points.

    Attributes:
        system: the system simulated.
        taus: (P, m) delays, seconds.
        t: (N + 1,) times, seconds, from 0 to the duration in steps of ``settings['dt']``.
        x: (P, N + 1, n) the state (a quasi-polynomial: y and its n - 1 derivatives).
        labels: n names of the states.
        settings: what ran: dt, steps, forcing, input (1-based), amplitude, history, method.
        notes: sentences to know (e.g. the first-order accuracy at a neutral system's jumps).
        steady_state: (n,) the equilibrium a step drives the state to, -(A0 + sum_l A_l)^-1 B w
            (None without a step, or where that matrix is singular: s = 0 is a root).
    """

    system: Any
    taus: np.ndarray
    t: np.ndarray
    x: np.ndarray
    labels: tuple
    settings: dict
    notes: tuple = ()
    steady_state: Any = None

    @property
    def n_points(self) -> int:
        return self.taus.shape[0]

    def decay_rate(self, window: tuple | None = None) -> np.ndarray:
        """(P,) the rate of the response's slowest surviving mode, 1/s (negative: decaying), fitted
        on ``window`` (seconds; default the second half of the run) by vector linear prediction
        (Prony): x(t + M d) = sum_j a_j x(t + j d) over about :data:`FIT_SAMPLES` samples, with the
        fewest modes M (1, 2, ...) whose weighted residual is below :data:`FIT_RESIDUAL`; the rate is
        max log|mu| / d over the roots mu of the prediction polynomial. An estimate from the
        trajectory, not a certificate: the rightmost root (:func:`jaxctcr.rightmost_roots`) is the
        exact rate. After a step the deviation from ``steady_state`` is fitted. NaN where the
        response is 0 or no M fits."""
        T = float(self.t[-1])
        lo, hi = (0.5 * T, T) if window is None else (float(window[0]), float(window[1]))
        i0, i1 = np.searchsorted(self.t, lo), np.searchsorted(self.t, hi, side="right")
        stride = max((i1 - i0) // FIT_SAMPLES, 1)
        idx = np.arange(i0, i1, stride)
        d = float(self.t[idx[1]] - self.t[idx[0]]) if idx.size > 1 else float("nan")
        out = np.full(self.n_points, np.nan)
        for p in range(self.n_points):
            dev = self.x[p, idx] if self.steady_state is None else self.x[p, idx] - self.steady_state
            out[p] = _prony_rate(dev, d, 2 * self.x.shape[2] + 2)
        return out

    def describe(self) -> str:
        """A few lines for a person: what was simulated, and per point the size and the fitted rate."""
        s = self.settings
        forcing = s.get("forcing")
        what = "free response" if forcing is None else f"{forcing} on input {s['input']} (amplitude {s['amplitude']:g})"
        lines = [f"{what}, {s['duration']:g} s in {s['steps']} steps of {s['dt']:.4g} s"]
        for o in self.summary():
            rate = o["decay_rate_fit"]
            lines.append(f"   tau = {o['tau']} s   max |x| {o['max_abs_state']:.6g}   fitted decay rate "
                         + ("n/a" if rate is None else f"{rate:.6g} 1/s")
                         + " (an estimate from the trajectory; the rightmost root certifies it)")
        if self.steady_state is not None:
            lines.append("   steady state after the step: [" + ", ".join(f"{v:.6g}" for v in self.steady_state) + "]")
        lines.extend(f"   note: {n}" for n in self.notes)
        return "\n".join(lines)

    def summary(self) -> list:
        """One dict per delay point: tau, final state, max |x|, the fitted decay rate."""
        rate = self.decay_rate()
        return [{"tau": [float(v) for v in self.taus[p]],
                 "final_state": [json_number(v) for v in self.x[p, -1]],
                 "max_abs_state": json_number(np.max(np.abs(self.x[p]))),
                 "decay_rate_fit": json_number(rate[p])} for p in range(self.n_points)]

    def to_json(self, series: bool = True) -> dict:
        """The JSON the command line writes (``--out FILE.json``; ``--json`` prints it without the
        series): NaN and inf become null."""
        out = {"format": FORMAT, "system": self.system.to_json(), "settings": dict(self.settings),
               "labels": list(self.labels), "units": {"t": "s", "tau": "s", "decay_rate_fit": "1/s"},
               "points": self.summary(), "notes": list(self.notes),
               "steady_state": None if self.steady_state is None else [json_number(v) for v in self.steady_state]}
        if series:
            out["t"] = [float(v) for v in self.t]
            out["x"] = [[[json_number(v) for v in row] for row in xp] for xp in self.x]
        return out

    def plot(self, ax=None, point: int | None = None):
        """A figure of the response: with one delay point (or ``point``) every state against t (s);
        with several, max_i |x_i(t)| of each point on a log scale. Returns {"fig", "ax", "lines"}."""
        import matplotlib.pyplot as plt

        if ax is None:
            fig, ax = plt.subplots(figsize=(7.0, 3.6), constrained_layout=True)
        else:
            fig = ax.figure
        forcing = self.settings.get("forcing")
        what = ("free response" if forcing is None
                else f"{forcing} on input {self.settings['input']} (amplitude {self.settings['amplitude']:g})")
        lines = []
        if self.n_points == 1 or point is not None:
            p = 0 if point is None else int(point)
            tau = ", ".join(f"{v:g}" for v in self.taus[p])
            for i, lab in enumerate(self.labels):
                (ln,) = ax.plot(self.t, self.x[p, :, i], lw=1.2, label=lab)
                lines.append(ln)
            ax.set_ylabel("state")
            ax.set_title(f"{what}, tau = ({tau}) s")
            ax.legend(loc="best", fontsize="small", ncol=2 if len(self.labels) > 4 else 1)
        else:
            for p in range(self.n_points):
                tau = ", ".join(f"{v:g}" for v in self.taus[p])
                mags = np.max(np.abs(self.x[p]), axis=1)
                (ln,) = ax.semilogy(self.t, np.where(mags > 0, mags, np.nan), lw=1.2, label=f"tau = ({tau}) s")
                lines.append(ln)
            ax.set_ylabel(r"$\max_i |x_i(t)|$")
            ax.set_title(f"{what}, {self.n_points} delay points")
            ax.legend(loc="best", fontsize="small")
        ax.set_xlabel("t (s)")
        ax.set_xlim(float(self.t[0]), float(self.t[-1]))
        ax.grid(True, alpha=0.3)
        return {"fig": fig, "ax": ax, "lines": lines}


#: Samples and residual of the decay-rate fit (:meth:`LinearSimulation.decay_rate`).
FIT_SAMPLES = 120
FIT_RESIDUAL = 1e-6


def _prony_rate(X: np.ndarray, d: float, max_modes: int) -> float:
    """max log|mu| / d of the fewest-mode vector linear prediction of the samples X (K, n)."""
    if not (np.isfinite(d) and d > 0) or not np.all(np.isfinite(X)):
        return float("nan")
    K = X.shape[0]
    for M in range(1, min(max_modes, K // 3) + 1):
        # rows: x_i(k + M) = sum_j a_j x_i(k + j), each time k weighted by 1 / max|x(k..k+M)|
        lag = np.stack([X[j:K - M + j] for j in range(M)], axis=-1)       # (K - M, n, M)
        rhs = X[M:]                                                        # (K - M, n)
        scale = np.max(np.abs(np.concatenate([lag, rhs[..., None]], axis=-1)), axis=(1, 2))
        ok = scale > 0
        if not np.any(ok):
            return float("nan")
        G = (lag[ok] / scale[ok, None, None]).reshape(-1, M)
        y = (rhs[ok] / scale[ok, None]).reshape(-1)
        a, *_ = np.linalg.lstsq(G, y, rcond=None)
        res = np.linalg.norm(G @ a - y) / max(np.linalg.norm(y), 1e-300)
        if res < FIT_RESIDUAL:
            mu = np.roots(np.concatenate([[1.0], -a[::-1]]))
            mu = mu[np.abs(mu) > 0]
            return float(np.max(np.log(np.abs(mu))) / d) if mu.size else float("nan")
    return float("nan")


# --------------------------------------------------------------------------------------------
# The request
# --------------------------------------------------------------------------------------------

def _inputs_and_labels(system, dde):
    n = dde.n
    if isinstance(system, _S.QuasiPolynomial):
        B = np.zeros((n, 1))
        B[-1, 0] = 1.0 / system.coeffs[0, 0]          # sum_k p_k(D) y(t - h_k) = w
        labels = tuple("y" + "'" * k if k < 4 else f"y^({k})" for k in range(n))
        return B, labels
    B = getattr(system, "B", None)
    if B is not None and getattr(system, "gains", None) is not None:
        return np.asarray(B, dtype=np.float64).reshape(n, -1), tuple(f"x{i + 1}" for i in range(n))
    return np.eye(n), tuple(f"x{i + 1}" for i in range(n))


def _history_values(history, n: int, times: np.ndarray) -> np.ndarray:
    """(len(times), n) history values; ``history`` None (zeros), a constant (n,) or a callable."""
    if history is None:
        return np.zeros((times.size, n))
    if callable(history):
        vals = []
        for t in times:
            v = np.asarray(history(float(t)), dtype=np.float64).reshape(-1)
            if v.shape != (n,):
                raise SimulationInputError(f"history(t) must return {n} values (one per state); got shape {v.shape} "
                                           f"at t = {t:g} s")
            vals.append(v)
        out = np.array(vals)
    else:
        try:
            v = np.asarray(history, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise SimulationInputError(f"history must be {n} numbers (a constant state for t <= 0) or a function "
                                       "of t (seconds, t <= 0)") from None
        if v.shape == (1,) and n > 1:
            v = np.full(n, v[0])
        if v.shape != (n,):
            raise SimulationInputError(f"history must have {n} values (one per state) or 1 (all states); got {v.size}")
        out = np.tile(v, (times.size, 1))
    if not np.all(np.isfinite(out)):
        raise SimulationInputError("history contains NaN or inf; every initial value must be finite")
    return out


def _step(dde, h, duration, dt):
    """The step: dt, or the default, shortened so that every positive delay is >= 4 steps."""
    if dt is None:
        rate = np.linalg.norm(dde.A0, 2) + sum(np.linalg.norm(a, 2) for a in dde.A)
        dt = min(STEP_SCALE / max(rate, 1e-12), duration / 500)
    dt = number(dt, "dt", positive=True, unit="seconds")
    pos = h[h > 0]
    if pos.size:
        dt = min(dt, float(pos.min()) / 4)
    steps = max(int(math.ceil(duration / dt - 1e-9)), 8)
    return duration / steps, steps


def simulate_linear(system: DelaySystem | QuasiPolynomial, taus: ArrayLike, duration: float, *,
                    history: ArrayLike | Callable | None = None, forcing: str | None = None,
                    input: int = 1, amplitude: float = 1.0, dt: float | None = None,
                    limits: Any = None) -> LinearSimulation:
    """Simulate a linear delay system at one or several delay points.

    Arguments:
        system: a DelaySystem (retarded or neutral; a feedback loop), or a QuasiPolynomial.
        taus: (m,) or (P, m) delays, seconds (P points simulated together).
        duration: seconds.
        history: the state for t <= 0: None (zeros), n numbers (constant) or a function t -> (n,)
            (seconds, called on the grid t <= 0 and two steps past it).
        forcing: None, ``"step"`` (w = amplitude for t >= 0) or ``"impulse"`` (amplitude delta(t)) on
            input ``input`` (1-based; see the module doc for what the inputs are).
        dt: the fixed step, seconds (default: from the system's scale; see :data:`STEP_SCALE`),
            shortened so that each positive delay spans at least 4 steps.
        limits: a :class:`jaxctcr._core.limits.Limits` (the command line's ``--max-samples`` and
            ``--max-memory``): steps and trajectory memory above them raise LimitError before
            anything is computed (default None: only the fixed bound of MAX_TRAJECTORY_BYTES).

    Returns a :class:`LinearSimulation` (t, x, ``decay_rate()``, ``plot()``, ``to_json()``).
    """
    if not isinstance(system, (_S.DelaySystem, _S.QuasiPolynomial)):
        raise TypeError(f"expected a DelaySystem or QuasiPolynomial, got {type(system).__name__}")
    dde = _S.as_linear_dde(system)
    m = dde.n_delays
    taus = check_taus(taus, m)
    taus = taus.reshape(-1, m)
    duration = number(duration, "duration", positive=True, unit="seconds")
    if forcing not in FORCINGS:
        raise SimulationInputError(f"forcing must be None, 'step' or 'impulse'; got {forcing!r}")
    Bin, labels = _inputs_and_labels(system, dde)
    channel = integer(input, "input", hint=f"a 1-based input channel, 1..{Bin.shape[1]}")
    if channel > Bin.shape[1]:
        raise SimulationInputError(f"input {channel}: this system has {Bin.shape[1]} input channel"
                                   f"{'s' if Bin.shape[1] > 1 else ''}; give 1..{Bin.shape[1]}")
    amplitude = number(amplitude, "amplitude")
    if history is None and forcing is None:
        raise SimulationInputError("nothing to simulate: the history is zero and there is no forcing; give a history "
                                   "(e.g. history=[1, 0, ...]) or forcing='step' / 'impulse'")
    A = np.asarray(dde.A).reshape(-1, dde.n, dde.n)
    E = np.asarray(dde.E).reshape(A.shape[0], m)
    h = taus @ E.T                                               # (P, L) seconds
    N = None if dde.N is None else np.asarray(dde.N).reshape(A.shape)
    if N is not None:
        bad = np.any(N != 0, axis=(1, 2))[None, :] & (h <= 0)
        if np.any(bad):
            p, l = np.argwhere(bad)[0]
            raise SimulationInputError(f"a neutral term of the system has delay 0 at tau = {taus[p].tolist()} s (an "
                                       "implicit equation for x'); give delays > 0")
    dt, steps = _step(dde, h, duration, dt)
    traj = steps + 1
    bytes_needed = 8 * traj * dde.n * taus.shape[0] * 2
    if limits is not None:                  # the caller's limits (the command line's flags), checked first
        from .._core.limits import ENV_SAMPLES, LimitError, check_memory

        if traj > limits.max_samples:
            raise LimitError(f"the simulation is {traj} steps of {dt:.3g} s, above the limit of "
                             f"{limits.max_samples:.4g} samples (--max-samples N or {ENV_SAMPLES} raises it); "
                             "give a shorter duration or a larger dt")
        check_memory(bytes_needed, limits, f"the trajectories ({taus.shape[0]} points x {traj} steps x {dde.n} "
                     "states)", "give a shorter duration, a larger dt or fewer delay points")
    if bytes_needed > MAX_TRAJECTORY_BYTES:
        raise SimulationInputError(f"the trajectories ({taus.shape[0]} points x {traj} steps of {dt:.3g} s x {dde.n} "
                                   f"states) need {bytes_needed / 2**30:.3g} GiB, above {MAX_TRAJECTORY_BYTES / 2**30:g}; "
                                   "give a shorter duration, a larger dt or fewer delay points")
    nh = _bucket(int(math.ceil(float(h.max(initial=0.0)) / dt)) + 2)        # history grid points before 0
    hist_t = dt * np.arange(-nh, 3)                                       # ... and 2 ghost points past 0
    hist = _history_values(history, dde.n, hist_t)
    w = np.zeros(dde.n)
    jump = np.zeros(dde.n)
    if forcing == "step":
        w = amplitude * Bin[:, channel - 1]
    elif forcing == "impulse":
        jump = amplitude * Bin[:, channel - 1]
    X = _run(dde.A0, A, N, w, jump, hist, h, dt, steps, nh)
    t = dt * np.arange(traj)
    t[-1] = duration
    notes = ()
    if N is not None:
        notes = ("a neutral system carries the jumps of x' (and of x, after an impulse) to t = h_l, 2 h_l, ...; "
                 "across them the delayed values are first-order accurate",)
    settings = {"dt": dt, "steps": steps, "duration": duration, "forcing": forcing,
                "input": channel if forcing else None, "amplitude": amplitude if forcing else None,
                "history": ("zero" if history is None else "function" if callable(history)
                            else [float(v) for v in hist[nh]]),
                "method": "RK4 on z = x - sum N x(t - h), cubic Lagrange delayed values"}
    steady = None
    if forcing == "step":
        G = dde.A0 + A.sum(axis=0)
        if np.linalg.cond(G) < 1e12:
            steady = -np.linalg.solve(G, w)
            steady.setflags(write=False)
    return LinearSimulation(system=system, taus=taus, t=t, x=X, labels=labels, settings=settings, notes=notes,
                            steady_state=steady)


# --------------------------------------------------------------------------------------------
# The kernel
# --------------------------------------------------------------------------------------------

def _bucket(k: int) -> int:
    """k rounded up to the next of 8, 10, 12, 14, 16, 20, 23, 27, 32, ... (steps of 2^(1/4)): runs of
    nearby lengths share one compiled kernel at most 19 % longer."""
    if k <= 8:
        return 8
    e = math.floor(math.log2(k))
    for q in (1.0, 2 ** 0.25, 2 ** 0.5, 2 ** 0.75, 2.0):
        b = int(math.ceil(2 ** e * q))
        if b >= k:
            return b
    return 2 ** (e + 1)


def _run(A0, A, N, w, jump, hist, h, dt, steps, nh):
    """(P, steps + 1, n) trajectories; the kernel runs a bucketed number of steps (see :func:`_bucket`)."""
    from .._charfun.quasipoly import x64

    with x64():
        X = _compiled(_bucket(steps), nh, N is not None)(
            A0, A, np.zeros_like(A) if N is None else N, w, jump, hist, h, dt)
        return np.asarray(X[:, :steps + 1])


_KERNELS: dict = {}


def _compiled(steps: int, nh: int, neutral: bool) -> Callable:
    key = (steps, nh, neutral)
    fn = _KERNELS.get(key)
    if fn is None:
        import jax

        fn = jax.jit(jax.vmap(_kernel(steps, nh, neutral), in_axes=(None, None, None, None, None, None, 0, None)))
        if len(_KERNELS) > 16:
            _KERNELS.clear()
        _KERNELS[key] = fn
    return fn


def _lagrange(u):
    """Cubic Lagrange weights on nodes 0, 1, 2, 3 at u."""
    import jax.numpy as jnp

    return jnp.stack([-(u - 1) * (u - 2) * (u - 3) / 6, u * (u - 2) * (u - 3) / 2,
                      -u * (u - 1) * (u - 3) / 2, u * (u - 1) * (u - 2) / 6], axis=-1)


def _kernel(steps: int, nh: int, neutral: bool):
    import jax
    import jax.numpy as jnp

    def run(A0, A, N, w, jump, hist, h, dt):
        n = A0.shape[0]
        top = hist.shape[0] - 4

        def delayed(X, q, past):
            """x at the times q (L,) from the history (where ``past``) or the solution buffer X."""
            s_h = (q + nh * dt) / dt
            b_h = jnp.clip(jnp.floor(s_h).astype(jnp.int32) - 1, 0, top)
            s_f = q / dt
            b_f = jnp.clip(jnp.floor(s_f).astype(jnp.int32) - 1, 0, steps - 3)
            idx = jnp.arange(4)
            vh = jnp.einsum("lk,lkn->ln", _lagrange(s_h - b_h), hist[b_h[:, None] + idx])
            vf = jnp.einsum("lk,lkn->ln", _lagrange(s_f - b_f), X[b_f[:, None] + idx])
            return jnp.where(past[:, None], vh, vf)

        def state(X, tk, t, z):
            # the step from tk sees x(s - h) for s in [tk, tk + dt]: the history's side of t = 0 where
            # its middle lies before 0, so a jump at t = 0 (an impulse) that a grid point reaches is exact
            xd = delayed(X, t - h, tk + dt / 2 - h < 0)               # (L, n)
            x = z + jnp.einsum("lij,lj->i", N, xd) if neutral else z
            xd = jnp.where((h <= 0)[:, None], x[None, :], xd)          # an instantaneous term
            return x, xd

        def rhs(X, tk, t, z):
            x, xd = state(X, tk, t, z)
            return A0 @ x + jnp.einsum("lij,lj->i", A, xd) + w

        x0 = hist[nh] + jump
        X = jnp.zeros((steps + 1, n), dtype=A0.dtype).at[0].set(x0)
        z0 = x0 - (jnp.einsum("lij,lj->i", N, delayed(X, -h, jnp.ones(h.shape, bool))) if neutral else 0.0)

        def body(carry, k):
            X, z = carry
            t = k * dt
            k1 = rhs(X, t, t, z)
            k2 = rhs(X, t, t + dt / 2, z + dt / 2 * k1)
            k3 = rhs(X, t, t + dt / 2, z + dt / 2 * k2)
            k4 = rhs(X, t, t + dt, z + dt * k3)
            z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            x, _ = state(X, t + dt, t + dt, z)
            return (X.at[k + 1].set(x), z), None

        (X, _), _ = jax.lax.scan(body, (X, z0), jnp.arange(steps))
        return X

    return run


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def write_linear_simulation(path: str | os.PathLike, sim: LinearSimulation) -> str:
    """Write ``sim`` to HDF5 (``.h5``/``.hdf5``) or JSON (``.json``), atomically (a temporary file
    renamed into place). HDF5: datasets t (s), taus (s), x (P, N + 1, n), summary/decay_rate_fit
    (1/s), summary/max_abs_state; attributes format, kind ("simulation"), system, settings, labels,
    notes, jaxctcr_version. Returns the path."""
    from .._core.files import atomic_path
    from .._maps.io import atomic_h5, _version

    path = os.fspath(path)
    if path.lower().endswith(".json"):
        with atomic_path(path) as tmp:
            with open(tmp, "w", encoding="utf-8") as fh:
                json.dump(sim.to_json(), fh, allow_nan=False)
        return path
    with atomic_h5(path) as f:
        f.attrs["format"] = FORMAT
        f.attrs["kind"] = "simulation"
        f.attrs["jaxctcr_version"] = _version()
        f.attrs["system"] = json.dumps(sim.system.to_json())
        f.attrs["settings"] = json.dumps(sim.settings)
        f.attrs["labels"] = json.dumps(list(sim.labels))
        f.attrs["notes"] = json.dumps(list(sim.notes))
        f["t"] = sim.t
        f["t"].attrs["units"] = "s"
        f["taus"] = sim.taus
        f["taus"].attrs["units"] = "s"
        f.create_dataset("x", data=sim.x, compression="gzip", shuffle=True)
        g = f.create_group("summary")
        g["decay_rate_fit"] = sim.decay_rate()
        g["decay_rate_fit"].attrs["units"] = "1/s"
        g["max_abs_state"] = np.max(np.abs(sim.x), axis=(1, 2))
        if sim.steady_state is not None:
            f["steady_state"] = np.asarray(sim.steady_state)
    return path


def read_linear_simulation(path: str | os.PathLike) -> LinearSimulation:
    """Read a file written by :func:`write_linear_simulation` (HDF5)."""
    import h5py

    path = os.fspath(path)
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise SimulationInputError(f"{path} is not a jaxctcr linear-simulation file (format {FORMAT!r} missing)")
        system = _S.system_from_json(json.loads(f.attrs["system"]), source=f"{path}:system")
        return LinearSimulation(system=system, taus=f["taus"][()], t=f["t"][()], x=f["x"][()],
                                labels=tuple(json.loads(f.attrs["labels"])), settings=json.loads(f.attrs["settings"]),
                                notes=tuple(json.loads(f.attrs["notes"])),
                                steady_state=f["steady_state"][()] if "steady_state" in f else None)
