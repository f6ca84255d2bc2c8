"""Free rest-to-rest trajectories (trajopt.free): every limit holds on an independent dense
re-sampling, the motion starts and ends at rest on the given poses, vias are passed, the peak
beats the straight-line baseline, and impossible limits fail clearly."""

import jax
import numpy as np
import pytest
from scipy.interpolate import BSpline

import ttrs_jax as tj
from trajopt.free import DEGREE, FreeLimits, optimize_free
from trajopt.timing import TimingError
from ttrs_jax.io import InputError

START = [0.04, -0.03, 0.5, 0.0, 0.0, 0.0]
END = [-0.04, 0.03, 0.52, 0.05, 0.0, 0.0]
VIA = [0.0, 0.0, 0.53, 0.0, 0.0, 0.0]
T = 0.6
LIMITS = FreeLimits(stroke_min=[-0.15] * 3 + [0.15] * 3, stroke_max=[0.15] * 3 + [0.3] * 3,
                    max_velocity=[0.25] * 6, min_rod_sine=0.1, min_conditioning=0.05)
SMALL = {"control_points": 10, "samples": 40}
_batched_dynamics = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))


@pytest.fixture(scope="module")
def robot():
    return tj.paper_robot()


@pytest.fixture(scope="module")
def solutions(robot):
    return {"plain": optimize_free(robot, START, END, T, limits=LIMITS, **SMALL),
            "via": optimize_free(robot, START, END, T, vias=[VIA], limits=LIMITS, **SMALL)}


def _resample(robot, control_points, n=2501):
    """Independent dense sampling: scipy's BSpline on the control points, core inverse dynamics."""
    k = control_points.shape[0]
    inner = np.linspace(0, 1, k - DEGREE + 1)[1:-1]
    knots = np.r_[np.zeros(DEGREE + 1), inner, np.ones(DEGREE + 1)]
    spline = BSpline(knots, control_points, DEGREE)
    tau = np.linspace(0, 1, n)
    poses, dots, ddots = spline(tau), spline(tau, 1) / T, spline(tau, 2) / T**2
    return poses, dots, ddots, _batched_dynamics(robot, poses, dots, ddots)


@pytest.mark.parametrize("kind", ["plain", "via"])
def test_every_limit_holds_on_dense_resampling(robot, solutions, kind):
    sol = solutions[kind]
    poses, dots, ddots, res = _resample(robot, sol.control_points)
    state = res.joint_state
    q, qd = np.asarray(state.joints)[:, :6], np.asarray(state.joint_velocities)[:, :6]
    assert bool(np.all(res.valid))
    assert np.all(q >= np.asarray(LIMITS.stroke_min) - 1e-12)
    assert np.all(q <= np.asarray(LIMITS.stroke_max) + 1e-12)
    # The solver checks at 1 kHz; between its samples a velocity peak can pass the limit by about
    # |d2 qd/dt2| dt^2 / 8 (1.3e-6 m/s seen here), so 4e-5 of the limit.
    assert np.all(np.abs(qd) <= np.asarray(LIMITS.max_velocity) * (1 + 4e-5))
    assert np.all(np.asarray(state.rod_sines) >= LIMITS.min_rod_sine)
    assert np.all(np.asarray(res.conditioning) >= LIMITS.min_conditioning)
    # The velocity limit is what shapes this optimum (the test would catch a loose check).
    assert np.abs(qd).max() > 0.99 * 0.25
    # Rest to rest on the given poses.
    np.testing.assert_allclose(poses[[0, -1]], [START, END], atol=1e-12)
    np.testing.assert_allclose(dots[[0, -1]], 0, atol=1e-10)
    np.testing.assert_allclose(ddots[[0, -1]], 0, atol=1e-8)
    # The solver's own dense peak agrees with this sampling, and beats the baseline.
    forces = np.asarray(res.actuator_forces)[:, :3]
    assert np.abs(forces).max() == pytest.approx(sol.dense_peak, rel=1e-3)
    assert sol.dense_peak - sol.peak < 0.03 * sol.peak
    assert sol.dense_peak < 0.6 * sol.baseline.peak((1, 2, 3))
    assert all(v >= 0 for v in sol.margins.values())


def test_via_pose_is_passed_at_mid_time(solutions):
    traj = solutions["via"].trajectory
    i = int(np.argmin(np.abs(traj.t - T / 2)))
    assert traj.t[i] == pytest.approx(T / 2, abs=1e-12)
    np.testing.assert_allclose(traj.poses[i], VIA, atol=1e-9)


def test_impossible_limits_raise(robot):
    with pytest.raises(TimingError, match="IPOPT ended with"):
        optimize_free(robot, START, END, T, limits=FreeLimits(max_velocity=[0.02] * 6), **SMALL)
    with pytest.raises(ValueError, match="start pose violates the stroke limits"):
        optimize_free(robot, START, END, T, limits=FreeLimits(stroke_min=[0.0] * 6), **SMALL)


@pytest.mark.parametrize("limits, message", [
    (FreeLimits(max_tilt=0.02), "free trajectory: end pose tilts 0.05 rad, more than the tilt limit 0.02 rad"),
    (FreeLimits(min_conditioning=0.99), "free trajectory: start pose is too close to a singularity"),
])
def test_start_and_end_poses_are_checked_against_every_limit(robot, limits, message):
    """Before any solve (a pose outside the tilt or singularity margin used to fail after the
    whole search, with a vague message)."""
    with pytest.raises(InputError, match=message):
        optimize_free(robot, START, [0, 0, 0.5, 0, 0.05, 0], T, limits=limits, **SMALL)
