"""Kernel preloading for the certified grid: what ``jaxctcr map`` builds on the idle core while the
CTCR regions run, so that the grid's first call of each kernel finds its executable loaded."""

from __future__ import annotations

import functools

import jax
import numpy as np

from .._certify.certificate import _line_batch, _walk_start_batch, _walk_transfer_batch
from .._charfun.quasipoly import with_x64
from .._core.system import as_linear_dde
from .._runtime.batching import Runner
from .fastgrid import DEFAULT_KEEP, GRID_BOX, GRID_BOX_MIN, _polish_kernel, coarse_order_for
from .grid_kernels import _box_check_batch, _box_features_batch, _refine_batch, _refine_pair_batch


@with_x64
def preload(system, *, keep: int = DEFAULT_KEEP, chunk: int | None = None, points: int | None = None,
            stop=None) -> int:
    """Load (or export and compile once) the certified grid's batch kernels for ``system`` at the
    chunk sizes a grid of ``points`` points (one tile) uses, without computing anything. The map
    command runs this on the idle core while the CTCR regions are computed, so that each kernel's
    first call in the grid finds its executable loaded. Best effort: a kernel whose signature
    differs from the later call's is simply loaded again then. Returns the
    number of (kernel, size) pairs loaded; 0 for a neutral system (other kernels). ``stop`` (a
    ``threading.Event``): set, the kernels left are skipped (the one loading is finished)."""
    from .._runtime.batching import _compiled
    from .._certify.certificate import _walk_ball_start_batch, _walk_count_batch
    from .._roots.spectral import rightmost_eigenvalues
    from .._certify.walk import _walk_ball_batch, _walk_batch

    dde = as_linear_dde(system)
    qp = dde.qp
    if qp.is_neutral:
        return 0
    f64, c128, i32, i64 = np.float64, np.complex128, np.int32, np.int64
    S = jax.ShapeDtypeStruct
    Kt, nc = qp.coeffs.shape
    m, K, Q = qp.exponents.shape[1], int(keep), GRID_BOX * GRID_BOX
    n0 = np.roots(np.trim_zeros(np.asarray(qp.coeffs[0]), "f")).size
    co, ex, p0, absp, it = S((Kt, nc), f64), S((Kt, m), f64), S((n0,), c128), S((4, Kt, nc), f64), S((), i32)

    def per(C, *cols):
        return tuple(S((C,) + tuple(shape), dt) for shape, dt in cols)

    pt, sc, cx, rt = ((m,), f64), ((), f64), ((), c128), ((K,), c128)
    jobs = []
    sizes = Runner(None, chunk, points=points).sizes()
    C0 = sizes[0]
    for C in sizes:
        jobs += [(_refine_pair_batch, (co, ex, it), per(C, rt, rt, pt, pt, pt), (("keep", K),)),
                 (_refine_batch, (co, ex, it), per(C, rt, rt, pt, pt, pt), (("keep", K),)),
                 (_walk_start_batch, (co, ex, p0), per(C, pt, sc), ()),
                 (_walk_batch, (co, ex, absp, it), per(C, pt, sc, sc, cx, cx, cx), ()),
                 (_walk_count_batch, (co, ex, p0), per(C, pt, sc, sc, cx), ()),
                 (_walk_ball_batch, (co, ex, absp, it), per(C, pt, sc, ((Kt,), f64), sc, cx, cx, cx), ()),
                 (_walk_transfer_batch, (co, ex, p0), per(C, pt, pt, sc, cx, cx), ()),
                 (_line_batch, (), per(C, rt), (("cut_at_zero", False),))]
    jobs += [(_walk_ball_start_batch, (co, ex, p0), per(C0, pt, sc, ((Kt,), f64)), ()),
             (_line_batch, (), per(C0, rt), (("cut_at_zero", True),)),
             (_box_features_batch, (ex,), per(C0, ((Q,), f64), ((Q, K), f64), ((Q, m), f64)),
              (("gmin", GRID_BOX_MIN),)),
             (_box_check_batch, (), per(C0, sc, ((), i64), sc, rt), ())]
    # the coarse nodes: collocation eig (plain jit) and the Newton polish, in chunks of 256
    N0 = coarse_order_for(dde.n)
    n_cand = min(3 * K + 6, dde.n * (N0 + 1))
    A0, A, E = (np.asarray(a, dtype=np.float64) for a in (dde.A0, dde.A, dde.E))
    coarse = [lambda: rightmost_eigenvalues.lower(S(A0.shape, f64), S(A.shape, f64), S(E.shape, f64),
                                                  S((256, m), f64), N0, n_cand).compile(),
              lambda: _polish_kernel(20, K).preload(co, ex, S((256, n_cand), c128), S((256, m), f64))]
    done = 0
    for job in coarse + [functools.partial(_compiled(fn, None, len(rep), tuple(sorted(static))).preload,
                                           *rep, *batched) for fn, rep, batched, static in jobs]:
        if stop is not None and stop.is_set():
            break
        try:
            job()
            done += 1
        except Exception:                          # best effort: that kernel loads at its first call
            pass
    return done
