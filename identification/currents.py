"""Logs of motor currents instead of forces: Q_j = k_j i_j with known force constants.

Many drives log the motor current i_j [A] rather than the actuator force. With the force
constant k_j [N/A] of each linear actuator (from the drive's data sheet, or a calibration),
the forces are Q_j = k_j i_j, and the log is then identified as a force log. The columns are
``t, q1..q6, i1..i6`` (s, m, A); a log that also has Q1..Q6 gets them replaced.

The force noise is k_j times the current noise, and a constant that is off by a factor scales
every estimate of that actuator's row (masses are shared between rows, so they come out as a
weighted compromise): the constants must be known to better than the accuracy wanted.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ttrs_jax.batch import host_chunks
from ttrs_jax.checks import FORCE_COLUMNS, JOINT_COLUMNS
from ttrs_jax.errors import InputError
from ttrs_jax.io import first_sample_line

from .log import MotionLog, validate_columns

CURRENT_COLUMNS = tuple(f"i{j}" for j in range(1, 7))
"""Motor current columns [A], in actuator order."""

MISSING_CONSTANTS = (
    "current columns i1..i6 without torque constants and no known payload: give the force "
    "constants (--torque-constants K1 .. K6 in N/A, or [actuators] torque_constants = [k1, ..., "
    "k6] in the robot file), or a second log with a known added payload (--payload-added) to "
    "identify them with the masses")
"""The one-line error (after the log's name) for current logs the constants are unknown for."""


class ForceConstants(NamedTuple):
    """The force constants Q_j = k_j i_j of a current log: values [6] N/A, std [6] N/A (0 where
    they were given, not identified), origin (a few words: where they came from), nominal [6]
    N/A or None (the robot file's constants, when the values were identified instead)."""

    values: np.ndarray
    std: np.ndarray
    origin: str
    nominal: np.ndarray | None = None

    @property
    def identified(self) -> bool:
        return bool(np.any(self.std > 0))

    @property
    def ratio(self) -> np.ndarray | None:
        """values / nominal [6] (None without nominal constants)."""
        return None if self.nominal is None else self.values / self.nominal

    @property
    def scale(self) -> float:
        """Geometric mean of ``ratio`` (the common scale of the identified constants relative to
        the nominal ones; nan without nominal constants)."""
        r = self.ratio
        return float("nan") if r is None else float(np.exp(np.mean(np.log(r))))

    def text(self) -> str:
        if self.identified:
            parts = [f"K{j + 1} = {v:.5g} +- {s:.2g}"
                     for j, (v, s) in enumerate(zip(self.values, self.std, strict=True))]
        else:
            parts = [f"K{j + 1} = {v:.5g}" for j, v in enumerate(self.values)]
        out = f"force constants [N/A] ({self.origin}): " + "; ".join(parts)
        if self.nominal is not None:
            out += (f"; ratio to the robot file's {' '.join(f'{r:.4g}' for r in self.ratio)} "
                    f"(common scale {self.scale:.4g})")
        return out


def known_constants(values, origin: str) -> ForceConstants:
    """A :class:`ForceConstants` record of given (not identified) constants [6] N/A."""
    values = check_torque_constants(values)
    return ForceConstants(values, np.zeros(6), origin)


def check_torque_constants(torque_constants, source: str = "log") -> np.ndarray:
    """The six force constants [N/A] as an array; :class:`InputError` unless six finite values
    > 0 are given (None: the constants are missing)."""
    if torque_constants is None:
        raise InputError(f"{source}: {MISSING_CONSTANTS}")
    k = np.asarray(torque_constants, dtype=float).reshape(-1)
    if k.size != 6 or not np.all(np.isfinite(k) & (k > 0)):
        raise InputError(f"{source}: torque constants must be six finite values > 0 in N/A "
                         f"(one per actuator), got {k.tolist()}")
    return k


def forces_from_currents(columns: dict, torque_constants, source: str = "log") -> dict:
    """A copy of a {column: array} table with Q_j = k_j i_j [N] from the currents i1..i6 [A]."""
    k = check_torque_constants(torque_constants, source)
    missing = [c for c in CURRENT_COLUMNS if c not in columns]
    if missing:
        raise InputError(f"{source}: missing current column(s) {', '.join(missing)} (a current "
                         "log has the columns t, q1..q6, i1..i6 in s, m, A)")
    out = dict(columns)
    for j, (c, q) in enumerate(zip(CURRENT_COLUMNS, FORCE_COLUMNS, strict=True)):
        out[q] = k[j] * np.asarray(columns[c], dtype=float)
    return out


def read_current_log(path: str | os.PathLike, torque_constants, *, max_jitter=None,
                     max_gap=None, unknown: bool = False) -> MotionLog:
    """Read a current log (.csv with a header row, or .npz with one array per column), convert
    the currents to forces and validate it as :func:`.log.validate_columns` does. ``unknown``:
    the constants are to be identified; the log's ``forces`` are then the currents [A]."""
    source = str(path)
    k = check_torque_constants(np.ones(6) if unknown else torque_constants, source)
    path = Path(path)
    wanted = ("t",) + JOINT_COLUMNS + CURRENT_COLUMNS
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                columns = {c: np.asarray(data[c], dtype=float) for c in wanted if c in data.files}
        except FileNotFoundError:
            raise InputError(f"{source}: no such file") from None
        except (OSError, ValueError, TypeError, AttributeError) as e:
            raise InputError(f"{source}: cannot read as .npz ({' '.join(str(e).split())})") from None
    else:
        from ttrs_jax.io import read_csv_columns

        columns = read_csv_columns(path, ("t",) + JOINT_COLUMNS)
    columns = forces_from_currents(columns, k, source)
    return validate_columns(columns, source, max_jitter=max_jitter, max_gap=max_gap,
                            first_line=first_sample_line(path))


# Force constants identified jointly with the masses (several logs, some with a known added
# payload): k_j i_j = Y_j theta + K_j, K the known forces of the added payload (dm y_payload for a
# point mass at o, or :func:`.known_payload.known_payload_forces`), i.e. Y_j theta - k_j i_j =
# -K_j. Linear start: the six constants as six more linear parameters (column 21 + j is -i_j in
# row j), profiled out per actuator like the offsets (:func:`.offsets.estimate_with_offsets`).
# The scale of theta and k is fixed only by the known term (with K = 0 the equations are
# homogeneous), and the current noise in the column -i_j biases that scale towards 0, so the
# start is refined by maximum likelihood in current space (:func:`fit_force_constants`).


def accumulate_currents(robot, arrays, index, payload_added: float, *, chunk_size: int,
                        source: str = "log", known=None):
    """27-column normal equations (21 lumped parameters, 6 force constants) of one log's kept
    samples: arrays = (positions, velocities, accelerations, currents) [N, 6] (currents in the
    forces slot, A), raw sample numbers index [N]; target -K [N, 6], the known forces K of the
    added payload: ``known`` [N, 6] (N) or, without it, payload_added y_payload (a point mass
    [kg] at o). Its moment and energy thus hold -Y^T K, sum i_j K_j and sum K_j^2, which
    :func:`fit_force_constants` uses."""
    from ttrs_jax.parameters import N_PARAMETERS, PARAMETER_NAMES

    from .offsets import chunk_regressor
    from .regressor import NormalEquations

    k_p = PARAMETER_NAMES.index("payload")
    p = N_PARAMETERS + 6
    gram, moment, energy = np.zeros((6, p, p)), np.zeros((6, p)), np.zeros(6)
    n = int(np.shape(arrays[0])[0])
    extra = () if known is None else (np.asarray(known, dtype=float),)
    for start, stop, chunk in host_chunks(tuple(arrays) + extra, chunk_size, robot.dtype):
        mask = np.arange(chunk_size) < stop - start
        y, _, bad, w = chunk_regressor(robot, *chunk[:4], mask)
        bad = np.asarray(bad)
        if bad.any():
            from ttrs_jax.errors import WorkspaceError

            i = start + int(np.argmax(bad))
            raise WorkspaceError(f"{source}: sample {index[i]}: forward kinematics did not converge "
                                 "or the configuration is invalid")
        y = np.asarray(y, dtype=float).copy()
        currents = np.asarray(chunk[3], dtype=float)
        target = (-payload_added * y[:, :, k_p] if known is None
                  else -np.asarray(chunk[4], dtype=float))
        y[:, :, N_PARAMETERS:] *= -currents[:, :, None]  # the ones of the offsets become -i_j
        w = np.asarray(w, dtype=float)
        gram += np.einsum("c,cjp,cjq->jpq", w, y, y)
        moment += np.einsum("c,cjp,cj->jp", w, y, target)
        energy += np.einsum("c,cj,cj->j", w, target, target)
    return NormalEquations(gram, moment, energy, n)


def check_scale_fixed(payload_added, source: str = "logs") -> None:
    """:class:`InputError` unless some log has a known added payload (else the force constants
    and the masses are determined only up to one common scale)."""
    if not scale_fixed(payload_added):
        raise InputError(f"{source}: {MISSING_CONSTANTS} (without them the constants and the "
                         "masses are determined only up to one common scale)")


def scale_fixed(payload_added) -> bool:
    """Whether some log has a known added payload (nonzero), which fixes the common scale of
    jointly identified force constants and masses."""
    return payload_added is not None and bool(np.any(np.asarray(payload_added, dtype=float) != 0))


def fit_force_constants(normals, est, k_start, *, iterations: int = 30):
    """Maximum-likelihood force constants and parameters from per-log 27-column current normal
    equations (:func:`accumulate_currents`, one per log, each with its known term K), started
    from the linear estimate (``est``, ``k_start``: biased towards a smaller common scale, the
    current noise being in the column -i_j).

    Residuals in current space, r_j = i_j - phi_j (Y_j theta + K_j), phi_j = 1 / k_j, so the
    noise is in the data only; Gauss-Newton on the identifiable parameters of ``est`` and the
    six phi_j, with the sums G_j = sum Y_j^T Y_j, b_j = sum Y_j i_j, E_j = sum i_j^2,
    c_j = sum Y_j K_j, f_j = sum i_j K_j, D_j = sum K_j^2 of every log:

        RSS_j = E_j - 2 phi_j (b_j . theta + f_j) + phi_j^2 (theta^T G_j theta + 2 c_j . theta + D_j).

    Returns (theta [21], covariance [21, 21] (zero where not identifiable), k [6], k_std [6],
    noise_std [6] in N (k_j sigma_i,j), rss_of(normal) -> [6] N^2 for held-out normal
    equations)."""
    from ttrs_jax.parameters import N_PARAMETERS

    p = N_PARAMETERS
    free = np.flatnonzero(est.identifiable)
    nf = free.size

    def parts(normal):
        g = normal.gram[:, :p, :p]
        b = -np.stack([normal.gram[j, :p, p + j] for j in range(6)])
        e = np.array([normal.gram[j, p + j, p + j] for j in range(6)])
        c = -normal.moment[:, :p]
        f = np.array([normal.moment[j, p + j] for j in range(6)])
        return g, b, e, c, f, normal.energy

    logs = [parts(n) for n in normals]
    theta = np.asarray(est.theta, dtype=float).copy()
    phi = 1.0 / np.asarray(k_start, dtype=float)
    count = sum(n.count for n in normals)

    def rss_part(part, theta, phi):
        g, b, e, c, f, d = part
        model = np.einsum("jp,p->j", g @ theta, theta) + 2 * c @ theta + d  # sum (Y theta + K)^2
        return e - 2 * phi * (b @ theta + f) + phi**2 * model

    def rss(theta, phi):
        return np.maximum(sum(rss_part(part, theta, phi) for part in logs), 0.0)

    sigma2 = rss(theta, phi) / count
    for _ in range(iterations):
        h = np.zeros((nf + 6, nf + 6))
        grad = np.zeros(nf + 6)
        for g, b, _, c, f, d in logs:
            for j in range(6):
                w = 1.0 / sigma2[j]
                gt = g[j] @ theta + c[j]  # sum Y_j^T (Y_j theta + K_j)
                tgt = theta @ g[j] @ theta + 2 * c[j] @ theta + d[j]  # sum (Y_j theta + K_j)^2
                h[:nf, :nf] += 2 * w * phi[j] ** 2 * g[j][np.ix_(free, free)]
                h[:nf, nf + j] += 2 * w * phi[j] * gt[free]
                h[nf + j, nf + j] += 2 * w * tgt
                grad[:nf] += w * (-2 * phi[j] * b[j][free] + 2 * phi[j] ** 2 * gt[free])
                grad[nf + j] += w * (-2 * (b[j] @ theta + f[j]) + 2 * phi[j] * tgt)
        h[nf:, :nf] = h[:nf, nf:].T
        s = 1.0 / np.sqrt(np.diag(h))
        step = -s * np.linalg.solve(h * np.outer(s, s), s * grad)
        theta[free] += step[:nf]
        phi += step[nf:]
        sigma2 = rss(theta, phi) / max(count - (nf + 6) / 6.0, 1.0)
        if np.all(np.abs(step) * np.sqrt(np.diag(h)) < 1e-6):
            break
    s = 1.0 / np.sqrt(np.diag(h))
    cov_all = 2.0 * np.linalg.inv(h * np.outer(s, s)) * np.outer(s, s)
    cov = np.zeros((p, p))
    cov[np.ix_(free, free)] = cov_all[:nf, :nf]
    k = 1.0 / phi
    k_std = np.sqrt(np.diag(cov_all)[nf:]) / phi**2
    sigma_i = np.sqrt(sigma2)

    def rss_of(normal):
        return k**2 * np.maximum(rss_part(parts(normal), theta, phi), 0.0)

    return theta, cov, k, k_std, k * sigma_i, rss_of
