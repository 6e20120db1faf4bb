"""The one batch-padding scheme (``jaxctcr._runtime.batching.bucket`` / ``pad_rows``)."""

from __future__ import annotations

import numpy as np

from jaxctcr._runtime.batching import bucket, pad_rows, pow2_bucket


def test_bucket_picks_the_first_size_that_holds_the_points():
    sizes = (8, 16, 128, 1024)
    assert [bucket(n, sizes) for n in (1, 8, 9, 100, 1024)] == [8, 8, 16, 128, 1024]
    assert bucket(1025, sizes) == 2048 and bucket(3000, sizes) == 3072      # multiples of the largest
    assert bucket(3000, sizes, cap=True) == 1024                            # the caller chunks by it


def test_pad_rows_repeats_the_last_row_and_leaves_full_batches_alone():
    a = np.arange(6.0).reshape(3, 2)
    p = pad_rows(a, 5)
    assert p.shape == (5, 2) and (p[:3] == a).all() and (p[3:] == a[-1]).all()
    assert pad_rows(a, 3) is a and pad_rows(a, 2) is a
    assert pad_rows(np.array([1.0, 2.0]), 4).tolist() == [1.0, 2.0, 2.0, 2.0]


def test_pow2_bucket_is_the_ladder_of_the_certificate_roots_and_matrix_paths():
    from jaxctcr._core.limits import eig_batch

    assert [pow2_bucket(n) for n in (0, 1, 8, 9, 100, 5000)] == [8, 8, 8, 16, 128, 8192]
    assert [pow2_bucket(n, 256) for n in (1, 9, 200, 256)] == [8, 16, 256, 256]
    assert pow2_bucket(300, 256) == 300 and pow2_bucket(3, 2) == 8         # never below n; cap >= 8
    for points in (1, 7, 100, 1000, 5000):                                   # _limits' own copy agrees
        assert eig_batch(points, 1024) == pow2_bucket(min(points, 1024), 1024)


def test_the_crossing_kernels_pad_with_the_shared_helpers():
    from jaxctcr._ctcr.kernels import BUCKETS, _bucket, _padded

    assert [_bucket(n) for n in (1, 2048, 2049, 20000)] == [2048, 2048, 16384, 16384]
    calls = []

    def fn(c, x):
        calls.append(x.shape[0])
        return x * c

    out = _padded(fn, 20000, (2.0,), (np.arange(20000.0),))
    assert calls == [16384, 16384] and (out == 2.0 * np.arange(20000.0)).all()


def test_one_chunk_size_on_the_cpu_so_every_batch_kernel_compiles_once():
    """On the CPU a Runner of a small run calls its kernels at one size only (what
    :func:`jaxctcr._maps.preload.preload` builds); a large run uses 16384 and 2048 for its small
    batches."""
    import jax

    from jaxctcr._runtime.batching import CPU_CHUNK, CPU_LARGE, DEVICE_CHUNK, Runner, default_chunk

    assert jax.default_backend() == "cpu"
    for r, size in [(Runner(None), CPU_CHUNK), (Runner(None, points=CPU_LARGE), CPU_CHUNK), (Runner(None, 512), 512)]:
        assert r.chunk == size and r.sizes() == (size,)
        assert {r._bucket(P) for P in (1, 511, 2048, 2049, 10**6)} == {size}
    big = Runner(None, points=CPU_LARGE + 1)
    assert big.chunk == DEVICE_CHUNK and big.sizes() == (DEVICE_CHUNK, DEVICE_CHUNK // 8)
    assert [big._bucket(P) for P in (1, 2048, 2049, 10**6)] == [2048, 2048, DEVICE_CHUNK, DEVICE_CHUNK]
    assert default_chunk() == CPU_CHUNK and default_chunk(points=10**6) == DEVICE_CHUNK
