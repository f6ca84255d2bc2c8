"""Inverse kinematics of the 3-TTRS: pose -> all nine joint coordinates, velocities, accelerations.

Geometry of chain i (the paper's eq. 1, with e_i = (cos d_i, sin d_i, 0), n_i = (-sin d_i, cos d_i, 0),
k = (0, 0, 1)):

    C_i = R e_i + q_i n_i + q_{i+3} k                 (rod joint, carried by the vertical slider)
    A_i = C_i + l lhat_i,  lhat_i = -cos u_i e_i + sin u_i k      (guiding point, eq. 1)

The horizontal slider i moves along n_i, the vertical slider i+3 along k on top of it, and the rod
turns about n_i by the passive angle u_i. Joint vector order everywhere: ``(q1..q6, u1..u3)``.
The default (and only) assembly branch has the rods pointing up, sin u_i > 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .linalg3 import solve3
from .robot import Robot
from .rotations import angular_velocity_acceleration, euler_zyx_matrix

_MIN_SINE_SQ = 1e-12


def clamped_rod_sine(rod_cosine):
    """sin u_i = sqrt(max(1 - cos^2 u_i, 1e-12)) (eq. 4, rods up): finite values and gradients at
    and beyond the workspace edge, where the pose is flagged unreachable instead."""
    return jnp.sqrt(jnp.maximum(1.0 - rod_cosine**2, _MIN_SINE_SQ))

MIN_ROD_SINE = 1e-3
"""sin u_i below this (rod within 0.06 deg of horizontal) is a singular configuration of chain i."""


def usable_rod(cos_u, sin_u):
    """(cos, sin) to compute chain i with: the rod's own where sin u_i >= MIN_ROD_SINE, else those
    of a vertical rod (0, 1) at the same guiding point.

    Double-where: at and beyond the edge the sample is invalid anyway, and 1 / sin u (up to 1e6)
    squared in the accelerations overflowed float32 forces and their gradients (NaN) for poses far
    out of reach with velocity. The reported rod cosines and sines stay the geometry's own.
    """
    usable = sin_u >= MIN_ROD_SINE
    return jnp.where(usable, cos_u, 0.0), jnp.where(usable, sin_u, 1.0)


class JointState(NamedTuple):
    """Joint-space state of the nine generalized coordinates (q1..q6 [m], u1..u3 [rad]).

    joints, joint_velocities, joint_accelerations: [9] each.
    rod_cosines, rod_sines: [3] cos u_i and sin u_i (eq. 4).
    reachable: [] bool, every guiding point within reach of its rod (|cos u_i| < 1).
    """

    joints: jax.Array
    joint_velocities: jax.Array
    joint_accelerations: jax.Array
    rod_cosines: jax.Array
    rod_sines: jax.Array
    reachable: jax.Array


def chain_axes(robot: Robot) -> tuple[jax.Array, jax.Array]:
    """Radial unit vectors e_i and horizontal-guide directions n_i, rows of two [3, 3] arrays."""
    c, s = jnp.cos(robot.base_angles), jnp.sin(robot.base_angles)
    zero = jnp.zeros_like(c)
    return jnp.stack([c, s, zero], axis=1), jnp.stack([-s, c, zero], axis=1)


def platform_point_offsets(robot: Robot) -> jax.Array:
    """p_i = oA_i in the platform frame, rows of [3, 3] (eq. 2) [m]."""
    a = robot.platform_angles
    r = robot.platform_radius
    return jnp.stack([r * jnp.cos(a), r * jnp.sin(a), jnp.zeros_like(a)], axis=1)


def payload_weights(robot: Robot) -> jax.Array:
    """Barycentric weights w [3] with o = sum_i w_i A_i (1/3 each for a symmetric platform)."""
    p = platform_point_offsets(robot)
    system = jnp.stack([p[:, 0], p[:, 1], jnp.ones(3, dtype=p.dtype)])
    rhs = jnp.array([0.0, 0.0, 1.0], dtype=p.dtype)
    return solve3(system, rhs)


def guiding_point_kinematics(robot: Robot, pose, pose_dot, pose_ddot):
    """Positions, velocities and accelerations of the guiding points A_i, each [3, 3] (rows i).

    Eq. (2) and its time derivatives (below eq. 7): A_i = X + R p_i,
    dA_i = dX + omega x (R p_i), ddA_i = ddX + eps x (R p_i) + omega x (omega x R p_i).
    """
    rp = platform_point_offsets(robot) @ euler_zyx_matrix(pose[3:]).T
    omega, eps = angular_velocity_acceleration(pose[3:], pose_dot[3:], pose_ddot[3:])
    omega_b = jnp.broadcast_to(omega, rp.shape)
    pos = pose[:3] + rp
    vel = pose_dot[:3] + jnp.cross(omega_b, rp)
    acc = (
        pose_ddot[:3]
        + jnp.cross(jnp.broadcast_to(eps, rp.shape), rp)
        + jnp.cross(omega_b, jnp.cross(omega_b, rp))
    )
    return pos, vel, acc


def chain_inverse_kinematics(robot: Robot, points, point_velocities, point_accelerations):
    """Joint state from the guiding points' positions, velocities, accelerations ([3, 3] each).

    Positions by eq. (3)-(4): q_i = A_i . n_i, cos u_i = (R - A_i . e_i) / l, sin u_i > 0,
    q_{i+3} = Z_i - l sin u_i. Velocities and accelerations solve eq. (6)-(7) in closed form,
    J_i qd_i = dA_i and J_i qdd_i = ddA_i + l ud_i^2 lhat_i with J_i = [n_i, k, l w_i],
    w_i = dlhat_i/du_i = (sin u_i e_i + cos u_i k): n_i, e_i and k pick the three components.
    A chain with sin u_i < MIN_ROD_SINE (invalid) is computed with a vertical rod
    (:func:`usable_rod`).
    """
    e, n = chain_axes(robot)
    length = robot.rod_length
    rod_cosines = (robot.base_radius - jnp.sum(points * e, axis=1)) / length
    rod_sines = clamped_rod_sine(rod_cosines)
    cos_u, sin_u = usable_rod(rod_cosines, rod_sines)
    q_h = jnp.sum(points * n, axis=1)
    q_v = points[:, 2] - length * sin_u
    u = jnp.arctan2(sin_u, cos_u)

    def solve_chain(rhs):  # J_i x = rhs for the three chains at once
        x_u = jnp.sum(rhs * e, axis=1) / (length * sin_u)
        return jnp.sum(rhs * n, axis=1), rhs[:, 2] - length * cos_u * x_u, x_u

    qd_h, qd_v, ud = solve_chain(point_velocities)
    lhat = -cos_u[:, None] * e + sin_u[:, None] * jnp.array([0.0, 0.0, 1.0], dtype=e.dtype)
    qdd_h, qdd_v, udd = solve_chain(point_accelerations + (length * ud**2)[:, None] * lhat)
    return JointState(
        joints=jnp.concatenate([q_h, q_v, u]),
        joint_velocities=jnp.concatenate([qd_h, qd_v, ud]),
        joint_accelerations=jnp.concatenate([qdd_h, qdd_v, udd]),
        rod_cosines=rod_cosines,
        rod_sines=rod_sines,
        reachable=jnp.all(rod_cosines**2 < 1.0),
    )


def joint_kinematics(robot: Robot, pose, pose_dot, pose_ddot) -> JointState:
    """Pose [6], its first and second time derivatives [6] -> :class:`JointState` (eq. 2-7)."""
    return chain_inverse_kinematics(robot, *guiding_point_kinematics(robot, pose, pose_dot, pose_ddot))


def inverse_kinematics(robot: Robot, pose) -> jax.Array:
    """Inverse geometric model: pose [6] -> joints [9] = (q1..q6 [m], u1..u3 [rad]) (eq. 3-4)."""
    zeros = jnp.zeros_like(pose)
    return joint_kinematics(robot, pose, zeros, zeros).joints


def rod_vectors(robot: Robot, joints):
    """Unit vectors of each chain, rows of [3, 3] arrays: e_i, n_i, k, the rod direction
    lhat_i = -cos u_i e_i + sin u_i k and its derivative w_i = dlhat_i/du_i = sin u_i e_i + cos u_i k."""
    e, n = chain_axes(robot)
    k = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], dtype=e.dtype), e.shape)
    c, s = jnp.cos(joints[6:])[:, None], jnp.sin(joints[6:])[:, None]
    return e, n, k, -c * e + s * k, s * e + c * k


def chain_points(robot: Robot, joints) -> tuple[jax.Array, jax.Array]:
    """Rod joints C_i and guiding points A_i, rows of [3, 3] each, from joints [9] (eq. 1)."""
    e, n = chain_axes(robot)
    q_h, q_v, u = joints[:3], joints[3:6], joints[6:]
    k = jnp.array([0.0, 0.0, 1.0], dtype=e.dtype)
    c = robot.base_radius * e + q_h[:, None] * n + q_v[:, None] * k
    a = c + robot.rod_length * (-jnp.cos(u)[:, None] * e + jnp.sin(u)[:, None] * k)
    return c, a
