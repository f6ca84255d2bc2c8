"""Full payload inertial parameters with the continuous-mass model (issue 4, method step 7).

Synthetic logs are made by the continuous-mass model (:func:`ttrs_jax.rigid_body_inverse_dynamics`,
slender rods and a thin plate, which the lumped model replaces exactly, plus a payload with a
known centre-of-mass offset and inertia tensor): 1 kHz, encoders quantised to 1 um, force noise
N(0, 0.2^2) N. Oracles: the truth used to make the log, the continuous model itself (regressor
exactness), the Cramer-Rao bound from the exact joint states.
"""

import argparse
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from helpers import asymmetric_robot, normal_equations, wobble

import ttrs_jax as tj
from identification import exciting_trajectory, identify, regressor, true_test_robot
from identification import payload_inertia as pli
from identification.filtering import trim_samples
from identification.log import MotionLog
from ttrs_jax.io import InputError, write_csv
from ttrs_jax.parameters import PARAMETER_NAMES, parameter_vector
from ttrs_jax.workspace import check_results

RATE = 1000.0
NOISE = 0.2
COM = np.array([0.02, -0.015, 0.03])  # m, platform frame, from o
INERTIA = np.array([[4e-3, 3e-4, -2e-4], [3e-4, 3e-3, 1e-4], [-2e-4, 1e-4, 2e-3]])  # about COM


def _bodies(robot, com=COM, inertia=INERTIA):
    return dataclasses.replace(tj.slender_bodies(robot), payload_com=jnp.asarray(com),
                               payload_inertia=jnp.asarray(inertia))


def simulate_rigid_log(robot, times, trajectory=exciting_trajectory, seed=0):
    """A log made by the continuous-mass model (payload with COM offset and inertia), quantised
    encoders and Gaussian force noise; also the exact joint states."""

    @jax.jit
    def batch(tt):
        p, dp, ddp = tj.sample_trajectory(trajectory, tt)
        return jax.vmap(tj.rigid_body_inverse_dynamics_detailed, (None, None, 0, 0, 0))(
            robot, _bodies(robot), p, dp, ddp)

    result = batch(jnp.asarray(times))
    check_results(result, times, "synthetic trajectory")
    state = result.joint_state
    joints = np.round(np.asarray(state.joints[:, :6]) / 1e-6) * 1e-6
    rng = np.random.default_rng(seed)
    forces = np.asarray(result.actuator_forces) + NOISE * rng.standard_normal((times.size, 6))
    exact = {"q": np.asarray(state.joints[:, :6]), "qd": np.asarray(state.joint_velocities[:, :6]),
             "qdd": np.asarray(state.joint_accelerations[:, :6])}
    return MotionLog(times=times, joints=joints, forces=forces, poses=None,
                     source="synthetic"), exact


@pytest.fixture(scope="module")
def truth():
    return true_test_robot()


@pytest.fixture(scope="module")
def pi_true(truth):
    return np.asarray(pli.pi_from_body(truth.payload_mass, COM, INERTIA))


@pytest.fixture(scope="module")
def exciting(truth):
    times = np.arange(4000) / RATE
    log, exact = simulate_rigid_log(truth, times, seed=3)
    return log, exact, identify(log, tj.paper_robot(), payload_inertia=True)


@pytest.fixture(scope="module")
def helix(truth):
    times = np.arange(0.0, float(tj.HELIX_DURATION), 1.0 / RATE)
    log, _ = simulate_rigid_log(truth, times, trajectory=tj.paper_helix, seed=5)
    return identify(log, tj.paper_robot(), payload_inertia=True)


def test_conversions_round_trip():
    pi = pli.pi_from_body(0.7, COM, INERTIA)
    m, c, i_c = pli.body_from_pi(pi)
    np.testing.assert_allclose(float(m), 0.7)
    np.testing.assert_allclose(np.asarray(c), COM, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(i_c), INERTIA, rtol=1e-12, atol=1e-15)
    # parallel-axis theorem: I_zz about o = I_zz about the COM + m (c_x^2 + c_y^2)
    np.testing.assert_allclose(float(pi[9]), INERTIA[2, 2] + 0.7 * (COM[0] ** 2 + COM[1] ** 2))


def test_joint_model_equals_continuous_model_and_is_linear():
    """Y_payload pi + lumped (sliders, rod, platform, friction) = the continuous-mass model with a
    full payload, for a non-symmetric robot; Q is linear in pi (two bodies = the sum of their pi);
    Y_payload's mass column is the lumped payload's (a point mass at o); the pose recovered from
    the joints matches the trajectory's."""
    robot = asymmetric_robot()
    poses, dposes, ddposes = tj.sample_trajectory(wobble, jnp.linspace(0.1, 2.0, 4))
    state = jax.vmap(tj.joint_kinematics, (None, 0, 0, 0))(robot, poses, dposes, ddposes)
    args = (state.joints, state.joint_velocities[:, :6], state.joint_accelerations[:, :6])
    batch = (None, 0, 0, 0)
    rng = np.random.default_rng(1)
    pis = []
    for _ in range(2):
        a = rng.normal(size=(3, 3))
        pis.append(np.asarray(pli.pi_from_body(
            rng.uniform(0.3, 2.0), rng.uniform(-0.04, 0.04, 3), 1e-3 * (a @ a.T + np.eye(3)))))
    pis.append(pis[0] + pis[1])  # two payloads together: their pi add

    @jax.jit  # one compilation for everything
    def evaluate(pis):
        def continuous(pi):
            m, c, i_c = pli.body_from_pi(pi)
            body = dataclasses.replace(_bodies(robot, c, i_c), payload_mass=m)
            return jax.vmap(tj.rigid_body_inverse_dynamics, (None, None, 0, 0, 0))(
                robot, body, poses, dposes, ddposes)

        return (jax.vmap(pli.pose_from_joints, batch)(robot, *args),
                jax.vmap(pli.payload_regressor_from_joints, batch)(robot, *args),
                jax.vmap(regressor, batch)(robot, *args)[0], jax.vmap(continuous)(pis))

    back, y_p, y_l, q = evaluate(jnp.asarray(np.stack(pis)))
    for got, want in zip(back, (poses, dposes, ddposes), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9, atol=1e-10)
    y_p, y_l = np.asarray(y_p), np.asarray(y_l)
    np.testing.assert_allclose(y_p[:, :, 0], y_l[:, :, PARAMETER_NAMES.index("payload")],
                               rtol=1e-9, atol=1e-9)
    theta = np.asarray(parameter_vector(robot))
    rest = y_l[:, :, list(pli.LUMPED_COLUMNS)] @ theta[list(pli.LUMPED_COLUMNS)] + float(
        robot.platform_mass) * y_l[:, :, pli.PLATFORM_INDEX]
    for pi, forces in zip(pis, np.asarray(q), strict=True):
        np.testing.assert_allclose(rest + y_p @ pi, forces, rtol=1e-9, atol=1e-9)
    assert np.abs(y_p[:, :, 4:]).max() > 1e-2  # the inertia columns are really exercised


def test_exciting_log_identifies_mass_com_and_inertia(exciting, truth, pi_true):
    log, exact, result = exciting
    p = result.payload_inertia
    assert p.unidentifiable == () and p.rank == pli.N_JOINT
    z = (p.pi - pi_true) / p.pi_std
    assert np.all(np.abs(z) < 3), z
    m, c, i_c = pli.body_from_pi(pi_true)
    assert abs(p.mass - float(m)) < 3 * p.mass_std
    assert np.all(np.abs(p.com - COM) < 3 * p.com_std)
    assert np.all(np.abs(p.inertia - INERTIA) < 3 * p.inertia_std)
    # informative on a fast motion: mass to ~13 %, COM to a few mm, products of inertia to ~1e-4
    assert p.mass_std < 0.2 and np.all(p.com_std < 5e-3)
    assert np.all(p.pi_std[1:4] < 5e-4) and np.all(p.pi_std[[5, 6, 8]] < 1e-4)
    assert p.physically_consistent is True
    # the other 19 parameters, estimated jointly, are right too
    true19 = np.asarray(parameter_vector(truth))[list(pli.LUMPED_COLUMNS)]
    assert np.all(np.abs(p.theta[:19] - true19) < 4 * p.std[:19])
    # held-out forces to the noise
    assert np.all(p.validation_rms < 1.1 * NOISE)
    # std close to the Cramer-Rao bound from the exact joint states of the fit segment
    trim = trim_samples(RATE, result.cutoff)
    fit = slice(trim, trim + result.samples_fit)
    normal = pli.accumulate_joint(tj.paper_robot(), exact["q"][fit], exact["qd"][fit],
                                  exact["qdd"][fit], log.forces[fit], chunk_size=2048)
    crb = np.sqrt(np.diag(np.linalg.inv(normal.gram.sum(axis=0) / NOISE**2)))
    ratio = p.std / crb
    assert np.all((ratio > 0.85) & (ratio < 1.2)), ratio


def test_option_leaves_the_lumped_estimate_unchanged(exciting):
    log, _, with_payload = exciting
    plain = identify(log, tj.paper_robot())
    assert plain.payload_inertia is None
    for field in ("theta", "theta_linear", "std", "relative_std", "noise_std", "residual_rms"):
        np.testing.assert_array_equal(getattr(plain.estimate, field),
                                      getattr(with_payload.estimate, field))
    np.testing.assert_array_equal(plain.validation_rms, with_payload.validation_rms)
    with pytest.raises(InputError, match="payload radius"):
        identify(log, tj.paper_robot(), payload_inertia=True, payload_radius=-0.1)


def test_pure_translation_names_the_inertia_unidentifiable(helix, pi_true):
    """Paper's helix: the platform never rotates, so the inertia tensor is not seen at all; the
    mass and first moments (gravity and acceleration moments about o) still are."""
    p = helix.payload_inertia
    assert set(p.unidentifiable) == {"I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz"}
    np.testing.assert_array_equal(p.pi[4:], 0.0)  # the input file's point mass: not invented
    assert np.all(np.isinf(p.pi_std[4:])) and np.all(np.isnan(p.inertia))
    assert np.all(np.isinf(p.inertia_std)) and p.physically_consistent is None
    ok = np.isfinite(p.pi_std)
    assert np.all(np.abs(p.pi[ok] - pi_true[ok]) < 3 * p.pi_std[ok])
    assert np.all(np.abs(p.com - COM) < 3 * p.com_std)
    assert "m" in p.poorly_determined  # honest: 0.27 kg std at the helix's speeds


def test_helix_file_states_nan_inertia_and_loads(helix, tmp_path):
    from identification import write_robot_file

    write_robot_file(helix, tmp_path / "helix.toml")
    tj.load_robot(tmp_path / "helix.toml")
    table = tomllib.loads((tmp_path / "helix.toml").read_text())["identification"]["payload_inertia"]
    assert set(table["unidentifiable"]) == {"I_xx", "I_xy", "I_xz", "I_yy", "I_yz", "I_zz"}
    assert np.all(np.isnan(table["inertia"])) and np.all(np.isinf(table["inertia_std"]))
    assert "physically_consistent" not in table and np.all(np.isfinite(table["com"]))


def test_cli_writes_the_payload_table(exciting, tmp_path):
    from identification.cli import register

    log, _, _ = exciting
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    write_csv(tmp_path / "log.csv", cols, fmt="%.10g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    out, report = tmp_path / "identified.toml", tmp_path / "report"
    parser = argparse.ArgumentParser(prog="ttrs")
    register(parser.add_subparsers(dest="command", required=True))
    base = ["identify", str(tmp_path / "log.csv"), "--robot", str(tmp_path / "robot.toml"),
            "--out", str(out), "--no-progress"]
    with pytest.raises(InputError, match="--payload-radius needs --payload-inertia"):
        args = parser.parse_args(base + ["--payload-radius", "0.1"])
        args.func(args)
    args = parser.parse_args(base + ["--report", str(report), "--payload-inertia"])
    assert args.func(args) == 0
    tj.load_robot(out)  # still a robot file
    data = tomllib.loads(out.read_text())
    table = data["identification"]["payload_inertia"]
    assert table["parameters"] == list(pli.PI_NAMES)
    assert len(table["pi"]) == len(table["std"]) == 10
    assert np.shape(table["com"]) == (3,) and np.shape(table["inertia"]) == (3, 3)
    assert np.shape(table["inertia_std"]) == (3, 3) and table["unidentifiable"] == []
    assert abs(table["mass"] - 0.8) < 3 * table["mass_std"]
    assert np.all(np.abs(np.asarray(table["com"]) - COM) < 3 * np.asarray(table["com_std"]))
    assert math.isclose(table["platform_mass_assumed"], float(tj.paper_robot().platform_mass))
    assert set(data["masses"]) == {"horizontal_sliders", "vertical_sliders", "rod", "platform",
                                   "payload"}  # main schema unchanged
    assert "Payload (continuous-mass model" in (report / "summary.md").read_text()


def test_combination_with_a_zero_input_value_is_unidentifiable():
    """Regression: an entry in a combination with a dependent pi entry whose input value is 0 (the
    file's payload is a point mass at o) passed the old test |beta * input value| > 0.1 std and was
    reported identified at the sum. On a hand-made regressor whose mc_x column is 2 x the I_xx
    column, both must be unidentifiable (kept at 0)."""
    rng = np.random.default_rng(5)
    y = rng.standard_normal((400, 6, pli.N_JOINT))
    i_mcx, i_ixx = (pli.PI_SLICE.start + pli.PI_NAMES.index(n) for n in ("mc_x", "I_xx"))
    y[:, :, i_mcx] = 2.0 * y[:, :, i_ixx]
    theta = rng.uniform(0.5, 1.0, pli.N_JOINT) * 1e-3
    forces = y @ theta + 1e-4 * rng.standard_normal((400, 6))
    est = pli.estimate_payload_inertia(normal_equations(y, forces), true_test_robot())
    assert {"mc_x", "I_xx"} <= set(est.unidentifiable)
    assert est.theta[i_mcx] == 0.0 and est.theta[i_ixx] == 0.0
    ok = est.identifiable
    assert np.all(np.abs(est.theta[ok] - theta[ok]) < 4 * est.std[ok])
