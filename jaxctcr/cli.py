"""The ``jaxctcr`` command line: thin over the public API. Delays are in seconds everywhere.

Each verb has an ``_add_<verb>(subparsers)`` and a ``_run_<verb>(args)``; verbs are grouped by the
issue that owns them so that they can grow independently.
"""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import json
import math
import os
import re
import sys

from ._core.errors import JaxctcrError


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
    from ._ctcr.problem import crossing_frequency_bound
    return crossing_frequency_bound(system)


def _load_system(spec):
    from ._examples.catalog import load_system
    return load_system(spec)


def _print_json(obj):
    print(json.dumps(obj, indent=None, allow_nan=True))


# --- bounds on work and the file policy (shared by the verbs) -----------------------------------

def _limits(args):
    from ._core.limits import resolve
    from ._core.system import max_expansion_states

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
    from ._core.limits import check_points
    from ._core.system import parse_grid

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


def _check_map_request(system, tau1, tau2, fix, tile_rows, args, limits):
    """Points, memory, disk and delays of a map, before anything runs."""
    from ._core.limits import check_delays, check_memory, check_points, map_estimate, system_size
    from ._maps.sweep import MAX_TILES

    if tile_rows < 1:
        raise CLIError(f"--tile-rows must be a positive integer (tau1 rows per tile); got {tile_rows}")
    _check_order(args.order)
    check_points(tau1.size * tau2.size, limits, f"the grid {tau1.size} x {tau2.size}")
    n_tiles = -(-tau1.size // tile_rows)
    if n_tiles > MAX_TILES:
        raise CLIError(f"--tile-rows {tile_rows}: {n_tiles} tiles exceed the {MAX_TILES} a checkpoint holds; "
                       "give more tau1 rows per tile")
    for j in fix:
        if j > system.n_delays:
            raise CLIError(f"--fix {j}=...: the system has {system.n_delays} delays (J is 1..{system.n_delays})")
    if system.n_delays < 2:
        raise CLIError(f"a map needs two free delays and this system has {system.n_delays}; for one delay use "
                       "`jaxctcr roots` at delay points or `jaxctcr curves` (the crossing points)")
    from ._core.grid import delay_grid
    delay_grid(system.n_delays, tau1[:1], tau2[:1], fix)       # two free delays, or the reason why not
    n = system_size(system)
    est = map_estimate(n, tau1.size, tau2.size, tile_rows, _map_path(system, tau1, tau2, args), args.order,
                       not args.no_regions)
    check_memory(est["memory"], limits, f"the map ({est['points']} points, tiles of {est['tile_points']} "
                 f"points at collocation order {est['order']})",
                 "use a coarser grid, fewer --tile-rows or a lower --order")
    tau_max = np.zeros(system.n_delays)
    for j, v in fix.items():
        if 1 <= j <= system.n_delays:
            tau_max[j - 1] = v
    free = [j for j in range(system.n_delays) if (j + 1) not in fix]
    if len(free) == 2:
        tau_max[free[0]], tau_max[free[1]] = tau1.max(), tau2.max()
    flag = "--tau1/--tau2" + ("/--fix" if fix else "")
    check_delays(system, tau_max, limits, flag, omega=_omega_estimate(system))
    if not args.no_regions:
        from ._core.limits import check_regions
        from ._core.system import max_expansion_states

        if hasattr(system, "exponents") or system_size(system) <= max_expansion_states():
            check_regions(system, free, limits)
    return est


def _check_outputs(args, kind, *, result=None, plot=None, partial=False):
    """The file policy for a command's outputs, under the result's lock (taken here)."""
    from ._core.files import check_distinct, check_plot_target, check_result_target, output_lock, remove_stale_temporaries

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
        from ._core.files import check_folder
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
    from ._core.files import save_figure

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


# --- roots / map (foundation) -----------------------------------------------------------------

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
    import warnings

    from ._roots.rightmost import rightmost_roots             # JAX: imported once the request is checked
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
                print(f"tau = {o['tau']} s   NU = infinite: {o['nu_infinite']}")
            elif o["verified"]:
                ess = (f"   essential spectrum bound C_D = {o['essential_spectrum_bound']:.6g}"
                       if o["essential_spectrum_bound"] is not None else "")
                print(f"tau = {o['tau']} s   NU = {o['nu']}{ess}")
                if o.get("rightmost_attained") is False:
                    print(f"   no root right of Re s = {o['certificate_line']:.6g}: the spectral abscissa lies in "
                          f"[C_D, {o['certificate_line']:.6g}] (it may be the supremum C_D, attained by no root)")
                for r in o["roots"]:
                    print(f"   s = {r['re']:+.10f} {'+' if r['im'] >= 0 else '-'} {abs(r['im']):.10f}i")
            else:
                print(f"tau = {o['tau']} s   UNKNOWN (not certified): {o['diagnosis']}")
                for r in o["candidates"]:
                    print(f"   uncertified candidate s = {r['re']:+.10f} + {abs(r['im']):.10f}i")
    if unknown:
        print(f"jaxctcr: {unknown} of {len(out)} points could not be certified (marked unknown)"
              + ("; --strict: exit status 3" if args.strict else "; --strict makes this an error"),
              file=sys.stderr)
        if args.strict:
            return 3
    return 0


def _check_roots_request(system, args):
    from ._core.limits import check_delays, check_memory, check_points, max_count, roots_estimate, system_size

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


def _add_map(sub):
    p = sub.add_parser("map", help="rightmost-root / dominant time-constant map on a delay grid")
    p.add_argument("system", help="'cart-pendulum', 'platoon[:N]' or a JSON system file")
    p.add_argument("--tau1", required=True, metavar="START:STOP:NUM",
                   help="grid of the first free delay, seconds, both ends included")
    p.add_argument("--tau2", required=True, metavar="START:STOP:NUM",
                   help="grid of the second free delay, seconds, both ends included")
    p.add_argument("--fix", action="append", metavar="J=VALUE",
                   help="fix delay J (1-based) at VALUE seconds (systems with 3+ delays)")
    p.add_argument("--out", required=True, metavar="FILE.h5", help="HDF5 result file")
    p.add_argument("--plot", metavar="FILE.png", help="also save a figure")
    p.add_argument("--order", type=int, default=None, help="first collocation order N")
    p.add_argument("--mode", choices=("auto", "robust", "fast", "certified"), default="auto",
                   help="auto (default): certified, on the cheaper path: robust for grids of at most 64 "
                   "points, certified for larger ones (the output's mode names the path that ran); "
                   "robust: every point by collocation eig; fast: eig on a coarse grid, Newton "
                   "continuation elsewhere (uncertified); certified: fast plus a rigorous "
                   "argument-principle count at every point, failures recomputed robustly")
    p.add_argument("--resume", action="store_true",
                   help="continue a killed run from the finished tiles in FILE.h5.partial")
    p.add_argument("--restart", action="store_true",
                   help="discard the checkpoint FILE.h5.partial of an unfinished run and start afresh")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing result FILE.h5 (and --plot figure); a file that is not a "
                   "jaxctcr result is never replaced")
    p.add_argument("--no-regions", action="store_true",
                   help="skip the CTCR regions (nu, stable, curves/), e.g. on a window too large for them")
    p.add_argument("--strict", action="store_true",
                   help="exit with status 3 if any point could not be certified (the file is still "
                   "written, with the unknown points marked)")
    p.add_argument("--tile-rows", type=int, default=None,
                   help="tau1 rows per checkpointed tile (default 16 on the robust path; on the "
                   "fast/certified one as many as make 2^20 points, at least 16)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=_run_map)


def _map_path(system, tau1, tau2, args):
    """The path the map runs: --mode, with auto resolved on the whole grid (robust or certified)."""
    from ._core.grid import resolve_mode
    return resolve_mode(args.mode, system, tau1.size * tau2.size)


def _neutral_system(system) -> bool:
    from ._core.grid import is_neutral_system
    return is_neutral_system(system)


def _map_regions(system, tau1, tau2, fix, args):
    """The CTCR regions of the map's grid, computed BEFORE the sweep so that a window they cannot
    handle is refused before any tile runs: (StabilityMap or None with --no-regions or where they
    are not valid, the neutral strong-stability verdict or None), the verdict for the map's JSON."""
    if args.no_regions:
        return None, None
    import warnings

    if _neutral_system(system):
        from ._ctcr.neutral import fan, strong_stability

        m = system.n_delays
        free = [j for j in range(m) if (j + 1) not in fix]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ss = strong_stability(system, fan(m, free, fix, np.array([np.max(tau1), np.max(tau2)])))
        if not ss.strongly_stable:
            print(f"jaxctcr map: the CTCR regions (nu, stable, curves/) are skipped: the difference operator is "
                  f"{ss.reason}, so a count of NU from zero delay is invalid (infinitely many roots reach Re s >= 0 "
                  "under small delay changes); the map holds the certified spectral results (nu_spectral, gamma) "
                  "and the essential spectrum bound per point (essential_spectrum_bound)", file=sys.stderr)
            return None, ss
    else:
        ss = None

    from ._ctcr.curves import WindowError
    from ._ctcr.regions import stability_map
    from ._ctcr.curves import uses_matrix_ctcr

    if uses_matrix_ctcr(system):
        print(f"jaxctcr map: CTCR regions of a {system.n_states}-state system on its matrices (no "
              "determinant expansion; minutes at n = 20: --no-regions skips them)", file=sys.stderr)

    from ._ctcr.regions import StabilityMapError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return stability_map(system, tau1, tau2, fix=fix), ss
    except StabilityMapError as exc:
        if "imaginary axis" not in str(exc):
            raise
        # NU is not defined at zero delay: no D-subdivision can start there; the spectral map stands
        print(f"jaxctcr map: the CTCR regions (nu, stable, curves/) are skipped: {' '.join(str(exc).split())}; "
              "the map holds the certified spectral results (nu_spectral, gamma)", file=sys.stderr)
        return None, ss
    except (WindowError, MemoryError) as exc:
        msg = "out of memory" if isinstance(exc, MemoryError) else " ".join(str(exc).split())
        raise CLIError(f"the CTCR regions cannot be computed on this grid ({msg}); nothing was computed: "
                       "pass --no-regions to map without them") from None


def _map_extras(system, dmap, args, smap=None):
    """More datasets in the map file: the CTCR regions and curves, and the cross-check of the
    certified spectral NU against CTCR (disagreements investigated, see cross_check_nu). Returns
    (writer(fh), plot-overlay(ax), summary dict, the checked DominantMap)."""
    from ._core.errors import reason_codes
    from ._maps.io import write_stability
    from ._maps.results import cross_check_nu
    from ._plot.ctcr import plot_crossing_curves
    from ._ctcr.regions import stability_map

    if smap is None:
        smap = stability_map(system, dmap.tau1, dmap.tau2, fix=dmap.fixed)
    checked, check = cross_check_nu(dmap, smap.nu)
    summary = {"ctcr": {"stable_fraction": float(np.mean(smap.stable)), "curves": len(smap.curves.curves),
                        "crossing_frequencies": smap.curves.to_json()["crossing_frequencies"],
                        "nu_mismatch_spectral": check.n_disagreements},
               "nu_cross_check": check.summary()}

    def writer(fh):
        write_stability(fh, smap)
        changed = (checked.verified != dmap.verified) | (checked.order != dmap.order)
        if changed.any():                          # the investigated points, rewritten in place
            fh["rightmost_re"][...] = checked.rightmost.real
            fh["rightmost_im"][...] = np.abs(checked.rightmost.imag)
            fh["gamma"][...] = checked.gamma
            fh["nu_spectral"][...] = checked.nu_spectral
            fh["verified"][...] = checked.verified.astype(np.uint8)
            fh["order"][...] = checked.order
            fh["estimate_re"][...] = checked.estimate.real
            fh["estimate_im"][...] = np.abs(checked.estimate.imag)
            fh["unknown_reason"][...] = reason_codes(checked.diagnosis)
        if check.disagreement.any():               # never a CTCR "stable" that a count contradicts
            st = fh["stable"][()]
            st[check.disagreement] = 0
            fh["stable"][...] = st
        from ._maps.io import H5_COMPRESSION
        ds = fh.create_dataset("nu_disagreement", data=check.disagreement.astype(np.uint8), **H5_COMPRESSION)
        ds.dims[0].attach_scale(fh["tau1"])
        ds.dims[1].attach_scale(fh["tau2"])
        ds.attrs["meaning"] = ("1 where CTCR nu and the certified spectral count disagree after "
                               "investigation (argument principle on Re s = 0 as the third count)")
        fh.attrs["nu_disagreements"] = int(check.n_disagreements)
        fh.attrs["uncertified_points"] = int(checked.n_unknown)
        fh.attrs["method_nu_cross_check"] = json.dumps(check.summary())

    overlay = lambda ax: plot_crossing_curves(smap.curves, ax=ax, arrows=False, legend=False)  # noqa: E731
    return writer, overlay, summary, checked


#: Points per checkpointed tile on the fast/certified path by default: a tile's fixed costs (its
#: coarse nodes, the kernels' small last chunks and their compiled shapes, the checkpoint write)
#: are paid once per tile, so a 1000 x 1000 map runs as one tile (512-row tiles made it two, ~3 s
#: more of a ~13 s process); a 3000 x 3000 map as nine.
TILE_POINTS = 2**20


def _default_tile_rows(system, path: str, n1: int, n2: int, args, limits) -> int:
    """tau1 rows per tile when --tile-rows is not given: 16 on the robust path (minutes a tile),
    else as many rows as make TILE_POINTS points (at least 16, at most the grid), halved while the
    map's memory estimate exceeds --max-memory (down to 16 rows: the request check then decides)."""
    if path == "robust":
        return 16
    from ._core.limits import map_estimate, system_size

    rows = int(min(max(n1, 1), max(16, TILE_POINTS // max(n2, 1))))
    n_states = system_size(system)
    while rows > 16 and map_estimate(n_states, n1, n2, rows, path, args.order,
                                     not args.no_regions)["memory"] > limits.max_memory:
        rows = max(16, rows // 2)
    return rows


def _preload_grid(system, path: str) -> None:
    """On the fast/certified path: load the grid's kernels in a background thread (the idle core)
    while the main thread computes the CTCR regions (:func:`jaxctcr._maps.fastgrid.preload`; each
    kernel's lock makes the grid wait for a kernel still loading instead of loading it twice).
    Best effort, nothing is computed; ``JAXCTCR_PRELOAD=off`` skips it. Only when jaxctcr runs as
    the program: a thread left running by :func:`main` called inside someone's process (a test, a
    notebook) would keep loading after the call returns."""
    from ._runtime.cache import switched_off

    if not _AS_PROGRAM.get() or path not in ("fast", "certified") or switched_off("JAXCTCR_PRELOAD"):
        return
    import threading

    stop = threading.Event()

    def work():
        try:
            from ._maps.fastgrid import preload
            preload(system, stop=stop)
        except Exception:                       # the grid loads what it needs itself
            pass

    thread = threading.Thread(target=work, name="jaxctcr-preload", daemon=True)
    thread.start()

    @contextlib.contextmanager
    def joined():
        # the command's end (also an error exit) waits for the thread, told to stop after the
        # kernel it is loading: a process that exits while XLA compiles in a daemon thread aborts
        try:
            yield
        finally:
            stop.set()
            thread.join()

    _hold(joined())


def _run_map(args):
    from ._maps.sweep import preflight_checkpoint, run_tiled_map

    system = _load_system(args.system)
    limits = _limits(args)
    tau1 = _grid(args.tau1, "--tau1", limits)
    tau2 = _grid(args.tau2, "--tau2", limits)
    fix = _parse_fix(args.fix)
    if args.resume and args.restart:
        raise CLIError("--resume continues the checkpoint and --restart discards it: give one of them")
    map_kwargs = {"order": args.order, "mode": args.mode}
    path = _map_path(system, tau1, tau2, args)
    tile_rows = args.tile_rows
    if tile_rows is None:
        tile_rows = _default_tile_rows(system, path, tau1.size, tau2.size, args, limits)
    est = _check_map_request(system, tau1, tau2, fix, tile_rows, args, limits)
    plot_fmt = _check_outputs(args, "map", result=args.out, plot=args.plot, partial=True)
    from ._core.limits import check_disk
    need = est["disk"]
    if args.resume and os.path.isfile(args.out + ".partial"):       # the checkpoint holds its space already
        need -= min(est["partial_disk"], os.path.getsize(args.out + ".partial"))
    check_disk(os.path.dirname(os.path.abspath(args.out)), need, "the map's checkpoint and result")
    preflight_checkpoint(system, tau1, tau2, args.out, fix=fix, tile_rows=tile_rows, resume=args.resume,
                         restart=args.restart, **map_kwargs)
    _preload_grid(system, path)
    regions, ss = _map_regions(system, tau1, tau2, fix, args)
    extra_state = {"overlay": None, "summary": {}, "dmap": None}

    def extras(fh, dmap):
        writer, extra_state["overlay"], extra_state["summary"], extra_state["dmap"] = _map_extras(
            system, dmap, args, smap=regions)
        if writer is not None:
            writer(fh)

    def on_tile(done, total):
        if not sys.stderr.isatty():
            print(f"tile {done}/{total} done", file=sys.stderr, flush=True)

    dmap = run_tiled_map(system, tau1, tau2, args.out, fix=fix, tile_rows=tile_rows,
                         resume=args.resume, restart=args.restart, overwrite=args.overwrite,
                         extras=extras if regions is not None else None, on_tile=on_tile, **map_kwargs)
    overlay, summary = extra_state["overlay"], extra_state["summary"]
    if extra_state["dmap"] is not None:
        dmap = extra_state["dmap"]
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            pts, labels = getattr(system, "marked_points", (None, None))
            handles = dmap.plot(points=pts, labels=labels)
            if overlay is not None:
                overlay(handles["ax"])
            return handles["ax"].figure

        _save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=150)
    unknown = dmap.n_unknown
    info = {"out": args.out, **dmap.to_json()}
    info["mode"] = info["mode"] or path
    if args.mode != info["mode"]:
        info["requested_mode"] = args.mode
    info.update(summary)
    best = info["best"]
    if getattr(dmap, "is_neutral", False):
        info["neutral"]["ctcr_regions"] = (
            f"computed ({ss.reason if ss is not None else 'strongly stable'})" if "ctcr" in summary
            else f"skipped (not valid: {ss.reason})" if ss is not None and not ss.strongly_stable
            else "skipped (--no-regions)")
    if args.json:
        _print_json(info)
    else:
        best_txt = (f"best certified Re(s_dom) = {best['rightmost']['re']:.6f} at tau = {best['tau']} s"
                    if best is not None else "no certified point")
        est = info.get("estimate")
        est_txt = (f"; estimated stable fraction {est['stable_fraction']:.3f} ({est['points']} points are "
                   "uncertified fast-mode estimates: --mode certified proves them)" if est else "")
        print(f"wrote {args.out}: {info['points']} points, stable fraction {info['stable_fraction']:.3f} "
              f"(certified stable), {best_txt}; mode {info['mode']}, "
              f"{info['recomputed_points']} points recomputed on the robust path{est_txt}")
    n_dis = int(summary.get("nu_cross_check", {}).get("disagreements", 0))
    if n_dis:
        print(f"jaxctcr: {n_dis} points where the CTCR NU and the certified spectral NU disagree after "
              "investigation (dataset nu_disagreement)" + ("; --strict: exit status 3" if args.strict else ""),
              file=sys.stderr)
    if unknown or (n_dis and args.strict):
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(info["unknown_reasons"].items()))
        if unknown:
            print(f"jaxctcr: {unknown} of {info['points']} points could not be certified ({reasons}); they "
                  "are unknown in the file (NaN rightmost/gamma/nu_spectral, verified = 0, unknown_reason)"
                  + ("; --strict: exit status 3" if args.strict else "; --strict makes this an error"),
                  file=sys.stderr)
        if args.strict:
            return 3
    return 0


# --- curves (CTCR) ------------------------------------------------------------------------------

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
    p.add_argument("--json", action="store_true", help="print the crossing set and the curves as JSON")
    p.set_defaults(func=_run_curves)


#: Offspring copies of a kernel curve a window may need (jaxctcr._ctcr.curves refuses more).
MAX_OFFSPRING = 200000


def _check_curves_request(system, window):
    """A window whose offspring copies (eq. (21): one per 2 pi / omega of delay) cannot be enumerated."""
    from ._ctcr.problem import crossing_frequency_bound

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


def _run_curves(args):
    system = _load_system(args.system)
    window, fix = _parse_window(args.window), _parse_fix(args.fix)
    _check_curves_request(system, window)
    from ._core.limits import check_regions, system_size
    from ._core.system import max_expansion_states

    if hasattr(system, "exponents") or system_size(system) <= max_expansion_states():
        check_regions(system, [j for j in range(system.n_delays) if (j + 1) not in fix], _limits(args),
                      "the crossing curves", "the characteristic quasi-polynomial's exponents are too high for "
                      "the crossing-set sweep")
    from ._ctcr.curves import crossing_curves          # JAX: imported once the request is checked
    res = crossing_curves(system, window, fix=fix, method=args.method)
    if args.json:
        _print_json(res.to_json())
        return 0
    bands = ", ".join(f"[{a:.6g}, {b:.6g}]" for a, b in res.crossing_frequencies) or "empty"
    print(f"crossing set (rad/s): {bands}   (omega_max bound {res.omega_max:.6g}; {res.method})")
    om, tau, rt, ker, deg = res.points()
    print(f"{len(res.curves)} curves, {om.size} points in the window ({int(ker.sum())} kernel, "
          f"{int(deg.sum())} degenerate)")
    for i, c in enumerate(res.curves):
        j = [k + 1 for k in res.free]
        ends = " -> ".join("(" + ", ".join(f"{1e3 * c.tau[p, k - 1]:.3f}" for k in j) + ") ms" for p in (0, -1))
        print(f"  curve {i}: {len(c)} points, omega {c.omega.min():.4f}..{c.omega.max():.4f} rad/s, {ends}")
    return 0


# --- simulate (time domain) ---------------------------------------------------------------------

def _add_simulate(sub):
    p = sub.add_parser(
        "simulate", help="the rig in the time domain: eq. (24) tracking under delayed digital feedback",
        description="Simulate the cart-pendulum rig (nonlinear eqs. (1)-(2), friction, 1 kHz digital "
        "controller with quantised encoders), or with --linear the linear delayed model eq. (19). "
        "--tau are the TOTAL delays in seconds (7 ms inherent included), whole milliseconds.")
    p.add_argument("system", choices=["cart-pendulum"], help="the rig (only 'cart-pendulum')")
    p.add_argument("--tau", nargs=2, type=float, required=True, metavar=("T1", "T2"),
                   help="total delays tau1 (x, x') and tau2 (theta, theta'), seconds")
    p.add_argument("--duration", type=float, default=20.0, metavar="D", help="seconds (default 20)")
    p.add_argument("--disturbance", action="append", default=[], metavar="KIND@T[:SIZE]",
                   help="impulse: motor@T[:SIZE] (torque on the motor, SIZE N s at the rack, default 0.1) "
                   "or pendulum@T[:SIZE] (force at the tip, N s, default 0.008); repeatable")
    p.add_argument("--linear", action="store_true", help="the linear delayed model eq. (19)")
    p.add_argument("--out", metavar="FILE.h5", help="write t, x, theta, x_d, V and the summary (HDF5)")
    p.add_argument("--plot", metavar="FILE.png", help="save the figures (paper's Figs. 4-7)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out result (and --plot figure); a file that is not a "
                   "jaxctcr result is never replaced")
    p.add_argument("--json", action="store_true",
                   help="print {tau, stable, rms_tracking_error_m, max_abs_theta_rad, settling_time_s, decay_rate}")
    p.set_defaults(func=_run_simulate)


def _check_simulate_request(args):
    from ._core.limits import check_memory, simulation_estimate
    from ._examples.rig import INHERENT_DELAY, SAMPLE_PERIOD
    from ._sim.simulate import SUBSTEPS

    limits = _limits(args)
    for j, t in enumerate(args.tau):
        if not math.isfinite(t):
            raise CLIError(f"--tau: tau{j + 1} must be a finite number of seconds; got {t}")
        if t < INHERENT_DELAY - 1e-12:
            raise CLIError(
                f"--tau: tau{j + 1} = {t:g} s is below the rig's inherent delay of {INHERENT_DELAY * 1e3:g} ms; "
                f"--tau gives the TOTAL delays, which include it (the rig can only add delay), so each is "
                f">= {INHERENT_DELAY:g} s")
    d = args.duration
    if not (math.isfinite(d) and d > 0):
        raise CLIError(f"--duration must be a positive number of seconds; got {d}")
    samples = d / SAMPLE_PERIOD
    if samples > limits.max_samples:
        from ._core.limits import ENV_SAMPLES
        raise CLIError(f"--duration {d:g} s is {samples:.4g} samples of {SAMPLE_PERIOD * 1e3:g} ms, above the limit "
                       f"of {limits.max_samples:.4g} (--max-samples N or {ENV_SAMPLES} raises it)")
    steps = max(args.tau) / (SAMPLE_PERIOD / SUBSTEPS)
    est = simulation_estimate(int(samples), 1, int(min(steps, 1e18)))
    check_memory(est["memory"], limits, f"the simulation ({samples:.4g} samples, delays up to {max(args.tau):g} s)",
                 "give a shorter --duration or shorter delays")


def _run_simulate(args):
    from ._sim.simulate import parse_disturbance, simulate

    dists = [parse_disturbance(s) for s in args.disturbance]
    _check_simulate_request(args)
    plot_fmt = _check_outputs(args, "simulation", result=args.out, plot=args.plot)
    res = simulate(args.tau, args.duration, disturbances=dists, linear=args.linear)
    if args.out:
        res.to_hdf5(args.out)
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            return res.plot()["fig"]

        _save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=120)
    info = res.summary()
    if args.json:
        _print_json(info)
    else:
        fmt = lambda v, spec: "n/a" if v is None else format(v, spec)
        print(f"tau = {info['tau']} s ({res.settings['model']} model, {res.settings['controller']} controller, "
              f"{args.duration:g} s)")
        print(f"   stable (bounded)      {info['stable']}")
        print(f"   rms tracking error    {fmt(info['rms_tracking_error_m'], '.6g')} m (t >= 2 s)")
        print(f"   max |theta|           {fmt(info['max_abs_theta_rad'], '.6g')} rad")
        print(f"   settling time         {fmt(info['settling_time_s'], '.4g')} s")
        print(f"   decay rate            {fmt(info['decay_rate'], '.4g')} 1/s")
        if args.out:
            print(f"wrote {args.out}")
    return 0


# --- schedule -----------------------------------------------------------------------------------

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
    from ._core.limits import (check_delays, check_memory, check_points, eig_bytes, eig_batch, system_size,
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
            from ._core.limits import ENV_POINTS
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
    from ._schedule.schedule import SampledModelUnavailable, schedule      # JAX: once the request is checked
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


# --- push / rig-status (hardware) ---------------------------------------------------------------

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
    from . import hw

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
    from . import hw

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

# --- info ---------------------------------------------------------------------------------------

def _add_info(sub):
    p = sub.add_parser("info", help="summarise a result file (map, checkpoint, simulation)")
    p.add_argument("file", help="an HDF5 file written by jaxctcr")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_run_info)


def _run_info(args):
    from ._maps.describe import describe_file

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
    for key in ("system", "grid", "stable_fraction", "estimate", "best", "checkpoint", "curves", "tau", "duration",
                "summary", "settings", "datasets"):
        if key in info:
            print(f"  {key}: {json.dumps(info[key])}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jaxctcr",
        description="Stability maps (CTCR), rightmost roots and delay scheduling for multiple-delay "
        "LTI systems. Every delay is in seconds.",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for name, obj in list(globals().items()):
        if name.startswith("_add_") and callable(obj):
            obj(sub)
    # a value such as "-1:0.1" or "-0.01" is a (bad) delay, not an option: let it through to the
    # checks that explain what is wrong with it
    negative = re.compile(r"^-\.?\d")
    for p in (parser, *sub.choices.values()):
        p._negative_number_matcher = negative
    # bounds on work (see jaxctcr._core.limits): flag > environment variable > default
    for verb, flags in (("roots", ("points", "memory")), ("map", ("points", "memory")),
                        ("schedule", ("points", "memory")), ("simulate", ("samples", "memory"))):
        p = sub.choices[verb]
        if "points" in flags:
            p.add_argument("--max-points", metavar="N", default=None,
                           help="refuse requests of more delay points (default 1e8; env JAXCTCR_MAX_POINTS)")
        if "samples" in flags:
            p.add_argument("--max-samples", metavar="N", default=None,
                           help="refuse longer simulations, in 1 ms samples (default 1e8; env JAXCTCR_MAX_SAMPLES)")
        p.add_argument("--max-memory", metavar="SIZE", default=None,
                       help="refuse requests estimated to need more memory, e.g. 8G (default 75%% of the "
                       "machine's; env JAXCTCR_MAX_MEMORY)")
    return parser


#: Exit status of an internal error (a bug): not a usage error (2) nor --strict's unknown points (3).
INTERNAL_ERROR_STATUS = 1


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _is_package_error(exc) -> bool:
    mod = type(exc).__module__ or ""
    return mod == "jaxctcr" or mod == "jaxctcr_rig" or mod.startswith(("jaxctcr.", "jaxctcr_rig.", "hw.", "hw"))


def _user_error(exc) -> bool:
    """An error the user can act on (bad input, a refused file, a limit): one line, exit 2.

    A :class:`~jaxctcr.StabilityMapError` (two independent counts disagree) is a bug, not the user's:
    it gets the internal-error report although it is a JaxctcrError."""
    regions = sys.modules.get("jaxctcr._ctcr.regions")  # loaded whenever one could have been raised
    if regions is not None and isinstance(exc, regions.StabilityMapError):
        return False
    if isinstance(exc, (CLIError, ValueError, OSError, NotImplementedError, MemoryError)):
        return True
    return isinstance(exc, JaxctcrError) or (_is_package_error(exc) and not isinstance(exc, RuntimeError))


def _write_details(exc, argv) -> str:
    """The traceback of an internal error, in a file of the temp folder; returns its path."""
    import tempfile
    import time
    import traceback

    from . import __version__

    fd, path = tempfile.mkstemp(prefix="jaxctcr-error-", suffix=".txt")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(f"jaxctcr {__version__} internal error at {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        fh.write(f"python {sys.version.split()[0]} on {sys.platform}\n")
        fh.write("command: jaxctcr " + " ".join(map(str, argv)) + "\n\n")
        fh.write("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    return path


def _warning_line(verb):
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"jaxctcr {verb}: warning: {_one_line(message)}", file=sys.stderr if file is None else file)
    return show


def _keep_freed_memory() -> None:
    """As a program (not a call of :func:`main` inside someone's process): glibc's malloc keeps
    freed memory for reuse instead of unmapping every large block (M_MMAP_MAX 0, M_TRIM_THRESHOLD
    1 GiB), so that the grid's many short-lived 10-100 MB arrays reuse pages already faulted in.
    A 10^6-point map spent ~4 s of its ~14 s in page faults on the project's VM (system time
    4.2 -> 2.3 s, wall -0.6 to -1.0 s). And numpy does not ask for transparent huge pages for its
    arrays (its default ``madvise(MADV_HUGEPAGE)`` on arrays of 4 MB and more): where the kernel's
    THP defrag policy is ``madvise`` (the common default), each such first touch waits for a 2 MB
    page to be compacted and zeroed; on the project's VM that made the certificate's gathers 3-10x
    slower (a warm 10^6 grid 6.7 -> 5.4 s); a NUMPY_MADVISE_HUGEPAGE of the user's stands.
    ``JAXCTCR_MALLOC=default`` leaves both alone; a libc without mallopt (not glibc) is left alone
    too."""
    from ._runtime.cache import switched_off

    if switched_off("JAXCTCR_MALLOC", "default") or not sys.platform.startswith("linux"):
        return
    if "NUMPY_MADVISE_HUGEPAGE" not in os.environ:        # (a user's own choice stands)
        core = sys.modules.get("numpy._core.multiarray") or sys.modules.get("numpy.core.multiarray")
        if core is None:
            os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"     # numpy reads it when imported
        elif hasattr(core, "_set_madvise_hugepage"):
            core._set_madvise_hugepage(False)
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt(-4, 0)              # M_MMAP_MAX: no mmap'd blocks, freed memory returns to the heap
    mallopt(-1, 1 << 30)        # M_TRIM_THRESHOLD: the heap's top is trimmed beyond 1 GiB free only


def main(argv=None) -> int:
    import warnings

    as_program = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if as_program:
        _keep_freed_memory()
    program_token = _AS_PROGRAM.set(as_program)
    verb = args.verb
    with warnings.catch_warnings(), contextlib.ExitStack() as stack:
        warnings.showwarning = _warning_line(verb)
        token = _COMMAND_CONTEXTS.set(stack)
        try:
            return int(args.func(args) or 0)
        except KeyboardInterrupt as exc:
            hint = getattr(exc, "checkpoint_hint", "")
            print(f"jaxctcr {verb}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr)
            return 130
        except Exception as exc:
            hint = getattr(exc, "checkpoint_hint", "")
            tail = f"; {hint}" if hint else ""
            if isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc)[:200]:
                print(f"jaxctcr {verb}: error: out of memory ({type(exc).__name__}); the request needs more "
                      "memory than is free: make it smaller, or lower --max-memory (JAXCTCR_MAX_MEMORY) so that "
                      f"the up-front estimate refuses it{tail}", file=sys.stderr)
                return 2
            if _user_error(exc):
                print(f"jaxctcr {verb}: error: {_one_line(exc)}{tail}", file=sys.stderr)
                return int(getattr(exc, "exit_status", 2))
            try:
                where = f"the details (traceback) are in {_write_details(exc, argv)}"
            except Exception as werr:                  # pragma: no cover - a full or read-only temp folder
                where = f"the details could not be written ({_one_line(werr)})"
            print(f"jaxctcr {verb}: internal error ({type(exc).__name__}: {_one_line(exc)[:300]}); this is a "
                  f"bug in jaxctcr, please report it: {where}{tail}", file=sys.stderr)
            return INTERNAL_ERROR_STATUS
        finally:
            _COMMAND_CONTEXTS.reset(token)
            _AS_PROGRAM.reset(program_token)




if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
