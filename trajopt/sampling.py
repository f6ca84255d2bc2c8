"""Sampled trajectories of a time scaling: poses, derivatives and the actuator forces (from JAX).

The forces here come from :func:`ttrs_jax.inverse_dynamics` on the sampled motion itself, not from
the optimiser's coefficients, so they check the optimum independently between its nodes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.checks import check_range
from ttrs_jax.dynamics import inverse_dynamics_detailed
from ttrs_jax.io import InputError
from ttrs_jax.trajectories import HELIX_DURATION, paper_lambda
from ttrs_jax.workspace import check_results

from .paths import path_derivatives
from .timing import TimingSolution

MAX_SAMPLES = 10**7
"""Largest number of output samples :func:`sample_times` makes (duration x rate)."""


class SampledTrajectory(NamedTuple):
    """t [n] s; s, sdot, sddot [n]; poses, pose_dots, pose_ddots, forces [n, 6] (SI units)."""

    t: np.ndarray
    s: np.ndarray
    sdot: np.ndarray
    sddot: np.ndarray
    poses: np.ndarray
    pose_dots: np.ndarray
    pose_ddots: np.ndarray
    forces: np.ndarray

    def peak(self, actuators, weights=None) -> float:
        """max over samples and the 1-based ``actuators`` of |Q_j| / w_j."""
        idx = np.asarray(actuators) - 1
        w = np.ones(idx.size) if weights is None else np.asarray(weights, dtype=float)
        return float(np.max(np.abs(self.forces[:, idx]) / w))


def sample_times(duration: float, rate: float) -> np.ndarray:
    """0, 1/rate, 2/rate, ... up to ``duration`` [s], with ``duration`` itself as the last sample.

    Raises :class:`ttrs_jax.io.InputError` unless both are finite and > 0 and make at most
    :data:`MAX_SAMPLES` samples."""
    duration = float(check_range("duration", duration, 0.0, above=True))
    rate = float(check_range("rate", rate, 0.0, above=True))
    if duration * rate >= MAX_SAMPLES:
        raise InputError(f"duration {duration:g} s at rate {rate:g} Hz makes more than "
                         f"{MAX_SAMPLES:.0e} output samples")
    n = int(np.floor(duration * rate + 1e-9)) + 1
    t = np.arange(n) / rate
    if duration - t[-1] > 1e-9 / rate:
        t = np.append(t, duration)
    else:
        t[-1] = duration
    return t


def _motion(robot, path, s, sdot, sddot):
    pose, d1, d2 = path_derivatives(path, s)
    pose_dot = d1 * sdot
    pose_ddot = d1 * sddot + d2 * sdot**2
    return pose, pose_dot, pose_ddot, inverse_dynamics_detailed(robot, pose, pose_dot, pose_ddot)


_batched_motion = jax.jit(jax.vmap(_motion, (None, None, 0, 0, 0)))


def sample_path_motion(robot, path, t, s, sdot, sddot, source="trajectory") -> SampledTrajectory:
    """Poses, derivatives and forces along ``path`` for s(t), sdot(t), sddot(t) [n] each.

    Raises :class:`ttrs_jax.workspace.WorkspaceError` naming the first invalid sample.
    """
    dtype = robot.dtype
    pose, pose_dot, pose_ddot, result = _batched_motion(
        robot, path, *(jnp.asarray(v, dtype=dtype) for v in (s, sdot, sddot)))
    check_results(result, t, source)
    return SampledTrajectory(np.asarray(t), np.asarray(s), np.asarray(sdot), np.asarray(sddot),
                             *(np.asarray(v, dtype=float) for v in
                               (pose, pose_dot, pose_ddot, result.actuator_forces)))


def time_scaling_at(solution: TimingSolution, t, duration: float | None = None):
    """(s, sdot, sddot) [n] of a solution at times t [n], exact for its piecewise-constant sddot.

    ``duration``: stretch the solution uniformly to last exactly this long (it differs from
    ``solution.duration`` only by the solver tolerance); default its own duration.
    """
    b, a, s_nodes = solution.b, solution.a, solution.s
    scale = 1.0 if duration is None else (solution.duration / duration) ** 2
    b, a = b * scale, a * scale
    e = np.sqrt(b)
    dt = 2.0 * np.diff(s_nodes) / (e[:-1] + e[1:])
    t_nodes = np.concatenate([[0.0], np.cumsum(dt)])
    t = np.asarray(t, dtype=float)
    k = np.clip(np.searchsorted(t_nodes, t, side="right") - 1, 0, a.size - 1)
    tau = t - t_nodes[k]
    s = np.clip(s_nodes[k] + e[k] * tau + 0.5 * a[k] * tau**2, 0.0, 1.0)
    sdot = np.maximum(e[k] + a[k] * tau, 0.0)
    return s, sdot, a[k]


def sample_solution(robot, path, solution: TimingSolution, rate: float = 1000.0,
                    duration: float | None = None) -> SampledTrajectory:
    """The solution's motion and forces sampled at ``rate`` [Hz] from 0 to its duration.

    ``duration`` (default: the requested T of a min-peak solution, else its own duration)."""
    if duration is None:
        duration = solution.duration
        if solution.target_duration is not None:
            duration = solution.target_duration
    t = sample_times(duration, rate)
    s, sdot, sddot = time_scaling_at(solution, t, duration)
    return sample_path_motion(robot, path, t, s, sdot, sddot, "optimised trajectory")


def paper_time_scaling(t, duration: float):
    """(s, sdot, sddot) of the paper's lambda(t) profile stretched to ``duration`` [s]:
    s = paper_lambda(t 3 pi / (2 T)) / (2 pi) (accelerate, cruise, decelerate; Section 4)."""
    t = jnp.asarray(t)
    k = jnp.asarray(float(HELIX_DURATION) / duration, dtype=t.dtype)
    return tuple(np.asarray(v) for v in _paper_scaling(t, k))


@jax.jit
def _paper_scaling(t, k):
    """(s, sdot, sddot) [n] of the paper's profile at times t [n] compressed by k (jitted once
    per sample count: eager, its ops would each compile)."""
    h = float(HELIX_DURATION)

    def scaling(tt):
        # Keep off the clip inside paper_lambda at the ends, where AD would halve sddot.
        # (value nudged inside, derivatives passed straight through).
        x = tt * k
        x = x + jax.lax.stop_gradient(jnp.clip(x, 1e-12 * h, (1 - 1e-12) * h) - x)
        return paper_lambda(x) / (2 * jnp.pi)

    def first(tt):
        return jax.jvp(scaling, (tt,), (jnp.ones_like(tt),))

    def both(tt):
        (s, sd), (_, sdd) = jax.jvp(first, (tt,), (jnp.ones_like(tt),))
        return s, sd, sdd

    return jax.vmap(both)(t)


def sample_paper_profile(robot, path, duration: float, rate: float = 1000.0) -> SampledTrajectory:
    """The baseline: ``path`` timed by the paper's lambda(t) profile over ``duration``."""
    t = sample_times(duration, rate)
    s, sdot, sddot = paper_time_scaling(t, duration)
    return sample_path_motion(robot, path, t, s, sdot, sddot, "paper's profile")


SAMPLED_FORCE_RTOL = 1e-6
"""The sampled output respects a force limit Q_max when |Q| <= (1 + SAMPLED_FORCE_RTOL) Q_max:
the friction iteration meets its own limits only to about 1e-6 of the friction forces."""


def respects_limits(excess, limits) -> np.ndarray:
    """Whether sampled forces whose largest |Q_j| exceeds Q_max_j by ``excess`` [..., n] respect
    the limits ``limits`` [n] (to :data:`SAMPLED_FORCE_RTOL`); reduced over the last axis."""
    return np.all(excess <= SAMPLED_FORCE_RTOL * np.asarray(limits), axis=-1)


def solve_within_limits(solve, robot, path, actuators, force_limits, rate: float = 1000.0,
                        rounds: int = 4):
    """Run ``solve(limits)`` (a :func:`minimize_time` or :func:`minimize_peak` with force limits)
    until the sampled output respects ``force_limits`` [N] on ``actuators`` (to
    :data:`SAMPLED_FORCE_RTOL`): the limits given to
    the solver are lowered by 1.5 times the excess found between the nodes (O(ds^2)).

    Returns (solution, sampled trajectory, limits used by the last solve).
    """
    limits = np.asarray(force_limits, dtype=float)
    idx = np.asarray(actuators) - 1
    used = limits.copy()
    for _ in range(rounds):
        sol = solve(used)
        traj = sample_solution(robot, path, sol, rate)
        excess = np.max(np.abs(traj.forces[:, idx]), axis=0) - limits
        if respects_limits(excess, limits):
            return sol, traj, used
        used = used - 1.5 * np.maximum(excess, 0.0)
    from ttrs_jax.errors import TimingError

    j = int(np.argmax(excess))
    raise TimingError(f"the sampled forces exceed the limit of Q{actuators[j]} by {excess[j]:.3g} N "
                      f"after {rounds} rounds; use more nodes")
