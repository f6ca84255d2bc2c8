"""Shared vocabulary of the boundary: column names, range checks and the CLI's robot option.

Import-light on purpose (NumPy only): the CLI plugins register their options from here without
importing JAX.
"""

from __future__ import annotations

import argparse

import numpy as np

from .errors import InputError

POSE_COLUMNS = ("X", "Y", "Z", "psi", "theta", "phi")
"""Platform pose: centre o [m] and Z-Y-X Euler angles [rad]."""
POSE_DOT_COLUMNS = tuple("d" + c for c in POSE_COLUMNS)
POSE_DDOT_COLUMNS = tuple("dd" + c for c in POSE_COLUMNS)
JOINT_COLUMNS = tuple(f"q{j}" for j in range(1, 7))
"""Actuated joints q1..q6 [m]."""
PASSIVE_COLUMNS = tuple(f"u{j}" for j in range(1, 4))
"""Passive rod angles u1..u3 [rad]."""
FORCE_COLUMNS = tuple(f"Q{j}" for j in range(1, 7))
"""Actuator forces Q1..Q6 [N]."""


FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".eps", ".ps", ".jpg", ".jpeg", ".tif", ".tiff",
                   ".webp")
"""The ``--plot`` file types (matplotlib's writers, with Pillow for the raster ones)."""


def check_figure_path(path) -> None:
    """Raise :class:`InputError` (before any work) unless ``path`` ends in a
    :data:`FIGURE_SUFFIXES` suffix (matplotlib picks the format from it)."""
    from pathlib import Path

    if Path(path).suffix.lower() not in FIGURE_SUFFIXES:
        raise InputError(f"{path}: a figure must end in {', '.join(FIGURE_SUFFIXES)} "
                         f"(the format is taken from it)")


def check_range(name: str, value, low: float, high: float = np.inf, *, above: bool = False):
    """``value`` (a number or a sequence) unchanged if every entry is finite and in [low, high]
    (``above``: low excluded), else :class:`InputError` naming ``name``."""
    v = np.asarray(value, dtype=float)
    if np.all(np.isfinite(v)) and np.all(v > low if above else v >= low) and np.all(v <= high):
        return value
    if np.isfinite(high):
        bound = f"in {'(' if above else '['}{low:g}, {high:g}]"
    else:
        bound = f"{'>' if above else '>='} {low:g}"
    shown = v.tolist() if v.ndim else value
    raise InputError(f"{name} must be finite and {bound}, got {shown}")


def check_actuators(actuators, values, name: str):
    """(actuators as a tuple of ints, ``values`` as a float array or None): ``actuators`` distinct
    numbers 1..6 and ``values`` (e.g. weights or force limits) None or one finite value > 0 per
    actuator, else :class:`InputError` naming ``name``."""
    actuators = tuple(int(j) for j in actuators)
    if not actuators or any(j < 1 or j > 6 for j in actuators) or len(set(actuators)) != len(actuators):
        raise InputError(f"actuators must be distinct numbers 1..6, got {list(actuators)}")
    if values is None:
        return actuators, None
    values = np.asarray(values, dtype=float).reshape(-1)
    if values.size != len(actuators):
        raise InputError(f"{name}: {values.size} value(s) for {len(actuators)} actuator(s)")
    return actuators, check_range(name, values, 0.0, above=True)


def add_robot_option(parser: argparse.ArgumentParser, *, required: bool = False) -> None:
    """Add ``--robot FILE`` (TOML) to a subcommand's parser; optional unless ``required``."""
    if required:
        parser.add_argument("--robot", required=True, help="robot file (TOML) with the known geometry")
    else:
        parser.add_argument("--robot", help="robot file (TOML); default: the paper's robot")


def robot_from_args(args):
    """The :class:`ttrs_jax.Robot` named by ``args.robot``, or the paper's robot when it is None."""
    from .robot import load_robot, paper_robot

    return load_robot(args.robot) if args.robot else paper_robot()
