"""Every environment variable jaxctcr reads, in one table: name, default, meaning, and who reads it.

Readers go through :func:`read` (a name outside the table is a programming error), so this table is
the whole configuration surface; the README's "Configuration" table and the documentation site are
checked against it. Limits are validated where they are used (:mod:`jaxctcr._core.limits`,
:func:`jaxctcr._core.system.max_expansion_states`): a negative, zero or non-numeric value is refused
in one line naming the variable, before anything runs.

``import jaxctcr`` changes its process in two documented ways, both switched off here:
``JAXCTCR_BLAS_THREADS=keep`` (BLAS thread counts) and, when jaxctcr runs as the ``jaxctcr`` program,
``JAXCTCR_MALLOC=default`` (glibc's malloc settings and numpy's huge-page choice).
"""

from __future__ import annotations

import os
from typing import Mapping, NamedTuple


class Variable(NamedTuple):
    name: str
    default: str
    meaning: str
    read_by: str


VARIABLES = (
    Variable("JAXCTCR_MAX_POINTS", "1e8", "refuse requests of more delay points (map grid, roots --tau points, "
             "schedule grids); the flag --max-points overrides it", "_core.limits"),
    Variable("JAXCTCR_MAX_SAMPLES", "1e8", "refuse longer simulations, in samples (the rig's 1 ms samples, a "
             "general system's time steps); --max-samples overrides it", "_core.limits"),
    Variable("JAXCTCR_MAX_MEMORY", "75 % of the machine's memory (or of the cgroup's limit)",
             "refuse requests whose estimated memory exceeds it (e.g. 8G); --max-memory overrides it", "_core.limits"),
    Variable("JAXCTCR_MAX_EXPANSION_STATES", "14", "the largest state dimension whose determinant is expanded into "
             "a quasi-polynomial (larger systems take the matrix path)", "_core.system"),
    Variable("JAXCTCR_CACHE_DIR", "~/.cache/jaxctcr (XDG_CACHE_HOME respected)", "where the persistent JAX "
             "compilation cache and the exported kernels live; off or 0 disables both", "_runtime.cache"),
    Variable("JAXCTCR_EXPORT", "on", "off: do not keep exported kernels (StableHLO) on disk, compile in process",
             "_runtime.cache"),
    Variable("JAXCTCR_BLAS_THREADS", "one BLAS thread (unless OPENBLAS_NUM_THREADS is set)", "keep: leave the "
             "BLAS thread counts and XLA's thread pool as the environment sets them", "_runtime.blas"),
    Variable("JAXCTCR_MALLOC", "tuned (as the program only)", "default: leave glibc's malloc settings and numpy's "
             "huge-page choice alone", "cli"),
    Variable("JAXCTCR_PRELOAD", "on (as the program only)", "off: do not load a map's kernels on the idle core while "
             "the CTCR regions run", "cli"),
    Variable("JAXCTCR_NOTEBOOK_SMALL", "unset", "1: the notebooks run on small grids (the test suite and the "
             "documentation build set it)", "notebooks"),
)
NAMES = frozenset(v.name for v in VARIABLES)


def read(name: str, environ: Mapping[str, str] | None = None) -> str | None:
    """The value of the configuration variable ``name`` (None when unset)."""
    if name not in NAMES:
        raise KeyError(f"{name} is not a jaxctcr configuration variable (see jaxctcr._runtime.config.VARIABLES)")
    return (os.environ if environ is None else environ).get(name)


def table_markdown() -> str:
    """The table as Markdown (the README and the documentation site show it)."""
    rows = ["| variable | default | meaning |", "|---|---|---|"]
    rows += [f"| `{v.name}` | {v.default} | {v.meaning} |" for v in VARIABLES]
    return "\n".join(rows)
