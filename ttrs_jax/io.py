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
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text CSV file (binary or another encoding)") from None
    except (OSError, csv.Error) as e:
        raise InputError(f"{path}: cannot read ({' '.join(str(e).split())})") from None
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
    """Raise :class:`InputError` unless t has at least ``min_samples`` strictly increasing values,
    every step at least :data:`MIN_TIME_STEP` [s], every |t| at most :data:`MAX_TIME`. The error
    names the file line of the offending sample (``first_line``: the line of t[0]) or, with
    ``first_line=None`` (arrays, e.g. .npz), its 0-based sample index."""
    if t.size < min_samples:
        raise InputError(f"{path}: needs at least {min_samples} samples, got {t.size}")
    big = np.flatnonzero(~(np.abs(t) <= MAX_TIME))
    if big.size:
        where = f"sample {big[0]}" if first_line is None else f"line {big[0] + first_line}"
        raise InputError(f"{path}: time t = {t[big[0]]!r} s at {where} is beyond {MAX_TIME:g} s; "
                         "t must be in seconds")
    with np.errstate(all="ignore"):
        steps = np.diff(t)
    bad = np.flatnonzero(~(steps >= MIN_TIME_STEP))
    if bad.size:
        i = bad[0]
        where = f"sample {i + 1}" if first_line is None else f"line {i + 1 + first_line}"
        if steps[i] > 0:
            raise InputError(f"{path}: time step {steps[i]:.3g} s at {where} (t = {t[i + 1]!r} "
                             f"after {t[i]!r}) is below {MIN_TIME_STEP:g} s; t must be in seconds")
        what = "duplicated" if steps[i] == 0 else "decreasing"
        raise InputError(f"{path}: time is not increasing at {where} ({what}: t = {t[i + 1]} after {t[i]})")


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


def write_csv(path: str | os.PathLike, columns: dict[str, np.ndarray], fmt: str = "%.10g",
              *, finite: bool = False) -> None:
    """Write equal-length columns as a CSV with a header, atomically. With ``finite`` (every
    ``ttrs`` output), a NaN or inf anywhere is an :class:`InputError`
    (:func:`check_finite_output`) and nothing is written."""
    if finite:
        check_finite_output(path, columns)
    names = list(columns)
    table = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    lines = [",".join(names)]
    lines += [",".join(fmt % v for v in row) for row in table]
    atomic_write_text(path, "\n".join(lines) + "\n")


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
