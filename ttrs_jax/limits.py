"""Sane-range limits of the boundary: sizes the machine can hold, values no robot reaches.

Checked before any work, so a typo (``--rate 1e12``, a mass of 1e300 kg) is a one-line
:class:`~ttrs_jax.errors.InputError` instead of a memory traceback or NaN forces.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

MAX_POSITION = 1e3
"""Largest |X|, |Y|, |Z| [m] and |psi|, |theta|, |phi| [rad] accepted in a trajectory."""
MAX_SPEED = 1e4
"""Largest |first time derivative| of a pose or joint coordinate [m/s or rad/s]."""
MAX_ACCELERATION = 1e8
"""Largest |second time derivative| of a pose or joint coordinate [m/s^2 or rad/s^2]."""
MAX_FORCE = 1e9
"""Largest |actuator force| [N] accepted in a log."""
MAX_MASS = 1e6
"""Largest mass [kg] in a robot file."""
MAX_LENGTH = 1e3
"""Largest length [m] in a robot file's geometry."""
MAX_GRAVITY = 1e3
"""Largest |g| [m/s^2] in a robot file."""
MAX_FRICTION = 1e7
"""Largest Coulomb friction [N] or viscous coefficient [N s/m] in a robot file."""
MAX_GRID_VARIANTS = 1_000_000
"""Most robot variants a ``ttrs sweep`` grid file may define (its keys' value counts multiplied)."""


def available_memory() -> int:
    """Bytes of memory available to a new computation (MemAvailable on Linux, else the physical
    memory; 8 GiB when neither is known)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os

        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def format_bytes(n: float) -> str:
    """``n`` bytes in words (e.g. '34.3 TiB')."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    raise AssertionError  # unreachable


def check_size(what: str, count: float, bytes_each: float, *, max_count: float | None = None,
               unit: str = "samples", share: float = 0.5) -> None:
    """Raise :class:`InputError` when ``what`` (e.g. '--rate 1e12') needs more than ``max_count``
    ``unit`` or more memory (``count * bytes_each``) than ``share`` of :func:`available_memory`.
    The message states the size in ``unit`` and bytes."""
    need = float(count) * float(bytes_each)
    if max_count is not None and count > max_count:
        raise InputError(f"{what}: {count:,.0f} {unit} (about {format_bytes(need)}), more than the "
                         f"limit of {max_count:,.0f} {unit}")
    avail = available_memory()
    if need > share * avail:
        raise InputError(f"{what}: {count:,.0f} {unit} need about {format_bytes(need)} of memory, "
                         f"more than this machine can give ({format_bytes(avail)} available)")


def first_beyond(values: np.ndarray, limit: float):
    """Index (row, column) of the first entry of a 2-D array with |value| > ``limit`` or not
    finite, else None."""
    with np.errstate(invalid="ignore"):
        bad = np.argwhere(~(np.abs(values) <= limit))
    return None if bad.size == 0 else (int(bad[0][0]), int(bad[0][1]))
