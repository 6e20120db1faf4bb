"""``jaxctcr roots SYSTEM --tau T ...``: the certified rightmost roots at delay points."""

from __future__ import annotations

import sys

from .common import (CLIError, _check_delay_values, _check_order, _check_outputs, _delays, _limits, _load_system, _omega_estimate,
                     _print_json, _save_plot, _unknown_line, np)


def _add_roots(sub):
    p = sub.add_parser("roots", help="rightmost characteristic roots at delay points",
                       description="The K rightmost roots (one per conjugate pair, Im >= 0) at each point.")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file")
    p.add_argument("--tau", nargs="+", type=float, action="append", required=True, metavar="T",
                   help="the delays of one point, seconds (repeat --tau for several points)")
    p.add_argument("--count", type=int, default=1, help="roots per point (default 1)")
    p.add_argument("--order", type=int, default=None, help="first collocation order N")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 3 if any point could not be certified (the output is still printed)")
    p.add_argument("--plot", metavar="FILE.png",
                   help="also save a figure of the spectrum at the first point (its roots, the certificate line)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --plot figure")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_run_roots)


def _run_roots(args):
    system = _load_system(args.system)
    m = system.n_delays
    for t in args.tau:
        if len(t) != m:
            raise CLIError(f"--tau needs {m} delays (seconds) for this system; got {len(t)}: {t}")
    if args.count < 1:
        raise CLIError("--count must be >= 1")
    _check_roots_request(system, args)
    plot_fmt = _check_outputs(args, "roots", plot=args.plot) if args.plot else None
    import warnings

    from .._roots.rightmost import rightmost_roots             # JAX: imported once the request is checked
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # counted and printed below
        res = rightmost_roots(system, np.array(args.tau, dtype=np.float64), count=args.count, order=args.order)
    out = res.to_json()
    unknown = sum(not o["verified"] for o in out)
    if args.json:
        _print_json(out)
    else:
        for o in out:
            if o.get("nu_infinite"):
                print(f"tau = {_delays(o['tau'])}   NU = infinite: {o['nu_infinite']}")
            elif o["verified"]:
                ess = (f"   essential spectrum bound C_D = {o['essential_spectrum_bound']:.6g}"
                       if o["essential_spectrum_bound"] is not None else "")
                print(f"tau = {_delays(o['tau'])}   NU = {o['nu']}{ess}")
                if o.get("rightmost_attained") is False:
                    print(f"   no root right of Re s = {o['certificate_line']:.6g}: the spectral abscissa lies in "
                          f"[C_D, {o['certificate_line']:.6g}] (it may be the supremum C_D, attained by no root)")
                for r in o["roots"]:
                    print(f"   s = {r['re']:+.10f} {'+' if r['im'] >= 0 else '-'} {abs(r['im']):.10f}i")
            else:
                print(f"tau = {_delays(o['tau'])}   UNKNOWN (not certified): {o['diagnosis']}")
                for r in o["candidates"]:
                    print(f"   uncertified candidate s = {r['re']:+.10f} + {abs(r['im']):.10f}i")
        from .._core.errors import Diagnosis

        reasons = {}
        for o in out:
            if not o["verified"]:
                code = Diagnosis.of(o["diagnosis"]).value
                reasons[code] = reasons.get(code, 0) + 1
        print(_unknown_line(unknown, reasons))
    if args.plot:                      # after the output: a failed figure loses none of it
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot(index=0)["ax"].figure

        _save_plot(figure, args.plot, plot_fmt, dpi=150)
    if unknown:
        print(f"jaxctcr: {unknown} of {len(out)} points could not be certified (marked unknown)"
              + ("; --strict: exit status 3" if args.strict else "; --strict makes this an error"),
              file=sys.stderr)
        if args.strict:
            return 3
    return 0


def _check_roots_request(system, args):
    from .._core.limits import check_delays, check_memory, check_points, max_count, roots_estimate, system_size

    limits = _limits(args)
    _check_order(args.order)
    taus = np.array(args.tau, dtype=np.float64)
    _check_delay_values(taus.reshape(-1), "--tau")
    check_points(taus.shape[0], limits, "--tau")
    n = system_size(system)
    top = max_count(n, args.order)
    if args.count > top:
        raise CLIError(f"--count {args.count}: the collocation of this {n}-state system at its top order has "
                       f"about {top} conjugate pairs of eigenvalues; ask for at most {top} roots (or raise --order)")
    est = roots_estimate(n, taus.shape[0], args.count, args.order)
    check_memory(est["memory"], limits, f"--order {est['order']} ({n * (est['order'] + 1)}-square collocation "
                 "matrices)", "give a lower --order")
    check_delays(system, taus.max(axis=0), limits, "--tau", args.order, omega=_omega_estimate(system))
