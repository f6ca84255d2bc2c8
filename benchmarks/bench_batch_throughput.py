# ruff: noqa: B023, E501  (benchmark scripts: lambdas timed at once; long table lines)
"""Throughput, scaling, memory and gradient cost of ttrs_jax's batch inverse dynamics, against
peers computing the same lumped model in the same run on the same machine.

    python benchmarks/bench_batch_throughput.py [--sizes 1e3,1e4,1e5,1e6] [--devices N]
        [--max-peer-size 1e6] [--max-pinocchio-size 1e4]
        [--skip throughput,small,default,workload,gradient,chunks] [--default-size 2e6] [--json out.json]
        [--xla-default] [--synchronous]

``--devices N`` sets the number of JAX CPU devices through
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` before JAX starts (an ``XLA_FLAGS``
already in the environment wins); the default is JAX's default, one CPU device. Like ``ttrs
batch`` and the README's batch example, the script calls ``ttrs_jax.use_multi_output_fusion()``
before JAX starts (XLA:CPU multi-output loop fusion, which enables the blocked batch path);
``--xla-default`` leaves XLA's defaults instead; ``--synchronous`` also calls
``ttrs_jax.use_synchronous_dispatch()``. Rows:

- jax fast f64 / f32: ``ttrs_jax.batch_inverse_dynamics`` end to end (host NumPy in, host NumPy
  out, chunked and sharded over all devices), closed-form SoA formulation;
- jax fast f64 resident: the compiled chunk function of ``batch_inverse_dynamics`` on chunks
  already on the devices, outputs left there (``resident_rate``), the conditions of the C loop,
  which reads and writes arrays in memory;
- jax vmap reference f64: ``vmap(inverse_dynamics)`` through the same batching (method="reference");
- numpy: the same equations as vectorised NumPy (``jaxpr_peers.numpy_inverse_dynamics``);
- casadi C: the same equations in CasADi SX, generated C, gcc -O3 -march=native, C loop on
  1 thread and on all cores (OpenMP) (``casadi_peer.py``);
- pinocchio: a general rigid-body engine called once per sample from Python (RNEA on the open
  tree plus the loop-closure solve, the test suite's oracle ``tests/pinocchio_model.py``; joint
  kinematics from ttrs_jax, not timed), and bare ``pin.rnea`` per sample (``pinocchio_peer.py``).

Section ``small``: microseconds per call of ``batch_inverse_dynamics`` (float64, as a user calls
it; with the script's multi-output fusion unless ``--xla-default``, which gives a plain
script's numbers) for N = 1 .. 4096: the path it takes by itself (one call, ``batch.single_call``, up to
``batch.SMALL_BATCH``; chunked above), the one call's program alone on arguments already on the
device (``batch.single_call_executable``; the rest is the per-call overhead), the chunked path on
the same device (``devices=``) and its compiled chunk alone (``resident_inverse_dynamics``), the
wake-ups of XLA's thread pool per call (Linux, from /proc) and the CasADi C loop over the same N
samples on one thread (unless ``--skip peers``); and of ``trajectory_metrics`` for a few trajectories, its one call against the chunked path on the
same device. Section ``default``: a plain
script (a fresh process, no ``XLA_FLAGS``, no set-up calls) and the README's set-up
(``use_multi_output_fusion()``, ``use_all_cpu_cores()``) at N = ``--default-size``, against the C
loop on all cores in the same run.

Times are the best of a few repeats of the wall clock after a warm-up (compilation excluded).
Other jobs may share the machine: the 1-minute load average is recorded with every row.
"""

from __future__ import annotations

import argparse
import faulthandler
import os
import signal
import sys


def _parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="1e3,1e4,1e5,1e6")
    p.add_argument("--devices", type=int, default=None, help="JAX CPU host devices (default: JAX's, one)")
    p.add_argument("--max-peer-size", type=float, default=1e6, help="largest N for the CasADi C peer")
    p.add_argument("--max-numpy-size", type=float, default=1e6, help="largest N for the NumPy peer (its temporaries: ~2 GB per 1e6)")
    p.add_argument("--max-reference-size", type=float, default=1e5, help="largest N for the vmap reference")
    p.add_argument("--max-pinocchio-size", type=float, default=1e4, help="largest N for the Pinocchio peer (per-sample Python loop)")
    p.add_argument("--skip", default="", help="comma list of: throughput,peers,small,default,workload,gradient,chunks")
    p.add_argument("--default-size", type=float, default=2e6, help="N of the default-path section")
    p.add_argument("--workload", default="10000x1000", help="reference workload n_traj x n_samples")
    p.add_argument("--json", help="write all results to this JSON file")
    p.add_argument("--xla-default", action="store_true",
                   help="do not call ttrs_jax.use_multi_output_fusion() (XLA's default fusion)")
    p.add_argument("--synchronous", action="store_true",
                   help="call ttrs_jax.use_synchronous_dispatch() (single-device calls on this thread)")
    return p.parse_args()


faulthandler.register(signal.SIGUSR1)  # kill -USR1 <pid> prints where a long run is
ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.devices and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    count = ARGS.devices
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={count}").strip()
if ARGS is not None and not ARGS.xla_default:
    import ttrs_jax  # noqa: E402  (importing does not start the backend)

    ttrs_jax.use_multi_output_fusion()  # os.environ: the workload subprocess inherits it
if ARGS is not None and ARGS.synchronous:
    import ttrs_jax  # noqa: E402

    ttrs_jax.use_synchronous_dispatch()

import json  # noqa: E402
import subprocess  # noqa: E402
import textwrap  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_common import best_time, machine_description, random_samples  # noqa: E402

import ttrs_jax as tj  # noqa: E402
from ttrs_jax.batch import batch_inverse_dynamics  # noqa: E402


def resident_rate(robot, poses, dots, ddots) -> float:
    """Evaluations/s of batch_inverse_dynamics's compiled chunk function with every chunk already
    on the devices and the outputs left there (``ttrs_jax.batch.resident_inverse_dynamics``,
    placement not timed): the conditions of the C loop, which reads and writes arrays in memory."""
    from ttrs_jax.batch import resident_inverse_dynamics

    run = resident_inverse_dynamics(robot, poses, dots, ddots)
    return len(poses) / best_time(lambda: jax.block_until_ready(run()))


def throughput(sizes, max_peer, max_ref, with_peers, max_pinocchio=1e4, max_numpy=1e6):
    robot64 = tj.paper_robot()
    robot32 = robot64.astype(jnp.float32)
    rows = []
    bins = None
    numpy_peer = None
    import pinocchio_peer

    with_pinocchio = with_peers and pinocchio_peer.available()
    if with_peers:
        import casadi_peer
        from jaxpr_peers import numpy_inverse_dynamics

        bins = casadi_peer.build(robot64)
        numpy_peer = numpy_inverse_dynamics(robot64)
    cores = len(os.sched_getaffinity(0))
    for n in sizes:
        poses, dots, ddots = random_samples(n)
        row = {"N": n}
        ref = batch_inverse_dynamics(robot64, poses, dots, ddots)
        row["jax_fast_f64"] = n / best_time(lambda: batch_inverse_dynamics(robot64, poses, dots, ddots))
        row["jax_fast_f64_resident"] = resident_rate(robot64, poses, dots, ddots)
        q32 = batch_inverse_dynamics(robot32, poses, dots, ddots)
        row["f32_max_rel_err"] = float(np.max(np.abs(q32 - ref)) / np.max(np.abs(ref)))
        row["jax_fast_f32"] = n / best_time(lambda: batch_inverse_dynamics(robot32, poses, dots, ddots))
        if n <= max_ref:
            row["jax_vmap_reference_f64"] = n / best_time(
                lambda: batch_inverse_dynamics(robot64, poses, dots, ddots, method="reference"))
        if with_peers and n <= min(max_peer, max_numpy):
            q = numpy_peer(poses, dots, ddots)
            row["numpy_max_abs_diff"] = float(np.max(np.abs(q - ref)))
            row["numpy"] = n / best_time(lambda: numpy_peer(poses, dots, ddots), repeats=2, min_time=0.2)
        if with_peers and n <= max_peer:
            x = np.concatenate([poses, dots, ddots], axis=1)
            reps = max(3, int(2e6 // n))
            rate1, q = casadi_peer.run(bins["serial"], x, 1, reps=reps)
            row["casadi_c_1thread"] = rate1
            row["casadi_max_abs_diff"] = float(np.max(np.abs(q - ref)))
            row["casadi_c_openmp_all"] = casadi_peer.run(bins["openmp"], x, cores, reps=reps)[0]
        if with_pinocchio and n <= max_pinocchio:
            row.update(pinocchio_peer.measure(robot64, poses, dots, ddots, ref))
        row["loadavg"] = os.getloadavg()[0]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def chunk_scaling(n=1_000_000):
    robot = tj.paper_robot()
    poses, dots, ddots = random_samples(n)
    rows = []
    for log2 in range(10, 20, 1):
        c = 1 << log2
        rate = n / best_time(lambda: batch_inverse_dynamics(robot, poses, dots, ddots, chunk_size=c), repeats=2)
        rows.append({"chunk_size": c, "N": n, "evals_per_s": rate, "loadavg": os.getloadavg()[0]})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def per_call_us(fn, calls=200, repeats=5):
    """(best, median) microseconds per call of fn() over ``repeats`` rounds of ``calls`` calls."""
    import time

    fn()
    rounds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        rounds.append((time.perf_counter() - t0) / calls * 1e6)
    return min(rounds), float(np.median(rounds))


def _pool_thread_switches() -> int | None:
    """Voluntary context switches so far of XLA's intra-op pool threads (``tf_XLAEigen*``), from
    /proc (Linux; None elsewhere)."""
    total = 0
    try:
        for task in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{task}/comm") as f:
                if not f.read().startswith("tf_XLAEigen"):
                    continue
            with open(f"/proc/self/task/{task}/status") as f:
                total += int(f.read().split("voluntary_ctxt_switches:")[1].split()[0])
    except (OSError, IndexError, ValueError):
        return None
    return total


def pool_wakeups_per_call(fn, calls=200) -> float | None:
    """XLA pool threads' context switches per call of fn(): about one per hand-off of work to the
    pool (a cross-core wake-up, the costly part of a small call on a VM)."""
    fn()
    before = _pool_thread_switches()
    for _ in range(calls):
        fn()
    after = _pool_thread_switches()
    return None if before is None or after is None else (after - before) / calls


def small_batches(sizes=(1, 100, 1000, 4096), with_peers=True):
    """Per-call time of batch_inverse_dynamics for small N: the one-call path (the default up to
    batch.SMALL_BATCH), the chunked path on the same device, the compiled chunk alone, and the
    CasADi C loop over the same N samples on one thread (its loop alone, timed in C)."""
    from ttrs_jax import batch
    from ttrs_jax.batch import resident_inverse_dynamics

    robot = tj.paper_robot()
    if with_peers:
        import casadi_peer

        bins = casadi_peer.build(robot)
    device = jax.devices()[:1]
    rows = []
    for n in sizes:
        poses, dots, ddots = random_samples(n)
        calls = max(5, min(500, 200_000 // max(n, 100)))
        row = {"N": n, "bucket": batch.bucket_length(n)}
        row["one_call_us"], row["one_call_median_us"] = per_call_us(
            lambda: batch_inverse_dynamics(robot, poses, dots, ddots), calls)
        row["chunked_us"], row["chunked_median_us"] = per_call_us(
            lambda: batch_inverse_dynamics(robot, poses, dots, ddots, devices=device), calls)
        run = resident_inverse_dynamics(robot, poses, dots, ddots, devices=device)  # one chunk, placed
        row["executable_us"], row["executable_median_us"] = per_call_us(lambda: jax.block_until_ready(run()), calls)
        program, program_args = batch.single_call_executable(  # the one call's program, arguments placed
            batch.forces_function(), (poses, dots, ddots), (robot,), dtype=robot.dtype)
        program_args = jax.device_put(program_args)
        row["program_us"], row["program_median_us"] = per_call_us(
            lambda: jax.block_until_ready(program(*program_args)), calls)
        row["one_call_Msps"] = n / row["one_call_us"]
        row["pool_wakeups_per_call"] = pool_wakeups_per_call(
            lambda: batch_inverse_dynamics(robot, poses, dots, ddots), calls)
        if with_peers:
            rate, _ = casadi_peer.run(bins["serial"], np.concatenate([poses, dots, ddots], axis=1), 1,
                                      reps=max(3, 200_000 // n))
            row["casadi_c_1thread_us"] = n / rate * 1e6
        row["max_abs_diff"] = float(np.max(np.abs(batch_inverse_dynamics(robot, poses, dots, ddots)
                                                  - batch_inverse_dynamics(robot, poses, dots, ddots, devices=device))))
        row["loadavg"] = os.getloadavg()[0]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def small_trajectory_batches(shapes=((1, 1000), (1, 200), (3, 300), (10, 50))):
    """Per-call time of trajectory_metrics for a few trajectories (float64, as a user calls it):
    the one-call path it takes by itself against the chunked path on the same device."""
    robot = tj.paper_robot()
    device = jax.devices()[:1]
    rows = []
    for n_traj, n_samples in shapes:
        poses, dots, ddots = (a.reshape(n_traj, n_samples, 6) for a in random_samples(n_traj * n_samples))
        row = {"trajectories": n_traj, "samples": n_samples}
        row["one_call_us"], row["one_call_median_us"] = per_call_us(
            lambda: tj.trajectory_metrics(robot, poses, dots, ddots), 50)
        row["chunked_us"], row["chunked_median_us"] = per_call_us(
            lambda: tj.trajectory_metrics(robot, poses, dots, ddots, devices=device), 50)
        one = tj.trajectory_metrics(robot, poses, dots, ddots).peak_force
        row["max_abs_diff"] = float(np.max(np.abs(one - tj.trajectory_metrics(robot, poses, dots, ddots,
                                                                              devices=device).peak_force)))
        row["loadavg"] = os.getloadavg()[0]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


PLAIN = textwrap.dedent("""
    import json, os, sys, time
    import numpy as np
    import jax
    import ttrs_jax as tj
    setup = sys.argv[2] == "setup"
    took = [tj.use_multi_output_fusion(), tj.use_all_cpu_cores()] if setup else []
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, sys.argv[3])
    from bench_common import best_time, random_samples
    n = int(float(sys.argv[1]))
    robot = tj.paper_robot()
    poses, dots, ddots = random_samples(n)
    tj.batch_inverse_dynamics(robot, poses, dots, ddots)  # compiles
    c0, t0 = time.process_time(), time.perf_counter()
    seconds = best_time(lambda: tj.batch_inverse_dynamics(robot, poses, dots, ddots), repeats=3, min_time=0.0)
    print(json.dumps({"N": n, "path": sys.argv[2], "took_effect": took, "devices": len(jax.devices()),
                      "multi_output_fusion": tj.batch.multi_output_fusion_active(),
                      "evals_per_s": n / seconds,
                      "cores": (time.process_time() - c0) / (time.perf_counter() - t0)}))
""")


def default_path(n, with_peers=True):
    """A plain script (fresh process, XLA_FLAGS removed, no set-up calls) against the README's
    set-up and the C loop on all cores, alternating, at N = n."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    x, bins = None, None
    if with_peers:
        import casadi_peer

        poses, dots, ddots = random_samples(n)
        x = np.concatenate([poses, dots, ddots], axis=1)
        bins = casadi_peer.build(tj.paper_robot())
    cores = len(os.sched_getaffinity(0))
    rows = []
    for rnd in range(2):
        for path in ("plain", "setup"):
            out = subprocess.run([sys.executable, "-c", PLAIN, str(n), path, str(HERE)], capture_output=True,
                                 text=True, env=env)
            if out.returncode:
                raise RuntimeError(out.stderr[-2000:])
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row["round"] = rnd
            if with_peers:
                row["casadi_c_openmp_all"] = casadi_peer.run(bins["openmp"], x, cores, reps=3)[0]
                row["ratio_to_casadi_all"] = row["evals_per_s"] / row["casadi_c_openmp_all"]
            row["loadavg"] = os.getloadavg()[0]
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


WORKLOAD = textwrap.dedent("""
    import json, sys, time

    def peak_rss_mib():  # VmHWM: this process's peak resident memory (ru_maxrss survives exec)
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024

    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import ttrs_jax as tj
    from ttrs_jax.trajectory_metrics import parametric_trajectory_metrics

    def family(t, p):  # helix with time scale, height offset, roll and pitch wobble
        pose = tj.paper_helix(t * p[0])
        return pose.at[2].add(p[1]).at[4].add(p[2] * jnp.sin(2 * t)).at[5].add(p[3] * jnp.cos(3 * t))

    n_traj, n_samples = int(sys.argv[1]), int(sys.argv[2])
    rng = np.random.default_rng(0)
    params = np.column_stack([rng.uniform(0.8, 1.2, n_traj), rng.uniform(-0.05, 0.05, n_traj),
                              rng.uniform(0, 0.2, n_traj), rng.uniform(0, 0.2, n_traj)])
    times = np.linspace(0.0, float(tj.HELIX_DURATION) / 1.2, n_samples)
    # The default chunk depends on N: the warm-up uses the full run's, so it compiles that shape.
    chunk = tj.batch.default_samples_per_chunk(n_traj * n_samples)
    parametric_trajectory_metrics(tj.paper_robot(), family, times, params[:200], chunk_size=chunk)
    rss0 = peak_rss_mib()
    t0 = time.perf_counter()
    m = parametric_trajectory_metrics(tj.paper_robot(), family, times, params)  # the default chunk
    dt = time.perf_counter() - t0
    rss = peak_rss_mib()
    print(json.dumps({"n_traj": n_traj, "n_samples": n_samples, "seconds": dt,
                      "samples_per_s": n_traj * n_samples / dt, "valid_trajectories": int(m.all_valid.sum()),
                      "peak_rss_mib": rss, "peak_rss_after_compile_mib": rss0,
                      "devices": len(jax.devices())}))
""")


def reference_workload(spec):
    n_traj, n_samples = (int(x) for x in spec.split("x"))
    rows = []
    for nt in (max(1, n_traj // 10), n_traj):  # memory must not grow with N
        out = subprocess.run([sys.executable, "-c", WORKLOAD, str(nt), str(n_samples)], capture_output=True,
                             text=True, env=os.environ.copy())
        if out.returncode:
            raise RuntimeError(out.stderr[-2000:])
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        rows[-1]["loadavg"] = os.getloadavg()[0]
        print(json.dumps(rows[-1]), flush=True)
    return rows


def gradient_cost(n_traj=100, n_samples=1000):
    """Reverse-mode gradient of sum of squared forces over a batch, as a ratio to the forward
    cost: w.r.t. the robot's parameters (masses, geometry) and w.r.t. trajectory parameters."""
    from ttrs_jax.fast_dynamics import inverse_dynamics_soa
    from ttrs_jax.trajectories import trajectory_derivatives

    robot = tj.paper_robot()
    times = jnp.linspace(0.0, float(tj.HELIX_DURATION) / 1.2, n_samples)
    rng = np.random.default_rng(1)
    params = jnp.asarray(np.column_stack([rng.uniform(0.8, 1.2, n_traj), rng.uniform(-0.05, 0.05, n_traj)]))

    def family(t, p):
        return tj.paper_helix(t * p[0]).at[2].add(p[1])

    def loss(robot, params):
        def one(p):
            return jax.vmap(lambda t: trajectory_derivatives(family, t, p))(times)

        poses, dots, ddots = (a.reshape(-1, 6).T for a in jax.vmap(one)(params))
        forces = inverse_dynamics_soa(robot, poses, dots, ddots).actuator_forces
        return sum(jnp.sum(q * q) for q in forces)

    fwd = jax.jit(loss)
    g_robot = jax.jit(jax.value_and_grad(loss, argnums=0))
    g_params = jax.jit(jax.value_and_grad(loss, argnums=1))
    t_f = best_time(lambda: jax.block_until_ready(fwd(robot, params)))
    t_r = best_time(lambda: jax.block_until_ready(g_robot(robot, params)))
    t_p = best_time(lambda: jax.block_until_ready(g_params(robot, params)))
    row = {"samples": n_traj * n_samples, "forward_s": t_f, "grad_robot_s": t_r, "grad_params_s": t_p,
           "ratio_robot": t_r / t_f, "ratio_params": t_p / t_f, "loadavg": os.getloadavg()[0],
           "note": "single device, one jit (forward includes trajectory derivatives by forward-mode AD)"}
    print(json.dumps(row), flush=True)
    return row


def main():
    args = ARGS
    skip = set(filter(None, args.skip.split(",")))
    results = {"machine": machine_description(), "argv": sys.argv[1:], "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "multi_output_fusion": tj.batch.multi_output_fusion_active(),
               "async_dispatch": jax.config.values.get("jax_cpu_enable_async_dispatch")}
    print(json.dumps(results["machine"]), flush=True)
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    if "throughput" not in skip:
        results["throughput"] = throughput(sizes, args.max_peer_size, args.max_reference_size, "peers" not in skip,
                                           args.max_pinocchio_size, args.max_numpy_size)
    if "small" not in skip:
        results["small"] = small_batches(with_peers="peers" not in skip)
        results["small_trajectories"] = small_trajectory_batches()
    if "default" not in skip:
        results["default"] = default_path(int(args.default_size), "peers" not in skip)
    if "chunks" not in skip:
        results["chunks"] = chunk_scaling()
    if "gradient" not in skip:
        results["gradient"] = gradient_cost()
    if "workload" not in skip:
        results["workload"] = reference_workload(args.workload)
    results["machine_end"] = {"loadavg_1min": os.getloadavg()[0]}
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    print_table(results)


def print_markdown_table(columns, rows):
    """A Markdown table: a header of ``columns``, then one line per row of cells."""
    print("\n| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for cells in rows:
        print("| " + " | ".join(cells) + " |")


def print_table(results):
    def us(r, key):  # best / median microseconds
        return f"{r[key + '_us']:.0f} / {r[key + '_median_us']:.0f}"

    if results.get("small"):
        print_markdown_table(
            ["N", "one call [us] best / median", "its program alone [us]", "one call - program [us]",
             "chunked, same device [us]", "compiled chunk alone [us]", "one call [M/s]",
             "pool wake-ups per call", "C loop, 1 thread [us]", "one call / C loop", "load"],
            [[f"{r['N']}", us(r, "one_call"), us(r, "program"), f"{r['one_call_us'] - r['program_us']:.0f}",
              us(r, "chunked"), us(r, "executable"), f"{r['one_call_Msps']:.2f}",
              "" if r["pool_wakeups_per_call"] is None else f"{r['pool_wakeups_per_call']:.2f}",
              f"{r['casadi_c_1thread_us']:.1f}" if "casadi_c_1thread_us" in r else "",
              f"{r['one_call_median_us'] / r['casadi_c_1thread_us']:.1f}" if "casadi_c_1thread_us" in r else "",
              f"{r['loadavg']:.1f}"]
             for r in results["small"]])
    if results.get("small_trajectories"):
        print_markdown_table(
            ["trajectories x samples", "one call [us] best / median", "chunked, same device [us] best / median",
             "chunked / one call", "load"],
            [[f"{r['trajectories']} x {r['samples']}", us(r, "one_call"), us(r, "chunked"),
              f"{r['chunked_median_us'] / r['one_call_median_us']:.2f}", f"{r['loadavg']:.1f}"]
             for r in results["small_trajectories"]])
    if results.get("default"):
        rows = []
        for r in results["default"]:
            c = r.get("casadi_c_openmp_all")
            rows.append([r["path"], f"{r['N']:.0e}", f"{r['devices']}", f"{r['multi_output_fusion']}",
                         f"{r['evals_per_s'] / 1e6:.2f}", f"{r['cores']:.2f}", "" if c is None else f"{c / 1e6:.2f}",
                         f"{r.get('ratio_to_casadi_all', float('nan')):.2f}", f"{r['loadavg']:.1f}"])
        print_markdown_table(["path", "N", "devices", "multi-output fusion", "jax f64 [M/s]", "cores",
                              "casadi C all cores [M/s]", "jax / C", "load"], rows)
    if not results.get("throughput"):
        return

    def m(x):
        return "" if x is None else f"{x / 1e6:.3f}"

    def ratio(a, b, digits=2):
        return f"{a / b:.{digits}f}" if a and b else ""

    rows = []
    for r in results["throughput"]:
        c1, ca, pn = r.get("casadi_c_1thread"), r.get("casadi_c_openmp_all"), r.get("pinocchio_per_sample")
        f64, resident = r["jax_fast_f64"], r.get("jax_fast_f64_resident")
        rows.append([f"{r['N']:.0e}", m(f64), m(resident), m(r["jax_fast_f32"]), m(r.get("jax_vmap_reference_f64")),
                     m(r.get("numpy")), m(c1), m(ca), m(pn), ratio(f64, c1), ratio(f64, ca), ratio(resident, ca),
                     ratio(f64, pn, 0), f"{r['loadavg']:.1f}"])
    print_markdown_table(["N", "jax fast f64", "jax fast f64 resident", "jax fast f32", "jax vmap ref f64", "numpy",
                          "casadi C 1 thr", "casadi C all cores", "pinocchio per sample", "jax f64 / casadi 1 thr",
                          "jax f64 / casadi all", "jax f64 resident / casadi all", "jax f64 / pinocchio", "load"],
                         rows)
    print("(M evaluations/s)")


if __name__ == "__main__":
    main()
