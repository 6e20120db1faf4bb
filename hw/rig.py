"""``python -m hw.rig``: run the rig emulator (reference controller) on loopback TCP or a serial port.

    python -m hw.rig --port 5757 --key-file rig.key [--log rig_audit.jsonl]

Delays are in seconds. The emulator listens on 127.0.0.1 unless ``--host`` says otherwise, prints one
line ``hw.rig: listening on tcp://HOST:PORT`` when it is ready, and stops on SIGINT/SIGTERM or after
``--duration`` seconds.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from ._emulator import Rig, RigConfig, key_file_warning


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hw.rig",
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
    p.add_argument("--duration", type=float, default=None, help="stop by itself after this many seconds")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.port is None and args.serial is None:
        print("python -m hw.rig: error: give --port PORT (TCP) and/or --serial URL", file=sys.stderr)
        return 2
    try:
        cfg = RigConfig(max_delay=args.max_delay, safe=None if args.safe_off else tuple(args.safe),
                        window=args.window, overrun_limit=args.overrun_limit, plant=args.plant)
        rig = Rig(args.key_file, cfg, log=args.log)
    except (ValueError, TypeError, OSError) as exc:
        print(f"python -m hw.rig: error: {exc}", file=sys.stderr)
        return 2
    warn = key_file_warning(args.key_file)
    if warn:
        print(f"python -m hw.rig: warning: {warn}", file=sys.stderr)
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
                print(f"python -m hw.rig: error: cannot listen on {args.host}:{args.port} ({exc}); "
                      "pick another --port", file=sys.stderr)
                return 2
            print(f"hw.rig: listening on tcp://{args.host}:{port} (audit log {args.log})", flush=True)
        if args.serial is not None:
            try:
                rig.serve_serial(args.serial, args.baud)
            except Exception as exc:  # noqa: BLE001 - pyserial raises its own types
                print(f"python -m hw.rig: error: cannot open serial port {args.serial!r} ({exc})", file=sys.stderr)
                return 2
            print(f"hw.rig: serving serial {args.serial} (audit log {args.log})", flush=True)
        done.wait(args.duration)
    finally:
        rig.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
