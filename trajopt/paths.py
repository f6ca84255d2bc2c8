"""Geometric paths pose(s), s in [0, 1]: the paper's helix and a smooth spline through waypoints.

A path is a pytree (its numbers are array leaves) that is called on a scalar path parameter s and
returns the pose [6] (X, Y, Z [m], psi, theta, phi [rad]). The derivatives pose'(s) and pose''(s)
that the time scaling needs come from forward-mode AD (:func:`path_derivatives`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.checks import POSE_COLUMNS
from ttrs_jax.errors import InputError
from ttrs_jax.io import read_csv_columns


@dataclasses.dataclass(frozen=True)
class HelixPath:
    """The geometric path of the paper's helical translation (Section 4), one turn.

    With lambda = 2 pi turns s: X = radius cos(lambda), Y = radius sin(lambda),
    Z = height + rise s [m], angles 0. Defaults: the paper's radius 0.15 m, Z from 0.5 m rising
    0.1 m in one turn, so that ``HelixPath()(paper_lambda(t) / (2 pi)) == paper_helix(t)``.
    """

    radius: jax.Array = 0.15
    height: jax.Array = 0.5
    rise: jax.Array = 0.1
    turns: jax.Array = 1.0

    def __call__(self, s) -> jax.Array:
        lam = 2 * jnp.pi * self.turns * s
        zero = jnp.zeros_like(lam)
        return jnp.stack([self.radius * jnp.cos(lam), self.radius * jnp.sin(lam),
                          self.height + self.rise * s, zero, zero, zero])


@dataclasses.dataclass(frozen=True)
class SplinePath:
    """A C2 piecewise-cubic pose(s) through waypoints at s = breakpoints (uniform in [0, 1]).

    breakpoints: [n] increasing, 0 .. 1. coefficients: [4, n - 1, 6], scipy ``PPoly`` layout
    (highest power first, local variable s - breakpoints[i]). Outside [0, 1] the end pieces are
    extended (never used by the optimiser).
    """

    breakpoints: jax.Array
    coefficients: jax.Array

    def __call__(self, s) -> jax.Array:
        x = self.breakpoints
        i = jnp.clip(jnp.searchsorted(x, s, side="right") - 1, 0, x.shape[0] - 2)
        ds = s - x[i]
        c = self.coefficients[:, i, :]
        return ((c[0] * ds + c[1]) * ds + c[2]) * ds + c[3]


for _cls, _fields in ((HelixPath, ["radius", "height", "rise", "turns"]),
                      (SplinePath, ["breakpoints", "coefficients"])):
    jax.tree_util.register_dataclass(_cls, data_fields=_fields, meta_fields=[])


def spline_path(waypoints) -> SplinePath:
    """Not-a-knot cubic spline through waypoints [n, 6] (n >= 2) at uniform s = i / (n - 1).

    Two waypoints give a straight line, three a parabola (scipy's not-a-knot special cases).
    """
    from scipy.interpolate import CubicSpline

    waypoints = np.asarray(waypoints, dtype=float)
    if waypoints.ndim != 2 or waypoints.shape[1] != 6 or waypoints.shape[0] < 2:
        raise InputError(f"waypoints must be [n >= 2, 6], got shape {waypoints.shape}")
    s = np.linspace(0.0, 1.0, waypoints.shape[0])
    spline = CubicSpline(s, waypoints, axis=0)
    return SplinePath(jnp.asarray(spline.x), jnp.asarray(spline.c))


def read_waypoints(path) -> SplinePath:
    """:func:`spline_path` through the waypoints of a CSV with columns X,Y,Z,psi,theta,phi."""
    cols = read_csv_columns(path, POSE_COLUMNS)
    waypoints = np.column_stack([cols[c] for c in POSE_COLUMNS])
    if waypoints.shape[0] < 2:
        raise InputError(f"{path}: a path needs at least 2 waypoints, got {waypoints.shape[0]}")
    steps = np.abs(np.diff(waypoints, axis=0)).max(axis=1)
    if np.any(steps == 0):
        i = int(np.flatnonzero(steps == 0)[0])
        raise InputError(f"{path}: waypoint on line {i + 3} repeats the one before it")
    return spline_path(waypoints)


def path_derivatives(path, s):
    """(pose, pose', pose''), each [6]: the path and its first two derivatives in s (forward AD)."""
    s = jnp.asarray(s)

    def first(x):
        return jax.jvp(path, (x,), (jnp.ones_like(x),))

    (pose, d1), (_, d2) = jax.jvp(first, (s,), (jnp.ones_like(s),))
    return pose, d1, d2
