"""Robot files: the documented schema, round trips and one-line errors that name the key."""

from pathlib import Path

import jax
import numpy as np
import pytest

import ttrs_jax as tj

PAPER_FILE = Path(tj.__file__).parent / "data" / "paper_robot.toml"


def leaves_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-15, atol=1e-15)


def test_paper_file_matches_paper_robot():
    leaves_equal(tj.load_robot(PAPER_FILE), tj.paper_robot())


def test_save_and_load_round_trip_with_identification_table(tmp_path):
    robot = tj.paper_robot().replace(coulomb_friction=np.arange(6.0), payload_mass=0.123456789)
    path = tmp_path / "r.toml"
    tj.save_robot(robot, path, extra_tables="[identification]\nnote = 'ignored'\n[identification.std.masses]\nrod = 0.1\n")
    leaves_equal(tj.load_robot(path), robot)


def test_friction_table_is_optional(tmp_path):
    text = PAPER_FILE.read_text().split("[friction]")[0]
    path = tmp_path / "r.toml"
    path.write_text(text)
    robot = tj.load_robot(path)
    np.testing.assert_array_equal(robot.coulomb_friction, np.zeros(6))


@pytest.mark.parametrize(
    "edit, message",
    [
        (("rod = 0.2", "rod = -0.2"), "masses.rod must be >= 0"),
        (("rod = 0.2", "rod = nan"), "masses.rod must be finite"),
        (("rod = 0.2", "rod = 'heavy'"), "masses.rod must be numeric"),
        (("rod = 0.2", "rods = 0.2"), "unknown key masses.rods"),
        (("rod = 0.2  ", "# rod = 0.2  "), "missing key masses.rod"),
        (("g = 9.81", "g = 9.81\ncolour = 'red'"), "unknown key 'colour'"),
        (("[friction]", "[extras]\nx = 1\n[friction]"), "unknown table [extras]"),
        (("rod_length = 0.30", "rod_length = 0"), "geometry.rod_length must be > 0"),
        (("horizontal_sliders = [0.5, 0.5, 0.5]", "horizontal_sliders = [0.5, 0.5]"),
         "masses.horizontal_sliders must be a list of 3 numbers"),
        (("coulomb = [0, 0, 0, 0, 0, 0]", "coulomb = [0, 0, 0, 0, 0, -1]"), "friction.coulomb must be >= 0"),
        (("g = 9.81", "g = = 9.81"), "not valid TOML"),
        (("platform_angles_deg = [0, 120, 240]", "platform_angles_deg = [0, 180, 540]"),
         "puts two platform points (nearly) on one another"),
        (("platform_angles_deg = [0, 120, 240]", "platform_angles_deg = [0, 0.05, 120]"),
         "puts two platform points (nearly) on one another"),
    ],
)
def test_bad_files_are_rejected_naming_the_key(tmp_path, edit, message):
    old, new = edit
    text = PAPER_FILE.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(tj.RobotFileError) as err:
        tj.load_robot(path)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file():
    with pytest.raises(tj.RobotFileError, match="no such robot file"):
        tj.load_robot("/nonexistent/robot.toml")


def test_actuators_table_gives_the_torque_constants(tmp_path):
    from ttrs_jax.robot import load_torque_constants, torque_constants_table

    k = [9.5, 10.25, 10.0, 9.2, 10.8, 1e-3]
    path = tmp_path / "r.toml"
    tj.save_robot(tj.paper_robot(), path, extra_tables=torque_constants_table(k)
                  + "[identification]\nnote = 'x'\n")
    np.testing.assert_array_equal(load_torque_constants(path), k)
    leaves_equal(tj.load_robot(path), tj.paper_robot())  # the Robot pytree is unchanged
    assert load_torque_constants(PAPER_FILE) is None  # the table is optional
    empty = tmp_path / "empty.toml"
    empty.write_text(PAPER_FILE.read_text() + "\n[actuators]\n")
    assert load_torque_constants(empty) is None


@pytest.mark.parametrize(
    "table, message",
    [
        ("torque_constants = [10, 10, 10, 10, 10]", "actuators.torque_constants must be a list of 6"),
        ("torque_constants = [10, 10, 10, 10, 10, 0]", "actuators.torque_constants must be > 0"),
        ("torque_constants = [10, 10, 10, 10, 10, -2]", "actuators.torque_constants must be > 0"),
        ("torque_constants = [10, 10, 10, 10, 10, nan]", "actuators.torque_constants must be finite"),
        ("torque_constants = [10, 10, 10, 10, 10, inf]", "actuators.torque_constants must be finite"),
        ("torque_constants = [10, 10, 10, 10, 10, 'x']", "actuators.torque_constants must be numeric"),
        ("torque_constants = 10", "actuators.torque_constants must be a list of 6"),
        ("torque_constants = [10, 10, 10, 10, 10, 1e9]", "actuators.torque_constants = 1e+09 is beyond"),
        ("torque_constant = [10, 10, 10, 10, 10, 10]", "unknown key actuators.torque_constant"),
    ],
)
def test_bad_actuators_table_is_rejected_naming_the_key(tmp_path, table, message):
    from ttrs_jax.robot import load_torque_constants

    path = tmp_path / "bad.toml"
    path.write_text(PAPER_FILE.read_text() + f"\n[actuators]\n{table}\n")
    for load in (tj.load_robot, load_torque_constants):  # every reader of the file refuses it
        with pytest.raises(tj.RobotFileError) as err:
            load(path)
        assert message in str(err.value) and str(path) in str(err.value)
        assert "\n" not in str(err.value)
