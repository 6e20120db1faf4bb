"""dominant_map, its HDF5 file and the CLI verbs roots / map."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli


@pytest.fixture(scope="module")
def small_map(rig):
    return jaxctcr.dominant_map(rig, np.linspace(0, 0.18, 7), np.linspace(0, 0.17, 6), progress=False)


def test_dominant_map_matches_pointwise_roots(rig, small_map):
    pts = np.stack(np.meshgrid(small_map.tau1, small_map.tau2, indexing="ij"), -1)
    ref = jaxctcr.rightmost_roots(rig, pts).roots[..., 0]
    np.testing.assert_allclose(small_map.rightmost, ref, rtol=1e-12)
    re = ref.real
    gamma = np.where(re < 0, -1 / re, np.inf)
    np.testing.assert_array_equal(small_map.gamma, gamma)
    assert small_map.verified.all()
    # axis 0 runs along tau1
    i, j = 3, 1
    single = jaxctcr.rightmost_roots(rig, [small_map.tau1[i], small_map.tau2[j]]).roots[0]
    assert abs(small_map.rightmost[i, j] - single) < 1e-12


def test_map_roundtrip(tmp_path, small_map):
    path = tmp_path / "m.h5"
    jaxctcr.write_map(path, small_map)
    back = jaxctcr.read_map(path)
    np.testing.assert_array_equal(back.rightmost, small_map.rightmost)
    np.testing.assert_array_equal(back.tau1, small_map.tau1)
    with h5py.File(path) as fh:
        assert fh["gamma"].shape == (7, 6)
        assert json.loads(fh.attrs["system"])["kind"] == "state-space"
        assert "jaxctcr_version" in fh.attrs
        assert np.all(fh["rightmost_im"][()] >= 0)
        # the root values are stored as they are (gzip gains 1.3-1.5x on them at ~100 MB/s), the
        # rest deflated; both kinds read back exactly (the roundtrip above)
        from jaxctcr._maps.io import H5_UNCOMPRESSED
        assert H5_UNCOMPRESSED == {"rightmost_re", "rightmost_im", "estimate_re", "estimate_im"}
        for name in fh:
            if isinstance(fh[name], h5py.Dataset) and fh[name].ndim == 2:
                assert fh[name].compression == (None if name in H5_UNCOMPRESSED else "gzip"), name
    assert not list(tmp_path.glob("*.tmp"))


def test_three_delay_map_with_fix():
    rng = np.random.default_rng(0)
    sys_ = jaxctcr.DelaySystem(rng.normal(size=(2, 2)) - 2 * np.eye(2), 0.4 * rng.normal(size=(3, 2, 2)))
    dmap = jaxctcr.dominant_map(sys_, np.linspace(0, 1, 3), np.linspace(0, 1, 4), fix={2: 0.3})
    assert dmap.axes == (1, 3)
    ref = jaxctcr.rightmost_roots(sys_, [1.0, 0.3, 2 / 3]).roots[0]
    assert abs(dmap.rightmost[2, 2] - ref) < 1e-12
    with pytest.raises(ValueError, match="two free delays"):
        jaxctcr.dominant_map(sys_, [0.1], [0.1])
    with pytest.raises(ValueError, match="1..3"):
        jaxctcr.dominant_map(sys_, [0.1], [0.1], fix={4: 0.1})


def test_delay_axes_validates_as_the_grid_does_without_making_it():
    from jaxctcr._core.grid import delay_axes, delay_grid

    pts, axes = delay_grid(3, [0.1, 0.2], [0.3], fix={2: 0.05})
    assert delay_axes(3, [0.1, 0.2], [0.3], fix={2: 0.05}) == axes == (1, 3)
    assert pts.shape == (2, 1, 3) and np.all(pts[..., 1] == 0.05) and np.all(pts[:, 0, 2] == 0.3)
    for bad, match in [((3, [0.1], [0.1], None), "two free delays"), ((2, [], [0.1], None), "tau1 grid is empty"),
                       ((2, [0.1], [-0.1], None), "tau2"), ((2, [0.1], [np.nan], None), "tau2"),
                       ((3, [0.1], [0.1], {4: 0.1}), "1..3")]:
        for f in (delay_axes, delay_grid):
            with pytest.raises(ValueError, match=match):
                f(*bad[:3], fix=bad[3])


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="Linux: the failing write finds its file there")
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    import errno

    from jaxctcr._maps.io import DiskFullError, ResultFileError, atomic_h5

    out = tmp_path / "r.h5"
    with atomic_h5(out) as fh:                              # HDF5 writes through plain os calls
        fh.create_dataset("x", data=np.arange(10.0), compression="gzip")
    before = out.read_bytes()
    real = os.write
    for code, error in ((errno.EIO, ResultFileError), (errno.ENOSPC, DiskFullError)):
        def failing(fd, data, code=code):
            if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):
                raise OSError(code, os.strerror(code))
            return real(fd, data)

        monkeypatch.setattr(os, "write", failing)
        with pytest.raises(error, match="disk is full" if code == errno.ENOSPC else "cannot be written"):
            with atomic_h5(out) as fh:
                fh.create_dataset("x", data=np.zeros(10 ** 6))
        monkeypatch.undo()
        assert out.read_bytes() == before and not list(tmp_path.glob("*.tmp"))
    with h5py.File(out) as fh:
        np.testing.assert_array_equal(fh["x"][()], np.arange(10.0))


def test_plot_returns_handles(small_map):
    h = small_map.plot(points=[jaxctcr.T1], labels=["T1"])
    assert h["ax"].get_xlabel() == r"$\tau_1$ (ms)"
    assert h["colorbar"] is not None


def test_corrupt_and_foreign_files(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(jaxctcr.ResultFileError, match="not a readable HDF5"):
        jaxctcr.read_map(bad)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as fh:
        fh["x"] = [1, 2]
    with pytest.raises(jaxctcr.ResultFileError, match="not a jaxctcr result"):
        jaxctcr.read_map(foreign)


def test_cli_roots_json(capsys):
    assert cli.main(["roots", "cart-pendulum", "--tau", "0.007", "0.007", "--tau", "0.1", "0.1",
                     "--count", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [o["tau"] for o in out] == [[0.007, 0.007], [0.1, 0.1]]
    assert len(out[0]["roots"]) == 2 and all(r["im"] >= 0 for r in out[0]["roots"])
    assert out[0]["nu"] == 0 and out[1]["nu"] == 2
    assert out[0]["roots"][0]["re"] == pytest.approx(-2.757999863, abs=1e-8)


def test_cli_roots_errors(capsys, tmp_path):
    assert cli.main(["roots", "cart-pendulum", "--tau", "0.1"]) == 2
    assert "needs 2 delays" in capsys.readouterr().err
    assert cli.main(["roots", "cart-pendulum", "--tau", "-0.1", "0.1"]) == 2
    assert "negative" in capsys.readouterr().err
    bad = tmp_path / "s.json"
    bad.write_text("{")
    assert cli.main(["roots", str(bad), "--tau", "0.1", "0.1"]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_cli_map_writes_h5_and_png(tmp_path, capsys):
    out, png = tmp_path / "m.h5", tmp_path / "m.png"
    assert cli.main(["map", "cart-pendulum", "--tau1", "0:0.18:5", "--tau2", "0:0.17:4",
                     "--out", str(out), "--plot", str(png), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["points"] == 20
    assert png.stat().st_size > 1000
    with h5py.File(out) as fh:
        for name in ("tau1", "tau2", "rightmost_re", "rightmost_im", "gamma"):
            assert name in fh
        assert fh["rightmost_re"].shape == (5, 4)
        np.testing.assert_allclose(fh["tau1"][()], np.linspace(0, 0.18, 5))
    assert cli.main(["map", "cart-pendulum", "--tau1", "0:0.18", "--tau2", "0:0.17:4",
                     "--out", str(out)]) == 2
    assert "START:STOP:NUM" in capsys.readouterr().err
    assert cli.main(["map", "cart-pendulum", "--tau1", "0:0.18:3", "--tau2", "0:0.17:4",
                     "--out", str(tmp_path / "nodir" / "m.h5")]) == 2


def test_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "jaxctcr.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "roots" in r.stdout and "map" in r.stdout


@pytest.mark.parametrize("argv,msg", [
    (["curves", "cart-pendulum", "--window", "-1:0.1", "0:0.1", "--json"], "negative delay"),
    (["map", "cart-pendulum", "--tau1", "-0.1:0.1:3", "--tau2", "0:0.1:3", "--out", "x.h5"], ">= 0 seconds"),
    (["map", "cart-pendulum", "--tau1", "0:0.1:3", "--tau2", "0:nan:3", "--out", "x.h5"], "finite"),
])
def test_cli_negative_and_nan_delays_get_the_real_message(argv, msg, capsys, tmp_path, monkeypatch):
    # "-1:0.1" must reach the delay checks rather than be taken for an unknown option
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    assert msg in capsys.readouterr().err


def test_result_files_get_the_umask_mode(tmp_path, small_map):
    """A result is written through a temporary file (mkstemp: 0600) and renamed: it must end with
    the mode a plain open() gives under the process umask, not 0600."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        path = tmp_path / "m.h5"
        jaxctcr.write_map(path, small_map)
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o644
    finally:
        os.umask(old)


def test_program_refused_in_the_regions_exits_cleanly_while_kernels_preload(tmp_path):
    """As the program, the map loads the grid's kernels on a second thread while the CTCR regions
    run; a window the regions refuse ends the command at once, and the process must still exit with
    the refusal's status 2 (it aborted with 134, 'terminate called ...', when it exited while that
    daemon thread was compiling), nothing written."""
    out = tmp_path / "x.h5"
    proc = subprocess.run([sys.executable, "-m", "jaxctcr.cli", "map", "cart-pendulum", "--tau1", "0:20:50",
                           "--tau2", "0:20:50", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "offspring copies" in proc.stderr and "terminate called" not in proc.stderr
    assert not out.exists() and not (tmp_path / "x.h5.partial").exists()
