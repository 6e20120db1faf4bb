"""Files the tool reads back are untrusted: checkpoints, maps for info / push --map, key files and
log segments (links, dtypes, shapes, attributes, integrity, special files)."""

import hashlib
import json
import os
import signal
import threading

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli
from jaxctcr._maps import sweep as _sweep
from jaxctcr import hw as H
from jaxctcr.hw.protocol import load_key

G1, G2 = np.linspace(0.0, 0.06, 4), np.linspace(0.0, 0.05, 3)
N_TILES = 4


class Stop(Exception):
    pass


def _partial(out, after=2):
    """A checkpoint of the cart-pendulum with ``after`` of its 4 tiles done (a crash leaves it so)."""
    def stop(done, total):
        if done == after:
            raise Stop

    with pytest.raises(Stop):
        jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), G1, G2, out, tile_rows=1, on_tile=stop, mode="robust")
    return str(out) + ".partial"


def _resume(out, **kw):
    return jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), G1, G2, out, tile_rows=1, resume=True, mode="robust",
                                 **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    return jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), G1, G2, out, tile_rows=1, mode="robust", regions=False), out


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A pristine 2-of-4 checkpoint: copy it for each test (``fresh``)."""
    d = tmp_path_factory.mktemp("cp")
    return _partial(d / "m.h5")


@pytest.fixture
def fresh(checkpoint, tmp_path):
    out = tmp_path / "m.h5"
    part = str(out) + ".partial"
    with open(checkpoint, "rb") as src, open(part, "wb") as dst:
        dst.write(src.read())
    return out, part


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _replace(fh, name, data):
    del fh[name]
    fh.create_dataset(name, data=data)


# ------------------------------------------------------------------------------------------------
# checkpoints: links, dtypes, shapes
# ------------------------------------------------------------------------------------------------

def test_external_link_in_a_checkpoint_is_refused_and_the_target_untouched(fresh, reference, tmp_path, capsys):
    out, part = fresh
    victim = tmp_path / "victim.h5"
    with open(reference[1], "rb") as src, open(victim, "wb") as dst:
        dst.write(src.read())
    before = _sha(victim)
    with h5py.File(part, "r+") as fh:
        del fh["rightmost_re"]
        fh["rightmost_re"] = h5py.ExternalLink(str(victim), "rightmost_re")
    with pytest.raises(_sweep.PartialFileError, match=r"external link.*--restart"):
        _resume(out)
    assert _sha(victim) == before
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.05:3", "--tile-rows", "1",
                   "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert rc == 2 and "external link" in err and "Traceback" not in err
    assert _sha(victim) == before
    # info refuses it too, in one line
    with pytest.raises(jaxctcr.ResultFileError, match="external link"):
        jaxctcr.describe_file(part)


@pytest.mark.parametrize("target", ["/loop", "/nowhere"])
def test_soft_link_loops_and_broken_links_are_refused(fresh, target):
    out, part = fresh
    with h5py.File(part, "r+") as fh:
        fh["loop"] = h5py.SoftLink(target)
    with pytest.raises(_sweep.PartialFileError, match="soft link"):
        _resume(out)
    with pytest.raises(jaxctcr.ResultFileError, match="soft link"):
        jaxctcr.describe_file(part)


@pytest.mark.parametrize("dtype", [np.int8, np.float32])
def test_checkpoint_of_another_dtype_is_refused_not_truncated(fresh, dtype):
    out, part = fresh
    with h5py.File(part, "r+") as fh:
        _replace(fh, "rightmost_re", np.nan_to_num(fh["rightmost_re"][()]).astype(dtype))
    with pytest.raises(_sweep.PartialFileError, match=r"'rightmost_re' has dtype (int8|float32).*--restart"):
        _resume(out)
    assert not out.exists()


@pytest.mark.parametrize("edit", ["digest", "datasets", "result", "done"])
def test_checkpoint_of_wrong_shapes_is_a_clear_error(fresh, edit):
    out, part = fresh
    with h5py.File(part, "r+") as fh:
        if edit == "digest":
            _replace(fh, "tile_digest", np.zeros((N_TILES, 16), np.uint8))
        elif edit == "datasets":
            fh.attrs["tile_datasets"] = json.dumps(["rightmost_re"])
        elif edit == "result":
            _replace(fh, "gamma", np.zeros((3, 3)))
        else:
            _replace(fh, "tile_done", np.ones((N_TILES, 2), np.uint8))
    with pytest.raises(_sweep.PartialFileError, match="--restart"):
        _resume(out)


# ------------------------------------------------------------------------------------------------
# integrity: what the digests cover
# ------------------------------------------------------------------------------------------------

def _settings_of(path):
    with h5py.File(path) as fh:
        return json.loads(fh.attrs["settings"])


def test_edited_tile_settings_are_recomputed(fresh, reference):
    out, part = fresh
    with h5py.File(part, "r+") as fh:
        s = json.loads(bytes(fh["tile_settings"][0]).rstrip(b"\0"))
        assert s["mode"] == "robust"
        s["mode"] = "fast"
        fh["tile_settings"][0] = json.dumps(s).encode()
        fh["tile_settings"][1] = b"{not json"
    with pytest.warns(_sweep.CheckpointWarning, match=r"2 tile\(s\).*tile 0 .*1 "):
        dmap = _resume(out)
    assert _settings_of(out)["mode"] == "robust" == dmap.settings["mode"]
    np.testing.assert_array_equal(dmap.rightmost, reference[0].rightmost)


def test_tile_marked_done_but_never_written_is_recomputed_even_with_its_digest(fresh, reference):
    out, part = fresh
    with h5py.File(part, "r+") as fh:                  # tile 3 never written; its digest forged to match
        names = json.loads(fh.attrs["tile_datasets"])
        rows = slice(3, 4)
        arrays = {n: fh[n][rows, :] for n in names}
        settings = b'{"mode": "robust"}'
        fh["tile_settings"][3] = settings
        fh["tile_digest"][3] = np.frombuffer(_sweep._digest(3, rows, arrays, settings), np.uint8)
        fh["tile_done"][3] = 1
    with pytest.warns(_sweep.CheckpointWarning, match="tile 3"):
        dmap = _resume(out)
    assert np.isfinite(dmap.rightmost.real).all()
    np.testing.assert_array_equal(dmap.rightmost, reference[0].rightmost)


def test_edited_header_attributes_are_refused(fresh):
    out, part = fresh
    with h5py.File(part, "r+") as fh:
        fh.attrs["fixed"] = json.dumps({"1": 0.5})
    with pytest.raises(_sweep.PartialFileError, match="fixed"):
        _resume(out)


# ------------------------------------------------------------------------------------------------
# info and push --map believe nothing
# ------------------------------------------------------------------------------------------------

@pytest.fixture
def mapfile(reference, tmp_path):
    p = tmp_path / "map.h5"
    with open(reference[1], "rb") as src, open(p, "wb") as dst:
        dst.write(src.read())
    return p


def test_info_checks_shapes_against_the_grid(mapfile):
    with h5py.File(mapfile, "r+") as fh:
        fh.create_dataset("stable", data=np.ones((3, 3), bool))
    with pytest.raises(jaxctcr.ResultFileError, match=r"'stable' has shape \(3, 3\), expected \(4, 3\)"):
        jaxctcr.describe_file(mapfile)


DEEP = "[" * 5000 + "]" * 5000
ATTRS = [("settings", DEEP), ("settings", '{"a": ' * 40 + "1" + "}" * 40), ("fixed", DEEP),
         ("system", DEEP), ("system", "[1, 2]"), ("axes", np.asarray([1, 7])), ("axes", np.asarray([1])),
         ("axes", np.asarray([2, 2])), ("complete", np.zeros(0, np.int64)), ("complete", 5),
         ("fixed", '{"1": 0.1}'), ("fixed", '{"a": 1, "a": 2}'), ("settings", "[1]"), ("kind", np.arange(3)),
         ("system", np.arange(3)), ("fixed", b"\xff\xfe")]


@pytest.mark.parametrize("name,value", ATTRS, ids=[f"{n}-{i}" for i, (n, _) in enumerate(ATTRS)])
def test_crafted_attributes_are_clear_errors(mapfile, name, value, capsys):
    with h5py.File(mapfile, "r+") as fh:
        fh.attrs[name] = value
    with pytest.raises(jaxctcr.ResultFileError):
        jaxctcr.describe_file(mapfile)
    for read, error in ((jaxctcr.read_map, jaxctcr.ResultFileError), (H.check_map_file, H.MapFileError)):
        try:                                           # what a reader needs is checked; nothing crashes
            read(mapfile)
        except error:
            pass
    assert cli.main(["info", str(mapfile)]) == 2
    err = capsys.readouterr().err
    assert "internal error" not in err and len(err.strip().splitlines()) == 1


def test_push_map_needs_kind_map(mapfile):
    assert H.check_map_file(mapfile)["system"].n_delays == 2
    with h5py.File(mapfile, "r+") as fh:
        del fh.attrs["kind"]
    with pytest.raises(H.MapFileError, match="no 'kind' attribute"):
        H.check_map_file(mapfile)


# ------------------------------------------------------------------------------------------------
# special files
# ------------------------------------------------------------------------------------------------

def _no_hang(fn, seconds=20):
    """Run ``fn``; fail (instead of hanging the suite) if it blocks."""
    box = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), "blocked on a special file"
    return box


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX FIFOs")
def test_fifo_result_and_key_files_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    box = _no_hang(lambda: jaxctcr.describe_file(fifo))
    assert isinstance(box.get("error"), jaxctcr.ResultFileError) and "FIFO" in str(box["error"])
    box = _no_hang(lambda: load_key(str(fifo)))
    assert isinstance(box.get("error"), ValueError) and "FIFO" in str(box["error"])
    box = _no_hang(lambda: H.check_map_file(fifo))
    assert isinstance(box.get("error"), H.MapFileError)


def test_device_and_oversized_keys_are_refused_not_cut(tmp_path):
    if os.path.exists("/dev/zero"):
        with pytest.raises(ValueError, match="character device"):
            load_key("/dev/zero")
    big = tmp_path / "big.key"
    big.write_bytes(os.urandom(32) * 2049)             # just past 64 KiB
    with pytest.raises(ValueError, match="refused rather than cut"):
        load_key(str(big))
    ok = tmp_path / "ok.key"
    ok.write_bytes(b"k" * 65536)                       # exactly 64 KiB: taken whole
    assert load_key(str(ok)) == b"k" * 65536


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_log_segment_that_is_or_links_to_dev_zero_is_refused(tmp_path):
    from hw._audit import LogVerifyError, verify_log

    log = tmp_path / "rig.log"
    os.symlink("/dev/zero", log)
    box = _no_hang(lambda: verify_log(log))
    assert isinstance(box.get("error"), LogVerifyError) and "device" in str(box["error"])
    os.remove(log)
    log.write_text("")
    os.symlink("/dev/zero", str(log) + ".1")           # an old segment
    box = _no_hang(lambda: verify_log(log))
    assert "error" in box and isinstance(box["error"], (LogVerifyError, ValueError)), box
    signal.getsignal(signal.SIGINT)                    # the test process is still alive and well


# ------------------------------------------------------------------------------------------------
# stages sized up front, a refused run leaves nothing
# ------------------------------------------------------------------------------------------------

QP_HUGE = {"kind": "quasi-polynomial", "terms": [{"coeffs": [1.0, 2.0], "exponents": [0, 0]},
                                                 {"coeffs": [0.5], "exponents": [1000000, 0]},
                                                 {"coeffs": [0.3], "exponents": [0, 1]}]}


def test_regions_stage_of_a_huge_exponent_is_refused_at_once(tmp_path, capsys):
    import time

    from jaxctcr._core.limits import regions_estimate

    sysfile = tmp_path / "qp.json"
    sysfile.write_text(json.dumps(QP_HUGE))
    out = tmp_path / "m.h5"
    t0 = time.perf_counter()
    rc = cli.main(["map", str(sysfile), "--tau1", "0:0.001:5", "--tau2", "0:0.1:5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "CTCR regions stage" in err and "--max-memory" in err and "--no-regions" in err
    assert time.perf_counter() - t0 < 30
    assert not out.exists() and not os.path.exists(str(out) + ".partial")
    # the estimate: the seed sweep's (D1 + 1)(D2 + 1) complex coefficients per point, at least
    assert regions_estimate((10**6, 1)) >= 256 * 256 * 16 * (10**6 + 1) * 2
    # a small system's regions fit in a small limit (nothing that worked before is refused)
    assert regions_estimate((4, 4)) < 2**30


@pytest.mark.parametrize("value", ["-1", "0", "1.5", "many"])
def test_max_expansion_states_is_validated_before_anything_runs(tmp_path, monkeypatch, capsys, value):
    monkeypatch.setenv("JAXCTCR_MAX_EXPANSION_STATES", value)
    out = tmp_path / "m.h5"
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.05:3", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "JAXCTCR_MAX_EXPANSION_STATES" in err and "positive integer" in err
    assert not os.path.exists(str(out) + ".partial")


def test_a_run_refused_in_its_first_tile_leaves_no_checkpoint(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise jaxctcr.JaxctcrError("refused")

    monkeypatch.setattr(_sweep, "dominant_map", refuse)
    out = tmp_path / "m.h5"
    with pytest.raises(jaxctcr.JaxctcrError, match="refused"):
        jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), G1, G2, out, tile_rows=1, mode="robust")
    assert not os.path.exists(str(out) + ".partial")


# ------------------------------------------------------------------------------------------------
# a full disk
# ------------------------------------------------------------------------------------------------

def _enospc_for(monkeypatch, suffix):
    """os.write raises ENOSPC for files whose name ends in ``suffix`` (Linux: /proc/self/fd)."""
    import errno

    real = os.write

    def write(fd, data):
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if name.endswith(suffix):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(os, "write", write)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="Linux")
def test_disk_full_at_the_final_write_keeps_the_tiles_and_resume_finishes(tmp_path, monkeypatch, capsys, reference):
    out = tmp_path / "m.h5"
    _enospc_for(monkeypatch, ".tmp")
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.05:3", "--tile-rows", "1",
                   "--mode", "robust", "--no-regions", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "disk is full" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob("m.h5.*.tmp"))
    info = jaxctcr.describe_file(str(out) + ".partial")
    assert info["checkpoint"]["tiles_done"] == N_TILES and info["checkpoint"]["corrupt_tiles"] == []
    monkeypatch.undo()
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.05:3", "--tile-rows", "1",
                   "--mode", "robust", "--no-regions", "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert rc == 0 and "tile " not in err                 # nothing recomputed
    np.testing.assert_array_equal(jaxctcr.read_map(out).rightmost, reference[0].rightmost)


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="Linux")
def test_disk_full_at_the_checkpoint_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "m.h5"
    _enospc_for(monkeypatch, ".partial")
    with pytest.raises(jaxctcr.ResultFileError, match="disk is full"):
        jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), G1, G2, out, tile_rows=1, mode="robust")
    assert not os.path.exists(str(out) + ".partial") and not out.exists()


def test_disk_space_is_checked_before_starting(tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**6, 10**6 - 1000, 1000))
    out = tmp_path / "m.h5"
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.05:3", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "of disk" in err and "free" in err
    assert not os.path.exists(str(out) + ".partial")


# ------------------------------------------------------------------------------------------------
# inputs never silently changed; results immutable; no state leaks between calls
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("taus", [np.array([[0.05 + 0.01j, 0.04]]), np.array([[True, False]]), [[0.05, True]],
                                  [[0.05, 1j]], np.array([[np.nan, 0.04]])])
def test_delays_must_be_real_finite_numbers(taus):
    with pytest.raises(ValueError):
        jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(), taus)


def test_complex_or_boolean_grids_are_refused():
    with pytest.raises(ValueError, match="complex"):
        jaxctcr.dominant_map(jaxctcr.cart_pendulum(), G1 + 0.001j, G2, mode="robust")
    with pytest.raises(ValueError, match="boolean"):
        jaxctcr.dominant_map(jaxctcr.cart_pendulum(), np.array([True, False]), G2, mode="robust")


def test_result_arrays_are_read_only_and_float32_delays_leak_nothing(reference):
    import copy

    s = jaxctcr.cart_pendulum()
    tau = np.array([[0.054, 0.048]])
    r32 = jaxctcr.rightmost_roots(s, tau.astype(np.float32))
    r64 = jaxctcr.rightmost_roots(copy.deepcopy(s), tau)
    again = jaxctcr.rightmost_roots(jaxctcr.system_from_json(s.to_json()), tau)
    np.testing.assert_array_equal(r64.roots, again.roots)
    # float32 delays are widened exactly: the same as their float64 values
    np.testing.assert_allclose(r32.rightmost, jaxctcr.rightmost_roots(s, tau.astype(np.float32).astype(
        np.float64)).rightmost, rtol=0, atol=1e-12)
    for arr in (r64.roots, r64.verified, r64.nu, reference[0].rightmost, reference[0].verified,
                reference[0].nu_spectral, reference[0].diagnosis):
        with pytest.raises(ValueError, match="read-only"):
            arr[...] = arr
    caller = np.array(G1)
    dmap = jaxctcr.DominantMap(system=s, tau1=caller, tau2=G2, rightmost=reference[0].rightmost,
                               nu_spectral=reference[0].nu_spectral, verified=reference[0].verified,
                               order=reference[0].order)
    caller[0] = 1.0                                   # the caller's array stays its own and writable
    assert not dmap.tau1.flags.writeable


def test_map_of_a_system_with_a_delay_free_root_on_the_imaginary_axis(tmp_path, capsys):
    sysfile = tmp_path / "imag.json"
    sysfile.write_text(json.dumps({"kind": "state-space", "A0": [[0, 1], [-2, 0]],
                                   "delayed": [[[0, 0], [-1, -0.5]], [[0, 0], [1, 0.5]]]}))
    out = tmp_path / "m.h5"
    args = ["map", str(sysfile), "--tau1", "0:0.5:3", "--tau2", "0:0.5:2", "--mode", "robust", "--out", str(out)]
    rc = cli.main(args)
    err = capsys.readouterr().err
    assert rc == 0 and "imaginary axis" in err and "internal error" not in err
    dmap = jaxctcr.read_map(out)
    # at zero delay the system is x' = [[0, 1], [-2, 0]] x: roots +-i sqrt(2), on the axis, so NU is
    # not proven either way there: the point is unknown (on-axis) and keeps the root as its estimate
    assert not dmap.verified[0, 0] and str(dmap.diagnosis[0, 0]).startswith("on-axis")
    assert abs(dmap.estimate[0, 0] - 1j * np.sqrt(2)) < 1e-8
    ref = jaxctcr.rightmost_roots(jaxctcr.load_system(str(sysfile)), np.array([[0.5, 0.5]]))
    np.testing.assert_allclose(dmap.rightmost[-1, -1], ref.rightmost[0], rtol=1e-10)
