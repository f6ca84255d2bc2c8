# ruff: noqa: E501  (benchmark script: long table lines)
"""Sharded trajectory metrics: a local Dask cluster against the same run in one process.

    python benchmarks/bench_distributed.py [--samples 1e7] [--shards 8] [--traj-samples 1000]
        [--workers 2] [--tiny 200] [--repeat 1] [--dir DIR] [--json out.json]

Writes ``--shards`` .npz shards of random valid samples (``bench_common.random_samples``, with
their derivatives, so no spline runs) totalling ``--samples`` samples in trajectories of
``--traj-samples`` samples, under ``--dir`` (144 bytes per sample). Then, compilation excluded
(one warm-up shard of the same shape first, on every worker):

- in-process: ``batch_metrics(None, ...)`` in a fresh process set up as ``ttrs batch`` is
  (``use_multi_output_fusion``, ``use_all_cpu_cores``: one JAX device per core), and the bare
  ``trajectory_metrics`` calls on the loaded shards (no checksum, no Parquet);
- cluster: ``batch_metrics(client, ...)`` on ``local_cluster(--workers)`` (single-threaded worker
  processes, one JAX CPU device each) on the same cores;
- per-task scheduler overhead: ``--tiny`` empty tasks through ``client.map`` (round trip per
  task), and ``--tiny`` tiny shards (3 x 24 samples) through ``batch_metrics`` on the cluster
  against in-process (the difference per task).

``--repeat`` alternates in-process and cluster runs (the load of a shared machine drifts). Prints
one JSON object (also to ``--json``). The files are removed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

IN_PROCESS = r"""
import json, sys, time
import numpy as np
import jax
import ttrs_jax as tj
tj.use_multi_output_fusion(); tj.use_all_cpu_cores()
jax.config.update("jax_enable_x64", True)
from ttrs_jax import distributed as dist
from ttrs_jax.batch_cli import load_trajectories
warm, shards, out, tiny, tiny_out = sys.argv[1:6]
dist.batch_metrics(None, warm, None, out + "_warm")
t0 = time.perf_counter(); s = dist.batch_metrics(None, shards, None, out); wall = time.perf_counter() - t0
assert s.ok, s.failure_line()
robot = tj.paper_robot()
bare = 0.0
for p in dist.find_shards(shards):
    _, a, b, c = load_trajectories(p)
    t0 = time.perf_counter(); tj.trajectory_metrics(robot, a, b, c); bare += time.perf_counter() - t0
dist.batch_metrics(None, tiny, None, tiny_out + "_warm")
t0 = time.perf_counter(); st = dist.batch_metrics(None, tiny, None, tiny_out); tiny_wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "task_s": sum(e["wall_s"] for e in s.entries.values()),
                  "task_walls_s": sorted(e["wall_s"] for e in s.entries.values()),
                  "bare_metrics_s": bare, "devices": len(jax.devices()), "tiny_wall_s": tiny_wall,
                  "tiny_tasks": len(st.computed)}))
"""


def _write_shards(folder: Path, n_shards: int, n_traj: int, n_samples: int, seed: int = 0):
    from bench_common import random_samples

    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n_shards):
        p, d, dd = random_samples(n_traj * n_samples, seed + k)
        shape = (n_traj, n_samples, 6)
        np.savez(folder / f"shard{k:04d}.npz", poses=p.reshape(shape), pose_dots=d.reshape(shape),
                 pose_ddots=dd.reshape(shape))


def _noop(i):
    return i


def _warm(client, shard, tmp):
    """One run_task of ``shard`` pinned to every worker (compiles its shape there)."""
    from distributed import wait

    import ttrs_jax as tj
    from ttrs_jax import distributed as dist

    futures = [client.submit(dist.run_task, dist.Task(
        name="warm", shard="warm", input=str(shard), output=str(tmp / f"warm_{i}.parquet"),
        robots=(tj.paper_robot(),), identity={}), workers=[w], pure=False)
        for i, w in enumerate(client.scheduler_info()["workers"])]
    wait(futures)
    assert all(f.result()["status"] == "ok" for f in futures)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=float, default=1e7)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--traj-samples", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tiny", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=1, help="in-process and cluster runs, alternated")
    ap.add_argument("--dir", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_common import machine_description
    from distributed import Client

    from ttrs_jax import distributed as dist

    n_traj = max(1, int(round(args.samples / args.shards / args.traj_samples)))
    result = {"machine": machine_description(), "samples": n_traj * args.traj_samples * args.shards,
              "shards": args.shards, "trajectories_per_shard": n_traj, "traj_samples": args.traj_samples,
              "workers": args.workers}
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="bench_distributed.") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        _write_shards(tmp / "shards", args.shards, n_traj, args.traj_samples)
        _write_shards(tmp / "warm", 1, n_traj, args.traj_samples, seed=1000)
        _write_shards(tmp / "tiny", args.tiny, 3, 24, seed=2000)
        _write_shards(tmp / "tiny_warm", 1, 3, 24, seed=3000)
        result["write_inputs_s"] = time.perf_counter() - t0
        result["input_bytes"] = sum(p.stat().st_size for p in (tmp / "shards").glob("*.npz"))

        env = dist.worker_environment()
        env["JAX_ENABLE_X64"] = "1"
        with dist.local_cluster(args.workers, env=env) as cluster, Client(cluster) as client:
            t0 = time.perf_counter()  # warm-up: compile on every worker, both shapes
            _warm(client, tmp / "warm" / "shard0000.npz", tmp)
            result["cluster_warmup_s"] = time.perf_counter() - t0
            _warm(client, tmp / "tiny_warm" / "shard0000.npz", tmp)
            result["in_process"], result["cluster"] = [], []
            for r in range(args.repeat):  # alternated, so that both see the same load drift
                run = subprocess.run([sys.executable, "-c", IN_PROCESS, str(tmp / "warm"), str(tmp / "shards"),
                                      str(tmp / f"out_local{r}"), str(tmp / "tiny"), str(tmp / f"tiny_out_local{r}")],
                                     capture_output=True, text=True, check=True)
                result["in_process"].append(json.loads(run.stdout.strip().splitlines()[-1]))
                result["in_process"][-1]["loadavg_1min_after"] = os.getloadavg()[0]
                t0 = time.perf_counter()
                s = dist.batch_metrics(client, tmp / "shards", None, tmp / f"out_cluster{r}")
                wall = time.perf_counter() - t0
                assert s.ok, s.failure_line()
                t0 = time.perf_counter()
                st = dist.batch_metrics(client, tmp / "tiny", None, tmp / f"tiny_out_cluster{r}")
                result["cluster"].append({
                    "wall_s": wall, "task_s": sum(e["wall_s"] for e in s.entries.values()),
                    "task_walls_s": sorted(e["wall_s"] for e in s.entries.values()),
                    "tiny_wall_s": time.perf_counter() - t0,
                    "tiny_task_s": sum(e["wall_s"] for e in st.entries.values()),
                    "loadavg_1min_after": os.getloadavg()[0]})
            # the two runs agree
            import pyarrow.parquet as pq

            worst = 0.0
            for p in sorted((tmp / "out_cluster0").glob("*.parquet")):
                a = pq.read_table(p).to_pydict()
                b = pq.read_table(tmp / "out_local0" / p.name).to_pydict()
                worst = max(worst, max(float(np.max(np.abs(np.subtract(a[k], b[k])))) for k in a if k != "shard"))
            result["max_abs_difference"] = worst
            # scheduler round trip of an empty task
            client.gather(client.map(_noop, range(20), pure=False))
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(args.tiny), pure=False))
            result["empty_task_ms"] = 1e3 * (time.perf_counter() - t0) / args.tiny
    pairs = list(zip(result["in_process"], result["cluster"], strict=True))
    result["cluster_over_in_process"] = [cl["wall_s"] / ip["wall_s"] - 1.0 for ip, cl in pairs]
    result["in_process_over_bare_metrics"] = [ip["wall_s"] / ip["bare_metrics_s"] - 1.0 for ip, _ in pairs]
    result["tiny_ms_per_task"] = [{"in_process": 1e3 * ip["tiny_wall_s"] / args.tiny,
                                   "cluster": 1e3 * cl["tiny_wall_s"] / args.tiny,
                                   "cluster_inside_tasks": 1e3 * cl["tiny_task_s"] / args.tiny} for ip, cl in pairs]
    result["samples_per_s"] = [{"in_process": result["samples"] / ip["wall_s"],
                                "cluster": result["samples"] / cl["wall_s"]} for ip, cl in pairs]
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
