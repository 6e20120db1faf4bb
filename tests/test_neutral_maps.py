"""Neutral systems on maps, map files and the CLI map.

The system x'(t) - c x'(t - tau1) = a x(t) + b x(t - tau2): its characteristic function is
CE(s) = s - a - c s e^{-s tau1} - b e^{-s tau2}, its difference operator D(s) = 1 - c e^{-s tau1}
has the zeros Re s = ln|c| / tau1 (closed form: the essential spectrum bound C_D). References
written here in plain numpy, independent of the code under test:

* every root right of sigma > C_D lies in |s| <= (|a| + |b| e^{-sigma tau2}) / (1 - |c| e^{-sigma tau1})
  (from |s| |D(s)| = |a + b e^{-s tau2}| and |D| >= 1 - |c| e^{-sigma tau1} on Re s >= sigma);
* the number of roots right of sigma by the argument principle on the rectangle that holds them;
* the roots themselves by Newton from a dense grid of seeds in that rectangle.
"""

import json
import math
import os
import subprocess
import sys
import warnings

import h5py
import numpy as np
import pytest

import jaxctcr
from conftest import newton_roots, rectangle_count
from jaxctcr import DelaySystem


def system(a, b, c):
    return DelaySystem([[a]], [[[0.0]], [[b]]], neutral=[[[c]], [[0.0]]])


def _ce(a, b, c, t1, t2, s):
    return s - a - c * s * np.exp(-s * t1) - b * np.exp(-s * t2)


def _ce_ds(a, b, c, t1, t2, s):
    return 1.0 - c * np.exp(-s * t1) + c * t1 * s * np.exp(-s * t1) + b * t2 * np.exp(-s * t2)


def _disc(a, b, c, t1, t2, sigma):
    q = abs(c) * math.exp(-sigma * t1)
    assert q < 1, "sigma must lie right of the essential spectrum"
    return (abs(a) + abs(b) * math.exp(-sigma * t2)) / (1 - q) + 1.0


def numpy_count(a, b, c, t1, t2, sigma, samples=200_000):
    R = _disc(a, b, c, t1, t2, sigma)
    return rectangle_count(lambda s: _ce(a, b, c, t1, t2, s), sigma, sigma + R, R, samples)


def numpy_roots(a, b, c, t1, t2, sigma):
    R = _disc(a, b, c, t1, t2, sigma)
    return newton_roots(lambda s: _ce(a, b, c, t1, t2, s), lambda s: _ce_ds(a, b, c, t1, t2, s),
                        sigma, R, R, 60, 160, 80)


A, B, C = -3.0, 0.5, 0.4
T1 = np.array([0.5, 1.0, 3.0])
T2 = np.array([0.3, 1.2, 2.5])


@pytest.fixture(scope="module")
def dmap():
    return jaxctcr.dominant_map(system(A, B, C), T1, T2)


def test_neutral_map_against_numpy(dmap):
    assert dmap.is_neutral and dmap.settings["neutral"] and dmap.verified.all()
    np.testing.assert_allclose(dmap.essential_spectrum_bound, np.log(C) / T1[:, None] + 0 * T2, rtol=1e-12)
    n_att = 0
    for i, t1 in enumerate(T1):
        for j, t2 in enumerate(T2):
            line = dmap.certificate_line[i, j]
            assert dmap.essential_spectrum_bound[i, j] < line
            ref = numpy_roots(A, B, C, t1, t2, line)
            assert bool(dmap.rightmost_attained[i, j]) == bool(ref)
            if ref:
                n_att += 1
                assert abs(dmap.rightmost[i, j] - ref[0]) < 1e-9 * (1 + abs(ref[0]))
                assert dmap.gamma[i, j] == pytest.approx(-1 / ref[0].real if ref[0].real < 0 else math.inf)
            else:                       # no root right of the line: rightmost NaN, gamma the bound -1/line
                assert np.isnan(dmap.rightmost[i, j])
                assert dmap.gamma[i, j] == pytest.approx(-1 / line if line < 0 else math.inf)
            nu = numpy_count(A, B, C, t1, t2, 0.0)
            assert dmap.nu_spectral[i, j] == nu
            assert bool(dmap.stable[i, j]) == (nu == 0 and np.isfinite(dmap.gamma[i, j]))
    assert 0 < n_att < dmap.verified.size          # both kinds of point are on this grid


def test_nu_infinite_where_c_d_is_right_of_zero():
    m = jaxctcr.dominant_map(system(-1.0, 0.6, -1.5), T1[:2], T2[:2])
    np.testing.assert_allclose(m.essential_spectrum_bound, np.log(1.5) / T1[:2, None] + 0 * T2[:2], rtol=1e-12)
    assert m.verified.all() and m.nu_infinite.all() and not m.stable.any()
    assert np.isinf(m.nu_spectral).all() and np.isinf(m.gamma).all() and np.isnan(m.rightmost).all()


def test_unknown_points_never_look_certified(dmap):
    """A point whose certificate failed is NaN everywhere, whatever the neutral fields said."""
    v = dmap.verified.copy()
    v[0, 0] = False
    m = jaxctcr.DominantMap(system=dmap.system, tau1=dmap.tau1, tau2=dmap.tau2, rightmost=dmap.rightmost,
                            nu_spectral=dmap.nu_spectral, verified=v, order=dmap.order,
                            essential_spectrum_bound=dmap.essential_spectrum_bound,
                            rightmost_attained=dmap.rightmost_attained, certificate_line=dmap.certificate_line)
    assert np.isnan(m.rightmost[0, 0]) and np.isnan(m.gamma[0, 0]) and np.isnan(m.nu_spectral[0, 0])
    assert not m.stable[0, 0] and not m.rightmost_attained[0, 0] and np.isnan(m.certificate_line[0, 0])
    assert m.n_unknown == 1


def test_map_file_roundtrip_and_tiles(dmap, tmp_path):
    p = tmp_path / "m.h5"
    jaxctcr.write_map(p, dmap)
    with h5py.File(p, "r") as fh:
        assert int(fh.attrs["neutral"]) == 1
        np.testing.assert_array_equal(fh["essential_spectrum_bound"][()], dmap.essential_spectrum_bound)
        np.testing.assert_array_equal(fh["rightmost_attained"][()], dmap.rightmost_attained.astype(np.uint8))
    back = jaxctcr.read_map(p)
    for k in ("gamma", "nu_spectral", "essential_spectrum_bound", "certificate_line", "stable", "rightmost_attained"):
        np.testing.assert_array_equal(getattr(back, k), getattr(dmap, k))
    # the tiled sweep (several tiles, a checkpoint) gives the same map
    from jaxctcr._maps.sweep import run_tiled_map
    tiled = run_tiled_map(system(A, B, C), T1, T2, tmp_path / "t.h5", tile_rows=2)
    for k in ("gamma", "nu_spectral", "essential_spectrum_bound", "certificate_line"):
        np.testing.assert_array_equal(getattr(tiled, k), getattr(dmap, k))
    np.testing.assert_allclose(jaxctcr.read_map(tmp_path / "t.h5").rightmost, dmap.rightmost, rtol=1e-12)


def test_retarded_map_file_unchanged(tmp_path):
    m = jaxctcr.dominant_map(DelaySystem([[-1.0]], [[[0.2]], [[0.3]]]), [0.5, 1.0], [0.5])
    assert not m.is_neutral and m.essential_spectrum_bound is None and not m.nu_infinite.any()
    jaxctcr.write_map(tmp_path / "r.h5", m)
    with h5py.File(tmp_path / "r.h5", "r") as fh:
        assert "essential_spectrum_bound" not in fh and int(fh.attrs["neutral"]) == 0


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return subprocess.run([sys.executable, "-m", "jaxctcr.cli", *args], capture_output=True, text=True, env=env)


def test_cli_map_neutral_ctcr_regions(tmp_path):
    """A strongly stable neutral system (|C| < 1): the CLI map computes the CTCR regions now (it skipped
    them before CTCR supported neutral systems) and cross-checks them against the spectral NU."""
    p = tmp_path / "n.json"
    p.write_text(json.dumps(system(A, B, C).to_json()))
    out = tmp_path / "n.h5"
    r = _cli("map", str(p), "--tau1", "0.5:3:2", "--tau2", "0.3:2.5:2", "--out", str(out), "--json",
             "--plot", str(tmp_path / "n.png"))
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["neutral"]["ctcr_regions"].startswith("computed (strongly stable")
    assert info["nu_cross_check"]["disagreements"] == 0
    assert info["neutral"]["essential_spectrum_bound"] == pytest.approx([math.log(C) / 0.5, math.log(C) / 3.0])
    with h5py.File(out, "r") as fh:
        assert fh["stable"][()].all() and int(fh["curves"].attrs["strongly_stable"]) == 1
        np.testing.assert_allclose(fh["essential_spectrum_bound"][()][:, 0], np.log(C) / np.array([0.5, 3.0]))
    assert (tmp_path / "n.png").stat().st_size > 0


def test_cli_map_neutral_skips_ctcr_where_not_strongly_stable(tmp_path):
    p = tmp_path / "u.json"
    p.write_text(json.dumps(DelaySystem([[-1.0]], [[[0.0]], [[-2.0]]], neutral=[[[0.6]], [[0.6]]]).to_json()))
    out = tmp_path / "u.h5"
    r = _cli("map", str(p), "--tau1", "0.5:3:2", "--tau2", "0.3:2.5:2", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    assert "skipped" in r.stderr and "not strongly stable" in r.stderr
    info = json.loads(r.stdout)
    assert info["neutral"]["ctcr_regions"].startswith("skipped (not valid: not strongly stable")
    assert info["neutral"]["nu_infinite_points"] == 4
    with h5py.File(out, "r") as fh:
        assert "stable" not in fh and "curves" not in fh


def _newton_root(a, b, c, t1, t2, s):
    for _ in range(50):
        s = s - _ce(a, b, c, t1, t2, s) / _ce_ds(a, b, c, t1, t2, s)
    assert abs(_ce(a, b, c, t1, t2, s)) < 1e-12
    return s


@pytest.mark.parametrize("tau", [(0.5, 1.2), (1.0, 2.5)])
def test_decay_gradient_against_numpy_finite_differences(tau):
    g = jaxctcr.decay_gradient(system(A, B, C), tau)
    s0 = _newton_root(A, B, C, *tau, g.rightmost)
    assert abs(s0 - g.rightmost) < 1e-10
    # s_dom is the rightmost root right of Re s = C_D + margin (numpy roots right of C_D + 1e-3)
    ref = numpy_roots(A, B, C, *tau, math.log(C) / tau[0] + 1e-3)
    assert abs(ref[0] - g.rightmost) < 1e-9
    h = 1e-6
    fd = []
    for j in range(2):
        tp, tm = list(tau), list(tau)
        tp[j] += h
        tm[j] -= h
        fd.append((_newton_root(A, B, C, *tp, s0) - _newton_root(A, B, C, *tm, s0)) / (2 * h))
    np.testing.assert_allclose(g.sensitivities[0], fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(g.gradient, np.real(fd), rtol=1e-6, atol=1e-8)


def test_decay_gradient_refused_where_no_rightmost_root():
    with pytest.raises(jaxctcr.NeutralSystemError, match="C_D = .* >= 0"):
        jaxctcr.decay_gradient(system(A, B, -1.5), (1.0, 1.0))
    # tau1 = 3: no root right of the certificate line (the map test checks this against numpy)
    with pytest.raises(jaxctcr.NeutralSystemError, match="attained by no root"):
        jaxctcr.decay_gradient(system(A, B, C), (3.0, 1.2))
