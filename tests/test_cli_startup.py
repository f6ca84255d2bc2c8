"""Start-up of the ``ttrs`` command and the lazy package namespaces (ttrs_jax.lazy).

Help is printed without importing JAX, SciPy, CasADi or Matplotlib; every public name is still
reachable as before (``from ttrs_jax import X``, ``ttrs_jax.X``, ``__all__``, ``dir``).
"""

import importlib
import json
import re
import subprocess
import sys
import types

import pytest

import identification
import trajopt
import ttrs_jax
from ttrs_jax.lazy import lazy_exports

HEAVY = ("jax", "jaxlib", "scipy", "casadi", "matplotlib")
PACKAGES = (ttrs_jax, identification, trajopt)

# Run the CLI's help in a fresh interpreter and report which heavy modules it imported.
_PROBE = """
import contextlib, io, json, sys
from ttrs_jax.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main({argv!r})
    except SystemExit as e:
        code = e.code
print(json.dumps({{"code": code, "help": out.getvalue(),
                  "heavy": sorted(m for m in {heavy!r} if m in sys.modules)}}))
"""


def _help_in_fresh_process(argv):
    probe = _PROBE.format(argv=argv, heavy=HEAVY)
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "warning" not in done.stderr, done.stderr  # every plugin registered
    return json.loads(done.stdout.strip().splitlines()[-1])


def _subcommands():
    from ttrs_jax.cli import build_parser

    usage = build_parser().format_usage()  # "usage: ttrs [-h] ... {batch,identify,...} ..."
    return sorted(re.search(r"\{([a-z,_-]+)\}", usage).group(1).split(","))


def test_every_plugin_is_registered():
    names = _subcommands()
    assert {"simulate", "identify", "optimize", "batch"} <= set(names)


_OPTIMIZE = [["optimize", c, "--help"] for c in ("timing", "free", "excite")]


@pytest.mark.parametrize("argv", [["--help"], *([c, "--help"] for c in _subcommands()), *_OPTIMIZE])
def test_help_imports_neither_jax_nor_casadi(argv):
    report = _help_in_fresh_process(argv)
    assert report["code"] == 0
    assert "usage: ttrs" in report["help"]
    assert report["heavy"] == []


def test_import_of_the_packages_is_light():
    probe = "import sys, ttrs_jax, identification, trajopt; print(sorted(m for m in %r if m in sys.modules))"
    done = subprocess.run(
        [sys.executable, "-c", probe % (HEAVY,)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.replace("'", '"')) == []


@pytest.mark.parametrize("package", PACKAGES, ids=lambda p: p.__name__)
def test_every_exported_name_resolves_to_its_definition(package):
    assert package.__all__ == sorted(set(package.__all__))
    for name in package.__all__:
        value = getattr(package, name)
        origin = importlib.import_module(package._lazy_origins[name])
        assert value is getattr(origin, name), name
        assert name in dir(package)
    namespace = {}
    exec(f"from {package.__name__} import *", namespace)
    assert set(package.__all__) <= set(namespace)


def test_a_function_named_like_its_module_wins_over_the_module():
    # ``import ttrs_jax.trajectory_metrics`` binds the submodule to the package; the eager
    # ``from .trajectory_metrics import trajectory_metrics`` rebound it to the function.
    importlib.import_module("ttrs_jax.trajectory_metrics")
    importlib.import_module("identification.estimate")
    assert isinstance(ttrs_jax.trajectory_metrics, types.FunctionType)
    assert isinstance(identification.estimate, types.FunctionType)
    from ttrs_jax import trajectory_metrics

    assert trajectory_metrics is sys.modules["ttrs_jax.trajectory_metrics"].trajectory_metrics


def test_submodules_and_unknown_names():
    assert ttrs_jax.io is sys.modules["ttrs_jax.io"]
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        ttrs_jax.no_such_name  # noqa: B018
    with pytest.raises(ImportError):
        exec("from ttrs_jax import no_such_name", {})


def test_table_errors_are_caught_at_import():
    module = types.ModuleType("lazy_probe_pkg")
    sys.modules["lazy_probe_pkg"] = module
    try:
        with pytest.raises(TypeError, match="must be a tuple"):
            lazy_exports("lazy_probe_pkg", {".a": ("x"), ".b": ("y",)})
        with pytest.raises(ValueError, match="'x' exported from lazy_probe_pkg.a and lazy_probe_pkg.b"):
            lazy_exports("lazy_probe_pkg", {".a": ("x",), ".b": ("x",)})
    finally:
        del sys.modules["lazy_probe_pkg"]
