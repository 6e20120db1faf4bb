"""One batching runner: a vmapped batch function run over P points in fixed-size, padded chunks
(a few static shapes, so jit compiles a few sizes, not one per call), on the default device or
split over a :class:`jax.sharding.Mesh` by ``shard_map``; results come back as numpy arrays.

The mesh may span several processes (``jax.distributed.initialize``, one process per node or GPU):
every process then calls the same functions with the same full chunks, places its own shards, and
gets every result back (an all-gather), so that all processes hold the whole result."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .cache import CachedKernel


def bucket(n: int, sizes: tuple[int, ...], *, cap: bool = False) -> int:
    """The static batch size for n points: the first of ``sizes`` (ascending) that holds them; beyond
    the largest, the next multiple of it, or (``cap=True``, for callers that chunk by it) the largest."""
    for b in sizes:
        if n <= b:
            return b
    return sizes[-1] if cap else -(-n // sizes[-1]) * sizes[-1]


def pow2_bucket(n: int, cap: int | None = None) -> int:
    """The static batch size for n points on a power-of-two ladder: the smallest power of two >= n and
    >= 8; with ``cap``, at most max(cap, 8), but never below n (callers that chunk by ``cap`` pass
    at most ``cap`` points)."""
    b = 8
    while b < n:
        b *= 2
    return b if cap is None else max(min(b, max(cap, 8)), n)


def to_device(a):
    """A host (numpy) array on the default device as a jax.Array (a jax.Array as it is), without
    compiling anything: under JAX 0.10 ``jnp.asarray`` of a numpy array stages it through a small
    jitted ``stage`` computation, compiled once per shape and dtype in every process (each 50-90
    ms, below the persistent cache's threshold), which a warm process paid dozens of times."""
    if isinstance(a, jax.Array):
        return a
    return jax.device_put(np.asarray(a))


def pad_rows(arr, size: int) -> np.ndarray:
    """``arr`` padded along axis 0 to ``size`` rows by repeating its last row (a no-op at size or
    above it); callers cut the results back to the real rows."""
    arr = np.asarray(arr)
    if arr.shape[0] >= size:
        return arr
    return np.concatenate([arr, np.repeat(arr[-1:], size - arr.shape[0], axis=0)], axis=0)


def _mesh_axes(mesh):
    return tuple(mesh.axis_names)


@functools.lru_cache(maxsize=None)
def _compiled(batch_fn, mesh, n_rep: int, static: tuple):
    """jit (and shard_map over `mesh`) of a batch function: the first `n_rep` arguments are
    replicated system arrays, the rest are batched along axis 0."""
    if mesh is None:                # one device: traced and lowered once across processes
        return CachedKernel(batch_fn, static)
    fn = functools.partial(batch_fn, **dict(static))
    from jax.sharding import PartitionSpec as P

    batch = P(_mesh_axes(mesh))

    def wrapped(*args):
        rep, rest = args[:n_rep], args[n_rep:]
        in_specs = tuple(P() for _ in rep) + tuple(jax.tree_util.tree_map(lambda _: batch, r) for r in rest)
        out = jax.eval_shape(fn, *args)
        out_specs = jax.tree_util.tree_map(lambda _: batch, out)
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs)(*args)

    return jax.jit(wrapped)


#: Points per kernel call by default. On the CPU, runs of up to CPU_LARGE points use CPU_CHUNK and
#: that one size only (each batch kernel compiles once: what a small map pays is mostly compiling);
#: larger runs DEVICE_CHUNK, with an 8x smaller size for their small batches (there the per-call
#: cost of small chunks shows, and one large size pads the small batches too far). On an
#: accelerator or a mesh DEVICE_CHUNK and the ladder.
CPU_CHUNK = 2048
CPU_LARGE = 1 << 17
DEVICE_CHUNK = 16384


def default_chunk(mesh=None, points: int | None = None) -> int:
    """The chunk a :class:`Runner` uses when it is given none, for a run of ``points`` points
    (unknown: a small run)."""
    if mesh is None and jax.default_backend() == "cpu" and (points is None or points <= CPU_LARGE):
        return CPU_CHUNK
    return DEVICE_CHUNK


class Runner:
    """Runs a batch function over P points in fixed-size chunks (padded), on one device or on a
    mesh, and returns numpy arrays. ``chunk=None``: :func:`default_chunk` for ``points``. On one CPU
    device with a chunk below DEVICE_CHUNK every call uses that one size; otherwise small batches
    step down an 8x ladder."""

    def __init__(self, mesh, chunk: int | None = None, points: int | None = None):
        self.mesh = mesh
        n_dev = 1 if mesh is None else int(mesh.devices.size)
        self.n_dev = n_dev
        chunk = default_chunk(mesh, points) if chunk is None else int(chunk)
        self.chunk = max(n_dev, int(math.ceil(chunk / n_dev)) * n_dev)
        self.single = mesh is None and jax.default_backend() == "cpu" and self.chunk < DEVICE_CHUNK

    def sizes(self) -> tuple[int, ...]:
        """Every chunk size :meth:`_bucket` can return (largest first): what to preload."""
        out, C = [self.chunk], self.chunk
        while not self.single and C // 8 >= 512 and (C // 8) % self.n_dev == 0:
            C //= 8
            out.append(C)
        return tuple(out)

    def _bucket(self, P: int) -> int:
        """Chunk size for P points: the configured chunk, or a smaller size from a short
        geometric ladder (few compilations, little padding)."""
        C = self.chunk
        while not self.single and C // 8 >= max(P, 512) and (C // 8) % self.n_dev == 0:
            C //= 8
        return C

    def _put(self, a):
        if self.mesh is None:
            return to_device(a)
        from jax.sharding import NamedSharding, PartitionSpec as P
        sh = NamedSharding(self.mesh, P(_mesh_axes(self.mesh)))
        if jax.process_count() > 1:
            # multi-host: every process holds the same full chunk; each places its own shards
            return jax.make_array_from_callback(a.shape, sh, lambda idx: a[idx])
        return jax.device_put(a, sh)

    def _get(self, a):
        if self.mesh is not None and jax.process_count() > 1:
            from jax.experimental import multihost_utils
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a)

    @property
    def multiprocess(self) -> bool:
        """The mesh spans several processes (``jax.distributed``)."""
        return self.mesh is not None and jax.process_count() > 1

    def agree(self, *arrays):
        """Process 0's copy of arrays every process computed by itself (outside the mesh, e.g. the
        coarse eig): with several processes each then continues from the same values, so their
        control flow (and their calls into the mesh's collectives) cannot diverge even where
        two machines round differently. One process: the arrays as they are."""
        if not self.multiprocess:
            return arrays if len(arrays) != 1 else arrays[0]
        from jax.experimental import multihost_utils

        out = []
        for a in arrays:
            a = np.ascontiguousarray(a)
            if a.size == 0 or a.dtype == object:
                out.append(a)
                continue
            # as raw bytes: the broadcast is a sum with zeros, which would turn -0.0 into +0.0
            raw = np.asarray(multihost_utils.broadcast_one_to_all(a.reshape(-1).view(np.uint8)))
            out.append(raw.astype(np.uint8).view(a.dtype).reshape(a.shape))
        return tuple(out) if len(out) != 1 else out[0]

    def run(self, batch_fn, replicated, batched, static=(), bar=None):
        """Apply `batch_fn` (vmapped over axis 0 of its batched arguments) to `batched` (a tuple of arrays with a leading axis
        of length P) with `replicated` system arrays; returns numpy arrays (a tuple if the
        function returns one)."""
        P = batched[0].shape[0]
        fn = _compiled(batch_fn, self.mesh, len(replicated), tuple(sorted(static)))
        rep = tuple(to_device(r) for r in replicated)
        C = self._bucket(P)
        outs = []
        for start in range(0, P, C):
            stop = min(P, start + C)
            part = []
            for leaf in batched:
                blk = np.asarray(leaf[start:stop])
                if stop - start < C:
                    pad = np.repeat(blk[-1:], C - (stop - start), axis=0)
                    blk = np.concatenate([blk, pad], axis=0)
                part.append(self._put(blk))
            out = fn(*rep, *part)
            outs.append(jax.tree_util.tree_map(lambda o: self._get(o)[: stop - start], out))
            if bar is not None:
                bar.update(stop - start)
        if not outs:
            raise ValueError("no points")
        return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *outs)
