# ruff: noqa: B023, E501  (benchmark scripts: lambdas timed at once; long table lines)
"""CasADi peer: the same lumped model in CasADi SX (generated from ttrs_jax's own equations by
``jaxpr_peers.casadi_function``), code-generated to C, compiled with ``gcc -O3 -march=native``
(serial and ``-fopenmp``), and called from a C loop over the samples.

    python benchmarks/casadi_peer.py [N]      # builds in benchmarks/build/, checks, prints evals/s

The C driver reads the inputs (N x 18 float64: pose, pose_dot, pose_ddot) from a file, times
``reps`` passes of the loop with clock_gettime (file I/O excluded), writes the forces back for
checking, and prints ``evals_per_s``. OpenMP: one work array per thread, static schedule.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "ttrs_id.h"
#ifdef _OPENMP
#include <omp.h>
#endif

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

int main(int argc, char **argv) {
  if (argc < 5) { fprintf(stderr, "usage: %s N reps in.bin out.bin\n", argv[0]); return 2; }
  long n = atol(argv[1]); int reps = atoi(argv[2]);
  double *in = malloc(sizeof(double) * 18 * n), *out = malloc(sizeof(double) * 6 * n);
  FILE *f = fopen(argv[3], "rb");
  if (!f || fread(in, sizeof(double), 18 * n, f) != (size_t)(18 * n)) { fprintf(stderr, "bad input\n"); return 1; }
  fclose(f);
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  ttrs_id_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  int threads = 1;
#ifdef _OPENMP
  threads = omp_get_max_threads();
#endif
  double best = 1e30;
  for (int r = 0; r < reps; ++r) {
    double t0 = now();
#pragma omp parallel
    {
      const double *arg[8]; double *res[8];
      casadi_int *iw = malloc(sizeof(casadi_int) * (sz_iw + 1));
      double *w = malloc(sizeof(double) * (sz_w + 1));
#pragma omp for schedule(static)
      for (long i = 0; i < n; ++i) {
        arg[0] = in + 18 * i; res[0] = out + 6 * i;
        ttrs_id(arg, res, iw, w, 0);
      }
      free(iw); free(w);
    }
    double dt = now() - t0;
    if (dt < best) best = dt;
  }
  f = fopen(argv[4], "wb"); fwrite(out, sizeof(double), 6 * n, f); fclose(f);
  printf("threads %d n %ld best_s %.6f evals_per_s %.1f\n", threads, n, best, n / best);
  return 0;
}
"""


def build(robot=None, build_dir: Path = HERE / "build") -> dict[str, Path]:
    """Generate ttrs_id.c from the model and compile the serial and OpenMP drivers."""
    from jaxpr_peers import casadi_function

    import ttrs_jax as tj

    robot = tj.paper_robot() if robot is None else robot
    build_dir.mkdir(parents=True, exist_ok=True)
    fn = casadi_function(robot)
    cwd = os.getcwd()
    os.chdir(build_dir)
    try:
        fn.generate("ttrs_id.c", {"with_header": True})
    finally:
        os.chdir(cwd)
    (build_dir / "driver.c").write_text(DRIVER)
    binaries = {}
    for name, extra in (("serial", []), ("openmp", ["-fopenmp"])):
        exe = build_dir / f"casadi_{name}"
        cmd = ["gcc", "-O3", "-march=native", *extra, "-o", str(exe),
               str(build_dir / "driver.c"), str(build_dir / "ttrs_id.c"), "-lm"]
        subprocess.run(cmd, check=True)
        binaries[name] = exe
    binaries["instructions"] = fn.n_instructions()
    return binaries


def run(exe: Path, inputs: np.ndarray, threads: int, reps: int = 3, build_dir: Path = HERE / "build"):
    """(evals/s, forces [N, 6]) of the compiled loop on ``threads`` OpenMP threads."""
    inputs = np.ascontiguousarray(inputs, dtype=np.float64)
    n = inputs.shape[0]
    src, dst = build_dir / "in.bin", build_dir / "out.bin"
    inputs.tofile(src)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OMP_PROC_BIND="false")
    out = subprocess.run([str(exe), str(n), str(reps), str(src), str(dst)], check=True,
                         capture_output=True, text=True, env=env).stdout
    fields = out.split()
    rate = float(fields[fields.index("evals_per_s") + 1])
    forces = np.fromfile(dst, dtype=np.float64).reshape(n, 6)
    src.unlink()
    dst.unlink()
    return rate, forces


def main():
    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_common import random_samples

    import ttrs_jax as tj

    n = int(float(sys.argv[1])) if len(sys.argv) > 1 else 100_000
    t0 = time.perf_counter()
    bins = build()
    print(f"generated and compiled in {time.perf_counter() - t0:.1f} s ({bins['instructions']} SX instructions)")
    poses, dots, ddots = random_samples(n)
    ref = np.asarray(jax.jit(jax.vmap(tj.inverse_dynamics, (None, 0, 0, 0)))(tj.paper_robot(), poses, dots, ddots))
    x = np.concatenate([poses, dots, ddots], axis=1)
    cores = len(os.sched_getaffinity(0))
    for name, threads in (("serial", 1), ("openmp", 1), ("openmp", cores)):
        rate, forces = run(bins[name], x, threads)
        print(f"casadi C {name:6s} {threads} thread(s): {rate / 1e6:8.3f} M evals/s,"
              f" max |Q - jax| = {np.max(np.abs(forces - ref)):.2e} N")


if __name__ == "__main__":
    main()
