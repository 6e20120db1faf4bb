"""Writes the reference cases: ``<name>.json`` (a jaxctcr system file) and
``<name>.expected.json`` (expected values, their source and tolerances).

    cd tests/reference_cases && python _generate.py

Nothing here imports jaxctcr. Expected values come from (field "reference" of each point):
  * "printed":      digits printed by the source (paper, manual, a peer tool's demo output or test),
  * "closed-form":  an explicit formula (Lambert W via scipy.special.lambertw, law of cosines, ...),
  * "numpy-reference": the independent numpy collocation + Newton of ``_reference.py`` at N and
    1.5 N, confirmed by a numpy argument-principle count.
Where a printed value exists it is checked here against the numpy reference too (the generator
stops if they disagree beyond the printed digits).
"""

from __future__ import annotations

import json
import math
import os
import warnings

import numpy as np
import scipy.optimize
import scipy.special

from _reference import HERE, RefSystem, nu_from_roots

warnings.simplefilter("ignore")

E = math.e
CASES: dict[str, dict] = {}


def fold(roots):
    """One member per conjugate pair (Im >= 0), deduplicated, sorted by Re descending."""
    out = []
    for r in sorted((complex(r.real, abs(r.imag)) for r in roots), key=lambda r: -r.real):
        if all(abs(r - q) > 1e-12 * max(1.0, abs(r)) for q in out):
            out.append(r)
    return out


def c2l(z):
    return [float(z.real), float(z.imag)]


def lambert_roots(alpha, beta, tau, K=400):
    """Every root of s - alpha - beta e^{-s tau} = 0 with |branch| < K:
    s = alpha + W_k(beta tau e^{-alpha tau}) / tau (Corless et al. 1996; Asl & Ulsoy 2003)."""
    x = beta * tau * math.exp(-alpha * tau)
    roots = [alpha + complex(scipy.special.lambertw(x, k)) / tau for k in range(-K, K)]
    return roots


def ref_point(system: RefSystem, tau, k, N=48, sigma_check=True, keep=None):
    """k rightmost roots and NU from the numpy reference, NU confirmed by an argument-principle
    count at sigma = 0 and the absence of missed roots by a count right of the k-th root."""
    rt = system.roots(tau, N=N, keep=keep or max(3 * k, 12))
    nu = nu_from_roots(rt)
    if sigma_check:
        z, step = system.count_right(tau, 0.0)
        assert abs(z - nu) < 0.25 and step < 1.0, (tau, z, nu, step)
        # no root missed right of the k-th: a line between the k-th and the (k+1)-th root
        if len(rt) > k and rt[k - 1].real > -20:
            line = max(0.5 * (rt[k - 1].real + rt[k].real), rt[k - 1].real - 0.5)
            z2, _ = system.count_right(tau, line)
            expected = sum(1 if abs(r.imag) < 1e-9 else 2 for r in rt[:k])
            assert abs(z2 - expected) < 0.25, (tau, z2, expected, rt[: k + 1])
    return rt, nu


def write(name, system_json, expected):
    with open(os.path.join(HERE, f"{name}.json"), "w", encoding="utf-8") as fh:
        json.dump(system_json, fh, indent=1)
        fh.write("\n")
    expected = {"name": name, **expected}
    with open(os.path.join(HERE, f"{name}.expected.json"), "w", encoding="utf-8") as fh:
        json.dump(expected, fh, indent=1)
        fh.write("\n")
    CASES[name] = expected


def scalar(a0, bs):
    return {"kind": "state-space", "A0": [[float(a0)]], "delayed": [[[float(b)]] for b in bs]}


# ------------------------------------------------------------------------------------------
# 1. long delay, exponentially small delayed term: x' = x - 0.5 x(t - tau)
# ------------------------------------------------------------------------------------------
def case_long_delay():
    points = []
    for tau in (5.0, 10.0, 20.0):
        roots = lambert_roots(1.0, -0.5, tau)
        rm = fold(roots)[:2]
        nu = sum(1 for r in roots if r.real > 0)
        points.append({"taus": [tau], "rightmost": [c2l(r) for r in rm], "nu": nu, "stable": nu == 0,
                       "reference": "closed-form"})
    write("long_delay_lambert", scalar(1.0, [-0.5]), {
        "description": "x' = x - 0.5 x(t - tau), tau = 5, 10, 20 s: the delayed term is ~e^{-20} at the "
                       "rightmost root, which is real and near s = 1 (unstable, NU = 1).",
        "source": ["jaxctcr regression case (analytic case: reported -0.036, NU 0 by the unfixed code)",
                   "closed form s = 1 + W_k(-0.5 tau e^{-tau}) / tau, k in [-400, 400) "
                   "(Corless et al., Adv. Comput. Math. 5 (1996); Asl & Ulsoy, J. Dyn. Sys. Meas. Control 125 (2003))"],
        "category": ["long delays / exponentially small terms", "unstable at zero delay"],
        "points": points,
        "tol": {"root": 1e-9, "note": "closed form in double precision (scipy lambertw, ~1e-15); the root is "
                                      "simple, so a Newton-polished root is good to ~1e-12: 1e-9 leaves room."},
    })


# ------------------------------------------------------------------------------------------
# 2. x' = x - 0.3 x(t - tau1) - 0.3 x(t - tau2): NU = 1 for every delay pair
# ------------------------------------------------------------------------------------------
def case_two_delay_nu_one():
    def real_root(t1, t2):
        f = lambda s: s - 1 + 0.3 * math.exp(-s * t1) + 0.3 * math.exp(-s * t2)
        return scipy.optimize.brentq(f, 0.0, 1.0, xtol=1e-15, rtol=1e-15)

    points = []
    for t1, t2 in [(0.0, 0.0), (0.5, 2.0), (3.0, 7.0), (10.0, 20.0), (20.0, 35.0)]:
        s = real_root(t1, t2)
        points.append({"taus": [t1, t2], "rightmost": [[s, 0.0]], "nu": 1, "stable": False,
                       "reference": "closed-form"})
    write("two_delay_nu_one", scalar(1.0, [-0.3, -0.3]), {
        "description": "x' = x - 0.3 x(t - tau1) - 0.3 x(t - tau2): NU = 1 at every delay pair (s = 0.4 at "
                       "zero delay; no crossing since |i w - 1| >= 1 > 0.6). The one unstable root is real "
                       "(a complex one would come with its conjugate) and is the unique root of "
                       "s - 1 + 0.3 e^{-s tau1} + 0.3 e^{-s tau2} in (0, 1] (brentq).",
        "source": ["jaxctcr regression case (analytic case; dominant_map called 4 of 9 points of a 3x3 grid stable)",
                   "closed form: NU argument above; root by scipy.optimize.brentq to 1e-15"],
        "category": ["long delays / exponentially small terms", "unstable at zero delay", "CTCR cross-check"],
        "points": points,
        "grid": {"tau1": [0.0, 10.0, 20.0], "tau2": [0.0, 15.0, 30.0], "nu": 1, "stable": False,
                 "note": "every point of the 3x3 grid has NU = 1 (analytic)"},
        "tol": {"root": 1e-9, "note": "brentq to 1e-15 on a simple real root"},
    })


# ------------------------------------------------------------------------------------------
# 3. QPmR large benchmark: 8 delays, degree 8 (Vyhlidal & Zitek)
# ------------------------------------------------------------------------------------------
def case_qpmr():
    delays = [24.99, 23.35, 19.9, 18.52, 13.32, 10.33, 8.52, 4.61]
    coefs = [[51.7, 0, 0, 0, 0, 0, 0, 0, 0],
             [1.5, -0.1, 0.04, 0.03, 0, 0, 0, 0, 0],
             [0, 0, 0, 0.5, 0, 0, 0, 0, 0],
             [0, 25.2, 0, -0.9, 0.2, 0.15, 0, 0, 0],
             [7.2, -1.4, 0, 0, 0.1, 0, 0.8, 0, 0],
             [0, 19.3, 2.1, 0, -8.7, 0, 0, 0, 0],
             [0, 6.7, 0, 0, 0, -1.1, 0, 1, 0],
             [29.1, 0, 0, 0, 0, 0, 0, 0, 0],
             [0, -1.8, 0.001, 0, 0, -12.8, 0, 1.7, 0.2]]       # rows: delays above, then 0; s^0 first
    terms = []
    for i, row in enumerate(coefs):
        e = [0] * 8
        if i < 8:
            e[i] = 1
        c = list(np.trim_zeros(np.array(row[::-1], dtype=float), "f"))
        terms.append({"exponents": e, "coeffs": [float(v) for v in c]})
    sysj = {"kind": "quasi-polynomial", "terms": terms}
    ref = RefSystem(sysj)
    rt, nu = ref_point(ref, delays, 6, N=64, keep=24)
    # a second delay point: all delays halved
    half = [d / 2 for d in delays]
    rt2, nu2 = ref_point(ref, half, 6, N=64, keep=24)
    write("qpmr_vyhlidal_8delay", sysj, {
        "description": "The large retarded QPmR benchmark: a degree-8 quasi-polynomial with 8 incommensurate "
                       "delays (4.61 ... 24.99 s); 14 roots in Re s > 0, the rightmost s = 2.4252 lies where "
                       "e^{-s tau} ~ e^{-60}.",
        "source": ["T. Vyhlidal, P. Zitek, 'Mapping based algorithm for large-scale computation of quasi-polynomial "
                   "zeros', IEEE Trans. Autom. Control 54(1) (2009) 171-177, the large retarded example; as coded in "
                   "LockeErasmus/qpmr src/qpmr/quasipoly/examples.py vyhlidal2014qpmr_02 and "
                   "notes/05_vyhlidal2014/example02.py (coefs[i, j]: s^j of delay i)",
                   "expected roots: tests/reference_cases/_reference.py (numpy collocation N = 64 and 96 + Newton "
                   "on the quasi-polynomial; NU confirmed by a numpy argument-principle count)"],
        "category": ["many delays (>= 8) on a high-degree quasi-polynomial", "long delays / exponentially small terms",
                     "unstable at zero delay"],
        "points": [
            {"taus": delays, "rightmost": [c2l(r) for r in rt[:6]], "nu": nu, "stable": False,
             "reference": "numpy-reference"},
            {"taus": half, "rightmost": [c2l(r) for r in rt2[:6]], "nu": nu2, "stable": nu2 == 0,
             "reference": "numpy-reference"},
        ],
        "tol": {"root": 1e-7, "note": "two independent Newton-polished computations of simple roots agree to "
                                      "~1e-12; 1e-7 (relative to max(1, |s|)) covers conditioning."},
        "remark": "LockeErasmus/qpmr notes/journal2025/example01.ipynb prints a different list (2.395, 0.596, "
                  "0.550+-0.523i, ...) for this input; both the numpy reference here and the delay-free factor "
                  "(p0 has a root at 2.42524 and the delayed terms are ~1e-26 there) give 2.42524, so the printed "
                  "notebook output is not used.",
    })


# ------------------------------------------------------------------------------------------
# 4. TDS-CONTROL manual Example 2.1 (Verheyden, Luzyanina & Roose 2008, Sec. 6.1)
# ------------------------------------------------------------------------------------------
def case_tds_control():
    A0 = [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -10, -4], [0, 0, 4, -10]]
    A1 = [[3, 3, 3, 3], [0, -1.5, 0, 0], [0, 0, 3, -5], [0, 5, 5, 5]]
    sysj = {"kind": "state-space", "A0": [[float(v) for v in r] for r in A0],
            "delayed": [[[float(v) for v in r] for r in A1]]}
    ref = RefSystem(sysj)
    rt, nu = ref_point(ref, [1.0], 3)
    printed = 0.6176424667764324
    assert abs(rt[0] - printed) < 1e-10, rt[0]
    ev0 = np.linalg.eigvals(np.array(A0, float) + np.array(A1, float))
    write("tds_control_example_2_1", sysj, {
        "description": "x' = A0 x + A1 x(t - 1), n = 4 (unstable: A0 + A1 has eigenvalue 2 at zero delay); "
                       "rightmost root 0.6176424667764324 (real), NU = 3.",
        "source": ["K. Verheyden, T. Luzyanina, D. Roose, 'Efficient computation of characteristic roots of delay "
                   "differential equations using LMS methods', J. Comput. Appl. Math. 214 (2008), Sec. 6.1",
                   "P. Appeltans, W. Michiels, TDS-CONTROL manual (2023), Example 2.1",
                   "printed rightmost root: LockeErasmus/tdcpy tests/stability/test_rightmost_root.py "
                   "(rmr = 0.6176424667764324, checked there to rtol 1e-6)",
                   "NU and the next roots: tests/reference_cases/_reference.py"],
        "category": ["published rightmost roots with printed digits", "unstable at zero delay"],
        "zero_delay_eigenvalues": [c2l(v) for v in fold(ev0)],
        "points": [{"taus": [1.0], "rightmost": [c2l(r) for r in rt[:3]], "nu": nu, "stable": False,
                    "reference": "printed (rightmost, 16 digits) + numpy-reference (others, NU)"}],
        "tol": {"root": 1e-9, "note": "the printed value has 16 digits and the numpy reference agrees to 1e-12; "
                                      "1e-9 for the simple roots."},
    })


# ------------------------------------------------------------------------------------------
# 5-8. DDE-BIFTOOL neuron demo (Shayer & Campbell 2000), linearised at the trivial equilibrium
# ------------------------------------------------------------------------------------------
def neuron(a21, kappa=0.5, beta=-1.0, a12=1.0):
    # x1' = -k x1 + beta x1(t - tau_s) + a12 x2(t - tau2);  x2' = -k x2 + beta x2(t - tau_s) + a21 x1(t - tau1)
    # delays (tau1, tau2, tau_s) = par(5), par(6), par(7) (neuron_tau = [5, 6, 7]; tanh'(0) = 1)
    return {"kind": "state-space", "A0": [[-kappa, 0.0], [0.0, -kappa]],
            "delayed": [[[0.0, 0.0], [a21, 0.0]], [[0.0, a12], [0.0, 0.0]], [[beta, 0.0], [0.0, beta]]]}


NEURON_SRC = ("DDE-BIFTOOL demos/neuron (DDE-BifTool/DDE-Biftool): demo1_funcs.m (right-hand side, "
              "par = [kappa, beta, a12, a21, tau1, tau2, tau_s]); model of L. P. Shayer, S. A. Campbell, SIAM J. "
              "Appl. Math. 61 (2000) 673-700; linearisation at x = 0 (tanh'(0) = 1)")


def case_neuron():
    # 5. steady state at a21 = 2.34: "one unstable real mode"
    sysj = neuron(2.34)
    ref = RefSystem(sysj)
    taus = [0.2, 0.2, 1.5]
    rt, nu = ref_point(ref, taus, 3)
    assert nu == 1 and abs(rt[0].imag) < 1e-12
    write("ddebiftool_neuron_stst", sysj, {
        "description": "DDE-BIFTOOL neuron demo, trivial equilibrium at kappa = 0.5, beta = -1, a12 = 1, a21 = 2.34, "
                       "tau1 = tau2 = 0.2, tau_s = 1.5: one unstable real mode (NU = 1).",
        "source": [NEURON_SRC,
                   "DDE-BIFTOOL demos/neuron/html/demo1_stst.html: 'Computing and plotting stability of the corrected "
                   "point reveals it has one unstable real mode'",
                   "root values: tests/reference_cases/_reference.py"],
        "category": ["published stability (peer demo)", "unstable at zero delay"],
        "points": [{"taus": taus, "rightmost": [c2l(r) for r in rt[:3]], "nu": 1, "stable": False,
                    "reference": "printed (NU = 1, real) + numpy-reference (values)"}],
        "tol": {"root": 1e-8, "note": "simple roots, two independent Newton-polished computations"},
    })

    # 6. first Hopf point: a21 = 0.80712, omega = 0.78197 (format short g: 5 digits)
    sysj = neuron(0.80712)
    ref = RefSystem(sysj)
    rt, nu = ref_point(ref, taus, 2, sigma_check=False)
    assert abs(rt[0] - 0.78197j) < 1e-5, rt[0]
    write("ddebiftool_neuron_hopf", sysj, {
        "description": "DDE-BIFTOOL neuron demo, first Hopf point on the trivial branch: a21 = 0.80712, "
                       "omega = 0.78197 (tau1 = tau2 = 0.2, tau_s = 1.5): a pair on the imaginary axis, all other "
                       "roots in the left half-plane.",
        "source": [NEURON_SRC,
                   "DDE-BIFTOOL demos/neuron/html/demo1_hopf.html: corrected Hopf point 'parameter: [0.5 -1 1 0.80712 "
                   "0.2 0.2 1.5]', 'omega: 0.78197'"],
        "category": ["roots on or near the imaginary axis (Hopf)", "published rightmost roots with printed digits"],
        "points": [{"taus": taus, "rightmost": [[0.0, 0.78197]], "nu": None, "stable": None,
                    "counts": [{"sigma": 1e-3, "count": 0}, {"sigma": -1e-3, "count": 2}],
                    "reference": "printed"}],
        "tol": {"root": 2e-5, "note": "a21 and omega are printed to 5 significant digits (format short): a21 off by "
                                      "<= 5e-6 moves Re s by ~1e-6, omega is good to 5e-6; 2e-5 covers both."},
    })

    # 7. double Hopf point (br_bifdet): a21 = 0.2072962661, tau_s = 8.6340742204
    a21, ts = 0.2072962661, 8.6340742204
    sysj = neuron(a21)
    ref = RefSystem(sysj)
    taus7 = [0.2, 0.2, ts]
    rt, _ = ref_point(ref, taus7, 4, sigma_check=False)
    printed = [0.1284 + 0.2509j, 0.9157115877j, 0.3287154066j, -0.0298 + 1.0012j]
    for p in printed:
        assert np.min(np.abs(rt[:5] - p)) < 1e-4, (p, rt[:5])
    write("ddebiftool_neuron_double_hopf", sysj, {
        "description": "DDE-BIFTOOL neuron demo, the genuine double-Hopf (hoho) point on the Hopf branch: "
                       "a21 = 0.2072962661, tau_s = 8.6340742204 (tau1 = tau2 = 0.2): pairs +-0.9157115877i and "
                       "+-0.3287154066i on the axis, an unstable pair 0.1284 +- 0.2509i (NU = 2 right of the axis).",
        "source": [NEURON_SRC,
                   "DDE-BIFTOOL demos/neuron/html/demo1_normalforms.html: 'BR_BIFDET: hoho point found at par(4) = "
                   "0.2072962661, par(7) = 8.6340742204', 'omega1 = 0.3287154066, omega2 = 0.9157115877', and "
                   "'Point 4 Eigenvalues: 0.1284 +- 0.2509i, 0.0000 +- 0.9157i, -0.0000 +- 0.3287i, "
                   "-0.0298 +- 1.0012i, ...'"],
        "category": ["roots on or near the imaginary axis (double Hopf)", "published rightmost roots with printed digits"],
        "points": [{"taus": taus7,
                    "rightmost": [c2l(p) for p in printed],
                    "rightmost_tol": [1e-4, 1e-7, 1e-7, 1e-4],
                    "nu": None, "stable": False,
                    "counts": [{"sigma": 0.01, "count": 2}, {"sigma": -0.01, "count": 6}],
                    "reference": "printed"}],
        "tol": {"root": 1e-4, "note": "the pairs 0.1284+0.2509i and -0.0298+1.0012i are printed with 4 decimals "
                                      "(+-5e-5, tol 1e-4); the two Hopf frequencies with 10 (tol 1e-7: the two "
                                      "branches' corrections agree to ~4e-9 in a21 and ~6e-10 in omega)."},
    })

    # 8. non-semisimple Hopf point a21 = 0: decoupled x_i' = -x_i/2 - x_i(t - tau_s); double pair
    #    at +- i sqrt(3)/2 for tau_s = 4 pi / (3 sqrt 3) (BR_BIFDET: par(7) = 2.4183994947)
    sysj = neuron(0.0)
    w = math.sqrt(3) / 2
    ts8 = 4 * math.pi / (3 * math.sqrt(3))
    assert abs(ts8 - 2.4183994947) < 1e-5      # DDE-BIFTOOL corrected to ~3e-7
    ts8b = 16 * math.pi / (3 * math.sqrt(3))          # the second crossing (9.6735990351 printed)
    assert abs(ts8b - 9.6735990351) < 1e-5    # ~2.4e-6
    # at the second crossing the first pair has moved right: roots of s + 1/2 + e^{-s tau} with Lambert W
    lam = fold(lambert_roots(-0.5, -1.0, ts8b))
    write("ddebiftool_neuron_nonsemisimple", sysj, {
        "description": "DDE-BIFTOOL neuron demo at a21 = 0: the two neurons decouple into x' = -x/2 - x(t - tau_s) "
                       "(twice), so every root is double (non-semisimple). At tau_s = 4 pi / (3 sqrt 3) the double "
                       "pair sits on the axis at +-i sqrt(3)/2; at tau_s = 16 pi / (3 sqrt 3) a second double pair is "
                       "there and the first has moved to 0.0501 +- 0.2766i.",
        "source": [NEURON_SRC,
                   "DDE-BIFTOOL demos/neuron/html/demo1_normalforms.html: 'hoho point found at par(4) = 0.0000000000, "
                   "par(7) = 2.4183994947', 'omega1 = 0.8660253477, omega2 = 0.8660253477' (spurious double Hopf: a "
                   "non-semisimple eigenvalue), and at par(7) = 9.6735990351: eigenvalues 0.0501 +- 0.2766i (twice), "
                   "0.0000 +- 0.8660i (twice), -0.0459 +- 1.4920i (twice)",
                   "closed form: s + 1/2 + e^{-s tau} = 0 at s = i w gives w = sqrt(3)/2, w tau = 2 pi/3 + 2 pi k; "
                   "other roots -1/2 + W_k(-tau e^{tau/2})/tau"],
        "category": ["multiple and near-multiple roots", "roots on or near the imaginary axis (Hopf)",
                     "published rightmost roots with printed digits"],
        "points": [
            {"taus": [0.2, 0.2, ts8], "rightmost": [[0.0, w]], "nu": None, "stable": None,
             "counts": [{"sigma": 0.01, "count": 0}, {"sigma": -0.01, "count": 4}],
             "reference": "closed-form (printed values agree)"},
            {"taus": [0.2, 0.2, ts8b], "rightmost": [c2l(lam[0]), [0.0, w]], "nu": None, "stable": False,
             "counts": [{"sigma": 0.01, "count": 4}, {"sigma": -0.01, "count": 8}],
             "reference": "closed-form (printed 0.0501 +- 0.2766i agrees)"},
        ],
        "tol": {"root": 1e-6, "note": "double roots: rounding splits a double root by ~sqrt(eps |CE|/|CE''|) ~ 1e-8, "
                                      "and Newton converges linearly there; 1e-6 allows for that. The counts at "
                                      "sigma = +-0.01 are exact integers (4 = two double roots on the axis)."},
    })
    assert abs(lam[0] - (0.0501 + 0.2766j)) < 1e-4, lam[0]


# ------------------------------------------------------------------------------------------
# 9. Lambert W double root and near-multiple roots: x' = -(1/e) x(t - tau)
# ------------------------------------------------------------------------------------------
def case_lambert_double():
    b = -1.0 / E
    points = []
    for tau in (1.0, 1.0 - 1e-6, 1.0 + 1e-6, 1.0 - 1e-3, 1.0 + 1e-3):
        if tau == 1.0:
            # exactly the branch point: W_0(-1/e) = W_-1(-1/e) = -1 (scipy returns NaN for the float -1/e)
            rm = [complex(-1.0, 0.0)]
        else:
            roots = lambert_roots(0.0, b, tau)
            assert all(np.isfinite(r) for r in roots[390:410])
            rm = fold(roots)[:2]
        points.append({"taus": [tau], "rightmost": [c2l(r) for r in rm[:1]], "nu": 0, "stable": True,
                       "reference": "closed-form"})
    write("lambert_double_root", scalar(0.0, [b]), {
        "description": "x' = -(1/e) x(t - tau): at tau = 1 (a tau = -1/e) s = -1 is a double root (the branch point "
                       "W_0 = W_-1 = -1); tau = 1 -+ 1e-6 and 1 -+ 1e-3 split it into two close real roots "
                       "(tau < 1) or a close complex pair (tau > 1).",
        "source": ["closed form s = W_k(-tau/e)/tau (scipy.special.lambertw), the double root at the branch point "
                   "-1/e (Corless et al., Adv. Comput. Math. 5 (1996) 329-359); see also Hayes, J. London Math. "
                   "Soc. 25 (1950) 226-232 for the stability region of s = a + b e^{-s}"],
        "category": ["multiple and near-multiple roots"],
        "points": points,
        "tol": {"root": 1e-6, "note": "at the double root the float -1/e splits the root by ~sqrt(eps) ~ 1e-8 and "
                                      "Newton converges linearly: accuracy ~1e-8; the closed form itself is exact "
                                      "to ~1e-8 there (lambertw near the branch point). 1e-6 for every point."},
    })


# ------------------------------------------------------------------------------------------
# 10. Mazanti et al. multiplicity-induced dominancy: a dominant real root of multiplicity 6
# ------------------------------------------------------------------------------------------
def case_mazanti():
    kappa, k, tau0, tau1 = 1.964, -0.67036, 0.33, 0.33
    tau = tau0 + tau1
    r0 = -3.0 - 9 ** (1 / 3) + 3 ** (1 / 3)
    s0 = r0 / tau - 1 / kappa                                                     # (6.10a)
    omega = (-kappa * (s0 ** 3 + 9 / tau * s0 ** 2 + 36 / tau ** 2 * s0 + 60 / tau ** 3)) ** 0.5   # (6.10b)
    xi = -3 * s0 / 2 / omega - 9 / 2 / omega / tau - 1 / 2 / omega / kappa         # (6.10c)
    beta0 = -(3 * kappa * (s0 ** 2 * tau ** 2 - 8 * s0 * tau + 20) * math.exp(s0 * tau)) / (k * omega ** 2 * tau ** 3)
    beta1 = (6 * kappa * (s0 * tau - 4) * math.exp(s0 * tau)) / (k * omega ** 2 * tau ** 2)
    beta2 = (-3 * kappa * math.exp(s0 * tau)) / (k * omega ** 2 * tau)
    p0 = [1.0, 2 * omega * xi + 1 / kappa, omega ** 2 + 2 * omega * xi / kappa, omega ** 2 / kappa]
    p1 = [-beta2 * k * omega ** 2 / kappa, -beta1 * k * omega ** 2 / kappa, -beta0 * k * omega ** 2 / kappa]
    sysj = {"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": p0}, {"exponents": [1], "coeffs": p1}]}
    ref = RefSystem(sysj)
    # multiplicity check: f, f', ..., f^(5) vanish at s0 (relative to the term sizes), f^(6) does not
    derivs = []
    for d in range(7):
        val = 0.0
        size = 0.0
        for c, h in ((np.array(p0), 0.0), (np.array(p1), tau)):
            # d^d/ds^d [p(s) e^{-s h}] = sum_j C(d, j) p^{(j)}(s) (-h)^{d-j} e^{-s h}
            for j in range(d + 1):
                pj = np.polyder(c, j) if j else c
                t = math.comb(d, j) * np.polyval(pj, s0) * (-h) ** (d - j) * math.exp(-s0 * h)
                val += t
                size += abs(t)
        derivs.append((val, size))
    for d in range(6):
        assert abs(derivs[d][0]) < 1e-9 * derivs[d][1], (d, derivs[d])
    assert abs(derivs[6][0]) > 1e-3 * derivs[6][1]
    # cluster radius from rounding: |ds| ~ (6! eps scale / |f^(6)|)^(1/6)
    eps = np.finfo(float).eps
    radius = (math.factorial(6) * 64 * eps * derivs[0][1] / abs(derivs[6][0])) ** (1 / 6)
    for sg, cnt in ((s0 + 0.15, 0), (s0 - 0.15, 6)):
        z, _ = ref.count_right([tau], sg)
        assert abs(z - cnt) < 0.25, (sg, z)
    z, _ = ref.count_right([tau], 0.0)
    assert abs(z) < 0.25
    write("mazanti_mid_multiplicity6", sysj, {
        "description": "CE(s) = s^3 + a2 s^2 + a1 s + a0 + (b2 s^2 + b1 s + b0) e^{-s tau}, tau = 0.66, with the "
                       "coefficients of Proposition 6.1 (eqs. (6.10a)-(6.10f)): s0 = r0/tau - 1/kappa = -6.02104 is a "
                       "real root of multiplicity 6 (the maximal, Polya-Szego bound 3 + 2 + 1), and it is dominant "
                       "(multiplicity-induced dominancy): stable, every other root left of it. In double precision "
                       "the sextuple root is a cluster of six roots.",
        "source": ["G. Mazanti, I. Boussaada, S.-I. Niculescu, 'Multiplicity-induced-dominancy for delay-differential "
                   "equations of retarded type', J. Differential Equations 286 (2021) 84-118, Proposition 6.1, eqs. "
                   "(6.10a)-(6.10f) (kappa = 1.964, k = -0.67036, tau = 0.33 + 0.33)",
                   "as coded in LockeErasmus/qpmr src/qpmr/quasipoly/examples.py mazanti2021multiplicity "
                   "('a dominant real pole of multiplicity 6 near s = -6.021')",
                   "closed form s0; the counts right of s0 +- 0.15 checked with the numpy argument principle"],
        "category": ["multiple and near-multiple roots"],
        "s0": s0,
        "cluster_radius_estimate": radius,
        "points": [{"taus": [tau], "rightmost": [[s0, 0.0]], "nu": 0, "stable": True,
                    "counts": [{"sigma": s0 + 0.15, "count": 0}, {"sigma": s0 - 0.15, "count": 6}],
                    "reference": "closed-form"}],
        "tol": {"root": 0.1, "note": f"a 6-fold root perturbed by rounding (~64 eps of the term sizes) splits by "
                                     f"(6! 64 eps scale / |CE^(6)|)^(1/6) = {radius:.3g}; the collocation eigenvalues "
                                     f"of order 64-96 spread by ~0.1 around s0. Any member of the cluster within 0.1 "
                                     f"of s0 is accepted; the certificate counts (0 right of s0 + 0.15, 6 right of "
                                     f"s0 - 0.15) are exact."},
    })


# ------------------------------------------------------------------------------------------
# 11. Hayes / Lambert: x' = -x(t - tau), a Hopf point at tau = pi/2
# ------------------------------------------------------------------------------------------
def case_hayes():
    points = []
    for tau in (1.0, math.pi / 2, 2.0, 5.0):
        roots = lambert_roots(0.0, -1.0, tau)
        rm = fold(roots)[:2]
        nu = sum(1 for r in roots if r.real > 1e-12)
        pt = {"taus": [tau], "rightmost": [c2l(r) for r in rm], "reference": "closed-form"}
        if abs(tau - math.pi / 2) < 1e-12:
            pt.update({"rightmost": [[0.0, 1.0], c2l(rm[1])], "nu": None, "stable": None,
                       "counts": [{"sigma": 1e-3, "count": 0}, {"sigma": -1e-3, "count": 2}]})
        else:
            pt.update({"nu": nu, "stable": nu == 0})
        points.append(pt)
    write("hayes_hopf_pi_over_2", scalar(0.0, [-1.0]), {
        "description": "x' = -x(t - tau): stable for tau < pi/2, roots +-i at tau = pi/2 (Hopf), NU = 2 at tau = 2 "
                       "and NU = 2 at tau = 5 (the second pair crosses at tau = 5 pi/2).",
        "source": ["N. D. Hayes, 'Roots of the transcendental equation associated with a certain difference-differential "
                   "equation', J. London Math. Soc. 25 (1950) 226-232 (stability region of s = a + b e^{-s})",
                   "closed form s = W_k(-tau)/tau (scipy.special.lambertw); DDE-BIFTOOL "
                   "demos/linear_stability/linear_stablity_demo.m uses the same equation (Hopf at tau = pi/2)"],
        "category": ["roots on or near the imaginary axis (Hopf)"],
        "points": points,
        "tol": {"root": 1e-9, "note": "closed form in double precision, simple roots"},
    })


# ------------------------------------------------------------------------------------------
# 12. Hale & Huang two-delay scalar equation: closed-form crossing points (law of cosines)
# ------------------------------------------------------------------------------------------
HH = (1.0, 2.0, 1.5)   # x'(t) + a x(t) + b x(t - tau1) + c x(t - tau2) = 0


def hale_huang_crossing(w, sign):
    """The (tau1, tau2) in [0, 2 pi / w)^2 where s = i w is a root (law of cosines on the triangle
    p + b z1 + c z2 = 0, p = i w + a, |z_j| = 1); sign picks the orientation of the triangle."""
    a, b, c = HH
    p = 1j * w + a
    P = abs(p)
    cos1 = (P ** 2 + b ** 2 - c ** 2) / (2 * P * b)
    if abs(cos1) > 1:
        return None
    th1 = math.acos(cos1)
    bz1 = -p / P * b * np.exp(1j * sign * th1)
    cz2 = -p - bz1
    z1, z2 = bz1 / b, cz2 / c
    t1 = (-np.angle(z1)) % (2 * math.pi) / w
    t2 = (-np.angle(z2)) % (2 * math.pi) / w
    return t1, t2


def case_hale_huang():
    a, b, c = HH
    sysj = scalar(-a, [-b, -c])
    ref = RefSystem(sysj)
    points = []
    crossings = []
    for w in (1.65, 2.45, 3.05):      # frequencies whose crossing points lie inside [0, 2.5]^2
        for sign in (1, -1):
            t = hale_huang_crossing(w, sign)
            assert t is not None
            t1, t2 = t
            s = 1j * w
            f = s + a + b * np.exp(-s * t1) + c * np.exp(-s * t2)
            assert abs(f) < 1e-12, f
            crossings.append({"omega": w, "tau1": t1, "tau2": t2})
    # rightmost roots and NU on a few points of the window from the numpy reference
    for t1, t2 in [(0.3, 0.2), (1.2, 0.4), (0.4, 1.6), (1.8, 1.8)]:
        rt, nu = ref_point(ref, [t1, t2], 2)
        points.append({"taus": [t1, t2], "rightmost": [c2l(r) for r in rt[:2]], "nu": nu, "stable": nu == 0,
                       "reference": "numpy-reference"})
    # the crossing points themselves: a root at i w (closed form); NU decided by the reference
    for cr in crossings[:2]:
        t = [cr["tau1"], cr["tau2"]]
        counts = [{"sigma": 1e-3, "count": int(round(ref.count_right(t, 1e-3)[0]))},
                  {"sigma": -1e-3, "count": int(round(ref.count_right(t, -1e-3)[0]))}]
        # nothing right of the axis and one pair on it: i omega is the rightmost root
        assert counts[0]["count"] == 0 and counts[1]["count"] == 2, counts
        points.append({"taus": t, "rightmost": [[0.0, cr["omega"]]], "counts": counts,
                       "nu": None, "stable": None, "reference": "closed-form (root i omega) + numpy-reference (counts)"})
    grid1 = [0.0, 0.5, 1.0, 1.5, 2.0]
    grid2 = [0.0, 0.5, 1.0, 1.5, 2.0]
    nu_grid = []
    for t1 in grid1:
        row = []
        for t2 in grid2:
            z, step = ref.count_right([t1, t2], 0.0)
            assert abs(z - round(z)) < 0.25
            row.append(int(round(z)))
        nu_grid.append(row)
    write("hale_huang_two_delay", sysj, {
        "description": "x'(t) + a x(t) + b x(t - tau1) + c x(t - tau2) = 0 with (a, b, c) = (1, 2, 1.5): closed-form "
                       "crossing points (law of cosines on p(i w) + b z1 + c z2 = 0), NU on a 5x5 grid of "
                       "[0, 2]^2 s and rightmost roots at four points.",
        "source": ["J. K. Hale, W. Huang, 'Global geometry of the stable regions for two delay differential "
                   "equations', J. Math. Anal. Appl. 178 (1993) 344-362, eq. (1.1)",
                   "K. Gu, S.-I. Niculescu, J. Chen, 'On stability crossing curves for general systems with two "
                   "delays', J. Math. Anal. Appl. 311 (2005) 231-253, Sec. 3 (crossing set by the triangle "
                   "inequalities, delays by the law of cosines)",
                   "NU grid and rightmost roots: tests/reference_cases/_reference.py (argument principle, "
                   "collocation + Newton on det)"],
        "category": ["roots on or near the imaginary axis (Hopf)", "CTCR cross-check"],
        "crossings": crossings,
        "points": points,
        "grid": {"tau1": grid1, "tau2": grid2, "nu_grid": nu_grid},
        "window": [[0.0, 2.5], [0.0, 2.5]],
        "tol": {"root": 1e-8, "crossing_tau": 2e-3,
                "note": "simple roots from two independent computations (1e-8); crossing points are closed form, "
                        "the curves are polylines with segments < 1/1000 of the window (ndiv): a closed-form point "
                        "must lie within 2e-3 s of a curve."},
    })


# ------------------------------------------------------------------------------------------
# 13. Stabilisation by delay (Cooke & Grossman): x'' - 0.1 x' + 2 x - x(t - tau) = 0
# ------------------------------------------------------------------------------------------
CG = (-0.1, 2.0, -1.0)   # x'' + a x' + b x + c x(t - tau) = 0


def case_cooke_grossman():
    a, b, c = CG
    sysj = {"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1.0, a, b]},
                                                  {"exponents": [1], "coeffs": [c]}]}
    ref = RefSystem(sysj)
    # crossings: (b - w^2)^2 + a^2 w^2 = c^2 -> u^2 + (a^2 - 2b) u + b^2 - c^2 = 0, u = w^2
    A, B, C = 1.0, a * a - 2 * b, b * b - c * c
    us = sorted(np.roots([A, B, C]).real)
    switches = []
    for u in us:
        w = math.sqrt(u)
        # e^{-i w tau} = -(b - w^2 + i a w)/c
        z = -(b - u + 1j * a * w) / c
        theta = (-np.angle(z)) % (2 * math.pi)
        rt_sign = int(np.sign(2 * u + B))          # sgn d/du (|p|^2 - |q|^2): + destabilising
        for k in range(3):
            switches.append({"tau": (theta + 2 * math.pi * k) / w, "omega": w, "direction": rt_sign})
    switches.sort(key=lambda d: d["tau"])
    nu = 2                                                   # s^2 - 0.1 s + 1: 0.05 +- i 0.99875
    for sw in switches:
        nu += 2 * sw["direction"]
        sw["nu_after"] = nu
    stable_interval = [switches[0]["tau"], switches[1]["tau"]]
    assert switches[0]["direction"] == -1 and switches[0]["nu_after"] == 0
    points = []
    r0 = fold(np.roots([1.0, a, b + c]))
    points.append({"taus": [0.0], "rightmost": [c2l(r0[0])], "nu": 2, "stable": False, "reference": "closed-form"})
    for tau in (0.05, 1.0, 2.5, 6.0):
        rt, nu_ = ref_point(ref, [tau], 1)
        expect = 2
        for sw in switches:
            if sw["tau"] < tau:
                expect = sw["nu_after"]
        assert nu_ == expect, (tau, nu_, expect)
        points.append({"taus": [tau], "rightmost": [c2l(r) for r in rt[:1]], "nu": nu_, "stable": nu_ == 0,
                       "reference": "closed-form (NU from the switches) + numpy-reference (roots)"})
    before = 2
    for sw in switches[:2]:
        lo, hi = sorted((before, sw["nu_after"]))
        before = sw["nu_after"]
        counts = [{"sigma": 1e-3, "count": lo}, {"sigma": -1e-3, "count": hi}]
        for cn in counts:
            z, _ = ref.count_right([sw["tau"]], cn["sigma"])
            assert abs(z - cn["count"]) < 0.25, (sw, cn, z)
        points.append({"taus": [sw["tau"]], "rightmost": [[0.0, sw["omega"]]], "nu": None, "stable": None,
                       "counts": counts, "reference": "closed-form"})
    write("cooke_grossman_stabilisation", sysj, {
        "description": "x'' - 0.1 x' + 2 x = x(t - tau): unstable at tau = 0 (0.05 +- 0.99875i), stabilised by the "
                       "delay on (0.10017, 1.71785) s (a pair crosses to the left at w = 1.00251, back at w = 1.72771), "
                       "unstable again after (NU = 2, then 4 after 5.35 s).",
        "source": ["K. L. Cooke, Z. Grossman, 'Discrete delay, distributed delay and stability switches', J. Math. Anal. "
                   "Appl. 86 (1982) 592-627, the second-order equation x'' + a x' + b x + c x(t - tau) = 0: crossing "
                   "frequencies w^2 = roots of (b - w^2)^2 + a^2 w^2 = c^2, delays from the phase, direction "
                   "sgn(2 w^2 + a^2 - 2 b)",
                   "stabilisation by delay of an unstable oscillator: C. Abdallah, P. Dorato, J. Benitez-Read, "
                   "R. Byrne, 'Delayed positive feedback can stabilize oscillatory systems', ACC 1993 "
                   "(parameters chosen here; all numbers closed form)"],
        "category": ["unstable at zero delay", "roots on or near the imaginary axis (Hopf)"],
        "switches": switches,
        "stable_interval": stable_interval,
        "delay_margin": None,
        "points": points,
        "tol": {"root": 1e-9, "note": "closed-form crossing frequencies and delays (double precision); simple roots"},
    })


# ------------------------------------------------------------------------------------------
# 14-16. dense random state-space systems, n = 8, 10, 12 (fixed seeds)
# ------------------------------------------------------------------------------------------
def case_dense():
    specs = [("dense_n8_m2", 8, 2, 20260801, [[0.1, 0.1], [0.37, 1.21], [1.3, 0.05], [0.8, 0.8]]),
             ("dense_n10_m2", 10, 2, 20260802, [[0.1, 0.1], [0.62, 0.17], [0.05, 1.4], [1.1, 0.9]]),
             ("dense_n12_m1", 12, 1, 20260803, [[0.1], [0.45], [1.3]])]
    for name, n, m, seed, taus in specs:
        rng = np.random.default_rng(seed)
        A0 = rng.normal(size=(n, n)) / math.sqrt(n) * 1.5 - 1.0 * np.eye(n)
        Ad = rng.normal(size=(m, n, n)) / math.sqrt(n) * 1.2
        A0 = np.round(A0, 6)
        Ad = np.round(Ad, 6)
        sysj = {"kind": "state-space", "A0": A0.tolist(), "delayed": Ad.tolist()}
        ref = RefSystem(sysj)
        points = []
        for t in taus:
            rt, nu = ref_point(ref, t, 3, N=48, keep=16)
            points.append({"taus": t, "rightmost": [c2l(r) for r in rt[:3]], "nu": nu, "stable": nu == 0,
                           "reference": "numpy-reference"})
        write(name, sysj, {
            "description": f"dense random x' = A0 x + sum_j A_j x(t - tau_j), n = {n}, m = {m} "
                           f"(numpy.random.default_rng({seed}); A0 = N(0,1)*1.5/sqrt(n) - I, A_j = N(0,1)*1.2/sqrt(n), "
                           f"rounded to 6 decimals and stored here).",
            "source": ["jaxctcr regression case (dense 8-, 10- and 12-state systems reported wrong rightmost roots, e.g. "
                       "-49.05 + 30.09i at tau = (0.1, 0.1))",
                       "expected roots: tests/reference_cases/_reference.py - numpy Chebyshev collocation at N = 48 "
                       "and 72 (1.5 N), Newton on det(sI - A0 - sum A_j e^{-s tau_j}) through scipy LU; NU and "
                       "completeness right of the 3rd root confirmed by a numpy argument-principle count"],
            "category": ["dense state-space n = 8..12 at random delays"],
            "seed": seed,
            "points": points,
            "tol": {"root": 1e-7, "note": "simple roots from two independent Newton-polished computations (agree to "
                                          "~1e-12); 1e-7 relative to max(1, |s|)."},
        })


if __name__ == "__main__":
    case_long_delay()
    case_two_delay_nu_one()
    case_qpmr()
    case_tds_control()
    case_neuron()
    case_lambert_double()
    case_mazanti()
    case_hayes()
    case_hale_huang()
    case_cooke_grossman()
    case_dense()
    print("\n".join(sorted(CASES)))
