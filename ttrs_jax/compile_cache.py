"""The ``ttrs`` command's persistent compilation cache, and padded lengths that let it hit.

The CLI (never ``import ttrs_jax``) turns on JAX's persistent compilation cache in a per-user
folder, so that the second and later runs of a command load their XLA executables instead of
compiling them. JAX keys every entry on the program (so a changed ``ttrs_jax`` writes new entries),
the jaxlib version, the backend and devices, the compile options and the XLA flags: a cache written
by another version or with other flags is never loaded, only left to age out.

Folder: ``$TTRS_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ttrs_jax``, else the platform's user
cache folder (``~/.cache/ttrs_jax`` on Linux, ``~/Library/Caches/ttrs_jax`` on macOS,
``%LOCALAPPDATA%\\ttrs_jax`` on Windows). Off with ``ttrs --no-cache`` or ``TTRS_NO_CACHE=1``.
Standard library only at import.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

NO_CACHE_ENV = "TTRS_NO_CACHE"
"""Environment variable: any value but empty or ``0`` turns the cache off."""
CACHE_DIR_ENV = "TTRS_CACHE_DIR"
"""Environment variable: the cache folder itself (overrides the XDG / platform folder)."""


def cache_dir() -> Path:
    """The folder the ``ttrs`` command caches compiled programs in (see module doc); not created."""
    explicit = os.environ.get(CACHE_DIR_ENV)
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):  # the XDG spec: a relative value is invalid and ignored
        return Path(xdg) / "ttrs_jax"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "ttrs_jax"
    if sys.platform == "win32" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"]) / "ttrs_jax"
    return Path.home() / ".cache" / "ttrs_jax"


def cache_disabled(no_cache_flag: bool = False) -> bool:
    """True when ``--no-cache`` was given or ``TTRS_NO_CACHE`` is set to anything but '' or '0'."""
    return no_cache_flag or os.environ.get(NO_CACHE_ENV, "") not in ("", "0")


def enable_compilation_cache(no_cache_flag: bool = False) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir` (created if missing) for this
    process, caching every compiled program; returns the folder, or None when the cache is off
    (:func:`cache_disabled`) or the folder cannot be created (one ``ttrs: warning:`` line).

    Changes global JAX settings: for the ``ttrs`` command only, before its first computation.
    """
    if cache_disabled(no_cache_flag):
        return None
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        reason = e.strerror or type(e).__name__
        print(f"ttrs: warning: compilation cache off: cannot create {folder} ({reason})", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    # On CPU most programs compile in well under JAX's default 1 s threshold; cache them all.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def padded_length(n: int, minimum: int = 256) -> int:
    """The smallest length >= ``n`` of the form m * 2^k with 8 <= m < 16 (and >= ``minimum``).

    Programs compiled for padded lengths are reused for every ``n`` that pads to the same length
    (at most 12.5 % longer than ``n``), so a new sample count seldom compiles again.
    """
    if n <= minimum:
        return minimum
    k = max(n.bit_length() - 4, 0)
    return -(-n // (1 << k)) * (1 << k)
