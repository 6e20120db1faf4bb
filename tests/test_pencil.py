"""CTCR on the matrices (jaxctcr._ctcr.pencil): against the quasi-polynomial path where both run, against
independent numpy checks of every reported point (sigma_min(Delta(i omega; tau)) ~ 0), against
argument-principle counts, and against the closed form of a block-triangular platoon."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem
from jaxctcr._ctcr.curves import absent_delays, uses_matrix_ctcr
from jaxctcr._examples.platoon import KAPPA, platoon


def _dense(n, seed, shift=1.0, g=0.4):
    rng = np.random.default_rng(seed)
    A0 = rng.normal(size=(n, n))
    A0 -= np.eye(n) * (np.abs(np.linalg.eigvals(A0)).max() + shift)
    return DelaySystem(A0, g * rng.normal(size=(2, n, n)))


def _sigma_rel(system, omega, tau):
    """Independent numpy: sigma_min(Delta(i omega; tau)) / (omega + ||A0|| + sum ||A_j||)."""
    A0, A = system.A0, system.delayed
    out = []
    for w, t in zip(omega, tau):
        s = 1j * w
        D = s * np.eye(A0.shape[0]) - A0 - sum(a * np.exp(-s * tj) for a, tj in zip(A, t))
        beta = w + np.linalg.norm(A0, 2) + sum(np.linalg.norm(a, 2) for a in A)
        out.append(np.linalg.svd(D, compute_uv=False)[-1] / beta)
    return np.array(out)


@pytest.fixture(scope="module")
def dense6():
    return _dense(6, 3)


@pytest.fixture(scope="module")
def both6(dense6):
    win = [(0.0, 2.0), (0.0, 2.0)]
    gen = jaxctcr.crossing_curves(dense6, win, method="general")
    mat = jaxctcr.crossing_curves(dense6, win, method="matrix")
    return gen, mat


def test_matrix_curves_equal_expansion_curves(dense6, both6):
    gen, mat = both6
    assert mat.method == "matrix" and gen.method == "general"
    assert len(mat.curves) == len(gen.curves) >= 1
    np.testing.assert_allclose(mat.slice_frequencies, gen.slice_frequencies, rtol=1e-8)
    np.testing.assert_allclose(mat.crossing_frequencies, gen.crossing_frequencies, rtol=1e-8)
    # every matrix point is a true crossing (independent numpy SVD) ...
    om = np.concatenate([c.omega for c in mat.curves])
    tau = np.concatenate([c.tau for c in mat.curves])
    good = ~np.concatenate([c.degenerate for c in mat.curves])
    assert good.mean() > 0.95
    assert np.all(_sigma_rel(dense6, om[good], tau[good]) < 1e-11)
    # ... and lies on the expansion path's curve with the same root tendency
    qp = jaxctcr.to_quasi_polynomial(dense6)
    T = jaxctcr.root_tendency(qp, om[good], tau[good])
    assert np.all(T.residual < 1e-9)
    rt = np.concatenate([c.rt for c in mat.curves])[good]
    np.testing.assert_array_equal(rt, T.rt)


def test_matrix_nu_map_equals_expansion_map_and_counts(dense6):
    g1 = np.linspace(0.0, 2.0, 21)
    g2 = np.linspace(0.0, 2.0, 17)
    gen = jaxctcr.stability_map(dense6, g1, g2, method="general")
    mat = jaxctcr.stability_map(dense6, g1, g2, method="matrix")
    np.testing.assert_array_equal(mat.nu, gen.nu)
    assert mat.nu.max() > 0 and mat.nu.min() == 0          # the window crosses the stability boundary
    pts = np.array([[g1[i], g2[k]] for i in range(0, 21, 5) for k in range(0, 17, 4)])
    z = jaxctcr.count_right_roots(dense6, pts, 0.0)
    nu = np.array([mat.nu[i, k] for i in range(0, 21, 5) for k in range(0, 17, 4)])
    ok = np.isfinite(z)
    assert ok.mean() > 0.9
    np.testing.assert_array_equal(z[ok], nu[ok])


def test_auto_path_choice():
    assert not uses_matrix_ctcr(_dense(4, 0))
    assert uses_matrix_ctcr(_dense(12, 0))
    assert uses_matrix_ctcr(_dense(4, 0), "matrix")
    assert not uses_matrix_ctcr(_dense(12, 0), "general")
    with pytest.raises(ValueError, match="state-space"):
        uses_matrix_ctcr(jaxctcr.to_quasi_polynomial(_dense(3, 0)), "matrix")


def _car_crossings(alpha, beta, kappa):
    """Closed form: the one-car factor s^2 + (alpha + beta) s e + alpha kappa e, e = e^{-s tau},
    at s = i w: e = w^2 / (alpha kappa + i (alpha + beta) w), |e| = 1 gives
    w^4 - (alpha + beta)^2 w^2 - (alpha kappa)^2 = 0 and tau = (phase + 2 pi k)/w."""
    b2 = (alpha + beta) ** 2
    w = math.sqrt((b2 + math.sqrt(b2 * b2 + 4 * (alpha * kappa) ** 2)) / 2)
    e = w * w / complex(alpha * kappa, (alpha + beta) * w)
    theta = (-np.angle(e)) % (2 * math.pi)
    return w, theta


def test_predecessor_platoon_tau2_absent_and_closed_form():
    """Heterogeneous drivers, predecessor following (gamma = 0): det Delta is the product of the
    cars' own factors, so tau2 is absent and the crossings are the cars' closed forms."""
    alphas = [0.45, 0.6, 0.75, 0.9, 1.05, 1.2]
    sysp = platoon(6, alpha=alphas, gamma=0.0)            # n = 12: the matrix path
    assert sysp.n_states == 12 and uses_matrix_ctcr(sysp)
    assert absent_delays(sysp) == (1,)                     # block triangular: det Delta does not see tau2
    expect_w, expect_tau = [], []
    for a in alphas:
        w, theta = _car_crossings(a, 0.9, KAPPA)
        for k in range(4):
            if (theta + 2 * math.pi * k) / w < 3.0:
                expect_w.append(w)
                expect_tau.append((theta + 2 * math.pi * k) / w)
    c = jaxctcr.crossing_curves(sysp, [(0.0, 3.0), (0.0, 1.0)])
    assert c.method == "matrix"
    got = sorted({(round(float(cc.omega[0]), 8), round(float(cc.tau[0, 0]), 8)) for cc in c.curves})
    want = sorted(zip(np.round(expect_w, 8), np.round(expect_tau, 8)))
    assert len(got) == len(want)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-7)
    for cc in c.curves:                                    # vertical lines tau1 = const
        assert np.ptp(cc.tau[:, 0]) < 1e-9 and np.all(cc.rt[:, 1] == 0)


@pytest.mark.slow
def test_platoon_map_against_counts():
    """The built-in platoon (N = 7, n = 14; benchmarks/ctcr_vs_n.py runs N = 10): the CTCR NU map on
    the matrices agrees with the argument-principle count (matrix LU walk) at sampled grid points."""
    sysp = platoon(7)
    g1 = np.linspace(0.0, 1.2, 13)
    g2 = np.linspace(0.0, 1.2, 13)
    smap = jaxctcr.stability_map(sysp, g1, g2)
    assert smap.curves.method == "matrix"
    assert smap.nu[0, 0] == 0 and smap.nu.max() > 0
    idx = [(i, k) for i in range(0, 13, 3) for k in range(0, 13, 3)]
    pts = np.array([[g1[i], g2[k]] for i, k in idx])
    z = jaxctcr.count_right_roots(sysp, pts, 0.0)
    nu = np.array([smap.nu[i, k] for i, k in idx])
    ok = np.isfinite(z)
    assert ok.mean() > 0.9
    np.testing.assert_array_equal(z[ok], nu[ok])


def test_thread_settings_before_jax(tmp_path):
    """The package asks for one OpenBLAS thread and a wide XLA pool before any BLAS loads (the
    jaxlib 0.10 batched-LAPACK deadlock, see jaxctcr._runtime.blas); values the user set are kept."""
    code = ("import os, jaxctcr; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['NPROC'])")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "NPROC")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    blas, nproc = out.stdout.split()
    assert blas == "1" and int(nproc) >= 16
    env["NPROC"] = "3"
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["2", "3"]


@pytest.mark.slow
def test_three_delay_slice_matrix_equals_expansion():
    """Three delays, tau3 fixed (a 2-D slice): the matrix path's curves are true crossings (numpy
    SVD), its full crossing set (the sampled torus, whose provably empty points are skipped) and NU
    map equal the expansion path's (~20 s on an idle 2-core machine, two torus sweeps of 524288
    points: slow-marked; benchmarks/ctcr_vs_n.py --three runs n = 20)."""
    rng = np.random.default_rng(7)
    n = 4
    E = 0.3 / np.sqrt(n) * rng.normal(size=(4, n, n))
    sys3 = DelaySystem(-0.5 * np.eye(n) + E[0], np.stack([-np.eye(n) + E[1], -0.7 * np.eye(n) + E[2],
                                                          -0.4 * np.eye(n) + E[3]]))
    fix = {3: 0.4}
    win = [(0.0, 2.0), (0.0, 2.0)]
    mat = jaxctcr.crossing_curves(sys3, win, fix=fix, method="matrix")
    gen = jaxctcr.crossing_curves(sys3, win, fix=fix, method="general")
    assert mat.method == "matrix" and mat.curves and not mat.crossing_set_exact
    np.testing.assert_array_equal(mat.crossing_frequencies, gen.crossing_frequencies)
    # (the set reaches omega -> 0+, where the traces stop at ~1e-10: an absolute tolerance there)
    np.testing.assert_allclose(mat.slice_frequencies, gen.slice_frequencies, rtol=1e-8, atol=1e-9)
    om = np.concatenate([c.omega for c in mat.curves])
    tau = np.concatenate([c.tau for c in mat.curves])
    good = ~np.concatenate([c.degenerate for c in mat.curves])
    assert good.mean() > 0.95 and np.all(tau[:, 2] == 0.4)
    sel = np.flatnonzero(good)[::25]
    assert np.all(_sigma_rel(sys3, om[sel], tau[sel]) < 1e-11)
    g = np.linspace(0.0, 2.0, 13)
    nu_m = jaxctcr.stability_map(sys3, g, g, fix=fix, method="matrix").nu
    nu_g = jaxctcr.stability_map(sys3, g, g, fix=fix, method="general").nu
    np.testing.assert_array_equal(nu_m, nu_g)
    assert nu_m.max() > 0 and nu_m.min() == 0
