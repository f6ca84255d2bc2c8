"""End to end: log -> filtered derivatives -> normal equations -> estimate -> validation.

Steps (the issue's method): zero-phase filtering and differentiation of the actuated joints
(:mod:`.filtering`), ends trimmed; optional decimation (every D-th sample: raw forces with the
filtered joint states, so the force noise stays white and the standard deviations honest; the
information drops by about D); the first ``1 - holdout`` of the samples are the fit segment and
the rest the held-out validation segment; per-sample direct geometric model and exact
regressor, normal equations chunk by chunk (:mod:`.regressor`); base parameters, OLS, WLS,
refinement (:mod:`.estimate`); validation RMS on the held-out segment.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import ttrs_jax as tj
from ttrs_jax.parameters import parameter_vector, with_parameters

from .estimate import Estimate, ExcitationError, estimate
from .filtering import differentiate, trim_samples
from .log import MotionLog
from .regressor import accumulate

MIN_FIT_SAMPLES = 100


@dataclasses.dataclass(frozen=True)
class Identification:
    """Everything ``ttrs identify`` reports.

    estimate: :class:`Estimate`. prior: the input robot. robot: the identified robot.
    validation_rms [6] N (nan without a held-out segment). sample_rate [Hz], cutoff [Hz],
    samples_fit, samples_validation, decimate. plot: dict with times [K], measured [K, 6],
    predicted [K, 6] on the start of the held-out segment (or of the fit segment).
    """

    estimate: Estimate
    prior: tj.Robot
    robot: tj.Robot
    validation_rms: np.ndarray
    sample_rate: float
    cutoff: float
    samples_fit: int
    samples_validation: int
    decimate: int
    plot: dict
    source: str


def identify(
    log: MotionLog,
    robot: tj.Robot,
    *,
    cutoff: float | None = None,
    holdout: float = 0.2,
    decimate: int = 1,
    chunk_size: int = 8192,
    progress: bool = False,
    plot_seconds: float = 5.0,
) -> Identification:
    """Identify masses and friction of ``robot`` (geometry known) from ``log``."""
    from ttrs_jax.io import InputError


    if not 0.0 <= holdout < 1.0:
        raise InputError(f"holdout must be in [0, 1), got {holdout}")
    if decimate < 1:
        raise InputError(f"decimate must be >= 1, got {decimate}")
    t = log.times
    q_f, qd, qdd, cutoff = differentiate(t, log.joints, cutoff)
    rate = log.sample_rate
    trim = trim_samples(rate, cutoff)
    keep = slice(trim, len(t) - trim, decimate)
    t, q_f, qd, qdd, forces = t[keep], q_f[keep], qd[keep], qdd[keep], log.forces[keep]
    n = t.size
    n_fit = int(round((1.0 - holdout) * n))
    if n_fit < MIN_FIT_SAMPLES:
        raise InputError(
            f"{log.source}: log too short: {n_fit} samples to fit after trimming {trim} filter "
            f"samples at each end, at least {MIN_FIT_SAMPLES} needed"
        )
    first = trim
    fit, extra_fit = accumulate(
        robot, t[:n_fit], q_f[:n_fit], qd[:n_fit], qdd[:n_fit], forces[:n_fit],
        chunk_size=chunk_size, progress=progress, source=log.source, index_offset=first,
        index_stride=decimate,
        keep=(0, 0) if n_fit < n else (0, min(n_fit, int(plot_seconds * rate / decimate))),
    )
    prior = np.asarray(parameter_vector(robot), dtype=float)
    try:
        est = estimate(fit, prior)
    except ExcitationError as e:
        raise ExcitationError(f"{log.source}: {e}") from None
    n_val = n - n_fit
    validation_rms = np.full(6, np.nan)
    window = (0, 0)
    if n_val:
        window = (0, min(n_val, max(1, int(plot_seconds * rate / decimate))))
        val, extra = accumulate(
            robot, t[n_fit:], q_f[n_fit:], qd[n_fit:], qdd[n_fit:], forces[n_fit:],
            chunk_size=chunk_size, progress=progress, source=log.source,
            index_offset=first + n_fit * decimate, index_stride=decimate, keep=window,
        )
        validation_rms = np.sqrt(np.maximum(est.residual_sum_of_squares(val), 0.0) / n_val)
        offset = n_fit
    else:
        extra = extra_fit
        window = (0, min(n_fit, int(plot_seconds * rate / decimate)))
        offset = 0
    plot = {}
    if extra:
        sl = slice(offset + window[0], offset + window[0] + extra["regressor"].shape[0])
        plot = {"times": t[sl], "measured": forces[sl],
                "predicted": est.predicted_forces(extra["regressor"]),
                "held_out": bool(n_val)}
    identified = with_parameters(robot, np.asarray(est.theta, dtype=float)).astype(
        robot.gravity.dtype)
    return Identification(
        estimate=est, prior=robot, robot=identified, validation_rms=validation_rms,
        sample_rate=rate, cutoff=cutoff, samples_fit=n_fit, samples_validation=n_val,
        decimate=decimate, plot=plot, source=log.source,
    )
