"""``jaxctcr simulate SYSTEM ...`` for any linear delay system (the cart-pendulum keeps its own,
nonlinear and sampled, simulation).

    jaxctcr simulate loop.json --tau 0.1 0.2 [--tau 0.15 0.2 ...] --duration 10
        [--history V ...] [--step J | --impulse J] [--amplitude A] [--dt S]
        [--out FILE.h5|FILE.json] [--plot FILE.png] [--overwrite] [--json]

Several ``--tau`` are simulated together (one batch). ``--history`` is the constant state for
t <= 0 (one value for every state, or n values); ``--step J`` / ``--impulse J`` force input J
(1-based: a feedback loop's inputs, a state-space system's states, a quasi-polynomial's one input).

The command line's ``simulate`` is one parser for both (:func:`_add_simulate`): ``system`` free text,
``--tau`` as ``nargs="+", action="append"`` and :func:`add_general_arguments` adding the flags of a
general system; it runs :func:`run` for every system but ``cart-pendulum`` (see :func:`is_general`),
and for the rig takes the one ``--tau`` pair as ever (:func:`_run_rig`). :func:`add_parser` registers
a complete parser of a general system's simulation of its own.
"""

from __future__ import annotations

import json
import math
import os
import sys

from . import common
from .common import CLIError, _load_system


#: The flags only a general linear system takes, and those only the cart-pendulum does.
GENERAL_FLAGS = ("dt", "history", "step", "impulse", "amplitude", "check_roots")
RIG_FLAGS = ("disturbance", "linear")


def is_general(args) -> bool:
    """The request is for a linear system other than the rig (this module's :func:`run`)."""
    return str(args.system) != "cart-pendulum"


def add_general_arguments(p) -> None:
    """The flags of a general linear system's simulation (none clashes with the rig's)."""
    p.add_argument("--history", nargs="+", type=float, metavar="V",
                   help="constant state for t <= 0: one value for every state or n values (default 0)")
    force = p.add_mutually_exclusive_group()
    force.add_argument("--step", type=int, metavar="J", help="a unit step on input J (1-based) at t = 0")
    force.add_argument("--impulse", type=int, metavar="J", help="a unit impulse on input J (1-based) at t = 0")
    p.add_argument("--amplitude", type=float, default=1.0, metavar="A",
                   help="size of the step or impulse (default 1)")
    p.add_argument("--check-roots", action="store_true",
                   help="also compute the certified rightmost root at each point: the exact rate the fitted one "
                   "estimates")
    p.add_argument("--dt", type=float, default=None, metavar="S",
                   help="the fixed step, seconds (default: from the system's time scale, at most a quarter "
                   "of the shortest delay)")


def add_parser(sub, name: str = "simulate"):
    """A complete parser of its own for a general linear system's simulation."""
    p = sub.add_parser(
        name, help="a linear delay system in the time domain (any system; batched over delay points)",
        description="Simulate x' - sum N x'(t - h) = A0 x + sum A x(t - h) + B w (retarded or neutral; a "
        "feedback loop, a state-space system or a quasi-polynomial) from a history, with a step or impulse "
        "on an input. Delays in seconds.")
    p.add_argument("system", help="'platoon[:N]' or a JSON system file (feedback, state-space, quasi-polynomial)")
    p.add_argument("--tau", nargs="+", type=float, action="append", required=True, metavar="T",
                   help="the delays of one point, seconds (repeat --tau for several points)")
    p.add_argument("--duration", type=float, default=20.0, metavar="D", help="seconds (default 20)")
    add_general_arguments(p)
    p.add_argument("--out", metavar="FILE.h5", help="write t, x and the summary (HDF5, or JSON for FILE.json)")
    p.add_argument("--plot", metavar="FILE.png", help="save a figure of the response")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out result (and --plot figure); a file that is not a jaxctcr "
                   "result is never replaced")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (the series go to --out)")
    p.set_defaults(func=run)
    return p


def _points(args, m: int):
    tau = args.tau
    if tau and not isinstance(tau[0], (list, tuple)):
        tau = [tau]                                   # one point given as a flat list
    for t in tau:
        if len(t) != m:
            raise CLIError(f"--tau needs {m} delays (seconds) for this system; got {len(t)}: {list(t)}")
        for v in t:
            if not math.isfinite(v) or v < 0:
                raise CLIError(f"--tau: delays must be finite numbers of seconds >= 0; got {v:g}")
    return [list(t) for t in tau]


def _check_json_target(path, overwrite: bool):
    from .._core.files import check_folder
    from .._sim.linear import FORMAT

    check_folder(path, "--out")
    if not os.path.lexists(path):
        return
    try:
        with open(path, encoding="utf-8") as fh:
            ours = json.load(fh).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        ours = False
    if not ours:
        raise CLIError(f"--out {path}: exists and is not a jaxctcr linear-simulation file; it is never replaced, "
                       "even with --overwrite: choose another name")
    if not overwrite:
        raise CLIError(f"--out {path}: a jaxctcr linear-simulation file already exists; pass --overwrite to "
                       "replace it or choose another name")


def _add_rightmost_roots(system, res, info) -> None:
    """info["points"][p]["rightmost_root"]: the certified rightmost root ({re, im}, null where unknown)."""
    import warnings

    import jaxctcr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rr = jaxctcr.rightmost_roots(system, res.taus, count=1, progress=False)
    for o, ok, z in zip(info["points"], rr.verified.reshape(-1), rr.roots.reshape(-1, rr.roots.shape[-1])[:, 0]):
        o["rightmost_root"] = {"re": float(z.real), "im": float(abs(z.imag))} if ok else None


def run(args) -> int:
    """Simulate a general linear system (every system but the cart-pendulum)."""
    for flag in RIG_FLAGS:
        if getattr(args, flag, None):
            raise CLIError(f"--{flag} is the cart-pendulum's (its nonlinear rig simulation); for system "
                           f"{args.system!r} use --step J / --impulse J / --history")
    system = _load_system(args.system)
    m = system.n_delays
    points = _points(args, m)
    d = args.duration
    if not (math.isfinite(d) and d > 0):
        raise CLIError(f"--duration must be a positive number of seconds; got {d}")
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        raise CLIError(f"--dt must be a positive number of seconds; got {args.dt}")
    forcing, channel = (("step", args.step) if args.step is not None
                        else ("impulse", args.impulse) if args.impulse is not None else (None, 1))
    if forcing is None and args.history is None:
        raise CLIError("nothing to simulate: give --history V ... (the state for t <= 0), --step J or --impulse J")
    if args.out and not args.out.lower().endswith((".h5", ".hdf5", ".json")):
        raise CLIError(f"--out {args.out}: give a FILE.h5 (HDF5) or FILE.json")
    json_out = bool(args.out) and args.out.lower().endswith(".json")
    plot_fmt = common._check_outputs(args, "simulation", result=None if json_out else args.out, plot=args.plot)
    if json_out:
        _check_json_target(args.out, bool(args.overwrite))
    from .._sim.linear import simulate_linear, write_linear_simulation      # JAX: once the request is checked

    history = args.history
    if history is not None and len(history) == 1:
        history = history[0]
    res = simulate_linear(system, points, d, history=history, forcing=forcing, input=channel,
                          amplitude=args.amplitude, dt=args.dt, limits=common._limits(args))
    if args.out:
        write_linear_simulation(args.out, res)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["fig"]

        common._save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=120)
    info = res.to_json(series=False)
    if getattr(args, "check_roots", False):
        _add_rightmost_roots(system, res, info)
    if args.json:
        common._print_json(info)
        return 0
    print(res.describe())
    for o in info["points"] if getattr(args, "check_roots", False) else ():
        r = o["rightmost_root"]
        print(f"   tau = {o['tau']} s   certified rightmost root " + ("unknown (not certified)" if r is None else
              f"{r['re']:+.8g} {'+' if r['im'] >= 0 else '-'} {abs(r['im']):.8g}i (the exact decay rate {r['re']:.6g} 1/s)"))
    if args.out:
        print(f"wrote {args.out}")
    sys.stdout.flush()
    return 0


# --- the cart-pendulum rig (nonlinear, sampled) and the one simulate verb ----------------------

def _add_simulate(sub):
    p = sub.add_parser(
        "simulate", help="the rig in the time domain: eq. (24) tracking under delayed digital feedback; "
        "or any linear delay system",
        description="Simulate the cart-pendulum rig (nonlinear eqs. (1)-(2), friction, 1 kHz digital "
        "controller with quantised encoders), or with --linear the linear delayed model eq. (19). "
        "--tau are the TOTAL delays in seconds (7 ms inherent included), whole milliseconds. "
        "Any other system (a JSON system file: feedback, state-space, quasi-polynomial; 'platoon[:N]') is "
        "simulated as a linear delay system from --history, with --step J / --impulse J on an input, "
        "batched over repeated --tau points.")
    p.add_argument("system", help="'cart-pendulum' (the rig), 'platoon[:N]' or a JSON system file")
    p.add_argument("--tau", nargs="+", type=float, action="append", required=True, metavar="T",
                   help="the rig: total delays tau1 (x, x') and tau2 (theta, theta'), seconds; another system: "
                   "the delays of one point, seconds (repeat --tau for several points)")
    p.add_argument("--duration", type=float, default=20.0, metavar="D", help="seconds (default 20)")
    p.add_argument("--disturbance", action="append", default=[], metavar="KIND@T[:SIZE]",
                   help="impulse: motor@T[:SIZE] (torque on the motor, SIZE N s at the rack, default 0.1) "
                   "or pendulum@T[:SIZE] (force at the tip, N s, default 0.008); repeatable")
    p.add_argument("--linear", action="store_true", help="the linear delayed model eq. (19)")
    p.add_argument("--out", metavar="FILE.h5", help="write t, x, theta, x_d, V and the summary (HDF5); another "
                   "system: t, x and the summary (HDF5, or JSON for FILE.json)")
    p.add_argument("--plot", metavar="FILE.png", help="save the figures (paper's Figs. 4-7)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out result (and --plot figure); a file that is not a "
                   "jaxctcr result is never replaced")
    p.add_argument("--json", action="store_true",
                   help="print {tau, stable, rms_tracking_error_m, max_abs_theta_rad, settling_time_s, decay_rate}")
    add_general_arguments(p)
    p.set_defaults(func=_run_simulate)


def _run_simulate(args):
    """The rig's simulation for ``cart-pendulum``, :func:`run` for every other system."""
    if is_general(args):
        return run(args)
    if len(args.tau) != 1 or len(args.tau[0]) != 2:
        raise common.CLIError("--tau: the cart-pendulum takes one pair T1 T2 (total delays, seconds)")
    for flag in GENERAL_FLAGS:
        value = getattr(args, flag, None)
        if (value != 1.0) if flag == "amplitude" else (value not in (None, False)):   # given (not the default)
            raise common.CLIError(f"--{flag} is not a flag of the cart-pendulum's simulation (its nonlinear rig "
                                  "simulation: --disturbance, --linear)")
    args.tau = args.tau[0]
    return _run_rig(args)


def _check_simulate_request(args):
    from .._core.limits import check_memory, simulation_estimate
    from .._examples.rig import INHERENT_DELAY, SAMPLE_PERIOD
    from .._sim.simulate import SUBSTEPS

    limits = common._limits(args)
    for j, t in enumerate(args.tau):
        if not math.isfinite(t):
            raise common.CLIError(f"--tau: tau{j + 1} must be a finite number of seconds; got {t}")
        if t < INHERENT_DELAY - 1e-12:
            raise common.CLIError(
                f"--tau: tau{j + 1} = {t:g} s is below the rig's inherent delay of {INHERENT_DELAY * 1e3:g} ms; "
                f"--tau gives the TOTAL delays, which include it (the rig can only add delay), so each is "
                f">= {INHERENT_DELAY:g} s")
    d = args.duration
    if not (math.isfinite(d) and d > 0):
        raise common.CLIError(f"--duration must be a positive number of seconds; got {d}")
    samples = d / SAMPLE_PERIOD
    if samples > limits.max_samples:
        from .._core.limits import ENV_SAMPLES
        raise common.CLIError(f"--duration {d:g} s is {samples:.4g} samples of {SAMPLE_PERIOD * 1e3:g} ms, above the limit "
                       f"of {limits.max_samples:.4g} (--max-samples N or {ENV_SAMPLES} raises it)")
    steps = max(args.tau) / (SAMPLE_PERIOD / SUBSTEPS)
    est = simulation_estimate(int(samples), 1, int(min(steps, 1e18)))
    check_memory(est["memory"], limits, f"the simulation ({samples:.4g} samples, delays up to {max(args.tau):g} s)",
                 "give a shorter --duration or shorter delays")


def _run_rig(args):
    from .._sim.simulate import parse_disturbance, simulate

    dists = [parse_disturbance(s) for s in args.disturbance]
    _check_simulate_request(args)
    plot_fmt = common._check_outputs(args, "simulation", result=args.out, plot=args.plot)
    res = simulate(args.tau, args.duration, disturbances=dists, linear=args.linear)
    if args.out:
        res.to_hdf5(args.out)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["fig"]

        common._save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=120)
    info = res.summary()
    if args.json:
        common._print_json(info)
    else:
        fmt = lambda v, spec: "n/a" if v is None else format(v, spec)
        print(f"tau = {info['tau']} s ({res.settings['model']} model, {res.settings['controller']} controller, "
              f"{args.duration:g} s)")
        print(f"   stable (bounded)      {info['stable']}")
        print(f"   rms tracking error    {fmt(info['rms_tracking_error_m'], '.6g')} m (t >= 2 s)")
        print(f"   max |theta|           {fmt(info['max_abs_theta_rad'], '.6g')} rad")
        print(f"   settling time         {fmt(info['settling_time_s'], '.4g')} s")
        print(f"   decay rate            {fmt(info['decay_rate'], '.4g')} 1/s")
        if args.out:
            print(f"wrote {args.out}")
    return 0
