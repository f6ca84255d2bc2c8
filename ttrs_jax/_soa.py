"""The structure-of-arrays state that :mod:`ttrs_jax.fast_dynamics` and
:mod:`ttrs_jax.fast_joint_space` pass between their stages, and the per-robot constants both use.

Private to the package (the leading underscore): the two SoA modules import these types and
helpers from here, and the identification regressor reads the fields of the values those
modules return. That is the one intended exception to "no private name across modules"; outside
code should not build these tuples itself.

Every field is a scalar component (an array of the batch shape, any shape, also none) or a
tuple of such components; a 3-vector is a 3-tuple (x, y, z) of components in the base frame.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from .closure import multiplier_row_scales
from .kinematics import payload_weights
from .robot import Robot

PAIRS = ((0, 1), (1, 2), (2, 0))
"""Closure pairs (a, b) of eq. (5): row k of the closure couples chains a and b."""

Components = Any
"""A scalar component (array of the batch shape) or a tuple of them."""


class ChainState(NamedTuple):
    """One chain i's joint state and point accelerations (stage 1 of the SoA models).

    q_h, q_v: actuated joints q_i, q_{i+3} [m]; qd_h, qd_v: their rates [m/s]; qdd_h: the
    horizontal slider's acceleration [m/s^2].
    c, s: cos u_i and sin u_i that the chain is computed with (a vertical rod, (0, 1), where the
    rod is singular, :func:`ttrs_jax.kinematics.usable_rod`), normalised as cos(arctan2(s, c)).
    cos_u, sin_u: the geometry's own cos u_i and sin u_i (eq. 4), for the validity rule.
    a_c: 3-tuple, acceleration of the rod joint C_i [m/s^2]; a_rod: 3-tuple, A_i's acceleration
    relative to C_i [m/s^2]; a_a: 3-tuple, a_c + a_rod, the guiding point's acceleration.
    point: 3-tuple, the guiding point A_i [m] recomputed from the joints (eq. 1).
    """

    q_h: Components
    q_v: Components
    qd_h: Components
    qd_v: Components
    qdd_h: Components
    c: Components
    s: Components
    cos_u: Components
    sin_u: Components
    a_c: tuple
    a_rod: tuple
    a_a: tuple
    point: tuple


class MultiplierSystem(NamedTuple):
    """The constraint Jacobian entries of eq. (9) for the three closure pairs (k = 0, 1, 2, pair
    :data:`PAIRS`\\ [k] = (a, b)), as :func:`ttrs_jax.fast_dynamics.multiplier_system_soa` builds them.

    d: 3-tuple of 3-tuples, d_k = A_b - A_a [m]. d_n_a, d_n_b, d_z: 3-tuples, 2 d_k.n_a,
    2 d_k.n_b, 2 d_k,z [m] (the rows' actuated entries). alpha, beta: 3-tuples with
    A_u = [[-a0, b0, 0], [0, -a1, b1], [b2, 0, -a2]] (m^2); det: det A_u.
    unit_alpha, unit_beta, row_norms: the rows of A_u scaled to unit length and their norms;
    safe_unit_det, safe_det: the unit rows' determinant and det, 1 where not ``ok``.
    conditioning: |det A_u| / (2 prod_k 2 l s_k), 0..1
    (:func:`ttrs_jax.dynamics.multiplier_conditioning`). ok: [batch] bool, A_u usable (the unit
    rows' |det| above the dtype's eps; the conditioning is 0 where not). keep: a traced True
    (``isfinite(rod_length)``) for :func:`ttrs_jax.fast_dynamics.materialize`.
    """

    d: tuple
    d_n_a: tuple
    d_n_b: tuple
    d_z: tuple
    alpha: tuple
    beta: tuple
    det: Components
    ok: Components
    safe_det: Components
    conditioning: Components
    unit_alpha: tuple
    unit_beta: tuple
    row_norms: tuple
    safe_unit_det: Components
    keep: Components


class RobotConstants(NamedTuple):
    """Per-robot constants of the SoA models, [3] arrays (chain i at index i).

    base_cos, base_sin: cos d_i, sin d_i of the base angles (e_i = (cos d_i, sin d_i, 0),
    n_i = (-sin d_i, cos d_i, 0)). platform_x, platform_y: the platform points p_i in the
    platform frame [m] (p_iz = 0). weights: the payload weights w_i (o = sum_i w_i A_i).
    row_scales: 2 l s_k of closure pair k (:func:`ttrs_jax.closure.multiplier_row_scales`) [m^2].
    """

    base_cos: Any
    base_sin: Any
    platform_x: Any
    platform_y: Any
    weights: Any
    row_scales: Any


def robot_constants(robot: Robot) -> RobotConstants:
    """:class:`RobotConstants` of ``robot``."""
    return RobotConstants(
        base_cos=jnp.cos(robot.base_angles),
        base_sin=jnp.sin(robot.base_angles),
        platform_x=robot.platform_radius * jnp.cos(robot.platform_angles),
        platform_y=robot.platform_radius * jnp.sin(robot.platform_angles),
        weights=payload_weights(robot),
        row_scales=multiplier_row_scales(robot),
    )


def cross(a, b) -> tuple:
    """a x b of two 3-tuples of components."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def guiding_point(robot: Robot, constants: RobotConstants, i: int, q_h, q_v, c, s) -> tuple:
    """A_i = R_b e_i + q_h n_i + q_v k + l(-c e_i + s k) (eq. 1) of chain i, a 3-tuple [m], from
    its joints q_h, q_v [m] and the rod angle's cosine c and sine s."""
    cd, sd = constants.base_cos[i], constants.base_sin[i]
    reach = robot.base_radius - robot.rod_length * c  # along e_i
    return (reach * cd - q_h * sd, reach * sd + q_h * cd, q_v + robot.rod_length * s)
