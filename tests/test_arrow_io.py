"""Arrow I/O (ttrs_jax.io): the Arrow CSV reader returns exactly what the careful reader returns
(same arrays on good files, same one-line message on bad ones), Parquet reads and writes, and
write_csv's numbers read back exactly (or rounded exactly as ``%.Ng``)."""
import subprocess
import sys

import numpy as np
import pytest

from ttrs_jax import io as tio
from ttrs_jax.errors import InputError
from ttrs_jax.io import read_csv_careful, read_table_columns, round_significant, write_csv

pytest.importorskip("pyarrow")

POSE = ["t", "X", "Y", "Z", "psi", "theta", "phi"]
LOG = ["t"] + [f"q{j}" for j in range(1, 7)] + [f"Q{j}" for j in range(1, 7)]
POSE6 = ["X", "Y", "Z", "psi", "theta", "phi"]


def _outcome(read, path, required, optional=()):
    """('ok', columns) or ('error', message) of one reader on one file."""
    try:
        return "ok", read(path, required, optional)
    except InputError as e:
        return "error", str(e)


def _table_text(names, rows):
    return ",".join(names) + "\n" + "".join(",".join(r) + "\n" for r in rows)


_GOOD_ROWS = [["0", "0", "0", "0.5", "0", "0", "0"], ["0.1", "1e-3", "-2.5E-4", "0.5", "0", "0.01", "-0"],
              ["0.2", ".5", "5.", "+0.25", "1", "2", "3"]]

# (file name, bytes, required columns): the malformed inputs of test_fuzz, test_cli,
# test_errors and test_identification_logs, and the clean variants the careful reader accepts.
CASES = {
    # bad files (test_fuzz SIMULATE / IDENTIFY, test_cli bad_cases, test_identification_logs)
    "empty": (b"", POSE),
    "header only": (",".join(POSE).encode() + b"\n", POSE),
    "ragged short": (_table_text(POSE, _GOOD_ROWS[:1] + [["0.1", "0", "0", "0.5", "0"]]).encode(), POSE),
    "ragged long": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "0", "0.5", "0", "0", "0", "7"]]).encode(), POSE),
    "long then short": (b"t,X\n0,1\n\n1,2\n2,3,4\n3\n", ["t"]),
    "nan": (_table_text(POSE, _GOOD_ROWS + [["0.3", "nan", "0", "0.5", "0", "0", "0"]]).encode(), POSE),
    "NaN text": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "NaN", "0.5", "0", "0", "0"]]).encode(), POSE),
    "inf": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "0", "inf", "0", "0", "0"]]).encode(), POSE),
    "-Infinity": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "0", "-Infinity", "0", "0", "0"]]).encode(), POSE),
    "nan after a blank line": (b"t,X\n0,1\n\n1,2\n2,nan\n", ["t", "X"]),
    "nan, blank lines at the end": (b"t,X\n0,1\n1,nan\n\n\n", ["t", "X"]),
    "nan, CRLF": (b"t,X\r\n0,1\r\n1,2\r\n2,nan\r\n", ["t", "X"]),
    "inf, CR only, no final line end": (b"t,X\r0,1\r1,2\r2,-inf", ["t", "X"]),
    "nan, mixed line ends": (b"t,X\r\n0,1\n1,2\r2,nan\n", ["t", "X"]),
    "nan in two columns": (b"t,X,Y\n0,1,2\n1,2,nan\n2,nan,3\n", ["t", "X", "Y"]),
    "nan in an extra column first": (b"t,W,X\n0,nan,2\n1,2,inf\n", ["t", "X"]),
    "1e400": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "0", "1e400", "0", "0", "0"]]).encode(), POSE),
    "string": (_table_text(POSE, [["0", "0", "0", "abc", "0", "0", "0"]]).encode(), POSE),
    "all strings": (_table_text(LOG, [["x"] * len(LOG)]).encode(), LOG),
    "text (test_cli)": (b"t,X,Y,Z,psi,theta,phi\n0,a,0,0.5,0,0,0\n", POSE),
    "empty cell": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "", "0.5", "0", "0", "0"]]).encode(), POSE),
    "N/A cell": (_table_text(POSE, _GOOD_ROWS + [["0.3", "0", "N/A", "0.5", "0", "0", "0"]]).encode(), POSE),
    "NUL in a cell": (b"t,X\n0,1\n1,2\x00\n", ["t", "X"]),
    "missing column": (b"t,X,Y,Z\n0,0,0,0.5\n", POSE),
    "duplicated column": (b"t,X,X\n0,1,2\n1,2,3\n", ["t", "X"]),
    "non-utf8 header": (b"t,X\xff\xfe\n\x00\x01", ["t", "X"]),
    "non-utf8 cell": (b"t,q1\xff\n1,2\n", ["t"]),
    "non-utf8 body": (b"t,X\n0,1\n1,\xff\n", ["t", "X"]),
    "quoted line break in a cell": (b't,X\n0,1\n1,"2\n3"\n', ["t", "X"]),
    "unbalanced quote": (b't,X\n0,1\n1,"2\n', ["t", "X"]),
    "space inside a number": (b"t,X\n0,1\n1,2 5\n", ["t", "X"]),
    "hex": (b"t,X\n0,1\n1,0x10\n", ["t", "X"]),
    # good files: Arrow must give the careful reader's arrays
    "plain": (_table_text(POSE, _GOOD_ROWS).encode(), POSE),
    "no final newline": (_table_text(POSE, _GOOD_ROWS).encode()[:-1], POSE),
    "CRLF": (_table_text(POSE, _GOOD_ROWS).replace("\n", "\r\n").encode(), POSE),
    "CR only": (_table_text(POSE, _GOOD_ROWS).replace("\n", "\r").encode(), POSE),
    "BOM, quoted header, CRLF (Excel)": (
        ("\ufeff" + ",".join(f'"{n}"' for n in POSE) + "\r\n"
         + _table_text(POSE, _GOOD_ROWS).split("\n", 1)[1].replace("\n", "\r\n")).encode(), POSE),
    "BOM": (("\ufeff" + _table_text(POSE, _GOOD_ROWS)).encode(), POSE),
    "blank lines": (b"t,X\n0,1\n\n1,2\n\n\n2,3\n", ["t"]),
    "whitespace-only line": (b"t,X\n0,1\n   \n1,2\n", ["t"]),
    "line of empty cells": (b"t,X\n0,1\n,\n1,2\n", ["t"]),
    "blank first line": (b"\nt,X\n0,1\n1,2\n", ["t"]),
    "spaces around names and numbers": (b" t , X \n 0 , 1\n1\t,2 \n", ["t", "X"]),
    "quoted numbers": (b't,X\n"0",1\n1,"2.5"\n', ["t", "X"]),
    "extra text column": (b"t,X,note\n0,1,start\n1,2,\n2,3,nan\n", ["t", "X"]),
    "extra column nan and inf": (b"t,X,W\n0,1,nan\n1,2,inf\n2,3,-inf\n", ["t", "X"]),
    "extra column N/A": (b"t,X,W\n0,1,N/A\n1,2,1\n", ["t", "X"]),
    "duplicated extra column": (b"t,X,W,W\n0,1,2,3\n1,2,3,4\n", ["t"]),
    "underscores (Python's float reads them)": (b"t,X\n0,1_000\n1,2\n", ["t", "X"]),
    "unicode digits": ("t,X\n0,\u0661\n1,2\n".encode(), ["t", "X"]),
    "non-breaking space": ("t,X\n0,1\u00a0\n1,2\n".encode(), ["t", "X"]),
    "integers and exponents": (b"t,X\n0,12\n1,-3E+2\n2,00012\n3,1e-400\n", ["t", "X"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_arrow_and_careful_reader_agree(tmp_path, case):
    data, required = CASES[case]
    path = tmp_path / "case.csv"
    path.write_bytes(data)
    kind, careful = _outcome(read_csv_careful, path, required)
    kind_arrow, arrow = _outcome(read_table_columns, path, required)
    assert kind_arrow == kind, (arrow, careful)
    if kind == "error":
        assert arrow == careful and "\n" not in arrow and str(path) in arrow
    else:
        assert list(arrow) == list(careful)
        for name in careful:
            assert arrow[name].dtype == np.float64
            np.testing.assert_array_equal(arrow[name], careful[name])


@pytest.mark.parametrize("case", ["underscores (Python's float reads them)", "unicode digits",
                                  "non-breaking space"])
def test_numbers_python_reads_but_no_csv_writer_emits_are_refused(tmp_path, case):
    data, required = CASES[case]
    (tmp_path / "c.csv").write_bytes(data)
    with pytest.raises(InputError, match=r"c.csv: line 2, column X: not a number"):
        read_table_columns(tmp_path / "c.csv", required)


def test_non_finite_values_are_worded_without_the_careful_reader(tmp_path, monkeypatch):
    """A NaN in a long log (a logger's dropout) is named from Arrow's arrays when the rows are
    one per line; the message is the careful reader's (compared above)."""
    data, required = CASES["nan, CRLF"]
    (tmp_path / "c.csv").write_bytes(data)
    monkeypatch.setattr(tio, "read_csv_careful", None)
    with pytest.raises(InputError, match=r"c.csv: line 4, column X: value is nan$"):
        read_table_columns(tmp_path / "c.csv", required)


def test_missing_file_and_folder_messages_agree(tmp_path):
    for path in (tmp_path / "absent.csv", tmp_path):
        assert _outcome(read_table_columns, path, POSE) == _outcome(read_csv_careful, path, POSE)
    assert "no such file" in _outcome(read_table_columns, tmp_path / "absent.csv", POSE)[1]


def test_clean_files_take_the_arrow_path(tmp_path, monkeypatch):
    """The comparison above is not vacuous: clean files are read without the careful reader."""
    for case in ("plain", "CRLF", "CR only", "BOM, quoted header, CRLF (Excel)", "blank lines",
                 "spaces around names and numbers", "extra column nan and inf", "integers and exponents"):
        data, required = CASES[case]
        (tmp_path / "c.csv").write_bytes(data)
        expected = read_csv_careful(tmp_path / "c.csv", required)

        def careful_not_allowed(*args, case=case, **kwargs):
            raise AssertionError(f"{case}: fell back to the careful reader")

        with monkeypatch.context() as m:
            m.setattr(tio, "read_csv_careful", careful_not_allowed)
            got = read_table_columns(tmp_path / "c.csv", required)
        assert list(got) == list(expected)
        for name in expected:
            np.testing.assert_array_equal(got[name], expected[name])


def test_random_numbers_parse_to_the_same_doubles(tmp_path):
    """Arrow's float parser and Python's float() agree bit for bit on every notation."""
    rng = np.random.default_rng(7)
    n = 3000
    values = rng.normal(size=(n, 5)) * 10.0 ** rng.integers(-300, 300, size=(n, 5))
    cells = [[f"{v:.17g}", f"{v:.3e}", f"{v:.6f}", repr(float(v)), str(int(v) if abs(v) < 1e18 else 7)]
             + [f"{x:.17g}" for x in extra] for v, extra in zip(values[:, 0], values[:, 1:], strict=True)]
    names = ["t", "a", "b", "c", "d", "e", "f", "g", "h"]
    path = tmp_path / "r.csv"
    path.write_text(_table_text(names, cells))
    arrow, careful = read_table_columns(path, names), read_csv_careful(path, names)
    for name in names:
        np.testing.assert_array_equal(arrow[name], careful[name])


def _log_columns(n=400):
    t = np.arange(n) / 1000.0
    cols = {"t": t}
    for j in range(1, 7):
        cols[f"q{j}"] = 0.1 + 0.01 * np.sin(2 * np.pi * j * t)
    for j in range(1, 7):
        cols[f"Q{j}"] = 10.0 * np.cos(2 * np.pi * j * t) + j
    return cols


def _set_cell(row, column, text):
    cells = row.split(",")
    cells[column] = text
    return ",".join(cells)


@pytest.mark.parametrize("edit, words", [
    (lambda lines: lines.__setitem__(101, _set_cell(lines[101], 3, "nan")), ["line 102", "column q3"]),
    (lambda lines: lines.__setitem__(150, lines[150] + ",7"), ["line 151 has 14 cells"]),
    (lambda lines: lines.__setitem__(200, _set_cell(lines[200], 12, "x")), ["line 201", "column Q6", "not a number"]),
    (lambda lines: lines.__setitem__(300, _set_cell(lines[300], 0, "")), ["line 301", "column t", "not a number"]),
    (lambda lines: lines.__setitem__(0, lines[0] + ",X,Y,Z,psi,theta,phi,X"), ["column X appears 2 times"]),
    (lambda lines: lines.__setitem__(0, lines[0].replace("q5", "q7")), ["missing column(s) q5"]),
])
def test_log_reader_words_errors_as_the_careful_reader(tmp_path, edit, words):
    from identification.log import POSE_COLUMNS, REQUIRED_COLUMNS, read_columns

    write_csv(tmp_path / "log.csv", _log_columns())
    lines = (tmp_path / "log.csv").read_text().splitlines()
    if "X" in words[0]:  # pose columns: give them values
        lines = [lines[0]] + [r + ",0,0,0.5,0,0,0,1" for r in lines[1:]]
    edit(lines)
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as info:
        read_columns(tmp_path / "log.csv")
    message = str(info.value)
    assert _outcome(read_csv_careful, tmp_path / "log.csv", REQUIRED_COLUMNS, POSE_COLUMNS) == ("error", message)
    assert all(w in message for w in words) and "\n" not in message, message


def test_pose_columns_are_checked_when_present(tmp_path):
    from identification.log import read_columns

    cols = _log_columns()
    cols.update({c: np.zeros(400) for c in POSE6})
    cols["Z"] = np.full(400, 0.5)
    cols["psi"][30] = np.inf
    write_csv(tmp_path / "log.csv", cols)
    with pytest.raises(InputError, match=r"line 32, column psi: value is inf"):
        read_columns(tmp_path / "log.csv")
    cols["psi"][30] = 0.0
    cols["W"] = np.full(400, np.nan)  # an extra column may hold anything
    write_csv(tmp_path / "log.csv", cols)
    np.testing.assert_array_equal(read_columns(tmp_path / "log.csv")["psi"], cols["psi"])


def _awkward_columns():
    rng = np.random.default_rng(3)
    values = rng.normal(size=500) * 10.0 ** rng.integers(-300, 300, size=500)
    special = np.array([0.0, -0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, 0.1,
                        1 / 3, 2.0 ** 53 + 2, 123456789.0, 1e-5, 1e22, 1e23])
    x = np.concatenate([values, special, np.zeros(500 - special.size)])
    return {"t": np.arange(x.size, dtype=float), "x": x, "y": -x[::-1]}


@pytest.mark.parametrize("name", ["out.csv", "out.parquet", "OUT.PQ"])
def test_write_csv_round_trip_is_exact(tmp_path, name):
    cols = _awkward_columns()
    write_csv(tmp_path / name, cols, finite=True)
    back = read_table_columns(tmp_path / name, ["t", "x", "y"])
    assert list(back) == ["t", "x", "y"]
    assert all(v.flags.writeable for v in back.values())  # callers may edit them in place
    for k in cols:
        np.testing.assert_array_equal(back[k], cols[k])
        assert np.array_equal(np.signbit(back[k]), np.signbit(cols[k]))  # -0.0 stays -0.0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_write_csv_text_and_formats(tmp_path):
    write_csv(tmp_path / "a.csv", {"t": [0.0, 0.5], "my col": [1.0, np.nan]})
    assert (tmp_path / "a.csv").read_text() == "t,my col\n0,1\n0.5,nan\n"
    cols = _awkward_columns()
    cols["x"][cols["x"] > 1.79e308] = 1.0  # %.10g rounds the largest double up to inf, as printf does
    for fmt in ("%.10g", "%.6g", "%.17g"):
        write_csv(tmp_path / "f.csv", cols, fmt=fmt)
        write_csv(tmp_path / "f.parquet", cols, fmt=fmt)
        expected = np.array([float(fmt % v) for v in cols["x"]])
        for suffix in ("csv", "parquet"):
            np.testing.assert_array_equal(read_table_columns(tmp_path / f"f.{suffix}", ["x"])["x"], expected)
    with pytest.raises(ValueError, match="fmt"):
        write_csv(tmp_path / "g.csv", cols, fmt="%.3f")
    with pytest.raises(ValueError, match="unequal length"):
        write_csv(tmp_path / "g.csv", {"a": [1.0], "b": [1.0, 2.0]})
    assert not (tmp_path / "g.csv").exists()


@pytest.mark.parametrize("name", ["bad.csv", "bad.parquet"])
def test_write_csv_finite_refuses_nan_and_writes_nothing(tmp_path, name):
    cols = _awkward_columns()
    cols["y"][17] = np.nan
    with pytest.raises(InputError, match="result not finite at sample 17"):
        write_csv(tmp_path / name, cols, finite=True)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("digits", [1, 2, 5, 9, 10, 12, 13, 16, 17])
def test_round_significant_matches_printf(digits):
    rng = np.random.default_rng(digits)
    x = np.concatenate([rng.normal(size=20000) * 10.0 ** rng.integers(-320, 308, size=20000),
                        rng.integers(-10**6, 10**6, size=5000) / 1000.0,  # decimal ties
                        10.0 ** np.arange(-30.0, 30.0), np.nextafter(10.0 ** np.arange(-30.0, 30.0), 0),
                        [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 0.5, 2.5, 0.125, 1e308]])
    expected = np.array([float(f"%.{digits}g" % v) for v in x])
    np.testing.assert_array_equal(round_significant(x, digits), expected)
    assert round_significant(x.reshape(-1, 5), digits).shape == (x.size // 5, 5)


def _parquet(path, columns):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table(columns), path)
    return path


def test_parquet_reader_errors_are_one_line(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    base = {"t": np.arange(5.0), "X": np.ones(5)}
    cases = {
        "missing": ({"t": np.arange(5.0)}, "missing column(s) X"),
        "text": ({**base, "X": ["a"] * 5}, "column X is not numeric (string)"),
        "null": ({**base, "X": pa.array([1.0, 2.0, None, 3.0, 4.0])}, "sample 2, column X: no value (null)"),
        "nan": ({**base, "X": [1.0, 2.0, 3.0, np.nan, 4.0]}, "sample 3, column X: value is nan"),
        "no rows": ({"t": np.zeros(0), "X": np.zeros(0)}, "no data rows"),
    }
    for name, (columns, message) in cases.items():
        path = _parquet(tmp_path / f"{name}.parquet", columns)
        with pytest.raises(InputError) as info:
            read_table_columns(path, ["t", "X"])
        assert str(info.value) == f"{path}: {message}"
    # a name given twice: the header check's message for a used column; an extra one is read
    def twice(name):
        table = pa.Table.from_arrays([pa.array(np.arange(5.0)), pa.array(np.ones(5)), pa.array(np.ones(5))],
                                     names=["t", "X", name])
        pq.write_table(table, tmp_path / "twice.parquet")
        return tmp_path / "twice.parquet"

    with pytest.raises(InputError) as info:
        read_table_columns(twice("X"), ["t", "X"])
    assert str(info.value) == f"{tmp_path / 'twice.parquet'}: column X appears 2 times in the header"
    assert list(read_table_columns(twice("t"), ["X"])) == ["t", "X"]  # t: not used here
    (tmp_path / "junk.parquet").write_bytes(b"not parquet\n" * 10)
    with pytest.raises(InputError, match="junk.parquet: cannot read as Parquet"):
        read_table_columns(tmp_path / "junk.parquet", ["t"])
    with pytest.raises(InputError, match="absent.parquet: no such file"):
        read_table_columns(tmp_path / "absent.parquet", ["t"])
    # extra columns: numbers kept (nulls as NaN), other types left out; integers as float64
    path = _parquet(tmp_path / "extra.parquet", {**base, "n": np.arange(5), "w": pa.array([1.0, None, 2, 3, 4]),
                                                  "note": ["x"] * 5})
    got = read_table_columns(path, ["t", "X"])
    assert list(got) == ["t", "X", "n", "w"] and got["n"].dtype == np.float64
    np.testing.assert_array_equal(got["w"], [1.0, np.nan, 2, 3, 4])


def test_simulate_writes_and_reads_parquet(tmp_path, capsys):
    """ttrs simulate --out x.parquet writes the numbers of --out x.csv; a Parquet trajectory
    simulates like the same trajectory as CSV."""
    from ttrs_jax.cli import main

    for name in ("f.csv", "f.parquet"):
        assert main(["simulate", "--trajectory", "helix", "--rate", "50", "--out", str(tmp_path / name)]) == 0
    names = ["t"] + [f"Q{j}" for j in range(1, 7)] + [f"q{j}" for j in range(1, 7)] + ["u1", "u2", "u3"]
    csv_out = read_table_columns(tmp_path / "f.csv", names)
    pq_out = read_table_columns(tmp_path / "f.parquet", names)
    assert list(pq_out) == names == list(csv_out) and pq_out["t"].size == 236
    for k in names:
        np.testing.assert_array_equal(pq_out[k], csv_out[k])
    t = np.linspace(0.0, 0.5, 236)  # the helix's sample count: no new compilation
    poses = {"t": t, "X": 0.01 * np.sin(4 * t), "Y": 0.01 * np.cos(4 * t) - 0.01, "Z": 0.5 + 0.0 * t,
             "psi": 0.0 * t, "theta": 0.02 * t, "phi": 0.0 * t}
    for name in ("traj.csv", "traj.parquet"):
        write_csv(tmp_path / name, poses)
        assert main(["simulate", "--trajectory", str(tmp_path / name), "--out", str(tmp_path / f"o_{name}")]) == 0
    a = read_table_columns(tmp_path / "o_traj.csv", names)
    b = read_table_columns(tmp_path / "o_traj.parquet", names)
    for k in names:
        np.testing.assert_array_equal(a[k], b[k])
    capsys.readouterr()


def test_import_does_not_load_pyarrow():
    probe = "import sys, ttrs_jax, ttrs_jax.io, identification.log; print('pyarrow' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


@pytest.mark.parametrize("name", ["s.csv", "s.parquet"])
def test_write_table_mixed_columns(tmp_path, name):
    """write_table (a summary with a text column, e.g. optimize timing --paths --out): empty cells
    for None, text quoted where needed, the same file names decide the format."""
    import csv

    import pyarrow.parquet as pq

    cols = {"path": np.arange(3), "peak": [1.5, None, 1 / 3], "feasible": np.array([1, 0, 1]),
            "reason": ["ok", 'out of reach of rod 1, "far"', "ok"]}
    tio.write_table(tmp_path / name, cols)
    if name.endswith(".csv"):
        with open(tmp_path / name, newline="") as f:
            rows = list(csv.reader(f))
        assert rows == [["path", "peak", "feasible", "reason"], ["0", "1.5", "1", "ok"],
                        ["1", "", "0", 'out of reach of rod 1, "far"'], ["2", repr(1 / 3), "1", "ok"]]
    else:
        table = pq.read_table(tmp_path / name)
        assert table.column_names == list(cols) and table["peak"].to_pylist() == cols["peak"]
        assert table["reason"].to_pylist() == cols["reason"] and table["path"].to_pylist() == [0, 1, 2]
    assert [p.name for p in tmp_path.iterdir()] == [name]
