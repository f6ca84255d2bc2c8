"""The 21 mass and friction parameters in which the actuator forces are linear, and their regressor.

    theta = (m_1..m_3, m_4..m_6, m_b, M, m, Fc_1..Fc_6, Fv_1..Fv_6)

(horizontal and vertical sliders, rod, platform, payload [kg], Coulomb [N] and viscous [N s/m]
friction). Every term of eq. (9)-(13) and of the friction model carries exactly one of them (the
multiplier matrix A_u is theta-free), so Q = Y(pose, pose_dot, pose_ddot) theta with no offset.
Identification and exciting-trajectory design both build on this module.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .dynamics import inverse_dynamics
from .robot import Robot

PARAMETER_GROUPS = (
    ("horizontal_slider_masses", "masses", "horizontal_sliders", 3, "kg"),
    ("vertical_slider_masses", "masses", "vertical_sliders", 3, "kg"),
    ("rod_mass", "masses", "rod", None, "kg"),
    ("platform_mass", "masses", "platform", None, "kg"),
    ("payload_mass", "masses", "payload", None, "kg"),
    ("coulomb_friction", "friction", "coulomb", 6, "N"),
    ("viscous_friction", "friction", "viscous", 6, "N s/m"),
)
"""(Robot field, robot-file table, robot-file key, length or None for a scalar, unit), in theta order."""


def _flatten(column):
    return tuple(
        value
        for group in PARAMETER_GROUPS
        for value in ([column(group, None)] if group[3] is None else
                      [column(group, i) for i in range(group[3])])
    )


PARAMETER_NAMES = _flatten(lambda g, i: g[2] if i is None else f"{g[2]}[{i + 1}]")
"""Robot-file keys of the 21 parameters; ``[i]`` is the 1-based chain or actuator number,
e.g. ``coulomb[4]`` is the Coulomb friction of actuator 4."""
PARAMETER_UNITS = _flatten(lambda g, i: g[4])
PARAMETER_TABLES = _flatten(lambda g, i: g[1])
N_PARAMETERS = len(PARAMETER_NAMES)


def parameter_vector(robot: Robot) -> jax.Array:
    """theta [21] of ``robot`` (order of :data:`PARAMETER_NAMES`)."""
    return jnp.concatenate([jnp.reshape(getattr(robot, g[0]), (-1,)) for g in PARAMETER_GROUPS])


def with_parameters(robot: Robot, theta) -> Robot:
    """A copy of ``robot`` whose masses and friction are taken from theta [21] (differentiable)."""
    changes, i = {}, 0
    for field, _, _, length, _ in PARAMETER_GROUPS:
        changes[field] = theta[i] if length is None else theta[i : i + length]
        i += length or 1
    return dataclasses.replace(robot, **changes)


def parameter_regressor(robot: Robot, pose, pose_dot, pose_ddot) -> jax.Array:
    """Y = dQ/dtheta [6, 21] at one sample (exact, ``jax.jacfwd``); Q = Y theta."""
    return jax.jacfwd(
        lambda theta: inverse_dynamics(with_parameters(robot, theta), pose, pose_dot, pose_ddot)
    )(parameter_vector(robot))
