"""``python -m jaxctcr_rig.rig``: run the rig emulator (reference controller) on loopback TCP or a serial port.

    python -m jaxctcr_rig.rig --port 5757 --key-file rig.key [--log rig_audit.jsonl]
    python -m jaxctcr_rig.rig --verify-log rig_audit.jsonl --key-file rig.key

Delays are in seconds. The emulator listens on 127.0.0.1 unless ``--host`` says otherwise, prints one
line ``jaxctcr_rig.rig: listening on tcp://HOST:PORT`` when it is ready, and stops on SIGINT/SIGTERM or after
``--duration`` seconds. ``--verify-log`` checks an audit log (all its segments, the head record and
every record's HMAC) and exits 0 when it is intact, 1 naming the first bad record otherwise.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from jaxctcr.hw.protocol import load_key

from ._audit import LogVerifyError, check_log
from ._emulator import Rig, RigConfig, key_file_warning


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m jaxctcr_rig.rig",
        description="Reference controller and emulator of the cart-pendulum rig: a 1 kHz loop with two "
        "feedback delay buffers, driven by authenticated delay pushes (see hw/PROTOCOL.md). Seconds.",
    )
    p.add_argument("--port", type=int, default=None, help="TCP port to listen on (0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument("--serial", metavar="URL", default=None,
                   help="serve a serial port instead of / besides TCP (device path or pyserial URL)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument("--key-file", required=True, metavar="KEY", help="raw shared key, at least 32 bytes")
    p.add_argument("--log", metavar="FILE", default="rig_audit.jsonl",
                   help="append-only audit log, JSON lines (default ./rig_audit.jsonl)")
    p.add_argument("--max-delay", type=float, default=RigConfig.max_delay,
                   help=f"longest delay the buffers hold, s (default {RigConfig.max_delay})")
    p.add_argument("--safe", type=float, nargs=2, metavar=("T1", "T2"), default=list(RigConfig.safe),
                   help="start-up pair and fallback pair on lease expiry, s (default 0.007 0.007)")
    p.add_argument("--safe-off", action="store_true", help="on lease expiry switch the motors off instead")
    p.add_argument("--window", type=float, default=RigConfig.window,
                   help=f"accepted host clock offset, s (default {RigConfig.window})")
    p.add_argument("--overrun-limit", type=float, default=RigConfig.overrun_limit,
                   help=f"loop lateness that latches a fault, s (default {RigConfig.overrun_limit})")
    p.add_argument("--plant", choices=("nonlinear", "linear"), default=RigConfig.plant,
                   help="emulated plant: the simulation's nonlinear model (default) or eq. (15)")
    p.add_argument("--system", metavar="RIG.json", default=None,
                   help="the rig the controller runs (its LQR gain, e.g. jaxctcr identify's RIG.json; default Table I)")
    p.add_argument("--plant-params", metavar="P.json", default=None,
                   help="the emulated plant's parameters, a JSON object (M, m, l, K_t, ...; default: --system's)")
    p.add_argument("--duration", type=float, default=None, help="stop by itself after this many seconds")
    p.add_argument("--max-connections", type=int, default=RigConfig.max_connections,
                   help=f"authenticated sessions served at once (default {RigConfig.max_connections})")
    p.add_argument("--handshake-timeout", type=float, default=RigConfig.handshake_timeout,
                   help="seconds a connection has to complete its authenticated hello "
                   f"(default {RigConfig.handshake_timeout})")
    p.add_argument("--idle-timeout", type=float, default=RigConfig.idle_timeout,
                   help=f"close a session after this many seconds without an authenticated frame "
                   f"(default {RigConfig.idle_timeout:g})")
    p.add_argument("--log-max-bytes", type=int, default=RigConfig.log_max_bytes,
                   help=f"rotate the audit log at this size (default {RigConfig.log_max_bytes})")
    p.add_argument("--log-keep", type=int, default=RigConfig.log_keep,
                   help=f"old audit log segments kept (FILE.1, FILE.2, ...; default {RigConfig.log_keep})")
    p.add_argument("--verify-log", metavar="FILE", default=None,
                   help="verify the audit log FILE with --key-file and exit: 0 intact, 1 naming the first bad record")
    return p


def verify_main(path, key_file) -> int:
    """``--verify-log``: 0 and a summary when the log is intact, 1 and the first bad record otherwise."""
    try:
        key = load_key(key_file)
    except (ValueError, TypeError) as exc:
        print(f"python -m jaxctcr_rig.rig: error: {exc}", file=sys.stderr)
        return 2
    if not os.path.exists(path) and not os.path.exists(path + ".head"):
        print(f"python -m jaxctcr_rig.rig: error: no audit log {path}; give the --log file of the rig", file=sys.stderr)
        return 2
    try:
        rep = check_log(path, key)
    except LogVerifyError as exc:
        print(f"python -m jaxctcr_rig.rig: {path}: NOT INTACT: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"python -m jaxctcr_rig.rig: error: cannot read the audit log {path} ({exc.strerror}); give the --log file "
              "of the rig", file=sys.stderr)
        return 2
    files = len(rep["files"])
    print(f"{path}: intact: {rep['records']} records in {files} file{'s' if files != 1 else ''}, "
          f"{rep['sealed']} sealed by the head record {path}.head"
          + (f", {rep['unsealed']} after it" if rep["unsealed"] else "")
          + ("; every record's HMAC checked" if rep["authenticated"] else ""))
    for note in rep["notes"]:
        print(f"  note: {note}")
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.verify_log is not None:
        return verify_main(args.verify_log, args.key_file)
    if args.port is None and args.serial is None:
        print("python -m jaxctcr_rig.rig: error: give --port PORT (TCP) and/or --serial URL", file=sys.stderr)
        return 2
    try:
        system = plant_params = None
        if args.system is not None:
            import json

            from jaxctcr._identify import rig_system_from_json
            with open(args.system, "r", encoding="utf-8") as fh:
                system = rig_system_from_json(json.load(fh), source=args.system)
        if args.plant_params is not None:
            from .experiments import load_plant_params
            plant_params = load_plant_params(args.plant_params)
        cfg = RigConfig(max_delay=args.max_delay, safe=None if args.safe_off else tuple(args.safe),
                        window=args.window, overrun_limit=args.overrun_limit, plant=args.plant,
                        max_connections=args.max_connections, handshake_timeout=args.handshake_timeout,
                        idle_timeout=args.idle_timeout, log_max_bytes=args.log_max_bytes, log_keep=args.log_keep,
                        system=system, plant_params=plant_params)
        rig = Rig(args.key_file, cfg, log=args.log)
    except (ValueError, TypeError, OSError) as exc:
        print(f"python -m jaxctcr_rig.rig: error: {exc}", file=sys.stderr)
        return 2
    warn = key_file_warning(args.key_file)
    if warn:
        print(f"python -m jaxctcr_rig.rig: warning: {warn}", file=sys.stderr)
    done = threading.Event()

    def _stop(signum, frame):
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        rig.start()
        if args.port is not None:
            try:
                port = rig.serve_tcp(args.host, args.port)
            except OSError as exc:
                print(f"python -m jaxctcr_rig.rig: error: cannot listen on {args.host}:{args.port} ({exc}); "
                      "pick another --port", file=sys.stderr)
                return 2
            print(f"jaxctcr_rig.rig: listening on tcp://{args.host}:{port} (audit log {args.log})", flush=True)
        if args.serial is not None:
            try:
                rig.serve_serial(args.serial, args.baud)
            except Exception as exc:  # noqa: BLE001 - pyserial raises its own types
                print(f"python -m jaxctcr_rig.rig: error: cannot open serial port {args.serial!r} ({exc})", file=sys.stderr)
                return 2
            print(f"jaxctcr_rig.rig: serving serial {args.serial} (audit log {args.log})", flush=True)
        done.wait(args.duration)
    finally:
        rig.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
