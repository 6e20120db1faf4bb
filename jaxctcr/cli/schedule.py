"""``jaxctcr schedule SYSTEM --inherent T ... --window LO:HI ...``: delay scheduling."""

from __future__ import annotations

import math

from .common import CLIError, _limits, _load_system, _omega_estimate, _parse_window, _print_json, np


def _parse_schedule_window(items, m):
    """--window LO:HI per delay (seconds) -> [(lo, hi), ...]; LO may equal HI (a fixed delay)."""
    if len(items) != m:
        raise CLIError(f"--window needs one LO:HI per delay ({m} for this system); got {len(items)}: {items}")
    return _parse_window(items)


def _add_schedule(sub):
    p = sub.add_parser(
        "schedule", help="delay scheduling: the delays >= the inherent ones that settle fastest",
        description="Choose tau_j >= inherent_j inside the window minimising Re(s_dom) (gamma = -1/Re(s_dom), "
        "eq. (25)); with --uncertainty, minimise the worst Re(s_dom) over the +/- box, which must lie in one "
        "stable pocket. Global map, then trust-region LP refinement with implicit root gradients; the "
        "margin is the L-inf distance to the nearest crossing curve. Delays in seconds.")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file")
    p.add_argument("--inherent", nargs="+", type=float, required=True, metavar="T",
                   help="the unavoidable delays, seconds (the rig: 0.007 0.007)")
    p.add_argument("--window", nargs="+", required=True, metavar="LO:HI",
                   help="one LO:HI per delay, seconds, containing the inherent value (e.g. 0:0.18 0:0.17)")
    p.add_argument("--uncertainty", nargs="+", type=float, metavar="D",
                   help="+/- bound on each real delay, seconds: selects the robust objective")
    p.add_argument("--step", type=float, default=None, metavar="S",
                   help="snap to the grid k*S seconds (the rig samples at 0.001) and re-verify")
    p.add_argument("--model", choices=("continuous", "sampled"), default="continuous",
                   help="re-verify/choose on the sampled-data model of the digital loop (sampled)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_run_schedule)


def _check_schedule_request(system, args, window):
    """The step grid, the uncertainty box and the global stage's grid, before anything runs."""
    from .._core.limits import (check_delays, check_memory, check_points, eig_bytes, eig_batch, system_size,
                          BASE_BYTES, FIRST_ORDER, MAP_RESULT_BYTES)

    limits = _limits(args)
    m = system.n_delays
    inh = [float(v) for v in args.inherent]
    win = [(float(lo), float(hi)) for lo, hi in window]
    if not all(math.isfinite(v) for v in inh + [x for w in win for x in w]):
        return                                       # the scheduler explains what is wrong
    unc = None
    if args.uncertainty is not None:
        unc = [float(v) for v in args.uncertainty]
        unc = unc * m if len(unc) == 1 else unc
        if not all(math.isfinite(v) and v >= 0 for v in unc):
            return
        for j, (d, (lo, hi)) in enumerate(zip(unc, win)):
            if hi > lo and 2 * d > hi - lo:
                raise CLIError(
                    f"--uncertainty: the +/- {d:g} s box on tau{j + 1} is wider than its window [{lo:g}, {hi:g}] s; "
                    "a box larger than the window is meaningless: give a smaller --uncertainty or a wider --window")
    if args.step is not None and math.isfinite(args.step) and args.step > 0:
        counts = []
        for j in range(m):
            lo = min(win[j][0], inh[j]) - (unc[j] if unc else 0.0)
            hi = win[j][1] + (unc[j] if unc else 0.0)
            counts.append(max(hi - max(lo, 0.0), 0.0) / args.step + 1)
        total = float(np.prod(counts))
        if max(counts) > limits.max_points or (args.model == "sampled" and total > limits.max_points):
            from .._core.limits import ENV_POINTS
            raise CLIError(f"--step {args.step:g} s puts {total:.4g} grid points in the window, above the limit of "
                           f"{limits.max_points:.4g} (--max-points N or {ENV_POINTS} raises it); give a coarser "
                           "--step (the rig samples at 0.001 s)")
    # the global stage: 60 points over [inherent, hi] per delay, extended to the box's reach
    points = 1.0
    for j in range(m):
        lo, hi = win[j]
        d = unc[j] if unc else 0.0
        low = max(0.0, min(lo, inh[j] - d))
        h = (hi - inh[j]) / 59 if hi > inh[j] else max((inh[j] - low) / 15, d / 2, 1e-3)
        points *= (hi + d - low) / h + 2 if h > 0 else 1
    check_points(points, limits, "the scheduler's global grid")
    n = system_size(system)
    check_memory(BASE_BYTES + eig_bytes(n, FIRST_ORDER, eig_batch(int(min(points, 2**31)))) + MAP_RESULT_BYTES * points,
                 limits, f"the scheduler's global map ({points:.4g} points)", "give a smaller window or --uncertainty")
    reach = [w[1] + (unc[j] if unc else 0.0) for j, w in enumerate(win)]
    check_delays(system, reach, limits, "--window" + ("/--uncertainty" if unc else ""),
                 omega=_omega_estimate(system))


def _run_schedule(args):
    system = _load_system(args.system)
    m = system.n_delays
    if len(args.inherent) != m:
        raise CLIError(f"--inherent needs {m} delays (seconds) for this system; got {len(args.inherent)}")
    unc = args.uncertainty
    if unc is not None and len(unc) not in (1, m):
        raise CLIError(f"--uncertainty needs {m} bounds (seconds), one per delay; got {len(unc)}")
    window = _parse_schedule_window(args.window, m)
    _check_schedule_request(system, args, window)
    from .._schedule.schedule import SampledModelUnavailable, schedule      # JAX: once the request is checked
    try:
        res = schedule(system, args.inherent, window, objective="robust" if unc is not None else "decay",
                       uncertainty=unc, step=args.step, model=args.model)
    except SampledModelUnavailable as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        _print_json(res.to_json())
    else:
        print(res.describe())
    return 0
