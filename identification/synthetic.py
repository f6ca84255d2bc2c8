"""Synthetic logs made with the project's own dynamics (for tests, the example and the benchmark).

:func:`exciting_trajectory` is a sum of sines in all six pose coordinates around a centre pose
(periodic, smooth, with accelerations of several m/s^2 and tens of rad/s^2 in the default
amplitudes); :func:`simulate_log` samples any trajectory, computes the joints by inverse
kinematics and the actuator forces by the lumped inverse dynamics (friction included), then adds
encoder quantisation and Gaussian force noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import ttrs_jax as tj
from ttrs_jax.workspace import check_results

from .log import MotionLog

CENTRE_POSE = (0.0, 0.0, 0.45, 0.0, 0.0, 0.0)
# per coordinate: amplitudes [m or rad] of three harmonics of base frequency 1/period
AMPLITUDES = (
    (0.010, 0.004, 0.002),
    (0.010, 0.004, 0.002),
    (0.008, 0.003, 0.002),
    (0.060, 0.020, 0.010),
    (0.040, 0.015, 0.008),
    (0.040, 0.015, 0.008),
)
HARMONICS = (1.0, 3.0, 5.0)
# per coordinate: phases [rad] of the same harmonics (a table of AMPLITUDES' shape, not a copy)
PHASES = (
    (0.0, 1.1, 2.3),
    (1.6, 0.4, 3.0),
    (0.7, 2.2, 1.3),
    (2.5, 0.9, 0.2),
    (0.3, 2.8, 1.9),
    (1.2, 0.1, 2.6),
)
FREQUENCY_FACTORS = (1.0, 1.13, 0.87, 1.29, 0.93, 1.07)  # decorrelates the coordinates


def exciting_trajectory(t, base_frequency=1.3, scale=1.0):
    """Pose [6] at time t [s]: centre + scale * sum_k a_ck sin(2 pi f_c h_k t + phi_ck)."""
    out = []
    for c in range(6):
        f = base_frequency * FREQUENCY_FACTORS[c]
        v = sum(
            AMPLITUDES[c][k] * jnp.sin(2 * jnp.pi * f * HARMONICS[k] * t + PHASES[c][k])
            for k in range(3)
        )
        out.append(CENTRE_POSE[c] + scale * v)
    return jnp.stack(out)


def simulate_log(
    robot: tj.Robot,
    times,
    trajectory=exciting_trajectory,
    *,
    encoder_quantum: float = 1e-6,
    force_noise: float = 0.2,
    seed: int = 0,
    chunk_size: int = 65536,
    return_truth: bool = False,
    include_pose: bool = False,
):
    """A :class:`MotionLog` of ``trajectory`` sampled at ``times`` [N] s with the robot's dynamics.

    Joints are rounded to multiples of ``encoder_quantum`` [m]; forces get N(0, force_noise^2) [N].
    With ``include_pose``, the log carries the exact poses (columns X..phi, m and rad; not
    quantised), as a measured pose would be; without it, ``log.poses`` is None.
    With ``return_truth``, also returns the exact joint states (joints [N, 9], actuated velocities
    and accelerations [N, 6]) and noise-free forces [N, 6], as a dict. Raises
    :class:`ttrs_jax.workspace.WorkspaceError` if the trajectory leaves the workspace.
    """
    times = np.asarray(times, dtype=float)

    @jax.jit
    def batch(tt):
        poses, dposes, ddposes = tj.sample_trajectory(trajectory, tt)
        result = jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0))(robot, poses, dposes, ddposes)
        return poses, result

    parts = {k: [] for k in ("poses", "joints", "qd", "qdd", "forces")}
    for start in range(0, times.size, chunk_size):
        tt = times[start : start + chunk_size]
        poses, result = batch(jnp.asarray(tt))
        check_results(result, tt, "synthetic trajectory")
        state = result.joint_state
        parts["poses"].append(np.asarray(poses))
        parts["joints"].append(np.asarray(state.joints))
        parts["qd"].append(np.asarray(state.joint_velocities[:, :6]))
        parts["qdd"].append(np.asarray(state.joint_accelerations[:, :6]))
        parts["forces"].append(np.asarray(result.actuator_forces))
    parts = {k: np.concatenate(v) for k, v in parts.items()}
    rng = np.random.default_rng(seed)
    joints = parts["joints"][:, :6]
    if encoder_quantum > 0:
        joints = np.round(joints / encoder_quantum) * encoder_quantum
    forces = parts["forces"] + force_noise * rng.standard_normal(parts["forces"].shape)
    poses = parts["poses"] if include_pose else None
    log = MotionLog(times=times, joints=joints, forces=forces, poses=poses, source="synthetic")
    if return_truth:
        return log, parts
    return log


def true_test_robot() -> tj.Robot:
    """The paper's robot with unequal slider masses and actuator friction: the truth behind the
    synthetic logs of the example, the identification benchmark and the tests (here, not in the
    tests, so that the example and the benchmark need not import the test suite)."""
    return tj.paper_robot().replace(
        horizontal_slider_masses=[0.45, 0.5, 0.55],
        vertical_slider_masses=[0.6, 0.5, 0.4],
        rod_mass=0.2,
        platform_mass=1.0,
        payload_mass=0.8,
        coulomb_friction=[2.0, 1.5, 2.5, 3.0, 2.0, 2.5],
        viscous_friction=[4.0, 5.0, 3.0, 6.0, 4.5, 5.5],
    )
