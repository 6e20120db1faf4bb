"""Sampled-data stability of the digital rig, exactly: spectral radius of the discrete-time loop.

The rig of Section IV is a digital loop: the plant x' = A x + B V of eq. (15) is sampled every
h = 1 ms, the controller's voltage is held over each sample (zero-order hold), and each channel's
feedback is delayed by a whole number of samples d_j = tau_j / h (the 7 ms inherent delay is part
of tau_j). With the convention

    u[k] = K1 e[k - d1] + K2 e[k - d2],   e = x_d - x,   V(t) = u[k] for t in [kh, (k+1)h),

and the ZOH discretisation x[k+1] = Ad x[k] + Bd u[k] (Ad = e^{Ah}, Bd = int_0^h e^{As} ds B),
the regulated loop (x_d = 0) is a finite-dimensional discrete-time system. For single-input
feedback its characteristic polynomial is scalar: by the matrix determinant lemma,

    det(zI - Ad + Bd (K1 z^-d1 + K2 z^-d2)) = a(z) + z^-d1 n1(z) + z^-d2 n2(z),

with a(z) = det(zI - Ad) and n_j(z) = K_j adj(zI - Ad) Bd = det(zI - Ad + Bd K_j) - a(z), so

    p(z) = z^D a(z) + z^(D - d1) n1(z) + z^(D - d2) n2(z),   D = max(d1, d2),

a polynomial of degree 4 + D (far cheaper than the 4 (D + 1)-dimensional lifted state matrix,
whose eigenvalues it shares). The loop is asymptotically stable iff its spectral radius
rho = max |z| < 1; ``rate = ln(rho) / h`` (1/s) is the equivalent continuous-time decay rate
that compares with Re(s_dominant) of eq. (20).

With the filtered differentiator of the simulator (``velocity_bandwidth`` = omega_c, backward
Euler: v[k] = (v[k-1] + omega_c (p[k] - p[k-1])) / (1 + omega_c h)) the velocity estimate is
D(z) p with D(z) = omega_c (z - 1) / ((1 + omega_c h) z - 1), and the numerators split into a
position part and a velocity part; p(z) gains one degree.

Where the sampled and the continuous maps differ (measured with this module and
:func:`jaxctcr.rightmost_roots`): at T1 and T2 the equivalent rates are -2.760 and -2.979 against
Re(s_dom) = -2.758 and -2.978 of the continuous model; but at (30, 7) ms the continuous map says
-3.08 while the digital loop decays at only -0.81 /s. There a fast root (about 175 rad/s) sits
near the tau2 ~ 8 ms stability boundary, and the hold adds about half a sample of delay
(phase omega h / 2 = 5 degrees at 175 rad/s), which pushes it most of the way across. Checked
(:func:`compare_with_continuous`): the continuous map half a sample later, at tau + h/2, gives
-2.75961, -2.97874 and -0.866 at these points against the digital -2.75960, -2.97873 and -0.812.
The maps differ wherever a crossing of high frequency omega_c is close: the boundary shifts by
about h/2 in each delay, and the rates differ most where the rightmost root is fast. Even at zero
delay the digital loop is not the continuous one: -2.7363 against -2.7346 (the continuous loop at
(0.5, 0.5) ms: -2.7363).
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from .._runtime.progress import progress_bar
from .._core.results import FieldsJson
from .._examples.rig import SAMPLE_PERIOD, CartPendulum, cart_pendulum
from .._core.validate import check_taus, whole_steps

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

__all__ = [
    "SampledStability",
    "SampledComparison",
    "sampled_characteristic_polynomial",
    "sampled_spectral_radius",
    "sampled_map",
    "compare_with_continuous",
    "zoh_discretise",
    "delays_in_samples",
]

#: Delay points beyond this many (grouped by degree) show a progress bar.
_PROGRESS_POINTS = 2000
#: Companion matrices per batched eigenvalue call (memory: chunk * (D + 5)^2 * 8 bytes).
_CHUNK = 256


def zoh_discretise(A: ArrayLike, B: ArrayLike, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Ad = e^{A h} and Bd = int_0^h e^{A s} ds B (exact zero-order-hold discretisation)."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64).reshape(-1)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = scipy.linalg.expm(M * h)
    return E[:n, :n], E[:n, n]


def delays_in_samples(taus, h: float, name: str = "taus") -> np.ndarray:
    """Delays (..., 2) in seconds as whole numbers of samples; refuses off-grid delays."""
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"sample_period must be a positive number of seconds; got {h!r}")
    return whole_steps(check_taus(taus, 2, name), h, "samples", name)


def _rig(rig) -> CartPendulum:
    r = cart_pendulum() if rig is None else rig
    if not isinstance(r, CartPendulum):
        raise TypeError(f"rig must be a CartPendulum (jaxctcr.cart_pendulum()); got {type(r).__name__}")
    return r


def _check_bandwidth(velocity_bandwidth):
    if velocity_bandwidth is None:
        return None
    w = float(velocity_bandwidth)
    if not (np.isfinite(w) and w > 0):
        raise ValueError(
            f"velocity_bandwidth must be a positive number of rad/s (or None for ideal velocities); "
            f"got {velocity_bandwidth!r}"
        )
    return w


def _pad(p, length):
    p = np.asarray(p, dtype=np.float64)
    return np.concatenate([np.zeros(length - p.size), p])


class _Loop:
    """The polynomial pieces of one rig at one sample period (independent of the delays)."""

    def __init__(self, rig: CartPendulum, h: float, bandwidth):
        Ad, Bd = zoh_discretise(rig.A, rig.B, h)
        self.Ad_minus_I = Ad - np.eye(4)
        self.Bd = Bd
        self.K = (np.asarray(rig.K1), np.asarray(rig.K2))
        self.h, self.bandwidth = h, bandwidth
        a = np.poly(Ad)

        def num(K):
            return _pad(np.poly(Ad - np.outer(Bd, K)) - a, 5)

        if bandwidth is None:
            self.base = a                                    # degree 4
            self.channel = [num(rig.K1), num(rig.K2)]       # degree <= 3 (padded to 5)
        else:
            w = bandwidth
            nD = w * np.array([1.0, -1.0])                   # omega_c (z - 1)
            dD = np.array([1.0 + w * h, -1.0])               # (1 + omega_c h) z - 1
            self.base = np.polymul(a, dD)                    # degree 5
            self.channel = []
            for K in (rig.K1, rig.K2):
                Kp = K * np.array([1.0, 1.0, 0.0, 0.0])      # gains on measured positions
                Kv = np.array([K[2], K[3], 0.0, 0.0])        # velocity gains, acting on D(z) p
                term = np.polyadd(np.polymul(num(Kp), dD), np.polymul(num(Kv), nD))
                self.channel.append(_pad(term, 6))
        self.width = self.base.size                          # 5 (ideal) or 6 (filter)

    def characteristic(self, w, d):
        """det(zI - Ad + Bd G(z)) at z = 1 + w (the same zeros as p(z) away from z = 0), batched:
        w (N,) complex, d (N, 2) samples. Written in w = z - 1 because the roots of interest sit
        near z = 1, where the polynomial's coefficients cancel (about 1e-9 relative in z)."""
        log_z = np.log1p(w)
        G = 0
        for j, K in enumerate(self.K):
            shift = np.exp(-d[:, j] * log_z)[:, None]
            if self.bandwidth is None:
                G = G + shift * K[None, :]
            else:
                wc, h = self.bandwidth, self.h
                Dz = wc * w / (wc * h + (1 + wc * h) * w)
                Kp = K * np.array([1.0, 1.0, 0.0, 0.0])
                Kv = np.array([K[2], K[3], 0.0, 0.0])
                G = G + shift * (Kp[None, :] + Dz[:, None] * Kv[None, :])
        M = w[:, None, None] * np.eye(4) - self.Ad_minus_I + self.Bd[None, :, None] * G[:, None, :]
        return np.linalg.det(M)

    def polish(self, z, d, iterations: int = 4):
        """Newton on :meth:`characteristic` from the companion estimates z; keeps a step only
        where it lowers the residual. Returns the refined w = z - 1."""
        w = z.astype(np.complex128) - 1.0
        f = self.characteristic(w, d)
        for _ in range(iterations):
            delta = 1e-7 * np.maximum(np.abs(w), 1e-9)
            df = (self.characteristic(w + delta, d) - self.characteristic(w - delta, d)) / (2 * delta)
            with np.errstate(all="ignore"):
                step = f / df
            w_new = w - np.where(np.isfinite(step), step, 0)
            f_new = self.characteristic(w_new, d)
            better = (np.abs(f_new) < np.abs(f)) & (np.abs(w_new - w) < 1e-6)
            w = np.where(better, w_new, w)
            f = np.where(better, f_new, f)
        return w

    def polynomial(self, d1: int, d2: int) -> np.ndarray:
        D = max(d1, d2)
        p = np.zeros(D + self.width)
        p[: self.width] += self.base
        p[d1: d1 + self.width] += self.channel[0]
        p[d2: d2 + self.width] += self.channel[1]
        return p


def sampled_characteristic_polynomial(d1: int, d2: int, *, rig: CartPendulum | None = None,
                                      sample_period: float = SAMPLE_PERIOD,
                                      velocity_bandwidth: float | None = None) -> np.ndarray:
    """p(z) of the digital loop with whole-sample delays d1, d2 (coefficients, highest first).

    ``velocity_bandwidth`` (rad/s) adds the simulator's filtered differentiator; None means ideal
    velocities (the sampled plant state itself). See the module docstring for the construction.
    """
    for name, d in (("d1", d1), ("d2", d2)):
        if not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"{name} must be a non-negative whole number of samples; got {d!r}")
    return _Loop(_rig(rig), float(sample_period), _check_bandwidth(velocity_bandwidth)).polynomial(int(d1), int(d2))


@dataclasses.dataclass(frozen=True, eq=False)
class SampledStability(FieldsJson):
    """Spectral radius of the digital loop at each delay point.

    Attributes (shape ``taus.shape[:-1]``):
        taus: (..., 2) total delays tau1, tau2, seconds (whole samples).
        delays: (..., 2) the same in samples, d_j = tau_j / h.
        rho: spectral radius max |z| of p(z); the loop is stable iff rho < 1.
        dominant: the root z of largest modulus (Im >= 0 of a conjugate pair).
        log_rho: ln(rho), computed as Re log1p(z - 1) (accurate where rho is close to 1).
        rate: ln(rho) / h, 1/s: the equivalent continuous-time decay rate (compare Re(s_dom)).
        stable: rho < 1.
        sample_period: h, seconds; velocity_bandwidth: omega_c, rad/s, or None (ideal).
    """

    taus: np.ndarray
    delays: np.ndarray
    rho: np.ndarray
    dominant: np.ndarray
    log_rho: np.ndarray
    sample_period: float
    velocity_bandwidth: float | None

    @property
    def rate(self) -> np.ndarray:
        return self.log_rho / self.sample_period

    @property
    def stable(self) -> np.ndarray:
        return self.rho < 1.0

    @property
    def equivalent_root(self) -> np.ndarray:
        """ln(z_dominant) / h: the continuous-time root the dominant z stands for (1/s)."""
        return np.log(self.dominant.astype(np.complex128)) / self.sample_period


@contextlib.contextmanager
def _single_threaded_blas():
    """OpenBLAS at one thread for the duration (restored after), best effort.

    The companion eigenproblems are many and small (n <= ~200): a threaded LAPACK gains nothing
    on them and, on a busy machine, its spinning threads made each call 5-7 times slower
    (measured: 100 ms against 15 ms at n = 184 on 2 shared cores)."""
    handles = []
    try:
        import ctypes

        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
        for path in paths:
            lib = ctypes.CDLL(path)
            for prefix in ("scipy_openblas", "openblas"):
                for suffix in ("64_", ""):
                    get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    set_ = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and set_ is not None:
                        handles.append((set_, int(get())))
                        break
                else:
                    continue
                break
        for set_, _ in handles:
            set_(1)
    except Exception:           # no /proc, no OpenBLAS, another BLAS: leave it as it is
        handles = []
    try:
        yield
    finally:
        for set_, n in handles:
            try:
                set_(n)
            except Exception:
                pass


def _largest_roots(polys: np.ndarray) -> np.ndarray:
    """The root of largest modulus of each row of a (N, n + 1) stack of polynomials (companion)."""
    N, n1 = polys.shape
    n = n1 - 1
    lead = polys[:, :1]
    C = np.zeros((N, n, n))
    C[:, 0, :] = -polys[:, 1:] / lead
    if n > 1:
        idx = np.arange(n - 1)
        C[:, idx + 1, idx] = 1.0
    ev = np.linalg.eigvals(C)
    mod = np.abs(ev)
    # Of a conjugate pair take the member with Im >= 0 (ties on |z| within rounding).
    top = mod.max(axis=1, keepdims=True)
    score = np.where(mod >= top * (1 - 1e-12), ev.imag, -np.inf)
    pick = np.argmax(score, axis=1)
    return ev[np.arange(N), pick]


def sampled_spectral_radius(taus: ArrayLike, *, rig: CartPendulum | None = None,
                            sample_period: float = SAMPLE_PERIOD, velocity_bandwidth: float | None = None,
                            progress: bool | None = None) -> SampledStability:
    """Spectral radius of the rig's digital loop at each delay point (exact, whole samples).

    Arguments:
        taus: (..., 2) total delays (tau1 for x, x'; tau2 for theta, theta') in seconds; each
            must be a whole number of samples.
        rig: a :class:`~jaxctcr.CartPendulum` (plant A, B and gains K1, K2) (default None: Table I).
        sample_period: h, seconds (1 ms on the rig) (default 0.001).
        velocity_bandwidth: omega_c of the filtered differentiator, rad/s; None for ideal velocities
            (default None).
        progress: show a progress bar (default None: only for large grids).

    Returns a :class:`SampledStability`. The companion matrix of p(z) gives every root (to about
    1e-9 in z, 1e-6 /s in ``rate``: the coefficients cancel near z = 1); the dominant one is then
    polished by Newton on det(zI - Ad + Bd G(z)) written in w = z - 1, to about 1e-13 in z.
    """
    h = float(sample_period)
    d = delays_in_samples(taus, h)
    arr = check_taus(taus, 2)
    loop = _Loop(_rig(rig), h, _check_bandwidth(velocity_bandwidth))
    flat = d.reshape(-1, 2)
    dom = np.zeros(flat.shape[0], dtype=np.complex128)
    log_rho = np.zeros(flat.shape[0])
    Dmax = flat.max(axis=1) if flat.size else np.zeros(0, dtype=np.int64)
    groups = np.unique(Dmax)
    with progress_bar(progress, flat.shape[0] > _PROGRESS_POINTS, total=flat.shape[0],
                      desc="sampled-data radius", unit="pt") as bar, _single_threaded_blas():
        for D in groups:
            idx = np.nonzero(Dmax == D)[0]
            for start in range(0, idx.size, _CHUNK):
                chunk = idx[start:start + _CHUNK]
                polys = np.stack([loop.polynomial(int(flat[i, 0]), int(flat[i, 1])) for i in chunk])
                z = _largest_roots(polys)
                w = loop.polish(z, flat[chunk])
                dom[chunk] = 1.0 + w
                log_rho[chunk] = np.log1p(w).real
                bar.update(chunk.size)
    shape = d.shape[:-1]
    return SampledStability(taus=arr, delays=d, rho=np.exp(log_rho).reshape(shape),
                            dominant=dom.reshape(shape), log_rho=log_rho.reshape(shape), sample_period=h,
                            velocity_bandwidth=_check_bandwidth(velocity_bandwidth))


def sampled_map(tau1_max: float = 0.180, tau2_max: float = 0.170, *, step: float = SAMPLE_PERIOD,
                rig: CartPendulum | None = None, sample_period: float = SAMPLE_PERIOD,
                velocity_bandwidth: float | None = None,
                progress: bool | None = None) -> SampledStability:
    """:func:`sampled_spectral_radius` on the grid tau_j = 0, step, ..., tau_j_max (integer samples).

    The result's arrays have shape (n1, n2) with tau1 along the first axis (``taus[..., 0]``).
    ``step`` must itself be a whole number of samples (1 ms, 2 ms, ...).
    """
    h = float(sample_period)
    ks = delays_in_samples([[step, step]], h, "step")[0, 0]
    if ks < 1:
        raise ValueError(f"step must be at least one sample ({h:g} s); got {step!r}")
    m1 = delays_in_samples([[tau1_max, tau2_max]], h, "tau_max")[0]
    t1 = np.arange(0, m1[0] + 1, ks) * h
    t2 = np.arange(0, m1[1] + 1, ks) * h
    grid = np.stack(np.meshgrid(t1, t2, indexing="ij"), axis=-1)
    return sampled_spectral_radius(grid, rig=rig, sample_period=h, velocity_bandwidth=velocity_bandwidth,
                                   progress=progress)


@dataclasses.dataclass(frozen=True, eq=False)
class SampledComparison(FieldsJson):
    """The digital loop against the continuous map eq. (20) at the same delay points (1/s).

    Attributes (shape of the points):
        sampled_rate: ln(rho) / h of the digital loop.
        continuous_rate: Re(s_dominant) of eq. (20) at tau.
        half_sample_rate: Re(s_dominant) at tau + h / 2 (the hold's average extra delay).
        disagree: the two maps differ on stability (sampled_rate < 0) != (continuous_rate < 0).
    """

    taus: np.ndarray
    sampled_rate: np.ndarray
    continuous_rate: np.ndarray
    half_sample_rate: np.ndarray

    @property
    def disagree(self) -> np.ndarray:
        return (self.sampled_rate < 0) != (self.continuous_rate < 0)


def compare_with_continuous(sampled: SampledStability, *, rig: CartPendulum | None = None) -> SampledComparison:
    """The continuous rightmost roots (:func:`jaxctcr.rightmost_roots`) at the points of ``sampled``.

    The continuous map half a sample later (tau + h/2) reproduces the digital rates to 1e-5 /s at
    T1 and T2 and to 0.06 /s at (30, 7) ms, where the two maps differ by 2.3 /s: the zero-order hold
    delays by about h/2 on average, which matters where the rightmost root is fast.
    """
    from .._roots.rightmost import rightmost_roots

    if not isinstance(sampled, SampledStability):
        raise TypeError(f"expected a SampledStability (sampled_spectral_radius(...)); got {type(sampled).__name__}")
    r = _rig(rig)
    cont = rightmost_roots(r, sampled.taus, count=1).roots[..., 0].real
    half = rightmost_roots(r, sampled.taus + sampled.sample_period / 2, count=1).roots[..., 0].real
    return SampledComparison(taus=sampled.taus, sampled_rate=sampled.rate, continuous_rate=cont,
                             half_sample_rate=half)
