"""Sharded batch evaluation and sweeps (ttrs_jax.distributed): results, manifest, resume, faults.

The fast tests run the tasks in this process (client None); the LocalCluster tests (2 worker
processes, each compiling its own programs) are marked slow.
"""

import hashlib
import json
import os
import signal
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dask")
pytest.importorskip("distributed")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from helpers import asymmetric_robot, wobble  # noqa: E402

import ttrs_jax as tj  # noqa: E402
from ttrs_jax import distributed as dist  # noqa: E402
from ttrs_jax.cli import main  # noqa: E402
from ttrs_jax.io import TEMP_PREFIX  # noqa: E402

N_TRAJ, N_SAMPLES = 3, 24  # every shard the same shape: one compilation for all tests
ROBOT_FILE = Path(tj.__file__).parent / "data" / "paper_robot.toml"


def _shard_arrays(seed):
    """Poses and exact derivatives of N_TRAJ wobbles of random amplitude and phase."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, N_SAMPLES)
    out = [[], [], []]
    for _ in range(N_TRAJ):
        scale, shift = rng.uniform(0.3, 1.2), rng.uniform(0.0, 1.0)
        p, d, dd = tj.sample_trajectory(lambda s, scale=scale, shift=shift: wobble(s + shift, scale), t)
        for lst, a in zip(out, (p, d, dd), strict=True):
            lst.append(np.asarray(a))
    return t, *(np.stack(a) for a in out)


def _write_shards(folder, n, first_seed=0, splines=()):
    """n shards s00.npz ...; those in ``splines`` without derivatives (spline path)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        t, p, d, dd = _shard_arrays(first_seed + k)
        if k in splines:
            np.savez(folder / f"s{k:02d}.npz", t=t, poses=p)
        else:
            np.savez(folder / f"s{k:02d}.npz", t=t, poses=p, pose_dots=d, pose_ddots=dd)
    return sorted(folder.glob("*.npz"))


def _reference(robot, path):
    """metrics_columns of trajectory_metrics of one shard, in this process."""
    from ttrs_jax.batch_cli import load_trajectories

    _, p, d, dd = load_trajectories(path)
    return tj.metrics_columns(tj.trajectory_metrics(robot, p, d, dd))


def _check_equal(table, reference, rtol=1e-12):
    for name, values in reference.items():
        np.testing.assert_allclose(np.asarray(table[name], dtype=float), np.asarray(values, dtype=float),
                                   rtol=rtol, atol=1e-12, err_msg=name)


def _check_manifest(out_dir, shards, n_rows, complete=True):
    """The entries of ``shards`` ok; checksums recomputed here from the files; the outputs' rows."""
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["complete"] is complete
    for path in shards:
        e = manifest["tasks"][path.stem]
        assert e["status"] == "ok" and e["rows"] == n_rows
        assert e["input_size"] == path.stat().st_size
        with zipfile.ZipFile(path) as z:  # the member table, and each member's CRC against its bytes
            members = sorted(z.infolist(), key=lambda i: i.filename)
            for info in members:
                assert zlib.crc32(z.read(info.filename)) == info.CRC
            table = "".join(f"{i.filename}\0{i.file_size}\0{i.CRC:08x}\n" for i in members)
        assert e["input_checksum"] == "zipcrc:" + hashlib.sha256(table.encode()).hexdigest()
        out = out_dir / e["output"]
        assert e["output_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
        assert pq.read_table(out).num_rows == n_rows
        assert e["robot_sha256"] == hashlib.sha256(ROBOT_FILE.read_bytes()).hexdigest()
        assert e["jax_version"] and e["ttrs_jax_version"] == tj.__version__ and e["wall_s"] > 0
    return manifest


def _no_temporaries(out_dir):
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_in_process_equals_trajectory_metrics_and_manifest(tmp_path):
    shards = _write_shards(tmp_path / "in", 3, splines=(1,))
    out = tmp_path / "out"
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert s.ok and sorted(s.computed) == ["s00", "s01", "s02"] and not s.skipped
    robot = tj.load_robot(ROBOT_FILE)
    for path in shards:
        table = pq.read_table(out / f"{path.stem}.parquet").to_pydict()
        assert set(table["shard"]) == {path.stem}
        assert list(table)[:3] == ["shard", "trajectory", "all_valid"]
        ref = _reference(robot, path)
        assert ref["all_valid"].all() and np.max(ref["peak_Q1"]) > 1.0  # a real workload
        _check_equal(table, ref)
    _check_manifest(out, shards, N_TRAJ)
    _no_temporaries(out)


@pytest.mark.slow
def test_rerun_skips_and_recomputes_what_changed(tmp_path):
    shards = _write_shards(tmp_path / "in", 4)
    out = tmp_path / "out"
    dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert s.computed == [] and len(s.skipped) == 4
    (out / "s00.parquet").unlink()  # missing output
    with open(out / "s01.parquet", "ab") as f:  # output that no longer matches
        f.write(b"x")
    t, p, d, dd = _shard_arrays(99)  # input changed
    np.savez(shards[2], t=t, poses=p, pose_dots=d, pose_ddots=dd)
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert sorted(s.computed) == ["s00", "s01", "s02"] and s.skipped == ["s03"]
    _check_equal(pq.read_table(out / "s02.parquet").to_pydict(), _reference(tj.load_robot(ROBOT_FILE), shards[2]))
    _check_manifest(out, shards, N_TRAJ)
    # another robot: everything again
    other = tmp_path / "robot.toml"
    tj.save_robot(asymmetric_robot(), other)
    s = dist.batch_metrics(None, tmp_path / "in", other, out)
    assert len(s.computed) == 4
    _check_equal(pq.read_table(out / "s03.parquet").to_pydict(), _reference(tj.load_robot(other), shards[3]))


def test_interrupted_run_then_rerun_computes_only_the_missing(tmp_path):
    _write_shards(tmp_path / "in", 5)
    out = tmp_path / "out"
    seen = []

    def stop_after_two(entry):
        seen.append(entry["name"])
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out, progress=stop_after_two)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is False and sorted(manifest["tasks"]) == sorted(seen)
    assert sorted(p.name for p in out.glob("*.parquet")) == sorted(f"{n}.parquet" for n in seen)
    _no_temporaries(out)
    (out / (TEMP_PREFIX + "killed.parquet")).write_bytes(b"PAR1")  # left by a writer killed outright
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert len(s.computed) == 3 and sorted(s.skipped) == sorted(seen)
    _no_temporaries(out)
    assert set(s.computed).isdisjoint(seen)


def _bad_shards(folder):
    """A truncated archive, a shard with a NaN pose, one with a flipped data byte (bad CRC-32)."""
    good = folder / "s00.npz"
    data = good.read_bytes()
    (folder / "truncated.npz").write_bytes(data[: len(data) // 2])
    t, p, d, dd = _shard_arrays(7)
    p[1, 5, 2] = np.nan
    np.savez(folder / "nan_pose.npz", t=t, poses=p, pose_dots=d, pose_ddots=dd)
    flipped = bytearray(data)
    offset = data.index(b"poses.npy") + 200  # inside the poses member's data
    flipped[offset] ^= 0xFF
    (folder / "flipped.npz").write_bytes(bytes(flipped))
    return ["flipped", "nan_pose", "truncated"]


def test_corrupt_and_invalid_shards_fail_alone(tmp_path, capsys):
    _write_shards(tmp_path / "in", 3)
    bad = _bad_shards(tmp_path / "in")
    out = tmp_path / "out"
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert sorted(s.failed) == bad and sorted(s.computed) == ["s00", "s01", "s02"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is False
    errors = {n: manifest["tasks"][n]["error"] for n in bad}
    assert "not finite at trajectory 1, sample 5, component 2" in errors["nan_pose"]
    assert "CRC" in errors["flipped"] or "crc" in errors["flipped"].lower()
    for n in bad:
        assert "\n" not in errors[n] and not (out / f"{n}.parquet").exists()
    assert sorted(p.stem for p in out.glob("*.parquet")) == ["s00", "s01", "s02"]
    # the command: exit 1, one error line naming the failed shards; a rerun skips the good ones
    capsys.readouterr()
    assert main(["batch", str(tmp_path / "in"), "--out-dir", str(out), "--robot", str(ROBOT_FILE)]) == 1
    captured = capsys.readouterr()
    err = [line for line in captured.err.splitlines() if line.startswith("ttrs: error:")]
    assert len(err) == 1 and all(n in err[0] for n in bad) and "3 of 6 tasks failed" in err[0]
    assert "0 computed, 3 up to date (skipped), 3 failed" in captured.out


def test_cli_shards_mode_options(tmp_path, capsys):
    _write_shards(tmp_path / "in", 2)
    pattern = str(tmp_path / "in" / "s0[01].npz")
    out = tmp_path / "out"
    assert main(["batch", pattern, "--out-dir", str(out), "--robot", str(ROBOT_FILE)]) == 0
    assert "2 computed" in capsys.readouterr().out
    for args, msg in ((["--out", str(tmp_path / "m.csv"), "--out-dir", str(out)], "exclude each other"),
                      (["--local-workers", "2"], "need --out-dir"),
                      (["--out-dir", str(out), "--local-workers", "0"], "--local-workers must be >= 1")):
        assert main(["batch", pattern, *args]) == 1
        assert msg in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "nothing_*.npz"), "--out-dir", str(out)]) == 1
    assert "no .npz shards" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "in" / "s00.npz")]) == 1  # neither --out nor --out-dir
    assert "--out-dir" in capsys.readouterr().err


def test_find_shards_names(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for f in ("a/x.npz", "b/x.npz"):
        np.savez(tmp_path / f, poses=np.zeros((1, 4, 6)))
    with pytest.raises(tj.InputError, match="same name 'x'"):
        dist.find_shards(str(tmp_path / "*" / "x.npz"))
    with pytest.raises(tj.InputError, match="no .npz shards"):
        dist.find_shards(tmp_path)


GRID = """
base = "robot.toml"
block = 3
[geometry]
rod_length = [0.29, 0.31]
[masses]
payload = {start = 0.5, stop = 1.5, num = 2}
horizontal_sliders = [[0.4, 0.5, 0.6]]
"""


def _variant_robot(base, rod_length, payload):
    return base.replace(rod_length=rod_length, payload_mass=payload,
                        horizontal_slider_masses=np.array([0.4, 0.5, 0.6]))


def test_sweep_grid_equals_trajectory_metrics_per_variant(tmp_path):
    shards = _write_shards(tmp_path / "in", 2, first_seed=20)
    tj.save_robot(asymmetric_robot(), tmp_path / "robot.toml")
    (tmp_path / "grid.toml").write_text(GRID)
    out = tmp_path / "out"
    s = dist.sweep(None, tmp_path / "grid.toml", tmp_path / "in", out)
    # 4 variants in blocks of 3: 2 tasks per shard
    assert s.ok and sorted(s.computed) == ["s00.v0-3", "s00.v3-4", "s01.v0-3", "s01.v3-4"]
    tables = pa.concat_tables([pq.read_table(p) for p in sorted(out.glob("*.parquet"))])
    table = {k: np.asarray(v) for k, v in tables.to_pydict().items()}
    assert len(table["shard"]) == 2 * 4 * N_TRAJ
    keys = set(zip(table["shard"], table["variant"], table["trajectory"], strict=True))
    assert len(keys) == len(table["shard"])  # no duplicated rows
    base = tj.load_robot(tmp_path / "robot.toml")
    expected = [(0.29, 0.5), (0.29, 1.5), (0.31, 0.5), (0.31, 1.5)]  # the last key varies fastest
    for path in shards:
        for v, (rod, payload) in enumerate(expected):
            rows = (table["shard"] == path.stem) & (table["variant"] == v)
            assert np.all(table["geometry.rod_length"][rows] == rod)
            assert np.all(table["masses.payload"][rows] == payload)
            assert np.all(table["masses.horizontal_sliders_3"][rows] == 0.6)
            assert set(table["variant_name"][rows]) == {f"v{v:06d}"}
            ref = _reference(_variant_robot(base, rod, payload), path)
            _check_equal({k: table[k][rows] for k in ref}, ref)
    assert dist.sweep(None, tmp_path / "grid.toml", tmp_path / "in", out).computed == []
    # a changed grid changes the variants: everything again
    (tmp_path / "grid.toml").write_text(GRID.replace("0.31", "0.32"))
    assert len(dist.sweep(None, tmp_path / "grid.toml", tmp_path / "in", out).computed) == 4


def test_sweep_command(tmp_path, capsys):
    _write_shards(tmp_path / "in", 1, first_seed=50)
    tj.save_robot(asymmetric_robot(), tmp_path / "robot.toml")
    (tmp_path / "grid.toml").write_text(GRID)
    args = ["sweep", "--robots", str(tmp_path / "grid.toml"), "--trajectories", str(tmp_path / "in"),
            "--out-dir", str(tmp_path / "out"), "--block", "2"]
    assert main(args) == 0
    assert "2 tasks: 2 computed" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "out").glob("*.parquet")) == ["s00.v0-2.parquet", "s00.v2-4.parquet"]
    assert main(args) == 0 and "0 computed, 2 up to date" in capsys.readouterr().out
    (tmp_path / "grid.toml").write_text("[masses]\npayload = [-1]\n")
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttrs: error:") and "masses.payload" in err[0]


def test_sweep_variants_share_one_compilation(tmp_path):
    """trajectory_metrics takes the robot as an argument: a second variant compiles nothing."""
    import jax

    (path,) = _write_shards(tmp_path / "in", 1, first_seed=30)
    from ttrs_jax.batch_cli import load_trajectories

    _, p, d, dd = load_trajectories(path)
    tj.trajectory_metrics(tj.paper_robot(), p, d, dd)  # compiled (or cached) for this shape
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: compiles.append(name) if "backend_compile" in name else None)
    try:
        tj.trajectory_metrics(asymmetric_robot(), p, d, dd)
        tj.trajectory_metrics(tj.paper_robot().replace(rod_length=0.33), p, d, dd)
    finally:
        jax.monitoring.clear_event_listeners()
    assert compiles == []


def test_sweep_robot_folder_and_grid_errors(tmp_path):
    _write_shards(tmp_path / "in", 1)
    robots = tmp_path / "robots"
    robots.mkdir()
    tj.save_robot(tj.paper_robot(), robots / "a.toml")
    tj.save_robot(tj.paper_robot().replace(platform_mass=2.0), robots / "b.toml")
    s = dist.sweep(None, robots, tmp_path / "in", tmp_path / "out")
    assert s.ok
    table = pq.read_table(tmp_path / "out" / "s00.v0-2.parquet").to_pydict()
    assert [c for c in table if c.startswith(("masses", "geometry", "g", "friction"))] == ["masses.platform"]
    assert sorted(set(zip(table["variant_name"], table["masses.platform"], strict=True))) == [("a", 1.0), ("b", 2.0)]
    grid = tmp_path / "g.toml"
    for text, msg in (("[geometry]\nrod = [1]", "unknown key geometry.rod"),
                      ("[masses]\npayload = {start = 0, stop = 1}", "needs exactly start, stop, num"),
                      ("[masses]\npayload = [-1.0]", ">= 0"),
                      ("[geometry]\nrod_length = []", "empty list"),
                      ("[masses]\nhorizontal_sliders = [[1, 2]]", "3 numbers"),
                      ("block = 0\n[masses]\npayload = 1", "block must be an integer >= 1"),
                      ("colour = 3", "unknown key or table 'colour'"),
                      ("block = 2", "no parameters to vary")):
        grid.write_text(text)
        with pytest.raises(tj.InputError, match=msg.replace("[", r"\[").replace("(", r"\(")):
            dist.load_grid(grid)


# --- LocalCluster of 2 worker processes ---------------------------------------------------------

@pytest.fixture(scope="module")
def cluster_client(tmp_path_factory):
    """A LocalCluster of 2 single-threaded worker processes, x64, with a compilation cache shared
    by the workers (a restarted worker loads the programs of the first ones)."""
    from distributed import Client

    cache = tmp_path_factory.mktemp("jax_cache")
    env = dist.worker_environment()
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    with dist.local_cluster(2, env=env) as cluster, Client(cluster) as client:
        yield client


def _kill_on_nth_start(folder, n):
    """A worker plugin: when the n-th task (counted over all workers by files in ``folder``)
    starts executing, its worker kills itself with SIGKILL, once; the task's key and the worker's
    address are left in ``folder/killed``. (A local class: pickled by value to the workers.)"""
    from distributed.diagnostics.plugin import WorkerPlugin

    class KillOnNthStart(WorkerPlugin):
        def __init__(self):
            self.folder, self.n = str(folder), n

        def setup(self, worker):
            self.worker = worker

        def transition(self, key, start, finish, **kwargs):
            if finish != "executing" or os.path.exists(os.path.join(self.folder, "killed")):
                return
            i = 0
            while True:  # claim the next counter value atomically
                try:
                    os.close(os.open(os.path.join(self.folder, f"start{i:04d}"), os.O_CREAT | os.O_EXCL))
                    break
                except FileExistsError:
                    i += 1
            if i + 1 == self.n:
                with open(os.path.join(self.folder, "killed"), "w") as f:
                    f.write(f"{key}\n{self.worker.address}\n")
                os.kill(os.getpid(), signal.SIGKILL)

    return KillOnNthStart()


@pytest.mark.slow
def test_cluster_equals_in_process_and_survives_a_killed_worker(tmp_path, cluster_client):
    shards = _write_shards(tmp_path / "in", 8, splines=(3,))
    bad = _bad_shards(tmp_path / "in")
    counter = tmp_path / "counter"
    counter.mkdir()
    cluster_client.register_plugin(_kill_on_nth_start(counter, 5), name="kill-on-5th")
    try:
        out = tmp_path / "out"
        s = dist.batch_metrics(cluster_client, tmp_path / "in", ROBOT_FILE, out)
    finally:
        cluster_client.unregister_worker_plugin("kill-on-5th")
    key, victim = (counter / "killed").read_text().split()
    killed = next(p.stem for p in shards + [Path(b) for b in bad] if f"ttrs-{p.stem}-" in key)
    assert sorted(s.failed) == bad and len(s.computed) == 8
    manifest = _check_manifest(out, shards, N_TRAJ, complete=False)  # the bad shards failed
    assert killed in manifest["tasks"] and manifest["tasks"][killed]["worker"] != victim
    robot = tj.load_robot(ROBOT_FILE)
    rows = set()
    for path in shards:
        table = pq.read_table(out / f"{path.stem}.parquet").to_pydict()
        _check_equal(table, _reference(robot, path))
        rows |= set(zip(table["shard"], table["trajectory"], strict=True))
    assert len(rows) == 8 * N_TRAJ  # complete, no duplicated rows
    _no_temporaries(out)


@pytest.mark.slow
def test_cluster_interrupted_then_rerun_computes_only_the_missing(tmp_path, cluster_client):
    _write_shards(tmp_path / "in", 8)
    out = tmp_path / "out"
    seen = []

    def stop_after_three(entry):
        seen.append(entry["name"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        dist.batch_metrics(cluster_client, tmp_path / "in", ROBOT_FILE, out, progress=stop_after_three)
    recorded = json.loads((out / "manifest.json").read_text())["tasks"]
    assert sorted(recorded) == sorted(seen)
    s = dist.batch_metrics(cluster_client, tmp_path / "in", ROBOT_FILE, out)
    assert len(s.computed) == 5 and sorted(s.skipped) == sorted(seen)
    _check_manifest(out, sorted((tmp_path / "in").glob("*.npz")), N_TRAJ)
    _no_temporaries(out)


@pytest.mark.slow
def test_cluster_sweep_equals_in_process(tmp_path, cluster_client):
    _write_shards(tmp_path / "in", 2, first_seed=40)
    tj.save_robot(asymmetric_robot(), tmp_path / "robot.toml")
    (tmp_path / "grid.toml").write_text(GRID)
    a = dist.sweep(cluster_client, tmp_path / "grid.toml", tmp_path / "in", tmp_path / "cluster")
    b = dist.sweep(None, tmp_path / "grid.toml", tmp_path / "in", tmp_path / "local")
    assert a.ok and b.ok and sorted(a.computed) == sorted(b.computed)
    for name in a.computed:
        x = pq.read_table(tmp_path / "cluster" / f"{name}.parquet").to_pydict()
        y = pq.read_table(tmp_path / "local" / f"{name}.parquet").to_pydict()
        assert list(x) == list(y)
        _check_equal(x, {k: v for k, v in y.items() if k not in ("shard", "variant_name")})


@pytest.mark.slow
def test_ctrl_c_of_the_command_keeps_what_finished(tmp_path):
    """SIGINT to ``ttrs batch SHARDS --out-dir`` once the manifest exists (the first shards are
    recorded): exit 130, no temporary or partial Parquet file, and a rerun computes the rest."""
    import subprocess
    import sys
    import time

    shards = _write_shards(tmp_path / "in", 40)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "ttrs_jax.cli", "batch", str(tmp_path / "in"), "--out-dir", str(out),
           "--robot", str(ROBOT_FILE)]
    env = dict(os.environ, TTRS_NO_CACHE="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 300
    while not (out / "manifest.json").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal")
    assert proc.returncode == 130 and "ttrs: interrupted" in err
    _no_temporaries(out)
    recorded = {n for n, e in json.loads((out / "manifest.json").read_text())["tasks"].items() if e["status"] == "ok"}
    outputs = {p.stem for p in out.glob("*.parquet")}
    assert recorded and recorded <= outputs and len(recorded) < 40
    for p in out.glob("*.parquet"):
        assert pq.read_table(p).num_rows == N_TRAJ  # complete files only
    s = dist.batch_metrics(None, tmp_path / "in", ROBOT_FILE, out)
    assert len(s.computed) == 40 - len(recorded) and sorted(s.skipped) == sorted(recorded)
    _check_manifest(out, shards, N_TRAJ)
