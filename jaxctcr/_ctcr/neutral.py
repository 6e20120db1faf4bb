"""CTCR for neutral systems: the proven crossing-frequency bound and the strong-stability test that
decides whether a D-subdivision count from zero delay is valid.

**The crossing-frequency bound.** Write CE(s) = s^n D(s) + R(s) with D(s) = sum_k a_k e^{-s h_k}
(the degree-n coefficients; see :mod:`jaxctcr._roots.neutral`) and R's polynomials of degree < n. On the
imaginary axis e^{-i omega h_k} = prod_j z_j^{k_j} with |z_j| = 1, so |D(i omega)| >= d where

    d = min over the torus theta in [0, 2 pi)^m of |P(e^{i theta})|,   P(z) = sum_k a_k z^{k},

and |CE(i omega)| >= |omega|^n d - sum_{i<n} (sum_k |c_{k,i}|) |omega|^i, whatever the delays. With
d > 0 the right side has one sign change (Descartes), hence one positive root R, and no crossing
has omega > R. :func:`torus_min_lower` bounds d from below rigorously (a grid of the torus minus its
Lipschitz slack sum_j L_j pi / G, L_j = sum_k |a_k| k_j). Where D vanishes on the torus (d = 0,
e.g. 1 - 0.6 z_1 - 0.6 z_2) no bound exists: the essential spectrum reaches the imaginary axis for
some delays and roots approach i omega for arbitrarily large omega; CTCR is refused there.

**Strong stability** (Hale & Verduyn Lunel 2002, sec. 9.6; Michiels & Niculescu 2007, ch. 1,
Prop. 1.29 and Th. 1.32). The chains of roots of CE approach the roots of D. If the difference
operator is strongly stable (robust C_D < 0), the roots of CE depend continuously on the delays,
including at tau_j -> 0+ (the chains then go to Re s -> -inf), so NU changes only where a root
crosses the imaginary axis and the CTCR count from zero delay holds. Where strong stability fails
(robust C_D >= 0 somewhere) arbitrarily small delay changes put infinitely many roots in Re s >= 0,
and a count from zero delay means nothing: maps mark the area instead.

For the state-space form this is gamma_0 = max_theta rho(sum_j E_j e^{i theta_j}) < 1, independent
of the delays. For a quasi-polynomial the verdict is the **closed-polydisc test**
(:func:`polydisc_test`): D(s) = P(e^{-s tau_1}, ..., e^{-s tau_m}) with P(z) = sum_k a_k z^{K_k}.

* Sufficiency (what the verdict relies on). If P != 0 on the closed unit polydisc Ubar^m, then by
  compactness P != 0 on the polydisc of radius 1 + eps for some eps > 0. For any delays tau >= 0
  (every direction of the box, any fixed delays, and every perturbation of them) and Re s >= -c with
  c max_j tau_j <= ln(1 + eps), |e^{-s tau_j}| <= 1 + eps, so D(s) != 0: robust C_D <= -c < 0, with c
  uniform near each tau. The test is therefore sufficient whatever restricts the delays.
* Necessity (why a failure is not a proof of instability of the count). Avellar & Hale: for
  rationally independent tau the closure of the real parts of the zeros of D is
  {sigma: P(e^{-sigma tau} w) = 0 for some w in T^m}, so robust C_D(tau) >= 0 iff P vanishes at
  radii (e^{-sigma tau_j})_j, sigma >= 0. Over all directions tau of the orthant those radii fill
  (0, 1]^m, and a zero of P on Ubar^m with some z_j = 0 moves to one with all z_j != 0 (scale the other
  coordinates by rho -> 1-, where P(rho z', 0) != 0 since P(0) = a0 != 0; Hurwitz gives a zero
  t_rho -> 0, t_rho != 0). So with all delays free, P = 0 somewhere on Ubar^m means some direction
  of the box is not strongly stable; with fixed delays the directions are restricted and the test
  is only sufficient. Either way a failure is reported as "not proven strongly stable", never as a
  count. For state space P = det(I - sum_j E_j z_j) and the test is gamma_0 < 1 (the spectral radius
  is subharmonic, so its max over Ubar^m is attained on the torus).
* The recursion (Huang 1972 for two variables). Write C_k: P != 0 on Ubar^k x T^(m-k). Then
  C_k <=> C_(k-1) and p_k(z) = P(0, .., 0, z, 1, .., 1) (z in place k) has no zero on |z| <= 1.
  Proof of <=: fix (z', w) in Ubar^(k-1) x T^(m-k); by C_(k-1), z -> P(z', z, w) has no zero on
  |z| = 1, so its number of zeros in |z| < 1 (the winding number on the circle, valid even where the
  degree drops) is continuous, hence constant, on the connected Ubar^(k-1) x T^(m-k); at z' = 0 it
  is constant in w on T^(m-k) for the same reason, and at w = 1 it is the count of p_k, 0. So
  P != 0 on Ubar^m <=> P != 0 on T^m (rigorous :func:`torus_min_lower` > 0) and every p_k is
  zero-free on the closed disc (for m = 2: P(z, 1) and P(0, z)). Each p_k is decided by
  :func:`disc_zero_count`: a proven winding number (steps with L h + rounding < |p| at every sample,
  L = sum_e |e c_e|), not by np.roots. Delays absent from D (zero columns of K) are dropped first;
  more than :data:`POLYDISC_MAX_DELAYS` delays are not decided ("not proven").

A remark on the directions (why no "bad direction between fan rays" exists to be missed): in
x = -log|z| coordinates the complement of the amoeba of P has convex components; the one, E0,
holding {x_j >= X for all j} (where a0 dominates) contains every ray {sigma d, sigma >= 0} of the
open orthant as soon as it contains the origin (convexity), and no such ray otherwise (the ray runs
from outside E0 into E0, so it meets the amoeba). So the open directions are all strongly stable or
none is; the old sampled verdict could only err through its C_D estimate (a phase grid, a lower
estimate) and the faces tau_j = 0, which the polydisc test covers too.

Robust C_D on a fan of delay directions (:func:`fan`; its sign is invariant under tau -> lambda tau)
is still evaluated and reported as ``worst``; it is an estimate (a grid of phases) and no longer
decides a quasi-polynomial.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._certify.neutral import _gamma0, difference_operator, essential_spectrum_bound
from .._core.system import NeutralSystemError, is_neutral, to_quasi_polynomial

#: Evaluations allowed for the rigorous torus minimum (grid points, all dimensions together).
TORUS_BUDGET = 1 << 22
#: Evaluations spent at most on tightening a bound already proven (it only narrows omega_max).
TIGHTEN_BUDGET = 1 << 18
#: Most delays (of the difference operator) the rigorous closed-polydisc test decides.
POLYDISC_MAX_DELAYS = 4
#: Samples allowed per univariate winding count on the unit circle (:func:`disc_zero_count`).
WINDING_BUDGET = 1 << 21
#: Directions of the fan on which the robust C_D of a quasi-polynomial is checked (two free delays).
FAN = 33


def torus_min_lower(a, K) -> tuple[float, float]:
    """(lower, sampled): a rigorous lower bound of min_theta |sum_k a_k e^{i K_k . theta}| over the
    torus, and the smallest sampled value (an upper bound of the minimum). ``lower`` is <= 0 where
    the minimum could not be shown positive within :data:`TORUS_BUDGET` evaluations."""
    a = np.asarray(a, dtype=np.float64)
    K = np.asarray(K, dtype=np.int64)
    keep = a != 0
    a, K = a[keep], K[keep]
    used = np.any(K > 0, axis=0)
    K = K[:, used].astype(np.float64)
    v = K.shape[1]
    if v == 0:
        s = abs(float(a.sum()))
        return s, s
    L = np.abs(a) @ K                                         # (v,) Lipschitz constants in theta_j
    scale = float(np.abs(a).sum())

    def P(theta):
        return a @ np.exp(1j * (K @ theta))

    const = ~np.any(K > 0, axis=1)
    # the dominance bound |sum of the constant terms| - sum of the others holds everywhere on the torus
    lower = abs(float(a[const].sum())) - float(np.abs(a[~const]).sum())
    rounding = 1e-14 * scale                  # allowance for the floating-point evaluation of the grid
    G = min(64, int(TORUS_BUDGET ** (1.0 / v)))
    sampled = math.inf
    if lower > 0 and v > 2:
        G = 0                                 # proven already; a grid in 3+ angles would only tighten it
    while G >= 2 and G ** v <= TORUS_BUDGET:
        th = np.linspace(0.0, 2.0 * np.pi, G, endpoint=False)
        rest = (np.stack(np.meshgrid(*([th] * (v - 1)), indexing="ij"), -1).reshape(-1, v - 1) if v > 1
                else np.zeros((1, 0)))
        phase_rest = np.exp(1j * (rest @ K[:, 1:].T))                            # (T, K)
        mn, arg = math.inf, None
        for t0 in th:                          # one slice of the first angle at a time: bounded memory
            vals = np.abs(phase_rest @ (a * np.exp(1j * t0 * K[:, 0])))
            i = int(np.argmin(vals))
            if vals[i] < mn:
                mn, arg = float(vals[i]), np.concatenate([[t0], rest[i]])
        sampled = min(sampled, mn)
        slack = float(L.sum()) * np.pi / G
        lower = max(lower, mn - slack - rounding)
        if lower > 0:
            # proven; tighten while cheap (the slack is what the crossing-frequency bound loses)
            Gn = min(int(math.ceil(G * slack / (1e-3 * mn))) + 1, int(TIGHTEN_BUDGET ** (1.0 / v)))
            if slack <= 1e-3 * mn or lower >= (1 - 1e-3) * mn or Gn <= G:
                break
            G = Gn
            continue
        # a zero on the torus? polish the sampled minimum (Gauss-Newton on P = 0 in theta)
        t = arg.copy()
        for _ in range(50):
            f = P(t)
            J = (1j * a * np.exp(1j * (K @ t))) @ K                            # (v,) dP/dtheta
            Jr = np.stack([J.real, J.imag])                                   # (2, v)
            step = np.linalg.lstsq(Jr, -np.array([f.real, f.imag]), rcond=None)[0]
            t = t + step
        sampled = min(sampled, abs(P(t)))
        if sampled <= 1e-12 * scale:
            break
        G = int(math.ceil(G * max(2.0, 2.0 * float(L.sum()) * np.pi / G / max(mn, 1e-300)))) + 1
    return lower, sampled


def _descartes_radius(lead: float, c) -> float:
    """The positive root R of q(r) = lead r^n - sum_{i<n} c_i r^i (c highest degree first, c >= 0,
    lead > 0), past which q > 0; 0 where every c_i is 0."""
    c = np.asarray(c, dtype=np.float64)
    if np.all(c == 0):
        return 0.0
    q = np.concatenate([[lead], -c])
    r = np.roots(q)
    r = r[(np.abs(r.imag) <= 1e-9 * np.maximum(1.0, np.abs(r))) & (r.real > 0)].real
    R = float(r.max()) if r.size else 0.0
    while np.polyval(q, R * (1 + 1e-9) + 1e-12) <= 0:     # guards a rounding of np.roots
        R = R * 1.001 + 1e-9
    return R


def neutral_omega_bound(system) -> float:
    """omega_max of a neutral system (see the module docstring): no CE(i omega; tau) = 0 for any delays
    when omega > omega_max. Raises :class:`NeutralSystemError` where D vanishes on the torus."""
    qp = to_quasi_polynomial(system)
    d, sampled = torus_min_lower(qp.coeffs[:, 0], qp.exponents)
    if not d > 0:
        why = (f"min |D| on the torus is {sampled:.3g}: D vanishes there" if sampled <= 1e-9 * np.abs(
            qp.coeffs[:, 0]).sum() else f"min |D| on the torus ({sampled:.3g}) could not be shown > 0 "
            f"within {TORUS_BUDGET} evaluations")
        raise NeutralSystemError(
            "no crossing-frequency bound for this neutral system: the difference operator "
            "D(s) = sum_k a_k e^{-s h_k} has zeros (or near-zeros) on the imaginary axis for some delays "
            f"({why}), so roots approach i omega for arbitrarily large omega and CTCR cannot sweep a "
            "finite omega range; the system is not strongly stable (see essential_spectrum_bound)")
    c = np.abs(qp.coeffs[:, 1:]).sum(axis=0)                # degrees n-1 .. 0, all terms
    return float(_descartes_radius(d, c) * (1 + 1e-9) + 1e-12)


# --------------------------------------------------------------------------------------------
# The closed-polydisc test (see the module docstring)
# --------------------------------------------------------------------------------------------

def disc_zero_count(c) -> tuple[int | None, float, str]:
    """(count, lower, why) for p(z) = sum_e c[e] z^e (ascending powers, real or complex): the number of
    zeros in |z| < 1 and a proven lower bound of |p| on |z| = 1 (> 0), both rigorous; count is None
    (and ``why`` says why) where p could not be shown zero-free on the circle within
    :data:`WINDING_BUDGET` samples. The proof: at N equally spaced samples v_i = p(e^{i theta_i}),
    with L = sum_e |e c_e| (|dp/dtheta| <= L) and h = 2 pi / N, every v_i with L h + 2 r < |v_i| (r
    the evaluation's rounding allowance) keeps the arc to the next sample inside the disc of radius
    L h around v_i, which excludes 0: p has no zero on the circle and the continuous change of arg p
    over the arc is the principal arg(v_(i+1) / v_i). Their sum is 2 pi times the winding number,
    the number of zeros inside (argument principle), accepted when its rounding error bound (sum of
    2.1 r / |v_i|) is < 0.5 rad."""
    c = np.asarray(c, dtype=np.complex128).ravel()
    nz = np.nonzero(c != 0)[0]
    if nz.size == 0:
        return None, 0.0, "p is identically zero"
    c = c[: nz[-1] + 1]
    deg = c.size - 1
    scale = float(np.abs(c).sum())
    e = np.arange(deg + 1, dtype=np.float64)
    L = float(np.sum(e * np.abs(c)))
    r = 1e-14 * (deg + 2) * (scale + L)       # >= 40x the Horner + unit-circle-point rounding bound
    if deg == 0:
        v = abs(complex(c[0]))
        return (0, v - r, "") if v > r else (None, v, f"p is the constant {v:.3g}")
    N = max(64, 8 * deg)
    best = math.inf
    while N <= WINDING_BUDGET:
        z = np.exp(2j * np.pi * np.arange(N) / N)
        v = np.full(N, c[deg])
        for k in range(deg - 1, -1, -1):                                   # Horner
            v = v * z + c[k]
        av = np.abs(v)
        h = 2.0 * np.pi / N * (1.0 + 1e-12)
        best = min(best, float(av.min()))
        margin = av - 2.0 * r
        if np.all(L * h < margin):
            d = np.angle(np.roll(v, -1) / v)
            turns = float(d.sum()) / (2.0 * np.pi)
            err = float(np.sum(2.1 * r / av))
            w = int(round(turns))
            if err < 0.5 and abs(turns - w) < 0.25:
                return w, float(np.min(av) - r - 0.5 * L * h), ""
        need = 2.0 * np.pi * L / float(margin.min()) * 1.25 if margin.min() > 0 else math.inf
        N = int(max(2 * N, min(need, 2.0 * WINDING_BUDGET)))
    why = (f"p vanishes on the circle (min |p| sampled {best:.3g})" if best <= 1e-12 * scale else
           f"min |p| on the circle (sampled {best:.3g}) could not be shown > 0 within {WINDING_BUDGET} samples")
    return None, best, why


@dataclasses.dataclass(frozen=True)
class PolydiscTest:
    """The closed-polydisc test of P(z) = sum_k a_k z^{K_k} (see the module docstring).

    Attributes:
        zero_free: True proven P != 0 on the closed unit polydisc; False proven P = 0 somewhere on it
            (a univariate restriction p_k has a zero in |z| < 1); None undecided (P vanishes or nearly
            on the torus, a budget ran out, or too many delays).
        torus_min: a proven lower bound of min |P| on the torus (NaN where not computed, <= 0 where not
            proven positive).
        delays: the delays (1-based) that P depends on.
        reason: one line.
    """

    zero_free: bool | None
    torus_min: float
    delays: tuple
    reason: str


def polydisc_test(a, K) -> PolydiscTest:
    """Whether P(z) = sum_k a_k z^{K_k} has no zero on the closed unit polydisc, rigorously: P != 0 on
    the torus (:func:`torus_min_lower`) and, for each delay k of P in turn, z -> P(0, .., 0, z, 1, .., 1)
    zero-free on |z| <= 1 (:func:`disc_zero_count`). Raises :class:`NeutralSystemError` where
    P(0) = a0 = 0 (the neutral system is ill-posed)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    K = np.asarray(K, dtype=np.int64)
    if K.ndim != 2 or K.shape[0] != a.size or np.any(K < 0):
        raise NeutralSystemError(f"polydisc_test needs (K,) coefficients and (K, m) exponents >= 0; "
                                 f"got {a.shape} and {K.shape}")
    Ku, inv = np.unique(K, axis=0, return_inverse=True)        # merge terms with the same exponents
    au = np.zeros(Ku.shape[0])
    np.add.at(au, np.asarray(inv).ravel(), a)
    keep = au != 0
    au, Ku = au[keep], Ku[keep]
    scale = float(np.abs(a).sum())
    const = ~np.any(Ku > 0, axis=1)
    a0 = float(au[const].sum())
    if abs(a0) <= 1e-12 * scale or scale == 0:
        raise NeutralSystemError(
            "the neutral system is ill-posed: the difference operator's delay-free coefficient a0 = P(0) "
            f"is {a0:.3g} (the leading coefficient of the characteristic function vanishes at zero delay)")
    used = np.nonzero(np.any(Ku > 0, axis=0))[0]
    delays = tuple(int(j) + 1 for j in used)
    Ku = Ku[:, used]
    v = used.size
    if v == 0:
        return PolydiscTest(True, abs(a0), delays, f"P(z) = {a0:.6g} is constant")
    if v > POLYDISC_MAX_DELAYS:
        return PolydiscTest(None, math.nan, delays,
                            f"P(z) involves {v} delays; the rigorous polydisc test handles at most "
                            f"{POLYDISC_MAX_DELAYS}")
    # the univariate restrictions first (cheap, and a zero inside the disc is a proven failure)
    for k in range(v):
        rows = ~np.any(Ku[:, :k] > 0, axis=1)
        c = np.zeros(int(Ku[rows, k].max(initial=0)) + 1)
        np.add.at(c, Ku[rows, k], au[rows])
        arg = ", ".join(["0"] * k + ["z"] + ["1"] * (v - k - 1))
        name = f"z -> P({arg}) (z = z_tau{delays[k]})"
        count, _, why = disc_zero_count(c)
        if count is None:
            return PolydiscTest(None, math.nan, delays, f"{name} could not be decided on the unit circle: {why}")
        if count > 0:
            return PolydiscTest(False, math.nan, delays,
                                f"P(z) = 0 on the closed unit polydisc: {name} has {count} zero(s) in |z| < 1")
    lower, sampled = torus_min_lower(au, Ku)
    if not lower > 0:
        why = (f"P vanishes on the torus (min |P| sampled {sampled:.3g})" if sampled <= 1e-9 * scale else
               f"min |P| on the torus (sampled {sampled:.3g}) could not be shown > 0 within {TORUS_BUDGET} "
               "evaluations")
        return PolydiscTest(None, float(lower), delays, why)
    return PolydiscTest(True, float(lower), delays,
                        f"P(z) != 0 on the closed unit polydisc, min |P| on the torus >= {lower:.6g}")


# --------------------------------------------------------------------------------------------
# Strong stability over a window
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StrongStability:
    """Whether the difference operator is strongly stable over a delay window (robust C_D < 0).

    Attributes:
        strongly_stable: the verdict (True for a retarded system).
        gamma0: max_theta rho(sum_j E_j e^{i theta_j}) of a state-space system (NaN otherwise).
        worst: the largest robust C_D found on the checked points (1/s; -inf retarded).
        reason: one line saying why the CTCR count from zero delay is (in)valid.
        method: what decided: "retarded", "gamma0" (state space) or "polydisc" (quasi-polynomial).
        torus_min: a quasi-polynomial: the proven lower bound of min |P| on the torus (NaN otherwise).
        polydisc: a quasi-polynomial: True proven P != 0 on the closed unit polydisc, False proven
            P = 0 somewhere on it, None undecided (see :class:`PolydiscTest`).
    """

    strongly_stable: bool
    gamma0: float
    worst: float
    reason: str
    method: str = ""
    torus_min: float = math.nan
    polydisc: bool | None = None


def strong_stability(system, points) -> StrongStability:
    """Strong stability of ``system`` for the CTCR count through the delay points (P, m) (a fan of
    directions through the window, see :func:`fan`). State space: gamma0 < 1 decides (it does not
    depend on the delays). A quasi-polynomial: the rigorous closed-polydisc test decides
    (:func:`polydisc_test`; sufficient for every delay point, so a failure reads "not proven"); the
    robust C_D estimated on ``points`` is reported as ``worst``."""
    if not is_neutral(system):
        return StrongStability(True, math.nan, -math.inf, "retarded system: no essential spectrum", "retarded")
    pts = np.asarray(points, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        ess = essential_spectrum_bound(system, pts)
    worst = float(np.max(ess.bound)) if ess.bound.size else -math.inf
    E = getattr(system, "neutral", None)
    if E is not None:
        g0 = _gamma0(np.asarray(E))
        ok = g0 < 1.0 - 1e-9 and worst < 0
        why = (f"strongly stable: gamma0 = max_theta rho(sum_j E_j e^(i theta_j)) = {g0:.6g} < 1 (any delays)" if ok
               else f"not strongly stable: gamma0 = max_theta rho(sum_j E_j e^(i theta_j)) = {g0:.6g} >= 1")
        if g0 < 1.0 - 1e-9 and not worst < 0:
            why = f"not strongly stable: robust C_D = {worst:.6g} >= 0 at a checked delay point"
        return StrongStability(bool(ok), float(g0), worst, why, "gamma0")
    a, K = difference_operator(system)
    pd = polydisc_test(a, K)
    cd = f"robust C_D <= {worst:.6g} on the checked delay points" if np.isfinite(worst) else ""
    if pd.zero_free is True:
        why = f"strongly stable (proven: {pd.reason}{'; ' + cd if cd else ''})"
    else:
        why = f"not proven strongly stable: {pd.reason}"
        if pd.zero_free is False:
            why += " (so some delay direction from zero delay has robust C_D >= 0 where all delays are free)"
        elif cd:
            why += f" ({cd})"
    return StrongStability(pd.zero_free is True, math.nan, worst, why, "polydisc", pd.torus_min, pd.zero_free)


def fan(m: int, free, fix, hi, n: int = FAN) -> np.ndarray:
    """Delay points (n', m) on a fan of directions through the box [0, hi] of the free delays (fixed
    delays at their values): the sign of robust C_D depends on the direction only (without fixed
    delays), so these cover the whole box; the axes (one free delay at 0) are included. With fixed
    delays, several radii per direction."""
    free = list(free)
    hi = np.maximum(np.asarray(hi, dtype=np.float64), 1e-3)
    if len(free) == 1:
        dirs = np.ones((1, 1))
    else:
        ang = np.linspace(0.0, 0.5 * np.pi, n)
        dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    # with fixed delays C_D is no longer homogeneous in the free ones: sample radii too (a heuristic
    # for a quasi-polynomial; a state-space system is decided by gamma0, whatever the delays)
    rad = [1.0] if not fix else list(np.geomspace(1.0 / 16, 1.0, 16 if len(free) == 1 else 4))
    out = []
    for r in rad:
        for d in dirs:
            t = np.zeros(m)
            t[free] = r * d * hi / np.max(np.abs(d) + 1e-300)
            for J, v in fix.items():
                t[J - 1] = v
            out.append(t)
    return np.asarray(out)

