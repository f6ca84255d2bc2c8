"""Shared test trajectories and robots (plain functions, no fixtures magic)."""

import jax.numpy as jnp
import numpy as np

import ttrs_jax as tj


def wobble(t, scale=1.0):
    """A smooth pose trajectory with translation and rotation about the centre of the workspace."""
    return jnp.stack(
        [
            0.03 * scale * jnp.sin(5.0 * t),
            0.02 * scale * jnp.cos(4.0 * t + 0.3),
            0.5 + 0.03 * scale * jnp.sin(3.0 * t),
            0.15 * scale * jnp.sin(6.0 * t),
            0.12 * scale * jnp.sin(7.0 * t + 1.0),
            0.10 * scale * jnp.cos(5.0 * t),
        ]
    )


def asymmetric_robot():
    """Unequal masses per chain, a non-equilateral platform, friction."""
    return tj.make_robot(
        base_radius=0.16,
        rod_length=0.31,
        platform_radius=0.09,
        base_angles_deg=(5.0, 118.0, 243.0),
        platform_angles_deg=(0.0, 110.0, 235.0),
        horizontal_slider_masses=(0.4, 0.55, 0.6),
        vertical_slider_masses=(0.35, 0.5, 0.45),
        rod_mass=0.25,
        platform_mass=1.3,
        payload_mass=0.6,
        coulomb_friction=(1.0, 0.5, 0.7, 2.0, 1.5, 1.2),
        viscous_friction=(3.0, 2.0, 1.0, 4.0, 5.0, 6.0),
    )


def frictionless(robot):
    return robot.replace(coulomb_friction=jnp.zeros(6), viscous_friction=jnp.zeros(6))


def normal_equations(y, forces):
    """Per-actuator identification.NormalEquations of a regressor y [N, 6, P] and forces [N, 6]."""
    from identification import NormalEquations

    return NormalEquations(
        gram=np.einsum("njp,njq->jpq", y, y),
        moment=np.einsum("njp,nj->jp", y, forces),
        energy=np.einsum("nj,nj->j", forces, forces),
        count=y.shape[0],
    )


def exact_regressor(robot, joints, actuated_velocities, actuated_accelerations):
    """Y [N, 6, 21] for exact joint states (e.g. from :func:`ttrs_jax.joint_kinematics`), for the
    Cramer-Rao bound; every sample must be valid."""
    import jax

    from identification import regressor

    y, valid = jax.jit(jax.vmap(regressor, (None, 0, 0, 0)))(
        robot, joints, actuated_velocities, actuated_accelerations
    )
    assert bool(np.all(np.asarray(valid))), "exact_regressor: invalid sample(s)"
    return y
