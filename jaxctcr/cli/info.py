"""``jaxctcr info FILE``: summarise a result file (map, checkpoint, simulation)."""

from __future__ import annotations

import json

from .common import _print_json


def _add_info(sub):
    p = sub.add_parser("info", help="summarise a result file (map, checkpoint, simulation)")
    p.add_argument("file", help="an HDF5 file written by jaxctcr")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_run_info)


def _run_info(args):
    from .._maps.describe import describe_file

    info = describe_file(args.file)
    if args.json:
        _print_json(info)
        return 0
    cp = info.get("checkpoint")
    if cp is not None:
        bad = cp.get("corrupt_tiles") or []
        print(f"{info['file']}: INCOMPLETE jaxctcr {info['kind']} checkpoint of an unfinished run: "
              f"{cp['tiles_done']} of {cp['tiles']} tiles done ({100 * cp['fraction_done']:.0f} %"
              + (f", {cp['points_done']} of {cp['points']} points" if "points" in cp else "") + "); "
              + (f"tiles {bad} fail their checksum and will be recomputed; " if bad else "")
              + (f"being written now by {cp['running']}" if cp.get("running") else
                 "continue it with `jaxctcr map ... --resume` (the same arguments) or discard it with --restart"))
    else:
        print(f"{info['file']}: jaxctcr {info['kind']} file (version {info.get('jaxctcr_version')})")
    for key in ("system", "grid", "inherent", "stable_fraction", "estimate", "best", "checkpoint", "curves", "tau", "duration",
                "summary", "settings", "datasets"):
        if key in info:
            print(f"  {key}: {json.dumps(info[key])}")
    return 0
