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
    from ttrs_jax.limits import MAX_POSITION

    v = _numbers(text, name)
    if len(v) != 6:
        raise InputError(f"{name}: a pose needs 6 numbers X,Y,Z,psi,theta,phi, got {len(v)}")
    return check_range(name, v, -MAX_POSITION, MAX_POSITION)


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


MAX_OUTPUT_SAMPLES = 2_000_000
"""Most rows of an ``optimize`` output (duration x rate + 1; 33 min at 1 kHz)."""
NODE_BYTES = 64 << 10
"""Memory of one interval of the timing NLP (path dynamics, CasADi graph, IPOPT) [bytes], a bound."""
SPLINE_BYTES = 1 << 10
"""Memory per control point and collocation time of the spline NLPs (basis, constraint
Jacobian of about 20 rows per time and 6 columns per control point, float64) [bytes], a bound."""


def _check_options(args) -> None:
    """Range checks of the numeric options the command has (``_RANGES``), before any work:
    :class:`InputError` naming the first bad one. Then the sizes they ask for (output rows,
    intervals, control points x collocation times) against :data:`MAX_OUTPUT_SAMPLES` and the
    memory of the machine (:func:`ttrs_jax.limits.check_size`)."""
    from ttrs_jax.limits import check_size

    for attr, (low, high, above) in _RANGES.items():
        value = getattr(args, attr, None)
        if value is not None:
            low = args.control_points if low is None else low  # samples: one per control point
            check_range("--" + attr.replace("_", "-"), value, low, high, above=above)
    if getattr(args, "duration", None) is not None:
        rows = float(args.duration) * float(args.rate) + 1
        check_size(f"--duration {args.duration:g} at --rate {args.rate:g}", rows, 26 * 17,
                   max_count=MAX_OUTPUT_SAMPLES, unit="output rows")
    if getattr(args, "nodes", None) is not None:
        check_size(f"--nodes {args.nodes}", args.nodes, NODE_BYTES, unit="intervals")
    if getattr(args, "control_points", None) is not None:
        check_size(f"--control-points {args.control_points} with --samples {args.samples}",
                   float(args.control_points) * float(args.samples), SPLINE_BYTES,
                   unit="control points x collocation times")


def _positive(values, name):
    """``values`` (None or numbers), checked finite and > 0 with the option ``name``."""

    return None if values is None else check_range(name, values, 0.0, above=True)


def _weights(args):
    """``--weights`` (None when absent), each finite and > 0."""
    return _positive(_numbers(args.weights, "--weights") if args.weights else None, "--weights")


def _free_limits(args):
    """:class:`trajopt.free.FreeLimits` from the limit options shared by ``free`` and ``excite``."""
    from ttrs_jax.limits import MAX_POSITION

    from .free import FreeLimits

    low, high = _six(args.stroke_min, "--stroke-min"), _six(args.stroke_max, "--stroke-max")
    for name, v in (("--stroke-min", low), ("--stroke-max", high)):
        if v is not None:
            check_range(name, v, -MAX_POSITION, MAX_POSITION)
    if low is not None and high is not None and np.any(np.asarray(low) >= np.asarray(high)):
        j = int(np.argmax(np.asarray(low) >= np.asarray(high)))
        raise InputError(f"--stroke-min {low[j]:g} >= --stroke-max {high[j]:g} for q{j + 1}")
    return FreeLimits(low, high, _positive(_six(args.max_velocity, "--max-velocity"), "--max-velocity"),
                      args.min_rod_sine, args.min_conditioning, args.max_tilt)


def _check_via(robot, via, k: int, limits) -> None:
    """Raise :class:`InputError` naming ``--via`` number ``k`` (1-based) when the pose is out of
    reach at rest: outside the workspace margin, too close to a singularity, beyond the stroke
    or tilt limits (as the start and end poses are checked)."""
    import jax
    import jax.numpy as jnp

    import ttrs_jax as tj

    dtype = robot.dtype
    pose = jnp.asarray(via, dtype=dtype)
    res = jax.jit(tj.inverse_dynamics_detailed)(robot, pose, jnp.zeros_like(pose), jnp.zeros_like(pose))
    sines = np.asarray(res.joint_state.rod_sines, dtype=float)
    q = np.asarray(res.joint_state.joints, dtype=float)[:6]
    name = f"--via {','.join(f'{v:g}' for v in via)} (via pose {k})"
    if not bool(res.valid) or np.any(sines < limits.min_rod_sine):
        raise InputError(f"{name}: out of reach or outside the workspace margin (sin u = "
                         f"{np.round(sines, 4).tolist()}, --min-rod-sine {limits.min_rod_sine:g})")
    if float(res.conditioning) < limits.min_conditioning:
        raise InputError(f"{name}: too close to a singularity (conditioning "
                         f"{float(res.conditioning):.4g} < {limits.min_conditioning:g})")
    for bound, bad in ((limits.stroke_min, lambda b: q < b), (limits.stroke_max, lambda b: q > b)):
        if bound is not None and np.any(bad(np.asarray(bound))):
            raise InputError(f"{name}: violates the stroke limits (q = {np.round(q, 4).tolist()})")
    if limits.max_tilt is not None:
        tilt = float(np.arccos(np.clip(np.cos(via[4]) * np.cos(via[5]), -1.0, 1.0)))
        if tilt > limits.max_tilt:
            raise InputError(f"{name}: tilts {tilt:.4g} rad, more than --max-tilt {limits.max_tilt:g}")


def _write_outputs(args, traj, plot) -> None:
    """``--out`` (the trajectory CSV) and ``--plot`` (``plot(path)``): both files or neither."""
    with atomic_outputs(args.out, args.plot) as (out, figure):
        if out:
            write_csv(out, trajectory_columns(traj), finite=True)
        if figure:
            plot(figure)
    for path in (args.out, args.plot):
        if path:
            print(f"wrote {path}")


def _load_path(spec: str):
    from .paths import HelixPath, read_waypoints

    if spec == "helix":
        return HelixPath(), "helix"
    from ttrs_jax.io import read_csv_columns
    from ttrs_jax.limits import MAX_POSITION, first_beyond

    cols = read_csv_columns(spec, POSE_COLUMNS)
    bad = first_beyond(np.column_stack([cols[c] for c in POSE_COLUMNS]), MAX_POSITION)
    if bad is not None:
        c = POSE_COLUMNS[bad[1]]
        raise InputError(f"{spec}: line {bad[0] + 2}, column {c}: {cols[c][bad[0]]:.6g} is beyond "
                         f"{MAX_POSITION:g} m or rad: not a pose of a robot")
    return read_waypoints(spec), spec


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


def _short_duration_hint(robot, path, actuators, args) -> str:
    """The end of a failed minimum-peak message without force limits: when the duration is so
    short that the forces pass :data:`ttrs_jax.limits.MAX_FORCE`, the shortest duration that
    keeps the paper's profile below it (inertial forces grow as 1 / T^2)."""
    from ttrs_jax.limits import MAX_FORCE

    from .sampling import sample_paper_profile

    peak = sample_paper_profile(robot, path, 1.0, 1000.0).peak(actuators, None)
    shortest = float(np.sqrt(peak / MAX_FORCE))
    if args.duration >= shortest:
        return ""
    return (f"; at T = {args.duration:g} s the forces would reach about "
            f"{peak / args.duration**2:.3g} N (they grow as 1 / T^2): durations of at least "
            f"{shortest:.3g} s keep them below {MAX_FORCE:g} N")


def _read_paths(name: str) -> np.ndarray:
    """``waypoints`` [n_paths, n_waypoints, 6] of an .npz file, checked."""
    try:
        with np.load(name) as data:
            if "waypoints" not in data:
                raise InputError(f"{name}: no array 'waypoints' [n_paths, n_waypoints, 6] "
                                 f"(has {', '.join(data.files) or 'none'})")
            waypoints = np.asarray(data["waypoints"], dtype=float)
    except (OSError, ValueError) as e:
        raise InputError(f"{name}: cannot read an .npz file ({e})") from None
    if waypoints.ndim != 3 or waypoints.shape[2] != 6 or waypoints.shape[1] < 2 or not waypoints.size:
        raise InputError(f"{name}: waypoints must be [n_paths, n_waypoints >= 2, 6], got shape "
                         f"{waypoints.shape}")
    if not np.all(np.isfinite(waypoints)):
        i = int(np.argwhere(~np.isfinite(waypoints))[0][0])
        raise InputError(f"{name}: path {i} has a non-finite waypoint")
    return waypoints


def _timing_options(args):
    """(actuators, weights or None, force limits or None, velocity limits [6] or None) of
    ``optimize timing``, checked."""
    actuators = _numbers(args.actuators, "--actuators", int)
    weights = _weights(args)
    limits = _positive(_numbers(args.max_force, "--max-force") if args.max_force else None,
                       "--max-force")
    if weights is not None and args.duration is None:
        raise InputError("--weights applies to the minimum-peak mode (--duration) only")
    velocity = _positive(_six(args.max_velocity, "--max-velocity"), "--max-velocity")
    if velocity is not None and args.method != "reachability":
        raise InputError("--max-velocity needs --method reachability")
    if args.hessian != "exact" and args.method != "ipopt":
        raise InputError("--hessian is IPOPT's option: it needs --method ipopt")
    return actuators, weights, limits, velocity


def _batch_within_limits(robot, paths, args, actuators, weights, limits, velocity, rounds=4):
    """Batched minimum time (no --duration) or minimum peak of ``paths``: (values [n],
    feasible [n], reasons, {path index: sampled trajectory} when --out-dir is given). As for one
    path (:func:`trajopt.sampling.solve_within_limits`), the limits of a path whose sampled
    forces exceed them between the nodes are lowered by 1.5 times the excess and the batch is
    solved again."""
    import jax
    import jax.numpy as jnp

    from .batch_timing import batch_minimize_peak, batch_minimize_time
    from .path_dynamics import has_friction
    from .sampling import respects_limits, sample_solution
    from .timing import TimingSolution

    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *paths)
    n, idx = len(paths), np.asarray(actuators) - 1
    used = None if limits is None else np.tile(np.asarray(limits, dtype=float), (n, 1))
    w = np.ones(len(actuators)) if weights is None else np.asarray(weights, dtype=float)
    todo, trajectories = np.ones(n, dtype=bool), {}  # paths to sample: all, then the re-solved
    for _ in range(rounds):
        if args.duration is None:
            res = batch_minimize_time(robot, stacked, used, actuators, args.nodes, velocity)
            values, iterations, multiplier = res.duration, res.iterations, np.full(n, np.nan)
        else:
            res = batch_minimize_peak(robot, stacked, args.duration, actuators, weights, used,
                                      args.nodes, velocity)
            values, iterations, multiplier = res.peak, res.rounds, res.multiplier
        feasible, reasons = res.feasible.copy(), res.reasons()
        if args.out_dir is None:
            break
        excess = np.zeros((n, len(actuators)))
        for i in np.flatnonzero(todo & ~feasible):
            trajectories.pop(int(i), None)
        for i in np.flatnonzero(todo & feasible):
            sol = TimingSolution(
                problem="time" if args.duration is None else "peak",
                s=np.linspace(0, 1, args.nodes + 1), b=res.b[i], a=res.a[i],
                duration=float(res.duration[i]), peak=float(res.peak[i]), actuators=tuple(actuators),
                weights=w, force_limits=None if used is None else used[i], status="Solve_Succeeded",
                iterations=int(iterations[i]), solve_time=float("nan"),
                convex=not has_friction(robot), time_multiplier=float(multiplier[i]),
                method="reachability", target_duration=args.duration)
            trajectories[int(i)] = sample_solution(robot, paths[i], sol, args.rate)
            if limits is not None:
                excess[i] = np.max(np.abs(trajectories[int(i)].forces[:, idx]), axis=0) - limits
        over = np.zeros(n, dtype=bool) if limits is None else ~respects_limits(excess, limits)
        if not over.any():
            break
        used[over] -= 1.5 * np.maximum(excess[over], 0.0)
        todo = over  # the others keep their limits, solution and trajectory
    else:
        for i in np.flatnonzero(over):
            feasible[i] = False
            reasons[i] = (f"the sampled forces exceed the limits by {excess[i].max():.3g} N after "
                          f"{rounds} rounds; use more nodes")
            trajectories.pop(int(i))
    return values, feasible, reasons, trajectories


def _timing_paths(args) -> int:
    """``--paths FILE.npz``: every path time-scaled (one batched call with --method
    reachability, else path by path), one row per path in ``--out`` (CSV or Parquet); with
    ``--out-dir`` the 1 kHz trajectory of every feasible path as ``path_00000.csv`` there."""
    from pathlib import Path

    from ttrs_jax.errors import TimingError, WorkspaceError
    from ttrs_jax.io import check_output_folder, check_output_paths, write_table

    from .paths import spline_path
    from .sampling import sample_solution
    from .timing import minimize_peak

    if args.out is None:
        raise InputError("--paths needs --out (the CSV with one row per path)")
    if args.plot is not None or args.path != "helix":
        raise InputError("--plot and --path apply to a single path, not to --paths")
    check_output_paths(args.out, inputs=[args.paths])
    if args.out_dir is not None:
        check_output_folder(args.out_dir)
    robot = robot_from_args(args)
    waypoints = _read_paths(args.paths)
    actuators, weights, limits, velocity = _timing_options(args)
    paths = [spline_path(w) for w in waypoints]
    n = len(paths)
    if args.duration is None and limits is None:
        raise InputError("give --duration (minimum peak) or --max-force (minimum time)")
    if args.method != "reachability":
        if args.duration is None:
            raise InputError("--paths minimum time is batched by --method reachability only")
        values, feasible, reasons = np.full(n, np.nan), np.zeros(n, dtype=bool), [""] * n
        solutions: list = [None] * n
        for i, path in enumerate(paths):
            try:
                solutions[i] = minimize_peak(robot, path, args.duration, actuators, weights, limits,
                                             args.nodes, args.hessian, method=args.method)
                values[i], feasible[i], reasons[i] = solutions[i].peak, True, "ok"
            except (TimingError, WorkspaceError) as e:
                reasons[i] = str(e)
        trajectories = {i: sample_solution(robot, paths[i], solutions[i], args.rate)
                        for i in np.flatnonzero(feasible)} if args.out_dir else {}
    else:
        values, feasible, reasons, trajectories = _batch_within_limits(
            robot, paths, args, actuators, weights, limits, velocity)
    if args.duration is None:
        print(f"minimum-time time scaling of {n} paths: |Q_j| <= {limits} N on "
              f"{','.join(f'Q{j}' for j in actuators)}, {args.nodes} intervals")
    else:
        print(f"minimum-peak time scaling of {n} paths: T = {args.duration:.6g} s, "
              f"{args.nodes} intervals")
    column = "duration" if args.duration is None else "peak"
    rows = {"path": np.arange(n), column: [float(values[i]) if feasible[i] else None for i in range(n)],
            "feasible": feasible.astype(int), "reason": reasons}
    if args.out_dir is not None:
        folder = Path(args.out_dir)
        folder.mkdir(parents=True, exist_ok=True)
        for i, traj in trajectories.items():
            write_csv(folder / f"path_{i:05d}.csv", trajectory_columns(traj), finite=True)
    write_table(args.out, rows)
    print(f"{int(feasible.sum())} of {n} paths feasible; wrote {args.out}"
          + (f" and {len(trajectories)} trajectories in {args.out_dir}" if args.out_dir else ""))
    return 0


def _timing(args) -> int:
    from .sampling import sample_paper_profile, sample_solution, solve_within_limits
    from .timing import DurationTooShort, TimingError, minimize_peak, minimize_time

    _check_options(args)
    if args.paths is not None:
        return _timing_paths(args)
    if args.out_dir is not None:
        raise InputError("--out-dir applies to --paths only")
    robot = robot_from_args(args)
    path, source = _load_path(args.path)
    actuators, weights, limits, velocity = _timing_options(args)
    names = ",".join(f"Q{j}" for j in actuators)
    used = limits

    def fastest(lim):
        return minimize_time(robot, path, lim, actuators, args.nodes, args.hessian,
                             method=args.method, velocity_limits=velocity)

    if args.duration is not None:
        print(f"minimum-peak time scaling of {source}: T = {args.duration:.6g} s, "
              f"actuators {names}, {args.nodes} intervals")

        def solve(lim):
            return minimize_peak(robot, path, args.duration, actuators, weights, lim, args.nodes,
                                 args.hessian, method=args.method, velocity_limits=velocity)

        if limits is None:
            try:
                sol = solve(None)
            except TimingError as e:
                raise TimingError(f"{e}{_short_duration_hint(robot, path, actuators, args)}") from None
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
    print(f"{'IPOPT' if sol.method == 'ipopt' else 'reachability'}: {sol.status}, "
          f"{sol.iterations} {'iterations' if sol.method == 'ipopt' else 'rounds'}, "
          f"{sol.solve_time:.3g} s"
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
    vias = [_pose(v, "--via") for v in args.via or ()]
    for k, via in enumerate(vias, 1):
        _check_via(robot, via, k, limits)
    sol = optimize_free(robot, _pose(args.start, "--start"), _pose(args.end, "--end"),
                        args.duration, vias, actuators,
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
        write_csv(args.out, trajectory_columns(sol.trajectory), finite=True)
        print(f"wrote {args.out}")
    return 0


def _add_limit_options(p) -> None:
    """The joint and workspace limits shared by ``optimize free`` and ``optimize excite``."""
    p.add_argument("--stroke-min", help="lower joint limits q1..q6 [m] (1 or 6 values)")
    p.add_argument("--stroke-max", help="upper joint limits q1..q6 [m] (1 or 6 values)")
    p.add_argument("--max-velocity", help="joint speed limits |qdot1..6| [m/s] (1 or 6 values)")
    p.add_argument("--min-rod-sine", type=float, default=0.1, help="workspace margin (default 0.1)")


def _add_output_options(p, plot: str | None = None) -> None:
    """--robot, --rate, --out and (with ``plot``, the figure's content) --plot of a subcommand."""
    add_robot_option(p)
    p.add_argument("--rate", type=float, default=1000.0, help="output sample rate [Hz] (default 1000)")
    p.add_argument("--out", help="output CSV")
    if plot:
        p.add_argument("--plot", help=f"output figure (PNG): {plot}")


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
        "force limits (--max-force alone). Convex (TOPP-RA variables), solved by reachability "
        "analysis (default) or IPOPT; --paths FILE.npz time-scales many paths at once. Output "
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
    t.add_argument("--max-velocity", help="joint velocity limits |dq_j/dt| <= v_j [m/s] on "
                   "q1..q6 (1 or 6 values; reachability only), checked at the solver's points")
    t.add_argument("--nodes", type=int, default=200, help="intervals of the path (default 200)")
    t.add_argument("--method", choices=("reachability", "ipopt"), default="reachability",
                   help="solver: reachability analysis (TOPP-RA's algorithm in JAX, default) or "
                   "IPOPT on the convex NLP")
    t.add_argument("--paths", help="an .npz with waypoints [n_paths, n_waypoints, 6]: time-scale "
                   "every path (splines as --path); --out gets one row per path")
    t.add_argument("--out-dir", help="with --paths: folder for the 1 kHz trajectory of every "
                   "feasible path (path_00000.csv, ...)")
    t.add_argument("--hessian", choices=("exact", "limited-memory"), default="exact",
                   help="IPOPT Hessian (default exact)")
    _add_output_options(t, plot="optimised forces against the paper's profile")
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
    _add_limit_options(f)
    f.add_argument("--max-tilt", type=float, default=None,
                   help="largest platform tilt from horizontal [rad] (default: no limit)")
    f.add_argument("--min-conditioning", type=float, default=0.05,
                   help="singularity margin of the multiplier system (default 0.05)")
    f.add_argument("--control-points", type=int, default=12, help="B-spline control points (default 12)")
    f.add_argument("--samples", type=int, default=80, help="collocation times (default 80)")
    _add_output_options(f, plot="optimised forces against the baseline")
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
    _add_limit_options(x)
    x.add_argument("--max-tilt", type=float, default=0.5,
                   help="largest platform tilt from horizontal [rad] (default 0.5; the regressor's "
                        "conditioning otherwise pulls the platform towards 90 deg)")
    x.add_argument("--min-conditioning", type=float, default=0.05,
                   help="singularity margin of the multiplier system (default 0.05)")
    x.add_argument("--control-points", type=int, default=14, help="B-spline control points (default 14)")
    x.add_argument("--samples", type=int, default=60, help="collocation times (default 60)")
    x.add_argument("--max-iter", type=int, default=80, help="IPOPT iterations per round (default 80)")
    _add_output_options(x)
    x.set_defaults(func=_excite)
