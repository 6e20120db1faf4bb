"""Threads under JAX's batched LAPACK calls: one BLAS thread each, and an XLA pool wide enough.

XLA on the CPU runs the members of a batched LAPACK call (LU, SVD, eigenvalues under ``vmap``)
concurrently on its own thread pool; OpenBLAS, whose LAPACK jaxlib calls (through SciPy), then
starts its own threads inside each of them. That oversubscription can deadlock: seen here as a
process that waits forever with every thread idle (jax-ml/jax#39292, OpenMathLib/OpenBLAS#660).
jaxctcr parallelises over points, never inside one small factorisation, so it asks for one
OpenBLAS thread: the environment variable before any BLAS library is loaded (the usual case: the
package is imported first), or the library's own ``*openblas_set_num_threads*`` on every OpenBLAS
already in the process. A value the user set is kept (``OPENBLAS_NUM_THREADS=4 jaxctcr ...``);
``JAXCTCR_BLAS_THREADS=keep`` leaves everything as it is.

The second hazard is jaxlib's own (0.10.x; fixed upstream in 0.11): a batched LAPACK call splits
its batch into chunks on XLA's intra-op pool and *waits* for them; when independent LAPACK calls
of one program (an LU and an SVD side by side, as in the matrix path's kernels) occupy every pool
thread, each waits for chunks that no free thread can run: a deadlock with all threads idle
(reproduced here on the 2-core CI machine: ``_pencil.pencil_ce`` in a Newton loop, and once the
quasi-polynomial fold refinement). XLA sizes that pool from the environment variable ``NPROC``
(else the number of cores); jaxctcr sets it, before JAX creates its CPU client, to
max(16, 4 x cores): more threads than the kernels have concurrent LAPACK calls, so one is always
free to run the chunks. A value the user set is kept. It cannot help once the CPU client exists
(JAX computations that ran before jaxctcr was imported).
"""

from __future__ import annotations

import ctypes
import os
import sys

from . import config

_DONE = False


def _loaded_openblas() -> list:
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line}
    except OSError:
        return []
    return sorted(p for p in paths if os.path.exists(p))


#: The XLA intra-op pool jaxctcr asks for: at least this many threads (see the module docstring).
MIN_XLA_POOL = 16


def limit_blas_threads() -> None:
    """Idempotent; safe to call before or after numpy/scipy are imported."""
    global _DONE
    if _DONE:
        return
    _DONE = True
    keep = (config.read("JAXCTCR_BLAS_THREADS") or "").lower() == "keep"
    if not keep:
        os.environ.setdefault("NPROC", str(max(MIN_XLA_POOL, 4 * (os.cpu_count() or 1))))
    if keep or "OPENBLAS_NUM_THREADS" in os.environ:
        return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    if not any(m in sys.modules for m in ("numpy", "scipy", "jax")):
        return
    for path in _loaded_openblas():      # already loaded: the variable came too late for them
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                     "scipy_openblas_set_num_threads", "openblas_set_num_threads64_"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                break
