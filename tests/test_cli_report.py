"""What the command line prints: the unknown count always, delays in seconds to meaningful digits,
crossing frequencies without rounding noise, and maps that know the loop's inherent delays."""

import dataclasses
import json

import h5py
import numpy as np

import jaxctcr
from jaxctcr._roots import rightmost as R
from jaxctcr.cli import main
from jaxctcr.cli.common import _delays, _number

GRID = ["--tau1", "0:0.05:6", "--tau2", "0:0.04:5"]


def _run(capsys, *argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_formatters():
    assert _delays([0.026000000000000002, 0.0]) == "(0.026, 0) s"
    assert _delays([0.1 + 0.2, -0.0]) == "(0.3, 0) s"
    assert _delays([0.0123456789]) == "(0.0123457) s"
    assert _number(-6.25044e-10, 1e-9 * 181.6) == "0" and _number(3.951377, 1e-7) == "3.95138"
    assert _number(-6.25044e-10) == "-6.25044e-10"            # no tolerance: nothing is rounded away


def test_roots_always_prints_the_unknown_count(capsys, monkeypatch):
    rc, out, _ = _run(capsys, "roots", "cart-pendulum", "--tau", "0.026", "0", "--tau", "0.1", "0.1")
    assert rc == 0
    lines = out.strip().splitlines()
    assert lines[0].startswith("tau = (0.026, 0) s   NU = 0") and lines[-1] == "unknown points: 0"
    rc, js, _ = _run(capsys, "roots", "cart-pendulum", "--tau", "0.026", "0", "--tau", "0.1", "0.1", "--json")
    assert sum(not o["verified"] for o in json.loads(js)) == 0

    def failing(qp_np, taus, sigma, **kw):                  # no certificate can pass: every point unknown
        return np.full(np.asarray(taus).shape[0], -1, dtype=np.int64), 0

    monkeypatch.setattr(R, "_walk_counts", failing)
    rc, out, err = _run(capsys, "roots", "cart-pendulum", "--tau", "0.007", "0.007", "--order", "64")
    assert rc == 0 and out.strip().splitlines()[-1] == "unknown points: 1 (line: 1)"
    assert "1 of 1 points could not be certified" in err


def test_map_knows_the_rig_inherent_delays(tmp_path, capsys):
    out = tmp_path / "m.h5"
    rc, text, _ = _run(capsys, "map", "cart-pendulum", *GRID, "--out", out, "--no-regions", "--json")
    assert rc == 0
    info = json.loads(text.strip().splitlines()[-1])
    assert info["inherent"] == [0.007, 0.007]
    best = info["best"]["tau"]
    assert best[0] >= 0.007 and best[1] >= 0.007
    # the reference: the reachable points of the file, by numpy
    dmap = jaxctcr.read_map(out)
    reach = (dmap.tau1[:, None] >= 0.007) & (dmap.tau2[None, :] >= 0.007)
    re = np.where(reach, dmap.rightmost.real, np.nan)
    i, j = np.unravel_index(np.nanargmin(re), re.shape)
    assert best == [dmap.tau1[i], dmap.tau2[j]]
    assert info["best"]["rightmost"]["re"] == re[i, j]
    with h5py.File(out) as fh:
        assert json.loads(fh.attrs["inherent"]) == [0.007, 0.007]
        assert "rightmost_re" in fh and "gamma" in fh                 # the datasets stay
    # the whole grid's best lies below the inherent delays (so the restriction matters here)
    tau_all, _ = dmap.best()
    assert min(tau_all) < 0.007
    # --inherent 0 0: the whole grid; the text names the reachable best in seconds
    out2 = tmp_path / "m2.h5"
    rc, text, _ = _run(capsys, "map", "cart-pendulum", *GRID, "--out", out2, "--no-regions", "--inherent", "0", "0",
                       "--json")
    info2 = json.loads(text.strip().splitlines()[-1])
    assert info2["best"]["tau"] == [float(v) for v in tau_all] and info2["inherent"] == [0.0, 0.0]
    out3 = tmp_path / "m3.h5"
    rc, text, _ = _run(capsys, "map", "cart-pendulum", *GRID, "--out", out3, "--no-regions")
    lines = text.strip().splitlines()
    assert f"at tau = {_delays(best)} reachable with the inherent delays (0.007, 0.007) s" in lines[0]
    assert lines[-1] == "unknown points: 0"
    # `jaxctcr info` shows the attribute as the file holds it (text and JSON); a file without it, none
    rc, text, _ = _run(capsys, "info", out)
    assert rc == 0 and "  inherent: [0.007, 0.007]" in text.splitlines()
    rc, text, _ = _run(capsys, "info", out2, "--json")
    assert json.loads(text)["inherent"] == [0.0, 0.0]
    with h5py.File(out3, "a") as fh:
        del fh.attrs["inherent"]
    rc, text, _ = _run(capsys, "info", out3, "--json")
    assert rc == 0 and "inherent" not in json.loads(text)
    for bad in ("[0.007]", "[0.007, -1]", "[0.007, true]", "[1e400, 0]", "{\"T1\": 0}"):
        with h5py.File(out3, "a") as fh:
            fh.attrs["inherent"] = bad
        rc, _, err = _run(capsys, "info", out3)
        assert rc == 2 and "attribute 'inherent'" in err and "Traceback" not in err, (bad, err)


def test_map_of_other_systems_has_no_inherent_delays_unless_given(tmp_path, capsys):
    sysfile = tmp_path / "s.json"
    sysfile.write_text(json.dumps({"kind": "state-space", "A0": [[-1.0]], "delayed": [[[-0.3]], [[-0.2]]]}))
    out = tmp_path / "m.h5"
    rc, text, _ = _run(capsys, "map", sysfile, "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--out", out, "--json")
    info = json.loads(text.strip().splitlines()[-1])
    assert rc == 0 and "inherent" not in info
    with h5py.File(out) as fh:
        assert "inherent" not in fh.attrs
    rc, _, err = _run(capsys, "map", sysfile, "--tau1", "0:0.1:3", "--tau2", "0:0.1:3", "--out", tmp_path / "n.h5",
                      "--inherent", "-0.1", "0")
    assert rc == 2 and "--inherent" in err and "Traceback" not in err


def test_curves_prints_rounding_noise_of_the_crossing_set_as_zero(capsys, monkeypatch):
    import jaxctcr._ctcr.curves as curves

    real = curves.crossing_curves

    def noisy(*a, **kw):                 # a band starting at the sweep's rounding of omega = 0
        res = real(*a, **kw)
        bands = np.array(res.crossing_frequencies, dtype=np.float64)
        bands[0, 0] = -6.25044e-10
        return dataclasses.replace(res, crossing_frequencies=bands)

    monkeypatch.setattr(curves, "crossing_curves", noisy)
    rc, out, _ = _run(capsys, "curves", "cart-pendulum", "--window", "0:0.1", "0:0.1")
    assert rc == 0 and "crossing set (rad/s): [0, 181.621]" in out
    # the curves' ends in seconds, as the window was given
    monkeypatch.undo()
    rc, js, _ = _run(capsys, "curves", "cart-pendulum", "--window", "0:0.1", "0:0.1", "--json")
    c0 = json.loads(js)["curves"][0]
    rc, out, _ = _run(capsys, "curves", "cart-pendulum", "--window", "0:0.1", "0:0.1")
    first = f"{_delays([c0['tau1'][0], c0['tau2'][0]])} -> {_delays([c0['tau1'][-1], c0['tau2'][-1]])}"
    assert f"  curve 0: {len(c0['omega'])} points" in out and first in out


def test_api_default_mode_is_the_cli_default():
    import inspect

    assert inspect.signature(jaxctcr.dominant_map).parameters["mode"].default == "auto"
    mode = "robust"                        # 4 points: auto runs the robust path
    rig = jaxctcr.cart_pendulum()
    d = jaxctcr.dominant_map(rig, [0.0, 0.02], [0.0, 0.02], progress=False)
    assert d.settings["requested_mode"] == "auto" and d.settings["mode"] == mode
    ref = jaxctcr.dominant_map(rig, [0.0, 0.02], [0.0, 0.02], mode=mode, progress=False)
    np.testing.assert_array_equal(d.rightmost, ref.rightmost)


def test_a_reader_that_closes_early_ends_the_program_quietly():
    """``jaxctcr curves ... --json | head -c 200``: no traceback, no message, the shell's status for
    a closed pipe (141); the bytes read are the start of the very JSON the verb prints."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "jaxctcr.cli", "curves", "cart-pendulum", "--window", "0:0.18", "0:0.17", "--json"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    head = p.stdout.read(200)                  # a reader that wants 200 bytes of megabytes, then closes
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 141, err
    assert head.startswith(b'{"crossing_frequencies": [[3.95138')       # the rig's set starts at 3.95138 rad/s
    assert "Traceback" not in err and "Broken pipe" not in err and "Exception ignored" not in err, err


def test_a_broken_pipe_elsewhere_is_an_error(capsys, monkeypatch):
    """Only stdout's reader going away is quiet: a broken pipe of anything else (the rig's socket)
    is reported like any other OSError."""
    from jaxctcr.cli import curves

    def broken(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(curves, "_run_curves", broken)         # (the parser is built at each main())
    rc, _, err = _run(capsys, "curves", "cart-pendulum", "--window", "0:0.18", "0:0.17")
    assert rc == 2 and "error: [Errno 32] Broken pipe" in err
