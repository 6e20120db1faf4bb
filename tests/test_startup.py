"""Start-up: `import jaxctcr` and the command line's --help / argument errors import no JAX (the
package's names load on first use, PEP 562), and the persistent compilation cache is still on
before the first compilation. Each check runs in a fresh interpreter (no timings here: see
benchmarks/startup.py)."""

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

#: The public names of the package (what users call; the rest of the old surface is ADVANCED).
PUBLIC = sorted("""
CartPendulum CheckpointWarning CrossingCurves CrossingSet Curve DecayGradient DelaySystem
Disturbance DominantMap EssentialSpectrum ExpansionTooLarge FastGrid FilePolicyError INHERENT_DELAY
IntervalError JaxctcrError JaxctcrWarning LimitError NeutralRightmostRoots NeutralSystemError
NuCrossCheck OutputLockedError PAPER_WINDOW PRINTED_K PartialFileError QuasiPolynomial
ResultFileError RigParams RightmostRoots RootTendency SAMPLE_PERIOD SampledComparison
SampledModelUnavailable SampledStability ScheduleError ScheduleResult SimulationResult SnapError
StabilityIntervals StabilityMap StabilityMapError SystemFileError SystemFileWarning T1 T2
UncertifiedError WindowError as_linear_dde cart_pendulum compare_with_continuous count_right_roots
cross_check_nu crossing_curves crossing_set decay_gradient dominant_map essential_spectrum_bound
fast_rightmost_grid load_simulation load_system omega_bound platoon read_map read_stability
read_system rightmost_roots root_tendency run_tiled_map sampled_map sampled_spectral_radius schedule
simulate stability_intervals stability_map system_from_json system_to_json to_quasi_polynomial
validate_map write_map write_stability
Diagnosis feedback FeedbackSystem FeedbackError delay_margin DelayMargin MarginError simulate_linear
LinearSimulation SimulationInputError write_linear_simulation read_linear_simulation identify
IdentificationResult IdentificationError IdentificationWarning
""".split())
#: Still importable for the code that uses them, but not in __all__ / dir() (jaxctcr._ADVANCED).
ADVANCED = sorted("""
BOUNDS DISTURBANCE_SIZES LinearDDE Proposition2Check THETA_RESOLUTION VELOCITY_BANDWIDTH
VOLTAGE_LIMIT X_RESOLUTION certify_counts check_proposition2 delay_grid describe_file linear_model
lqr_gain parse_disturbance parse_grid sampled_characteristic_polynomial x64 zero_delay_matrix
zoh_discretise
""".split())


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAXCTCR_CACHE_DIR"):
        env.pop(k, None)
    env.update(extra)
    return {k: v for k, v in env.items() if v is not None}          # None: unset


def _python(code, **env):
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=_env(**env),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def test_import_is_lazy_and_the_public_names_are_unchanged():
    out = _python("""
        import json, sys
        import jaxctcr
        lazy = "jax" not in sys.modules and "numpy" not in sys.modules
        names = sorted(n for n in dir(jaxctcr) if not n.startswith("_"))
        from jaxctcr import DelaySystem, load_system
        light = "jax" not in sys.modules
        from jaxctcr import dominant_map, x64
        import jaxctcr._maps.results as M, jaxctcr._charfun.quasipoly as C
        same = dominant_map is M.dominant_map and x64 is C.x64
        resolved = all(getattr(jaxctcr, n) is not None for n in names + ['x64', 'LinearDDE', 'zero_delay_matrix', 'parse_grid', 'delay_grid', 'certify_counts', 'check_proposition2', 'Proposition2Check', 'zoh_discretise', 'sampled_characteristic_polynomial', 'describe_file', 'parse_disturbance', 'linear_model', 'lqr_gain', 'BOUNDS', 'DISTURBANCE_SIZES', 'VELOCITY_BANDWIDTH', 'VOLTAGE_LIMIT', 'THETA_RESOLUTION', 'X_RESOLUTION'])
        star = {}
        exec("from jaxctcr import *", star)
        star = sorted(n for n in star if not n.startswith("_"))
        print("RESULT " + json.dumps(dict(lazy=lazy, light=light, names=names, same=same, resolved=resolved,
                                          star=star, roots_module=type(jaxctcr._roots.rightmost).__name__,
                                          version=jaxctcr.__version__)))
    """)
    assert out["lazy"] and out["light"]
    assert out["names"] == PUBLIC and out["star"] == PUBLIC
    assert not set(ADVANCED) & set(PUBLIC)
    assert out["same"] and out["resolved"] and out["roots_module"] == "module"
    assert out["version"] == "0.1.0"
    with pytest.raises(AttributeError):
        import jaxctcr
        jaxctcr.no_such_name


CLI = """
    import contextlib, io, json, sys
    from jaxctcr.cli import main
    out = {}
    for argv in %s:
        before = set(sys.modules)
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        out[" ".join(argv)] = dict(rc=rc, jax="jax" in sys.modules, text=buf.getvalue())
    print("RESULT " + json.dumps(out))
"""


def test_help_and_argument_errors_do_not_import_jax(tmp_path):
    argvs = [["--help"], ["map", "--help"], ["roots", "--help"], ["nonsense"],
             ["map", "cart-pendulum", "--tau1", "0:0.1:5", "--out", str(tmp_path / "m.h5")],
             ["map", "cart-pendulum", "--tau1", "0:0.1:x", "--tau2", "0:0.1:5", "--out", str(tmp_path / "m.h5")],
             ["map", "cart-pendulum", "--tau1", "0:0.1:5", "--tau2", "0:0.1:5", "--out", str(tmp_path / "m.h5"),
              "--tile-rows", "0"],
             ["map", "cart-pendulum", "--tau1", "0:0.1:5", "--tau2", "0:0.1:5", "--out", str(tmp_path / "m.h5"),
              "--mode", "nope"],
             ["roots", "cart-pendulum", "--tau", "0.01"],
             ["schedule", "cart-pendulum", "--inherent", "0.007", "--window", "0:0.1", "0:0.1"]]
    out = _python(CLI % json.dumps(argvs))
    for key, r in out.items():
        assert not r["jax"], (key, r)
        assert r["rc"] == (0 if key.endswith("--help") else 2), (key, r)
    assert "--mode {auto,robust,fast,certified}" in out["map --help"]["text"]
    assert not list(tmp_path.iterdir())                  # nothing written by a refused request


def test_console_script_help_imports_no_jax():
    """The installed `jaxctcr --help` (and `python -m jaxctcr.cli --help`): the interpreter's
    import log names no jax module."""
    script = shutil.which("jaxctcr", path=os.path.dirname(sys.executable))
    commands = [[sys.executable, "-m", "jaxctcr.cli", "--help"]] + ([[script, "--help"]] if script else [])
    for cmd in commands:
        proc = subprocess.run(cmd, env=_env(PYTHONPROFILEIMPORTTIME="1"), capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 0 and "usage: jaxctcr" in proc.stdout, proc.stderr[-2000:]
        modules = [ln.rsplit("|", 1)[-1].strip() for ln in proc.stderr.splitlines() if ln.startswith("import time:")]
        assert "jaxctcr" in modules, modules[-5:]
        assert not [m for m in modules if m == "jax" or m.startswith("jax.")], cmd


def test_compilation_cache_is_on_before_the_first_compile(tmp_path):
    """In a fresh process a package computation's compiled executables land in JAXCTCR_CACHE_DIR,
    however JAX gets imported (through the lazy names, a private submodule, or by the user first)."""
    folder = tmp_path / "cache"
    out = _python("""
        import json, os
        import numpy as np
        import jaxctcr
        import jax
        on = jax.config.jax_compilation_cache_dir
        n = jaxctcr.count_right_roots(jaxctcr.cart_pendulum(), np.array([[0.01, 0.02]]), 0.0)
        files = sorted(os.listdir(os.environ["JAXCTCR_CACHE_DIR"]))
        print("RESULT " + json.dumps(dict(on=on, files=len(files), n=float(n[0]))))
    """, JAXCTCR_CACHE_DIR=str(folder))
    assert out["on"] == str(folder) and out["files"] > 0 and out["n"] == 2.0
    for code in ("from jaxctcr._runtime.batching import Runner\nimport jax", "import jax\nimport jaxctcr",
                 "import jaxctcr.cli\nimport jax.numpy"):
        got = _python(code + "\nimport json\nprint('RESULT ' + json.dumps(jax.config.jax_compilation_cache_dir))",
                      JAXCTCR_CACHE_DIR=str(tmp_path / "other"))
        assert got == str(tmp_path / "other"), code
    got = _python("import jaxctcr, jax, json\nprint('RESULT ' + json.dumps(jax.config.jax_compilation_cache_dir))",
                  JAXCTCR_CACHE_DIR="off")
    assert not got


HUGEPAGE = """
import json, os, sys
pre = {pre!r}
if pre:
    import numpy
from jaxctcr import cli
cli._keep_freed_memory()
import numpy
core = numpy._core.multiarray if hasattr(numpy, "_core") else numpy.core.multiarray
now = core._set_madvise_hugepage(True)       # returns the setting in force before this call
print("RESULT " + json.dumps(dict(hugepage=bool(now), env=os.environ.get("NUMPY_MADVISE_HUGEPAGE"))))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the memory policy is Linux's only")
def test_program_memory_policy_turns_numpy_huge_pages_off_unless_told_otherwise():
    """As a program, numpy's madvise(MADV_HUGEPAGE) is off (whether numpy was imported before or
    not); the user's NUMPY_MADVISE_HUGEPAGE and JAXCTCR_MALLOC=default leave numpy's own choice,
    that of a process that never ran the policy (the control)."""
    unset = dict(NUMPY_MADVISE_HUGEPAGE=None)         # (the Makefile sets it for the suite)
    control = _python("import json, numpy\ncore = numpy._core.multiarray if hasattr(numpy, '_core') else "
                      "numpy.core.multiarray\nprint('RESULT ' + json.dumps(bool(core._set_madvise_hugepage(True))))",
                      **unset)
    for pre in (False, True):
        assert _python(HUGEPAGE.format(pre=pre), **unset)["hugepage"] is False, pre
        assert _python(HUGEPAGE.format(pre=pre), JAXCTCR_MALLOC="default", **unset)["hugepage"] is control, pre
    assert _python(HUGEPAGE.format(pre=False), **unset)["env"] == "0"
    told = _python(HUGEPAGE.format(pre=False), NUMPY_MADVISE_HUGEPAGE="1")
    assert told == {"hugepage": True, "env": "1"}
