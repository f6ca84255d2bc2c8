"""Identification regressor (ttrs_jax.parameters) and exciting trajectories (trajopt.excitation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline

import ttrs_jax as tj
from trajopt.excitation import log_condition, optimize_excitation, smooth_log_condition
from trajopt.free import DEGREE, FreeLimits
from ttrs_jax.io import InputError
from ttrs_jax.parameters import PARAMETER_NAMES, parameter_regressor, parameter_vector, with_parameters

POSE = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
EVERY = 7
"""The condition number is reported on every 7th sample of the 1 kHz output (3001 // 400)."""


def independent_condition(robot, poses, dots, ddots) -> float:
    """np.linalg.cond (SVD) of the stacked regressor [Y(sample 1); ...], each parameter scaled
    by its nominal |theta_i| (1 where it is 0): the reported number, recomputed without the
    optimiser's stacking, scaling or eigenvalues."""
    y = jax.vmap(parameter_regressor, (None, 0, 0, 0))(robot, *(jnp.asarray(v) for v in (poses, dots, ddots)))
    theta = np.abs(np.asarray(parameter_vector(robot)))
    return float(np.linalg.cond(np.asarray(y).reshape(-1, theta.size) * np.where(theta > 0, theta, 1.0)))


def spline_samples(control_points, duration, t):
    """Poses and their first two time derivatives at times t of the clamped quintic B-spline
    (scipy's, not the optimiser's basis)."""
    k = control_points.shape[0]
    inner = np.linspace(0, 1, k - DEGREE + 1)[1:-1]
    spline = BSpline(np.r_[np.zeros(DEGREE + 1), inner, np.ones(DEGREE + 1)], control_points, DEGREE)
    tau = np.asarray(t) / duration
    return spline(tau), spline(tau, 1) / duration, spline(tau, 2) / duration**2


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


@pytest.mark.slow
def test_exciting_trajectory_is_better_conditioned_and_within_limits():
    robot = tj.paper_robot()
    limits = FreeLimits(stroke_min=[-0.15] * 3 + [0.1] * 3, stroke_max=[0.15] * 3 + [0.35] * 3,
                        max_velocity=[0.5] * 6, max_tilt=0.5)
    force_limits = np.array([30.0] * 3 + [40.0] * 3)
    sol, cond, cond_start = optimize_excitation(robot, POSE, 3.0, limits, force_limits=force_limits,
                                                control_points=10, samples=30, max_iter=400)
    traj = sol.trajectory
    # The reported numbers are the condition numbers of the returned motion (resampled from its
    # control points) and of the start trajectory, recomputed independently.
    t = traj.t[::EVERY]
    assert cond == pytest.approx(independent_condition(
        robot, *spline_samples(sol.control_points, 3.0, t)), rel=1e-8)
    base = sol.baseline  # ill-conditioned: eigenvalues of W^T W lose ~eps cond^2 (relative)
    assert cond_start == pytest.approx(independent_condition(
        robot, base.poses[::EVERY], base.pose_dots[::EVERY], base.pose_ddots[::EVERY]),
        rel=20 * np.finfo(float).eps * cond_start**2)
    assert cond < cond_start / 100
    assert set(sol.margins) >= {"stroke_min", "stroke_max", "velocity", "rod_sine", "force", "tilt"}
    tilt = np.arccos(np.cos(traj.poses[:, 4]) * np.cos(traj.poses[:, 5]))
    assert np.max(tilt) <= 0.5 + 1e-9
    assert all(v >= 0 for v in sol.margins.values())
    assert np.all(np.abs(traj.forces) <= force_limits)
    np.testing.assert_allclose(traj.poses[[0, -1]], [POSE, POSE], atol=1e-12)
    np.testing.assert_allclose(traj.pose_dots[[0, -1]], 0, atol=1e-10)


@pytest.mark.parametrize("kwargs, message", [
    ({"duration": -1.0}, "duration"), ({"duration": np.inf}, "duration"),
    ({"rate": np.nan}, "rate"), ({"samples": 5}, "samples"), ({"max_iter": -1}, "max_iter"),
    ({"force_limits": [-5.0] * 6}, "force limits"), ({"force_limits": [np.nan] * 6}, "force limits"),
    ({"limits": FreeLimits(max_tilt=np.nan)}, "max_tilt"),
    ({"limits": FreeLimits(min_rod_sine=np.nan)}, "min_rod_sine"),
    ({"limits": FreeLimits(min_conditioning=-1.0)}, "min_conditioning"),
])
def test_bad_arguments_raise_input_errors(kwargs, message):
    """Checked before any work (they used to end in IndexError, or CasADi/IPOPT errors)."""
    args = {"duration": 3.0, "control_points": 10, "samples": 30, **kwargs}
    with pytest.raises(InputError, match=message):
        optimize_excitation(tj.paper_robot(), POSE, **args)
