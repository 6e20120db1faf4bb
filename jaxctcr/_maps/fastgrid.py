"""Fast and certified rightmost-root grids: eig on a coarse grid, Newton everywhere else.

The per-point robust path (:func:`jaxctcr.rightmost_roots`) spends most of its time in LAPACK's
eig. On a grid most of that is wasted: the roots move continuously with the delays, so the
roots of a point's neighbours are excellent Newton starts. This module computes a grid in three
stages:

1. **coarse** -- the ``keep`` rightmost roots (one per conjugate pair) on a coarse sub-grid
   (every ``stride``-th index of each axis, plus the last) by the certified robust path;
2. **hierarchical refinement** -- the stride is halved axis by axis; each new point polishes,
   by Newton on CE(s; tau) (eq. (20), Horner form in real arithmetic), the roots of its two
   already-known neighbours at distance ``stride/2`` along the refined axis, deduplicates them
   and keeps the ``keep`` rightmost. Every point of the final grid is computed once, from
   neighbours at most half a stride away (so the roots move little and 5-8 iterations suffice);
3. **certificate** (``certified`` mode) -- for every point an argument-principle count of the
   roots right of a line Re s = sigma placed in a gap below the tracked roots (and below 0, so
   that NU is exact), along the line with *rigorous adaptive steps*: on [w, w + t] a Taylor bound
   |CE(w + t) - CE(w)| <= |CE'(w)| t + M t^2 / 2, with M a bound on |CE''| over the segment
   from the absolute values of the coefficients, is kept below |CE(w)| / 2, so CE cannot vanish
   on the segment and its phase moves by less than pi/6: the unwrapped phase is exact, not
   sampled. Past the dominance radius the delay-free term dominates and the rest of the phase
   change is closed-form (as in :func:`jaxctcr.count_right_roots`). A point is certified when
   the count equals the tracked roots right of sigma; every other point (a missed root, a line
   too close to a root, a multiple root) is recomputed on the robust path. The points are first
   grouped into boxes of GRID_BOX x GRID_BOX neighbours with one walk per box, at its centre and on
   a line in the gap common to the box, that proves the count right of the line for every delay
   point of the box (:mod:`jaxctcr._certify.walk`, "one walk for a box of delays"); a point is certified
   by it only where that count equals its own tracked roots right of the line and the line lies
   below 0 and below its rightmost root; every other point is walked on its own.

Every per-point kernel is a single-point function vmapped once and run in fixed-size chunks
(static shapes, one compilation per chunk size), float64 / complex128 throughout. With
``mesh=`` (a :class:`jax.sharding.Mesh`) the chunks are split over the mesh's devices by
``shard_map`` (no communication: points are independent); the coarse eig stage runs on the
default device (on a GPU the eig is the slow part, so it is kept to the coarse grid). The mesh may
span processes (``jax.distributed``): each process then runs this driver on the whole grid, the
kernels' results are all-gathered, and what a process computes by itself (the coarse eig, the robust
recomputations) is replaced by process 0's copy (:meth:`Runner.agree`), so that every process
holds the same grid and makes the same calls.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from typing import TYPE_CHECKING

import jax
import numpy as np

from .._runtime.batching import Runner, to_device
from .._runtime.cache import CachedKernel
from .._core.results import jsonable
from .._certify.certificate import (_line_batch, _no_states, _p0_roots, _walk_counts, _walk_start_batch,
                           _walk_transfer_batch)
from .._charfun.quasipoly import qp_arrays, require_f64, with_x64
from .._runtime.progress import progress_bar, stage_start
from .grid_kernels import (_select_roots, _nu_numpy, _grid_near_axis, _rows, _refine_batch, _refine_pair_batch, _box_features_batch, _box_check_batch)
from .._roots.rightmost import ORDER_LADDER, rightmost_roots
from .._core.system import as_linear_dde
from .._core.validate import check_taus, integer

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial

#: Certificate budget per grid point, in passes of 16 adaptive steps (1024 steps).
GRID_AP_PASSES = 64
#: The certificate walks once per box of GRID_BOX x GRID_BOX neighbouring grid points (at the box's
#: centre, on a line common to the box; :meth:`_GridRun.box_certify`); boxes of fewer than
#: GRID_BOX_MIN points to walk go the per-point way (GRID_BOX_MIN above GRID_BOX^2: no boxes).
GRID_BOX = 3
GRID_BOX_MIN = 2
#: The box walks' step budget (units of 16 steps; 128 steps: on the rig's 1000 x 1000 window a box
#: walk that needs more nearly never finishes, and its points walk on their own anyway).
GRID_BOX_PASSES = 8
#: The points of a box whose walk failed resume their own walks where the box walk left off
#: (:meth:`_GridRun.box_certify`); False: they walk from w = 0.
GRID_RESUME = True
#: ... where the box walk got at least this fraction of its way to omega_max (before that, the
#: point's own per-point line from w = 0 is the cheaper walk: the box's line is lower).
GRID_RESUME_FROM = 0.1
#: Points per block of a refinement round (:meth:`_GridRun._refine_level`).
REFINE_BLOCK = 65536
#: Roots tracked per point (one member of each conjugate pair).
DEFAULT_KEEP = 4
#: The most coarse (eig) nodes per axis the default asks for; with ``coarse=None`` an axis of n
#: points asks for n // COARSE_FRACTION of them, at least MIN_COARSE (the stride is a power of two,
#: halved while the phase check below needs it), so that the coarse stage is a fixed fraction of
#: the grid, not a fixed cost: a 100 x 100 grid gets 13 x 13 nodes, a 1000 x 1000 one 33 x 33.
DEFAULT_COARSE = 33
MIN_COARSE = 9
COARSE_FRACTION = 8
#: Newton iterations: (refinement rounds with stride > 2, the last round).
DEFAULT_ITERATIONS = (8, 6)
#: Newton iterations from the averaged prediction of two agreeing neighbours.
PAIR_ITERATIONS = 4
#: The coarse grid is refined until one coarse step turns e^{-s h} by at most this (radians) at
#: the largest |Im| of the rightmost root found on it (the rig window needs ~1.1 at 5.6 ms).
COARSE_PHASE = 1.25
#: A coarse node gets the smallest ladder order N >= omega * h_max / COARSE_RESOLUTION (omega: the
#: largest |Im| of the rightmost root on the coarse grid; the rig window: 191 * 0.18 s / 2.5 < 16).
COARSE_RESOLUTION = 2.5
COARSE_MAX_ORDER = 48
#: Collocation order of the coarse eig (68 x 68 for the rig: below LAPACK's cost jump at ~72).
COARSE_ORDER = 16
#: With ``coarse_order=None`` the order is the largest N <= COARSE_ORDER whose n (N + 1) collocation
#: matrix stays within COARSE_EIG_SIZE (at least MIN_COARSE_ORDER): 16 for the rig's 4 states, 8 for
#: 8 states (72 x 72 rather than 136 x 136, ~6x less eig work). The coarse roots are only starting
#: points: nodes whose frequency the order does not resolve are recomputed higher up the ladder
#: (COARSE_RESOLUTION), and certified mode checks every point.
COARSE_EIG_SIZE = 72
MIN_COARSE_ORDER = 8


def coarse_order_for(n_states: int) -> int:
    """The default coarse collocation order for a system of ``n_states`` states."""
    return int(max(MIN_COARSE_ORDER, min(COARSE_ORDER, COARSE_EIG_SIZE // max(1, int(n_states)) - 1)))


def coarse_nodes_for(n: int) -> int:
    """The default least number of coarse nodes along an axis of ``n`` points."""
    return int(max(MIN_COARSE, min(DEFAULT_COARSE, int(n) // COARSE_FRACTION)))


# --------------------------------------------------------------------------------------------
# The grid driver
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class FastGrid:
    """Result of :func:`fast_rightmost_grid` on an (n1, n2) delay grid.

    Every point is certified (``verified``) or unknown: at an unknown point ``roots`` and ``nu``
    are NaN and ``diagnosis`` says why; ``candidates`` keeps the tracked roots everywhere (in
    "fast" mode they are the whole result: estimates, never certified).

    Attributes:
        roots: (n1, n2, keep) certified roots, rightmost first, Im >= 0, NaN-padded; NaN where unknown.
        rightmost: (n1, n2) the rightmost root (NaN where unknown).
        nu: (n1, n2) float64 roots with Re s > 0, exact where ``verified``, NaN elsewhere.
        verified: (n1, n2) the point is certified (argument-principle count in certified mode,
            the robust path's certificate at coarse and recomputed points).
        recomputed: (n1, n2) the point was recomputed on the robust path.
        order: (n1, n2) collocation order used at the point; 0 where the point came from Newton
            continuation only.
        certificate_line: (n1, n2) sigma of the certificate (NaN where none ran).
        info: dict of settings and counts (mode, coarse nodes, recomputed points, timings).
        candidates: (n1, n2, keep) the tracked roots at every point, certified or not.
        diagnosis: (n1, n2) '' where certified, else why not (see :class:`RightmostRoots`).
    """

    roots: np.ndarray
    nu: np.ndarray
    verified: np.ndarray
    recomputed: np.ndarray
    order: np.ndarray
    certificate_line: np.ndarray
    info: dict
    candidates: np.ndarray = None
    diagnosis: np.ndarray = None

    @property
    def rightmost(self) -> np.ndarray:
        return self.roots[..., 0]

    @property
    def settings(self) -> dict:
        """What ran (the result convention's name for ``info``, which stays)."""
        return self.info

    def to_json(self) -> dict:
        """A summary (the grid itself goes to HDF5 through :class:`jaxctcr.DominantMap`): points,
        certified and recomputed points, the unknown reasons and ``info``."""
        from .._core.errors import reason_summary

        verified = np.asarray(self.verified, dtype=bool)
        return {"points": int(verified.size), "certified_points": int(verified.sum()),
                "recomputed_points": int(np.count_nonzero(self.recomputed)),
                "unknown_reasons": reason_summary(self.diagnosis) if self.diagnosis is not None else {},
                "info": jsonable(self.info)}


def _known(n: int, stride: int) -> np.ndarray:
    return np.unique(np.concatenate([np.arange(0, n, stride), [n - 1]]))


def _coarse_stride(n: int, coarse: int) -> int:
    stride = 1
    while len(_known(n, stride * 2)) >= coarse:
        stride *= 2
    return stride


def _neighbours(known: np.ndarray, new: np.ndarray):
    pos = np.searchsorted(known, new)
    return known[pos - 1], known[pos]


def _phase_step(along, exponents) -> float:
    """Largest change of any term delay h_k = k . tau between neighbouring coarse nodes (along:
    (nodes, m) delay points of one axis)."""
    if along.shape[0] < 2:
        return 0.0
    d = np.abs(np.diff(along, axis=0)) @ np.abs(np.asarray(exponents, dtype=np.float64)).T
    return float(d.max(initial=0.0))


def _eig_device():
    """Where LAPACK eig runs: the CPU, also when the default backend is an accelerator (jaxlib's
    CUDA eig loops over the matrices one at a time)."""
    import contextlib

    if jax.default_backend() == "cpu":
        return contextlib.nullcontext()
    try:
        return jax.default_device(jax.devices("cpu")[0])
    except RuntimeError:
        return contextlib.nullcontext()


def _polish_candidates_batch(coeffs, exponents, cands, taus, *, iterations: int, keep: int):
    return jax.vmap(lambda c, t: _select_roots(coeffs, exponents @ t, c, iterations, keep))(cands, taus)


@functools.lru_cache(maxsize=None)
def _polish_kernel(iterations: int, keep: int):
    return CachedKernel(_polish_candidates_batch, (("iterations", int(iterations)), ("keep", int(keep))))


def _polish_candidates(coeffs, exponents, cands, taus, iterations: int, keep: int):
    """Newton polish of eigenvalue candidates (P, C) at points taus (P, m): the `keep` rightmost
    distinct roots (jitted, exported once per shape: :class:`jaxctcr._runtime.cache.CachedKernel`)."""
    return _polish_kernel(iterations, keep)(coeffs, exponents, cands, taus)


def _coarse_roots(dde, qp, pts, keep: int, order: int, chunk: int = 256):
    """The `keep` rightmost roots at coarse points (P, m): collocation eigenvalues at one order
    (uncertified; certified mode checks every point later), Newton-polished. On the default
    device: eig is not sharded (batched eig under shard_map deadlocked on fake CPU devices)."""
    from .._roots.spectral import rightmost_eigenvalues

    A0, A, E = to_device(dde.A0), to_device(dde.A), to_device(np.asarray(dde.E, dtype=np.float64))
    n_cand = min(3 * keep + 6, dde.n * (order + 1))
    out = np.empty((pts.shape[0], keep), dtype=np.complex128)
    for start in range(0, pts.shape[0], chunk):
        blk = pts[start:start + chunk]
        pad = chunk - blk.shape[0]
        bp = to_device(np.concatenate([blk, np.repeat(blk[-1:], pad, 0)]) if pad else blk)
        ev = rightmost_eigenvalues(A0, A, E, bp, order, n_cand)
        r = _polish_candidates(qp.coeffs, qp.exponents, ev, bp, 20, keep)
        out[start:start + blk.shape[0]] = np.asarray(r)[: blk.shape[0]]
    return out


@dataclasses.dataclass(eq=False)
class _GridRun:
    """The working state of one :func:`fast_rightmost_grid` call, staged coarse -> refine ->
    certify -> recompute: each stage is a method that fills the arrays below; the robust fallback
    (:meth:`robust_fill`) is shared by all of them."""

    system: object
    pts: np.ndarray
    keep: int
    runner: Runner
    bar: object
    robust_chunk: int
    roots: np.ndarray = None
    order: np.ndarray = None
    verified: np.ndarray = None
    recomputed: np.ndarray = None
    nu_robust: np.ndarray = None
    diagnosis: np.ndarray = None
    lost_total: int = 0
    n_hard: int = 0
    n_boxes: int = 0
    n_box_points: int = 0
    n_resumed: int = 0
    n_axis: int = 0
    timings: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.dde = as_linear_dde(self.system)
        self.qp_np = self.dde.qp
        self.qp = qp_arrays(self.qp_np)
        require_f64(self.qp.coeffs)
        n1, n2, _ = self.pts.shape
        self.roots = np.full((n1, n2, self.keep), np.nan + 0j)
        self.order = np.zeros((n1, n2), dtype=np.int64)
        self.verified = np.zeros((n1, n2), dtype=bool)
        self.recomputed = np.zeros((n1, n2), dtype=bool)
        self.nu_robust = np.full((n1, n2), np.nan)
        self.diagnosis = np.full((n1, n2), "", dtype=object)

    def robust_fill(self, ii, jj):
        """The certified per-point path at points (ii, jj); returns their certificate lines."""
        with _eig_device(), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # counted and reported by the caller
            res = rightmost_roots(self.system, self.pts[ii, jj], count=self.keep, chunk=self.robust_chunk,
                                  progress=False)
        cand, ordr, ok, nu_r, line_r = self.runner.agree(res.candidates, res.order, res.verified, res.nu,
                                                         res.certificate_line)
        self.roots[ii, jj] = cand                    # the best guess keeps the continuation going
        self.order[ii, jj] = ordr
        self.verified[ii, jj] = ok
        self.nu_robust[ii, jj] = nu_r
        self.diagnosis[ii, jj] = res.diagnosis
        self.recomputed[ii, jj] = True
        return line_r

    def _eig_at(self, ii, jj, N):
        """Collocation eig of order N + Newton polish at (ii, jj); lost points go the robust way."""
        with _eig_device():
            self.roots[ii, jj] = self.runner.agree(_coarse_roots(self.dde, self.qp, self.pts[ii, jj], self.keep, N))
        self.order[ii, jj] = N
        lost = ~np.isfinite(self.roots[ii, jj, 0])
        self.lost_total += int(lost.sum())
        if lost.any():
            self.robust_fill(ii[lost], jj[lost])

    def coarse(self, s1, s2, forced: bool, coarse_order: int):
        """1. coarse nodes: collocation eig + Newton polish on every (s1, s2)-th point, the strides
        halved while a coarse step turns e^{-s h_k} by more than COARSE_PHASE at the rightmost
        root, then the order raised where the collocation must resolve it. Returns the final
        strides, the coarse node counts and the orders used."""
        n1, n2, _ = self.pts.shape
        t0 = stage_start(self.bar, "coarse grid")
        done = np.zeros((n1, n2), dtype=bool)
        while True:
            k1, k2 = _known(n1, s1), _known(n2, s2)
            ci, cj = (a.ravel() for a in np.meshgrid(k1, k2, indexing="ij"))
            fresh = ~done[ci, cj]
            ci, cj = ci[fresh], cj[fresh]
            self._eig_at(ci, cj, int(coarse_order))
            done[ci, cj] = True
            self.bar.update(ci.size)
            if forced:
                break
            # the coarse spacing must resolve the rotation of e^{-s h_k}: halve the stride of an
            # axis while a coarse step turns it by more than COARSE_PHASE at the rightmost root
            kk1, kk2 = np.meshgrid(k1, k2, indexing="ij")
            omega = float(np.nanmax(np.abs(self.roots[kk1, kk2, 0].imag), initial=0.0))
            ph1 = _phase_step(self.pts[k1, 0, :], self.qp_np.exponents) * omega
            ph2 = _phase_step(self.pts[0, k2, :], self.qp_np.exponents) * omega
            grow = False
            if ph1 > COARSE_PHASE and s1 > 1:
                s1, grow = s1 // 2, True
            if ph2 > COARSE_PHASE and s2 > 1:
                s2, grow = s2 // 2, True
            if not grow:
                break
        n_coarse = (len(k1), len(k2))
        # the collocation must resolve e^{-s theta} over [-h_max, 0] at the rightmost roots'
        # frequencies: nodes whose largest term delay needs it are recomputed at a higher order
        orders_used = [int(coarse_order)]
        if not forced:
            kk1, kk2 = (a.ravel() for a in np.meshgrid(k1, k2, indexing="ij"))
            omega = float(np.nanmax(np.abs(self.roots[kk1, kk2, 0].imag), initial=0.0))
            hmax = (self.pts[kk1, kk2] @ np.asarray(self.qp_np.exponents, dtype=np.float64).T).max(axis=1)
            need = omega * hmax / COARSE_RESOLUTION
            ladder = [N for N in ORDER_LADDER if N > coarse_order and N <= COARSE_MAX_ORDER]
            for lo_N, N in zip([int(coarse_order)] + ladder[:-1], ladder):
                sel = need > lo_N
                if not sel.any():
                    break
                self._eig_at(kk1[sel], kk2[sel], N)
                orders_used.append(N)
        self.timings["coarse_s"] = time.perf_counter() - t0
        return s1, s2, n_coarse, orders_used

    def refine(self, s1, s2, it_coarse: int, it_fine: int):
        """2. hierarchical refinement, axis by axis: the points half-way between known ones by
        Newton from both neighbours' roots (the cheap pair kernel first, the full one where it
        does not settle)."""
        n1, n2, _ = self.pts.shape
        t0 = stage_start(self.bar, "continuation")
        while s1 > 1 or s2 > 1:
            for axis in (0, 1):
                s = s1 if axis == 0 else s2
                if s <= 1:
                    continue
                n = n1 if axis == 0 else n2
                known_old = _known(n, s)
                new = np.setdiff1d(_known(n, s // 2), known_old)
                lo, hi = _neighbours(known_old, new)
                other = _known(n2, s2) if axis == 0 else _known(n1, s1)
                if axis == 0:
                    grids = [np.meshgrid(a, other, indexing="ij") for a in (new, lo, hi)]
                else:
                    grids = [np.meshgrid(other, a, indexing="ij") for a in (new, lo, hi)]
                (pi_, pj_), (li, lj), (hi_, hj) = [(a.ravel(), b.ravel()) for a, b in grids]
                iters = it_fine if s == 2 else it_coarse
                lost = self._refine_level((pi_, pj_), (li, lj), (hi_, hj), iters)
                if lost.size:
                    self.lost_total += int(lost.size)
                    self.robust_fill(pi_[lost], pj_[lost])
                if axis == 0:
                    s1 //= 2
                else:
                    s2 //= 2
        self.timings["refine_s"] = time.perf_counter() - t0

    def _refine_level(self, new, lo, hi, iters: int):
        """One refinement round: the points ``new`` (index arrays) from their neighbours ``lo`` and
        ``hi``, in blocks of REFINE_BLOCK points (the gathered starts and delays, a few MB, reuse
        the same memory block after block: whole-round arrays cost more in fresh pages than the
        gathers themselves), the cheap pair kernel first, then the full kernel on every point of
        the round where it did not settle (one batch). Returns the positions (in ``new``) of the
        points the continuation lost."""
        qp, roots, pts, K = self.qp, self.roots, self.pts, self.keep
        (pi_, pj_), (li, lj), (hi_, hj) = new, lo, hi
        P = pi_.size
        hard_pos, hard_args = [], []
        for b0 in range(0, P, REFINE_BLOCK):
            sl = slice(b0, min(P, b0 + REFINE_BLOCK))
            il, jl, ih, jh = li[sl], lj[sl], hi_[sl], hj[sl]
            args = (roots[il, jl], roots[ih, jh], pts[il, jl], pts[ih, jh], pts[pi_[sl], pj_[sl]])
            out, easy = self.runner.run(_refine_pair_batch, (qp.coeffs, qp.exponents, np.int32(PAIR_ITERATIONS)),
                                        args, static=(("keep", K),), bar=self.bar)
            roots[pi_[sl], pj_[sl]] = out
            hard = np.nonzero(~easy)[0]
            if hard.size:
                hard_pos.append(b0 + hard)
                hard_args.append(tuple(a[hard] for a in args))
        if hard_pos:
            hp = np.concatenate(hard_pos)
            self.n_hard += hp.size
            args = tuple(np.concatenate(parts) for parts in zip(*hard_args))
            roots[pi_[hp], pj_[hp]] = self.runner.run(_refine_batch, (qp.coeffs, qp.exponents, np.int32(iters)),
                                                      args, static=(("keep", K),))
        return np.nonzero(~np.isfinite(roots[pi_, pj_, 0]))[0]

    def box_certify(self, todo, sig0, mesh, chunk):
        """3a. one walk per box of GRID_BOX x GRID_BOX neighbouring grid points (those of ``todo``,
        flat indices, with their per-point lines sig0), at the centre of the box's delays (the
        middle of their range per axis), on a line common to the box: the middle of the highest gap
        of the box's tracked roots (their real parts, all its points together) that scores at least
        0.9 of the best, a gap's score its width over sqrt(1 + its depth below T) (deeper lines walk
        further, and miss roots more often), below T = the lowest of the box's per-point lines (each below 0 and
        below its point's Re s_1) and above every point's lowest tracked root (a line there stays
        far from every tracked root of the box); without one, T itself. The line is never above a
        point's own per-point line, so a point it certifies has every root right of its per-point
        line tracked too: what the per-point walk would prove, and more. delta_k = the largest
        |h_k - h_k(centre)| over the box
        (:func:`_walk_counts` with ``ball=``: the count then holds for every delay point of the
        box). A point is certified where that count equals its own tracked roots right of the line
        and the line is below 0 and below its rightmost root (so that, as on the per-point path,
        every root right of the line is tracked and NU is exact). Returns (certified, line) over
        todo, and the walks' most steps. The box features and the per-point check are single-box
        and single-point kernels (:func:`_box_features_one`, :func:`_box_check_one`) vmapped once;
        the grid goes to them box-major (its points padded to whole boxes, NaN where none)."""
        n1, n2 = self.roots.shape[:2]
        K, B, m = self.keep, GRID_BOX, self.pts.shape[-1]
        P = todo.size
        good = np.zeros(P, dtype=bool)
        line = np.full(P, np.nan)
        if P == 0:
            return good, line, 0
        nb1, nb2 = -(-n1 // B), -(-n2 // B)
        ii, jj = np.unravel_index(todo, (n1, n2))
        # the grid box-major (box (b1, b2) at b1 * nb2 + b2, its points row by row), padded to
        # whole boxes: one gather per array through a box-major index map (no padded copies)
        R = (np.arange(nb1)[:, None, None, None] * B + np.arange(B)[None, None, :, None])
        C = (np.arange(nb2)[None, :, None, None] * B + np.arange(B)[None, None, None, :])
        inside = ((R < n1) & (C < n2)).reshape(nb1 * nb2, B * B)
        flat = np.where(inside, (np.minimum(R, n1 - 1) * n2 + np.minimum(C, n2 - 1)).reshape(nb1 * nb2, B * B), 0)
        sg_flat = np.full(n1 * n2, np.nan)
        sg_flat[todo] = sig0
        sg_b = np.where(inside, sg_flat[flat], np.nan)
        re_b = self.roots.reshape(-1, K).real[flat]
        with np.errstate(invalid="ignore"):
            re_b[~(inside[:, :, None] & np.isfinite(re_b))] = np.nan
        pts_b = self.pts.reshape(-1, m)[flat]
        pts_b[~inside] = 0.0
        E = np.asarray(self.qp_np.exponents, dtype=np.float64)
        sig_b, walk, centre, delta = self.runner.run(_box_features_batch, (E,), (sg_b, re_b, pts_b),
                                                     static=(("gmin", GRID_BOX_MIN),))
        wk = np.nonzero(walk)[0]
        zb = np.full(nb1 * nb2, -1, dtype=np.int64)
        steps, kept = 0, None
        if wk.size:
            zb[wk], steps, kept = _walk_counts(self.qp_np, centre[wk], sig_b[wk], mesh=mesh, chunk=chunk,
                                               max_passes=GRID_BOX_PASSES, ball=delta[wk], states=True)
        self.n_boxes = int(wk.size)
        box = (ii // B) * nb2 + jj // B
        lb = sig_b[box]
        roots_t = _rows(self.roots.reshape(-1, K), todo)
        good = self.runner.run(_box_check_batch, (), (lb, zb[box], sig0, roots_t))
        good = np.asarray(good, dtype=bool)
        line[good] = lb[good]
        # the points of a box whose walk failed (or ran out of steps) resume their own walks, on
        # the box's line, from the box walk's state at the start of the pass it failed in
        # (:func:`jaxctcr._certify.certificate._walk_transfer`); only the box's points (those its
        # half-widths cover: a per-point line and a tracked root)
        resume = None
        if kept is not None and GRID_RESUME:
            at_box = np.full(nb1 * nb2, -1, dtype=np.int64)
            at_box[wk] = np.arange(wk.size)
            kb = at_box[box]
            with np.errstate(invalid="ignore"):
                pos = np.nonzero(~good & (kb >= 0) & np.isfinite(sig0) & np.isfinite(roots_t[:, 0].real))[0]
            kb = kb[pos]
            with np.errstate(invalid="ignore"):
                failed = (zb[wk][kb] < 0) & (kept[1][kb].real >= GRID_RESUME_FROM * kept[0][kb])
            pos, kb = pos[failed], kb[failed]
            if pos.size:
                start = self._transfer(centre[wk][kb], self.pts.reshape(-1, m)[todo[pos]], lb[pos], kept, kb)
                resume = (pos, lb[pos], start)
        return good, line, steps, resume

    def _transfer(self, centres, pts, lines, kept, at):
        """The walk states of points pts on their lines from their boxes' walks (centres, and
        their kept states ``kept[.][at]``; :func:`jaxctcr._certify.certificate._walk_transfer`)."""
        return self.runner.run(_walk_transfer_batch, (self.qp.coeffs, self.qp.exponents, _p0_roots(self.qp_np)),
                               (centres, pts, lines, kept[1][at], kept[2][at]))

    def _nu_walks(self, flat, mesh, chunk):
        """Walk B: the number of roots right of Re s = 0 (NU) at the grid points ``flat`` (flat
        indices), one box walk per GRID_BOX x GRID_BOX box of them (at the centre of their delays,
        its half-widths over them: the count then holds at each of them), the points of a box
        whose walk fails resuming their own walks where it left off (as in :meth:`box_certify`),
        a point alone in its box walking on its own. Returns (counts, the walks' most steps)."""
        n1, n2 = self.roots.shape[:2]
        B, m = GRID_BOX, self.pts.shape[-1]
        P = flat.size
        ii, jj = np.unravel_index(flat, (n1, n2))
        ub, inv, cnt = np.unique((ii // B) * (-(-n2 // B)) + jj // B, return_inverse=True, return_counts=True)
        pts = self.pts.reshape(-1, m)[flat]
        E = np.asarray(self.qp_np.exponents, dtype=np.float64)
        lo = np.full((ub.size, m), np.inf)
        hi = np.full((ub.size, m), -np.inf)
        np.minimum.at(lo, inv, pts)
        np.maximum.at(hi, inv, pts)
        centre = 0.5 * (lo + hi)
        delta = np.zeros((ub.size, E.shape[0]))
        np.maximum.at(delta, inv, np.abs(pts @ E.T - (centre @ E.T)[inv]))
        counts = np.full(P, -1, dtype=np.int64)
        start = _no_states(P)
        walk = np.nonzero(cnt >= GRID_BOX_MIN)[0]
        steps = 0
        if walk.size:
            zw, steps, kept = _walk_counts(self.qp_np, centre[walk], np.zeros(walk.size), mesh=mesh, chunk=chunk,
                                           max_passes=GRID_BOX_PASSES, ball=delta[walk], states=True)
            at = np.full(ub.size, -1, dtype=np.int64)
            at[walk] = np.arange(walk.size)
            k = at[inv]
            boxed = np.nonzero(k >= 0)[0]
            zk = zw[k[boxed]]
            counts[boxed[zk >= 0]] = zk[zk >= 0]
            res = boxed[(zk < 0) & np.isfinite(kept[1][k[boxed]].real)]
            if res.size:
                tr = self._transfer(centre[inv[res]], pts[res], np.zeros(res.size), kept, k[res])
                for a, b in zip(start, tr):
                    a[res] = b
        own = np.nonzero((counts < 0) & ~np.isfinite(start[1].real))[0]
        if own.size:
            st0 = self.runner.run(_walk_start_batch, (self.qp.coeffs, self.qp.exponents, _p0_roots(self.qp_np)),
                                  (pts[own], np.zeros(own.size)))
            for a, b in zip(start, st0):
                a[own] = b
        rest = np.nonzero(counts < 0)[0]
        if rest.size:
            zr, st_r = _walk_counts(self.qp_np, pts[rest], np.zeros(rest.size), mesh=mesh, chunk=chunk,
                                    max_passes=GRID_AP_PASSES, start=tuple(a[rest] for a in start))
            counts[rest] = zr
            steps = max(steps, st_r)
        return counts, steps

    def certify(self, mesh, chunk):
        """3. certificate. First one walk per box of neighbouring points (:meth:`box_certify`); the
        points it does not certify are walked one by one: walk 1 on a line below min(Re s_1, 0)
        certifies the rightmost root and NU at once when the tracked roots are all the roots right
        of it (a point of a failed box resumes its walk on the box's line instead). Where it does
        not, and the point is unstable: walk A below s_1 (the rightmost root) and walk B on
        Re s = 0 (NU is its count; box walks, :meth:`_nu_walks`); a point whose tracked roots are
        all right of 0 skips walk 1 (it seldom succeeds there). Returns (certificate lines, NU,
        the walks' most steps, the points walked twice) over the flattened grid, and the
        unconfirmed points' flat indices."""
        t0 = stage_start(self.bar, "certificate")
        total = self.roots.shape[0] * self.roots.shape[1]
        flat_roots = self.roots.reshape(-1, self.keep)
        flat_pts = self.pts.reshape(-1, self.pts.shape[-1])
        line = np.full(total, np.nan)
        nu = _nu_numpy(flat_roots)
        todo = np.nonzero(~self.recomputed.reshape(-1))[0]
        sig0, exp0 = self.runner.run(_line_batch, (), (_rows(flat_roots, todo),), static=(("cut_at_zero", True),))
        good, line_t, walk_steps, resume = self.box_certify(todo, sig0, mesh, chunk)
        self.n_box_points = int(good.sum())
        self.timings["certificate_box_s"] = time.perf_counter() - t0
        self.bar.update(self.n_box_points)
        # a point whose tracked roots all lie right of 0 has its walk-1 line 1 below 0, under all of
        # them, and rarely no other root right of it (5,277 of 42,009 such points left by the box
        # stage on the rig's 1000 x 1000 window): it goes to walks A and B at once
        re_t = _rows(flat_roots, todo).real
        with np.errstate(invalid="ignore"):
            beyond = np.isfinite(re_t[:, 0]) & np.all(~np.isfinite(re_t) | (re_t > 0), axis=1)
        if resume is not None:
            pos, lb, start = resume
            keep = ~beyond[pos]
            pos, lb, start = pos[keep], lb[keep], tuple(a[keep] for a in start)
            if pos.size:
                zr, st_r = _walk_counts(self.qp_np, flat_pts[todo[pos]], lb, mesh=mesh, chunk=chunk,
                                        max_passes=GRID_AP_PASSES, start=start)
                ok_r = np.asarray(self.runner.run(_box_check_batch, (), (lb, zr, sig0[pos], flat_roots[todo[pos]])),
                                  dtype=bool)
                good[pos] = ok_r
                line_t[pos] = np.where(ok_r, lb, np.nan)
                walk_steps = max(walk_steps, st_r)
                self.n_resumed = int(ok_r.sum())
                self.bar.update(self.n_resumed)
        rest = np.nonzero(~good & ~beyond)[0]
        self.bar.update(int(np.count_nonzero(~good & beyond)))
        if rest.size:
            # a short budget: a point whose walk is hard is recomputed on the robust path anyway
            z0, st1 = _walk_counts(self.qp_np, flat_pts[todo[rest]], sig0[rest], mesh=mesh, chunk=chunk,
                                   bar=self.bar, max_passes=GRID_AP_PASSES)
            ok0 = (z0 >= 0) & (z0 == exp0[rest])
            good[rest] = ok0
            line_t[rest] = np.where(ok0, sig0[rest], np.nan)
            walk_steps = max(walk_steps, st1)
        nu_t = nu[todo]                      # (the roots are unchanged since)
        retry = np.nonzero(~good & (flat_roots[todo, 0].real > 0))[0]
        if retry.size:
            ir = todo[retry]
            sig_a, exp_a = self.runner.run(_line_batch, (), (flat_roots[ir],), static=(("cut_at_zero", False),))
            za, st2 = _walk_counts(self.qp_np, flat_pts[ir], sig_a, mesh=mesh, chunk=chunk, max_passes=GRID_AP_PASSES)
            zb, st3 = self._nu_walks(ir, mesh, chunk)
            st2 = max(st2, st3)
            ok = (za >= 0) & (za == exp_a) & (zb >= 0) & (zb >= nu_t[retry])
            good[retry] = ok
            nu_t[retry] = np.where(ok, zb, nu_t[retry])
            line_t[retry] = np.where(ok, sig_a, np.nan)
            walk_steps = max(walk_steps, st2)
        # NU from the tracked roots' signs only where their error bounds exclude Re s = 0
        # (:mod:`jaxctcr._roots.axis`); elsewhere the count on Re s = 0 (walk B's points have it already),
        # and a point whose walk there cannot pass goes to the robust path (the on-axis rule)
        counted = np.zeros(todo.size, dtype=bool)
        counted[retry] = True
        gi = np.nonzero(good & ~counted)[0]
        sel = gi[_grid_near_axis(flat_roots[todo[gi]])]
        self.n_axis = int(sel.size)
        if sel.size:
            zc, st4 = _walk_counts(self.qp_np, flat_pts[todo[sel]], np.zeros(sel.size), mesh=mesh, chunk=chunk,
                                   max_passes=GRID_AP_PASSES)
            okc = zc >= 0
            nu_t[sel[okc]] = zc[okc]
            good[sel[~okc]] = False
            line_t[sel[~okc]] = np.nan
            walk_steps = max(walk_steps, st4)
        nu[todo] = nu_t
        line[todo] = line_t
        self.verified.reshape(-1)[todo] = good
        self.timings["certificate_s"] = time.perf_counter() - t0
        self.bar.update(total - todo.size)
        return line, nu, walk_steps, int(retry.size), todo[~good]

    def recompute(self, bad, line):
        """4. recompute what the certificate did not confirm (the robust path), in place in line."""
        t0 = stage_start(self.bar, "recompute")
        if bad.size:
            bi, bj = np.unravel_index(bad, self.roots.shape[:2])
            line[bad] = self.robust_fill(bi, bj).reshape(-1)
        self.timings["recompute_s"] = time.perf_counter() - t0


@with_x64
def fast_rightmost_grid(system: DelaySystem | QuasiPolynomial, pts: ArrayLike, *, mode: str = "fast", keep: int = DEFAULT_KEEP,
                        coarse: int | None = None, iterations: tuple[int, int] = DEFAULT_ITERATIONS,
                        chunk: int | None = None, mesh: jax.sharding.Mesh | None = None, progress: bool | None = None,
                        coarse_stride: tuple | None = None, coarse_order: int | None = None, robust_chunk: int = 1024) -> FastGrid:
    """Rightmost roots on a 2-D grid of delay points by coarse eig + hierarchical Newton.

    Arguments:
        system: DelaySystem or QuasiPolynomial.
        pts: (n1, n2, m) delay points, seconds (e.g. from :func:`jaxctcr.delay_grid`); the grid
            must be ordered along both axes (neighbouring indices are neighbouring delays).
        mode: "fast" (Newton continuation, no certificate) or "certified" (a rigorous
            argument-principle count on every point; points it does not confirm are recomputed
            on the robust path) (default "fast").
        keep: roots tracked per point (conjugate pairs once) (default 4).
        coarse: minimum number of eig nodes per axis (the coarse stride is a power of two) (default
            None: an eighth of the axis's points, between 9 and 33; see :func:`coarse_nodes_for`).
        iterations: Newton iterations (rounds with stride > 2, the last round) (default (8, 6)).
        chunk: points per kernel call (default None: on the CPU 2048 up to 2^17 points and 16384 above,
            one size per call; 16384 on an accelerator or a mesh).
        mesh: a jax.sharding.Mesh; the per-point kernels are shard_mapped over all its axes (default None).
        progress: progress bar (default None: for more than 2e5 points).
        coarse_stride: (s1, s2) to force the coarse strides (powers of two; tests) (default None).
        coarse_order: collocation order N of the coarse eig (default None: 16 up to 4 states, lower
            for larger systems, at least 8; see :func:`coarse_order_for`).
    """
    from .._core.system import refuse_neutral as _refuse_neutral
    _refuse_neutral(system, "fast_rightmost_grid")
    if mode not in ("fast", "certified"):
        raise ValueError(f"mode must be 'fast' or 'certified' here; got {mode!r}")
    keep = integer(keep, "keep", 1, "roots per point")
    dde = as_linear_dde(system)
    pts = check_taus(pts, dde.n_delays)
    if pts.ndim != 3:
        raise ValueError(f"pts must be an (n1, n2, m) grid of delay points; got shape {pts.shape}")
    n1, n2, m = pts.shape
    if np.isscalar(iterations):
        it_coarse = it_fine = int(iterations)
    else:
        it_coarse, it_fine = (int(v) for v in iterations)
    if coarse_order is None:
        coarse_order = coarse_order_for(dde.n)
    coarse_order = integer(coarse_order, "coarse_order", 2, "collocation order")
    c1, c2 = (coarse_nodes_for(n1), coarse_nodes_for(n2)) if coarse is None else (int(coarse), int(coarse))
    s1, s2 = coarse_stride if coarse_stride is not None else (_coarse_stride(n1, c1), _coarse_stride(n2, c2))
    for s in (s1, s2):
        if s < 1 or s & (s - 1):
            raise ValueError(f"coarse strides must be powers of two; got {(s1, s2)}")
    total = n1 * n2
    bar = progress_bar(progress, total > 200_000, total=total * (2 if mode == "certified" else 1),
                       desc=f"rightmost roots ({mode})", unit="pt", unit_scale=True, smoothing=0.1)
    run = _GridRun(system, pts, int(keep), Runner(mesh, chunk, points=total), bar, robust_chunk)
    chunk = run.runner.chunk             # the certificate's walks use the same size
    walk_steps = n_retry = 0
    try:
        s1, s2, n_coarse, orders_used = run.coarse(s1, s2, coarse_stride is not None, coarse_order)
        run.refine(s1, s2, it_coarse, it_fine)
        if mode == "certified":
            line, nu, walk_steps, n_retry, bad = run.certify(mesh, chunk)
            run.recompute(bad, line)
        else:
            line, nu = np.full(total, np.nan), _nu_numpy(run.roots.reshape(-1, keep))
        verified, recomputed, diagnosis = run.verified, run.recomputed, run.diagnosis
        # the robust path's NU where it ran; unknown (NaN) wherever the point is not certified
        nu = np.where(recomputed.reshape(-1), run.nu_robust.reshape(-1), nu).astype(np.float64)
        nu = np.where(verified.reshape(-1), nu, np.nan)
        not_run = ~verified & ~recomputed
        diagnosis[not_run] = ("not-verified: fast mode (Newton continuation, no certificate)" if mode == "fast"
                              else "not-verified: the certificate did not confirm the point")
    finally:
        bar.close()

    info = {
        "mode": mode,
        "coarse_nodes": [int(n_coarse[0]), int(n_coarse[1])],
        "coarse_order": int(coarse_order),
        "coarse_orders_used": orders_used,
        "tracked_roots": int(keep),
        "newton_iterations": [int(it_coarse), int(it_fine)],
        "recomputed_points": int(recomputed.sum()),
        "lost_in_continuation": int(run.lost_total),
        "full_refinements": int(run.n_hard),
        "certificate_max_steps": int(walk_steps),
        "certificate_second_walks": int(n_retry),
        "certificate_boxes": int(run.n_boxes),
        "certificate_resumed_points": int(run.n_resumed),
        "certificate_box_points": int(run.n_box_points),
        "certificate_axis_points": int(run.n_axis),
        "devices": int(run.runner.n_dev),
        "timings_s": {k: round(float(v), 4) for k, v in run.timings.items()},
    }
    info["uncertified_points"] = int((~verified).sum())
    roots = run.roots
    return FastGrid(roots=np.where(verified[..., None], roots, np.nan + 0j), candidates=roots,
                    diagnosis=diagnosis, nu=nu.reshape(n1, n2), verified=verified, recomputed=recomputed,
                    order=run.order, certificate_line=np.asarray(line).reshape(n1, n2), info=info)
