"""Orientation of the platform: Z-Y-X Euler angles, angular velocity and acceleration.

``R = Rz(psi) @ Ry(theta) @ Rx(phi)``; angles are ``(psi, theta, phi)`` [rad], the last three
entries of a pose. Angular velocity ``omega`` and acceleration ``epsilon`` are expressed in the base
frame (the paper's ``[R] (omega x p_i)`` with omega in the platform frame is the same vector).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def euler_zyx_matrix(angles: jax.Array) -> jax.Array:
    """Rotation matrix [3, 3] of Z-Y-X Euler angles ``(psi, theta, phi)`` [3] (eq. 2's [R])."""
    psi, theta, phi = angles[0], angles[1], angles[2]
    cz, sz = jnp.cos(psi), jnp.sin(psi)
    cy, sy = jnp.cos(theta), jnp.sin(theta)
    cx, sx = jnp.cos(phi), jnp.sin(phi)
    return jnp.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ]
    )


def euler_rate_matrix(angles: jax.Array) -> jax.Array:
    """E [3, 3] with ``omega = E @ angles_dot`` (base-frame angular velocity, rad/s)."""
    psi, theta = angles[0], angles[1]
    cz, sz = jnp.cos(psi), jnp.sin(psi)
    cy, sy = jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(psi), jnp.ones_like(psi)
    return jnp.array([[zero, -sz, cz * cy], [zero, cz, sz * cy], [one, zero, -sy]])


def angular_velocity_acceleration(angles, angles_dot, angles_ddot):
    """Base-frame angular velocity omega [3] (rad/s) and acceleration epsilon [3] (rad/s^2)."""
    psi, theta = angles[0], angles[1]
    dpsi, dtheta = angles_dot[0], angles_dot[1]
    cz, sz = jnp.cos(psi), jnp.sin(psi)
    cy, sy = jnp.cos(theta), jnp.sin(theta)
    zero = jnp.zeros_like(psi)
    e_dot = jnp.array(
        [
            [zero, -cz * dpsi, -sz * dpsi * cy - cz * sy * dtheta],
            [zero, -sz * dpsi, cz * dpsi * cy - sz * sy * dtheta],
            [zero, zero, -cy * dtheta],
        ]
    )
    e = euler_rate_matrix(angles)
    return e @ angles_dot, e @ angles_ddot + e_dot @ angles_dot


def matrix_to_euler_zyx(rotation: jax.Array) -> jax.Array:
    """Z-Y-X Euler angles ``(psi, theta, phi)`` [3] of a rotation matrix [3, 3].

    theta is taken in [-pi/2, pi/2]; the representation is singular at |theta| = pi/2 (gimbal
    lock), far outside the 3-TTRS workspace.
    """
    theta = jnp.arcsin(jnp.clip(-rotation[2, 0], -1.0, 1.0))
    psi = jnp.arctan2(rotation[1, 0], rotation[0, 0])
    phi = jnp.arctan2(rotation[2, 1], rotation[2, 2])
    return jnp.stack([psi, theta, phi])


def safe_normalize(v: jax.Array) -> jax.Array:
    """v / |v| with a finite value and gradient at v = 0 (double-where)."""
    sq = jnp.sum(v * v)
    ok = sq > 0
    return v / jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 1.0)


def triad(points: jax.Array) -> jax.Array:
    """Orthonormal frame [3, 3] (columns x, y, z) of three points [3, 3] (rows):
    x along P2 - P1, z normal to the plane of the three points."""
    x = safe_normalize(points[1] - points[0])
    z = safe_normalize(jnp.cross(x, points[2] - points[0]))
    return jnp.stack([x, jnp.cross(z, x), z], axis=1)
