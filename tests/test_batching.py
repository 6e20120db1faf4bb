"""Issue 15: the one batch-padding scheme (``jaxctcr._batching.bucket`` / ``pad_rows``)."""

from __future__ import annotations

import numpy as np

from jaxctcr._batching import bucket, pad_rows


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
