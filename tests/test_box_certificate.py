"""One certificate walk for a box of delays (quasi-polynomial): jaxctcr._certify.walk's "one walk for a box
of delays", jaxctcr._certify.certificate._walk_counts(ball=) and its use by the certified grid
(jaxctcr._maps.fastgrid._GridRun.box_certify).

* the box walk's count equals the per-point walk's count at every point of the box (its grid
  points and the corners of its h-box), on rig boxes and on random 2-delay quasi-polynomials, and
  the per-point count agrees with an independent sampled count;
* a box across which a root crosses the line fails (-1) (the count is not the same over the box);
* the certified grid with boxes is identical (roots, NU, verified) to the per-point certificate
  (boxes off), with info saying how many points the boxes certified, and both agree with the
  robust per-point path on a sample."""

import numpy as np
import pytest

import jaxctcr
from jaxctcr import QuasiPolynomial, rightmost_roots
from jaxctcr._maps import fastgrid as F
from jaxctcr._certify.certificate import _p0_roots, _sampled_counts
from jaxctcr._certify.certificate import _walk_counts as _walk_counts_raw
from jaxctcr._charfun.quasipoly import qp_arrays, x64
from jaxctcr._core.system import as_linear_dde

SP = 0.18 / 999                      # the default 1000 x 1000 map's spacing of tau1 (tau2: 0.17 / 999)


def _walk_counts(*args, **kwargs):
    with x64():
        return _walk_counts_raw(*args, **kwargs)


def _boxes(rng, n, lo, hi, spacing):
    """n boxes of 3 x 3 grid points with the given spacing, centres uniform in [lo, hi]^2: (centres
    (n, 2), points (n, 9, 2))."""
    c = rng.uniform(lo, hi, size=(n, 2))
    off = np.array([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=float) * spacing
    return c, c[:, None, :] + off[None]


def _delta(qp, centres, members):
    """The box half-widths in the term delays h = E tau over each box's points (the corners of a
    3 x 3 box: h is linear)."""
    E = np.asarray(qp.exponents, dtype=np.float64)
    return np.abs(members @ E.T - (centres @ E.T)[:, None, :]).max(axis=1)


def _check_boxes(qp, centres, members, sigma, min_ok):
    """The box walk's count at every point of its box equals the per-point walk's count there."""
    d = _delta(qp, centres, members)
    zb, _ = _walk_counts(qp, centres, sigma, ball=d, max_passes=256)
    zc, _ = _walk_counts(qp, centres, sigma, max_passes=256)
    ok = zb >= 0
    assert ok.mean() >= min_ok, ok.mean()
    assert (zc[ok] == zb[ok]).all()                   # the box count is the centre's count
    # every grid point of each box, and the corners of its h-box (h = E tau: the corners in tau of
    # a box of points on the tau grid are its extreme points)
    sp = np.ptp(members, axis=1) / 2
    corners = centres[:, None, :] + np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])[None] * sp[:, None, :]
    pts = np.concatenate([members, corners], axis=1)            # (n, 13, 2)
    n, k = pts.shape[:2]
    zp, _ = _walk_counts(qp, pts.reshape(-1, 2), np.repeat(sigma, k), max_passes=256)
    zp = zp.reshape(n, k)
    assert (zp[ok] >= 0).all()
    assert (zp[ok] == zb[ok, None]).all()
    return zb, zp


def test_box_count_equals_point_counts_on_rig_boxes(rig):
    qp = as_linear_dde(rig).qp
    rng = np.random.default_rng(3)
    centres, members = _boxes(rng, 48, SP, 0.17 - SP, SP)
    sigma = rng.uniform(-4.0, -0.05, size=48)
    zb, zp = _check_boxes(qp, centres, members, sigma, min_ok=0.6)
    # an independent count (sampled phase, not the walk) at the centres
    with x64():
        qa = qp_arrays(qp)
        ref = _sampled_counts(qa, _p0_roots(qp), centres, sigma)
    ok = (zb >= 0) & (ref >= 0)
    assert ok.sum() >= 30 and (ref[ok] == zb[ok]).all()
    # boxes of the 1000-point map's spacing at the rig's window: distinct counts occur
    assert len(np.unique(zb[zb >= 0])) >= 2


def test_box_count_equals_point_counts_on_random_quasi_polynomials():
    rng = np.random.default_rng(11)
    checked = 0
    for trial in range(3):
        # s^3 + a2 s^2 + a1 s + a0 + (b1 s + b0) e^{-s tau1} + (c1 s + c0) e^{-s tau2}
        #   (+ d0 e^{-s (tau1 + tau2)} in half of them)
        p0 = [1.0, *rng.uniform(0.5, 4.0, 3)]
        terms = [p0, list(rng.uniform(-2, 2, 2)), list(rng.uniform(-2, 2, 2))]
        exps = [[0, 0], [1, 0], [0, 1]]
        if trial % 2:
            terms.append([rng.uniform(-1, 1)])
            exps.append([1, 1])
        qp = QuasiPolynomial(exps, terms)
        centres, members = _boxes(rng, 16, 0.02, 0.8, 0.003)
        sigma = rng.uniform(-1.5, 0.2, size=16)
        zb, _ = _check_boxes(qp, centres, members, sigma, min_ok=0.5)
        with x64():
            ref = _sampled_counts(qp_arrays(qp), _p0_roots(qp), centres, sigma)
        ok = (zb >= 0) & (ref >= 0)
        assert (ref[ok] == zb[ok]).all()
        checked += int(ok.sum())
    assert checked >= 24


def _crossing_box(rig):
    """A rig box across which the rightmost root crosses the line: (qp, centre, corner, sigma, delta,
    per-point counts at the centre and at the corner)."""
    qp = as_linear_dde(rig).qp
    centre = np.array([0.09, 0.085])
    corner = centre + np.array([0.004, 0.004])
    res = rightmost_roots(rig, np.stack([centre, corner]), count=1)
    assert res.verified.all()
    re_c, re_k = res.roots[:, 0].real
    assert abs(re_c - re_k) > 1e-3                     # the root moves across the box
    sigma = 0.5 * (re_c + re_k)                        # the line between its two positions
    delta = _delta(qp, centre[None], np.stack([centre - (corner - centre), corner])[None])
    z, _ = _walk_counts(qp, np.stack([centre, corner]), np.full(2, sigma))
    assert (z >= 0).all() and z[0] != z[1]             # the counts differ inside the box
    return qp, centre, corner, sigma, delta, z


def test_box_walk_fails_where_a_root_crosses_the_line(rig):
    qp, centre, corner, sigma, delta, z = _crossing_box(rig)
    zb, _ = _walk_counts(qp, centre[None], np.array([sigma]), ball=delta)
    # no count can hold for the whole box: the walk must fail (without the perturbation term in
    # the step rules the box walk is the centre's walk and returns z[0], wrong at the corner)
    assert zb[0] == -1
    # the same box shrunk so that the root stays right of (or left of) the line: it certifies
    zs, _ = _walk_counts(qp, centre[None], np.array([sigma]), ball=delta * 1e-3)
    assert zs[0] == z[0]


def test_box_walk_refuses_neutral_and_bad_boxes():
    neutral = QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5, 0.2]])          # s + 1 + (0.5 s + 0.2) e^{-s tau}
    assert neutral.is_neutral
    z, _ = _walk_counts(neutral, np.array([[0.5]]), np.array([-0.1]), ball=np.array([[0.0, 0.01]]))
    assert (z == -1).all()
    qp = QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5]])
    with pytest.raises(ValueError):
        _walk_counts(qp, np.array([[0.5]]), np.array([-0.1]), ball=np.array([[0.01]]))       # not (P, K)
    with pytest.raises(ValueError):
        _walk_counts(qp, np.array([[0.5]]), np.array([-0.1]), ball=np.array([[0.0, -0.01]]))  # negative


def test_certified_grid_with_boxes_equals_the_per_point_certificate(rig, monkeypatch):
    # a 60 x 54 patch of the default 1000 x 1000 map (its spacing), at an unstable corner and a
    # stable middle
    g1, g2 = np.linspace(0, 0.18, 1000), np.linspace(0, 0.17, 1000)
    for i0, j0 in ((0, 0), (430, 400)):
        pts = jaxctcr.delay_grid(2, g1[i0:i0 + 60], g2[j0:j0 + 54])[0]
        fb = F.fast_rightmost_grid(rig, pts, mode="certified")
        with monkeypatch.context() as mp:
            mp.setattr(F, "GRID_BOX_MIN", F.GRID_BOX ** 2 + 1)         # no boxes: the per-point walks
            fp = F.fast_rightmost_grid(rig, pts, mode="certified")
        assert fp.info["certificate_box_points"] == 0 and fp.info["certificate_boxes"] == 0
        n_box = fb.info["certificate_box_points"]
        assert n_box >= 0.4 * pts.shape[0] * pts.shape[1], n_box        # 100 % and 53 % when written
        assert fb.info["certificate_boxes"] <= 20 * 18
        for name in ("roots", "nu", "verified", "candidates", "recomputed"):
            a, b = getattr(fb, name), getattr(fp, name)
            assert np.array_equal(a, b, equal_nan=True), name
        # a box line is never above the point's own per-point line
        ok = fb.verified & ~fb.recomputed
        assert (fb.certificate_line[ok] <= fp.certificate_line[ok]).all()
        assert (fb.certificate_line[ok] < 0).all()
        # the robust per-point path (eig + its own certificate) on a sample
        rng = np.random.default_rng(i0)
        flat = pts.reshape(-1, 2)
        sample = rng.choice(flat.shape[0], 12, replace=False)
        ref = rightmost_roots(rig, flat[sample], count=1)
        assert ref.verified.all()
        got = fb.roots.reshape(-1, fb.roots.shape[-1])[sample, 0]
        assert np.max(np.abs(got - ref.roots[:, 0])) < 1e-8
        assert np.array_equal(fb.nu.reshape(-1)[sample], ref.nu)


def test_sorting_network_is_the_sort():
    """The box features' bitonic network gives exactly -sort(-v) (ties, -inf padding, lengths that
    are and are not powers of two), vmapped as the features kernel runs it."""
    import jax
    import jax.numpy as jnp

    from jaxctcr._charfun.quasipoly import x64
    from jaxctcr._maps.grid_kernels import _sort_descending

    rng = np.random.default_rng(11)
    with x64():
        for n in (1, 2, 5, 8, 37, 64, 100):
            v = np.round(rng.normal(size=(257, n)), 1)          # rounded: many ties
            v[rng.random(v.shape) < 0.3] = -np.inf
            got = np.asarray(jax.vmap(_sort_descending)(jnp.asarray(v)))
            np.testing.assert_array_equal(got, -np.sort(-v, axis=1))


def test_points_with_every_tracked_root_right_of_0_skip_walk_1(rig, monkeypatch):
    """A point whose tracked roots all lie right of 0 goes straight to walks A (below s_1) and B
    (on Re s = 0), never to walk 1: certified with walk A's line, NU from walk B, equal to the
    robust per-point path on a sample. A 30 x 30 patch of the default map, unstable, where most
    points are such (per-point walks only: no boxes)."""
    g1, g2 = np.linspace(0, 0.18, 1000), np.linspace(0, 0.17, 1000)
    pts = jaxctcr.delay_grid(2, g1[200:230], g2[900:930])[0]
    calls = []
    real = F._walk_counts

    def spy(qp, taus, sigma, **kw):
        calls.append((np.array(taus), np.array(sigma)))
        return real(qp, taus, sigma, **kw)

    monkeypatch.setattr(F, "GRID_BOX_MIN", F.GRID_BOX ** 2 + 1)
    monkeypatch.setattr(F, "_walk_counts", spy)
    g = F.fast_rightmost_grid(rig, pts, mode="certified")
    re = g.candidates.real
    beyond = (np.all(~np.isfinite(re) | (re > 0), axis=2) & np.isfinite(re[:, :, 0]) & ~g.recomputed)
    assert beyond.sum() >= 300, beyond.sum()
    assert g.verified.all()
    walk1, walk_a, walk_b = calls[0], calls[1], calls[2]       # walk 1, walk A, walk B
    flat = pts.reshape(-1, 2)
    key = {tuple(p): k for k, p in enumerate(flat)}
    in1 = np.zeros(flat.shape[0], bool)
    in1[[key[tuple(p)] for p in walk1[0]]] = True
    assert not (in1 & beyond.reshape(-1)).any()
    in_a = {key[tuple(p)] for p in walk_a[0]}
    assert set(np.nonzero(beyond.reshape(-1))[0]) <= in_a
    assert {key[tuple(p)] for p in walk_b[0]} == in_a
    assert np.array_equal(walk_b[1], np.zeros(len(walk_b[1])))   # walk B on Re s = 0
    # their lines: walk A's, below the rightmost root; against the robust path on a sample
    line = g.certificate_line[beyond]
    assert (line < g.roots[beyond][:, 0].real).all() and (line > 0).any()
    rng = np.random.default_rng(5)
    sample = rng.choice(np.nonzero(beyond.reshape(-1))[0], 12, replace=False)
    ref = rightmost_roots(rig, flat[sample], count=1)
    assert ref.verified.all()
    assert np.max(np.abs(g.roots.reshape(-1, 4)[sample, 0] - ref.roots[:, 0])) < 1e-8
    assert np.array_equal(g.nu.reshape(-1)[sample], ref.nu)


def _resumed_counts(qp, centres, members, sigma, ball):
    """Box walks with states=, then every member of each failed box resumed on the box's line from
    the transferred state (the grid's path, outside the grid)."""
    from jaxctcr._runtime.batching import Runner
    from jaxctcr._certify.certificate import _walk_transfer_batch

    zb, _, kept = _walk_counts(qp, centres, sigma, ball=ball, max_passes=8, states=True)
    n, k = members.shape[:2]
    box = np.repeat(np.arange(n), k)
    with x64():
        q = qp_arrays(qp)
        start = Runner(None, 512).run(_walk_transfer_batch, (q.coeffs, q.exponents, _p0_roots(qp)),
                                      (centres[box], members.reshape(-1, 2), sigma[box], kept[1][box],
                                       kept[2][box]))
    zr, _ = _walk_counts(qp, members.reshape(-1, 2), sigma[box], max_passes=256, start=start)
    return zb, kept, start, zr.reshape(n, k)


def test_points_of_failed_boxes_resume_to_their_own_counts(rig):
    """A box walk that fails keeps its state at the start of the pass it failed in; each point of
    the box resumed there (_walk_transfer: the crossing count carried over by the principal
    argument of CE_p / CE_c) counts what its own walk from w = 0 counts on the same line, and what
    the sampled phase (an independent count) gives at a sample. Boxes 4x the default map's spacing
    (most fail, at high frequency)."""
    qp = as_linear_dde(rig).qp
    rng = np.random.default_rng(8)
    centres, members = _boxes(rng, 64, 0.09, 0.17, 4 * SP)
    sigma = rng.uniform(-1.5, -0.3, size=64)
    d = _delta(qp, centres, members)
    zb, kept, start, zr = _resumed_counts(qp, centres, members, sigma, d)
    failed = zb < 0
    assert failed.sum() >= 16, failed.sum()
    w0 = kept[1].real[failed]
    assert np.isfinite(w0).all() and (w0 > 0).mean() >= 0.75          # most get well past w = 0
    om = start[0].reshape(zr.shape)
    assert (om >= kept[1].real[:, None] - 1e-12).all()
    zp, _ = _walk_counts(qp, members.reshape(-1, 2), np.repeat(sigma, members.shape[1]), max_passes=256)
    zp = zp.reshape(zr.shape)
    both = (zr >= 0) & (zp >= 0)
    assert both[failed].mean() >= 0.9, both[failed].mean()
    assert np.array_equal(zr[both], zp[both])
    with x64():
        sel = np.nonzero(failed)[0][:6]
        ref = _sampled_counts(qp_arrays(qp), _p0_roots(qp), members[sel].reshape(-1, 2), np.repeat(sigma[sel], 9))
    ref = np.asarray(ref).reshape(-1, 9)
    assert np.array_equal(zr[sel], ref)


def test_walk_counts_start_and_states_arguments(rig):
    qp = as_linear_dde(rig).qp
    t, s = np.array([[0.05, 0.05]]), np.array([-0.5])
    with pytest.raises(ValueError, match="needs ball="):
        _walk_counts(qp, t, s, states=True)
    nan = np.full(1, np.nan)
    with pytest.raises(ValueError, match="resumes the per-point walk"):
        _walk_counts(qp, t, s, ball=np.zeros((1, 3)), start=(nan, nan, nan, nan))
    with pytest.raises(ValueError, match="start must be"):
        _walk_counts(qp, t, s, start=(np.ones(2), np.zeros(2, complex), np.zeros(2, complex), np.zeros(2, complex)))
    z, _ = _walk_counts(qp, t, s, start=(np.ones(1), nan + 0j, nan + 0j, nan + 0j))   # a NaN state: -1
    assert z.tolist() == [-1]


def test_certified_grid_resumes_the_points_of_failed_boxes(rig, monkeypatch):
    """On a patch of the default map where boxes fail, the grid with resumed walks equals the grid
    without them (roots, NU, verified, recomputed), fewer per-point steps are walked, and a resumed
    point's line is its box's, never above its own per-point line."""
    g1, g2 = np.linspace(0, 0.18, 1000), np.linspace(0, 0.17, 1000)
    pts = jaxctcr.delay_grid(2, g1[600:660], g2[780:834])[0]
    passes = []
    real = F._walk_counts

    def spy(qp, taus, sigma, **kw):
        out = real(qp, taus, sigma, **kw)
        if kw.get("ball") is None:
            passes.append(len(sigma))
        return out

    monkeypatch.setattr(F, "_walk_counts", spy)
    fr = F.fast_rightmost_grid(rig, pts, mode="certified")
    with_resume = sum(passes)
    passes.clear()
    monkeypatch.setattr(F, "GRID_RESUME", False)
    fn = F.fast_rightmost_grid(rig, pts, mode="certified")
    assert fn.info["certificate_resumed_points"] == 0
    n_res = fr.info["certificate_resumed_points"]
    assert n_res >= 200, n_res
    for name in ("roots", "nu", "verified", "recomputed", "candidates"):
        assert np.array_equal(getattr(fr, name), getattr(fn, name), equal_nan=True), name
    ok = fr.verified & ~fr.recomputed
    assert (fr.certificate_line[ok] <= fn.certificate_line[ok] + 1e-15).all()
    assert fr.verified.all() and with_resume > 0
    # a box walk that failed before GRID_RESUME_FROM of its way leaves its points to their own
    # lines from w = 0: past 1, none resumes (the grid without resuming); at 0, every one may
    monkeypatch.setattr(F, "GRID_RESUME", True)
    monkeypatch.setattr(F, "GRID_RESUME_FROM", 1.01)
    f1 = F.fast_rightmost_grid(rig, pts, mode="certified")
    assert f1.info["certificate_resumed_points"] == 0
    assert np.array_equal(f1.certificate_line, fn.certificate_line, equal_nan=True)
    monkeypatch.setattr(F, "GRID_RESUME_FROM", 0.0)
    f0 = F.fast_rightmost_grid(rig, pts, mode="certified")
    assert f0.info["certificate_resumed_points"] >= n_res
    for name in ("roots", "nu", "verified"):
        assert np.array_equal(getattr(f0, name), getattr(fn, name), equal_nan=True), name


def test_expm1_bound_is_an_upper_bound_close_for_small_arguments():
    """The box perturbation's e^x - 1 bound (no transcendental): >= expm1 on [0, 1] (float64,
    against numpy's expm1 and the series' own remainder), within 0.3 % up to x = 0.1 (where the
    grid's boxes walk), infinite beyond 1."""
    from jaxctcr._certify.walk import _expm1_bound

    x = np.concatenate([np.linspace(0.0, 1.0, 200001), np.geomspace(1e-12, 1.0, 2001)])
    with x64():
        b = np.asarray(_expm1_bound(x))
        big = np.asarray(_expm1_bound(np.array([1.0 + 1e-12, 2.0, 50.0, np.inf])))
    assert (b >= np.expm1(x)).all()
    small = x <= 0.1
    assert (b[small] <= np.expm1(x[small]) * 1.003 + 1e-300).all()
    assert np.isinf(big).all()


def test_nu_walks_in_boxes_equal_the_per_point_walks_on_re_s_0(rig, monkeypatch):
    """Walk B (NU, on Re s = 0) of the points walks A and B certify: one box walk per box of them,
    the points of failed boxes resumed: the grid equals the one whose walk B runs point by point
    (roots, NU, verified, lines) on an unstable patch of the default map, and the box walks ran
    on Re s = 0; NU against the robust per-point path on a sample."""
    g1, g2 = np.linspace(0, 0.18, 1000), np.linspace(0, 0.17, 1000)
    pts = jaxctcr.delay_grid(2, g1[900:940], g2[800:836])[0]
    zero_boxes = []
    real = F._walk_counts

    def spy(qp, taus, sigma, **kw):
        if kw.get("ball") is not None and np.all(np.asarray(sigma) == 0):
            zero_boxes.append(len(sigma))
        return real(qp, taus, sigma, **kw)

    monkeypatch.setattr(F, "_walk_counts", spy)
    fb = F.fast_rightmost_grid(rig, pts, mode="certified")
    assert sum(zero_boxes) >= 20, zero_boxes
    second = fb.info["certificate_second_walks"]
    assert second >= 200, second

    def one_by_one(self, flat, mesh, chunk):
        return real(self.qp_np, self.pts.reshape(-1, 2)[flat], np.zeros(flat.size), mesh=mesh, chunk=chunk,
                    max_passes=F.GRID_AP_PASSES)

    monkeypatch.setattr(F._GridRun, "_nu_walks", one_by_one)
    fp = F.fast_rightmost_grid(rig, pts, mode="certified")
    for name in ("roots", "nu", "verified", "recomputed", "certificate_line"):
        assert np.array_equal(getattr(fb, name), getattr(fp, name), equal_nan=True), name
    unstable = np.nonzero((fb.nu.reshape(-1) > 0) & fb.verified.reshape(-1))[0]
    sample = np.random.default_rng(2).choice(unstable, 10, replace=False)
    ref = rightmost_roots(rig, pts.reshape(-1, 2)[sample], count=1)
    assert ref.verified.all() and np.array_equal(fb.nu.reshape(-1)[sample], ref.nu)
