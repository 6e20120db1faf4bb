"""jaxctcr: JAX-accelerated stability maps (CTCR) for LTI systems with multiple time delays.

The pipeline, in the order of the modules:
system -> crossings -> regions -> rightmost roots -> scheduling -> storage/plots -> hardware.

The public names below are loaded on first use (PEP 562): ``import jaxctcr`` (and the command
line's ``--help``) imports neither JAX nor the numerics; ``jaxctcr.rightmost_roots`` or
``from jaxctcr import dominant_map`` imports the module that defines it. The persistent compilation
cache (:mod:`jaxctcr._runtime.cache`) is switched on as soon as JAX is imported, before anything compiles.
"""

from ._core.version import __version__

from ._runtime import blas as _blas
from ._runtime import cache as _cache

_blas.limit_blas_threads()      # before numpy/scipy/JAX load BLAS: see jaxctcr._runtime.blas
_cache.enable_when_jax_loads()

# The hardware link is the submodule ``jaxctcr.hw`` (push_delays, read_delays); it is not exported
# here so that the numerics never pull in sockets or serial ports.

#: public name -> the submodule that defines it
_EXPORTS = {
    **dict.fromkeys((
        "DelaySystem", "QuasiPolynomial", "LinearDDE", "SystemFileError", "NeutralSystemError",
        "ExpansionTooLarge", "to_quasi_polynomial", "as_linear_dde", "system_from_json", "system_to_json",
        "parse_grid", "zero_delay_matrix"), "_core.system"),
    "load_system": "_examples.catalog",
    **dict.fromkeys((
        "RigParams", "CartPendulum", "cart_pendulum", "linear_model", "lqr_gain", "SAMPLE_PERIOD",
        "INHERENT_DELAY", "T1", "T2", "PAPER_WINDOW", "PRINTED_K"), "_examples.rig"),
    "platoon": "_examples.platoon",
    "x64": "_charfun.quasipoly",
    **dict.fromkeys((
        "crossing_curves", "crossing_set", "CrossingSet", "omega_bound", "CrossingCurves", "Curve",
        "WindowError"), "_ctcr.curves"),
    **dict.fromkeys(("root_tendency", "check_proposition2", "RootTendency", "Proposition2Check"), "_ctcr.tendency"),
    **dict.fromkeys(("stability_intervals", "StabilityIntervals", "IntervalError"), "_ctcr.intervals"),
    **dict.fromkeys(("stability_map", "StabilityMap", "StabilityMapError", "validate_map"), "_ctcr.regions"),
    **dict.fromkeys(("JaxctcrError", "JaxctcrWarning", "UncertifiedError"), "_core.errors"),
    **dict.fromkeys(("count_right_roots", "certify_counts"), "_certify.certificate"),
    **dict.fromkeys(("RightmostRoots", "rightmost_roots"), "_roots.rightmost"),
    **dict.fromkeys(("essential_spectrum_bound", "EssentialSpectrum", "NeutralRightmostRoots"), "_roots.neutral"),
    **dict.fromkeys(("fast_rightmost_grid", "FastGrid"), "_maps.fastgrid"),
    **dict.fromkeys(("cross_check_nu", "NuCrossCheck", "DominantMap", "dominant_map", "delay_grid"), "_maps.results"),
    **dict.fromkeys((
        "schedule", "ScheduleResult", "ScheduleError", "SnapError", "SampledModelUnavailable",
        "decay_gradient", "DecayGradient"), "_schedule.schedule"),
    **dict.fromkeys((
        "simulate", "SimulationResult", "Disturbance", "parse_disturbance", "load_simulation",
        "DISTURBANCE_SIZES", "VELOCITY_BANDWIDTH", "VOLTAGE_LIMIT", "THETA_RESOLUTION", "X_RESOLUTION",
        "BOUNDS"), "_sim.simulate"),
    **dict.fromkeys((
        "sampled_spectral_radius", "sampled_map", "SampledStability", "compare_with_continuous",
        "SampledComparison", "sampled_characteristic_polynomial", "zoh_discretise"), "_schedule.sampled"),
    **dict.fromkeys((
        "ResultFileError", "write_map", "read_map", "read_system", "write_stability",
        "read_stability"), "_maps.io"),
    "describe_file": "_maps.describe",
    **dict.fromkeys(("run_tiled_map", "PartialFileError", "CheckpointWarning"), "_maps.sweep"),
    **dict.fromkeys(("FilePolicyError", "OutputLockedError"), "_core.files"),
    "LimitError": "_core.limits",
    "SystemFileWarning": "_core.system",
}

#: Importable (``jaxctcr.x64``, ``from jaxctcr import lqr_gain``) and kept for the code that uses
#: them, but not the surface a user starts from: the numerics' building blocks, parsing helpers
#: and the rig's model constants. Not in ``__all__`` (``from jaxctcr import *``) nor in ``dir()``.
_ADVANCED = frozenset((
    "x64", "LinearDDE", "zero_delay_matrix", "parse_grid", "delay_grid", "certify_counts",
    "check_proposition2", "Proposition2Check", "zoh_discretise", "sampled_characteristic_polynomial",
    "describe_file", "parse_disturbance", "linear_model", "lqr_gain",
    "BOUNDS", "DISTURBANCE_SIZES", "VELOCITY_BANDWIDTH", "VOLTAGE_LIMIT", "THETA_RESOLUTION",
    "X_RESOLUTION",
))

__all__ = sorted(set(_EXPORTS) - _ADVANCED)


def __getattr__(name):
    import importlib

    mod = _EXPORTS.get(name)
    if mod is not None:
        value = getattr(importlib.import_module(f".{mod}", __name__), name)
        globals()[name] = value                   # the next access is a plain attribute
        return value
    if name.startswith("_") and not name.startswith("__") and name.isidentifier():
        # a private submodule not imported yet (jaxctcr._roots.rightmost, ...), as when __init__ imported all
        import importlib.util

        if importlib.util.find_spec(f"{__name__}.{name}") is not None:
            return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted((set(globals()) | set(_EXPORTS)) - _ADVANCED)
