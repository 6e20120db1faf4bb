"""``jaxctcr identify``: the rig file (RIG.json) from the recordings of Section I.A.

    jaxctcr identify --geometry GEOM.json --stall STALL.csv --emf EMF.csv --ramp RAMP.csv \\
        --steps STEP1.csv [STEP2.csv ...] --swing SWING.csv [--impulse IMPULSE.csv] --out RIG.json \\
        [--plot FIG.png] [--json] [--lqr-Q Q1 Q2 Q3 Q4] [--lqr-R R] [--overwrite]

Exit status: 0 identified; 1 written, but some parameter is not confident (its fit did not
converge or its standard error is at least its size: the file and the output mark it); 2 bad input
(one line naming the file and what is wrong; nothing written).
"""

from __future__ import annotations

import json
import os
import sys

PROG = "jaxctcr identify"


def add_parser(subparsers):
    p = subparsers.add_parser(
        "identify", help="identify a cart-pendulum rig from its recordings (the paper's Section I.A)",
        description="Identify the cart-pendulum rig component by component from its recordings (CSV with a "
        "header row, SI units, theta in rad with pi hanging) and write the rig file RIG.json, a system file "
        "every verb accepts: the parameters with their standard errors and the LQR gain of eqs. (16)-(17) "
        "on the identified model. Exit 0 identified, 1 written but not confident, 2 bad input.")
    p.add_argument("--geometry", required=True, metavar="GEOM.json",
                   help='what is weighed and measured: {"M": kg, "m": kg, "l": m, "n": gear ratio, "r": m, "g": m/s^2}')
    p.add_argument("--stall", required=True, metavar="STALL.csv", help="(i) t, V, F: cart held against a force transducer")
    p.add_argument("--emf", required=True, metavar="EMF.csv", help="(ii) t, V, I, x: the free cart (eq. (10))")
    p.add_argument("--ramp", required=True, metavar="RAMP.csv", help="t, V, x: V ramps slowly until the cart moves (eq. (9))")
    p.add_argument("--steps", required=True, nargs="+", metavar="STEP.csv",
                   help="(iii) t, V, x: one voltage step from rest per file")
    p.add_argument("--swing", required=True, metavar="SWING.csv",
                   help="t, theta: cart locked, the pendulum released near theta = pi (eqs. (13)-(14))")
    p.add_argument("--impulse", metavar="IMPULSE.csv", default=None,
                   help="t, V, x, theta: the uncontrolled rig from rest at pi, a short voltage pulse (Fig. 2's validation)")
    p.add_argument("--out", required=True, metavar="RIG.json", help="the rig file to write")
    p.add_argument("--plot", metavar="FIG.png", default=None,
                   help="Fig. 2 for this rig (recorded vs simulated impulse response) and one panel per experiment")
    p.add_argument("--json", action="store_true",
                   help="print the parameters (M, m, l, K_t, K_e, R, b, b_0, c, c_0, n, r, g) with their standard errors as JSON")
    p.add_argument("--lqr-Q", nargs=4, type=float, metavar=("Q1", "Q2", "Q3", "Q4"), default=None,
                   help="diagonal LQR state weight of eq. (16) (default eq. (17): 4500 3000 30 30)")
    p.add_argument("--lqr-R", type=float, default=None, metavar="R", help="LQR input weight (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing rig file / figure")
    p.set_defaults(func=run)
    return p


def _check_out(path, overwrite):
    from .._core.files import FilePolicyError, check_folder

    check_folder(path, "--out")
    if not os.path.lexists(path):
        return
    if not os.path.isfile(path):
        raise FilePolicyError(f"--out {path}: exists and is not a regular file; it is never replaced")
    try:
        with open(path, "r", encoding="utf-8") as fh:
            kind = json.load(fh).get("kind")
    except (OSError, ValueError, AttributeError):
        kind = None
    if kind != "identified-rig":
        raise FilePolicyError(f"--out {path}: exists and is not a rig file; it is never replaced, even with "
                              "--overwrite: choose another name")
    if not overwrite:
        raise FilePolicyError(f"--out {path}: a rig file already exists; pass --overwrite to replace it")


def run(args) -> int:
    import numpy as np

    from .._core.errors import JaxctcrError
    from .._core.files import atomic_path, check_distinct, check_plot_target, save_figure
    from .._identify.pipeline import identify

    try:
        inputs = {"--geometry": args.geometry, "--stall": args.stall, "--emf": args.emf, "--ramp": args.ramp,
                  "--swing": args.swing, "--impulse": args.impulse}
        inputs.update({f"--steps ({i + 1})": s for i, s in enumerate(args.steps)})
        check_distinct({**inputs, "--out": args.out, "--plot": args.plot})
        _check_out(args.out, args.overwrite)
        fmt = check_plot_target(args.plot, "--plot", args.overwrite) if args.plot else None
        Q = None if args.lqr_Q is None else np.diag(args.lqr_Q)
        res = identify(args.geometry, args.stall, args.emf, args.ramp, args.steps, args.swing, args.impulse,
                       lqr_Q=Q, lqr_R=args.lqr_R)
        obj = res.to_json()
    except (JaxctcrError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 2
    with atomic_path(args.out) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
            fh.write("\n")
    if args.plot:
        fig = res.plot()
        save_figure(fig, args.plot, fmt, dpi=110)
        import matplotlib.pyplot as plt
        plt.close(fig)
    if args.json:
        print(json.dumps({k: {"value": e.value, "stderr": e.stderr, "unit": e.unit, "status": e.status}
                          for k, e in res.estimates.items()}, indent=1))
    else:
        print(res.summary())
        print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    for p in res.problems:
        print(f"{PROG}: warning: not confident: {p}", file=sys.stderr)
    return 0 if res.confident else 1
