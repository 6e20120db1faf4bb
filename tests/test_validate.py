"""One validation module: the argument checks live in jaxctcr._core.validate, with one rule for
each kind of value, and the public functions refuse bad values before computing anything.

Before the move the integer checks differed per function: ``schedule(starts=True)``,
``simulate(substeps=True)`` and ``fast_rightmost_grid(keep=True)`` were taken as 1 while
``rightmost_roots(count=True)`` was refused; ``simulate(duration="20")`` was read as a number. The
tests below fail on that old behaviour."""

from __future__ import annotations

import os

import numpy as np
import pytest

import jaxctcr
from jaxctcr._core import grid as _grid
from jaxctcr._core import system as _system
from jaxctcr._core import validate as _validate


@pytest.mark.parametrize("bad", [True, False, 0, -3, 2.0, "2", None, np.bool_(True)])
def test_integer_rule(bad):
    with pytest.raises(ValueError, match=r"^n must be a positive integer \(things\); got "):
        _validate.integer(bad, "n", 1, "things")


def test_integer_accepts_numpy_and_minimum():
    assert _validate.integer(np.int32(5), "n") == 5 and type(_validate.integer(np.int64(5), "n")) is int
    assert _validate.integer(4, "order", 4) == 4
    with pytest.raises(ValueError, match=r"order must be an integer >= 4; got 3"):
        _validate.integer(3, "order", 4)


@pytest.mark.parametrize("bad", [True, "0.1", float("nan"), float("inf"), None, b"1", [1.0]])
def test_number_rule(bad):
    with pytest.raises(ValueError, match=r"^x must be a finite number of seconds; got "):
        _validate.number(bad, "x", unit="seconds")


def test_number_positive():
    assert _validate.number(np.float32(0.5), "x", positive=True) == 0.5
    assert _validate.number(0, "x") == 0.0
    for bad in (0, -1e-9):
        with pytest.raises(ValueError, match="x must be a positive number"):
            _validate.number(bad, "x", positive=True)


def test_one_home_for_each_check():
    """The modules that held them re-export the same objects (no second copy with other rules)."""
    assert _system.check_taus is _validate.check_taus
    assert _system.parse_grid is _validate.parse_grid
    assert _system.whole_steps is _validate.whole_steps
    assert _grid.check_fix is _validate.check_fix
    assert _grid.check_mode is _validate.check_mode
    assert _grid.MAP_MODES is _validate.MAP_MODES
    from jaxctcr._ctcr import problem as _cross_problem
    assert _cross_problem.check_fix is _validate.check_fix


RIG_WINDOW = [(0.007, 0.1), (0.007, 0.1)]


@pytest.mark.parametrize("call, name", [
    (lambda: jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(), [0.01, 0.01], count=True), "count"),
    (lambda: jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(), [0.01, 0.01], order=16.0), "order"),
    (lambda: jaxctcr.schedule(jaxctcr.cart_pendulum(), [0.007, 0.007], RIG_WINDOW, starts=True), "starts"),
    (lambda: jaxctcr.schedule(jaxctcr.cart_pendulum(), [0.007, 0.007], RIG_WINDOW, grid=30.0), "grid"),
    (lambda: jaxctcr.simulate([0.01, 0.01], 1.0, substeps=True), "substeps"),
    (lambda: jaxctcr.simulate([0.01, 0.01], 1.0, record_every=0), "record_every"),
    (lambda: jaxctcr.simulate([0.01, 0.01], "1.0"), "duration"),
    (lambda: jaxctcr.simulate([0.01, 0.01], 1.0, sample_period=True), "sample_period"),
    (lambda: jaxctcr.simulate([0.01, 0.01], 1.0, amplitude=float("nan")), "amplitude"),
    (lambda: jaxctcr.platoon(True), "n_vehicles"),
    (lambda: jaxctcr.fast_rightmost_grid(jaxctcr.cart_pendulum(), np.full((3, 3, 2), 0.01), keep=True), "keep"),
])
def test_public_functions_refuse_before_computing(call, name):
    with pytest.raises(ValueError, match=rf"^{name} must be "):
        call()


def test_tiled_map_refuses_bool_tile_rows(tmp_path):
    out = tmp_path / "m.h5"
    with pytest.raises(ValueError, match=r"^tile_rows must be a positive integer"):
        jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), np.linspace(0, 0.1, 4), np.linspace(0, 0.1, 4), out,
                              tile_rows=True)
    assert not os.path.exists(out) and not os.listdir(tmp_path)
