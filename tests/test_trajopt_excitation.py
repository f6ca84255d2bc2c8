"""Identification regressor (ttrs_jax.parameters) and exciting trajectories (trajopt.excitation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ttrs_jax as tj
from trajopt.excitation import log_condition, optimize_excitation, smooth_log_condition
from trajopt.free import FreeLimits
from ttrs_jax.parameters import PARAMETER_NAMES, parameter_regressor, parameter_vector, with_parameters

POSE = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]


def test_forces_are_linear_in_the_parameters():
    """Y(x) theta == Q(x) for the robot's theta and for another theta (friction included)."""
    robot = tj.paper_robot()
    rng = np.random.default_rng(3)
    n = 8
    pose = jnp.asarray(np.asarray(POSE) + rng.normal(0, [0.04, 0.04, 0.03, 0.1, 0.1, 0.1], (n, 6)))
    dots, ddots = jnp.asarray(rng.normal(0, 0.3, (n, 6))), jnp.asarray(rng.normal(0, 2, (n, 6)))
    y = jax.jit(jax.vmap(parameter_regressor, (None, 0, 0, 0)))(robot, pose, dots, ddots)
    assert y.shape == (n, 6, len(PARAMETER_NAMES)) == (n, 6, 21)
    theta = jnp.asarray(rng.uniform(0.1, 2.0, 21))
    other = with_parameters(robot, theta)
    np.testing.assert_allclose(parameter_vector(other), theta)
    q = jax.jit(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0)))(other, pose, dots, ddots)
    np.testing.assert_allclose(jnp.einsum("nij,j->ni", y, theta), q, atol=1e-10)


def test_smooth_condition_bounds_the_condition_number():
    w = jnp.asarray(np.random.default_rng(0).normal(size=(60, 21)))
    exact = float(log_condition(w))
    assert exact == pytest.approx(np.log(np.linalg.cond(np.asarray(w))), rel=1e-10)
    assert exact <= float(smooth_log_condition(w)) <= exact + np.log(21) / 20 + 1e-12


def test_exciting_trajectory_is_better_conditioned_and_within_limits():
    robot = tj.paper_robot()
    limits = FreeLimits(stroke_min=[-0.15] * 3 + [0.1] * 3, stroke_max=[0.15] * 3 + [0.35] * 3,
                        max_velocity=[0.5] * 6, max_tilt=0.5)
    force_limits = np.array([30.0] * 3 + [40.0] * 3)
    sol, cond, cond_start = optimize_excitation(robot, POSE, 3.0, limits, force_limits=force_limits,
                                                control_points=10, samples=30, max_iter=400)
    assert cond < cond_start / 10
    traj = sol.trajectory
    assert set(sol.margins) >= {"stroke_min", "stroke_max", "velocity", "rod_sine", "force", "tilt"}
    tilt = np.arccos(np.cos(traj.poses[:, 4]) * np.cos(traj.poses[:, 5]))
    assert np.max(tilt) <= 0.5 + 1e-9
    assert all(v >= 0 for v in sol.margins.values())
    assert np.all(np.abs(traj.forces) <= force_limits)
    np.testing.assert_allclose(traj.poses[[0, -1]], [POSE, POSE], atol=1e-12)
    np.testing.assert_allclose(traj.pose_dots[[0, -1]], 0, atol=1e-10)
