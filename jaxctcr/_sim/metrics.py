"""The simulation's metrics from the deviation envelope (:func:`jaxctcr.simulate`): the decay rate
and the settling time defined in :class:`jaxctcr.SimulationResult`. Plain numpy, after the run."""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------------------------
# Post-processing: settling time and decay rate from the deviation envelope
# --------------------------------------------------------------------------------------------

def _fit_slope(t, y):
    if t.size < 3 or np.ptp(t) <= 0:
        return math.nan
    A = np.stack([t - t.mean(), np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(A, np.log(y), rcond=None)
    return float(coef[0])


def _noise_floor(yy):
    """The level a deviation settles into (quantisation, stick-slip), or 0 while it still decays.

    The last 20 % of the series is a floor when its second half is not below half of its first
    half (median against median); the floor is then its 95th percentile."""
    n = yy.size
    tail = yy[n - max(8, n // 5):]
    half = tail.size // 2
    m1, m2 = np.median(tail[:half]), np.median(tail[half:])
    if m1 > 0 and m2 >= 0.5 * m1:
        return float(np.percentile(tail, 95))
    return 0.0


def _decay_and_settling(t, dev, t0, settle_floor, stop_index=None):
    """(decay_rate, settling_time) of one deviation series (definitions: SimulationResult)."""
    sel = t >= t0 - 1e-12
    if stop_index is not None:
        sel &= np.arange(t.size) < stop_index
    tt, yy = t[sel], dev[sel]
    bad = ~np.isfinite(yy)
    if bad.any():
        tt, yy = tt[: np.argmax(bad)], yy[: np.argmax(bad)]
    if yy.size < 8 or not np.any(yy > 0):
        return math.nan, math.nan
    peak = float(yy.max())
    ip = int(np.argmax(yy))
    idx = np.arange(yy.size)
    growing = ip >= 0.8 * (yy.size - 1) and yy[-1] > 10 * max(yy[0], settle_floor)
    if growing:
        env = np.maximum.accumulate(yy)
        w = (tt >= tt[0] + 0.2) & (idx <= ip) & (env > 0)
        return _fit_slope(tt[w], env[w]), math.nan
    floor = max(settle_floor, _noise_floor(yy))
    env = np.maximum.accumulate(yy[::-1])[::-1]
    lo = max(peak * 1e-7, 3.0 * floor)
    # The lower half (in log) of the available range, from 0.1 to 1e-3 of the peak at most: late
    # enough for the faster roots to have died out, long enough to average the oscillation.
    start = min(0.1, max(1e-3, math.sqrt(lo / peak))) * peak
    w = (idx >= ip) & (env <= start) & (env >= lo) & (env > 0)
    if start < 2 * lo or w.sum() < 4:   # a short way down to the floor: fit what there is
        w = (idx >= ip) & (env <= 0.5 * peak) & (env >= lo) & (env > 0)
    rate = _fit_slope(tt[w], env[w]) if (lo < 0.5 * peak and w.sum() >= 4) else math.nan
    band = max(0.02 * peak, floor)
    above = np.nonzero(yy > band)[0]
    if above.size == 0:
        settle = 0.0
    elif above[-1] >= yy.size - 1:
        settle = math.nan
    else:
        settle = float(tt[above[-1] + 1] - t0)
    return rate, settle
