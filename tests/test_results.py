"""The result conventions (jaxctcr._core.results): every public result is an immutable value
with ``to_json()``, and that JSON is the one the command line prints. References: Lambert W for the
scalar roots (Corless et al. 1996; x' = -x(t - tau) has its rightmost root W_0(-tau)/tau), and each
result's own arrays for the JSON (the JSON must say what the arrays say, NaN as null)."""

import dataclasses
import json

import numpy as np
import pytest
import scipy.special

import jaxctcr
from jaxctcr import DelaySystem
from jaxctcr._core.results import jsonable

#: public result classes: (name, "dataclass" or "namedtuple")
RESULTS = [
    "StabilityMap", "CrossingCurves", "Curve", "FastGrid", "RightmostRoots", "NeutralRightmostRoots", "EssentialSpectrum", "DominantMap", "NuCrossCheck",
    "StabilityIntervals", "CrossingSet", "RootTendency", "Proposition2Check", "ScheduleResult",
    "DecayGradient", "SimulationResult", "SampledStability", "SampledComparison",
]


@pytest.mark.parametrize("name", RESULTS)
def test_results_are_immutable(name):
    cls = getattr(jaxctcr, name)
    if dataclasses.is_dataclass(cls):
        assert cls.__dataclass_params__.frozen, f"{name} must be a frozen dataclass"
    else:
        assert issubclass(cls, tuple) and hasattr(cls, "_fields"), f"{name} must be a NamedTuple"


@pytest.mark.parametrize("name", [n for n in RESULTS if n != "DecayGradient"])
def test_results_have_to_json(name):
    assert callable(getattr(getattr(jaxctcr, name), "to_json", None)), f"{name}.to_json missing"


def test_jsonable_writes_what_json_cannot():
    v = jsonable({"a": np.array([1.0, np.nan, np.inf]), "z": np.complex128(1 - 2j), 3: np.int8(4),
                  "b": np.bool_(True), "t": (np.float32(0.5), None, "x")})
    assert v == {"a": [1.0, None, None], "z": {"re": 1.0, "im": -2.0}, "3": 4, "b": True, "t": [0.5, None, "x"]}
    json.dumps(v, allow_nan=False)


def test_roots_json_says_what_the_arrays_say():
    taus = np.array([[0.5], [1.0], [2.0]])
    res = jaxctcr.rightmost_roots(DelaySystem([[0.0]], [[[-1.0]]]), taus, count=2)
    out = res.to_json()
    json.dumps(out, allow_nan=False)
    assert [o["tau"] for o in out] == taus.tolist()
    for o, tau in zip(out, taus[:, 0]):
        ref = complex(scipy.special.lambertw(-tau, 0)) / tau          # independent: Lambert W
        assert o["verified"] is True
        assert abs(o["roots"][0]["re"] - ref.real) < 1e-10 and abs(o["roots"][0]["im"] - abs(ref.imag)) < 1e-10
        assert o["nu"] == (0 if tau < np.pi / 2 else 2)
        assert o["essential_spectrum_bound"] is None and "candidates" not in o


def test_roots_json_of_an_unknown_point_has_no_nu(monkeypatch):
    res = jaxctcr.rightmost_roots(DelaySystem([[0.0]], [[[-1.0]]]), [[0.5], [1.0]], count=1)
    diag = np.array(["", "line: forced unknown by the test"], dtype=object)
    forced = dataclasses.replace(res, verified=np.array([True, False]), nu=np.array([0.0, np.nan]),
                                 roots=np.where([[True], [False]], res.roots, np.nan), diagnosis=diag)
    out = forced.to_json()
    assert out[1]["verified"] is False and out[1]["nu"] is None and out[1]["roots"] == []
    assert out[1]["candidates"][0]["re"] == pytest.approx(res.roots[1, 0].real, abs=0)
    assert out[1]["diagnosis"].startswith("line")
    assert out[0]["nu"] == 0


def test_dominant_map_json_names_the_best_certified_point():
    t1, t2 = np.linspace(0.0, 0.12, 3), np.linspace(0.0, 0.1, 3)
    dmap = jaxctcr.dominant_map(jaxctcr.cart_pendulum(), t1, t2)
    out = dmap.to_json()
    json.dumps(out, allow_nan=False)
    i = np.unravel_index(np.nanargmin(dmap.rightmost.real), dmap.rightmost.shape)
    assert out["best"]["tau"] == [t1[i[0]], t2[i[1]]]
    assert out["best"]["rightmost"]["re"] == dmap.rightmost[i].real
    assert out["points"] == 9 and out["stable_fraction"] == np.mean(dmap.stable)
    assert out["uncertified_points"] == dmap.n_unknown and out["mode"] == "robust"


def test_small_results_json_every_field():
    es = jaxctcr.essential_spectrum_bound(
        DelaySystem([[-1.0]], [[[0.2]]], neutral=[[[0.5]]]), [[1.0], [2.0]])
    out = es.to_json()
    # the scalar x' - c x'(t - tau) = ...: C_D = ln|c| / tau (Hale & Verduyn Lunel)
    assert out["taus"] == [[1.0], [2.0]]
    got = [v for v in out.values() if isinstance(v, list) and len(v) == 2 and isinstance(v[0], float)]
    assert any(np.allclose(g, np.log(0.5) / np.array([1.0, 2.0]), rtol=1e-12) for g in got)


def test_crossing_set_is_its_class():
    # it was wrapped by the x64 decorator (a function, so isinstance raised TypeError)
    cs = jaxctcr.crossing_set(DelaySystem([[0.0]], [[[-1.0]]]))
    assert isinstance(cs, jaxctcr.CrossingSet)
    intervals, omega_max, exact = cs                      # still unpacks
    # x' = -x(t - tau): the one crossing frequency is 1 rad/s (i w + e^{-i w tau} = 0 -> |w| = 1)
    assert intervals.dtype == np.float64 and np.allclose(intervals, [[1.0, 1.0]], rtol=1e-10) and exact
    assert cs.to_json()["crossing_frequencies"] == intervals.tolist()


def test_stability_map_json_and_replace():
    # x' = -x(t - tau1) - 0 x(t - tau2) ... a two-delay scalar with a closed form: x' = -0.5 x(t - tau1)
    # - 0.5 x(t - tau2) is stable at tau1 = tau2 = tau iff tau < pi/2 (it is x' = -x(t - tau) there)
    sysm = DelaySystem([[0.0]], [[[-0.5]], [[-0.5]]])
    g = np.linspace(0.0, 3.0, 7)
    smap = jaxctcr.stability_map(sysm, g, g)
    out = smap.to_json()
    json.dumps(out, allow_nan=False)
    assert out["nu0"] == 0 and out["tau1"] == [0.0, 3.0, 7]
    assert out["max_nu"] == int(smap.nu.max()) and out["stable_fraction"] == float(np.mean(smap.stable))
    diag = np.diag(smap.nu)
    np.testing.assert_array_equal(diag == 0, g < np.pi / 2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        smap.nu = smap.nu                                          # results are values
    again = dataclasses.replace(smap, validation={"checked": 0})
    assert again.validation == {"checked": 0} and smap.validation is None


def test_fast_grid_json_and_settings():
    from jaxctcr._core.grid import delay_grid
    pts = delay_grid(2, np.linspace(0.0, 0.12, 12), np.linspace(0.0, 0.1, 12))[0]
    fg = jaxctcr.fast_rightmost_grid(jaxctcr.cart_pendulum(), pts, mode="certified", coarse_stride=(4, 4))
    out = fg.to_json()
    json.dumps(out, allow_nan=False)
    assert fg.settings is fg.info
    assert out["points"] == 144 and out["certified_points"] == int(np.sum(fg.verified))
    assert out["recomputed_points"] == int(np.sum(fg.recomputed)) and out["info"]["mode"] == "certified"
