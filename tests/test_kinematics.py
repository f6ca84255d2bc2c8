"""Kinematics: hand-derived velocities, accelerations and Jacobians against autodiff and finite
differences; IK o FK round trips; workspace flags without NaN."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import asymmetric_robot, wobble
from hypothesis import given, settings
from hypothesis import strategies as st

import ttrs_jax as tj

ROBOTS = {"paper": tj.paper_robot(), "asymmetric": asymmetric_robot()}
TIMES = [0.1, 0.77, 1.9]


def vee(m):
    return jnp.array([m[2, 1], m[0, 2], m[1, 0]])


@pytest.mark.parametrize("t", TIMES)
def test_angular_velocity_and_acceleration_match_autodiff(t):
    angles = lambda s: wobble(s)[3:]  # noqa: E731
    a, ad, add = tj.trajectory_derivatives(angles, t)
    rot = lambda s: tj.euler_zyx_matrix(angles(s))  # noqa: E731
    r, r_dot = jax.jvp(rot, (t,), (1.0,))
    omega_ad = vee(r_dot @ r.T)
    omega_fn = lambda s: vee(jax.jvp(rot, (s,), (1.0,))[1] @ rot(s).T)  # noqa: E731
    eps_ad = jax.jvp(omega_fn, (t,), (1.0,))[1]
    from ttrs_jax.rotations import angular_velocity_acceleration

    omega, eps = angular_velocity_acceleration(a, ad, add)
    np.testing.assert_allclose(omega, omega_ad, atol=1e-13)
    np.testing.assert_allclose(eps, eps_ad, atol=1e-12)
    np.testing.assert_allclose(tj.matrix_to_euler_zyx(r), a, atol=1e-13)


@pytest.mark.slow
@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("t", TIMES)
def test_joint_rates_match_autodiff_and_finite_differences(name, t):
    robot = ROBOTS[name]
    joints_of_t = lambda s: tj.inverse_kinematics(robot, wobble(s))  # noqa: E731
    state = tj.joint_kinematics(robot, *tj.trajectory_derivatives(wobble, t))
    assert bool(state.valid) if hasattr(state, "valid") else bool(state.reachable)
    qd_fwd = jax.jacfwd(joints_of_t)(t)
    qd_rev = jax.jacrev(joints_of_t)(t)
    qdd_fwd = jax.jacfwd(jax.jacfwd(joints_of_t))(t)
    h = 1e-5
    qd_fd = (joints_of_t(t + h) - joints_of_t(t - h)) / (2 * h)
    qdd_fd = (joints_of_t(t + h) - 2 * joints_of_t(t) + joints_of_t(t - h)) / h**2
    np.testing.assert_allclose(state.joint_velocities, qd_fwd, atol=1e-12)
    np.testing.assert_allclose(state.joint_velocities, qd_rev, atol=1e-12)
    np.testing.assert_allclose(state.joint_accelerations, qdd_fwd, atol=1e-10)
    np.testing.assert_allclose(state.joint_velocities, qd_fd, atol=1e-8)
    np.testing.assert_allclose(state.joint_accelerations, qdd_fd, atol=2e-4)


@pytest.mark.parametrize("name", ROBOTS)
def test_geometry_closes_and_constraint_jacobian_matches_autodiff(name):
    robot = ROBOTS[name]
    pose, pose_dot, _ = tj.trajectory_derivatives(wobble, 0.4)
    state = tj.joint_kinematics(robot, pose, pose_dot, jnp.zeros(6))
    q = state.joints
    # Eq. (1) from the IK joints reproduces the guiding points of eq. (2).
    _, points = tj.chain_points(robot, q)
    expected, _, _ = tj.guiding_point_kinematics(robot, pose, pose_dot, jnp.zeros(6))
    np.testing.assert_allclose(points, expected, atol=1e-14)
    np.testing.assert_allclose(tj.closure_residuals(robot, q), 0.0, atol=1e-15)
    jac = tj.constraint_jacobian(robot, q)
    np.testing.assert_allclose(jac, jax.jacfwd(tj.closure_residuals, 1)(robot, q), atol=1e-14)
    np.testing.assert_allclose(jac, jax.jacrev(tj.closure_residuals, 1)(robot, q), atol=1e-14)
    h = 1e-6
    fd = np.stack(
        [
            (tj.closure_residuals(robot, q + h * e) - tj.closure_residuals(robot, q - h * e)) / (2 * h)
            for e in np.eye(9)
        ],
        axis=1,
    )
    np.testing.assert_allclose(jac, fd, atol=1e-9)
    # Velocities from the IK are tangent to the constraint manifold: A qd = 0.
    np.testing.assert_allclose(jac @ state.joint_velocities, 0.0, atol=1e-14)
    # The guiding-point Jacobians J_i of eq. (6) are dA_i/d(q_i, q_i+3, u_i).
    jac_points = jax.jacfwd(lambda qq: tj.chain_points(robot, qq)[1])(q)  # [3, 3, 9]
    blocks = tj.guiding_point_jacobians(robot, q)
    for i in range(3):
        np.testing.assert_allclose(jac_points[i][:, [i, 3 + i, 6 + i]], blocks[i], atol=1e-14)


fk_batch = jax.jit(jax.vmap(lambda r, qa: tj.forward_kinematics(r, qa), (None, 0)))
ik_batch = jax.jit(jax.vmap(tj.inverse_kinematics, (None, 0)))
pose_limits = np.array([0.08, 0.08, 0.08, 0.3, 0.3, 0.3])


valid_batch = jax.jit(jax.vmap(lambda r, p: tj.inverse_dynamics_detailed(r, p, 0 * p, 0 * p).valid, (None, 0)))


def sample_valid_poses(robot, rng, n, half_width):
    poses = rng.uniform(-1, 1, (n, 6)) * half_width + np.array([0, 0, 0.5, 0, 0, 0])
    return poses[np.asarray(valid_batch(robot, poses))]


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(list(ROBOTS)))
def test_ik_fk_round_trip_across_workspace(seed, name):
    """Within +-8 cm and +-0.3 rad of the home pose, FK from rods-vertical recovers every pose
    (measured: 20000 of 20000 for both robots)."""
    robot = ROBOTS[name]
    poses = sample_valid_poses(robot, np.random.default_rng(seed), 64, pose_limits)
    assert len(poses) == 64  # this box lies inside the workspace
    joints = ik_batch(robot, poses)
    fk = fk_batch(robot, joints[:, :6])
    assert np.all(np.asarray(fk.converged))
    np.testing.assert_allclose(np.asarray(fk.pose), poses, atol=1e-9)
    np.testing.assert_allclose(np.asarray(fk.joints), np.asarray(joints), atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_fk_in_the_wide_workspace_finds_an_assembly_mode(name):
    """Within +-0.2 m and +-0.6 rad, eq. (5) can have several nearby solutions; Newton returns a
    true solution (converged, residual ~ 0) and, for about 98 % of valid poses (measured on 20000),
    the one the pose came from."""
    robot = ROBOTS[name]
    poses = sample_valid_poses(robot, np.random.default_rng(7), 1000, np.array([0.2, 0.2, 0.2, 0.6, 0.6, 0.6]))
    assert len(poses) > 900
    joints = ik_batch(robot, poses)
    fk = fk_batch(robot, joints[:, :6])
    conv = np.asarray(fk.converged)
    assert conv.mean() > 0.995
    closure = jax.vmap(tj.closure_residuals, (None, 0))(robot, fk.joints)
    assert float(jnp.max(jnp.abs(closure[conv]))) < 1e-14
    same = np.all(np.abs(np.asarray(fk.pose) - poses) < 1e-9, axis=1)
    assert same.mean() > 0.95


@pytest.mark.slow
def test_fk_with_ik_guess_and_implicit_gradient():
    robot = asymmetric_robot()
    pose = wobble(0.3)
    joints = tj.inverse_kinematics(robot, pose)
    fk = jax.jit(tj.forward_kinematics)(robot, joints[:6], joints[6:] + 0.05)
    assert bool(fk.converged)
    np.testing.assert_allclose(fk.pose, pose, atol=1e-12)

    def fk_pose(r, qa):
        return tj.forward_kinematics(r, qa).pose

    # d pose / d actuated joints by the implicit-function theorem = inverse of d q_a / d pose.
    jac_fk = jax.jit(jax.jacfwd(fk_pose, 1))(robot, joints[:6])
    jac_rev = jax.jit(jax.jacrev(fk_pose, 1))(robot, joints[:6])
    jac_ik = jax.jacfwd(lambda p: tj.inverse_kinematics(robot, p)[:6])(pose)
    np.testing.assert_allclose(jac_fk @ jac_ik, np.eye(6), atol=1e-9)
    np.testing.assert_allclose(jac_rev, jac_fk, atol=1e-10)
    # Gradient with respect to geometry against central differences.
    z_of_robot = jax.jit(lambda r: fk_pose(r, joints[:6])[2])
    grad = jax.jit(jax.grad(z_of_robot))(robot).rod_length
    h = 1e-6
    fd = (z_of_robot(robot.replace(rod_length=robot.rod_length + h))
          - z_of_robot(robot.replace(rod_length=robot.rod_length - h))) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_fk_flags_unassemblable_joints():
    robot = tj.paper_robot()
    joints = tj.inverse_kinematics(robot, jnp.array([0.0, 0.0, 0.5, 0, 0, 0]))
    spread = joints[:6].at[0].add(0.5)  # pulls guiding point 1 away from the others
    fk = tj.forward_kinematics(robot, spread)
    assert not bool(fk.converged)
    assert np.all(np.isfinite(np.asarray(fk.pose)))


@pytest.mark.parametrize("x", [0.35, 0.45, 1.0])  # at and beyond the edge of the workspace
def test_out_of_reach_is_flagged_without_nan_in_values_or_gradients(x):
    robot = tj.paper_robot()
    pose = jnp.array([x, 0.0, 0.5, 0.0, 0.0, 0.0])
    vel = jnp.array([0.1, 0.2, 0.0, 0.1, 0.0, 0.0])
    res = jax.jit(tj.inverse_dynamics_detailed)(robot, pose, vel, vel)
    assert not bool(res.valid)
    assert not bool(res.joint_state.reachable) or float(jnp.min(res.joint_state.rod_sines)) < 1e-2
    for leaf in jax.tree_util.tree_leaves(res):
        assert np.all(np.isfinite(np.asarray(leaf)))
    grads = jax.grad(lambda r, p: jnp.sum(tj.inverse_dynamics(r, p, vel, vel) ** 2), (0, 1))(robot, pose)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))
