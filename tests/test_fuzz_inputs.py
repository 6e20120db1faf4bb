"""Hypothesis fuzzing of system files and CLI arguments: whatever comes in, the answer
is a system, or one line naming the problem; never a traceback.

The CLI fuzz stubs the numerical engines (they raise a sentinel with exit status 99 once a request
has passed every check), so examples cost milliseconds; what it exercises is everything in front
of them: argument parsing, system files, bounds on work, the file policy and locks.
"""

import contextlib
import json
import os
import tempfile

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxctcr import cli
from jaxctcr._core.system import DelaySystem, QuasiPolynomial, SystemFileError, parse_system_text

FUZZ = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# --------------------------------------------------------------------------------------------
# System files
# --------------------------------------------------------------------------------------------

leaf = st.one_of(
    st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(-10**400, 10**400), st.booleans(), st.none(),
    st.sampled_from(["1", "1.5", "-0", "1e3", "x", ""]), st.text(max_size=4),
)
KEYS = ["kind", "A0", "delayed", "terms", "exponents", "coeffs", "name", "delays", "x"]
value = st.recursive(leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.sampled_from(KEYS), inner, max_size=3)), max_leaves=12)


def _square(n, elem):
    return st.lists(st.lists(elem, min_size=n, max_size=n), min_size=n, max_size=n)


number = st.one_of(st.floats(-5, 5), st.integers(-5, 5))
mostly_number = st.one_of(number, number, number, leaf)


@st.composite
def state_space(draw):
    n = draw(st.integers(0, 3))
    doc = {"kind": "state-space",
           "A0": draw(st.one_of(_square(n, mostly_number), value)),
           "delayed": draw(st.lists(st.one_of(_square(n, mostly_number), value), max_size=3))}
    if draw(st.booleans()):
        doc[draw(st.sampled_from(KEYS))] = draw(value)
    return doc


@st.composite
def quasi_polynomial(draw):
    m = draw(st.integers(1, 2))
    terms = draw(st.lists(st.fixed_dictionaries({
        "exponents": st.one_of(st.lists(st.integers(0, 2), min_size=m, max_size=m), value),
        "coeffs": st.one_of(st.lists(mostly_number, min_size=1, max_size=4), value)}), max_size=3))
    if terms:
        terms[0]["exponents"] = [0] * m
    return {"kind": draw(st.sampled_from(["quasi-polynomial", "quasi-polynomial", "qp"])), "terms": terms}


@st.composite
def system_text(draw):
    doc = draw(st.one_of(state_space(), quasi_polynomial(), value))
    text = json.dumps(doc, allow_nan=True)
    how = draw(st.sampled_from(["plain", "plain", "duplicate", "deep", "truncate", "bom"]))
    if how == "duplicate" and isinstance(doc, dict) and doc:
        key = draw(st.sampled_from(sorted(doc)))
        text = text[:-1] + f', "{key}": {json.dumps(draw(leaf), allow_nan=True)}' + "}"
    elif how == "deep":
        depth = draw(st.sampled_from([5, 50, 5000, 200000]))
        text = text.replace("[[", "[" * depth + "[", 1).replace("]]", "]" * depth + "]", 1)
    elif how == "truncate":
        text = text[:draw(st.integers(0, max(0, len(text) - 1)))]
    elif how == "bom":
        text = "\ufeff" + text
    return text


def _check_error(exc):
    assert isinstance(exc, SystemFileError), f"{type(exc).__name__}: {exc}"
    assert "\n" not in str(exc) and str(exc).startswith("fuzz.json:")


@FUZZ
@given(system_text())
def test_fuzzed_system_files_parse_or_refuse_in_one_line(text):
    import warnings

    text = text.lstrip("\ufeff")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sys_ = parse_system_text(text, source="fuzz.json")
        except Exception as exc:        # noqa: BLE001 - the property: only SystemFileError
            _check_error(exc)
            return
    assert isinstance(sys_, (DelaySystem, QuasiPolynomial))


# --------------------------------------------------------------------------------------------
# CLI arguments
# --------------------------------------------------------------------------------------------

class Reached(cli.CLIError):
    """Every check passed: the request reached the numerical engine (stubbed)."""

    exit_status = 99


def _reached(*a, **k):
    raise Reached("reached the engine")


@pytest.fixture
def stubbed(monkeypatch):
    import jaxctcr._ctcr.curves
    import jaxctcr._roots.rightmost
    import jaxctcr._schedule.schedule
    import jaxctcr._sim.simulate
    import jaxctcr._maps.sweep

    for mod, name in ((jaxctcr._roots.rightmost, "rightmost_roots"), (jaxctcr._maps.sweep, "dominant_map"),
                      (jaxctcr._schedule.schedule, "schedule"), (jaxctcr._sim.simulate, "simulate"),
                      (jaxctcr._ctcr.curves, "crossing_curves")):
        monkeypatch.setattr(mod, name, _reached)
    import jaxctcr._maps.product

    monkeypatch.setattr(jaxctcr._maps.product, "map_regions", lambda *a, **k: (None, None))
    return monkeypatch


def _mix(good, bad):
    """Mostly good values (so that requests get past the first check), sometimes hostile ones."""
    return st.one_of(st.sampled_from(good), st.sampled_from(good), st.sampled_from(bad))


DELAY = _mix(["0.05", "0.007", "0.1", "0", "0.048"],
             ["-0.01", "nan", "inf", "1e300", "1e-320", "abc", "", "1e6", "-0", "0x10", "3", "0.0035"])
GRIDS = _mix(["0:0.1:3", "0:0.1:2", "0.01:0.05:4"],
             ["0:0.1", "0:0.1:1000000000", "0:0.1:-1", "0.1:0:3", "a:b:c", "0:nan:3", "0:0.1:3.5",
              "0:1e300:2", "::", "0:0.1:0", "0:0.1:1e3", "-1:0.1:3", "0:30:2"])
FIXES = _mix(["3=0.1", "3=0.02"], ["3=1e300", "0=1", "x", "3=", "=1", "3=nan", "1=0.1", "2=-1", "1=inf", "4=1"])
INTS = _mix(["4", "16", "24"], ["0", "-5", "100000", "1e3", "x", "99999999999999999999", "2", "3000"])
SIZES = _mix(["8G", "512M", "1.5GiB"], ["1", "abc", "-1", "1e30", "0"])
WINDOWS = _mix(["0:0.18", "0:0.17", "0:0.05"], ["0.2:0.1", "0-0.1", "nan:1", "0:1e300", "0:20", "x", "0.007:0.007"])
TEXT = st.text(alphabet="abc:=-.0123 e", max_size=6).filter(lambda t: not t.startswith("-"))


def _systems(folder):
    good = os.path.join(folder, "good.json")
    bad = os.path.join(folder, "bad.json")
    three = os.path.join(folder, "three.json")
    with open(good, "w") as fh:
        json.dump({"kind": "state-space", "A0": [[-1.0]], "delayed": [[[-0.5]], [[0.3]]], "delay": 1}, fh)
    with open(bad, "w") as fh:
        fh.write('{"kind": "state-space", "A0": [[1]], "A0": [["2"]], "delayed": [[[true]]]}')
    with open(three, "w") as fh:
        json.dump({"kind": "state-space", "A0": [[-1.0]], "delayed": [[[-0.5]], [[0.3]], [[0.1]]]}, fh)
    return ["cart-pendulum", good, bad, three, "nope.json", "", folder]


@st.composite
def argv(draw):
    verb = draw(st.sampled_from(["roots", "map", "schedule", "simulate", "curves", "info"]))
    opts = []

    def maybe(flag, strat, p=0.5):
        if draw(st.floats(0, 1)) < p:
            opts.extend([flag, draw(strat)])

    system = draw(st.one_of(st.integers(0, 1), st.integers(0, 1), st.integers(0, 6)))
    if verb == "roots":
        for _ in range(draw(st.sampled_from([1, 1, 2, 0]))):
            opts += ["--tau", *draw(st.one_of(st.lists(DELAY, min_size=2, max_size=2),
                                              st.lists(DELAY, min_size=1, max_size=3)))]
        maybe("--count", INTS)
        maybe("--order", INTS)
        maybe("--max-memory", SIZES, 0.2)
    elif verb == "map":
        maybe("--tau1", GRIDS, 0.9)
        maybe("--tau2", GRIDS, 0.9)
        for _ in range(draw(st.sampled_from([0, 0, 1, 2]))):
            opts += ["--fix", draw(FIXES)]
        maybe("--out", _mix(["m.h5"], [".", "nodir/m.h5", "good.json", "", "/proc/x.h5"]), 0.9)
        maybe("--plot", _mix(["m.png"], ["m.xyz", "nodir/m.png", "good.json", "m.h5", "m"]), 0.3)
        maybe("--order", INTS, 0.3)
        maybe("--tile-rows", INTS, 0.3)
        maybe("--max-points", st.sampled_from(["10", "1e9", "x", "0"]), 0.2)
        maybe("--max-memory", SIZES, 0.2)
        for flag in ("--resume", "--restart", "--overwrite", "--no-regions"):
            if draw(st.floats(0, 1)) < 0.25:
                opts.append(flag)
    elif verb == "schedule":
        opts += ["--inherent", *draw(st.one_of(st.just(["0.007", "0.007"]), st.lists(DELAY, min_size=1, max_size=3)))]
        opts += ["--window", *draw(st.one_of(st.just(["0:0.18", "0:0.17"]), st.lists(WINDOWS, min_size=1, max_size=3)))]
        if draw(st.booleans()):
            opts += ["--uncertainty", *draw(st.lists(_mix(["0.002", "0.001"], ["1", "-0.001", "nan", "x", "0.1"]),
                                                     min_size=1, max_size=2))]
        maybe("--step", _mix(["0.001", "0.002"], ["1e-12", "0", "-1", "nan", "1", "x"]), 0.5)
        maybe("--model", st.sampled_from(["continuous", "sampled", "x"]), 0.3)
    elif verb == "simulate":
        opts += ["--tau", draw(DELAY), draw(DELAY)]
        maybe("--duration", _mix(["1", "0.5"], ["1e9", "0", "-1", "nan", "inf", "0.0005", "x", "1e-300"]))
        maybe("--disturbance", st.sampled_from(["motor@0.1", "pendulum@5:0.01", "motor@x", "@", "x@1",
                                                "motor@1e300", "pendulum@0.1:nan"]), 0.4)
        maybe("--out", _mix(["s.h5"], [".", "good.json", "nodir/s.h5"]), 0.4)
        maybe("--plot", _mix(["s.png"], ["s.xyz", "nodir/s.png"]), 0.3)
        maybe("--max-samples", st.sampled_from(["10", "1e9", "x"]), 0.2)
        if draw(st.booleans()):
            opts.append("--linear")
    elif verb == "curves":
        opts += ["--window", *draw(st.one_of(st.just(["0:0.18", "0:0.17"]), st.lists(WINDOWS, min_size=1, max_size=3)))]
        for _ in range(draw(st.integers(0, 2))):
            opts += ["--fix", draw(FIXES)]
    if draw(st.floats(0, 1)) < 0.15:
        opts.insert(draw(st.integers(0, len(opts))), draw(TEXT))
    if draw(st.booleans()):
        opts.append("--json")
    return verb, system, opts


@FUZZ
@given(argv())
def test_fuzzed_cli_arguments_never_show_a_traceback(stubbed, capsys, args):
    verb, system, opts = args
    with tempfile.TemporaryDirectory() as folder, contextlib.chdir(folder):
        systems = _systems(folder)
        spec = [] if verb == "info" else [systems[system]]
        if verb == "simulate":
            spec = ["cart-pendulum"] if system < 5 else [systems[system]]
        if verb == "info":
            spec = [draw_info(folder, system)]
        try:
            rc = cli.main([verb, *spec, *opts])
        except SystemExit as e:                      # argparse: usage errors
            rc = e.code
        cap = capsys.readouterr()
    err = cap.err
    assert "Traceback" not in err and "Traceback" not in cap.out
    assert rc in (0, 2, 3, 99), (rc, err)
    lines = [ln for ln in err.splitlines() if ln.strip() and ": warning: " not in ln and not ln.startswith("tile ")]
    if rc in (2, 99):
        assert len(lines) == 1, err
        assert lines[0].startswith("jaxctcr"), err
        assert "internal error" not in lines[0]


def draw_info(folder, k):
    """A file for `info`: a result, a checkpoint, a system file, garbage, a directory, nothing."""
    import h5py
    import numpy as np

    if k == 0:
        path = os.path.join(folder, "junk.h5")
        with open(path, "wb") as fh:
            fh.write(b"\x89HDF\r\n\x1a\n" + b"\x00" * 40)
        return path
    if k == 1:
        path = os.path.join(folder, "foreign.h5")
        with h5py.File(path, "w") as fh:
            fh["x"] = np.arange(3)
        return path
    if k == 2:
        path = os.path.join(folder, "half.h5.partial")
        with h5py.File(path, "w") as fh:
            fh.attrs["jaxctcr_version"] = "0"
            fh.attrs["kind"] = "map"
            fh.attrs["complete"] = 0
            fh.attrs["sweep_signature"] = "x"
            fh["tile_done"] = np.array([1, 0], np.uint8)
        return path
    return [os.path.join(folder, "good.json"), folder, "nope.h5", ""][k - 3]


# --------------------------------------------------------------------------------------------
# HDF5 files read back: maps (info, read_map, push --map) and checkpoints (--resume)
# --------------------------------------------------------------------------------------------

_H5_BASE = {}


def _h5_base():
    """A finished 4 x 3 map and a 2-of-4-tile checkpoint of the cart-pendulum, built once."""
    if not _H5_BASE:
        import numpy as np

        import jaxctcr

        folder = tempfile.mkdtemp(prefix="jaxctcr-fuzz-h5-")
        g1, g2 = np.linspace(0.0, 0.06, 4), np.linspace(0.0, 0.05, 3)
        done = os.path.join(folder, "map.h5")
        jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), g1, g2, done, tile_rows=1, mode="robust")

        class Stop(Exception):
            pass

        def stop(n, total):
            if n == 2:
                raise Stop

        part_out = os.path.join(folder, "cp.h5")
        with contextlib.suppress(Stop):
            jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), g1, g2, part_out, tile_rows=1, on_tile=stop,
                                  mode="robust")
        _H5_BASE.update(folder=folder, map=done, partial=part_out + ".partial", grids=(g1, g2))
    return _H5_BASE


H5_NAMES = ["tau1", "tau2", "rightmost_re", "rightmost_im", "gamma", "verified", "order", "nu_spectral",
            "unknown_reason", "estimate_re", "tile_done", "tile_digest", "tile_settings", "stable", "nu"]
H5_ATTRS = ["system", "settings", "fixed", "axes", "complete", "kind", "neutral", "tile_rows", "tile_datasets",
            "sweep_format", "sweep_signature", "jaxctcr_version"]
h5_dtype = st.sampled_from(["int8", "uint8", "float32", "float64", "int64", "bool", "S4", "complex128"])
h5_shape = st.lists(st.integers(0, 5), min_size=0, max_size=3).map(tuple)
json_text = value.map(lambda v: json.dumps(v, allow_nan=True))
attr_value = st.one_of(
    json_text, st.integers(-3, 10), st.binary(max_size=8), st.text(max_size=8),
    st.lists(st.integers(-2, 9), max_size=4), st.just("[" * 3000 + "]" * 3000),
    st.just('{"a": 1, "a": 2}'), st.just(json.dumps({"kind": "state-space", "A0": [[-1.0]]})))

h5_edit = st.one_of(
    st.tuples(st.just("dtype"), st.sampled_from(H5_NAMES), h5_dtype),
    st.tuples(st.just("shape"), st.sampled_from(H5_NAMES), h5_shape),
    st.tuples(st.just("attr"), st.sampled_from(H5_ATTRS), attr_value),
    st.tuples(st.just("link"), st.sampled_from(H5_NAMES), st.sampled_from(["soft-loop", "soft-broken",
                                                                            "soft-other", "external"])),
    st.tuples(st.just("delete"), st.sampled_from(H5_NAMES + H5_ATTRS), st.none()),
    st.tuples(st.just("group"), st.sampled_from(H5_NAMES), st.none()),
)


def _apply(path, edits, other):
    import h5py
    import numpy as np

    with h5py.File(path, "r+") as fh:
        for kind, name, arg in edits:
            if kind == "attr":
                fh.attrs[name] = np.asarray(arg) if isinstance(arg, list) else (np.void(arg) if isinstance(arg, bytes)
                                                                               and not arg else arg)
                continue
            if kind == "delete":
                if name in fh:
                    del fh[name]
                elif name in fh.attrs:
                    del fh.attrs[name]
                continue
            old = fh[name][()] if name in fh and isinstance(fh[name], h5py.Dataset) else np.zeros((4, 3))
            if name in fh:
                del fh[name]
            if kind == "dtype":
                with np.errstate(all="ignore"):
                    data = (np.nan_to_num(np.asarray(old, dtype=np.float64) if old.dtype.kind != "S" else
                                          np.zeros(old.shape))).astype(arg)
                fh.create_dataset(name, data=data)
            elif kind == "shape":
                fh.create_dataset(name, data=np.zeros(arg))
            elif kind == "group":
                fh.create_group(name)
            elif arg == "soft-loop":
                fh[name] = h5py.SoftLink("/" + name)
            elif arg == "soft-broken":
                fh[name] = h5py.SoftLink("/nowhere")
            elif arg == "soft-other":
                fh.create_dataset(name + "_x", data=old)
                fh[name] = h5py.SoftLink("/" + name + "_x")
            else:
                fh[name] = h5py.ExternalLink(other, "rightmost_re")


def _clear_or_ok(fn, *errors):
    try:
        fn()
    except errors:
        pass


@settings(FUZZ, max_examples=80)
@given(edits=st.lists(h5_edit, min_size=1, max_size=3), which=st.sampled_from(["map", "partial"]))
def test_fuzzed_hdf5_maps_and_checkpoints_are_read_or_refused_in_one_line(edits, which, capsys):
    import shutil

    import jaxctcr
    from jaxctcr._maps import sweep as _sweep
    from jaxctcr import hw as H

    base = _h5_base()
    with tempfile.TemporaryDirectory() as folder:
        other = os.path.join(folder, "victim.h5")
        shutil.copyfile(base["map"], other)
        before = open(other, "rb").read()
        out = os.path.join(folder, "m.h5")
        path = out + ".partial" if which == "partial" else out
        shutil.copyfile(base[which], path)
        try:
            _apply(path, edits, other)
        except (ValueError, TypeError, OSError, KeyError, RuntimeError):
            return                                         # h5py itself refused to write the edit
        _clear_or_ok(lambda: jaxctcr.describe_file(path), jaxctcr.ResultFileError)
        if which == "map":
            _clear_or_ok(lambda: jaxctcr.read_map(path), jaxctcr.ResultFileError)
            _clear_or_ok(lambda: H.check_map_file(path), H.MapFileError)
        else:
            g1, g2 = base["grids"]
            _clear_or_ok(lambda: _sweep.preflight_checkpoint(jaxctcr.cart_pendulum(), g1, g2, out, tile_rows=1,
                                                             resume=True, order=None, mode="robust"),
                         jaxctcr.ResultFileError)
        capsys.readouterr()
        rc = cli.main(["info", path])
        err = capsys.readouterr().err
        assert rc in (0, 2) and "internal error" not in err and "Traceback" not in err, err
        assert open(other, "rb").read() == before
