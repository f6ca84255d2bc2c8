"""The ``ttrs`` command's persistent compilation cache, and padded lengths that let it hit.

The CLI (never ``import ttrs_jax``) turns on JAX's persistent compilation cache in a per-user
folder, so that the second and later runs of a command load their XLA executables instead of
compiling them. JAX keys every entry on the program (so a changed ``ttrs_jax`` writes new entries),
the jaxlib version, the backend and devices, the compile options and the XLA flags: a cache written
by another version or with other flags is never loaded, only left to age out.

Folder: ``$TTRS_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/ttrs_jax``, else the platform's user
cache folder (``~/.cache/ttrs_jax`` on Linux, ``~/Library/Caches/ttrs_jax`` on macOS,
``%LOCALAPPDATA%\\ttrs_jax`` on Windows). Off with ``ttrs --no-cache`` or ``TTRS_NO_CACHE=1``.
The hottest programs (:func:`exported_program`) are also kept as serialized ``jax.export``
programs in the ``exported`` subfolder, so that a warm run skips their tracing and lowering too.
Standard library only at import.
"""

from __future__ import annotations

import functools
import os
import sys
import threading
from collections.abc import Callable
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
    use_exported_programs(folder / "exported")
    return folder


_EXPORT_FOLDER: list[Path | None] = [None]


def use_exported_programs(folder: Path | None) -> None:
    """Keep :func:`exported_program` programs in ``folder`` (None: off, the default; the ``ttrs``
    command turns it on with the compilation cache). Created on the first write."""
    _EXPORT_FOLDER[0] = None if folder is None else Path(folder)


def exported_program(fn: Callable) -> Callable:
    """``fn`` (a ``jax.jit`` function of arrays and pytrees of arrays, no static arguments) run,
    while :func:`use_exported_programs` has a folder, from a serialized ``jax.export`` program:
    written on the first call with new argument shapes, loaded on later runs, which then skip
    tracing and lowering ``fn`` (its XLA executable still comes from the compilation cache).

    A program's file is keyed on fn's module and name, the arguments' tree, shapes and dtypes, the
    backend and device count, the jax and jaxlib versions and a digest of the sources of ttrs_jax,
    identification and trajopt: any change of code or versions writes a new file, and a stale one
    is never loaded. Without a folder, or where exporting or loading fails, it is ``fn`` itself.
    One thread at a time makes the first call for new shapes (it loads or compiles the program):
    a thread that prepares a program ahead (``ttrs identify`` does while it reads the log) is
    waited for, not duplicated.
    """
    programs: dict = {}
    first_calls = threading.RLock()  # reentrant: a program may call another

    @functools.wraps(fn)
    def run(*args):
        import jax

        folder = _EXPORT_FOLDER[0]
        leaves, treedef = jax.tree_util.tree_flatten(args)
        try:  # arrays: their shapes and dtypes (and the x64 flag) name the program, cheaply
            key = (folder, treedef, jax.config.jax_enable_x64,
                   tuple((x.shape, x.dtype) for x in leaves))
        except AttributeError:  # a Python number: jax's own types
            key = (folder, treedef, jax.config.jax_enable_x64,
                   tuple((jax.numpy.shape(x), jax.numpy.result_type(x)) for x in leaves))
        call = programs.get(key)
        if call is None:
            with first_calls:
                call = programs.get(key)
                if call is None:
                    call = _program(fn, folder, treedef, leaves)
                    out = call(*leaves)  # the first call: tracing or loading, and compiling
                    programs[key] = call
                    return out
        return call(*leaves)

    return run


def _program(fn, folder: Path | None, treedef, leaves) -> Callable:
    """fn as a function of the flat arguments: its exported program (:func:`_load_or_export`) when
    there is a folder and that works, else fn itself."""
    import jax

    if folder is not None:
        specs = tuple(jax.ShapeDtypeStruct(jax.numpy.shape(x), jax.numpy.result_type(x))
                      for x in leaves)
        call = _load_or_export(fn, folder, treedef, specs)
        if call is not None:
            return call
    return lambda *flat: fn(*jax.tree_util.tree_unflatten(treedef, flat))


def _load_or_export(fn, folder: Path, treedef, specs):
    """The jitted ``call`` of fn's exported program for these flat argument specs (loaded from
    ``folder``, else exported and written atomically), or None where that fails."""
    import hashlib

    import jax
    import jaxlib

    described = repr((fn.__module__, fn.__qualname__, str(treedef),
                      [(s.shape, str(s.dtype)) for s in specs], jax.default_backend(),
                      jax.device_count(), jax.__version__, jaxlib.__version__, _source_digest()))
    path = folder / f"{fn.__name__}-{hashlib.sha256(described.encode()).hexdigest()[:32]}.jaxexport"
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 - missing, unreadable or corrupt: export it (again)
        exported = None
    if exported is None:
        def flat(*leaves):
            return fn(*jax.tree_util.tree_unflatten(treedef, leaves))

        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            data = exported.serialize()
        except Exception:  # noqa: BLE001 - not exportable here (or no flatbuffers): run fn
            return None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            part = path.with_name(f"{path.name}.{os.getpid()}.part")
            part.write_bytes(data)
            os.replace(part, path)
        except OSError:  # a read-only cache: use the program without keeping it
            pass
    return jax.jit(exported.call)


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """sha256 of the Python sources of ttrs_jax, identification and trajopt (file names and
    contents, in sorted order)."""
    import hashlib
    import importlib.util

    digest = hashlib.sha256()
    for package in ("ttrs_jax", "identification", "trajopt"):
        spec = importlib.util.find_spec(package)
        for root in (spec.submodule_search_locations or []) if spec else []:
            for path in sorted(Path(root).rglob("*.py")):
                digest.update(str(path.relative_to(root)).encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()


def padded_length(n: int, minimum: int = 256) -> int:
    """The smallest length >= ``n`` of the form m * 2^k with 8 <= m < 16 (and >= ``minimum``).

    Programs compiled for padded lengths are reused for every ``n`` that pads to the same length
    (at most 12.5 % longer than ``n``), so a new sample count seldom compiles again.
    """
    if n <= minimum:
        return minimum
    k = max(n.bit_length() - 4, 0)
    return -(-n // (1 << k)) * (1 << k)
