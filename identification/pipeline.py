"""End to end: log -> filtered derivatives -> normal equations -> estimate -> validation.

Steps (the issue's method): zero-phase filtering and differentiation of the actuated joints
(:mod:`.filtering`), ends trimmed; optional decimation (every D-th sample: raw forces with the
filtered joint states, so the force noise stays white and the standard deviations honest; the
information drops by about D); the first ``1 - holdout`` of the samples are the fit segment and
the rest the held-out validation segment; per-sample direct geometric model and exact
regressor, normal equations chunk by chunk (:mod:`.regressor`); base parameters, OLS, WLS,
refinement (:mod:`.estimate`); validation RMS on the held-out segment.

Options: a Gaussian prior on the nine masses (``mass_prior``: relative std of the robot file's
masses, with an absolute floor ``mass_prior_floor`` [kg] so a zero mass gets a usable std;
see :mod:`.estimate`, step 5), and, when the log has the measured pose columns
``X, Y, Z, psi, theta, phi``, a check of the known geometry: the forward kinematics of q1..q6 on
up to ``POSE_CHECK_SAMPLES`` evenly spaced raw samples is compared with the measured pose, and a
difference above ``POSE_TOLERANCE_POSITION`` [m] or ``POSE_TOLERANCE_ANGLE`` [rad] in any column
is an :class:`PoseMismatchError` (done first, before the costly regressor).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import ttrs_jax as tj
from ttrs_jax.checks import POSE_COLUMNS
from ttrs_jax.errors import ExcitationError, InputError, PoseMismatchError
from ttrs_jax.parameters import PARAMETER_TABLES, parameter_vector, with_parameters

from .estimate import Estimate, estimate
from .filtering import trim_samples
from .log import MotionLog, check_joint_jumps
from .offsets import accumulate_kept, estimate_with_offsets
from .offsets import residual_sum_of_squares as offset_rss
from .regressor import DEFAULT_CHUNK_SIZE
from .rowblocks import map_row_blocks
from .segments import DEFAULT_MAX_JITTER, segment_states

MIN_FIT_SAMPLES = 100
DEFAULT_MASS_PRIOR_FLOOR = 0.01
"""Smallest prior std of a mass [kg] (so that a zero mass in the robot file gets a usable std)."""
POSE_CHECK_SAMPLES = 2000
"""Evenly spaced raw samples on which the measured pose is compared with the forward kinematics."""
POSE_TOLERANCE_POSITION = 5e-3
"""Largest accepted |measured - forward-kinematics| of X, Y, Z [m] (encoders and a motion-capture
system agree to well under a millimetre on a robot whose geometry matches its file)."""
POSE_TOLERANCE_ANGLE = 0.05
"""Largest accepted |measured - forward-kinematics| of psi, theta, phi [rad] (about 3 deg)."""
_POSE_UNITS = ("m", "m", "m", "rad", "rad", "rad")


@dataclasses.dataclass(frozen=True)
class PoseCheck:
    """Measured pose minus the forward-kinematics pose of q1..q6 (angles wrapped to [-pi, pi)):
    rms [6], max [6] (absolute; X, Y, Z [m], psi, theta, phi [rad]) over ``samples`` compared
    samples (those whose forward kinematics converged; 0 gives nan)."""

    rms: np.ndarray
    max: np.ndarray
    samples: int


@jax.jit
def _fk_poses(robot, joints, measured):
    """Forward-kinematics poses [K, 6] and convergence [K] of raw joints [K, 6]; Newton starts from
    the inverse kinematics of the measured pose (default guess where that is not a valid start)."""
    guess = jax.vmap(tj.inverse_kinematics, (None, 0))(robot, measured)[:, 6:]
    ok = jnp.all(jnp.isfinite(guess) & (jnp.sin(guess) > 0), axis=1, keepdims=True)
    guess = jnp.where(ok, guess, jnp.pi / 2)
    fk = jax.vmap(tj.forward_kinematics, (None, 0, 0, None))(robot, joints, guess, 30)
    return fk.pose, fk.converged


def check_pose(log: MotionLog, robot: tj.Robot, max_samples: int = POSE_CHECK_SAMPLES):
    """Compare ``log.poses`` with the forward kinematics of ``log.joints`` (see module doc).

    Returns a :class:`PoseCheck` (None when the log has no pose columns). Raises
    :class:`PoseMismatchError`, naming the worst column, its largest difference and its line,
    when a column differs by more than its tolerance.
    """
    if log.poses is None:
        return None
    n = len(log)
    index = np.round(np.linspace(0, n - 1, max_samples)).astype(int)  # fixed size: one compile
    dtype = robot.dtype
    pose, converged = _fk_poses(robot, jnp.asarray(log.joints[index], dtype),
                                jnp.asarray(log.poses[index], dtype))
    _, first = np.unique(index, return_index=True)
    ok = first[np.asarray(converged)[first]]
    if ok.size == 0:  # the regressor's forward kinematics names the failing sample later
        return PoseCheck(np.full(6, np.nan), np.full(6, np.nan), 0)
    diff = log.poses[index[ok]] - np.asarray(pose, dtype=float)[ok]
    diff[:, 3:] = (diff[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    size = np.abs(diff)
    result = PoseCheck(np.sqrt(np.mean(diff**2, axis=0)), size.max(axis=0), int(ok.size))
    limit = np.array([POSE_TOLERANCE_POSITION] * 3 + [POSE_TOLERANCE_ANGLE] * 3)
    worst = int(np.argmax(result.max / limit))
    if result.max[worst] > limit[worst]:
        line = int(index[ok][np.argmax(size[:, worst])]) + 2
        unit = _POSE_UNITS[worst]
        raise PoseMismatchError(
            f"{log.source}: measured pose column {POSE_COLUMNS[worst]} differs from the forward "
            f"kinematics of q1..q6 by up to {result.max[worst]:.3g} {unit} (line {line}; RMS "
            f"{result.rms[worst]:.3g} {unit}; limit {limit[worst]:g} {unit}): the robot file's "
            "geometry does not match the measured robot, or the pose columns are not X,Y,Z,psi,"
            "theta,phi in m and rad (--ignore-pose skips this check)"
        )
    return result


def mass_prior_std(robot: tj.Robot, relative: float,
                   floor: float = DEFAULT_MASS_PRIOR_FLOOR) -> np.ndarray:
    """Prior std [21]: max(relative |m_i|, floor) [kg] for the nine masses, inf for friction.

    Raises :class:`InputError` unless relative and floor are finite and > 0.
    """
    for name, value in (("mass prior (relative std, 0.2 = 20 %)", relative),
                        ("mass prior floor [kg]", floor)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"{name} must be a finite number > 0, got {value}")
    theta = np.asarray(parameter_vector(robot), dtype=float)
    is_mass = np.array([t == "masses" for t in PARAMETER_TABLES])
    return np.where(is_mass, np.maximum(relative * np.abs(theta), floor), np.inf)


def check_joint_geometry(log: MotionLog, robot: tj.Robot) -> None:
    """Raise :class:`InputError` naming the line and column of the first raw sample whose joints
    no assembly of ``robot`` has (checked before filtering spreads a bad value): the rod joints
    C_i = R e_i + q_i n_i + q_{i+3} k of two chains lie at most 2 l + r sqrt(3) apart
    horizontally and their heights differ by at most l + r sqrt(3) (rods of length l point up to
    platform points r sqrt(3) apart)."""
    q = log.joints
    R, l, r = (float(robot.base_radius), float(robot.rod_length), float(robot.platform_radius))
    d = np.asarray(robot.base_angles, dtype=float)
    e = np.column_stack([np.cos(d), np.sin(d)])
    n = np.column_stack([-np.sin(d), np.cos(d)])
    side = r * np.sqrt(3.0)
    slack = 1e-9 + 1e-6 * (R + l + r)
    pairs = ((0, 1), (0, 2), (1, 2))
    reach_h, reach_v = 2 * l + side + slack, l + side + slack

    def violations(rows):  # (horizontal, vertical) [m, 3] of the pairs of q[rows]
        bad_h, bad_v = [], []
        for a, b in pairs:
            dx = R * (e[a, 0] - e[b, 0]) + q[rows, a] * n[a, 0] - q[rows, b] * n[b, 0]
            dy = R * (e[a, 1] - e[b, 1]) + q[rows, a] * n[a, 1] - q[rows, b] * n[b, 1]
            bad_h.append(dx * dx + dy * dy > reach_h * reach_h)
            bad_v.append(np.abs(q[rows, 3 + a] - q[rows, 3 + b]) > reach_v)
        return np.stack(bad_h, axis=1), np.stack(bad_v, axis=1)

    def first_and_count(lo, hi):
        bad = np.flatnonzero(np.any(np.logical_or(*violations(slice(lo, hi))), axis=1))
        return (lo + int(bad[0]) if bad.size else None), bad.size

    found = map_row_blocks(first_and_count, len(q))  # row blocks: no [N, 3] temporaries
    count = sum(c for _, c in found)
    if count == 0:
        return
    k = next(first for first, _ in found if first is not None)
    bad_h, bad_v = (v[0] for v in violations(slice(k, k + 1)))
    # blame the joint in the most broken pairs (a single wrong joint breaks both of its pairs)
    votes = np.zeros(6)
    for p, (a, b) in enumerate(pairs):
        if bad_h[p]:
            votes[[a, b]] += 1
        if bad_v[p]:
            votes[[3 + a, 3 + b]] += 1
    median = np.median(q, axis=0)
    votes += 1e-3 * np.abs(q[k] - median) / (np.abs(median) + l)  # ties: the farthest from usual
    j = int(np.argmax(votes))
    raise InputError(
        f"{log.source}: line {k + 2}, sample {k} (t = {log.times[k]:.6g} s), column q{j + 1} = "
        f"{q[k, j]:.6g} m: out of reach: no assembly of the robot has these joints (q1..q6 = "
        f"{np.round(q[k], 6).tolist()}; rods of {l:g} m cannot reach a platform of radius "
        f"{r:g} m); {count} such line(s) in all")


SHORT_LOG_FILTER_LENGTHS = 10
"""A log shorter than this many filter lengths (trimmed samples at one end) gets a warning."""


def check_cutoff(log: MotionLog, cutoff: float | None, holdout: float) -> None:
    """Raise :class:`InputError` for a cut-off [Hz] that is not finite and > 0, above the
    Nyquist frequency, or too low for the log's length: its filter transients (3 f_s / f_c
    samples trimmed at each end) would leave fewer than ``MIN_FIT_SAMPLES`` to fit."""
    if cutoff is None:
        return
    rate, n = log.sample_rate, len(log)
    if not (np.isfinite(cutoff) and 0 < cutoff < 0.5 * rate):
        raise InputError(f"{log.source}: cut-off {cutoff} Hz must lie in (0, {0.5 * rate:g}) Hz "
                         "(the Nyquist frequency of the log)")
    need = MIN_FIT_SAMPLES / max(1.0 - holdout, 1e-9)
    if 2 * trim_samples(rate, cutoff) + need > n:
        lowest = 6.0 * rate / max(n - need, 1.0)
        raise InputError(
            f"{log.source}: cut-off {cutoff:g} Hz is below what a log of {n / rate:.4g} s can "
            f"resolve: its filter transients ({trim_samples(rate, cutoff):,} samples at each end) "
            f"leave fewer than {MIN_FIT_SAMPLES} samples to fit; use at least {lowest:.3g} Hz")


@dataclasses.dataclass(frozen=True)
class Identification:
    """Everything ``ttrs identify`` reports.

    estimate: :class:`Estimate`. prior: the input robot. robot: the identified robot.
    validation_rms [6] N (nan without a held-out segment). sample_rate [Hz], cutoff [Hz],
    samples_fit, samples_validation, decimate. plot: dict with times [K], measured [K, 6],
    predicted [K, 6] on the start of the held-out segment (or of the fit segment).
    mass_prior, mass_prior_floor: the prior's relative std and floor [kg] (None without a
    prior). pose_check: :class:`PoseCheck` (None without pose columns or with check_pose=False).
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
    mass_prior: float | None = None
    mass_prior_floor: float | None = None
    pose_check: PoseCheck | None = None
    payload_inertia: object | None = None
    """:class:`identification.payload_inertia.PayloadInertia` with ``payload_inertia=True``."""
    segments: tuple = ()
    """:class:`identification.segments.Segment` per stretch between gaps (dropped ones included)."""
    offsets: object | None = None
    """:class:`identification.offsets.OffsetEstimate` with ``offsets=True``."""
    robust: object | None = None
    """:class:`identification.robust.RobustFit` when a robust fit was made."""
    robust_method: str = "none"
    """The robust method asked for ("none", "huber" or "auto": huber only if an outlier was found)."""
    torque_constants: object | None = None
    """:class:`identification.currents.ForceConstants` of a current log: identified
    (:func:`identification.multilog.identify_logs` with ``currents=True``) or given (set by
    ``ttrs identify --currents``)."""
    logs: tuple = ()
    """The names of the logs fitted together (:func:`identification.multilog.identify_logs`)."""
    payload_added: tuple | None = None
    """Known added payload mass per log [kg] (None: not given)."""
    payload_com: tuple | None = None
    """Per log None (at the platform centre) or the added payload's centre of mass (x, y, z) [m]."""
    validated: str | None = None
    """The log held out whole for validation (None: the last holdout of each log)."""


def identify(
    log: MotionLog,
    robot: tj.Robot,
    *,
    cutoff: float | None = None,
    holdout: float = 0.2,
    decimate: int = 1,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    progress: bool = False,
    plot_seconds: float = 5.0,
    mass_prior: float | None = None,
    mass_prior_floor: float = DEFAULT_MASS_PRIOR_FLOOR,
    check_pose_columns: bool = True,
    payload_inertia: bool = False,
    payload_radius: float | None = None,
    max_jitter: float | None = None,
    max_gap: float | None = None,
    offsets: bool = False,
    robust: str = "none",
) -> Identification:
    """Identify masses and friction of ``robot`` (geometry known) from ``log``.

    mass_prior: None (default: the robot file's masses are only the fallback for unidentifiable
    ones) or the relative std of a Gaussian prior on the file's nine masses (e.g. 0.2 = 20 %),
    each std at least ``mass_prior_floor`` [kg]. Keys the log alone cannot determine are still
    listed in ``estimate.unidentifiable``; with a prior they get the posterior's value and std
    (close to the prior's), and ``estimate.prior_dominated`` names every estimate whose std is
    above half its prior std. check_pose_columns: compare measured pose columns, if any, with
    the forward kinematics (:func:`check_pose`). payload_inertia: also identify the payload's
    mass, centre of mass and inertia tensor with the continuous-mass model
    (:mod:`.payload_inertia`; ``payload_radius`` [m] its size for the physical-scale rule, default
    the platform radius); the lumped estimate is unchanged. max_jitter, max_gap: sampling
    tolerance (relative) and gap threshold [s] (:mod:`.segments`: gaps split the log into
    segments filtered alone, jittered segments are resampled); ``segments`` lists them.
    offsets: also fit six constant force offsets (:mod:`.offsets`), in ``offsets``. robust: "none"
    (least squares), "huber" (IRLS, :mod:`.robust`) or "auto" (huber when the least-squares
    residuals show an outlier); ``robust`` then holds the :class:`.robust.RobustFit`.
    """
    from .robust import check_method

    check_method(robust)
    if offsets and payload_inertia:
        raise InputError("offsets and the payload inertia fit cannot be combined (yet)")
    prior_std = None if mass_prior is None else mass_prior_std(robot, mass_prior, mass_prior_floor)
    if not 0.0 <= holdout < 1.0:
        raise InputError(f"holdout must be in [0, 1), got {holdout}")
    if decimate < 1:
        raise InputError(f"decimate must be >= 1, got {decimate}")
    if chunk_size < 1:
        raise InputError(f"chunk size must be >= 1 samples, got {chunk_size}")
    if payload_inertia:
        from .payload_inertia import check_payload_radius

        check_payload_radius(payload_radius)
    check_joint_geometry(log, robot)
    check_joint_jumps(log)
    rate = log.sample_rate
    check_cutoff(log, cutoff, holdout)
    pose_check = check_pose(log, robot) if check_pose_columns else None
    t = log.times
    # gaps split the log, jittered segments are resampled; a clean log as one segment (.segments)
    states = segment_states(t, log.joints, cutoff, max_gap=max_gap, source=log.source,
                            max_jitter=DEFAULT_MAX_JITTER if max_jitter is None else max_jitter)
    cutoff, trim = states.cutoff, states.trim
    if len(t) < SHORT_LOG_FILTER_LENGTHS * trim:
        import warnings

        warnings.warn(f"{log.source}: short log: {len(t)} samples are {len(t) / trim:.3g} filter "
                      f"lengths ({trim} samples at {cutoff:.4g} Hz, trimmed at each end), fewer than "
                      f"{SHORT_LOG_FILTER_LENGTHS}: estimates rest on little data; log longer",
                      UserWarning, stacklevel=2)
    if chunk_size > DEFAULT_CHUNK_SIZE:  # a chunk larger than the data is the data (smaller
        chunk_size = max(DEFAULT_CHUNK_SIZE, min(chunk_size, len(t)))  # ones keep one compile)
    index = states.index[::decimate]
    if index.size and index[-1] - index[0] == decimate * (index.size - 1):  # evenly spaced: views
        rows = slice(int(index[0]), int(index[-1]) + 1, decimate)
        t, forces = t[rows], log.forces[rows]
    else:
        t, forces = t[index], log.forces[index]
    q_f, qd, qdd = (x[::decimate] for x in (states.positions, states.velocities,
                                             states.accelerations))
    n = t.size
    n_fit = int(round((1.0 - holdout) * n))
    if n_fit < MIN_FIT_SAMPLES:
        raise InputError(
            f"{log.source}: log too short: {n_fit} samples to fit after trimming {trim} filter "
            f"samples at each end, at least {MIN_FIT_SAMPLES} needed"
        )
    prior = np.asarray(parameter_vector(robot), dtype=float)
    fit_arrays = (q_f[:n_fit], qd[:n_fit], qdd[:n_fit], forces[:n_fit])
    pilot = None
    if robust == "auto":  # detection from the residuals of the least-squares pass (.robust)
        from .robust import pilot_theta

        pilot = pilot_theta(fit_arrays, robot, prior, offsets=offsets, prior_std=prior_std,
                            chunk_size=chunk_size)
    fit, extra_fit = accumulate_kept(
        robot, t[:n_fit], q_f[:n_fit], qd[:n_fit], qdd[:n_fit], forces[:n_fit],
        chunk_size=chunk_size, progress=progress, source=log.source, index=index[:n_fit],
        offsets=offsets, residual_theta=pilot,
    )
    pilot_residuals = extra_fit.get("residuals")
    del extra_fit
    try:
        if offsets:
            est, offset_est = estimate_with_offsets(fit, prior, prior_std)
        else:
            est, offset_est = estimate(fit, prior, prior_std=prior_std), None
    except ExcitationError as e:
        raise ExcitationError(f"{log.source}: {e}") from None
    n_val = n - n_fit
    validation_rms = np.full(6, np.nan)
    if n_val:
        val, _ = accumulate_kept(
            robot, t[n_fit:], q_f[n_fit:], qd[n_fit:], qdd[n_fit:], forces[n_fit:],
            chunk_size=chunk_size, progress=progress, source=log.source, index=index[n_fit:],
            offsets=offsets,
        )
        rss = (est.residual_sum_of_squares(val) if offset_est is None
               else offset_rss(val, est.theta, offset_est))
        validation_rms = np.sqrt(np.maximum(rss, 0.0) / n_val)
    robust_fit = None
    if robust != "none":  # Huber IRLS with a sandwich covariance (.robust)
        from .robust import detect, detect_residuals, huber_fit, pilot_close

        if robust == "huber":
            found = True
        elif pilot_residuals is not None and pilot_close(fit, pilot, est, offset_est):
            found = detect_residuals(pilot_residuals, index[:n_fit])
        else:
            found = detect(fit_arrays, robot, est, offset_est, chunk_size=chunk_size,
                           index=index[:n_fit])
        del pilot_residuals
        if found:
            est, offset_est, robust_fit, rms = huber_fit(
                fit_arrays, robot, prior, est, offset_est, prior_std=prior_std,
                chunk_size=chunk_size, index=index[:n_fit],
                val_arrays=(q_f[n_fit:], qd[n_fit:], qdd[n_fit:], forces[n_fit:]),
                val_index=index[n_fit:], source=log.source)
            if n_val:
                validation_rms = rms
    # the plot: the first plot_seconds of the held-out segment (of the fit segment without one),
    # predicted = measured - residual at the final estimate, through the passes' one program
    start = n_fit if n_val else 0
    sl = slice(start, start + min(n - start, max(1, int(plot_seconds * rate / decimate))))
    _, window = accumulate_kept(
        robot, t[sl], q_f[sl], qd[sl], qdd[sl], forces[sl], chunk_size=chunk_size,
        source=log.source, index=index[sl], offsets=offsets,
        residual_theta=(est.prediction_theta if offset_est is None
                        else np.r_[est.theta, offset_est.values]))
    plot = {"times": t[sl], "measured": forces[sl], "predicted": forces[sl] - window["residuals"],
            "held_out": bool(n_val)}
    payload = None
    if payload_inertia:
        from .payload_inertia import identify_payload_inertia

        payload = identify_payload_inertia(
            robot, (q_f[:n_fit], qd[:n_fit], qdd[:n_fit], forces[:n_fit]),
            (q_f[n_fit:], qd[n_fit:], qdd[n_fit:], forces[n_fit:]) if n_val else None,
            source=log.source, payload_radius=payload_radius, progress=progress)
    identified = with_parameters(robot, np.asarray(est.theta, dtype=float)).astype(
        robot.dtype)
    return Identification(
        estimate=est, prior=robot, robot=identified, validation_rms=validation_rms,
        sample_rate=rate, cutoff=cutoff, samples_fit=n_fit, samples_validation=n_val,
        decimate=decimate, plot=plot, source=log.source, mass_prior=mass_prior,
        mass_prior_floor=None if mass_prior is None else mass_prior_floor, pose_check=pose_check,
        payload_inertia=payload, segments=states.segments, offsets=offset_est,
        robust=robust_fit, robust_method=robust,
    )
