"""Bounds on work: the size, memory and disk of a request, estimated before anything is computed.

Every verb of the command line estimates its request here and refuses, in one line naming the
limit and the flag, what cannot finish or is meaningless (a grid of 10^9 points, a collocation
order whose matrices do not fit in memory, a delay no collocation that fits can resolve, a
simulation of 10^9 s). The limits are configurable:

====================  ===========================  ==============================================
flag                  environment variable         default
====================  ===========================  ==============================================
``--max-points N``    ``JAXCTCR_MAX_POINTS``       1e8 delay points per request (map grid, roots
                                                   ``--tau`` points, schedule grids)
``--max-samples N``   ``JAXCTCR_MAX_SAMPLES``      1e8 time samples per simulation
``--max-memory SIZE`` ``JAXCTCR_MAX_MEMORY``       75 % of the machine's memory (or of the
                                                   cgroup limit), e.g. ``8G``, ``512M``, bytes
====================  ===========================  ==============================================

A flag wins over the environment variable, which wins over the default. The estimates are upper
bounds calibrated on the CPU path (batched LAPACK eig peaks at about five times its matrices).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

from .._runtime import config
from .errors import JaxctcrError

ENV_POINTS = "JAXCTCR_MAX_POINTS"
ENV_SAMPLES = "JAXCTCR_MAX_SAMPLES"
ENV_MEMORY = "JAXCTCR_MAX_MEMORY"

DEFAULT_MAX_POINTS = 100_000_000
DEFAULT_MAX_SAMPLES = 100_000_000
#: Share of the machine's memory a request may plan to use by default.
DEFAULT_MEMORY_SHARE = 0.75

#: Peak memory of a batched CPU eig over its input matrices (measured: 6.0 GB for 1024 388x388
#: and 6.4 GB for 256 804x804 float64 matrices, i.e. ~5x).
EIG_FACTOR = 5.0
#: The JAX runtime and compiled kernels.
BASE_BYTES = 512 * 2**20
#: Bytes per grid point of a finished map held in memory (the arrays, their HDF5 copy, the CTCR
#: regions and a plot).
MAP_RESULT_BYTES = 256
#: Bytes per point of a tile in flight (robust path; fast/certified measured ~360-700 B).
TILE_BYTES = {"robust": 256, "fast": 1024, "certified": 1024}
#: Bytes per grid point of the uncompressed checkpoint: rightmost and estimate re/im, gamma and NU
#: (float64 each), verified, order and the reason code, and a neutral map's three datasets (71 B).
PARTIAL_BYTES = 72
#: Bytes of a checkpoint's ledger per tile: its settings (jaxctcr._maps.sweep.SETTINGS_BYTES), digest, flag.
TILE_LEDGER_BYTES = 8192 + 32 + 1
#: Bytes of a file's metadata (attributes, the system, dimension scales) at most, for a small system.
FILE_OVERHEAD_BYTES = 1 << 20
#: Bytes per recorded simulation sample (state, V, deviation, copies, file, figure).
SAMPLE_BYTES = 256
#: Bytes per delay-buffer slot of a simulation (per delay pair).
BUFFER_BYTES = 128
#: Points per LAPACK batch of the robust path (rightmost_roots' chunk).
EIG_CHUNK = 1024
#: The collocation resolves exp(-s h) when N >= omega * h / RESOLUTION (jaxctcr._maps.fastgrid).
RESOLUTION = 2.5
#: First collocation order when none is given (the ladder's first).
FIRST_ORDER = 16
#: Top of the robust order ladder (jaxctcr._roots.rightmost.ORDER_LADDER).
TOP_ORDER = 96
#: A delay is refused as meaningless when resolving it needs this many times the largest collocation
#: order that fits in memory (a bound on the crossing frequencies is not the frequency of the
#: rightmost root, so the margin is wide: only absurd delays such as 1e300 s are refused).
MEANINGLESS_FACTOR = 100


class LimitError(JaxctcrError, ValueError):
    """A request that exceeds a bound on work, memory or disk, or is meaningless."""


@dataclasses.dataclass(frozen=True)
class Limits:
    max_points: int
    max_samples: int
    max_memory: int
    memory_source: str = "default"

    def memory_hint(self) -> str:
        src = self.memory_source if self.memory_source.startswith("default") else f"from {self.memory_source}"
        return (f"the memory limit of {format_bytes(self.max_memory)} ({src}; --max-memory SIZE or "
                f"{ENV_MEMORY} sets it)")


def format_bytes(n: float) -> str:
    n = float(n)
    if not math.isfinite(n):
        return "inf B"
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kKmMgGtT]?)(i?[bB])?\s*$")


def parse_size(text, name: str = "--max-memory") -> int:
    """'8G', '512M', '1.5GiB', '1e9' (bytes) -> bytes (K, M, G, T are powers of 1024)."""
    m = _SIZE.match(str(text))
    if not m:
        raise LimitError(f"{name} expects a size such as 8G, 512M or a number of bytes; got {text!r}")
    value = float(m.group(1)) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}[m.group(2).lower()]
    if not (math.isfinite(value) and value >= 1):
        raise LimitError(f"{name} must be a positive size; got {text!r}")
    return int(value)


def parse_count(text, name: str) -> int:
    """A positive count such as 1000000 or 1e8."""
    try:
        v = float(str(text).replace("_", ""))
    except ValueError:
        raise LimitError(f"{name} expects a positive number such as 1e8; got {text!r}") from None
    if not (math.isfinite(v) and v >= 1):
        raise LimitError(f"{name} must be a positive number; got {text!r}")
    return int(v)


def physical_memory() -> int:
    """The machine's memory, or the cgroup's limit when that is lower (bytes)."""
    total = None
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < 2**60:
            total = int(text) if total is None else min(total, int(text))
    return int(total) if total else 16 * 2**30


def resolve(max_points=None, max_samples=None, max_memory=None, environ=None) -> Limits:
    """The limits in force: the flag's value, else the environment variable's, else the default."""
    env = os.environ if environ is None else environ

    def pick(flag_value, flag, var, default, parse):
        if flag_value is not None:
            return parse(flag_value, flag), flag
        value = config.read(var, env)
        if value and value.strip():
            return parse(value, var), var
        return default, "default"

    points, _ = pick(max_points, "--max-points", ENV_POINTS, DEFAULT_MAX_POINTS, parse_count)
    samples, _ = pick(max_samples, "--max-samples", ENV_SAMPLES, DEFAULT_MAX_SAMPLES, parse_count)
    phys = physical_memory()
    memory, src = pick(max_memory, "--max-memory", ENV_MEMORY, int(DEFAULT_MEMORY_SHARE * phys), parse_size)
    if src == "default":
        src = f"default: {DEFAULT_MEMORY_SHARE:.0%} of {format_bytes(phys)}"
    return Limits(int(points), int(samples), int(memory), src)


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------

def check_points(points: float, limits: Limits, what: str) -> None:
    if points > limits.max_points:
        raise LimitError(
            f"{what} has {points:.4g} points, above the limit of {limits.max_points:.4g} "
            f"(--max-points N or {ENV_POINTS} raises it)")


def check_memory(need: float, limits: Limits, what: str, cure: str = "") -> None:
    if need > limits.max_memory:
        raise LimitError(
            f"{what} needs about {format_bytes(need)} of memory, above {limits.memory_hint()}"
            + (f"; {cure}" if cure else ""))


def eig_bytes(n: int, order: int, batch: int) -> float:
    """Peak memory of one batched collocation eig: `batch` matrices of n(N+1) x n(N+1)."""
    d = float(n) * (float(order) + 1.0)
    return EIG_FACTOR * float(batch) * d * d * 8.0


def eig_batch(points: int, chunk: int = EIG_CHUNK) -> int:
    """The padded LAPACK batch for `points` points: ``jaxctcr._runtime.batching.pow2_bucket(min(points, chunk),
    chunk)``, the chunks of :func:`jaxctcr._roots.rightmost.rightmost_roots`; written out here because this
    module imports no JAX (the limits are checked before it loads)."""
    k = max(1, min(int(points), chunk))
    b = 8
    while b < k:
        b *= 2
    return max(min(b, max(chunk, 8)), k)


def fit_eig_chunk(n: int, order: int, chunk: int, limits: Limits | None = None) -> int:
    """The largest batch (a power of two >= 8, at most ``chunk`` rounded up to one) whose
    collocation eig at order N fits in the memory limit with the runtime (:data:`BASE_BYTES`);
    0 when not even 8 matrices fit (the smallest batch :func:`eig_batch` pads to)."""
    lim = resolve() if limits is None else limits
    b = eig_batch(max(1, int(chunk)), max(1, int(chunk)))
    while b >= 8:
        if BASE_BYTES + eig_bytes(n, order, b) <= lim.max_memory:
            return b
        b //= 2
    return 0


def eig_refusal(n: int, order: int, limits: Limits | None = None) -> str:
    """One line: the collocation eig at order N does not fit even in the smallest batch."""
    lim = resolve() if limits is None else limits
    need = BASE_BYTES + eig_bytes(n, order, 8)
    return (f"the collocation eig of order N = {order} at n = {n} states ({n * (order + 1)}-square "
            f"matrices, batches of 8) needs about {format_bytes(need)} of memory, above "
            f"{lim.memory_hint()}; give a lower order= (--order N)")


def system_size(system) -> int:
    """n of the collocation: the states of a state-space system, the degree of a quasi-polynomial."""
    if hasattr(system, "A0"):
        return int(system.A0.shape[0])
    return int(system.degree)


def longest_delay(system, tau_max) -> float:
    """The longest delay h_l = k_l . tau of the system's terms with every tau_j at its largest."""
    import numpy as np

    tau_max = np.asarray(tau_max, dtype=np.float64)
    if hasattr(system, "exponents"):
        e = np.asarray(system.exponents, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            h = e @ tau_max
        return float(np.max(h)) if h.size else 0.0
    return float(np.max(tau_max)) if tau_max.size else 0.0


def check_delays(system, tau_max, limits: Limits, flag: str, order: int | None = None, *, omega: float) -> None:
    """Refuse delays so long that no collocation that fits in memory can resolve exp(-s tau) at the
    system's crossing frequencies (the points would all come back uncertified, NaN). ``omega``: a
    bound on the crossing frequencies (rad/s), :func:`jaxctcr._ctcr.problem.crossing_frequency_bound`
    (passed in: this module sits below the CTCR modules in the import graph)."""
    h = longest_delay(system, tau_max)
    if not (h > 0):
        return
    if not (omega > 0):
        return
    n = system_size(system)
    phase = omega * h
    needed = phase / RESOLUTION if math.isfinite(phase) else math.inf
    # the largest order whose single smallest batch (8 points) fits
    top = int(math.sqrt(max(limits.max_memory - BASE_BYTES, 1) / (EIG_FACTOR * 8 * 8.0)) / n) - 1
    top = max(top, TOP_ORDER)
    if needed > MEANINGLESS_FACTOR * top:
        longest = MEANINGLESS_FACTOR * top * RESOLUTION / omega
        raise LimitError(
            f"{flag}: a delay of {h:.6g} s turns exp(-s tau) by {phase:.3g} rad at the system's crossing "
            f"frequencies (up to {omega:.4g} rad/s); resolving it would need a collocation order of about "
            f"{needed:.3g}, more than {MEANINGLESS_FACTOR} times the {top} that fits {limits.memory_hint()}: "
            f"delays up to about {longest:.4g} s are meaningful here (points beyond the order that fits come "
            "back unknown)")


# --------------------------------------------------------------------------------------------
# Estimates per verb
# --------------------------------------------------------------------------------------------

def map_estimate(n_states: int, n1: int, n2: int, tile_rows: int, mode: str, order: int | None,
                 regions: bool = True) -> dict:
    """Memory (bytes) and disk (bytes) of a tiled map of n1 x n2 points."""
    points = int(n1) * int(n2)
    tile_pts = min(int(tile_rows), int(n1)) * int(n2)
    first = int(order) if order is not None else FIRST_ORDER
    eig = eig_bytes(n_states, first, eig_batch(tile_pts))
    tile = TILE_BYTES.get(mode, 1024) * tile_pts
    result = MAP_RESULT_BYTES * points * (1.0 if regions else 0.75)
    memory = BASE_BYTES + eig + tile + result
    n_tiles = -(-int(n1) // max(1, int(tile_rows)))
    partial = PARTIAL_BYTES * points + TILE_LEDGER_BYTES * n_tiles + FILE_OVERHEAD_BYTES
    final = (PARTIAL_BYTES + 8) * points + FILE_OVERHEAD_BYTES      # uncompressed, with nu and stable
    disk = partial + final
    return {"partial_disk": partial, "points": points, "tile_points": tile_pts, "memory": memory, "eig": eig, "disk": disk,
            "order": first}


#: Points of the CTCR regions' seed sweep held at once: 256 omega samples x 256 theta_1 samples
#: (jaxctcr._ctcr.loops._loops_general, jaxctcr._ctcr.problem.Reduced.seed_roots).
REGIONS_SEED_POINTS = 256 * 256
#: Frequencies whose z-polynomial roots are found at once on the one-free-delay slices.
REGIONS_SLICE_BATCH = 256


def regions_degrees(system, free) -> tuple:
    """The degrees of the characteristic quasi-polynomial in each free delay's exponential: the
    exponents themselves for a quasi-polynomial, at most n for a state-space system of n states."""
    import numpy as np

    if hasattr(system, "exponents"):
        e = np.asarray(system.exponents)
        return tuple(int(e[:, j].max()) if e.size else 0 for j in free)
    return tuple(system_size(system) for _ in free)


def regions_estimate(degrees) -> float:
    """Peak memory (bytes) of the CTCR regions stage for the free-delay degrees (D_1, D_2): the seed
    sweep holds, per point, the coefficient tensor ((D_1 + 1)(D_2 + 1) complex entries) and the
    companion eig of the last delay's polynomial; a one-delay slice the companion eig of degree max D."""
    degrees = [max(0, int(d)) for d in degrees] or [0]
    cells = 1.0
    for d in degrees:
        cells *= d + 1.0
    last = float(degrees[-1])
    seed = REGIONS_SEED_POINTS * (16.0 * cells + EIG_FACTOR * 16.0 * last * last)
    top = float(max(degrees))
    one = REGIONS_SLICE_BATCH * EIG_FACTOR * 16.0 * top * top
    return BASE_BYTES + max(seed, one)


def check_regions(system, free, limits: Limits, what: str = "the CTCR regions stage",
                  cure: str = "pass --no-regions to map without the CTCR regions (the certified spectral map is "
                              "unchanged)") -> None:
    """Refuse CTCR regions (or crossing curves) whose stage does not fit in the memory limit, before
    anything runs."""
    degrees = regions_degrees(system, free)
    need = regions_estimate(degrees)
    check_memory(need, limits, f"{what} (exponents up to "
                 + ", ".join(f"{d} in tau{j + 1}" for d, j in zip(degrees, free)) + ")", cure)


def roots_estimate(n_states: int, points: int, count: int, order: int | None) -> dict:
    first = int(order) if order is not None else FIRST_ORDER
    eig = eig_bytes(n_states, first, eig_batch(points))
    return {"memory": BASE_BYTES + eig + 64.0 * points * count, "eig": eig, "order": first}


def max_count(n_states: int, order: int | None) -> int:
    """The most roots a point can ask for: the conjugate pairs of the collocation at the top order."""
    top = max(TOP_ORDER, int(order) if order is not None else 0)
    return max(1, n_states * (top + 1) // 2)


def simulation_estimate(samples: int, record_every: int, max_delay_steps: int, pairs: int = 1) -> dict:
    recorded = -(-int(samples) // max(1, int(record_every)))
    memory = BASE_BYTES + pairs * (SAMPLE_BYTES * recorded + BUFFER_BYTES * (max_delay_steps + 64))
    return {"samples": int(samples), "memory": memory}


def check_disk(folder: str, need: float, what: str) -> None:
    import shutil

    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if need > free:
        raise LimitError(f"{what} needs about {format_bytes(need)} of disk in {folder}, which has "
                         f"{format_bytes(free)} free; free some space or choose another --out")
