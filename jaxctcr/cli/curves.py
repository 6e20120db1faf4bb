"""``jaxctcr curves SYSTEM --window LO:HI ...``: every CTCR crossing curve in a delay window."""

from __future__ import annotations

from .common import (CROSSING_SET_RTOL, _check_curves_request, _check_outputs, _delays, _number, _limits, _load_system, _parse_fix, _parse_window,
                     _print_json, _save_plot)


def _add_curves(sub):
    p = sub.add_parser(
        "curves", help="every CTCR crossing curve in a delay window, with root tendencies",
        description="The crossing set (omega intervals, rad/s) of the system and every crossing curve "
        "(kernel and offspring, eq. (21)) inside the window, with RT_j = sgn Re(ds/dtau_j) per point. "
        "Delays in seconds.")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file")
    p.add_argument("--window", nargs="+", required=True, metavar="LO:HI",
                   help="one LO:HI per free delay (seconds), e.g. --window 0:0.18 0:0.17")
    p.add_argument("--fix", action="append", metavar="J=VALUE",
                   help="fix delay J (1-based) at VALUE seconds (2-D slices of systems with 3+ delays)")
    p.add_argument("--method", choices=("auto", "closed-form", "general"), default="auto",
                   help="kernel solver (default auto: closed form where CE is affine in each exponential)")
    p.add_argument("--plot", metavar="FILE.png",
                   help="also save a figure of the curves (kernel solid, offspring dashed, RT arrows)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot figure")
    p.add_argument("--json", action="store_true", help="print the crossing set and the curves as JSON")
    p.set_defaults(func=_run_curves)


def _run_curves(args):
    system = _load_system(args.system)
    window, fix = _parse_window(args.window), _parse_fix(args.fix)
    _check_curves_request(system, window)
    from .._core.limits import check_regions, system_size
    from .._core.system import max_expansion_states

    if hasattr(system, "exponents") or system_size(system) <= max_expansion_states():
        check_regions(system, [j for j in range(system.n_delays) if (j + 1) not in fix], _limits(args),
                      "the crossing curves", "the characteristic quasi-polynomial's exponents are too high for "
                      "the crossing-set sweep")
    plot_fmt = _check_outputs(args, "curves", plot=args.plot) if args.plot else None
    from .._ctcr.curves import crossing_curves          # JAX: imported once the request is checked
    res = crossing_curves(system, window, fix=fix, method=args.method)
    if args.json:
        _print_json(res.to_json())
    else:
        _print_curves(res)
    if args.plot:                      # after the output: a failed figure loses none of it
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["ax"].figure

        _save_plot(figure, args.plot, plot_fmt, dpi=150)
    return 0


def _print_curves(res):
    tol = CROSSING_SET_RTOL * res.omega_max
    bands = ", ".join(f"[{_number(a, tol)}, {_number(b, tol)}]" for a, b in res.crossing_frequencies) or "empty"
    print(f"crossing set (rad/s): {bands}   (omega_max bound {res.omega_max:.6g}; {res.method})")
    om, tau, rt, ker, deg = res.points()
    print(f"{len(res.curves)} curves, {om.size} points in the window ({int(ker.sum())} kernel, "
          f"{int(deg.sum())} degenerate)")
    for i, c in enumerate(res.curves):
        j = [k + 1 for k in res.free]
        ends = " -> ".join(_delays([c.tau[p, k - 1] for k in j]) for p in (0, -1))
        print(f"  curve {i}: {len(c)} points, omega {c.omega.min():.4f}..{c.omega.max():.4f} rad/s, {ends}")
