"""The map product: what a map file holds beyond the spectral map itself.

:func:`jaxctcr.run_tiled_map` (and so ``jaxctcr map``) writes, next to the certified spectral
datasets of :func:`jaxctcr._maps.io.write_map_datasets`:

* the CTCR regions of the grid (``nu``, ``stable``, ``curves/``: :func:`jaxctcr._maps.io.write_stability`),
  computed BEFORE the sweep by :func:`map_regions`, so that a window they cannot handle is refused
  before any tile runs;
* the cross-check of the certified spectral NU against CTCR (:func:`jaxctcr._maps.results.cross_check_nu`:
  the disagreements investigated, the points it recomputed written as recomputed, ``nu_disagreement``
  and the attributes ``nu_disagreements``, ``uncertified_points``, ``method_nu_cross_check``), by
  the writer of :func:`map_extras`.

Where the regions are not valid (NU is not defined at zero delay; a neutral system whose difference
operator is not strongly stable) they are skipped with a note and the map holds its spectral results.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from typing import Any, Callable

import numpy as np

from .._core.errors import JaxctcrError, JaxctcrWarning


class MapRegionsError(JaxctcrError, ValueError):
    """The CTCR regions of a map's grid cannot be computed (a window too large for them, or out of
    memory); nothing was computed. Map without them (``regions=False``, ``--no-regions``)."""


class MapRegionsWarning(JaxctcrWarning):
    """The CTCR regions of a map are skipped (not valid for the system) or slow (a large system)."""


@dataclasses.dataclass(frozen=True, eq=False)
class MapProduct:
    """What :func:`map_regions` and :func:`map_extras` made of a map, for a report of it.

    Attributes:
        regions: the :class:`jaxctcr.StabilityMap` of the grid, or None (skipped or not asked for).
        strong_stability: the neutral system's strong-stability verdict, or None (a retarded system,
            or regions not asked for).
        summary: ``{"ctcr": {...}, "nu_cross_check": {...}}`` when the regions were written, else {}.
        overlay: ``overlay(ax)`` draws the crossing curves on a map's axes, or None.
    """

    regions: Any = None
    strong_stability: Any = None
    summary: dict = dataclasses.field(default_factory=dict)
    overlay: Callable | None = None


def _warn(message: str) -> None:
    warnings.warn(message, MapRegionsWarning, stacklevel=4)


def map_regions(system, tau1, tau2, fix, *, say: Callable[[str], None] | None = None,
                skip: str = "regions=False"):
    """The CTCR regions of the map's grid: (StabilityMap or None where they are not valid, the
    neutral strong-stability verdict or None).

    ``say(message)`` gets the notes (regions skipped, a slow matrix CTCR; default: a
    :class:`MapRegionsWarning`); ``skip`` names the switch that maps without regions in them.
    Raises :class:`MapRegionsError` where the regions cannot be computed on this grid."""
    say = _warn if say is None else say
    fix = dict(fix or {})
    from .._core.grid import is_neutral_system

    if is_neutral_system(system):
        from .._ctcr.neutral import fan, strong_stability

        m = system.n_delays
        free = [j for j in range(m) if (j + 1) not in fix]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ss = strong_stability(system, fan(m, free, fix, np.array([np.max(tau1), np.max(tau2)])))
        if not ss.strongly_stable:
            say(f"the CTCR regions (nu, stable, curves/) are skipped: the difference operator is "
                f"{ss.reason}, so a count of NU from zero delay is invalid (infinitely many roots reach Re s >= 0 "
                "under small delay changes); the map holds the certified spectral results (nu_spectral, gamma) "
                "and the essential spectrum bound per point (essential_spectrum_bound)")
            return None, ss
    else:
        ss = None

    from .._ctcr.curves import WindowError, uses_matrix_ctcr
    from .._ctcr.regions import StabilityMapError, stability_map

    if uses_matrix_ctcr(system):
        say(f"CTCR regions of a {system.n_states}-state system on its matrices (no "
            f"determinant expansion; minutes at n = 20: {skip} skips them)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return stability_map(system, tau1, tau2, fix=fix), ss
    except StabilityMapError as exc:
        if "imaginary axis" not in str(exc):
            raise
        # NU is not defined at zero delay: no D-subdivision can start there; the spectral map stands
        say(f"the CTCR regions (nu, stable, curves/) are skipped: {' '.join(str(exc).split())}; "
            "the map holds the certified spectral results (nu_spectral, gamma)")
        return None, ss
    except (WindowError, MemoryError) as exc:
        msg = "out of memory" if isinstance(exc, MemoryError) else " ".join(str(exc).split())
        raise MapRegionsError(f"the CTCR regions cannot be computed on this grid ({msg}); nothing was computed: "
                              f"pass {skip} to map without them") from None


def map_extras(system, dmap, smap=None):
    """More datasets in the map file: the CTCR regions and curves, and the cross-check of the
    certified spectral NU against CTCR (disagreements investigated, see cross_check_nu). Returns
    (writer(fh), plot-overlay(ax), summary dict, the checked DominantMap). The map's datasets are
    the checked map's (the investigated points as recomputed); ``writer`` adds the rest to a file
    that holds them."""
    from .._ctcr.regions import stability_map
    from .._plot.ctcr import plot_crossing_curves
    from .io import H5_COMPRESSION, write_stability
    from .results import cross_check_nu

    if smap is None:
        smap = stability_map(system, dmap.tau1, dmap.tau2, fix=dmap.fixed)
    checked, check = cross_check_nu(dmap, smap.nu)
    summary = {"ctcr": {"stable_fraction": float(np.mean(smap.stable)), "curves": len(smap.curves.curves),
                        "crossing_frequencies": smap.curves.to_json()["crossing_frequencies"],
                        "nu_mismatch_spectral": check.n_disagreements},
               "nu_cross_check": check.summary()}

    def writer(fh):
        write_stability(fh, smap)
        if check.disagreement.any():               # never a CTCR "stable" that a count contradicts
            st = fh["stable"][()]
            st[check.disagreement] = 0
            fh["stable"][...] = st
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


def with_attrs(extras, attrs):
    """``extras(dmap) -> (the map to write, writer(final) or None)`` of the sweep's final write,
    then the caller's attributes of the file."""
    if not attrs:
        return extras

    def both(dmap):
        written, write = (dmap, None) if extras is None else extras(dmap)

        def writer(final):
            if write is not None:
                write(final)
            for name, value in attrs.items():
                final.attrs[name] = value
        return written, writer
    return both
