"""The n = 50 speed work on the matrix CTCR path and the schedule margin: each shortcut gives the
result of the computation it replaces (phased converged projections = the one-loop kernel bit for
bit, the densification memo = no memo, the full-rank seed pencil = the explicit M0^{-1} M1
eigenvalues, the ray march from a proven radius = the full march), and the curves stay true
crossings with NU maps equal to the expansion path's (n = 7: the matrix path from n >= 7)."""

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem
from jaxctcr._charfun.quasipoly import x64


@pytest.fixture(autouse=True)
def _x64():
    with x64():
        yield


def _dense(n, seed=0):
    rng = np.random.default_rng(seed)
    E = 0.3 / np.sqrt(n) * rng.normal(size=(3, n, n))
    return DelaySystem(-0.5 * np.eye(n) + E[0], np.stack([-np.eye(n) + E[1], -np.eye(n) + E[2]]))


@pytest.fixture(scope="module")
def red7():
    from jaxctcr._ctcr.problem import omega_bound, reduce_system

    with x64():
        s = _dense(7, 1)
        red = reduce_system(s, {}, method="matrix")
        wmax = omega_bound(s)
    return s, red, wmax, wmax / (2 * np.pi)


@pytest.fixture(scope="module")
def loops7(red7):
    from jaxctcr._ctcr.loops import _loops_general

    _, red, wmax, _ = red7
    with x64():
        loops, wscale = _loops_general(red, wmax, n_omega=192, n_theta=96)
    assert loops
    return loops, wscale


def test_phased_projection_equals_one_loop_kernel(red7, loops7):
    import jax.numpy as jnp

    from jaxctcr._ctcr.kernels import _padded
    from jaxctcr._ctcr.loops import _project_converged, _project_converged_batch

    _, red, _, ws = red7
    loops, _ = loops7
    rng = np.random.default_rng(3)
    P = np.concatenate([L.X for L in loops])
    P = P[rng.choice(P.shape[0], 300)] + rng.normal(size=(300, 3)) * np.array([ws, 1.0, 1.0]) * 0.03
    arrs = red.arrays()
    one = _padded(lambda a, x: _project_converged_batch(a, x, jnp.float64(ws)), P.shape[0], (arrs,), (P,))
    phased = _project_converged(arrs, P, ws)
    for u, v in zip(one, phased):
        np.testing.assert_array_equal(u, v)


def test_densify_memo_equals_no_memo(red7, loops7):
    from jaxctcr._ctcr.offspring import _densify_many

    _, red, _, ws = red7
    loops, _ = loops7
    arrs = red.arrays()
    Xs, Bs = [L.X for L in loops], [L.bad for L in loops]
    memo = {}
    lo, hi = np.zeros(2), np.array([2.0, 2.0])
    _densify_many(arrs, Xs, Bs, lo, hi, ws, 200, memo=memo)          # fills the memo
    assert memo
    lo2, hi2 = np.full(2, -0.02), np.array([2.02, 2.02])             # a map's larger window
    a = _densify_many(arrs, Xs, Bs, lo2, hi2, ws, 200, memo=memo)
    b = _densify_many(arrs, Xs, Bs, lo2, hi2, ws, 200)
    for xa, xb in zip(a[0], b[0]):
        np.testing.assert_array_equal(xa, xb)
    for ba, bb in zip(a[1], b[1]):
        np.testing.assert_array_equal(ba, bb)


def test_full_rank_seed_pencil_eigenvalues(red7):
    _, red, wmax, _ = red7
    rng = np.random.default_rng(5)
    w = rng.uniform(0.05, wmax, 40)
    th = rng.uniform(0, 2 * np.pi, 40)
    Z = red.last_roots(w, th[:, None])
    A0, A = red.A0, red.A
    for k in range(w.size):
        M0 = 1j * w[k] * np.eye(7) - A0 - A[0] * np.exp(-1j * th[k])
        mu = np.linalg.eigvals(np.linalg.solve(M0, A[1]))
        ref = np.sort_complex(1.0 / mu)
        got = np.sort_complex(Z[k])
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)


def test_matrix_curves_true_crossings_and_nu_equals_expansion():
    """n = 7 (the matrix path's first size): curves by the changed tracer are true crossings by an
    independent SVD, and the NU map equals the expansion path's."""
    s = _dense(7, 2)
    win = [(0.0, 1.5), (0.0, 1.5)]
    c = jaxctcr.crossing_curves(s, win, method="matrix")
    om = np.concatenate([k.omega for k in c.curves])
    tau = np.concatenate([k.tau for k in c.curves])
    deg = np.concatenate([k.degenerate for k in c.curves])
    sel = np.flatnonzero(~deg)[::25]
    A0, A = s.A0, s.delayed
    beta0 = np.linalg.norm(A0, 2) + sum(np.linalg.norm(a, 2) for a in A)
    sig = [np.linalg.svd(1j * w * np.eye(7) - A0 - sum(a * np.exp(-1j * w * t) for a, t in zip(A, tt)),
                         compute_uv=False)[-1] / (w + beta0) for w, tt in zip(om[sel], tau[sel])]
    assert sel.size > 20 and max(sig) < 1e-13
    g = np.linspace(0.0, 1.5, 21)
    nu_m = jaxctcr.stability_map(s, g, g, method="matrix").nu
    nu_q = jaxctcr.stability_map(DelaySystem(s.A0, s.delayed), g, g, method="general").nu
    np.testing.assert_array_equal(nu_m, nu_q)
    assert nu_m.max() > 0


class _Stub:
    """Re s_dom = ||tau - c||_inf-based stand-in for the schedule engine (counts its evaluations)."""

    def __init__(self):
        self.calls = 0

    def rightmost_re(self, pts):
        pts = np.atleast_2d(pts)
        self.calls += pts.shape[0]
        return np.max(np.abs(pts - np.array([0.1, 0.1])), axis=1) - 0.123


def test_ray_march_from_proven_radius_equals_full_march():
    from jaxctcr._schedule.margin import _spectral_margin

    tau = np.array([0.1, 0.1])
    full, e1 = _Stub(), _Stub()
    d0, w0 = _spectral_margin(full, tau, reach=0.3)
    d1, w1 = _spectral_margin(e1, tau, reach=0.3, start=0.1)
    assert d0 == d1 and np.array_equal(w0, w1)
    assert abs(d0 - 0.123) < 1e-6
    assert e1.calls < 0.6 * full.calls
    e2 = _Stub()
    assert _spectral_margin(e2, tau, reach=0.1, start=0.1) == (np.inf, None) and e2.calls == 0
    assert _spectral_margin(_Stub(), tau, reach=0.1)[0] == np.inf


def test_proven_clear_only_for_complete_retarded_curves():
    from types import SimpleNamespace

    from jaxctcr._schedule.margin import _proven_clear

    s = _dense(7, 2)
    ok = SimpleNamespace(zero_root=False, crossing_set_exact=True)
    sc = np.ones(2)
    assert 0.0 < _proven_clear(s, ok, np.inf, 0.2, sc) < 0.2
    assert _proven_clear(s, ok, 0.1, 0.2, sc) == 0.0                      # a curve inside: no bound
    assert _proven_clear(s, SimpleNamespace(zero_root=True, crossing_set_exact=True), np.inf, 0.2, sc) == 0.0
    assert _proven_clear(s, SimpleNamespace(zero_root=False, crossing_set_exact=False), np.inf, 0.2, sc) == 0.0
    neutral = DelaySystem(s.A0, s.delayed, neutral=0.1 * np.stack([np.eye(7), np.eye(7)]))
    assert _proven_clear(neutral, ok, np.inf, 0.2, sc) == 0.0
