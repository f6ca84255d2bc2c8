# ruff: noqa: B023, E501  (benchmark scripts: lambdas timed at once; long table lines)
"""Self-contained accelerator check: throughput of ttrs_jax's batch inverse dynamics on the
default JAX backend (GPU/TPU when present, else CPU), float64 and float32, against the vmap
reference, with a correctness check against float64 NumPy-side reference values.

    python benchmarks/gpu_check.py [--sizes 1e4,1e5,1e6,1e7] [--chunk-size 1048576]

Needs only jax (with the accelerator plugin) and ttrs_jax; prints one table. No code change is
needed between CPU and GPU: ``batch_inverse_dynamics`` shards over ``jax.local_devices()``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import ttrs_jax as tj  # noqa: E402
from ttrs_jax.batch import batch_inverse_dynamics  # noqa: E402


def samples(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-0.08, 0.08, (n, 2)), rng.uniform(0.35, 0.6, n),
                             rng.uniform(-0.3, 0.3, (n, 3))])
    return poses, rng.normal(size=(n, 6)), 5.0 * rng.normal(size=(n, 6))


def best(fn, repeats=3):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="1e4,1e5,1e6,1e7")
    p.add_argument("--chunk-size", type=int, default=1 << 20, help="samples per chunk (accelerators like big chunks)")
    p.add_argument("--reference-max", type=float, default=1e6)
    args = p.parse_args()
    devices = jax.local_devices()
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {len(devices)} device(s): {devices}")
    robot64 = tj.paper_robot()
    robot32 = robot64.astype(jnp.float32)
    check = jax.jit(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0)))
    print("| N | fast f64 [M/s] | fast f32 [M/s] | vmap ref f64 [M/s] | f64 max err vs ref [N] | f32 max rel err |")
    print("|---|---|---|---|---|---|")
    for n in (int(float(s)) for s in args.sizes.split(",")):
        poses, dots, ddots = samples(n)
        kw = {"chunk_size": args.chunk_size}
        q64 = batch_inverse_dynamics(robot64, poses, dots, ddots, **kw)
        m = min(n, 100_000)
        ref = np.asarray(check(robot64, poses[:m], dots[:m], ddots[:m]))
        err64 = np.max(np.abs(q64[:m] - ref))
        q32 = batch_inverse_dynamics(robot32, poses, dots, ddots, **kw)
        err32 = np.max(np.abs(q32 - q64)) / np.max(np.abs(q64))
        t64 = best(lambda: batch_inverse_dynamics(robot64, poses, dots, ddots, **kw))
        t32 = best(lambda: batch_inverse_dynamics(robot32, poses, dots, ddots, **kw))
        tref = ""
        if n <= args.reference_max:
            tr = best(lambda: batch_inverse_dynamics(robot64, poses, dots, ddots, method="reference", **kw))
            tref = f"{n / tr / 1e6:.2f}"
        print(f"| {n:.0e} | {n / t64 / 1e6:.2f} | {n / t32 / 1e6:.2f} | {tref} | {err64:.1e} | {err32:.1e} |", flush=True)
    print("end to end: host NumPy inputs -> device -> host NumPy forces (transfers included)")


if __name__ == "__main__":
    main()
