"""Closed-form, structure-of-arrays lumped inverse dynamics: the same model as
:func:`ttrs_jax.dynamics.inverse_dynamics`, written on scalar components for speed.

Every quantity is a scalar component (an array of the batch shape), so the batch is the minor
(contiguous) axis and XLA fuses the whole pipeline into a few elementwise loops: no [3, 3]
matrices per sample, no batched ``linalg.solve``. The 3x3 multiplier system of eq. (13) is
solved by Cramer's rule on its sparsity pattern (row k of A_u couples only u_a and u_b of the
closure pair (a, b)). Stages, as in :mod:`ttrs_jax.dynamics`:

  pose -> guiding points A_i and their rates (eq. 2, 6-7) -> joints (eq. 3-4) and joint rates
  -> lumped generalized forces F (eq. 8-10) -> constraint Jacobian A (eq. 9) -> lambda (eq. 13)
  -> Q = F_a - A_a^T lambda + friction (eq. 11-12).

Equal to the reference to round-off everywhere (also outside the workspace, where both are
finite and flagged invalid): the rod angle's cosine and sine are renormalised exactly like
``cos(arctan2(s, c))`` in the reference (tested to 1e-10 N in float64). The stages pass typed state
(:class:`ttrs_jax._soa.ChainState`, :class:`ttrs_jax._soa.MultiplierSystem`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._soa import PAIRS, ChainState, MultiplierSystem, cross, guiding_point, robot_constants
from .dynamics import MIN_CONDITIONING
from .kinematics import MIN_ROD_SINE, clamped_rod_sine, usable_rod
from .robot import Robot
from .trig import sincos_each


class FastResult(NamedTuple):
    """Structure-of-arrays result: tuples of components, each of the batch shape (tuples, not
    stacked arrays: see :func:`stack_components`).

    actuator_forces: 6-tuple of [...] Q1..Q6 [N], friction included.
    actuated_joints: 6-tuple of [...] q1..q6 [m].
    actuated_velocities: 6-tuple of [...] qd1..qd6 [m/s].
    rod_sines: 3-tuple of [...] sin u_i (clamped, as :class:`ttrs_jax.kinematics.JointState`).
    conditioning: [...] of the multiplier system, 0..1 (:func:`ttrs_jax.dynamics.multiplier_conditioning`).
    valid: [...] bool, same rule as :class:`ttrs_jax.dynamics.InverseDynamicsResult`.
    """

    actuator_forces: jax.Array
    actuated_joints: jax.Array
    actuated_velocities: jax.Array
    rod_sines: jax.Array
    conditioning: jax.Array
    valid: jax.Array


def materialize(tree, pred):
    """``tree`` unchanged (``pred``: a traced boolean that is true), but stored to memory once.

    XLA's CPU backend otherwise fuses (and recomputes) shared intermediates such as the
    Euler-angle sines into every consumer loop. A conditional is not fusible, and its runtime
    predicate (true for any finite robot) keeps it from being simplified away.
    """
    # optimization_barrier does not stop the recomputation (benchmarks/results.md).
    return jax.lax.cond(pred, lambda t: t, lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


def pack_pairs(components) -> tuple:
    """Consecutive pairs of real components as complex arrays (a + i b); an odd last one stays real.

    XLA's CPU backend compiles every output of a computation into its own loop, which recomputes
    everything the output depends on; one complex output is one loop that computes both of its
    parts with their shared subexpressions once. :func:`unpack_pairs` is the inverse.
    """
    c = tuple(components)
    pairs = tuple(jax.lax.complex(c[k], c[k + 1]) for k in range(0, len(c) - 1, 2))
    return pairs + ((c[-1],) if len(c) % 2 else ())


def unpack_pairs(packed) -> tuple:
    """The real components of :func:`pack_pairs`'s output, in order."""
    out = []
    for x in packed:
        out.extend((jnp.real(x), jnp.imag(x)) if jnp.iscomplexobj(x) else (x,))
    return tuple(out)


def materialize_pairs(components, pred) -> tuple:
    """:func:`materialize` of real components, two per stored complex array (:func:`pack_pairs`)."""
    return unpack_pairs(materialize(pack_pairs(components), pred))


def inverse_dynamics_soa(robot: Robot, pose, pose_dot, pose_ddot) -> FastResult:
    """Lumped inverse dynamics on structure-of-arrays inputs [6, ...] each (eq. 2-13).

    ``pose[k]`` is the k-th pose component (X, Y, Z [m], psi, theta, phi [rad]) for the whole
    batch; any trailing batch shape (also none) works. Pure elementwise code: NaN-free values and
    gradients inside jit (clamped sines, double-where on the multiplier determinant).
    Composition of :func:`chain_kinematics_soa` and :func:`dynamics_from_chains_soa`.
    """
    return dynamics_from_chains_soa(robot, chain_kinematics_soa(robot, pose, pose_dot, pose_ddot))


def chain_kinematics_soa(robot: Robot, pose, pose_dot, pose_ddot) -> tuple[ChainState, ...]:
    """Stage 1 (eq. 2-7): per chain i, a :class:`ttrs_jax._soa.ChainState` (joint state,
    guiding-point and rod-point accelerations) from SoA pose inputs [6, ...]. ``cos_u``,
    ``sin_u`` are the geometry's (for validity), ``c``, ``s`` those the chain is computed with
    (a vertical rod where sin u_i < MIN_ROD_SINE, as :func:`ttrs_jax.kinematics.usable_rod`).

    The shared trigonometry is stored once (:func:`materialize`), since XLA's CPU backend would
    otherwise recompute it in every output loop.
    """
    # Storing more intermediates is no faster: fewer flops, more traffic (benchmarks/results.md).
    x, y, z, psi, theta, phi = (pose[k] for k in range(6))
    dx, dy, dz, dpsi, dtheta, dphi = (pose_dot[k] for k in range(6))
    ddx, ddy, ddz, ddpsi, ddtheta, ddphi = (pose_ddot[k] for k in range(6))
    # Vectorised sin/cos (trig.py): libm calls were 15 % of the time.
    (sz, cz), (sy, cy), (sx, cx) = sincos_each((psi, theta, phi))
    keep = jnp.isfinite(robot.rod_length)
    cz, sz, cy, sy, cx, sx = materialize_pairs((cz, sz, cy, sy, cx, sx), keep)
    # Rotation R = Rz Ry Rx: only the first two columns act on the planar p_i (p_iz = 0).
    r00, r01 = cz * cy, cz * sy * sx - sz * cx
    r10, r11 = sz * cy, sz * sy * sx + cz * cx
    r20, r21 = -sy, cy * sx
    # Base-frame omega = E pose_dot[3:], eps = E pose_ddot[3:] + dE pose_dot[3:] (rotations.py).
    omega = (-sz * dtheta + cz * cy * dphi, cz * dtheta + sz * cy * dphi, dpsi - sy * dphi)
    eps = (
        -sz * ddtheta + cz * cy * ddphi - cz * dpsi * dtheta + (-sz * dpsi * cy - cz * sy * dtheta) * dphi,
        cz * ddtheta + sz * cy * ddphi - sz * dpsi * dtheta + (cz * dpsi * cy - sz * sy * dtheta) * dphi,
        ddpsi - sy * ddphi - cy * dtheta * dphi,
    )

    length = robot.rod_length
    base_radius = robot.base_radius
    constants = robot_constants(robot)
    cd, sd, px, py = constants.base_cos, constants.base_sin, constants.platform_x, constants.platform_y

    chains = []
    for i in range(3):
        rp = (r00 * px[i] + r01 * py[i], r10 * px[i] + r11 * py[i], r20 * px[i] + r21 * py[i])
        w_r = cross(omega, rp)
        e_r = cross(eps, rp)
        w_w_r = cross(omega, w_r)
        pos = (x + rp[0], y + rp[1], z + rp[2])
        vel = (dx + w_r[0], dy + w_r[1], dz + w_r[2])
        acc = (ddx + e_r[0] + w_w_r[0], ddy + e_r[1] + w_w_r[1], ddz + e_r[2] + w_w_r[2])

        def along_e(v, i=i):
            return v[0] * cd[i] + v[1] * sd[i]

        def along_n(v, i=i):
            return -v[0] * sd[i] + v[1] * cd[i]

        # Eq. (3)-(4): joints; eq. (6)-(7) solved per chain with J = [n, k, l w].
        rod_cosine = (base_radius - along_e(pos)) / length
        rod_sine = clamped_rod_sine(rod_cosine)
        cos_u, sin_u = usable_rod(rod_cosine, rod_sine)  # a vertical rod where invalid
        q_h = along_n(pos)
        q_v = pos[2] - length * sin_u
        ud = along_e(vel) / (length * sin_u)
        qd_h = along_n(vel)
        qd_v = vel[2] - length * cos_u * ud
        lud2 = length * ud * ud
        udd = (along_e(acc) - lud2 * cos_u) / (length * sin_u)
        qdd_h = along_n(acc)
        qdd_v = acc[2] + lud2 * sin_u - length * cos_u * udd
        # cos(u), sin(u) of u = arctan2(sin_u, cos_u), as the reference's later stages use.
        norm = jnp.sqrt(cos_u * cos_u + sin_u * sin_u)
        c, s = cos_u / norm, sin_u / norm
        # Point accelerations (ERRATA eq. 7): a_C = qdd_h n + qdd_v k, a_rod = l(udd w - ud^2 lhat).
        a_c = (-qdd_h * sd[i], qdd_h * cd[i], qdd_v)
        rod_h = length * (udd * s + ud * ud * c)  # along e
        rod_z = length * (udd * c - ud * ud * s)
        a_rod = (rod_h * cd[i], rod_h * sd[i], rod_z)
        a_a = tuple(a_c[k] + a_rod[k] for k in range(3))
        chains.append(ChainState(
            q_h=q_h, q_v=q_v, qd_h=qd_h, qd_v=qd_v, qdd_h=qdd_h, c=c, s=s, cos_u=rod_cosine,
            sin_u=rod_sine, a_c=a_c, a_rod=a_rod, a_a=a_a,
            # Recomputed from the joints, as constraint_jacobian does (eq. 1).
            point=guiding_point(robot, constants, i, q_h, q_v, c, s),
        ))
    return tuple(chains)


def _guiding_point_means(chains, weights) -> tuple:
    """(centroid of the A_i, payload point o = sum_i w_i A_i) accelerations, 3-tuples [m/s^2]."""
    mean_a = tuple((chains[0].a_a[k] + chains[1].a_a[k] + chains[2].a_a[k]) / 3 for k in range(3))
    load_a = tuple(sum(weights[i] * chains[i].a_a[k] for i in range(3)) for k in range(3))
    return mean_a, load_a


def _chain_force_coordinates(length, constants, chain, i, at_c, at_w) -> tuple:
    """(F_h, F_v, F_u) that chain i's coordinates get from the force sum ``at_c`` (3-tuple [N]) on
    its rod joint C_i, of which ``at_w`` acts through the rod (Jacobian [n_i, k, c l w_i]; None:
    no part does, F_u = 0.0)."""
    cd, sd = constants.base_cos[i], constants.base_sin[i]
    f_u = 0.0 if at_w is None else length * ((at_w[0] * cd + at_w[1] * sd) * chain.s + at_w[2] * chain.c)
    return -at_c[0] * sd + at_c[1] * cd, at_c[2], f_u


def generalized_forces_soa(robot: Robot, chains) -> list:
    """F_j (eq. 9-10, 9 components: F_h1..3, F_v1..3 [N], F_u1..3 [N m]) of the lumped masses.

    Lumping (lumped.py): vertical slider at C_i; the rod's m_b/6 at C_i, 2 m_b/3 at its midpoint,
    m_b/6 at A_i; the platform's M/12 at each A_i and 3M/4 at the A_i centroid; the payload at
    o = sum_i w_i A_i; a force f at a point with Jacobian [n_i, k, c l w_i] adds f.n_i, f_z and
    c l f.w_i to chain i's coordinates. Linear in the nine masses (:func:`unit_mass_forces_soa`
    gives each mass's share).
    """
    length = robot.rod_length
    constants = robot_constants(robot)
    weights = constants.weights
    m_b, m_plat, m_load = robot.rod_mass, robot.platform_mass, robot.payload_mass
    mean_a, load_a = _guiding_point_means(chains, weights)
    gz = (0.0, 0.0, robot.gravity)
    f_h, f_v, f_u = [], [], []
    for i, ch in enumerate(chains):
        f_a = tuple(
            (m_b / 6 + m_plat / 12) * (ch.a_a[k] + gz[k])
            + (m_plat / 4) * (mean_a[k] + gz[k])
            + (m_load * weights[i]) * (load_a[k] + gz[k])
            for k in range(3)
        )
        f_c = tuple((robot.vertical_slider_masses[i] + m_b / 6) * (ch.a_c[k] + gz[k]) for k in range(3))
        f_mid = tuple((2 * m_b / 3) * (ch.a_c[k] + ch.a_rod[k] / 2 + gz[k]) for k in range(3))
        f_ck = tuple(f_c[k] + f_mid[k] + f_a[k] for k in range(3))
        f_w = tuple(f_mid[k] / 2 + f_a[k] for k in range(3))
        h, v, u = _chain_force_coordinates(length, constants, ch, i, f_ck, f_w)
        f_h.append(robot.horizontal_slider_masses[i] * ch.qdd_h + h)
        f_v.append(v)
        f_u.append(u)
    return f_h + f_v + f_u


def unit_mass_forces_soa(robot: Robot, chains) -> tuple:
    """The generalized forces F (eq. 9-10, 9 components as :func:`generalized_forces_soa`) of
    each of the nine masses at 1 kg, in theta's order (m_1..m_3 horizontal sliders, m_4..m_6
    vertical sliders, m_b, M, m; :mod:`ttrs_jax.parameters`): a 9-tuple of 9-component lists,
    with the structural zeros as the Python scalar 0.0. F is linear in the masses:
    ``sum_k m_k unit_mass_forces_soa(robot, chains)[k]`` is ``generalized_forces_soa(robot, chains)``
    (same lumping); this form is the mass part of the identification regressor.
    """
    length = robot.rod_length
    constants = robot_constants(robot)
    weights = constants.weights
    gz = (0.0, 0.0, robot.gravity)
    mean_a, load_a = _guiding_point_means(chains, weights)

    def chain_coordinates(i, at_c, at_w):
        return _chain_force_coordinates(length, constants, chains[i], i, at_c, at_w)

    def components(per_chain):  # per_chain[i]: chain i's (F_h, F_v, F_u), None for zeros
        per_chain = [(0.0, 0.0, 0.0) if p is None else p for p in per_chain]
        return [p[k] for k in range(3) for p in per_chain]

    def on_chain(i, coordinates):
        return components([coordinates if k == i else None for k in range(3)])

    horizontal, vertical, rod, platform, payload = [], [], [], [], []
    for i, ch in enumerate(chains):
        c_g = tuple(ch.a_c[k] + gz[k] for k in range(3))
        a_g = tuple(ch.a_a[k] + gz[k] for k in range(3))
        horizontal.append(on_chain(i, (ch.qdd_h, 0.0, 0.0)))
        vertical.append(on_chain(i, chain_coordinates(i, c_g, None)))
        # The rod: 1/6 at C_i, 2/3 at its midpoint (half of that through the rod), 1/6 at A_i.
        mid = tuple((2 / 3) * (ch.a_c[k] + ch.a_rod[k] / 2 + gz[k]) for k in range(3))
        rod.append(chain_coordinates(i, tuple(c_g[k] / 6 + mid[k] + a_g[k] / 6 for k in range(3)),
                                     tuple(mid[k] / 2 + a_g[k] / 6 for k in range(3))))
        # The platform: 1/12 at each A_i and 1/4 at their centroid, per chain; the payload at o.
        plat = tuple(a_g[k] / 12 + (mean_a[k] + gz[k]) / 4 for k in range(3))
        platform.append(chain_coordinates(i, plat, plat))
        load = tuple(weights[i] * (load_a[k] + gz[k]) for k in range(3))
        payload.append(chain_coordinates(i, load, load))
    return (*horizontal, *vertical, components(rod), components(platform), components(payload))


def multiplier_system_soa(robot: Robot, points, cosines, sines) -> MultiplierSystem:
    """The constraint Jacobian's entries (eq. 9) that the multiplier solve and the projection
    onto the actuators need, and the conditioning of A_u.

    Row k of pair (a, b), d = A_b - A_a, dA_i/dq_h = n_i, dA_i/dq_v = k, dA_i/du_i = l w_i:
    d_n_a, d_n_b = 2 d.n_a, 2 d.n_b; d_z = 2 d_z; alpha = -A_u[k, a], beta = A_u[k, b]; so
    A_u = [[-a0, b0, 0], [0, -a1, b1], [b2, 0, -a2]], det = det A_u, as a
    :class:`ttrs_jax._soa.MultiplierSystem`; the unit rows are what the multiplier solve uses
    (finite float32 gradients where A_u is tiny). From the guiding points A_i (3 3-tuples of
    components [m]) and cos u_i, sin u_i (3-tuples), e.g. a chain state's ``point``, ``c``, ``s``.
    """
    length = robot.rod_length
    constants = robot_constants(robot)
    cd, sd = constants.base_cos, constants.base_sin
    dtype = jnp.result_type(points[0][0])
    ds, d_n_a, d_n_b, d_z, alpha, beta = [], [], [], [], [], []
    for a, b in PAIRS:
        d = tuple(points[b][k] - points[a][k] for k in range(3))
        ds.append(d)

        def d_dot_w(i, d=d):
            return (d[0] * cd[i] + d[1] * sd[i]) * sines[i] + d[2] * cosines[i]

        d_n_a.append(2.0 * (-d[0] * sd[a] + d[1] * cd[a]))
        d_n_b.append(2.0 * (-d[0] * sd[b] + d[1] * cd[b]))
        d_z.append(2.0 * d[2])
        alpha.append(2.0 * length * d_dot_w(a))
        beta.append(2.0 * length * d_dot_w(b))
    det = beta[0] * beta[1] * beta[2] - alpha[0] * alpha[1] * alpha[2]
    # Rows measured in their scales 2 l s_k, then unit rows (as dynamics.row_scaling: scaled by
    # the larger entry first, float32-safe); conditioning as dynamics.multiplier_conditioning.
    scales = constants.row_scales
    has_scales = jnp.all(scales > 0)
    scales = jnp.where(has_scales, scales, 1.0)
    inverse_scales = 1.0 / scales  # per robot: one multiply per entry, not a divide
    floor = jnp.finfo(dtype).tiny ** 0.25
    unit_alpha, unit_beta, scaled_norms, usable = [], [], [], has_scales
    for k in range(3):
        a, b = alpha[k] * inverse_scales[k], beta[k] * inverse_scales[k]
        largest = jnp.maximum(jnp.abs(a), jnp.abs(b))
        row_ok = largest > floor
        largest = jnp.where(row_ok, largest, 1.0)
        a, b = a / largest, b / largest
        length = jnp.sqrt(jnp.where(row_ok, a * a + b * b, 1.0))
        unit_alpha.append(a / length)
        unit_beta.append(b / length)
        scaled_norms.append(largest * length)
        usable = usable & row_ok
    unit_det = unit_beta[0] * unit_beta[1] * unit_beta[2] - unit_alpha[0] * unit_alpha[1] * unit_alpha[2]
    ok = usable & (jnp.abs(unit_det) > jnp.finfo(dtype).eps)
    # det of the scaled rows = det of the unit rows times their norms
    scaled_det = unit_det * scaled_norms[0] * scaled_norms[1] * scaled_norms[2]
    conditioning = jnp.where(ok, jnp.minimum(0.5 * jnp.abs(scaled_det), 1.0), 0.0)
    row_norms = [n * scales[k] for k, n in enumerate(scaled_norms)]
    return MultiplierSystem(
        d=tuple(ds), d_n_a=tuple(d_n_a), d_n_b=tuple(d_n_b), d_z=tuple(d_z), alpha=tuple(alpha),
        beta=tuple(beta), det=det, ok=ok, safe_det=jnp.where(ok, det, 1.0),
        conditioning=conditioning, unit_alpha=tuple(unit_alpha), unit_beta=tuple(unit_beta),
        row_norms=tuple(row_norms), safe_unit_det=jnp.where(ok, unit_det, 1.0),
        keep=jnp.isfinite(robot.rod_length))


def multiplier_system_of_chains(robot: Robot, chains) -> MultiplierSystem:
    """:func:`multiplier_system_soa` of the chain states' guiding points and rod angles."""
    return multiplier_system_soa(robot, [ch.point for ch in chains], [ch.c for ch in chains],
                                 [ch.s for ch in chains])


def actuated_forces_soa(system: MultiplierSystem, generalized) -> list:
    """Q_j without friction (6 components [N]) from the generalized forces F (9 components):
    lambda from A_u^T lambda = F_u by Cramer's rule (eq. 13; identity where A_u is singular, as
    the reference), then Q = F_a - A_a^T lambda (eq. 11-12)."""
    # With unit rows U (A_u = D U, D the row norms): U^T mu = F_u, lambda = mu / D (float32-safe).
    a0, a1, a2 = system.unit_alpha
    b0, b1, b2 = system.unit_beta
    n0, n1, n2 = system.row_norms
    fu0, fu1, fu2 = generalized[6:]
    ok, safe_det = system.ok, system.safe_unit_det
    lam = (
        jnp.where(ok, (fu0 * a1 * a2 + b2 * (fu1 * b1 + a1 * fu2)) / (safe_det * n0), fu0),
        jnp.where(ok, (a0 * a2 * fu1 + a2 * b0 * fu0 + b0 * b2 * fu2) / (safe_det * n1), fu1),
        jnp.where(ok, (a0 * a1 * fu2 + a0 * b1 * fu1 + b0 * b1 * fu0) / (safe_det * n2), fu2),
    )
    lam = materialize_pairs(lam, system.keep)
    # Chain i is 'b' of pair i-1 and 'a' of pair i.
    d_n_a, d_n_b, d_z = system.d_n_a, system.d_n_b, system.d_z
    forces_h, forces_v = [], []
    for i in range(3):
        k_b, k_a = (i - 1) % 3, i
        forces_h.append(generalized[i] - (d_n_b[k_b] * lam[k_b] - d_n_a[k_a] * lam[k_a]))
        forces_v.append(generalized[3 + i] - (d_z[k_b] * lam[k_b] - d_z[k_a] * lam[k_a]))
    return forces_h + forces_v


def friction_regressor_soa(robot: Robot, velocities):
    """(tanh(qd_j / v_s), qd_j) per actuator: Q_friction,j = Fc_j tanh(qd_j / v_s) + Fv_j qd_j."""
    v_s = robot.friction_smoothing_velocity
    return [(jnp.tanh(v / v_s), v) for v in velocities]


def actuated_velocities_soa(chains) -> list:
    """qd1..qd6 [m/s] (6 components) of the chain states."""
    return [ch.qd_h for ch in chains] + [ch.qd_v for ch in chains]


def validity_soa(chains, conditioning):
    """The rule of :class:`ttrs_jax.dynamics.InverseDynamicsResult` ``.valid``: reachable, every
    sin u_i >= MIN_ROD_SINE, conditioning >= MIN_CONDITIONING."""
    valid = conditioning >= MIN_CONDITIONING
    for ch in chains:
        valid = valid & (ch.cos_u ** 2 < 1.0) & (ch.sin_u >= MIN_ROD_SINE)
    return valid


def dynamics_from_chains_soa(robot: Robot, chains) -> FastResult:
    """Stage 2 (eq. 8-13): lumped forces, constraint Jacobian, multipliers by Cramer's rule and
    actuator forces, from the output of :func:`chain_kinematics_soa`."""
    system = multiplier_system_of_chains(robot, chains)
    inertial = actuated_forces_soa(system, generalized_forces_soa(robot, chains))
    velocities = actuated_velocities_soa(chains)
    friction = friction_regressor_soa(robot, velocities)
    forces = [
        f + robot.coulomb_friction[j] * sign + robot.viscous_friction[j] * v
        for j, (f, (sign, v)) in enumerate(zip(inertial, friction, strict=True))
    ]
    sines = [ch.sin_u for ch in chains]
    conditioning = system.conditioning
    valid = validity_soa(chains, conditioning)
    joints = [ch.q_h for ch in chains] + [ch.q_v for ch in chains]
    return FastResult(
        actuator_forces=tuple(forces),
        actuated_joints=tuple(joints),
        actuated_velocities=tuple(velocities),
        rod_sines=tuple(sines),
        conditioning=conditioning,
        valid=valid,
    )


def stack_components(components) -> jax.Array:
    """[k, ...] array from a tuple of k arrays, by in-place updates.

    ``jnp.stack`` of the outputs of this module makes XLA's CPU backend evaluate every component
    inside one concatenate loop, many times slower; updates of a zero buffer stay fast.
    """
    out = jnp.zeros((len(components),) + jnp.shape(components[0]), jnp.result_type(components[0]))
    for j, c in enumerate(components):
        out = out.at[j].set(c)
    return out


def fast_inverse_dynamics(robot: Robot, poses, pose_dots, pose_ddots) -> jax.Array:
    """Actuator forces [..., 6] N for poses, pose_dots, pose_ddots [..., 6] (array-of-structs
    convenience wrapper of :func:`inverse_dynamics_soa`; same numbers as ``inverse_dynamics``)."""

    def soa(a):
        return jnp.moveaxis(jnp.asarray(a), -1, 0)

    result = inverse_dynamics_soa(robot, soa(poses), soa(pose_dots), soa(pose_ddots))
    return jnp.moveaxis(stack_components(result.actuator_forces), 0, -1)
