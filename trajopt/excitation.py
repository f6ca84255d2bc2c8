"""Exciting trajectories for identification: minimum condition number of the regressor.

A rest-to-rest loop from a pose back to it (the quintic B-spline of :mod:`trajopt.spline_nlp`) whose
stacked regressor W = [Y(t_1); ...; Y(t_M)] D [6M, 21] (:func:`ttrs_jax.parameter_regressor`; D scales each
parameter by its nominal size, |theta_i| or 1 where it is 0) has the smallest condition number,
subject to the limits of :class:`trajopt.free.FreeLimits` and optional force limits. The
objective 1/2 log(lambda_max / lambda_min) of W^T W (max and min smoothed by log-sum-exp, since
the extreme eigenvalues cross) and its gradient come from JAX through a ``casadi.Callback``.
The problem is non-convex and IPOPT (L-BFGS) improves a deterministic start for a fixed number
of iterations: the result is a feasible, better-conditioned trajectory, not a certified optimum.
Every IPOPT iterate is watched (an intermediate callback), and the best-conditioned densely
feasible point seen is returned, also when IPOPT wanders off or ends infeasible.
The output CSV can be run through ``ttrs simulate`` to make a log for ``ttrs identify``.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.parameters import parameter_regressor, parameter_vector

from .sampling import sample_times
from .spline_nlp import (
    Collocation,
    FreeLimits,
    FreeSolution,
    SmoothObjective,
    SplineProblem,
    greville_points,
    solve_spline_nlp,
    spline_motion,
)


def parameter_scale(robot) -> jax.Array:
    """D [21]: |theta_i| of the robot, or 1 (N, N s/m) where it is zero."""
    theta = jnp.abs(parameter_vector(robot))
    return jnp.where(theta > 0, theta, 1.0)


def stacked_regressor(robot, poses, pose_dots, pose_ddots) -> jax.Array:
    """W [6 n, 21] = [Y(sample 1); ...; Y(sample n)] D for samples [n, 6] each."""
    y = jax.vmap(parameter_regressor, (None, 0, 0, 0))(robot, poses, pose_dots, pose_ddots)
    return y.reshape(-1, y.shape[-1]) * parameter_scale(robot)


SHARPNESS = 20.0
"""beta of the smooth max/min (log-sum-exp) of the log-eigenvalues in :func:`smooth_log_condition`."""


def _log_eigenvalues(w):
    lam = jnp.linalg.eigvalsh(w.T @ w)
    return jnp.log(jnp.maximum(lam, jnp.finfo(w.dtype).tiny))


def log_condition(w) -> jax.Array:
    """1/2 log(lambda_max / lambda_min) of W^T W = log of W's condition number."""
    log_lam = _log_eigenvalues(w)
    return 0.5 * (log_lam[-1] - log_lam[0])


def smooth_log_condition(w, sharpness: float = SHARPNESS) -> jax.Array:
    """:func:`log_condition` with max and min of the log-eigenvalues replaced by log-sum-exp
    (smooth where eigenvalues cross; an upper bound, within log(21) / sharpness of it)."""
    log_lam = _log_eigenvalues(w)
    soft_max = jax.nn.logsumexp(sharpness * log_lam) / sharpness
    soft_min = -jax.nn.logsumexp(-sharpness * log_lam) / sharpness
    return 0.5 * (soft_max - soft_min)


def spline_log_condition(colloc: Collocation, free) -> jax.Array:
    """:func:`smooth_log_condition` of the scaled regressor at the collocation times of the
    spline with free control points ``free`` (the objective of :func:`optimize_excitation`)."""
    motion = spline_motion(colloc.control_points(free), colloc.basis, colloc.duration)
    return smooth_log_condition(stacked_regressor(colloc.robot, *motion))


_dense_condition = jax.jit(lambda robot, p, pd, pdd: log_condition(stacked_regressor(robot, p, pd, pdd)))


def trajectory_condition_number(robot, traj, step: int = 1) -> float:
    """Condition number of the scaled regressor of a sampled trajectory (every ``step``-th sample)."""
    sl = slice(None, None, step)
    return float(np.exp(_dense_condition(robot, jnp.asarray(traj.poses[sl]),
                                         jnp.asarray(traj.pose_dots[sl]),
                                         jnp.asarray(traj.pose_ddots[sl]))))


def excitation_guess(pose, control_points: int, amplitude=(0.03, 0.03, 0.02, 0.08, 0.08, 0.08)):
    """Deterministic start: the interior control points swing each coordinate of ``pose`` with
    its own frequency (sin((j + 1) pi g) at the Greville points g), amplitudes in m and rad."""
    g = greville_points(control_points)
    amp = np.asarray(amplitude, dtype=float)
    return np.asarray(pose, dtype=float) + amp * np.sin(np.pi * np.outer(g, np.arange(1, 7)) * 2)


def optimize_excitation(robot, pose, duration: float, limits: FreeLimits | None = None,
                        actuators: Sequence[int] = (1, 2, 3, 4, 5, 6), force_limits=None,
                        vias: Sequence = (), control_points: int = 14, samples: int = 60,
                        rate: float = 1000.0, max_iter: int = 80,
                        rounds: int = 4) -> tuple[FreeSolution, float, float]:
    """Rest-to-rest loop at ``pose`` over ``duration`` [s] minimising the condition number of the
    scaled regressor, subject to ``limits`` and |Q_j| <= force_limits_j [N] on ``actuators``.

    Returns (solution, condition number of the optimum, of the starting trajectory), both on the
    dense output. The optimum is the best-conditioned densely feasible point the search passed
    (a round's final point or its best feasible iterate; ``solution.note`` says when it is not
    IPOPT's last point). Raises :class:`ttrs_jax.errors.TimingError` when no point the search
    passed meets every limit on the dense sampling.
    """
    guess = excitation_guess(pose, int(control_points))
    step = max(1, sample_times(float(duration), rate).size // 400)

    def score(out):  # condition number on the dense output, as returned below
        poses, dots, ddots = (jnp.asarray(v[::step]) for v in out[:3])
        return float(np.exp(_dense_condition(robot, poses, dots, ddots)))

    problem = SplineProblem(robot, pose, pose, duration, vias=vias, actuators=actuators,
                            limits=limits, control_points=control_points, samples=samples,
                            rate=rate, guess_points=guess)
    objective = SmoothObjective(spline_log_condition, force_limits=force_limits, score=score)
    sol = solve_spline_nlp(problem, objective, max_iter=max_iter, rounds=rounds)
    return (sol, trajectory_condition_number(robot, sol.trajectory, step),
            trajectory_condition_number(robot, sol.baseline, step))
