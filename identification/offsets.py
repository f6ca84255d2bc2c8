"""Constant per-channel force offsets (a load-cell or current-sensor bias) as six extra linear
parameters.

Model: Q_j = Y_j theta + c_j + noise, one offset c_j [N] per actuator channel j. The regressor
gets six columns, column 21 + j equal to 1 in row j and 0 elsewhere (:func:`chunk_regressor`).
The offsets are profiled out exactly: per actuator, the Schur complement of the offset's
diagonal entry (the sample count n_j) in the augmented normal equations,

    G'_j = G_j - s_j s_j^T / n_j,  b'_j = b_j - s_j q_j / n_j,  E'_j = E_j - q_j^2 / n_j,

(s_j = sum Y_j, q_j = sum Q_j) are the normal equations of the mean-removed regressor and forces,
so :func:`.estimate.estimate` on them gives the same theta and covariance as the joint 27-
parameter least squares. Then c_j = (q_j - s_j . theta) / n_j with variance
sigma_j^2 / n_j + s_j^T Cov(theta) s_j / n_j^2 (the mean-removed columns are orthogonal to the
constant, so the two terms do not correlate).

Offset versus Coulomb friction: the friction column is Fc_j tanh(qd_j / v_s), +Fc_j when
actuator j moves forwards and -Fc_j when it moves backwards, whereas the offset is the same
for both. They are told apart when the actuator moves both ways; when it moves only one way the
two columns are collinear, and the base-parameter analysis (:func:`.estimate.base_parameters` on
the 27 columns) names both the Coulomb coefficient and the offset unidentifiable (std inf, the
offset 0 and only their sum known).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.checks import FORCE_COLUMNS
from ttrs_jax.parameters import N_PARAMETERS

from .estimate import base_parameters
from .regressor import ChunkEquations, NormalEquations, accumulate_normal_equations
from .regressor import chunk_regressor as lumped_chunk_regressor

N_OFFSETS = 6
OFFSET_NAMES = tuple(f"offset[{c}]" for c in FORCE_COLUMNS)
"""Names of the six offsets (unit N), in actuator order."""


@jax.jit
def chunk_regressor(robot, positions, velocities, accelerations, forces, mask):
    """One chunk ([C, 6] arrays, mask [C]): (regressor [C, 6, 27], joints [C, 9], bad [C], weights
    [C]) with the 21 lumped columns of :func:`.regressor.chunk_regressor` (whose ``bad`` rule it
    keeps), then the six offsets (column 21 + j is 1 in row j); weights: 1 on the good real
    samples, else 0."""
    base = lumped_chunk_regressor(robot, positions, velocities, accelerations, forces, mask)
    y, joints, bad = base[0], base[1], base[2]
    size = positions.shape[0]
    ones = jnp.broadcast_to(jnp.eye(N_OFFSETS, dtype=positions.dtype), (size, 6, N_OFFSETS))
    w = jnp.where(mask & ~bad, 1.0, 0.0).astype(positions.dtype)
    return jnp.concatenate([y, ones], axis=-1), joints, bad, w


@jax.jit
def chunk_equations(robot, positions, velocities, accelerations, forces, mask) -> ChunkEquations:
    """:class:`.regressor.ChunkEquations` of one chunk with the 27 columns of :func:`chunk_regressor`."""
    y, joints, bad, w = chunk_regressor(robot, positions, velocities, accelerations, forces, mask)
    return ChunkEquations(y, joints, bad, jnp.einsum("c,cjp,cjq->jpq", w, y, y),
                          jnp.einsum("c,cjp,cj->jp", w, y, forces),
                          jnp.einsum("c,cj,cj->j", w, forces, forces))


def accumulate(robot, times, positions, velocities, accelerations, forces, *, chunk_size: int,
               progress: bool = False, failure=None,
               residual_theta=None) -> tuple[NormalEquations, dict]:
    """Normal equations with 27 columns (21 lumped parameters, 6 offsets) of a segment ([N, 6]
    arrays; times [N] unused, for the signature of :func:`.regressor.accumulate`), summed in
    float64 on the host (:func:`.regressor.accumulate_normal_equations`). failure(i): the
    exception raised for the first bad sample i. residual_theta: optional [27] whose residuals
    [N, 6] are returned in the dict. progress: unused (no bar)."""
    del times, progress
    if failure is None:
        def failure(i):
            return RuntimeError(f"bad sample {i}")
    return accumulate_normal_equations(chunk_equations, robot, (positions, velocities, accelerations, forces),
                                       N_PARAMETERS + N_OFFSETS, chunk_size=chunk_size, failure=failure,
                                       residual_theta=residual_theta)


def profile_offsets(normal: NormalEquations, which=None) -> NormalEquations:
    """The 21-parameter normal equations with the offsets ``which`` ([6] bool, default all)
    profiled out (module doc) from the 27-column ones; the others are held at 0."""
    p = N_PARAMETERS
    which = np.ones(6, dtype=bool) if which is None else np.asarray(which, dtype=bool)
    gram = normal.gram[:, :p, :p].copy()
    moment = normal.moment[:, :p].copy()
    energy = normal.energy.copy()
    for j in np.flatnonzero(which):
        n_j = normal.gram[j, p + j, p + j]
        s = normal.gram[j, :p, p + j]
        q = normal.moment[j, p + j]
        gram[j] -= np.outer(s, s) / n_j
        moment[j] -= s * q / n_j
        energy[j] -= q * q / n_j
    return NormalEquations(gram, moment, np.maximum(energy, 0.0), normal.count)


class OffsetEstimate(NamedTuple):
    """values [6] N, std [6] N (inf where unidentifiable), identifiable [6] bool. An offset is
    unidentifiable when its actuator never moves both ways: it is then confounded with the
    Coulomb friction of that actuator, whose coefficient keeps the robot file's value; the
    identified sum is stated as a combination of the estimate, and the offset's value is the
    one that, with the file's Coulomb coefficient, reproduces that sum (so predictions hold)."""

    values: np.ndarray
    std: np.ndarray
    identifiable: np.ndarray

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        return tuple(n for n, ok in zip(OFFSET_NAMES, self.identifiable, strict=True) if not ok)

    def text(self) -> str:
        parts = [f"{n} = {v:.4g} +- {s:.2g} N" if ok else f"{n} unidentifiable (confounded with "
                 f"coulomb[{j + 1}]: actuator {j + 1} moves one way only)"
                 for j, (n, v, s, ok) in enumerate(zip(OFFSET_NAMES, self.values, self.std,
                                                       self.identifiable, strict=True))]
        return "; ".join(parts)


def estimate_with_offsets(normal: NormalEquations, prior_theta, prior_std=None, *,
                          coulomb: bool = True):
    """(:class:`.estimate.Estimate` of the 21 lumped parameters, :class:`OffsetEstimate`) from the
    27-column normal equations (module doc). prior_theta, prior_std: as in
    :func:`.estimate.estimate`. The profiling works for any extra column per actuator (column
    21 + j nonzero in row j only, e.g. the currents of :mod:`.currents`); ``coulomb=False``
    skips the offset-specific naming of confounded Coulomb coefficients."""
    import dataclasses

    from ttrs_jax.parameters import PARAMETER_NAMES

    from .estimate import Combination, estimate

    p = N_PARAMETERS
    prior_theta = np.asarray(prior_theta, dtype=float)
    involved = base_parameters(normal.gram.sum(axis=0)).involved[p:]
    est = estimate(profile_offsets(normal, ~involved), prior_theta, prior_std=prior_std)
    theta = np.asarray(est.theta, dtype=float)
    cov = np.asarray(est.covariance, dtype=float)
    values, std = np.zeros(6), np.full(6, np.inf)
    for j in range(6):
        n_j = normal.gram[j, p + j, p + j]
        s = normal.gram[j, :p, p + j]
        if not involved[j]:
            values[j] = (normal.moment[j, p + j] - s @ theta) / n_j
            std[j] = np.sqrt(est.noise_std[j] ** 2 / n_j + s @ cov @ s / n_j**2)
    bad = np.flatnonzero(involved)
    if bad.size and coulomb:  # Coulomb coefficient k = 9 + j carries the sum: name it, keep the file value
        theta, theta_linear = theta.copy(), np.asarray(est.theta_linear, dtype=float).copy()
        fc_std, cov = est.std.copy(), cov.copy()
        identifiable = est.identifiable.copy()
        combinations = list(est.combinations)
        for j in bad:
            k = 9 + j
            sign = 1.0 if normal.gram[j, k, p + j] >= 0 else -1.0  # mean tanh: direction of motion
            if identifiable[k]:
                combinations.append(Combination(
                    names=(PARAMETER_NAMES[k], OFFSET_NAMES[j]), coefficients=(1.0, sign),
                    value=float(theta[k]), std=float(fc_std[k]), unit="N"))
                values[j] = sign * (theta[k] - prior_theta[k])
            theta[k] = theta_linear[k] = prior_theta[k]
            fc_std[k] = np.inf
            identifiable[k] = False
            cov[k, :] = cov[:, k] = 0.0
        est = dataclasses.replace(
            est, theta=theta, theta_linear=theta_linear, std=fc_std, covariance=cov,
            identifiable=identifiable, combinations=tuple(combinations),
            relative_std=np.where(identifiable, est.relative_std, np.inf))
    return est, OffsetEstimate(values, std, ~involved)


def residual_sum_of_squares(normal: NormalEquations, theta, offsets: OffsetEstimate) -> np.ndarray:
    """Per-actuator RSS [6] of the 27-column normal equations for lumped theta [21] and the
    offsets."""
    return normal.residual_sum_of_squares(np.r_[np.asarray(theta, dtype=float), offsets.values])


def accumulate_kept(robot, times, positions, velocities, accelerations, forces, *, index,
                    offsets: bool, chunk_size: int, progress: bool = False, source: str = "log",
                    residual_theta=None) -> tuple[NormalEquations, dict]:
    """Normal equations of kept samples ([N] times, [N, 6] arrays) whose raw sample numbers are
    ``index`` [N]: 21 columns (:func:`.regressor.accumulate`) or, with ``offsets``, 27
    (:func:`accumulate`). The :class:`WorkspaceError` for a bad sample names its raw number.
    residual_theta: as in :func:`.regressor.accumulate_normal_equations`."""
    import re

    from ttrs_jax.errors import WorkspaceError

    from .regressor import accumulate as lumped_accumulate

    index = np.asarray(index)

    def renumbered(error):
        return WorkspaceError(re.sub(r"sample (\d+)", lambda m: f"sample {index[int(m.group(1))]}",
                                     str(error), count=1))

    def failure(i):  # the 21-column pass on that one sample gives the message and its reason
        try:
            lumped_accumulate(robot, times[i:i + 1], positions[i:i + 1], velocities[i:i + 1],
                              accelerations[i:i + 1], forces[i:i + 1], chunk_size=chunk_size,
                              source=source, index_offset=i)
        except WorkspaceError as e:
            return e
        return WorkspaceError(f"{source}: sample {i}: invalid")

    try:
        if offsets:
            return accumulate(robot, times, positions, velocities, accelerations, forces,
                              chunk_size=chunk_size, progress=progress, failure=failure,
                              residual_theta=residual_theta)
        return lumped_accumulate(robot, times, positions, velocities, accelerations, forces,
                                 chunk_size=chunk_size, progress=progress, source=source,
                                 residual_theta=residual_theta)
    except WorkspaceError as e:
        raise renumbered(e) from None
