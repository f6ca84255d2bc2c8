"""Robust fit against outlier spikes (a bus error, a sensor glitch): Huber M-estimation by
iteratively reweighted least squares, with a sandwich covariance.

Model: per actuator j, residual r_cj = Q_cj - Y_cj theta of sample c, scaled u = r / s_j with the
robust scale s_j = 1.4826 MAD(r_j) (median absolute deviation, the std for Gaussian noise). The
estimate minimises sum rho(u) with Huber's rho (quadratic for |u| <= k, linear beyond;
k = ``HUBER_K`` = 1.345, 95 % efficiency for Gaussian noise). IRLS: each pass over the log
recomputes the regressor chunk by chunk (:func:`.regressor.chunk_regressor`, or the offsets'
27-column one), the residuals of the current theta and the weights w = min(1, k / |u|), and the
next theta is :func:`.estimate.estimate` (or :func:`.offsets.estimate_with_offsets`) of the
weighted normal equations; s_j is updated from each pass's residuals; it stops when theta moves
less than ``TOLERANCE`` std, at most ``MAX_ITERATIONS`` passes.

Covariance (the M-estimator's sandwich, Huber 1981): with psi(u) = clip(u, -k, k),

    A = sum_cj psi'(u_cj) Y_cj Y_cj^T / s_j^2,  B = sum_cj psi(u_cj)^2 Y_cj Y_cj^T / s_j^2,
    Cov = A^-1 B A^-1,

on the base-independent columns of the weighted estimate (and the identifiable offsets). It is
honest whatever the weights: for Gaussian noise without outliers it is about 1.03x the
Cramér-Rao bound (1 / sqrt(0.95), Huber's efficiency).

Detection (``auto``) of a long log needs no pass of its own: a pilot least-squares fit on
``PILOT_CHUNKS`` evenly spaced chunks of the fit samples (:func:`pilot_theta`) gives theta_p,
the least-squares pass returns the residuals at theta_p, and those are tested when their sum
of squares exceeds the least squares' by at most ``PILOT_EXCESS`` on every actuator
(:func:`pilot_close`; the normal equations give both sums exactly); otherwise, and for short
logs, the residuals at the least-squares estimate are computed (:func:`detect`).

Outliers: a sample is listed as an outlier when |u| > T(M) on some channel, with M the number of
residuals tested (samples times 6 channels) and

    T(M) = max(OUTLIER_THRESHOLD, Phi^-1(1 - OUTLIER_FALSE_ALARM / (2 M)))

(:func:`outlier_threshold`; Phi the standard normal CDF): for Gaussian noise the chance that a
clean log shows any outlier is at most ``OUTLIER_FALSE_ALARM`` = 1 %, whatever its length (a
fixed threshold would flag a few clean samples in every long log). The same rule decides
``--robust auto`` (:func:`detect_parts`, M from the fit samples).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.batch import host_chunks, usable_cores
from ttrs_jax.checks import FORCE_COLUMNS
from ttrs_jax.errors import ExcitationError, InputError
from ttrs_jax.parameters import N_PARAMETERS

from .rowblocks import map_row_blocks

HUBER_K = 1.345
OUTLIER_THRESHOLD = 5.0
"""Smallest |residual| / robust scale above which a sample's channel is an outlier."""
OUTLIER_FALSE_ALARM = 0.01
"""Chance that a log of clean Gaussian noise shows an outlier (:func:`outlier_threshold`)."""
SCALE_FLOOR = 1e-6
"""Smallest robust noise scale, as a share of the actuator's RMS force. A noise-free (simulated)
log's residuals are round-off and spline error, whose MAD would spread the Huber weights over
many decades and leave the weighted normal equations singular."""
MAX_ITERATIONS = 20
TOLERANCE = 1e-3
"""IRLS stops when no parameter moves by more than this fraction of its std."""
MAD_TO_STD = 1.4826
METHODS = ("huber", "none", "auto")
PILOT_CHUNKS = 8
"""Evenly spaced chunks of the fit samples whose least squares is the pilot (:func:`pilot_theta`)."""
PILOT_MIN_CHUNKS = 3 * PILOT_CHUNKS
"""Fit samples (in chunks) below which ``auto`` detects on a pass of its own instead."""
PILOT_EXCESS = 1e-2
"""Largest relative excess of the pilot's residual sum of squares over the least squares' on
every actuator for the pilot's residuals to stand in for the least squares' (RMS difference
of the two below 0.1 noise std)."""


class Outlier(NamedTuple):
    """One outlying force sample: line (CSV line, sample + 2), sample (raw 0-based), channel
    (Q1..Q6), residual [N], scaled (residual / robust scale), source (the log's name)."""

    line: int
    sample: int
    channel: str
    residual: float
    scaled: float
    source: str = ""


class Part(NamedTuple):
    """The samples of one log in a robust fit: arrays = (positions, velocities, accelerations,
    forces) [N, 6] (m, m/s, m/s^2, N), index [N] their raw sample numbers, added: a known added
    payload mass [kg] (its forces are those of theta + added e_payload, :mod:`.multilog`),
    source: the log's name."""

    arrays: tuple
    index: np.ndarray
    added: float = 0.0
    source: str = ""


class RobustFit(NamedTuple):
    """method ('huber'), iterations, scale [6] N (robust noise scale per actuator), outliers:
    tuple of :class:`Outlier` on the fit and held-out samples, in sample order; threshold: the
    |residual| / scale above which a sample channel was listed (:func:`outlier_threshold`)."""

    method: str
    iterations: int
    scale: np.ndarray
    outliers: tuple
    threshold: float = OUTLIER_THRESHOLD

    def text(self, limit: int = 20) -> str:
        several = len({o.source for o in self.outliers}) > 1
        shown = ", ".join(f"{o.source + ' ' if several else ''}line {o.line} {o.channel} "
                          f"({o.residual:+.3g} N)" for o in self.outliers[:limit])
        more = f", ... {len(self.outliers) - limit} more" if len(self.outliers) > limit else ""
        return (f"robust fit ({self.method}, {self.iterations} passes, noise scale "
                f"{' '.join(f'{s:.3g}' for s in self.scale)} N): {len(self.outliers)} outlier(s)"
                f"{': ' + shown + more if self.outliers else ''}")


def outlier_threshold(count: int, false_alarm: float = OUTLIER_FALSE_ALARM) -> float:
    """T(M) = max(OUTLIER_THRESHOLD, Phi^-1(1 - false_alarm / (2 M))) for M = ``count`` tested
    residuals (module doc): the two-sided Gaussian level that all M clean residuals stay under
    with probability at least 1 - false_alarm (Bonferroni)."""
    tail = false_alarm / max(int(count), 1)  # P(|u| > T) = erfc(T / sqrt(2)) for one residual
    lo, hi = 0.0, 40.0
    for _ in range(80):  # bisection: erfc is decreasing
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if math.erfc(mid / math.sqrt(2.0)) > tail else (lo, mid)
    return max(OUTLIER_THRESHOLD, hi)


def check_method(method: str) -> str:
    if method not in METHODS:
        raise InputError(f"robust method {method!r} must be one of {', '.join(METHODS)}")
    return method


@functools.partial(jax.jit, static_argnums=0)
def _robust_chunk(chunk_fn, robot, theta, scale, positions, velocities, accelerations, forces,
                  mask):
    """Residuals [C, 6], bad [C], and the weighted, A and B Gram matrices [6, P, P] and weighted
    moment [6, P], energy [6] of one chunk (module doc)."""
    out = chunk_fn(robot, positions, velocities, accelerations, forces, mask)
    y, bad = out[0], out[2]  # regressor [C, 6, P], bad [C] in both chunk functions
    ok = (mask & ~bad).astype(positions.dtype)[:, None]
    r = forces - jnp.einsum("cjp,p->cj", y, theta)
    u = r / scale
    big = jnp.abs(u) > HUBER_K
    w = jnp.where(big, HUBER_K / jnp.where(big, jnp.abs(u), 1.0), 1.0) * ok
    psi = jnp.clip(u, -HUBER_K, HUBER_K) * ok
    dpsi = jnp.where(big, 0.0, 1.0) * ok
    g = lambda a: jnp.einsum("cj,cjp,cjq->jpq", a, y, y)  # noqa: E731
    return (r, bad, g(w), jnp.einsum("cj,cjp,cj->jp", w, y, forces),
            jnp.einsum("cj,cj->j", w, forces * forces), g(dpsi) / scale[:, None, None] ** 2,
            g(psi**2) / scale[:, None, None] ** 2)


@functools.partial(jax.jit, static_argnums=0)
def _residual_chunk(chunk_fn, robot, theta, positions, velocities, accelerations, forces, mask):
    """Residuals [C, 6] of one chunk."""
    out = chunk_fn(robot, positions, velocities, accelerations, forces, mask)
    return forces - jnp.einsum("cjp,p->cj", out[0], theta)


def _residuals(chunk_fn, robot, arrays, theta, chunk_size):
    """Residuals [N, 6] of a segment for theta (one pass, no sums)."""

    n = int(np.shape(arrays[0])[0])
    res = np.empty((n, 6))
    th = jnp.asarray(theta, robot.dtype)
    for start, stop, chunk in host_chunks(arrays, chunk_size, robot.dtype):
        mask = np.arange(chunk_size) < stop - start
        res[start:stop] = np.asarray(_residual_chunk(chunk_fn, robot, th, *chunk, mask),
                                     dtype=float)[: stop - start]
    return res


def _pass(chunk_fn, robot, arrays, theta, scale, chunk_size):
    """One pass over a segment: (residuals [N, 6], weighted NormalEquations, A, B)."""

    from .regressor import NormalEquations

    n = int(np.shape(arrays[0])[0])
    p = theta.size
    dtype = robot.dtype
    res = np.empty((n, 6))
    sums = [np.zeros((6, p, p)), np.zeros((6, p)), np.zeros(6), np.zeros((6, p, p)),
            np.zeros((6, p, p))]
    th, sc = jnp.asarray(theta, dtype), jnp.asarray(scale, dtype)
    for start, stop, chunk in host_chunks(arrays, chunk_size, dtype):
        mask = np.arange(chunk_size) < stop - start
        r, bad, *parts = _robust_chunk(chunk_fn, robot, th, sc, *chunk, mask)
        res[start:stop] = np.asarray(r, dtype=float)[: stop - start]
        for total, part in zip(sums, parts, strict=True):
            total += np.asarray(part, dtype=float)
    normal = NormalEquations(sums[0], sums[1], sums[2], n)
    return res, normal, sums[3].sum(axis=0), sums[4].sum(axis=0)


def robust_scale(residuals: np.ndarray) -> np.ndarray:
    """1.4826 MAD [6] of residuals [N, 6] (at least 1e-12 of the largest)."""

    def mad(j):  # numpy's selection releases the GIL; it reorders the column's own copy
        column = np.array(residuals[:, j])
        np.subtract(column, np.median(column, overwrite_input=True), out=column)
        return np.median(np.abs(column, out=column), overwrite_input=True)

    columns = range(np.shape(residuals)[1])
    with ThreadPoolExecutor(min(len(columns), usable_cores())) as pool:
        s = MAD_TO_STD * np.array(list(pool.map(mad, columns)))
    return np.maximum(s, 1e-12 * max(s.max(), 1e-300))


def _full_theta(est, offsets):
    """The theta whose residuals the passes take: the estimate's prediction (the fitted
    combinations; the file values of unidentifiable parameters would not reproduce them), with
    the offsets after it."""
    if offsets is None:
        return np.asarray(est.prediction_theta, dtype=float)
    return np.r_[est.theta, offsets.values]


def _estimate(normal, prior_theta, prior_std, offsets: bool):
    """(lumped estimate, :class:`.offsets.OffsetEstimate` or None) of normal equations with 27
    columns (``offsets``) or 21."""
    if offsets:
        from .offsets import estimate_with_offsets

        return estimate_with_offsets(normal, prior_theta, prior_std)
    from .estimate import estimate

    return estimate(normal, prior_theta, prior_std=prior_std), None


def _shifted(theta, added):
    """theta with the known added payload mass [kg] on the payload column."""
    if added == 0:
        return theta
    from .multilog import PAYLOAD_COLUMN

    out = np.array(theta, dtype=float)
    out[PAYLOAD_COLUMN] += added
    return out


def outliers_of(residuals, scale, index, source: str = "", threshold: float | None = None) -> list:
    """:class:`Outlier` for each |residual| > threshold scale (residuals [N, 6] of the samples
    whose raw numbers are index [N]; threshold default :func:`outlier_threshold` of the 6 N
    residuals)."""
    if threshold is None:
        threshold = outlier_threshold(np.size(residuals))

    def found(lo, hi):  # (rows, columns) of the outliers among rows lo..hi-1
        rows, cols = np.nonzero(np.abs(residuals[lo:hi] / scale) > threshold)
        return lo + rows, cols

    hits = [(i, j) for rows, cols in map_row_blocks(found, len(residuals))
            for i, j in zip(rows.tolist(), cols.tolist(), strict=True)]
    return [Outlier(int(index[i]) + 2, int(index[i]), FORCE_COLUMNS[j], float(residuals[i, j]),
                    float(residuals[i, j] / scale[j]), source) for i, j in hits]


def _chunk_fn(offsets):
    from .offsets import chunk_regressor as offsets_chunk
    from .regressor import chunk_regressor

    return chunk_regressor if offsets is None else offsets_chunk


def _all_residuals(chunk_fn, robot, parts, theta, chunk_size):
    """Residuals [N, 6] of every part (theta shifted by each part's added payload), stacked."""
    return [_residuals(chunk_fn, robot, p.arrays, _shifted(theta, p.added), chunk_size)
            for p in parts]


def detect_parts(parts, robot, est, offsets, *, chunk_size) -> bool:
    """Whether the ordinary estimate leaves an outlier (|r| > :func:`outlier_threshold` of all
    the parts' residuals, in robust scales) in some part (:class:`Part`; one robust scale per
    actuator over all of them)."""
    res = _all_residuals(_chunk_fn(offsets), robot, parts, _full_theta(est, offsets), chunk_size)
    scale = robust_scale(np.concatenate(res))
    threshold = outlier_threshold(sum(r.size for r in res))
    return any(outliers_of(r, scale, p.index, threshold=threshold)
               for r, p in zip(res, parts, strict=True))


def detect_residuals(residuals, index) -> bool:
    """Whether residuals [N, 6] of the samples numbered index [N] show an outlier (|r| >
    :func:`outlier_threshold` of the 6 N residuals, in robust scales)."""
    return bool(outliers_of(residuals, robust_scale(residuals), index))


def pilot_theta(fit_arrays, robot, prior_theta, *, offsets: bool, prior_std=None,
                chunk_size: int):
    """Least-squares theta [21] (with ``offsets``: [27], the lumped then the offsets) of
    ``PILOT_CHUNKS`` evenly spaced chunks of ``chunk_size`` fit samples (positions, velocities,
    accelerations, forces [N, 6]); None when there are fewer than ``PILOT_MIN_CHUNKS`` chunks of
    samples or the pilot fails (a bad sample, which the least-squares pass then names; too
    little excitation)."""
    from ttrs_jax.errors import WorkspaceError

    from .offsets import accumulate_kept

    n = int(np.shape(fit_arrays[0])[0])
    if n < PILOT_MIN_CHUNKS * chunk_size:
        return None
    starts = np.round(np.linspace(0, n - chunk_size, PILOT_CHUNKS)).astype(int)
    arrays = [np.concatenate([np.asarray(a[s:s + chunk_size]) for s in starts]) for a in fit_arrays]
    size = len(arrays[0])
    try:
        normal, _ = accumulate_kept(robot, np.zeros(size), *arrays, index=np.arange(size),
                                    offsets=offsets, chunk_size=chunk_size)
        return _full_theta(*_estimate(normal, prior_theta, prior_std, offsets))
    except (WorkspaceError, ExcitationError, RuntimeError, np.linalg.LinAlgError):
        return None


def pilot_close(normal, pilot, est, offsets) -> bool:
    """Whether the pilot theta's residual sum of squares exceeds that of the estimate ``est``
    (and ``offsets``) by at most ``PILOT_EXCESS`` on every actuator (normal: the fit's
    :class:`.regressor.NormalEquations`, 21 or 27 columns as the pilot)."""
    rss = normal.residual_sum_of_squares(_full_theta(est, offsets))
    excess = normal.residual_sum_of_squares(pilot) - rss
    return bool(np.all(excess <= PILOT_EXCESS * np.maximum(rss, 0.0)))


def detect(fit_arrays, robot, est, offsets, *, chunk_size, index) -> bool:
    """Whether the ordinary estimate leaves an outlier (:func:`detect_parts`)."""
    return detect_parts([Part(fit_arrays, index)], robot, est, offsets, chunk_size=chunk_size)


def huber_fit(fit_arrays, robot, prior_theta, est, offsets, *, prior_std=None, chunk_size,
              index, val_arrays=None, val_index=None, source: str = ""):
    """IRLS from the ordinary estimate ``est`` (and ``offsets``, an OffsetEstimate or None) on
    the fit samples ``fit_arrays`` (positions, velocities, accelerations, forces [N, 6]; raw
    sample numbers ``index`` [N]). Returns (estimate, offsets, :class:`RobustFit`,
    validation_rms [6]: RMS on ``val_arrays`` without its outliers, nan without them)."""
    val = ([Part(val_arrays, val_index, 0.0, source)]
           if val_arrays is not None and np.shape(val_arrays[0])[0] else [])
    return huber_fit_parts([Part(fit_arrays, index, 0.0, source)], robot, prior_theta, est,
                           offsets, prior_std=prior_std, chunk_size=chunk_size, val_parts=val)


def _singular_weighted_system(parts, error: Exception) -> ExcitationError:
    sources = ", ".join(dict.fromkeys(p.source for p in parts if p.source))
    return ExcitationError(f"{sources + ': ' if sources else ''}the robust (Huber) fit's weighted "
                           f"normal equations are singular ({' '.join(str(error).split())}); use "
                           "--robust none")


def huber_fit_parts(parts, robot, prior_theta, est, offsets, *, prior_std=None, chunk_size,
                    val_parts=()):
    """:func:`huber_fit` on several logs' samples (:class:`Part` each; the fit of
    :mod:`.multilog`): the residuals of each part are those of theta shifted by its known added
    payload, the weighted normal equations are shifted the same way
    (:func:`.multilog.shift_known`, exact for any weights) and summed; one robust scale per
    actuator over all parts (the same noise in every log); A and B of the sandwich are sums over
    the parts. Outliers are listed with their log's name; validation_rms [6] over all
    ``val_parts`` without their outliers (nan without them)."""
    from .multilog import PAYLOAD_COLUMN, add, shift_known

    use_offsets = offsets is not None
    chunk_fn = _chunk_fn(offsets)
    theta = _full_theta(est, offsets)
    res = _all_residuals(chunk_fn, robot, parts, theta, chunk_size)
    squares = sum(np.einsum("ij,ij->j", *[np.asarray(p.arrays[3], dtype=float)] * 2) for p in parts)
    floor = SCALE_FLOOR * np.sqrt(squares / max(sum(len(p.index) for p in parts), 1))

    def scale_of(res):
        return np.maximum(robust_scale(np.concatenate(res)), floor)

    def passes(theta, scale):
        out = [_pass(chunk_fn, robot, p.arrays, _shifted(theta, p.added), scale, chunk_size)
               for p in parts]
        normal = add(shift_known(o[1], PAYLOAD_COLUMN, p.added)
                     for o, p in zip(out, parts, strict=True))
        return normal, sum(o[2] for o in out), sum(o[3] for o in out)

    iterations = 0
    for iterations in range(1, MAX_ITERATIONS + 1):  # noqa: B007
        scale = scale_of(res)
        normal, _, _ = passes(theta, scale)
        try:
            est, offsets = _estimate(normal, prior_theta, prior_std, use_offsets)
        except np.linalg.LinAlgError as e:  # scipy's is a subclass
            raise _singular_weighted_system(parts, e) from None
        new = _full_theta(est, offsets)
        std = np.r_[est.std, offsets.std] if use_offsets else est.std
        moved = np.abs(new - theta) / np.where(np.isfinite(std) & (std > 0), std, np.inf)
        theta = new
        res = _all_residuals(chunk_fn, robot, parts, theta, chunk_size)
        if np.max(moved) < TOLERANCE:
            break
    scale = scale_of(res)
    _, a, b = passes(theta, scale)
    # sandwich on the base-independent lumped columns and the identifiable offsets
    cols = list(est.base.independent)
    if use_offsets:
        cols += [N_PARAMETERS + j for j in np.flatnonzero(offsets.identifiable)]
    cols = np.asarray(cols)
    try:
        a_inv = np.linalg.inv(a[np.ix_(cols, cols)])
    except np.linalg.LinAlgError as e:  # every weight of some column's samples is 0
        raise _singular_weighted_system(parts, e) from None
    cov_c = a_inv @ b[np.ix_(cols, cols)] @ a_inv
    p = theta.size
    cov = np.zeros((p, p))
    cov[np.ix_(cols, cols)] = 0.5 * (cov_c + cov_c.T)
    std_all = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ident = est.identifiable
    std = np.where(ident, std_all[:N_PARAMETERS], np.inf)
    lumped_cov = np.where(np.outer(ident, ident), cov[:N_PARAMETERS, :N_PARAMETERS], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(ident, 100.0 * std / np.abs(est.theta), np.inf)
    est = dataclasses.replace(est, std=std, covariance=lumped_cov, noise_std=scale,
                              relative_std=np.where(np.isnan(rel), np.inf, rel))
    if use_offsets:
        offsets = offsets._replace(std=np.where(offsets.identifiable, std_all[N_PARAMETERS:],
                                                np.inf))
    tested = 6 * sum(int(np.shape(p.arrays[0])[0]) for p in list(parts) + list(val_parts))
    threshold = outlier_threshold(tested)
    found = [o for r, part in zip(res, parts, strict=True)
             for o in outliers_of(r, scale, part.index, part.source, threshold)]
    validation_rms = np.full(6, np.nan)
    squares, counts = np.zeros(6), np.zeros(6)
    for part in val_parts:
        if not np.shape(part.arrays[0])[0]:
            continue
        vres = _residuals(chunk_fn, robot, part.arrays, _shifted(theta, part.added), chunk_size)
        found += outliers_of(vres, scale, part.index, part.source, threshold)
        good = np.abs(vres / scale) <= threshold
        squares += np.sum(np.where(good, vres, 0.0) ** 2, axis=0)
        counts += good.sum(axis=0)
    if counts.any():
        validation_rms = np.sqrt(squares / np.maximum(counts, 1))
    order = {p.source: k for k, p in enumerate(list(parts) + list(val_parts))}
    found.sort(key=lambda o: (order.get(o.source, 0), o.sample, o.channel))
    return est, offsets, RobustFit("huber", iterations, scale, tuple(found), threshold), validation_rms
