"""Start-up of the ``ttrs`` command and the lazy package namespaces (ttrs_jax.lazy).

Help is printed without importing JAX, SciPy, CasADi or Matplotlib; every public name is still
reachable as before (``from ttrs_jax import X``, ``ttrs_jax.X``, ``__all__``, ``dir``).
"""

import importlib
import json
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

import identification
import trajopt
import ttrs_jax
from ttrs_jax.compile_cache import (
    CACHE_DIR_ENV,
    NO_CACHE_ENV,
    cache_dir,
    cache_disabled,
    enable_compilation_cache,
    exported_program,
    padded_length,
    use_exported_programs,
)
from ttrs_jax.lazy import exported_from, lazy_exports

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
        origin = importlib.import_module(exported_from(package, name))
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


# --- the compilation cache of the `ttrs` command (ttrs_jax.compile_cache) ---------------------

# Run `ttrs ARGV` in a fresh interpreter, counting JAX's persistent-cache events.
_CACHE_PROBE = """
import collections, contextlib, io, json, sys
from jax import monitoring
events = collections.Counter()
monitoring.register_event_listener(lambda name, **kw: events.update([name]))
from ttrs_jax.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    status = main({argv!r})
import jax
print(json.dumps({{"status": status, "dir": jax.config.jax_compilation_cache_dir,
                  "hits": events["/jax/compilation_cache/cache_hits"],
                  "misses": events["/jax/compilation_cache/cache_misses"]}}))
"""


def _ttrs_with_cache_events(argv, tmp_path, **env):
    environ = {k: v for k, v in os.environ.items() if k not in (NO_CACHE_ENV, CACHE_DIR_ENV)}
    environ.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), **env)
    probe = _CACHE_PROBE.format(argv=argv)
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, env=environ
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _entries(folder):
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def test_second_run_loads_every_program_from_the_cache(tmp_path):
    folder = tmp_path / "xdg" / "ttrs_jax"
    first = _ttrs_with_cache_events(["simulate", "--rate", "50"], tmp_path)
    assert first["status"] == 0 and first["dir"] == str(folder)
    assert first["misses"] >= 1
    written = _entries(folder)
    assert len(written) >= first["misses"]
    # 40 Hz: 189 samples instead of 236, padded to the same length: nothing compiles again.
    second = _ttrs_with_cache_events(["simulate", "--rate", "40"], tmp_path)
    assert second["status"] == 0
    assert second["misses"] == 0 and second["hits"] == first["hits"] + first["misses"]
    assert _entries(folder) == written


@pytest.mark.parametrize("how", ["flag", "env", "on"])
def test_cache_can_be_turned_off(tmp_path, how):
    # A bad --rate fails after the cache is set up and before anything compiles.
    argv = ["simulate", "--rate", "-1"]
    argv = ["--no-cache", *argv] if how == "flag" else argv
    env = {NO_CACHE_ENV: "1"} if how == "env" else {NO_CACHE_ENV: "0"} if how == "on" else {}
    report = _ttrs_with_cache_events(argv, tmp_path, **env)
    assert report["status"] == 1
    if how == "on":
        assert report["dir"] == str(tmp_path / "xdg" / "ttrs_jax") and Path(report["dir"]).is_dir()
    else:
        assert report["dir"] is None and not (tmp_path / "xdg").exists()


def test_the_library_never_sets_the_cache():
    probe = (
        "import jax, ttrs_jax, identification, trajopt\n"
        "for package in (ttrs_jax, identification, trajopt):\n"
        "    exec(f'from {package.__name__} import *')\n"
        "jax.jit(jax.numpy.sin)(1.0)\n"
        "print(jax.config.jax_compilation_cache_dir)"
    )
    environ = {k: v for k, v in os.environ.items() if k != NO_CACHE_ENV}
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, env=environ
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "None"


def test_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(CACHE_DIR_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "ttrs_jax"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # invalid per the XDG spec: ignored
    assert cache_dir() != Path("relative/path") / "ttrs_jax" and cache_dir().is_absolute()
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine"
    for value, off in (("", False), ("0", False), ("1", True), ("yes", True)):
        monkeypatch.setenv(NO_CACHE_ENV, value)
        assert cache_disabled() is off
        assert cache_disabled(no_cache_flag=True)


def test_uncreatable_cache_folder_is_one_warning_and_no_cache(tmp_path, monkeypatch, capsys):
    (tmp_path / "file").write_text("")
    monkeypatch.delenv(NO_CACHE_ENV, raising=False)
    monkeypatch.setenv(CACHE_DIR_ENV, str(tmp_path / "file" / "cache"))
    assert enable_compilation_cache() is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ttrs: warning: compilation cache off: cannot create")


def test_padded_lengths():
    lengths = [padded_length(n) for n in range(1, 20_000)]
    assert lengths[:256] == [256] * 256
    for n, m in zip(range(1, 20_000), lengths, strict=True):
        assert n <= m <= max(256, 1.125 * n)
        mantissa = m >> (m.bit_length() - 4)  # m = mantissa * 2^k exactly, 8 <= mantissa < 16
        assert mantissa << (m.bit_length() - 4) == m
    assert lengths == sorted(lengths)
    assert len(set(lengths)) < 60  # a few dozen programs cover every N up to 20,000


def test_exported_programs_are_written_once_and_loaded_without_tracing(tmp_path):
    import jax
    import jax.numpy as jnp
    import numpy as np

    traces = []

    def fresh():
        """The same function as a new object, as in the next run (no in-process trace cache)."""

        @jax.jit
        def scaled(tree, x):
            traces.append(x.shape)
            return {"sum": tree["a"] * x.sum(), "x": x * tree["b"]}

        return exported_program(scaled)

    def expected(tree, x):
        return {"sum": float(tree["a"]) * x.sum(), "x": x * np.asarray(tree["b"])}

    tree, x = {"a": jnp.asarray(2.0), "b": jnp.arange(3.0)}, np.linspace(1.0, 2.0, 3)
    folder = tmp_path / "exported"
    assert fresh()(tree, x)["sum"] == 2.0 * x.sum() and not folder.exists()  # off: fn itself
    traces.clear()
    try:
        use_exported_programs(folder)
        first = fresh()(tree, x)  # exported: traced once, written
        (written,) = folder.iterdir()
        again = fresh()(tree, x)  # loaded: not traced
        assert traces == [(3,)]
        for out in (first, again):
            for key, want in expected(tree, x).items():
                np.testing.assert_array_equal(out[key], want)
        fresh()({"a": tree["a"], "b": jnp.ones(4)}, np.ones(4))  # new shapes: a new file
        assert traces == [(3,), (4,)] and len(list(folder.iterdir())) == 2
        written.write_bytes(b"not a program")  # a damaged file is exported again
        np.testing.assert_array_equal(fresh()(tree, x)["x"], expected(tree, x)["x"])
        assert traces == [(3,), (4,), (3,)] and written.stat().st_size > 100
        fresh()(tree, x)
        assert len(traces) == 3  # and loaded again
    finally:
        use_exported_programs(None)


@pytest.mark.parametrize("exported", [False, True])
def test_a_first_call_being_made_on_another_thread_is_waited_for(tmp_path, exported):
    """``ttrs identify`` loads its chunk program on a thread while it reads the log: a pass that
    starts meanwhile must wait for that thread's first call, not export, lower and compile the
    program again (JAX itself shares only the trace of the jitted function)."""
    import threading
    import time

    import jax
    import numpy as np
    from jax import monitoring

    @jax.jit
    def slow(x):
        time.sleep(0.5)  # tracing takes a while
        return 2.0 * x

    program = exported_program(slow)
    lowered = []

    def count(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(event)

    monitoring.register_event_duration_secs_listener(count)
    try:
        use_exported_programs(tmp_path if exported else None)
        np.testing.assert_array_equal(program(np.ones(4)), 2.0 * np.ones(4))  # one thread
        alone, lowered[:] = len(lowered), []
        x = np.arange(3.0)
        thread = threading.Thread(target=program, args=(x,))
        thread.start()
        time.sleep(0.1)  # the thread is tracing
        np.testing.assert_array_equal(program(x), 2.0 * x)
        thread.join()
        assert len(lowered) == alone >= 1
    finally:
        use_exported_programs(None)
        monitoring.unregister_event_duration_listener(count)
