"""The shared error vocabulary: one InputError family, and the CLI's handling of it."""

import argparse

import pytest

import identification
import trajopt
import ttrs_jax as tj
from ttrs_jax import checks, cli, errors


@pytest.mark.parametrize("name", ["RobotFileError", "WorkspaceError", "TimingError", "DurationTooShort",
                                  "ExcitationError", "PoseMismatchError"])
def test_every_error_is_an_input_error_defined_once(name):
    cls = getattr(errors, name)
    assert issubclass(cls, errors.InputError) and issubclass(cls, ValueError)
    assert cls.__module__ == "ttrs_jax.errors"
    # Re-exported names are the same class, not look-alikes.
    for package in (tj, identification, trajopt):
        if hasattr(package, name):
            assert getattr(package, name) is cls


def test_check_range_names_the_option():
    assert checks.check_range("x", [1.0, 2.0], 0.0, above=True) == [1.0, 2.0]
    with pytest.raises(errors.InputError, match=r"--cutoff must be finite and > 0, got \[nan\]"):
        checks.check_range("--cutoff", [float("nan")], 0.0, above=True)
    with pytest.raises(errors.InputError, match=r"in \[0, 1\]"):
        checks.check_range("--min-rod-sine", 2.0, 0.0, 1.0)


def _command(func):
    parser = argparse.ArgumentParser()
    parser.set_defaults(func=func, float32=False)
    return parser.parse_args([])


def test_cli_turns_input_errors_into_one_line(capsys):
    def bad_input(args):
        raise errors.WorkspaceError("trajectory.csv: sample 3: out of reach\nof rod 1")

    assert cli.run_command(_command(bad_input)) == 1
    err = capsys.readouterr().err
    assert err == "ttrs: error: trajectory.csv: sample 3: out of reach of rod 1\n"


def test_cli_lets_bugs_keep_their_traceback():
    def bug(args):
        raise ValueError("a bug, not a user's input")

    with pytest.raises(ValueError, match="a bug"):
        cli.run_command(_command(bug))


def test_column_names():
    assert checks.POSE_COLUMNS == ("X", "Y", "Z", "psi", "theta", "phi")
    assert checks.POSE_DOT_COLUMNS[0] == "dX" and checks.POSE_DDOT_COLUMNS[-1] == "ddphi"
    assert checks.JOINT_COLUMNS == tuple(f"q{j}" for j in range(1, 7))
    assert checks.FORCE_COLUMNS == tuple(f"Q{j}" for j in range(1, 7))
