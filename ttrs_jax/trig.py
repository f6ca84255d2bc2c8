"""Sine and cosine of one angle together, in plain arithmetic that XLA's CPU backend vectorises.

XLA:CPU lowers float64 ``jnp.sin`` / ``jnp.cos`` to scalar libm calls inside otherwise vectorised
loops: the six Euler-angle sines and cosines of a batch took 15 % of the closed-form model's time
(``benchmarks/results.md``). :func:`sincos` reduces the angle by Cody-Waite (x = j pi/2 + r,
|r| <= pi/4, pi/2 split in three parts) and evaluates fdlibm's minimax polynomials for sin and cos
on r (``k_sin.c``, ``k_cos.c``), then picks the quadrant: the same algorithm as fdlibm without
its large-argument path. Error <= 1 ulp-ish (measured max |error| 1.1e-16 against NumPy for
|x| <= 1e5 rad, ``tests/test_trig.py``). If any |x| of the array exceeds 1e5 rad (angles of a
pose are a few radians), the whole array goes through ``jnp.sin`` / ``jnp.cos`` instead (one
``lax.cond``, which :func:`sincos_each` shares among small arrays; under ``vmap`` both are
evaluated). Other dtypes use ``jnp.sin`` / ``jnp.cos`` (XLA's float32 versions are already
vectorised). Derivatives are exact by construction (custom JVP: d sin = cos dx, d cos = -sin dx).
NaN and inf give NaN, as ``jnp.sin``.
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21)
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _horner(z, coefficients):
    acc = coefficients[-1]
    for c in coefficients[-2::-1]:
        acc = c + z * acc
    return acc


_MAX_REDUCED = 1e5
"""Largest |x| [rad] the Cody-Waite reduction is used for; beyond, jnp.sin / jnp.cos."""


def _sincos_reduced(x):
    j = jnp.round(x * _TWO_OVER_PI)
    r = ((x - j * _PIO2[0]) - j * _PIO2[1]) - j * _PIO2[2]
    z = r * r
    s = r + (z * r) * _horner(z, _SIN)
    half_z = 0.5 * z
    w = 1.0 - half_z
    c = w + (((1.0 - w) - half_z) + z * z * _horner(z, _COS))
    quadrant = j - 4.0 * jnp.floor(0.25 * j)  # 0..3; s, c are NaN for NaN or inf input
    sin = jnp.where(quadrant == 0, s, jnp.where(quadrant == 1, c, jnp.where(quadrant == 2, -s, -c)))
    cos = jnp.where(quadrant == 0, c, jnp.where(quadrant == 1, -s, jnp.where(quadrant == 2, -c, s)))
    return jnp.where(x == 0, x, sin), cos  # sin(-0) = -0, as libm


GROUPED_MAX_SIZE = 4096
"""Largest array (elements) whose angles :func:`sincos_each` evaluates in one shared branch."""


def _sincos_float64(angles: tuple) -> tuple:
    """:func:`sincos_each` of float64 arrays of one shape in one ``lax.cond``."""

    def in_range(x):  # NaN, inf: NaN either way
        return (jnp.abs(x) <= _MAX_REDUCED) | ~jnp.isfinite(x)

    if angles[0].ndim:  # one reduction over all the angles (one loop)
        ok = jnp.all(in_range(jnp.stack([x.ravel() for x in angles])))
    else:  # single samples (traced per sample, as by ttrs_jax.export): scalars only
        ok = functools.reduce(operator.and_, map(in_range, angles))
    return jax.lax.cond(ok, lambda a: tuple(map(_sincos_reduced, a)),
                        lambda a: tuple((jnp.sin(x), jnp.cos(x)) for x in a), angles)


@jax.custom_jvp
def sincos_each(angles: tuple) -> tuple:
    """((sin x, cos x) for each x) of a tuple of angle arrays [rad], same shapes and dtypes.

    Float64 arrays of one shape and at most :data:`GROUPED_MAX_SIZE` elements share one range
    check and one ``lax.cond``: every conditional adds independent loops to a compiled program,
    and where more than 8 are ready at once XLA's thunk executor hands half of them to its thread
    pool, which costs more than a small program's whole run (``benchmarks/results.md``, S16-9).
    Larger arrays get one conditional each, which XLA runs concurrently.
    """
    angles = tuple(jnp.asarray(x) for x in angles)
    if not all(x.dtype == jnp.float64 for x in angles):
        return tuple((jnp.sin(x), jnp.cos(x)) for x in angles)
    if len({x.shape for x in angles}) == 1 and angles[0].size <= GROUPED_MAX_SIZE:
        return _sincos_float64(angles)
    return tuple(_sincos_float64((x,))[0] for x in angles)


@sincos_each.defjvp
def _sincos_each_jvp(primals, tangents):
    (angles,), (d_angles,) = primals, tangents
    pairs = sincos_each(angles)
    return pairs, tuple((c * dx, -s * dx) for (s, c), dx in zip(pairs, d_angles, strict=True))


def sincos(x):
    """(sin x, cos x) for an angle array x [rad], same shape and dtype (see the module docstring)."""
    return sincos_each((x,))[0]
