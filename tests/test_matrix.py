"""The matrix path (det Delta by LU, no determinant expansion) against the quasi-polynomial path
where both run, an independent numpy collocation at 1.5 N with Newton on det via LU, and
closed forms of block-diagonal systems."""

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem
from jaxctcr._charfun import matrix as MX
from jaxctcr._charfun.quasipoly import x64
from jaxctcr._roots.rightmost import characteristic_backend

from test_certified import _numpy_rightmost


def _dense(n, seed, shift=3.0):
    rng = np.random.default_rng(seed)
    return DelaySystem(rng.normal(size=(n, n)) - shift * np.eye(n), 0.5 * rng.normal(size=(2, n, n)))


@pytest.mark.slow                   # ~25 s; `make test` runs it
def test_matrix_and_expansion_agree_at_n8():
    sysm = _dense(8, 1)
    taus = np.random.default_rng(2).uniform(0.05, 0.8, (20, 2))
    dde = jaxctcr.as_linear_dde(sysm)
    assert MX.uses_matrix_path(dde) and characteristic_backend(dde).kind == "matrix"
    mat = jaxctcr.rightmost_roots(sysm, taus, count=2)
    sig = np.random.default_rng(3).uniform(-3, 3, 20)
    z_mat = jaxctcr.count_right_roots(sysm, taus, sig)
    # the same system through the quasi-polynomial (a fresh object: the cache decides the path)
    same = DelaySystem(sysm.A0, sysm.delayed)
    jaxctcr.to_quasi_polynomial(same)
    assert not MX.uses_matrix_path(jaxctcr.as_linear_dde(same))
    qp = jaxctcr.rightmost_roots(same, taus, count=2)
    z_qp = jaxctcr.count_right_roots(same, taus, sig)
    assert mat.verified.all() and qp.verified.all()
    assert np.max(np.abs(mat.roots - qp.roots)) < 1e-9
    assert np.array_equal(mat.nu, qp.nu)
    ok = np.isfinite(z_mat) & np.isfinite(z_qp)
    assert ok.mean() > 0.9 and np.array_equal(z_mat[ok], z_qp[ok])


def test_n16_against_numpy_collocation_and_no_expansion(monkeypatch):
    sysm = _dense(16, 4)
    monkeypatch.setattr(jaxctcr._core.system, "_expand", lambda s: pytest.fail("the matrix path expanded det"))
    taus = np.random.default_rng(5).uniform(0.05, 0.6, (2, 2))
    r = jaxctcr.rightmost_roots(sysm, taus, count=1)
    assert r.verified.all()
    for t, got in zip(taus, r.roots[:, 0]):
        ref = _numpy_rightmost(sysm.A0, sysm.delayed, t, N=48)[0]
        assert abs(got - ref) < 1e-9 * max(1.0, abs(ref))
    # NU by the walk equals the count of the reference's roots right of 0 (Newton-polished set)
    assert r.nu[0] == jaxctcr.count_right_roots(sysm, taus[:1], 0.0)[0]


def test_block_diagonal_counts_add_up():
    """diag(x' = -x(t - tau1) copies, x' = x - 0.5x(t - tau2)): the count is the sum of the
    scalar closed forms (roots of s + e^{-s tau} right of 0: 2 per pi/2 + 2 pi k passed)."""
    n = 8
    A0 = np.zeros((n, n))
    A1 = np.zeros((n, n))
    A2 = np.zeros((n, n))
    for i in range(6):
        A1[i, i] = -1.0
    for i in (6, 7):
        A0[i, i] = 1.0
        A2[i, i] = -0.5
    sysm = DelaySystem(A0, [A1, A2])
    taus = np.array([[1.0, 20.0], [2.0, 20.0], [8.0, 20.0]])
    z = jaxctcr.count_right_roots(sysm, taus, 0.0)
    # per copy: 0 below pi/2, 2 on (pi/2, 5 pi/2), 4 on (5pi/2, 9pi/2); the unstable scalar: 1 real root each
    assert list(z) == [0 + 2, 6 * 2 + 2, 6 * 4 + 2]
    r = jaxctcr.rightmost_roots(sysm, taus[:1], count=1)
    assert r.verified.all() and r.nu[0] == 2


def test_too_large_for_the_expansion_is_refused_with_the_knob(monkeypatch):
    sysm = _dense(16, 6)
    with pytest.raises(jaxctcr.ExpansionTooLarge, match="JAXCTCR_MAX_EXPANSION_STATES"):
        jaxctcr.to_quasi_polynomial(sysm)
    g = np.linspace(0.0, 0.3, 2)
    d = jaxctcr.dominant_map(sysm, g, g, mode="certified")
    assert d.settings["mode"] == "robust" and d.settings["requested_mode"] == "certified"
    assert d.verified.all()


def test_root_tendency_by_null_vectors_matches_finite_differences():
    """ds/dtau_j = -(w^H dDelta/dtau_j v) / (w^H Delta' v) on the matrix path (decay_gradient)
    against central differences of the certified rightmost root."""
    rng = np.random.default_rng(11)
    n = 12
    sysm = DelaySystem(rng.normal(size=(n, n)) / np.sqrt(n) - 1.5 * np.eye(n),
                       0.3 / np.sqrt(n) * rng.normal(size=(2, n, n)))
    tau = np.array([0.1, 0.1])
    g = jaxctcr.decay_gradient(sysm, tau)
    h = 1e-6
    pts = np.array([tau + [h, 0], tau - [h, 0], tau + [0, h], tau - [0, h]])
    r = jaxctcr.rightmost_roots(sysm, pts, count=1)
    assert r.verified.all()
    fd = np.array([(r.roots[0, 0] - r.roots[1, 0]).real, (r.roots[2, 0] - r.roots[3, 0]).real]) / (2 * h)
    assert np.allclose(g.gradient, fd, rtol=1e-5, atol=1e-9)


@pytest.mark.slow                   # ~12 s idle, 30 s on the loaded 2-core machine
def test_n24_against_numpy_collocation_at_n_and_1p5n():
    """n = 24 at random delays (and one long delay, where the cheap N = 8 candidate eig cannot
    certify and the point climbs the ladder): certified roots equal Newton on det Delta from an
    independent numpy collocation at N and 1.5 N."""
    sysm = _dense(24, 8)
    taus = np.vstack([np.random.default_rng(9).uniform(0.05, 0.6, (2, 2)), [[4.0, 0.3]]])
    r = jaxctcr.rightmost_roots(sysm, taus, count=2)
    assert r.verified.all()
    assert r.order[0] == r.order[1] == jaxctcr._roots.rightmost.MATRIX_CANDIDATE_ORDER
    for t, got in zip(taus, r.roots):
        for N in (24, 36):
            ref = _numpy_rightmost(sysm.A0, sysm.delayed, t, N=N)
            ref = ref[np.concatenate([[True], np.abs(np.diff(ref)) > 1e-7 * np.maximum(1, np.abs(ref[1:]))])]
            assert np.max(np.abs(got - ref[:2]) / np.maximum(1.0, np.abs(ref[:2]))) < 1e-10


def test_memory_is_estimated_before_the_run(monkeypatch):
    """n = 50: a memory limit below the first order's eig in batches of 8 is refused in one line
    naming the knobs; a limit that fits only small batches cuts the LAPACK batch (same roots)."""
    from jaxctcr._core import limits as _limits
    sysm = _dense(50, 12)
    monkeypatch.setenv(_limits.ENV_MEMORY, "600M")
    with pytest.raises(_limits.LimitError, match=r"order N = 16 .*JAXCTCR_MAX_MEMORY.*order=") as e:
        jaxctcr.rightmost_roots(sysm, np.array([[0.1, 0.2]]))
    assert isinstance(e.value, jaxctcr._core.errors.JaxctcrError) and "\n" not in str(e.value)
    assert _limits.fit_eig_chunk(50, 8, 1024, _limits.resolve()) == 8
    assert _limits.fit_eig_chunk(50, 8, 1024, _limits.resolve(max_memory="64G")) == 1024


def test_continuation_from_seed_points_equals_point_by_point():
    """>= WARM_MIN_POINTS points on the matrix path: most start Newton from a seed's roots; the
    certified roots, NU and the unknown points equal those of calls too small to continue (rows of
    8 points), including a long-delay corner where neighbours' roots are far apart."""
    from jaxctcr._roots import rightmost as _roots
    sysm = _dense(10, 21)
    g1 = np.linspace(0.05, 3.0, 9)
    g2 = np.linspace(0.05, 0.6, 8)
    pts = np.stack(np.meshgrid(g1, g2, indexing="ij"), axis=-1)          # (9, 8, 2): 72 points
    assert pts.shape[0] * pts.shape[1] >= _roots.WARM_MIN_POINTS
    grid = jaxctcr.rightmost_roots(sysm, pts, count=2)
    rows = [jaxctcr.rightmost_roots(sysm, pts[i], count=2) for i in range(pts.shape[0])]
    ver = np.array([r.verified for r in rows])
    assert np.array_equal(grid.verified, ver) and ver.all()
    ref = np.array([r.roots for r in rows])
    assert np.max(np.abs(grid.roots - ref) / np.maximum(1.0, np.abs(ref))) < 1e-10
    assert np.array_equal(grid.nu, np.array([r.nu for r in rows]))


def _walk_system():
    sysm = _dense(8, 7, shift=1.5)          # its window (0.05, 0.8)^2 crosses Re s = 0
    with x64():
        return sysm, MX.matrix_arrays(jaxctcr.as_linear_dde(sysm))


def test_walk_refill_does_not_change_counts():
    """walk_counts refills finished lanes: a batch of 8 lanes (many refills) counts as one of 256
    and as the numpy argument-principle reference (the rectangle count of conftest)."""
    sysm, M = _walk_system()
    rng = np.random.default_rng(11)
    taus = rng.uniform(0.05, 0.8, (40, 2))
    sig = rng.uniform(-4.0, 1.0, 40)
    with x64():
        z8, used8 = MX.walk_counts(M, taus, sig, chunk=8)
        z256, used256 = MX.walk_counts(M, taus, sig)
    assert np.array_equal(z8, z256) and (z8 >= 0).mean() > 0.9 and used8 == used256
    z = jaxctcr.count_right_roots(sysm, taus[:6], sig[:6])
    assert np.array_equal(z, z256[:6].astype(float))


def test_ball_walk_counts_hold_on_the_ball_and_fail_across_a_crossing():
    """One walk for a ball of delays: the count equals every member's own count; a ball that
    contains points with different counts (a root crosses the line between them) cannot be proven
    (-1), never a wrong count."""
    sysm, M = _walk_system()
    g = np.linspace(0.05, 0.8, 21)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    with x64():
        z0, _ = MX.walk_counts(M, pts, np.zeros(pts.shape[0]))
        assert np.unique(z0).size > 1 and (z0 >= 0).all()      # the window crosses Re s = 0
        centres = np.arange(0, pts.shape[0], 29)
        delta = np.full((centres.size, 2), 0.002)       # the count holds at the corners of the box
        zb, _ = MX.walk_counts(M, pts[centres], np.zeros(centres.size), ball=delta)
        corners = pts[centres][:, None, :] + delta[:, None, :] * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
        zc, _ = MX.walk_counts(M, np.clip(corners.reshape(-1, 2), 0, None), np.zeros(4 * centres.size))
        ok = zb >= 0
        assert ok.mean() > 0.5
        assert np.all(zc.reshape(-1, 4)[ok] == zb[ok, None])
        # balls over a crossing: centre i, a neighbour j with another count, delta reaching j
        i, j = np.nonzero((z0[:-1] != z0[1:]))[0][:5], None
        j = i + 1
        far = np.abs(pts[j] - pts[i]) * 1.01
        zx, _ = MX.walk_counts(M, pts[i], np.zeros(i.size), ball=far)
        assert np.all(zx == -1)


def test_polish_lanes_equals_the_batch_newton():
    """polish_lanes (lanes stop when converged, slow ones gathered) gives the converged Newton's
    result lane by lane, and the fixed-iteration Newton's roots to rounding."""
    sysm, M = _walk_system()
    rng = np.random.default_rng(5)
    taus = rng.uniform(0.05, 0.8, (24, 2))
    cands = rng.uniform(-3, 1, (24, 6)) + 1j * rng.uniform(0, 6, (24, 6))
    with x64():
        a = [np.asarray(v) for v in MX.polish_converged_batch(M, cands, taus, 10)]
        b = MX.polish_lanes(M, cands, taus, 10, tol=MX.CONVERGED_STEP, phases=(4, 2, 4), converged=True)
        ok = np.isfinite(a[1])
        assert ok.mean() > 0.3 and np.array_equal(ok, np.isfinite(b[1]))
        assert np.array_equal(a[0][ok], b[0][ok])
        c = [np.asarray(v) for v in MX.polish_batch(M, cands, taus, 30)]
        d = MX.polish_lanes(M, cands, taus, 30, tol=1e-14, phases=(8, 8), converged=False)
        good = c[1] < 1e-10
        assert np.array_equal(good, d[1] < 1e-10)
        assert np.max(np.abs(c[0][good] - d[0][good]) / np.maximum(1, np.abs(c[0][good]))) < 1e-13


def test_count_right_roots_budget_on_the_matrix_path():
    """max_passes is the step budget on the matrix path too (it was ignored there): a line 1e-6 right
    of the rightmost root needs many steps, so a one-pass budget gives NaN (not certified, never a
    wrong count), the default gives the count, which the certified rightmost roots confirm."""
    sysm = jaxctcr.platoon(4)                        # n = 8: the matrix path
    assert MX.uses_matrix_path(jaxctcr._core.system.as_linear_dde(sysm))
    taus = np.array([[0.3, 0.2], [0.5, 0.1]])
    r = jaxctcr.rightmost_roots(sysm, taus, count=1)
    assert r.verified.all()
    sigma = r.roots[:, 0].real + 1e-6
    short = jaxctcr.count_right_roots(sysm, taus, sigma, max_passes=1)
    full = jaxctcr.count_right_roots(sysm, taus, sigma)
    assert np.all(np.isnan(short))
    assert np.all(full == 0)                         # nothing right of the rightmost root
    below = jaxctcr.count_right_roots(sysm, taus, r.roots[:, 0].real - 1e-3)
    assert np.all(below == np.where(np.abs(r.roots[:, 0].imag) > 0, 2, 1))
    with pytest.raises(ValueError, match="max_passes must be a positive integer"):
        jaxctcr.count_right_roots(sysm, taus, 0.0, max_passes=True)
