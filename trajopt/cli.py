"""``ttrs optimize``: trajectory optimisation commands (plugged into ``ttrs`` by entry point).

``ttrs optimize timing``: time scaling of a fixed path (the paper's helix or a spline through
CSV waypoints) minimising the peak actuator force for a duration, or the duration for force
limits. ``ttrs optimize free``: a free rest-to-rest trajectory between poses minimising the peak
force under workspace, singularity, stroke and velocity limits. Nothing is written unless the
solver succeeds.
"""

from __future__ import annotations

import numpy as np

from ttrs_jax.checks import POSE_COLUMNS, add_robot_option, check_range, robot_from_args
from ttrs_jax.errors import InputError
from ttrs_jax.io import atomic_outputs, write_csv


def _numbers(text: str, name: str, kind=float) -> list:
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise InputError(f"{name}: no values in {text!r}")
    return values


def _pose(text, name):
    """Six numbers X,Y,Z,psi,theta,phi from a comma-separated option value."""
    v = _numbers(text, name)
    if len(v) != 6:
        raise InputError(f"{name}: a pose needs 6 numbers X,Y,Z,psi,theta,phi, got {len(v)}")
    return v


def _six(text, name):
    """None, or 6 numbers from a comma-separated value of 1 or 6 numbers."""
    if text is None:
        return None
    v = _numbers(text, name)
    v = v * 6 if len(v) == 1 else v
    if len(v) != 6:
        raise InputError(f"{name}: give 1 or 6 values, got {len(v)}")
    return v


_RANGES = {  # option attribute: (lowest, highest, lowest excluded); lowest None: --control-points
    "rate": (0.0, np.inf, True), "duration": (0.0, np.inf, True), "nodes": (2, np.inf, False),
    "max_tilt": (0.0, np.pi, False), "min_rod_sine": (0.0, 1.0, False),
    "min_conditioning": (0.0, 1.0, False), "max_iter": (0, np.inf, False),
    "control_points": (7, np.inf, False), "samples": (None, np.inf, False),
}


def _check_options(args) -> None:
    """Range checks of the numeric options the command has (``_RANGES``), before any work:
    :class:`InputError` naming the first bad one."""

    for attr, (low, high, above) in _RANGES.items():
        value = getattr(args, attr, None)
        if value is not None:
            low = args.control_points if low is None else low  # samples: one per control point
            check_range("--" + attr.replace("_", "-"), value, low, high, above=above)


def _positive(values, name):
    """``values`` (None or numbers), checked finite and > 0 with the option ``name``."""

    return None if values is None else check_range(name, values, 0.0, above=True)


def _weights(args):
    """``--weights`` (None when absent), each finite and > 0."""
    return _positive(_numbers(args.weights, "--weights") if args.weights else None, "--weights")


def _free_limits(args):
    """:class:`trajopt.free.FreeLimits` from the limit options shared by ``free`` and ``excite``."""
    from .free import FreeLimits

    return FreeLimits(_six(args.stroke_min, "--stroke-min"), _six(args.stroke_max, "--stroke-max"),
                      _six(args.max_velocity, "--max-velocity"), args.min_rod_sine,
                      args.min_conditioning, args.max_tilt)


def _write_outputs(args, traj, plot) -> None:
    """``--out`` (the trajectory CSV) and ``--plot`` (``plot(path)``): both files or neither."""
    with atomic_outputs(args.out, args.plot) as (out, figure):
        if out:
            write_csv(out, trajectory_columns(traj))
        if figure:
            plot(figure)
    for path in (args.out, args.plot):
        if path:
            print(f"wrote {path}")


def _load_path(spec: str):
    from .paths import HelixPath, read_waypoints

    return (HelixPath(), "helix") if spec == "helix" else (read_waypoints(spec), spec)


def trajectory_columns(traj) -> dict:
    """The timing CSV columns: t, pose, its first and second derivatives, Q1..Q6."""
    columns = {"t": traj.t}
    for prefix, values in (("", traj.poses), ("d", traj.pose_dots), ("dd", traj.pose_ddots)):
        columns.update({prefix + c: values[:, j] + 0.0 for j, c in enumerate(POSE_COLUMNS)})  # no -0
    columns.update({f"Q{j + 1}": traj.forces[:, j] for j in range(6)})
    return columns


def _minimum_duration_hint(fastest, robot, path, actuators, limits, args) -> str:
    """The end of a 'duration too short' message: the shortest duration whose output respects
    the user's ``limits`` (solved and checked as minimum-time mode does), rounded up."""
    from .sampling import solve_within_limits
    from .timing import TimingError

    try:
        t_min = solve_within_limits(fastest, robot, path, actuators, limits, args.rate)[0].duration
    except TimingError as e:
        return f"; minimum-time mode fails with these limits too ({e})"
    if t_min <= args.duration:
        return ("; the limits lowered for the forces between the nodes leave no motion of this "
                "duration: use more --nodes")
    scale = 10.0 ** (5 - int(np.floor(np.log10(t_min))))  # 6 significant digits, rounded up
    return f"; the force limits need at least {np.ceil(t_min * scale) / scale:.6g} s"


def _timing(args) -> int:
    from .sampling import sample_paper_profile, sample_solution, solve_within_limits
    from .timing import DurationTooShort, TimingError, minimize_peak, minimize_time

    _check_options(args)
    robot = robot_from_args(args)
    path, source = _load_path(args.path)
    actuators = _numbers(args.actuators, "--actuators", int)
    weights = _weights(args)
    limits = _positive(_numbers(args.max_force, "--max-force") if args.max_force else None,
                       "--max-force")
    if weights is not None and args.duration is None:
        raise InputError("--weights applies to the minimum-peak mode (--duration) only")
    names = ",".join(f"Q{j}" for j in actuators)
    used = limits

    def fastest(lim):
        return minimize_time(robot, path, lim, actuators, args.nodes, args.hessian)

    if args.duration is not None:
        print(f"minimum-peak time scaling of {source}: T = {args.duration:.6g} s, "
              f"actuators {names}, {args.nodes} intervals")

        def solve(lim):
            return minimize_peak(robot, path, args.duration, actuators, weights, lim, args.nodes,
                                 args.hessian)

        if limits is None:
            sol = solve(None)
            traj = sample_solution(robot, path, sol, args.rate)
        else:
            try:
                sol, traj, used = solve_within_limits(solve, robot, path, actuators, limits, args.rate)
            except DurationTooShort as e:
                hint = _minimum_duration_hint(fastest, robot, path, actuators, limits, args)
                raise TimingError(e.reason + hint) from None
    elif limits is not None:
        sol, traj, used = solve_within_limits(fastest, robot, path, actuators, limits, args.rate)
        print(f"minimum-time time scaling of {source}: |Q_j| <= {limits} N on {names}, "
              f"{args.nodes} intervals; minimum duration T = {sol.duration:.6g} s")
    else:
        raise InputError("give --duration (minimum peak) or --max-force (minimum time)")
    if used is not None and np.any(np.asarray(used) != np.asarray(limits)):
        print(f"(limits given to the solver lowered to {np.round(used, 6).tolist()} N so that "
              "the forces between the nodes respect them)")
    duration = float(traj.t[-1])
    base = sample_paper_profile(robot, path, duration, args.rate)
    print(f"IPOPT: {sol.status}, {sol.iterations} iterations, {sol.solve_time:.3g} s"
          + ("" if sol.convex else " (friction: non-convex, local optimum)"))
    unit = "N" if weights is None else "N/w"
    sampled = traj.peak(actuators, weights)
    print(f"peak max |Q_j|{'' if weights is None else '/w_j'} on {names} [{unit}]:")
    print(f"  optimised, at the solver's points  {sol.peak:12.6f}")
    print(f"  optimised, {args.rate:g} Hz output       {sampled:12.6f}   "
          f"(difference {sampled - sol.peak:+.3e})")
    paper = base.peak(actuators, weights)
    print(f"  paper's lambda(t) profile          {paper:12.6f}"  # no percentage of a zero peak
          + (f"   (optimised is {100 * (sampled - paper) / paper:+.2f} %)" if paper > 0 else ""))
    if limits is not None:
        excess = np.max(np.abs(traj.forces[:, np.asarray(actuators) - 1]) - np.asarray(limits))
        print(f"  largest |Q_j| - Q_max_j on the output: {excess:+.3e} N")
    print("actuator  optimised peak |Q| [N]  paper's profile [N]")
    for j in range(6):
        print(f"Q{j + 1:<8d}{np.max(np.abs(traj.forces[:, j])):>22.4f}"
              f"{np.max(np.abs(base.forces[:, j])):>21.4f}")
    from .plotting import plot_timing

    _write_outputs(args, traj, lambda path: plot_timing(
        path, traj, base, actuators, title=f"time scaling of {source}, T = {duration:.4g} s"))
    return 0


def _free(args) -> int:
    from .free import optimize_free

    _check_options(args)
    robot = robot_from_args(args)
    actuators = _numbers(args.actuators, "--actuators", int)
    weights = _weights(args)
    limits = _free_limits(args)
    sol = optimize_free(robot, _pose(args.start, "--start"), _pose(args.end, "--end"),
                        args.duration, [_pose(v, "--via") for v in args.via or ()], actuators,
                        weights, limits, args.control_points, args.samples, args.rate)
    names = ",".join(f"Q{j}" for j in actuators)
    print(f"free trajectory over T = {args.duration:.6g} s, {args.control_points} control points, "
          f"{args.samples} collocation times")
    print(f"IPOPT: {sol.status}, {sol.iterations} iterations in {sol.rounds} round(s), "
          f"{sol.solve_time:.3g} s")
    base = sol.baseline.peak(actuators, weights)
    print(f"peak max |Q_j|{'' if weights is None else '/w_j'} on {names}:")
    print(f"  optimised, at the collocation times  {sol.peak:12.6f}")
    print(f"  optimised, {args.rate:g} Hz output         {sol.dense_peak:12.6f}   "
          f"(difference {sol.dense_peak - sol.peak:+.3e})")
    print(f"  straight-line baseline               {base:12.6f}")
    print("smallest slack of each limit on the output (>= 0: respected):")
    for name, slack in sol.margins.items():
        print(f"  {name:<13s}{slack:+.4g}")
    from .plotting import plot_timing

    _write_outputs(args, sol.trajectory, lambda path: plot_timing(
        path, sol.trajectory, sol.baseline, actuators, title=f"free trajectory, T = {args.duration:.4g} s",
        baseline_label="straight-line baseline", show_speed=False))
    return 0


def _excite(args) -> int:
    from .excitation import optimize_excitation

    _check_options(args)
    robot = robot_from_args(args)
    pose = _pose(args.pose, "--pose")
    limits = _free_limits(args)
    sol, cond, cond_start = optimize_excitation(
        robot, pose, args.duration, limits, tuple(range(1, 7)),
        _positive(_six(args.max_force, "--max-force"), "--max-force"),
        (), args.control_points, args.samples, args.rate, args.max_iter)
    print(f"exciting trajectory at {pose} over T = {args.duration:.6g} s: IPOPT {sol.status}, "
          f"{sol.iterations} iterations in {sol.rounds} round(s), {sol.solve_time:.3g} s")
    if sol.note:
        print(sol.note)
    print(f"condition number of the scaled regressor (output): {cond:.5g} "
          f"(start trajectory {cond_start:.5g})")
    print("smallest slack of each limit on the output (>= 0: respected):")
    for name, slack in sol.margins.items():
        print(f"  {name:<13s}{slack:+.4g}")
    if args.out:
        write_csv(args.out, trajectory_columns(sol.trajectory))
        print(f"wrote {args.out}")
    return 0


def register(subparsers) -> None:
    """Add ``ttrs optimize`` (entry point of the ``ttrs.commands`` group)."""
    p = subparsers.add_parser("optimize", help="trajectory optimisation (CasADi/IPOPT)",
                              description="Trajectory optimisation of the 3-TTRS.")
    sub = p.add_subparsers(dest="optimize_command", required=True)
    t = sub.add_parser(
        "timing",
        help="time scaling of a fixed path: minimum peak force or minimum time",
        description="Rest-to-rest time scaling s(t) of a fixed path that minimises the peak "
        "|Q_j|/w_j over the chosen actuators for a duration (--duration), or the duration for "
        "force limits (--max-force alone). Convex (TOPP-RA variables), solved by IPOPT. Output "
        "CSV every 1/rate s from 0 to T (T itself the last sample): "
        "t,X..phi,dX..dphi,ddX..ddphi,Q1..Q6.",
    )
    t.add_argument("--path", default="helix",
                   help="'helix' (the paper's one-turn helix) or a CSV of waypoints "
                   "X,Y,Z,psi,theta,phi (not-a-knot cubic spline at uniform s)")
    t.add_argument("--duration", type=float, help="duration T [s]: minimise the peak force")
    t.add_argument("--actuators", default="1,2,3", help="actuators, e.g. 1,2,3 (default 1,2,3)")
    t.add_argument("--weights", help="weights w_j for the actuators (default 1)")
    t.add_argument("--max-force", help="force limits Q_max_j [N] for the actuators; alone: "
                   "minimise the duration; with --duration: also enforce them")
    t.add_argument("--nodes", type=int, default=200, help="intervals of the path (default 200)")
    t.add_argument("--hessian", choices=("exact", "limited-memory"), default="exact",
                   help="IPOPT Hessian (default exact)")
    add_robot_option(t)
    t.add_argument("--rate", type=float, default=1000.0, help="output sample rate [Hz] (default 1000)")
    t.add_argument("--out", help="output CSV")
    t.add_argument("--plot", help="output figure (PNG): optimised forces against the paper's profile")
    t.set_defaults(func=_timing)

    f = sub.add_parser(
        "free",
        help="free rest-to-rest trajectory between poses minimising the peak force",
        description="Rest-to-rest quintic B-spline trajectory start -> vias -> end over a "
        "duration minimising the peak |Q_j|/w_j, with a workspace margin (min rod sine), a "
        "singularity margin (min conditioning), stroke and velocity limits, all checked on the "
        "output. Same CSV columns as 'timing'.",
    )
    f.add_argument("--start", required=True, help="start pose X,Y,Z,psi,theta,phi")
    f.add_argument("--end", required=True,
                   help="end pose X,Y,Z,psi,theta,phi (write --end=-0.1,... for a leading minus)")
    f.add_argument("--via", action="append", help="via pose (repeatable), at equal time steps")
    f.add_argument("--duration", type=float, required=True, help="duration T [s]")
    f.add_argument("--actuators", default="1,2,3", help="actuators, e.g. 1,2,3 (default 1,2,3)")
    f.add_argument("--weights", help="weights w_j for the actuators (default 1)")
    f.add_argument("--stroke-min", help="lower joint limits q1..q6 [m] (1 or 6 values)")
    f.add_argument("--stroke-max", help="upper joint limits q1..q6 [m] (1 or 6 values)")
    f.add_argument("--max-velocity", help="joint speed limits |qdot1..6| [m/s] (1 or 6 values)")
    f.add_argument("--min-rod-sine", type=float, default=0.1, help="workspace margin (default 0.1)")
    f.add_argument("--max-tilt", type=float, default=None,
                   help="largest platform tilt from horizontal [rad] (default: no limit)")
    f.add_argument("--min-conditioning", type=float, default=0.05,
                   help="singularity margin of the multiplier system (default 0.05)")
    f.add_argument("--control-points", type=int, default=12, help="B-spline control points (default 12)")
    f.add_argument("--samples", type=int, default=80, help="collocation times (default 80)")
    add_robot_option(f)
    f.add_argument("--rate", type=float, default=1000.0, help="output sample rate [Hz] (default 1000)")
    f.add_argument("--out", help="output CSV")
    f.add_argument("--plot", help="output figure (PNG): optimised forces against the baseline")
    f.set_defaults(func=_free)

    x = sub.add_parser(
        "excite",
        help="exciting trajectory for identification (minimum regressor condition number)",
        description="Rest-to-rest loop at a pose minimising the condition number of the "
        "identification regressor (masses and friction, scaled by their nominal values), under "
        "the limits of 'free' and optional force limits on Q1..Q6. Same CSV columns as 'timing' "
        "(run it through 'ttrs simulate' for a log to identify from).",
    )
    x.add_argument("--pose", default="0,0,0.5,0,0,0", help="pose X,Y,Z,psi,theta,phi (default home)")
    x.add_argument("--duration", type=float, required=True, help="duration T [s]")
    x.add_argument("--max-force", help="force limits |Q1..Q6| [N] (1 or 6 values)")
    x.add_argument("--stroke-min", help="lower joint limits q1..q6 [m] (1 or 6 values)")
    x.add_argument("--stroke-max", help="upper joint limits q1..q6 [m] (1 or 6 values)")
    x.add_argument("--max-velocity", help="joint speed limits |qdot1..6| [m/s] (1 or 6 values)")
    x.add_argument("--min-rod-sine", type=float, default=0.1, help="workspace margin (default 0.1)")
    x.add_argument("--max-tilt", type=float, default=0.5,
                   help="largest platform tilt from horizontal [rad] (default 0.5; the regressor's "
                        "conditioning otherwise pulls the platform towards 90 deg)")
    x.add_argument("--min-conditioning", type=float, default=0.05,
                   help="singularity margin of the multiplier system (default 0.05)")
    x.add_argument("--control-points", type=int, default=14, help="B-spline control points (default 14)")
    x.add_argument("--samples", type=int, default=60, help="collocation times (default 60)")
    x.add_argument("--max-iter", type=int, default=80, help="IPOPT iterations per round (default 80)")
    add_robot_option(x)
    x.add_argument("--rate", type=float, default=1000.0, help="output sample rate [Hz] (default 1000)")
    x.add_argument("--out", help="output CSV")
    x.set_defaults(func=_excite)
