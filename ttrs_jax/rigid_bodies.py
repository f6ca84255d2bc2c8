"""Continuous-mass model: rods, platform and payload as rigid bodies with full inertia tensors.

This is the model the paper compares its lumped masses against (Section 4). Sliders translate, so
their masses act as in the lumped model. Each rod turns about n_i with angular velocity ud_i n_i;
the platform and payload move with the pose. Their Newton-Euler wrenches are mapped onto the nine
coordinates through the guiding points (virtual work), then the same multiplier stage as the lumped
model (eq. 9) gives Q. With slender rods, a thin triangular plate and a point payload
(:func:`slender_bodies`) it equals the lumped model exactly; :func:`thick_bodies` quantifies the
lumping error.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .dynamics import InverseDynamicsResult, complete_inverse_dynamics
from .kinematics import (
    chain_points,
    joint_kinematics,
    payload_weights,
    platform_point_offsets,
    rod_vectors,
)
from .linalg3 import solve3
from .robot import Robot
from .rotations import angular_velocity_acceleration, euler_zyx_matrix


@dataclasses.dataclass(frozen=True)
class RigidBodyInertias:
    """Inertial parameters of the rods, the platform and the payload (every field a leaf).

    rod_mass: [] kg, each rod. rod_com: [] distance of the rod's centre of mass from C_i along
      C_i -> A_i [m]. rod_inertia: [3, 3] about the rod's centre of mass, in the rod frame
      (x = lhat_i from C_i to A_i, y = n_i the joint axis, z = x cross y) [kg m^2].
    platform_mass: [] kg. platform_com: [3] centre of mass in the platform frame, from o [m].
      platform_inertia: [3, 3] about its centre of mass, platform frame [kg m^2].
    payload_mass, payload_com, payload_inertia: the same for the payload.
    """

    rod_mass: jax.Array
    rod_com: jax.Array
    rod_inertia: jax.Array
    platform_mass: jax.Array
    platform_com: jax.Array
    platform_inertia: jax.Array
    payload_mass: jax.Array
    payload_com: jax.Array
    payload_inertia: jax.Array


jax.tree_util.register_dataclass(
    RigidBodyInertias,
    data_fields=[f.name for f in dataclasses.fields(RigidBodyInertias)],
    meta_fields=[],
)


def _inertia_from_second_moment(second_moment):
    """Inertia tensor I = tr(S) 1 - S from the second moment S = sum m r r^T."""
    return jnp.trace(second_moment) * jnp.eye(3, dtype=second_moment.dtype) - second_moment


def thick_bodies(robot: Robot, rod_radius=0.0, platform_thickness=0.0) -> RigidBodyInertias:
    """Solid cylindrical rods of radius ``rod_radius`` [m], a uniform triangular plate of
    thickness ``platform_thickness`` [m] (mid-plane through the A_i) and a point payload at o.

    Rod: I = m_b diag(rho^2 / 2, l^2/12 + rho^2/4, l^2/12 + rho^2/4). Plate with vertices A_i
    about its centroid: second moment (M/12) sum_i v_i v_i^T + M h^2/12 e_z e_z^T.
    """
    m_b, length = robot.rod_mass, robot.rod_length
    rho2 = jnp.asarray(rod_radius) ** 2
    perp = m_b * (length**2 / 12 + rho2 / 4)
    rod_inertia = jnp.diag(jnp.stack([m_b * rho2 / 2, perp, perp]))
    p = platform_point_offsets(robot)
    centroid = jnp.mean(p, axis=0)
    v = p - centroid
    m_plat = robot.platform_mass
    second = m_plat / 12 * v.T @ v
    second = second.at[2, 2].add(m_plat * jnp.asarray(platform_thickness) ** 2 / 12)
    zeros3 = jnp.zeros(3, dtype=p.dtype)
    return RigidBodyInertias(
        rod_mass=m_b,
        rod_com=length / 2,
        rod_inertia=rod_inertia,
        platform_mass=m_plat,
        platform_com=centroid,
        platform_inertia=_inertia_from_second_moment(second),
        payload_mass=robot.payload_mass,
        payload_com=zeros3,
        payload_inertia=jnp.zeros((3, 3), dtype=p.dtype),
    )


def slender_bodies(robot: Robot) -> RigidBodyInertias:
    """Slender rods, a thin plate and a point payload: the bodies the lumped masses replace exactly."""
    return thick_bodies(robot, 0.0, 0.0)


def _body_wrench(mass, com, inertia, rotation, acc_o, omega, eps, gravity):
    """Inertia + gravity wrench (force [3], moment about o [3]) of a body rigidly on the platform."""
    r = rotation @ com
    acc = acc_o + jnp.cross(eps, r) + jnp.cross(omega, jnp.cross(omega, r))
    force = mass * (acc + gravity)
    inertia_w = rotation @ inertia @ rotation.T
    moment = jnp.cross(r, force) + inertia_w @ eps + jnp.cross(omega, inertia_w @ omega)
    return force, moment


def platform_guiding_point_forces(robot: Robot, force, moment, points, centre):
    """Forces G_i [3, 3] on the guiding points equivalent (in virtual work) to a wrench at o.

    Rigid virtual motions delta A_i = delta o + delta theta x rho_i (rho_i = A_i - o) give
    delta o = sum w_i delta A_i and delta theta = K sum_j rho_j x (delta A_j - delta o) with
    K = (sum_j |rho_j|^2 1 - rho_j rho_j^T)^-1, so G_i = w_i f + mu x rho_i - w_i mu x sum_j rho_j,
    mu = K moment.
    """
    w = payload_weights(robot)
    rho = points - centre
    k_inv = jnp.sum(rho * rho) * jnp.eye(3, dtype=rho.dtype) - rho.T @ rho
    mu = solve3(k_inv, moment)
    mu_b = jnp.broadcast_to(mu, rho.shape)
    return (
        w[:, None] * force
        + jnp.cross(mu_b, rho)
        - w[:, None] * jnp.cross(mu, jnp.sum(rho, axis=0))
    )


def rigid_body_generalized_forces(
    robot: Robot, bodies: RigidBodyInertias, pose, pose_dot, pose_ddot, state
) -> jax.Array:
    """Generalized inertia + gravity forces F [9] of the continuous-mass model (eq. 9 left side)."""
    _, n, k, lhat, w = rod_vectors(robot, state.joints)
    qdd, ud = state.joint_accelerations, state.joint_velocities[6:]
    qdd_h, qdd_v, udd = qdd[:3], qdd[3:6], qdd[6:]
    g = robot.gravity * k
    a_c = qdd_h[:, None] * n + qdd_v[:, None] * k

    def dot(x, y):
        return jnp.sum(x * y, axis=1)

    # Sliders: horizontal ones move along n_i, vertical ones with C_i.
    f_slider = robot.vertical_slider_masses[:, None] * (a_c + g)
    # Rods: centre of mass C_i + c lhat_i, angular velocity ud n_i, acceleration udd n_i.
    c = bodies.rod_com
    a_rod = a_c + c * (udd[:, None] * w - (ud**2)[:, None] * lhat)
    f_rod = bodies.rod_mass * (a_rod + g)
    rod_frames = jnp.stack([lhat, n, jnp.cross(lhat, n)], axis=2)  # [chain, xyz, body axis]
    inertia_w = jnp.einsum("cij,jk,clk->cil", rod_frames, bodies.rod_inertia, rod_frames)
    i_n = jnp.einsum("cij,cj->ci", inertia_w, n)
    torque = udd[:, None] * i_n + (ud**2)[:, None] * jnp.cross(n, i_n)
    # Platform and payload: Newton-Euler from the pose, mapped onto the guiding points.
    rotation = euler_zyx_matrix(pose[3:])
    omega, eps = angular_velocity_acceleration(pose[3:], pose_dot[3:], pose_ddot[3:])
    wrenches = [
        _body_wrench(m, com, inertia, rotation, pose_ddot[:3], omega, eps, g[0])
        for m, com, inertia in (
            (bodies.platform_mass, bodies.platform_com, bodies.platform_inertia),
            (bodies.payload_mass, bodies.payload_com, bodies.payload_inertia),
        )
    ]
    force = wrenches[0][0] + wrenches[1][0]
    moment = wrenches[0][1] + wrenches[1][1]
    _, points = chain_points(robot, state.joints)
    f_a = platform_guiding_point_forces(robot, force, moment, points, pose[:3])

    f_ck = f_slider + f_rod + f_a
    forces_h = robot.horizontal_slider_masses * qdd_h + dot(f_ck, n)
    forces_v = dot(f_ck, k)
    forces_u = dot(f_rod, c * w) + dot(f_a, robot.rod_length * w) + dot(torque, n)
    return jnp.concatenate([forces_h, forces_v, forces_u])


def rigid_body_inverse_dynamics_detailed(
    robot: Robot, bodies: RigidBodyInertias, pose, pose_dot, pose_ddot
) -> InverseDynamicsResult:
    """Continuous-mass inverse dynamics of one sample, with all intermediate results."""
    state = joint_kinematics(robot, pose, pose_dot, pose_ddot)
    forces = rigid_body_generalized_forces(robot, bodies, pose, pose_dot, pose_ddot, state)
    return complete_inverse_dynamics(robot, state, forces)


def rigid_body_inverse_dynamics(
    robot: Robot, bodies: RigidBodyInertias, pose, pose_dot, pose_ddot
) -> jax.Array:
    """Actuator forces Q1..Q6 [6] N of the continuous-mass model (sliders' masses from ``robot``;
    rod, platform and payload from ``bodies``)."""
    return rigid_body_inverse_dynamics_detailed(robot, bodies, pose, pose_dot, pose_ddot).actuator_forces
