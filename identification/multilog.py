"""Several logs in one fit: several runs, or the same motion with different known payloads.

Each log is checked, split into segments and filtered alone (:mod:`.segments`), and its normal
equations are accumulated alone; the fit sums them (the force noise of each actuator is taken
as the same in every log). A log with a known added payload mass dm_k [kg] (on top of the robot
file's payload, at the same point) enters through the known term: its forces are
Q = Y (theta + dm_k e_payload), so its normal equations are those of Q - y_payload dm_k,

    b' = b - G e_p dm_k,  E' = E - 2 dm_k b_p + dm_k^2 G_pp   (p: the payload column),

and the fit identifies the parameters of the robot file's configuration (payload included).
Held-out validation: the last ``holdout`` of every log's kept samples, or, with ``validate``, one
whole log (and the others entirely in the fit).
"""

from __future__ import annotations

import numpy as np

import ttrs_jax as tj
from ttrs_jax.errors import ExcitationError, InputError
from ttrs_jax.parameters import PARAMETER_NAMES, parameter_vector, with_parameters

from .regressor import DEFAULT_CHUNK_SIZE, NormalEquations

PAYLOAD_COLUMN = PARAMETER_NAMES.index("payload")


def shift_known(normal: NormalEquations, column: int, value: float) -> NormalEquations:
    """Normal equations of Q - y_column value (a known parameter increment; module doc)."""
    if value == 0:
        return normal
    g = normal.gram
    moment = normal.moment - g[:, :, column] * value
    energy = normal.energy - 2 * value * normal.moment[:, column] + value**2 * g[:, column, column]
    return NormalEquations(g, moment, np.maximum(energy, 0.0), normal.count)


def add(normals) -> NormalEquations:
    """The sum of several segments' normal equations."""
    normals = list(normals)
    return NormalEquations(sum(n.gram for n in normals), sum(n.moment for n in normals),
                           sum(n.energy for n in normals), sum(n.count for n in normals))


def _current_estimate(normals, total, prior, nominal=None):
    """(Estimate, :class:`.currents.ForceConstants`, rss_of) of current logs: the linear estimate
    of the summed normal equations as the start, then the maximum-likelihood fit in current
    space (:func:`.currents.fit_force_constants`). nominal: the robot file's constants [6] N/A
    (recorded for comparison) or None."""
    import dataclasses

    from .currents import ForceConstants, fit_force_constants
    from .offsets import estimate_with_offsets

    est, k = estimate_with_offsets(total, prior, coulomb=False)
    theta, cov, k, k_std, noise, rss_of = fit_force_constants(normals, est, k.values)
    std = np.where(est.identifiable, np.sqrt(np.maximum(np.diag(cov), 0.0)), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(est.identifiable, 100.0 * std / np.abs(theta), np.inf)
    est = dataclasses.replace(est, theta=theta, theta_linear=theta, std=std, covariance=cov,
                              noise_std=noise, relative_std=np.where(np.isnan(rel), np.inf, rel))
    origin = "identified with the masses, scale fixed by the known added payload"
    return est, ForceConstants(k, k_std, origin, None if nominal is None
                               else np.asarray(nominal, dtype=float)), rss_of


def identify_logs(logs, robot: tj.Robot, *, payload_added=None, validate: int | None = None,
                  cutoff: float | None = None, holdout: float = 0.2,
                  chunk_size: int = DEFAULT_CHUNK_SIZE, max_jitter: float | None = None,
                  max_gap: float | None = None, offsets: bool = False,
                  currents: bool = False, nominal_constants=None, mass_prior: float | None = None,
                  mass_prior_floor: float | None = None, robust: str = "none",
                  payload_com=None, decimate: int = 1):
    """Identify masses and friction from several logs (sequence of :class:`.log.MotionLog`).

    payload_added: None or one added payload mass [kg] per log (>= 0 or negative for a removed
    one; 0 for the robot file's configuration). validate: None (hold out the last ``holdout`` of
    each log) or the 0-based number of a log held out whole. Returns an
    :class:`.pipeline.Identification` (``source`` names the logs, ``samples_*`` summed over
    them, ``segments`` of all logs in order, ``plot`` empty). Raises :class:`InputError` for a
    payload list whose length does not match the logs or a bad ``validate``.

    payload_com: None (every added payload at the platform centre o, the lumped model's payload
    point) or, per log, None or the added payload's centre of mass [3] (m, platform frame, from
    o; also a flat list of 3 values per log): that log's forces less those of a point mass
    ``payload_added`` at that point (:mod:`.known_payload`) are fitted as the robot file's
    configuration (with ``currents``: those forces are the known term of the current model,
    :func:`.currents.accumulate_currents`). decimate: every D-th kept sample of each log, as in
    :func:`.pipeline.identify`.

    mass_prior, mass_prior_floor: the Gaussian mass prior of :func:`.pipeline.identify`, on the
    summed normal equations. robust: "none", "huber" or "auto" as in :func:`.pipeline.identify`:
    IRLS over all logs at once (:func:`.robust.huber_fit_parts`, one robust scale per actuator,
    outliers listed with their log's name).

    currents: the logs' ``forces`` are motor currents [A] and the six force constants [N/A] are
    identified jointly (:mod:`.currents`; needs a log with a known added payload, else
    :class:`InputError`); they are returned in ``torque_constants`` (a
    :class:`.currents.ForceConstants`: values, std; ``nominal_constants`` [6] N/A, e.g. the
    robot file's, recorded with them for comparison). Not combined with ``offsets``, a mass
    prior or robust="huber" (one-line :class:`InputError`; "auto" fits least squares).
    """
    from .log import check_joint_jumps
    from .offsets import accumulate_kept, estimate_with_offsets
    from .offsets import residual_sum_of_squares as offset_rss
    from .pipeline import (
        DEFAULT_MASS_PRIOR_FLOOR,
        MIN_FIT_SAMPLES,
        Identification,
        check_cutoff,
        check_joint_geometry,
        mass_prior_std,
    )
    from .robust import check_method
    from .segments import DEFAULT_MAX_JITTER, segment_states

    check_method(robust)
    if not (isinstance(decimate, int) and decimate >= 1):
        raise InputError(f"decimate must be an integer >= 1, got {decimate}")
    logs = list(logs)
    if not logs:
        raise InputError("no log given")
    added = np.zeros(len(logs)) if payload_added is None else np.asarray(payload_added, float)
    if added.shape != (len(logs),):
        raise InputError(f"--payload-added has {added.size} value(s) for {len(logs)} log(s): give "
                         "one added payload mass [kg] per log, in the order of the logs (0 for none)")
    if not np.all(np.isfinite(added)):
        raise InputError(f"--payload-added values must be finite, got {added.tolist()}")
    if validate is not None and not (isinstance(validate, int) and 0 <= validate < len(logs)):
        raise InputError(f"--validate must name one of the {len(logs)} logs, got {validate}")
    if validate is not None and len(logs) < 2:
        raise InputError("--validate needs at least two logs (one to fit, one to validate)")
    if not 0.0 <= holdout < 1.0:
        raise InputError(f"holdout must be in [0, 1), got {holdout}")
    from .known_payload import check_payload_com, known_payload_forces

    coms = check_payload_com(payload_com, len(logs))
    if payload_com is not None and payload_added is None:
        raise InputError("--payload-com needs --payload-added (the added masses)")
    floor = DEFAULT_MASS_PRIOR_FLOOR if mass_prior_floor is None else mass_prior_floor
    prior_std = None if mass_prior is None else mass_prior_std(robot, mass_prior, floor)
    if currents:
        from .currents import accumulate_currents, check_scale_fixed

        check_scale_fixed(payload_added, ", ".join(log.source for log in logs))
        for what, given in (("force offsets (--offsets)", offsets),
                            ("a mass prior (--mass-prior)", mass_prior is not None),
                            ("--robust huber", robust == "huber")):
            if given:
                raise InputError(f"{what} with identified torque constants (current logs, no "
                                 "--torque-constants) is not available")
    prior = np.asarray(parameter_vector(robot), dtype=float)
    jitter = DEFAULT_MAX_JITTER if max_jitter is None else max_jitter
    fits, vals, segments, rates, cutoffs = [], [], [], [], []
    fit_parts, val_parts = [], []  # the samples themselves, for the robust fit
    for k, log in enumerate(logs):
        check_joint_geometry(log, robot)
        check_joint_jumps(log)
        share = 0.0 if validate is not None else holdout
        check_cutoff(log, cutoff, share)
        states = segment_states(log.times, log.joints, cutoff, max_jitter=jitter, max_gap=max_gap,
                                source=log.source)
        segments += list(states.segments)
        rates.append(log.sample_rate)
        cutoffs.append(states.cutoff)
        idx = states.index[::decimate]  # raw forces with the filtered states (pipeline doc)
        q_f, qd, qdd = (x[::decimate] for x in (states.positions, states.velocities,
                                                 states.accelerations))
        forces = log.forces[idx]
        dm, known = float(added[k]), None
        if coms[k] is not None:  # the known body's forces off the log: the file's configuration
            known = known_payload_forces(robot, q_f, qd, qdd, dm, coms[k], chunk_size=chunk_size,
                                         index=idx, source=log.source)
            if not currents:
                forces = forces - known
            dm = 0.0
        arrays = (log.times[idx], q_f, qd, qdd, forces)
        n = idx.size
        n_fit = 0 if validate == k else (n if validate is not None else int(round((1 - share) * n)))
        for part, lo, hi in ((fits, 0, n_fit), (vals, n_fit, n)):
            if hi > lo and currents:
                part.append(accumulate_currents(
                    robot, tuple(a[lo:hi] for a in arrays[1:]), idx[lo:hi], float(added[k]),
                    chunk_size=chunk_size, source=log.source,
                    known=None if known is None else known[lo:hi]))
            elif hi > lo:
                normal, _ = accumulate_kept(robot, *(a[lo:hi] for a in arrays), index=idx[lo:hi],
                                            offsets=offsets, chunk_size=chunk_size,
                                            source=log.source)
                part.append(shift_known(normal, PAYLOAD_COLUMN, dm))
                if robust != "none":
                    from .robust import Part

                    (fit_parts if part is fits else val_parts).append(Part(
                        tuple(a[lo:hi] for a in arrays[1:]), idx[lo:hi], dm, log.source))
    fit = add(fits)
    if fit.count < MIN_FIT_SAMPLES:
        raise InputError(f"logs too short: {fit.count} samples to fit, at least {MIN_FIT_SAMPLES}")
    source = ", ".join(log.source for log in logs)
    constants = None
    try:
        if currents:
            est, constants, est_rss = _current_estimate(fits, fit, prior, nominal_constants)
            offset_est = None
        elif offsets:
            est, offset_est = estimate_with_offsets(fit, prior, prior_std)
        else:
            from .estimate import estimate

            est, offset_est = estimate(fit, prior, prior_std=prior_std), None
    except ExcitationError as e:
        raise ExcitationError(f"{source}: {e}") from None
    validation_rms = np.full(6, np.nan)
    n_val = 0
    if vals:
        val = add(vals)
        n_val = val.count
        if currents:
            rss = sum(est_rss(v) for v in vals)
        else:
            rss = (est.residual_sum_of_squares(val) if offset_est is None
                   else offset_rss(val, est.theta, offset_est))
        validation_rms = np.sqrt(np.maximum(rss, 0.0) / n_val)
    robust_fit = None
    if fit_parts:
        from .robust import detect_parts, huber_fit_parts

        if robust == "huber" or detect_parts(fit_parts, robot, est, offset_est,
                                             chunk_size=chunk_size):
            est, offset_est, robust_fit, rms = huber_fit_parts(
                fit_parts, robot, prior, est, offset_est, prior_std=prior_std,
                chunk_size=chunk_size, val_parts=val_parts)
            if n_val:
                validation_rms = rms
    identified = with_parameters(robot, np.asarray(est.theta, dtype=float)).astype(
        robot.dtype)
    return Identification(
        estimate=est, prior=robot, robot=identified, validation_rms=validation_rms,
        sample_rate=float(np.median(rates)), cutoff=float(np.median(cutoffs)),
        samples_fit=fit.count, samples_validation=n_val, decimate=decimate, plot={}, source=source,
        mass_prior=mass_prior, mass_prior_floor=None if mass_prior is None else floor,
        segments=tuple(segments), offsets=offset_est, robust=robust_fit,
        robust_method="none" if currents else robust,
        torque_constants=constants, logs=tuple(log.source for log in logs),
        payload_added=None if payload_added is None else tuple(float(a) for a in added),
        payload_com=None if payload_com is None else tuple(
            None if c is None else tuple(float(x) for x in c) for c in coms),
        validated=None if validate is None else logs[validate].source)
