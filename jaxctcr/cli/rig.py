"""``jaxctcr push`` and ``jaxctcr rig-status``: the link to the rig's real-time controller."""

from __future__ import annotations

from .common import CLIError, _print_json


_RIG_HELP = "rig address: tcp://HOST:PORT, serial:DEVICE?baud=N or a pyserial URL (socket://, loop://)"


def _rig_link_args(p):
    p.add_argument("--rig", required=True, metavar="URL", help=_RIG_HELP)
    p.add_argument("--key-file", required=True, metavar="KEY", help="raw shared key file (>= 32 bytes)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for each reply (default 2)")
    p.add_argument("--retries", type=int, default=2, help="extra attempts on a timeout (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_push(sub):
    p = sub.add_parser(
        "push", help="push a delay pair (seconds) to the rig controller",
        description="Push (tau1, tau2) in seconds to the rig's real-time controller. With --map the pair "
        "is checked on the map's system first and an unstable pair is refused unless --force --reason. "
        "Exit status 0 when the rig acknowledged, non-zero on any refusal.",
    )
    _rig_link_args(p)
    p.add_argument("--tau", required=True, nargs=2, type=float, metavar=("T1", "T2"), help="delays, seconds")
    p.add_argument("--map", metavar="FILE.h5", help="stability map (jaxctcr map) to check the pair against")
    p.add_argument("--force", action="store_true", help="push a pair the map calls unstable (needs --reason)")
    p.add_argument("--reason", metavar="TEXT", help="why; recorded in the rig's audit log")
    p.set_defaults(func=_run_push)


def _run_push(args):
    from .. import hw

    if args.force and not (args.reason or "").strip():
        raise CLIError("--force needs --reason TEXT (it is recorded in the rig's audit log)")
    try:
        ack = hw.push_delays(args.rig, args.tau, args.key_file, map=args.map, force=args.force,
                             reason=args.reason, timeout=args.timeout, retries=args.retries,
                             warn=hw.stderr_warner("jaxctcr push"))
    except hw.RigError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        _print_json({"applied": ack["applied"], "sample": ack["sample"]})
    else:
        t1, t2 = ack["applied"]
        print(f"applied tau1 = {t1:g} s, tau2 = {t2:g} s at sample {ack['sample']}"
              + (f" (map sha256 {ack['map'][:12]}...)" if ack["map"] else ""))
    return 0


def _add_rig_status(sub):
    p = sub.add_parser(
        "rig-status", help="read back the delays in force at the rig controller",
        description="Read back the delay pair in force at the rig (seconds) and the sample at which it took "
        "effect.",
    )
    _rig_link_args(p)
    p.set_defaults(func=_run_rig_status)


def _run_rig_status(args):
    from .. import hw

    try:
        st = hw.read_delays(args.rig, args.key_file, timeout=args.timeout, retries=args.retries,
                            warn=hw.stderr_warner("jaxctcr rig-status"))
    except hw.RigError as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        _print_json({"tau": st["tau"], "sample": st["sample"]})
    else:
        t1, t2 = st["tau"]
        line = f"tau1 = {t1:g} s, tau2 = {t2:g} s in force since sample {st['sample']} (now {st['now']}); " \
               f"mode {st['mode']}"
        if st["fault"]:
            line += f"; fault: {st['fault']}"
        if st["map"]:
            line += f"; map sha256 {st['map'][:12]}..."
        print(line)
    return 0
