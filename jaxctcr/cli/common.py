"""What the verbs of the command line share: the one-line user error, the parser, the bounds on
work, the file policy of outputs (their locks held for the command), JSON printing, and the parsing
of grids, fixed delays and windows. Nothing here imports JAX (or numpy) at module level: ``--help``
and argument errors answer without them."""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import json
import math
import os

from .._core.errors import JaxctcrError


class _LazyNumpy:
    """numpy, imported on first use: ``--help`` and argument errors answer without it (and without
    JAX: every verb imports what it computes with inside its ``_run_`` function)."""

    def __getattr__(self, name):
        import numpy
        return getattr(numpy, name)


np = _LazyNumpy()


class CLIError(JaxctcrError):
    """A user-facing error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage is one --help away)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())} (see {self.prog} --help)\n")


def _omega_estimate(system) -> float:
    """A bound on the system's crossing frequencies for the delay limits (imports the CTCR layer)."""
    from .._ctcr.problem import crossing_frequency_bound
    return crossing_frequency_bound(system)


def _load_system(spec):
    """A system by name or from a system file, of every kind (:func:`jaxctcr.load_system`)."""
    from .._examples.catalog import load_system
    return load_system(spec)


def _print_json(obj):
    print(json.dumps(obj, indent=None, allow_nan=True))


def _seconds(v, digits: int = 6) -> str:
    """A delay (seconds) to ``digits`` significant digits, without float noise: 0.026, not
    0.026000000000000002; 0, not -0."""
    v = float(v)
    if v == 0:
        return "0"
    return f"{v:.{digits}g}"


#: A crossing frequency within this fraction of the set's proven bound omega_max of 0 is 0: the
#: sweep's rounding (-6.25e-10 rad/s) printed as a number would claim digits nobody computed.
CROSSING_SET_RTOL = 1e-9


def _number(v, tol: float = 0.0, digits: int = 6) -> str:
    """A number to ``digits`` significant digits, 0 where ``|v| <= tol`` (rounding noise)."""
    v = float(v)
    return "0" if abs(v) <= tol else f"{v:.{digits}g}"


def _delays(tau, digits: int = 6) -> str:
    """A delay point as the CLI prints it: ``(0.026, 0) s``."""
    return "(" + ", ".join(_seconds(v, digits) for v in tau) + ") s"


def _unknown_line(n_unknown: int, reasons: dict | None = None) -> str:
    """The line every text report ends with: how many points are unknown (also 0), and why."""
    why = ", ".join(f"{k}: {v}" for k, v in sorted((reasons or {}).items()))
    return f"unknown points: {int(n_unknown)}" + (f" ({why})" if n_unknown and why else "")


# --- bounds on work and the file policy (shared by the verbs) -----------------------------------

def _limits(args):
    from .._core.limits import resolve
    from .._core.system import max_expansion_states

    max_expansion_states()                  # every JAXCTCR_* limit is checked before anything runs
    return resolve(getattr(args, "max_points", None), getattr(args, "max_samples", None),
                   getattr(args, "max_memory", None))


#: The contexts (output locks) the running command holds; main() opens and closes it, so nothing
#: rides on the argparse namespace.
_COMMAND_CONTEXTS: contextvars.ContextVar[contextlib.ExitStack | None] = contextvars.ContextVar(
    "jaxctcr_command_contexts", default=None)


#: main() runs as the program (``jaxctcr ...``, argv from sys.argv), not called with an argv list.
_AS_PROGRAM: contextvars.ContextVar[bool] = contextvars.ContextVar("jaxctcr_as_program", default=False)


def _hold(cm):
    """Enter a context (an output lock) for the rest of the command; main() releases it."""
    stack = _COMMAND_CONTEXTS.get()
    if stack is None:                   # called outside main(): held until the process ends
        return cm.__enter__()
    return stack.enter_context(cm)


def _grid(text, flag, limits):
    """START:STOP:NUM with NUM checked against --max-points before anything is allocated."""
    from .._core.limits import check_points
    from .._core.system import parse_grid

    parts = str(text).split(":")
    if len(parts) == 3:
        try:
            num = float(parts[2])
        except ValueError:
            num = None
        if num is not None and math.isfinite(num) and num > limits.max_points:
            check_points(num, limits, f"{flag} {text}")
    return parse_grid(text, flag)


def _check_order(order, flag="--order"):
    if order is not None and order < 4:
        raise CLIError(f"{flag} must be an integer >= 4 (a collocation order N); got {order}")


def _check_delay_values(values, flag):
    for v in values:
        if not math.isfinite(v):
            raise CLIError(f"{flag}: delays must be finite numbers of seconds; got {v}")
        if v < 0:
            raise CLIError(f"{flag}: delays must be >= 0 seconds (a negative delay); got {v:g}")


def _check_outputs(args, kind, *, result=None, plot=None, partial=False):
    """The file policy for a command's outputs, under the result's lock (taken here)."""
    from .._core.files import check_distinct, check_plot_target, check_result_target, output_lock, remove_stale_temporaries

    inputs = {"SYSTEM": getattr(args, "system", None)}
    if inputs["SYSTEM"] == "cart-pendulum" or not (inputs["SYSTEM"] and os.path.exists(inputs["SYSTEM"])):
        inputs = {}
    outs = {}
    if result is not None:
        outs["--out"] = result
        if partial:
            outs["--out's checkpoint"] = result + ".partial"
    if plot is not None:
        outs["--plot"] = plot
    check_distinct({**outs, **inputs})
    overwrite = bool(getattr(args, "overwrite", False))
    fmt = None
    if plot is not None:
        fmt = check_plot_target(plot, "--plot", overwrite)
    if result is not None:
        from .._core.files import check_folder
        check_folder(result, "--out")
        _hold(output_lock(result, kind))
        check_result_target(result, "--out", overwrite)
        remove_stale_temporaries(result)             # what a killed writer of it left
    if plot is not None:
        _hold(output_lock(plot, "figure"))
        remove_stale_temporaries(plot)
    return fmt


def _save_plot(figure, path, fmt, out=None, **kwargs):
    """Draw ``figure()`` and save it atomically; a failure says that the result itself is safe."""
    from .._core.files import save_figure

    fig = None
    try:
        fig = figure()
        save_figure(fig, path, fmt, **kwargs)
    except Exception as exc:
        kept = f"; the result itself is complete in {out}" if out else ""
        raise CLIError(f"--plot {path}: the figure could not be written ({type(exc).__name__}: "
                       f"{' '.join(str(exc).split())}){kept}") from None
    finally:
        if fig is not None:
            import matplotlib.pyplot as plt
            plt.close(fig)


# --- delays, fixed delays and windows ----------------------------------------------------------

def _parse_fix(items):
    """--fix J=VALUE (1-based J, seconds) -> {J: VALUE}."""
    fix = {}
    for item in items or []:
        try:
            j, v = item.split("=", 1)
            j, v = int(j), float(v)
        except ValueError:
            raise CLIError(f"--fix expects J=VALUE with a 1-based delay index and seconds, e.g. 3=0.05; got {item!r}") from None
        if j in fix:
            raise CLIError(f"--fix {j} is given twice ({j}={fix[j]:g} and {j}={v:g}); fix each delay once")
        if j < 1:
            raise CLIError(f"--fix {item}: J is a 1-based delay index (1, 2, ...); got {j}")
        if not math.isfinite(v) or v < 0:
            raise CLIError(f"--fix {item}: the delay must be a finite number of seconds >= 0")
        fix[j] = v
    return fix


def _parse_window(items):
    """--window LO:HI [LO:HI ...] (seconds) -> [(lo, hi), ...]."""
    out = []
    for item in items:
        parts = str(item).split(":")
        if len(parts) != 2:
            raise CLIError(f"--window expects LO:HI in seconds for each free delay, e.g. 0:0.18; got {item!r}")
        try:
            out.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise CLIError(f"--window expects numbers LO:HI (seconds); got {item!r}") from None
    return out


#: Offspring copies of a kernel curve a window may need (jaxctcr._ctcr.curves refuses more).
MAX_OFFSPRING = 200000


def _check_curves_request(system, window):
    """A window whose offspring copies (eq. (21): one per 2 pi / omega of delay) cannot be enumerated."""
    from .._ctcr.problem import crossing_frequency_bound

    his = [hi for lo, hi in window if math.isfinite(lo) and math.isfinite(hi) and hi >= lo >= 0]
    if len(his) != len(window) or not his:
        return                                           # crossing_curves explains what is wrong
    omega = crossing_frequency_bound(system)
    copies = 1.0
    for hi in his:
        copies *= hi * omega / (2 * math.pi) + 1
    if copies > 10 * MAX_OFFSPRING:                     # a bound: crossing_curves counts the exact ones
        raise CLIError(f"--window: delays up to {max(his):g} s hold about {copies:.3g} offspring copies of each "
                       f"kernel curve (one per 2 pi/omega, omega up to {omega:.4g} rad/s), more than the "
                       f"{MAX_OFFSPRING} that can be enumerated; give a smaller window (seconds, not milliseconds?)")
