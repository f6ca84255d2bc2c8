# ruff: noqa: B023, E501  (benchmark scripts: lambdas timed at once; long table lines)
"""Shared helpers of the benchmark scripts: workloads and the machine description."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import time

import numpy as np


def random_samples(n: int, seed: int = 0):
    """n valid samples (poses inside the paper robot's workspace, with rotation) as float64
    poses, pose_dots, pose_ddots [n, 6]."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-0.08, 0.08, (n, 2)), rng.uniform(0.35, 0.6, n),
                             rng.uniform(-0.3, 0.3, (n, 3))])
    return poses, rng.normal(size=(n, 6)), 5.0 * rng.normal(size=(n, 6))


def machine_description() -> dict:
    """CPU model, cores, RAM, date, versions and the load average (other jobs share the machine)."""
    import jax

    model = platform.processor()
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        ram = float("nan")
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": model,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "ram_gib": round(ram, 1),
        "jax": jax.__version__,
        "devices": ", ".join(str(d) for d in jax.devices()),
        "loadavg_1min": os.getloadavg()[0],
    }


def best_time(fn, repeats=3, min_time=0.5):
    """Best wall time of fn() over ``repeats`` runs (each run repeated until min_time)."""
    fn()  # warm-up / compile
    best = float("inf")
    for _ in range(repeats):
        count, t0 = 0, time.perf_counter()
        while True:
            fn()
            count += 1
            dt = time.perf_counter() - t0
            if dt >= min_time or count >= 1000:
                break
        best = min(best, dt / count)
    return best
