"""Lumped-mass dynamics: autodiff Lagrangian, the paper's closed form (11)-(13), energy balance,
inverse -> forward round trips, linearity in the masses, the continuous-mass model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import asymmetric_robot, frictionless, wobble

import ttrs_jax as tj

ROBOTS = {"paper": tj.paper_robot(), "asymmetric": frictionless(asymmetric_robot())}
TRAJECTORIES = {"helix": tj.paper_helix, "wobble": wobble}
SAMPLES = [(traj, t) for traj in TRAJECTORIES for t in (0.3, 1.2, 2.9, 4.4)]


def state_at(robot, traj, t):
    return tj.joint_kinematics(robot, *tj.trajectory_derivatives(TRAJECTORIES[traj], t))


@pytest.mark.parametrize("name", ROBOTS)
def test_generalized_forces_equal_autodiff_euler_lagrange(name):
    robot = ROBOTS[name]
    s = state_at(robot, "wobble", 0.7)
    q, qd, qdd = s.joints, s.joint_velocities, s.joint_accelerations

    def lagrangian(q, qd):
        kinetic, potential = tj.lumped_energy(robot, q, qd)
        return kinetic - potential

    p_of = jax.grad(lagrangian, 1)
    euler_lagrange = (
        jax.jacfwd(p_of, 1)(q, qd) @ qdd + jax.jacfwd(p_of, 0)(q, qd) @ qd - jax.grad(lagrangian, 0)(q, qd)
    )
    np.testing.assert_allclose(tj.lumped_generalized_forces(robot, q, qd, qdd), euler_lagrange, atol=1e-12)


def paper_closed_form(robot, state):
    """The paper's eq. (11)-(13), ERRATA applied, written out literally (symmetric robot only)."""
    r = jax.tree_util.tree_map(np.asarray, robot)
    m_h, m_v, mb, big_m, m, g, l = (
        r.horizontal_slider_masses, r.vertical_slider_masses, r.rod_mass, r.platform_mass,
        r.payload_mass, r.gravity, r.rod_length,
    )
    q, qd, qdd = (np.asarray(x) for x in (state.joints, state.joint_velocities, state.joint_accelerations))
    d = r.base_angles
    su, cu = np.sin(q[6:]), np.cos(q[6:])
    ud, udd = qd[6:], qdd[6:]
    cd, sd = np.cos(d), np.sin(d)
    vdot = np.stack(  # the paper's vdot_i (second row's sign corrected)
        [
            udd * l * su * cd + ud**2 * l * cu * cd - qdd[:3] * sd,
            udd * l * su * sd + ud**2 * l * cu * sd + qdd[:3] * cd,
            udd * l * cu - ud**2 * l * su + qdd[3:6],
        ],
        axis=1,
    )
    vsum = vdot.sum(axis=0)
    dv_dq = np.stack([-sd, cd, 0 * sd], axis=1)
    dv_du = np.stack([l * su * cd, l * su * sd, l * cu], axis=1)
    plat = m / 9 + big_m / 12
    lhs11 = (m_h + m_v + mb + big_m / 12) * qdd[:3] + plat * dv_dq @ vsum
    lhs12 = (
        (m_v + mb + big_m / 12) * qdd[3:6]
        + (mb / 2 + big_m / 12) * (l * udd * cu - l * ud**2 * su)
        + plat * vsum[2]
        + (m_v + mb + m / 3 + big_m / 3) * g
    )
    lhs13 = (
        (mb / 3 + big_m / 12) * l**2 * udd
        + (mb / 2 + big_m / 12) * l * qdd[3:6] * cu
        + plat * dv_du @ vsum
        + (mb / 2 + m / 3 + big_m / 3) * g * l * cu
    )
    a = np.asarray(jax.jacfwd(tj.closure_residuals, 1)(robot, state.joints))
    lam = np.linalg.solve(a[:, 6:].T, lhs13)  # eq. (13)
    return np.concatenate([lhs11, lhs12]) - a[:, :6].T @ lam  # eq. (11)-(12)


@pytest.mark.parametrize("traj,t", SAMPLES)
def test_lumped_model_reproduces_paper_closed_form(traj, t):
    robot = tj.paper_robot()
    s = state_at(robot, traj, t)
    q_lib = tj.inverse_dynamics(robot, *tj.trajectory_derivatives(TRAJECTORIES[traj], t))
    np.testing.assert_allclose(q_lib, paper_closed_form(robot, s), atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("traj", TRAJECTORIES)
def test_energy_balance_actuator_power_equals_energy_rate(name, traj):
    robot = ROBOTS[name]
    fn = TRAJECTORIES[traj]

    def energy(t):
        s = tj.joint_kinematics(robot, *tj.trajectory_derivatives(fn, t))
        kinetic, potential = tj.lumped_energy(robot, s.joints, s.joint_velocities)
        return kinetic + potential

    for t in (0.4, 1.3, 2.2, 3.7):
        pose, pose_dot, pose_ddot = tj.trajectory_derivatives(fn, t)
        forces = tj.inverse_dynamics(robot, pose, pose_dot, pose_ddot)
        qd = tj.joint_kinematics(robot, pose, pose_dot, pose_ddot).joint_velocities[:6]
        power = float(forces @ qd)
        rate = float(jax.grad(energy)(jnp.asarray(t)))
        assert abs(power - rate) < 1e-10 * max(1.0, abs(rate)), (t, power, rate)


@pytest.mark.parametrize("name", ["paper", "asymmetric"])
def test_inverse_then_forward_dynamics_round_trip(name):
    robot = asymmetric_robot() if name == "asymmetric" else tj.paper_robot()  # friction included
    for t in (0.5, 2.0):
        pose, pose_dot, pose_ddot = tj.trajectory_derivatives(wobble, t)
        forces = tj.inverse_dynamics(robot, pose, pose_dot, pose_ddot)
        np.testing.assert_allclose(tj.forward_dynamics(robot, pose, pose_dot, forces), pose_ddot, atol=1e-9)
        s = tj.joint_kinematics(robot, pose, pose_dot, pose_ddot)
        qdd, lam = tj.joint_forward_dynamics(robot, s.joints, s.joint_velocities, forces)
        np.testing.assert_allclose(qdd, s.joint_accelerations, atol=1e-9)
        detailed = tj.inverse_dynamics_detailed(robot, pose, pose_dot, pose_ddot)
        np.testing.assert_allclose(lam, detailed.multipliers, rtol=1e-9, atol=1e-9)
        # Joint-space entry point (as identification uses it) gives the same forces.
        from_joints = tj.inverse_dynamics_from_joints(
            robot, s.joints, s.joint_velocities[:6], s.joint_accelerations[:6]
        )
        np.testing.assert_allclose(from_joints.actuator_forces, forces, atol=1e-10)


def test_forces_are_linear_in_mass_and_friction_parameters():
    base = asymmetric_robot()
    pose, pose_dot, pose_ddot = tj.trajectory_derivatives(wobble, 0.9)

    def forces(theta):
        return tj.inverse_dynamics(tj.with_parameters(base, theta), pose, pose_dot, pose_ddot)

    theta = tj.parameter_vector(base)
    assert theta.shape == (tj.N_PARAMETERS,) == (21,)
    np.testing.assert_array_equal(tj.parameter_vector(tj.with_parameters(base, 2 * theta)), 2 * theta)
    other = jnp.asarray(np.random.default_rng(0).uniform(0, 2, 21))
    np.testing.assert_allclose(forces(0 * theta), 0.0, atol=1e-14)  # every term carries a parameter
    np.testing.assert_allclose(forces(theta + 2.5 * other), forces(theta) + 2.5 * forces(other), atol=1e-11)
    # The regressor (Jacobian w.r.t. the parameters) reproduces Q = Y theta exactly.
    y = tj.parameter_regressor(base, pose, pose_dot, pose_ddot)
    np.testing.assert_allclose(y @ theta, forces(theta), atol=1e-12)
    np.testing.assert_allclose(y @ other, forces(other), atol=1e-12)


def test_friction_model_and_its_smoothing():
    robot = asymmetric_robot()
    qd = jnp.array([0.5, -0.2, 1e-6, 0.0, -1.0, 0.01])
    f = tj.friction_forces(robot, qd)
    expected = robot.coulomb_friction * np.tanh(np.asarray(qd) / 1e-3) + robot.viscous_friction * qd
    np.testing.assert_allclose(f, expected, atol=1e-14)
    assert abs(float(f[3])) == 0.0
    fast = np.array([0, 4])  # well above the smoothing velocity: exactly sign(qd)
    np.testing.assert_allclose(f[fast], robot.coulomb_friction[fast] * np.sign(qd[fast])
                               + robot.viscous_friction[fast] * qd[fast], atol=1e-12)


def test_slender_rigid_bodies_equal_lumped_model_and_thick_bodies_differ():
    for robot in ROBOTS.values():
        for traj, t in SAMPLES[::2]:
            args = tj.trajectory_derivatives(TRAJECTORIES[traj], t)
            lumped = tj.inverse_dynamics(robot, *args)
            slender = tj.rigid_body_inverse_dynamics(robot, tj.slender_bodies(robot), *args)
            np.testing.assert_allclose(slender, lumped, atol=1e-10)
            thick = tj.rigid_body_inverse_dynamics(robot, tj.thick_bodies(robot, 0.02, 0.02), *args)
            assert 1e-6 < float(jnp.max(jnp.abs(thick - lumped))) < 0.1


def test_rigid_body_energy_balance_with_offset_payload():
    robot = tj.paper_robot()
    bodies = tj.thick_bodies(robot, 0.015, 0.01)
    inertia = jnp.array([[2e-3, 3e-4, -1e-4], [3e-4, 1.5e-3, 2e-4], [-1e-4, 2e-4, 1e-3]])
    bodies = type(bodies)(**{**bodies.__dict__, "payload_com": jnp.array([0.01, -0.02, 0.03]),
                             "payload_inertia": inertia})

    def energy(t):
        pose, pose_dot, _ = tj.trajectory_derivatives(wobble, t)
        s = tj.joint_kinematics(robot, pose, pose_dot, jnp.zeros(6))
        # Sliders (translating) + rods (translating C_i, rotating about n_i) + platform bodies.
        n = tj.kinematics.chain_axes(robot)[1]
        _, _, k, lhat, w = tj.rod_vectors(robot, s.joints)
        qd = s.joint_velocities
        v_c = qd[:3, None] * n + qd[3:6, None] * k
        v_rod = v_c + bodies.rod_com * qd[6:, None] * w
        rod_frames = jnp.stack([lhat, n, jnp.cross(lhat, n)], axis=2)
        omega_body = jnp.einsum("cji,cj->ci", rod_frames, qd[6:, None] * n)
        kinetic = 0.5 * jnp.sum(robot.horizontal_slider_masses * qd[:3] ** 2)
        kinetic += 0.5 * jnp.sum(robot.vertical_slider_masses * jnp.sum(v_c**2, axis=1))
        kinetic += 0.5 * bodies.rod_mass * jnp.sum(v_rod**2)
        kinetic += 0.5 * jnp.sum(omega_body * (omega_body @ bodies.rod_inertia.T))
        c, _ = tj.chain_points(robot, s.joints)
        potential = robot.gravity * (jnp.sum(robot.vertical_slider_masses * c[:, 2])
                                     + bodies.rod_mass * jnp.sum(c[:, 2] + bodies.rod_com * lhat[:, 2]))
        rot = tj.euler_zyx_matrix(pose[3:])
        from ttrs_jax.rotations import angular_velocity_acceleration

        omega, _ = angular_velocity_acceleration(pose[3:], pose_dot[3:], jnp.zeros(3))
        for mass, com, inert in ((bodies.platform_mass, bodies.platform_com, bodies.platform_inertia),
                                 (bodies.payload_mass, bodies.payload_com, bodies.payload_inertia)):
            v = pose_dot[:3] + jnp.cross(omega, rot @ com)
            kinetic += 0.5 * mass * v @ v + 0.5 * omega @ (rot @ inert @ rot.T) @ omega
            potential += robot.gravity * mass * (pose[2] + (rot @ com)[2])
        return kinetic + potential

    for t in (0.3, 1.1, 2.5):
        pose, pose_dot, pose_ddot = tj.trajectory_derivatives(wobble, t)
        forces = tj.rigid_body_inverse_dynamics(robot, bodies, pose, pose_dot, pose_ddot)
        qd = tj.joint_kinematics(robot, pose, pose_dot, pose_ddot).joint_velocities[:6]
        rate = float(jax.grad(energy)(jnp.asarray(t)))
        assert abs(float(forces @ qd) - rate) < 1e-10 * max(1.0, abs(rate))


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
def test_transformations_compose_jit_vmap_grad():
    robot = tj.paper_robot()
    times = jnp.linspace(0.0, float(tj.HELIX_DURATION), 7)
    poses, dots, ddots = tj.sample_trajectory(tj.paper_helix, times)
    batched = jax.jit(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0)))(robot, poses, dots, ddots)
    for i in range(7):
        np.testing.assert_allclose(batched[i], tj.inverse_dynamics(robot, poses[i], dots[i], ddots[i]), atol=1e-12)
    grads = jax.jacfwd(tj.inverse_dynamics)(robot, poses[3], dots[3], ddots[3])
    rev = jax.jacrev(tj.inverse_dynamics)(robot, poses[3], dots[3], ddots[3])
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(rev), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)
    h = 1e-6
    fd = (tj.inverse_dynamics(robot.replace(rod_length=0.3 + h), poses[3], dots[3], ddots[3])
          - tj.inverse_dynamics(robot.replace(rod_length=0.3 - h), poses[3], dots[3], ddots[3])) / (2 * h)
    np.testing.assert_allclose(grads.rod_length, fd, rtol=1e-5, atol=1e-7)


def test_float32_without_x64(tmp_path):
    """The library keeps float32 end to end when x64 is off (a fresh interpreter)."""
    import subprocess
    import sys

    code = (
        "import jax, jax.numpy as jnp, numpy as np, ttrs_jax as tj\n"
        "assert not jax.config.jax_enable_x64\n"
        "r = tj.paper_robot()\n"
        "p, pd, pdd = tj.trajectory_derivatives(tj.paper_helix, jnp.float32(1.0))\n"
        "q = jax.jit(tj.inverse_dynamics)(r, p, pd, pdd)\n"
        "assert q.dtype == jnp.float32, q.dtype\n"
        "print(' '.join(repr(float(v)) for v in q))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    q32 = np.array([float(v) for v in out.stdout.split()])
    q64 = tj.inverse_dynamics(tj.paper_robot(), *tj.trajectory_derivatives(tj.paper_helix, 1.0))
    np.testing.assert_allclose(q32, q64, atol=1e-4 * 14)


@pytest.mark.slow
def test_simulating_feedforward_forces_reproduces_the_trajectory():
    """Forward dynamics integrated (RK4) under the inverse-dynamics forces of a motion follows it."""
    robot = asymmetric_robot()

    def feedforward(t, pose, pose_dot):
        return tj.inverse_dynamics(robot, *tj.trajectory_derivatives(wobble, t))

    p0, pd0, _ = tj.trajectory_derivatives(wobble, 0.0)
    errors = []
    for dt, n in ((2e-3, 250), (1e-3, 500)):  # 0.5 s each
        times, poses, dots = jax.jit(lambda dt=dt, n=n: tj.simulate(robot, feedforward, p0, pd0, dt, n))()
        expected, expected_dots, _ = tj.sample_trajectory(wobble, times)
        errors.append(float(jnp.max(jnp.abs(poses - expected))))
        assert float(jnp.max(jnp.abs(dots - expected_dots))) < 1e-4
    assert errors[1] < 1e-7
    assert errors[0] / errors[1] > 10  # at least fourth-order convergence (16x per halving)


def test_multiplier_conditioning_is_the_scaled_determinant_and_size_free():
    """conditioning = |det A_u| / (2 prod_k 2 l s_k) in [0, 1]; the same for a robot and poses
    scaled by 1e-4 or 1e3 (float64 and float32), and the same validity."""
    from ttrs_jax.closure import constraint_jacobian
    from ttrs_jax.kinematics import platform_point_offsets

    robot = asymmetric_robot()
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(-0.08, 0.08, (64, 2)), rng.uniform(0.3, 0.45, 64),
                             rng.uniform(-0.3, 0.3, (64, 3))])
    result = jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0))(robot, poses, 0 * poses, 0 * poses)
    assert np.asarray(result.valid).mean() > 0.9
    p = np.asarray(platform_point_offsets(robot))
    sides = np.linalg.norm(p[[1, 2, 0]] - p[[0, 1, 2]], axis=1)
    jac = np.asarray(jax.vmap(constraint_jacobian, (None, 0))(robot, result.joint_state.joints))
    expected = np.abs(np.linalg.det(jac[:, :, 6:])) / (2 * np.prod(2 * float(robot.rod_length) * sides))
    conditioning = np.asarray(result.conditioning)
    np.testing.assert_allclose(conditioning, expected, rtol=1e-12)
    assert np.all((conditioning >= 0) & (conditioning <= 1)) and conditioning.max() > 0.2
    for scale, dtype, tol in ((1e-4, jnp.float64, 1e-10), (1e3, jnp.float64, 1e-10), (1e-4, jnp.float32, 1e-4)):
        small = robot.replace(base_radius=robot.base_radius * scale, rod_length=robot.rod_length * scale,
                              platform_radius=robot.platform_radius * scale).astype(dtype)
        scaled = (poses * np.r_[[scale] * 3, [1.0] * 3]).astype(dtype)
        fast = tj.batch_inverse_dynamics_detailed(small, scaled, 0 * scaled, 0 * scaled)
        np.testing.assert_allclose(fast.conditioning, conditioning, rtol=tol, atol=tol)
        np.testing.assert_array_equal(fast.valid, np.asarray(result.valid))
