"""The ``ttrs simulate`` command: outputs, CSV inputs, and clean failures on bad input."""

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

import ttrs_jax as tj
from ttrs_jax.cli import main


def read(path):
    with open(path) as f:
        header = f.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def test_simulate_helix_writes_csv_plot_and_summary(tmp_path, capsys):
    out, plot = tmp_path / "forces.csv", tmp_path / "helix.png"
    assert main(["simulate", "--trajectory", "helix", "--rate", "50", "--out", str(out), "--plot", str(plot)]) == 0
    header, data = read(out)
    assert header == ["t"] + [f"Q{j}" for j in range(1, 7)] + [f"q{j}" for j in range(1, 7)] + ["u1", "u2", "u3"]
    assert data.shape == (236, 16)  # 0 .. 3 pi / 2 s at 50 Hz
    t = data[:, 0]
    poses, dots, ddots = tj.sample_trajectory(tj.paper_helix, t)
    import jax

    expected = jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0))(tj.paper_robot(), poses, dots, ddots)
    np.testing.assert_allclose(data[:, 1:7], expected, rtol=1e-8, atol=1e-8)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "peak |Q|" in text and "Q6" in text
    # Outputs get the permissions of a plain open() (atomic writes must not leave them 0600).
    umask = os.umask(0)
    os.umask(umask)
    for path in (out, plot):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def write_pose_csv(path, t, poses, derivatives=()):
    names = ["t", "X", "Y", "Z", "psi", "theta", "phi"]
    cols = [t[:, None], poses]
    for prefix, values in derivatives:
        names += [prefix + n for n in names[1:7]]
        cols.append(values)
    np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(names), comments="")


@pytest.mark.slow
def test_csv_trajectory_with_and_without_derivative_columns(tmp_path):
    from helpers import wobble

    t = np.linspace(0.0, 1.0, 401)
    poses, dots, ddots = (np.asarray(a) for a in tj.sample_trajectory(wobble, t))
    exact = tmp_path / "exact.csv"
    write_pose_csv(exact, t, poses, [("d", dots), ("dd", ddots)])
    spline = tmp_path / "spline.csv"
    write_pose_csv(spline, t, poses)
    results = {}
    for src in (exact, spline):
        out = tmp_path / (src.stem + "_out.csv")
        assert main(["simulate", "--trajectory", str(src), "--out", str(out)]) == 0
        results[src.stem] = read(out)[1][:, 1:7]
    import jax

    truth = jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0))(tj.paper_robot(), poses, dots, ddots)
    np.testing.assert_allclose(results["exact"], truth, atol=1e-8)
    # Cubic-spline derivatives: accurate inside, a little less at the ends (not-a-knot).
    inner = slice(10, -10)
    np.testing.assert_allclose(results["spline"][inner], np.asarray(truth)[inner], atol=5e-3)


def bad_cases(tmp_path):
    t = np.linspace(0, 1, 20)
    poses = np.tile([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], (20, 1))
    cases = {}
    p = tmp_path / "missing.csv"
    np.savetxt(p, np.hstack([t[:, None], poses[:, :5]]), delimiter=",", header="t,X,Y,Z,psi,theta", comments="")
    cases["missing"] = (p, "missing column(s) phi")
    p = tmp_path / "nan.csv"
    bad = poses.copy()
    bad[7, 2] = np.nan
    write_pose_csv(p, t, bad)
    cases["nan"] = (p, "line 9, column Z")
    p = tmp_path / "time.csv"
    tt = t.copy()
    tt[5] = tt[4]
    write_pose_csv(p, tt, poses)
    cases["time"] = (p, "time is not increasing at line 7")
    p = tmp_path / "reach.csv"
    far = poses.copy()
    far[12, 0] = 0.6
    write_pose_csv(p, t, far)
    cases["reach"] = (p, "sample 12")
    p = tmp_path / "text.csv"
    p.write_text("t,X,Y,Z,psi,theta,phi\n0,a,0,0.5,0,0,0\n")
    cases["text"] = (p, "not a number")
    cases["absent"] = (tmp_path / "absent.csv", "no such file")
    return cases


@pytest.mark.parametrize("case", ["missing", "nan", "time", "reach", "text", "absent"])
def test_bad_input_gives_one_line_error_and_no_output(tmp_path, capsys, case):
    path, message = bad_cases(tmp_path)[case]
    out, plot = tmp_path / "out.csv", tmp_path / "out.png"
    code = main(["simulate", "--trajectory", str(path), "--out", str(out), "--plot", str(plot)])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert err.startswith("ttrs: error:") and "\n" not in err and message in err, err
    assert not out.exists() and not plot.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers


def test_out_of_reach_message_names_rod(tmp_path, capsys):
    path, _ = bad_cases(tmp_path)["reach"]
    assert main(["simulate", "--trajectory", str(path)]) == 1
    assert "out of reach of rod 1" in capsys.readouterr().err


def test_bad_robot_file_and_console_script(tmp_path):
    robot = tmp_path / "robot.toml"
    robot.write_text("g = 9.81\n")
    proc = subprocess.run([sys.executable, "-m", "ttrs_jax.cli", "simulate", "--robot", str(robot)],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"ttrs: error: {robot}: missing key geometry.base_radius"


def test_unwritable_outputs_fail_before_work_and_leave_nothing(tmp_path, capsys):
    out = tmp_path / "out.csv"
    code = main(["simulate", "--out", str(out), "--plot", str(tmp_path / "nodir" / "f.png")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith("ttrs: error:") and "\n" not in err, err
    assert "nodir/f.png: folder" in err and "does not exist" in err, err  # the user's path, not a temp
    assert not out.exists()
    (tmp_path / "adir").mkdir()
    assert main(["simulate", "--out", str(tmp_path / "adir")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("ttrs: error:") and "adir: is a folder" in err and "\n" not in err, err
    assert list((tmp_path / "adir").iterdir()) == []
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_failed_second_output_leaves_neither(tmp_path, capsys, monkeypatch):
    """--out and --plot are committed together: a write error on the plot (a full disk, say)
    leaves no CSV behind, and is one error line."""
    import ttrs_jax.plotting as plotting

    def full_disk(path, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plotting, "plot_actuator_forces", full_disk)
    code = main(["simulate", "--rate", "100", "--out", str(tmp_path / "out.csv"), "--plot", str(tmp_path / "f.png")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith("ttrs: error:") and "No space left" in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("rate", ["inf", "nan", "0", "-5"])
def test_simulate_rejects_a_rate_that_is_not_finite_and_positive(tmp_path, capsys, rate):
    code = main(["simulate", f"--rate={rate}", "--out", str(tmp_path / "out.csv")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith("ttrs: error: --rate must be finite and > 0") and "\n" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--rate", "abc"], ["argument --rate: invalid float value: 'abc'", "ttrs simulate --help"]),
    (["frob"], ["invalid choice: 'frob'", "ttrs --help"]),
    ([], ["required: command"]),
])
def test_option_errors_are_one_line_with_status_1(argv, words, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 1
    assert len(err.splitlines()) == 1 and err.startswith("ttrs: error: ") and "usage" not in err, err
    for word in words:
        assert word in err, (word, err)


def test_plot_file_type_checked_before_any_work(tmp_path, capsys):
    out = tmp_path / "forces.csv"
    for name in ("p.xyz", "plotfile"):
        assert main(["simulate", "--out", str(out), "--plot", str(tmp_path / name)]) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"ttrs: error: {tmp_path / name}: a figure must end in .png") and err.count("\n") == 1
    assert sorted(tmp_path.iterdir()) == []


def test_an_error_exits_with_status_1_from_the_command_line(tmp_path):
    """From the console script the run ends without the interpreter's shutdown, which Arrow's and
    XLA's threads could abort (status 134 after the error line, in about half of the runs)."""
    path = tmp_path / "three.csv"
    path.write_text("t,X,Y,Z,psi,theta,phi\n" + "".join(f"{0.01 * k},0,0,0.45,0,0,0\n" for k in range(3)))
    for _ in range(4):
        proc = subprocess.run([sys.executable, "-m", "ttrs_jax.cli", "simulate", "--trajectory", str(path),
                               "--out", str(tmp_path / "x.csv")], capture_output=True, text=True)
        assert proc.returncode == 1, proc.stderr
        assert proc.stderr == f"ttrs: error: {path}: needs at least 4 samples, got 3\n"
    assert not (tmp_path / "x.csv").exists()


def test_sweep_grid_sizes_are_limited(tmp_path):
    from ttrs_jax.distributed import load_grid
    from ttrs_jax.limits import MAX_GRID_VARIANTS

    grid = tmp_path / "grid.toml"
    grid.write_text("[masses]\npayload = { start = 0.0, stop = 2.0, num = 100000000 }\n")
    with pytest.raises(tj.InputError, match=f"num must be an integer from 1 to {MAX_GRID_VARIANTS:,}"):
        load_grid(grid)
    grid.write_text("[geometry]\nrod_length = { start = 0.28, stop = 0.3, num = 2000 }\n"
                    "[masses]\npayload = { start = 0.0, stop = 2.0, num = 1000 }\n")
    with pytest.raises(tj.InputError, match="the grid has 2,000,000 robot variants"):
        load_grid(grid)


def test_batch_strict_refuses_trajectories_that_leave_the_workspace(tmp_path, capsys):
    t = np.linspace(0.0, 1.0, 50)
    poses = np.tile([0.0, 0.0, 0.45, 0.0, 0.0, 0.0], (2, 50, 1))
    poses[1, 30:, 0] = 5.0  # far out of reach from sample 30 on
    path = tmp_path / "tr.npz"
    np.savez(path, t=t, poses=poses)
    out = tmp_path / "m.csv"
    assert main(["batch", str(path), "--out", str(out)]) == 0  # counted, not refused
    capsys.readouterr()
    out.unlink()
    assert main(["batch", str(path), "--out", str(out), "--strict"]) == 1
    err = capsys.readouterr().err
    assert "trajectory 1 leaves the workspace or meets a singularity at sample 30" in err, err
    assert not out.exists()


def test_small_option_checks(tmp_path, capsys):
    """--hessian needs --method ipopt; ttrs workspace takes at most 12 slices; a robot file with
    a UTF-8 BOM is read like one without."""
    from pathlib import Path

    assert main(["optimize", "timing", "--path", "helix", "--duration", "4", "--hessian",
                 "limited-memory", "--out", str(tmp_path / "t.csv")]) == 1
    assert "--hessian is IPOPT's option: it needs --method ipopt" in capsys.readouterr().err
    assert main(["workspace", "--out", str(tmp_path / "ws.png"), "--angles-deg", *["0,0,0"] * 13]) == 1
    assert "--angles-deg: at most 12 slices, got 13" in capsys.readouterr().err
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + (Path(tj.__file__).parent / "data" / "paper_robot.toml").read_bytes())
    assert tj.load_robot(bom).rod_length == tj.paper_robot().rod_length
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bom.toml"]
