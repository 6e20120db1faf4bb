"""The one "whole number of steps" rule (``jaxctcr._core.tolerances``)."""

from __future__ import annotations

import numpy as np

from jaxctcr._core.tolerances import steps_from, steps_up_to, whole_multiple


def test_whole_multiple_allows_one_ppm_and_no_more():
    assert whole_multiple(0.007, 0.001) == (7, True)          # 7.000000000000001 samples
    assert whole_multiple(20.0, 0.001) == (20000, True)
    assert whole_multiple(0.0075, 0.001)[1] is False
    assert whole_multiple(0.001 * (1 + 2e-6), 0.001)[1] is False
    k, ok = whole_multiple(np.array([0.007, 0.0071, 0.1]), 0.001)
    assert k.tolist() == [7, 7, 100] and ok.tolist() == [True, False, True] and k.dtype == np.int64


def test_counting_steps_to_a_bound_on_the_grid_counts_the_bound():
    assert steps_up_to(0.5, 0.001) == 500 and steps_from(0.007, 0.001) == 7
    assert steps_up_to(0.0079, 0.001) == 7 and steps_from(0.0071, 0.001) == 8
    assert steps_up_to(0.3, 0.1) == 3 and steps_from(0.3, 0.1) == 3   # 0.3 / 0.1 = 2.9999999999999996
