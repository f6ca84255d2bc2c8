"""C export (ttrs_jax.export): the generated C99 code, compiled by the system compiler with
-Wall -Werror into a shared library loaded with ctypes, against the reference model
(inverse_dynamics_detailed, inverse_dynamics_from_joints, forward_kinematics) on an asymmetric
robot with friction; validity codes on valid and invalid samples; the translator's refusals."""

import ctypes
import re
import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import asymmetric_robot

import ttrs_jax as tj
from ttrs_jax import export
from ttrs_jax.linalg3 import det3

CC = shutil.which("cc")
CFLAGS = ["-O2", "-std=c99", "-Wall", "-Werror"]
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler")
README = Path(__file__).resolve().parents[1] / "README.md"

DRIVER = """#include <stddef.h>
#include "{p}_model.h"
typedef {t} real;
void batch_pose(int n, const real *x, real *Q, int *code) {{
  int i;
  for (i = 0; i < n; ++i) code[i] = {p}_inverse_dynamics(x + 18 * i, x + 18 * i + 6, x + 18 * i + 12, Q + 6 * i);
}}
void batch_joints(int n, const real *x, real *Q, int *code) {{
  int i;
  for (i = 0; i < n; ++i) code[i] = {p}_inverse_dynamics_joints(x + 18 * i, x + 18 * i + 6, x + 18 * i + 12, Q + 6 * i);
}}
void track_joints(int n, const real *x, real *state, real *u, real *Q, int *code) {{
  int i;
  for (i = 0; i < n; ++i) {{
    code[i] = {p}_inverse_dynamics_joints_warm(x + 18 * i, x + 18 * i + 6, x + 18 * i + 12, state, Q + 6 * i);
    u[3 * i] = state[0]; u[3 * i + 1] = state[1]; u[3 * i + 2] = state[2];
  }}
}}
void batch_fk(int n, const real *q, real *pose, real *u, int *code) {{
  int i;
  for (i = 0; i < n; ++i) code[i] = {p}_forward_kinematics(q + 6 * i, NULL, pose + 6 * i, u + 3 * i);
}}
"""


class Library:
    """The generated code compiled with DRIVER: NumPy in, NumPy out."""

    def __init__(self, folder: Path, float32: bool, prefix: str = "ttrs"):
        self.folder, self.dtype = folder, np.float32 if float32 else np.float64
        (folder / "driver.c").write_text(DRIVER.format(p=prefix, t="float" if float32 else "double"))
        so = folder / "libmodel.so"
        subprocess.run([CC, *CFLAGS, "-fPIC", "-shared", "-o", str(so), str(folder / f"{prefix}_model.c"),
                        str(folder / "driver.c"), "-lm"], check=True, capture_output=True)
        self.lib = ctypes.CDLL(str(so))

    def _call(self, name, n, *arrays):
        ptrs = [a.ctypes.data_as(ctypes.c_void_p) for a in arrays]
        getattr(self.lib, name)(ctypes.c_int(n), *ptrs)

    def _inputs(self, *columns):
        return np.ascontiguousarray(np.concatenate([np.asarray(c) for c in columns], axis=1), self.dtype)

    def pose(self, poses, dots, ddots):
        x = self._inputs(poses, dots, ddots)
        n = x.shape[0]
        forces, codes = np.zeros((n, 6), self.dtype), np.zeros(n, np.int32)
        self._call("batch_pose", n, x, forces, codes)
        return forces, codes

    def joints(self, q, qd, qdd):
        x = self._inputs(q, qd, qdd)
        n = x.shape[0]
        forces, codes = np.zeros((n, 6), self.dtype), np.zeros(n, np.int32)
        self._call("batch_joints", n, x, forces, codes)
        return forces, codes

    def track(self, q, qd, qdd, u0):
        x = self._inputs(q, qd, qdd)
        n = x.shape[0]
        state = np.array(u0, self.dtype)
        u, forces, codes = np.zeros((n, 3), self.dtype), np.zeros((n, 6), self.dtype), np.zeros(n, np.int32)
        self._call("track_joints", n, x, state, u, forces, codes)
        return u, forces, codes

    def fk(self, q, u_fill=np.nan):
        q = self._inputs(q)
        n = q.shape[0]
        pose, u, codes = np.zeros((n, 6), self.dtype), np.full((n, 3), u_fill, self.dtype), np.zeros(n, np.int32)
        self._call("batch_fk", n, q, pose, u, codes)
        return pose, u, codes


@pytest.fixture(scope="module")
def robot():
    return asymmetric_robot()


@pytest.fixture(scope="module")
def lib64(robot, tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler")
    folder = tmp_path_factory.mktemp("export64") / "model"
    export.export_c(robot, folder, source="asymmetric.toml")
    return Library(folder, float32=False)


@pytest.fixture(scope="module")
def lib32(robot, tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler")
    folder = tmp_path_factory.mktemp("export32") / "model"
    export.export_c(robot, folder, float32=True)
    return Library(folder, float32=True)


detailed = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))


@pytest.fixture(scope="module")
def samples(robot):
    """10,000 random valid samples inside the workspace, with rotation, speed and acceleration."""
    rng = np.random.default_rng(7)
    n = 10_000
    poses = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0.3, 0.6, n),
                             rng.uniform(-0.4, 0.4, (n, 3))])
    dots, ddots = rng.normal(size=(n, 6)), 5.0 * rng.normal(size=(n, 6))
    ref = detailed(robot, poses, dots, ddots)
    assert np.all(np.asarray(ref.valid))
    return poses, dots, ddots, ref


def _singular_pose(robot):
    """A reachable pose with rods up where det A_u changes sign (bisection on psi)."""

    @jax.jit
    def det(psi):
        pose = jnp.array([0.0, 0.0, 0.45, psi, 0.0, 0.0])
        state = tj.joint_kinematics(robot, pose, jnp.zeros(6), jnp.zeros(6))
        return det3(tj.constraint_jacobian(robot, state.joints)[:, 6:])

    lo, hi = -1.46, -1.43
    assert np.sign(det(lo)) != np.sign(det(hi))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.sign(det(mid)) == np.sign(det(lo)) else (lo, mid)
    return np.array([0.0, 0.0, 0.45, lo, 0.0, 0.0])


def _rod_horizontal_pose(robot, cosine):
    """A pose (no rotation) where rod 1's cos u_1 is ``cosine`` (translation along e_1)."""
    d1, a1 = float(robot.base_angles[0]), float(robot.platform_angles[0])
    p_e = float(robot.platform_radius) * np.cos(a1 - d1)
    t = float(robot.base_radius) - float(robot.rod_length) * cosine - p_e
    return np.array([t * np.cos(d1), t * np.sin(d1), 0.45, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def invalid_samples(robot):
    """Samples of every kind: out of reach (wide random poses), a rod within sin u < 1e-3 of
    horizontal, a singular multiplier system, NaN and inf inputs, plus valid ones near them."""
    rng = np.random.default_rng(3)
    n = 3000
    poses = np.column_stack([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.3, 0.6, n),
                             rng.uniform(-0.8, 0.8, (n, 3))])
    special = [_rod_horizontal_pose(robot, 1 - 2e-7), _rod_horizontal_pose(robot, 1 - 1e-5),
               _singular_pose(robot), np.array([0.0, 0.0, 0.45, -1.3, 0.0, 0.0])]
    poses = np.concatenate([poses, special, [[0.0, np.nan, 0.45, 0, 0, 0]] * 3])
    n = poses.shape[0]
    dots, ddots = rng.normal(size=(n, 6)), 5.0 * rng.normal(size=(n, 6))
    dots[-2, 4] = np.inf
    ddots[-1, 0] = -np.inf
    poses[-2:, 1] = 0.0
    return poses, dots, ddots


def _relative(a, b):
    """Per sample: max_j |a_j - b_j| / max_j |b_j|."""
    return np.max(np.abs(a - b), axis=1) / np.max(np.abs(b), axis=1)


@needs_cc
def test_pose_form_equals_reference_float64(lib64, samples):
    poses, dots, ddots, ref = samples
    forces, codes = lib64.pose(poses, dots, ddots)
    assert np.all(codes == 0)
    assert np.max(_relative(forces, np.asarray(ref.actuator_forces))) < 1e-12


@needs_cc
def test_validity_codes_agree_on_invalid_samples(robot, lib64, invalid_samples):
    poses, dots, ddots = invalid_samples
    ref = detailed(robot, np.nan_to_num(poses), dots, ddots)
    finite = np.all(np.isfinite(np.concatenate([poses, dots, ddots], axis=1)), axis=1)
    expected = np.asarray(jax.vmap(export.validity_code)(ref, finite))
    forces, codes = lib64.pose(poses, dots, ddots)
    np.testing.assert_array_equal(codes, expected)
    # every kind is present, and 0 exactly where the reference says valid
    assert set(np.unique(codes)) == {0, 1, 2, 3, 5}
    np.testing.assert_array_equal(codes[finite] == 0, np.asarray(ref.valid)[finite])
    assert list(codes[-7:-3]) == [2, 0, 3, 0]  # rod at sin 6e-4 / 4e-3; singular / beside it
    ok = codes == 0
    assert np.max(_relative(forces[ok], np.asarray(ref.actuator_forces)[ok])) < 1e-9
    assert np.all(np.isfinite(forces[codes != 5]))


@pytest.mark.slow  # its own export and compilation (about 20 s)
@needs_cc
def test_pose_form_float32(robot, lib32, samples, invalid_samples):
    poses, dots, ddots, ref = samples
    forces, codes = lib32.pose(poses, dots, ddots)
    assert forces.dtype == np.float32
    assert np.all(codes == 0)
    reference = np.asarray(ref.actuator_forces)
    error = _relative(forces.astype(np.float64), reference)
    # Outside the friction smoothing band (|qd| > 10 v_s) the float32 code is within 1e-5 of the
    # float64 model; inside it, tanh(qd / v_s) amplifies the velocity's round-off by 1 / v_s, and
    # the code is as accurate as JAX's own float32 model.
    speeds = np.abs(np.asarray(ref.joint_state.joint_velocities)[:, :6])
    outside = np.all(speeds > 10 * float(robot.friction_smoothing_velocity), axis=1)
    assert outside.sum() > 9000 and np.max(error[outside]) < 1e-5
    r32 = robot.astype(jnp.float32)
    jax32 = jax.jit(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0)))(
        r32, *(np.asarray(a, np.float32) for a in (poses, dots, ddots)))
    jax_error = _relative(np.asarray(jax32, np.float64), reference)
    assert np.max(error) < max(1e-5, 2 * np.max(jax_error))
    # codes agree away from the thresholds (float32 round-off can move a sample across them)
    poses, dots, ddots = invalid_samples
    ref = detailed(robot, np.nan_to_num(poses), dots, ddots)
    finite = np.all(np.isfinite(np.concatenate([poses, dots, ddots], axis=1)), axis=1)
    expected = np.asarray(jax.vmap(export.validity_code)(ref, finite))
    _, codes = lib32.pose(poses, dots, ddots)
    cosines = np.max(np.abs(np.asarray(ref.joint_state.rod_cosines)), axis=1)
    sines = np.min(np.asarray(ref.joint_state.rod_sines), axis=1)
    cond = np.asarray(ref.conditioning)
    clear = ((np.abs(cosines - 1) > 1e-4) & (np.abs(np.log(sines / 1e-3)) > 0.1)
             & (np.abs(np.log(np.maximum(cond, 1e-300) / 1e-6)) > 1.0)) | ~finite
    assert clear.sum() > 2900
    np.testing.assert_array_equal(codes[clear], expected[clear])


def _joint_inputs(samples, count):
    poses, dots, ddots, ref = samples
    state = ref.joint_state
    return (np.asarray(state.joints)[:count, :6], np.asarray(state.joint_velocities)[:count, :6],
            np.asarray(state.joint_accelerations)[:count, :6], np.asarray(ref.actuator_forces)[:count])


@needs_cc
def test_joint_form_equals_inverse_dynamics_from_joints(robot, lib64, samples):
    q, qd, qdd, pose_forces = _joint_inputs(samples, 4000)
    fk = jax.jit(jax.vmap(tj.forward_kinematics, (None, 0)))(robot, q)
    ref = jax.jit(jax.vmap(tj.inverse_dynamics_from_joints, (None, 0, 0, 0)))(robot, fk.joints, qd, qdd)
    expected = np.asarray(jax.vmap(export.validity_code, (0, None, 0))(ref, True, fk.converged))
    forces, codes = lib64.joints(q, qd, qdd)
    np.testing.assert_array_equal(codes, expected)
    assert np.mean(codes == 0) > 0.99  # the cold start reaches nearly every pose of the workspace
    ok = codes == 0
    assert np.max(_relative(forces[ok], np.asarray(ref.actuator_forces)[ok])) < 1e-12
    assert np.max(_relative(forces[ok], pose_forces[ok])) < 1e-10  # and the pose form
    # actuated joints that no assembly closes: NO_ASSEMBLY; NaN: NONFINITE_INPUT
    far = q[:3].copy()
    far[:, 3] += 0.5
    nan = q[:1].copy()
    nan[0, 2] = np.nan
    _, codes = lib64.joints(np.concatenate([far, nan]), qd[:4], qdd[:4])
    assert list(codes) == [4, 4, 4, 5]


@needs_cc
def test_warm_joint_form_tracks_a_motion(robot, lib64):
    """1 kHz motion, 4 Newton steps per cycle from the last passive angles: the pose form's forces."""
    from helpers import wobble

    t = np.arange(0.0, 0.5, 1e-3)
    poses, dots, ddots = tj.sample_trajectory(lambda s: wobble(s, 2.0), t)
    ref = detailed(robot, poses, dots, ddots)
    state = ref.joint_state
    q, qd, qdd = (np.asarray(a)[:, :6] for a in (state.joints, state.joint_velocities, state.joint_accelerations))
    _, u0, code = lib64.fk(q[:1])
    assert code[0] == 0
    np.testing.assert_allclose(u0[0], np.asarray(state.joints)[0, 6:], atol=1e-12)
    u, forces, codes = lib64.track(q, qd, qdd, u0[0])
    assert np.all(codes == 0)
    np.testing.assert_allclose(u, np.asarray(state.joints)[:, 6:], atol=1e-12)
    assert np.max(_relative(forces, np.asarray(ref.actuator_forces))) < 1e-11
    # a bad sample leaves the state alone: the next good one is tracked again
    q_bad = q[:3].copy()
    q_bad[1, 0] = np.nan
    q_bad[2] = q[1]
    u, _, codes = lib64.track(q_bad, qd[:3], qdd[:3], u0[0])
    assert list(codes) == [0, 5, 0]
    np.testing.assert_array_equal(u[1], u[0])
    np.testing.assert_allclose(u[2], np.asarray(state.joints)[1, 6:], atol=1e-12)


@needs_cc
def test_forward_kinematics_equals_reference(robot, lib64, samples):
    poses = samples[0][:2000]
    q = np.asarray(samples[3].joint_state.joints)[:2000, :6]
    fk = jax.jit(jax.vmap(tj.forward_kinematics, (None, 0)))(robot, q)
    pose, u, codes = lib64.fk(q)
    np.testing.assert_array_equal(codes == 0, np.asarray(fk.converged))
    ok = codes == 0
    assert ok.mean() > 0.99
    np.testing.assert_allclose(pose[ok], np.asarray(fk.pose)[ok], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pose[ok], poses[ok], rtol=0, atol=1e-10)
    np.testing.assert_allclose(u[ok], np.asarray(fk.joints)[ok, 6:], rtol=0, atol=1e-12)
    bad = q[:2].copy()
    bad[:, 3] += 0.5
    _, u, codes = lib64.fk(bad, u_fill=-7.0)
    assert list(codes) == [4, 4] and np.all(u == -7.0)  # u untouched when not converged


@needs_cc
def test_generated_code_has_no_mutable_state_nor_heap(lib64):
    source = (lib64.folder / "ttrs_model.c").read_text()
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", source)
    for line in source.splitlines():
        if line.startswith("static "):  # only constants and functions at file scope
            assert line.startswith("static const ") or "(" in line, line
    nm = shutil.which("nm")
    if nm:
        obj = lib64.folder / "model.o"
        subprocess.run([CC, *CFLAGS, "-c", "-o", str(obj), str(lib64.folder / "ttrs_model.c")], check=True)
        symbols = subprocess.run([nm, str(obj)], capture_output=True, text=True, check=True).stdout
        writable = [s for s in symbols.splitlines() if s.split()[-2:][0] in "BbDdCGgSs"]
        assert writable == []
    header = (lib64.folder / "ttrs_model.h").read_text()
    assert "from the robot file asymmetric.toml" in header and f"ttrs_jax {tj.__version__}" in header
    for signature in export.C_API.splitlines():
        assert signature in header
        assert signature in (lib64.folder / "README").read_text()
    assert ("int ttrs_inverse_dynamics(const double pose[6], const double pose_dot[6], "
            "const double pose_ddot[6], double Q[6]);") in header


@needs_cc
def test_readme_c_example_compiles_and_runs(lib64):
    text = README.read_text()
    section = text.split("## Use the model in a controller", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```c\n(.*?)```", section, re.S).group(1)
    (lib64.folder / "example.c").write_text(code)
    exe = lib64.folder / "example"
    subprocess.run([CC, *CFLAGS, "-o", str(exe), str(lib64.folder / "example.c"),
                    str(lib64.folder / "ttrs_model.c"), "-lm"], check=True, capture_output=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    assert out.startswith("Q =")


def test_numpy_translation_equals_the_model(robot, samples):
    """The translator on NumPy arrays (the benchmark's vectorised peer) reproduces the jaxpr."""
    poses, dots, ddots, ref = samples
    closed = export.inverse_dynamics_jaxpr(robot)
    columns = [np.ascontiguousarray(a[:2000, k]) for a in (poses, dots, ddots) for k in range(6)]
    out = export.evaluate_jaxpr(closed, columns, export.NumpyBackend())
    forces = np.stack(out[:6], axis=1)
    assert np.max(_relative(forces, np.asarray(ref.actuator_forces)[:2000])) < 1e-12
    np.testing.assert_array_equal(out[6], 0.0)


def test_unknown_primitive_is_refused():
    pytest.importorskip("casadi")
    closed = jax.make_jaxpr(lambda x: jax.lax.erf(x) * 2.0)(0.0)
    with pytest.raises(export.UnsupportedPrimitiveError, match="primitive 'erf'"):
        export.casadi_function(closed, "f", (1,), (1,))
    with pytest.raises(export.UnsupportedPrimitiveError, match="primitive 'erf'"):
        export.evaluate_jaxpr(closed, [np.zeros(3)], export.NumpyBackend())
    # a per-sample array (the translator works on scalars) is refused too, not mistranslated
    closed = jax.make_jaxpr(lambda x: jnp.sum(jnp.stack([x, 2.0 * x]) ** 2))(0.0)
    with pytest.raises(export.UnsupportedPrimitiveError, match="non-scalar"):
        export.casadi_function(closed, "g", (1,), (1,))
    # constants are evaluated by JAX whatever their primitive
    closed = jax.make_jaxpr(lambda x: x * jax.lax.erf(jnp.float64(0.5)))(0.0)
    assert export.evaluate_jaxpr(closed, [np.ones(2)], export.NumpyBackend())[0][0] == pytest.approx(
        0.5204998778130465, rel=1e-15)


def test_export_arguments_are_checked(robot, tmp_path):
    with pytest.raises(tj.InputError, match="not a C identifier"):
        export.export_c(robot, tmp_path / "a", prefix="9lives")
    with pytest.raises(tj.InputError, match="is a file"):
        (tmp_path / "file").write_text("")
        export.export_c(robot, tmp_path / "file")
    with pytest.raises(tj.InputError, match="float32 numbers"):
        export.export_c(robot.astype(jnp.float32), tmp_path / "b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_failed_export_leaves_no_partial_folder(robot, tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(export, "generate_c", fail)
    with pytest.raises(RuntimeError):
        export.export_c(robot, tmp_path / "new" / "model")
    assert list(tmp_path.iterdir()) == []
    old = tmp_path / "old"
    old.mkdir()
    (old / "ttrs_model.c").write_text("previous")
    with pytest.raises(RuntimeError):
        export.export_c(robot, old)
    assert [p.name for p in old.iterdir()] == ["ttrs_model.c"]
    assert (old / "ttrs_model.c").read_text() == "previous"


@pytest.mark.slow  # its own export and compilation (about 20 s)
@needs_cc
def test_cli_export_c(tmp_path, capsys):
    from ttrs_jax.cli import main

    robot_file = Path(tj.__file__).parent / "data" / "paper_robot.toml"
    out = tmp_path / "model"
    argv = ["export", "c", "--robot", str(robot_file), "--out-dir", str(out), "--prefix", "arm2", "--float32"]
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["README", "arm2_model.c", "arm2_model.h"]
    header = (out / "arm2_model.h").read_text()
    assert ("int arm2_inverse_dynamics(const float pose[6], const float pose_dot[6], "
            "const float pose_ddot[6], float Q[6]);") in header
    assert "#define ARM2_OK 0" in header and "from the robot file paper_robot.toml" in header
    subprocess.run([CC, *CFLAGS, "-c", "-o", str(tmp_path / "m.o"), str(out / "arm2_model.c")], check=True)
    capsys.readouterr()
    for bad, message in (
        (["--robot", str(tmp_path / "missing.toml"), "--out-dir", str(tmp_path / "x")], "no such robot file"),
        (["--robot", str(robot_file), "--out-dir", str(tmp_path / "x"), "--prefix", "a-b"], "not a C identifier"),
        (["--robot", str(robot_file), "--out-dir", str(out / "README")], "is a file"),
        (["--robot", str(robot_file), "--out-dir", str(tmp_path / "x"), "--fk-iterations", "0"], "--fk-iterations"),
    ):
        assert main(["export", "c", *bad]) == 1
        err = capsys.readouterr().err
        assert err.startswith("ttrs: error:") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "x").exists()


def _primitive_zoo(x, y):
    """Scalars through the primitives the translator handles besides the model's own."""
    i = jnp.asarray(x * 3.0, jnp.int32)  # truncation toward zero
    branch = jax.lax.cond(x > y, lambda a: jnp.sin(a) * 2.0, lambda a: jnp.cos(a) - 1.0, x)
    looped = jax.lax.fori_loop(0, 3, lambda k, a: a * 0.5 + y, x)
    return (jnp.round(x * 2.0), jax.lax.round(x * 2.0, jax.lax.RoundingMethod.AWAY_FROM_ZERO),
            jnp.floor(x), jnp.ceil(x), jnp.sign(x), jnp.clip(x, -0.3, 0.4), i.astype(x.dtype),
            jax.lax.select_n(jnp.clip(i, 0, 2), x, y, x * y), x ** -3, jnp.where((x > 0) & ~(y > 0), x, y),
            branch, looped, jnp.arctan2(x, y), jnp.exp(-x * x))


def test_translated_primitives_equal_jax():
    casadi = pytest.importorskip("casadi")
    x = np.concatenate([np.array([0.25, 0.75, 1.25, -0.25, -0.75, 0.5, -1.5, 0.2499999999999999]),
                        np.random.default_rng(0).uniform(-2, 2, 200)])
    y = np.random.default_rng(1).uniform(-2, 2, x.size)
    x[x == 0] = 0.1
    expected = [np.asarray(e) for e in jax.vmap(_primitive_zoo)(x, y)]
    closed = jax.make_jaxpr(_primitive_zoo)(0.0, 0.0)
    outs = export.evaluate_jaxpr(closed, [x, y], export.NumpyBackend())
    for k, (out, exp) in enumerate(zip(outs, expected, strict=True)):
        np.testing.assert_allclose(np.broadcast_to(out, exp.shape), exp, rtol=1e-15, atol=0, err_msg=str(k))
    fn = export.casadi_function(closed, "zoo", (1, 1), (1,) * len(expected))
    for j in range(x.size):
        values = [float(v) for v in fn(x[j], y[j])]
        np.testing.assert_allclose(values, [e[j] for e in expected], rtol=1e-15, atol=0, err_msg=str(j))
    assert casadi is not None


THREADS = r"""#define _POSIX_C_SOURCE 200112L
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include "ttrs_model.h"
#define N 2000
typedef struct { double q0, Q[N][6]; double u[3]; int bad; } job;
static void *track(void *arg) {  /* a slow sine on q1..q6 around a valid configuration, warm state per job */
  job *j = arg; int i, k;
  double pose[6] = {0, 0, 0.45, 0, 0, 0}, v[6] = {0}, a[6] = {0}, q[6], Q[6];
  for (i = 0; i < N; ++i) {
    for (k = 0; k < 6; ++k) q[k] = (k < 3 ? 0.0 : 0.3) + j->q0 * sin(0.001 * i + k);
    if (i == 0 && ttrs_forward_kinematics(q, NULL, pose, j->u) != 0) j->bad++;
    if (ttrs_inverse_dynamics_joints_warm(q, v, a, j->u, Q) != 0) j->bad++;
    for (k = 0; k < 6; ++k) j->Q[i][k] = Q[k];
  }
  return NULL;
}
static job jobs[4];
int main(void) {
  pthread_t t[4]; int r, i, k;
  for (r = 0; r < 4; ++r) { jobs[r].q0 = 0.002 * (r % 2 + 1); jobs[r].bad = 0; }
  for (r = 0; r < 2; ++r) track(&jobs[r]);                        /* sequential: reference */
  for (r = 2; r < 4; ++r) pthread_create(&t[r], NULL, track, &jobs[r]);   /* concurrent */
  for (r = 2; r < 4; ++r) pthread_join(t[r], NULL);
  for (r = 0; r < 4; ++r) if (jobs[r].bad) { printf("invalid samples in job %d\n", r); return 1; }
  for (r = 0; r < 2; ++r) for (i = 0; i < N; ++i) for (k = 0; k < 6; ++k)
    if (jobs[r].Q[i][k] != jobs[r + 2].Q[i][k]) { printf("job %d differs at %d\n", r, i); return 1; }
  printf("ok\n");
  return 0;
}
"""


@needs_cc
def test_concurrent_calls_equal_sequential_ones(lib64):
    """Reentrant: two threads, each with its own warm state, get the sequential results bit for bit."""
    (lib64.folder / "threads.c").write_text(THREADS)
    exe = lib64.folder / "threads"
    subprocess.run([CC, *CFLAGS, "-pthread", "-o", str(exe), str(lib64.folder / "threads.c"),
                    str(lib64.folder / "ttrs_model.c"), "-lm"], check=True, capture_output=True)
    done = subprocess.run([str(exe)], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout == "ok\n", done.stdout
