"""The ``ttrs`` command line.

``ttrs simulate`` lives here. Other packages of the distribution add subcommands through the entry
point group ``ttrs.commands`` (a function ``register(subparsers)``), so ``ttrs_jax`` never imports
them. Every command runs in float64 (enabled in :func:`main`, never on import) unless
``--float32`` is given. Errors in inputs print one line ``ttrs: error: ...`` and exit with 1.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

import numpy as np

from .checks import POSE_COLUMNS, add_robot_option, check_figure_path, robot_from_args
from .errors import InputError
from .interrupts import (  # no JAX: signals from the start
    Interrupted,
    handle_signals,
    quiet_interrupt_notices,
    received,
    settle,
)
from .io import (
    atomic_outputs,
    check_finite_output,
    check_output_paths,
    check_times,
    read_csv_columns,
    write_csv,
)

MAX_SIMULATE_SAMPLES = 2_000_000
"""Most samples ``ttrs simulate`` evaluates (33 min at 1 kHz; the CSV writer runs at about
0.5 M rows/s)."""
CSV_BYTES_PER_VALUE = 17
"""Bytes of one value in an output CSV (``%.10g`` and a comma)."""
DEFAULT_MIN_CONDITIONING = 0.05
"""Default ``--min-conditioning`` of simulate and batch (the singularity margin of ``optimize``)."""


def check_pose_table(path, t, table, names, limit, what, first_line=2) -> None:
    """Raise :class:`InputError` naming the line (``first_line``: the line of sample 0) and the
    column of the first value of ``table`` [N, k] (columns ``names``) with |value| > ``limit``:
    ``what`` says which limit it is."""
    from .limits import first_beyond

    bad = first_beyond(table, limit)
    if bad is not None:
        i, j = bad
        raise InputError(f"{path}: line {i + first_line}, column {names[j]}: {table[i, j]:.6g} is "
                         f"beyond {limit:g} {what} (t = {t[i]:.6g} s)")


def spline_derivative(path, t, poses, order: int, where: str = ""):
    """The ``order``-th derivative of a not-a-knot cubic spline through ``poses`` [..., N, 6]
    along axis -2 at the times ``t`` [N]; an InputError naming ``path`` instead of SciPy's."""
    from scipy.interpolate import CubicSpline

    try:
        with np.errstate(all="ignore"):
            values = CubicSpline(t, poses, axis=-2)(t, order)
    except ValueError as e:
        raise InputError(f"{path}{where}: no spline derivatives through the poses "
                         f"({' '.join(str(e).split())})") from None
    return values


def read_trajectory_csv(path):
    """(t, poses, pose_dots, pose_ddots) from a CSV; derivatives by cubic spline when absent.
    Poses, speeds and accelerations beyond :mod:`ttrs_jax.limits` are errors naming the line."""
    from .checks import POSE_DDOT_COLUMNS, POSE_DOT_COLUMNS
    from .limits import MAX_ACCELERATION, MAX_POSITION, MAX_SPEED

    cols = read_csv_columns(path, ("t",) + POSE_COLUMNS)
    t = cols["t"]
    if t.size > MAX_SIMULATE_SAMPLES:
        raise InputError(f"{path}: {t.size:,} samples, more than the limit of "
                         f"{MAX_SIMULATE_SAMPLES:,}; split the trajectory")
    check_times(path, t, min_samples=4)
    poses = np.column_stack([cols[c] for c in POSE_COLUMNS])
    check_pose_table(path, t, poses, POSE_COLUMNS, MAX_POSITION, "m or rad: no pose of a robot")
    derived = []
    for names, order, limit in ((POSE_DOT_COLUMNS, 1, MAX_SPEED), (POSE_DDOT_COLUMNS, 2, MAX_ACCELERATION)):
        present = [n for n in names if n in cols]
        if present and len(present) < 6:
            missing = [n for n in names if n not in cols]
            raise InputError(f"{path}: derivative columns incomplete, missing {', '.join(missing)}")
        unit = "m/s or rad/s" if order == 1 else "m/s^2 or rad/s^2"
        if present:
            values = np.column_stack([cols[n] for n in names])
            bad = np.argwhere(~np.isfinite(values))
            if bad.size:
                raise InputError(f"{path}: line {bad[0][0] + 2}, column {names[bad[0][1]]}: not finite")
            check_pose_table(path, t, values, names, limit, f"{unit}: faster than any robot")
        else:
            # Not-a-knot cubic spline through the samples: C2, exact for cubic motions.
            values = spline_derivative(path, t, poses, order)
            check_pose_table(path, t, values, names, limit,
                             f"{unit} in the spline through the poses: no robot moves that fast "
                             "(time in ms, or poses jumping?)")
        derived.append(values)
    return t, poses, derived[0], derived[1]


def singularity_warning(source, conditioning, times, margin: float, strict: bool,
                        unit: str = "sample") -> None:
    """A ``ttrs: warning:`` line (a :class:`WorkspaceError` with ``strict``) when the
    multiplier-system conditioning [N] (per ``unit``: sample or trajectory) lies below
    ``margin``: the first such one, the count and the worst conditioning (forces there are
    right, but grow without bound towards 0)."""
    from .errors import WorkspaceError

    conditioning = np.asarray(conditioning, dtype=float).reshape(-1)
    low = np.flatnonzero(conditioning < margin)
    if low.size == 0:
        return
    i, worst = int(low[0]), int(np.argmin(conditioning))
    when = (lambda k: "" if times is None else f" (t = {float(times[k]):.6g} s)")  # noqa: E731
    msg = (f"{source}: {unit} {i}{when(i)} is near a singularity: conditioning "
           f"{conditioning[i]:.3g} < --min-conditioning {margin:g}; {low.size} {unit}(s) below it, "
           f"worst {conditioning[worst]:.3g} at {unit} {worst}{when(worst)}")
    if strict:
        raise WorkspaceError(msg + " (--strict)")
    print(f"ttrs: warning: {msg}; forces grow without bound towards a singularity", file=sys.stderr)


def padded_dynamics(robot, t, motion=None):
    """:func:`ttrs_jax.inverse_dynamics_detailed` at every sample, as NumPy arrays [N, ...]: of
    the paper's helix at the times ``t`` [N] (``motion`` None), or of ``motion`` = (poses,
    pose_dots, pose_ddots), each [N, 6]. One jitted program for a padded length
    (:func:`ttrs_jax.compile_cache.padded_length`, the last sample repeated), so the compilation
    cache serves every N that pads alike."""
    import jax

    from .compile_cache import padded_length
    from .dynamics import inverse_dynamics_detailed
    from .trajectories import paper_helix, sample_trajectory

    n = len(t)
    pad = padded_length(n) - n
    per_sample = jax.vmap(inverse_dynamics_detailed, (None, 0, 0, 0))

    def helix_dynamics(robot, times):
        return per_sample(robot, *sample_trajectory(paper_helix, times))

    if motion is None:
        fn, inputs = helix_dynamics, (np.pad(np.asarray(t), (0, pad), mode="edge"),)
    else:
        fn = per_sample
        inputs = tuple(np.pad(np.asarray(a), ((0, pad), (0, 0)), mode="edge") for a in motion)
    result = jax.device_get(jax.jit(fn)(robot, *inputs))
    return jax.tree.map(lambda a: np.asarray(a)[:n], result)


def _simulate(args) -> int:
    import ttrs_jax as tj

    from .checks import check_range
    from .limits import check_size
    from .workspace import check_results

    check_range("--min-conditioning", args.min_conditioning, 0.0, 1.0)
    robot = robot_from_args(args)
    if args.trajectory == "helix":
        check_range("--rate", args.rate, 0.0, above=True)
        n = int(np.floor(float(tj.HELIX_DURATION) * args.rate + 1e-9)) + 1
        check_size(f"--rate {args.rate:g}", n, 16 * CSV_BYTES_PER_VALUE + 8 * 40,
                   max_count=MAX_SIMULATE_SAMPLES)
        t = np.arange(n) / args.rate
        check_times(f"--rate {args.rate:g}", t, min_samples=1, first_line=None)
        source = "helix"
        result = padded_dynamics(robot, t)
    else:
        t, poses, pose_dots, pose_ddots = read_trajectory_csv(args.trajectory)
        source = args.trajectory
        result = padded_dynamics(robot, t, (poses, pose_dots, pose_ddots))
    check_results(result, t, source)
    singularity_warning(source, result.conditioning, t, args.min_conditioning, args.strict)
    forces = np.asarray(result.actuator_forces)
    joints = np.asarray(result.joint_state.joints)
    columns = {"t": t}
    columns.update({f"Q{j + 1}": forces[:, j] for j in range(6)})
    columns.update({f"q{j + 1}": joints[:, j] for j in range(6)})
    columns.update({f"u{j + 1}": joints[:, 6 + j] for j in range(3)})
    check_finite_output(source, columns, "the inputs (derivatives, masses or geometry) overflow "
                        "double precision")
    with atomic_outputs(args.out, args.plot) as (out, plot):  # both files or neither
        if out:
            write_csv(out, columns)
        if plot:
            from .plotting import plot_actuator_forces

            plot_actuator_forces(plot, t, forces, title=f"3-TTRS actuator forces: {source}")
    print(f"{len(t)} samples, t = {t[0]:.4g} .. {t[-1]:.4g} s ({source})")
    print("actuator   peak |Q| [N]   at t [s]")
    for j in range(6):
        i = int(np.argmax(np.abs(forces[:, j])))
        print(f"Q{j + 1:<9d}{abs(forces[i, j]):>12.4f}{t[i]:>11.4f}")
    for path in (args.out, args.plot):
        if path:
            print(f"wrote {path}")
    return 0


def _register_simulate(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="inverse dynamics along a trajectory: actuator forces Q1..Q6",
        description="Actuator forces along the paper's helix or a CSV trajectory "
        "(columns t,X,Y,Z,psi,theta,phi; optional dX..dphi and ddX..ddphi, otherwise "
        "derivatives by a not-a-knot cubic spline).",
    )
    p.add_argument("--trajectory", default="helix", help="'helix' or a CSV file (default helix)")
    add_robot_option(p)
    p.add_argument("--rate", type=float, default=1000.0, help="helix sample rate [Hz] (default 1000)")
    p.add_argument("--out", help="output CSV: t,Q1..Q6,q1..q6,u1..u3")
    p.add_argument("--plot", help="output figure (PNG) of Q1..Q6 over time")
    add_singularity_options(p)
    p.set_defaults(func=_simulate)


def add_singularity_options(parser) -> None:
    """``--min-conditioning`` (warning margin) and ``--strict`` (an error instead)."""
    parser.add_argument("--min-conditioning", type=float, default=DEFAULT_MIN_CONDITIONING,
                        help="warn when a sample's multiplier-system conditioning (0..1) is below "
                        f"this (default {DEFAULT_MIN_CONDITIONING:g}; singular at 0)")
    parser.add_argument("--strict", action="store_true",
                        help="a sample below --min-conditioning (ttrs batch: or out of reach, "
                        "singular) is an error, not a warning")


class CommandParser(argparse.ArgumentParser):
    """argparse with the ``ttrs`` error contract: a bad option is one ``ttrs: error:`` line that
    names it, and exit status 1 (argparse's own: a usage block and 2). Sub-parsers inherit it."""

    def error(self, message: str):
        print(f"ttrs: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(1)


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="ttrs", description="3-TTRS parallel robot dynamics")
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use the compilation cache (also: TTRS_NO_CACHE=1); see "
                        "ttrs_jax.compile_cache for its folder")
    subparsers = parser.add_subparsers(dest="command", required=True)
    _register_simulate(subparsers)
    for ep in sorted(entry_points(group="ttrs.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except Exception as e:  # a broken plugin must not take `ttrs simulate` down with it
            msg = f"ttrs: warning: command {ep.name!r} unavailable ({type(e).__name__}: {e})"
            print(msg, file=sys.stderr)
            continue
        register(subparsers)
    return parser


_INPUT_OPTIONS = ("trajectory", "trajectories", "log", "robot", "path")
"""Attributes of a parsed command that name input files (an output may not be one of them)."""
_OUTPUT_OPTIONS = ("out", "plot")


def _input_files(args) -> list[str]:
    """The input files a parsed command names (``helix`` is not a file)."""
    return [v for v in (getattr(args, a, None) for a in _INPUT_OPTIONS)
            if isinstance(v, str) and v != "helix"]


def _report_warnings(caught) -> None:
    """Print each distinct warning of a successful command as one ``ttrs: warning:`` line."""
    seen = set()
    for w in caught:
        text = " ".join(str(w.message).split())
        if text not in seen and not issubclass(w.category, DeprecationWarning):
            seen.add(text)
            kind = "" if w.category is UserWarning else f" ({w.category.__name__})"
            print(f"ttrs: warning: {text}{kind}", file=sys.stderr)


def run_command(args) -> int:
    """Run a parsed ``ttrs`` command: float64 unless ``--float32``; output files (``--out``,
    ``--plot``) checked before any work (writable, not an input, not each other); a bad input or
    a failed write is one ``ttrs: error:`` line and exit status 1. SIGINT and SIGTERM print
    ``ttrs: interrupted`` and give 130 and 143 (no partial file: the atomic writers clean up).
    Warnings (NumPy, SciPy) are held back: dropped before an error line, one line each after a
    success."""
    try:
        return _run_guarded(args)
    except Interrupted as e:  # a signal while the handlers themselves were set up or taken down
        print("ttrs: interrupted", file=sys.stderr)
        return e.exit_status


def _run_guarded(args) -> int:
    """:func:`run_command` inside the signal handlers and the warning filter."""
    import warnings

    from .compile_cache import enable_compilation_cache

    with handle_signals(), quiet_interrupt_notices(), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            import jax

            if not args.float32:
                jax.config.update("jax_enable_x64", True)
            enable_compilation_cache(getattr(args, "no_cache", False))
            check_output_paths(*(getattr(args, a, None) for a in _OUTPUT_OPTIONS),
                               inputs=_input_files(args))
            if getattr(args, "plot", None) is not None:
                check_figure_path(args.plot)
            status = args.func(args)
        except Interrupted as e:
            settle()
            print("ttrs: interrupted", file=sys.stderr)
            return e.exit_status
        except (InputError, OSError) as e:  # OSError: e.g. a disk full while writing; others are bugs
            settle()
            signum = received()
            if signum is not None:  # a solver caught the signal and reported a failure instead
                print("ttrs: interrupted", file=sys.stderr)
                return 128 + signum
            msg = " ".join(str(e).split())
            print(f"ttrs: error: {msg}", file=sys.stderr)
            return 1
        except Exception:
            settle()
            signum = received()
            if signum is None:  # a bug: keep its traceback
                raise
            print("ttrs: interrupted", file=sys.stderr)  # a library turned the signal into an error
            return 128 + signum
    signum = received()
    if signum is not None:
        print("ttrs: interrupted", file=sys.stderr)
        return 128 + signum
    _report_warnings(caught)
    return status


def main(argv=None) -> int:
    """``ttrs`` with ``argv`` (default ``sys.argv[1:]``). From the command line (``argv`` None) the
    run ends at once with its status, without the interpreter's shutdown: XLA's and Arrow's
    threads still running there could abort it (status 134 after an error line), and a signal
    during the exit handlers could print a traceback. Every output is complete (atomic writes)
    before this point."""
    try:
        with handle_signals():  # held from parsing to the end: no moment without the handlers
            status = run_command(build_parser().parse_args(argv))
    except Interrupted as e:
        print("ttrs: interrupted", file=sys.stderr)
        status = e.exit_status
    if argv is None:
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


if __name__ == "__main__":
    sys.exit(main())
