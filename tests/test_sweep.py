"""Resumable sweeps (kill mid-way, resume to the same result), corrupt checkpoints, jaxctcr info."""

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

GRID = ["--tau1", "0:0.18:40", "--tau2", "0:0.17:12", "--tile-rows", "2"]


def _run_and_kill(out, after_tiles=3, timeout=240):
    cmd = [sys.executable, "-m", "jaxctcr.cli", "map", "cart-pendulum", *GRID, "--out", str(out)]
    env = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    t0 = time.time()
    try:
        for line in proc.stderr:
            if line.startswith(f"tile {after_tiles}/"):
                proc.send_signal(signal.SIGKILL)
                break
            assert time.time() - t0 < timeout
    finally:
        proc.wait(timeout=60)
    return proc.returncode


@pytest.mark.slow                   # a killed subprocess and its resume (~14 s); `make test` runs it
def test_killed_map_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    out = tmp_path / "m.h5"
    rc = _run_and_kill(out)
    assert rc == -signal.SIGKILL
    part = tmp_path / "m.h5.partial"
    assert part.exists() and not out.exists()      # the final name only ever holds a complete file
    info = jaxctcr.describe_file(part)
    done = info["checkpoint"]["tiles_done"]
    assert 3 <= done < info["checkpoint"]["tiles"] == 20
    # resume: only the missing tiles are computed
    assert cli.main(["map", "cart-pendulum", *GRID, "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert err.count("done") == 20 - done
    assert out.exists() and not part.exists()
    ref_path = tmp_path / "ref.h5"
    assert cli.main(["map", "cart-pendulum", *GRID, "--out", str(ref_path)]) == 0
    a, b = jaxctcr.read_map(out), jaxctcr.read_map(ref_path)
    np.testing.assert_array_equal(a.rightmost, b.rightmost)
    np.testing.assert_array_equal(a.verified, b.verified)
    with h5py.File(out) as fh:
        assert "tile_done" not in fh and fh.attrs["complete"] == 1


def test_corrupt_checkpoint_is_reported_not_overwritten(tmp_path, capsys):
    out = tmp_path / "m.h5"
    part = tmp_path / "m.h5.partial"
    part.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)
    assert cli.main(["map", "cart-pendulum", *GRID, "--out", str(out), "--resume"]) == 2
    assert "not readable" in capsys.readouterr().err
    assert part.read_bytes().startswith(b"\x89HDF") and not out.exists()


def test_checkpoint_of_another_grid_is_refused(tmp_path, capsys):
    out = tmp_path / "m.h5"
    jaxctcr._maps.sweep._create_partial(str(out) + ".partial", jaxctcr.cart_pendulum(), np.linspace(0, 0.1, 3),
                                   np.linspace(0, 0.1, 3), (1, 2), {}, "other", 2).close()
    assert cli.main(["map", "cart-pendulum", *GRID, "--out", str(out), "--resume"]) == 2
    assert "different system, grid" in capsys.readouterr().err


def test_info_on_map_and_checkpoint_and_foreign(tmp_path, capsys):
    out = tmp_path / "m.h5"
    assert cli.main(["map", "cart-pendulum", "--tau1", "0:0.06:4", "--tau2", "0:0.06:3",
                     "--out", str(out)]) == 0
    capsys.readouterr()
    assert cli.main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    dmap = jaxctcr.read_map(out)
    assert info["kind"] == "map" and info["grid"]["tau1"] == [0.0, 0.06, 4]
    assert info["stable_fraction"] == pytest.approx(float(np.mean(dmap.rightmost.real < 0)))
    tau, root = dmap.best()
    assert info["best"]["tau"] == pytest.approx(list(tau))
    assert info["best"]["rightmost"]["re"] == pytest.approx(root.real)
    assert info["system"] == {"kind": "state-space", "states": 4, "delays": 2}
    assert cli.main(["info", str(out)]) == 0
    assert "stable_fraction" in capsys.readouterr().out
    foreign = tmp_path / "f.h5"
    with h5py.File(foreign, "w") as fh:
        fh["x"] = 1
    assert cli.main(["info", str(foreign)]) == 2
    assert "not a jaxctcr result file" in capsys.readouterr().err
    junk = tmp_path / "junk.h5"
    junk.write_text("hello")
    assert cli.main(["info", str(junk)]) == 2
    assert "not a readable HDF5" in capsys.readouterr().err


def test_info_on_a_simulation_file(tmp_path, capsys):
    out = tmp_path / "sim.h5"
    assert cli.main(["simulate", "cart-pendulum", "--tau", "0.054", "0.048", "--duration", "2",
                     "--linear", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert cli.main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "simulation"
    assert info["tau"] == [0.054, 0.048]
    assert info["summary"]["max_abs_theta_rad"] == pytest.approx(summary["max_abs_theta_rad"])
    assert info["duration"] == pytest.approx(2.0, abs=2e-3)
