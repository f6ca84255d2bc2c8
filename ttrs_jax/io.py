"""File input/output at the eager boundary: CSV and Parquet tables, atomic writes, clear errors.

Nothing here runs inside jit. Every problem with a user's file raises :class:`InputError` with a
one-line message naming the file, the column or the sample; the CLI turns it into a non-zero exit.
Output files are written through a temporary file and a rename, so a failure never leaves a
partial file behind. Tables are read and written by Apache Arrow (pyarrow, imported only inside
the functions that need it: ``import ttrs_jax`` does not load it).
"""

from __future__ import annotations

import contextlib
import csv
import io
import mmap
import os
import re
import tempfile
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from .errors import InputError


def _plain_permissions(path: Path) -> None:
    """Give ``path`` the mode a plain ``open(path, "w")`` would (0666 & ~umask); mkstemp's 0600
    would leave outputs unreadable to the user's group."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


TEMP_PREFIX = ".ttrs."
"""Start of every temporary file and folder name (short: a legal long output name stays legal)."""
MIN_TIME_STEP = 1e-9
"""Smallest accepted time step [s] (below it, derivatives overflow double precision)."""
MAX_TIME = 1e9
"""Largest accepted |t| [s] (32 years: a time column in other units)."""


def temp_suffix(path: Path) -> str:
    """The suffix a temporary file for ``path`` keeps (matplotlib picks the format from it):
    ``path``'s own when it is short, else none."""
    return path.suffix if len(path.suffix) <= 16 else ""


def _writable_error(folder: Path, name: str = "") -> str | None:
    """None if a temporary folder can be made (and removed) in ``folder``, else the reason.
    A real probe: ``os.access`` says yes to root on read-only and virtual file systems. A signal
    waits until the probe folder is gone (:func:`ttrs_jax.interrupts.deferred`)."""
    from .interrupts import deferred

    with deferred():
        try:
            os.rmdir(tempfile.mkdtemp(dir=folder, prefix=TEMP_PREFIX))
        except OSError as e:
            return e.strerror or str(e)
    return None


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name one file: equal once resolved (symlinks, ``./x``), or hard links."""
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def check_output_paths(*paths: str | os.PathLike | None,
                       inputs: Sequence[str | os.PathLike | None] = ()) -> None:
    """Raise :class:`InputError` now, before any work, for an output file that could not be
    written: its folder missing or not writable (probed, :func:`_writable_error`), a folder in
    its place, the same file as one of ``inputs`` or as another output (resolved: symlinks and
    ``./x`` count). ``None`` is skipped."""
    given = [Path(p) for p in paths if p is not None]
    for k, path in enumerate(given):
        folder = path.parent if str(path.parent) else Path(".")
        if path.is_dir():
            raise InputError(f"{path}: is a folder, expected a file name")
        for other in inputs:
            if other is not None and _same_file(path, Path(other)):
                raise InputError(f"{path}: output is the input file {other}; give another name")
        for other in given[:k]:
            if _same_file(path, other):
                raise InputError(f"{path}: the same file as the output {other}; give two names")
        if not folder.is_dir():
            raise InputError(f"{path}: folder {folder} does not exist")
        reason = _writable_error(folder)
        if reason is not None:
            raise InputError(f"{path}: folder {folder} is not writable ({reason})")


def check_output_folder(path: str | os.PathLike) -> Path:
    """Raise :class:`InputError` now, before any work, unless the output folder ``path`` can be
    made: an existing folder, or a new one (with its missing parents) under a writable folder.
    Probed in the nearest existing folder (:func:`_writable_error`). Returns that folder, where
    temporary files for ``path`` can go (same file system, nothing created above it)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: is a file, expected a folder")
    base = path
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(f"{path}: {base} is a file, not a folder")
    reason = _writable_error(base)
    if reason is not None:
        raise InputError(f"{path}: cannot write in {base} ({reason})")
    return base


def check_header(path, names: Sequence[str], required: Sequence[str],
                 unique: Sequence[str] = ()) -> None:
    """Raise :class:`InputError` for a missing ``required`` column or a column of ``required``
    or ``unique`` named more than once in ``names`` (a table's column names)."""
    missing = [c for c in required if c not in names]
    if missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing)}")
    for name in names:
        if (name in required or name in unique) and names.count(name) > 1:
            raise InputError(f"{path}: column {name} appears {names.count(name)} times in the header")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``, else delete it.

    The temporary name is short (:data:`TEMP_PREFIX`) and keeps the suffix of ``path``
    (matplotlib picks the format from it). A path that cannot be written raises
    :class:`InputError` naming ``path``; SIGINT and SIGTERM remove the temporary file too.
    """
    with atomic_outputs(path) as (tmp,):
        yield tmp


@contextlib.contextmanager
def atomic_outputs(*paths: str | os.PathLike | None) -> Iterator[list[Path | None]]:
    """:func:`atomic_output` for several files at once: temporary paths (``None`` stays ``None``),
    all renamed onto their targets only after the block succeeds, so a command that fails on
    its second output leaves none of them. Creating, renaming and removing the temporary files
    is not interrupted by a signal (:func:`ttrs_jax.interrupts.deferred`)."""
    from .interrupts import deferred, raise_if_interrupted

    raise_if_interrupted()  # a solver that swallowed the signal must not get its result written
    check_output_paths(*paths)
    made: list[tuple[Path, Path]] = []
    try:
        with deferred():
            for path in paths:
                if path is None:
                    continue
                path = Path(path)
                try:
                    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".",
                                               prefix=TEMP_PREFIX, suffix=temp_suffix(path))
                except OSError as e:
                    raise InputError(f"{path}: cannot write ({e.strerror})") from None
                os.close(fd)
                made.append((Path(tmp), path))
        temps = iter(tmp for tmp, _ in made)
        yield [None if p is None else next(temps) for p in paths]
        with deferred():
            for tmp, path in made:
                _plain_permissions(tmp)
                os.replace(tmp, path)
    finally:
        with deferred():
            for tmp, _ in made:
                tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: never a partial file."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)


TABLE_SUFFIXES = (".parquet", ".pq")
"""Suffixes (any case) read and written as Parquet; every other name is a CSV file."""


def is_parquet(path: str | os.PathLike) -> bool:
    """True when ``path`` names a Parquet file (:data:`TABLE_SUFFIXES`)."""
    return Path(path).suffix.lower() in TABLE_SUFFIXES


def read_table_columns(path: str | os.PathLike, required: Sequence[str],
                       optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read a numeric table, CSV with a header row or Parquet (:func:`is_parquet`), into
    {column: float64 array [N]}.

    ``required`` columns must be present; ``optional`` ones are checked like them when present.
    Both must be named once and hold finite numbers. A CSV file is parsed by Apache Arrow
    (multi-threaded); whenever Arrow fails or its result is not plainly clean (a cell Arrow cannot
    read as a number, a quote character after the header, a blank first line, a duplicated
    column name, no pyarrow), the file is read again by :func:`read_csv_careful`, which returns
    the same arrays or raises its one-line error naming the file, line and column. A NaN or inf
    in a checked column gets that reader's message from Arrow's arrays when every row is on its
    own line, else from the careful reader too. Extra CSV columns are kept (a cell that is not a
    number is NaN there); see :func:`read_parquet_columns` for Parquet.
    """
    if is_parquet(path):
        return read_parquet_columns(path, required, optional)
    columns = _read_csv_arrow(Path(path), required, optional)
    if columns is None:
        return read_csv_careful(path, required, optional)
    return columns


def read_csv_columns(path: str | os.PathLike, required: Sequence[str]) -> dict[str, np.ndarray]:
    """:func:`read_table_columns` with only ``required`` columns (the name trajectory readers use)."""
    return read_table_columns(path, required)


def _first_line_end(data) -> int:
    """The index of the first line break (LF or CR) of a file's bytes (or its mmap), else its
    length; a CR is only looked for before the first LF, not through a whole large file."""
    lf = data.find(b"\n")
    cr = data.find(b"\r", 0, len(data) if lf < 0 else lf)
    return min(i for i in (lf, cr, len(data)) if i >= 0)


def _csv_header(data) -> list[str] | None:
    """The column names (stripped) on the first line of a CSV file's bytes (or its mmap), a UTF-8
    byte-order mark skipped; None when that line is blank, not UTF-8 or spans lines (an odd
    number of quotes)."""
    line = data[:_first_line_end(data)]  # bytes, also from an mmap
    if line.count(b'"') % 2:
        return None
    try:
        text = line.decode("utf-8-sig")
    except UnicodeDecodeError:
        return None
    if not text.strip():
        return None
    return [h.strip() for h in next(csv.reader([text]))]


def _writable(values: np.ndarray) -> np.ndarray:
    """A column as a writable float64 array of its own (Arrow's zero-copy views are read-only)."""
    values = np.asarray(values, dtype=np.float64)
    return values if values.flags.writeable else values.copy()


def _read_csv_arrow(path: Path, required: Sequence[str],
                    optional: Sequence[str]) -> dict[str, np.ndarray] | None:
    """The columns of a clean numeric CSV file parsed by pyarrow, or None whenever anything is
    unusual (then :func:`read_csv_careful` words the error or reads the file)."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pcsv
    except ModuleNotFoundError:
        return None
    try:  # mapped, not read: Arrow parses the file's pages without a copy of a large log
        with open(path, "rb") as file:
            data = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):  # ValueError: an empty file, which cannot be mapped
        return None
    names = _csv_header(data)
    if names is None:
        return None
    checked = list(required) + [c for c in optional if c in names]
    if len(set(names)) != len(names) or any(c not in names for c in required):
        return None
    keys = [f"c{j}" for j in range(len(names))]  # Arrow's names: the header is parsed above
    try:
        table = pcsv.read_csv(
            pa.py_buffer(data),
            read_options=pcsv.ReadOptions(column_names=keys, skip_rows=1, use_threads=True),
            # no quoting after the header: a quote makes a cell that is not a number (maybe
            # quoting a line break), and the careful reader takes the file
            parse_options=pcsv.ParseOptions(ignore_empty_lines=True, quote_char=False),
            convert_options=pcsv.ConvertOptions(column_types={k: pa.float64() for k in keys},
                                                null_values=[], strings_can_be_null=False,
                                                quoted_strings_can_be_null=False))
    except (pa.ArrowException, ValueError):  # a ragged row, a cell that is not a number, ...
        return None
    if table.num_rows == 0 or table.num_columns != len(names):
        return None
    columns = {}
    for key, name in zip(keys, names, strict=True):
        column = table[key]
        if column.null_count:
            return None
        values = _writable(column.to_numpy())
        if name in checked and not np.isfinite(values).all():
            return _raise_not_finite(path, bytes(data), table.num_rows, name, values)
        columns[name] = values
    return columns


def _raise_not_finite(path: Path, data: bytes, rows: int, name: str, values: np.ndarray) -> None:
    """Raise :func:`read_csv_careful`'s error for the first NaN or inf of column ``name`` (the
    first checked column, in header order, that has one) when every row of the file is on its
    own line (no blank lines: data row i is line i + 2); else return None (the careful reader
    counts the lines)."""
    ends = {b: data.count(b) for b in (b"\n", b"\r")}
    if ends[b"\n"] and ends[b"\r"] and data.count(b"\r\n") != ends[b"\n"]:
        return None  # mixed line ends: leave them to the csv module
    lines = max(ends.values()) + (0 if data.endswith((b"\n", b"\r")) else 1)
    if lines != rows + 1:
        return None
    i = int(np.flatnonzero(~np.isfinite(values))[0])
    raise InputError(f"{path}: line {i + 2}, column {name}: value is {values[i]}")


def _cell_number(cell: str) -> float:
    """The number in a CSV cell, as ``float`` reads it but in ASCII and without digit-group
    underscores (``float`` also takes ``1_000``, Arabic-Indic digits and non-breaking spaces,
    which no CSV writer emits for a number and Arrow's reader refuses)."""
    if "_" in cell or not cell.isascii():
        raise ValueError(cell)
    return float(cell)


def read_csv_careful(path: str | os.PathLike, required: Sequence[str],
                     optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header row into {column: float64 array}, cell by cell (Python's
    csv module): the reader that words every error.

    Raises :class:`InputError` for a missing file, an empty table, a missing ``required`` column,
    a ``required`` or ``optional`` column named twice, a row with more or fewer cells than the
    header, a non-numeric cell or a NaN/inf in a required or present optional column (naming the
    column and the line). Extra columns are kept (a cell that is not a number is NaN there).
    Header names may be quoted; a UTF-8 byte-order mark (Excel) is skipped; blank lines are
    skipped (and counted in line numbers).
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text CSV file (binary or another encoding)") from None
    except (OSError, csv.Error) as e:
        raise InputError(f"{path}: cannot read ({' '.join(str(e).split())})") from None
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip() for h in rows[0][1]]
    check_header(path, header, required, unique=optional)
    checked = list(required) + [c for c in optional if c in header]
    data = rows[1:]
    if not data:
        raise InputError(f"{path}: no data rows")
    for line, row in data:
        if len(row) != len(header):
            raise InputError(f"{path}: line {line} has {len(row)} cells, header has {len(header)}")
    columns: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        values = np.empty(len(data))
        for i, (line, row) in enumerate(data):
            try:
                values[i] = _cell_number(row[j])
            except ValueError:
                if name in checked:
                    msg = f"{path}: line {line}, column {name}: not a number ({row[j]!r})"
                    raise InputError(msg) from None
                values[i] = np.nan
        if name in checked:
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                line = data[bad[0]][0]
                raise InputError(f"{path}: line {line}, column {name}: value is {values[bad[0]]}")
        columns[name] = values
    return columns


def read_parquet_columns(path: str | os.PathLike, required: Sequence[str],
                         optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read a Parquet file into {column: float64 array [N]} (pyarrow, multi-threaded).

    ``required`` and present ``optional`` columns must be named once, integer or floating point,
    without nulls and finite; other numeric columns are kept (nulls as NaN), other types left
    out. Errors are one line naming the file and the column, and the line as if the table were a
    CSV file (line 2 is the first row): a missing, duplicated or non-numeric column, a null, a
    NaN or inf, no rows, a file that is not Parquet, no pyarrow.
    """
    path = Path(path)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ModuleNotFoundError:
        raise InputError(f"{path}: reading Parquet needs the optional package pyarrow "
                         "(pip install pyarrow)") from None
    try:
        # a file: ParquetFile, since read_table's data-set reader refuses a name given twice
        # (check_header below words that); a folder is a data set
        table = pq.read_table(path) if Path(path).is_dir() else pq.ParquetFile(path).read()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except Exception as e:  # pyarrow raises its own error types
        raise InputError(f"{path}: cannot read as Parquet ({' '.join(str(e).split())})") from None
    names = table.column_names
    check_header(path, names, required, unique=optional)
    checked = list(required) + [c for c in optional if c in names]
    if table.num_rows == 0:
        raise InputError(f"{path}: no data rows")
    columns: dict[str, np.ndarray] = {}
    for name, column in zip(names, table.columns, strict=True):
        if not (pa.types.is_integer(column.type) or pa.types.is_floating(column.type)):
            if name in checked:
                raise InputError(f"{path}: column {name} is not numeric ({column.type})")
            continue
        if name in checked and column.null_count:
            row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
            raise InputError(f"{path}: {sample_location(row, None)}, column {name}: no value (null)")
        values = _writable(column.to_numpy())
        if name in checked:
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                raise InputError(f"{path}: {sample_location(int(bad[0]), None)}, column {name}: value is "
                                 f"{values[bad[0]]}")
        columns[name] = values
    return columns


def first_sample_line(path: str | os.PathLike) -> int | None:
    """The file line of a table's sample 0: 2 in a CSV file (below its header), None in a file
    without lines (.npz, Parquet), for :func:`sample_location`."""
    return None if Path(path).suffix.lower() == ".npz" or is_parquet(path) else 2


def sample_location(index: int, first_line: int | None = 2) -> str:
    """Where sample ``index`` (0-based) of a table is, for an error message: its file line
    (``first_line``: the line of sample 0, 2 below a CSV header) or, with ``first_line=None``
    (a file without lines: .npz, Parquet), "sample <index>"."""
    return f"sample {index}" if first_line is None else f"line {index + first_line}"


def check_times(path, t: np.ndarray, min_samples: int = 2, first_line: int | None = 2) -> None:
    """Raise :class:`InputError` unless t has at least ``min_samples`` strictly increasing values,
    every step at least :data:`MIN_TIME_STEP` [s], every |t| at most :data:`MAX_TIME`. The error
    names the file line of the offending sample (``first_line``: the line of t[0]) or, with
    ``first_line=None`` (arrays, e.g. .npz), its 0-based sample index."""
    if t.size < min_samples:
        raise InputError(f"{path}: needs at least {min_samples} samples, got {t.size}")
    big = np.flatnonzero(~(np.abs(t) <= MAX_TIME))
    if big.size:
        where = sample_location(int(big[0]), first_line)
        raise InputError(f"{path}: time t = {float(t[big[0]]):.10g} s at {where} is beyond "
                         f"{MAX_TIME:g} s; t must be in seconds")
    with np.errstate(all="ignore"):
        steps = np.diff(t)
    bad = np.flatnonzero(~(steps >= MIN_TIME_STEP))
    if bad.size:
        i = bad[0]
        where = sample_location(int(i) + 1, first_line)
        if steps[i] > 0:
            raise InputError(f"{path}: time step {steps[i]:.3g} s at {where} (t = "
                             f"{float(t[i + 1]):.10g} after {float(t[i]):.10g}) is below "
                             f"{MIN_TIME_STEP:g} s; t must be in seconds")
        what = "duplicated" if steps[i] == 0 else "decreasing"
        raise InputError(f"{path}: time is not increasing at {where} ({what}: t = "
                         f"{float(t[i + 1]):.10g} after {float(t[i]):.10g})")


def check_finite_output(source, columns: dict[str, np.ndarray], cause: str = "") -> None:
    """Raise :class:`InputError` naming the first sample (row), its time when there is a ``t``
    column, and the column of a NaN or inf in ``columns`` (the table about to be written).
    ``cause``: the likely reason, appended to the message."""
    for name, values in columns.items():
        values = np.asarray(values, dtype=float)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = int(bad[0])
            when = f" (t = {float(columns['t'][i]):.6g} s)" if "t" in columns else ""
            why = f": {cause}" if cause else ""
            raise InputError(f"{source}: result not finite at sample {i}{when}, column {name} = "
                             f"{values[i]} ({bad.size} such value(s)){why}; nothing written")


def round_significant(values: np.ndarray, digits: int) -> np.ndarray:
    """``values`` [any shape] rounded to ``digits`` significant decimal digits (1..17): the
    numbers ``float("%.{digits}g" % v)`` gives, by vectorised scaling where that is exact
    (up to 12 digits, away from ties), by ``%`` elsewhere. NaN, inf and 0 stay as they are;
    17 digits keep every float64 as it is."""
    x = np.asarray(values, dtype=np.float64)
    if digits >= 17:
        return x.copy()
    flat = x.reshape(-1)
    if digits > 12:  # the scaled values below would carry too few bits below the digits kept
        return np.array([float(f"%.{digits}g" % v) for v in flat]).reshape(x.shape)
    with np.errstate(all="ignore"):
        # log10 may be off by one within an ulp or two of 10^j, where every rounding gives 10^j
        mag = np.floor(np.log10(np.abs(flat)))
        k = digits - 1 - np.where(np.isfinite(mag), mag, 0).astype(np.int64)  # decimals kept
        up = (10.0 ** np.arange(23.0))[np.minimum(np.abs(k), 22)]  # exact powers of ten
        scaled = np.where(k >= 0, flat * up, flat / up)  # below 10^digits, error < 2^-53 10^digits
        whole = np.rint(scaled)
        out = np.where(k >= 0, whole / up, whole * up)
        near_tie = np.abs(np.abs(scaled - whole) - 0.5) < 2.0 ** -50 * 10.0 ** digits
    special = ~np.isfinite(flat) | (flat == 0)
    out[special] = flat[special]
    for i in np.flatnonzero(~special & (near_tie | (np.abs(k) > 22))):
        out[i] = float(f"%.{digits}g" % flat[i])
    return out.reshape(x.shape)


def _fmt_digits(fmt: str | None) -> int | None:
    """The significant digits of a ``%.Ng`` format, None for None (every digit)."""
    if fmt is None:
        return None
    match = re.fullmatch(r"%\.(\d+)g", fmt)
    if not match or not 1 <= int(match.group(1)) <= 17:
        raise ValueError(f"write_csv: fmt must be None or '%.Ng' with N in 1..17, got {fmt!r}")
    return int(match.group(1))


def write_csv(path: str | os.PathLike, columns: dict[str, np.ndarray], fmt: str | None = None,
              *, finite: bool = False) -> None:
    """Write equal-length columns [N] as a table, atomically (:func:`atomic_output`): Parquet
    when ``path`` names one (:func:`is_parquet`), else a CSV file with a header row (through
    pyarrow).

    The numbers are exact: each float64 in the shortest text that reads back to the same value
    (CSV) or as float64 (Parquet). ``fmt`` ``"%.Ng"`` first rounds every value to N significant
    digits (:func:`round_significant`; a log as a logger with N digits would write it), in both
    formats. With ``finite`` (every ``ttrs`` output), a NaN or inf anywhere is an
    :class:`InputError` (:func:`check_finite_output`) and nothing is written; otherwise they are
    written as ``nan``, ``inf``, ``-inf``.
    """
    digits = _fmt_digits(fmt)
    if finite:
        check_finite_output(path, columns)
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=np.float64).reshape(-1) for n in names]
    if len({a.size for a in arrays}) > 1:
        sizes = ", ".join(f"{n} {a.size}" for n, a in zip(names, arrays, strict=True))
        raise ValueError(f"write_csv: columns of unequal length ({sizes})")
    if digits is not None:
        arrays = [round_significant(a, digits) for a in arrays]
    write_table(path, dict(zip(names, arrays, strict=True)))


def write_table(path: str | os.PathLike, columns: dict[str, Sequence]) -> None:
    """Write equal-length columns of any type pyarrow takes (float, integer or bool arrays,
    lists of str; None is an empty cell / a null) as Parquet when ``path`` names one
    (:func:`is_parquet`), else as a CSV file with a header row, atomically
    (:func:`atomic_output`). Floats are written exactly (the shortest text that reads back to
    the same double); text is quoted only where a cell needs it. :func:`write_csv` is this for
    float64 columns, with its checks."""
    import pyarrow as pa

    names = list(columns)
    table = pa.table({n: pa.array(columns[n]) for n in names})
    with atomic_output(path) as tmp:
        if is_parquet(path):
            import pyarrow.parquet as pq

            pq.write_table(table, str(tmp))
            return
        import pyarrow.csv as pcsv

        head = io.StringIO()
        csv.writer(head, lineterminator="\n").writerow(names)  # quoted only where needed
        with open(tmp, "wb") as f:
            f.write(head.getvalue().encode())
            pcsv.write_csv(table, f, write_options=pcsv.WriteOptions(include_header=False))


def npz_load_problem(path, error: Exception) -> str:
    """Why ``np.load(path, allow_pickle=False)`` raised ``error``, in words: NumPy takes any file
    that is neither a zip archive nor a .npy array for a pickle, so the file's first bytes say
    which it is."""
    try:
        with open(path, "rb") as f:
            head = f.read(6)
    except OSError:
        head = b""
    if head[:1] == b"\x80":  # a pickle's protocol opcode
        return "a pickle: refused, only numeric .npz archives are read"
    if not head.startswith((b"PK", b"\x93NUMPY")):
        return "not a zip archive of NumPy arrays"
    return " ".join(str(error).split())


def npz_member(path, archive, key: str, word: str = "array") -> np.ndarray:
    """Member ``key`` of the open .npz ``archive`` (read from ``path``) as an array. Raises
    :class:`InputError` naming the file and the member (``word`` and ``key``) for a member larger
    than the memory available, an object array or pickle (refused, never loaded) or a corrupt one."""
    try:
        return np.asarray(archive[key])
    except MemoryError:
        raise InputError(f"{path}: {word} {key} is larger than the memory available") from None
    except ValueError as e:
        why = " ".join(str(e).split())
        if "pickle" in why or "Object arrays" in why:
            why = "an object array or pickle: refused, only numeric arrays are read"
        raise InputError(f"{path}: cannot read {word} {key} ({why})") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise InputError(f"{path}: {word} {key} is corrupt ({type(e).__name__}: "
                         f"{' '.join(str(e).split())})") from None
