"""Closed-form 3x3 determinant and solve.

Used instead of ``jnp.linalg`` for the many tiny systems of the model: elementwise code batches and
fuses well under ``vmap``, and it avoids LAPACK custom calls, whose batched CPU kernels were seen to
deadlock XLA's thread pool (jaxlib 0.10.2) when vmapped inside larger programs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def det3(a: jax.Array) -> jax.Array:
    """det(a) of a [3, 3] matrix (rule of Sarrus)."""
    return jnp.dot(a[0], jnp.cross(a[1], a[2]))


def solve3(a: jax.Array, b: jax.Array) -> jax.Array:
    """x [3] with a x = b for a [3, 3] matrix, by the adjugate (Cramer's rule).

    The caller guarantees a non-singular ``a`` (e.g. by a double-where on its determinant).
    """
    cof = jnp.stack([jnp.cross(a[1], a[2]), jnp.cross(a[2], a[0]), jnp.cross(a[0], a[1])])
    # cof.T is the adjugate of a: a^-1 = cof.T / det, with det = a[0] . cof[0].
    return (cof.T @ b) / jnp.dot(a[0], cof[0])
