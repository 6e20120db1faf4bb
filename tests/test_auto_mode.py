"""mode="auto" (the CLI's default): a certified map on the cheaper path, robust on tiny grids and
certified (fast grid + certificate) beyond AUTO_ROBUST_MAX_POINTS; every output names the path
that ran, and a tiled map takes one path for the whole grid."""

import json

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr._core.grid import AUTO_ROBUST_MAX_POINTS, MAP_MODES, resolve_mode


def test_resolve_mode(rig):
    assert MAP_MODES == ("auto", "robust", "fast", "certified")
    assert resolve_mode("auto", rig, AUTO_ROBUST_MAX_POINTS) == "robust"
    assert resolve_mode("auto", rig, AUTO_ROBUST_MAX_POINTS + 1) == "certified"
    assert resolve_mode("auto", rig, 1, mesh=object()) == "certified"       # a mesh needs the grid path
    for mode in ("robust", "fast", "certified"):
        assert resolve_mode(mode, rig, 10**6) == mode
    big = jaxctcr.DelaySystem(-np.eye(16), [0.1 * np.eye(16), 0.1 * np.eye(16)])   # the matrix path
    for mode in MAP_MODES:
        assert resolve_mode(mode, big, 10**6) == "robust"
    with pytest.raises(ValueError, match="auto"):
        resolve_mode("certifed", rig, 4)
    with pytest.raises(ValueError, match="auto"):
        jaxctcr.dominant_map(rig, [0.0], [0.0], mode="quick")


def test_auto_is_robust_on_tiny_grids_and_certified_beyond(rig):
    g1, g2 = np.linspace(0, 0.18, 2), np.linspace(0, 0.17, 3)             # 6 points
    small = jaxctcr.dominant_map(rig, g1, g2, mode="auto")
    ref = jaxctcr.dominant_map(rig, g1, g2, mode="robust")
    assert small.settings["mode"] == "robust" and small.settings["requested_mode"] == "auto"
    assert "note" not in small.settings
    assert np.array_equal(small.rightmost, ref.rightmost, equal_nan=True)
    g1, g2 = np.linspace(0, 0.18, 9), np.linspace(0, 0.17, 8)             # 72 points
    large = jaxctcr.dominant_map(rig, g1, g2, mode="auto", strict=True)
    ref = jaxctcr.dominant_map(rig, g1, g2, mode="certified")
    assert large.settings["mode"] == "certified" and large.settings["requested_mode"] == "auto"
    assert large.verified.all()
    assert np.array_equal(large.rightmost, ref.rightmost, equal_nan=True)
    assert np.array_equal(large.nu_spectral, ref.nu_spectral)
    assert "requested_mode" not in ref.settings


def test_tiled_auto_takes_one_path_for_the_whole_grid(rig, tmp_path):
    """81 points in tiles of 27: auto resolves on the grid (certified), not per tile (robust)."""
    out = tmp_path / "m.h5"
    g1, g2 = np.linspace(0, 0.18, 9), np.linspace(0, 0.17, 9)
    dm = jaxctcr.run_tiled_map(rig, g1, g2, out, tile_rows=3, mode="auto")
    assert dm.settings["mode"] == "certified" and dm.settings["requested_mode"] == "auto"
    with h5py.File(out) as fh:
        assert fh.attrs["method_mode"] == "certified"
        assert fh.attrs["method_requested_mode"] == "auto"
    ref = jaxctcr.dominant_map(rig, g1, g2, mode="certified")
    assert np.array_equal(dm.rightmost, ref.rightmost, equal_nan=True)


def test_cli_default_mode_names_the_path_that_ran(tmp_path, capsys):
    from jaxctcr.cli import main

    cases = [(["--tau1", "0:0.18:2", "--tau2", "0:0.17:3"], "robust", "auto", 16),
             (["--tau1", "0:0.18:33", "--tau2", "0.05:0.17:3"], "certified", "auto", 512),
             (["--tau1", "0:0.18:33", "--tau2", "0.05:0.17:3", "--mode", "robust"], "robust", None, 16)]
    for i, (grid, path, requested, tile_rows) in enumerate(cases):
        out = tmp_path / f"m{i}.h5"
        rc = main(["map", "cart-pendulum", *grid, "--out", str(out), "--json", "--no-regions"])
        assert rc == 0
        info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert info["mode"] == path and info.get("requested_mode") == requested, info
        assert info["uncertified_points"] == 0
        with h5py.File(out) as fh:
            assert fh.attrs["method_mode"] == path
            assert fh.attrs.get("method_requested_mode") == requested
            assert int(fh.attrs["method_tiles"]) == -(-int(grid[1].split(":")[2]) // tile_rows)
    main(["map", "cart-pendulum", "--tau1", "0:0.18:2", "--tau2", "0:0.17:3", "--out", str(tmp_path / "t.h5")])
    assert "mode robust" in capsys.readouterr().out


def test_default_tile_rows_from_a_point_budget():
    """The fast/certified path's default tile holds TILE_POINTS points (a 1000 x 1000 map is one
    tile: each tile pays its coarse nodes and compiled shapes again), at least 16 rows; it halves
    while the map's memory estimate exceeds --max-memory; the robust path keeps 16 rows."""
    import argparse

    from jaxctcr.cli import map as cli
    from jaxctcr._core.limits import map_estimate, resolve

    rig = jaxctcr.cart_pendulum()
    args = argparse.Namespace(order=None, no_regions=False)
    lim = resolve(None, None, "64G")
    assert cli._default_tile_rows(rig, "certified", 1000, 1000, args, lim) == 1000
    assert cli._default_tile_rows(rig, "certified", 3000, 3000, args, lim) == cli.TILE_POINTS // 3000 == 349
    assert cli._default_tile_rows(rig, "certified", 20, 10**6, args, lim) == 16
    assert cli._default_tile_rows(rig, "fast", 40, 12, args, lim) == 40
    assert cli._default_tile_rows(rig, "robust", 1000, 1000, args, lim) == 16
    # a memory limit the full tile exceeds: the default shrinks until the estimate fits
    need = map_estimate(4, 1000, 1000, 1000, "certified", None, True)["memory"]
    small = resolve(None, None, str(int(need * 0.8)))
    rows = cli._default_tile_rows(rig, "certified", 1000, 1000, args, small)
    assert 16 <= rows < 1000
    assert map_estimate(4, 1000, 1000, rows, "certified", None, True)["memory"] <= small.max_memory
    assert map_estimate(4, 1000, 1000, 2 * rows, "certified", None, True)["memory"] > small.max_memory
