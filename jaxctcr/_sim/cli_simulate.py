"""``jaxctcr simulate SYSTEM ...`` for any linear delay system (the cart-pendulum keeps its own,
nonlinear and sampled, simulation).

    jaxctcr simulate loop.json --tau 0.1 0.2 [--tau 0.15 0.2 ...] --duration 10
        [--history V ...] [--step J | --impulse J] [--amplitude A] [--dt S]
        [--out FILE.h5|FILE.json] [--plot FILE.png] [--overwrite] [--json]

Several ``--tau`` are simulated together (one batch). ``--history`` is the constant state for
t <= 0 (one value for every state, or n values); ``--step J`` / ``--impulse J`` force input J
(1-based: a feedback loop's inputs, a state-space system's states, a quasi-polynomial's one input).

Wiring into the command line, next to the cart-pendulum's ``simulate``: one parser for both, with
``system`` free text, ``--tau`` as ``nargs="+", action="append"`` and :func:`add_general_arguments`
adding the flags of this module; its run function calls :func:`run` for every system but
``cart-pendulum`` (see :func:`is_general`), and for the rig takes the one ``--tau`` pair as before.
Or :func:`add_parser` registers a complete parser of its own.
"""

from __future__ import annotations

import json
import math
import os
import sys

# the package's private layers, in one place, imported on first use: ``--help`` loads no numerics, and the
# command line's module may import this one


def _load_system(spec):
    from .._core.feedback import load_system
    return load_system(spec)


def _cli():
    from .. import cli
    return cli


def CLIError(message):
    """The command line's one-line user error (exit status 2)."""
    return _cli().CLIError(message)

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
    from .linear import FORMAT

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
    plot_fmt = _cli()._check_outputs(args, "simulation", result=None if json_out else args.out, plot=args.plot)
    if json_out:
        _check_json_target(args.out, bool(args.overwrite))
    from .linear import simulate_linear, write_linear_simulation      # JAX: once the request is checked

    history = args.history
    if history is not None and len(history) == 1:
        history = history[0]
    res = simulate_linear(system, points, d, history=history, forcing=forcing, input=channel,
                          amplitude=args.amplitude, dt=args.dt)
    if args.out:
        write_linear_simulation(args.out, res)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["fig"]

        _cli()._save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=120)
    info = res.to_json(series=False)
    if getattr(args, "check_roots", False):
        _add_rightmost_roots(system, res, info)
    if args.json:
        _cli()._print_json(info)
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
