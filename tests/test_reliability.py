"""Nothing lost, nothing overwritten, nothing unbounded: output locks and concurrent
writers, the overwrite/resume/restart policy, kill -9 at random tile boundaries (bit-identical
resume), tampered and corrupt checkpoints, failures after the sweep, bounds on work, and the CLI's
one-line errors for every exception class of the package.

A one-state, two-delay system keeps each subprocess at a few seconds (JAX import and compile).
"""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli

SYSTEM = {"kind": "state-space", "A0": [[-1.0]], "delayed": [[[-0.5]], [[0.3]]]}
GRID = ["--tau1", "0:1:12", "--tau2", "0:1:5", "--tile-rows", "1", "--mode", "robust"]   # the API checkpoints' path
N_TILES = 12
ENV = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")


@pytest.fixture(scope="module")
def sysfile(tmp_path_factory):
    path = tmp_path_factory.mktemp("sys") / "scalar.json"
    path.write_text(json.dumps(SYSTEM))
    return str(path)


@pytest.fixture(scope="module")
def reference(sysfile, tmp_path_factory):
    """The uninterrupted map (in-process), its file content."""
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    assert cli.main(["map", sysfile, *GRID, "--out", str(out)]) == 0
    return content(out)


def content(path):
    """Every dataset and attribute of an HDF5 file, by path."""
    data = {}

    def visit(name, obj):
        for k, v in obj.attrs.items():
            if k not in ("REFERENCE_LIST", "DIMENSION_LIST"):     # object references, per file
                data[f"{name}@{k}"] = v
        if isinstance(obj, h5py.Dataset):
            data[name] = obj[()]

    with h5py.File(path, "r") as fh:
        for k, v in fh.attrs.items():
            data[f"/@{k}"] = v
        fh.visititems(visit)
    return data


def assert_identical(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.dtype.kind in "fc":
            assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), k
        elif x.dtype == object:
            assert [str(v) for v in x.reshape(-1)] == [str(v) for v in y.reshape(-1)], k
        else:
            assert np.array_equal(x, y), k


def run_cli(capsys, *argv):
    rc = cli.main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("tile ")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def spawn(sysfile, out, *extra):
    cmd = [sys.executable, "-m", "jaxctcr.cli", "map", sysfile, *GRID, "--out", str(out), *extra]
    return subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)


# --------------------------------------------------------------------------------------------
# kill -9 at random tile boundaries: the resumed map is bit-identical
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kill9_at_random_tile_boundaries_resumes_bit_identical(seed, sysfile, reference, tmp_path, capsys):
    rng = np.random.default_rng(seed)
    after = int(rng.integers(1, N_TILES + 1))          # N_TILES: killed in the finish or just after
    pause = float(rng.uniform(0, 0.03))                 # at the boundary or a little into the next tile
    out = tmp_path / "m.h5"
    proc = spawn(sysfile, out)
    t0 = time.time()
    try:
        for line in proc.stderr:
            if line.startswith(f"tile {after}/"):
                time.sleep(pause)
                proc.send_signal(signal.SIGKILL)
                break
            assert time.time() - t0 < 240
    finally:
        proc.wait(timeout=60)
    part = tmp_path / "m.h5.partial"
    if out.exists():                                    # it finished (or got past the rename) first
        assert proc.returncode in (0, -signal.SIGKILL)
    else:
        assert proc.returncode == -signal.SIGKILL
        assert part.exists()
        rc, text, err = run_cli(capsys, "info", str(part))
        assert rc == 0 and "INCOMPLETE" in text and f"of {N_TILES} tiles done" in text
        # a plain rerun refuses (names both ways out) and leaves the checkpoint as it is
        before = part.read_bytes()
        rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out))
        assert rc == 2 and "--resume" in one_line(err) and "--restart" in err
        assert part.read_bytes() == before
        rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume")
        assert rc == 0, err
        assert not part.exists() and not (tmp_path / "m.h5.lock").exists()
    assert_identical(content(out), reference)


# --------------------------------------------------------------------------------------------
# concurrent writers of one output
# --------------------------------------------------------------------------------------------

def test_second_writer_refuses_at_once_naming_the_first(sysfile, reference, tmp_path, capsys):
    out = tmp_path / "m.h5"
    lock = tmp_path / "m.h5.lock"
    proc = spawn(sysfile, out)
    try:
        t0 = time.time()
        while not (lock.exists() and f"pid={proc.pid}" in lock.read_text()):
            assert proc.poll() is None and time.time() - t0 < 120
            time.sleep(0.01)
        t1 = time.time()
        rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out))
        assert time.time() - t1 < 5
        msg = one_line(err)
        assert rc == 2 and "another jaxctcr process" in msg and f"pid {proc.pid}" in msg
        # nor may --restart or --overwrite take it over
        rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--restart", "--overwrite")
        assert rc == 2 and f"pid {proc.pid}" in err
    finally:
        stderr = proc.stderr.read()
        proc.wait(timeout=120)
    assert proc.returncode == 0, stderr
    assert_identical(content(out), reference)           # the first run was not disturbed
    assert not lock.exists()


def test_two_writers_started_together_one_wins(sysfile, reference, tmp_path):
    out = tmp_path / "m.h5"
    a, b = spawn(sysfile, out), spawn(sysfile, out)
    errs = {p.pid: p.communicate(timeout=240)[1] for p in (a, b)}
    rcs = sorted([a.returncode, b.returncode])
    assert rcs == [0, 2], errs
    winner, loser = (a, b) if a.returncode == 0 else (b, a)
    msg = one_line(errs[loser.pid])
    assert f"pid {winner.pid}" in msg or "already exists" in msg
    assert_identical(content(out), reference)


# --------------------------------------------------------------------------------------------
# the checkpoint: tampered, corrupt, interrupted finish
# --------------------------------------------------------------------------------------------

class Stop(Exception):
    pass


def interrupted_partial(sysfile, out, after=4):
    """A checkpoint with `after` tiles done, as a crash leaves it (in-process)."""
    system = jaxctcr.load_system(sysfile)
    g1, g2 = np.linspace(0, 1, 12), np.linspace(0, 1, 5)

    def stop(done, total):
        if done == after:
            raise Stop

    with pytest.raises(Stop):
        jaxctcr.run_tiled_map(system, g1, g2, out, tile_rows=1, on_tile=stop, order=None, mode="robust")
    return str(out) + ".partial"


def test_tampered_ledger_is_reported_and_recomputed(sysfile, reference, tmp_path, capsys):
    out = tmp_path / "m.h5"
    part = interrupted_partial(sysfile, out)
    with h5py.File(part, "r+") as fh:
        fh["tile_done"][...] = 1                          # every tile "done", 8 of them with no data
    rc, text, _ = run_cli(capsys, "info", part)
    assert rc == 0 and f"{N_TILES} of {N_TILES} tiles done" in text and "fail their checksum" in text
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume")
    assert rc == 0, err
    warn = [ln for ln in err.splitlines() if "checksum" in ln]
    assert len(warn) == 1 and part in warn[0] and "tile 4 (tau1 rows 4..4)" in warn[0]
    assert sum(ln.startswith("tile ") for ln in err.splitlines()) == N_TILES - 4   # only those recomputed
    got = content(out)
    assert np.isfinite(got["rightmost_re"]).all()        # no NaN rows in a "complete" map
    assert_identical(got, reference)


def test_corrupt_data_block_is_named_before_anything_is_recomputed(sysfile, reference, tmp_path, capsys):
    out = tmp_path / "m.h5"
    part = interrupted_partial(sysfile, out)
    with h5py.File(part, "r+") as fh:
        fh["rightmost_re"][2, 1] = 1e9                   # a flipped data block in finished tile 2
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume")
    assert rc == 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "checksum" in lines[0] and "tile 2 (tau1 rows 2..2)" in lines[0] and part in lines[0]
    assert_identical(content(out), reference)


def test_unreadable_or_foreign_checkpoint_is_kept_until_restart(sysfile, reference, tmp_path, capsys):
    out = tmp_path / "m.h5"
    part = tmp_path / "m.h5.partial"
    part.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume")
    assert rc == 2 and "not readable" in one_line(err) and "--restart" in err
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume", "--restart")
    assert rc == 2 and "one of them" in one_line(err)
    assert part.exists()
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--restart")
    assert rc == 0, err
    assert not part.exists()
    assert_identical(content(out), reference)


def test_failure_after_the_sweep_keeps_it_resumable(sysfile, reference, tmp_path, capsys, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    out = tmp_path / "m.h5"

    def broken(*a, **k):
        raise RuntimeError("extras exploded")

    import jaxctcr._maps.product as product

    monkeypatch.setattr(product, "map_extras", broken)
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out))
    msg = one_line(err)
    assert rc == 1 and "internal error" in msg and "--resume" in msg and "m.h5.partial" in msg
    assert not out.exists() and (tmp_path / "m.h5.partial").exists()
    monkeypatch.undo()
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--resume")
    assert rc == 0 and "tile " not in err                # finished without recomputing a tile
    assert_identical(content(out), reference)


def test_plot_failure_after_the_sweep_keeps_the_map(sysfile, tmp_path, capsys, monkeypatch):
    import jaxctcr._core.files as files

    def broken(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files, "save_figure", broken)
    out, png = tmp_path / "m.h5", tmp_path / "m.png"
    rc, _, err = run_cli(capsys, "map", sysfile, *GRID, "--out", str(out), "--plot", str(png))
    msg = one_line(err)
    assert rc == 2 and "--plot" in msg and f"complete in {out}" in msg
    jaxctcr.read_map(out)                                # complete and readable
    assert not png.exists()


def test_oversized_window_for_the_regions_is_refused_before_the_sweep(tmp_path, capsys):
    out = tmp_path / "m.h5"
    rc, _, err = run_cli(capsys, "map", "cart-pendulum", "--tau1", "0:20:2", "--tau2", "0:20:2", "--out", str(out))
    msg = one_line(err)
    assert rc == 2 and "--no-regions" in msg and "nothing was computed" in msg
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------
# what may be written where
# --------------------------------------------------------------------------------------------

def test_file_policies(sysfile, tmp_path, capsys):
    small = ["--tau1", "0:1:2", "--tau2", "0:1:2"]
    out = tmp_path / "m.h5"
    assert run_cli(capsys, "map", sysfile, *small, "--out", str(out))[0] == 0
    stamp = out.stat().st_mtime_ns
    rc, _, err = run_cli(capsys, "map", sysfile, *small, "--out", str(out))
    assert rc == 2 and "--overwrite" in one_line(err) and out.stat().st_mtime_ns == stamp
    assert run_cli(capsys, "map", sysfile, *small, "--out", str(out), "--overwrite")[0] == 0
    # never replaced, even with --overwrite: a foreign file, the system file, a read-only result
    foreign = tmp_path / "notes.h5"
    foreign.write_text("my notes")
    fake_png = tmp_path / "fake.png"
    fake_png.write_text("not a figure")
    for target, needle in ((foreign, "not a jaxctcr result"), (sysfile, "same file")):
        rc, _, err = run_cli(capsys, "map", sysfile, *small, "--out", str(target), "--overwrite")
        assert rc == 2 and needle in one_line(err)
    assert foreign.read_text() == "my notes" and json.loads(open(sysfile).read()) == SYSTEM
    os.chmod(out, 0o444)
    rc, _, err = run_cli(capsys, "map", sysfile, *small, "--out", str(out), "--overwrite")
    assert rc == 2 and "read-only" in one_line(err)
    os.chmod(out, 0o644)
    # refused before any computation: a directory, a missing folder, an unwritable place, a bad figure
    for argv, needle in (
            (["--out", str(tmp_path)], "is a directory"),
            (["--out", str(tmp_path / "no" / "m.h5")], "does not exist"),
            (["--out", str(tmp_path / "n.h5"), "--plot", str(tmp_path / "no" / "m.png")], "does not exist"),
            (["--out", str(tmp_path / "n.h5"), "--plot", str(tmp_path / "m.xyz")], "not supported"),
            (["--out", str(tmp_path / "n.h5"), "--plot", sysfile], "same file"),
            (["--out", str(tmp_path / "n.h5"), "--plot", str(fake_png), "--overwrite"], "not an image"),
            (["--out", "/proc/jaxctcr-test.h5"], ("lock", "not writable")),
    ):
        rc, _, err = run_cli(capsys, "map", sysfile, *small, *argv)
        needles = needle if isinstance(needle, tuple) else (needle,)
        assert rc == 2 and any(n in one_line(err) for n in needles), (argv, err)
    assert not (tmp_path / "n.h5").exists() and not (tmp_path / "n.h5.partial").exists()


def test_simulate_output_policies(tmp_path, capsys):
    out = tmp_path / "sim.h5"
    base = ["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--duration", "0.2", "--linear"]
    assert run_cli(capsys, *base, "--out", str(out))[0] == 0
    rc, _, err = run_cli(capsys, *base, "--out", str(out))
    assert rc == 2 and "--overwrite" in one_line(err)
    assert run_cli(capsys, *base, "--out", str(out), "--overwrite")[0] == 0
    js = tmp_path / "sys.json"
    js.write_text(json.dumps(SYSTEM))
    rc, _, err = run_cli(capsys, *base, "--out", str(js), "--overwrite")
    assert rc == 2 and "never replaced" in one_line(err) and json.loads(js.read_text()) == SYSTEM
    rc, _, err = run_cli(capsys, *base, "--plot", str(tmp_path / "no" / "f.png"))
    assert rc == 2 and "does not exist" in one_line(err)


def test_lock_is_reentrant_and_released(tmp_path):
    from jaxctcr._core.files import OutputLockedError, output_lock

    out = tmp_path / "x.h5"
    with output_lock(out):
        with output_lock(out):
            assert (tmp_path / "x.h5.lock").exists()
        code = ("import sys; from jaxctcr._core.files import output_lock\n"
                f"try:\n    output_lock({str(out)!r}).__enter__()\nexcept Exception as e:\n"
                "    print(type(e).__name__, e); sys.exit(3)\n")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
        assert r.returncode == 3 and "OutputLockedError" in r.stdout and f"pid {os.getpid()}" in r.stdout
        assert issubclass(OutputLockedError, ValueError)
    assert not (tmp_path / "x.h5.lock").exists()


# --------------------------------------------------------------------------------------------
# bounds on work: one line naming the limit and the flag, before anything runs
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,needle", [
    (["map", "cart-pendulum", "--tau1", "0:0.1:1000000000", "--tau2", "0:0.1:3"], "--max-points"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--order", "100000"], "--max-memory"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--order", "2"], ">= 4"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--tile-rows", "0"], "--tile-rows"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--max-memory", "1M"], "1 MiB"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--fix", "1=0.1", "--fix", "1=0.2"],
     "given twice"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--fix", "3=1e300"], "2 delays"),
    (["map", "cart-pendulum", "--tau1", "0:1e300:3", "--tau2", "0:0.1:3"], "meaningful"),
    (["roots", "cart-pendulum", "--tau", "0.1", "0.1", "--order", "100000"], "--max-memory"),
    (["roots", "cart-pendulum", "--tau", "0.1", "0.1", "--count", "10000"], "at most"),
    (["roots", "cart-pendulum", "--tau", "1e300", "0.1"], "meaningful"),
    (["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0:0.18", "0:0.17",
      "--step", "1e-12"], "--max-points"),
    (["schedule", "cart-pendulum", "--inherent", "0.007", "0.007", "--window", "0:0.18", "0:0.17",
      "--uncertainty", "1", "1"], "wider than its window"),
    (["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--duration", "1e9"], "--max-samples"),
    (["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--duration", "10", "--max-samples", "100"],
     "--max-samples"),
    (["simulate", "cart-pendulum", "--tau", "0.003", "0.048"], "inherent delay of 7 ms"),
    (["simulate", "cart-pendulum", "--tau", "1e6", "0.048", "--duration", "1"], "--max-memory"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--max-points", "abc"], "--max-points"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--tile-rows", "1",
      "--max-points", "5"], "--max-points"),
    (["curves", "cart-pendulum", "--window", "0:1e300", "0:0.1"], "offspring copies"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--resume", "--restart"], "one of them"),
])
def test_limits_are_one_line_and_name_the_flag(argv, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv[0] == "map":
        argv = argv + ["--out", "m.h5"]
    t0 = time.time()
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 2 and needle in one_line(err)
    assert time.time() - t0 < 30
    assert not [p for p in tmp_path.iterdir()]         # nothing written


def test_limits_from_the_environment(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXCTCR_MAX_POINTS", "10")
    argv = ["map", "cart-pendulum", "--tau1", "0:0.1:4", "--tau2", "0:0.1:4", "--out", "m.h5"]
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 2 and "JAXCTCR_MAX_POINTS" in one_line(err)
    monkeypatch.setenv("JAXCTCR_MAX_MEMORY", "lots")
    rc, _, err = run_cli(capsys, *argv, "--max-points", "100")
    assert rc == 2 and "JAXCTCR_MAX_MEMORY" in one_line(err)
    from jaxctcr._core.limits import parse_size, resolve
    assert parse_size("8G") == 8 * 2**30 and parse_size("512MiB") == 512 * 2**20 and parse_size("1e3") == 1000
    lim = resolve(environ={"JAXCTCR_MAX_MEMORY": "2G", "JAXCTCR_MAX_SAMPLES": "1e3"})
    assert lim.max_memory == 2 * 2**30 and lim.max_samples == 1000 and lim.max_points == 10**8
    assert resolve(max_memory="1G", environ={"JAXCTCR_MAX_MEMORY": "2G"}).max_memory == 2**30


# --------------------------------------------------------------------------------------------
# the CLI never shows a traceback: user errors in one line (2), internal errors with a details file
# --------------------------------------------------------------------------------------------

def _package_exception_classes():
    import importlib
    import inspect
    import pkgutil

    classes = {}
    for mod in pkgutil.iter_modules(jaxctcr.__path__):
        try:
            m = importlib.import_module(f"jaxctcr.{mod.name}")
        except Exception:
            continue
        for _, obj in inspect.getmembers(m, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__.startswith("jaxctcr"):
                classes[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [classes[k] for k in sorted(classes)]


@pytest.mark.parametrize("cls", _package_exception_classes(), ids=lambda c: c.__qualname__)
def test_every_package_exception_is_one_line(cls, capsys, monkeypatch, tmp_path):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    try:
        exc = cls("boom: something specific\nsecond line")
    except TypeError:
        exc = cls.__new__(cls)
        Exception.__init__(exc, "boom: something specific\nsecond line")

    def raiser(spec):
        raise exc

    import jaxctcr._examples.catalog as catalog

    monkeypatch.setattr(catalog, "load_system", raiser)
    rc, _, err = run_cli(capsys, "roots", "cart-pendulum", "--tau", "0.1", "0.1")
    line = one_line(err)
    assert "boom: something specific" in line and "second line" in line
    assert rc in (1, 2, 3)
    if rc == 1:                                           # internal: says so, and where the details are
        assert "internal error" in line
        path = line.rsplit(" in ", 1)[1]
        assert os.path.dirname(path) == str(tmp_path) and "Traceback" in open(path).read()


def test_internal_error_writes_the_details(capsys, monkeypatch, tmp_path):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    def raiser(spec):
        return 1 / 0

    import jaxctcr._examples.catalog as catalog

    monkeypatch.setattr(catalog, "load_system", raiser)
    rc, _, err = run_cli(capsys, "roots", "cart-pendulum", "--tau", "0.1", "0.1")
    line = one_line(err)
    assert rc == 1 and "internal error (ZeroDivisionError" in line
    files = list(tmp_path.glob("jaxctcr-error-*.txt"))
    assert len(files) == 1 and str(files[0]) in line
    text = files[0].read_text()
    assert "Traceback" in text and "ZeroDivisionError" in text and "roots cart-pendulum" in text


def test_usage_errors_are_one_line(capsys):
    for argv in (["map"], ["roots", "cart-pendulum", "--tau", "x", "0.1"], ["nope"], ["map", "--bogus"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
        one_line(capsys.readouterr().err)


def test_command_contexts_live_for_one_command(tmp_path, capsys):
    """The output locks a command holds ride on a context variable main() sets and resets (not on
    the argparse namespace): a lock entered through cli.common._hold is released when the command ends,
    also when it ends in an error."""
    import contextlib

    from jaxctcr import cli
    from jaxctcr.cli import common
    from jaxctcr._core.files import output_lock

    target = tmp_path / "r.h5"
    with contextlib.ExitStack() as stack:
        token = common._COMMAND_CONTEXTS.set(stack)
        try:
            common._hold(output_lock(target, "map"))
            assert (tmp_path / "r.h5.lock").exists()
        finally:
            common._COMMAND_CONTEXTS.reset(token)
    assert not (tmp_path / "r.h5.lock").exists()
    rc = cli.main(["map", str(tmp_path / "missing.json"), "--tau1", "0:0.1:3", "--tau2", "0:0.1:3",
                   "--out", str(target)])
    assert rc == 2 and "missing.json" in capsys.readouterr().err
    assert common._COMMAND_CONTEXTS.get() is None and not (tmp_path / "r.h5.lock").exists()
