"""Root tendencies (eqs. (22)-(23), with the minus sign eq. (22) lost) and Proposition 2."""

import numpy as np
import pytest

import jaxctcr
from jaxctcr._charfun.quasipoly import newton_polish, qp_arrays, x64
from jaxctcr._ctcr.curves import crossing_curves
from jaxctcr._ctcr.tendency import check_proposition2, root_tendency

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def rig_points(rig):
    res = crossing_curves(rig, jaxctcr.PAPER_WINDOW)
    om, tau, rt, ker, deg = res.points()
    S = np.concatenate([c.sensitivity for c in res.curves])
    return om, tau, rt, ker, deg, S


def test_scalar_sign_of_eq22():
    """x' = -x(t - tau): at tau = pi/2 the root i has ds/dtau = 1/(1 + i pi/2) (Re > 0, crosses right);
    eq. (22) as printed (no minus sign) would give the opposite sign."""
    sys1 = jaxctcr.DelaySystem([[0.0]], [[[-1.0]]])
    T = root_tendency(sys1, [1.0], [[np.pi / 2]])
    np.testing.assert_allclose(T.sensitivity[0, 0], 1.0 / (1.0 + 1j * np.pi / 2), rtol=1e-12)
    assert T.rt[0, 0] == 1 and not T.multiple[0]
    # and NU really grows: just past pi/2 the rightmost root is in the right half plane
    rr = jaxctcr.rightmost_roots(sys1, [[np.pi / 2 - 1e-3], [np.pi / 2 + 1e-3]], progress=False)
    assert rr.roots[0, 0].real < 0 < rr.roots[1, 0].real


def test_rt_against_finite_differences_of_the_tracked_root(rig, rig_points):
    """Re(ds/dtau_j) against a central difference of the crossing root itself, tracked by Newton
    from i omega under a change of tau_j by +-h (an independent path: no derivative of CE in tau)."""
    om, tau, rt, ker, deg, S = rig_points
    rng = np.random.default_rng(7)
    pick = rng.choice(np.flatnonzero(~deg), 60, replace=False)
    h = 1e-7
    checked = 0
    with x64():
        qp = qp_arrays(rig)
        import jax
        import jax.numpy as jnp
        polish = jax.jit(jax.vmap(lambda s0, t: newton_polish(qp, s0, t)[0]))
        for j in (0, 1):
            dt = np.zeros((pick.size, 2))
            dt[:, j] = h
            s0 = jnp.asarray(1j * om[pick])
            sp = np.asarray(polish(s0, jnp.asarray(tau[pick] + dt)))
            sm = np.asarray(polish(s0, jnp.asarray(tau[pick] - dt)))
            assert np.all(np.abs(sp - 1j * om[pick]) < 1e-3 * om[pick])       # the same root, tracked
            fd = (sp - sm) / (2 * h)
            ana = S[pick, j]
            big = np.abs(ana.real) > 1e-3 * np.abs(ana)
            np.testing.assert_allclose(fd.real[big], ana.real[big], rtol=1e-4, atol=1e-6 * np.abs(ana[big]).max())
            np.testing.assert_allclose(fd.imag, ana.imag, rtol=1e-4, atol=1e-6 * np.abs(ana).max())
            assert np.all(np.sign(fd.real[big]) == rt[pick[big], j])
            checked += int(big.sum())
    assert checked > 80


def test_proposition2_invariance_and_its_limits(rig, rig_points):
    """RT_j is invariant under shifts of tau_j alone by 2 pi/omega (Proposition 2 as the paper states
    it) and may change under shifts of the other delay: checked against the closed-form change of
    dCE/ds, Re(s D_j conj(CE_s - (2 pi/omega) D_l)), evaluated independently with numpy."""
    om, tau, rt, ker, deg, S = rig_points
    chk = check_proposition2(rig, om[::20], tau[::20])
    assert chk.ok
    sel = np.flatnonzero(ker)[::40]
    qp = jaxctcr.to_quasi_polynomial(rig)
    changed = {0: 0, 1: 0}
    for l in (0, 1):
        for k in (1, 2):
            t = tau[sel].copy()
            t[:, l] += k * TWO_PI / om[sel]
            R = root_tendency(rig, om[sel], t).rt
            o = 1 - l
            assert np.array_equal(R[:, l], rt[sel, l])                  # own delay: invariant
            changed[o] += int(np.sum(R[:, o] != rt[sel, o]))
            # the independent prediction of RT_o after the shift of tau_l
            for p, i in enumerate(sel):
                s = 1j * om[i]
                h = qp.exponents @ t[p]
                terms = np.array([np.polyval(c, s) for c in qp.coeffs]) * np.exp(-s * h)
                dterms = np.array([np.polyval(np.polyder(c), s) if c.size > 1 else 0 for c in qp.coeffs]) * np.exp(-s * h)
                ce_s = np.sum(dterms - h * terms)
                D = qp.exponents.T @ terms                               # D_j = sum_k k_j p_k e^{-s h_k}
                pred = np.sign((s * D[o] / ce_s).real)
                assert pred == R[p, o]
    assert changed[0] > 0 and changed[1] > 0        # "RT_j may change under shifts of another delay"


def test_multiple_root_is_flagged():
    """(s + e^{-tau1 s})(s + e^{-tau2 s}) at tau1 = tau2 = pi/2: both factors vanish at s = i, a double
    imaginary root (two crossing lines meet); a simple crossing of the same system is not flagged."""
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [0, 1], [1, 1]], [[1, 0, 0], [1, 0], [1, 0], [1]])
    T = root_tendency(qp, [1.0, 1.0], [[np.pi / 2, np.pi / 2], [np.pi / 2, 0.3]])
    assert T.multiple.tolist() == [True, False]
    assert np.all(T.residual < 1e-14)
    # the simple crossing: RT_1 = +1 as for x' = -x(t - tau1), RT_2 = 0 (tau2 does not move it)
    assert T.rt[1].tolist() == [1, 0]


def test_root_tendency_bad_input(rig):
    with pytest.raises(ValueError, match="shape"):
        root_tendency(rig, [1.0, 2.0], [[0.1, 0.1]])
    with pytest.raises(ValueError, match="finite"):
        root_tendency(rig, [np.nan], [[0.1, 0.1]])


def test_large_point_sets_reuse_one_compiled_size(rig):
    """Beyond the largest static batch (16384) the sensitivity kernel runs in chunks of it: sets of
    17000 and 17001 points compile no shape of their own (the old code passed them whole: a new
    compilation for every curve count, ~1 s each), and chunking changes no value (each point against
    the same point computed in a small batch)."""
    from jaxctcr._ctcr import tendency as _tendency

    rng = np.random.default_rng(3)
    taus = rng.uniform(0.0, 0.2, (17001, 2))
    om = rng.uniform(0.1, 60.0, 17001)
    first = root_tendency(rig, om[:17000], taus[:17000])
    size = _tendency._sens_batch._cache_size()
    second = root_tendency(rig, om, taus)
    assert _tendency._sens_batch._cache_size() == size
    pick = np.array([0, 16383, 16384, 16999])
    small = root_tendency(rig, om[pick], taus[pick])
    np.testing.assert_array_equal(second.sensitivity[pick], small.sensitivity)
    np.testing.assert_array_equal(second.rt[pick], small.rt)
    np.testing.assert_array_equal(first.sensitivity, second.sensitivity[:17000])
