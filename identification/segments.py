"""Logs from real controllers: jittered timestamps and gaps, filtered segment by segment.

Sampling rules (h is the median step of the whole log):

* a step longer than the gap threshold (``max_gap`` [s], default ``DEFAULT_GAP_STEPS`` h) is a
  gap: it splits the log into segments, each filtered, differentiated and trimmed alone (a
  filter run across a gap, or differences taken over it, would be wrong near it);
* every other step must lie within h (1 +- ``max_jitter``) (default ``DEFAULT_MAX_JITTER``,
  well above the 5-30 % of ROS, USB or EtherCAT loggers); a step outside that band and not a
  gap is an :class:`InputError` naming its line (a dropped sample or two: lower the gap
  threshold to split there, or raise the tolerance);
* a segment whose steps all lie within h (1 +- ``UNIFORM_JITTER``) is filtered exactly as before
  (:func:`.filtering.differentiate` at its median step), so a clean log gives the same numbers;
* a jittered segment is resampled: a cubic spline through the raw joints at their true times,
  evaluated on the uniform grid t_0 + k h_s (h_s its median step); zero-phase low-pass and
  five-point differences on the grid; the filtered positions, velocities and accelerations are
  then evaluated back at the true timestamps by cubic splines on the grid. The forces stay the
  raw samples at their own times (white noise, honest standard deviations). Error of both
  interpolations for a harmonic of angular frequency w: at most 5 (w h)^4 / 384 relative (the
  cubic-spline bound, h <= 1.4 h_s), below 1e-6 for a 10 Hz motion at 1 kHz, far below the
  filter's own error; the test compares the derivatives with the exact joint states.
* samples within the filter transient (:func:`.filtering.trim_samples` grid steps) of a
  segment's ends are dropped; a segment with fewer than ``MIN_SEGMENT_SAMPLES`` samples left is
  dropped whole and listed as such.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ttrs_jax.errors import InputError
from ttrs_jax.io import sample_location

from .filtering import central_derivatives, default_cutoff, differentiate, lowpass, trim_samples

DEFAULT_MAX_JITTER = 0.4
"""Default largest relative deviation of a step from the median step (not a gap)."""
UNIFORM_JITTER = 0.01
"""Segments whose steps all lie within this relative deviation are filtered as uniform."""
DEFAULT_GAP_STEPS = 3.0
"""Default gap threshold, in median steps."""
MIN_SEGMENT_SAMPLES = 20
"""Fewest samples a segment must keep after trimming; shorter segments are dropped."""


class Segment(NamedTuple):
    """One stretch of a log between gaps: raw samples ``start`` .. ``stop - 1`` (0-based; line
    ``start + 2`` of a CSV is its first), t_start, t_stop [s] the times of its first and last
    samples, ``kept`` the samples left after trimming the filter transients (0: dropped),
    ``jittered`` whether it was resampled (non-uniform steps), ``source`` the log's name."""

    start: int
    stop: int
    t_start: float
    t_stop: float
    kept: int
    jittered: bool
    source: str = ""

    def text(self) -> str:
        what = f"{self.kept} kept" if self.kept else "dropped (too short for the filter)"
        return (f"lines {self.start + 2}-{self.stop + 1}, t = {self.t_start:.6g}-{self.t_stop:.6g} s,"
                f" {self.stop - self.start} samples, {what}"
                f"{', resampled (jittered timestamps)' if self.jittered else ''}")


class SegmentStates(NamedTuple):
    """Filtered joint states of the kept samples of all segments, in time order: index [K] their
    raw sample numbers, positions, velocities, accelerations [K, 6] (m, m/s, m/s^2) at the true
    times ``log.times[index]``; cutoff [Hz]; trim: grid samples dropped at each segment end;
    segments: every :class:`Segment`, dropped ones included."""

    index: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    cutoff: float
    trim: int
    segments: tuple


def gap_threshold(times: np.ndarray, max_gap: float | None, source: str = "log",
                  median_step: float | None = None) -> float:
    """The gap threshold [s]: ``max_gap`` or ``DEFAULT_GAP_STEPS`` median steps (``median_step``
    [s]: that of ``times``, if already known). Raises :class:`InputError` unless it is finite and
    above the median step."""
    median = float(np.median(np.diff(times))) if median_step is None else float(median_step)
    if max_gap is None:
        return DEFAULT_GAP_STEPS * median
    if not (np.isfinite(max_gap) and max_gap > median):
        raise InputError(f"{source}: gap threshold {max_gap:g} s must be above the median time step "
                         f"{median:.6g} s (a gap is a step longer than the threshold)")
    return float(max_gap)


def check_sampling(source: str, times: np.ndarray, max_jitter: float = DEFAULT_MAX_JITTER,
                   max_gap: float | None = None, first_line: int | None = 2,
                   median_step: float | None = None) -> np.ndarray:
    """Check the steps of strictly increasing times [N] against the rules of the module doc and
    return the gap positions: indices k [G] such that a gap lies between samples k and k + 1.
    Raises :class:`InputError` naming the line (``first_line``: that of sample 0; None: the
    sample index) of the first step that is neither within h (1 +- max_jitter) nor a gap, or a
    bad parameter.
    ``median_step`` [s]: the median step of ``times``, if already known."""
    if not (np.isfinite(max_jitter) and 0 < max_jitter < 1):
        raise InputError(f"jitter tolerance {max_jitter} must lie in (0, 1) (relative to the "
                         "median step)")
    steps = np.diff(times)
    median = float(np.median(steps)) if median_step is None else float(median_step)
    threshold = gap_threshold(times, max_gap, source, median)
    gaps = steps > threshold
    jitter = np.where(gaps, 0.0, np.abs(steps - median) / median)
    worst = int(np.argmax(jitter))
    if jitter[worst] > max_jitter:
        raise InputError(
            f"{source}: non-uniform sampling at {sample_location(worst + 1, first_line)} (step "
            f"{steps[worst]:.6g} s, median {median:.6g} s): more than {100 * max_jitter:g} % off "
            f"the median step and not a gap (steps above {threshold:.6g} s); raise the jitter "
            "tolerance (--max-jitter), lower the gap threshold (--max-gap) to split there, or "
            "resample the log to a constant rate")
    return np.flatnonzero(gaps)


def _states_on_grid(times, joints, cutoff, rate):
    """Resampled filtering of one jittered segment (module doc): (positions, velocities,
    accelerations) [N, 6] at ``times`` and the grid (first, step, size)."""
    from scipy.interpolate import CubicSpline  # here: only jittered segments need it

    step = float(np.median(np.diff(times)))
    size = int(np.floor((times[-1] - times[0]) / step + 1e-9)) + 1
    grid = times[0] + step * np.arange(size)
    on_grid = CubicSpline(times, joints, axis=0)(grid)
    filtered = lowpass(on_grid, 1.0 / step, cutoff)
    velocity, acceleration = central_derivatives(filtered, step)
    back = [CubicSpline(grid, x, axis=0)(times) for x in (filtered, velocity, acceleration)]
    return back, step, size


def segment_states(times, joints, cutoff: float | None = None, *,
                   max_jitter: float = DEFAULT_MAX_JITTER, max_gap: float | None = None,
                   source: str = "log") -> SegmentStates:
    """Filter, differentiate and trim each segment of a log (times [N] s, joints [N, 6] m) alone
    (module doc); cutoff [Hz] default :func:`.filtering.default_cutoff` of the median rate.

    A uniform log without gaps gives exactly :func:`.filtering.differentiate` on the whole log,
    trimmed by :func:`.filtering.trim_samples` at each end. Raises :class:`InputError` for bad
    steps (:func:`check_sampling`) or when no segment keeps ``MIN_SEGMENT_SAMPLES`` samples.
    """
    times = np.asarray(times, dtype=float)
    joints = np.asarray(joints, dtype=float)
    all_steps = np.diff(times)
    median = float(np.median(all_steps))
    rate = 1.0 / median
    cutoff = default_cutoff(rate) if cutoff is None else float(cutoff)
    trim = trim_samples(rate, cutoff)
    gaps = check_sampling(source, times, max_jitter, max_gap, median_step=median)
    bounds = np.r_[0, gaps + 1, times.size]
    segments, parts = [], []
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        t, q = times[start:stop], joints[start:stop]
        n = stop - start
        whole = n == times.size  # one segment: the log's steps and median step
        steps = all_steps if whole else np.diff(t)
        step = median if whole or not steps.size else float(np.median(steps))
        jittered = bool(steps.size and np.max(np.abs(steps / step - 1.0)) > UNIFORM_JITTER)
        index = np.arange(0)  # raw numbers of the kept samples
        if n >= 2 * trim + MIN_SEGMENT_SAMPLES:
            if not jittered:
                q_f, qd, qdd, _ = differentiate(t, q, cutoff, step=step)
                kept = slice(trim, n - trim)  # views, not copies
                index = np.arange(start + trim, stop - trim)
            else:
                (q_f, qd, qdd), step, size = _states_on_grid(t, q, cutoff, rate)
                inside = ((t >= t[0] + trim * step - 1e-12)
                          & (t <= t[0] + (size - 1 - trim) * step + 1e-12))
                kept = np.flatnonzero(inside)
                if kept.size >= MIN_SEGMENT_SAMPLES:
                    index = start + kept
        segments.append(Segment(int(start), int(stop), float(t[0]), float(t[-1]), int(index.size),
                                jittered, source))
        if index.size:
            parts.append((index, q_f[kept], qd[kept], qdd[kept]))
    if not parts:
        raise InputError(f"{source}: no segment is long enough for the filter: each needs at least "
                         f"{2 * trim + MIN_SEGMENT_SAMPLES} samples between gaps ({trim} trimmed at "
                         f"each end at {cutoff:.4g} Hz); {len(segments)} segment(s), the longest has "
                         f"{max(s.stop - s.start for s in segments)}")
    if len(parts) == 1:
        index, q_f, qd, qdd = parts[0]
    else:
        index, q_f, qd, qdd = (np.concatenate(a) for a in zip(*parts, strict=True))
    return SegmentStates(index, q_f, qd, qdd, cutoff, trim, tuple(segments))
