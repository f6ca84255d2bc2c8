"""Measured pose columns X, Y, Z, psi, theta, phi as a check of the known geometry: the forward
kinematics of the logged joints against the pose that made them (oracle: the trajectory itself)."""

import argparse

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import ttrs_jax as tj
from identification import MotionLog, identify, simulate_log, validate_columns
from identification.log import POSE_COLUMNS
from identification.pipeline import PoseMismatchError, check_pose
from ttrs_jax.io import InputError, write_csv

RATE = 1000.0


@pytest.fixture(scope="module")
def exact_log():
    """1.5 s of the exciting motion, exact encoders, with the true pose columns."""
    return simulate_log(tj.paper_robot(), np.arange(1500) / RATE, encoder_quantum=0.0,
                        force_noise=0.2, seed=2, include_pose=True)


def _columns(log):
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    if log.poses is not None:
        cols.update({c: log.poses[:, j].copy() for j, c in enumerate(POSE_COLUMNS)})
    return cols


def test_true_pose_columns_agree_with_forward_kinematics(exact_log):
    check = check_pose(exact_log, tj.paper_robot())
    assert check.samples == 1500  # fewer samples than POSE_CHECK_SAMPLES: all of them
    assert np.all(check.max < 1e-9), check.max
    assert np.all(check.rms <= check.max)
    # 1 um encoders: the pose follows the quantisation, micrometres and microradians
    quantised = simulate_log(tj.paper_robot(), exact_log.times, force_noise=0.2, seed=2,
                             include_pose=True)
    check_q = check_pose(quantised, tj.paper_robot())
    assert np.all(check_q.max[:3] < 5e-6) and np.all(check_q.max[3:] < 5e-5), check_q.max
    assert np.all(check_q.max > 1e-8)


def test_pose_residual_is_reported(exact_log, tmp_path, capsys):
    from identification.cli import register

    write_csv(tmp_path / "log.csv", _columns(exact_log), fmt="%.17g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    parser = argparse.ArgumentParser(prog="ttrs")
    register(parser.add_subparsers(dest="command", required=True))
    out, report = tmp_path / "out.toml", tmp_path / "report"
    args = parser.parse_args(["identify", str(tmp_path / "log.csv"), "--robot",
                              str(tmp_path / "robot.toml"), "--out", str(out), "--report",
                              str(report), "--no-progress"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "measured pose vs forward kinematics on 1500 samples" in printed
    ident = tomllib.loads(out.read_text())["identification"]
    assert len(ident["pose_residual_rms"]) == 6 and len(ident["pose_residual_max"]) == 6
    assert max(ident["pose_residual_max"]) < 1e-9 and ident["pose_check_samples"] == 1500
    assert "Measured pose vs forward kinematics" in (report / "summary.md").read_text()


def test_angles_are_compared_modulo_two_pi(exact_log):
    poses = exact_log.poses.copy()
    poses[:, 3] += 2 * np.pi
    log = MotionLog(exact_log.times, exact_log.joints, exact_log.forces, poses, "wrapped")
    assert np.all(check_pose(log, tj.paper_robot()).max < 1e-9)


def _cli_error(tmp_path, cols, match):
    from identification.cli import register

    write_csv(tmp_path / "log.csv", cols, fmt="%.17g")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    parser = argparse.ArgumentParser(prog="ttrs")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["identify", str(tmp_path / "log.csv"), "--robot",
                              str(tmp_path / "robot.toml"), "--out", str(tmp_path / "out.toml"),
                              "--no-progress"])
    with pytest.raises(InputError, match=match) as info:
        args.func(args)
    assert "\n" not in str(info.value) and str(tmp_path / "log.csv") in str(info.value)
    assert not (tmp_path / "out.toml").exists()
    return str(info.value)


def test_pose_offset_by_a_centimetre_is_an_error_naming_the_column(exact_log, tmp_path):
    cols = _columns(exact_log)
    cols["X"] += 0.01
    message = _cli_error(tmp_path, cols, "column X differs")
    assert "0.01 m" in message and "limit 0.005 m" in message


def test_pose_columns_in_degrees_are_an_error(exact_log, tmp_path):
    cols = _columns(exact_log)
    cols["theta"] = np.degrees(cols["theta"])
    _cli_error(tmp_path, cols, "column theta differs")


def test_ignore_pose_skips_the_check(exact_log):
    poses = exact_log.poses.copy()
    poses[:, 0] += 0.01
    log = MotionLog(exact_log.times, exact_log.joints, exact_log.forces, poses, "off")
    with pytest.raises(PoseMismatchError, match="column X"):
        check_pose(log, tj.paper_robot())
    result = identify(log, tj.paper_robot(), check_pose_columns=False, holdout=0.0)
    assert result.pose_check is None


def test_partial_pose_columns_are_an_error(exact_log, tmp_path):
    cols = _columns(exact_log)
    del cols["psi"], cols["phi"]
    message = _cli_error(tmp_path, cols, "pose columns incomplete")
    assert "not psi, phi" in message
    with pytest.raises(InputError, match="pose columns incomplete"):
        validate_columns({k: v for k, v in _columns(exact_log).items() if k != "Z"}, "mem")


def test_nan_in_a_pose_column_is_an_error(exact_log, tmp_path):
    cols = _columns(exact_log)
    cols["Y"][7] = np.nan
    _cli_error(tmp_path, cols, "line 9, column Y")
