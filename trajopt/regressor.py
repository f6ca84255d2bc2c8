"""The identification regressor: dQ/dtheta of the inverse dynamics for the mass and friction
parameters (JAX). Q is linear in them (lumped masses, eq. 8-12, and friction), so
Q(pose, pose_dot, pose_ddot) = Y(pose, pose_dot, pose_ddot) theta exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ttrs_jax.dynamics import inverse_dynamics
from ttrs_jax.robot import Robot

PARAMETER_FIELDS = (
    ("horizontal_slider_masses", 3),
    ("vertical_slider_masses", 3),
    ("rod_mass", 1),
    ("platform_mass", 1),
    ("payload_mass", 1),
    ("coulomb_friction", 6),
    ("viscous_friction", 6),
)
"""The identified Robot fields and their sizes, in the order of theta (21 numbers)."""

PARAMETER_NAMES = tuple(
    f"{name}[{i}]" if size > 1 else name for name, size in PARAMETER_FIELDS for i in range(size)
)


def parameter_vector(robot: Robot) -> jax.Array:
    """theta [21]: masses [kg], Coulomb friction [N], viscous friction [N s/m] of ``robot``."""
    return jnp.concatenate([jnp.reshape(getattr(robot, name), (-1,)) for name, _ in PARAMETER_FIELDS])


def with_parameters(robot: Robot, theta) -> Robot:
    """``robot`` with the fields of :data:`PARAMETER_FIELDS` taken from theta [21]."""
    changes, i = {}, 0
    for name, size in PARAMETER_FIELDS:
        value = theta[i:i + size]
        changes[name] = value if size > 1 else value[0]
        i += size
    return robot.replace(**changes)


def regressor(robot: Robot, pose, pose_dot, pose_ddot) -> jax.Array:
    """Y [6, 21] = dQ/dtheta at one sample (jax.jacfwd of :func:`inverse_dynamics`)."""
    theta = parameter_vector(robot)
    return jax.jacfwd(lambda th: inverse_dynamics(with_parameters(robot, th), pose, pose_dot,
                                                  pose_ddot))(theta)
