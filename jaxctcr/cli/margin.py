"""``jaxctcr margin SYSTEM --at T1 T2 --direction D1 D2``: the delay margin along a ray of delays,
over :func:`jaxctcr._ctcr.margin.delay_margin`.

    jaxctcr margin loop.json --at 0.02 0.02 --direction 1 0.5 [--t-max T] [--no-start-check]
        [--plot FILE.png] [--overwrite] [--json]

The delays move as tau = at + t d (seconds); the margin is the first t >= 0 with a characteristic
root on the imaginary axis. Wire it with ``add_parser(subparsers)``; it runs :func:`run`.
"""

from __future__ import annotations

import math

from . import common
from .common import CLIError, _load_system


def add_parser(sub, name: str = "margin"):
    p = sub.add_parser(
        name, help="the delay margin along a ray tau = at + t d: the first imaginary-axis root",
        description="The smallest t >= 0 at which tau = at + t d (seconds) puts a characteristic root on the "
        "imaginary axis, with its frequency and root tendency; found on the (omega, t) rectangle up to the "
        "proven crossing-frequency bound, independently of the spectral engine. Delays in seconds.")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file (feedback, state-space, "
                   "quasi-polynomial)")
    p.add_argument("--at", nargs="+", type=float, required=True, metavar="T", help="the starting delays, seconds")
    p.add_argument("--direction", nargs="+", type=float, required=True, metavar="D",
                   help="the delays' rates along the ray (seconds per unit of t), one per delay")
    p.add_argument("--t-max", type=float, default=None, metavar="T",
                   help="search t in [0, T] (default: until the largest delay has grown by max(1 s, itself))")
    p.add_argument("--no-start-check", action="store_true",
                   help="skip the certified spectral check of stability at --at")
    p.add_argument("--plot", metavar="FILE.png", help="save the ray and its crossings")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot figure")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    cli = common
    system = _load_system(args.system)
    m = system.n_delays
    for flag, vals in (("--at", args.at), ("--direction", args.direction)):
        if len(vals) != m:
            raise CLIError(f"{flag} needs {m} values for this system (one per delay); got {len(vals)}: {vals}")
        if not all(math.isfinite(v) for v in vals):
            raise CLIError(f"{flag}: values must be finite numbers; got {vals}")
    cli._check_delay_values(args.at, "--at")
    if args.t_max is not None and not (math.isfinite(args.t_max) and args.t_max > 0):
        raise CLIError(f"--t-max must be a positive number; got {args.t_max}")
    plot_fmt = cli._check_outputs(args, "figure", plot=args.plot) if args.plot else None
    from .._ctcr.margin import delay_margin                      # the numerics: once the request is checked

    res = delay_margin(system, args.at, args.direction, t_max=args.t_max, check_start=not args.no_start_check)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["fig"]

        cli._save_plot(figure, args.plot, plot_fmt, dpi=120)
    if args.json:
        cli._print_json(res.to_json())
        return 0
    print(res.describe())
    for c in res.crossings[1:6]:
        print(f"   next crossing at t = {c['t']:.8g}: tau = {common._delays(c['tau'])}, omega = {c['omega']:.8g} rad/s, "
              f"RT = {c['root_tendency']:+d}")
    if len(res.crossings) > 6:
        print(f"   ... {len(res.crossings) - 6} more crossings up to t = {res.t_max:g} (--json lists them)")
    if args.plot:
        print(f"wrote {args.plot}")
    return 0
