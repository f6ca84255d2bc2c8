"""Lazy re-exports for a package ``__init__`` (PEP 562): a public name's submodule is imported
the first time the name is used, so ``import ttrs_jax`` (and the ``ttrs`` command's start-up)
does not import JAX.

Usage in a package's ``__init__.py``::

    from ttrs_jax.lazy import lazy_exports

    _EXPORTS = {
        ".robot": ("Robot", "load_robot"),       # relative to this package
        "ttrs_jax.errors": ("InputError",),     # or absolute
    }
    __getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)

``from package import name``, ``package.name`` and ``from package import *`` behave as with eager
imports. Standard library only, on purpose.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable, Mapping, Sequence


class _LazyPackage(types.ModuleType):
    """A package whose public names are resolved on first use (see :func:`lazy_exports`)."""

    def __setattr__(self, name, value):
        # Importing submodule ``p.f`` binds it as attribute ``f`` of ``p``; where ``f`` is also a
        # re-exported name of that submodule (``trajectory_metrics``), the re-export wins, as it
        # did with eager imports.
        origins = self.__dict__.get("_lazy_origins", {})
        if isinstance(value, types.ModuleType) and origins.get(name) == value.__name__:
            value = getattr(value, name)
        super().__setattr__(name, value)


def exported_from(package: types.ModuleType, name: str) -> str:
    """The module that defines the re-exported ``name`` of a :func:`lazy_exports` package
    (KeyError when the package does not re-export it)."""
    return package.__dict__["_lazy_origins"][name]


def lazy_exports(
    package: str, exports: Mapping[str, Sequence[str]]
) -> tuple[Callable[[str], object], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for package ``package`` re-exporting, for each
    ``module -> names`` entry of ``exports``, those names of that module (``".x"``: relative to
    ``package``).

    ``__getattr__`` imports a name's module on first use and caches the value in the package's
    namespace; it also imports a submodule named like the attribute (``package.io``). A name
    listed under two modules is a ``ValueError``.
    """
    origins: dict[str, str] = {}
    for module, names in exports.items():
        if isinstance(names, str):
            raise TypeError(f"{package}: names of {module} must be a tuple, got the string {names!r}")
        absolute = package + module if module.startswith(".") else module
        for name in names:
            if name in origins:
                raise ValueError(f"{package}: {name!r} exported from {origins[name]} and {absolute}")
            origins[name] = absolute
    namespace = sys.modules[package].__dict__
    namespace["_lazy_origins"] = origins

    def __getattr__(name: str):
        if name in origins:
            value = getattr(importlib.import_module(origins[name]), name)
            namespace[name] = value
            return value
        if not name.startswith("__"):
            try:
                return importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as e:
                if e.name != f"{package}.{name}":
                    raise
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(origins))

    sys.modules[package].__class__ = _LazyPackage
    return __getattr__, __dir__, sorted(origins)


def import_in_background(*modules: str) -> None:
    """Start importing ``modules`` in a daemon thread, so that a slow import (scipy.signal)
    overlaps with work that releases the GIL, such as reading a file. A later ``import`` of the
    same module waits for it (Python's per-module import lock); an import that fails here fails
    again, with its error, where the module is imported."""
    import threading

    def run():
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - reported by the caller's own import
                return

    threading.Thread(target=run, name="ttrs-import", daemon=True).start()
