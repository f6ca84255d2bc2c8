"""Zero-phase low-pass filtering and differentiation of sampled joint positions.

Standard practice in robot identification (Gautier & Khalil; Swevers et al., "Dynamic model
identification for industrial robots", IEEE Control Systems 2007): positions are low-pass filtered
forwards and backwards (no phase lag) with a Butterworth filter, then differentiated by central
differences. The cut-off must lie well above the motion's bandwidth (so the motion passes
unchanged) and well below the Nyquist rate (so the amplified quantisation noise of the
differentiated encoder signal is cut):

    cut-off f_c = min(0.1 f_s, 50 Hz)      (default; f_s is the sample rate)

At 1 kHz this is 50 Hz: a 4th-order Butterworth applied forwards and backwards passes a 5 Hz
motion with a gain error below 1e-8, and the acceleration noise of 1 um encoder steps is
about 4e-3 m/s^2. Samples within ``trim_samples`` of either end carry the filter's start-up
transient and are dropped.

Derivatives use the five-point central stencils (error O(h^4): a gain error of (w h)^4 / 90, below
1e-7 for a 10 Hz motion at 1 kHz, where the three-point stencils' (w h)^2 / 3 would bias the
identified masses by about 1e-3 relative). The log is treated as uniformly sampled at its median
step (the reader rejects jitter above 1 %).
"""

from __future__ import annotations

import math

import numpy as np

from ttrs_jax.errors import InputError

from .rowblocks import map_row_blocks

FILTER_ORDER = 4
MAX_DEFAULT_CUTOFF_HZ = 50.0


def default_cutoff(sample_rate: float) -> float:
    """Default cut-off [Hz] for a sample rate [Hz]: min(0.1 f_s, 50 Hz)."""
    return min(0.1 * sample_rate, MAX_DEFAULT_CUTOFF_HZ)


def trim_samples(sample_rate: float, cutoff: float) -> int:
    """Samples dropped at each end: three periods of the cut-off frequency (at least 5), rounded
    up; a rate off by round-off (the median step of a longer log) does not add a sample."""
    return max(5, int(math.ceil(3.0 * sample_rate / cutoff * (1.0 - 1e-9))))


def lowpass(x: np.ndarray, sample_rate: float, cutoff: float) -> np.ndarray:
    """Zero-phase Butterworth low-pass of x [N, ...] along axis 0 (``sosfiltfilt``; the columns
    of a long [N, k] array in two halves on two threads, which scipy's filter loop allows by
    releasing the GIL)."""
    if not 0 < cutoff < 0.5 * sample_rate:
        raise InputError(f"cut-off {cutoff} Hz must lie in (0, {0.5 * sample_rate:g}) Hz (Nyquist)")
    from scipy.signal import butter, sosfiltfilt  # here: scipy.signal takes long to import

    sos = butter(FILTER_ORDER, cutoff, btype="low", fs=sample_rate, output="sos")
    if np.ndim(x) != 2 or np.shape(x)[1] < 2 or np.shape(x)[0] < 100_000:
        return sosfiltfilt(sos, x, axis=0)
    from concurrent.futures import ThreadPoolExecutor

    half = np.shape(x)[1] // 2
    with ThreadPoolExecutor(2) as pool:
        parts = list(pool.map(lambda columns: sosfiltfilt(sos, x[:, columns], axis=0),
                              (slice(0, half), slice(half, None))))
    return np.concatenate(parts, axis=1)


def central_derivatives(x: np.ndarray, step: float):
    """First and second derivatives of uniformly sampled x [N, ...] (N >= 5) along axis 0 by the
    five-point stencils (the two samples at each end: ``np.gradient`` (edge_order 2) of x, and
    of that gradient, as on the whole array)."""
    first = np.empty(np.shape(x), dtype=np.result_type(x, float))
    second = np.empty_like(first)
    near_scale, far_scale = 1.0 / (12.0 * step), 1.0 / (12.0 * step**2)

    def interior(lo, hi):
        # (8 (p1 - m1) - (p2 - m2)) / 12 h and (16 (p1 + m1) - (p2 + m2) - 30 c) / 12 h^2, in
        # place on rows lo..hi-1 (:mod:`.rowblocks`)
        m2, m1, c, p1, p2 = (x[lo + k:hi + k] for k in (-2, -1, 0, 1, 2))
        near, far, inner = first[lo:hi], second[lo:hi], np.empty_like(c, dtype=first.dtype)
        np.subtract(p1, m1, out=near)
        near *= 8.0
        np.subtract(p2, m2, out=inner)
        near -= inner
        near *= near_scale
        np.add(p1, m1, out=far)
        far *= 16.0
        np.add(p2, m2, out=inner)
        far -= inner
        np.multiply(c, 30.0, out=inner)
        far -= inner
        far *= far_scale

    map_row_blocks(interior, len(first) - 2, start=2)
    for rows, keep in ((slice(None, 5), slice(None, 2)), (slice(-5, None), slice(-2, None))):
        # np.gradient's values at the two end rows depend on the five end samples only
        g = np.gradient(x[rows], step, axis=0, edge_order=2)
        first[keep] = g[keep]
        second[keep] = np.gradient(g, step, axis=0, edge_order=2)[keep]
    return first, second


def differentiate(times: np.ndarray, positions: np.ndarray, cutoff: float | None = None,
                  step: float | None = None):
    """Filtered positions, velocities and accelerations [N, k] each, from samples [N, k].

    Zero-phase low-pass at ``cutoff`` [Hz] (default :func:`default_cutoff`), then five-point
    central differences at the median step (``step`` [s]: that median, if already known).
    Returns ``(filtered, velocity, acceleration, cutoff)``; the ends are NOT trimmed here (see
    :func:`trim_samples`).
    """
    step = float(np.median(np.diff(times))) if step is None else float(step)
    rate = 1.0 / step
    cutoff = default_cutoff(rate) if cutoff is None else float(cutoff)
    filtered = lowpass(positions, rate, cutoff)
    velocity, acceleration = central_derivatives(filtered, step)
    return filtered, velocity, acceleration, cutoff
