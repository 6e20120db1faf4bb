"""``jaxctcr intervals SYSTEM --tau-range LO:HI``: CTCR along one free delay (every stability switch,
NU on each interval, the delay margin, a figure), over :func:`jaxctcr.stability_intervals`.

    jaxctcr intervals loop.json --tau-range 0:0.5 [--fix J=VALUE ...] [--no-check]
        [--plot FILE.png] [--overwrite] [--json]

A system with m delays needs m - 1 of them fixed (``--fix J=VALUE``, 1-based J, seconds); the one
left is the free delay. Wire it with ``add_parser(subparsers)``; it runs :func:`run`.
"""

from __future__ import annotations

import math

from . import common
from .common import CLIError, _load_system


def add_parser(sub, name: str = "intervals"):
    p = sub.add_parser(
        name, help="stability intervals along one free delay: every switch, NU per interval, the delay margin",
        description="CTCR in one delay: the crossings tau_c = (theta + 2 pi k)/omega with their root tendencies, "
        "NU (roots with Re s > 0) on each interval between them, cross-checked at each interval's midpoint "
        "against the certified spectral count, and the delay margin. Delays in seconds.")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file (feedback, state-space, "
                   "quasi-polynomial)")
    p.add_argument("--tau-range", required=True, metavar="LO:HI",
                   help="the free delay's range to report, seconds (the analysis runs from 0)")
    p.add_argument("--fix", action="append", metavar="J=VALUE",
                   help="fix delay J (1-based) at VALUE seconds; all delays but one must be fixed")
    p.add_argument("--no-check", action="store_true",
                   help="skip the midpoint cross-check against the certified spectral count")
    p.add_argument("--plot", metavar="FILE.png", help="save NU against the free delay")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot figure")
    p.add_argument("--json", action="store_true", help="print the intervals as JSON")
    p.set_defaults(func=run)
    return p


def _range(text):
    parts = str(text).split(":")
    if len(parts) != 2:
        raise CLIError(f"--tau-range expects LO:HI in seconds, e.g. 0:0.5; got {text!r}")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise CLIError(f"--tau-range expects numbers LO:HI (seconds); got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo < 0 or not hi > lo:
        raise CLIError(f"--tau-range {text}: give finite seconds with 0 <= LO < HI")
    return lo, hi


def run(args) -> int:
    cli = common
    system = _load_system(args.system)
    lo, hi = _range(args.tau_range)
    fix = cli._parse_fix(args.fix)
    m = system.n_delays
    for j in fix:
        if j > m:
            raise CLIError(f"--fix {j}=...: the system has {m} delays (J is 1..{m})")
    if len(fix) != m - 1:
        raise CLIError(f"intervals needs exactly one free delay: the system has {m} delays and {len(fix)} are fixed; "
                       f"fix {m - 1} of them with --fix J=VALUE" + ("; for two free delays use `jaxctcr map`"
                                                                    if len(fix) == m - 2 else ""))
    cli._check_curves_request(system, [(0.0, hi)])
    plot_fmt = cli._check_outputs(args, "figure", plot=args.plot) if args.plot else None
    from .._ctcr.intervals import stability_intervals   # JAX: once the request is checked

    res = stability_intervals(system, (lo, hi), fix=fix, check=not args.no_check)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(6.4, 3.4), constrained_layout=True)
            res.plot(ax=ax)
            ax.set_title("stability intervals" + ("" if res.delay_margin is None
                                                   else f", delay margin {res.delay_margin:.6g} s"))
            return fig

        cli._save_plot(figure, args.plot, plot_fmt, dpi=120)
    out = res.to_json()
    if args.json:
        cli._print_json(out)
        return 0
    j = res.delay
    fixed = ", ".join(f"tau{k} = {v:g} s" for k, v in sorted(res.fixed.items()))
    print(f"tau{j} in [{lo:g}, {hi:g}] s" + (f" ({fixed})" if fixed else "")
          + (": s = 0 is a root at every delay (nothing is asymptotically stable)" if res.zero_root else ""))
    for a, b, n in zip(res.edges[:-1], res.edges[1:], res.nu):
        if b > lo:
            print(f"   [{max(a, lo):.8g}, {b:.8g}] s   NU = {int(n)}" + ("   stable" if n == 0 and not res.zero_root else ""))
    for s in res.switches:
        if s["tau"] >= lo:
            print(f"   switch at tau{j} = {s['tau']:.8g} s, omega = {s['omega']:.8g} rad/s, RT = {s['rt']:+d} "
                  f"(NU {s['nu_before']} -> {s['nu_after']})" + (" degenerate" if s["degenerate"] else ""))
    print("   delay margin: " + (f"{res.delay_margin:.8g} s" if res.delay_margin is not None
                                 else "none (unstable at 0)" if not res.stable_at_zero else f"none below {hi:g} s"))
    if args.plot:
        print(f"wrote {args.plot}")
    return 0
