"""Lagrange equations with multipliers (eq. 9): multipliers, actuator forces, inverse and forward
dynamics of the lumped model, composed from the kinematics and lumped-mass stages.

    F_j(q, qd, qdd) = Q_j + sum_k lambda_k A_kj,   j = 1..9,   Q_7 = Q_8 = Q_9 = 0      (eq. 9)

The three passive rows (u1..u3) give lambda from A_u^T lambda = F_u (the paper's eq. 13), then the
six actuated rows give Q (eq. 11-12). Pipeline, like ``mjx.inverse``:
pose -> :func:`joint_kinematics` -> generalized forces -> :func:`solve_multipliers` -> Q.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .closure import constraint_jacobian, multiplier_row_scales
from .kinematics import MIN_ROD_SINE, JointState, joint_kinematics
from .linalg3 import det3, solve3
from .lumped import lumped_generalized_forces
from .robot import Robot

MIN_CONDITIONING = 1e-6
"""A multiplier-system conditioning below this is treated as singular."""


class InverseDynamicsResult(NamedTuple):
    """Everything the inverse dynamics computes for one sample.

    actuator_forces: [6] Q1..Q6 [N], friction included.
    multipliers: [3] lambda_k of eq. (9) [N/m].
    generalized_forces: [9] F_j, left-hand side of eq. (9) [N, N, N m].
    joint_state: :class:`JointState` of the nine coordinates.
    conditioning: [] of the multiplier system, A_u = A[:, 6:9], in [0, 1] (0: singular;
      :func:`multiplier_conditioning`).
    valid: [] bool: reachable, every sin u_i >= MIN_ROD_SINE and conditioning >= MIN_CONDITIONING.
      Where False, the other fields are finite but meaningless.
    """

    actuator_forces: jax.Array
    multipliers: jax.Array
    generalized_forces: jax.Array
    joint_state: JointState
    conditioning: jax.Array
    valid: jax.Array


def row_scaling(rows):
    """(rows scaled to unit length, their norms, usable) for rows [k, n] of a matrix.

    Each row is first divided by its largest |entry|, so neither the norms nor their gradients
    under- or overflow in float32 (rows of 1e-7 at the workspace edge made the squared products
    underflow and the gradients NaN). Rows whose largest entry is below tiny**(1/4) are unusable
    (norm reported as 1, double-where).
    """
    largest = jnp.max(jnp.abs(rows), axis=-1)
    usable = largest > jnp.finfo(rows.dtype).tiny ** 0.25
    largest = jnp.where(usable, largest, 1.0)
    scaled = rows / largest[..., None]
    length = jnp.sqrt(jnp.where(usable, jnp.sum(scaled * scaled, axis=-1), 1.0))
    return scaled / length[..., None], largest * length, usable


def _multiplier_rows(robot: Robot, constraint_jac):
    """(A_u with unit rows, its row norms [m^2], solvable, the conditioning). The rows are first
    measured in :func:`ttrs_jax.closure.multiplier_row_scales`, so that the usability floor of
    :func:`row_scaling` does not depend on the robot's size; solvable: the unit rows' |det|
    is above eps (where not, the conditioning is 0)."""
    scales = multiplier_row_scales(robot)
    has_scales = jnp.all(scales > 0)
    scales = jnp.where(has_scales, scales, 1.0)
    rows = constraint_jac[:, 6:] / scales[:, None]
    unit, norms, usable = row_scaling(rows)
    solvable = has_scales & jnp.all(usable) & (jnp.abs(det3(unit)) > jnp.finfo(rows.dtype).eps)
    conditioning = jnp.where(solvable, jnp.minimum(0.5 * jnp.abs(det3(rows)), 1.0), 0.0)
    return unit, norms * scales, solvable, conditioning


def multiplier_conditioning(robot: Robot, constraint_jac) -> jax.Array:
    """|det A_u| / (2 prod_k 2 l s_k) in [0, 1] of A_u = A[:, 6:9] (0: singular).

    Each row k is measured in its largest possible entry 2 l s_k
    (:func:`ttrs_jax.closure.multiplier_row_scales`), so the conditioning falls to 0 both where
    rows turn parallel and where a row shrinks (d_k normal to both rods' w_i), and it does not
    depend on the robot's size. 1 is the largest value the determinant's two terms allow.
    """
    return _multiplier_rows(robot, constraint_jac)[3]


def solve_multipliers(robot: Robot, constraint_jac, generalized_forces) -> tuple[jax.Array, jax.Array]:
    """lambda [3] from the passive rows A_u^T lambda = F_u (eq. 13), and the conditioning
    (:func:`multiplier_conditioning`).

    Solved with unit rows (A_u = D U, D the row norms: U^T mu = F_u, lambda = mu / D), which keeps
    float32 gradients finite where A_u is tiny. NaN-free inside jit: a singular A_u is replaced by
    the identity (double-where), so the multipliers are finite but meaningless there; the
    conditioning (0) says so.
    """
    unit, norms, ok, conditioning = _multiplier_rows(robot, constraint_jac)
    mu = solve3(jnp.where(ok, unit.T, jnp.eye(3, dtype=constraint_jac.dtype)), generalized_forces[6:])
    return jnp.where(ok, mu / norms, mu), conditioning


def friction_forces(robot: Robot, actuator_velocities) -> jax.Array:
    """Actuator friction [6] N: coulomb_j tanh(qd_j / v_s) + viscous_j qd_j.

    tanh(qd / v_s) is the smooth stand-in for sign(qd) (v_s = robot.friction_smoothing_velocity,
    default 1e-3 m/s): above a few v_s it equals sign(qd) to machine precision, at zero speed it is
    zero, and it is linear in the friction coefficients (as identification needs).
    """
    return robot.coulomb_friction * jnp.tanh(
        actuator_velocities / robot.friction_smoothing_velocity
    ) + robot.viscous_friction * actuator_velocities


def complete_inverse_dynamics(robot: Robot, state: JointState, generalized_forces):
    """Multipliers and actuator forces from a joint state and the generalized forces F [9]."""
    jac = constraint_jacobian(robot, state.joints)
    multipliers, conditioning = solve_multipliers(robot, jac, generalized_forces)
    forces = generalized_forces[:6] - jac[:, :6].T @ multipliers
    forces = forces + friction_forces(robot, state.joint_velocities[:6])
    valid = (
        state.reachable
        & jnp.all(state.rod_sines >= MIN_ROD_SINE)
        & (conditioning >= MIN_CONDITIONING)
    )
    return InverseDynamicsResult(forces, multipliers, generalized_forces, state, conditioning, valid)


def inverse_dynamics_detailed(robot: Robot, pose, pose_dot, pose_ddot) -> InverseDynamicsResult:
    """Lumped-mass inverse dynamics of one sample with all intermediate results (eq. 2-13)."""
    state = joint_kinematics(robot, pose, pose_dot, pose_ddot)
    forces = lumped_generalized_forces(
        robot, state.joints, state.joint_velocities, state.joint_accelerations
    )
    return complete_inverse_dynamics(robot, state, forces)


def joint_state_from_actuated(robot: Robot, joints, actuated_velocities, actuated_accelerations):
    """:class:`JointState` from all nine joints [9] (e.g. from :func:`forward_kinematics`) and the
    actuated joints' velocities and accelerations [6] each.

    The passive rates follow from the constraints: A_u ud = -A_a qd_a and
    A_u udd = -(A_a qdd_a + dA/dt qd). A singular A_u gives finite, meaningless rates (double-where);
    the conditioning in the result of :func:`inverse_dynamics_from_joints` flags it.
    """
    jac = constraint_jacobian(robot, joints)
    a_u = jac[:, 6:]
    ok = multiplier_conditioning(robot, jac) > jnp.finfo(jac.dtype).eps
    a_u = jnp.where(ok, a_u, jnp.eye(3, dtype=jac.dtype))
    ud = -solve3(a_u, jac[:, :6] @ actuated_velocities)
    qd = jnp.concatenate([actuated_velocities, ud])
    _, jac_dot_qd = jax.jvp(lambda q: constraint_jacobian(robot, q) @ qd, (joints,), (qd,))
    udd = -solve3(a_u, jac[:, :6] @ actuated_accelerations + jac_dot_qd)
    u = joints[6:]
    return JointState(
        joints=joints,
        joint_velocities=qd,
        joint_accelerations=jnp.concatenate([actuated_accelerations, udd]),
        rod_cosines=jnp.cos(u),
        rod_sines=jnp.sin(u),
        reachable=jnp.asarray(True),
    )


def inverse_dynamics_from_joints(
    robot: Robot, joints, actuated_velocities, actuated_accelerations
) -> InverseDynamicsResult:
    """Lumped-model inverse dynamics in joint space (no pose needed): joints [9] (q1..q6, u1..u3),
    actuated velocities and accelerations [6] -> result with Q [6] N. For logs of joint positions."""
    state = joint_state_from_actuated(robot, joints, actuated_velocities, actuated_accelerations)
    forces = lumped_generalized_forces(
        robot, state.joints, state.joint_velocities, state.joint_accelerations
    )
    return complete_inverse_dynamics(robot, state, forces)


def inverse_dynamics(robot: Robot, pose, pose_dot, pose_ddot) -> jax.Array:
    """Actuator forces Q1..Q6 [6] N for pose, pose_dot, pose_ddot [6] each (lumped model).

    pose = (X, Y, Z [m], psi, theta, phi [rad], Z-Y-X Euler); derivatives are plain time
    derivatives of those six numbers. Single sample; batch with ``jax.vmap``. Check
    :func:`inverse_dynamics_detailed` ``.valid`` when poses may leave the workspace.
    """
    return inverse_dynamics_detailed(robot, pose, pose_dot, pose_ddot).actuator_forces


def joint_forward_dynamics(robot: Robot, joints, joint_velocities, actuator_forces):
    """Joint accelerations [9] and multipliers [3] from the KKT system of eq. (9):

        [ M  -A^T ] [qdd   ]   [ (Q - friction, 0, 0, 0) - h ]
        [ A   0   ] [lambda] = [ -dA/dt qd                   ]

    with M = dF/dqdd and h = F(q, qd, 0) from the lumped model. ``joint_velocities`` must satisfy
    the velocity constraint A qd = 0 (as those from :func:`joint_kinematics` do).
    """

    def forces(qdd):
        return lumped_generalized_forces(robot, joints, joint_velocities, qdd)

    zeros = jnp.zeros_like(joint_velocities)
    bias = forces(zeros)
    mass_matrix = jax.jacfwd(forces)(zeros)
    _, jac_dot_qd = jax.jvp(
        lambda q: constraint_jacobian(robot, q) @ joint_velocities, (joints,), (joint_velocities,)
    )
    a = constraint_jacobian(robot, joints)
    applied = actuator_forces - friction_forces(robot, joint_velocities[:6])
    kkt = jnp.block([[mass_matrix, -a.T], [a, jnp.zeros((3, 3), dtype=a.dtype)]])
    rhs = jnp.concatenate([jnp.concatenate([applied, jnp.zeros(3, dtype=a.dtype)]) - bias, -jac_dot_qd])
    sol = jnp.linalg.solve(kkt, rhs)
    return sol[:9], sol[9:]


def forward_dynamics(robot: Robot, pose, pose_dot, actuator_forces) -> jax.Array:
    """Platform acceleration pose_ddot [6] produced by actuator forces Q [6] N at (pose, pose_dot).

    Solves the joint-space KKT system (:func:`joint_forward_dynamics`), then maps the actuated
    joint accelerations back through the kinematics: qdd_a = J_a pose_ddot + (dJ_a/dt) pose_dot.
    """
    zeros = jnp.zeros_like(pose)
    state = joint_kinematics(robot, pose, pose_dot, zeros)
    joint_acc, _ = joint_forward_dynamics(robot, state.joints, state.joint_velocities, actuator_forces)
    jac_actuated = jax.jacfwd(
        lambda pd: joint_kinematics(robot, pose, pd, zeros).joint_velocities[:6]
    )(pose_dot)
    return jnp.linalg.solve(jac_actuated, joint_acc[:6] - state.joint_accelerations[:6])
