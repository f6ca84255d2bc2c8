"""Closed-form, structure-of-arrays dynamics in joint space: the fast counterparts of
:func:`ttrs_jax.forward_kinematics` and :func:`ttrs_jax.inverse_dynamics_from_joints`, for logs of
joint positions (identification) where the pose is not known.

As in :mod:`ttrs_jax.fast_dynamics`, every quantity is a scalar component of the batch shape, so
the batch is the minor axis and the 3x3 systems with the cyclic pattern of A_u (row k of pair
(a, b) couples only u_a and u_b) are solved by Cramer's rule:

  actuated joints -> u by Newton on eq. (5) (:func:`passive_joints_soa`)
  joints, actuated rates -> passive rates from the closure (A_u ud = -A_a qd_a, its time
  derivative for udd) -> chain states (:func:`chains_from_joints_soa`)
  -> :func:`ttrs_jax.fast_dynamics.dynamics_from_chains_soa` (eq. 8-13).

With d_k = A_b - A_a and dA_i/du_i = l w_i, row k of A_u holds -alpha_k = -2 l d_k.w_a at u_a and
beta_k = 2 l d_k.w_b at u_b. The velocity rows give A_u ud = -2 d_k.(vC_b - vC_a) and the second
time derivative of |d_k|^2 = const gives A_u udd = -2 (|dd_k/dt|^2 + d_k.(abar_b - abar_a)), where
vC_i = qd_h n_i + qd_v k and abar_i = qdd_h n_i + qdd_v k - l ud_i^2 lhat_i is the acceleration of
A_i without its udd term. Values only: use the reference functions for derivatives with
respect to the joints (these are plain iterations, not implicitly differentiated).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._soa import PAIRS, ChainState, guiding_point, robot_constants
from .fast_dynamics import FastResult, dynamics_from_chains_soa, materialize, multiplier_system_soa
from .robot import Robot
from .trig import sincos

_FK_MAX_STEP = 0.5
"""Largest Newton step [rad], as :func:`ttrs_jax.forward_kinematics`."""


def _cos_sin(angles):
    """([cos u_i], [sin u_i]) of the three rod angles (vectorised, :mod:`ttrs_jax.trig`)."""
    pairs = [sincos(x) for x in angles]
    return [c for _, c in pairs], [s for s, _ in pairs]


def _cyclic_adjugate_times(alpha, beta, rhs):
    """adj(A) rhs (3 components) for A = [[-a0, b0, 0], [0, -a1, b1], [b2, 0, -a2]], so that
    A x = rhs has x = adj(A) rhs / det A (the caller guards det, double-where)."""
    a0, a1, a2 = alpha
    b0, b1, b2 = beta
    r0, r1, r2 = rhs
    return (
        a1 * a2 * r0 + a2 * b0 * r1 + b0 * b1 * r2,
        b1 * b2 * r0 + a0 * a2 * r1 + a0 * b1 * r2,
        a1 * b2 * r0 + b0 * b2 * r1 + a0 * a1 * r2,
    )


def _guiding_points(robot: Robot, q_h, q_v, c, s):
    """A_1..A_3 (3-tuples of components, eq. 1) from 3-tuples of joints and rod cosines, sines."""
    constants = robot_constants(robot)
    return tuple(guiding_point(robot, constants, i, q_h[i], q_v[i], c[i], s[i]) for i in range(3))


def _side_lengths_sq(robot: Robot):
    constants = robot_constants(robot)
    px, py = constants.platform_x, constants.platform_y
    return [(px[b] - px[a]) ** 2 + (py[b] - py[a]) ** 2 for a, b in PAIRS]


def passive_joints_soa(robot: Robot, actuated, guess, iterations: int):
    """Direct geometric model on SoA inputs: u1..u3 from q1..q6 by damped Newton on eq. (5).

    actuated: 6-tuple (or [6, ...] array) of q1..q6 [m]; guess: 3-tuple of start values of u [rad];
    ``iterations`` is static. Returns (u 3-tuple [rad], residual [...] max |f_k| [m^2], converged
    [...] bool) with the rule of :func:`ttrs_jax.forward_kinematics`: residual below
    1e3 eps R_p^2, rods up (sin u_i > 0), platform not flipped.
    """
    q_h, q_v = tuple(actuated[i] for i in range(3)), tuple(actuated[i + 3] for i in range(3))
    sides = _side_lengths_sq(robot)
    u = tuple(guess)
    dtype = jnp.result_type(q_h[0])

    keep = jnp.isfinite(robot.rod_length)

    def residuals(u):
        c, s = materialize(_cos_sin(u), keep)
        points = _guiding_points(robot, q_h, q_v, c, s)
        system = multiplier_system_soa(robot, points, c, s)
        f = [d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - side
             for d, side in zip(system.d, sides, strict=True)]
        return f, system, points

    def newton_step(_, u):
        f, system, _ = residuals(u)
        step = _cyclic_adjugate_times(system.alpha, system.beta, f)
        ok = jnp.abs(system.det) > 1e-30  # as the reference's damped Newton step
        safe = jnp.where(ok, system.det, 1.0)
        step = [jnp.where(ok, x / safe, 0.0) for x in step]
        biggest = jnp.maximum(jnp.maximum(jnp.abs(step[0]), jnp.abs(step[1])), jnp.abs(step[2]))
        scale = jnp.minimum(1.0, _FK_MAX_STEP / jnp.maximum(biggest, 1e-30))
        return tuple(x - scale * dx for x, dx in zip(u, step, strict=True))

    # A loop, not unrolled: XLA's CPU backend would fuse the unrolled iterations into one loop
    # and recompute every earlier iteration in it.
    u = jax.lax.fori_loop(0, iterations, newton_step, u)
    f, _, points = residuals(u)
    residual = jnp.maximum(jnp.maximum(jnp.abs(f[0]), jnp.abs(f[1])), jnp.abs(f[2]))
    tol = 1e3 * jnp.finfo(dtype).eps * robot.platform_radius**2
    constants = robot_constants(robot)
    px, py = constants.platform_x, constants.platform_y
    normal_sign = jnp.sign((px[1] - px[0]) * (py[2] - py[0]) - (py[1] - py[0]) * (px[2] - px[0]))
    normal = (points[1][0] - points[0][0]) * (points[2][1] - points[0][1]) - (
        points[1][1] - points[0][1]
    ) * (points[2][0] - points[0][0])
    rods_up = (jnp.sin(u[0]) > 0) & (jnp.sin(u[1]) > 0) & (jnp.sin(u[2]) > 0)
    converged = (residual <= tol) & rods_up & (normal_sign * normal > 0)
    return u, residual, converged


def chains_from_joints_soa(robot: Robot, joints, actuated_velocities, actuated_accelerations):
    """Stage 1 in joint space: the chain states (:class:`ttrs_jax._soa.ChainState`) of
    :func:`ttrs_jax.fast_dynamics.chain_kinematics_soa` from joints (9 components: q1..q6 [m],
    u1..u3 [rad]) and the actuated joints' velocities and accelerations (6 components each), the
    passive rates solved from the closure (module doc).
    A singular A_u gives finite, meaningless rates (identity in its place, as the reference);
    the conditioning of the result flags it.
    """
    constants = robot_constants(robot)
    cd, sd = constants.base_cos, constants.base_sin
    length = robot.rod_length
    q_h, q_v = [joints[i] for i in range(3)], [joints[i + 3] for i in range(3)]
    u = [joints[i + 6] for i in range(3)]
    qd_h, qd_v = [actuated_velocities[i] for i in range(3)], [actuated_velocities[i + 3] for i in range(3)]
    qdd_h = [actuated_accelerations[i] for i in range(3)]
    qdd_v = [actuated_accelerations[i + 3] for i in range(3)]
    c, s = _cos_sin(u)
    points = _guiding_points(robot, q_h, q_v, c, s)
    system = multiplier_system_soa(robot, points, c, s)
    ds, ok, safe = system.d, system.ok, system.safe_det

    def solve(rhs):  # A_u x = rhs; identity where A_u is singular (as the reference)
        x = _cyclic_adjugate_times(system.alpha, system.beta, rhs)
        return [jnp.where(ok, x[k] / safe, rhs[k]) for k in range(3)]

    def horizontal(value, i):  # value n_i + (.) k: the x, y components of value * n_i
        return (-value * sd[i], value * cd[i])

    v_c = [(*horizontal(qd_h[i], i), qd_v[i]) for i in range(3)]
    ud = solve([-2.0 * sum(d[x] * (v_c[b][x] - v_c[a][x]) for x in range(3))
                for d, (a, b) in zip(ds, PAIRS, strict=True)])
    # w_i = s e_i + c k and lhat_i = -c e_i + s k.
    v_a = [tuple(v_c[i][x] + length * ud[i] * w for x, w in enumerate((s[i] * cd[i], s[i] * sd[i], c[i])))
           for i in range(3)]
    abar = []
    for i in range(3):
        lud2 = length * ud[i] * ud[i]
        a_c = (*horizontal(qdd_h[i], i), qdd_v[i])
        abar.append((a_c[0] + lud2 * c[i] * cd[i], a_c[1] + lud2 * c[i] * sd[i], a_c[2] - lud2 * s[i]))
    rhs = []
    for d, (a, b) in zip(ds, PAIRS, strict=True):
        dd = [v_a[b][x] - v_a[a][x] for x in range(3)]
        rhs.append(-2.0 * sum(dd[x] * dd[x] + d[x] * (abar[b][x] - abar[a][x]) for x in range(3)))
    udd = solve(rhs)

    chains = []
    for i in range(3):
        a_c = (*horizontal(qdd_h[i], i), qdd_v[i])
        rod_h = length * (udd[i] * s[i] + ud[i] * ud[i] * c[i])  # along e
        rod_z = length * (udd[i] * c[i] - ud[i] * ud[i] * s[i])
        a_rod = (rod_h * cd[i], rod_h * sd[i], rod_z)
        chains.append(ChainState(
            q_h=q_h[i], q_v=q_v[i], qd_h=qd_h[i], qd_v=qd_v[i], qdd_h=qdd_h[i], c=c[i], s=s[i],
            cos_u=c[i], sin_u=s[i], a_c=a_c, a_rod=a_rod,
            a_a=tuple(a_c[x] + a_rod[x] for x in range(3)), point=points[i]))
    return tuple(chains)


def inverse_dynamics_from_joints_soa(
    robot: Robot, joints, actuated_velocities, actuated_accelerations
) -> FastResult:
    """Same numbers as :func:`ttrs_jax.inverse_dynamics_from_joints` on SoA inputs (9, 6, 6
    components of any batch shape): actuator forces Q [N], conditioning and validity."""
    chains = chains_from_joints_soa(robot, joints, actuated_velocities, actuated_accelerations)
    return dynamics_from_chains_soa(robot, chains)
