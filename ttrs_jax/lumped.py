"""Equivalent lumped masses (Section 3): the paper's dynamic model of the moving bodies.

Replacement (eq. 8; exact for a slender rod and a thin triangular plate, see docs/model.md):
  - rod C_i A_i (m_b): m_b/6 at C_i, 2 m_b/3 at its midpoint, m_b/6 at A_i;
  - platform (M): M/12 at each A_i, 3M/4 at the centroid of the A_i triangle;
  - payload (m): a point mass at o;
  - horizontal slider m_i moves with q_i n_i, vertical slider m_{i+3} with C_i.

The stage :func:`lumped_generalized_forces` returns the left-hand side of the Lagrange equations
(9)-(10), d/dt dL/dqd_j - dL/dq_j = sum_p m_p (ddx_p + g k) . dx_p/dq_j, for all nine coordinates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .kinematics import chain_axes, chain_points, payload_weights, rod_vectors
from .robot import Robot


def lumped_generalized_forces(robot: Robot, joints, joint_velocities, joint_accelerations):
    """Generalized inertia + gravity forces F_j [9] of the lumped model (N for q1..q6, N m for u).

    Per chain i the points C_i, rod midpoint and A_i have accelerations (ERRATA eq. 7)
      a_C = qdd_i n_i + qdd_{i+3} k,   a_A = a_C + l (udd_i w_i - ud_i^2 lhat_i),
    and Jacobians J_C = [n, k, 0], J_mid = [n, k, l w / 2], J_A = [n, k, l w] (eq. 6). The
    platform centroid and the payload move with weighted sums of the a_A (o = sum_i w_i A_i).
    Reproduces eq. (11)-(13) (ERRATA applied) for the symmetric robot.
    """
    _, n, k, lhat, w = rod_vectors(robot, joints)
    ud = joint_velocities[6:]
    qdd_h, qdd_v, udd = joint_accelerations[:3], joint_accelerations[3:6], joint_accelerations[6:]
    length = robot.rod_length
    g = robot.gravity * k

    a_c = qdd_h[:, None] * n + qdd_v[:, None] * k
    a_rod = length * (udd[:, None] * w - (ud**2)[:, None] * lhat)  # a_A - a_C
    a_a = a_c + a_rod
    weights = payload_weights(robot)

    m_b, m_plat, m_load = robot.rod_mass, robot.platform_mass, robot.payload_mass
    # Force on A_i's Jacobian J_A = [n, k, l w]: A_i lumps, platform centroid share, payload share.
    f_a = (
        (m_b / 6 + m_plat / 12) * (a_a + g)
        + (m_plat / 4) * (jnp.mean(a_a, axis=0) + g)
        + (m_load * weights)[:, None] * (weights @ a_a + g)
    )
    # Forces on J_C = [n, k, 0] (vertical slider and C_i lump) and J_mid (2 m_b / 3).
    f_c = (robot.vertical_slider_masses[:, None] + m_b / 6) * (a_c + g)
    f_mid = (2 * m_b / 3) * (a_c + a_rod / 2 + g)

    def dot(x, y):
        return jnp.sum(x * y, axis=1)

    f_ck = f_c + f_mid + f_a  # every point moves with n_i and k
    forces_h = robot.horizontal_slider_masses * qdd_h + dot(f_ck, n)
    forces_v = dot(f_ck, k)
    forces_u = length * dot(f_mid / 2 + f_a, w)
    return jnp.concatenate([forces_h, forces_v, forces_u])


def lumped_point_masses(robot: Robot, joints) -> tuple[jax.Array, jax.Array]:
    """Positions [P, 3] (m) and masses [P] (kg) of every lumped point mass, from joints [9].

    Used for energies (eq. 10) and as an independent reference in tests. The horizontal sliders
    are put at height 0 (their height h is constant and drops out).
    """
    e, n = chain_axes(robot)
    c, a = chain_points(robot, joints)
    sliders_h = robot.base_radius * e + joints[:3, None] * n
    centroid = jnp.mean(a, axis=0, keepdims=True)
    payload = (payload_weights(robot) @ a)[None]
    positions = jnp.concatenate([sliders_h, c, (c + a) / 2, a, centroid, payload])
    m_b, m_plat = robot.rod_mass, robot.platform_mass
    ones = jnp.ones(3, dtype=a.dtype)
    masses = jnp.concatenate(
        [
            robot.horizontal_slider_masses,
            robot.vertical_slider_masses + m_b / 6,
            2 * m_b / 3 * ones,
            (m_b / 6 + m_plat / 12) * ones,
            jnp.stack([3 * m_plat / 4]),
            jnp.stack([robot.payload_mass]),
        ]
    )
    return positions, masses


def lumped_energy(robot: Robot, joints, joint_velocities) -> tuple[jax.Array, jax.Array]:
    """Kinetic energy T and potential energy V [J] of the lumped model (eq. 10, V up to a constant)."""
    positions, velocities, masses = jax.jvp(
        lambda q: lumped_point_masses(robot, q), (joints,), (joint_velocities,), has_aux=True
    )
    kinetic = 0.5 * jnp.sum(masses * jnp.sum(velocities**2, axis=1))
    potential = robot.gravity * jnp.sum(masses * positions[:, 2])
    return kinetic, potential

