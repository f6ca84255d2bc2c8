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

from .checks import POSE_COLUMNS, add_robot_option, robot_from_args
from .errors import InputError
from .io import atomic_outputs, check_output_paths, check_times, read_csv_columns, write_csv


def _read_trajectory_csv(path):
    """(t, poses, pose_dots, pose_ddots) from a CSV; derivatives by cubic spline when absent."""
    cols = read_csv_columns(path, ("t",) + POSE_COLUMNS)
    t = cols["t"]
    check_times(path, t, min_samples=4)
    poses = np.column_stack([cols[c] for c in POSE_COLUMNS])
    derived = []
    for prefix, order in (("d", 1), ("dd", 2)):
        names = [prefix + c for c in POSE_COLUMNS]
        present = [n for n in names if n in cols]
        if present and len(present) < 6:
            missing = [n for n in names if n not in cols]
            raise InputError(f"{path}: derivative columns incomplete, missing {', '.join(missing)}")
        if present:
            values = np.column_stack([cols[n] for n in names])
            bad = np.argwhere(~np.isfinite(values))
            if bad.size:
                raise InputError(f"{path}: line {bad[0][0] + 2}, column {names[bad[0][1]]}: not finite")
            derived.append(values)
        else:
            from scipy.interpolate import CubicSpline

            # Not-a-knot cubic spline through the samples: C2, exact for cubic motions.
            derived.append(CubicSpline(t, poses, axis=0)(t, order))
    return t, poses, derived[0], derived[1]


def _simulate(args) -> int:
    import jax

    import ttrs_jax as tj

    from .workspace import check_results

    robot = robot_from_args(args)
    if args.trajectory == "helix":
        if not np.isfinite(args.rate) or args.rate <= 0:
            raise InputError(f"--rate must be finite and > 0, got {args.rate}")
        n = int(np.floor(float(tj.HELIX_DURATION) * args.rate + 1e-9)) + 1
        t = np.arange(n) / args.rate
        poses, pose_dots, pose_ddots = (np.asarray(a) for a in tj.sample_trajectory(tj.paper_helix, t))
        source = "helix"
    else:
        t, poses, pose_dots, pose_ddots = _read_trajectory_csv(args.trajectory)
        source = args.trajectory
    result = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))(
        robot, poses, pose_dots, pose_ddots
    )
    check_results(result, t, source)
    forces = np.asarray(result.actuator_forces)
    joints = np.asarray(result.joint_state.joints)
    with atomic_outputs(args.out, args.plot) as (out, plot):  # both files or neither
        if out:
            columns = {"t": t}
            columns.update({f"Q{j + 1}": forces[:, j] for j in range(6)})
            columns.update({f"q{j + 1}": joints[:, j] for j in range(6)})
            columns.update({f"u{j + 1}": joints[:, 6 + j] for j in range(3)})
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
    p.set_defaults(func=_simulate)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ttrs", description="3-TTRS parallel robot dynamics")
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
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


def run_command(args) -> int:
    """Run a parsed ``ttrs`` command: float64 unless ``--float32``; output files (``--out``,
    ``--plot``) checked before any work; a bad input or a failed write is one ``ttrs: error:``
    line and exit status 1."""
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    try:
        check_output_paths(getattr(args, "out", None), getattr(args, "plot", None))
        return args.func(args)
    except (InputError, OSError) as e:  # OSError: e.g. a disk full while writing; others are bugs
        msg = " ".join(str(e).split())
        print(f"ttrs: error: {msg}", file=sys.stderr)
        return 1


def main(argv=None) -> int:
    return run_command(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
