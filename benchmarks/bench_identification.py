"""Identification time for 1 minute, 10 minutes and 1 hour of 1 kHz log.

    python benchmarks/bench_identification.py [--minutes 1 10 60] [--decimate 1] [--format npz]

Each log is simulated first (not timed) and written to a file; the timed part is what
``ttrs identify`` does: reading the file, filtering, forward kinematics and regressor for every
sample, normal equations, estimation, held-out validation (no report). Compilation happens in an
untimed warm-up on a short log (the CLI pays it once per run, a few seconds).
"""

import argparse
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import ttrs_jax as tj  # noqa: E402
from identification import identify, read_log, simulate_log, true_test_robot  # noqa: E402
from identification.log import write_log_npz  # noqa: E402
from identification.regressor import DEFAULT_CHUNK_SIZE  # noqa: E402
from ttrs_jax.io import write_csv  # noqa: E402


def write(log, path):
    if path.suffix == ".npz":
        write_log_npz(path, log)
    else:
        cols = {"t": log.times}
        cols.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
        cols.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
        write_csv(path, cols, fmt="%.9g")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--minutes", type=float, nargs="+", default=[1, 10, 60])
    parser.add_argument("--decimate", type=int, default=1)
    parser.add_argument("--format", choices=["npz", "csv"], default="npz")
    parser.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE)
    args = parser.parse_args()
    truth, prior = true_test_robot(), tj.paper_robot()
    warm = simulate_log(truth, np.arange(3000) / 1000.0)
    identify(warm, prior, decimate=args.decimate, chunk_size=args.chunk_size)
    print(f"{'log':>8} {'samples':>10} {'read [s]':>9} {'identify [s]':>13} {'total [s]':>10}"
          f"  max |z|   format={args.format} decimate={args.decimate}")
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in args.minutes:
            n = int(round(minutes * 60 * 1000))
            log = simulate_log(truth, np.arange(n) / 1000.0, seed=1)
            path = Path(tmp) / f"log.{args.format}"
            write(log, path)
            del log
            t0 = time.perf_counter()
            log = read_log(path)
            t1 = time.perf_counter()
            result = identify(log, prior, decimate=args.decimate, chunk_size=args.chunk_size)
            t2 = time.perf_counter()
            from identification import parameter_vector

            est = result.estimate
            z = np.abs((est.theta - np.asarray(parameter_vector(truth))) / est.std)
            print(f"{minutes:>6g} min {n:>10d} {t1 - t0:>9.2f} {t2 - t1:>13.2f} {t2 - t0:>10.2f}"
                  f"  {np.nanmax(np.where(est.identifiable, z, np.nan)):.2f}", flush=True)


if __name__ == "__main__":
    main()
