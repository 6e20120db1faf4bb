"""Figures that stand alone: the artists exist (title, legend labels, colour-bar label, axis labels
with units, the marker of the chosen point); no pixel comparisons. Plotting never computes: every
number drawn is compared with the result it was drawn from."""

import json

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import jaxctcr  # noqa: E402
from jaxctcr._core.results import RightmostRoots  # noqa: E402
from jaxctcr.cli import main  # noqa: E402


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def _legend_texts(ax):
    leg = ax.get_legend()
    assert leg is not None
    return [t.get_text() for t in leg.get_texts()]


@pytest.fixture(scope="module")
def rig():
    return jaxctcr.cart_pendulum()


@pytest.fixture(scope="module")
def roots(rig):
    # (0.026, 0): stable (NU 0); (0.1, 0.1): the pair near 3.91 + 14.9i is unstable (NU 2)
    return jaxctcr.rightmost_roots(rig, np.array([[0.026, 0.0], [0.1, 0.1]]), count=3, progress=False)


def test_spectrum_plot_draws_the_certified_roots_and_the_certificate_line(roots):
    assert roots.verified.all()
    for i in (0, 1):
        h = roots.plot(index=i)
        ax = h["ax"]
        z = roots.roots[i][np.isfinite(roots.roots[i])]
        drawn = h["roots"].get_xdata() + 1j * h["roots"].get_ydata()
        want = np.concatenate([z, np.conj(z[z.imag != 0])])             # both members of each pair
        np.testing.assert_allclose(np.sort_complex(drawn), np.sort_complex(want), rtol=0, atol=0)
        assert h["certificate_line"].get_xdata()[0] == pytest.approx(roots.certificate_line[i])
        assert h["certificate_line"].get_linestyle() == "--"
        assert h["axis"].get_xdata()[0] == 0.0
        assert h["candidates"] is None
        title = ax.get_title()
        assert f"NU = {int(roots.nu[i])}" in title
        assert ("(0.026, 0) s" if i == 0 else "(0.1, 0.1) s") in title
        assert ax.get_xlabel() == "Re s (1/s)" and ax.get_ylabel() == "Im s (1/s)"
        labels = _legend_texts(ax)
        assert "Re s = 0" in labels and any(t.startswith("certified roots") for t in labels)
        assert any(t.startswith("certificate line Re s = ") for t in labels)
    assert int(roots.nu[0]) == 0 and int(roots.nu[1]) == 2     # the rightmost pair's sign
    assert roots.roots[1, 0].real > 0 > roots.roots[0, 0].real
    with pytest.raises(IndexError, match="2 delay points"):
        roots.plot(index=2)


def test_spectrum_plot_of_an_unknown_point_says_not_certified():
    cand = np.array([[-1.0 + 2.0j, -3.0 + 0.0j]])
    res = RightmostRoots(taus=np.array([[0.1, 0.2]]), roots=np.full((1, 2), np.nan + 0j), nu=np.array([np.nan]),
                         verified=np.array([False]), multiple=np.zeros((1, 2), bool), residual=np.zeros((1, 2)),
                         order=np.array([32]), certificate_line=np.array([np.nan]), candidates=cand,
                         diagnosis=np.array(["line: the walk could not pass"], dtype=object))
    h = res.plot()
    assert h["roots"] is None and h["certificate_line"] is None
    drawn = np.sort_complex(h["candidates"].get_xdata() + 1j * h["candidates"].get_ydata())
    np.testing.assert_array_equal(drawn, np.sort_complex([-1 + 2j, -1 - 2j, -3 + 0j]))
    assert any("not certified" in t for t in _legend_texts(h["ax"]))
    assert "NU unknown (not certified: line)" in h["ax"].get_title()


def test_map_figure_stands_alone(rig):
    t1, t2 = np.linspace(0.0, 0.05, 4), np.linspace(0.0, 0.04, 3)
    dmap = jaxctcr.dominant_map(rig, t1, t2, mode="robust", progress=False)
    h = dmap.plot(points=[(0.03, 0.02)], labels=["T"], inherent=(0.007, 0.007))
    ax = h["ax"]
    assert ax.get_title().startswith("cart-pendulum rig: dominant time constant")
    assert ax.get_xlabel() == r"$\tau_1$ (ms)" and ax.get_ylabel() == r"$\tau_2$ (ms)"
    assert h["colorbar"].ax.get_ylabel() == r"dominant time constant $\gamma$ (s)"
    labels = _legend_texts(ax)
    assert "stable (colour scale)" in labels and "unstable or no value (grey)" in labels
    assert "chosen point T" in labels
    assert any(t.startswith("unreachable: below the inherent delays (7, 7) ms") for t in labels)
    (star,) = h["points"]
    assert star.get_marker() == "*" and (star.get_xdata()[0], star.get_ydata()[0]) == pytest.approx((30.0, 20.0))
    # the unreachable region: tau1 < 7 ms (all tau2) and tau2 < 7 ms (tau1 >= 7 ms)
    (a, b) = h["unreachable"]
    assert a.get_x() + a.get_width() == pytest.approx(7.0) and b.get_x() == pytest.approx(7.0)
    assert b.get_y() + b.get_height() == pytest.approx(7.0)
    # Re(s_dom) in 1/s; a window of seconds is drawn in s
    h2 = dmap.plot(quantity="re")
    assert h2["colorbar"].ax.get_ylabel() == r"Re$(s_\mathrm{dom})$ (1/s)"
    assert h2["ax"].get_title().startswith("cart-pendulum rig: rightmost root")


def test_map_figure_in_seconds_for_long_windows():
    sys1 = jaxctcr.DelaySystem([[-1.0]], [[[-0.3]], [[-0.2]]])
    dmap = jaxctcr.dominant_map(sys1, [0.5, 1.5], [0.5, 2.0], progress=False)
    h = dmap.plot(points=[(1.5, 2.0)])
    assert h["unit"] == "s" and h["ax"].get_xlabel() == r"$\tau_1$ (s)"
    assert (h["points"][0].get_xdata()[0], h["points"][0].get_ydata()[0]) == (1.5, 2.0)
    assert h["ax"].get_title().startswith("state-space system (1 states, 2 delays)")


def test_curves_figure_title_and_legend(rig):
    cc = jaxctcr.crossing_curves(rig, [(0.0, 0.18), (0.0, 0.17)])
    h = cc.plot()
    ax = h["ax"]
    assert "CTCR crossing curves" in ax.get_title() and ax.get_xlabel() == r"$\tau_1$ (ms)"
    labels = _legend_texts(ax)
    assert {"kernel (solid)", "offspring (dashed)", "RT: toward NU + 2"} <= set(labels)
    assert h["kernel"][0].get_linestyle() == "-" and h["offspring"][0].get_linestyle() == "--"


def test_stability_map_marks_the_chosen_points(rig):
    sm = jaxctcr.stability_map(rig, np.linspace(0, 0.18, 19), np.linspace(0, 0.17, 18))
    h = sm.plot(points=[(0.03, 0.007)], labels=["opt"])
    labels = _legend_texts(h["ax"])
    assert "chosen point opt" in labels and "kernel (solid)" in labels
    assert h["marks"][0].get_marker() == "*"


def test_cli_roots_and_curves_plot(tmp_path, capsys):
    png = tmp_path / "r.png"
    assert main(["roots", "cart-pendulum", "--tau", "0.026", "0", "--plot", str(png)]) == 0
    assert png.stat().st_size > 0
    assert "tau = (0.026, 0) s   NU = 0" in capsys.readouterr().out
    assert main(["roots", "cart-pendulum", "--tau", "0.026", "0", "--plot", str(png)]) == 2    # exists
    assert "--overwrite" in capsys.readouterr().err
    png2 = tmp_path / "c.png"
    assert main(["curves", "cart-pendulum", "--window", "0:0.18", "0:0.17", "--plot", str(png2)]) == 0
    assert png2.stat().st_size > 0
    assert main(["curves", "cart-pendulum", "--window", "0:0.18", "0:0.17", "--plot", str(tmp_path / "c.txt")]) == 2
    capsys.readouterr()


def test_schedule_figure_marks_the_optimum(rig):
    res = jaxctcr.schedule(rig, [0.007, 0.007], [(0.0, 0.05), (0.0, 0.04)], grid=12)
    h = res.plot()
    labels = _legend_texts(h["ax"])
    assert "schedule's optimum (chosen point)" in labels and "stable (colour scale)" in labels
    (star,) = h["chosen"]
    assert (star.get_xdata()[0], star.get_ydata()[0]) == pytest.approx(tuple(np.asarray(res.tau) * 1e3))
    json.dumps(res.to_json())


def test_spectrum_plot_of_a_neutral_point_draws_the_essential_spectrum_bound():
    # x'(t) - 0.5 x'(t - tau1) = -x(t) + 0.3 x(t - tau2): C_D = ln(0.5) / tau1 (closed form)
    neutral = jaxctcr.DelaySystem([[-1.0]], [[[0.0]], [[0.3]]], neutral=[[[0.5]], [[0.0]]])
    res = jaxctcr.rightmost_roots(neutral, [[0.5, 1.0]], count=2)
    h = res.plot()
    assert h["essential_spectrum_bound"].get_xdata()[0] == pytest.approx(np.log(0.5) / 0.5, rel=1e-9)
    assert any(t.startswith("essential spectrum bound C_D") for t in _legend_texts(h["ax"]))
