"""The actuator forces along a fixed path as an affine function of the time scaling (JAX).

Along pose(s), with b = sdot^2 and a = sddot, pose_dot = pose' sdot and
pose_ddot = pose' a + pose'' b. The lumped model's Q (eq. 9-13) is affine in pose_ddot and quadratic
in pose_dot, so without friction

    Q(s) = m(s) a + c(s) b + g(s)                                        [6] N

with m = dQ/dpose_ddot . pose' [N s^2], c = dQ/dpose_ddot . pose'' + (velocity-quadratic part at
pose_dot = pose') [N s^2], g = Q(pose, 0, 0) [N]. All three come from :func:`inverse_dynamics`
itself, the single source of truth: g at rest, m by a jvp in pose_ddot along pose', and
c = Q(pose, pose', pose'') - g. Friction (coulomb tanh(qd / v_s) + viscous qd, with
qd = dq/ds sdot) is not affine in b; it is returned as the joint rates dq/ds [6] for the solver.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.dynamics import inverse_dynamics, inverse_dynamics_detailed
from ttrs_jax.robot import Robot

from .paths import path_derivatives


class PathDynamics(NamedTuple):
    """Coefficients of Q(s) = m a + c b + g (+ friction) at one path parameter s.

    m: [6] N s^2, coefficient of a = sddot. c: [6] N s^2, coefficient of b = sdot^2.
    g: [6] N, force at rest (gravity). joint_rates: [6] dq_j/ds of the actuated joints [m].
    valid: [] bool, pose in the workspace and away from singularities; rod_cosines, rod_sines [3]
    and conditioning [] say why not (see :func:`ttrs_jax.workspace.invalid_reason`).
    """

    m: jax.Array
    c: jax.Array
    g: jax.Array
    joint_rates: jax.Array
    valid: jax.Array
    rod_cosines: jax.Array
    rod_sines: jax.Array
    conditioning: jax.Array


def has_friction(robot: Robot) -> bool:
    """True when any actuator has Coulomb or viscous friction (eager: reads the values)."""
    return bool(np.any(np.asarray(robot.coulomb_friction) != 0)
                or np.any(np.asarray(robot.viscous_friction) != 0))


def frictionless(robot: Robot) -> Robot:
    """The robot with its actuator friction set to zero."""
    return robot.replace(coulomb_friction=jnp.zeros_like(robot.coulomb_friction),
                         viscous_friction=jnp.zeros_like(robot.viscous_friction))


def path_dynamics(robot: Robot, path, s) -> PathDynamics:
    """:class:`PathDynamics` of ``path`` (a callable pytree, pose [6] of scalar s) at s."""
    rigid = frictionless(robot)
    pose, d1, d2 = path_derivatives(path, s)
    zero = jnp.zeros_like(pose)

    def at_rest(pose_ddot):
        return inverse_dynamics(rigid, pose, zero, pose_ddot)

    g, m = jax.jvp(at_rest, (zero,), (d1,))  # exact: Q is affine in pose_ddot
    moving = inverse_dynamics_detailed(rigid, pose, d1, d2)
    state = moving.joint_state
    return PathDynamics(
        m=m,
        c=moving.actuator_forces - g,
        g=g,
        joint_rates=state.joint_velocities[:6],
        valid=moving.valid,
        rod_cosines=state.rod_cosines,
        rod_sines=state.rod_sines,
        conditioning=moving.conditioning,
    )


batched_path_dynamics = jax.jit(jax.vmap(path_dynamics, (None, None, 0)))
""":func:`path_dynamics` at many s [P] (jit-compiled once per path type): fields [P, ...]."""
