"""Sharded batch evaluation and design sweeps on a Dask cluster, resumable and fault-tolerant.

Scheduling, retries and worker recovery are Dask's (``dask.distributed``); this module only defines
the tasks and the bookkeeping. ``dask``, ``distributed`` and ``pyarrow`` (the ``distributed`` extra)
are imported inside the functions, so ``import ttrs_jax`` needs only JAX and NumPy.

Inputs: a folder of ``.npz`` shards (every ``*.npz`` in it), a glob pattern, or a list of paths, each
in the format of ``ttrs batch`` (:func:`ttrs_jax.batch_cli.load_trajectories`). Shard names are the
file stems and must be unique.

Outputs, in one folder:

- one Parquet file per task, written atomically (temporary file and rename): ``<shard>.parquet``
  for :func:`batch_metrics`, ``<shard>.v<first>-<stop>.parquet`` for :func:`sweep` (variants
  first .. stop - 1). Columns: ``shard`` (the shard name), for a sweep ``variant`` (index),
  ``variant_name`` and the variant's parameters, then the columns of the ``ttrs batch`` CSV
  (:func:`ttrs_jax.trajectory_metrics.metrics_columns`: ``trajectory``, ``all_valid``, ...,
  ``peak_Q1`` ...).
- ``manifest.json``, rewritten atomically as tasks finish (at most every :data:`MANIFEST_INTERVAL`
  seconds), on Ctrl-C and last of all, one entry per task
  (key: the task name, the shard name for a batch): ``input``, ``input_size`` [bytes],
  ``input_checksum``, ``robot``, ``robot_sha256``, ``ttrs_jax_version``, ``jax_version``,
  ``options``, ``rows``, ``output``, ``output_sha256``, ``wall_s`` (task wall time [s]), ``status``
  (``ok`` or ``failed``), ``error`` (one line, when failed), ``worker``, ``finished`` (UTC).

``input_checksum`` is ``zipcrc:`` + the SHA-256 of the archive's member table (each member's name,
size and CRC-32; the CRC-32s are verified against the data as the members are read), so a changed
shard is detected without hashing its bytes twice; a file that is not a zip archive gets
``sha256:`` + the SHA-256 of its bytes. ``output_sha256`` is the SHA-256 of the Parquet file.

Idempotent: a rerun skips every task whose manifest entry is ``ok``, whose input checksum, robot
hash, versions and options equal the current ones, and whose output file exists with the recorded
checksum; it recomputes the others. A task that fails (unreadable shard, invalid poses, ...) is
recorded with its error and its output removed; the others complete. A worker that dies is
replaced by Dask and its tasks rescheduled (a task whose workers die ``allowed-failures`` times is
recorded as failed). On Ctrl-C the manifest records what finished, the pending tasks are
cancelled and no partial Parquet file remains.
"""

from __future__ import annotations

import dataclasses
import datetime
import glob as globlib
import hashlib
import itertools
import json
import math
import os
import socket
import sys
import time
import traceback
import uuid
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError
from .limits import MAX_GRID_VARIANTS

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "ttrs-manifest/1"
DEFAULT_BLOCK = 16
"""Robot variants per sweep task."""

MANIFEST_INTERVAL = 1.0
"""Seconds between rewrites of the manifest while tasks finish (also written on Ctrl-C and at the
end; a client killed outright loses at most this much of the record, whose tasks then rerun)."""

_HASH_BLOCK = 1 << 20


# --- shards and checksums -----------------------------------------------------------------------

def find_shards(shards: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """The shard files: every ``*.npz`` of a folder (sorted), the sorted matches of a glob pattern,
    or the given list of paths. :class:`InputError` when there are none or two share a stem."""
    if isinstance(shards, (str, os.PathLike)):
        text = os.fspath(shards)
        if Path(text).is_dir():
            paths = sorted(Path(text).glob("*.npz"))
            where = f"folder {text}"
        elif globlib.has_magic(text):
            paths = sorted(Path(p) for p in globlib.glob(text) if Path(p).is_file())
            where = f"pattern {text}"
        elif Path(text).is_file():
            paths, where = [Path(text)], text
        else:
            raise InputError(f"{text}: no such folder, file or matching files")
    else:
        paths = [Path(p) for p in shards]
        where = "the list"
        for p in paths:
            if not p.is_file():
                raise InputError(f"{p}: no such file")
    if not paths:
        raise InputError(f"no .npz shards in {where}")
    seen: dict[str, Path] = {}
    for p in paths:
        if p.stem in seen:
            raise InputError(f"shards {seen[p.stem]} and {p} have the same name {p.stem!r}")
        seen[p.stem] = p
    return paths


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_HASH_BLOCK), b""):
            h.update(block)
    return h.hexdigest()


def input_checksum(path: str | os.PathLike) -> str:
    """Checksum of a shard (see the module doc): ``zipcrc:<hex>`` from the member table of an
    .npz archive, ``sha256:<hex>`` of the bytes of any other file."""
    try:
        with zipfile.ZipFile(path) as z:
            h = hashlib.sha256()
            for info in sorted(z.infolist(), key=lambda i: i.filename):
                h.update(f"{info.filename}\0{info.file_size}\0{info.CRC:08x}\n".encode())
            return "zipcrc:" + h.hexdigest()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return "sha256:" + file_sha256(path)


def robot_sha256(robot) -> str:
    """Hex SHA-256 of a robot: of the file's bytes for a path, else of every field's float64 values."""
    if isinstance(robot, (str, os.PathLike)):
        return file_sha256(robot)
    h = hashlib.sha256()
    for field in dataclasses.fields(robot):
        h.update(field.name.encode() + b"\0")
        h.update(np.ascontiguousarray(np.asarray(getattr(robot, field.name), dtype=np.float64)).tobytes())
    return h.hexdigest()


def _numpy_robot(robot):
    """The robot with NumPy float64 leaves (pickled to the workers, independent of the x64 flag)."""
    return dataclasses.replace(robot, **{f.name: np.asarray(getattr(robot, f.name), dtype=np.float64)
                                         for f in dataclasses.fields(robot)})


def _versions() -> dict[str, str]:
    import jax

    from . import __version__

    return {"ttrs_jax_version": __version__, "jax_version": jax.__version__}


def _x64() -> bool:
    import jax

    return bool(jax.config.jax_enable_x64)


# --- one task -----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work: the shard ``input`` against ``robots`` (one robot for a batch, a block of
    variants for a sweep), written to ``output``. ``identity`` holds what the manifest entry must
    match for the output to be reused (input checksum, robot hash, versions, options)."""

    name: str
    shard: str
    input: str
    output: str
    robots: tuple
    identity: dict
    variant_columns: dict | None = None  # {column: [n_variants]} for a sweep
    first_variant: int = 0
    chunk_size: int | None = None
    x64: bool = True


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"local:{socket.gethostname()}:{os.getpid()}"


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def run_task(task: Task) -> dict:
    """Evaluate one task and write its Parquet file atomically; returns its manifest entry.

    Any exception is caught and recorded (``status = "failed"``, ``error``; ``traceback`` for an
    error that is not an :class:`InputError` or :exc:`OSError`), and the task's output removed.
    Sets ``jax_enable_x64`` to ``task.x64`` (the client's setting; on a Dask worker).
    """
    t0 = time.perf_counter()
    entry: dict[str, Any] = {"shard": task.shard, "input": task.input, **task.identity}
    output = Path(task.output)
    try:
        import jax
        import pyarrow as pa
        import pyarrow.parquet as pq

        from .batch_cli import load_trajectories
        from .io import atomic_output
        from .trajectory_metrics import metrics_columns, trajectory_metrics

        jax.config.update("jax_enable_x64", task.x64)
        entry.update(_versions())
        entry["input_size"] = os.path.getsize(task.input)
        _, poses, pose_dots, pose_ddots = load_trajectories(task.input)
        n_traj = poses.shape[0]
        if len(task.robots) > 1:  # spline derivatives once, not once per variant
            pose_dots, pose_ddots = np.asarray(pose_dots[0:n_traj]), np.asarray(pose_ddots[0:n_traj])
        dtype = np.float64 if task.x64 else np.float32
        kwargs = {} if task.chunk_size is None else {"chunk_size": task.chunk_size}
        parts: dict[str, list] = {}
        for k, robot in enumerate(task.robots):
            robot = dataclasses.replace(robot, **{f.name: np.asarray(getattr(robot, f.name), dtype)
                                                  for f in dataclasses.fields(robot)})
            cols: dict[str, Any] = {"shard": np.full(n_traj, task.shard, dtype=object)}
            if task.variant_columns is not None:
                cols["variant"] = np.full(n_traj, task.first_variant + k, dtype=np.int64)
                for name, values in task.variant_columns.items():
                    cols[name] = np.full(n_traj, values[k])
            m = trajectory_metrics(robot, poses, pose_dots, pose_ddots, **kwargs)
            cols.update(metrics_columns(m))
            for name, values in cols.items():
                parts.setdefault(name, []).append(values)
        table = pa.table({name: pa.array(np.concatenate(v), pa.string() if name == "shard" else None)
                          for name, v in parts.items()})
        with atomic_output(output) as tmp:
            pq.write_table(table, tmp)
            digest = file_sha256(tmp)
        entry.update(status="ok", rows=table.num_rows, output=output.name, output_sha256=digest)
    except Exception as e:  # recorded: one bad shard must not stop the others
        output.unlink(missing_ok=True)
        entry.update(status="failed", error=_one_line(e), error_type=type(e).__name__)
        if not isinstance(e, (InputError, OSError)):
            entry["traceback"] = traceback.format_exc()
    entry.update(wall_s=round(time.perf_counter() - t0, 6), worker=_worker_name(), finished=_utc_now())
    return entry


# --- manifest and the run loop ------------------------------------------------------------------

class RunSummary(NamedTuple):
    """What a run did: task names computed (now, successfully), skipped (up to date), failed (now),
    interrupted (not run: Ctrl-C), every manifest entry, and the manifest's path."""

    computed: list[str]
    skipped: list[str]
    failed: list[str]
    entries: dict[str, dict]
    manifest: Path
    wall_s: float

    @property
    def ok(self) -> bool:
        return not self.failed

    def rows(self) -> int:
        """Rows in the outputs of this run's tasks (computed and skipped)."""
        return sum(int(self.entries[n].get("rows", 0)) for n in self.computed + self.skipped)

    def text(self) -> str:
        """A few lines for the end of a command."""
        lines = [f"{len(self.computed) + len(self.skipped) + len(self.failed)} tasks: "
                 f"{len(self.computed)} computed, {len(self.skipped)} up to date (skipped), "
                 f"{len(self.failed)} failed; {self.rows()} rows; {self.wall_s:.2f} s"]
        for name in self.failed:
            lines.append(f"  failed {name}: {self.entries[name].get('error', '?')}")
        lines.append(f"manifest {self.manifest}")
        return "\n".join(lines)

    def failure_line(self) -> str:
        """One line naming the failed tasks (empty when none failed)."""
        if not self.failed:
            return ""
        names = ", ".join(self.failed)
        return (f"{len(self.failed)} of {len(self.computed) + len(self.skipped) + len(self.failed)} "
                f"tasks failed: {names} (errors in {self.manifest})")


def read_manifest(out_dir: str | os.PathLike) -> dict:
    """The manifest of an output folder ({} when there is none). :class:`InputError` for one
    that cannot be read."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read the manifest ({_one_line(e)})") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT or not isinstance(
            data.get("tasks"), dict):
        raise InputError(f"{path}: not a {MANIFEST_FORMAT} manifest")
    return data


def _write_manifest(out_dir: Path, header: dict, entries: dict, complete: bool) -> None:
    from .io import atomic_write_text

    data = {"format": MANIFEST_FORMAT, **header, "updated": _utc_now(), "complete": complete,
            "tasks": dict(sorted(entries.items()))}
    atomic_write_text(out_dir / MANIFEST, json.dumps(data, indent=1) + "\n")


def _up_to_date(entry: dict | None, task: Task, out_dir: Path) -> bool:
    if not entry or entry.get("status") != "ok":
        return False
    if any(entry.get(k) != v for k, v in task.identity.items() if k != "robot"):  # "robot": a label
        return False
    output = out_dir / str(entry.get("output", ""))
    if output.name != Path(task.output).name or not output.is_file():
        return False
    return file_sha256(output) == entry.get("output_sha256")


def _remove_temporaries(out_dir: Path) -> None:
    """Delete the temporary Parquet and manifest files of :func:`ttrs_jax.io.atomic_output`
    (:data:`ttrs_jax.io.TEMP_PREFIX`) that killed writers left in ``out_dir``."""
    from .io import TEMP_PREFIX

    for pattern in ("*.parquet", "*.json"):
        for tmp in out_dir.glob(globlib.escape(TEMP_PREFIX) + pattern):
            tmp.unlink(missing_ok=True)


def _progress_bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="task", disable=not sys.stderr.isatty(), leave=False)


def _execute(client, tasks: list[Task], out_dir: str | os.PathLike, header: dict,
             progress: Callable[[dict], None] | None, progress_bar: bool) -> RunSummary:
    from .io import check_output_folder

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    check_output_folder(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(out_dir)
    if manifest and manifest.get("command") != header["command"]:
        raise InputError(f"{out_dir / MANIFEST}: written by ttrs {manifest.get('command')}, "
                         f"not {header['command']}; use another --out-dir")
    entries: dict[str, dict] = dict(manifest.get("tasks", {}))
    skipped = [t.name for t in tasks if _up_to_date(entries.get(t.name), t, out_dir)]
    todo = [t for t in tasks if t.name not in set(skipped)]
    computed: list[str] = []
    failed: list[str] = []
    _remove_temporaries(out_dir)
    bar = _progress_bar(len(tasks), len(skipped), progress_bar)

    last_write = [0.0]

    def record(entry: dict) -> None:
        name = entry["name"]
        entries[name] = entry
        (computed if entry["status"] == "ok" else failed).append(name)
        if time.perf_counter() - last_write[0] >= MANIFEST_INTERVAL:  # O(entries) per write: throttled
            _write_manifest(out_dir, header, entries, complete=False)
            last_write[0] = time.perf_counter()
        if bar is not None:
            bar.update(1)
        if progress is not None:
            progress(entry)

    futures = []
    try:
        if client is None:
            for task in todo:
                record({"name": task.name, **run_task(task)})
        else:
            from distributed import as_completed

            token = uuid.uuid4().hex[:8]
            futures = client.map(run_task, todo, key=[f"ttrs-{t.name}-{token}" for t in todo])
            by_key = {f.key: t for f, t in zip(futures, todo, strict=True)}
            for future in as_completed(futures):
                task = by_key[future.key]
                try:
                    entry = future.result()
                except Exception as e:  # e.g. KilledWorker: the task's workers died too often
                    Path(task.output).unlink(missing_ok=True)
                    entry = {"shard": task.shard, "input": task.input, **task.identity, "status": "failed",
                             "error": f"{type(e).__name__}: {_one_line(e)}", "error_type": type(e).__name__,
                             "finished": _utc_now()}
                # Released at once: a result held on a worker that dies later would be recomputed.
                future.release()
                record({"name": task.name, **entry})
    except BaseException:  # Ctrl-C: cancel the rest, record what finished, leave no temporaries
        if futures:
            client.cancel([f for f in futures if f.status == "pending"])
        _write_manifest(out_dir, header, entries, complete=False)
        _remove_temporaries(out_dir)
        raise
    finally:
        if bar is not None:
            bar.close()
    _write_manifest(out_dir, header, entries, complete=not failed)
    _remove_temporaries(out_dir)
    return RunSummary(computed, skipped, failed, entries, out_dir / MANIFEST, time.perf_counter() - t0)


# --- batch --------------------------------------------------------------------------------------

def _robot_and_label(robot):
    from .robot import load_robot, paper_robot

    if robot is None:
        return paper_robot(), "paper_robot"
    if isinstance(robot, (str, os.PathLike)):
        return load_robot(robot), os.fspath(robot)
    return robot, "Robot"


def batch_metrics(client, shards, robot, out_dir, *, chunk_size: int | None = None,
                  progress: Callable[[dict], None] | None = None,
                  progress_bar: bool = False) -> RunSummary:
    """Per-trajectory metrics (:func:`ttrs_jax.trajectory_metrics.trajectory_metrics`) of every
    shard, one Parquet file per shard in ``out_dir`` plus ``manifest.json`` (module doc).

    client: a ``distributed.Client`` (one task per shard), or None to run the shards one after
      the other in this process (on all its JAX devices).
    shards: a folder, a glob pattern or a list of ``.npz`` paths (:func:`find_shards`).
    robot: a :class:`ttrs_jax.Robot`, a robot file path, or None for the paper's robot.
    chunk_size: passed to ``trajectory_metrics`` (samples per chunk; default its own).
    progress: called in this process with each finished task's manifest entry.
    progress_bar: a tqdm bar over the tasks on stderr (on a terminal).

    Failed shards are in the returned summary and the manifest; nothing is raised for them.
    :class:`InputError` for bad arguments (no shards, an unusable robot file or output folder).
    """
    paths = find_shards(shards)
    if chunk_size is not None and chunk_size < 1:
        raise InputError(f"chunk_size must be >= 1, got {chunk_size}")
    value, label = _robot_and_label(robot)
    value = _numpy_robot(value)
    robot_hash = robot_sha256(robot if isinstance(robot, (str, os.PathLike)) else value)
    versions = _versions()
    x64 = _x64()
    options = {"chunk_size": chunk_size, "x64": x64}
    out = Path(out_dir)
    tasks = [Task(name=p.stem, shard=p.stem, input=os.fspath(p), output=os.fspath(out / f"{p.stem}.parquet"),
                  robots=(value,), chunk_size=chunk_size, x64=x64,
                  identity={"input_checksum": input_checksum(p), "robot": label, "robot_sha256": robot_hash,
                            **versions, "options": options})
             for p in paths]
    header = {"command": "batch", "robot": label, "robot_sha256": robot_hash}
    return _execute(client, tasks, out, header, progress, progress_bar)


# --- sweep --------------------------------------------------------------------------------------

# Robot-file key -> (Robot field, entries (None: scalar), kind, factor to the field's unit).
_PARAMETERS: dict[str, tuple[str, int | None, str, float]] = {
    "g": ("gravity", None, "any", 1.0),
    "geometry.base_radius": ("base_radius", None, "positive", 1.0),
    "geometry.rod_length": ("rod_length", None, "positive", 1.0),
    "geometry.platform_radius": ("platform_radius", None, "positive", 1.0),
    "geometry.base_angles_deg": ("base_angles", 3, "any", math.pi / 180),
    "geometry.platform_angles_deg": ("platform_angles", 3, "any", math.pi / 180),
    "masses.horizontal_sliders": ("horizontal_slider_masses", 3, "mass", 1.0),
    "masses.vertical_sliders": ("vertical_slider_masses", 3, "mass", 1.0),
    "masses.rod": ("rod_mass", None, "mass", 1.0),
    "masses.platform": ("platform_mass", None, "mass", 1.0),
    "masses.payload": ("payload_mass", None, "mass", 1.0),
    "friction.coulomb": ("coulomb_friction", 6, "mass", 1.0),
    "friction.viscous": ("viscous_friction", 6, "mass", 1.0),
}


class Variants(NamedTuple):
    """Robot variants of a sweep: names [V], robots [V] (NumPy leaves) and the parameter columns
    {column: [V]} that go into the output (robot-file units: m, deg, kg, N, N s/m)."""

    names: list[str]
    robots: list
    columns: dict[str, np.ndarray]


def _flat_parameters(robot) -> dict[str, float]:
    """{column: value} of every robot-file parameter (vectors as ``key_1`` ...)."""
    out = {}
    for key, (field, length, _, factor) in _PARAMETERS.items():
        v = np.asarray(getattr(robot, field), dtype=np.float64) / factor
        if length is None:
            out[key] = float(v)
        else:
            out.update({f"{key}_{i + 1}": float(x) for i, x in enumerate(v)})
    return out


def _grid_values(path: Path, key: str, spec, length: int | None, kind: str) -> list:
    """The values of one grid key: a number, a list, or {start, stop, num} (numpy.linspace)."""
    if isinstance(spec, dict):
        if set(spec) != {"start", "stop", "num"}:
            raise InputError(f"{path}: {key}: a range needs exactly start, stop, num, got {sorted(spec)}")
        num = spec["num"]
        if isinstance(num, bool) or not isinstance(num, int) or not 1 <= num <= MAX_GRID_VARIANTS:
            raise InputError(f"{path}: {key}.num must be an integer from 1 to {MAX_GRID_VARIANTS:,}, "
                             f"got {num!r}")
        for end in ("start", "stop"):
            if isinstance(spec[end], bool) or not isinstance(spec[end], (int, float)):
                raise InputError(f"{path}: {key}.{end} must be a number, got {spec[end]!r}")
        values = list(np.linspace(float(spec["start"]), float(spec["stop"]), num))
    elif isinstance(spec, list):
        if not spec:
            raise InputError(f"{path}: {key}: empty list of values")
        values = spec
    else:
        values = [spec]
    out = []
    for v in values:
        if length is not None and isinstance(v, list):
            if len(v) != length:
                raise InputError(f"{path}: {key}: each value must be a number or {length} numbers, got {v!r}")
            items = v
        else:
            items = [v] * (length or 1)
        for x in items:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
                raise InputError(f"{path}: {key}: values must be finite numbers, got {x!r}")
            if kind == "mass" and x < 0:
                raise InputError(f"{path}: {key}: values must be >= 0, got {x!r}")
            if kind == "positive" and x <= 0:
                raise InputError(f"{path}: {key}: values must be > 0, got {x!r}")
        out.append(float(items[0]) if length is None else tuple(float(x) for x in items))
    return out


def load_grid(path: str | os.PathLike) -> tuple[Variants, int | None]:
    """The variants of a grid file and its ``block`` (None when absent); format in the README.

    Top level: ``base`` (a robot file, relative to the grid file; default the paper's robot),
    ``block`` (variants per task), ``g``; tables ``[geometry]``, ``[masses]``, ``[friction]`` with
    the robot file's keys. Each value: a number, a list of values, or ``{start, stop, num}``
    (``numpy.linspace``); a 3- or 6-vector key takes numbers (all entries equal) or lists. The
    variants are the Cartesian product of the keys in file order (the last varies fastest).
    """
    from .robot import load_robot, paper_robot

    path = Path(path)
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such grid file") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise InputError(f"{path}: not a readable TOML file ({_one_line(e)})") from None
    base = paper_robot()
    block = None
    axes: list[tuple[str, list]] = []
    for key, value in data.items():
        if key == "base":
            if not isinstance(value, str):
                raise InputError(f"{path}: base must be a robot file name, got {value!r}")
            base = load_robot(path.parent / value)
        elif key == "block":
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{path}: block must be an integer >= 1, got {value!r}")
            block = value
        elif isinstance(value, dict) and key in ("geometry", "masses", "friction"):
            for sub, spec in value.items():
                full = f"{key}.{sub}"
                if full not in _PARAMETERS:
                    raise InputError(f"{path}: unknown key {full}")
                _, length, kind, _ = _PARAMETERS[full]
                axes.append((full, _grid_values(path, full, spec, length, kind)))
        elif key == "g":
            axes.append(("g", _grid_values(path, "g", value, None, "any")))
        else:
            raise InputError(f"{path}: unknown key or table {key!r} (expected base, block, g, "
                             "[geometry], [masses], [friction])")
    if not axes:
        raise InputError(f"{path}: no parameters to vary")
    count = math.prod(len(values) for _, values in axes)
    if count > MAX_GRID_VARIANTS:
        raise InputError(f"{path}: the grid has {count:,} robot variants (the product of its keys' "
                         f"value counts), at most {MAX_GRID_VARIANTS:,}")
    base = _numpy_robot(base)
    robots, names = [], []
    columns: dict[str, list] = {}
    for i, combo in enumerate(itertools.product(*(values for _, values in axes))):
        changes = {}
        for (key, _), v in zip(axes, combo, strict=True):
            field, length, _, factor = _PARAMETERS[key]
            changes[field] = np.asarray(v, dtype=np.float64) * factor
            if length is None:
                columns.setdefault(key, []).append(v)
            else:
                for j, x in enumerate(v):
                    columns.setdefault(f"{key}_{j + 1}", []).append(x)
        robots.append(dataclasses.replace(base, **changes))
        names.append(f"v{i:06d}")
    return Variants(names, robots, {k: np.asarray(v) for k, v in columns.items()}), block


def load_robot_folder(path: str | os.PathLike) -> Variants:
    """Variants from every ``*.toml`` robot file of a folder (sorted; names: the file stems);
    the columns are the robot-file parameters that differ between the files."""
    from .robot import load_robot

    files = sorted(Path(path).glob("*.toml"))
    if not files:
        raise InputError(f"{path}: no .toml robot files")
    robots = [_numpy_robot(load_robot(f)) for f in files]
    flat = [_flat_parameters(r) for r in robots]
    columns = {k: np.asarray([f[k] for f in flat]) for k in flat[0]
               if any(f[k] != flat[0][k] for f in flat)}
    return Variants([f.stem for f in files], robots, columns)


def sweep(client, robots, shards, out_dir, *, block: int | None = None, chunk_size: int | None = None,
          progress: Callable[[dict], None] | None = None, progress_bar: bool = False) -> RunSummary:
    """Every robot variant against every trajectory of every shard: one task per (block of
    variants) x (shard), one Parquet file per task, and ``manifest.json`` (module doc).

    robots: a grid file (:func:`load_grid`), a folder of robot files (:func:`load_robot_folder`)
      or :class:`Variants`.
    block: variants per task (default the grid's ``block``, else :data:`DEFAULT_BLOCK`).
    Inside a task the variants run one after the other through ``trajectory_metrics``, whose
    compiled chunk function takes the robot as an argument: one compilation per shard shape
    serves every variant (``trajectory_metrics`` itself cannot be ``vmap``-ed over robots: it is
    an eager host loop). Other arguments as :func:`batch_metrics`.
    """
    grid_block = None
    label = "Variants"
    if isinstance(robots, Variants):
        variants = robots
    elif Path(robots).is_dir():
        variants, label = load_robot_folder(robots), os.fspath(robots)
    else:
        (variants, grid_block), label = load_grid(robots), os.fspath(robots)
    block = block or grid_block or DEFAULT_BLOCK
    if block < 1:
        raise InputError(f"block must be >= 1, got {block}")
    if chunk_size is not None and chunk_size < 1:
        raise InputError(f"chunk_size must be >= 1, got {chunk_size}")
    paths = find_shards(shards)
    versions = _versions()
    x64 = _x64()
    options = {"chunk_size": chunk_size, "x64": x64, "block": block}
    out = Path(out_dir)
    n = len(variants.robots)
    width = len(str(n))
    tasks = []
    blocks = []
    for start in range(0, n, block):
        stop = min(n, start + block)
        robots_block = tuple(_numpy_robot(r) for r in variants.robots[start:stop])
        cols = {"variant_name": np.asarray(variants.names[start:stop], dtype=object)}
        cols.update({k: v[start:stop] for k, v in variants.columns.items()})
        h = hashlib.sha256()
        for r, name in zip(robots_block, variants.names[start:stop], strict=True):
            h.update(name.encode() + b"\0" + robot_sha256(r).encode())
        for k, v in cols.items():
            h.update(k.encode() + b"\0" + repr(list(v)).encode())
        blocks.append((start, stop, robots_block, cols, h.hexdigest()))
    for p in paths:
        checksum = input_checksum(p)
        for start, stop, robots_block, cols, digest in blocks:
            name = f"{p.stem}.v{start:0{width}d}-{stop:0{width}d}"
            tasks.append(Task(name=name, shard=p.stem, input=os.fspath(p),
                              output=os.fspath(out / f"{name}.parquet"),
                              robots=robots_block, variant_columns=cols, first_variant=start,
                              chunk_size=chunk_size, x64=x64,
                              identity={"input_checksum": checksum, "robot": label, "robot_sha256": digest,
                                        "variants": [start, stop], **versions, "options": options}))
    header = {"command": "sweep", "robots": label, "variants": n, "block": block}
    return _execute(client, tasks, out, header, progress, progress_bar)


# --- clusters -----------------------------------------------------------------------------------

def worker_environment() -> dict[str, str]:
    """Environment of a ``ttrs`` worker process: XLA:CPU multi-output fusion
    (:data:`ttrs_jax.batch.MULTI_OUTPUT_FUSION_FLAG`), one CPU device, one thread for
    OpenMP/BLAS, and this process's persistent compilation cache folder if it has one (so a
    restarted worker loads its programs instead of compiling them). The user's ``XLA_FLAGS``
    entries come first and win."""
    import jax

    from .batch import MULTI_OUTPUT_FUSION_FLAG

    flags = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in (MULTI_OUTPUT_FUSION_FLAG, "--xla_force_host_platform_device_count=1")
             if f.split("=")[0] not in flags]
    env = {"XLA_FLAGS": " ".join([flags] + extra).strip(), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def local_cluster(n_workers: int, **kwargs):
    """A ``distributed.LocalCluster`` of ``n_workers`` single-threaded worker processes (each
    restarted by its nanny when it dies), each with one JAX CPU device (:func:`worker_environment`).
    ``kwargs`` go to ``LocalCluster`` (default: no dashboard, warnings only)."""
    from distributed import LocalCluster

    if n_workers < 1:
        raise InputError(f"--local-workers must be >= 1, got {n_workers}")
    options = {"dashboard_address": None, "silence_logs": 30, "env": worker_environment()}
    options.update(kwargs)
    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, **options)
