"""The tolerances of "a whole number of steps" (delays, durations and windows on the 1 ms sample
grid or on a schedule's step), in one place.

* :func:`whole_multiple`: x is k steps when ``|x / step - k| <= WHOLE_RTOL * max(1, k)``, k the
  nearest integer (1 ppm: 7 ms is 7 samples although 0.007 / 0.001 is 7.000000000000001).
* :func:`steps_up_to` / :func:`steps_from`: the largest k with k step <= x and the smallest with
  k step >= x, with a slack of ``COUNT_SLACK`` steps so that a bound that is itself on the grid counts.

(The wire protocol's own rule for a pushed delay, ``jaxctcr.hw.protocol.delay_samples``, is part of
the protocol in hw/PROTOCOL.md and stays there.)
"""

from __future__ import annotations

import math

import numpy as np

#: Relative tolerance of a whole number of steps.
WHOLE_RTOL = 1e-6
#: Slack (in steps) of counting the multiples of a step up to or from a bound.
COUNT_SLACK = 1e-9


def whole_multiple(x, step):
    """(k, ok): the nearest whole numbers of ``step`` in ``x`` (int64, array or scalar like ``x``) and
    whether ``x`` is that whole number within :data:`WHOLE_RTOL`."""
    r = np.asarray(x, dtype=np.float64) / step
    k = np.rint(r)
    ok = np.abs(r - k) <= WHOLE_RTOL * np.maximum(1.0, k)
    if np.ndim(r) == 0:
        return int(k), bool(ok)
    return k.astype(np.int64), ok


def steps_up_to(x: float, step: float) -> int:
    """The largest k with k * step <= x (a bound on the grid counts)."""
    return int(math.floor(x / step + COUNT_SLACK))


def steps_from(x: float, step: float) -> int:
    """The smallest k with k * step >= x (a bound on the grid counts)."""
    return int(math.ceil(x / step - COUNT_SLACK))
