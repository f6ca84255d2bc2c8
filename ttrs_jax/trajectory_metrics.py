"""Per-trajectory screening metrics for batches of trajectories (lumped inverse dynamics, eq. 2-13).

A batch of n_traj trajectories of n_samples samples each is reduced, trajectory by trajectory, to
the numbers people screen designs on. Two inputs:

- sampled arrays: poses, pose_dots, pose_ddots [n_traj, n_samples, 6] (:func:`trajectory_metrics`);
- a parametric family ``fn(t, params) -> pose [6]`` (any JAX function), sample times [n_samples]
  and parameters [n_traj, P]; derivatives by forward-mode AD
  (:func:`ttrs_jax.trajectories.trajectory_derivatives`) (:func:`parametric_trajectory_metrics`).

Trajectories are streamed through every local device in chunks (:func:`ttrs_jax.batch.map_chunked`),
the forces computed by :mod:`ttrs_jax.fast_dynamics` and reduced on the device, so memory is
the metrics plus a few chunks of samples; up to :data:`ttrs_jax.batch.SMALL_BATCH` samples in
all, one jitted call on the default device instead (:func:`ttrs_jax.batch.single_call`). Force,
power and stroke metrics run over the valid samples (inside the workspace, away from
singularities); ``all_valid``, ``first_invalid`` and ``valid_samples`` say how many those are.
Margins run over all samples.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .batch import DEFAULT_BLOCK_SIZE, SMALL_BATCH, default_samples_per_chunk, map_chunked
from .errors import InputError


class TrajectoryMetrics(NamedTuple):
    """Metrics of n_traj trajectories (NumPy arrays, leading axis n_traj).

    peak_force: [n_traj, 6] max over valid samples of |Q_j| [N].
    rms_force: [n_traj, 6] sqrt(mean over valid samples of Q_j^2) [N] (uniform sampling assumed).
    peak_power: [n_traj, 6] max over valid samples of |Q_j qd_j| [W], actuator j's mechanical power.
    stroke_min, stroke_max: [n_traj, 6] extreme positions of q1..q6 over valid samples [m].
    stroke_range: [n_traj, 6] stroke_max - stroke_min [m].
    all_valid: [n_traj] bool, every sample valid (reachable, sin u_i >= MIN_ROD_SINE,
      conditioning >= MIN_CONDITIONING; see :class:`ttrs_jax.dynamics.InverseDynamicsResult`).
    first_invalid: [n_traj] index of the first invalid sample, -1 when all are valid.
    valid_samples: [n_traj] number of valid samples (force, power and stroke metrics are over
      these only; all zero for a trajectory without any).
    min_conditioning: [n_traj] min over samples of the multiplier-system conditioning (0..1).
    min_rod_sine: [n_traj] min over samples and chains of sin u_i (0..1).
    singularity_margin: [n_traj] min(min_conditioning, min_rod_sine): 0 at a singularity.
    """

    peak_force: np.ndarray
    rms_force: np.ndarray
    peak_power: np.ndarray
    stroke_min: np.ndarray
    stroke_max: np.ndarray
    stroke_range: np.ndarray
    all_valid: np.ndarray
    first_invalid: np.ndarray
    valid_samples: np.ndarray
    min_conditioning: np.ndarray
    min_rod_sine: np.ndarray
    singularity_margin: np.ndarray


def _reduce(robot, poses, pose_dots, pose_ddots):
    """Metrics (as tuples of [n_traj] columns) of a chunk [n_traj, n_samples, 6] (jit-able)."""
    import jax.numpy as jnp

    from .fast_dynamics import inverse_dynamics_soa

    n_traj, n_samples = poses.shape[:2]

    def soa(a):  # [T, S, 6] -> [6, T*S]: the batch becomes the minor axis
        return jnp.reshape(a, (n_traj * n_samples, 6)).T

    r = inverse_dynamics_soa(robot, soa(poses), soa(pose_dots), soa(pose_ddots))

    def per_traj(x):
        return jnp.reshape(x, (n_traj, n_samples))

    valid = per_traj(r.valid)
    n_valid = jnp.sum(valid, axis=1)
    # Forces, powers and strokes of invalid samples are finite but meaningless: left out.
    def masked(x, fill):
        return jnp.where(valid, per_traj(x), fill)

    forces = [masked(q, 0.0) for q in r.actuator_forces]
    powers = [jnp.abs(q * masked(v, 0.0)) for q, v in zip(forces, r.actuated_velocities, strict=True)]
    big = jnp.finfo(forces[0].dtype).max
    stroke_min = tuple(jnp.min(masked(q, big), axis=1) for q in r.actuated_joints)
    stroke_max = tuple(jnp.max(masked(q, -big), axis=1) for q in r.actuated_joints)
    any_valid = n_valid > 0
    stroke_min = tuple(jnp.where(any_valid, q, 0.0) for q in stroke_min)
    stroke_max = tuple(jnp.where(any_valid, q, 0.0) for q in stroke_max)
    conditioning = jnp.min(per_traj(r.conditioning), axis=1)
    rod_sine = jnp.min(jnp.stack([jnp.min(per_traj(s), axis=1) for s in r.rod_sines]), axis=0)
    first_bad = jnp.argmin(valid, axis=1)  # first False (0 if all True, fixed below)
    all_valid = n_valid == n_samples
    mean_sq = [jnp.sum(q * q, axis=1) / jnp.maximum(n_valid, 1) for q in forces]
    return TrajectoryMetrics(
        peak_force=tuple(jnp.max(jnp.abs(q), axis=1) for q in forces),
        rms_force=tuple(jnp.sqrt(m) for m in mean_sq),
        peak_power=tuple(jnp.max(p, axis=1) for p in powers),
        stroke_min=stroke_min,
        stroke_max=stroke_max,
        stroke_range=tuple(hi - lo for hi, lo in zip(stroke_max, stroke_min, strict=True)),
        all_valid=all_valid,
        first_invalid=jnp.where(all_valid, -1, first_bad),
        valid_samples=n_valid,
        min_conditioning=conditioning,
        min_rod_sine=rod_sine,
        singularity_margin=jnp.minimum(conditioning, rod_sine),
    )


def _traj_chunk(chunk_size: int, n_samples: int) -> int:
    return max(1, int(chunk_size) // max(1, n_samples))


def _trajectories_per_chunk(chunk_size: int | None, n_traj: int, n_samples: int, devices) -> int:
    """Trajectories per chunk for ``chunk_size`` samples (default
    :func:`ttrs_jax.batch.default_samples_per_chunk`, as for single samples: workload run S in
    ``benchmarks/results.md``)."""
    if chunk_size is None:
        chunk_size = default_samples_per_chunk(n_traj * n_samples, devices)
    return _traj_chunk(chunk_size, n_samples)


def trajectory_metrics(robot, poses, pose_dots, pose_ddots, *, chunk_size: int | None = None,
                       devices=None, progress: Callable[[int], None] | None = None) -> TrajectoryMetrics:
    """:class:`TrajectoryMetrics` of sampled trajectories: poses, pose_dots, pose_ddots
    [n_traj, n_samples, 6] (pose = X, Y, Z [m], Z-Y-X Euler angles [rad], and their plain time
    derivatives). ``chunk_size`` counts samples: about chunk_size / n_samples trajectories per
    chunk (default :func:`ttrs_jax.batch.default_samples_per_chunk`). ``progress`` is called with
    the number of trajectories finished."""
    for name, a in (("poses", poses), ("pose_dots", pose_dots), ("pose_ddots", pose_ddots)):
        if len(np.shape(a)) != 3 or np.shape(a)[2] != 6:
            raise InputError(f"{name} must have shape (n_traj, n_samples, 6), got {np.shape(a)}")
        if np.shape(a) != np.shape(poses):
            raise InputError(f"{name} has shape {np.shape(a)}, poses {np.shape(poses)}")
    if np.shape(poses)[1] < 1:
        raise InputError("trajectories need at least one sample each, got n_samples = 0")
    return map_chunked(
        _reduce, (poses, pose_dots, pose_ddots), (robot,),
        chunk_size=_trajectories_per_chunk(chunk_size, *np.shape(poses)[:2], devices), devices=devices,
        dtype=robot.dtype, progress=progress,
        block_size=_traj_chunk(DEFAULT_BLOCK_SIZE, np.shape(poses)[1]),
        small_batch=SMALL_BATCH, item_samples=np.shape(poses)[1],
    )


_PARAMETRIC: dict = {}


def _parametric_chunk(trajectory: Callable):
    """The chunk function for one trajectory family (cached: same function, same compilation)."""
    if trajectory not in _PARAMETRIC:
        import jax

        from .fast_dynamics import materialize
        from .trajectories import trajectory_derivatives

        def chunk(robot, times, params):
            def one(p):
                return jax.vmap(lambda t: trajectory_derivatives(trajectory, t, p))(times)

            poses, pose_dots, pose_ddots = jax.vmap(one)(params)
            # Stored once: otherwise XLA recomputes the trajectory in every consumer loop.
            samples = materialize((poses, pose_dots, pose_ddots), jax.numpy.isfinite(robot.rod_length))
            return _reduce(robot, *samples)

        _PARAMETRIC[trajectory] = chunk
    return _PARAMETRIC[trajectory]


def parametric_trajectory_metrics(robot, trajectory: Callable, times, params, *,
                                  chunk_size: int | None = None, devices=None,
                                  progress: Callable[[int], None] | None = None) -> TrajectoryMetrics:
    """:class:`TrajectoryMetrics` of a parametric family: ``trajectory(t, p) -> pose [6]`` (a JAX
    function of a scalar time [s] and a parameter vector p [P]), sampled at ``times``
    [n_samples] for each row of ``params`` [n_traj, P]. Velocities and accelerations by
    forward-mode AD, inside the same compiled chunk (nothing [n_traj, n_samples] is stored)."""
    times = np.asarray(times)
    params = np.asarray(params)
    if times.ndim != 1 or times.size < 1:
        raise InputError(f"times must have shape (n_samples,), got {times.shape}")
    if params.ndim != 2:
        raise InputError(f"params must have shape (n_traj, P), got {params.shape}")
    dtype = robot.dtype
    return map_chunked(
        _parametric_chunk(trajectory), (params.astype(dtype),), (robot, times.astype(dtype)),
        chunk_size=_trajectories_per_chunk(chunk_size, params.shape[0], times.size, devices), devices=devices,
        progress=progress,
        block_size=_traj_chunk(DEFAULT_BLOCK_SIZE, times.size),
        small_batch=SMALL_BATCH, item_samples=times.size,
    )


def metrics_columns(metrics: TrajectoryMetrics) -> dict[str, np.ndarray]:
    """Flat {column: [n_traj]} table of the metrics (the ``ttrs batch`` CSV columns)."""
    n = metrics.all_valid.shape[0]
    cols: dict[str, np.ndarray] = {
        "trajectory": np.arange(n),
        "all_valid": metrics.all_valid.astype(int),
        "first_invalid": metrics.first_invalid,
        "valid_samples": metrics.valid_samples,
        "singularity_margin": metrics.singularity_margin,
        "min_conditioning": metrics.min_conditioning,
        "min_rod_sine": metrics.min_rod_sine,
    }
    for name, values in (("peak_Q", metrics.peak_force), ("rms_Q", metrics.rms_force),
                         ("peak_power", metrics.peak_power), ("stroke_q", metrics.stroke_range),
                         ("min_q", metrics.stroke_min), ("max_q", metrics.stroke_max)):
        for j in range(6):
            cols[f"{name}{j + 1}"] = values[:, j]
    return cols
