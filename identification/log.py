"""Reading and validating motion logs: joint positions and actuator forces over time.

A log has the columns ``t, q1..q6, Q1..Q6`` (SI: s, m, N); extra columns are ignored, and the
optional measured pose ``X, Y, Z, psi, theta, phi`` (m, rad; all six or none) is kept when
present: the estimator does not use it, the pipeline checks the known geometry with it. Formats:
CSV (header row) and Parquet, both read by Apache Arrow (:func:`ttrs_jax.io.read_table_columns`),
and NumPy ``.npz`` (one array per column name). Every problem raises
:class:`ttrs_jax.io.InputError` with a one-line message naming the file, the column and the line
or sample.
"""

from __future__ import annotations

import dataclasses
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ttrs_jax.checks import FORCE_COLUMNS, JOINT_COLUMNS, POSE_COLUMNS
from ttrs_jax.errors import InputError
from ttrs_jax.io import (
    check_times,
    first_sample_line,
    is_parquet,
    npz_load_problem,
    npz_member,
    read_table_columns,
    sample_location,
)
from ttrs_jax.limits import MAX_FORCE, MAX_POSITION

from .rowblocks import map_row_blocks

REQUIRED_COLUMNS = ("t",) + JOINT_COLUMNS + FORCE_COLUMNS

MIN_SAMPLES = 200
"""Fewest samples accepted (the filter's end transients alone take dozens of samples)."""
MAX_RATE_JITTER = 0.01
"""Largest relative deviation of a step from the median step for which a segment is filtered as
uniformly sampled; jittered segments are resampled (:mod:`.segments`)."""
MIN_SAMPLE_RATE = 10.0
"""Lowest accepted sample rate [Hz]: below it a log cannot hold the dynamics of a robot of this
size (a time column in milliseconds gives 1 Hz at a 1 kHz logger)."""
MAX_JOINT_STEP_SPEED = 100.0
"""Largest accepted |q_j(k+1) - q_j(k)| / dt of the raw joints [m/s]: a jump beyond it is a bad
sample (no slider moves at 100 m/s), named by its line before the filter spreads it."""



@dataclasses.dataclass(frozen=True)
class MotionLog:
    """A validated log. times [N] s, joints [N, 6] (q1..q6, m), forces [N, 6] (Q1..Q6, N),
    poses [N, 6] or None (measured X, Y, Z [m], psi, theta, phi [rad]); source names the file,
    first_line is the file line of sample 0 (None: a file without lines, .npz or Parquet)."""

    times: np.ndarray
    joints: np.ndarray
    forces: np.ndarray
    poses: np.ndarray | None
    source: str
    first_line: int | None = 2

    @property
    def sample_rate(self) -> float:
        """Median sample rate [Hz]."""
        return float(1.0 / np.median(np.diff(self.times)))

    def __len__(self) -> int:
        return int(self.times.size)


def check_joint_jumps(log: MotionLog) -> None:
    """Raise :class:`InputError` naming the line and column of the first raw joint sample that
    jumps from its predecessor faster than :data:`MAX_JOINT_STEP_SPEED`."""
    t, q = log.times, log.joints

    def first_jump(lo, hi):  # steps k = lo..hi-1 (gaps: their own step; |dq| > v dt)
        reach = MAX_JOINT_STEP_SPEED * (t[lo + 1:hi + 1] - t[lo:hi])
        dq = np.abs(q[lo + 1:hi + 1] - q[lo:hi])
        jumps = np.flatnonzero(np.any(dq > reach[:, None], axis=1))
        return lo + int(jumps[0]) if jumps.size else None

    jumps = [k for k in map_row_blocks(first_jump, len(t) - 1) if k is not None]
    if jumps:
        k = jumps[0]  # the jump from sample k to sample k + 1
        speed = np.abs(q[k + 1] - q[k]) / (t[k + 1] - t[k])
        j = int(np.argmax(speed))
        where = f"{sample_location(k + 1, log.first_line)}, " if log.first_line is not None else ""
        raise InputError(
            f"{log.source}: {where}sample {k + 1} (t = {log.times[k + 1]:.6g} s), column "
            f"{JOINT_COLUMNS[j]}: jumps from {log.joints[k, j]:.6g} to {log.joints[k + 1, j]:.6g} m "
            f"in one sample ({speed[j]:.3g} m/s, more than {MAX_JOINT_STEP_SPEED:g} m/s): a bad "
            "sample")


_USED_COLUMNS = REQUIRED_COLUMNS + POSE_COLUMNS


def _npz_column(path: Path, name: str, values: np.ndarray) -> np.ndarray:
    """An .npz array as float64 [N]: one-dimensional, real numbers (integer or float)."""
    if not isinstance(values, np.ndarray):  # a member that is not an .npy file: raw bytes
        raise InputError(f"{path}: entry {name} is not a NumPy array")
    if values.ndim != 1:
        raise InputError(f"{path}: array {name} has shape {values.shape}, expected one value "
                         "per sample (a 1-D array)")
    if values.dtype.kind not in "iuf":
        raise InputError(f"{path}: array {name} has dtype {values.dtype}, expected real numbers")
    return values.astype(float)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except EOFError:
        raise InputError(f"{path}: empty file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a log file") from None
    except (OSError, ValueError, zipfile.BadZipFile, zlib.error) as e:
        raise InputError(f"{path}: cannot read as .npz ({npz_load_problem(path, e)})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not an .npz archive but a single .npy array; save the columns "
                         "with numpy.savez(path, t=..., q1=..., ..., Q6=...)")
    columns = {}
    with data:
        for k in data.files:
            if k not in _USED_COLUMNS:
                continue
            values = npz_member(path, data, k, "array")
            columns[k] = _npz_column(path, k, values)
    return columns


def read_columns(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The raw columns of a log file (.csv, .npz or .parquet), as float64 arrays [N]: CSV and
    Parquet through :func:`ttrs_jax.io.read_table_columns` (the required columns and present
    pose columns checked there: named once, finite numbers)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        return _read_npz(path)
    if path.is_dir() and not is_parquet(path):  # a Parquet folder is a data set
        raise InputError(f"{path}: is a folder, expected a log file")
    # Arrow, the careful reader for the exact error (ttrs_jax.io.read_table_columns)
    return read_table_columns(path, REQUIRED_COLUMNS, optional=POSE_COLUMNS)


_LIMITS = ((JOINT_COLUMNS, MAX_POSITION, "m: not a joint position of this robot"),
           (FORCE_COLUMNS, MAX_FORCE, "N: not an actuator force"))
"""(columns, largest |value|, what a larger value is not) of the sane-range checks."""
_COLUMN_LIMITS = {c: limit for cols, limit, _ in _LIMITS for c in cols}


def _finite_and_within_limits(arrays: dict[str, np.ndarray], n: int) -> bool:
    """Whether every column has n values, all finite, joints and forces within their limits (one
    pass in row blocks; the message comes from :func:`_raise_first_bad_value`)."""
    if any(a.size != n for a in arrays.values()):
        return False
    limits = [(a, _COLUMN_LIMITS.get(c, np.finfo(float).max)) for c, a in arrays.items()]

    def clean(lo, hi):  # |nan| <= x and |inf| <= x are False
        return all(bool(np.all(np.abs(a[lo:hi]) <= limit)) for a, limit in limits)

    return all(map_row_blocks(clean, n))


def _raise_first_bad_value(arrays: dict[str, np.ndarray], names: list, n: int, source: str,
                           first_line: int | None) -> None:
    """Raise :class:`InputError` for the first column (in ``names`` order) of another length than
    t or with a NaN/inf, else the first joint or force column beyond its limit."""
    for c in names:
        if arrays[c].size != n:
            raise InputError(f"{source}: column {c} has {arrays[c].size} values, t has {n}")
        bad = np.flatnonzero(~np.isfinite(arrays[c]))
        if bad.size:
            raise InputError(f"{source}: {sample_location(int(bad[0]), first_line)}, column {c}: value is "
                             f"{arrays[c][bad[0]]}")
    for cols, limit, what in _LIMITS:
        for c in cols:
            big = np.flatnonzero(np.abs(arrays[c]) > limit)
            if big.size:
                raise InputError(f"{source}: {sample_location(int(big[0]), first_line)}, column {c}: "
                                 f"{arrays[c][big[0]]:.6g} "
                                 f"is beyond {limit:g} {what}")


def validate_columns(columns: dict[str, np.ndarray], source: str = "log", *,
                     max_jitter: float | None = None, max_gap: float | None = None,
                     first_line: int | None = 2) -> MotionLog:
    """Check a {column: array} table and build a :class:`MotionLog`.

    Errors (one line each): missing column, only some of the pose columns, unequal lengths,
    NaN/inf (naming column and line), a constant force column (a dead or unconnected channel),
    too few samples, time not strictly increasing (duplicated or decreasing), steps below
    1e-9 s, a step more than ``max_jitter`` (relative, default
    :data:`.segments.DEFAULT_MAX_JITTER`) off the median step that is not a gap (a step above
    ``max_gap`` [s], default 3 median steps: :func:`.segments.check_sampling`), a rate below
    :data:`MIN_SAMPLE_RATE` (t in ms?), joints or forces beyond
    :data:`ttrs_jax.limits.MAX_POSITION` / ``MAX_FORCE``. Errors name the file line of a sample
    (``first_line``: that of sample 0, 2 in a CSV file) or, with ``first_line=None`` (.npz,
    Parquet), its 0-based index.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise InputError(f"{source}: missing column(s) {', '.join(missing)}")
    has_pose = all(c in columns for c in POSE_COLUMNS)
    present = [c for c in POSE_COLUMNS if c in columns]
    if present and not has_pose:
        absent = [c for c in POSE_COLUMNS if c not in columns]
        raise InputError(
            f"{source}: pose columns incomplete: has {', '.join(present)} but not "
            f"{', '.join(absent)} (give all of {','.join(POSE_COLUMNS)}, in m and rad, or none)"
        )
    names = list(REQUIRED_COLUMNS) + (list(POSE_COLUMNS) if has_pose else [])
    arrays = {c: np.asarray(columns[c], dtype=float).reshape(-1) for c in names}
    n = arrays["t"].size
    if not _finite_and_within_limits(arrays, n):  # then the first error, column by column:
        _raise_first_bad_value(arrays, names, n, source, first_line)
    t = arrays["t"]
    if n < MIN_SAMPLES:
        raise InputError(f"{source}: log too short: {n} samples, at least {MIN_SAMPLES} needed")
    for c in FORCE_COLUMNS:
        if np.all(arrays[c] == arrays[c][0]):
            raise InputError(f"{source}: column {c} is constant ({arrays[c][0]:g} N in every sample): "
                             "a dead or unconnected force channel; log the actuator forces")
    check_times(source, t, min_samples=MIN_SAMPLES, first_line=first_line)
    steps = np.diff(t)
    median = np.median(steps)
    if 1.0 / median < MIN_SAMPLE_RATE:
        raise InputError(
            f"{source}: sample rate {1.0 / median:.4g} Hz (median step {median:.6g} s) is below "
            f"{MIN_SAMPLE_RATE:g} Hz, too slow for the dynamics of a robot; is the time column t in "
            "milliseconds? It must be in seconds")
    from .segments import DEFAULT_MAX_JITTER, check_sampling

    # jitter up to max_jitter and gaps (steps above max_gap) are accepted (.segments)
    check_sampling(source, t, DEFAULT_MAX_JITTER if max_jitter is None else max_jitter, max_gap,
                   first_line=first_line, median_step=median)

    def stack(cols):  # [n, k] C-contiguous, filled in row blocks
        out = np.empty((n, len(cols)))

        def fill(lo, hi):
            np.stack([arrays[c][lo:hi] for c in cols], axis=1, out=out[lo:hi])

        map_row_blocks(fill, n)
        return out

    return MotionLog(
        times=t,
        joints=stack(JOINT_COLUMNS),
        forces=stack(FORCE_COLUMNS),
        poses=stack(POSE_COLUMNS) if has_pose else None,
        source=source,
        first_line=first_line,
    )


def read_log(path: str | os.PathLike, *, max_jitter: float | None = None,
             max_gap: float | None = None) -> MotionLog:
    """Read and validate a log file (.csv, .npz, .parquet); see :func:`validate_columns`."""
    return validate_columns(read_columns(path), str(path), max_jitter=max_jitter, max_gap=max_gap,
                            first_line=first_sample_line(path))


def write_log_npz(path: str | os.PathLike, log: MotionLog) -> None:
    """Write a log as .npz (one array per column), atomically."""
    from ttrs_jax.io import atomic_output

    cols = {"t": log.times}
    cols.update({c: log.joints[:, j] for j, c in enumerate(JOINT_COLUMNS)})
    cols.update({c: log.forces[:, j] for j, c in enumerate(FORCE_COLUMNS)})
    if log.poses is not None:
        cols.update({c: log.poses[:, j] for j, c in enumerate(POSE_COLUMNS)})
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **cols)
