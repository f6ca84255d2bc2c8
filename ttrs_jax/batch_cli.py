"""``ttrs batch``: per-trajectory metrics of many trajectories stored in an .npz file.

Input keys of TRAJ.npz (``numpy.savez``; SI units, poses X, Y, Z [m], psi, theta, phi [rad]):

  poses       [n_traj, n_samples, 6] (or [n_samples, 6] for one trajectory), required.
  t           [n_samples] shared times, or [n_traj, n_samples] per trajectory [s]; strictly
              increasing. Required unless both derivatives are given.
  pose_dots   same shape as poses, optional: first time derivatives.
  pose_ddots  same shape as poses, optional: second time derivatives.

A missing derivative is computed from ``t`` by a not-a-knot cubic spline through the samples (as
``ttrs simulate``; needs n_samples >= 4), a few trajectories at a time. Output: a CSV with one row
per trajectory (columns of :func:`ttrs_jax.trajectory_metrics.metrics_columns`), written
atomically, and a summary of the worst trajectories on stdout. Bad input: one-line error, exit 1,
no output file.
"""

from __future__ import annotations

import sys
import zipfile
import zlib

import numpy as np

from .checks import add_robot_option, robot_from_args
from .errors import InputError, WorkspaceError
from .io import check_times, npz_load_problem, npz_member
from .limits import MAX_ACCELERATION, MAX_POSITION, MAX_SPEED

_KEYS = ("t", "poses", "pose_dots", "pose_ddots")
_LIMITS = {"poses": MAX_POSITION, "pose_dots": MAX_SPEED, "pose_ddots": MAX_ACCELERATION}


class _SplineDerivative:
    """Lazy [n_traj, n_samples, 6] array of spline derivatives: slices are computed on demand,
    so :func:`ttrs_jax.batch.map_chunked` streams them chunk by chunk."""

    def __init__(self, path, t, poses, order: int):
        self.path, self.t, self.poses, self.order = path, t, poses, order
        self.shape = poses.shape
        self.dtype = np.dtype(np.float64)

    def __getitem__(self, index):
        from .cli import spline_derivative
        from .limits import MAX_ACCELERATION, MAX_SPEED

        if not isinstance(index, slice):
            raise TypeError("only slices")
        poses = np.asarray(self.poses[index], dtype=float)
        first = index.indices(self.shape[0])[0]
        if self.t.ndim == 1:
            values = spline_derivative(self.path, self.t, poses, self.order)
        else:
            values = np.stack([spline_derivative(self.path, tt, p, self.order,
                                                 f" (trajectory {first + k})")
                               for k, (tt, p) in enumerate(zip(self.t[index], poses, strict=True))])
        limit = MAX_SPEED if self.order == 1 else MAX_ACCELERATION
        _check_magnitude(self.path, f"spline derivative {self.order} of poses", values, limit,
                         first, "(time steps too small, or poses jumping?)")
        return values


def _check_magnitude(path, key, values, limit, first=0, hint="") -> None:
    """InputError naming trajectory, sample and component of the first |value| > ``limit`` in
    ``values`` [n_traj, n_samples, 6] (``first``: the index of its first trajectory)."""
    with np.errstate(invalid="ignore"):
        bad = np.argwhere(~(np.abs(values) <= limit))
    if bad.size:
        i, k, c = bad[0]
        raise InputError(f"{path}: {key} at trajectory {first + i}, sample {k}, component {c} is "
                         f"{values[i, k, c]:.6g}, beyond {limit:g} (SI units): no robot moves like "
                         f"that {hint}".rstrip())


def load_trajectories(path):
    """(t or None, poses, pose_dots, pose_ddots) from an .npz file, validated (see module doc).

    Derivatives not in the file are lazy spline arrays. Raises :class:`InputError`.
    """
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected an .npz file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise InputError(f"{path}: not a readable .npz file ({npz_load_problem(path, e)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not an .npz archive (a single .npy array?)")
    with archive:
        unknown = sorted(set(archive.files) - set(_KEYS))
        if unknown:
            raise InputError(f"{path}: unknown key(s) {', '.join(unknown)} (expected {', '.join(_KEYS)})")
        if "poses" not in archive.files:
            raise InputError(f"{path}: missing key 'poses'")
        data = {}
        for k in archive.files:
            data[k] = npz_member(path, archive, k, "key")
    for key, a in data.items():
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise InputError(f"{path}: {key} must be a real numeric array, got dtype {a.dtype}")
        data[key] = a.astype(np.float64, copy=False)
    poses = data["poses"]
    if poses.ndim == 2:
        data = {k: (v if k == "t" else v[None]) for k, v in data.items()}  # t: (n,) or (1, n)
        poses = data["poses"]
    if poses.ndim != 3 or poses.shape[2] != 6 or 0 in poses.shape:
        raise InputError(f"{path}: poses must have shape (n_traj, n_samples, 6), got {data['poses'].shape}")
    n_traj, n_samples, _ = poses.shape
    for key in ("pose_dots", "pose_ddots"):
        if key in data and data[key].shape != poses.shape:
            raise InputError(f"{path}: {key} has shape {data[key].shape}, poses {poses.shape}")
    for key in ("poses", "pose_dots", "pose_ddots"):
        if key in data:
            bad = np.argwhere(~np.isfinite(data[key]))
            if bad.size:
                i, s, c = bad[0]
                raise InputError(f"{path}: {key} not finite at trajectory {i}, sample {s}, component {c}")
            _check_magnitude(path, key, data[key], _LIMITS[key])
    t = data.get("t")
    needs_t = "pose_dots" not in data or "pose_ddots" not in data
    if t is None and needs_t:
        raise InputError(f"{path}: key 't' is required when pose_dots or pose_ddots is absent")
    if t is not None:
        if t.shape not in ((n_samples,), (n_traj, n_samples)):
            raise InputError(
                f"{path}: t must have shape ({n_samples},) or ({n_traj}, {n_samples}), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError(f"{path}: t has non-finite values")
        rows = t[None] if t.ndim == 1 else t
        for i, row in enumerate(rows):
            try:
                check_times(path, row, min_samples=4 if needs_t else 1, first_line=None)
            except InputError as e:
                where = "" if t.ndim == 1 else f" (trajectory {i})"
                raise InputError(f"{e}{where}") from None
    pose_dots = data.get("pose_dots", None)
    pose_ddots = data.get("pose_ddots", None)
    if pose_dots is None:
        pose_dots = _SplineDerivative(path, t, poses, 1)
    if pose_ddots is None:
        pose_ddots = _SplineDerivative(path, t, poses, 2)
    return t, poses, pose_dots, pose_ddots


def _progress_bar(total: int):
    """A tqdm bar on a TTY (stderr), else a no-op; returns (update, close)."""
    try:
        from tqdm import tqdm
    except ImportError:  # optional
        return (lambda n: None), (lambda: None)
    bar = tqdm(total=total, unit="traj", disable=not sys.stderr.isatty(), leave=False)
    return bar.update, bar.close


def summarize(metrics, worst: int = 5) -> str:
    """Text summary: counts, and the trajectories with the largest peak force and the smallest
    singularity margin."""
    n = metrics.all_valid.shape[0]
    n_valid = int(np.sum(metrics.all_valid))
    peak = np.max(metrics.peak_force, axis=1)
    lines = [f"{n} trajectories, {n_valid} valid in every sample, {n - n_valid} with invalid samples"]
    lines.append("worst peak |Q| (over Q1..Q6):")
    lines.append("  trajectory   peak |Q| [N]  actuator  peak power [W]  margin  valid")
    for i in np.argsort(-peak, kind="stable")[:worst]:
        j = int(np.argmax(metrics.peak_force[i]))
        lines.append(f"  {i:>10d}  {peak[i]:>13.4f}  Q{j + 1:<7d}  {np.max(metrics.peak_power[i]):>14.4f}"
                     f"  {metrics.singularity_margin[i]:6.4f}  {'yes' if metrics.all_valid[i] else 'no'}")
    lines.append("smallest singularity margin (min of conditioning and rod sines):")
    lines.append("  trajectory   margin  min cond  min sin u  first invalid sample")
    for i in np.argsort(metrics.singularity_margin, kind="stable")[:worst]:
        first = metrics.first_invalid[i]
        lines.append(f"  {i:>10d}  {metrics.singularity_margin[i]:7.4f}  {metrics.min_conditioning[i]:8.4f}"
                     f"  {metrics.min_rod_sine[i]:9.4f}  {'-' if first < 0 else first}")
    return "\n".join(lines)


def _batch(args) -> int:
    import ttrs_jax as tj

    # Before the first JAX computation: the blocked batch path, one CPU device per core (each
    # device's blocked loop runs on one core). GPUs are unaffected.
    tj.use_multi_output_fusion()
    tj.use_all_cpu_cores()
    if any(getattr(args, a, None) is not None for a in ("out_dir", "scheduler", "local_workers")):
        # shards mode (ttrs_jax.distributed_cli)
        from .distributed_cli import run_batch

        return run_batch(args)
    if args.out is None:
        raise InputError("--out (a CSV or Parquet file, for one .npz input) or --out-dir (for a "
                         "folder or glob of .npz shards) is required")

    from .checks import check_range
    from .cli import singularity_warning
    from .io import check_finite_output, write_csv
    from .trajectory_metrics import metrics_columns, trajectory_metrics

    if args.chunk_size is not None and args.chunk_size < 1:
        raise InputError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    check_range("--min-conditioning", args.min_conditioning, 0.0, 1.0)
    robot = robot_from_args(args)
    t, poses, pose_dots, pose_ddots = load_trajectories(args.trajectories)
    n_total = poses.shape[0] * poses.shape[1]
    if args.chunk_size is not None:  # a chunk larger than the data is the data
        args.chunk_size = min(args.chunk_size, n_total)
    update, close = _progress_bar(poses.shape[0])
    chunk_size = args.chunk_size
    if chunk_size is None and any(isinstance(d, _SplineDerivative) for d in (pose_dots, pose_ddots)):
        # Splines on the host are the slow part then, and cost more per sample in bigger chunks
        # (3,000 x 1,000 samples: 7.2 s with 16384 samples per chunk, 8.3 s with the default).
        from .batch import DEFAULT_CHUNK_SIZE

        chunk_size = DEFAULT_CHUNK_SIZE
    kwargs = {} if chunk_size is None else {"chunk_size": chunk_size}
    try:
        metrics = trajectory_metrics(robot, poses, pose_dots, pose_ddots, progress=update, **kwargs)
    finally:
        close()
    columns = metrics_columns(metrics)
    check_finite_output(args.trajectories, {k: v for k, v in columns.items() if k != "t"},
                        "the inputs (derivatives, masses or geometry) overflow double precision")
    invalid = np.flatnonzero(~metrics.all_valid)
    if args.strict and invalid.size:  # without --strict they are counted in the summary
        i = int(invalid[0])
        raise WorkspaceError(f"{args.trajectories}: trajectory {i} leaves the workspace or meets a "
                             f"singularity at sample {int(metrics.first_invalid[i])}; "
                             f"{invalid.size} trajectory(s) with invalid samples (--strict)")
    # trajectories without a valid sample have conditioning 0 and are counted in the summary
    singularity_warning(args.trajectories, np.where(metrics.valid_samples > 0, metrics.min_conditioning,
                                                    np.inf),
                        None, args.min_conditioning, args.strict, unit="trajectory")
    write_csv(args.out, columns, finite=True)
    print(summarize(metrics))
    print(f"wrote {args.out}")
    return 0


def register(subparsers) -> None:
    """Add ``ttrs batch`` to the ``ttrs`` command (entry point group ``ttrs.commands``)."""
    from .cli import add_singularity_options

    p = subparsers.add_parser(
        "batch",
        help="per-trajectory metrics (peak/RMS forces, power, strokes, validity) of many trajectories",
        description="Lumped inverse dynamics of every sample of every trajectory in an .npz file "
        "(keys: poses [n_traj, n_samples, 6]; t [n_samples] or [n_traj, n_samples]; optional "
        "pose_dots, pose_ddots of the shape of poses, else cubic-spline derivatives from t), "
        "reduced to one CSV row of metrics per trajectory. Uses every local device (GPUs; on CPU "
        "one JAX device per core).",
    )
    p.add_argument("trajectories", metavar="TRAJ.npz", help="trajectories (.npz, keys above)")
    p.add_argument("--out", help="output CSV, one row per trajectory")
    add_robot_option(p)
    p.add_argument("--chunk-size", type=int, default=None,
                   help="samples per chunk over all devices (default 16384; with derivatives in "
                   "the file, on the blocked CPU path, a power of two near N / 8 up to 131072; "
                   "at most N)")
    add_singularity_options(p)
    from .distributed_cli import add_batch_options

    add_batch_options(p)  # --out-dir, --scheduler, --local-workers
    p.set_defaults(func=_batch)
