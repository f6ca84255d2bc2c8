"""Tests run in float64 (the library itself never flips global JAX flags)."""

import os

import jax

jax.config.update("jax_enable_x64", True)
# In-process `ttrs` commands must not write the user's compilation cache (ttrs_jax.compile_cache);
# tests/test_cli_startup.py runs the cache in subprocesses with XDG_CACHE_HOME in tmp_path.
os.environ["TTRS_NO_CACHE"] = "1"
