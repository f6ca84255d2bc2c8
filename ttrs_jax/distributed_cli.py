"""``ttrs sweep`` and the folder mode of ``ttrs batch`` (``--out-dir``), on Dask or in-process.

``ttrs batch SHARDS --out-dir OUT [--scheduler ADDRESS | --local-workers N]`` and
``ttrs sweep --robots GRID.toml --trajectories SHARDS --out-dir OUT [...]`` run
:func:`ttrs_jax.distributed.batch_metrics` and :func:`ttrs_jax.distributed.sweep`: with
``--scheduler`` on an existing Dask cluster, with ``--local-workers N`` on a ``LocalCluster`` of N
single-threaded worker processes (one JAX CPU device each), else in this process. A progress bar
over the tasks (on a terminal) and a summary at the end; exit status 1 with one line naming the
failed shards when any failed. Ctrl-C: the manifest records what finished (``ttrs`` exits 130).

Import-light: dask is imported only when a command runs.
"""

from __future__ import annotations

import contextlib
import sys

from .errors import InputError


def add_cluster_options(parser) -> None:
    """``--scheduler`` and ``--local-workers`` (mutually exclusive)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scheduler", metavar="ADDRESS",
                       help="Dask scheduler to use (e.g. tcp://host:8786); default: run in this process")
    group.add_argument("--local-workers", type=int, metavar="N",
                       help="start a local Dask cluster of N single-threaded worker processes")


def add_batch_options(parser) -> None:
    """The folder-mode options of ``ttrs batch``: ``--out-dir`` and the cluster options."""
    parser.add_argument("--out-dir", metavar="OUT",
                        help="shards mode: TRAJ is a folder or glob of .npz shards; one Parquet file "
                        "per shard and manifest.json in OUT (resumable: a rerun skips finished shards)")
    add_cluster_options(parser)


@contextlib.contextmanager
def _client(args):
    """A ``distributed.Client`` for the cluster options, or None (in-process)."""
    if args.scheduler is None and args.local_workers is None:
        yield None
        return
    try:
        from distributed import Client
    except ImportError:
        msg = "--scheduler and --local-workers need dask: pip install \"ttrs_jax[distributed]\""
        raise InputError(msg) from None
    if args.scheduler is not None:
        try:
            client = Client(args.scheduler, timeout="30s")
        except OSError as e:
            why = " ".join(str(e).split())
            raise InputError(f"--scheduler {args.scheduler}: cannot connect ({why})") from None
        with client:
            yield client
        return
    from .distributed import local_cluster

    with local_cluster(args.local_workers) as cluster, Client(cluster) as client:
        yield client


def _check_cluster_options(args) -> None:
    if args.local_workers is not None and args.local_workers < 1:
        raise InputError(f"--local-workers must be >= 1, got {args.local_workers}")
    if getattr(args, "chunk_size", None) is not None and args.chunk_size < 1:
        raise InputError(f"--chunk-size must be >= 1, got {args.chunk_size}")


def _finish(summary) -> int:
    print(summary.text())
    if summary.failed:
        raise InputError(summary.failure_line())
    return 0


def _note_interrupted(out_dir) -> None:
    print(f"ttrs: the finished tasks are recorded in {out_dir}/manifest.json "
          "(the same command resumes)", file=sys.stderr)


def run_batch(args) -> int:
    """``ttrs batch SHARDS --out-dir OUT`` (called by ``ttrs batch`` when a shards-mode option is given)."""
    from .distributed import batch_metrics

    if args.out_dir is None:
        raise InputError("--scheduler and --local-workers need --out-dir (shards mode)")
    if args.out is not None:
        raise InputError("--out (one CSV) and --out-dir (shards mode) exclude each other")
    if getattr(args, "strict", False):
        raise InputError("--strict is for one .npz file; in shards mode validity is in the all_valid, "
                         "first_invalid and singularity_margin columns")
    _check_cluster_options(args)
    try:
        with _client(args) as client:
            summary = batch_metrics(client, args.trajectories, args.robot, args.out_dir,
                                    chunk_size=args.chunk_size, progress_bar=True)
    except KeyboardInterrupt:
        _note_interrupted(args.out_dir)
        raise
    return _finish(summary)


def _sweep(args) -> int:
    from .distributed import sweep

    _check_cluster_options(args)
    if args.block is not None and args.block < 1:
        raise InputError(f"--block must be >= 1, got {args.block}")
    try:
        with _client(args) as client:
            summary = sweep(client, args.robots, args.trajectories, args.out_dir, block=args.block,
                            chunk_size=args.chunk_size, progress_bar=True)
    except KeyboardInterrupt:
        _note_interrupted(args.out_dir)
        raise
    return _finish(summary)


def register(subparsers) -> None:
    """Add ``ttrs sweep`` (entry point group ``ttrs.commands``)."""
    p = subparsers.add_parser(
        "sweep",
        help="every robot variant of a grid against every trajectory of a set of shards",
        description="Per-trajectory metrics (the columns of ttrs batch) of every robot variant "
        "(a grid file, or a folder of robot files) against every trajectory of every .npz shard. "
        "One task per (block of variants) x (shard), one Parquet file per task and manifest.json "
        "in OUT; a rerun skips the finished tasks. Grid format: README, section Sweeps.",
    )
    p.add_argument("--robots", required=True, metavar="GRID",
                   help="grid file (TOML: base, block, [geometry]/[masses]/[friction] values, lists or "
                   "{start, stop, num}) or a folder of robot files (*.toml)")
    p.add_argument("--trajectories", required=True, metavar="SHARDS",
                   help="folder of .npz shards (format of ttrs batch) or a glob pattern")
    p.add_argument("--out-dir", required=True, metavar="OUT", help="output folder")
    p.add_argument("--block", type=int, default=None,
                   help="variants per task (default: the grid's block, else 16)")
    p.add_argument("--chunk-size", type=int, default=None, help="samples per chunk (trajectory_metrics)")
    add_cluster_options(p)
    p.set_defaults(func=_sweep)
