"""Tests run in float64 (the library itself never flips global JAX flags)."""

import jax

jax.config.update("jax_enable_x64", True)
