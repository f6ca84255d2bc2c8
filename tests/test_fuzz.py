"""Bad input never gives a wrong answer with exit 0: a fuzz pass over every ``ttrs`` command.

Each case is one line of a table: the command line (built in a fresh folder holding the
inputs) and the words the error must contain (the file, line, column, sample or option).
Every refused case checks the exit status, that stderr is exactly one ``ttrs: error:`` line
naming the problem, that no traceback or warning was printed, and that the folder is unchanged
(hidden temporary files included). Signals run in subprocesses, several delays each.
"""

import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ttrs_jax.cli import main

ROBOT_TEXT = (Path(__file__).parents[1] / "ttrs_jax" / "data" / "paper_robot.toml").read_text()
POSE_NAMES = ["t", "X", "Y", "Z", "psi", "theta", "phi"]
NEAR_SINGULAR = np.array([-4.1675e-05, 0.00165093, 0.47774628, -0.51625423, 1.11934317, -0.98355622])


# --- inputs ---------------------------------------------------------------------------------

def _trajectory_table(n=40):
    t = np.linspace(0.0, 0.39, n)
    poses = np.tile([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], (n, 1))
    poses[:, 0] = 0.01 * np.sin(5 * t)
    poses[:, 3] = 0.05 * np.sin(3 * t)
    return t, poses


def _csv_text(names, rows):
    return ",".join(names) + "\n" + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows)


def _write_traj(folder, name="traj.csv", edit=None, extra=None):
    t, poses = _trajectory_table()
    table = np.column_stack([t, poses])
    names = list(POSE_NAMES)
    if extra is not None:
        names, table = names + extra[0], np.column_stack([table, extra[1]])
    if edit is not None:
        edit(names, table)
    (folder / name).write_text(_csv_text(names, table))
    return str(folder / name)


def _jumping_poses(n):
    poses = np.tile([0.0, 0.0, 0.5, 0.0, 0.0, 0.0], (n, 1))
    poses[:, 0] = 0.01 * (-1.0) ** np.arange(n)  # 2 cm jumps every 2 ns
    return poses


def _jumping(names, table):
    table[:, 0] = np.arange(len(table)) * 2e-9
    table[:, 1:7] = _jumping_poses(len(table))


def _set(row, col, value):
    def edit(names, table):
        table[row, names.index(col)] = value
    return edit


def _text(folder, name, text):
    path = folder / name
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    return str(path)


def _robot(folder, old=None, new=None, raw=None):
    text = raw if raw is not None else ROBOT_TEXT.replace(old, new) if old else ROBOT_TEXT
    return _text(folder, "robot.toml", text)


def _npz(folder, name="traj.npz", compressed=False, **arrays):
    if not arrays:
        t, poses = _trajectory_table(20)
        arrays = {"t": t, "poses": np.stack([poses, poses])}
    (np.savez_compressed if compressed else np.savez)(folder / name, **arrays)
    return str(folder / name)


def _npz_edit(key, index, value):
    t, poses = _trajectory_table(20)
    arrays = {"t": t, "poses": np.stack([poses, poses])}
    arrays[key] = arrays[key].copy()
    arrays[key][index] = value
    return arrays


def _corrupt_npz(folder):
    path = Path(_npz(folder, compressed=True))
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("poses.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 40
    data[start:start + 64] = bytes(range(64))  # inside the deflate stream
    path.write_bytes(bytes(data))
    return str(path)


@pytest.fixture(scope="module")
def log_columns():
    """A 3 s, 1 kHz noise-free log of the fuzz motion (columns t, q1..q6, Q1..Q6)."""
    import ttrs_jax as tj
    from identification.synthetic import simulate_log

    log = simulate_log(tj.paper_robot(), np.arange(3000) / 1000.0, force_noise=0.2, seed=1)
    cols = {"t": log.times}
    cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    return cols


def _log(folder, cols, name="log.csv", edit=None, rows=None):
    cols = {k: v.copy() for k, v in cols.items()}
    if rows is not None:
        cols = {k: v[:rows] for k, v in cols.items()}
    if edit is not None:
        edit(cols)
    if name.endswith(".npz"):
        np.savez(folder / name, **cols)
    else:
        names = list(cols)
        (folder / name).write_text(_csv_text(names, np.column_stack([cols[n] for n in names])))
    return str(folder / name)


def _log_set(col, index, value):
    return lambda cols: cols[col].__setitem__(index, value)


# --- the checks -----------------------------------------------------------------------------

def snapshot(folder):
    """{relative path: (size, mtime_ns, bytes)} of everything under ``folder``, hidden included."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(root) / name
            st = p.lstat()
            out[str(p.relative_to(folder))] = (st.st_size, st.st_mtime_ns,
                                               p.read_bytes() if p.is_file() else None)
    return out


def run(argv, capsys):
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_refused(folder, argv, words, capsys):
    """Exit 1, one ``ttrs: error:`` line containing every word of ``words``, no traceback, no
    warning line, the folder unchanged."""
    before = snapshot(folder)
    rc, out, err = run(argv, capsys)
    assert rc == 1, (rc, out, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ttrs: error: "), err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert "Traceback" not in out + err and "Warning" not in err
    assert snapshot(folder) == before
    return lines[0]


# --- ttrs simulate --------------------------------------------------------------------------

SIMULATE = {  # case: (builder(folder) -> argv after 'simulate', words the message names)
    "empty": (lambda d: ["--trajectory", _text(d, "e.csv", "")], ["e.csv", "empty"]),
    "header only": (lambda d: ["--trajectory", _text(d, "h.csv", ",".join(POSE_NAMES) + "\n")],
                    ["h.csv", "no data rows"]),
    "ragged": (lambda d: ["--trajectory", _text(d, "r.csv", ",".join(POSE_NAMES) + "\n0,0,0,0.5,0,0,0\n"
                                                + "0.1,0,0,0.5,0\n")], ["r.csv", "line 3", "cells"]),
    "nan": (lambda d: ["--trajectory", _write_traj(d, edit=_set(5, "X", np.nan))], ["line 7", "column X"]),
    "inf": (lambda d: ["--trajectory", _write_traj(d, edit=_set(6, "Z", np.inf))], ["line 8", "column Z"]),
    "1e308 pose": (lambda d: ["--trajectory", _write_traj(d, edit=_set(9, "Y", 1e308))],
                   ["traj.csv", "line 11", "column Y", "beyond"]),
    "string": (lambda d: ["--trajectory", _text(d, "s.csv", ",".join(POSE_NAMES) + "\n0,0,0,abc,0,0,0\n")],
               ["s.csv", "line 2", "column Z", "not a number"]),
    "non-monotonic time": (lambda d: ["--trajectory", _write_traj(d, edit=_set(4, "t", 0.0))],
                           ["traj.csv", "line 6", "not increasing"]),
    "tiny steps": (lambda d: ["--trajectory", _write_traj(d, edit=lambda n, tab: tab.__setitem__(
        (slice(None), 0), np.arange(len(tab)) * 1e-300))], ["traj.csv", "line 3", "below 1e-09 s"]),
    "huge times": (lambda d: ["--trajectory", _write_traj(d, edit=lambda n, tab: tab.__setitem__(
        (slice(None), 0), np.arange(len(tab)) * 1e300))], ["traj.csv", "line 3", "beyond 1e+09 s"]),
    "1e200 derivatives": (lambda d: ["--trajectory", _write_traj(d, extra=(
        ["d" + c for c in POSE_NAMES[1:]] + ["dd" + c for c in POSE_NAMES[1:]],
        np.hstack([np.full((40, 6), 1e200), np.zeros((40, 6))])))], ["line 2", "column dX", "beyond"]),
    "jumping poses (spline)": (lambda d: ["--trajectory", _write_traj(d, edit=_jumping)],
                               ["traj.csv", "spline", "column dX"]),
    "missing column": (lambda d: ["--trajectory", _text(d, "m.csv", "t,X,Y,Z\n0,0,0,0.5\n")],
                       ["m.csv", "missing column", "psi"]),
    "non-utf8": (lambda d: ["--trajectory", _text(d, "b.csv", b"t,X\xff\xfe\n\x00\x01")], ["b.csv", "UTF-8"]),
    "binary robot": (lambda d: ["--robot", _robot(d, raw=b"\xff\xfe\x00 = 1")], ["robot.toml", "not a text TOML file"]),
    "robot huge int": (lambda d: ["--robot", _robot(d, "rod = 0.2", "rod = 1" + "0" * 400)],
                       ["robot.toml", "masses.rod", "too large"]),
    "robot mass 1e300": (lambda d: ["--robot", _robot(d, "rod = 0.2", "rod = 1e300")],
                         ["robot.toml", "masses.rod", "1e+06 kg"]),
    "robot negative": (lambda d: ["--robot", _robot(d, "payload = 1.0", "payload = -1.0")],
                       ["robot.toml", "masses.payload", ">= 0"]),
    "rate 1e12": (lambda d: ["--rate", "1e12"], ["--rate 1e+12", "samples", "B"]),
    "rate negative": (lambda d: ["--rate", "-5"], ["--rate", "> 0"]),
    "rate nan": (lambda d: ["--rate", "nan"], ["--rate", "finite"]),
    "min-conditioning 2": (lambda d: ["--rate", "10", "--min-conditioning", "2"], ["--min-conditioning"]),
    "out in missing folder": (lambda d: ["--rate", "10", "--out", str(d / "no" / "f.csv")],
                              ["f.csv", "does not exist"]),
    "out in read-only file system": (lambda d: ["--rate", "10", "--out", "/proc/ttrs_fuzz.csv"],
                                     ["/proc/ttrs_fuzz.csv", "not writable"]),
    "out = input": (lambda d: ["--trajectory", _write_traj(d), "--out", str(d / "traj.csv")],
                    ["traj.csv", "input"]),
    "out = input via ./": (lambda d: ["--trajectory", _write_traj(d), "--out", str(d / "." / "x" / ".." / "traj.csv")],
                           ["traj.csv", "input"]),
    "out = robot": (lambda d: ["--robot", _robot(d), "--out", str(d / "robot.toml")], ["robot.toml", "input"]),
    "out = plot": (lambda d: ["--rate", "10", "--out", str(d / "a.png"), "--plot", str(d / "a.png")],
                   ["a.png", "same file"]),
    "near singular, strict": (lambda d: ["--trajectory", _text(d, "sing.csv", _csv_text(
        POSE_NAMES, np.column_stack([np.linspace(0, 0.2, 21), NEAR_SINGULAR + np.linspace(0, 1e-4, 21)[:, None]]))),
        "--strict"], ["sing.csv", "sample 0", "near a singularity", "worst", "--strict"]),
}


@pytest.mark.parametrize("case", list(SIMULATE))
def test_simulate_refuses(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    build, words = SIMULATE[case]
    assert_refused(tmp_path, ["simulate"] + build(tmp_path), words, capsys)


def test_simulate_out_symlink_to_input(tmp_path, capsys):
    traj = _write_traj(tmp_path)
    (tmp_path / "link.csv").symlink_to(traj)
    assert_refused(tmp_path, ["simulate", "--trajectory", traj, "--out", str(tmp_path / "link.csv")],
                   ["link.csv", "input"], capsys)


def test_simulate_read_only_folder(tmp_path, capsys):
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders (the /proc case covers the probe)")
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert_refused(tmp_path, ["simulate", "--rate", "10", "--out", str(folder / "f.csv")],
                       ["f.csv", "not writable"], capsys)
    finally:
        folder.chmod(0o755)


def test_simulate_warns_near_singularity_and_long_names_work(tmp_path, capsys):
    traj = _text(tmp_path, "sing.csv", _csv_text(POSE_NAMES, np.column_stack(
        [np.linspace(0, 0.2, 21), NEAR_SINGULAR + np.linspace(0, 1e-4, 21)[:, None]])))
    out = tmp_path / ("f" * 246 + ".csv")  # a legal 250-character name
    rc, stdout, err = run(["simulate", "--trajectory", traj, "--out", str(out)], capsys)
    assert rc == 0, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ttrs: warning: ") and "sample 0" in lines[0]
    assert "worst" in lines[0] and "--min-conditioning 0.05" in lines[0]
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape == (21, 16) and np.all(np.isfinite(data))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, "sing.csv"])


def test_finite_output_check_names_sample_and_column():
    from ttrs_jax.errors import InputError
    from ttrs_jax.io import check_finite_output

    cols = {"t": np.arange(5) * 0.1, "Q1": np.array([1.0, 2.0, np.nan, np.inf, 0.0])}
    with pytest.raises(InputError, match=r"sample 2 \(t = 0.2 s\), column Q1 = nan \(2 such"):
        check_finite_output("x.csv", cols, "overflow")
    check_finite_output("x.csv", {"t": np.arange(3.0)})


# --- ttrs batch -----------------------------------------------------------------------------

def _pickle_file(d):
    path = d / "p.npz"
    path.write_bytes(pickle.dumps({"poses": np.zeros((2, 5, 6))}))
    return str(path)


BATCH = {
    "empty": (lambda d: [_text(d, "e.npz", b"")], ["e.npz", "not a readable .npz"]),
    "text file": (lambda d: [_text(d, "x.npz", "hello")], ["x.npz", "not a readable .npz"]),
    "pickle": (lambda d: [_pickle_file(d)], ["p.npz", "pickle", "refused"]),
    "object array": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.array([{}, {}], dtype=object))],
                     ["traj.npz", "poses", "object array"]),
    "corrupt deflate": (lambda d: [_corrupt_npz(d)], ["traj.npz", "poses", "corrupt"]),
    "missing poses": (lambda d: [_npz(d, t=np.arange(5.0))], ["traj.npz", "poses"]),
    "wrong shape": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.zeros((2, 5, 5)))], ["traj.npz", "shape"]),
    "strings": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.full((1, 5, 6), "a"))], ["traj.npz", "dtype"]),
    "complex": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.zeros((1, 5, 6), complex))], ["poses", "real"]),
    "unknown key": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.zeros((1, 5, 6)), zz=np.ones(1))],
                    ["traj.npz", "zz"]),
    "nan pose": (lambda d: [_npz(d, **_npz_edit("poses", (1, 3, 2), np.nan))],
                 ["traj.npz", "trajectory 1", "sample 3", "component 2"]),
    "1e308 pose": (lambda d: [_npz(d, **_npz_edit("poses", (0, 4, 1), 1e308))],
                   ["traj.npz", "trajectory 0", "sample 4", "component 1", "beyond"]),
    "1e200 derivatives": (lambda d: [_npz(d, t=np.arange(5.0), poses=np.tile([0, 0, .5, 0, 0, 0.], (1, 5, 1)),
                                          pose_dots=np.full((1, 5, 6), 1e200), pose_ddots=np.zeros((1, 5, 6)))],
                          ["pose_dots", "trajectory 0", "sample 0", "beyond"]),
    "non-monotonic t": (lambda d: [_npz(d, **_npz_edit("t", 7, 0.0))], ["traj.npz", "sample 7", "not increasing"]),
    "tiny steps": (lambda d: [_npz(d, t=np.arange(20) * 1e-300, poses=_npz_edit("t", 0, 0)["poses"])],
                   ["traj.npz", "below 1e-09 s"]),
    "jumping poses (spline)": (lambda d: [_npz(d, t=np.arange(20) * 2e-9, poses=_jumping_poses(20)[None])],
                               ["traj.npz", "spline", "trajectory 0"]),
    "t wrong shape": (lambda d: [_npz(d, t=np.arange(3.0), poses=np.zeros((1, 5, 6)))], ["traj.npz", "t must"]),
    "chunk-size negative": (lambda d: [_npz(d), "--chunk-size", "-3"], ["--chunk-size"]),
    "min-conditioning nan": (lambda d: [_npz(d), "--min-conditioning", "nan"], ["--min-conditioning"]),
    "robot 1e300": (lambda d: [_npz(d), "--robot", _robot(d, "platform = 1.0", "platform = 1e300")],
                    ["robot.toml", "masses.platform"]),
}
SLOW_BATCH = {  # these compile the batch path (tens of seconds on a loaded machine)
    "near singular, strict": (lambda d: [_npz(d, t=np.linspace(0, .2, 21), poses=(
        NEAR_SINGULAR + np.linspace(0, 1e-4, 21)[:, None])[None]), "--strict"],
        ["traj.npz", "trajectory 0", "near a singularity", "--strict"]),
}


@pytest.mark.parametrize("case", list(BATCH) + [pytest.param(c, marks=pytest.mark.slow) for c in SLOW_BATCH])
def test_batch_refuses(case, tmp_path, capsys):
    build, words = {**BATCH, **SLOW_BATCH}[case]
    argv = build(tmp_path)
    assert_refused(tmp_path, ["batch"] + argv + ["--out", str(tmp_path / "out.csv")], words, capsys)


@pytest.mark.parametrize("out", ["traj.npz", "./traj.npz"])
def test_batch_out_is_input(out, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _npz(tmp_path)
    assert_refused(tmp_path, ["batch", "traj.npz", "--out", out], ["traj.npz", "input"], capsys)


@pytest.mark.slow
def test_batch_chunk_larger_than_data_is_the_data(tmp_path, capsys):
    path = _npz(tmp_path)
    rc, out, err = run(["batch", path, "--out", str(tmp_path / "m.csv"), "--chunk-size", "1000000000000"],
                       capsys)
    assert rc == 0 and err == "", err
    assert np.all(np.isfinite(np.loadtxt(tmp_path / "m.csv", delimiter=",", skiprows=1)))


# --- ttrs identify --------------------------------------------------------------------------

IDENTIFY = {  # builder(folder, cols) -> (log path, extra options)
    "empty": (lambda d, c: (_text(d, "e.csv", ""), []), ["e.csv", "empty"]),
    "header only": (lambda d, c: (_text(d, "h.csv", ",".join(c) + "\n"), []), ["h.csv"]),
    "ragged": (lambda d, c: (_log(d, c, rows=300, edit=None), []), None),  # replaced below
    "nan": (lambda d, c: (_log(d, c, edit=_log_set("q3", 100, np.nan)), []), ["log.csv", "line 102", "column q3"]),
    "q1 1e308": (lambda d, c: (_log(d, c, edit=_log_set("q1", 1500, 1e308)), []),
                 ["log.csv", "line 1502", "column q1"]),
    "q4 = 10": (lambda d, c: (_log(d, c, edit=_log_set("q4", 1500, 10.0)), []),
                ["log.csv", "line 1502", "column q4"]),
    "q2 jump": (lambda d, c: (_log(d, c, edit=_log_set("q2", 1500, c["q2"][1500] + 0.2)), []),
                ["log.csv", "line 1502", "column q2", "jumps"]),
    "force 1e308": (lambda d, c: (_log(d, c, edit=_log_set("Q5", 1500, 1e308)), []),
                    ["log.csv", "line 1502", "column Q5"]),
    "strings": (lambda d, c: (_text(d, "s.csv", ",".join(c) + "\n" + ",".join(["x"] * len(c)) + "\n"), []),
                ["s.csv", "line 2", "not a number"]),
    "non-monotonic": (lambda d, c: (_log(d, c, edit=_log_set("t", 700, 0.0)), []),
                      ["log.csv", "line 702", "not increasing"]),
    "tiny steps": (lambda d, c: (_log(d, c, edit=lambda cc: cc.__setitem__("t", np.arange(3000) * 1e-12)), []),
                   ["log.csv", "below 1e-09 s"]),
    "t in ms": (lambda d, c: (_log(d, c, edit=lambda cc: cc.__setitem__("t", cc["t"] * 1000)), []),
                ["log.csv", "1 Hz", "milliseconds"]),
    "non-utf8": (lambda d, c: (_text(d, "b.csv", b"t,q1\xff\n1,2\n"), []), ["b.csv", "UTF-8"]),
    "npz object": (lambda d, c: (_log(d, {**c, "q1": np.array([{}] * 3000, dtype=object)}, name="o.npz"), []),
                   ["o.npz", "q1", "object array"]),
    "npz pickle": (lambda d, c: (_text(d, "p.npz", pickle.dumps(c)), []), ["p.npz", "pickle"]),
    "npz strings": (lambda d, c: (_log(d, {**c, "Q1": np.full(3000, "a")}, name="s.npz"), []),
                    ["s.npz", "Q1", "dtype"]),
    "out read-only": (lambda d, c: (_log(d, c), ["--out", "/proc/ttrs_fuzz.toml"]),
                      ["/proc/ttrs_fuzz.toml", "not writable"]),
    "npz 2-D": (lambda d, c: (_log(d, {**c, "q1": np.zeros((3000, 2))}, name="w.npz"), []), ["w.npz", "q1", "1-D"]),
    "cutoff 1e-6": (lambda d, c: (_log(d, c), ["--cutoff", "1e-6"]), ["log.csv", "cut-off", "resolve"]),
    "cutoff nan": (lambda d, c: (_log(d, c), ["--cutoff", "nan"]), ["--cutoff"]),
    "holdout 2": (lambda d, c: (_log(d, c), ["--holdout", "2"]), ["--holdout"]),
    "chunk-size negative": (lambda d, c: (_log(d, c), ["--chunk-size", "-5"]), ["--chunk-size"]),
    "decimate 0": (lambda d, c: (_log(d, c), ["--decimate", "0"]), ["--decimate"]),
    "mass-prior inf": (lambda d, c: (_log(d, c), ["--mass-prior", "inf"]), ["--mass-prior"]),
    "out = log": (lambda d, c: (_log(d, c), ["--out", str(d / "log.csv")]), ["log.csv", "input"]),
    "out = robot": (lambda d, c: (_log(d, c), ["--out", str(d / "robot.toml")]), ["robot.toml", "input"]),
    "out missing folder": (lambda d, c: (_log(d, c), ["--out", str(d / "no" / "o.toml")]), ["o.toml", "exist"]),
    "report overlaps out": (lambda d, c: (_log(d, c), ["--out", str(d / "o.toml"), "--report", str(d)]),
                            ["--report", "overlap"]),
}
IDENTIFY["ragged"] = (lambda d, c: (_text(d, "r.csv", ",".join(c) + "\n" + ",".join(["1"] * len(c)) + "\n1,2\n"),
                                    []), ["r.csv", "line 3", "cells"])


@pytest.mark.parametrize("case", list(IDENTIFY))
def test_identify_refuses(case, tmp_path, capsys, log_columns):
    build, words = IDENTIFY[case]
    robot = _robot(tmp_path)
    path, extra = build(tmp_path, log_columns)
    argv = ["identify", path, "--robot", robot, "--no-progress"]
    if "--out" not in extra:
        argv += ["--out", str(tmp_path / "out.toml")]
    assert_refused(tmp_path, argv + extra, words, capsys)


@pytest.mark.slow
def test_identify_warns_on_a_short_log(tmp_path, capsys, log_columns):
    path = _log(tmp_path, log_columns, rows=300)
    rc, out, err = run(["identify", path, "--robot", _robot(tmp_path), "--out", str(tmp_path / "o.toml"),
                        "--no-progress", "--chunk-size", "100000000000"], capsys)
    assert rc == 0, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ttrs: warning: ") and "short log" in lines[0]
    assert "filter lengths" in lines[0] and "Traceback" not in err


# --- ttrs optimize --------------------------------------------------------------------------

FREE = ["--start", "0.04,-0.03,0.5,0,0,0", "--end=-0.04,0.03,0.52,0.05,0,0", "--duration", "0.6"]
OPTIMIZE = {
    "timing nodes 1e7": (lambda d: ["timing", "--duration", "4.7", "--nodes", "10000000"], ["--nodes", "GiB"]),
    "timing nodes negative": (lambda d: ["timing", "--duration", "4.7", "--nodes", "-3"], ["--nodes"]),
    "timing duration nan": (lambda d: ["timing", "--duration", "nan"], ["--duration"]),
    "timing duration huge": (lambda d: ["timing", "--duration", "1e12"], ["--duration", "output rows"]),
    "timing rate 0": (lambda d: ["timing", "--duration", "4.7", "--rate", "0"], ["--rate"]),
    "timing max-force negative": (lambda d: ["timing", "--max-force=-1,5,5"], ["--max-force"]),
    "timing path 1e308": (lambda d: ["timing", "--duration", "1", "--path", _text(d, "w.csv", _csv_text(
        POSE_NAMES[1:], [[0, 0, .5, 0, 0, 0], [0, 1e308, .5, 0, 0, 0]]))], ["w.csv", "line 3", "column Y"]),
    "timing path non-utf8": (lambda d: ["timing", "--duration", "1", "--path", _text(d, "w.csv", b"\xff\xfe")],
                             ["w.csv", "UTF-8"]),
    "timing out = path": (lambda d: ["timing", "--duration", "1", "--path", _text(d, "w.csv", _csv_text(
        POSE_NAMES[1:], [[0, 0, .5, 0, 0, 0], [0.01, 0, .5, 0, 0, 0]])), "--out", str(d / "w.csv")],
        ["w.csv", "input"]),
    "free control points 1e5": (lambda d: ["free"] + FREE + ["--control-points", "100000", "--samples", "100000"],
                                ["--control-points", "memory"]),
    "free via out of reach": (lambda d: ["free"] + FREE + ["--via", "1,1,0.5,0,0,0"], ["--via", "via pose 1"]),
    "free stroke-max nan": (lambda d: ["free"] + FREE + ["--stroke-max", "nan"], ["--stroke-max"]),
    "free velocity negative": (lambda d: ["free"] + FREE + ["--max-velocity", "-1"], ["--max-velocity"]),
    "free start 1e308": (lambda d: ["free", "--start", "1e308,0,0.5,0,0,0", "--end=0,0,0.5,0,0,0",
                                    "--duration", "1"], ["--start"]),
    "free out = plot": (lambda d: ["free"] + FREE + ["--out", str(d / "a"), "--plot", str(d / "a")], ["same file"]),
    "excite duration huge": (lambda d: ["excite", "--duration", "1e9"], ["--duration", "output rows"]),
    "excite max-iter negative": (lambda d: ["excite", "--duration", "3", "--max-iter", "-1"], ["--max-iter"]),
    "excite pose nan": (lambda d: ["excite", "--duration", "3", "--pose", "nan,0,0.5,0,0,0"], ["--pose"]),
    "excite robot binary": (lambda d: ["excite", "--duration", "3", "--robot", _robot(d, raw=b"\xff\xfe\x00 = 1")],
                            ["robot.toml", "not a text TOML file"]),
}


@pytest.mark.parametrize("case", list(OPTIMIZE))
def test_optimize_refuses(case, tmp_path, capsys):
    build, words = OPTIMIZE[case]
    assert_refused(tmp_path, ["optimize"] + build(tmp_path), words, capsys)


# --- signals --------------------------------------------------------------------------------

_RUNNER = ("import sys\n"
           "from ttrs_jax.cli import main\n"
           "print('ready', flush=True)\n"
           "sys.argv = ['ttrs'] + sys.argv[1:]\n"
           "main()\n")


def _start(folder, argv):
    return subprocess.Popen([sys.executable, "-c", _RUNNER] + argv, cwd=folder, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _start_runs(tmp_path, argv_of, delays):
    """Start one run per delay in its own folder (all at once: the machine has few cores)."""
    runs = []
    for k, delay in enumerate(delays):
        folder = tmp_path / f"run{k}"
        folder.mkdir()
        argv = argv_of(folder)
        runs.append((delay, folder, _start(folder, argv), snapshot(folder)))
    return runs


def _finish_runs(runs, signum, timeout=240):
    """Send ``signum`` ``delay`` seconds after each run is past its imports (delay None: as soon
    as a temporary output file exists); return [(delay, folder, rc, stdout, stderr, before)]."""
    for delay, folder, proc, _ in runs:
        assert proc.stdout.readline().strip() == "ready"
        if delay is None:
            end = time.monotonic() + timeout
            while not any(p.name.startswith(".ttrs.") for p in folder.iterdir()) and proc.poll() is None:
                assert time.monotonic() < end
                time.sleep(0.005)
        else:
            time.sleep(delay)
        proc.send_signal(signum)
    results = []
    for delay, folder, proc, before in runs:
        out, err = proc.communicate(timeout=timeout)
        results.append((delay, folder, proc.returncode, out, err, before))
    return results


def _signal_runs(tmp_path, argv_of, delays, signum):
    return _finish_runs(_start_runs(tmp_path, argv_of, delays), signum)


def _check_interrupted(results, status, outputs):
    for delay, folder, rc, _, err, before in results:
        assert "Traceback" not in err and "Warning" not in err, (delay, err)
        names = {p.name for p in folder.iterdir()}
        assert not [n for n in names if n.startswith(".")], (delay, names)  # no temporary file
        if rc == 0:  # the signal came after the run ended: complete outputs, no message
            assert all(n in names for n in outputs), (delay, names)
            continue
        assert rc == status, (delay, rc, err)
        assert err == "ttrs: interrupted\n", (delay, err)
        assert snapshot(folder) == before, delay  # no partial or new file
    assert any(r[2] == status for r in results)  # at least one signal landed inside a run


def test_signals_during_simulate(tmp_path):
    """Five SIGINTs and a SIGTERM at different moments (the last SIGINT and the SIGTERM once the
    temporary output exists), all runs at once."""
    def argv(d):
        return ["simulate", "--rate", "5000", "--out", str(d / "f.csv"), "--plot", str(d / "f.png")]

    (tmp_path / "int").mkdir()
    (tmp_path / "term").mkdir()
    runs = [(tmp_path / "int", [0.05, 0.2, 0.6, 1.2, None], signal.SIGINT, 130),
            (tmp_path / "term", [None], signal.SIGTERM, 143)]
    started = [_start_runs(folder, argv, delays) for folder, delays, _, _ in runs]
    for (_, _, signum, status), procs in zip(runs, started, strict=True):
        _check_interrupted(_finish_runs(procs, signum), status, ["f.csv", "f.png"])


@pytest.mark.slow
def test_sigint_repeated_inside_ipopt_and_identify(tmp_path, log_columns):
    """SIGINT inside IPOPT (CasADi catches it) and inside identify, five delays each; SIGTERM
    during identify --report leaves no temporary report folder."""
    log = _log(tmp_path, log_columns)
    for name in ("timing", "id", "idt"):
        (tmp_path / name).mkdir()
    timing = _signal_runs(tmp_path / "timing", lambda d: [
        "optimize", "timing", "--duration", "4.7", "--nodes", "3000", "--out", str(d / "t.csv")],
        [0.5, 1.0, 2.0, 3.0, 4.0], signal.SIGINT)
    _check_interrupted(timing, 130, ["t.csv"])

    def identify(d):
        shutil.copy(log, d / "log.csv")
        return ["identify", "log.csv", "--robot", _robot(d), "--out", "o.toml", "--report", "rep"]

    _check_interrupted(_signal_runs(tmp_path / "id", identify, [0.3, 0.8, 1.5, 2.5, None], signal.SIGINT),
                       130, ["o.toml", "rep"])
    _check_interrupted(_signal_runs(tmp_path / "idt", identify, [0.5, 1.5, 3.0], signal.SIGTERM),
                       143, ["o.toml", "rep"])
