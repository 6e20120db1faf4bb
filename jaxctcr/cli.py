"""The ``jaxctcr`` command line: thin over the public API. Delays are in seconds everywhere.

Each verb has an ``_add_<verb>(subparsers)`` and a ``_run_<verb>(args)``; verbs are grouped by the
issue that owns them so that they can grow independently.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _load_system(spec):
    from ._system import load_system
    return load_system(spec)


def _print_json(obj):
    print(json.dumps(obj, indent=None, allow_nan=True))


# --- roots / map (foundation) -----------------------------------------------------------------
# (filled in by the foundation work)

# --- curves (CTCR) ------------------------------------------------------------------------------

# --- simulate (time domain) ---------------------------------------------------------------------

# --- schedule -----------------------------------------------------------------------------------

# --- push / rig-status (hardware) ---------------------------------------------------------------

# --- info ---------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxctcr",
        description="Stability maps (CTCR), rightmost roots and delay scheduling for multiple-delay "
        "LTI systems. Every delay is in seconds.",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for name, obj in list(globals().items()):
        if name.startswith("_add_") and callable(obj):
            obj(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, TypeError, OSError) as exc:
        print(f"jaxctcr {args.verb}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
