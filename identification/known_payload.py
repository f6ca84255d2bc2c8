"""A known added payload with a known centre of mass: its actuator forces as a known term.

The lumped model's payload is a point mass at the platform centre o. A body of known mass dm
[kg] added at a known centre of mass c [3] (m, platform frame, from o) adds the forces
Q_known = Y_pi pi_known of the continuous-mass model (:func:`.payload_inertia.payload_regressor`,
exact by forward-mode AD), with pi_known = (dm, dm c, I_o) and I_o = dm (|c|^2 1 - c c^T), the
inertia about o of a point mass at c (the body's inertia about its own centre of mass is taken as
zero: a compact body; the error is dm rho^2 for a body of radius rho, seen only in rotation). The
log's forces minus Q_known are then those of the robot file's configuration, and the log enters
the fit as one without an added payload (:mod:`.multilog`). With c = 0 this is exactly the point
mass at o, the known term of :func:`.multilog.shift_known` (tested).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.batch import host_chunks
from ttrs_jax.errors import InputError
from ttrs_jax.limits import MAX_LENGTH


def check_payload_com(payload_com, count: int) -> list:
    """One centre of mass [3] (m, platform frame, from o) or None per log, from None or a flat
    sequence of 3 values per log (as ``--payload-com`` gives them); :class:`InputError` for a
    length that does not match the logs or a value not finite or beyond ``MAX_LENGTH``."""
    if payload_com is None:
        return [None] * count
    values = np.asarray(payload_com, dtype=float)
    if values.ndim == 1:
        if values.size != 3 * count:
            raise InputError(f"--payload-com has {values.size} value(s) for {count} log(s): give "
                             "three (x y z of the added payload's centre of mass in m, platform "
                             "frame, from its centre) per log, in the order of the logs")
        values = values.reshape(count, 3)
    if values.shape != (count, 3):
        raise InputError(f"payload centres of mass must be {count} x 3 values [m], got shape "
                         f"{values.shape}")
    if not np.all(np.isfinite(values) & (np.abs(values) <= MAX_LENGTH)):
        raise InputError(f"--payload-com values must be finite and at most {MAX_LENGTH:g} m, got "
                         f"{values.ravel().tolist()}")
    return [v for v in values]


def point_mass_pi(mass: float, com) -> np.ndarray:
    """pi [10] (:data:`.payload_inertia.PI_NAMES`) of a point mass [kg] at com [3] (m, from o)."""
    from .payload_inertia import pi_from_body

    return np.asarray(pi_from_body(float(mass), np.asarray(com, dtype=float), np.zeros((3, 3))),
                      dtype=float)


@jax.jit
def _chunk_forces(robot, positions, velocities, accelerations, pi, mask):
    """Known forces [C, 6] of a payload pi [10] and bad [C] of one chunk ([C, 6] arrays)."""
    from .payload_inertia import payload_regressor_from_joints
    from .regressor import chunk_regressor

    eq = chunk_regressor(robot, positions, velocities, accelerations, jnp.zeros_like(positions),
                         mask)
    yp = jax.vmap(payload_regressor_from_joints, (None, 0, 0, 0))(robot, eq.joints, velocities,
                                                                   accelerations)
    return jnp.einsum("cjp,p->cj", yp, pi), eq.bad


def known_payload_forces(robot, positions, velocities, accelerations, mass: float, com, *,
                         chunk_size: int, index=None, source: str = "log") -> np.ndarray:
    """Actuator forces [N, 6] (N) of a point mass ``mass`` [kg] at ``com`` [3] (m, platform
    frame, from o) along filtered joint states ([N, 6] arrays: m, m/s, m/s^2), chunk by chunk.
    Raises :class:`WorkspaceError` naming the raw sample (``index`` [N]) whose forward kinematics
    fails."""
    n = int(np.shape(positions)[0])
    out = np.empty((n, 6))
    if mass == 0:
        return np.zeros((n, 6))
    pi = jnp.asarray(point_mass_pi(mass, com), robot.dtype)
    for start, stop, chunk in host_chunks((positions, velocities, accelerations), chunk_size,
                                          robot.dtype):
        mask = np.arange(chunk_size) < stop - start
        forces, bad = _chunk_forces(robot, *chunk, pi, mask)
        bad = np.asarray(bad)
        if bad.any():
            from ttrs_jax.errors import WorkspaceError

            i = start + int(np.argmax(bad))
            raise WorkspaceError(f"{source}: sample {i if index is None else index[i]}: forward "
                                 "kinematics did not converge or the configuration is invalid")
        out[start:stop] = np.asarray(forces, dtype=float)[: stop - start]
    return out
