"""ttrs_jax.trig.sincos and sincos_each against NumPy's libm: values, special inputs, dtypes and
derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttrs_jax.trig import GROUPED_MAX_SIZE, sincos, sincos_each


@pytest.mark.parametrize("scale", [1e-8, 1.0, np.pi, 10.0, 1e3, 1e5])
def test_sincos_float64_matches_libm(scale):
    x = np.random.default_rng(0).uniform(-scale, scale, 200_000)
    x[:8] = [0.0, -0.0, np.pi / 4, -np.pi / 4, np.pi / 2, np.pi, 3 * np.pi / 2, -np.pi]
    s, c = jax.jit(sincos)(x)
    assert s.dtype == c.dtype == jnp.float64
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=2.3e-16)
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=2.3e-16)
    # relative accuracy near zero (where sin x ~ x)
    small = np.abs(x) < 1e-3
    if small.any():
        np.testing.assert_allclose(np.asarray(s)[small], np.sin(x[small]), rtol=2.3e-16, atol=0)


def test_sincos_special_values_and_other_dtypes():
    s, c = sincos(jnp.array([np.nan, np.inf, -np.inf]))
    assert np.isnan(s).all() and np.isnan(c).all()
    s, c = jax.jit(sincos)(jnp.array([-0.0, 0.0, 1.0]))
    assert np.signbit(s[0]) and not np.signbit(s[1])  # sin(-0) = -0, as libm
    big = np.array([1.0, 3e5, 1e18, 1e40, -1e100, 1e308])  # beyond 1e5: the libm path
    s, c = jax.jit(sincos)(big)
    np.testing.assert_allclose(s, np.sin(big), rtol=0, atol=2.3e-16)
    np.testing.assert_allclose(c, np.cos(big), rtol=0, atol=2.3e-16)
    x32 = jnp.linspace(-4, 4, 101, dtype=jnp.float32)
    s32, c32 = sincos(x32)
    assert s32.dtype == jnp.float32
    np.testing.assert_array_equal(s32, jnp.sin(x32))
    np.testing.assert_array_equal(c32, jnp.cos(x32))


def test_sincos_derivatives_are_exact():
    x = jnp.linspace(-7.0, 7.0, 57)
    ds = jax.vmap(jax.grad(lambda t: sincos(t)[0]))(x)
    dc = jax.vmap(jax.grad(lambda t: sincos(t)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(x), rtol=0, atol=2.3e-16)
    np.testing.assert_allclose(dc, -np.sin(x), rtol=0, atol=2.3e-16)
    d2 = jax.vmap(jax.grad(jax.grad(lambda t: sincos(t)[0])))(x)
    np.testing.assert_allclose(d2, -np.sin(x), rtol=0, atol=2.3e-16)
    jvp_out = jax.jvp(sincos, (x,), (2 * jnp.ones_like(x),))[1]
    np.testing.assert_allclose(jvp_out[0], 2 * np.cos(x), atol=5e-16)


@pytest.mark.parametrize("size", [(), (7,), (3, 5), (GROUPED_MAX_SIZE + 1,)])
def test_sincos_each_equals_libm_per_angle_grouped_or_not(size):
    rng = np.random.default_rng(1)
    angles = [rng.uniform(-4, 4, size) for _ in range(3)]
    angles[1].flat[0] = 3e5  # beyond 1e5 rad: this array (grouped: all three) takes the libm path
    pairs = jax.jit(sincos_each)(tuple(angles))
    for x, (s, c) in zip(angles, pairs, strict=True):
        assert s.shape == c.shape == np.shape(x) and s.dtype == jnp.float64
        np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=2.3e-16)
        np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=2.3e-16)
    tangents = tuple(np.full(size, k + 1.0) for k in range(3))
    _, d_pairs = jax.jvp(sincos_each, (tuple(angles),), (tangents,))
    for x, dx, (ds, dc) in zip(angles, tangents, d_pairs, strict=True):
        np.testing.assert_allclose(ds, np.cos(x) * dx, rtol=0, atol=1e-15)
        np.testing.assert_allclose(dc, -np.sin(x) * dx, rtol=0, atol=1e-15)


def test_sincos_each_shares_one_conditional_among_small_arrays_only():
    def conditionals(n):
        jaxpr = jax.make_jaxpr(sincos_each)(tuple(jnp.zeros(n) for _ in range(3)))
        return str(jaxpr).count(" cond[")  # also inside the custom-JVP call

    assert conditionals(100) == 1
    assert conditionals(GROUPED_MAX_SIZE + 1) == 3
