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

import numpy as np

from ttrs_jax.checks import FORCE_COLUMNS, JOINT_COLUMNS
from ttrs_jax.errors import InputError

from .log import MotionLog, validate_columns

CURRENT_COLUMNS = tuple(f"i{j}" for j in range(1, 7))
"""Motor current columns [A], in actuator order."""


def check_torque_constants(torque_constants, source: str = "log") -> np.ndarray:
    """The six force constants [N/A] as an array; :class:`InputError` unless six finite values
    > 0 are given (None: the constants are missing)."""
    if torque_constants is None:
        raise InputError(
            f"{source}: current columns i1..i6 need the force constants of the six actuators "
            "(--torque-constants K1 .. K6 in N/A); identifying them from the log is not available")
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
                     max_gap=None) -> MotionLog:
    """Read a current log (.csv with a header row, or .npz with one array per column), convert
    the currents to forces and validate it as :func:`.log.validate_columns` does."""
    source = str(path)
    k = check_torque_constants(torque_constants, source)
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
    return validate_columns(columns, source, max_jitter=max_jitter, max_gap=max_gap)
