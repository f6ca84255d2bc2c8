"""Closure equations (eq. 5), the constraint Jacobian A_kj (eq. 9) and the direct geometric model.

The three closure equations keep the guiding points at the platform's side lengths:

    f_k(q) = |A_b - A_a|^2 - |p_b - p_a|^2 = 0,   (a, b) = (1, 2), (2, 3), (3, 1)   (eq. 5)

With the nine coordinates q = (q1..q6, u1..u3), A_kj = df_k/dq_j is [3, 9]. Given the six actuated
joints, eq. (5) has three unknowns u1..u3 (the print's "five" is a typo), solved by Newton.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .kinematics import chain_points, payload_weights, platform_point_offsets, rod_vectors
from .linalg3 import det3, solve3
from .robot import Robot
from .rotations import matrix_to_euler_zyx, triad

# numpy, not jnp: no JAX backend start at import (device-count settings must stay possible)
_PAIR_A = np.array([0, 1, 2])
_PAIR_B = np.array([1, 2, 0])


def closure_residuals(robot: Robot, joints) -> jax.Array:
    """f_k(q) [3] of eq. (5) [m^2]; zero on an assembled mechanism."""
    _, a = chain_points(robot, joints)
    p = platform_point_offsets(robot)
    d = a[_PAIR_B] - a[_PAIR_A]
    dp = p[_PAIR_B] - p[_PAIR_A]
    return jnp.sum(d * d, axis=1) - jnp.sum(dp * dp, axis=1)


def guiding_point_jacobians(robot: Robot, joints) -> jax.Array:
    """dA_i/d(q_i, q_{i+3}, u_i) = J_i = [n_i, k, l w_i] of eq. (6), [3 chains, 3 xyz, 3 coords].

    w_i = dlhat_i/du_i = (sin u_i cos d_i, sin u_i sin d_i, cos u_i) (ERRATA: the print's "1 w_i").
    """
    _, n, k, _, w = rod_vectors(robot, joints)
    return jnp.stack([n, k, robot.rod_length * w], axis=2)


def multiplier_row_scales(robot: Robot) -> jax.Array:
    """2 l s_k [3] (m^2): the largest |entry| that row k of A_u = A[:, 6:9] can have, since its
    entries are 2 l d_k.w_i with |d_k| = s_k (the platform's side of pair k) and |w_i| = 1. The
    unit of :func:`ttrs_jax.dynamics.multiplier_conditioning`; 0 for coincident platform points
    (double-where: finite gradients)."""
    p = platform_point_offsets(robot)
    dp = p[_PAIR_B] - p[_PAIR_A]
    squared = jnp.sum(dp * dp, axis=1)
    side = jnp.where(squared > 0, jnp.sqrt(jnp.where(squared > 0, squared, 1.0)), 0.0)
    return 2.0 * robot.rod_length * side


def constraint_jacobian(robot: Robot, joints) -> jax.Array:
    """A_kj = df_k/dq_j [3, 9] (eq. 9), hand-derived: row k holds 2 d_k^T J_b and -2 d_k^T J_a."""
    _, a = chain_points(robot, joints)
    jac = guiding_point_jacobians(robot, joints)
    d = a[_PAIR_B] - a[_PAIR_A]
    grad_b = 2.0 * jnp.einsum("kx,kxt->kt", d, jac[_PAIR_B])
    grad_a = -2.0 * jnp.einsum("kx,kxt->kt", d, jac[_PAIR_A])
    rows = jnp.arange(3)[:, None]
    cols_b = 3 * jnp.arange(3)[None, :] + _PAIR_B[:, None]
    cols_a = 3 * jnp.arange(3)[None, :] + _PAIR_A[:, None]
    out = jnp.zeros((3, 9), dtype=d.dtype)
    return out.at[rows, cols_b].add(grad_b).at[rows, cols_a].add(grad_a)


def pose_from_guiding_points(robot: Robot, points) -> jax.Array:
    """Platform pose [6] from the guiding points A_i (rows of [3, 3]).

    o = sum_i w_i A_i (barycentric weights of o in the platform triangle) and R maps the platform
    triangle's frame onto the frame of the A_i triangle (exact when eq. 5 holds).
    """
    rotation = triad(points) @ triad(platform_point_offsets(robot)).T
    centre = payload_weights(robot) @ points
    return jnp.concatenate([centre, matrix_to_euler_zyx(rotation)])


class ForwardKinematics(NamedTuple):
    """Result of the direct geometric model.

    pose: [6] platform pose. joints: [9] all coordinates (the six given ones and u1..u3).
    residual: [] max |f_k| after the Newton iterations [m^2].
    converged: [] bool: residual below tolerance, rods up (sin u_i > 0), platform not flipped.
    """

    pose: jax.Array
    joints: jax.Array
    residual: jax.Array
    converged: jax.Array


def _damped_newton_step(jacobian, residual, max_step=0.5):
    """Newton step -J^{-1} f, limited to max_step rad, zero where J is singular (double-where)."""
    det = det3(jacobian)
    ok = jnp.abs(det) > 1e-30
    step = solve3(jnp.where(ok, jacobian, jnp.eye(3, dtype=jacobian.dtype)), residual)
    step = jnp.where(ok, step, 0.0)
    scale = jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(step)), 1e-30))
    return -scale * step


def forward_kinematics(
    robot: Robot, actuated_joints, passive_guess=None, iterations: int = 30
) -> ForwardKinematics:
    """Direct geometric model: actuated joints (q1..q6) [6] -> pose, by Newton on eq. (5) for u.

    passive_guess: [3] start for u1..u3 [rad] (default: rods vertical, pi/2). The result is
    differentiable by the implicit-function theorem (``jax.lax.custom_root``), so gradients do
    not flow through the iterations. ``iterations`` is static; check ``converged``.

    Eq. (5) can have several solutions (assembly modes), some close together near parallel
    singularities; Newton returns the one its guess leads to. Within +-8 cm and +-0.3 rad of the
    home pose the default guess recovers every pose; when tracking a motion, pass the previous
    sample's u as ``passive_guess``.
    """
    actuated_joints = jnp.asarray(actuated_joints)
    dtype = actuated_joints.dtype
    if passive_guess is None:
        passive_guess = jnp.full((3,), jnp.pi / 2, dtype=dtype)

    def residual(u):
        return closure_residuals(robot, jnp.concatenate([actuated_joints, u]))

    def newton(f, u0):
        def body(_, u):
            jac = constraint_jacobian(robot, jnp.concatenate([actuated_joints, u]))[:, 6:]
            return u + _damped_newton_step(jac, f(u))

        return jax.lax.fori_loop(0, iterations, body, u0)

    def tangent_solve(g, y):
        return solve3(jax.jacfwd(g)(y), y)

    u = jax.lax.custom_root(residual, passive_guess, newton, tangent_solve)
    joints = jnp.concatenate([actuated_joints, u])
    _, points = chain_points(robot, joints)
    pose = pose_from_guiding_points(robot, points)
    res = jnp.max(jnp.abs(residual(u)))
    tol = 1e3 * jnp.finfo(dtype).eps * robot.platform_radius**2
    p = platform_point_offsets(robot)
    normal_sign = jnp.sign(jnp.cross(p[1] - p[0], p[2] - p[0])[2])
    flipped = normal_sign * jnp.cross(points[1] - points[0], points[2] - points[0])[2] <= 0
    converged = (res <= tol) & jnp.all(jnp.sin(u) > 0) & ~flipped
    return ForwardKinematics(pose=pose, joints=joints, residual=res, converged=converged)
