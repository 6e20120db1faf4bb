"""The paper's rig: eq. (18) and the zero-delay closed loop (the brief's corrected sign)."""

import numpy as np
import pytest

import jaxctcr


def test_lqr_gain_reproduces_eq18(rig):
    # eq. (18) is printed rounded to 2 decimals: the computed gain agrees to 0.1 %
    np.testing.assert_allclose(rig.K, jaxctcr.PRINTED_K, rtol=1e-3)


def test_channels_split_the_gain(rig):
    np.testing.assert_array_equal(rig.K1 + rig.K2, rig.K)
    assert rig.K1[1] == rig.K1[3] == 0 and rig.K2[0] == rig.K2[2] == 0


def test_zero_delay_closed_loop_eigenvalues(rig):
    ev = np.linalg.eigvals(jaxctcr.zero_delay_matrix(rig))
    ev = ev[np.lexsort((ev.imag, ev.real))]
    expected = np.array([-23.07, -9.29, -2.73 - 1.54j, -2.73 + 1.54j])
    np.testing.assert_allclose(ev, expected, atol=6e-3)


def test_printed_plus_sign_would_be_unstable(rig):
    # eqs. (15)/(19) as printed (+B K) describe an unstable loop: the brief's warning
    ev = np.linalg.eigvals(rig.A + np.outer(rig.B, rig.K))
    assert ev.real.max() > 1.0


def test_table_one_inertia():
    p = jaxctcr.RigParams()
    assert p.I == pytest.approx(0.00788, rel=2e-3)


def test_bad_params():
    with pytest.raises(ValueError, match="RigParams.M"):
        jaxctcr.RigParams(M=-1.0)
    with pytest.raises(ValueError, match="finite"):
        jaxctcr.RigParams(b=float("nan"))
    with pytest.raises(TypeError):
        jaxctcr.cart_pendulum(params={"M": 1.0})
    with pytest.raises(ValueError, match="lqr_Q"):
        jaxctcr.cart_pendulum(lqr_Q=np.eye(3))
