"""Malformed and unusable logs: one-line errors naming the problem, never a partial output file."""

import argparse
import re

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
    with pytest.raises(InputError, match="line 22, column q2"):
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
