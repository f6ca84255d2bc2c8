"""Robot description of the 3-TTRS: a JAX pytree, the paper's robot, and the TOML robot file.

Every physical number is an array leaf, so ``jax.grad`` works with respect to any of them
(geometry, masses, friction, gravity). Units are SI throughout: m, rad, kg, N, s.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .errors import RobotFileError
from .io import atomic_write_text
from .limits import MAX_FRICTION, MAX_GRAVITY, MAX_LENGTH, MAX_MASS

MAX_FORCE_CONSTANT = 1e6
"""Largest actuator force constant [N/A] in a robot file's ``[actuators]`` table."""


@dataclasses.dataclass(frozen=True)
class Robot:
    """Geometry, lumped-model masses, actuator friction and gravity of one 3-TTRS.

    Fields (shapes in brackets; chain index i = 1..3 is axis 0 of the (3,) fields):
      gravity: [] gravitational acceleration along -z [m/s^2].
      base_radius: [] R, radius of the circle on which the horizontal guides sit [m].
      rod_length: [] l, length C_i A_i of each guiding rod [m].
      platform_radius: [] r, distance from the platform centre o to each guiding point A_i [m].
      base_angles: [3] delta_i, angular positions of the chains on the base [rad].
      platform_angles: [3] delta'_i, angular positions of A_i in the platform frame [rad].
      horizontal_slider_masses: [3] m_1..m_3, sliders of the horizontal joints q_1..q_3 [kg].
      vertical_slider_masses: [3] m_4..m_6, sliders of the vertical joints q_4..q_6 [kg].
      rod_mass: [] m_b, mass of each guiding rod [kg].
      platform_mass: [] M, mass of the triangular platform plate [kg].
      payload_mass: [] m, manipulated object, a point mass at o [kg].
      coulomb_friction: [6] Coulomb friction force of actuators 1..6 [N].
      viscous_friction: [6] viscous friction coefficient of actuators 1..6 [N s/m].
      friction_smoothing_velocity: [] v_s of the smooth Coulomb model
        ``coulomb * tanh(qdot / v_s)`` that replaces ``sign(qdot)`` (default 1e-3 m/s) [m/s].
    """

    gravity: jax.Array
    base_radius: jax.Array
    rod_length: jax.Array
    platform_radius: jax.Array
    base_angles: jax.Array
    platform_angles: jax.Array
    horizontal_slider_masses: jax.Array
    vertical_slider_masses: jax.Array
    rod_mass: jax.Array
    platform_mass: jax.Array
    payload_mass: jax.Array
    coulomb_friction: jax.Array
    viscous_friction: jax.Array
    friction_smoothing_velocity: jax.Array

    def replace(self, **changes: Any) -> Robot:
        """A copy with some fields replaced (values are converted to arrays)."""
        return dataclasses.replace(self, **{k: jnp.asarray(v) for k, v in changes.items()})

    @property
    def dtype(self) -> np.dtype:
        """The dtype the robot computes in (that of its leaves, e.g. float64 or float32; also
        under ``jit``)."""
        leaf = self.rod_length
        return np.dtype(leaf.dtype if hasattr(leaf, "dtype") else jnp.result_type(leaf))

    def astype(self, dtype: Any) -> Robot:
        """A copy with every leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)


jax.tree_util.register_dataclass(
    Robot, data_fields=[f.name for f in dataclasses.fields(Robot)], meta_fields=[]
)

_DEFAULT_SMOOTHING_VELOCITY = 1e-3


def make_robot(
    *,
    gravity: float = 9.81,
    base_radius: float,
    rod_length: float,
    platform_radius: float,
    base_angles_deg=(0.0, 120.0, 240.0),
    platform_angles_deg=(0.0, 120.0, 240.0),
    horizontal_slider_masses=(0.0, 0.0, 0.0),
    vertical_slider_masses=(0.0, 0.0, 0.0),
    rod_mass: float = 0.0,
    platform_mass: float = 0.0,
    payload_mass: float = 0.0,
    coulomb_friction=(0.0,) * 6,
    viscous_friction=(0.0,) * 6,
    friction_smoothing_velocity: float = _DEFAULT_SMOOTHING_VELOCITY,
) -> Robot:
    """Build a :class:`Robot` from plain numbers; angles in degrees, everything else SI.

    Leaves get JAX's default float dtype (float32 unless x64 is enabled by the caller).
    """

    def arr(x):
        return jnp.asarray(np.asarray(x, dtype=float).tolist())

    return Robot(
        gravity=arr(gravity),
        base_radius=arr(base_radius),
        rod_length=arr(rod_length),
        platform_radius=arr(platform_radius),
        base_angles=arr(np.deg2rad(np.asarray(base_angles_deg, dtype=float))),
        platform_angles=arr(np.deg2rad(np.asarray(platform_angles_deg, dtype=float))),
        horizontal_slider_masses=arr(horizontal_slider_masses),
        vertical_slider_masses=arr(vertical_slider_masses),
        rod_mass=arr(rod_mass),
        platform_mass=arr(platform_mass),
        payload_mass=arr(payload_mass),
        coulomb_friction=arr(coulomb_friction),
        viscous_friction=arr(viscous_friction),
        friction_smoothing_velocity=arr(friction_smoothing_velocity),
    )


def paper_robot() -> Robot:
    """The robot of the paper's Section 4: R = 0.15 m, l = 0.3 m, r = 0.10 m,
    delta = delta' = (0, 120, 240) deg, m_1..m_6 = 0.5 kg, m_b = 0.2 kg, M = 1 kg, m = 1 kg,
    g = 9.81 m/s^2 (the paper does not state g), no friction."""
    return make_robot(
        gravity=9.81,
        base_radius=0.15,
        rod_length=0.30,
        platform_radius=0.10,
        horizontal_slider_masses=(0.5, 0.5, 0.5),
        vertical_slider_masses=(0.5, 0.5, 0.5),
        rod_mass=0.2,
        platform_mass=1.0,
        payload_mass=1.0,
    )


# --- TOML robot file -------------------------------------------------------------------------
# (table or None for top level, key) -> (field name, expected length or None for a scalar,
#  kind) where kind is "mass" (finite, >= 0), "positive", "angle" or "any" (finite).
_SCHEMA: dict[tuple[str | None, str], tuple[str, int | None, str]] = {
    (None, "g"): ("gravity", None, "any"),
    ("geometry", "base_radius"): ("base_radius", None, "positive"),
    ("geometry", "rod_length"): ("rod_length", None, "positive"),
    ("geometry", "platform_radius"): ("platform_radius", None, "positive"),
    ("geometry", "base_angles_deg"): ("base_angles_deg", 3, "any"),
    ("geometry", "platform_angles_deg"): ("platform_angles_deg", 3, "any"),
    ("masses", "horizontal_sliders"): ("horizontal_slider_masses", 3, "mass"),
    ("masses", "vertical_sliders"): ("vertical_slider_masses", 3, "mass"),
    ("masses", "rod"): ("rod_mass", None, "mass"),
    ("masses", "platform"): ("platform_mass", None, "mass"),
    ("masses", "payload"): ("payload_mass", None, "mass"),
    ("friction", "coulomb"): ("coulomb_friction", 6, "mass"),
    ("friction", "viscous"): ("viscous_friction", 6, "mass"),
}
_SANE_LIMITS = {  # key -> (largest |value|, unit), see ttrs_jax.limits
    "g": (MAX_GRAVITY, "m/s^2"),
    **{f"geometry.{k}": (MAX_LENGTH, "m") for k in ("base_radius", "rod_length", "platform_radius")},
    **{f"geometry.{k}": (1e6, "deg") for k in ("base_angles_deg", "platform_angles_deg")},
    **{f"masses.{k}": (MAX_MASS, "kg")
       for k in ("horizontal_sliders", "vertical_sliders", "rod", "platform", "payload")},
    "friction.coulomb": (MAX_FRICTION, "N"),
    "friction.viscous": (MAX_FRICTION, "N s/m"),
    "actuators.torque_constants": (MAX_FORCE_CONSTANT, "N/A"),
}
# [actuators]: not part of the Robot pytree (no dynamics uses them), read by load_torque_constants
_ACTUATOR_SCHEMA: dict[str, tuple[int, str]] = {"torque_constants": (6, "positive")}


def _short(v: Any) -> str:
    """``repr(v)``, cut to 60 characters (a huge integer or string stays one readable line)."""
    if isinstance(v, int) and abs(v) >= 10**40:
        return f"an integer of about {int(v.bit_length() * 0.30103) + 1} digits"
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


_REQUIRED_TABLES = ("geometry", "masses")
_OPTIONAL_TABLES = ("friction", "actuators", "identification")


def _load_toml(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            text = f.read().removeprefix(b"\xef\xbb\xbf")  # a UTF-8 BOM, as the CSV readers take it
        return tomllib.loads(text.decode("utf-8"))
    except FileNotFoundError:
        raise RobotFileError(f"{path}: no such robot file") from None
    except IsADirectoryError:
        raise RobotFileError(f"{path}: is a folder, expected a robot file (TOML)") from None
    except UnicodeDecodeError:
        raise RobotFileError(f"{path}: not a text TOML file (not UTF-8: binary or another "
                             "encoding)") from None
    except tomllib.TOMLDecodeError as e:
        raise RobotFileError(f"{path}: not valid TOML ({' '.join(str(e).split())})") from None
    except (OSError, RecursionError, ValueError) as e:  # unreadable; too deep; > 4300 digits
        raise RobotFileError(f"{path}: cannot read the robot file ({type(e).__name__}: "
                             f"{' '.join(str(e).split())[:200]})") from None


def _check_value(path: Path, name: str, value: Any, length: int | None, kind: str):
    """Validate one robot-file value; return it as a float or a tuple of floats."""
    values = value if length is not None else [value]
    if length is not None and (not isinstance(value, list) or len(value) != length):
        raise RobotFileError(f"{path}: {name} must be a list of {length} numbers, got {_short(value)}")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise RobotFileError(f"{path}: {name} must be numeric, got {_short(v)}")
        try:
            v = float(v)
        except OverflowError:  # an integer beyond the float range
            raise RobotFileError(f"{path}: {name} is too large for a number ({_short(v)})") from None
        if not math.isfinite(v):
            raise RobotFileError(f"{path}: {name} must be finite, got {v!r}")
        if kind == "mass" and v < 0:
            raise RobotFileError(f"{path}: {name} must be >= 0, got {v!r}")
        if kind == "positive" and v <= 0:
            raise RobotFileError(f"{path}: {name} must be > 0, got {v!r}")
        limit, unit = _SANE_LIMITS[name.split(".")[0] if name == "g" else name]
        if abs(v) > limit:
            raise RobotFileError(f"{path}: {name} = {v:g} is beyond {limit:g} {unit}, more than "
                                 "any robot of this kind (units: m, kg, N, s)")
        out.append(v)
    return tuple(out) if length is not None else out[0]


MIN_PLATFORM_AREA = 1e-3
"""Smallest area of the platform points' triangle, as a share of the equilateral one's."""


def _check_platform_triangle(path: Path, angles_deg) -> None:
    """The platform points must span a triangle: with two of them (nearly) on one another the
    payload's barycentric weights and the closure rows of that side are undefined."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=float))
    x, y = np.cos(a), np.sin(a)
    area = 0.5 * abs((x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0]))
    share = area / (3.0 * np.sqrt(3.0) / 4.0)
    if share < MIN_PLATFORM_AREA:
        raise RobotFileError(
            f"{path}: geometry.platform_angles_deg = {_short(list(angles_deg))} puts two platform "
            f"points (nearly) on one another: their triangle has {share:.2g} of the equilateral "
            f"one's area, at least {MIN_PLATFORM_AREA:g} needed")


def _parse(path: Path) -> tuple[dict, tuple[float, ...] | None]:
    """Validate a robot file: (keyword arguments of :func:`make_robot`, the ``[actuators]``
    torque constants or None when absent)."""
    data = _load_toml(path)
    for key, value in data.items():
        if isinstance(value, dict):
            if key not in _REQUIRED_TABLES + _OPTIONAL_TABLES:
                raise RobotFileError(f"{path}: unknown table [{key}]")
        elif (None, key) not in _SCHEMA:
            raise RobotFileError(f"{path}: unknown key {key!r}")
    for table in _REQUIRED_TABLES + ("friction",):
        if table in data:
            for key in data[table]:
                if (table, key) not in _SCHEMA:
                    raise RobotFileError(f"{path}: unknown key {table}.{key}")
    for key in data.get("actuators", {}):
        if key not in _ACTUATOR_SCHEMA:
            raise RobotFileError(f"{path}: unknown key actuators.{key} (the [actuators] table has "
                                 "torque_constants = [k1, ..., k6] in N/A)")
    kwargs = {}
    for (table, key), (field, length, kind) in _SCHEMA.items():
        name = key if table is None else f"{table}.{key}"
        if table is None:
            present, value = key in data, data.get(key)
        else:
            present = table in data and key in data[table]
            value = data.get(table, {}).get(key)
        if not present:
            if table == "friction":
                continue
            raise RobotFileError(f"{path}: missing key {name}")
        kwargs[field] = _check_value(path, name, value, length, kind)
    _check_platform_triangle(path, kwargs["platform_angles_deg"])
    constants = None
    if "torque_constants" in data.get("actuators", {}):
        length, kind = _ACTUATOR_SCHEMA["torque_constants"]
        constants = _check_value(path, "actuators.torque_constants",
                                 data["actuators"]["torque_constants"], length, kind)
    return kwargs, constants


def load_robot(path: str | os.PathLike) -> Robot:
    """Load a robot file (TOML; schema in the README and ``paper_robot.toml``).

    Unknown keys, missing keys, non-numeric, non-finite or negative masses raise
    :class:`RobotFileError` with a message naming the key. ``[friction]`` is optional (zero
    friction when absent); an ``[identification]`` table is allowed and ignored; an optional
    ``[actuators]`` table (``torque_constants``, see :func:`load_torque_constants`) is checked
    here and read by :func:`load_torque_constants`.
    """
    return make_robot(**_parse(Path(path))[0])


def load_torque_constants(path: str | os.PathLike) -> np.ndarray | None:
    """The ``[actuators] torque_constants = [k1, ..., k6]`` of a robot file: the force constants
    [6] (N/A) of actuators 1..6 (Q_j = k_j i_j with the motor current i_j in A), or None when the
    file has none. The whole file is checked as :func:`load_robot` checks it; the constants must
    be six finite numbers > 0 (else :class:`RobotFileError` naming the key)."""
    constants = _parse(Path(path))[1]
    return None if constants is None else np.asarray(constants, dtype=float)


def torque_constants_table(constants) -> str:
    """The ``[actuators]`` table text for force constants [6] (N/A) (for ``save_robot``'s
    ``extra_tables``; read back by :func:`load_torque_constants`)."""
    return f"[actuators]\ntorque_constants = {_toml_value(constants)}\n"


def _toml_value(x) -> str:
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return repr(float(x))
    return "[" + ", ".join(repr(float(v)) for v in x.ravel()) + "]"


def robot_to_toml(robot: Robot, extra_tables: str = "") -> str:
    """The robot file text for ``robot`` (inverse of :func:`load_robot`); ``extra_tables`` is
    appended verbatim (e.g. an ``[identification]`` table)."""
    deg = np.rad2deg
    text = (
        f"g = {_toml_value(robot.gravity)}\n\n"
        "[geometry]\n"
        f"base_radius = {_toml_value(robot.base_radius)}\n"
        f"rod_length = {_toml_value(robot.rod_length)}\n"
        f"platform_radius = {_toml_value(robot.platform_radius)}\n"
        f"base_angles_deg = {_toml_value(deg(np.asarray(robot.base_angles)))}\n"
        f"platform_angles_deg = {_toml_value(deg(np.asarray(robot.platform_angles)))}\n\n"
        "[masses]\n"
        f"horizontal_sliders = {_toml_value(robot.horizontal_slider_masses)}\n"
        f"vertical_sliders = {_toml_value(robot.vertical_slider_masses)}\n"
        f"rod = {_toml_value(robot.rod_mass)}\n"
        f"platform = {_toml_value(robot.platform_mass)}\n"
        f"payload = {_toml_value(robot.payload_mass)}\n\n"
        "[friction]\n"
        f"coulomb = {_toml_value(robot.coulomb_friction)}\n"
        f"viscous = {_toml_value(robot.viscous_friction)}\n"
    )
    return text + ("\n" + extra_tables if extra_tables else "")


def save_robot(robot: Robot, path: str | os.PathLike, extra_tables: str = "") -> None:
    """Write ``robot`` as a robot file (atomically)."""
    atomic_write_text(path, robot_to_toml(robot, extra_tables))
