"""The delay margin along a ray (jaxctcr._ctcr.margin) against closed forms, the one-delay CTCR
intervals and the certified spectral rightmost root."""

import json
import math
import os

import numpy as np
import pytest

import jaxctcr
from jaxctcr._core.feedback import feedback_from_json
from jaxctcr._ctcr.margin import DelayMargin, MarginError, delay_margin

EXAMPLES = os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback")


def _example(name):
    with open(os.path.join(EXAMPLES, name + ".json"), encoding="utf-8") as fh:
        return feedback_from_json(json.load(fh), source=name)


def test_scalar_closed_form_every_crossing():
    a = 1.3
    res = delay_margin(jaxctcr.DelaySystem([[0.0]], [[[-a]]]), [0.0], [1.0], t_max=12.0)
    expect = [(math.pi / 2 + 2 * math.pi * k) / a for k in range(3)]       # tau_k = (pi/2 + 2 pi k) / a
    assert [c["t"] for c in res.crossings] == pytest.approx(expect, rel=1e-12)
    assert all(c["omega"] == pytest.approx(a, rel=1e-12) and c["root_tendency"] == 1 for c in res.crossings)
    assert res.margin == pytest.approx(math.pi / (2 * a), rel=1e-12) and res.stable_at_start is True
    assert isinstance(res, DelayMargin)
    with pytest.raises(Exception):
        res.margin = 0.0


def test_two_delays_depending_on_their_sum():
    a = 1.3
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 1]], [[1.0, 0.0], [a]])     # s + a e^{-s (tau1 + tau2)}
    star = math.pi / (2 * a)
    along = delay_margin(qp, [0.1, 0.2], [1.0, 1.0])
    assert along.margin == pytest.approx((star - 0.3) / 2, rel=1e-12)
    np.testing.assert_allclose(along.tau.sum(), star, rtol=1e-12)
    one = delay_margin(qp, [0.1, 0.2], [0.0, 2.0])
    assert one.margin == pytest.approx((star - 0.3) / 2, rel=1e-12) and one.omega == pytest.approx(a, rel=1e-12)
    js = json.loads(json.dumps(one.to_json(), allow_nan=False))
    assert js["margin"] == pytest.approx(one.margin) and js["tau"][1] == pytest.approx(0.2 + 2 * one.margin)


@pytest.mark.parametrize("name, at, direction", [
    ("rig", (0.02, 0.02), (1.0, 0.5)),
    ("cross_term", (0.1, 0.1), (1.0, 2.0)),
    ("cart_pendulum_place", (0.01, 0.0), (0.0, 1.0)),
])
def test_the_spectral_rightmost_root_changes_sign_across_the_margin(name, at, direction):
    sys = _example(name)
    res = delay_margin(sys, at, direction)
    assert res.margin is not None and res.stable_at_start is True and res.root_tendency == 1
    d = np.asarray(direction)
    eps = 1e-4 * res.margin
    pts = np.array([np.asarray(at) + (res.margin + k * eps) * d for k in (-1, 0, 1)])
    rr = jaxctcr.rightmost_roots(sys, pts, count=1)
    assert rr.verified[0] and rr.verified[2]
    re = rr.roots[:, 0].real
    assert re[0] < 0 < re[2], re
    # at the margin itself the root is on the axis within its error bound: on-axis, never a proven NU
    assert rr.verified[1] or str(rr.diagnosis[1]).startswith("on-axis"), rr.diagnosis[1]
    mid = rr.roots[1, 0] if rr.verified[1] else rr.candidates[1, 0]
    assert abs(mid.real) < 1e-7 * res.omega
    assert mid.imag == pytest.approx(res.omega, rel=1e-7)


@pytest.mark.parametrize("name, fixed, hi", [("cross_term", 1.5, 3.0), ("rig", 0.05, 0.2)])
def test_agrees_with_the_one_delay_intervals(name, fixed, hi):
    sys = _example(name)
    iv = jaxctcr.stability_intervals(sys, (0.0, hi), fix={2: fixed}, check=False)
    res = delay_margin(sys, [0.0, fixed], [1.0, 0.0], t_max=hi)
    switches = [s["tau"] for s in iv.switches]
    assert len(switches) >= 1
    assert [c["t"] for c in res.crossings] == pytest.approx(switches, rel=1e-8)
    assert [c["omega"] for c in res.crossings] == pytest.approx([s["omega"] for s in iv.switches], rel=1e-8)
    assert [c["root_tendency"] for c in res.crossings] == [s["rt"] for s in iv.switches]
    if iv.delay_margin is not None:
        assert res.stable_at_start and res.margin == pytest.approx(iv.delay_margin, rel=1e-9)
    else:
        assert res.stable_at_start is False


def test_none_found_and_bad_requests():
    # x' = -2 x - x(t - tau): delay-independently stable (|a| > |b|): no crossing
    res = delay_margin(jaxctcr.DelaySystem([[-2.0]], [[[-1.0]]]), [0.0], [1.0], t_max=5.0)
    assert res.margin is None and res.crossings == [] and "no imaginary-axis root" in res.describe()
    sys = _example("cross_term")
    for kw, match in [(dict(at=[0.1], direction=[1, 0]), "last axis of length 2"),
                      (dict(at=[0.1, 0.1], direction=[0, 0]), "all zeros"),
                      (dict(at=[0.0, 0.1], direction=[-1, 0]), "negative at once"),
                      (dict(at=[0.1, 0.1], direction=[1, np.nan]), "finite"),
                      (dict(at=[0.1, 0.1], direction=[1, 0], t_max=-1), "t_max")]:
        with pytest.raises(ValueError, match=match) as exc:
            delay_margin(sys, **kw)
        assert "\n" not in str(exc.value)
    assert issubclass(MarginError, jaxctcr.JaxctcrError)


def test_neutral_scalar_closed_form():
    # x' - c x'(t - tau) = -a x - b x(t - tau): |i w + a| = |b - c i w| gives w^2 = (b^2 - a^2) / (1 - c^2)
    a, b, c = 1.0, 2.0, 0.3
    sys = jaxctcr.DelaySystem([[-a]], [[[-b]]], neutral=[[[c]]])
    w = math.sqrt((b * b - a * a) / (1 - c * c))
    phase = np.angle(-(1j * w + a) / (b - 1j * c * w))          # e^{-i w tau} = that
    tau = ((-phase) % (2 * math.pi)) / w
    res = delay_margin(sys, [0.0], [1.0], t_max=3.0, check_start=False)
    assert res.stable_at_start is None
    assert res.margin == pytest.approx(tau, rel=1e-11) and res.omega == pytest.approx(w, rel=1e-11)
    assert res.root_tendency == 1


def test_an_unstable_start_is_not_called_a_margin():
    a = 1.3
    res = delay_margin(jaxctcr.DelaySystem([[0.0]], [[[-a]]]), [2.0], [1.0], t_max=5.0)
    assert res.stable_at_start is False
    assert res.margin == pytest.approx((math.pi / 2 + 2 * math.pi) / a - 2.0, rel=1e-12)
    assert "not a delay margin" in res.describe()


def test_three_delays_along_a_ray():
    a = 0.9
    qp = jaxctcr.QuasiPolynomial([[0, 0, 0], [1, 1, 1]], [[1.0, 0.0], [a]])   # s + a e^{-s (tau1 + tau2 + tau3)}
    res = delay_margin(qp, [0.1, 0.0, 0.2], [0.5, 1.0, 0.5], check_start=False)
    assert res.margin == pytest.approx((math.pi / (2 * a) - 0.3) / 2.0, rel=1e-12)


def test_plots_name_their_axes_in_seconds():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = 1.3
    one = delay_margin(jaxctcr.DelaySystem([[0.0]], [[[-a]]]), [0.0], [1.0], t_max=6.0, check_start=False)
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 1]], [[1.0, 0.0], [a]])
    two = delay_margin(qp, [0.1, 0.2], [1.0, 1.0], check_start=False)
    for res, xlabel in ((one, "t (delays = at + t d, s)"), (two, r"$\tau_1$ (s)")):
        out = res.plot()
        assert out["ax"].get_xlabel() == xlabel and f"{res.margin:.6g}" in out["ax"].get_title()
        assert out["ax"].get_legend() is not None
        plt.close(out["fig"])
