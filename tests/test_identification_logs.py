"""Malformed and unusable logs: one-line errors naming the problem, never a partial output file."""

import argparse
import re
from pathlib import Path

import numpy as np
import pytest

import ttrs_jax as tj
from identification import ExcitationError, MotionLog, identify, read_log, validate_columns
from identification.log import write_log_npz
from ttrs_jax.io import InputError, write_csv


def _columns(n=600, rate=1000.0):
    """A plausible slow log (no dynamics needed for the format checks)."""
    t = np.arange(n) / rate
    robot = tj.paper_robot()
    pose = np.array([0.0, 0.0, 0.45, 0.0, 0.0, 0.0])
    joints = np.asarray(tj.inverse_kinematics(robot, pose))[:6]
    cols = {"t": t}
    for j in range(6):
        cols[f"q{j + 1}"] = joints[j] + 0.01 * np.sin(2 * np.pi * (1 + j) * t)
        cols[f"Q{j + 1}"] = np.cos(t + j)
    cols["extra"] = np.zeros(n)
    return cols


def _run_cli(tmp_path, log_path):
    from identification.cli import register

    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    parser = argparse.ArgumentParser(prog="ttrs")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["identify", str(log_path), "--robot", str(tmp_path / "robot.toml"),
                              "--out", str(tmp_path / "out.toml"), "--report",
                              str(tmp_path / "report"), "--no-progress"])
    return args.func(args)


def _expect_error(tmp_path, cols, match, name="log.csv"):
    path = tmp_path / name
    if name.endswith(".npz"):
        np.savez(path, **cols)
    else:
        write_csv(path, cols)
    return _expect_file_error(tmp_path, path, match)


def _expect_file_error(tmp_path, path, match):
    with pytest.raises(InputError, match=match) as info:
        _run_cli(tmp_path, path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    assert not (tmp_path / "out.toml").exists() and not (tmp_path / "report").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    return message


def test_missing_column(tmp_path):
    cols = _columns()
    del cols["Q4"]
    _expect_error(tmp_path, cols, "missing column.*Q4")


def test_nan_names_line_and_column(tmp_path):
    cols = _columns()
    cols["q3"][10] = np.nan
    _expect_error(tmp_path, cols, r"line 12, column q3")


@pytest.mark.parametrize("name", ["log.npz", "log.parquet"])
def test_files_without_lines_name_the_sample(tmp_path, name):
    """.npz and Parquet errors name the 0-based sample (a CSV error names the file line)."""
    def expect(cols, match):
        if name.endswith(".parquet"):
            pytest.importorskip("pyarrow")
            message = _expect_file_error(tmp_path, _parquet(tmp_path, cols, name), match)
        else:
            message = _expect_error(tmp_path, cols, match, name)
        assert "line" not in message.removeprefix(f"{tmp_path / name}: "), message

    cols = _columns()
    cols["q3"][10] = np.nan
    expect(cols, r"sample 10, column q3: value is nan")
    cols = _columns()
    cols["Q2"][7] = 1e12
    expect(cols, r"sample 7, column Q2: 1e\+12 is beyond")
    cols = _columns()
    cols["t"][300] = cols["t"][299]
    expect(cols, r"time is not increasing at sample 300 \(duplicated")
    cols = _columns()
    cols["t"][301:] += 0.0006  # one step of 1.6 ms among 1 ms steps: jitter, not a gap
    expect(cols, r"non-uniform sampling at sample 301 ")
    cols = _columns()
    cols["q2"][400:] += 0.5  # 0.5 m in 1 ms
    expect(cols, r"sample 400 \(t = 0.4 s\), column q2: jumps")


@pytest.mark.parametrize("what", ["duplicated", "decreasing"])
def test_bad_time(tmp_path, what):
    cols = _columns()
    cols["t"][50] = cols["t"][49] if what == "duplicated" else cols["t"][48]
    _expect_error(tmp_path, cols, what)


def test_non_uniform_rate(tmp_path):
    cols = _columns()
    cols["t"][300:] += 0.0005
    _expect_error(tmp_path, cols, "non-uniform sampling")


def test_too_short(tmp_path):
    cols = {k: v[:150] for k, v in _columns().items()}
    _expect_error(tmp_path, cols, "too short", name="short.npz")


def test_non_numeric_cell(tmp_path):
    cols = _columns()
    path = tmp_path / "text.csv"
    write_csv(path, cols)
    lines = path.read_text().splitlines()
    parts = lines[5].split(",")
    parts[lines[0].split(",").index("q2")] = "abc"
    lines[5] = ",".join(parts)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="line 6, column q2"):
        _run_cli(tmp_path, path)
    assert not (tmp_path / "out.toml").exists()


def test_out_of_workspace_names_the_sample(tmp_path):
    cols = _columns()
    cols["q4"][400:] += 0.5  # chain 1's vertical slider far above the others: no assembly
    message = _expect_error(tmp_path, cols, "sample")
    assert any(s in message for s in ("forward kinematics did not converge", "out of reach",
                                      "forward kinematics reaches only an assembly"))
    match = re.search(r"sample (\d+) \(t = ([0-9.]+) s\)", message)
    assert match and float(match.group(2)) == pytest.approx(int(match.group(1)) / 1000.0)
    assert 330 < int(match.group(1)) <= 400  # the step at sample 400, smeared by the filter


def test_forces_unrelated_to_the_motion_are_a_one_line_error(tmp_path):
    """The format-check log's forces (cosines) do not follow its motion: the robust fit's
    weights leave a singular system, named in one line (it was a LinAlgError traceback)."""
    message = _expect_error(tmp_path, _columns(), "robust .Huber. fit's weighted normal equations are singular")
    assert "--robust none" in message


def test_static_log_is_too_poorly_excited(tmp_path):
    cols = _columns()
    for j in range(6):
        cols[f"q{j + 1}"] = np.full_like(cols["t"], cols[f"q{j + 1}"][0])
    message = _expect_error(tmp_path, cols, "poorly excited")
    assert "rank" in message


def test_csv_and_npz_read_the_same(tmp_path):
    cols = _columns()
    write_csv(tmp_path / "a.csv", cols, fmt="%.17g")
    a = read_log(tmp_path / "a.csv")
    log = MotionLog(a.times, a.joints, a.forces, None, "x")
    write_log_npz(tmp_path / "b.npz", log)
    b = read_log(tmp_path / "b.npz")
    np.testing.assert_array_equal(a.joints, b.joints)
    np.testing.assert_array_equal(a.forces, b.forces)
    assert a.sample_rate == pytest.approx(1000.0)


def test_parquet_optional(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    cols = _columns()
    pq.write_table(pa.table(cols), tmp_path / "a.parquet")
    log = read_log(tmp_path / "a.parquet")
    np.testing.assert_array_equal(log.times, cols["t"])


def test_validate_columns_unequal_lengths():
    cols = _columns()
    cols["Q2"] = cols["Q2"][:-1]
    with pytest.raises(InputError, match="column Q2 has 599 values"):
        validate_columns(cols, "mem")


def test_excitation_error_is_an_input_error():
    assert issubclass(ExcitationError, InputError)
    with pytest.raises(InputError, match="holdout"):
        identify(validate_columns(_columns(), "mem"), tj.paper_robot(), holdout=1.5)


def _parquet(tmp_path, cols, name="a.parquet"):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    path = tmp_path / name
    pq.write_table(pa.table(cols), path)
    return path


def test_parquet_reads_like_csv_and_ignores_text_columns(tmp_path):
    cols = _columns()
    write_csv(tmp_path / "a.csv", cols, fmt="%.17g")
    cols["comment"] = ["x"] * len(cols["t"])  # an extra non-numeric column is ignored
    log = read_log(_parquet(tmp_path, cols))
    ref = read_log(tmp_path / "a.csv")
    np.testing.assert_array_equal(log.joints, ref.joints)
    np.testing.assert_array_equal(log.forces, ref.forces)
    assert log.poses is None


def test_malformed_parquet_missing_column(tmp_path):
    cols = _columns()
    del cols["q5"]
    path = _parquet(tmp_path, cols)
    with pytest.raises(InputError, match="missing column.*q5") as info:
        _run_cli(tmp_path, path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    assert not (tmp_path / "out.toml").exists()


def test_malformed_parquet_text_in_a_used_column_and_nulls(tmp_path):
    cols = _columns()
    cols["Q3"] = ["abc"] * len(cols["t"])
    with pytest.raises(InputError, match="column Q3 is not numeric"):
        read_log(_parquet(tmp_path, cols))
    pa = pytest.importorskip("pyarrow")
    cols = _columns()
    q2 = list(cols["q2"])
    q2[20] = None
    cols["q2"] = pa.array(q2, type=pa.float64())
    with pytest.raises(InputError, match="sample 20, column q2: no value"):  # Parquet has no lines
        read_log(_parquet(tmp_path, cols, "nulls.parquet"))


def test_corrupt_parquet_file(tmp_path):
    pytest.importorskip("pyarrow")
    path = tmp_path / "bad.parquet"
    path.write_bytes(b"this is not parquet\n" * 10)
    with pytest.raises(InputError, match="cannot read as Parquet") as info:
        read_log(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_parquet_without_pyarrow_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(InputError, match="needs the optional package pyarrow"):
        read_log(tmp_path / "a.parquet")


@pytest.mark.parametrize("dead", [("Q1", "Q2", "Q3", "Q4", "Q5", "Q6"), ("Q3",)])
def test_constant_force_column(tmp_path, dead):
    """Regression: all-zero forces gave RuntimeWarnings and 'array must not contain infs or NaNs';
    one dead channel was fitted silently."""
    cols = _columns()
    for c in dead:
        cols[c] = np.zeros_like(cols["t"])
    _expect_error(tmp_path, cols, f"column {dead[0]} is constant")


def _csv_lines(tmp_path, cols=None):
    write_csv(tmp_path / "plain.csv", cols or _columns(), fmt="%.17g")
    return (tmp_path / "plain.csv").read_text().splitlines()


def test_quoted_header_and_byte_order_mark_are_accepted(tmp_path):
    """Regression: an Excel export (quoted names, UTF-8 BOM) was 'missing column(s) t'."""
    lines = _csv_lines(tmp_path)
    plain = read_log(tmp_path / "plain.csv")
    quoted = ",".join(f'"{h}"' for h in lines[0].split(","))
    (tmp_path / "excel.csv").write_text("\r\n".join([quoted] + lines[1:]) + "\r\n",
                                        encoding="utf-8-sig")
    (tmp_path / "bom.csv").write_text("\n".join(lines) + "\n", encoding="utf-8-sig")
    for name in ("excel.csv", "bom.csv"):
        log = read_log(tmp_path / name)
        np.testing.assert_array_equal(log.joints, plain.joints)
        np.testing.assert_array_equal(log.forces, plain.forces)


def test_duplicated_column_is_an_error(tmp_path):
    """Regression: with two Q1 columns the last one silently won."""
    lines = _csv_lines(tmp_path)
    (tmp_path / "dup.csv").write_text("\n".join([lines[0] + ",Q1"] + [r + ",0.5" for r in lines[1:]]))
    (tmp_path / "plain.csv").unlink()
    message = _expect_file_error(tmp_path, tmp_path / "dup.csv", "column Q1 appears 2 times")
    assert "header" in message


@pytest.mark.parametrize("edit", ["long", "long_then_short", "short_then_long"])
def test_row_with_a_wrong_cell_count_names_its_line(tmp_path, edit):
    """Regression: one extra cell was accepted; a long and a short row shifted the rows between
    them and the error named the wrong line and problem."""
    lines = _csv_lines(tmp_path)
    (tmp_path / "plain.csv").unlink()
    long_row, short_row = {"long": (100, None), "long_then_short": (100, 101),
                           "short_then_long": (101, 100)}[edit]
    lines[long_row] += ",7.0"
    if short_row is not None:
        lines[short_row] = lines[short_row].rsplit(",", 1)[0]
    (tmp_path / "ragged.csv").write_text("\n".join(lines) + "\n")
    first = min(r for r in (long_row, short_row) if r is not None)
    header = len(lines[0].split(","))
    cells = header + 1 if first == long_row else header - 1
    _expect_file_error(tmp_path, tmp_path / "ragged.csv",
                       f"line {first + 1} has {cells} cells, header has {header}")


def test_csv_reader_rejects_a_long_row_and_skips_blank_lines():
    """ttrs_jax.io.read_csv_columns (also ttrs simulate's reader): a row longer than the header
    is an error naming its line, counted in the file (blank lines included)."""
    import tempfile
    from pathlib import Path

    from ttrs_jax.io import read_csv_columns

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "a.csv"
        path.write_text("t,X\n0,1\n\n1,2\n2,3,4\n")
        with pytest.raises(InputError, match="line 5 has 3 cells, header has 2"):
            read_csv_columns(path, ["t"])
        path.write_text("t,X\n0,1\n\n1,2\n2,3\n")
        np.testing.assert_array_equal(read_csv_columns(path, ["t"])["X"], [1.0, 2.0, 3.0])


@pytest.mark.parametrize("case, match", [
    ("npy", "not an .npz archive"),
    ("empty", "empty file"),
    ("complex", "array Q1 has dtype complex128"),
    ("bool", "array Q1 has dtype bool"),
    ("text", "array Q1 has dtype <U"),
    ("2d", r"array q1 has shape \(600, 2\)"),
    ("column", r"array t has shape \(600, 1\)"),
])
def test_malformed_npz(tmp_path, case, match):
    """Regression: np.save into a .npz name (TypeError) and a zero-byte file (EOFError) were
    tracebacks; complex (imaginary part dropped), bool and 2-D arrays were accepted."""
    cols = _columns()
    path = tmp_path / "log.npz"
    if case == "npy":
        with open(path, "wb") as f:
            np.save(f, cols["t"])
    elif case == "empty":
        path.write_bytes(b"")
    else:
        cols.update({"complex": {"Q1": cols["Q1"] + 1j}, "bool": {"Q1": cols["Q1"] > 0},
                     "text": {"Q1": cols["Q1"].astype(str)},
                     "2d": {"q1": np.stack([cols["q1"]] * 2, axis=1)},
                     "column": {"t": cols["t"][:, None]}}[case])
        np.savez(path, **cols)
    _expect_file_error(tmp_path, path, match)


@pytest.mark.parametrize("size", [0, -5])
def test_chunk_size_must_be_positive(size):
    """Regression: 0 gave 'range() arg 3 must not be zero', -5 a false 'poorly excited'."""
    with pytest.raises(InputError, match=f"chunk size must be >= 1 samples, got {size}"):
        identify(validate_columns(_columns(), "mem"), tj.paper_robot(), chunk_size=size)


def _cli_main(tmp_path, *argv):
    from identification.cli import main

    return main(["identify", str(tmp_path / "never_read.csv"), "--robot",
                 str(tmp_path / "robot.toml"), "--no-progress", *argv])


@pytest.mark.parametrize("out, report", [("r", "r"), ("r/id.toml", "r"), ("r/id.toml", "r/id.toml/x")])
def test_out_and_report_must_not_overlap(tmp_path, capsys, out, report):
    """Regression: --out equal to or inside --report failed after the fit and left the report
    folder behind. Now an error before the log is even read (it does not exist here)."""
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    (tmp_path / out).parent.mkdir(exist_ok=True)  # a valid --out on its own
    before = sorted(tmp_path.rglob("*"))
    rc = _cli_main(tmp_path, "--out", str(tmp_path / out), "--report", str(tmp_path / report))
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("ttrs: error:") and "overlap" in err and err.count("\n") == 1
    assert sorted(tmp_path.rglob("*")) == before


def test_unusable_report_folder_fails_before_the_fit(tmp_path, capsys):
    """Regression: --report under a file or in an unwritable place failed only after the fit,
    naming a temporary path."""
    (tmp_path / "afile").write_text("x")
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    cases = [(tmp_path / "afile" / "rep", "afile is a file, not a folder")]
    if Path("/proc").is_dir():  # unwritable even for root (os.access says yes to root)
        cases.append((Path("/proc/ttrs_report"), "cannot write in /proc"))
    for report, match in cases:
        rc = _cli_main(tmp_path, "--out", str(tmp_path / "id.toml"), "--report", str(report))
        err = capsys.readouterr().err
        assert rc == 1 and match in err and err.count("\n") == 1 and ".ttrs_report" not in err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "robot.toml"]


def test_unwritable_out_fails_before_the_fit(tmp_path, capsys):
    """Regression: --out in a place root may not write (os.access says yes to root) failed only
    after the fit; the log here does not exist, so only an up-front check can answer."""
    tj.save_robot(tj.paper_robot(), tmp_path / "robot.toml")
    (tmp_path / "afile").write_text("x")
    cases = [(tmp_path / "nofolder" / "id.toml", "does not exist")]
    if Path("/proc").is_dir():
        cases.append((Path("/proc/ttrs_id.toml"), "folder /proc is not writable"))
    for out, match in cases:
        rc = _cli_main(tmp_path, "--out", str(out))
        err = capsys.readouterr().err
        assert rc == 1 and match in err and err.count("\n") == 1, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "robot.toml"]
