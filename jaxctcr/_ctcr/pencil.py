"""CTCR without the determinant expansion: the crossing set, kernel curves and NU of a state-space
system from its matrices (the matrix path of :mod:`jaxctcr._ctcr.curves`).

An imaginary root s = i omega at delays tau is a singular point of the matrix

    M(omega, phi) = i omega I - A0 - sum_l A_l e^{-i omega hfix_l} e^{-i E_l . phi},
    phi_j = omega tau_j (free delays), hfix_l = the fixed delays' part of h_l,

so everything CTCR needs comes from n x n matrices instead of the quasi-polynomial det M:

* **The curve equation.** On the curves det M = 0. The continuation, projections and folds of
  :mod:`jaxctcr._ctcr.curves` run unchanged on the scaled determinant (one LU, P M = L U)

      F(omega, phi) = det M / (prod_{i != k} |u_ii| * beta),   k = argmin_i |u_ii|,
      beta = omega + ||A0||_2 + sum_l ||A_l||_2  (the Tisseur backward-error scale on the axis),

  whose modulus min_i |u_ii| / beta bounds the relative backward error sigma_min(M) / beta (Tisseur
  2000) from above up to the factor ||L||_2 <= n, so the residual tolerances keep their meaning. The
  normaliser is held constant under differentiation (``stop_gradient``): F and det M have the same
  zeros and, on the curve, the same tangent; Newton stays quadratic (the omitted term is
  proportional to F). The product is of unit phases, so n = 100 cannot overflow. Its derivatives
  are Jacobi's formula dF = F tr(M^{-1} dM) (a custom JVP: one LU and one inverse serve every
  direction, O(L n^2) each, instead of JAX's differentiated LU), the same values up to rounding.
* **Seeds (completeness).** For fixed (omega, theta_1) and a last free delay that enters linearly
  (every E_{l,last} in {0, 1}: state-space systems), z_2 = e^{-i theta_2} solves the pencil
  det(M_0 - z_2 M_1) = 0 with M_1 = sum_{E_{l,2} = 1} A_l e^{...}. Where M_1 does not depend on
  (omega, theta_1) (no cross terms), it is factored once, M_1 = U V^H of rank r, and
  z_2 = 1 / mu for the eigenvalues mu of the r x r matrix V^H M_0^{-1} U; otherwise mu are the
  eigenvalues of M_0^{-1} M_1. These z_2 play the role of the roots of the z_2-polynomial of the
  expansion path: the same (omega, theta_1) sweep finds a seed wherever a root crosses or nearly
  touches the unit circle, so the completeness argument is the expansion path's (the pencil's
  eigenvalues ARE that polynomial's roots, computed without forming it). The sweep keeps every
  grid point but skips the eigenvalue solve where it cannot matter: where rho(W) <
  e^{-0.05} is proven by ||W^k||_F^(1/k) (k = 1, 2, 4, 8, 16; rho(W)^k <= ||W^k||_F), every z_2 lies
  outside the circle by more than the near-miss margin, so the point's inside count is exactly 0,
  it is no near miss and no neighbour's minimum; next to a change of the count along theta_1 the
  eigenvalues are computed anyway (a crossing seed interpolates both ends). The seeds are then
  exactly those of the full sweep (:meth:`MatrixReduced.seed_roots`); about 2/3 of the points of
  the dense benchmark systems are skipped.
* **One free delay.** The crossing frequencies are the zeros of prod_r (1 - |mu_r|^2)/(1 + |mu_r|^2)
  (mu_r the eigenvalues of M_0^{-1} M_1: a z on the unit circle is a |mu| = 1), continuous in omega
  and changing sign where one z crosses the circle.
* **Root tendencies** from the singular vectors (:func:`jaxctcr._charfun.matrix.sensitivity_point`);
  Proposition 2's check at the kernel points (a delay moved by whole periods 2 pi / omega, where
  Delta(i omega) is the same matrix) reuses the point's SVD (:func:`tendency_kernel_point`).

Every JAX kernel is a single-point function; the seed sweep is a batched numpy LAPACK loop (its
eigenvalue problems are small and, on a GPU, better left on the host).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.cache import CachedKernel

TWO_PI = 2.0 * math.pi
#: Matrix elements of one seed-sweep chunk (memory of the batched numpy solves: 16 bytes each).
SEED_CHUNK_ELEMENTS = 1 << 22
#: Matrix elements of one tendency batch (the SVDs' memory).
TENDENCY_CHUNK_ELEMENTS = 1 << 24
#: The near-miss margin of the seed search (:func:`jaxctcr._ctcr.loops._seeds_general`: a local
#: minimum of min_r |log |z_r|| below it seeds a curve); the sweep skips the eigenvalues of grid
#: points whose z_2 are all provably farther out (:meth:`MatrixReduced.seed_roots`).
SEED_NEAR_MISS = 0.05


class PencilArrays(NamedTuple):
    """The reduced matrix problem as arrays (float64): M = i w I - A0 - sum_l A_l e^{-i w hfix_l - i exps_l.phi}."""

    A0: jax.Array        # (n, n)
    A: jax.Array         # (L, n, n)
    exps: jax.Array      # (L, mf) float: exponents of the free delays
    hfix: jax.Array      # (L,) seconds
    norm_A0: jax.Array   # ||A0||_2
    norm_A: jax.Array    # (L,) ||A_l||_2


def _matrix(P: PencilArrays, w, phi):
    s = 1j * jnp.asarray(w, dtype=jnp.float64)
    e = jnp.exp(-s * P.hfix - 1j * (P.exps @ phi))
    n = P.A0.shape[0]
    return s * jnp.eye(n, dtype=jnp.complex128) - P.A0 - jnp.einsum("l,lij->ij", e, P.A), e


def pencil_ce(P: PencilArrays, w, phi):
    """(F, 1.0): the scaled determinant of the module docstring from one LU factorisation.

    det M = sign(P) prod_i u_ii; F = det M / (prod_{i != k} |u_ii| * beta), k the smallest pivot,
    the normaliser held constant under differentiation. |F| = min_i |u_ii| / beta, and since
    sigma_min(M) <= ||L||_2 min_i |u_ii| <= n min_i |u_ii| (partial pivoting: |l_ij| <= 1), a small F
    proves a small backward error; the reverse need not hold, so a true point may be rejected
    (reported degenerate), never a false one accepted. The curve points are then re-checked with
    the singular-value backward error (:func:`jaxctcr._charfun.matrix.tendency_point`).

    Derivatives (:func:`_scaled_det`'s custom JVP): dF = F tr(M^{-1} dM) (Jacobi's formula, the
    normaliser constant), from the same LU and one inverse: the Jacobian of the curve equation
    costs O(n^3) once plus O(L n^2) per direction, instead of JAX's differentiated LU (two
    triangular solves of n x n per direction).
    """
    return _scaled_det(P.A0, P.A, P.exps, P.hfix, P.norm_A0, P.norm_A,
                       jnp.asarray(w, dtype=jnp.float64), jnp.asarray(phi, dtype=jnp.float64)), jnp.float64(1.0)


def _scaled_det_parts(A0, A, exps, hfix, norm_A0, norm_A, w, phi):
    s = 1j * w
    e = jnp.exp(-s * hfix - 1j * (exps @ phi))
    n = A0.shape[0]
    M = s * jnp.eye(n, dtype=jnp.complex128) - A0 - jnp.einsum("l,lij->ij", e, A)
    lu, piv, _ = jax.lax.linalg.lu(M)
    d = jnp.diagonal(lu)
    ad = jax.lax.stop_gradient(jnp.maximum(jnp.abs(d), 1e-300))
    swaps = jnp.sum(piv != jnp.arange(piv.shape[0], dtype=piv.dtype))
    sign = jnp.where(swaps % 2 == 0, 1.0, -1.0)
    beta = jax.lax.stop_gradient(jnp.abs(w) + norm_A0 + jnp.sum(norm_A * jnp.abs(e)))
    F = sign * jnp.prod(d / ad) * (jnp.min(ad) / jnp.maximum(beta, 1e-300))
    return F, lu, piv, e


@jax.custom_jvp
def _scaled_det(A0, A, exps, hfix, norm_A0, norm_A, w, phi):
    return _scaled_det_parts(A0, A, exps, hfix, norm_A0, norm_A, w, phi)[0]


@_scaled_det.defjvp
def _scaled_det_jvp(primals, tangents):
    A0, A, exps, hfix, norm_A0, norm_A, w, phi = primals
    dA0, dA, dexps, dhfix, _, _, dw, dphi = tangents
    F, lu, piv, e = _scaled_det_parts(*primals)
    n = A0.shape[0]
    G = jax.scipy.linalg.lu_solve((lu, piv), jnp.eye(n, dtype=jnp.complex128))      # M^{-1}
    tA = jnp.einsum("ij,lji->l", G, A.astype(jnp.complex128))                          # tr(G A_l)
    # dM = i dw I - dA0 - sum_l e_l dA_l - sum_l e_l dx_l A_l,  x_l = -i (w hfix_l + exps_l . phi)
    dx = -1j * (dw * hfix + w * dhfix + dexps @ phi + exps @ dphi)
    tr = (1j * dw * jnp.trace(G) - jnp.einsum("ij,ji->", G, dA0.astype(jnp.complex128))
          - jnp.einsum("l,ij,lji->", e, G, dA.astype(jnp.complex128)) - jnp.sum(e * dx * tA))
    dF = F * tr
    return F, jnp.where(jnp.isfinite(dF), dF, 0.0)


def unit_margin(P: PencilArrays, w):
    """One free delay (exps in {0, 1}): prod_r (1 - |mu_r|^2) / (1 + |mu_r|^2), mu_r the eigenvalues of
    M_0^{-1} M_1; zero exactly where a z = 1/mu lies on the unit circle."""
    s = 1j * jnp.asarray(w, dtype=jnp.float64)
    e = jnp.exp(-s * P.hfix)
    lin = P.exps[:, 0]
    n = P.A0.shape[0]
    M0 = s * jnp.eye(n, dtype=jnp.complex128) - P.A0 - jnp.einsum("l,lij->ij", e * (1.0 - lin), P.A)
    M1 = jnp.einsum("l,lij->ij", e * lin, P.A)
    mu = jnp.linalg.eigvals(jnp.linalg.solve(M0, M1))
    a = jnp.abs(mu) ** 2
    f = jnp.where(jnp.isfinite(a), (1.0 - a) / (1.0 + a), -1.0)
    return jnp.prod(f)


@dataclasses.dataclass(frozen=True, eq=False)
class MatrixReduced:
    """The matrix twin of :class:`jaxctcr._ctcr.curves.Reduced` (same interface for the CTCR drivers)."""

    dde: object              # the LinearDDE (state space)
    A0: np.ndarray
    A: np.ndarray            # (L, n, n)
    exps: np.ndarray         # (L, mf) int
    hfix: np.ndarray         # (L,) seconds
    free: tuple
    fix: dict
    m: int
    qp = None                # no quasi-polynomial on this path
    coeffs = None

    @property
    def mf(self) -> int:
        return len(self.free)

    @property
    def affine(self) -> bool:       # the closed form needs the quasi-polynomial's phasors
        return False

    @property
    def degrees(self) -> tuple:
        return tuple(int(d) for d in self.exps.max(axis=0))

    def key(self) -> tuple:
        return ("matrix", self.A0.tobytes(), self.A.tobytes(), self.exps.tobytes(), self.hfix.tobytes(),
                self.exps.shape, self.A0.shape)

    def arrays(self) -> PencilArrays:
        sv = np.linalg.svd(self.A, compute_uv=False) if self.A.shape[0] else np.zeros((0, 1))
        return PencilArrays(jnp.asarray(self.A0), jnp.asarray(self.A), jnp.asarray(self.exps, dtype=jnp.float64),
                            jnp.asarray(self.hfix, dtype=jnp.float64),
                            jnp.asarray(float(np.linalg.norm(self.A0, 2))), jnp.asarray(sv.max(axis=1, initial=0.0)))

    def tendency_arrays(self):
        from .._charfun.matrix import matrix_arrays

        return matrix_arrays(self.dde)

    def full_taus(self, omega, phi) -> np.ndarray:
        return full_taus(omega, phi, self.free, self.fix, self.m)

    def zero_root(self) -> bool:
        """s = 0 is a root for every delay: A0 + sum_l A_l singular (relative to its norm)."""
        Z = self.A0 + self.A.sum(axis=0)
        sv = np.linalg.svd(Z, compute_uv=False)
        return bool(sv[-1] <= 1e-12 * max(sv[0], 1e-300))

    # ---- the z_last pencil ------------------------------------------------------------------

    def check_linear_last(self):
        last = self.exps[:, -1]
        if np.any(last > 1):
            raise NotImplementedError(
                "the matrix CTCR path needs the last free delay to enter linearly (each delayed matrix "
                "carries that delay at most once); this system has terms e^{-k tau s} with k > 1 in it: "
                "use the quasi-polynomial path (JAXCTCR_MAX_EXPANSION_STATES) or swap the two free delays")

    def last_roots(self, w, heads, skip_outside: float | None = None):
        """z_last at every (omega, head) pair: w (B,), heads (B, mf - 1) phases -> (B, r) (inf where
        the pencil has an infinite eigenvalue).

        ``skip_outside`` (a margin delta > 0): the eigenvalues are not computed where every z_last
        provably has |z| > e^delta (the whole spectrum outside the unit circle with margin); those
        rows are +inf, and a second array (B,) bool marks them. The proof: z = 1/mu for the
        eigenvalues mu of W, and rho(W) = rho(W^k)^(1/k) <= ||W^k||_F^(1/k) for every k (k = 1, 2,
        4, ..., 16 by repeated squaring, rescaled against overflow), so ||W^k||_F^(1/k) <
        e^{-delta} (1 - 1e-6) gives every |log |z|| > delta; the margin 1e-6 covers the rounding
        of the products and of the eigenvalue solver at the other rows. The rows that remain get
        exactly the eigenvalues they would get without skipping (the same W, the same LAPACK call
        on each matrix)."""
        self.check_linear_last()
        n = self.A0.shape[0]
        w = np.asarray(w, dtype=np.float64)
        heads = np.asarray(heads, dtype=np.float64).reshape(w.size, self.mf - 1)
        lin = self.exps[:, -1].astype(bool)
        head_e = self.exps[:, :-1].astype(np.float64)
        const1 = not np.any(head_e[lin]) and not np.any(self.hfix[lin])
        if const1:
            U, S, Vh = np.linalg.svd(self.A[lin].sum(axis=0))
            r = int(np.sum(S > 1e-13 * max(S.max(initial=0.0), 1e-300)))
            U = U[:, :r] * S[:r]
            Vh = Vh[:r]
            # full rank: W' = M_0^{-1} M_1 = Vh^H W Vh is unitarily similar to W = Vh M_0^{-1} U (the
            # same eigenvalues and the same ||W^k||_F, so the same proofs below) and saves the
            # product Vh @ X (as costly as the solve at n = 50)
            full = r == n
            if full:
                A1 = self.A[lin].sum(axis=0)
        else:
            r = n
            full = False
        out = np.empty((w.size, r), dtype=np.complex128)
        skipped = np.zeros(w.size, bool)
        B = max(1, SEED_CHUNK_ELEMENTS // (n * n))
        eye = np.eye(n)
        for c0 in range(0, w.size, B):
            ww = w[c0:c0 + B, None]
            e = np.exp(-1j * ww * self.hfix[None, :] - 1j * heads[c0:c0 + B] @ head_e.T)      # (b, L)
            M0 = 1j * ww[..., None] * eye - self.A0 - np.einsum("bl,lij->bij", e * ~lin, self.A)
            if const1 and full:
                W = _solve(M0, np.broadcast_to(A1.astype(np.complex128), (M0.shape[0], n, n)))
            elif const1:
                X = _solve(M0, np.broadcast_to(U, (M0.shape[0], n, r)))
                W = Vh @ X
            else:
                M1 = np.einsum("bl,lij->bij", e * lin, self.A)
                W = _solve(M0, M1)
            sk = np.zeros(W.shape[0], bool)
            if skip_outside is not None and r:
                sk = _spectrum_inside_disk(W, math.exp(-skip_outside) * (1.0 - 1e-6))
            skipped[c0:c0 + B] = sk
            blk = np.full((W.shape[0], r), np.inf, dtype=np.complex128)
            todo = np.flatnonzero(~sk)
            if todo.size:
                mu = np.linalg.eigvals(W[todo]) if r else np.zeros((todo.size, 0), complex)
                with np.errstate(divide="ignore", invalid="ignore"):
                    blk[todo] = np.where(np.abs(mu) > 0, 1.0 / mu, np.inf)
            out[c0:c0 + B] = blk
        if skip_outside is None:
            return out
        return out, skipped

    def seed_roots(self, w, th) -> np.ndarray:
        """z_2 on the (omega, theta_1) seed grid: (nw, nth, r).

        Entries that the seed search of :func:`jaxctcr._ctcr.loops._seeds_general` cannot use are
        not computed: a grid point where every z_2 provably lies outside the circle with the
        margin of its near-miss test (|log |z|| > 0.05, :meth:`last_roots`) has no root inside
        (its count is exactly 0) and no near miss, and is not a near-miss neighbour's minimum;
        it reads +inf, except next to a change of the count along theta_1 (a crossing seed
        interpolates both ends), where the eigenvalues are computed after all. So the seeds are
        those of the full sweep."""
        W, T = np.meshgrid(w, th, indexing="ij")
        Z, sk = self.last_roots(W.ravel(), T.ravel()[:, None], skip_outside=SEED_NEAR_MISS)
        Z = Z.reshape(W.shape + (Z.shape[-1],))
        sk = sk.reshape(W.shape)
        if sk.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                neg = np.sum(np.log(np.abs(Z)) < 0, axis=-1)
            change = neg != np.roll(neg, -1, axis=1)
            need = sk & (change | np.roll(change, 1, axis=1))
            ii, jj = np.nonzero(need)
            if ii.size:
                Z[ii, jj] = self.last_roots(w[ii], th[jj][:, None])
        return Z

    def points_1d_roots(self, w) -> np.ndarray:
        """One free delay: z at each crossing frequency (B, r)."""
        return self.last_roots(np.asarray(w, dtype=np.float64), np.zeros((np.size(w), 0)))


def _frobenius(X):
    """(B,) Frobenius norms of a stack of complex matrices (as one real dot product per matrix)."""
    Xf = X.view(np.float64).reshape(X.shape[0], -1)
    return np.sqrt(np.einsum("bi,bi->b", Xf, Xf))


def _spectrum_inside_disk(W, radius, max_power: int = 16):
    """(B,) bool: rho(W_b) < radius proven by ||W^k||_F^(1/k) < radius for some k = 1, 2, 4, ...,
    max_power (rho(W)^k = rho(W^k) <= ||W^k||_F). The powers are rescaled after each squaring (log
    of the norm accumulated), so nothing overflows; a row stops squaring once proven, or once its
    bound is so far above the radius that the remaining squarings are unlikely to bring it below
    (for a diagonalisable W the bound exceeds rho by at most (sqrt(r) kappa(V))^(1/k); rows whose
    bound is above radius (4 sqrt(r))^(1/k) are left). That cut only saves work: every row not
    proven gets its eigenvalues."""
    B, r = W.shape[0], W.shape[-1]
    out = np.zeros(B, bool)
    W = np.ascontiguousarray(W)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        nrm = _frobenius(W)
        logb = np.log(nrm)                                  # log ||W^k||_F, k = 1
        ok = np.isfinite(logb) & (nrm > 0)
        out[ok & (nrm < radius)] = True
        k = 1
        lr = math.log(radius)
        cut = math.log(4.0 * math.sqrt(max(r, 1)))
        active = np.flatnonzero(ok & ~out & (logb - lr < cut))
        X = W[active] / nrm[active, None, None]
        while active.size and 2 * k <= max_power:
            X = X @ X
            k *= 2
            n2 = _frobenius(X)
            fin = np.isfinite(n2) & (n2 > 0)
            logb[active] = np.where(fin, 2.0 * logb[active] + np.log(np.where(fin, n2, 1.0)), np.inf)
            proven = fin & (logb[active] / k < lr)
            out[active[proven]] = True
            keep = fin & ~proven & (logb[active] / k - lr < cut / k)
            active, X = active[keep], X[keep] / n2[keep, None, None]
    return out


def full_taus(omega, phi, free, fix, m) -> np.ndarray:
    """Delay points (P, m), seconds, from kernel coordinates (omega (P,), phi (P, mf)): tau_j =
    phi_j / omega for the free delays, the fixed ones ({J: s}, 1-based) as given. Shared by both
    reduced problems (:class:`jaxctcr._ctcr.problem.Reduced` and :class:`MatrixReduced`)."""
    omega = np.asarray(omega, dtype=np.float64)
    out = np.zeros(omega.shape + (m,))
    for i, j in enumerate(free):
        out[..., j] = np.asarray(phi)[..., i] / omega
    for j, v in fix.items():
        out[..., j - 1] = v
    return out


def _solve(M, R):
    """Batched solve; a batch member that is singular (a root of M_0 itself) gets NaN rows."""
    try:
        return np.linalg.solve(M, R)
    except np.linalg.LinAlgError:
        out = np.empty(np.broadcast_shapes(M.shape[:-2], R.shape[:-2]) + R.shape[-2:], dtype=np.complex128)
        R = np.broadcast_to(R, out.shape)
        for b in range(M.shape[0]):
            try:
                out[b] = np.linalg.solve(M[b], R[b])
            except np.linalg.LinAlgError:
                out[b] = np.nan
        return out


def reduce_matrix(dde, fix: Mapping[int, float], free: Sequence[int]) -> MatrixReduced:
    E = np.asarray(dde.E, dtype=np.int64)
    hfix = np.zeros(E.shape[0])
    for j, v in fix.items():
        hfix = hfix + E[:, j - 1] * v
    A = np.asarray(dde.A, dtype=np.float64).reshape(-1, *np.shape(dde.A0))
    return MatrixReduced(dde=dde, A0=np.asarray(dde.A0, dtype=np.float64), A=A, exps=E[:, list(free)],
                         hfix=hfix, free=tuple(free), fix=dict(fix), m=E.shape[1])


def absent_matrix_delays(dde, samples: int = 4, tol: float = 1e-10) -> tuple:
    """0-based delays that det Delta does not depend on: their delayed matrices are all zero, or
    M_0^{-1} M_1 (the terms carrying the delay against the rest) is nilpotent, checked as
    det(I - z M_0^{-1} M_1) = 1 to ``tol`` for z = e^{i 1.1}, 1.7 e^{-i 2.3} at ``samples``
    pseudo-random (omega, other phases) (e.g. a predecessor-following platoon, whose block
    triangular matrices make its determinant independent of the communication delay)."""
    E = np.asarray(dde.E)
    A = np.asarray(dde.A, dtype=np.float64).reshape(E.shape[0], *np.shape(dde.A0))
    A0 = np.asarray(dde.A0, dtype=np.float64)
    n = A0.shape[0]
    used = np.abs(A).reshape(E.shape[0], -1).sum(axis=1) > 0
    scale = max(float(np.linalg.norm(A0, 2) + sum(np.linalg.norm(a, 2) for a in A)), 1.0)
    rng = np.random.default_rng(20261216)
    out = []
    for j in range(E.shape[1]):
        lin = used & (E[:, j] != 0)
        if not lin.any():
            out.append(j)
            continue
        if np.any(E[lin, j] != 1):
            continue
        absent = True
        for _ in range(samples):
            w = scale * rng.uniform(0.1, 1.0)
            ph = rng.uniform(0, TWO_PI, E.shape[1])
            ph[j] = 0.0
            e = np.exp(-1j * (E @ ph)) * used
            M0 = 1j * w * np.eye(n) - A0 - np.einsum("l,lij->ij", e * ~lin, A)
            M1 = np.einsum("l,lij->ij", e * lin, A)
            try:
                W = np.linalg.solve(M0, M1)
            except np.linalg.LinAlgError:
                continue
            for z in (np.exp(1.1j), 1.7 * np.exp(-2.3j)):
                if abs(np.linalg.det(np.eye(n) - z * W) - 1.0) > tol:
                    absent = False
                    break
            if not absent:
                break
        if absent:
            out.append(j)
    return tuple(out)


def state_space_omega_bound(dde) -> float:
    """|omega| <= ||A0||_2 + sum_l ||A_l||_2 for an imaginary root i omega (an eigenvalue of
    A0 + sum_l A_l z_l with |z_l| = 1)."""
    A = np.asarray(dde.A).reshape(-1, *np.shape(dde.A0))
    return float(np.linalg.norm(dde.A0, 2) + sum(np.linalg.norm(a, 2) for a in A))


# --------------------------------------------------------------------------------------------
# Root tendencies and Proposition 2 from one SVD a point
# --------------------------------------------------------------------------------------------

def tendency_kernel_point(M, w, tau, taus_k):
    """:func:`jaxctcr._charfun.matrix.tendency_point` at (w, tau), plus ds/dtau at the points ``taus_k``
    (K, m): the same point with one delay moved by whole periods 2 pi / w (Proposition 2's kernel
    points). Delta(i w) is the same matrix there (e^{-i w (tau_j + 2 pi k / w)} = e^{-i w tau_j}), so
    are its singular vectors u, v and the numerator u^H dDelta/dtau_j v; only the denominator
    u^H Delta'(i w) v changes, through h_l = E_l . tau: one SVD serves all K + 1 points.

    Returns (ds/dtau (m,), multiplicity measure, backward error, ds/dtau at each kernel point (K, m)).
    """
    from .._charfun.matrix import _delta, _scale

    s = 1j * jnp.asarray(w, dtype=jnp.float64)
    D, _, e, h = _delta(M, s, tau)
    U, S, Vh = jnp.linalg.svd(D)
    v = jnp.conj(Vh[-1])
    u = U[:, -1]
    scale = jnp.maximum(_scale(M, s, e), jnp.finfo(jnp.float64).tiny)
    c = jnp.einsum("i,lij,j->l", jnp.conj(u), M.A, v)          # u^H A_l v
    uv = jnp.vdot(u, v)
    den = uv + jnp.sum(h * e * c)
    mult = jnp.abs(den) * jnp.maximum(1.0, jnp.abs(s)) / scale
    if S.shape[0] > 1:
        mult = jnp.minimum(mult, S[-2] / scale)
    num = (c * e * s) @ M.E
    hk = taus_k @ M.E.T                                         # (K, L)
    den_k = uv + hk @ (e * c)
    return -num / den, mult, S[-1] / scale, -num[None, :] / den_k[:, None]


def _tendency_kernel_arrays(M, omega, taus, taus_k):
    return jax.vmap(tendency_kernel_point, in_axes=(None, 0, 0, 0))(M, omega, taus, taus_k)


_tendency_kernel_jit = CachedKernel(_tendency_kernel_arrays)


def tendency_kernel_batch(M, omega, taus, taus_k):
    """Batched :func:`tendency_kernel_point`: omega (P,), taus (P, m), taus_k (P, K, m) -> numpy
    (S (P, m), mult (P,), residual (P,), S_k (P, K, m))."""
    from .._runtime.batching import pad_rows, pow2_bucket

    omega = np.asarray(omega, dtype=np.float64)
    taus = np.asarray(taus, dtype=np.float64)
    taus_k = np.asarray(taus_k, dtype=np.float64)
    P = omega.size
    n = int(M.A0.shape[0])
    cap = max(256, min(16384, TENDENCY_CHUNK_ELEMENTS // (n * n)))
    outs = []
    for c0 in range(0, P, cap):
        c1 = min(P, c0 + cap)
        B = pow2_bucket(c1 - c0, cap)
        o = _tendency_kernel_jit(M, jnp.asarray(pad_rows(omega[c0:c1], B)), jnp.asarray(pad_rows(taus[c0:c1], B)),
                                 jnp.asarray(pad_rows(taus_k[c0:c1], B)))
        outs.append([np.asarray(a)[:c1 - c0] for a in o])
    return tuple(np.concatenate([o[i] for o in outs]) for i in range(4))
