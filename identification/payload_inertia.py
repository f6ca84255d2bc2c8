"""Full payload inertial parameters (mass, centre of mass, inertia tensor) with the continuous-mass
model (opt-in: ``ttrs identify --payload-inertia``).

Parameters and convention. The payload's 10 standard inertial parameters

    pi = (m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz)

are its mass [kg], first moments [kg m] (c: centre of mass from the platform centre o, platform
frame) and the inertia tensor about o in the platform frame [kg m^2],
I_o = I_c + m (|c|^2 1 - c c^T) (parallel-axis theorem; I_c about the centre of mass). The
payload's Newton-Euler wrench about o is m (a_o + g) + eps x R h + omega x (omega x R h) and
R h x (a_o + g) + I_o,w eps + omega x (I_o,w omega) (h = m c, I_o,w = R I_o R^T), linear in pi
with no offset, so Q = Y_payload(q, qd, qdd) pi with Y_payload = ``jax.jacfwd`` of
:func:`ttrs_jax.rigid_body_inverse_dynamics` (a robot with every other mass and friction zero)
with respect to pi (exact, since the map is linear; :func:`payload_regressor`).

Joint estimation. The rest of the robot is the lumped model (identical to the continuous model
with slender rods and a thin plate, :func:`ttrs_jax.rigid_bodies.slender_bodies`):

    Q - M_file Y_platform = [Y_lumped (19 columns) | Y_payload (10 columns)] (theta_19, pi)

with theta_19 = the 21 lumped parameters without the platform M and the lumped payload point mass
(the point mass is pi's m). The platform is taken from the robot file (mass M at the corners and
the centroid, as the lumped model puts it) because it is one more rigid body on the platform: its
column is exactly a combination of the 10 payload columns, so no log can separate the two; pi is
the inertial parameters of everything rigidly on the platform minus the file's platform (an error
in the file's platform mass shows up in the payload's). Per-sample joint states come from the
same filtered derivatives and direct geometric model as the lumped identification
(:func:`identification.regressor.chunk_regressor`); the platform pose and its derivatives follow
from the joints (guiding points -> o and R; pose_dot = J^-1 qd_a, pose_ddot = J^-1 (qdd_a - dJ/dt
pose_dot) with J = d q_a / d pose_dot of :func:`ttrs_jax.joint_kinematics`). Normal equations
[6, 29, 29] are accumulated per actuator in float64, chunk by chunk (one compilation).

Estimation as for the masses (:mod:`.estimate`): base parameters by pivoted QR of the
column-scaled regressor, OLS then per-actuator WLS, covariance, relative standard deviations.
Parameters in an unidentified combination keep the input file's value (for the payload: a point
mass at o, i.e. zero first moments and inertia) and are named ``unidentifiable``. In addition, a
first moment or inertia entry whose std exceeds ``PHYSICAL_SCALE_FRACTION`` x its physical scale
(m r for m c_i, m r^2 for I_ij; m the estimated payload mass, r the payload's size, by default the
platform radius) is also named unidentifiable, fixed at the file's value (zero), and the rest
re-estimated, worst first: the log cannot even bound it within its physically possible range (a
pure translation leaves the inertia columns as filter noise, which column scaling alone would
call independent). No physical-consistency constraint is imposed on pi;
``physically_consistent`` reports whether m > 0 and I_c is positive definite with its principal
moments satisfying the triangle inequalities. Derived mass, centre of mass and inertia about the
centre of mass get standard deviations by linear error propagation; where they depend on an
unidentifiable entry their value is nan and their std inf (e.g. the inertia about the centre of
mass after a pure translation), and ``physically_consistent`` is None (not checkable).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import ttrs_jax as tj
from ttrs_jax.io import InputError
from ttrs_jax.linalg3 import solve3
from ttrs_jax.parameters import PARAMETER_NAMES, parameter_vector
from ttrs_jax.rigid_bodies import RigidBodyInertias, rigid_body_inverse_dynamics
from ttrs_jax.rotations import angular_velocity_acceleration
from ttrs_jax.workspace import WorkspaceError

from .estimate import (
    POORLY_DETERMINED_RELATIVE_STD,
    RANK_TOLERANCE,
    base_parameters,
    relative_std,
    scaled_condition_number,
    weighted_least_squares,
)
from .regressor import (
    ChunkEquations,
    NormalEquations,
    accumulate_normal_equations,
    chunk_normal_equations,
    chunk_regressor,
)

PI_NAMES = ("m", "mc_x", "mc_y", "mc_z", "I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz")
"""Keys of the payload's 10 inertial parameters (see module doc)."""
PI_UNITS = ("kg",) + ("kg m",) * 3 + ("kg m^2",) * 6
PLATFORM_INDEX = PARAMETER_NAMES.index("platform")
PAYLOAD_INDEX = PARAMETER_NAMES.index("payload")
LUMPED_COLUMNS = tuple(i for i in range(len(PARAMETER_NAMES)) if i not in (PLATFORM_INDEX,
                                                                             PAYLOAD_INDEX))
"""The 19 lumped parameters estimated jointly with pi (all but platform and payload)."""
JOINT_NAMES = tuple(PARAMETER_NAMES[i] for i in LUMPED_COLUMNS) + tuple(
    f"payload.{n}" for n in PI_NAMES)
N_JOINT = len(JOINT_NAMES)
PI_SLICE = slice(len(LUMPED_COLUMNS), N_JOINT)
PHYSICAL_SCALE_FRACTION = 0.5
"""A first moment or inertia entry whose std exceeds this fraction of its physical scale (m r or
m r^2) is unidentifiable: a body of mass m within r of o has |m c_i| <= m r, I_ii <= m r^2 and
|I_ij| <= m r^2 / 2, so such a log cannot even bound it within its physically possible range."""
DEFAULT_CHUNK = 2048
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


# ---------------------------------------------------------------------------------------------
# Parameter conversions


def inertia_matrix(six) -> jax.Array:
    """Symmetric [3, 3] from (I_xx, I_xy, I_xz, I_yy, I_yz, I_zz)."""
    xx, xy, xz, yy, yz, zz = (six[i] for i in range(6))
    return jnp.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def _skew_square(c):
    """|c|^2 1 - c c^T [3, 3]."""
    return jnp.dot(c, c) * jnp.eye(3, dtype=c.dtype) - jnp.outer(c, c)


def pi_from_body(mass, com, inertia_com) -> jax.Array:
    """pi [10] from mass [kg], centre of mass [3] (platform frame, from o) [m] and the inertia
    [3, 3] about the centre of mass (platform frame) [kg m^2]."""
    mass, com = jnp.asarray(mass), jnp.asarray(com)
    i_o = jnp.asarray(inertia_com) + mass * _skew_square(com)
    return jnp.concatenate([mass[None], mass * com, jnp.stack([i_o[a, b] for a, b in _UPPER])])


def body_from_pi(pi):
    """(mass [], com [3], inertia about the centre of mass [3, 3]) from pi [10] (m != 0)."""
    pi = jnp.asarray(pi)
    mass = pi[0]
    com = pi[1:4] / mass
    return mass, com, inertia_matrix(pi[4:]) - mass * _skew_square(com)


def _derived_vector(pi):
    """(m, c [3], I_c upper triangle [6]) [10] from pi, for error propagation."""
    m, c, i_c = body_from_pi(pi)
    return jnp.concatenate([m[None], c, jnp.stack([i_c[a, b] for a, b in _UPPER])])


# ---------------------------------------------------------------------------------------------
# Regressor


def _massless(robot: tj.Robot) -> tj.Robot:
    dtype = robot.dtype
    z3, z6 = jnp.zeros(3, dtype), jnp.zeros(6, dtype)
    z = jnp.zeros((), dtype)
    return robot.replace(horizontal_slider_masses=z3, vertical_slider_masses=z3, rod_mass=z,
                         platform_mass=z, payload_mass=z, coulomb_friction=z6, viscous_friction=z6)


def _payload_bodies(robot: tj.Robot, pi) -> RigidBodyInertias:
    dtype = robot.dtype
    z33 = jnp.zeros((3, 3), dtype)
    mass, com, inertia = body_from_pi(pi)
    return RigidBodyInertias(
        rod_mass=jnp.zeros((), dtype), rod_com=robot.rod_length / 2, rod_inertia=z33,
        platform_mass=jnp.zeros((), dtype), platform_com=jnp.zeros(3, dtype),
        platform_inertia=z33, payload_mass=mass, payload_com=com, payload_inertia=inertia)


def payload_regressor(robot: tj.Robot, pose, pose_dot, pose_ddot) -> jax.Array:
    """Y_payload = dQ/dpi [6, 10] of one sample (pose and derivatives [6] each): ``jax.jacfwd`` of
    the continuous-mass model with only the payload (Q is linear in pi, so the Jacobian, taken at
    a unit point mass at o, is exact everywhere)."""
    bare = _massless(robot)
    dtype = robot.dtype
    ref = jnp.asarray([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0], dtype)
    return jax.jacfwd(lambda p: rigid_body_inverse_dynamics(
        bare, _payload_bodies(bare, p), pose, pose_dot, pose_ddot))(ref)


def pose_from_joints(robot: tj.Robot, joints, actuated_velocities, actuated_accelerations):
    """Platform pose, pose_dot, pose_ddot [6] each from joints [9] and the actuated velocities and
    accelerations [6].

    The passive rates come from the closure (:func:`ttrs_jax.joint_state_from_actuated`), the
    guiding points' velocities and accelerations by forward-mode AD of A_i(q) along the motion,
    the pose from :func:`ttrs_jax.pose_from_guiding_points`. The platform is rigid and o = sum w_i A_i
    is one of its points: with r_i = A_i - o, v_i - v_o = omega x r_i, so
    (sum_i |r_i|^2 1 - r_i r_i^T) omega = sum_i r_i x (v_i - v_o), and likewise for epsilon with
    a_i - a_o - omega x (omega x r_i); the Euler rates solve omega = E rates and epsilon =
    E rates_dot + dE/dt rates. Every solve is a closed-form 3x3 (no batched LAPACK under vmap).
    """
    state = tj.joint_state_from_actuated(robot, joints, actuated_velocities, actuated_accelerations)
    qd, qdd = state.joint_velocities, state.joint_accelerations

    def points(q):
        return tj.chain_points(robot, q)[1]

    def points_rate(q):
        return jax.jvp(points, (q,), (qd,))[1]

    a, v = jax.jvp(points, (joints,), (qd,))
    acc = jax.jvp(points_rate, (joints,), (qd,))[1] + jax.jvp(points, (joints,), (qdd,))[1]
    pose = tj.pose_from_guiding_points(robot, a)
    w = tj.payload_weights(robot)
    o_dot, o_ddot = w @ v, w @ acc
    r = a - w @ a
    spread = jnp.sum(r * r) * jnp.eye(3, dtype=r.dtype) - r.T @ r
    omega = solve3(spread, jnp.sum(jnp.cross(r, v - o_dot), axis=0))
    centripetal = jnp.cross(omega, jnp.cross(omega, r))
    eps = solve3(spread, jnp.sum(jnp.cross(r, acc - o_ddot - centripetal), axis=0))
    angles, zeros = pose[3:], jnp.zeros(3, dtype=pose.dtype)
    euler = jax.jacfwd(lambda rates: angular_velocity_acceleration(angles, rates, zeros)[0])(zeros)
    angles_dot = solve3(euler, omega)
    bias = angular_velocity_acceleration(angles, angles_dot, zeros)[1]
    angles_ddot = solve3(euler, eps - bias)
    return (pose, jnp.concatenate([o_dot, angles_dot]), jnp.concatenate([o_ddot, angles_ddot]))


def payload_regressor_from_joints(robot: tj.Robot, joints, actuated_velocities,
                                  actuated_accelerations) -> jax.Array:
    """Y_payload [6, 10] of one logged sample (joints [9], actuated velocities, accelerations [6])."""
    return payload_regressor(robot, *pose_from_joints(robot, joints, actuated_velocities,
                                                      actuated_accelerations))


@jax.jit
def joint_chunk_regressor(robot, positions, velocities, accelerations, forces, mask) -> ChunkEquations:
    """:class:`identification.regressor.ChunkEquations` of one chunk ([C, 6] arrays; mask [C]
    marks the real samples) with the 29 joint parameters (JOINT_NAMES), for the target
    Q - M_file Y_platform."""
    y, joints, bad, _, _, _ = chunk_regressor(robot, positions, velocities, accelerations, forces,
                                              mask)
    yp = jax.vmap(payload_regressor_from_joints, (None, 0, 0, 0))(robot, joints, velocities,
                                                                   accelerations)
    x = jnp.concatenate([y[:, :, jnp.asarray(LUMPED_COLUMNS)], yp], axis=2)
    target = forces - robot.platform_mass * y[:, :, PLATFORM_INDEX]
    w = jnp.where(mask & ~bad, 1.0, 0.0).astype(positions.dtype)
    return ChunkEquations(x, joints, bad, *chunk_normal_equations(x, target, w))


def accumulate_joint(robot: tj.Robot, positions, velocities, accelerations, forces, *,
                     chunk_size: int = DEFAULT_CHUNK, source: str = "log",
                     progress: bool = False) -> NormalEquations:
    """Normal equations [6, 29, 29] of the joint (19 lumped + 10 payload) model for a segment of
    filtered joint states ([N, 6] arrays) and forces [N, 6], chunk by chunk
    (:func:`identification.regressor.accumulate_normal_equations`). Raises
    :class:`WorkspaceError` naming the first sample outside the workspace or singular."""

    def failure(i):
        return WorkspaceError(f"{source}: sample {i} of the segment is outside the workspace or "
                              "singular (payload-inertia regressor)")

    normal, _ = accumulate_normal_equations(
        joint_chunk_regressor, robot, (positions, velocities, accelerations, forces), N_JOINT,
        chunk_size=chunk_size, failure=failure, progress="payload inertia" if progress else None)
    return normal


# ---------------------------------------------------------------------------------------------
# Estimation


def _physical_scales(mass: float, radius: float) -> np.ndarray:
    """Sizes [10] a pi entry can physically have for a payload of ``mass`` within ``radius`` of o
    (inf for the mass itself, which follows the base-parameter rule alone)."""
    return np.array([np.inf] + [mass * radius] * 3 + [mass * radius**2] * 6)


@dataclasses.dataclass(frozen=True)
class PayloadInertia:
    """Result of :func:`estimate_payload_inertia`.

    theta [29] (order of JOINT_NAMES; the file's value where unidentifiable), std [29] (inf
    where unidentifiable), covariance [29, 29] (zero rows where unidentifiable), identifiable
    [29] bool; pi, pi_std [10] (views of the payload part); mass, com [3], inertia [3, 3] about
    the centre of mass (platform frame) and their std (linear propagation; value nan and std inf
    where an unidentifiable entry enters); platform_mass: the file's platform mass assumed [kg];
    noise_std, residual_rms, validation_rms [6] N; rank; condition_number; physically_consistent
    (None when the derived inertia is not determined).
    """

    theta: np.ndarray
    std: np.ndarray
    covariance: np.ndarray
    identifiable: np.ndarray
    mass: float
    mass_std: float
    com: np.ndarray
    com_std: np.ndarray
    inertia: np.ndarray
    inertia_std: np.ndarray
    platform_mass: float
    noise_std: np.ndarray
    residual_rms: np.ndarray
    validation_rms: np.ndarray
    rank: int
    condition_number: float
    physically_consistent: bool | None

    @property
    def pi(self) -> np.ndarray:
        return self.theta[PI_SLICE]

    @property
    def pi_std(self) -> np.ndarray:
        return self.std[PI_SLICE]

    @property
    def relative_std(self) -> np.ndarray:
        """100 std / |pi| [%] of the 10 pi entries (inf where unidentifiable or pi = 0)."""
        return relative_std(self.pi_std, self.pi)

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        """pi keys the log cannot determine (input value kept: point mass at o)."""
        return tuple(n for n, ok in zip(PI_NAMES, self.identifiable[PI_SLICE], strict=True)
                     if not ok)

    @property
    def poorly_determined(self) -> tuple[str, ...]:
        """Identifiable pi keys with relative std above POORLY_DETERMINED_RELATIVE_STD %."""
        return tuple(n for n, ok, r in zip(PI_NAMES, self.identifiable[PI_SLICE],
                                           self.relative_std, strict=True)
                     if ok and not r <= POORLY_DETERMINED_RELATIVE_STD)


def _consistent(mass, inertia) -> bool:
    if not (np.isfinite(mass) and mass > 0 and np.all(np.isfinite(inertia))):
        return False
    e = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))
    return bool(e[0] > 0 and e[0] + e[1] >= e[2])


def estimate_payload_inertia(normal: NormalEquations, robot: tj.Robot, validation=None,
                             tolerance: float = RANK_TOLERANCE,
                             payload_radius: float | None = None) -> PayloadInertia:
    """Joint estimate of the 19 lumped parameters and pi from the normal equations of
    :func:`accumulate_joint` (``validation``: those of a held-out segment, or None).

    payload_radius [m]: the payload's size r for the physical-scale rule (module doc; default
    the platform radius)."""
    lumped = np.asarray(parameter_vector(robot), dtype=float)
    prior = np.concatenate([lumped[list(LUMPED_COLUMNS)],
                            np.asarray(pi_from_body(lumped[PAYLOAD_INDEX], np.zeros(3),
                                                    np.zeros((3, 3))), dtype=float)])
    total = normal.gram.sum(axis=0)
    split = base_parameters(total, tolerance)
    fixed = split.involved.copy()  # dependent, or in an unidentified combination (.estimate)
    radius = float(robot.platform_radius if payload_radius is None else payload_radius)
    platform = float(robot.platform_mass)
    for _ in range(N_JOINT):  # drop pi entries with std above their physical scale, re-solve
        values, _, cov, sigma, rss = weighted_least_squares(
            normal, np.flatnonzero(~fixed), np.flatnonzero(fixed), prior[fixed])
        theta = prior.copy()
        theta[~fixed] = values
        std = np.full(N_JOINT, np.inf)
        std[~fixed] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        scales = _physical_scales(max(abs(theta[PI_SLICE][0]), 1e-6), radius)
        worst = np.where(~fixed[PI_SLICE], std[PI_SLICE] / scales, 0.0)
        if worst.max() <= PHYSICAL_SCALE_FRACTION:
            break
        fixed[PI_SLICE.start + int(np.argmax(worst))] = True
    if (~fixed).sum() == 0 or fixed[PI_SLICE].all():
        raise InputError("log too poorly excited to identify any payload inertial parameter")
    covariance = np.zeros((N_JOINT, N_JOINT))
    covariance[np.ix_(~fixed, ~fixed)] = cov
    identifiable = ~fixed
    pi = theta[PI_SLICE]
    pi_cov = covariance[PI_SLICE, PI_SLICE]
    pi_ok = identifiable[PI_SLICE]
    if pi[0] != 0:
        derived = np.asarray(_derived_vector(jnp.asarray(pi)), dtype=float)
        jac = np.asarray(jax.jacfwd(_derived_vector)(jnp.asarray(pi)), dtype=float)
        d_std = np.sqrt(np.maximum(np.diag(jac @ pi_cov @ jac.T), 0.0))
        depends_on_fixed = (np.abs(jac[:, ~pi_ok]) > 0).any(axis=1)
    else:  # a zero mass kept from the file: no centre of mass
        derived, d_std = np.full(10, np.nan), np.full(10, np.inf)
        depends_on_fixed = np.ones(10, dtype=bool)
    d_std = np.where(depends_on_fixed, np.inf, d_std)
    derived = np.where(depends_on_fixed, np.nan, derived)  # never a number the log did not give
    inertia = np.asarray(inertia_matrix(derived[4:]), dtype=float)
    inertia_std = np.asarray(inertia_matrix(d_std[4:]), dtype=float)
    validation_rms = np.full(6, np.nan)
    if validation is not None and validation.count:
        validation_rms = np.sqrt(np.maximum(validation.residual_sum_of_squares(theta), 0.0)
                                 / validation.count)
    cond = scaled_condition_number(total, np.flatnonzero(identifiable))
    return PayloadInertia(
        theta=theta, std=std, covariance=covariance, identifiable=identifiable,
        mass=float(derived[0]), mass_std=float(d_std[0]), com=derived[1:4], com_std=d_std[1:4],
        inertia=inertia, inertia_std=inertia_std, platform_mass=platform, noise_std=sigma,
        residual_rms=np.sqrt(rss / normal.count), validation_rms=validation_rms,
        rank=split.rank, condition_number=cond,
        physically_consistent=None if depends_on_fixed.any() else _consistent(derived[0], inertia),
    )


def check_payload_radius(payload_radius) -> None:
    """Raises :class:`InputError` unless payload_radius is None or a finite number > 0."""
    if payload_radius is not None and not (np.isfinite(payload_radius) and payload_radius > 0):
        raise InputError(f"payload radius [m] must be a finite number > 0, got {payload_radius}")


def identify_payload_inertia(robot: tj.Robot, fit, validation=None, *,
                             chunk_size: int = DEFAULT_CHUNK, source: str = "log",
                             payload_radius: float | None = None,
                             progress: bool = False) -> PayloadInertia:
    """Payload inertial parameters from filtered segments: ``fit`` and ``validation`` are tuples
    (positions, velocities, accelerations, forces) of [N, 6] arrays (validation may be None).
    Chunks are at most ``chunk_size`` samples (fewer for a short segment: one compilation)."""
    check_payload_radius(payload_radius)
    chunk = int(min(chunk_size, max(256, len(fit[0]))))
    normal = accumulate_joint(robot, *fit, chunk_size=chunk, source=source, progress=progress)
    val = None
    if validation is not None and len(validation[0]):
        val = accumulate_joint(robot, *validation, chunk_size=chunk, source=source,
                               progress=progress)
    try:
        return estimate_payload_inertia(normal, robot, val, payload_radius=payload_radius)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
