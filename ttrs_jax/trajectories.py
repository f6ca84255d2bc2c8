"""Trajectories: the paper's helix (Section 4) and derivatives of any parametric trajectory."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

HELIX_DURATION = 1.5 * jnp.pi
"""Duration of the paper's helix, 3 pi / 2 s."""


def paper_lambda(t) -> jax.Array:
    """The paper's motion profile lambda(t) [rad] on t in [0, 3 pi / 2] s (Section 4).

    Accelerate (2 t^2 / pi), cruise at 2 rad/s, decelerate; lambda goes from 0 to 2 pi with zero
    speed at both ends. Outside [0, 3 pi / 2] it is held at its end values.
    """
    # Hold the end values outside the interval; jnp.where (not jnp.clip, whose derivative is 1/2
    # at the bounds) keeps the exact one-sided derivatives at t = 0 and t = 3 pi / 2.
    t = jnp.where(t < 0.0, 0.0, jnp.where(t > HELIX_DURATION, HELIX_DURATION, t))
    half_pi = jnp.pi / 2
    accelerate = 2.0 / jnp.pi * t**2
    cruise = 2.0 * (t - half_pi) + half_pi
    decelerate = -2.0 * (t - jnp.pi) ** 2 / jnp.pi + 2.0 * (t - jnp.pi) + 3.0 * half_pi
    return jnp.where(t < half_pi, accelerate, jnp.where(t < jnp.pi, cruise, decelerate))


def paper_helix(t) -> jax.Array:
    """Pose [6] of the paper's helical translation at time t [s] (Section 4).

    X = 0.15 cos(lambda), Y = 0.15 sin(lambda), Z = 0.5 + 0.1 lambda / (2 pi) [m], angles 0.
    """
    lam = paper_lambda(t)
    zero = jnp.zeros_like(lam)
    return jnp.stack(
        [0.15 * jnp.cos(lam), 0.15 * jnp.sin(lam), 0.5 + 0.1 * lam / (2 * jnp.pi), zero, zero, zero]
    )


def trajectory_derivatives(trajectory: Callable, t, *args):
    """(pose, pose_dot, pose_ddot), each [6], of ``trajectory(t, *args)`` at t, by forward-mode AD.

    Any JAX function of a scalar time works (e.g. :func:`paper_helix`); vmap over t for samples.
    """
    t = jnp.asarray(t)

    def velocity(tt):
        return jax.jvp(lambda s: trajectory(s, *args), (tt,), (jnp.ones_like(tt),))

    (pose, pose_dot), (_, pose_ddot) = jax.jvp(velocity, (t,), (jnp.ones_like(t),))
    return pose, pose_dot, pose_ddot


def sample_trajectory(trajectory: Callable, times, *args):
    """(poses, pose_dots, pose_ddots), each [N, 6], of ``trajectory`` at times [N]."""
    return jax.vmap(lambda t: trajectory_derivatives(trajectory, t, *args))(jnp.asarray(times))
