"""Time scaling of many paths in one call: :func:`batch_minimize_time` and :func:`batch_minimize_peak`.

Each path is the computation of :func:`trajopt.minimize_time` / :func:`trajopt.minimize_peak`
with ``method="reachability"`` (:mod:`trajopt.reachability`), with the coefficients m, c, g of
:mod:`trajopt.path_dynamics` computed on the device by the closed-form structure-of-arrays model
(:mod:`ttrs_jax.fast_dynamics`). The paths are streamed through every local device in chunks
(:func:`ttrs_jax.batch.map_chunked`). Nothing raises for an infeasible or invalid path: each
result has ``feasible``, ``valid`` and ``reasons()``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.errors import InputError

from .path_dynamics import has_friction
from .reachability import (
    Friction,
    coulomb_spread,
    duration_of,
    minimum_peak_scaling,
    per_check,
    profile_forces,
    time_optimal_scaling,
    time_optimal_scaling_with_friction,
    velocity_cap,
)
from .timing import resolve_exact


def _path_problem(valid, first_invalid, nodes: int) -> str | None:
    """The reason shared by both problems, or None: the path is invalid."""
    if not valid:
        return (f"the path leaves the workspace or meets a singularity at s = "
                f"{int(first_invalid) / (2 * nodes):.4g}")
    return None


class BatchTiming(NamedTuple):
    """Result of :func:`batch_minimize_time` for n paths (NumPy arrays, leading axis n).

    duration: [n] minimum time [s] (inf where infeasible). feasible: [n] bool (the limits admit a
    motion and, with friction, its iteration converged). failed_stage: [n]
    the node whose controllable set is empty (-1: none). valid: [n] bool, every point of the path
    in the workspace and away from singularities; first_invalid: [n] index of the first invalid
    point of the 2N + 1 (-1: none). converged: [n] the friction iteration converged (True without
    friction). iterations: [n] friction iterations. b: [n, N + 1], a: [n, N] the profiles
    [1/s^2]. peak: [n] max |Q_j| at the checks over the limited actuators, friction included [N].
    """

    duration: np.ndarray
    feasible: np.ndarray
    failed_stage: np.ndarray
    valid: np.ndarray
    first_invalid: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    b: np.ndarray
    a: np.ndarray
    peak: np.ndarray

    def reasons(self) -> list[str]:
        """One line per path: "ok", or why it has no time scaling."""
        nodes = self.a.shape[1]
        out = []
        for i in range(self.duration.shape[0]):
            problem = _path_problem(self.valid[i], self.first_invalid[i], nodes)
            k = int(self.failed_stage[i])
            if problem is None and k >= 0:
                problem = (f"the force limits admit no motion: the controllable set is empty at "
                           f"node {k} (s = {k / nodes:.4g})")
            elif problem is None and not self.converged[i]:
                problem = (f"the friction iteration did not converge in {int(self.iterations[i])} "
                           "iterations")
            out.append(problem or "ok")
        return out


class BatchPeak(NamedTuple):
    """Result of :func:`batch_minimize_peak` for n paths (NumPy arrays, leading axis n).

    peak: [n] minimum of max |Q_j| / w_j [N, or N / w] (inf where infeasible). duration: [n] the
    profile's duration [s] (the requested one where feasible). feasible, valid, first_invalid:
    as :class:`BatchTiming`. converged: [n] the search met its tolerance and the friction
    iteration converged. rounds: [n] rounds of the search
    (:class:`trajopt.reachability.PeakScaling`). b: [n, N + 1], a: [n, N] the profiles [1/s^2].
    duration_at_limits: [n] the minimum time at the force limits where the search reached them
    [s] (inf: not reached or no motion). multiplier: [n] -d peak / d duration.
    """

    peak: np.ndarray
    duration: np.ndarray
    feasible: np.ndarray
    valid: np.ndarray
    first_invalid: np.ndarray
    converged: np.ndarray
    rounds: np.ndarray
    b: np.ndarray
    a: np.ndarray
    duration_at_limits: np.ndarray
    multiplier: np.ndarray

    def reasons(self) -> list[str]:
        """One line per path: "ok", or why it has no time scaling of the duration."""
        nodes = self.a.shape[1]
        out = []
        for i in range(self.peak.shape[0]):
            problem = _path_problem(self.valid[i], self.first_invalid[i], nodes)
            if problem is None and not self.feasible[i]:
                t = float(self.duration_at_limits[i])
                problem = ("the duration is too short for the force limits"
                           + (f": they need at least {t:.6g} s" if np.isfinite(t) else
                              ": they admit no motion along this path"))
            elif problem is None and not self.converged[i]:
                problem = f"the peak search did not converge in {int(self.rounds[i])} rounds"
            out.append(problem or "ok")
        return out


class FastPathDynamics(NamedTuple):
    """m, c, g, joint_rates [P, 6] and valid [P] at P path parameters (see
    :class:`trajopt.path_dynamics.PathDynamics`)."""

    m: jax.Array
    c: jax.Array
    g: jax.Array
    joint_rates: jax.Array
    valid: jax.Array


def _coefficients_soa(robot, pose, d1, d2) -> FastPathDynamics:
    """:class:`FastPathDynamics` from pose, pose', pose'' [..., 6] (any batch shape)."""
    from ttrs_jax.fast_dynamics import inverse_dynamics_soa, stack_components

    from .path_dynamics import frictionless

    def soa(*motions):  # [6, k, ...]: the motions side by side, batch as the minor axes
        return jnp.moveaxis(jnp.stack(motions), -1, 0)

    zero = jnp.zeros_like(pose)
    # The pose is broadcast ([6, 1, ...]): the position-level work is done once for the three.
    out = inverse_dynamics_soa(frictionless(robot), soa(pose), soa(zero, zero, d1),
                               soa(zero, d1, d2))
    q = jnp.moveaxis(stack_components(out.actuator_forces), 0, -1)  # [3, ..., 6]
    rates = jnp.moveaxis(stack_components(out.actuated_velocities), 0, -1)[2]
    return FastPathDynamics(q[1] - q[0], q[2] - q[0], q[0], rates, jnp.all(out.valid, axis=0))


def fast_path_dynamics(robot, path, s) -> FastPathDynamics:
    """:func:`trajopt.path_dynamics.path_dynamics` at the path parameters s [P] through the
    closed-form structure-of-arrays model (:mod:`ttrs_jax.fast_dynamics`, equal to the reference
    to round-off): g = Q(pose, 0, 0), m = Q(pose, 0, pose') - g (Q is affine in pose_ddot),
    c = Q(pose, pose', pose'') - g, joint rates the joint velocities at pose_dot = pose'."""
    from .paths import path_derivatives

    return _coefficients_soa(robot, *jax.vmap(path_derivatives, (None, 0))(path, s))


def _one_path(robot, dyn: FastPathDynamics, idx, friction: bool):
    """(m, c, g [2N + 1, n] of the actuators idx, Friction or None, joint rates, valid [2N + 1])
    of one path, invalid points zeroed so that nothing downstream makes NaN."""
    valid = dyn.valid & jnp.all(jnp.isfinite(dyn.m) & jnp.isfinite(dyn.c) & jnp.isfinite(dyn.g),
                                axis=1)
    m, c, g, rates = jax.tree_util.tree_map(lambda v: jnp.where(valid[:, None], v, 0.0),
                                            (dyn.m, dyn.c, dyn.g, dyn.joint_rates))
    fr = None
    if friction:
        coulomb = robot.coulomb_friction[idx]
        fr = Friction(per_check(rates[:, idx]), coulomb, robot.viscous_friction[idx],
                      robot.friction_smoothing_velocity, coulomb_spread(rates[:, idx], coulomb))
    return m[:, idx], c[:, idx], g[:, idx], fr, rates, valid


def _solve_time(m, c, g, fr, cap, valid, limits, exact):
    if fr is None:
        out = time_optimal_scaling(m, c, g, -limits, limits, cap, exact=exact)
    else:
        out = time_optimal_scaling_with_friction(m, c, g, -limits, limits, fr, cap)
    ok = valid.all()
    feasible = out.feasible & out.converged & ok
    return BatchTiming(jnp.where(feasible, out.duration, jnp.inf), feasible, out.failed_stage,
                       ok, jnp.where(ok, -1, jnp.argmin(valid)), out.converged, out.iterations,
                       out.b, out.a, profile_forces(m, c, g, out.b, out.a, fr).max())


def _solve_peak(m, c, g, fr, cap, valid, duration, weights, q_max, exact):
    out = minimum_peak_scaling(m, c, g, weights, q_max, duration, None, cap, fr, exact=exact)
    ok = valid.all()
    feasible = out.feasible & ok
    spent = jnp.where(feasible, duration_of(out.b, 1.0 / out.a.shape[0]), jnp.inf)
    return BatchPeak(jnp.where(feasible, out.peak, jnp.inf), spent, feasible, ok,
                     jnp.where(ok, -1, jnp.argmin(valid)), out.converged, out.rounds, out.b, out.a,
                     out.duration_at_limits, out.multiplier)


_CHUNKS: dict = {}


def _chunk_function(treedef, nodes: int, actuators: tuple[int, ...], friction: bool, problem: str,
                    exact: bool):
    """The map_chunked function for one path type, problem and size (cached: one compilation)."""
    key = (treedef, nodes, actuators, friction, problem, exact)
    if key not in _CHUNKS:
        from .paths import path_derivatives

        idx = jnp.asarray(actuators) - 1
        solve = _solve_time if problem == "time" else _solve_peak

        def one(robot, dyn, max_velocity, *problem_data):
            m, c, g, fr, rates, valid = _one_path(robot, dyn, idx, friction)
            return solve(m, c, g, fr, velocity_cap(rates, max_velocity), valid, *problem_data,
                         exact=exact)

        def chunk(robot, *batched):
            n_leaves = treedef.num_leaves
            paths = jax.tree_util.tree_unflatten(treedef, batched[:n_leaves])
            max_velocity, *problem_data = batched[n_leaves:]
            s = jnp.linspace(0.0, 1.0, 2 * nodes + 1, dtype=max_velocity.dtype)

            def coefficients(path):
                return _coefficients_soa(robot, *jax.vmap(path_derivatives, (None, 0))(path, s))

            # One path at a time, so that its 2N + 1 points' intermediates stay in cache (a
            # whole chunk at once is memory-bound, several times slower); the passes vmapped.
            dyn = jax.lax.map(coefficients, paths)
            axes = (None, 0, 0) + (0,) * len(problem_data)
            return jax.vmap(one, axes)(robot, dyn, max_velocity, *problem_data)

        _CHUNKS[key] = chunk
    return _CHUNKS[key]


def _per_path(name: str, values, n: int, width: int | None, allow_inf: bool = False) -> np.ndarray:
    """values as [n] (width None) or [n, width], broadcast from one row; one-line errors."""
    shape = (n,) if width is None else (n, width)
    v = np.asarray(values, dtype=float)
    v = np.broadcast_to(v, shape) if v.ndim < len(shape) else v
    if v.shape != shape:
        want = "[]" if width is None else f"[{width}]"
        raise InputError(f"{name}: expected {want} or {list(shape)}, got shape {np.shape(values)}")
    ok = (v > 0) & (np.isfinite(v) | (allow_inf & (v == np.inf)))
    if not np.all(ok):
        raise InputError(f"{name} must be {'> 0' if allow_inf else 'finite and > 0'}")
    return v


def _run(robot, paths, actuators, nodes, velocity_limits, problem, problem_data, exact, chunk_size,
         devices):
    """Check the inputs and stream ``problem`` ("time" or "peak") over the paths. problem_data:
    (name, values, width, allow_inf) per per-path input, width 0 for [n], 1 for [n, n_act]."""
    from ttrs_jax.batch import map_chunked

    actuators = tuple(int(j) for j in actuators)
    if not actuators or any(j < 1 or j > 6 for j in actuators) or len(set(actuators)) != len(actuators):
        raise InputError(f"actuators must be distinct numbers 1..6, got {list(actuators)}")
    if int(nodes) < 2:
        raise InputError(f"nodes must be >= 2, got {nodes}")
    leaves, treedef = jax.tree_util.tree_flatten(paths)
    if not leaves or any(np.ndim(v) < 1 for v in leaves):
        raise InputError("paths: every leaf needs a leading batch axis")
    n = int(np.shape(leaves[0])[0])
    if n < 1 or any(int(np.shape(v)[0]) != n for v in leaves):
        raise InputError("paths: the leaves disagree on the number of paths")
    vel = np.full(6, np.inf) if velocity_limits is None else velocity_limits
    vel = _per_path("velocity limits", vel, n, 6, allow_inf=True)
    data = [_per_path(name, v, n, None if width == 0 else len(actuators), allow_inf)
            for name, v, width, allow_inf in problem_data]
    fn = _chunk_function(treedef, int(nodes), actuators, has_friction(robot), problem,
                         resolve_exact(exact, nodes))
    if chunk_size is None:
        chunk_size = max(16, (1 << 16) // int(nodes))
    batched = [np.asarray(v) for v in leaves] + [np.minimum(vel, 1e300)] + data
    return map_chunked(fn, batched, (robot,), chunk_size=chunk_size, devices=devices,
                       dtype=robot.dtype)


def batch_minimize_time(robot, paths, force_limits, actuators=(1, 2, 3), nodes: int = 200,
                        velocity_limits=None, *, exact: bool | None = None,
                        chunk_size: int | None = None, devices=None) -> BatchTiming:
    """Minimum-time, rest-to-rest time scaling of a batch of paths in one call (:class:`BatchTiming`).

    paths: one path pytree whose leaves have a leading axis n (e.g. n :class:`trajopt.SplinePath`
    with the same number of waypoints, stacked). force_limits: |Q_j| <= Q_max_j [N] on the
    1-based ``actuators``, [n_act] for all paths or [n, n_act] per path. velocity_limits: optional
    |qdot_j| <= v_j [m/s] on q1..q6, [6] or [n, 6]. exact: as :func:`trajopt.minimize_time`
    (:func:`trajopt.timing.resolve_exact`). ``chunk_size`` paths per chunk.
    """
    return _run(robot, paths, actuators, nodes, velocity_limits, "time",
                [("force limits", force_limits, 1, False)], exact, chunk_size, devices)


def batch_minimize_peak(robot, paths, duration, actuators=(1, 2, 3), weights=None,
                        force_limits=None, nodes: int = 200, velocity_limits=None, *,
                        exact: bool | None = None, chunk_size: int | None = None,
                        devices=None) -> BatchPeak:
    """Rest-to-rest time scaling of a batch of paths, each over its duration, minimising
    max |Q_j| / w_j on ``actuators`` (:class:`BatchPeak`; the dual search of
    :func:`trajopt.reachability.minimum_peak_scaling` per path).

    paths: as :func:`batch_minimize_time`. duration: T [s], one for all or [n]. weights: w_j,
    [n_act] or [n, n_act] (default 1). force_limits: optional |Q_j| <= Q_max_j [N], [n_act] or
    [n, n_act] (inf: none). velocity_limits, exact: as :func:`batch_minimize_time`.
    """
    weights = 1.0 if weights is None else weights
    limits = np.inf if force_limits is None else force_limits
    return _run(robot, paths, actuators, nodes, velocity_limits, "peak",
                [("duration", duration, 0, False), ("weights", weights, 1, False),
                 ("force limits", limits, 1, True)],
                exact, chunk_size, devices)
