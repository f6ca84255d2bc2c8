"""Batch evaluation: the closed-form SoA dynamics against the reference, chunking and padding,
sharding over host devices (subprocess), float32 accuracy, per-trajectory metrics against plain
NumPy, and the ``ttrs batch`` command."""

import argparse
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ttrs_jax as tj
from ttrs_jax import batch_cli
from ttrs_jax.batch import batch_inverse_dynamics, batch_inverse_dynamics_detailed, map_chunked
from ttrs_jax.fast_dynamics import fast_inverse_dynamics, inverse_dynamics_soa
from ttrs_jax.trajectory_metrics import (
    metrics_columns,
    parametric_trajectory_metrics,
    trajectory_metrics,
)


def _robot():
    """An asymmetric robot with friction, so every term of the model matters."""
    return tj.make_robot(
        base_radius=0.15, rod_length=0.3, platform_radius=0.1,
        base_angles_deg=(2.0, 121.0, 238.0), platform_angles_deg=(-3.0, 118.0, 245.0),
        horizontal_slider_masses=(0.5, 0.6, 0.4), vertical_slider_masses=(0.5, 0.45, 0.55),
        rod_mass=0.2, platform_mass=1.0, payload_mass=1.3,
        coulomb_friction=(1.0, 0.5, 2.0, 1.5, 0.2, 0.8), viscous_friction=(3.0, 1.0, 0.0, 2.0, 0.5, 1.5),
        friction_smoothing_velocity=0.01,
    )


def _samples(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.column_stack([
        rng.uniform(-0.08, 0.08, n), rng.uniform(-0.08, 0.08, n), rng.uniform(0.35, 0.6, n),
        rng.uniform(-0.3, 0.3, (n, 3)),
    ])
    return poses, rng.normal(size=(n, 6)), 5.0 * rng.normal(size=(n, 6))


_REFERENCE = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))


def test_fast_dynamics_equals_reference_float64():
    robot = _robot()
    poses, dots, ddots = _samples(500)
    ref = _REFERENCE(robot, poses, dots, ddots)
    assert bool(np.all(ref.valid))
    fast = jax.jit(inverse_dynamics_soa)(robot, poses.T, dots.T, ddots.T)
    np.testing.assert_allclose(np.stack(fast.actuator_forces, 1), ref.actuator_forces, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.stack(fast.actuated_joints, 1), ref.joint_state.joints[:, :6], atol=1e-14)
    np.testing.assert_allclose(np.stack(fast.actuated_velocities, 1),
                               ref.joint_state.joint_velocities[:, :6], atol=1e-12)
    np.testing.assert_allclose(np.stack(fast.rod_sines, 1), ref.joint_state.rod_sines, atol=1e-14)
    np.testing.assert_allclose(fast.conditioning, ref.conditioning, atol=1e-13)
    np.testing.assert_array_equal(fast.valid, ref.valid)
    # The array-of-structs wrapper, unbatched (scalar components) too.
    np.testing.assert_allclose(fast_inverse_dynamics(robot, poses, dots, ddots), ref.actuator_forces, atol=1e-10)
    np.testing.assert_allclose(fast_inverse_dynamics(robot, poses[3], dots[3], ddots[3]),
                               ref.actuator_forces[3], atol=1e-10)


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
def test_float32_values_and_gradients_finite_at_and_beyond_the_workspace_edge():
    """float32: just out of reach the rows of A_u are ~1e-7; their products underflowed and made
    the multiplier gradients NaN before the solve used unit rows. Far out of reach with velocity,
    1 / sin u (1e6) squared overflowed the forces before invalid chains were computed with a
    vertical rod (usable_rod). Both implementations, poses and robot parameters, the sum and the
    sum of squares of the forces, at rest and moving."""
    robot = tj.paper_robot().astype(jnp.float32)
    cases = [(x, z, v) for x in (0.51, 0.55, 0.6, -0.25, 1.0, -10.0, 1e3) for z in (0.45, 5.0, -3.0)
             for v in (0.0, 1.0, 10.0)]
    poses = jnp.array([[x, 0.02, z, 0.1, -0.05, 0.2] for x, z, _ in cases], jnp.float32)
    rates = jnp.array([[v] * 6 for *_, v in cases], jnp.float32)
    for f in (tj.inverse_dynamics, fast_inverse_dynamics):
        for power in (1, 2):
            def total(r, p, v, f=f, power=power):
                return jnp.sum(f(r, p, v, v) ** power)

            value = jax.jit(jax.vmap(total, (None, 0, 0)))(robot, poses, rates)
            g_pose = jax.jit(jax.vmap(jax.grad(total, argnums=1), (None, 0, 0)))(robot, poses, rates)
            g_robot = jax.jit(jax.vmap(jax.grad(total), (None, 0, 0)))(robot, poses, rates)
            assert g_pose.dtype == jnp.float32
            finite = np.isfinite(value) & np.isfinite(g_pose).all(1)
            for leaf in jax.tree_util.tree_leaves(g_robot):
                finite &= np.isfinite(np.asarray(leaf)).reshape(len(cases), -1).all(1)
            assert finite.all(), (f, power, [c for c, ok in zip(cases, finite, strict=True) if not ok])


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
def test_fast_dynamics_nan_free_outside_workspace_and_gradients():
    robot = _robot()
    rng = np.random.default_rng(3)
    poses = rng.normal(size=(400, 6)) * [0.3, 0.3, 0.3, 1.0, 1.0, 1.0] + [0, 0, 0.3, 0, 0, 0]
    dots, ddots = rng.normal(size=(400, 6)), rng.normal(size=(400, 6))
    fast = inverse_dynamics_soa(robot, poses.T, dots.T, ddots.T)
    ref = _REFERENCE(robot, poses, dots, ddots)
    assert np.all(np.isfinite(np.stack(fast.actuator_forces)))
    assert 0.1 < np.mean(ref.valid) < 0.9  # both kinds present
    np.testing.assert_array_equal(fast.valid, ref.valid)
    ok = np.asarray(ref.valid)
    np.testing.assert_allclose(np.stack(fast.actuator_forces, 1)[ok], ref.actuator_forces[ok], atol=1e-9)

    weights = jnp.asarray(ok, dtype=float)  # invalid samples: finite gradients, left out of the comparison

    def loss(robot, poses):
        forces = inverse_dynamics_soa(robot, poses.T, dots.T, ddots.T).actuator_forces
        return sum(jnp.sum(weights * q**2) for q in forces)

    def reference_loss(robot):
        forces = jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0))(robot, poses, dots, ddots)
        return jnp.sum(weights[:, None] * forces**2)

    g_robot, g_poses = jax.jit(jax.grad(loss, argnums=(0, 1)))(robot, jnp.asarray(poses))
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(g_robot))
    assert np.all(np.isfinite(g_poses)) and np.any(g_poses != 0)
    g_ref = jax.jit(jax.grad(reference_loss))(robot)
    for name in ("payload_mass", "rod_mass", "vertical_slider_masses", "coulomb_friction", "rod_length"):
        np.testing.assert_allclose(getattr(g_robot, name), getattr(g_ref, name), rtol=1e-9, err_msg=name)


@pytest.mark.parametrize("method", ["fast", "reference"])
def test_batch_equals_vmap_with_padding(method):
    robot = _robot()
    poses, dots, ddots = _samples(1003, seed=1)  # 1003 = 7 full chunks of 128 + 107
    ref = np.asarray(_REFERENCE(robot, poses, dots, ddots).actuator_forces)
    out = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=128, method=method)
    assert out.shape == (1003, 6) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)
    one = batch_inverse_dynamics(robot, poses[:1], dots[:1], ddots[:1], method=method)
    np.testing.assert_allclose(one, ref[:1], atol=1e-10)


def test_cpu_compiler_options_reach_the_executable_and_keep_the_numbers(monkeypatch):
    """map_chunked compiles with batch.CPU_COMPILER_OPTIONS on CPU; XLA's defaults ({}) give the
    same forces to round-off, and an unknown option is an error (so the options are really passed)."""
    from ttrs_jax import batch

    robot = _robot()
    poses, dots, ddots = _samples(500, seed=3)
    tuned = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=256)
    monkeypatch.setattr(batch, "CPU_COMPILER_OPTIONS", {})
    default = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=256)
    np.testing.assert_allclose(tuned, default, rtol=0, atol=1e-12)
    monkeypatch.setattr(batch, "CPU_COMPILER_OPTIONS", {"xla_cpu_no_such_option": 1})
    with pytest.raises(Exception, match="xla_cpu_no_such_option"):
        batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=256)


def test_batch_detailed_and_input_checks():
    robot = _robot()
    poses, dots, ddots = _samples(300, seed=2)
    poses[7] = [0.5, 0.0, 0.4, 0, 0, 0]  # out of reach
    ref = _REFERENCE(robot, poses, dots, ddots)
    d = batch_inverse_dynamics_detailed(robot, poses, dots, ddots, chunk_size=128)
    np.testing.assert_array_equal(d.valid, ref.valid)
    assert not d.valid[7] and d.valid.sum() == 299
    np.testing.assert_allclose(d.actuated_joints, ref.joint_state.joints[:, :6], atol=1e-14)
    np.testing.assert_allclose(d.conditioning, ref.conditioning, atol=1e-13)
    with pytest.raises(ValueError, match="shape"):
        batch_inverse_dynamics(robot, poses[:, :5], dots, ddots)
    with pytest.raises(ValueError, match="same length"):
        batch_inverse_dynamics(robot, poses[:10], dots, ddots)


def test_trajectory_metrics_needs_samples():
    empty = np.zeros((2, 0, 6))
    with pytest.raises(ValueError, match="at least one sample"):
        trajectory_metrics(_robot(), empty, empty, empty)


def test_map_chunked_progress_and_memmap(tmp_path):
    x = np.lib.format.open_memmap(tmp_path / "x.npy", mode="w+", dtype=np.float64, shape=(1000, 2))
    x[:] = np.arange(2000).reshape(1000, 2)
    done = []
    out = map_chunked(lambda a: (a[:, 0] * 2, a[:, 1]), (x,), chunk_size=300, progress=done.append)
    np.testing.assert_array_equal(out[:, 0], 2 * np.asarray(x[:, 0]))
    np.testing.assert_array_equal(out[:, 1], x[:, 1])
    assert done == [304, 304, 304, 88]  # chunks of 300 are 16 x 19 items (chunk_length)


class _LazyArray:
    """An array-like as a lazy loader provides it: shape, a dtype given as a scalar type, and
    values on indexing."""

    def __init__(self, values):
        self.values, self.shape, self.dtype = values, values.shape, values.dtype.type

    def __getitem__(self, index):
        return self.values[index]

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.values, dtype)


@pytest.mark.parametrize("chunk_size", [None, 16])
def test_map_chunked_takes_array_likes_and_casts_them(chunk_size):
    """Array-likes whose dtype is a scalar type are cast to ``dtype`` on both paths (one call,
    chunks)."""
    x = np.arange(200.0).reshape(100, 2)
    out = map_chunked(lambda a: 2 * a, (_LazyArray(x),), dtype=np.float32, chunk_size=chunk_size,
                      small_batch=1024)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, 2 * x)


def test_single_call_of_an_empty_batch_is_empty():
    from ttrs_jax.batch import single_call

    assert single_call(lambda a: 2 * a, (np.zeros((0, 2)),)).shape == (0, 2)


def test_complex_columns_are_two_real_columns():
    """A complex array in a tuple of columns comes back as its real and imaginary parts, in
    place (the pairwise packing of fast_dynamics.pack_pairs); pack/unpack round trip."""
    from ttrs_jax.fast_dynamics import pack_pairs, unpack_pairs

    x = np.random.default_rng(0).normal(size=(301, 5))
    cols = tuple(x.T)
    packed = pack_pairs(cols)
    assert [jnp.iscomplexobj(c) for c in packed] == [True, True, False]
    np.testing.assert_array_equal(np.stack(unpack_pairs(packed)), x.T)
    out = map_chunked(lambda a: pack_pairs(tuple(a.T)), (x,), chunk_size=128)
    assert out.shape == (301, 5) and out.dtype == np.float64
    np.testing.assert_array_equal(out, x)


def test_map_chunked_output_shapes_follow_inputs_across_calls():
    """The cached shape inference is keyed on structure, shapes and dtypes, not values: the same
    function called again with other replicated shapes, batch dtypes or lengths is still right."""

    def fn(w, a):
        return {"outer": a[:, :1] * w[None, :], "first": (a[:, 0], a[:, 1])}

    x = np.arange(20.0).reshape(10, 2)
    for w, batch in [(np.ones(2), x), (np.arange(3.0), x), (np.arange(3.0), x[:7].astype(np.float32)),
                     (np.arange(3.0) + 1, x)]:
        out = map_chunked(fn, (batch,), (w,), chunk_size=4)
        np.testing.assert_array_equal(out["outer"], np.asarray(batch)[:, :1] * w[None, :])
        assert out["outer"].dtype == np.result_type(batch.dtype, w.dtype)
        np.testing.assert_array_equal(out["first"], batch)
        assert out["first"].dtype == batch.dtype


def test_float32_accuracy_against_float64():
    """float32 forces agree with float64 to about 1e-5 of the force scale (measured ~1e-6)."""
    robot = _robot()
    poses, dots, ddots = _samples(2000, seed=4)
    q64 = batch_inverse_dynamics(robot, poses, dots, ddots)
    q32 = batch_inverse_dynamics(robot.astype(jnp.float32), poses, dots, ddots)
    assert q32.dtype == np.float32
    scale = np.max(np.abs(q64))
    err = np.max(np.abs(q32 - q64)) / scale
    assert err < 1e-4, err
    assert err > 1e-9  # really computed in float32


# --- per-trajectory metrics -----------------------------------------------------------------

def _family(t, p):
    """A family around the paper's helix: time scale p0, height offset p1, roll wobble p2,
    x offset p3 (large offsets leave the workspace)."""
    pose = tj.paper_helix(t * p[0])
    return pose.at[0].add(p[3]).at[2].add(p[1]).at[5].add(p[2] * jnp.sin(3 * t))


_TIMES = np.linspace(0.0, float(tj.HELIX_DURATION) / 1.3, 40)
_PARAMS = np.array([[1.0, 0.0, 0.0, 0.0], [1.3, 0.05, 0.1, 0.0], [0.9, -0.05, 0.2, 0.02],
                    [1.1, 0.0, 0.05, 0.2], [1.2, 0.02, 0.15, -0.01]])


@pytest.fixture(scope="module")
def sampled():
    return tuple(np.asarray(a) for a in jax.vmap(lambda p: tj.sample_trajectory(_family, _TIMES, p))(_PARAMS))


def _numpy_metrics(robot, poses, dots, ddots):
    r = _REFERENCE(robot, poses.reshape(-1, 6), dots.reshape(-1, 6), ddots.reshape(-1, 6))
    n, s = poses.shape[:2]
    q = np.asarray(r.actuator_forces).reshape(n, s, 6)
    joints = np.asarray(r.joint_state.joints)[:, :6].reshape(n, s, 6)
    vel = np.asarray(r.joint_state.joint_velocities)[:, :6].reshape(n, s, 6)
    valid = np.asarray(r.valid).reshape(n, s)
    cond = np.asarray(r.conditioning).reshape(n, s).min(1)
    sines = np.asarray(r.joint_state.rod_sines).reshape(n, s, 3).min((1, 2))
    first = np.array([np.flatnonzero(~v)[0] if (~v).any() else -1 for v in valid])
    out = {k: [] for k in ("peak_force", "rms_force", "peak_power", "stroke_range", "stroke_min")}
    for i in range(n):  # over the valid samples of each trajectory
        qi, ji, vi = q[i][valid[i]], joints[i][valid[i]], vel[i][valid[i]]
        out["peak_force"].append(np.abs(qi).max(0))
        out["rms_force"].append(np.sqrt((qi**2).mean(0)))
        out["peak_power"].append(np.abs(qi * vi).max(0))
        out["stroke_range"].append(ji.max(0) - ji.min(0))
        out["stroke_min"].append(ji.min(0))
    return dict(**{k: np.array(v) for k, v in out.items()}, valid_samples=valid.sum(1),
                all_valid=valid.all(1), first_invalid=first,
                min_conditioning=cond, min_rod_sine=sines, singularity_margin=np.minimum(cond, sines))


@pytest.mark.slow
def test_trajectory_metrics_against_numpy(sampled):
    robot = _robot()
    expected = _numpy_metrics(robot, *sampled)
    assert not expected["all_valid"][3] and expected["all_valid"][[0, 1, 2, 4]].all()
    assert 0 < expected["valid_samples"][3] < len(_TIMES)
    got = trajectory_metrics(robot, *sampled, chunk_size=90)  # 2 trajectories per chunk, 5 = 2+2+1
    for name, value in expected.items():
        np.testing.assert_allclose(getattr(got, name), value, rtol=1e-12, atol=1e-11, err_msg=name)
    par = parametric_trajectory_metrics(robot, _family, _TIMES, _PARAMS, chunk_size=90)
    for name, value in expected.items():
        np.testing.assert_allclose(getattr(par, name), value, rtol=1e-12, atol=1e-11, err_msg=name)
    cols = metrics_columns(got)
    assert len(cols) == 7 + 6 * 6 and all(len(v) == 5 for v in cols.values())


# --- sharding over host devices (subprocess: the device count is fixed at JAX start) ----------

_SHARDING_SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import ttrs_jax as tj
    from ttrs_jax.batch import batch_inverse_dynamics
    assert len(jax.devices()) == 4, jax.devices()
    rng = np.random.default_rng(0)
    n = 1001  # not divisible by 4 nor by the chunk
    poses = np.column_stack([rng.uniform(-.08, .08, (n, 2)), rng.uniform(.35, .6, n), rng.uniform(-.3, .3, (n, 3))])
    dots, ddots = rng.normal(size=(n, 6)), rng.normal(size=(n, 6))
    robot = tj.paper_robot()
    sharded = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=250)  # 320 per chunk, 80 per device
    single = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=250, devices=jax.devices()[:1])
    ref = np.asarray(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0))(robot, poses, dots, ddots))
    # The reference method shards too (it once hung here through batched LAPACK calls).
    sharded_ref = batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=250, method="reference")
    print("max_diff", np.max(np.abs(sharded - single)), np.max(np.abs(sharded - ref)),
          np.max(np.abs(sharded_ref - ref)))
""")


def _run(script, **env):
    full_env = dict(os.environ, **env)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=full_env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
def test_sharding_over_four_host_devices_equals_single_device():
    out = _run(_SHARDING_SCRIPT, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    line = next(x for x in out.splitlines() if x.startswith("max_diff")).split()
    assert float(line[1]) <= 1e-12 and float(line[2]) <= 1e-10 and float(line[3]) <= 1e-10, out


def test_use_all_cpu_cores_reports_truthfully():
    script = textwrap.dedent("""
        import jax
        from ttrs_jax.batch import use_all_cpu_cores
        ok = use_all_cpu_cores(3)
        print(ok, len(jax.devices()))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    ok, n = out.stdout.split()
    assert (ok, n) == ("True", "3"), out.stdout  # importing ttrs_jax must not start the backend
    # An explicit XLA_FLAGS device count wins and is reported as not changed.
    out = _run(script, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert out.split() == ["False", "2"]



def test_use_synchronous_dispatch_reports_truthfully_and_keeps_results():
    script = textwrap.dedent("""
        import jax, numpy as np
        import ttrs_jax as tj
        first = tj.use_synchronous_dispatch()
        jax.config.update("jax_enable_x64", True)
        robot = tj.paper_robot()
        poses = np.tile([0.01, -0.02, 0.35, 0.05, -0.03, 0.02], (5, 1))
        dots = np.full((5, 6), 0.1)
        q = tj.batch_inverse_dynamics(robot, poses, dots, dots)
        ref = np.stack([np.asarray(tj.inverse_dynamics(robot, p, d, d))
                        for p, d in zip(poses, dots)])
        print(first, tj.use_synchronous_dispatch(), jax.config.values["jax_cpu_enable_async_dispatch"],
              float(np.max(np.abs(q - ref))))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    first, again, async_dispatch, diff = out.stdout.split()
    # Before the backend starts it takes effect; once it is up, nothing changes and it says so.
    assert (first, again, async_dispatch) == ("True", "False", "False"), out.stdout
    assert float(diff) <= 1e-10


_BLOCKS_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    import ttrs_jax as tj
    from ttrs_jax import batch
    from ttrs_jax.trajectory_metrics import _reduce, trajectory_metrics
    print("took_effect", tj.use_multi_output_fusion(), tj.use_multi_output_fusion())
    jax.config.update("jax_enable_x64", True)
    print("active", batch.multi_output_fusion_active(), len(jax.devices()))
    batch._BLOCK_SIZES["fast"] = 96  # chunks of 4000 are rounded to whole blocks on every device
    rng = np.random.default_rng(0)
    n = 5001
    poses = np.column_stack([rng.uniform(-.08, .08, (n, 2)), rng.uniform(.35, .6, n), rng.uniform(-.3, .3, (n, 3))])
    dots, ddots = rng.normal(size=(n, 6)), rng.normal(size=(n, 6))
    robot = tj.paper_robot()
    ref = np.asarray(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0))(robot, poses, dots, ddots))
    blocked = batch.batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=4000)
    detailed = batch.batch_inverse_dynamics_detailed(robot, poses, dots, ddots, chunk_size=4000)
    # Inputs that start 1-3 rows past a 64-byte boundary (aligned chunks from another offset).
    shifted = max(np.max(np.abs(batch.batch_inverse_dynamics(robot, poses[k:], dots[k:], ddots[k:],
                                                             chunk_size=1000) - ref[k:])) for k in range(1, 4))
    trajs = [x[:3700].reshape(37, 100, 6) for x in (poses, dots, ddots)]
    metrics = trajectory_metrics(robot, *trajs, chunk_size=1600)  # 16 per chunk, blocks of 10
    whole = jax.jit(_reduce)(robot, *trajs)
    print("max_diff", max(np.max(np.abs(blocked - ref)), shifted), np.max(np.abs(detailed.actuator_forces - ref)),
          max(np.max(np.abs(np.asarray(a, float) - np.asarray(np.stack(b, 1) if type(b) is tuple else b, float)))
              for a, b in zip(metrics, whole, strict=True)))
""")


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
@pytest.mark.parametrize("devices", [1, 4])
def test_multi_output_fusion_blocks_equal_the_reference(devices):
    """use_multi_output_fusion takes effect once, before the backend starts; the blocked batch
    path it enables (a loop over blocks per device, chunks rounded to whole blocks, the last chunk
    split over the devices with its padding blocks skipped, inputs at any alignment) gives the
    reference numbers."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    out = subprocess.run([sys.executable, "-c", _BLOCKS_SCRIPT], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = {x.split()[0]: x.split()[1:] for x in out.stdout.splitlines()}
    assert lines["took_effect"] == ["True", "False"], out.stdout
    assert lines["active"] == ["True", str(devices)], out.stdout
    forces, detailed, metrics = map(float, lines["max_diff"])
    assert forces <= 1e-10 and detailed <= 1e-10 and metrics <= 1e-10, out.stdout


def test_multi_output_fusion_is_off_unless_asked():
    """The test process never asked (and its backend is up): no effect, and the probe says so."""
    from ttrs_jax.batch import multi_output_fusion_active, use_multi_output_fusion

    jnp.zeros(1).block_until_ready()
    assert use_multi_output_fusion() is False
    assert multi_output_fusion_active() is ("xla_cpu_use_multi_output_fusion" in os.environ.get("XLA_FLAGS", ""))

# --- ttrs batch -------------------------------------------------------------------------------

def _parser():
    parser = argparse.ArgumentParser(prog="ttrs")
    batch_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser


def _cli(*argv):
    """``ttrs batch ...`` through the CLI's runner: exit status, one-line errors, path checks."""
    from ttrs_jax.cli import run_command

    args = _parser().parse_args(["batch", *map(str, argv)])
    args.float32 = False
    return run_command(args)


def test_cli_batch_writes_metrics(tmp_path, sampled, capsys):
    poses, dots, ddots = sampled
    np.savez(tmp_path / "d.npz", poses=poses, pose_dots=dots, pose_ddots=ddots)
    np.savez(tmp_path / "s.npz", t=_TIMES, poses=poses)  # derivatives by spline
    robot_file = tmp_path / "robot.toml"
    tj.save_robot(_robot(), robot_file)
    robot = tj.load_robot(robot_file)  # v_s is not in the robot file
    assert _cli(tmp_path / "d.npz", "--out", tmp_path / "d.csv", "--robot", robot_file, "--chunk-size", 90) == 0
    text = capsys.readouterr().out
    assert "5 trajectories, 4 valid" in text and "wrote" in text
    table = np.genfromtxt(tmp_path / "d.csv", delimiter=",", names=True)
    expected = trajectory_metrics(robot, *sampled)
    # the summary's margin table starts with the invalid trajectory and its first invalid sample
    bad = int(np.flatnonzero(~expected.all_valid)[0])
    first_row = text.split("first invalid sample\n")[1].splitlines()[0].split()
    assert (int(first_row[0]), int(first_row[-1])) == (bad, int(expected.first_invalid[bad])), text
    assert table.shape == (5,)
    np.testing.assert_allclose(table["peak_Q3"], expected.peak_force[:, 2], rtol=1e-9)
    np.testing.assert_array_equal(table["all_valid"], expected.all_valid.astype(int))
    assert _cli(tmp_path / "s.npz", "--out", tmp_path / "s.csv", "--robot", robot_file) == 0
    spline = np.genfromtxt(tmp_path / "s.csv", delimiter=",", names=True)
    # Cubic-spline derivatives of 40 samples: peak forces within a few percent of the exact ones.
    ok = expected.all_valid
    np.testing.assert_allclose(spline["rms_Q4"][ok], expected.rms_force[ok, 3], rtol=0.03)
    np.testing.assert_allclose(spline["stroke_q1"], expected.stroke_range[:, 0], rtol=1e-9)


def test_cli_batch_single_trajectory_and_per_trajectory_times(tmp_path, sampled):
    poses = sampled[0]
    np.savez(tmp_path / "one.npz", t=_TIMES, poses=poses[0])
    assert _cli(tmp_path / "one.npz", "--out", tmp_path / "one.csv") == 0
    assert np.genfromtxt(tmp_path / "one.csv", delimiter=",", names=True).size == 1
    np.savez(tmp_path / "tt.npz", t=np.stack([_TIMES] * 5), poses=poses)
    assert _cli(tmp_path / "tt.npz", "--out", tmp_path / "tt.csv") == 0
    assert np.genfromtxt(tmp_path / "tt.csv", delimiter=",", names=True).size == 5
    np.savez(tmp_path / "one_row_t.npz", t=_TIMES[None], poses=poses[0])  # t (1, n), poses (n, 6)
    assert _cli(tmp_path / "one_row_t.npz", "--out", tmp_path / "one_row_t.csv") == 0
    np.testing.assert_array_equal(np.genfromtxt(tmp_path / "one_row_t.csv", delimiter=","),
                                  np.genfromtxt(tmp_path / "one.csv", delimiter=","))


@pytest.mark.parametrize(
    "case, message",
    [
        ("missing", "no such file"),
        ("garbage", "not a readable .npz"),
        ("no_poses", "missing key 'poses'"),
        ("unknown_key", "unknown key"),
        ("bad_shape", "poses must have shape"),
        ("nan", "not finite at trajectory 1, sample 2"),
        ("no_t", "'t' is required"),
        ("decreasing_t", "time is not increasing at sample 1 (decreasing"),
        ("t_shape", "t must have shape"),
        ("dots_shape", "pose_dots has shape"),
        ("strings", "real numeric"),
        ("chunk", "--chunk-size"),
    ],
)
def test_cli_batch_bad_input(tmp_path, case, message, capsys):
    path = tmp_path / "in.npz"
    t = np.linspace(0, 1, 10)
    poses = np.tile([0.0, 0.0, 0.45, 0, 0, 0], (2, 10, 1))
    extra = []
    if case == "garbage":
        path.write_text("not an archive")
    elif case == "no_poses":
        np.savez(path, t=t)
    elif case == "unknown_key":
        np.savez(path, t=t, poses=poses, pose=poses)
    elif case == "bad_shape":
        np.savez(path, t=t, poses=poses[..., :5])
    elif case == "nan":
        bad = poses.copy()
        bad[1, 2, 3] = np.nan
        np.savez(path, t=t, poses=bad)
    elif case == "no_t":
        np.savez(path, poses=poses, pose_dots=poses)
    elif case == "decreasing_t":
        np.savez(path, t=t[::-1], poses=poses)
    elif case == "t_shape":
        np.savez(path, t=t[:5], poses=poses)
    elif case == "dots_shape":
        np.savez(path, t=t, poses=poses, pose_dots=poses[:1])
    elif case == "strings":
        np.savez(path, t=t, poses=np.array([["a"] * 6] * 10))
    elif case == "chunk":
        np.savez(path, t=t, poses=poses)
        extra = ["--chunk-size", "0"]
    out = tmp_path / "out.csv"
    assert _cli(path, "--out", out, *extra) == 1
    err = capsys.readouterr().err
    assert err.startswith("ttrs: error: ") and message in err and err.count("\n") == 1, err
    assert not out.exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_chunk_length_holds_whole_blocks_on_every_device():
    """Chunks are whole blocks on every device when they hold more than one block per device (so
    the loop needs no padding); otherwise each device gets 16 x an odd number of items (64-byte
    aligned shares that are never a power of two), at most one block; small N use a power of two."""
    from ttrs_jax.batch import chunk_length

    assert chunk_length(10**6, 125_000, 2, 256) == 125_440  # 245 blocks of 256 per device
    assert chunk_length(1000, 16384, 2, 256) == 1024  # 2 blocks of 256 per device
    assert chunk_length(1000, 16384, 2, 384) == 1536  # 2 blocks of 384 per device
    assert chunk_length(5001, 4000, 4, 96) == 4224  # 11 blocks per device
    assert chunk_length(1000, 16384, 2, 504) == 1008  # the bucket (1024) would hold 2 blocks per device
    assert chunk_length(1000, 16384, 2, 512) == 1024  # one block per device: not rounded up past it
    assert chunk_length(10**6, 125_000, 2, None) == 2 * 16 * 3907
    assert chunk_length(10**6, 16384, 1, None) == 16400
    assert chunk_length(300, 300, 1, None) == 304
    for n, chunk, devices in [(1, 1, 1), (5, 3, 2), (1001, 250, 4), (10**6, 16384, 3), (70_000, 65536, 2)]:
        share = chunk_length(n, chunk, devices, None) // devices
        assert share % 16 == 0 and (share // 16) % 2 == 1 and share * devices >= min(chunk, n)


def test_block_size_follows_the_level_2_cache():
    """L2 / 1 KiB per sample as a power of two within 256 .. 1024, less 8 (504 when unknown), so
    that a block of float64 is an odd multiple of 64 bytes (no 4 KiB aliasing between arrays)."""
    from ttrs_jax.batch import DEFAULT_BLOCK_SIZE, block_size_for_cache

    sizes = [None, 0, 128 << 10, 256 << 10, 512 << 10, 768 << 10, 1 << 20, 2 << 20, 32 << 20]
    assert [block_size_for_cache(s) for s in sizes] == [504, 504, 248, 248, 504, 504, 1016, 1016, 1016]
    assert DEFAULT_BLOCK_SIZE in (248, 504, 1016)
    assert all((b * 8 // 64) % 2 == 1 for b in (248, 504, 1016))


def test_replicated_arguments_are_cached_by_value_not_by_identity():
    """map_chunked places replicated arguments once per value: the same array changed in place
    gives new results (never a stale cached copy), equal values reuse the placement."""
    from ttrs_jax import batch

    w = np.array([1.0, 2.0])
    x = np.arange(8.0).reshape(4, 2)

    def scaled(w, a):
        return a * w[None, :]

    np.testing.assert_array_equal(map_chunked(scaled, (x,), (w,)), x * w)
    w[1] = 5.0  # in place: same object, new value
    np.testing.assert_array_equal(map_chunked(scaled, (x,), (w,)), x * np.array([1.0, 5.0]))
    mesh = batch.local_mesh()
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    assert batch.placed_replicated((w.copy(),), rep) is batch.placed_replicated((w,), rep)
    assert batch.placed_replicated((w + 1,), rep) is not batch.placed_replicated((w,), rep)


def test_level_2_cache_is_read_from_sysfs_and_shared_among_its_cpus(tmp_path):
    """sysfs sizes with K/M suffixes, divided among the CPUs of shared_cpu_list; unreadable or
    missing entries give None (then block_size_for_cache picks 504)."""
    from ttrs_jax.batch import per_core_l2_bytes

    def cache(index, level, size, shared=None):
        folder = tmp_path / f"index{index}"
        folder.mkdir()
        (folder / "level").write_text(f"{level}\n")
        (folder / "size").write_text(f"{size}\n")
        if shared is not None:
            (folder / "shared_cpu_list").write_text(f"{shared}\n")

    assert per_core_l2_bytes(str(tmp_path)) is None
    cache(0, 1, "32K", "0")
    cache(2, 2, "2M", "0-1")
    assert per_core_l2_bytes(str(tmp_path)) == 1 << 20
    (tmp_path / "index2" / "shared_cpu_list").write_text("0,4-6\n")
    assert per_core_l2_bytes(str(tmp_path)) == (2 << 20) // 4
    (tmp_path / "index2" / "shared_cpu_list").unlink()
    (tmp_path / "index2" / "size").write_text("512K\n")
    assert per_core_l2_bytes(str(tmp_path)) == 512 << 10
    (tmp_path / "index2" / "size").write_text("garbled\n")
    assert per_core_l2_bytes(str(tmp_path)) is None


def test_placed_values_follow_the_x64_setting():
    """A replicated float64 value placed while x64 was off (as float32) is not reused with x64 on."""
    w = np.array([1.0, 1e-10])
    x = np.ones((4, 2))

    def shifted(w, a):
        return a + w[None, :]

    jax.config.update("jax_enable_x64", False)
    try:
        map_chunked(shifted, (x,), (w,))
    finally:
        jax.config.update("jax_enable_x64", True)
    out = map_chunked(shifted, (x,), (w,))
    assert out.dtype == np.float64 and out[0, 1] - 1.0 == pytest.approx(1e-10, rel=1e-6)


def test_mixed_column_types_promote_as_numpy():
    """A tuple of int64 and float32 columns comes back in NumPy's common type (float64)."""
    x = np.array([[223456789, 0], [1, 2]], dtype=np.int64)

    def columns(a):
        return (a[:, 0], a[:, 1].astype(jnp.float32))

    out = map_chunked(columns, (x,))
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out[:, 0], x[:, 0])


def test_default_chunks_are_few_powers_of_two():
    """With blocks the default chunk follows N (about 8 chunks) but only as a power of two within
    16384 .. 131072, so varying N compile at most 4 chunk shapes; without blocks it is 16384."""
    from ttrs_jax.batch import BLOCKED_CHUNK_SIZE, DEFAULT_CHUNK_SIZE, default_chunk_size

    sizes = {default_chunk_size(n, 256) for n in range(1, 3_000_000, 7919)}
    assert sizes == {DEFAULT_CHUNK_SIZE, 2 * DEFAULT_CHUNK_SIZE, 4 * DEFAULT_CHUNK_SIZE, BLOCKED_CHUNK_SIZE}
    assert default_chunk_size(10**6, 256) == BLOCKED_CHUNK_SIZE >= 10**6 // 8
    assert default_chunk_size(10**6, None) == DEFAULT_CHUNK_SIZE


def test_chunk_plan_covers_every_item_once():
    """Whole chunks start at the aligning offset; the rest and the first ``offset`` items form one
    last chunk split evenly over the devices; never more chunks than ceil(n / length)."""
    from ttrs_jax.batch import chunk_plan

    for n, length, devices, offset in [(10, 4, 1, 1), (9, 4, 2, 1), (9, 4, 2, 2), (8, 4, 2, 1), (13, 4, 2, 3),
                                       (1, 4, 4, 0), (2, 4, 4, 1), (1000, 252, 4, 3), (999, 96, 3, 2)]:
        plan = chunk_plan(n, length, devices, offset)
        items = [i for shares in plan for share in shares for a, b in share for i in range(a, b)]
        assert sorted(items) == list(range(n)), (n, length, devices, offset)
        assert len(plan) <= -(-n // length)
        assert all(len(shares) == devices for shares in plan)
        assert all(sum(b - a for a, b in share) <= length // devices for shares in plan for share in shares)
        sizes = [sum(b - a for a, b in share) for share in plan[-1]]
        assert max(sizes) - min(sizes) <= 1  # the last chunk is balanced
    assert chunk_plan(10, 4, 1, 1)[0] == (((1, 5),),)  # one device, one range
    assert chunk_plan(9, 4, 2, 2) == chunk_plan(9, 4, 2, 0)  # the rest (5) would not fit a chunk


def test_aligned_chunks_are_placed_without_a_copy():
    """aligned_offset finds the first row on a 64-byte boundary, and jax.device_put places such
    a host slice without copying it (what map_chunked relies on to skip the input copies)."""
    from ttrs_jax.batch import aligned_offset

    base = np.zeros((1003, 6))
    for k in range(4):
        a = base[k:]
        offset = aligned_offset((a, a[:, :]), a.dtype)
        assert a[offset:].ctypes.data % 64 == 0 and 0 <= offset < 4
        placed = jax.device_put(a[offset:offset + 512], jax.devices()[0])
        assert placed.unsafe_buffer_pointer() == a[offset:].ctypes.data
    assert aligned_offset((base.astype(np.float32),), np.float64) == 0  # cast on the host: no offset
    assert aligned_offset((base[:, ::2],), None) == 0  # not contiguous


def test_blocks_past_the_count_are_skipped():
    """in_blocks computes only the first ``blocks[0]`` blocks of a share; the rest stay zero."""
    from ttrs_jax.batch import in_blocks

    calls = jax.jit(in_blocks(lambda x: x * 2.0 + 1.0, 0, 4))
    x = jnp.arange(12.0)
    np.testing.assert_array_equal(calls(jnp.array([3]), x), x * 2 + 1)
    np.testing.assert_array_equal(calls(jnp.array([2]), x), np.r_[x[:8] * 2 + 1, np.zeros(4)])
    np.testing.assert_array_equal(calls(jnp.array([0]), x), np.zeros(12))


def test_map_chunked_accepts_nested_sequences():
    """Plain Python sequences are batched like the arrays NumPy makes of them."""
    np.testing.assert_array_equal(map_chunked(lambda a: a * 2.0 + 1.0, ([1.0, 2.0, 3.0],)), [3.0, 5.0, 7.0])
    pose, rest = [[0.0, 0.0, 0.45, 0.0, 0.0, 0.0]] * 3, [[0.0] * 6] * 3
    forces = batch_inverse_dynamics(tj.paper_robot(), pose, rest, rest)
    expected = batch_inverse_dynamics(tj.paper_robot(), np.asarray(pose), np.zeros((3, 6)), np.zeros((3, 6)))
    np.testing.assert_array_equal(forces, expected)


# --- small batches: one jitted call (batch.single_call) ------------------------------------------

@pytest.fixture()
def single_calls(monkeypatch):
    """Counts the calls of batch.single_call made through map_chunked."""
    from ttrs_jax import batch

    calls = []
    original = batch.single_call

    def spy(fn, batched, replicated=(), **kw):
        calls.append(int(np.shape(batched[0])[0]))
        return original(fn, batched, replicated, **kw)

    monkeypatch.setattr(batch, "single_call", spy)
    return calls


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_small_batches_take_one_call_and_equal_the_chunked_path(single_calls, dtype):
    """Up to SMALL_BATCH samples batch_inverse_dynamics(_detailed) takes the one-call path by
    itself; its numbers equal the chunked path's (chunks of 16 x odd, padded) and the vmap
    reference to round-off, in the robot's dtype, with no NaN, for N = 1 (a bucket of 80
    rows, 79 padded) to 1000."""
    robot = _robot().astype(dtype)
    poses, dots, ddots = _samples(1000, seed=7)
    ref = np.asarray(_REFERENCE(_robot(), poses, dots, ddots).actuator_forces)
    scale = np.max(np.abs(ref))
    tol = 1e-12 * scale if dtype == jnp.float64 else 2e-6 * scale
    for n in (1, 64, 65, 1000):  # buckets of 80, 80, 144, 1040 rows
        p, d, dd = poses[:n], dots[:n], ddots[:n]
        small = batch_inverse_dynamics(robot, p, d, dd)
        assert single_calls[-1] == n
        chunked = batch_inverse_dynamics(robot, p, d, dd, chunk_size=40)  # chunks of 48, padded
        assert small.shape == (n, 6) and small.dtype == np.dtype(dtype) and small.flags.writeable
        assert np.all(np.isfinite(small))
        np.testing.assert_allclose(small, chunked, rtol=0, atol=tol, err_msg=str(n))
        np.testing.assert_allclose(small, ref[:n], rtol=0, atol=1e-10 if dtype == jnp.float64 else 1e-5 * scale)
    assert single_calls == [1, 1, 64, 65, 1000]  # the chunked calls did not (n = 1: one chunk anyway)
    if dtype == jnp.float32:
        return
    detailed = batch_inverse_dynamics_detailed(robot, poses[:100], dots[:100], ddots[:100])
    chunked = batch_inverse_dynamics_detailed(robot, poses[:100], dots[:100], ddots[:100], chunk_size=40)
    assert single_calls[-1] == 100 and len(single_calls) == 6
    for name, a, b in zip(detailed._fields, detailed, chunked, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=tol if name == "actuator_forces" else 1e-5, err_msg=name)


def test_small_batch_path_is_chosen_only_where_it_applies(single_calls, monkeypatch):
    """Taken for N <= SMALL_BATCH without explicit devices (and with a chunk_size of at least N);
    progress then hears of all N at once; over SMALL_BATCH, with devices or with smaller chunks,
    the chunked path runs; map_chunked by itself never takes it."""
    from ttrs_jax import batch

    monkeypatch.setattr(batch, "SMALL_BATCH", 64)  # read at each call
    robot = _robot()
    poses, dots, ddots = _samples(65, seed=8)
    done = []
    small = batch_inverse_dynamics(robot, poses[:64], dots[:64], ddots[:64], progress=done.append)
    assert single_calls == [64] and done == [64]
    batch_inverse_dynamics(robot, poses[:10], dots[:10], ddots[:10], chunk_size=10)
    assert single_calls == [64, 10]
    big = batch_inverse_dynamics(robot, poses, dots, ddots)
    batch_inverse_dynamics(robot, poses[:10], dots[:10], ddots[:10], devices=jax.devices()[:1])
    map_chunked(lambda a: a * 2, (poses[:10],))
    assert single_calls == [64, 10]
    np.testing.assert_allclose(big[:64], small, rtol=0, atol=1e-10)


def test_small_batch_buckets_count_samples():
    """single_call pads single samples to p + 16 rows (p the power of two at or above N, at least
    64) and trajectories of T samples to the power of two at or above their count, at least the
    ceil(4096 / T) that hold 4096 samples, so that a single long trajectory is not padded to 80."""
    from ttrs_jax.batch import bucket_length

    assert [bucket_length(n) for n in (1, 64, 65, 100, 1000, 1024)] == [80, 80, 144, 144, 1040, 1040]
    assert [bucket_length(n, 50) for n in (1, 10, 82, 83, 128, 129)] == [82, 82, 82, 128, 128, 256]
    assert [bucket_length(n, 1000) for n in (1, 5, 6, 9)] == [5, 5, 8, 16]
    assert bucket_length(1, 5000) == 1
    assert [bucket_length(n, 50, min_samples=1) for n in (1, 10, 16, 17)] == [1, 16, 16, 32]


def test_trajectory_buckets_under_multi_output_fusion(monkeypatch):
    """With multi-output fusion (CPU), single_call pads trajectories to the power of two at or
    above their count only, without the 4096-sample floor."""
    from ttrs_jax import batch

    if jax.default_backend() != "cpu":
        pytest.skip("XLA's CPU compiler only")
    trajectories = np.zeros((10, 50, 6))

    def padded_trajectories():
        _, args = batch.single_call_executable(lambda a: a.sum(axis=(1, 2)), (trajectories,), item_samples=50)
        return args[-1].shape[1]

    monkeypatch.setattr(batch, "multi_output_fusion_active", lambda: False)
    assert padded_trajectories() == 82
    monkeypatch.setattr(batch, "multi_output_fusion_active", lambda: True)
    assert padded_trajectories() == 16


def test_single_call_packs_arrays_of_any_shape_and_dtype():
    """single_call packs the batched arrays into one host buffer per dtype and item size
    (floating ones cast to ``dtype``, others kept; items may be empty) and unpacks them inside the
    jitted call: every array arrives with its own shape, dtype and values in order, whatever the
    arrays' order."""
    from ttrs_jax.batch import single_call

    rng = np.random.default_rng(3)
    n = 7
    cube, counts, flat = rng.normal(size=(n, 2, 3)), np.arange(n, dtype=np.int32), rng.normal(size=n)
    empty = np.zeros((n, 3, 0))

    def fn(scale, cube, counts, flat, empty):
        assert cube.shape[1:] == (2, 3) and cube.dtype == jnp.float32 and counts.dtype == jnp.int32
        assert empty.shape[1:] == (3, 0)
        return {"total": scale * cube.sum(axis=(1, 2)) + counts + flat, "cube": cube,
                "repeated": jnp.broadcast_to(counts[:, None], (counts.shape[0], 4))}

    out = single_call(fn, (cube, counts, flat, empty), (jnp.float32(2.0),), dtype=np.float32)
    total, repeated = out["total"], out["repeated"]
    np.testing.assert_array_equal(out["cube"], cube.astype(np.float32))
    np.testing.assert_allclose(total, 2.0 * cube.sum(axis=(1, 2)) + counts + flat, rtol=1e-5)
    assert total.dtype == np.float32 and repeated.dtype == np.int32
    np.testing.assert_array_equal(repeated, np.repeat(counts[:, None], 4, axis=1))


def test_small_batch_program_is_not_split_over_threads(monkeypatch):
    """On a CPU, single_call's executables of fewer than 4096 samples are compiled with
    SINGLE_CALL_CPU_OPTIONS: none of the loops of batch_inverse_dynamics' closed-form model
    (100 samples, 144 rows) is split into tasks for XLA's thread pool. The same program with
    XLA's defaults, and the one of 5000 samples, have split loops (given two cores or more, else
    XLA splits nothing), and the forces are the same."""
    import re

    from ttrs_jax import batch

    if jax.default_backend() != "cpu":
        pytest.skip("XLA's CPU compiler only")
    forces = batch.forces_function()

    def split_loops(compiled):
        return re.findall(r'"outer_dimension_partitions":\["?\d', compiled.as_text())

    robot, samples = _robot(), _samples(100, seed=4)
    compiled, args = batch.single_call_executable(forces, samples, (robot,))
    assert split_loops(compiled) == []
    larger, _ = batch.single_call_executable(forces, _samples(5000, seed=5), (robot,))
    monkeypatch.setattr(batch, "SINGLE_CALL_CPU_OPTIONS", {})
    defaults, default_args = batch.single_call_executable(forces, samples, (robot,))
    if batch.usable_cores() >= 2:
        assert len(split_loops(defaults)) > 0 and len(split_loops(larger)) > 0
    np.testing.assert_allclose(np.asarray(compiled(*args)), np.asarray(defaults(*default_args)),
                               rtol=1e-13, atol=1e-12)


@pytest.mark.slow
def test_small_trajectory_batches_take_one_call(single_calls, sampled):
    """trajectory_metrics and parametric_trajectory_metrics of 5 x 40 samples take the one-call
    path by default and agree with the chunked path (2 trajectories per chunk) and with NumPy."""
    robot = _robot()
    expected = _numpy_metrics(robot, *sampled)
    small = trajectory_metrics(robot, *sampled)
    par = parametric_trajectory_metrics(robot, _family, _TIMES, _PARAMS)
    assert single_calls == [5, 5]
    chunked = trajectory_metrics(robot, *sampled, chunk_size=90)
    assert single_calls == [5, 5]
    for name, value in expected.items():
        for got in (small, par, chunked):
            np.testing.assert_allclose(getattr(got, name), value, rtol=1e-12, atol=1e-11, err_msg=name)
        assert getattr(small, name).dtype == getattr(chunked, name).dtype, name
    one = trajectory_metrics(robot, *(a[:1] for a in sampled))
    assert single_calls[-1] == 1
    np.testing.assert_allclose(one.peak_force, expected["peak_force"][:1], rtol=1e-12)
