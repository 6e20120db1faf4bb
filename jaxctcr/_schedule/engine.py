"""The spectral engine of :func:`jaxctcr.schedule`: certified k rightmost roots and their delay
sensitivities ds/dtau at batches of delay points, padded to a few static batch sizes."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .._runtime.batching import bucket, pad_rows
from .._runtime.cache import CachedKernel
from .._charfun.quasipoly import qp_arrays, root_sensitivity, x64
from .._roots.rightmost import rightmost_roots
from .._core.system import as_linear_dde

#: k: rightmost roots tracked per point (the pieces of the max whose linearisations the LP sees).
ROOTS_PER_POINT = 4
#: Static batch sizes (one compilation each) for the spectral engine.
_BUCKETS = (8, 16, 128, 1024)


# --------------------------------------------------------------------------------------------
# The engine: certified roots and their delay sensitivities at batches of points
# --------------------------------------------------------------------------------------------

def _sensitivity_arrays(qp, roots, taus):
    """ds_i/dtau_j at roots (P, K) of CE(.; taus[p]) (P, m) -> (P, K, m) complex."""
    per_point = jax.vmap(root_sensitivity, in_axes=(None, 0, None))
    return jax.vmap(per_point, in_axes=(None, 0, 0))(qp, roots, taus)


#: Jitted, exported once per signature across processes (:class:`jaxctcr._runtime.cache.CachedKernel`).
_sensitivity_batch = CachedKernel(_sensitivity_arrays)


class _Engine:
    """Certified k rightmost roots (:func:`rightmost_roots`) and their sensitivities ds/dtau at
    batches of delay points, padded to a few static batch sizes so that nothing recompiles."""

    def __init__(self, system, count: int = ROOTS_PER_POINT):
        from .._charfun import matrix as _matrix
        from .._core.system import as_linear_dde

        self.system = system
        dde = as_linear_dde(system)
        self.matrix = _matrix.uses_matrix_path(dde)          # large state space: det Delta by LU
        with x64():
            self.qp = _matrix.matrix_arrays(dde) if self.matrix else qp_arrays(system)
        self.m = dde.n_delays
        self.count = count
        self.points = 0
        self.uncertified = 0

    def _padded(self, rows):
        """The quasi-polynomial path: rows padded to a few static sizes (nothing recompiles). The
        matrix path pays per row (a repeated row costs as much as a new one) and sizes its own
        batches: rows as they are."""
        return rows if self.matrix else pad_rows(rows, bucket(rows.shape[0], _BUCKETS))

    def roots(self, pts):
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, self.m)
        P = pts.shape[0]
        if P == 0:
            return np.zeros((0, self.count), complex), np.zeros(0, bool)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = rightmost_roots(self.system, self._padded(pts), count=self.count, progress=False)
        self.points += P
        ver = np.asarray(res.verified[:P])
        # feasible only where the proven NU agrees with the sign of s_dom (NU = 0 exactly where
        # Re s_dom < 0; :mod:`jaxctcr._roots.axis`): a root whose error bound reaches Re s = 0 and whose
        # sign the count contradicts is not certified here
        with np.errstate(invalid="ignore"):
            nu = np.asarray(res.nu[:P])
            ver = ver & ((nu == 0) == (np.asarray(res.candidates[:P, 0]).real < 0))
        self.uncertified += int((~ver).sum())
        if hasattr(res, "rightmost_attained"):
            # a neutral system: the certified roots right of the certificate line; where C_D >= 0 or no
            # root attains the spectral abscissa there is no rightmost root: +inf (infeasible)
            r = np.array(res.roots[:P])
            bad = np.asarray(res.nu_infinite[:P]) | ~np.asarray(res.rightmost_attained[:P]) | ~ver
            r[bad] = np.nan
            r[bad, 0] = np.inf
            return r, ver
        # the optimiser steps on the best roots found; points it reports carry `verified`
        return np.asarray(res.candidates[:P]), ver

    def sensitivities(self, pts, roots):
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, self.m)
        roots = np.asarray(roots, dtype=np.complex128).reshape(pts.shape[0], -1)
        P = pts.shape[0]
        if P == 0:
            return np.zeros((0, roots.shape[1], self.m), complex)
        good = np.isfinite(roots)
        safe = np.where(good, roots, 0.0)
        fn = _sensitivity_batch
        if self.matrix:
            from .._charfun.matrix import sensitivity_batch as fn
        with x64():
            S = np.array(fn(self.qp, jnp.asarray(self._padded(safe)), jnp.asarray(self._padded(pts))))[:P]
        S[~good] = np.nan
        return S

    def rightmost_re(self, pts):
        r, _ = self.roots(pts)
        return r[:, 0].real
