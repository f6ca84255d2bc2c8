"""``ttrs optimize timing`` end to end: output columns and grid, agreement with ``ttrs simulate``
on its own output, waypoint paths, and failures that exit non-zero without writing anything."""

import numpy as np
import pytest

import ttrs_jax as tj
import ttrs_jax.cli as cli
from trajopt.cli import register
from ttrs_jax.io import read_csv_columns
from ttrs_jax.robot import robot_to_toml

COLUMNS = ("t,X,Y,Z,psi,theta,phi,dX,dY,dZ,dpsi,dtheta,dphi,ddX,ddY,ddZ,ddpsi,ddtheta,ddphi,"
           "Q1,Q2,Q3,Q4,Q5,Q6").split(",")
T = 4.71238898038469


class _EntryPoint:
    name = "optimize"

    @staticmethod
    def load():
        return register


@pytest.fixture
def ttrs(monkeypatch):
    """``ttrs`` main with ``optimize`` plugged in as its entry point would."""
    monkeypatch.setattr(cli, "entry_points", lambda group: [_EntryPoint()])
    return cli.main


def test_timing_helix_writes_the_trajectory_and_compares_with_the_paper(ttrs, tmp_path, capsys):
    out, plot = tmp_path / "timing.csv", tmp_path / "timing.png"
    rc = ttrs(["optimize", "timing", "--path", "helix", "--duration", str(T), "--actuators",
               "1,2,3", "--nodes", "40", "--out", str(out), "--plot", str(plot)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "paper's lambda(t) profile" in printed and "difference" in printed
    header = out.read_text().splitlines()[0].split(",")
    assert header == COLUMNS
    cols = read_csv_columns(out, COLUMNS)
    t = cols["t"]
    assert t[0] == 0 and t[-1] == pytest.approx(T, abs=1e-9)
    np.testing.assert_allclose(np.diff(t)[:-1], 1e-3, atol=1e-9)
    forces = np.column_stack([cols[f"Q{j}"] for j in range(1, 7)])
    optimised = float(printed.split("solver's points")[1].split()[0])
    paper = float(printed.split("profile")[1].split()[0])
    assert np.abs(forces[:, :3]).max() == pytest.approx(optimised, rel=2e-3)
    assert optimised < 0.9 * paper
    assert plot.stat().st_size > 10_000
    # The simulator reproduces the forces from the written motion (its own derivative columns).
    sim = tmp_path / "sim.csv"
    assert ttrs(["simulate", "--trajectory", str(out), "--out", str(sim)]) == 0
    simulated = read_csv_columns(sim, [f"Q{j}" for j in range(1, 7)])
    for j in range(1, 7):
        np.testing.assert_allclose(simulated[f"Q{j}"], cols[f"Q{j}"], atol=1e-7)


def test_timing_of_a_waypoint_path_and_minimum_time(ttrs, tmp_path, capsys):
    i = np.arange(5)
    waypoints = np.column_stack([np.linspace(0.1, -0.05, 5), np.linspace(0.0, 0.08, 5),
                                 0.5 + 0.02 * np.sin(i), 0.05 * np.cos(i), np.linspace(0, 0.1, 5),
                                 np.zeros(5)])
    path = tmp_path / "path.csv"
    path.write_text("X,Y,Z,psi,theta,phi\n" + "\n".join(",".join(map(str, r)) for r in waypoints))
    out = tmp_path / "fast.csv"
    rc = ttrs(["optimize", "timing", "--path", str(path), "--max-force", "20,20,20,30,30,30",
               "--actuators", "1,2,3,4,5,6", "--nodes", "40", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "minimum duration" in printed
    cols = read_csv_columns(out, COLUMNS)
    forces = np.column_stack([cols[f"Q{j}"] for j in range(1, 7)])
    limits = np.array([20, 20, 20, 30, 30, 30])
    assert np.all(np.abs(forces) <= limits)  # between the nodes too (limits tightened)
    assert np.any(np.abs(forces) >= limits * (1 - 1e-3))  # some limit is reached
    np.testing.assert_allclose([cols[c][-1] for c in ("X", "Y", "Z")], waypoints[-1, :3], atol=1e-9)


@pytest.mark.slow
def test_timing_with_joint_velocity_limits(ttrs, tmp_path, capsys):
    """--max-velocity: the joint speeds of the 1 kHz output (kinematics of its poses) stay
    within the limit up to the O(ds^2) between the solver's points, and the motion is slower."""
    import jax

    from ttrs_jax.kinematics import joint_kinematics

    robot = tj.paper_robot()
    outs = {}
    for name, extra in (("free", []), ("slow", ["--max-velocity", "0.05"])):
        outs[name] = tmp_path / f"{name}.csv"
        rc = ttrs(["optimize", "timing", "--max-force", "8,8,8", "--nodes", "80", "--out",
                   str(outs[name])] + extra)
        assert rc == 0, capsys.readouterr().err
    free, slow = (read_csv_columns(outs[k], COLUMNS) for k in ("free", "slow"))
    assert slow["t"][-1] > free["t"][-1]

    def speeds(cols):
        pose = np.column_stack([cols[c] for c in COLUMNS[1:7]])
        rate = np.column_stack([cols[c] for c in COLUMNS[7:13]])
        joints = jax.vmap(lambda p, d: joint_kinematics(robot, p, d, 0 * d))(pose, rate)
        return np.abs(np.asarray(joints.joint_velocities)[:, :6]).max()

    assert speeds(free) > 0.06  # the limit binds
    assert speeds(slow) <= 0.05 * (1 + 1e-3) and speeds(slow) > 0.05 * (1 - 1e-3)
    capsys.readouterr()
    assert ttrs(["optimize", "timing", "--max-force", "8", "--max-velocity", "0.05",
                 "--method", "ipopt", "--out", str(tmp_path / "x.csv")]) == 1
    assert "--max-velocity needs --method reachability" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--max-force", "2,2,2"], "admit no motion"),
    (["--duration", "1.0", "--max-force", "5,5,5"], "too short"),
    (["--duration", "-1"], "--duration must be finite and > 0"),
    (["--duration", "4", "--actuators", "1,9"], "actuators"),
    ([], "give --duration"),
])
def test_failures_exit_non_zero_and_write_nothing(ttrs, tmp_path, capsys, argv, message):
    out = tmp_path / "timing.csv"
    rc = ttrs(["optimize", "timing", "--nodes", "40", "--out", str(out)] + argv)
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("ttrs: error:") and message in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_free_trajectory_command(ttrs, tmp_path, capsys):
    out = tmp_path / "free.csv"
    argv = ["optimize", "free", "--start", "0.04,-0.03,0.5,0,0,0", "--end=-0.04,0.03,0.52,0.05,0,0",
            "--duration", "0.6", "--stroke-min=-0.15,-0.15,-0.15,0.15,0.15,0.15",
            "--stroke-max", "0.15,0.15,0.15,0.3,0.3,0.3", "--max-velocity", "0.25",
            "--control-points", "10", "--samples", "40", "--out", str(out)]
    assert ttrs(argv) == 0
    printed = capsys.readouterr().out
    assert "straight-line baseline" in printed and "velocity" in printed
    cols = read_csv_columns(out, COLUMNS)
    assert cols["t"][-1] == pytest.approx(0.6) and np.allclose(np.diff(cols["t"]), 1e-3)
    out.unlink()
    assert ttrs(argv[:-2] + ["--max-velocity", "0.02", "--out", str(out)]) == 1
    assert "ttrs: error: free trajectory: IPOPT" in capsys.readouterr().err
    assert not out.exists()


FREE = ["free", "--start", "0,0,0.5,0,0,0", "--end", "0,0,0.52,0,0,0", "--duration", "1"]
EXCITE = ["excite", "--duration", "3", "--control-points", "10", "--samples", "30", "--max-iter", "3"]


@pytest.mark.parametrize("argv, option", [
    (EXCITE + ["--max-force=-5"], "--max-force"),
    (EXCITE + ["--max-force", "nan"], "--max-force"),
    (EXCITE + ["--max-tilt", "nan"], "--max-tilt"),
    (EXCITE + ["--max-tilt=-0.1"], "--max-tilt"),
    (EXCITE + ["--max-tilt", "4"], "--max-tilt"),  # cos(4) would allow a tilt of 2.28 rad
    (FREE + ["--min-rod-sine", "nan"], "--min-rod-sine"),
    (FREE + ["--min-conditioning=-0.1"], "--min-conditioning"),
    (EXCITE + ["--max-iter=-1"], "--max-iter"),
    (EXCITE + ["--rate", "0"], "--rate"),
    (EXCITE + ["--rate=-5"], "--rate"),
    (EXCITE + ["--rate", "nan"], "--rate"),
    (["excite", "--duration=-1"], "--duration"),
    (["excite", "--duration", "inf"], "--duration"),
    (["timing", "--duration", "4", "--rate", "inf"], "--rate"),
    (["timing", "--duration", "inf"], "--duration"),
    (["timing", "--duration", "4", "--weights", "nan,1,1"], "--weights"),
    (FREE + ["--rate", "inf"], "--rate"),
    (FREE + ["--samples", "0"], "--samples"),
    (FREE + ["--samples", "2"], "--samples"),  # fewer than the control points
    (EXCITE + ["--control-points", "3"], "--control-points"),
    (["timing", "--max-force", "20,20,20", "--weights", "1,2,3"], "--weights"),  # ignored there
    (["timing", "--max-force", "8", "--max-velocity", "0"], "--max-velocity"),
])
def test_bad_numeric_options_are_one_line_errors_naming_the_option(ttrs, tmp_path, capsys, argv,
                                                                    option):
    out = tmp_path / "out.csv"
    rc = ttrs(["optimize"] + argv + ["--out", str(out)])
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert rc == 1 and err.startswith(f"ttrs: error: {option} ") and "\n" not in err, err
    assert captured.out == ""  # nothing ran (no IPOPT option dump either)
    assert list(tmp_path.iterdir()) == []


def test_following_the_minimum_duration_hint_succeeds(ttrs, tmp_path, capsys):
    """The hint is the shortest duration whose 1 kHz output respects the given limits, found as
    minimum-time mode finds it (rounded up), so asking for it succeeds; it used to come from the
    limits already lowered between the nodes and fall just short."""
    argv = ["optimize", "timing", "--max-force", "5.168,5.168,5.168", "--nodes", "50"]
    assert ttrs(argv + ["--duration", str(T)]) == 1
    err = capsys.readouterr().err
    hint = float(err.split("need at least")[1].split()[0])
    assert ttrs(argv) == 0  # minimum-time mode: the same minimum
    fastest = float(capsys.readouterr().out.split("minimum duration T =")[1].split()[0])
    assert T < fastest <= hint <= fastest * (1 + 1e-5)
    out = tmp_path / "hint.csv"
    assert ttrs(argv + ["--duration", str(hint), "--out", str(out)]) == 0
    cols = read_csv_columns(out, ["t", "Q1", "Q2", "Q3"])
    assert cols["t"][-1] == pytest.approx(hint, abs=1e-12)
    assert max(np.abs(cols[f"Q{j}"]).max() for j in (1, 2, 3)) <= 5.168


@pytest.mark.slow
def test_timing_of_a_robot_with_no_load_prints_no_percentage(ttrs, tmp_path, capsys):
    """All masses and g zero: the paper profile's peak is 0 (a percentage of it is undefined)."""
    zero = {f: 0.0 * getattr(tj.paper_robot(), f) for f in (
        "gravity", "horizontal_slider_masses", "vertical_slider_masses", "rod_mass",
        "platform_mass", "payload_mass", "coulomb_friction", "viscous_friction")}
    robot = tmp_path / "massless.toml"
    robot.write_text(robot_to_toml(tj.paper_robot().replace(**zero)))
    assert ttrs(["optimize", "timing", "--duration", "4", "--nodes", "20", "--robot", str(robot)]) == 0
    printed = capsys.readouterr().out
    assert float(printed.split("profile")[1].split()[0]) == 0.0 and "optimised is" not in printed


@pytest.mark.parametrize("argv, message", [
    (["--pose", "0,0,0.5,0,0.6,0"], "exciting trajectory: start pose tilts 0.6 rad, more than the "
                                     "tilt limit 0.5 rad"),
    (["--min-conditioning", "0.99"], "exciting trajectory: start pose is too close to a singularity"),
    (["--max-force", "1"], "exciting trajectory: the static forces at the start pose"),
])
def test_excite_checks_the_pose_against_the_limits_before_solving(ttrs, tmp_path, capsys, argv,
                                                                    message):
    out = tmp_path / "excite.csv"
    rc = ttrs(["optimize"] + EXCITE + argv + ["--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 1 and message in captured.err, captured.err
    assert "IPOPT" not in captured.out and not out.exists()
