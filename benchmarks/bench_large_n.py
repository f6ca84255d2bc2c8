# ruff: noqa: E501  (benchmark script: long table lines)
"""batch_inverse_dynamics at N = 1e8 on memory-mapped inputs: memory bounded by the output.

    python benchmarks/bench_large_n.py [--n 1e8] [--dir DIR] [--devices 2] [--json out.json]

Writes poses, pose_dots and pose_ddots as (N, 6) float64 .npy files in a temporary folder under
``--dir`` (144 bytes per sample: 14.4 GB at 1e8) by tiling 1e6 random valid samples, maps them
read-only (``np.load(mmap_mode="r")``) and runs ``batch_inverse_dynamics`` once over all N, after a
warm-up on the first 1e6 samples (compilation excluded). Reports the time, evaluations/s, the peak
anonymous memory of the process (``RssAnon`` sampled every 50 ms: the process's own allocations,
without the page cache of the mapped files) against the output's size, and checks every tile of
the output against the forces of the first tile (the inputs repeat, so must the forces). The
files are removed at the end. Like the other batch benchmarks it calls
``use_multi_output_fusion()`` and ``use_all_cpu_cores()`` (or ``--devices``) before JAX starts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time

import numpy as np

TILE = 10**6


def _rss_anon_mib() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class PeakAnon:
    """Peak RssAnon [MiB] while the block runs, sampled by a background thread."""

    def __enter__(self):
        self.peak, self._stop = _rss_anon_mib(), threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, _rss_anon_mib())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_anon_mib())


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=float, default=1e8, help="samples (a multiple of 1e6)")
    p.add_argument("--dir", default=None, help="folder for the temporary input files (default: the system's)")
    p.add_argument("--devices", type=int, default=None, help="JAX CPU devices (default: one per core)")
    p.add_argument("--json", help="write the result to this JSON file")
    args = p.parse_args()
    n = int(args.n)
    if n % TILE or n < TILE:
        raise SystemExit(f"bench_large_n: --n must be a positive multiple of {TILE:g}, got {n}")

    import ttrs_jax as tj

    tj.use_multi_output_fusion()
    tj.use_all_cpu_cores(args.devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_common import machine_description, random_samples

    robot = tj.paper_robot()
    tile = random_samples(TILE)
    row = {**machine_description(), "N": n}
    with tempfile.TemporaryDirectory(dir=args.dir) as folder:
        t0 = time.perf_counter()
        paths = []
        for name, values in zip(("poses", "pose_dots", "pose_ddots"), tile, strict=True):
            path = os.path.join(folder, f"{name}.npy")
            mapped = np.lib.format.open_memmap(path, mode="w+", dtype=np.float64, shape=(n, 6))
            for start in range(0, n, TILE):
                mapped[start:start + TILE] = values
            mapped.flush()
            del mapped
            paths.append(path)
        row["write_s"] = time.perf_counter() - t0
        inputs = [np.load(path, mmap_mode="r") for path in paths]
        expected = tj.batch_inverse_dynamics(robot, *(x[:TILE] for x in inputs))  # warm-up too
        with PeakAnon() as memory:
            t0 = time.perf_counter()
            forces = tj.batch_inverse_dynamics(robot, *inputs)
            row["seconds"] = time.perf_counter() - t0
        row["evals_per_s"] = n / row["seconds"]
        row["peak_rss_anon_mib"] = memory.peak
        row["output_mib"] = forces.nbytes / 2**20
        row["max_abs_diff_between_tiles"] = float(max(
            np.max(np.abs(forces[start:start + TILE] - expected)) for start in range(0, n, TILE)))
        row["loadavg_after"] = os.getloadavg()[0]
        del inputs
    print(json.dumps(row))
    print(f"\nN = {n:.0e}: {row['seconds']:.1f} s, {row['evals_per_s'] / 1e6:.2f} M evaluations/s, "
          f"peak anonymous memory {row['peak_rss_anon_mib']:.0f} MiB for {row['output_mib']:.0f} MiB of output; "
          f"tiles agree to {row['max_abs_diff_between_tiles']:.1e} N")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=1)


if __name__ == "__main__":
    main()
