"""NU on delay grids by D-subdivision against spectral and argument-principle counts."""

import dataclasses
import json

import numpy as np
import pytest

import jaxctcr
from jaxctcr._ctcr.curves import WindowError
from jaxctcr._ctcr.regions import StabilityMapError, stability_map, validate_map


@pytest.fixture(scope="module")
def rig_map(rig):
    return stability_map(rig, np.linspace(0, 0.18, 19), np.linspace(0, 0.17, 18))


def test_rig_nu_against_spectral_and_argument_principle_everywhere(rig, rig_map):
    g1, g2 = rig_map.tau1, rig_map.tau2
    T = np.stack(np.meshgrid(g1, g2, indexing="ij"), -1)
    spec = jaxctcr.rightmost_roots(rig, T, progress=False)
    ap = jaxctcr.count_right_roots(rig, T)
    assert spec.verified.all() and np.all(ap >= 0)
    np.testing.assert_array_equal(rig_map.nu, spec.nu)
    np.testing.assert_array_equal(rig_map.nu, ap)
    assert rig_map.nu0 == 0 and rig_map.unresolved == 0
    assert set(np.unique(rig_map.nu)) >= {0, 2, 4}
    # stable exactly where the rightmost root is in the open left half plane
    np.testing.assert_array_equal(rig_map.stable, spec.roots[..., 0].real < 0)


def test_rig_test_points_are_in_the_pocket(rig):
    """T1 (7, 7) ms and T2 (54, 48) ms are stable (Fig. 3); the pocket is bounded: NU > 0 beyond it."""
    sm = stability_map(rig, np.array([0.007, 0.054, 0.12]), np.array([0.007, 0.048, 0.03]), validate=4)
    assert sm.stable[0, 0] and sm.stable[1, 1]
    assert sm.nu[2, 2] > 0
    assert sm.validation["agree"] and sm.validation["checked"] >= 4


def test_validation_catches_a_wrong_count(rig, rig_map):
    good = stability_map(rig, rig_map.tau1[:4], rig_map.tau2[:4])
    bad = dataclasses.replace(good, nu=good.nu + 2)          # results are frozen: a corrupted copy
    with pytest.raises(StabilityMapError, match="NU disagrees"):
        validate_map(bad, 4)


def test_cross_term_and_multi_input_maps_validated():
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [1, 1]], [[1, 1, 3], [1.5], [1.0]])
    sm = stability_map(qp, np.linspace(0, 6, 16), np.linspace(0, 6, 16), validate=24)
    assert sm.validation["agree"] and len(np.unique(sm.nu)) >= 2
    A0 = np.array([[-1.0, 0.5], [0.2, -2.0]])
    A1 = np.array([[-1.0, 0.3], [0.2, -0.8]])
    A2 = np.array([[0.5, -1.0], [1.0, 0.4]])
    sm = stability_map(jaxctcr.DelaySystem(A0, [A1, A2]), np.linspace(0, 5, 16), np.linspace(0, 5, 16), validate=24)
    assert sm.validation["agree"] and sm.stable.any() and not sm.stable.all()


def test_three_delay_slice_with_crossings_on_the_way_to_the_slice():
    """tau3 fixed beyond its first crossing: NU at the slice origin comes from the one-delay path."""
    q3 = jaxctcr.QuasiPolynomial([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                                 [[1, 0.4, 4], [0.6], [0.3, 0.0], [2.5]])
    # the one-delay path tau3: 0 -> v (tau1 = tau2 = 0): its crossings are points
    line = jaxctcr.rightmost_roots(q3, np.column_stack([np.zeros(60), np.zeros(60), np.linspace(0, 3, 60)]),
                                   progress=False).nu
    assert line[0] == 0 and line.max() > 0
    v = float(np.linspace(0, 3, 60)[np.argmax(line > 0) + 2])
    sm = stability_map(q3, np.linspace(0, 3, 13), np.linspace(0, 3, 13), fix={3: v}, validate=20)
    assert sm.nu_origin > 0 and sm.nu_origin == line[np.argmax(line > 0) + 2]
    assert sm.axes == (1, 2) and sm.fixed == {3: v}
    assert sm.validation["agree"]


def test_bad_grids_and_free_delays(rig):
    with pytest.raises(WindowError, match="NaN or inf"):
        stability_map(rig, [0, np.nan], [0, 0.1])
    with pytest.raises(WindowError, match="negative"):
        stability_map(rig, [-0.1, 0.1], [0, 0.1])
    with pytest.raises(WindowError, match="empty"):
        stability_map(rig, [], [0, 0.1])
    with pytest.raises(WindowError, match="one delay use crossing_curves"):
        stability_map(jaxctcr.DelaySystem([[0.0]], [[[-1.0]]]), [0, 1], [0, 1])


def test_plot_reproduces_fig3(rig_map):
    h = rig_map.plot()
    ax = h["ax"]
    assert h["pockets"] is not None and h["kernel"] and h["offspring"] and h["arrows"] is not None
    assert len([m for m in h["marks"] if hasattr(m, "get_xdata")]) == 2          # T1 and T2
    assert "ms" in ax.get_xlabel() and "ms" in ax.get_ylabel()
    np.testing.assert_allclose(ax.get_xlim(), (0, 180))
    np.testing.assert_allclose(ax.get_ylim(), (0, 170))
    x, y = h["marks"][0].get_xdata()[0], h["marks"][0].get_ydata()[0]
    assert (x, y) == pytest.approx((7.0, 7.0))
    # kernel and offspring are drawn distinctly
    assert h["kernel"][0].get_linestyle() != h["offspring"][0].get_linestyle()
    h2 = rig_map.curves.plot()
    assert h2["kernel"] and h2["legend"] is not None


def test_map_file_gains_regions_and_curves(tmp_path, capsys, rig):
    """`jaxctcr map` writes nu, stable and curves/ next to the spectral map, and they agree."""
    import h5py
    from jaxctcr._maps.io import read_stability
    from jaxctcr.cli import main

    out = tmp_path / "m.h5"
    rc = main(["map", "cart-pendulum", "--tau1", "0:0.18:10", "--tau2", "0:0.17:9", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    info = json.loads(cap.out.strip().splitlines()[-1])
    assert info["ctcr"]["nu_mismatch_spectral"] == 0
    with h5py.File(out, "r") as fh:
        assert fh["nu"].shape == (10, 9) and fh["stable"].dtype == bool
        np.testing.assert_array_equal(fh["nu"][()], fh["nu_spectral"][()])
        np.testing.assert_array_equal(fh["stable"][()], fh["nu"][()] == 0)
        g = fh["curves"]
        keys = sorted(k for k in g if k.startswith("curve_"))
        assert keys
        c = g[keys[0]]
        P = c["omega"].shape[0]
        assert c["tau"].shape == (P, 2) and c["rt"].shape == (P, 2) and c["rt"].dtype == np.int8
        assert c["kernel"].dtype == np.uint8 and c["degenerate"].dtype == np.uint8 and c["kernel"].shape == (P,)
        np.testing.assert_allclose(g.attrs["crossing_frequencies"], [[3.951383978718627, 181.62080659298334]], rtol=1e-9)
    back = read_stability(out)
    fresh = stability_map(rig, back.tau1, back.tau2)
    np.testing.assert_array_equal(back.nu, fresh.nu)
    assert len(back.curves.curves) == len(keys)
    assert back.plot()["pockets"] is not None
    # a stand-alone file (write_stability on an empty group writes its own grids)
    from jaxctcr._maps.io import write_stability
    with h5py.File(tmp_path / "s.h5", "w") as fh:
        write_stability(fh.create_group("regions"), fresh)
    with h5py.File(tmp_path / "s.h5", "r") as fh:
        again = read_stability(fh["regions"])
    np.testing.assert_array_equal(again.nu, fresh.nu)
    for a, b in zip(again.curves.curves, fresh.curves.curves):
        np.testing.assert_array_equal(a.tau, b.tau)
        np.testing.assert_array_equal(a.rt, b.rt)
        np.testing.assert_array_equal(a.kernel, b.kernel)


def test_a_delay_the_characteristic_equation_does_not_depend_on():
    # x' = -a x(t - tau1) + 0 x(t - tau2): CE = s + a e^{-tau1 s} does not depend on tau2; the
    # crossings are the lines tau1 = (pi/2 + 2 pi k)/a (closed form), RT1 = +1, RT2 = 0.
    import jaxctcr
    a = 100.0
    g = np.linspace(0.0, 0.1, 21)
    for absent in (2, 1):
        delayed = [[[-a]], [[0.0]]] if absent == 2 else [[[0.0]], [[-a]]]
        sys_ = jaxctcr.DelaySystem([[0.0]], delayed)
        present = 3 - absent
        curves = jaxctcr.crossing_curves(sys_, ((0.0, 0.1), (0.0, 0.1)))
        np.testing.assert_allclose(curves.crossing_frequencies, [[a, a]], rtol=1e-9)
        lines = sorted(c.tau[0, present - 1] for c in curves.curves)
        np.testing.assert_allclose(lines, (np.pi / 2 + 2 * np.pi * np.arange(2)) / a, rtol=1e-9)
        for c in curves.curves:
            assert np.all(c.rt[:, present - 1] == 1) and np.all(c.rt[:, absent - 1] == 0)
            assert c.tau[:, absent - 1].min() == 0.0 and c.tau[:, absent - 1].max() == 0.1
        smap = jaxctcr.stability_map(sys_, g, g, validate=16)
        assert smap.validation["agree"]
        pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1)
        np.testing.assert_array_equal(smap.nu, jaxctcr.rightmost_roots(sys_, pts).nu)
