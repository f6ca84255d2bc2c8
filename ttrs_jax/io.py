"""File input/output at the eager boundary: CSV tables, atomic writes, clear errors.

Nothing here runs inside jit. Every problem with a user's file raises :class:`InputError` with a
one-line message naming the file, the column or the sample; the CLI turns it into a non-zero exit.
Output files are written through a temporary file and a rename, so a failure never leaves a
partial file behind.
"""

from __future__ import annotations

import contextlib
import csv
import os
import tempfile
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


def _writable_error(folder: Path, name: str) -> str | None:
    """None if a temporary folder can be made (and removed) in ``folder``, else the reason.
    A real probe: ``os.access`` says yes to root on read-only and virtual file systems."""
    try:
        os.rmdir(tempfile.mkdtemp(dir=folder, prefix=f".{name}."))
    except OSError as e:
        return e.strerror or str(e)
    return None


def check_output_paths(*paths: str | os.PathLike | None) -> None:
    """Raise :class:`InputError` now, before any work, for an output file that could not be
    written: its folder missing or not writable (probed, :func:`_writable_error`), or a folder
    in its place (``None`` is skipped)."""
    for path in paths:
        if path is None:
            continue
        path = Path(path)
        folder = path.parent if str(path.parent) else Path(".")
        if path.is_dir():
            raise InputError(f"{path}: is a folder, expected a file name")
        if not folder.is_dir():
            raise InputError(f"{path}: folder {folder} does not exist")
        if _writable_error(folder, path.name) is not None:
            raise InputError(f"{path}: folder {folder} is not writable")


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
    reason = _writable_error(base, path.name)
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

    The temporary name keeps the suffix of ``path`` (matplotlib picks the format from it).
    A path that cannot be written raises :class:`InputError` naming ``path``.
    """
    path = Path(path)
    check_output_paths(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".",
                                   prefix=f".{path.stem}.", suffix=path.suffix)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror})") from None
    os.close(fd)
    try:
        yield Path(tmp)
        _plain_permissions(Path(tmp))
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_outputs(*paths: str | os.PathLike | None) -> Iterator[list[Path | None]]:
    """:func:`atomic_output` for several files at once: temporary paths (``None`` stays ``None``),
    all renamed onto their targets only after the block succeeds, so a command that fails on
    its second output leaves none of them."""
    with contextlib.ExitStack() as stack:
        yield [None if p is None else stack.enter_context(atomic_output(p)) for p in paths]


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: never a partial file."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def read_csv_columns(path: str | os.PathLike, required: Sequence[str]) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header row into {column: float64 array}.

    Raises :class:`InputError` for a missing file, an empty table, a missing or duplicated
    required column, a row with more or fewer cells than the header, a non-numeric cell or a
    NaN/inf (naming the column and the line). Extra columns are kept. Header names may be quoted;
    a UTF-8 byte-order mark (Excel) is skipped; blank lines are skipped.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip() for h in rows[0][1]]
    check_header(path, header, required)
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
                values[i] = float(row[j])
            except ValueError:
                if name in required:
                    msg = f"{path}: line {line}, column {name}: not a number ({row[j]!r})"
                    raise InputError(msg) from None
                values[i] = np.nan
        if name in required:
            bad = np.flatnonzero(~np.isfinite(values))
            if bad.size:
                line = data[bad[0]][0]
                raise InputError(f"{path}: line {line}, column {name}: value is {values[bad[0]]}")
        columns[name] = values
    return columns


def check_times(path, t: np.ndarray, min_samples: int = 2, first_line: int | None = 2) -> None:
    """Raise :class:`InputError` unless t has at least ``min_samples`` strictly increasing values.
    The error names the file line of the offending sample (``first_line``: the line of t[0]) or,
    with ``first_line=None`` (arrays, e.g. .npz), its 0-based sample index."""
    if t.size < min_samples:
        raise InputError(f"{path}: needs at least {min_samples} samples, got {t.size}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = bad[0]
        what = "duplicated" if steps[i] == 0 else "decreasing"
        where = f"sample {i + 1}" if first_line is None else f"line {i + 1 + first_line}"
        raise InputError(f"{path}: time is not increasing at {where} ({what}: t = {t[i + 1]} after {t[i]})")


def write_csv(path: str | os.PathLike, columns: dict[str, np.ndarray], fmt: str = "%.10g") -> None:
    """Write equal-length columns as a CSV with a header, atomically."""
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    lines = [",".join(names)]
    lines += [",".join(fmt % v for v in row) for row in table]
    atomic_write_text(path, "\n".join(lines) + "\n")
