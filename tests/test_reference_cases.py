"""Published and analytic reference cases (tests/reference_cases/, see its README.md).

Each case is a jaxctcr system file ``<name>.json`` and ``<name>.expected.json`` with the expected
values, their source (paper/equation, peer tool repo/file, closed form, or the independent numpy
reference of ``reference_cases/_reference.py``) and the tolerance the source's digits allow.
Every point of these well-posed cases must come back *verified* and match: a point reported
unverified is a failure, not a pass.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import math
import os

import numpy as np
import pytest
import scipy.special

import jaxctcr

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "reference_cases")
NAMES = sorted(f[: -len(".expected.json")] for f in os.listdir(HERE) if f.endswith(".expected.json"))


def _load_reference_module():
    spec = importlib.util.spec_from_file_location("_jaxctcr_reference_cases_ref", os.path.join(HERE, "_reference.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


REF = _load_reference_module()


@functools.lru_cache(maxsize=None)
def case(name):
    with open(os.path.join(HERE, f"{name}.expected.json"), encoding="utf-8") as fh:
        exp = json.load(fh)
    return jaxctcr.load_system(os.path.join(HERE, f"{name}.json")), exp


@functools.lru_cache(maxsize=None)
def rightmost(name):
    """One batched rightmost_roots call per case (all its points; k = the longest expected list)."""
    system, exp = case(name)
    pts = [p for p in exp["points"] if p.get("rightmost")]
    k = max(len(p["rightmost"]) for p in pts)
    taus = np.array([p["taus"] for p in pts], dtype=float)
    return pts, jaxctcr.rightmost_roots(system, taus, count=k)


def _tol(exp, point, i):
    per = point.get("rightmost_tol")
    return float(per[i]) if per else float(exp["tol"]["root"])


def _describe(res, p):
    nu = int(res.nu[p]) if np.isfinite(res.nu[p]) else None
    return (f"taus={res.taus[p].tolist()} roots={np.round(res.roots[p], 10).tolist()} nu={nu} "
            f"verified={bool(res.verified[p])} order={int(res.order[p])}")


def test_at_least_fourteen_cases_with_sources():
    assert len(NAMES) >= 14, NAMES
    for name in NAMES:
        _, exp = case(name)
        assert exp["source"] and all(isinstance(s, str) and s for s in exp["source"]), name
        assert "note" in exp["tol"], name
        for p in exp["points"]:
            assert p["reference"].split()[0] in ("printed", "closed-form", "numpy-reference"), (name, p)


@pytest.mark.parametrize("name", NAMES)
def test_rightmost_roots(name):
    """Certified, and the expected rightmost roots (one per pair, Im >= 0) are found within the
    source's tolerance with no root further right; NU and stability where the source gives them."""
    _, exp = case(name)
    pts, res = rightmost(name)
    problems = []
    for p, point in enumerate(pts):
        expected = [complex(*r) for r in point["rightmost"]]
        if any(e.real == 0.0 for e in expected) and not bool(res.verified[p]):
            # a root on the imaginary axis (a Hopf point of the source, its delays as printed): where
            # no count proves either side the point is on-axis (unknown), its candidates the
            # expected roots; where the printed delays put the root provably off the axis, the
            # point is certified and checked as any other below
            if not str(res.diagnosis[p]).startswith("on-axis:"):
                problems.append(f"a root on the axis, not certified and not on-axis: {_describe(res, p)} "
                                f"{res.diagnosis[p]}")
                continue
            cand = np.asarray(res.candidates[p])
            for i, e in enumerate(expected):
                tol = _tol(exp, point, i) * max(1.0, abs(e))
                if not np.nanmin(np.abs(cand - e)) <= tol:
                    problems.append(f"expected root {e:.10g} (tol {tol:.1e}) not among the candidates {cand}")
            continue
        if not bool(res.verified[p]):
            problems.append(f"not verified: {_describe(res, p)}")
            continue
        got = np.asarray(res.roots[p])
        for i, e in enumerate(expected):
            tol = _tol(exp, point, i) * max(1.0, abs(e))
            d = np.abs(got - e)
            if not (np.nanmin(d) <= tol if np.any(np.isfinite(d)) else False):
                problems.append(f"expected root {e:.10g} (tol {tol:.1e}) not among {_describe(res, p)}")
        # nothing further right than the expected rightmost root
        top = max(e.real for e in expected)
        tol0 = _tol(exp, point, 0) * max(1.0, abs(expected[0]))
        if not np.isfinite(got[0]) or got[0].real > top + tol0:
            problems.append(f"rightmost {got[0]:.10g} lies right of the expected {top:.10g}: {_describe(res, p)}")
        if point.get("nu") is not None and int(res.nu[p]) != point["nu"]:
            problems.append(f"NU {int(res.nu[p])} != {point['nu']}: {_describe(res, p)}")
        if point.get("stable") is not None and bool(res.nu[p] == 0 and got[0].real < 0) != point["stable"]:
            problems.append(f"stable should be {point['stable']}: {_describe(res, p)}")
    assert not problems, f"{name} ({exp['source'][0][:80]}...):\n  " + "\n  ".join(problems)


COUNT_CASES = [n for n in NAMES if any(p.get("counts") for p in case(n)[1]["points"])]


@pytest.mark.parametrize("name", COUNT_CASES)
def test_counts_right_of_lines(name):
    """Argument-principle counts right of vertical lines: exact integers from the source."""
    system, exp = case(name)
    taus, sigmas, want = [], [], []
    for point in exp["points"]:
        for c in point.get("counts", []):
            taus.append(point["taus"])
            sigmas.append(c["sigma"])
            want.append(c["count"])
    got = jaxctcr.count_right_roots(system, np.array(taus), sigma=np.array(sigmas))
    assert np.asarray(got).tolist() == want, list(zip(taus, sigmas, want, np.asarray(got).tolist()))


# --------------------------------------------------------------------------------------------
# Grid paths: dominant_map (robust and certified) and the CTCR NU map against analytic / numpy NU
# --------------------------------------------------------------------------------------------

def _grid_case(name):
    system, exp = case(name)
    g = exp["grid"]
    if "nu_grid" in g:
        nu = np.array(g["nu_grid"])
    else:
        nu = np.full((len(g["tau1"]), len(g["tau2"])), g["nu"])
    return system, np.array(g["tau1"]), np.array(g["tau2"]), nu


GRID_CASES = [n for n in NAMES if "grid" in case(n)[1]]


@pytest.mark.parametrize("mode", ["robust", "certified"])
@pytest.mark.parametrize("name", GRID_CASES)
def test_dominant_map(name, mode):
    system, g1, g2, nu = _grid_case(name)
    dm = jaxctcr.dominant_map(system, g1, g2, mode=mode)
    bad = []
    for i in range(g1.size):
        for j in range(g2.size):
            ok = bool(dm.verified[i, j]) and int(dm.nu_spectral[i, j]) == nu[i, j] \
                and bool(dm.stable[i, j]) == (nu[i, j] == 0)
            if not ok:
                bad.append(f"({g1[i]}, {g2[j]}): verified={bool(dm.verified[i, j])} nu={dm.nu_spectral[i, j]} "
                           f"(want {nu[i, j]}) stable={bool(dm.stable[i, j])} s={dm.rightmost[i, j]:.6g}")
    assert not bad, f"{name} {mode}: {len(bad)} of {nu.size} points wrong:\n  " + "\n  ".join(bad)


@pytest.mark.parametrize("name", GRID_CASES)
def test_stability_map_ctcr(name):
    system, g1, g2, nu = _grid_case(name)
    smap = jaxctcr.stability_map(system, g1, g2)
    assert np.array_equal(np.asarray(smap.nu), nu), (np.asarray(smap.nu).tolist(), nu.tolist())


def test_hale_huang_crossing_curves_pass_through_closed_form_points():
    """Every closed-form crossing point (law of cosines) lies on a CTCR curve, at the same omega."""
    system, exp = case("hale_huang_two_delay")
    cc = jaxctcr.crossing_curves(system, exp["window"])
    omega, tau, _, _, _ = cc.points()
    tol = exp["tol"]["crossing_tau"]
    missing = []
    for cr in exp["crossings"]:
        x = np.array([cr["tau1"], cr["tau2"]])
        d = np.hypot(*(tau[:, :2] - x).T) if len(omega) else np.array([np.inf])
        i = int(np.argmin(d))
        if not (d[i] <= tol and abs(omega[i] - cr["omega"]) <= 1e-2 * cr["omega"]):
            missing.append((cr, float(d[i]), float(omega[i]) if len(omega) else None))
    assert not missing, missing


def test_cooke_grossman_switches_one_delay():
    """One delay: the crossing delays (stability switches) of the closed form, as CTCR points."""
    system, exp = case("cooke_grossman_stabilisation")
    switches = [s for s in exp["switches"] if s["tau"] <= 7.0]
    cc = jaxctcr.crossing_curves(system, [[0.0, 7.0]])
    omega, tau, rt, _, _ = cc.points()
    got = sorted(zip(tau[:, 0], omega, rt[:, 0]))
    assert len(got) == len(switches), (got, switches)
    for (t, w, r), s in zip(got, switches):
        assert abs(t - s["tau"]) < 1e-8 and abs(w - s["omega"]) < 1e-8 and int(r) == s["direction"], (t, w, r, s)


# --------------------------------------------------------------------------------------------
# The references themselves: closed forms recomputed, the numpy reference re-run on cheap cases
# --------------------------------------------------------------------------------------------

def test_closed_forms_recomputed():
    # long delays: s = 1 + W_0(-0.5 tau e^{-tau}) / tau
    _, exp = case("long_delay_lambert")
    for p in exp["points"]:
        tau = p["taus"][0]
        s = 1 + complex(scipy.special.lambertw(-0.5 * tau * math.exp(-tau), 0)) / tau
        assert abs(s - complex(*p["rightmost"][0])) < 1e-12
    # Hayes: x' = -x(t - pi/2) has the roots +-i exactly
    s = 1j
    assert abs(s + np.exp(-s * math.pi / 2)) < 1e-15
    # the double root of x' = -(1/e) x(t - 1): CE(-1) = CE'(-1) = 0
    s = -1.0
    assert abs(s + math.exp(-s) / math.e) < 1e-15 and abs(1 - math.exp(-s) / math.e) < 1e-15
    # the non-semisimple Hopf point of the neuron demo: s + 1/2 + e^{-s tau} = 0 at i sqrt(3)/2
    _, exp = case("ddebiftool_neuron_nonsemisimple")
    ts, w = exp["points"][0]["taus"][2], exp["points"][0]["rightmost"][0][1]
    assert abs(1j * w + 0.5 + np.exp(-1j * w * ts)) < 1e-14
    # Hale-Huang crossing points
    system, exp = case("hale_huang_two_delay")
    for cr in exp["crossings"]:
        s = 1j * cr["omega"]
        assert abs(s + 1.0 + 2.0 * np.exp(-s * cr["tau1"]) + 1.5 * np.exp(-s * cr["tau2"])) < 1e-12


@pytest.mark.parametrize("name,point", [("tds_control_example_2_1", 0), ("ddebiftool_neuron_stst", 0),
                                        ("dense_n8_m2", 0), ("hale_huang_two_delay", 3)])
def test_numpy_reference_reproduces_stored_values(name, point):
    _, exp = case(name)
    p = exp["points"][point]
    ref = REF.load(name)
    roots = ref.roots(p["taus"], N=32, keep=12)
    for r in p["rightmost"]:
        assert np.min(np.abs(roots - complex(*r))) < 1e-9 * max(1, abs(complex(*r))), (r, roots[:4])
    assert REF.nu_from_roots(roots) == p["nu"]
