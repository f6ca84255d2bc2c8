"""Time-optimal and peak-optimal time scaling of a fixed path (reachability analysis or IPOPT).

Discretisation (TOPP-RA style): nodes s_k = k / N, k = 0..N; b_k = sdot^2 at the nodes and a
constant a_k = sddot on interval k, so b_{k+1} - b_k = 2 a_k ds exactly and the interval lasts
2 ds / (sqrt(b_k) + sqrt(b_{k+1})). Rest to rest: b_0 = b_N = 0. The forces
Q = m a + c b + g (:mod:`trajopt.path_dynamics`, from JAX) are affine in (a, b) and b is linear in
s on an interval, so each interval is checked at its two ends and its midpoint (with its own
a_k): the forces between these points differ from the constraint only by the curvature of
m, c, g, O(ds^2).

The duration is written convexly with speeds e_k <= sqrt(b_k) (as e_k^2 <= b_k) and
sum 2 ds / (e_k + e_{k+1}) (Verscheure et al. 2009), so both problems are convex and IPOPT finds
the global optimum:

- :func:`minimize_peak`: min z s.t. |Q_j| / w_j <= z on the chosen actuators, duration <= T
  (+ optional |Q_j| <= Q_max_j);
- :func:`minimize_time`: min duration s.t. |Q_j| <= Q_max_j (its dual: the minimum time at the
  optimal peak of :func:`minimize_peak` is T).

Variables are scaled by a time scale t_s (b~ = b t_s^2, a~ = a t_s^2) so the NLP is O(1). Each NLP
is built once per (N, actuators, kind) and cached; the path, robot, weights and limits are
parameters. When more time would not lower the peak (the duration constraint is slack, e.g. a
static load sets the peak), a second solve with duration = T and e_k = sqrt(b_k) returns a motion
of exactly T at the same optimal peak.

With friction the force is no longer affine in (a, b): e_k^2 = b_k becomes an equality and the
viscous and tanh Coulomb terms enter at speed e_k, so the problem is solved locally (``convex``
is False). On an interval where dq_j/ds changes sign the Coulomb force switches between the
checks, so there it enters as +-|coulomb_j| (a conservative bound) instead.

Two solvers of the same discretised problem (``method``):

- "reachability" (default): TOPP-RA's backward/forward passes in JAX
  (:mod:`trajopt.reachability`). Minimum time directly; minimum peak by its dual, the smallest z
  whose minimum time at limits z w_j is <= T. The greedy forward pass is the optimum wherever
  every stage's feasible set in (b_k, b_k+1) is closed under the componentwise maximum; near
  zero-inertia points (|c_j| > |m_j| / (2 ds)) it is not, and the duration exceeds the convex
  optimum by O(ds^3) relative; below :data:`EXACT_BELOW` intervals (or with ``exact=True``) the
  profile is therefore polished to the convex optimum by a barrier method. Friction:
  fixed-point iteration on the speed profile (friction linearised in b at the previous
  profile's speeds, the same Coulomb and viscous model as above); the fixed point meets the
  limits with the friction of its own speeds.
- "ipopt": the convex NLP above (global optimum; a local one with friction).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence

import numpy as np

from ttrs_jax.checks import check_actuators, check_range
from ttrs_jax.errors import DurationTooShort, InputError, TimingError
from ttrs_jax.workspace import WorkspaceError, invalid_reason

from .path_dynamics import batched_path_dynamics, has_friction


@dataclasses.dataclass(frozen=True)
class TimingSolution:
    """Result of :func:`minimize_peak` or :func:`minimize_time`.

    problem: "peak" or "time". s: [N + 1] nodes. b: [N + 1] sdot^2 [1/s^2]. a: [N] sddot on each
    interval [1/s^2]. duration: T of this time scaling [s] (from b). peak: max |Q_j| / w_j over the
    chosen actuators at the constraint points, friction included as the constraints have it
    (+-|coulomb_j| where it switches) [N, or N / w]. actuators: 1-based indices.
    weights: [len(actuators)]. force_limits: [len(actuators)] or None. status: IPOPT's return
    status. iterations: IPOPT iterations. solve_time: wall time of the IPOPT call(s) [s].
    convex: False when friction made the problem non-convex (local optimum). time_multiplier:
    multiplier of the duration constraint (min-peak: -dz/dT, the peak's sensitivity).
    nlp: the :class:`TimingNLP` solved; x, lam_g, lam_x, p, lbg, ubg, lbx, ubx: its primal-dual
    solution and data (CasADi's sign convention), for KKT checks (None for "reachability").
    method: "reachability" or "ipopt". target_duration: the requested T of a min-peak problem
    (None for min-time).
    For "reachability", status is "Solve_Succeeded", iterations counts the friction iterations
    (min-time) or the rounds of the dual search (min-peak), and time_multiplier is -dz/dT from
    the slope of phi through the search's two points nearest the root.
    """

    problem: str
    s: np.ndarray
    b: np.ndarray
    a: np.ndarray
    duration: float
    peak: float
    actuators: tuple[int, ...]
    weights: np.ndarray
    force_limits: np.ndarray | None
    status: str
    iterations: int
    solve_time: float
    convex: bool
    time_multiplier: float
    nlp: TimingNLP | None = None
    x: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    p: np.ndarray | None = None
    lbg: np.ndarray | None = None
    ubg: np.ndarray | None = None
    lbx: np.ndarray | None = None
    ubx: np.ndarray | None = None
    method: str = "ipopt"
    target_duration: float | None = None


@dataclasses.dataclass
class TimingNLP:
    """One CasADi/IPOPT problem of N intervals (built by :func:`timing_nlp`).

    nlp: {"x", "p", "f", "g"} MX expressions. solver: ``casadi.nlpsol`` IPOPT instance.
    rows: {name: slice} of the constraint vector g. n_points: 2 N + 1 force points.
    check_forces: ``casadi.Function`` (x, p) -> (Q [3N, 6], Coulomb spread [3N, 6]) at the
    constraint points, as the constraints see them (friction included).
    """

    nodes: int
    actuators: tuple[int, ...]
    limit_actuators: tuple[int, ...]
    objective: str
    friction: bool
    nlp: dict
    solver: object
    rows: dict
    n_points: int
    check_forces: object


def _index_points(nodes: int):
    """(interval, point index into the 2N+1 points) of the 3N force checks of each interval."""
    k = np.repeat(np.arange(nodes), 3)
    point = 2 * k + np.tile(np.arange(3), nodes)
    return k, point


@functools.lru_cache(maxsize=16)
def timing_nlp(nodes: int, actuators: tuple[int, ...], limit_actuators: tuple[int, ...],
               objective: str, friction: bool, hessian: str = "exact", max_iter: int = 3000,
               tol: float = 1e-10) -> TimingNLP:
    """Build (once, cached) the NLP for ``objective`` "peak" or "time" on ``nodes`` intervals.

    x = [b~ (N+1), a~ (N), e~ (N+1), z (peak only)]. p = [t_s, m (P*6), c (P*6), g (P*6),
    1/w (6), 1/Q_max (6), coulomb (6), viscous (6), v_s, dq/ds (P*6), spread (3N*6)] with
    P = 2N + 1 points s = 0, ds/2, ds, ... (row-major [P, 6]); spread per interval check.
    """
    import casadi as ca

    sym = ca.MX  # vectorised MX: fast to build and differentiate (SX scalar graphs are not)
    n, n_pts = nodes, 2 * nodes + 1
    ds = 1.0 / n
    b, a, e = sym.sym("b", n + 1), sym.sym("a", n), sym.sym("e", n + 1)
    parts = [b, a, e]
    z = None
    if objective == "peak":
        z = sym.sym("z")
        parts.append(z)
    x = ca.vertcat(*parts)

    ts, v_s = sym.sym("t_s"), sym.sym("v_s")
    m, c, g0 = sym.sym("m", n_pts * 6), sym.sym("c", n_pts * 6), sym.sym("g", n_pts * 6)
    inv_w, inv_lim = sym.sym("inv_w", 6), sym.sym("inv_lim", 6)
    coulomb, viscous = sym.sym("coulomb", 6), sym.sym("viscous", 6)
    rates, spread = sym.sym("rates", n_pts * 6), sym.sym("spread", 3 * n * 6)
    p = ca.vertcat(ts, m, c, g0, inv_w, inv_lim, coulomb, viscous, v_s, rates, spread)

    # Constant maps from the variables and points to the 3N checks (start, middle, end of
    # each interval k, with a_k): b at the checks, a at the checks, point values at the checks.
    ks, pts = _index_points(n)
    rows_idx = np.arange(3 * n)
    theta = pts - 2 * ks  # 0, 1, 2
    b_map = np.zeros((3 * n, n + 1))
    b_map[rows_idx, ks] += np.where(theta == 0, 1.0, np.where(theta == 1, 0.5, 0.0))
    b_map[rows_idx, ks + 1] += np.where(theta == 2, 1.0, np.where(theta == 1, 0.5, 0.0))
    a_map = np.zeros((3 * n, n))
    a_map[rows_idx, ks] = 1.0
    point_map = np.zeros((3 * n, n_pts))
    point_map[rows_idx, pts] = 1.0
    b_map, a_map, point_map = (ca.DM(ca.sparsify(ca.DM(v))) for v in (b_map, a_map, point_map))
    b_chk, a_chk = ca.mtimes(b_map, b), ca.mtimes(a_map, a)
    if friction:  # speed: e at the ends of an interval, sqrt(mean(e_k^2, e_k+1^2)) between
        end_map = np.where(theta[:, None] == 1, 0.0, np.asarray(ca.DM(b_map)))
        mid_map = np.zeros((n, n + 1))
        mid_map[np.arange(n), np.arange(n)] = mid_map[np.arange(n), np.arange(1, n + 1)] = 0.5
        scatter = np.zeros((3 * n, n))
        scatter[rows_idx[theta == 1], np.arange(n)] = 1.0
        end_map, mid_map, scatter = (ca.DM(ca.sparsify(ca.DM(v))) for v in (end_map, mid_map, scatter))
        speed_chk = ca.mtimes(end_map, e) + ca.mtimes(scatter, ca.sqrt(ca.mtimes(mid_map, e**2)))
    m_pts, c_pts, g_pts = (ca.reshape(v, 6, n_pts) for v in (m, c, g0))  # [6, P]: actuator rows
    r_pts = ca.reshape(rates, 6, n_pts)
    w_chk = ca.reshape(spread, 6, 3 * n)

    def force(j):
        """(Q_j, its Coulomb uncertainty) at the 3N checks. Where dq_j/ds changes sign on an
        interval the Coulomb force switches between the checks: there it enters as
        +-|coulomb_j| (spread) instead of its tanh."""
        mj, cj, gj = (ca.mtimes(point_map, v[j, :].T) for v in (m_pts, c_pts, g_pts))
        q = (mj * a_chk + cj * b_chk) / ts**2 + gj
        if not friction:
            return q, 0.0
        qd = ca.mtimes(point_map, r_pts[j, :].T) * speed_chk / ts
        w = w_chk[j, :].T
        sure = 1 - ca.sign(w)  # spread >= 0
        return q + sure * coulomb[j] * ca.tanh(qd / v_s) + viscous[j] * qd, w

    rows, g = {}, []

    def add(name, expr):
        start = sum(int(v.shape[0]) for v in g)
        rows[name] = slice(start, start + int(expr.shape[0]))
        g.append(expr)

    add("continuity", b[1:] - b[:-1] - 2 * ds * a)
    add("speed", e[1:-1] ** 2 - b[1:-1])
    duration = ts * ca.sum1(2 * ds / (e[:-1] + e[1:]))
    if objective == "peak":
        add("duration", duration)
        forces = [force(j - 1) for j in actuators]
        add("peak_upper", ca.vertcat(*[(q + w) * inv_w[j - 1] - z
                                       for (q, w), j in zip(forces, actuators, strict=True)]))
        add("peak_lower", ca.vertcat(*[(q - w) * inv_w[j - 1] + z
                                       for (q, w), j in zip(forces, actuators, strict=True)]))
        f = z
    else:
        f = duration
    if limit_actuators:
        forces = [force(j - 1) for j in limit_actuators]
        add("limits_upper", ca.vertcat(*[(q + w) * inv_lim[j - 1]
                                         for (q, w), j in zip(forces, limit_actuators, strict=True)]))
        add("limits_lower", ca.vertcat(*[(q - w) * inv_lim[j - 1]
                                         for (q, w), j in zip(forces, limit_actuators, strict=True)]))
    nlp = {"x": x, "p": p, "f": f, "g": ca.vertcat(*g)}
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": tol,
        "ipopt.max_iter": max_iter,
        "ipopt.hessian_approximation": hessian,
        "ipopt.bound_relax_factor": 0.0,  # feasible to rounding, as the KKT test checks
    }
    solver = ca.nlpsol("timing", "ipopt", nlp, opts)
    all_forces = [force(j) for j in range(6)]  # (Q_j, spread_j); spread 0.0 without friction
    check_forces = ca.Function("timing_forces", [x, p], [ca.horzcat(*[q for q, _ in all_forces]),
                                                         ca.horzcat(*[0 * q + w for q, w in all_forces])])
    return TimingNLP(n, tuple(actuators), tuple(limit_actuators), objective, friction, nlp,
                     solver, rows, n_pts, check_forces)


def path_coefficients(robot, path, nodes: int):
    """[m, c, g, dq/ds], each [2N + 1, 6] (float64), at the points s = 0, ds/2, ..., 1 of
    ``nodes`` = N intervals (:mod:`trajopt.path_dynamics`). Raises :class:`WorkspaceError` naming
    the first point out of the workspace or singular."""
    import jax.numpy as jnp

    s = np.linspace(0.0, 1.0, 2 * nodes + 1)
    dyn = batched_path_dynamics(robot, path, jnp.asarray(s, dtype=robot.dtype))
    valid = np.asarray(dyn.valid)
    if not valid.all():
        i = int(np.flatnonzero(~valid)[0])
        reason = invalid_reason(np.asarray(dyn.rod_cosines)[i], np.asarray(dyn.rod_sines)[i],
                                np.asarray(dyn.conditioning)[i]) or "invalid"
        raise WorkspaceError(f"path: pose at s = {s[i]:.6g} is {reason}")
    out = [np.asarray(v, dtype=float) for v in (dyn.m, dyn.c, dyn.g, dyn.joint_rates)]
    for v in out:
        if not np.all(np.isfinite(v)):
            raise WorkspaceError("path: the dynamics along the path are not finite")
    return out


def _sine_profile(nodes: int):
    """Scaled (b~, a~, e~) of s(tau) = (1 - cos(pi tau)) / 2 on tau in [0, 1]: e~ = pi sqrt(s(1-s))."""
    s = np.linspace(0.0, 1.0, nodes + 1)
    b = np.pi**2 * s * (1 - s)
    a = np.diff(b) * nodes / 2
    return b, a, np.sqrt(b) * (1 - 1e-6)


def _scaled_forces(coef, b, a, ts):
    """Frictionless Q [3N, 6] at the constraint points for scaled b~, a~ and time scale ts."""
    m, c, g, _ = coef
    n = a.size
    k, point = _index_points(n)
    bb = np.where(point == 2 * k, b[k], np.where(point == 2 * k + 2, b[k + 1], 0.5 * (b[k] + b[k + 1])))
    return (m[point] * a[k, None] + c[point] * bb[:, None]) / ts**2 + g[point]


def _parameters(robot, coef, ts, inv_w, inv_lim):
    m, c, g, rates = coef
    return np.concatenate([
        [ts], m.ravel(), c.ravel(), g.ravel(), inv_w, inv_lim,
        np.asarray(robot.coulomb_friction, dtype=float), np.asarray(robot.viscous_friction, dtype=float),
        [float(robot.friction_smoothing_velocity)], rates.ravel(),
        _coulomb_spread(robot, rates).ravel(),
    ])


def _coulomb_spread(robot, rates):
    """[3N, 6]: |coulomb_j| at the checks of intervals where dq_j/ds changes sign (or vanishes),
    else 0."""
    n = (rates.shape[0] - 1) // 2
    k, point = _index_points(n)
    per_interval = np.stack([rates[0:-1:2], rates[1::2], rates[2::2]], axis=1)  # [N, 3, 6]
    scale = np.abs(rates).max(axis=0) + 1e-300
    lo, hi = per_interval.min(axis=1), per_interval.max(axis=1)
    switches = (lo <= 1e-9 * scale) & (hi >= -1e-9 * scale)  # a zero of dq_j/ds in the interval
    return np.where(switches[k], np.abs(np.asarray(robot.coulomb_friction, dtype=float)), 0.0)


def _bounds(nlp: TimingNLP, duration_bound, duration_equal=False):
    """lbx, ubx, lbg, ubg for the NLP."""
    n = nlp.nodes
    nx = 3 * n + 2 + (1 if nlp.objective == "peak" else 0)
    lbx, ubx = np.zeros(nx), np.full(nx, np.inf)
    for i in (0, n, 2 * n + 1, 3 * n + 1):  # b_0, b_N, e_0, e_N
        ubx[i] = 0.0
    lbx[n + 1:2 * n + 1] = -np.inf  # a is free
    ng = int(nlp.nlp["g"].shape[0])
    lbg, ubg = np.full(ng, -np.inf), np.zeros(ng)
    lbg[nlp.rows["continuity"]] = 0.0
    if nlp.friction:
        lbg[nlp.rows["speed"]] = 0.0
    if nlp.objective == "peak":
        ubg[nlp.rows["duration"]] = duration_bound
        if duration_equal:  # and e_k = sqrt(b_k), so that the motion itself lasts T
            lbg[nlp.rows["duration"]] = duration_bound
            lbg[nlp.rows["speed"]] = 0.0
        lbg[nlp.rows["peak_lower"]], ubg[nlp.rows["peak_lower"]] = 0.0, np.inf
    if "limits_upper" in nlp.rows:
        lbg[nlp.rows["limits_upper"]], ubg[nlp.rows["limits_upper"]] = -np.inf, 1.0
        lbg[nlp.rows["limits_lower"]], ubg[nlp.rows["limits_lower"]] = -1.0, np.inf
    return lbx, ubx, lbg, ubg


def _run(nlp, x0, p, bounds):
    lbx, ubx, lbg, ubg = bounds
    start = time.perf_counter()
    sol = nlp.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - start
    stats = nlp.solver.stats()
    return sol, stats, elapsed


def _duration(b, nodes):
    e = np.sqrt(np.maximum(b, 0.0))
    return float(np.sum(2.0 / nodes / (e[:-1] + e[1:])))


def _solution(problem, nlp, sol, stats, elapsed, iters, ts, bounds, p, actuators, weights,
              limits):
    n = nlp.nodes
    x = np.asarray(sol["x"], dtype=float).ravel()
    b, a = x[: n + 1] / ts**2, x[n + 1: 2 * n + 1] / ts**2
    b = np.maximum(b, 0.0)
    lam_g = np.asarray(sol["lam_g"], dtype=float).ravel()
    if problem == "peak":
        peak = float(x[-1])
    else:  # |Q_j| + Coulomb spread at the constraint points, as the limits see them
        q, spread = (np.asarray(v, dtype=float) for v in nlp.check_forces(x, p))
        idx = np.asarray(actuators) - 1
        peak = float(np.max((np.abs(q) + spread)[:, idx] / weights))
    mult = float(lam_g[nlp.rows["duration"]][0]) if problem == "peak" else float("nan")
    lbx, ubx, lbg, ubg = bounds
    return TimingSolution(
        problem=problem, s=np.linspace(0, 1, n + 1), b=b, a=a, duration=_duration(b, n), peak=peak,
        actuators=tuple(actuators), weights=weights, force_limits=limits,
        status=str(stats["return_status"]), iterations=iters, solve_time=elapsed,
        convex=not nlp.friction, time_multiplier=mult, nlp=nlp, x=x, lam_g=lam_g,
        lam_x=np.asarray(sol["lam_x"], dtype=float).ravel(), p=p, lbg=lbg, ubg=ubg, lbx=lbx, ubx=ubx,
        method="ipopt",
        target_duration=float(ubg[nlp.rows["duration"]][0]) if problem == "peak" else None,
    )


def _limit_vector(actuators, limits):
    inv = np.zeros(6)
    if limits is not None:
        inv[np.asarray(actuators) - 1] = 1.0 / limits
    return inv


def _minimize_peak_ipopt(robot, path, duration, actuators, weights, limits, nodes, hessian,
                         max_iter) -> TimingSolution:
    coef = path_coefficients(robot, path, int(nodes))
    friction = has_friction(robot)
    nlp = timing_nlp(int(nodes), actuators, actuators if limits is not None else (), "peak",
                     friction, hessian, int(max_iter))
    inv_w = np.zeros(6)
    inv_w[np.asarray(actuators) - 1] = 1.0 / weights
    ts = duration
    p = _parameters(robot, coef, ts, inv_w, _limit_vector(actuators, limits))
    b0, a0, e0 = _sine_profile(int(nodes))
    forces = _scaled_forces(coef, b0, a0, ts)
    z0 = float(np.max(np.abs(forces[:, np.asarray(actuators) - 1]) / weights))
    x0 = np.concatenate([b0, a0, e0, [z0]])
    bounds = _bounds(nlp, duration)
    sol, stats, elapsed = _run(nlp, x0, p, bounds)
    iters = int(stats["iter_count"])
    if stats["success"]:
        x = np.asarray(sol["x"]).ravel()
        if _duration(x[: nlp.nodes + 1], nlp.nodes) * ts < duration * (1 - 1e-7):
            # The peak does not fall with more time (e.g. gravity dominates): keep the optimal
            # peak and stretch the motion to exactly T (duration as an equality, warm start).
            bounds = _bounds(nlp, duration, duration_equal=True)
            sol, stats, more = _run(nlp, x, p, bounds)
            iters, elapsed = iters + int(stats["iter_count"]), elapsed + more
    if not stats["success"]:
        status = stats["return_status"]
        if limits is not None and status in ("Infeasible_Problem_Detected", "Restoration_Failed",
                                              "Local_Infeasibility"):
            hint = ""
            try:
                fastest = minimize_time(robot, path, limits, actuators, int(nodes), hessian, max_iter,
                                        method="ipopt")
                hint = f"; the force limits need at least {fastest.duration:.6g} s"
            except TimingError:
                hint = "; the force limits admit no motion along this path"
            raise DurationTooShort(f"duration {duration:g} s is too short for the force limits "
                                   f"(IPOPT: {status})", hint)
        raise TimingError(f"minimum-peak time scaling failed: IPOPT ended with {status} "
                          f"after {iters} iterations")
    return _solution("peak", nlp, sol, stats, elapsed, iters, ts, bounds, p, actuators, weights,
                     limits)


def _time_scale_guess(coef, actuators, limits, nodes):
    """Duration at which the sine profile just meets the limits (bisection), else 1 s."""
    b0, a0, _ = _sine_profile(nodes)
    idx = np.asarray(actuators) - 1

    def ratio(ts):
        return float(np.max(np.abs(_scaled_forces(coef, b0, a0, ts)[:, idx]) / limits))

    lo, hi = 1e-3, 1e3
    if ratio(hi) > 1:
        return 1.0
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if ratio(mid) > 1 else (lo, mid)
    return hi


def _minimize_time_ipopt(robot, path, limits, actuators, nodes, hessian, max_iter):
    coef = path_coefficients(robot, path, int(nodes))
    friction = has_friction(robot)
    nlp = timing_nlp(int(nodes), actuators, actuators, "time", friction, hessian, int(max_iter))
    ts = _time_scale_guess(coef, actuators, limits, int(nodes))
    p = _parameters(robot, coef, ts, np.zeros(6), _limit_vector(actuators, limits))
    b0, a0, e0 = _sine_profile(int(nodes))
    bounds = _bounds(nlp, None)
    sol, stats, elapsed = _run(nlp, np.concatenate([b0, a0, e0]), p, bounds)
    if not stats["success"]:
        status = stats["return_status"]
        why = (" (the force limits admit no motion along this path)"
               if status in ("Infeasible_Problem_Detected", "Local_Infeasibility",
                             "Restoration_Failed") else "")
        raise TimingError(f"minimum-time time scaling failed: IPOPT ended with {status} after "
                          f"{int(stats['iter_count'])} iterations{why}")
    return _solution("time", nlp, sol, stats, elapsed, int(stats["iter_count"]), ts, bounds, p,
                     actuators, np.ones(len(actuators)), limits)


METHODS = ("reachability", "ipopt")
"""Solvers of :func:`minimize_time` and :func:`minimize_peak`: "reachability" (default, TOPP-RA's
algorithm in JAX, :mod:`trajopt.reachability`) or "ipopt" (the convex NLP above)."""


EXACT_BELOW = 200
"""Below this many intervals, method "reachability" polishes its greedy profiles to the convex
optimum by default (see :func:`resolve_exact`)."""


def resolve_exact(exact: bool | None, nodes: int) -> bool:
    """``exact`` of the reachability method: True polishes every greedy profile to the convex
    optimum of the same discretised problem (:func:`trajopt.reachability.polish_profile`, the
    "ipopt" method's optimum; several times the greedy cost; without friction only). The greedy
    profile (TOPP-RA's) exceeds that optimum by O(ds^3) relative near zero-inertia points, which
    matters at few intervals (``benchmarks/results.md``, time scaling). None (default): True
    below :data:`EXACT_BELOW` intervals."""
    return int(nodes) < EXACT_BELOW if exact is None else bool(exact)


def _common_checks(nodes, method, velocity_limits, path_speeds):
    if int(nodes) < 2:
        raise InputError(f"nodes must be >= 2, got {nodes}")
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if velocity_limits is not None:
        v = np.asarray(velocity_limits, dtype=float).reshape(-1)
        v = np.repeat(v, 6) if v.size == 1 else v
        if v.size != 6:
            raise InputError(f"velocity limits: give 1 or 6 values, got {v.size}")
        velocity_limits = check_range("velocity limits", v, 0.0, above=True)
    speeds = np.asarray(check_range("path speeds", path_speeds, 0.0), dtype=float).reshape(-1)
    if speeds.size != 2:
        raise InputError(f"path speeds: give (sdot at s = 0, sdot at s = 1), got {speeds.size} values")
    if method == "ipopt" and (velocity_limits is not None or np.any(speeds != 0)):
        raise InputError("velocity limits and end speeds need method='reachability'")
    return velocity_limits, speeds


def minimize_peak(robot, path, duration: float, actuators: Sequence[int] = (1, 2, 3),
                  weights=None, force_limits=None, nodes: int = 200, hessian: str = "exact",
                  max_iter: int = 3000, method: str = "reachability",
                  velocity_limits=None, exact: bool | None = None) -> TimingSolution:
    """Rest-to-rest time scaling of ``path`` over ``duration`` [s] minimising max |Q_j| / w_j.

    actuators: 1-based actuator numbers whose peak is minimised. weights: w_j (default 1).
    force_limits: optional |Q_j| <= Q_max_j [N] on the same actuators; a duration too short for
    them raises :class:`DurationTooShort` naming the minimum duration at the nodes.
    method: "reachability" (default): the smallest z with minimum time at limits min(z w_j, Q_max_j)
    <= T (minimum time falls monotonically with z), found by a safeguarded root search in one
    jitted call (:func:`trajopt.reachability.minimum_peak_scaling`); the fastest motion at that z
    is then slowed uniformly to last exactly T (b and a scaled by one factor, a convex
    combination with rest, so the forces stay within the limits wherever rest is within them).
    "ipopt": the convex NLP (``hessian``, ``max_iter`` apply to it only). velocity_limits:
    |qdot_j| <= v_j [m/s] on the joints q1..q6 (1 or 6 values; reachability only). exact: see
    :func:`resolve_exact`. Raises :class:`TimingError` when the solver
    fails, :class:`WorkspaceError` for a path leaving the workspace.
    """
    duration = float(check_range("duration", duration, 0.0, above=True))
    velocity_limits, _ = _common_checks(nodes, method, velocity_limits, (0.0, 0.0))
    actuators, weights = check_actuators(actuators, weights, "weights")
    weights = np.ones(len(actuators)) if weights is None else weights
    _, limits = check_actuators(actuators, force_limits, "force limits")
    if method == "ipopt":
        return _minimize_peak_ipopt(robot, path, duration, actuators, weights, limits, nodes,
                                    hessian, max_iter)
    return _minimize_peak_reachability(robot, path, duration, actuators, weights, limits,
                                       int(nodes), velocity_limits, resolve_exact(exact, nodes))


def minimize_time(robot, path, force_limits, actuators: Sequence[int] = (1, 2, 3),
                  nodes: int = 200, hessian: str = "exact", max_iter: int = 3000,
                  method: str = "reachability", velocity_limits=None,
                  path_speeds=(0.0, 0.0), exact: bool | None = None) -> TimingSolution:
    """Fastest time scaling of ``path`` with |Q_j| <= Q_max_j [N] on ``actuators``.

    The dual of :func:`minimize_peak`: with Q_max = w z* it returns the duration T of that
    problem. method: "reachability" (default, :mod:`trajopt.reachability`) or "ipopt" (the convex
    NLP; ``hessian``, ``max_iter`` apply to it only). velocity_limits: |qdot_j| <= v_j [m/s] on
    the joints q1..q6 (1 or 6 values). path_speeds: (sdot at s = 0, sdot at s = 1) [1/s], rest to
    rest by default. The last two need "reachability". exact: see :func:`resolve_exact`. Raises
    :class:`TimingError` when the limits admit no motion (naming the node whose controllable set
    is empty) or the solver fails.
    """
    velocity_limits, speeds = _common_checks(nodes, method, velocity_limits, path_speeds)
    actuators, limits = check_actuators(actuators, force_limits, "force limits")
    if limits is None:
        raise InputError("minimum-time needs force limits")
    if method == "ipopt":
        return _minimize_time_ipopt(robot, path, limits, actuators, nodes, hessian, max_iter)
    return _minimize_time_reachability(robot, path, limits, actuators, int(nodes),
                                       velocity_limits, speeds, resolve_exact(exact, nodes))


# --- reachability (trajopt.reachability) -------------------------------------------------------


def _per_check(x):
    """[2N + 1, ...] -> [N, 3, ...] (NumPy twin of :func:`trajopt.reachability.per_check`)."""
    return np.stack([x[0:-1:2], x[1::2], x[2::2]], axis=1)


def reachability_data(robot, coef, actuators):
    """(m, c, g [2N + 1, n] of the n ``actuators``, :class:`trajopt.reachability.Friction` or None)
    from :func:`path_coefficients` ``coef``, friction modelled as :func:`timing_nlp` does."""
    from .reachability import Friction

    m, c, g, rates = coef
    idx = np.asarray(actuators) - 1
    friction = None
    if has_friction(robot):
        nodes = (rates.shape[0] - 1) // 2
        spread = _coulomb_spread(robot, rates).reshape(nodes, 3, 6)[:, :, idx]
        friction = Friction(_per_check(rates[:, idx]),
                            np.asarray(robot.coulomb_friction, dtype=float)[idx],
                            np.asarray(robot.viscous_friction, dtype=float)[idx],
                            np.asarray(float(robot.friction_smoothing_velocity)), spread)
    return m[:, idx], c[:, idx], g[:, idx], friction


def _solve_one(m, c, g, lower, upper, speed_cap, friction, b_start, b_end, exact=False):
    from .reachability import time_optimal_scaling, time_optimal_scaling_with_friction

    if friction is None:
        return time_optimal_scaling(m, c, g, lower, upper, speed_cap, b_start, b_end, exact=exact)
    return time_optimal_scaling_with_friction(m, c, g, lower, upper, friction, speed_cap,
                                              b_start, b_end)


@functools.cache
def _solvers():
    """(one minimum-time solve, one minimum-peak search, the forces of a profile), jitted once
    per process (eager, the small ones would compile every op)."""
    import jax

    from .reachability import minimum_peak_scaling, profile_forces

    return (jax.jit(_solve_one, static_argnames="exact"),
            jax.jit(minimum_peak_scaling, static_argnames="exact"), jax.jit(profile_forces))


def _as_jax(*values):
    import jax
    import jax.numpy as jnp

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype=dtype), values)


def _speed_cap(coef, velocity_limits):
    from .reachability import B_CAP, velocity_cap

    if velocity_limits is None:
        return np.full(coef[0].shape[0], B_CAP)
    return np.asarray(velocity_cap(*_as_jax(coef[3], velocity_limits)), dtype=float)


def _profile_peak(data, b, a, weights):
    """max |Q_j| / w_j at the checks of a profile b [N + 1], a [N], friction included as the
    constraints have it (Coulomb as +-spread where dq_j/ds changes sign)."""
    forces = _solvers()[2](*_as_jax(*data[:3], b, a, data[3]))
    return float(np.max(np.asarray(forces, dtype=float) / weights))


def _stage_message(stage, nodes):
    return f"the controllable set is empty at node {stage} (s = {stage / nodes:.4g})"


def _minimize_time_reachability(robot, path, limits, actuators, nodes, velocity_limits, speeds,
                                exact):
    coef = path_coefficients(robot, path, nodes)
    data = reachability_data(robot, coef, actuators)
    cap = _speed_cap(coef, velocity_limits)
    one = _solvers()[0]
    args = _as_jax(*data[:3], -limits, limits, cap, data[3], speeds[0] ** 2, speeds[1] ** 2)
    start = time.perf_counter()
    out = one(*args, exact=exact)
    out.b.block_until_ready()
    elapsed = time.perf_counter() - start
    if not bool(out.feasible):
        raise TimingError("minimum-time time scaling failed: the force limits admit no motion along "
                          f"this path ({_stage_message(int(out.failed_stage), nodes)})")
    if not bool(out.converged):
        raise TimingError(f"minimum-time time scaling failed: the friction iteration did not "
                          f"converge in {int(out.iterations)} iterations")
    b, a = np.asarray(out.b, dtype=float), np.asarray(out.a, dtype=float)
    return TimingSolution(
        problem="time", s=np.linspace(0, 1, nodes + 1), b=b, a=a, duration=float(out.duration),
        peak=_profile_peak(data, b, a, 1.0), actuators=tuple(actuators),
        weights=np.ones(len(actuators)), force_limits=limits, status="Solve_Succeeded",
        iterations=int(out.iterations), solve_time=elapsed, convex=data[3] is None,
        time_multiplier=float("nan"), method="reachability")


def _minimize_peak_reachability(robot, path, duration, actuators, weights, limits, nodes,
                                velocity_limits, exact):
    coef = path_coefficients(robot, path, nodes)
    data = reachability_data(robot, coef, actuators)
    cap = _speed_cap(coef, velocity_limits)
    search = _solvers()[1]
    q_max = np.full(len(actuators), np.inf) if limits is None else limits
    args = _as_jax(*data[:3], weights, q_max, duration, None, cap, data[3])
    start = time.perf_counter()
    out = search(*args, exact=exact)
    out.b.block_until_ready()
    elapsed = time.perf_counter() - start
    if not bool(out.feasible):
        t_limits = float(out.duration_at_limits)
        if limits is not None and not (t_limits <= duration):
            hint = (f"; the force limits need at least {t_limits:.6g} s" if np.isfinite(t_limits)
                    else "; the force limits admit no motion along this path")
            raise DurationTooShort(f"duration {duration:g} s is too short for the force limits", hint)
        raise TimingError("minimum-peak time scaling failed: no peak admits this duration")
    b, a = np.asarray(out.b, dtype=float), np.asarray(out.a, dtype=float)
    return TimingSolution(
        problem="peak", s=np.linspace(0, 1, nodes + 1), b=b, a=a, duration=_duration(b, nodes),
        peak=_profile_peak(data, b, a, weights), actuators=tuple(actuators),
        weights=weights, force_limits=limits, status="Solve_Succeeded",
        iterations=int(out.rounds), solve_time=elapsed, convex=data[3] is None,
        time_multiplier=float(out.multiplier), method="reachability", target_duration=duration)
