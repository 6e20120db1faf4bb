"""Fast and certified grids (jaxctcr._maps.fastgrid): equal to the robust per-point path, the
certificate's counts equal to the argument principle of jaxctcr.count_right_roots, misses of a
deliberately too-coarse continuation caught and recomputed, and the map/CLI plumbing."""

import json

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem, QuasiPolynomial, count_right_roots, rightmost_roots
from jaxctcr._maps import fastgrid as F
from jaxctcr._runtime.batching import Runner
from jaxctcr._certify.certificate import _line_batch, _p0_roots, _sampled_counts, _walk_radius
from jaxctcr._charfun.quasipoly import qp_arrays, x64
from jaxctcr._charfun.realce import _sincos

TOL = 1e-8
CHUNK = None         # the default chunk: the kernels every other test and the CLI compile too


def rig_grid(n=60):
    return jaxctcr.delay_grid(2, np.linspace(0, 0.18, n), np.linspace(0, 0.17, n))[0]


@pytest.fixture(scope="module")
def rig_60(rig):
    """The rig window on 60 x 60, the robust path on a random sample of 500 points."""
    pts = rig_grid()
    rng = np.random.default_rng(7)
    sample = rng.choice(pts.shape[0] * pts.shape[1], 500, replace=False)
    ref = rightmost_roots(rig, pts.reshape(-1, 2)[sample], count=1)
    assert ref.verified.all()
    return pts, sample, ref


@pytest.fixture(scope="module")
def second_system():
    """A quasi-polynomial with a cross term exp(-s (tau1 + tau2)), on 0-1.5 s x 0-1.5 s."""
    qp = QuasiPolynomial(exponents=[[0, 0], [1, 0], [0, 1], [1, 1]],
                         coeffs=[[1.0, 2.0, 5.0], [1.5, 2.0], [3.0], [0.5]])
    pts = jaxctcr.delay_grid(2, np.linspace(0, 1.5, 40), np.linspace(0, 1.5, 40))[0]
    ref = rightmost_roots(qp, pts, count=1)
    return qp, pts, ref


def _max_re_err(grid_roots, ref_roots):
    return float(np.max(np.abs(grid_roots.real - ref_roots.real)))


def test_fast_equals_robust_on_the_rig_window(rig, rig_60):
    pts, sample, ref = rig_60
    fg = F.fast_rightmost_grid(rig, pts, mode="fast", coarse_stride=(4, 4), chunk=CHUNK)
    assert fg.info["coarse_nodes"] == [16, 16]
    # fast mode certifies nothing: the result is unknown everywhere, the estimates in candidates
    assert np.isnan(fg.rightmost[~fg.verified]).all() and np.isnan(fg.nu[~fg.verified]).all()
    assert all(d.startswith("not-verified") for d in fg.diagnosis[~fg.verified])
    got = fg.candidates[..., 0].reshape(-1)[sample]
    assert _max_re_err(got, ref.roots[:, 0]) < TOL
    assert np.max(np.abs(got - ref.roots[:, 0])) < 1e-7      # the same root, not only its real part
    assert np.all(got.imag >= 0)
    # fast mode certifies nothing beyond what the robust path did
    assert not fg.verified[fg.order == 0].any()
    assert fg.info["mode"] == "fast"


def test_certified_equals_robust_and_nu_exact(rig, rig_60):
    pts, sample, ref = rig_60
    fg = F.fast_rightmost_grid(rig, pts, mode="certified", coarse_stride=(4, 4), chunk=CHUNK)
    assert fg.verified.all()
    assert _max_re_err(fg.rightmost.reshape(-1)[sample], ref.roots[:, 0]) < TOL
    assert np.array_equal(fg.nu.reshape(-1)[sample], ref.nu)
    # the certificate line lies below the rightmost root at every point
    assert np.all(fg.certificate_line < fg.rightmost.real)


def test_second_system_with_cross_term(second_system):
    qp, pts, ref = second_system
    for mode in ("fast", "certified"):
        fg = F.fast_rightmost_grid(qp, pts, mode=mode, coarse_stride=(4, 4), chunk=CHUNK)
        assert _max_re_err(fg.candidates[..., 0], ref.roots[..., 0]) < TOL
    assert fg.verified.all()
    assert np.array_equal(fg.nu, ref.nu)
    assert 0.2 < np.mean(ref.nu == 0) < 0.9          # the window has both stable and unstable points


def test_three_delays_with_one_fixed():
    A0 = np.array([[0.0, 1.0], [-2.0, -1.0]])
    sys3 = DelaySystem(A0, [np.array([[0, 0], [-1.0, 0]]), np.array([[0, 0], [0, -0.5]]),
                            np.array([[0, 0], [-0.3, -0.2]])])
    pts = jaxctcr.delay_grid(3, np.linspace(0, 2, 24), np.linspace(0, 2, 24), fix={3: 0.4})[0]
    fg = F.fast_rightmost_grid(sys3, pts, mode="certified", coarse_stride=(4, 4), chunk=CHUNK)
    ref = rightmost_roots(sys3, pts, count=1)
    assert fg.verified.all()
    assert _max_re_err(fg.rightmost, ref.roots[..., 0]) < TOL
    assert np.array_equal(fg.nu, ref.nu)


def test_too_coarse_continuation_misses_and_the_certificate_catches_it(rig, rig_60):
    """A 3 x 3 eig grid (60 ms spacing) is far too coarse: the continuation follows the wrong
    roots at some points. The certificate must flag exactly such points and the robust path
    must repair them."""
    pts, sample, ref = rig_60
    fast = F.fast_rightmost_grid(rig, pts, mode="fast", coarse_stride=(32, 32), chunk=CHUNK)
    assert fast.info["coarse_nodes"] == [3, 3]
    err_fast = np.abs(fast.candidates[..., 0].reshape(-1)[sample].real - ref.roots[:, 0].real)
    assert np.sum(err_fast > TOL) >= 5, "the constructed case should make the fast path miss"
    cert = F.fast_rightmost_grid(rig, pts, mode="certified", coarse_stride=(32, 32), chunk=CHUNK)
    assert cert.info["recomputed_points"] > 0
    assert cert.verified.all()
    err = np.abs(cert.rightmost.reshape(-1)[sample].real - ref.roots[:, 0].real)
    assert err.max() < TOL
    # every sampled point where the fast guess was wrong was recomputed
    missed = sample[err_fast > TOL]
    assert cert.recomputed.reshape(-1)[missed].all()
    assert np.array_equal(cert.nu.reshape(-1)[sample], ref.nu)


def test_certificate_counts_equal_the_argument_principle(rig, second_system):
    rng = np.random.default_rng(3)
    for system, tmax in ((rig, 0.18), (second_system[0], 1.5)):
        taus = rng.uniform(0, tmax, (150, 2))
        sigma = rng.uniform(-4, 6, 150)
        z, _ = jaxctcr.certify_counts(system, taus, sigma, chunk=CHUNK)
        with x64():                      # the independent sampled-phase count as the reference
            qp_np = jaxctcr.to_quasi_polynomial(system)
            ref = _sampled_counts(qp_arrays(qp_np), _p0_roots(qp_np), taus, sigma)
        assert np.array_equal(count_right_roots(system, taus, sigma), z, equal_nan=True)
        both = (z >= 0) & (ref >= 0)
        assert both.mean() > 0.95
        assert np.array_equal(z[both], ref[both])


def test_certificate_rejects_a_list_missing_the_rightmost_root(rig, rig_60):
    """Remove the rightmost root from correct tracked lists: the count right of the line below
    the (now wrong) first root exceeds the roots listed, at every point."""
    pts, sample, ref = rig_60
    taus = pts.reshape(-1, 2)[sample[:100]]
    good = rightmost_roots(rig, taus, count=4)
    runner = Runner(None, CHUNK)
    with x64():
        sig, expected = runner.run(_line_batch, (), (good.roots,), static=(("cut_at_zero", False),))
        z, _ = jaxctcr.certify_counts(rig, taus, sig, chunk=CHUNK)
        assert np.array_equal(z, expected)                  # the true lists pass
        wrong = np.concatenate([good.roots[:, 1:], np.full((100, 1), np.nan + 0j)], axis=1)
        sig_w, exp_w = runner.run(_line_batch, (), (wrong,), static=(("cut_at_zero", False),))
        z_w, _ = jaxctcr.certify_counts(rig, taus, sig_w, chunk=CHUNK)
    ok = z_w >= 0
    assert ok.mean() > 0.95
    assert np.all(z_w[ok] > exp_w[ok])


def test_walk_radius_is_a_valid_dominance_radius(rig, second_system):
    from jaxctcr._roots.rightmost import _dominance_radius
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(5)
    for system in (rig, second_system[0]):
        with x64():
            qp = qp_arrays(system)
            T = jnp.asarray(rng.uniform(0, 0.5, (300, 2)))
            S = jnp.asarray(rng.uniform(-20, 20, 300))
            a = np.asarray(jax.vmap(lambda t, s: _dominance_radius(qp, t, s))(T, S))
            b = np.asarray(jax.vmap(lambda t, s: _walk_radius(qp.coeffs, qp.exponents, t, s))(T, S))
        assert np.all(b >= a * (1 - 1e-12)) and np.all(b <= a * 1.01)


def test_sincos_matches_libm():
    import jax.numpy as jnp

    x = np.concatenate([np.linspace(-10, 10, 20001), np.random.default_rng(0).uniform(-1e5, 1e5, 20000),
                        [0.0, np.pi / 2, np.pi, -np.pi / 4, 1e6]])
    with x64():
        s, c = (np.asarray(v) for v in _sincos(jnp.asarray(x)))
    assert np.max(np.abs(s - np.sin(x))) < 5e-16 * max(1.0, 1.0)
    assert np.max(np.abs(c - np.cos(x))) < 5e-16


def test_grid_edge_cases(rig):
    # one row, two columns; a grid smaller than any stride
    for g1, g2 in (([0.05], np.linspace(0, 0.1, 7)), ([0.0, 0.01], [0.02, 0.03])):
        pts = jaxctcr.delay_grid(2, g1, g2)[0]
        fg = F.fast_rightmost_grid(rig, pts, mode="certified", chunk=CHUNK)
        ref = rightmost_roots(rig, pts, count=1)
        assert fg.rightmost.shape == pts.shape[:2]
        assert _max_re_err(fg.rightmost, ref.roots[..., 0]) < TOL
    with pytest.raises(ValueError, match="mode"):
        F.fast_rightmost_grid(rig, pts, mode="robust")
    with pytest.raises(ValueError, match="powers of two"):
        F.fast_rightmost_grid(rig, rig_grid(10), coarse_stride=(3, 2))
    with pytest.raises(ValueError, match="grid"):
        F.fast_rightmost_grid(rig, np.zeros((5, 2)))


def test_dominant_map_modes(rig):
    g1, g2 = np.linspace(0, 0.18, 20), np.linspace(0, 0.17, 18)
    maps = {mode: jaxctcr.dominant_map(rig, g1, g2, mode=mode) for mode in ("robust", "fast", "certified")}
    for mode, dm in maps.items():
        assert dm.settings["mode"] == mode
        assert isinstance(dm.settings["recomputed_points"], int)
        assert np.max(np.abs(dm.estimate.real - maps["robust"].rightmost.real)) < TOL
        if mode != "fast":
            assert np.max(np.abs(dm.rightmost.real - maps["robust"].rightmost.real)) < TOL
        else:                            # fast: estimates only, every point unknown but the coarse ones
            assert np.isnan(dm.gamma[~dm.verified]).all() and not dm.stable[~dm.verified].any()
    assert maps["robust"].settings["recomputed_points"] == 0
    assert maps["certified"].settings["uncertified_points"] == 0
    assert np.array_equal(maps["certified"].nu_spectral, maps["robust"].nu_spectral)
    with pytest.raises(ValueError, match="mode"):
        jaxctcr.dominant_map(rig, g1, g2, mode="quick")
    with pytest.raises(ValueError, match="mesh"):
        jaxctcr.dominant_map(rig, g1, g2, mode="robust", mesh=object())


def test_cli_map_mode_in_summary_and_attributes(tmp_path, capsys):
    from jaxctcr.cli import main

    out = tmp_path / "m.h5"
    rc = main(["map", "cart-pendulum", "--tau1", "0:0.18:24", "--tau2", "0:0.17:20", "--out", str(out),
               "--mode", "certified", "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["mode"] == "certified"
    assert isinstance(info["recomputed_points"], int)
    with h5py.File(out) as fh:
        assert fh.attrs["method_mode"] == "certified"
        assert int(fh.attrs["method_recomputed_points"]) == info["recomputed_points"]
        assert int(fh.attrs["method_uncertified_points"]) == 0
    rc = main(["map", "cart-pendulum", "--tau1", "0:0.18:8", "--tau2", "0:0.17:6", "--out", str(out),
               "--mode", "fast", "--overwrite"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "mode fast" in text and "recomputed" in text


def test_preload_loads_the_signatures_the_grid_then_calls(rig, monkeypatch):
    """`preload` (what `jaxctcr map` runs on the idle core during the CTCR regions) builds every
    kernel signature the grid's own stages call (coarse, refine, box and per-point certificate),
    so none is loaded on the grid's critical path; the robust recomputation's kernels are not its
    business. Spied on the kernels' calls: each must find its signature built already."""
    import jax

    from jaxctcr._runtime import cache as _cache

    from jaxctcr._maps.preload import preload

    n_loaded = preload(rig)
    assert n_loaded == 14          # 8 kernels at the CPU's one chunk size, 4 of the box stage, 2 coarse
    seen, robust = [], [False]
    orig_call, orig_fill = _cache.CachedKernel.__call__, F._GridRun.robust_fill

    def spy(self, *args):
        sig = _cache._signature(jax.tree_util.tree_leaves(args))
        if not robust[0]:
            seen.append((self.fn.__name__, sig, sig in self._calls))
        return orig_call(self, *args)

    def fill(self, ii, jj):
        robust[0] = True
        try:
            return orig_fill(self, ii, jj)
        finally:
            robust[0] = False

    monkeypatch.setattr(_cache.CachedKernel, "__call__", spy)
    monkeypatch.setattr(F._GridRun, "robust_fill", fill)
    g = F.fast_rightmost_grid(rig, rig_grid(70), mode="certified", progress=False)
    assert g.verified.all()
    names = {name for name, _, _ in seen}
    assert {"_refine_pair_batch", "_walk_ball_batch", "_walk_batch", "_box_features_batch", "_line_batch",
            "_polish_candidates_batch"} <= names
    missing = sorted({(name, sig) for name, sig, had in seen if not had})
    assert not missing, missing


def test_fast_mode_is_an_honest_estimate_map(tmp_path, capsys, recwarn):
    # the fast map certifies nothing, so its stable fraction is counted apart as an estimate; on
    # this grid it must equal the CTCR count and the certified map's fraction (second methods)
    from jaxctcr.cli import main

    out = tmp_path / "f.h5"
    png = tmp_path / "f.png"
    rc = main(["map", "cart-pendulum", "--tau1", "0:0.18:24", "--tau2", "0:0.17:20", "--out", str(out),
               "--mode", "fast", "--json", "--plot", str(png)])
    assert rc == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["stable_fraction"] == 0.0 and info["uncertified_points"] == 24 * 20   # nothing certified
    est = info["estimate"]
    assert "not certified" in est["note"] and est["points"] == 24 * 20
    assert est["stable_fraction"] == pytest.approx(info["ctcr"]["stable_fraction"])
    cert = jaxctcr.dominant_map(jaxctcr.cart_pendulum(), np.linspace(0, 0.18, 24), np.linspace(0, 0.17, 20),
                                mode="certified", progress=False)
    assert est["stable_fraction"] == pytest.approx(float(np.mean(cert.stable)))
    assert png.exists()
    assert not [w for w in recwarn.list if "All-NaN" in str(w.message)]
    rc = main(["map", "cart-pendulum", "--tau1", "0:0.18:8", "--tau2", "0:0.17:6", "--out", str(out),
               "--mode", "fast", "--overwrite"])
    text = capsys.readouterr().out
    assert "estimated stable fraction" in text and "uncertified fast-mode estimates" in text


def test_default_coarse_stage_scales_with_the_grid_and_the_system():
    """The default coarse stage of an 8-state system (the oscillator chain): an eighth of each
    axis's points at an order of N = 8 (a 72 x 72 collocation matrix), and the grid still equals the
    robust per-point path at every point (roots and NU)."""
    import os

    chain = jaxctcr.load_system(os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback",
                                             "oscillator_chain.json"))
    assert F.coarse_order_for(8) == 8 and F.coarse_order_for(4) == F.COARSE_ORDER == 16
    assert [F.coarse_nodes_for(n) for n in (24, 100, 400, 1000)] == [9, 12, 33, 33]
    pts = jaxctcr.delay_grid(2, np.linspace(0, 1, 24), np.linspace(0, 1, 24))[0]
    fg = F.fast_rightmost_grid(chain, pts, mode="certified", chunk=CHUNK)
    assert fg.info["coarse_order"] == 8 and fg.info["coarse_nodes"] == [13, 13]
    ref = rightmost_roots(chain, pts.reshape(-1, 2), count=1)
    assert fg.verified.all() and ref.verified.all()
    assert _max_re_err(fg.rightmost.reshape(-1), ref.roots[:, 0]) < TOL
    assert np.array_equal(fg.nu.reshape(-1), ref.nu)
