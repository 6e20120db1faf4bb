"""The identification experiments of the paper's Section I.A, run on the emulated rig and written as
the CSV recordings ``jaxctcr identify`` reads.

    python -m jaxctcr_rig.experiments --params P.json --out DIR [--seed N]

``P.json`` names the plant: a JSON object with any of the nomenclature's names (M, m, l, K_t, K_e,
b, b_0, c, c_0, n, R, r, g; SI units, Table I for those left out). ``DIR`` receives

* ``geometry.json``: what a user weighs and measures directly, {"M", "m", "l", "n", "r", "g"};
* ``stall.csv`` (t, V, F): (i), the cart held against a force transducer, V a staircase;
* ``emf.csv`` (t, V, I, x): (ii), eq. (10), the cart free, V steps and a slow sine;
* ``ramp.csv`` (t, V, x): eq. (9), V ramping slowly from rest until the cart has moved;
* ``step_1.csv`` ... (t, V, x): (iii), one voltage step from rest per file;
* ``swing.csv`` (t, theta): eqs. (13)-(14), cart locked, the pendulum released near theta = pi;
* ``impulse.csv`` (t, V, x, theta): Fig. 2, the whole uncontrolled rig from rest at theta = pi, a
  short voltage pulse.

Sensors as Section IV has them: sampled at 1 kHz (t = k h), the voltage held over each sample and
recorded as commanded, the encoders quantising x to 23 um and theta to 2 pi / 4096 (each with a
random phase, so the first count after a start comes anywhere within one count), the motor current
and the transducer force with white noise (:data:`NOISE`). A user stops a cart before the end of its
track: a recording of a moving cart ends once |x| passes :data:`SAFE_TRAVEL`.

The integrators here are the recorder's own, not the estimator's simulation: the cart without its
pendulum is the exact piecewise-exponential solution of M x'' = alpha V - (b + beta) x' - F_c with
stiction (eq. (7)) over each held sample; the locked-cart swing is scipy's DOP853 between the
velocity reversals (events), where the hub's Coulomb torque changes sign; the whole rig (impulse)
is fixed-step RK4 at h / 10 on the emulator's plant equations (:class:`jaxctcr_rig._plant.NonlinearPlant`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

from jaxctcr._examples.rig import RigParams

from ._plant import NonlinearPlant

#: The rig's sample period, s.
DT = 1e-3
#: Encoder resolutions: x (m) and theta (rad).
X_RES = 23e-6
THETA_RES = 2 * math.pi / 4096
#: White measurement noise (one standard deviation): motor current, A; transducer force, N.
NOISE = {"I": 0.01, "F": 0.03}
#: A recording of a moving cart ends once |x| passes this, m (the track ends at +/- 0.5 m).
SAFE_TRAVEL = 0.4
#: What the recorder writes for each experiment (file stem: columns).
COLUMNS = {"stall": ("t", "V", "F"), "emf": ("t", "V", "I", "x"), "ramp": ("t", "V", "x"),
           "step": ("t", "V", "x"), "swing": ("t", "theta"), "impulse": ("t", "V", "x", "theta")}
GEOMETRY = ("M", "m", "l", "n", "r", "g")


@dataclasses.dataclass(frozen=True)
class Protocol:
    """What the experimenter does (volts, seconds, radians)."""

    stall_levels: tuple = (-6.0, -4.0, -2.0, -1.0, 1.0, 2.0, 4.0, 6.0)
    stall_hold: float = 0.5
    emf_steps: tuple = (2.0, -2.0, 4.0, -4.0, 3.0, -3.0)
    emf_step_hold: float = 0.3
    emf_sine: tuple = (3.0, 0.5, 4.0)          # amplitude V, frequency Hz, duration s
    ramp_rate: float = 0.05                    # V/s
    ramp_travel: float = 0.005                 # stop once the cart has moved this far, m
    ramp_max: float = 30.0                     # s
    steps: tuple = (1.5, 3.0, 4.5)
    step_hold: float = 1.5
    swing_angle: float = 0.25                  # release angle from theta = pi, rad
    swing_hold: float = 0.2                    # held before release, s
    swing_duration: float = 40.0
    impulse_volts: float = 6.0
    impulse_width: float = 0.04
    impulse_start: float = 0.2
    impulse_duration: float = 8.0


# ---------------------------------------------------------------------------------------------
# The plant from a parameter file
# ---------------------------------------------------------------------------------------------

def load_plant_params(path) -> RigParams:
    """RigParams from a JSON parameter file {name: value} (Table I for the names left out)."""
    path = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc}); give a JSON parameter file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc.msg} at line {exc.lineno}); give a JSON parameter file") from None
    if isinstance(data, dict) and "parameters" in data and data.get("kind") == "identified-rig":
        data = {k: v["value"] for k, v in data["parameters"].items()}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the top level must be an object of parameters (M, m, l, K_t, ...)")
    names = [f.name for f in dataclasses.fields(RigParams)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{path}: unknown parameter(s) {', '.join(unknown)}; the names are {', '.join(names)}")
    try:
        return RigParams(**{k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                            for k, v in data.items()})
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def plant_from_file(path, dt: float = DT, substeps: int = 10) -> NonlinearPlant:
    """The emulator's nonlinear plant (eqs. (1)-(2), (5), friction) with the parameters of ``path``."""
    return NonlinearPlant(load_plant_params(path), dt, substeps)


# ---------------------------------------------------------------------------------------------
# Sensors
# ---------------------------------------------------------------------------------------------

class _Encoder:
    """An incremental encoder zeroed at power-on: counts with a random phase, read as count * res."""

    def __init__(self, res, rng, zero_at=None):
        self.res = res
        self.phase = rng.uniform(-0.5, 0.5)
        self.zero_at = zero_at

    def __call__(self, pos):
        counts = np.round(np.asarray(pos) / self.res + self.phase)
        if self.zero_at is None:            # absolute reading (theta: zero upright, pi hanging)
            return counts * self.res - self.phase * self.res
        return (counts - np.round(self.zero_at / self.res + self.phase)) * self.res + self.zero_at


# ---------------------------------------------------------------------------------------------
# The cart without its pendulum: exact solution over each held sample
# ---------------------------------------------------------------------------------------------

def _cart_run(p: RigParams, V, stop_travel=SAFE_TRAVEL):
    """x, x' at the sample instants for M x'' = alpha V - (b + beta) x' - F_c, F_c of eq. (7)
    (stiction at rest, breaking away when |alpha V| > b_0). The cart starts at rest at x = 0.
    Returns (x, v, n): n samples recorded (the run ends when |x| > stop_travel)."""
    k = p.b + p.beta
    tau = p.M / k
    a, b0 = p.alpha, p.b_0
    N = len(V)
    xs, vs = np.zeros(N), np.zeros(N)
    x = v = 0.0
    for i in range(N):
        xs[i], vs[i] = x, v
        if abs(x) > stop_travel:
            return xs[:i + 1], vs[:i + 1], i + 1
        F = a * V[i]
        left = DT
        while left > 0.0:
            if v == 0.0:
                if abs(F) <= b0:
                    break                       # stuck for the rest of the sample
                s = math.copysign(1.0, F)       # breaking away
            else:
                s = math.copysign(1.0, v)
            vinf = (F - b0 * s) / k
            t_end, stopped = left, False
            if vinf * s < 0:                    # decelerating: does it stop within the sample?
                t_stop = tau * math.log((v - vinf) / (-vinf))
                if t_stop < left:
                    t_end, stopped = t_stop, True
            e = math.exp(-t_end / tau)
            x = x + vinf * t_end + (v - vinf) * tau * (1.0 - e)
            v = 0.0 if stopped else vinf + (v - vinf) * e
            left = 0.0 if not stopped else left - t_end
    return xs, vs, N


def _stairs(levels, hold, lead=0.2):
    n = int(round(hold / DT))
    lead_n = int(round(lead / DT))
    return np.concatenate([np.zeros(lead_n)] + [np.full(n, float(v)) for v in levels] + [np.zeros(lead_n)])


def _t(n):
    return np.arange(n) * DT


def record_stall(p: RigParams, rng, proto: Protocol = Protocol()) -> dict:
    """(i): the cart against a force transducer (x = x' = 0): F = alpha V, eq. (5), plus noise."""
    V = _stairs(proto.stall_levels, proto.stall_hold)
    F = p.alpha * V + rng.normal(0.0, NOISE["F"], V.size)
    return {"t": _t(V.size), "V": V, "F": F}


def record_emf(p: RigParams, rng, proto: Protocol = Protocol()) -> dict:
    """(ii), eq. (10): the free cart, V steps then a slow sine; I = V / R - x' K_e n / (R r) + noise."""
    amp, freq, dur = proto.emf_sine
    ts = np.arange(int(round(dur / DT))) * DT
    V = np.concatenate([_stairs(proto.emf_steps, proto.emf_step_hold), amp * np.sin(2 * math.pi * freq * ts),
                        np.zeros(200)])
    x, v, n = _cart_run(p, V)
    V = V[:n]
    I = V / p.R - v * p.K_e * p.n / (p.R * p.r) + rng.normal(0.0, NOISE["I"], n)
    enc = _Encoder(X_RES, rng, zero_at=0.0)
    return {"t": _t(n), "V": V, "I": I, "x": enc(x)}


def record_ramp(p: RigParams, rng, proto: Protocol = Protocol()) -> dict:
    """eq. (9): V ramps slowly from 0; the recording ends once the cart has moved ramp_travel."""
    N = int(round(proto.ramp_max / DT))
    V = proto.ramp_rate * _t(N)
    x, _, _ = _cart_run(p, V, stop_travel=proto.ramp_travel)
    n = x.size
    enc = _Encoder(X_RES, rng, zero_at=0.0)
    return {"t": _t(n), "V": V[:n], "x": enc(x)}


def record_step(p: RigParams, rng, volts: float, proto: Protocol = Protocol()) -> dict:
    """(iii): one voltage step from rest (0.2 s at 0 V first)."""
    V = np.concatenate([np.zeros(200), np.full(int(round(proto.step_hold / DT)), float(volts))])
    x, _, n = _cart_run(p, V)
    enc = _Encoder(X_RES, rng, zero_at=0.0)
    return {"t": _t(n), "V": V[:n], "x": enc(x)}


# ---------------------------------------------------------------------------------------------
# The locked-cart swing: DOP853 between velocity reversals
# ---------------------------------------------------------------------------------------------

def _swing_truth(p: RigParams, angle: float, t_eval):
    """theta - pi at t_eval for (4/3) m l^2 th'' + c th' + c_0 sgn(th') + m g l sin(th) = 0 (eq. (13)
    without linearising), released from rest at ``angle`` at t = 0."""
    from scipy.integrate import solve_ivp

    J = 4.0 * p.m * p.l ** 2 / 3.0
    mgl = p.m * p.g * p.l
    out = np.full(t_eval.size, angle)
    t0, y = 0.0, np.array([angle, 0.0])
    T = float(t_eval[-1])
    while t0 < T:
        torque = -mgl * math.sin(y[0])
        if y[1] == 0.0 and abs(torque) <= p.c_0:
            out[t_eval >= t0] = y[0]            # Coulomb torque holds it: at rest from here on
            break
        s = math.copysign(1.0, y[1]) if y[1] != 0.0 else math.copysign(1.0, torque)

        def rhs(_t, q, s=s):
            return [q[1], (-mgl * math.sin(q[0]) - p.c * q[1] - p.c_0 * s) / J]

        def reversal(_t, q, s=s):
            return q[1] * s

        reversal.terminal = True
        reversal.direction = -1
        sol = solve_ivp(rhs, (t0, T), y, method="DOP853", rtol=1e-11, atol=1e-13, events=reversal,
                        dense_output=True, first_step=1e-6 if y[1] == 0.0 else None)
        sel = (t_eval >= t0) & (t_eval <= sol.t[-1])
        out[sel] = sol.sol(t_eval[sel])[0]
        if sol.status != 1:
            break
        t0, y = float(sol.t[-1]), np.array([sol.y[0, -1], 0.0])
    return out


def record_swing(p: RigParams, rng, proto: Protocol = Protocol()) -> dict:
    """eqs. (13)-(14): cart locked, the pendulum held at pi + swing_angle, then released."""
    n_hold = int(round(proto.swing_hold / DT))
    N = n_hold + int(round(proto.swing_duration / DT))
    t = _t(N)
    rel = np.maximum(t - n_hold * DT, 0.0)
    th = math.pi + _swing_truth(p, proto.swing_angle, rel)
    enc = _Encoder(THETA_RES, rng)
    return {"t": t, "theta": enc(th)}


# ---------------------------------------------------------------------------------------------
# The whole uncontrolled rig (Fig. 2): RK4 at h / 10 on the emulator's plant equations
# ---------------------------------------------------------------------------------------------

def record_impulse(p: RigParams, rng, proto: Protocol = Protocol(), substeps: int = 10) -> dict:
    """Fig. 2: from rest at theta = pi, a voltage pulse of impulse_volts for impulse_width."""
    N = int(round(proto.impulse_duration / DT))
    V = np.zeros(N)
    k0 = int(round(proto.impulse_start / DT))
    V[k0:k0 + int(round(proto.impulse_width / DT))] = proto.impulse_volts
    plant = NonlinearPlant(p, DT, substeps)
    h = plant.h
    rhs = plant.rhs
    q = [0.0, math.pi, 0.0, 0.0]
    X, TH = np.zeros(N), np.zeros(N)
    for i in range(N):
        X[i], TH[i] = q[0], q[1]
        Vi = float(V[i])
        for _ in range(substeps):
            k1 = rhs(q, Vi)
            k2 = rhs([q[j] + 0.5 * h * k1[j] for j in range(4)], Vi)
            k3 = rhs([q[j] + 0.5 * h * k2[j] for j in range(4)], Vi)
            k4 = rhs([q[j] + h * k3[j] for j in range(4)], Vi)
            q = [q[j] + (h / 6.0) * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]) for j in range(4)]
    ex, eth = _Encoder(X_RES, rng, zero_at=0.0), _Encoder(THETA_RES, rng)
    return {"t": _t(N), "V": V, "x": ex(X), "theta": eth(TH)}


# ---------------------------------------------------------------------------------------------
# All of it
# ---------------------------------------------------------------------------------------------

def run_experiments(params: RigParams, seed: int = 0, protocol: Protocol = Protocol(),
                    impulse: bool = True) -> dict:
    """Every experiment's recording as {name: {column: array}} (names: stall, emf, ramp, step_1 ...,
    swing, impulse) plus "geometry": {M, m, l, n, r, g}."""
    rng = np.random.default_rng(seed)
    out = {"geometry": {k: float(getattr(params, k)) for k in GEOMETRY},
           "stall": record_stall(params, rng, protocol), "emf": record_emf(params, rng, protocol),
           "ramp": record_ramp(params, rng, protocol)}
    for i, v in enumerate(protocol.steps, 1):
        out[f"step_{i}"] = record_step(params, rng, v, protocol)
    out["swing"] = record_swing(params, rng, protocol)
    if impulse:
        out["impulse"] = record_impulse(params, rng, protocol)
    return out


_FORMATS = {"t": "%.3f", "V": "%.6f", "F": "%.6g", "I": "%.6g", "x": "%.9g", "theta": "%.9g"}


def write_recordings(recordings: dict, out) -> dict:
    """Write {name: columns} as out/NAME.csv (and geometry as out/geometry.json); {name: path}."""
    out = os.fspath(out)
    os.makedirs(out, exist_ok=True)
    paths = {}
    for name, cols in recordings.items():
        if name == "geometry":
            path = os.path.join(out, "geometry.json")
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(cols, fh, indent=1)
                fh.write("\n")
        else:
            path = os.path.join(out, name + ".csv")
            keys = list(cols)
            data = np.column_stack([cols[k] for k in keys])
            np.savetxt(path, data, delimiter=",", header=",".join(keys), comments="",
                       fmt=[_FORMATS[k] for k in keys])
        paths[name] = path
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m jaxctcr_rig.experiments",
        description="Record the identification experiments of Section I.A on the emulated rig "
        "(CSV, SI units, 1 kHz, with the encoders' quantisation and the sensors' noise).")
    ap.add_argument("--params", required=True, metavar="P.json",
                    help="the plant: a JSON object of parameters (M, m, l, K_t, K_e, b, b_0, c, c_0, n, R, r, g)")
    ap.add_argument("--out", required=True, metavar="DIR", help="folder for the recordings (created)")
    ap.add_argument("--seed", type=int, default=0, help="noise and encoder-phase seed (default 0)")
    args = ap.parse_args(argv)
    try:
        params = load_plant_params(args.params)
    except ValueError as exc:
        print(f"python -m jaxctcr_rig.experiments: error: {exc}", file=sys.stderr)
        return 2
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        print(f"python -m jaxctcr_rig.experiments: error: --out {args.out} is not a folder", file=sys.stderr)
        return 2
    paths = write_recordings(run_experiments(params, args.seed), args.out)
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
