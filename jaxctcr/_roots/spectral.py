"""Chebyshev collocation of the infinitesimal generator (Breda, Maset & Vermiglio 2005;
Michiels & Niculescu, *Stability and Stabilization of Time-Delay Systems*, ch. 2).

For x' = A0 x + sum_l A_l x(t - h_l) on the state space C([-h_max, 0], R^n), the generator
A phi = phi' with domain {phi' (0) = A0 phi(0) + sum_l A_l phi(-h_l)} is collocated at the N + 1
Chebyshev points theta_j = h_max (x_j - 1) / 2, x_j = cos(j pi / N). Its eigenvalues approximate
the rightmost characteristic roots; their accuracy is settled per point by Newton polish and an
argument-principle certificate in :mod:`jaxctcr._roots.rightmost`.

A neutral system x' - sum_l N_l x'(t - h_l) = A0 x + sum_l A_l x(t - h_l) changes only the domain
condition: phi'(0) - sum_l N_l phi'(-h_l) = A0 phi(0) + sum_l A_l phi(-h_l). On an eigenfunction
phi' = lambda phi, so that row becomes lambda (phi(0) - sum_l N_l phi(-h_l)) = A0 phi(0) + ...: a
generalized eigenproblem M v = lambda B v, with B the identity except its first block row, solved
as B^{-1} M. Its spurious eigenvalues near the essential spectrum (the chains of the difference
operator) are expected: every candidate is polished and certified (:mod:`jaxctcr._roots.neutral`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._charfun.quasipoly import require_f64

#: Shortest interval used for the collocation (s). Any h_eff >= h_max is a valid discretisation
#: interval; clamping keeps the matrix finite when every delay is 0.
MIN_INTERVAL = 1e-6


@functools.lru_cache(maxsize=None)
def chebyshev(order: int):
    """Chebyshev points x_j = cos(j pi/N) on [-1, 1], the differentiation matrix (Trefethen,
    *Spectral Methods in MATLAB*, cheb.m) and the barycentric weights."""
    N = int(order)
    j = np.arange(N + 1)
    x = np.cos(np.pi * j / N)
    c = np.where((j == 0) | (j == N), 2.0, 1.0) * (-1.0) ** j
    X = x[:, None] - x[None, :]
    D = np.outer(c, 1.0 / c) / (X + np.eye(N + 1))
    D = D - np.diag(D.sum(axis=1))
    w = (-1.0) ** j * np.where((j == 0) | (j == N), 0.5, 1.0)
    return x, D, w


def _lagrange_row(x_nodes, w, x):
    """Values of the N + 1 Lagrange basis polynomials at x (barycentric, exact at a node)."""
    diff = x - x_nodes
    hit = jnp.abs(diff) < 1e-14
    safe = jnp.where(hit, 1.0, diff)
    terms = w / safe
    bary = terms / jnp.sum(terms)
    onehot = hit.astype(bary.dtype)
    return jnp.where(jnp.any(hit), onehot, bary)


def generator_matrix(A0, A, E, tau, order: int, N=None):
    """The n(N+1) x n(N+1) collocation matrix at ONE delay point tau (shape (m,)).

    A0 (n, n), A (L, n, n) delayed matrices with delays h_l = E[l] . tau; N (L, n, n) the neutral
    matrices (None: retarded), which make it B^{-1} M (see the module docstring).
    """
    require_f64(A0, A, tau)
    n = A0.shape[0]
    x_nodes, D, w = (jnp.asarray(v) for v in chebyshev(order))
    h = E @ tau
    h_eff = jnp.maximum(jnp.max(h, initial=0.0), MIN_INTERVAL)
    Dtheta = (2.0 / h_eff) * D
    big = jnp.kron(Dtheta, jnp.eye(n))
    # row block 0: the domain condition phi'(0) = A0 phi(0) + sum_l A_l phi(-h_l)
    first = jnp.zeros((n, n * (order + 1))).at[:, :n].set(A0)
    if A.shape[0]:
        xs = 1.0 - 2.0 * h / h_eff                          # theta = -h_l  ->  x
        rows = jax.vmap(lambda xv: _lagrange_row(x_nodes, w, xv))(xs)   # (L, N+1)
        first = first + jnp.einsum("lk,lij->ikj", rows, A).reshape(n, n * (order + 1))
    M = big.at[:n, :].set(first)
    if N is None:
        return M
    B = jnp.eye(n * (order + 1))
    B = B.at[:n, :].add(-jnp.einsum("lk,lij->ikj", rows, N).reshape(n, n * (order + 1)))
    return jnp.linalg.solve(B, M)


@functools.partial(jax.jit, static_argnames=("order", "n_candidates"))
def rightmost_eigenvalues(A0, A, E, taus, order: int, n_candidates: int, N=None):
    """The n_candidates eigenvalues of largest real part of the collocation matrix, for a batch
    of delay points taus (P, m). Returns (P, n_candidates) complex128, rightmost first."""
    mats = jax.vmap(lambda t: generator_matrix(A0, A, E, t, order, N))(taus)
    ev = jnp.linalg.eigvals(mats)
    idx = jnp.argsort(-ev.real, axis=-1)[:, :n_candidates]
    return jnp.take_along_axis(ev, idx, axis=-1)


def numpy_generator_matrix(dde, tau, order: int) -> np.ndarray:
    """Reference numpy version of :func:`generator_matrix` (tests and the per-point baseline)."""
    x_nodes, D, w = chebyshev(order)
    n = dde.n
    h = dde.E @ np.asarray(tau, dtype=np.float64)
    h_eff = max(float(h.max(initial=0.0)), MIN_INTERVAL)
    M = np.kron((2.0 / h_eff) * D, np.eye(n))
    first = np.zeros((n, n * (order + 1)))
    first[:, :n] = dde.A0
    for Al, hl in zip(dde.A, h):
        xv = 1.0 - 2.0 * hl / h_eff
        diff = xv - x_nodes
        if np.any(np.abs(diff) < 1e-14):
            row = (np.abs(diff) < 1e-14).astype(float)
        else:
            t = w / diff
            row = t / t.sum()
        first += np.kron(row[None, :], Al)
    M[:n, :] = first
    if getattr(dde, "N", None) is None:
        return M
    B = np.eye(M.shape[0])
    for Nl, hl in zip(dde.N, h):
        xv = 1.0 - 2.0 * hl / h_eff
        diff = xv - x_nodes
        if np.any(np.abs(diff) < 1e-14):
            row = (np.abs(diff) < 1e-14).astype(float)
        else:
            t = w / diff
            row = t / t.sum()
        B[:n, :] -= np.kron(row[None, :], Nl)
    return np.linalg.solve(B, M)
