"""``jaxctcr map SYSTEM --tau1 ... --tau2 ... --out FILE.h5``: the stability map of a delay grid.

The checks of the request (points, memory, disk, delays, tiles) and the report; the map file itself,
with its product (the CTCR regions, the NU cross-check), is :func:`jaxctcr.run_tiled_map`'s.
"""

from __future__ import annotations

import contextlib
import os
import sys

from .common import (_AS_PROGRAM, CLIError, _check_delay_values, _check_order, _check_outputs, _delays, _grid, _hold,
                     _limits, _load_system, _omega_estimate, _parse_fix, _print_json, _save_plot, _unknown_line, np)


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
    p.add_argument("--inherent", nargs=2, type=float, default=None, metavar=("T1", "T2"),
                   help="the loop's inherent delays of the two map axes, seconds (the built-in cart-pendulum: "
                   "the rig's 0.007 0.007 by default; --inherent 0 0 switches it off; other systems: none): "
                   "the points below them are shaded unreachable in the figure, the best point is taken over "
                   "the reachable ones, and the file's attribute inherent holds them")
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
    from .._core.grid import resolve_mode
    return resolve_mode(args.mode, system, tau1.size * tau2.size)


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
    from .._core.limits import map_estimate, system_size

    rows = int(min(max(n1, 1), max(16, TILE_POINTS // max(n2, 1))))
    n_states = system_size(system)
    while rows > 16 and map_estimate(n_states, n1, n2, rows, path, args.order,
                                     not args.no_regions)["memory"] > limits.max_memory:
        rows = max(16, rows // 2)
    return rows


def _preload_grid(system, path: str, points: int | None = None) -> None:
    """On the fast/certified path: load the grid's kernels in a background thread (the idle core)
    while the main thread computes the CTCR regions (:func:`jaxctcr._maps.preload.preload`; each
    kernel's lock makes the grid wait for a kernel still loading instead of loading it twice).
    Best effort, nothing is computed; ``JAXCTCR_PRELOAD=off`` skips it. Only when jaxctcr runs as
    the program: a thread left running by :func:`main` called inside someone's process (a test, a
    notebook) would keep loading after the call returns."""
    from .._runtime.cache import switched_off

    if not _AS_PROGRAM.get() or path not in ("fast", "certified") or switched_off("JAXCTCR_PRELOAD"):
        return
    import threading

    stop = threading.Event()

    def work():
        try:
            from .._maps.preload import preload
            preload(system, points=points, stop=stop)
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
    from .._maps.sweep import preflight_checkpoint, tiled_map_product

    system = _load_system(args.system)
    limits = _limits(args)
    tau1 = _grid(args.tau1, "--tau1", limits)
    tau2 = _grid(args.tau2, "--tau2", limits)
    fix = _parse_fix(args.fix)
    inherent = _inherent(args)
    if args.resume and args.restart:
        raise CLIError("--resume continues the checkpoint and --restart discards it: give one of them")
    map_kwargs = {"order": args.order, "mode": args.mode}
    path = _map_path(system, tau1, tau2, args)
    tile_rows = args.tile_rows
    if tile_rows is None:
        tile_rows = _default_tile_rows(system, path, tau1.size, tau2.size, args, limits)
    est = _check_map_request(system, tau1, tau2, fix, tile_rows, args, limits)
    plot_fmt = _check_outputs(args, "map", result=args.out, plot=args.plot, partial=True)
    from .._core.limits import check_disk
    need = est["disk"]
    if args.resume and os.path.isfile(args.out + ".partial"):       # the checkpoint holds its space already
        need -= min(est["partial_disk"], os.path.getsize(args.out + ".partial"))
    check_disk(os.path.dirname(os.path.abspath(args.out)), need, "the map's checkpoint and result")
    preflight_checkpoint(system, tau1, tau2, args.out, fix=fix, tile_rows=tile_rows, resume=args.resume,
                         restart=args.restart, **map_kwargs)
    _preload_grid(system, path, points=min(int(tile_rows), tau1.size) * tau2.size if tile_rows else None)

    from .._runtime.progress import tile_text

    def on_tile(done, total):
        if not sys.stderr.isatty():
            print(tile_text(done, total), file=sys.stderr, flush=True)

    def say(message):
        print(f"jaxctcr map: {message}", file=sys.stderr)

    dmap, product = tiled_map_product(system, tau1, tau2, args.out, fix=fix, tile_rows=tile_rows,
                                      resume=args.resume, restart=args.restart, overwrite=args.overwrite,
                                      regions=not args.no_regions, say=say, skip="--no-regions",
                                      on_tile=on_tile, attrs=_inherent_attrs(inherent), **map_kwargs)
    overlay, summary, ss = product.overlay, product.summary, product.strong_stability
    if args.plot:
        def figure():
            import matplotlib
            matplotlib.use("Agg")
            pts, labels = getattr(system, "marked_points", (None, None))
            handles = dmap.plot(points=pts, labels=labels, inherent=inherent)
            if overlay is not None:
                overlay(handles["ax"])
                from .._plot.maps import map_legend
                map_legend(handles["ax"], handles, curves=True)
            return handles["ax"].figure

        _save_plot(figure, args.plot, plot_fmt, out=args.out, dpi=150)
    return _report(args, dmap, path, summary, ss, inherent)


def _inherent(args):
    """--inherent T1 T2 (seconds), the rig's inherent delays for the built-in cart-pendulum, else None."""
    if args.inherent is None:
        if args.system != "cart-pendulum":
            return None
        from .._examples.rig import INHERENT_DELAY
        return (INHERENT_DELAY, INHERENT_DELAY)
    _check_delay_values(args.inherent, "--inherent")
    return tuple(float(v) for v in args.inherent)


def _inherent_attrs(inherent):
    """The map file's attribute ``inherent``: the inherent delays of the two axes (JSON list, s)."""
    import json

    return None if inherent is None else {"inherent": json.dumps([float(v) for v in inherent])}


def _report(args, dmap, path, summary, ss, inherent=None):
    """The map's summary (JSON or a line) and its exit status."""
    from .._core.results import root_json

    unknown = dmap.n_unknown
    info = {"out": args.out, **dmap.to_json()}
    info["mode"] = info["mode"] or path
    if args.mode != info["mode"]:
        info["requested_mode"] = args.mode
    info.update(summary)
    if inherent is not None:
        info["inherent"] = [float(v) for v in inherent]
        try:
            tau, root = dmap.best(inherent=inherent)
            info["best"] = {"tau": [float(v) for v in tau], "rightmost": root_json(root)}
        except ValueError:
            info["best"] = None
    best = info["best"]
    if getattr(dmap, "is_neutral", False):
        info["neutral"]["ctcr_regions"] = (
            f"computed ({ss.reason if ss is not None else 'strongly stable'})" if "ctcr" in summary
            else f"skipped (not valid: {ss.reason})" if ss is not None and not ss.strongly_stable
            else "skipped (--no-regions)")
    if args.json:
        _print_json(info)
    else:
        reach = (f" reachable with the inherent delays {_delays(inherent)}"
                 if inherent is not None and any(inherent) else "")
        best_txt = (f"best certified Re(s_dom) = {best['rightmost']['re']:.6f} at tau = {_delays(best['tau'])}{reach}"
                    if best is not None else f"no certified point{reach}")
        est = info.get("estimate")
        est_txt = (f"; estimated stable fraction {est['stable_fraction']:.3f} ({est['points']} points are "
                   "uncertified fast-mode estimates: --mode certified proves them)" if est else "")
        print(f"wrote {args.out}: {info['points']} points, stable fraction {info['stable_fraction']:.3f} "
              f"(certified stable), {best_txt}; mode {info['mode']}, "
              f"{info['recomputed_points']} points recomputed on the robust path{est_txt}")
        print(_unknown_line(unknown, info["unknown_reasons"]))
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


def _check_map_request(system, tau1, tau2, fix, tile_rows, args, limits):
    """Points, memory, disk and delays of a map, before anything runs."""
    from .._core.limits import check_delays, check_memory, check_points, map_estimate, system_size
    from .._maps.sweep import MAX_TILES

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
    from .._core.grid import delay_grid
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
        from .._core.limits import check_regions
        from .._core.system import max_expansion_states

        if hasattr(system, "exponents") or system_size(system) <= max_expansion_states():
            check_regions(system, free, limits)
    return est
