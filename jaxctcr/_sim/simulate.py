"""The rig in the time domain: the nonlinear cart-pendulum under its delayed digital controller.

What is simulated (the paper's notation, SI units, delays in seconds):

* **Plant**, eqs. (1)-(2) with the motor eq. (5), F = alpha V - beta x',

      (M + m) x'' + m l theta'' cos(theta) - m l theta'^2 sin(theta) + F_fric = F
      (I + m l^2) theta'' + T_fric + m l x'' cos(theta) = m g l sin(theta),   I = m l^2 / 3,

  friction eqs. (6)-(7) on the cart, F_fric = b x' + F_c with Coulomb F_c = b_0 sgn(x') and
  stiction (eq. (7): F_c = F while x' = 0, breaking away at b_0, eq. (9)), and eqs. (11)-(12) on
  the hub, T_fric = c theta' + c_0 sgn(theta'). Stiction is a Karnopp model: inside the band
  |x'| <= ``STICK_VELOCITY`` the cart sticks when the friction needed to hold it, |F_c| <= b_0,
  and its residual velocity is relaxed to zero with time constant 5 dt. Or (``linear=True``) the
  linear model eq. (15) without its friction term E, which with the continuous-time law is
  eq. (19) exactly.
* **Digital controller** of Section IV, at 1 kHz with zero-order hold:

      u[k] = K1 e[k - d1] + K2 e[k - d2],  e = x_d - y,  V(t) = sat(u[k]) on [kh, (k+1)h),

  with d_j = tau_j / h whole samples held in ring buffers; tau_j is the TOTAL delay from sensing to
  actuation, the 7 ms inherent part included (the rig cannot go below 7 ms; the model accepts
  it). The measurement y has quantised positions (theta: 4096 counts/rev, the paper's 0.088 deg;
  x: the paper's 23 um, both parameters) and velocities from a filtered differentiator
  v[k] = (v[k-1] + omega_c (p[k] - p[k-1])) / (1 + omega_c h) (backward Euler of
  omega_c s / (s + omega_c); ``velocity_bandwidth`` = omega_c). The same loop with ideal sensors is
  the one :func:`jaxctcr.sampled_spectral_radius` analyses exactly.
* **Continuous controller** (the default with ``linear=True``): V(t) = K1 e(t - tau1) +
  K2 e(t - tau2) evaluated at every integration stage (delayed values interpolated linearly
  between integration steps): eq. (19), for validation against the rightmost roots.
* **Reference** eq. (24): x_d = 10 sin(0.1 pi t) cm, theta_d = 0, and e uses x_d' as well.
  The delay lines start empty (zero error before t = 0) with the rig at rest at ``x0``.
* **Disturbances** of Section IV-B, impulsive (an instantaneous jump of the velocities,
  M(theta) dq' = J, with M the mass matrix of eqs. (1)-(2)) at the sample nearest their time:
  ``motor``: an impulsive torque on the DC motor, SIZE given as the impulse it delivers at the rack
  (N s; the shaft's torque impulse is SIZE r / n); ``pendulum``: a horizontal impulsive force at
  the pendulum's tip (N s; generalised impulse (SIZE, 2 l cos(theta) SIZE)).
* **Integration**: classical RK4 with a fixed step dt = h / ``substeps`` (10 by default, 0.1 ms)
  that divides the sample period.

Defaults, with the reasons:

* ``voltage_limit`` = 10 V: the full-scale output of the +-10 V analogue output that drives the
  power amplifier of a rig of this class. The paper states the actuator never saturates in its
  experiments; the eq. (24) trajectory itself needs about 0.5 V (the encoders' quantisation adds
  about 2 V rms through the velocity filter, below) and the default disturbances peak at 7-9 V,
  so at T1 and T2 it acts only for a sample or two at a disturbance, and it shapes the response
  once a loop is unstable (``saturation`` reports the fraction of samples at the limit).
* ``velocity_bandwidth`` = 200 rad/s (32 Hz): "much larger than the system bandwidth" (7 times
  the fastest closed-loop root at T1, -27 rad/s, and 70 times the dominant pair), and the highest
  round value at which the quantisation noise leaves the actuator in its linear range, as the paper
  reports: one theta count makes a velocity step of omega_c dtheta / (1 + omega_c h), times
  K_4 = 32 V s/rad. Measured at T1 and T2 over 10 s: 200 rad/s never reaches the 10 V limit
  (V 99th percentile 7.6 V); 300 rad/s saturates 1.7-2.8 % of the samples, 500 rad/s 3-6 %,
  1000 rad/s 7-10 %. The filter is not innocent: with :func:`jaxctcr.sampled_spectral_radius` the
  digital loop's rate is -3.10 at T1 and -3.35 at T2 with it (ideal velocities: -2.760 and
  -2.979; 500 rad/s: -2.89, -3.12), T2 still the faster, and (30, 7) ms turns unstable.

Everything is JAX (lax.scan over samples, vmap over delay pairs) in float64; the time loop runs
in segments so that long runs show a progress bar and keep their memory small.

Layout: this module is the API (constants, :class:`Disturbance`, :class:`SimulationResult`,
:func:`simulate`: validation, parameters, the segment loop); the JAX kernel is
:mod:`jaxctcr._sim.kernel` and the decay-rate / settling metrics :mod:`jaxctcr._sim.metrics`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import TYPE_CHECKING, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._charfun.quasipoly import x64
from .._runtime.progress import progress_bar
from .._examples.rig import SAMPLE_PERIOD, CartPendulum, cart_pendulum
from .kernel import _Config, _Params, _compiled, _initial_carry
from .metrics import _decay_and_settling
from .._core.validate import check_taus, integer, number, whole_steps
from .._core.tolerances import whole_multiple

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

__all__ = [
    "Disturbance",
    "SimulationResult",
    "simulate",
    "load_simulation",
    "parse_disturbance",
    "DISTURBANCE_SIZES",
    "THETA_RESOLUTION",
    "X_RESOLUTION",
    "VELOCITY_BANDWIDTH",
    "VOLTAGE_LIMIT",
    "BOUNDS",
]

#: Encoder resolution of theta: 4096 counts per revolution (the paper's 0.088 deg), rad.
THETA_RESOLUTION = 2 * math.pi / 4096
#: Encoder resolution of x: the paper's 23 um, m.
X_RESOLUTION = 23e-6
#: Filtered-differentiator bandwidth omega_c, rad/s (see the module docstring for the choice).
VELOCITY_BANDWIDTH = 200.0
#: Voltage limit of the amplifier input, V (see the module docstring for the choice).
VOLTAGE_LIMIT = 10.0
#: eq. (24): x_d = A sin(omega t) with A = 0.10 m and omega = 0.1 pi rad/s.
REFERENCE_AMPLITUDE = 0.10
REFERENCE_FREQUENCY = 0.1 * math.pi
#: Integration steps per sample.
SUBSTEPS = 10
#: ``stable`` bounds, the linear operating range: |x_d - x| <= 0.05 m (half the amplitude of
#: eq. (24)) and |theta| <= 0.1 rad (5.7 degrees, 65 encoder counts, against the +-2 counts of
#: Figs. 4b/5b). The saturated limit cycle of an unstable pair (about 9 degrees, 9 cm at
#: (100, 100) ms with the 10 V limit) is bounded in the mathematical sense; these bounds call it
#: unstable, as the rig's operator would.
BOUNDS = {"tracking_error_m": 0.05, "theta_rad": 0.10}
#: Default disturbance sizes, N s: a clearly visible, linear-range response at T2, below the
#: voltage limit: the motor impulse moves the cart about 5 mm off its track (peak V about 8 V), the
#: pendulum impulse tips the pendulum about 2 degrees (peak V about 7 V).
DISTURBANCE_SIZES = {"motor": 0.1, "pendulum": 0.008}
#: Karnopp stiction band on the cart velocity, m/s (above the velocity change of one step).
STICK_VELOCITY = 1e-4
#: rms_tracking_error_m skips the first seconds (start-up transient), s.
RMS_SKIP = 2.0

_KINDS = ("motor", "pendulum")


# --------------------------------------------------------------------------------------------
# Disturbances
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Disturbance:
    """An impulsive disturbance of Section IV-B.

    Attributes:
        kind: "motor" (impulsive torque on the DC motor) or "pendulum" (impulsive force on the
            pendulum, horizontal, at its tip).
        time: seconds from the start of the run (applied at the nearest sample).
        size: the impulse in N s (motor: as delivered at the rack); None takes
            ``DISTURBANCE_SIZES[kind]``.
    """

    kind: str
    time: float
    size: float | None = None

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ValueError(f"disturbance kind must be 'motor' or 'pendulum'; got {self.kind!r}")
        t = float(self.time)
        if not (math.isfinite(t) and t >= 0):
            raise ValueError(f"disturbance time must be a finite number of seconds >= 0; got {self.time!r}")
        object.__setattr__(self, "time", t)
        size = DISTURBANCE_SIZES[self.kind] if self.size is None else float(self.size)
        if not math.isfinite(size):
            raise ValueError(f"disturbance size must be a finite impulse in N s; got {self.size!r}")
        object.__setattr__(self, "size", size)

    def spec(self) -> str:
        return f"{self.kind}@{self.time:g}:{self.size:g}"


def parse_disturbance(spec: str) -> Disturbance:
    """``KIND@TIME[:SIZE]`` (seconds, N s), e.g. ``motor@10``, ``pendulum@12.5:0.03``."""
    text = str(spec).strip()
    hint = ("expected KIND@TIME[:SIZE] with KIND 'motor' or 'pendulum', TIME in seconds and the "
            "optional SIZE an impulse in N s (e.g. motor@10 or pendulum@12.5:0.03)")
    kind, sep, rest = text.partition("@")
    if not sep or kind not in _KINDS or not rest:
        raise ValueError(f"bad disturbance {spec!r}: {hint}")
    time_s, sep2, size_s = rest.partition(":")
    try:
        time = float(time_s)
        size = float(size_s) if sep2 else None
    except ValueError:
        raise ValueError(f"bad disturbance {spec!r}: {hint}") from None
    if sep2 and not size_s:
        raise ValueError(f"bad disturbance {spec!r}: {hint}")
    try:
        return Disturbance(kind, time, size)
    except ValueError as exc:
        raise ValueError(f"bad disturbance {spec!r}: {exc}") from None


# --------------------------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------------------------

_SUMMARY_FIELDS = ("tau", "stable", "rms_tracking_error_m", "max_abs_theta_rad", "settling_time_s",
                   "decay_rate")


@dataclasses.dataclass(frozen=True, eq=False)
class SimulationResult:
    """Time series and summary of :func:`simulate` for a batch of delay pairs.

    Arrays carry the batch shape ``taus.shape[:-1]`` first (empty for one pair); the recorded time
    axis ``t`` has one entry per ``record_every`` samples (the plant state at that sample).

    Time series:
        t (T,), s; x_d (T,), m (eq. (24)); state (..., T, 4): x, theta, x', theta' (properties
        ``x``, ``theta``, ``x_dot``, ``theta_dot``); V (..., T), the voltage held from that
        sample on, V; deviation (..., T), m: the largest, over each recorded block, of
        sqrt(dx^2 + (l dtheta)^2) between the run and its undisturbed twin (see ``decay_rate``).

    Summary (batch shape; see :meth:`summary` for the JSON):
        stable: the run stayed bounded: finite, |x_d - x| <= ``bounds['tracking_error_m']`` and
            |theta| <= ``bounds['theta_rad']`` at every sample (default :data:`BOUNDS`, 0.05 m and 0.10 rad). A
            slowly growing response can stay inside the bound over a short run: ``decay_rate``
            > 0 says so.
        rms_tracking_error_m: sqrt(mean((x_d - x)^2)) over the samples with t >= 2 s (NaN for
            runs of 2 s or less).
        max_abs_theta_rad: max |theta| over the run.
        settling_time_s: time from the last disturbance (or from t = 0 without one) until the
            deviation (below) stays within max(2 % of its peak, floor). The floor is the larger of
            two encoder counts, 2 sqrt(dx_q^2 + (l dtheta_q)^2) (0 with exact sensors), and the
            level the deviation settles into when it stops decaying (quantisation and stick-slip
            keep the run and its twin apart by about 1-3 mm): the 95th percentile of the last 20 %
            of the run when its second half is not below half its first half. NaN when it has not
            settled by the end of the run.
        decay_rate: 1/s, the least-squares slope of log(envelope) of the deviation after the last
            disturbance (or after t = 0 without one). The deviation is sqrt(dx^2 + (l dtheta)^2)
            between the run and its undisturbed twin, run alongside: the same run without its
            disturbances or, without any, the run started on the periodic steady state of eq. (24)
            (of the linear loop eq. (19)), so that the start-up is the disturbance. Decaying: the
            envelope is the running maximum from the right, fitted between
            min(0.1, max(1e-3, sqrt(lo / peak))) of its peak and lo = max(1e-7 peak, 3 floor)
            (from half the peak when that leaves less than a factor of 2),
            late enough for the faster roots to have died out. Growing (peak in the last 20 % of
            the run, tenfold): the running maximum from the left, from 0.2 s after the disturbance
            to the peak (or to where a run diverged past 1e6). Negative when it decays, so that it
            compares with Re(s_dominant) of eq. (20): eq. (19) reproduces it to about 2 % once
            the run is long enough to fall to 1e-7 (7 s at T2); with quantisation and friction
            the floor limits the fit to the first decade or so, and the rate is rough. NaN when
            there is no deviation, or when its peak stays under 6 floors (too close to the noise
            to fit: the default motor impulse in the nonlinear model with quantised encoders).
        saturation: fraction of samples with |V| at the voltage limit.
        exceed_time_s: first time the bound was left (NaN if never).
    """

    taus: np.ndarray
    t: np.ndarray
    x_d: np.ndarray
    state: np.ndarray
    V: np.ndarray
    deviation: np.ndarray
    stable: np.ndarray
    rms_tracking_error_m: np.ndarray
    max_abs_theta_rad: np.ndarray
    settling_time_s: np.ndarray
    decay_rate: np.ndarray
    saturation: np.ndarray
    exceed_time_s: np.ndarray
    settings: dict

    @property
    def batch_shape(self) -> tuple:
        return self.taus.shape[:-1]

    @property
    def x(self) -> np.ndarray:
        return self.state[..., 0]

    @property
    def theta(self) -> np.ndarray:
        return self.state[..., 1]

    @property
    def x_dot(self) -> np.ndarray:
        return self.state[..., 2]

    @property
    def theta_dot(self) -> np.ndarray:
        return self.state[..., 3]

    @property
    def tracking_error(self) -> np.ndarray:
        """x_d - x, m."""
        return self.x_d - self.x

    @property
    def disturbances(self) -> tuple:
        return tuple(parse_disturbance(s) for s in self.settings.get("disturbances", ()))

    def __getitem__(self, index) -> "SimulationResult":
        """One delay pair (or a sub-batch) of a batched result."""
        if not self.batch_shape:
            raise IndexError("this result holds a single delay pair; there is nothing to index")
        idx = index if isinstance(index, tuple) else (index,)
        pick = lambda a: np.asarray(a)[idx]
        return dataclasses.replace(
            self, taus=pick(self.taus), state=pick(self.state), V=pick(self.V),
            deviation=pick(self.deviation), stable=pick(self.stable),
            rms_tracking_error_m=pick(self.rms_tracking_error_m),
            max_abs_theta_rad=pick(self.max_abs_theta_rad), settling_time_s=pick(self.settling_time_s),
            decay_rate=pick(self.decay_rate), saturation=pick(self.saturation),
            exceed_time_s=pick(self.exceed_time_s))

    def summary(self):
        """The JSON summary: one dict for a single pair, else a list in batch (C) order.

        Keys: tau ([tau1, tau2], s), stable, rms_tracking_error_m, max_abs_theta_rad,
        settling_time_s, decay_rate (NaN written as null).
        """
        def num(v):
            v = float(v)
            return v if math.isfinite(v) else None

        flat_taus = self.taus.reshape(-1, 2)
        rows = []
        for i in range(flat_taus.shape[0]):
            rows.append({
                "tau": [float(v) for v in flat_taus[i]],
                "stable": bool(np.ravel(self.stable)[i]),
                "rms_tracking_error_m": num(np.ravel(self.rms_tracking_error_m)[i]),
                "max_abs_theta_rad": num(np.ravel(self.max_abs_theta_rad)[i]),
                "settling_time_s": num(np.ravel(self.settling_time_s)[i]),
                "decay_rate": num(np.ravel(self.decay_rate)[i]),
            })
        return rows[0] if not self.batch_shape else rows

    to_json = summary

    def plot(self, index=None, fig=None, **kwargs):
        """Figures in the paper's manner (Figs. 4-7); see :func:`jaxctcr._plot.simulation.plot_simulation`."""
        from .._plot.simulation import plot_simulation

        res = self if index is None else self[index]
        if res.batch_shape:
            raise ValueError(f"a batched result ({res.batch_shape} pairs): pass index= to pick one pair")
        return plot_simulation(res, fig=fig, **kwargs)

    def to_hdf5(self, path) -> str:
        """Write the time series (t, x, theta, x_d, V, and x', theta', deviation) and the summary.

        Written to a temporary file in the same folder and renamed into place, so that a reader
        never sees a half-written file. Returns the path.
        """
        from .._maps.io import atomic_h5, _version

        path = os.fspath(path)
        with atomic_h5(path) as f:
            f.attrs["format"] = "jaxctcr.simulation/1"
            f.attrs["kind"] = "simulation"
            f.attrs["jaxctcr_version"] = _version()
            f.attrs["settings"] = _json_dumps(self.settings)
            f["taus"] = self.taus
            f["t"] = self.t
            f["x_d"] = self.x_d
            f["x"] = self.x
            f["theta"] = self.theta
            f["x_dot"] = self.x_dot
            f["theta_dot"] = self.theta_dot
            f["V"] = self.V
            f["deviation"] = self.deviation
            g = f.create_group("summary")
            for name in ("stable", "rms_tracking_error_m", "max_abs_theta_rad", "settling_time_s",
                         "decay_rate", "saturation", "exceed_time_s"):
                g[name] = np.asarray(getattr(self, name))
        return path


def _json_dumps(obj) -> str:
    import json

    return json.dumps(obj)


def load_simulation(path: str | os.PathLike) -> SimulationResult:
    """Read a file written by :meth:`SimulationResult.to_hdf5`."""
    import json

    import h5py

    with h5py.File(os.fspath(path), "r") as f:
        if f.attrs.get("format") != "jaxctcr.simulation/1":
            raise ValueError(f"{os.fspath(path)} is not a jaxctcr simulation file (format attribute missing)")
        state = np.stack([f[k][()] for k in ("x", "theta", "x_dot", "theta_dot")], axis=-1)
        g = f["summary"]
        return SimulationResult(
            taus=f["taus"][()], t=f["t"][()], x_d=f["x_d"][()], state=state, V=f["V"][()],
            deviation=f["deviation"][()],
            **{k: g[k][()] for k in ("stable", "rms_tracking_error_m", "max_abs_theta_rad",
                                     "settling_time_s", "decay_rate", "saturation", "exceed_time_s")},
            settings=json.loads(f.attrs["settings"]),
        )


# --------------------------------------------------------------------------------------------
# The public entry
# --------------------------------------------------------------------------------------------

_AUTO = "auto"


def _delay_steps(taus, step, what):
    return whole_steps(taus, step, what, "tau")


def _checked_disturbances(disturbances, dur):
    """The disturbances as :class:`Disturbance` objects in time order; each before the end of the run."""
    dist = []
    for item in disturbances:
        dd = item if isinstance(item, Disturbance) else parse_disturbance(item)
        if dd.time >= dur:
            raise ValueError(f"disturbance {dd.spec()} is at or after the end of the run ({dur:g} s); "
                             "move it earlier or lengthen --duration")
        dist.append(dd)
    dist.sort(key=lambda z: z.time)
    return dist


def _sensor_settings(digital, x_resolution, theta_resolution, velocity_bandwidth, voltage_limit):
    """(x_res, th_res, wc, vlim): "auto" resolved for the controller, and checked."""
    def pick(value, digital_default, ideal, name):
        if isinstance(value, str):
            if value != _AUTO:
                raise ValueError(f"{name} must be a number, None or 'auto'; got {value!r}")
            return digital_default if digital else ideal
        if not digital and value != ideal and name != "voltage_limit":
            raise ValueError(f"{name}={value!r} needs the digital controller; pass controller='digital' "
                             f"(the continuous law of eq. (19) has exact sensors)")
        return value

    x_res = pick(x_resolution, X_RESOLUTION, 0.0, "x_resolution")
    th_res = pick(theta_resolution, THETA_RESOLUTION, 0.0, "theta_resolution")
    wc = pick(velocity_bandwidth, VELOCITY_BANDWIDTH, None, "velocity_bandwidth")
    vlim = pick(voltage_limit, VOLTAGE_LIMIT, None, "voltage_limit")
    for name, v in (("x_resolution", x_res), ("theta_resolution", th_res)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0 (0 = exact); got {v!r}")
    if wc is not None and not (math.isfinite(float(wc)) and float(wc) > 0):
        raise ValueError(f"velocity_bandwidth must be a positive number of rad/s or None; got {wc!r}")
    if vlim is not None and not (math.isfinite(float(vlim)) and float(vlim) > 0):
        raise ValueError(f"voltage_limit must be a positive number of volts or None; got {vlim!r}")
    return x_res, th_res, wc, vlim


def _checked_bounds(bounds):
    """:data:`BOUNDS` updated with the given ones (known keys only)."""
    bnd = dict(BOUNDS)
    if bounds is not None:
        unknown = set(bounds) - set(BOUNDS)
        if unknown:
            raise ValueError(f"unknown bounds {sorted(unknown)}; the keys are {sorted(BOUNDS)}")
        bnd.update({k: float(v) for k, v in bounds.items()})
    return bnd


def _run_segments(cfg, prm, carry, flat_d, n_seg, n_blocks, h, progress, large):
    """The compiled kernel over the run, one segment (about a second) at a time; returns the final
    carry (numpy) and the recorded state, voltage and deviation cut to ``n_blocks``."""
    seg_blocks, record_every = cfg.seg_blocks, cfg.record_every
    fn = _compiled(cfg)
    dj = jnp.asarray(flat_d, dtype=jnp.int64)
    qs, Vs, devs = [], [], []
    with progress_bar(progress, large, total=n_seg * seg_blocks * record_every * h, desc="simulate",
                      unit="s sim", bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]") as bar:
        for s in range(n_seg):
            k0 = jnp.asarray(s * seg_blocks * record_every, dtype=jnp.int64)
            carry, (q_b, V_b, dev_b) = fn(prm, carry, k0, dj)
            qs.append(np.asarray(q_b))
            Vs.append(np.asarray(V_b))
            devs.append(np.asarray(dev_b))
            bar.update(seg_blocks * record_every * h)
    carry = jax.tree_util.tree_map(np.asarray, carry)
    cut = lambda parts: np.concatenate(parts, axis=1)[:, :n_blocks]
    return carry, cut(qs), cut(Vs), cut(devs)


def _summary(carry, t, dev, dist, h, record_every, settle_floor):
    """Per run: rms tracking error, stable, exceed time, decay rate and settling time."""
    cnt = carry.cnt
    rms = np.where(cnt > 0, np.sqrt(carry.sse / np.maximum(cnt, 1)), np.nan)
    stable = carry.exceed_k < 0
    exceed_t = np.where(stable, np.nan, carry.exceed_k * h)
    t0 = dist[-1].time if dist else 0.0
    t0 = round(t0 / h) * h
    N = cnt.shape[0]
    rates = np.full(N, np.nan)
    settle = np.full(N, np.nan)
    for i in range(N):
        fk = carry.freeze_k[i]
        stop = None if np.all(fk < 0) else int(fk[fk >= 0].min()) // record_every
        rates[i], settle[i] = _decay_and_settling(t, dev[i], t0, settle_floor, stop)
    return rms, stable, exceed_t, rates, settle


class _Run(NamedTuple):
    """One simulation's checked inputs: the delays and their steps, the sample period h and the
    integration step dt, the disturbances, the sensor and actuator settings and the bounds."""

    taus: np.ndarray
    d: np.ndarray
    controller: str
    digital: bool
    h: float
    dt: float
    duration: float
    n_samples: int
    buffer: int
    dist: list
    x_res: float
    th_res: float
    wc: float | None
    vlim: float | None
    bounds: dict
    x0: np.ndarray


def _checked_run(rig, taus, duration, disturbances, linear, controller, x0, amplitude, omega, x_resolution,
                 theta_resolution, velocity_bandwidth, voltage_limit, substeps, sample_period, record_every,
                 bounds, max_delay) -> _Run:
    """Every input of :func:`simulate` checked (each error names the argument and what it takes),
    the delays converted to whole samples or integration steps and the delay buffer sized."""
    if not isinstance(rig, CartPendulum):
        raise TypeError(f"rig must be a CartPendulum (jaxctcr.cart_pendulum()); got {type(rig).__name__}")
    taus = check_taus(taus, 2)
    controller = ("continuous" if linear else "digital") if controller is None else controller
    if controller not in ("digital", "continuous"):
        raise ValueError(f"controller must be 'digital' or 'continuous'; got {controller!r}")
    digital = controller == "digital"
    h = number(sample_period, "sample_period", positive=True, unit="seconds")
    integer(substeps, "substeps", 1, "RK4 steps per sample")
    integer(record_every, "record_every", 1, "samples per recorded point")
    dur = number(duration, "duration", positive=True, unit="seconds")
    n_samples, whole = whole_multiple(dur, h)
    if not whole or n_samples < 1:
        raise ValueError(f"duration {dur:g} s is not a whole number of samples (h = {h * 1e3:g} ms)")
    dt = h / substeps
    d = _delay_steps(taus, h, "samples") if digital else _delay_steps(taus, dt, "integration steps")

    dist = _checked_disturbances(disturbances, dur)
    x_res, th_res, wc, vlim = _sensor_settings(digital, x_resolution, theta_resolution, velocity_bandwidth,
                                               voltage_limit)
    bnd = _checked_bounds(bounds)
    x0 = np.zeros(4) if x0 is None else np.asarray(x0, dtype=np.float64)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be a finite (x, theta, x', theta') state of shape (4,); got {x0!r}")
    number(amplitude, "amplitude", unit="metres")
    number(omega, "omega", unit="rad/s")

    step = h if digital else dt
    if max_delay is not None:
        dm = _delay_steps(np.asarray([float(max_delay)]), step, "samples" if digital else "integration steps")[0]
        if d.size and d.max() > dm:
            raise ValueError(f"max_delay = {max_delay:g} s is below the largest delay given ({d.max() * step:g} s)")
    else:
        dm = int(d.max()) if d.size else 0
    return _Run(taus=taus, d=d, controller=controller, digital=digital, h=h, dt=dt, duration=dur,
                n_samples=int(n_samples), buffer=int(64 * math.ceil((dm + 2) / 64)), dist=dist, x_res=x_res,
                th_res=th_res, wc=wc, vlim=vlim, bounds=bnd, x0=x0)


def _run_config(inp: _Run, linear, friction, stiction, substeps, record_every):
    """The kernel's static configuration: about one second of samples per compiled segment.
    Returns (config, recorded blocks, segments)."""
    seg_blocks_target = max(1, int(round(1.0 / (inp.h * record_every))))
    n_blocks = -(-inp.n_samples // record_every)
    seg_blocks = min(n_blocks, seg_blocks_target)
    n_seg = -(-n_blocks // seg_blocks)
    cfg = _Config(linear=bool(linear), digital=inp.digital, substeps=int(substeps), record_every=int(record_every),
                  seg_blocks=int(seg_blocks), buffer=inp.buffer, n_dist=len(inp.dist), runs=2,
                  filtered=inp.digital and inp.wc is not None, limited=inp.vlim is not None,
                  friction=bool(friction) and not linear, stiction=bool(stiction))
    return cfg, n_blocks, n_seg


def _kernel_params(rig, inp: _Run, K, amplitude, omega) -> _Params:
    """The kernel's float64 parameters: Table I, the gains, the reference, the sensors, the
    disturbances and the bounds (inside ``x64()``)."""
    p, h, dt, dist, bnd = rig.params, inp.h, inp.dt, inp.dist, inp.bounds
    f64 = lambda v: jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return _Params(
        M=f64(p.M), m=f64(p.m), l=f64(p.l), J=f64(p.I + p.m * p.l ** 2), g=f64(p.g),
        alpha=f64(p.alpha), beta=f64(p.beta), b=f64(p.b), b0=f64(p.b_0), c=f64(p.c), c0=f64(p.c_0),
        A=f64(rig.A), B=f64(rig.B), K=f64(K), h=f64(h), dt=f64(dt), amp=f64(amplitude),
        omega=f64(omega), res=f64([inp.x_res, inp.th_res]), wc=f64(inp.wc if inp.wc is not None else 1.0),
        vlim=f64(inp.vlim if inp.vlim is not None else np.inf), veps=f64(STICK_VELOCITY),
        tau_stick=f64(5 * dt),
        dist_k=jnp.asarray([int(round(z.time / h)) for z in dist], dtype=jnp.int64).reshape(-1),
        dist_pend=f64([1.0 if z.kind == "pendulum" else 0.0 for z in dist]).reshape(-1),
        dist_size=f64([z.size for z in dist]).reshape(-1),
        k_rms0=jnp.asarray(int(round(RMS_SKIP / h)), dtype=jnp.int64),
        n_total=jnp.asarray(inp.n_samples, dtype=jnp.int64),
        x_bound=f64(bnd["tracking_error_m"]), th_bound=f64(bnd["theta_rad"]),
    )


def simulate(taus: ArrayLike, duration: float = 20.0, *, disturbances: Sequence = (), linear: bool = False,
             controller: str | None = None, rig: CartPendulum | None = None, x0: ArrayLike | None = None,
             amplitude: float = REFERENCE_AMPLITUDE, omega: float = REFERENCE_FREQUENCY,
             friction: bool = True, stiction: bool = True, control: bool = True,
             x_resolution: float | str = _AUTO, theta_resolution: float | str = _AUTO,
             velocity_bandwidth: float | str | None = _AUTO, voltage_limit: float | str | None = _AUTO,
             substeps: int = SUBSTEPS, sample_period: float = SAMPLE_PERIOD, record_every: int = 1,
             bounds: dict | None = None, max_delay: float | None = None,
             progress: bool | None = None) -> SimulationResult:
    """Simulate the rig tracking eq. (24) under delayed feedback, for one or many delay pairs.

    Arguments:
        taus: (2,) or (..., 2) total delays (tau1 for x, x'; tau2 for theta, theta'), seconds,
            whole samples (digital) or whole integration steps (continuous). Batched with vmap.
        duration: seconds, a whole number of samples (default 20.0).
        disturbances: :class:`Disturbance` objects or ``"KIND@TIME[:SIZE]"`` strings (default ()).
        linear: the linear model eq. (15) (no Coulomb friction); with the default continuous
            controller this is eq. (19) (default False).
        controller: "digital" (Section IV) or "continuous" (eq. (19)'s law) (default None:
            "digital" for the nonlinear model, "continuous" with ``linear``).
        rig: a :class:`~jaxctcr.CartPendulum`: its ``params`` (Table I) define the plant, its
            ``K1``, ``K2`` the controller, ``A``, ``B`` the linear model (default None:
            :func:`~jaxctcr.cart_pendulum`, Table I).
        x0: initial plant state (x, theta, x', theta') (default None: at rest at the origin).
        amplitude: of eq. (24), m (default 0.10).
        omega: of eq. (24), rad/s (default :data:`REFERENCE_FREQUENCY` = 0.1 pi).
        friction: the Coulomb terms of eqs. (7) and (12) (viscous b, c and the back-emf stay; they
            are part of eq. (15)). Nonlinear model only (default True).
        stiction: the cart's stiction of eq. (7) (default True).
        control: False runs the plant open loop (V = 0) (default True).
        x_resolution: encoder resolution of x, m; 0 is exact (default "auto":
            :data:`X_RESOLUTION` = 23e-6 with the digital controller, 0 with the continuous one).
        theta_resolution: encoder resolution of theta, rad; 0 is exact (default "auto":
            :data:`THETA_RESOLUTION`, 2 pi / 4096, with the digital controller, 0 with the continuous one).
        velocity_bandwidth: rad/s of the filtered differentiator, None for the exact velocities
            (default "auto": :data:`VELOCITY_BANDWIDTH` = 200.0 with the digital controller, None with
            the continuous one).
        voltage_limit: V, None for none (default "auto": :data:`VOLTAGE_LIMIT` = 10.0 with the
            digital controller, None with the continuous one). The four sensor and actuator
            settings are the digital controller's: the continuous one accepts only their ideal
            values, and a voltage limit.
        substeps: RK4 steps per sample; the integration step is sample_period / substeps (default 10).
        sample_period: h, seconds (default :data:`SAMPLE_PERIOD` = 0.001).
        record_every: keep every n-th sample in the time series; summary statistics use all
            (default 1).
        bounds: ``{"tracking_error_m": ..., "theta_rad": ...}`` for ``stable``; keys not given keep
            theirs (default None: :data:`BOUNDS` = {"tracking_error_m": 0.05, "theta_rad": 0.10}).
        max_delay: size the delay buffers for delays up to this many seconds (default None: the
            largest delay given); equal values let differently-delayed calls share a compilation.
        progress: show a progress bar (default None: for long runs only).

    Returns a :class:`SimulationResult` (its docstring defines every summary field).
    """
    # ---- validation (before any tracing) ----
    rig = cart_pendulum() if rig is None else rig
    inp = _checked_run(rig, taus, duration, disturbances, linear, controller, x0, amplitude, omega,
                       x_resolution, theta_resolution, velocity_bandwidth, voltage_limit, substeps,
                       sample_period, record_every, bounds, max_delay)
    cfg, n_blocks, n_seg = _run_config(inp, linear, friction, stiction, substeps, record_every)
    K = np.stack([rig.K1, rig.K2]) if control else np.zeros((2, 4))
    settle_floor = 2.0 * math.hypot(inp.x_res, rig.params.l * inp.th_res)
    flat_taus, flat_d = inp.taus.reshape(-1, 2), inp.d.reshape(-1, 2)
    h, dt = inp.h, inp.dt

    # ---- the kernel, segment by segment ----
    with x64():
        prm = _kernel_params(rig, inp, K, amplitude, omega)
        carry = _initial_carry(cfg, rig, flat_taus, flat_d, inp.x0, amplitude, omega, h, dt, K, not inp.dist,
                               (inp.x_res, inp.th_res))
        large = flat_taus.shape[0] * inp.n_samples * (1 if inp.digital else 2) > 3_000_000
        carry, state, V, dev = _run_segments(cfg, prm, carry, flat_d, n_seg, n_blocks, h, progress, large)
    t = np.arange(n_blocks) * record_every * h
    x_d = amplitude * np.sin(omega * t)

    # ---- metrics ----
    rms, stable, exceed_t, rates, settle = _summary(carry, t, dev, inp.dist, h, record_every, settle_floor)
    settings = {
        "model": "linear" if linear else "nonlinear", "controller": inp.controller, "duration": inp.duration,
        "sample_period": h, "substeps": int(substeps), "record_every": int(record_every),
        "disturbances": [z.spec() for z in inp.dist], "x0": inp.x0.tolist(), "amplitude": float(amplitude),
        "omega": float(omega), "friction": bool(friction) and not linear, "stiction": bool(stiction),
        "control": bool(control), "x_resolution": inp.x_res, "theta_resolution": inp.th_res,
        "velocity_bandwidth": inp.wc, "voltage_limit": inp.vlim, "bounds": inp.bounds,
        "settle_floor": settle_floor, "K1": rig.K1.tolist(), "K2": rig.K2.tolist(),
    }
    batch_shape = inp.taus.shape[:-1]
    shp = lambda a: np.asarray(a).reshape(batch_shape + np.asarray(a).shape[1:])  # noqa: E731
    return SimulationResult(
        taus=inp.taus, t=t, x_d=x_d, state=shp(state), V=shp(V), deviation=shp(dev), stable=shp(stable),
        rms_tracking_error_m=shp(rms), max_abs_theta_rad=shp(carry.max_th), settling_time_s=shp(settle),
        decay_rate=shp(rates), saturation=shp(carry.n_sat / inp.n_samples), exceed_time_s=shp(exceed_t),
        settings=settings,
    )
