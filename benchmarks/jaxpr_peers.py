# ruff: noqa: B023, E501  (benchmark scripts: lambdas timed at once; long table lines)
"""Peers generated from the *same equations*: the jaxpr of ttrs_jax's closed-form inverse dynamics
(:func:`ttrs_jax.fast_dynamics.inverse_dynamics_soa`, one sample, robot constants folded) is
re-evaluated primitive by primitive with another backend:

- ``numpy``: every primitive becomes one vectorised NumPy operation on [N] arrays (the
  "vectorised NumPy" peer);
- ``casadi``: every primitive becomes a CasADi SX operation on scalars (the CasADi peer, then
  generated to C by ``casadi_peer.py``).

The translator is the library's (:func:`ttrs_jax.export.evaluate_jaxpr`, the one ``ttrs export c``
uses): robot-only subexpressions (cos of the base angles, payload weights, ...) are evaluated once
with JAX itself, so both peers compute exactly the model's per-sample arithmetic.
"""

from __future__ import annotations

import jax
import numpy as np

from ttrs_jax import fast_dynamics
from ttrs_jax.export import CasadiBackend, NumpyBackend, evaluate_jaxpr
from ttrs_jax.fast_dynamics import inverse_dynamics_soa


def single_sample_jaxpr(robot):
    """Closed jaxpr of one sample's forces: 18 scalars (pose, pose_dot, pose_ddot) -> 6 forces.

    Two tricks aimed at XLA's CPU backend are traced without: the Euler-angle sines and cosines
    are plain ``sin`` / ``cos`` (each peer uses its own: libm in NumPy and in the generated C, not
    the polynomial ``ttrs_jax.trig.sincos_each``), and stored values are not packed two per complex
    number (``fast_dynamics.materialize_pairs``).
    """

    def forces(*x):
        return tuple(inverse_dynamics_soa(robot, x[0:6], x[6:12], x[12:18]).actuator_forces)

    patched = {"sincos_each": lambda angles: tuple((jax.numpy.sin(a), jax.numpy.cos(a)) for a in angles),
               "materialize_pairs": fast_dynamics.materialize}
    saved = {name: getattr(fast_dynamics, name) for name in patched}
    for name, value in patched.items():
        setattr(fast_dynamics, name, value)
    try:
        return jax.make_jaxpr(forces)(*([np.float64(0.0)] * 18))
    finally:
        for name, value in saved.items():
            setattr(fast_dynamics, name, value)


def numpy_inverse_dynamics(robot):
    """f(poses, pose_dots, pose_ddots [N, 6]) -> forces [N, 6], vectorised NumPy, float64."""
    closed = single_sample_jaxpr(robot)

    def f(poses, pose_dots, pose_ddots):
        cols = [np.ascontiguousarray(a[:, k]) for a in (poses, pose_dots, pose_ddots) for k in range(6)]
        out = evaluate_jaxpr(closed, cols, NumpyBackend())
        return np.stack(out, axis=1)

    return f


def casadi_function(robot, name="ttrs_id"):
    """casadi.Function name(x[18]) -> Q[6] in SX, x = (pose, pose_dot, pose_ddot)."""
    import casadi as ca

    closed = single_sample_jaxpr(robot)
    x = ca.SX.sym("x", 18)
    out = evaluate_jaxpr(closed, [x[k] for k in range(18)], CasadiBackend())
    return ca.Function(name, [x], [ca.vertcat(*out)], ["x"], ["Q"])
