"""Forward simulation: integrate :func:`forward_dynamics` in pose space with classical RK4."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from .dynamics import forward_dynamics
from .robot import Robot


def simulate(
    robot: Robot,
    force_fn: Callable,
    pose0,
    pose_dot0,
    dt: float,
    n_steps: int,
    t0: float = 0.0,
):
    """Integrate the lumped-model dynamics under actuator forces ``force_fn(t, pose, pose_dot)``
    -> Q [6] N, from (pose0, pose_dot0) [6] with fixed step dt [s] (classical RK4, ``lax.scan``).

    Returns (times [n_steps + 1], poses [n_steps + 1, 6], pose_dots [n_steps + 1, 6]). The
    integration is in pose coordinates, so the closure constraints hold exactly at every step.
    ``n_steps`` is static. Check the poses' validity afterwards (the dynamics do not stop at the
    workspace edge).
    """
    pose0, pose_dot0 = jnp.asarray(pose0), jnp.asarray(pose_dot0)

    def deriv(t, x):
        pose, pose_dot = x
        return pose_dot, forward_dynamics(robot, pose, pose_dot, force_fn(t, pose, pose_dot))

    def step(carry, _):
        t, x = carry
        k1 = deriv(t, x)
        k2 = deriv(t + dt / 2, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, x, k1))
        k3 = deriv(t + dt / 2, jax.tree_util.tree_map(lambda a, b: a + dt / 2 * b, x, k2))
        k4 = deriv(t + dt, jax.tree_util.tree_map(lambda a, b: a + dt * b, x, k3))
        x_next = jax.tree_util.tree_map(
            lambda a, b1, b2, b3, b4: a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4), x, k1, k2, k3, k4
        )
        return (t + dt, x_next), x_next

    t0 = jnp.asarray(t0, dtype=pose0.dtype)
    _, (poses, pose_dots) = jax.lax.scan(step, (t0, (pose0, pose_dot0)), None, length=n_steps)
    times = t0 + dt * jnp.arange(n_steps + 1, dtype=pose0.dtype)
    return (
        times,
        jnp.concatenate([pose0[None], poses]),
        jnp.concatenate([pose_dot0[None], pose_dots]),
    )
