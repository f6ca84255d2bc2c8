# ruff: noqa: E501  (benchmark script: long table lines)
"""Per-call time of the C code that ``ttrs export c`` generates, in a C loop, against
``batch_inverse_dynamics`` (and a jitted single-sample call from Python, the latency a Python
controller would see).

    python benchmarks/bench_export.py [--samples 10000] [--min-time 0.3] [--json out.json]

The paper's robot with friction (Coulomb 1 N, viscous 2 N s/m per actuator) is exported to
benchmarks/build/export/ (float64 and float32), compiled with the README's ``cc -O2 -std=c99`` and
with ``-O3 -march=native``, and each function is timed by a C driver: ``N`` samples in memory, the
loop over them repeated until ``--min-time`` s, best of ``--runs`` (clock_gettime, one thread;
the best of many short runs is the least disturbed by other jobs on a shared machine). Both the
wall time and the thread's CPU time (CLOCK_THREAD_CPUTIME_ID, which leaves out the time the
thread waited for a core) are reported. Pose form:
random workspace samples (bench_common.random_samples). Joint forms and forward kinematics: the
paper's helix at 1 kHz (4713 samples, consecutive, so the warm start is the previous cycle's).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DRIVER = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "ttrs_model.h"
typedef REAL real;

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
static double cpu(void) { struct timespec t; clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

int main(int argc, char **argv) {
  if (argc < 6) { fprintf(stderr, "usage: %s form n min_time runs in.bin\n", argv[0]); return 2; }
  int form = atoi(argv[1]); long n = atol(argv[2]); double min_time = atof(argv[3]); int runs = atoi(argv[4]);
  real *in = malloc(sizeof(real) * 18 * n), *out = malloc(sizeof(real) * 6 * n), u[3], pose[6];
  FILE *f = fopen(argv[5], "rb");
  if (!f || fread(in, sizeof(real), 18 * n, f) != (size_t)(18 * n)) { fprintf(stderr, "bad input\n"); return 1; }
  fclose(f);
  double best = 1e30, best_cpu = 1e30; long bad = 0;
  for (int r = 0; r < runs; ++r) {
    long calls = 0; double t0 = now(), c0 = cpu(), dt;
    do {
      if (form == 3) ttrs_forward_kinematics(in, NULL, pose, u);  /* warm state at sample 0 */
      for (long i = 0; i < n; ++i) {
        const real *x = in + 18 * i; int code;
        switch (form) {
          case 0: code = ttrs_inverse_dynamics(x, x + 6, x + 12, out + 6 * i); break;
          case 1: code = ttrs_inverse_dynamics_joints(x, x + 6, x + 12, out + 6 * i); break;
          case 2: code = ttrs_forward_kinematics(x, NULL, out + 6 * i, u); break;
          default: code = ttrs_inverse_dynamics_joints_warm(x, x + 6, x + 12, u, out + 6 * i); break;
        }
        bad += code != 0;
      }
      calls += n; dt = now() - t0;
    } while (dt < min_time);
    if (dt / calls < best) best = dt / calls;
    if ((cpu() - c0) / calls < best_cpu) best_cpu = (cpu() - c0) / calls;
  }
  printf("ns_per_call %.2f cpu_ns_per_call %.2f invalid %ld\n", 1e9 * best, 1e9 * best_cpu, bad);
  return 0;
}
"""
FORMS = {"pose": 0, "joints_cold": 1, "forward_kinematics": 2, "joints_warm": 3}


def build(folder: Path, float32: bool, flags: list[str]) -> Path:
    real = "float" if float32 else "double"
    (folder / "driver.c").write_text(DRIVER.replace("REAL", real))
    exe = folder / ("bench_" + "_".join(f.strip("-").replace("=", "") for f in flags))
    subprocess.run(["cc", *flags, "-std=c99", "-o", str(exe), str(folder / "driver.c"),
                    str(folder / "ttrs_model.c"), "-lm"], check=True)
    return exe


def time_form(exe: Path, form: str, inputs: np.ndarray, min_time: float, runs: int) -> tuple[float, float, int]:
    src = exe.parent / f"in_{form}.bin"
    inputs.tofile(src)
    out = subprocess.run([str(exe), str(FORMS[form]), str(inputs.shape[0]), str(min_time), str(runs), str(src)],
                         check=True, capture_output=True, text=True).stdout.split()
    src.unlink()
    return (float(out[out.index("ns_per_call") + 1]), float(out[out.index("cpu_ns_per_call") + 1]),
            int(out[out.index("invalid") + 1]))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--min-time", type=float, default=0.05)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--batch-n", type=int, default=100_000)
    parser.add_argument("--json")
    args = parser.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_common import best_time, machine_description, random_samples

    import ttrs_jax as tj

    robot = tj.paper_robot().replace(coulomb_friction=np.full(6, 1.0), viscous_friction=np.full(6, 2.0))
    report = {"machine": machine_description(), "rows": []}
    print(report["machine"])

    poses, dots, ddots = random_samples(args.samples)
    pose_inputs = np.concatenate([poses, dots, ddots], axis=1)
    t = np.arange(int(np.floor(float(tj.HELIX_DURATION) * 1000 + 1e-9)) + 1) / 1000.0
    hp, hd, hdd = (np.asarray(a) for a in tj.sample_trajectory(tj.paper_helix, t))
    state = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))(robot, hp, hd, hdd).joint_state
    joint_inputs = np.concatenate([np.asarray(state.joints)[:, :6], np.asarray(state.joint_velocities)[:, :6],
                                   np.asarray(state.joint_accelerations)[:, :6]], axis=1)

    build_dir = HERE / "build" / "export"
    shutil.rmtree(build_dir, ignore_errors=True)
    for float32 in (False, True):
        folder = build_dir / ("float32" if float32 else "float64")
        t0 = time.perf_counter()
        tj.export_c(robot, folder, float32=float32, source="paper robot + friction")
        t_export = time.perf_counter() - t0
        dtype = np.float32 if float32 else np.float64
        for flags in (["-O2"], ["-O3", "-march=native"]):
            t0 = time.perf_counter()
            exe = build(folder, float32, flags)
            t_cc = time.perf_counter() - t0
            for form in FORMS:
                if float32 and form != "pose":
                    continue
                inputs = pose_inputs if form == "pose" else joint_inputs
                ns, cpu_ns, invalid = time_form(exe, form, np.ascontiguousarray(inputs, dtype), args.min_time, args.runs)
                row = {"real": dtype.__name__, "flags": " ".join(flags), "form": form, "ns_per_call": ns,
                       "cpu_ns_per_call": cpu_ns,
                       "invalid": invalid, "export_s": round(t_export, 2), "cc_s": round(t_cc, 2)}
                report["rows"].append(row)
                print(f"{row['real']:8s} {row['flags']:18s} {form:20s} {ns:9.1f} ns/call wall, {cpu_ns:9.1f} thread CPU  "
                      f"({1e3 / ns:6.2f} M calls/s, invalid {invalid}; export {t_export:.1f} s, cc {t_cc:.1f} s)")

    n = args.batch_n
    bp, bd, bdd = random_samples(n, seed=1)
    batch = tj.batch_inverse_dynamics
    rate = n / best_time(lambda: np.asarray(batch(robot, bp, bd, bdd)), repeats=5, min_time=0.3)
    single = jax.jit(tj.inverse_dynamics)
    one = best_time(lambda: single(robot, poses[0], dots[0], ddots[0]).block_until_ready(), repeats=5,
                    min_time=0.3)
    report["batch_inverse_dynamics_evals_per_s"] = rate
    report["jit_single_sample_us"] = 1e6 * one
    print(f"batch_inverse_dynamics N={n}: {rate / 1e6:.2f} M evals/s on {os.cpu_count()} cores; "
          f"jit(inverse_dynamics) one sample from Python: {1e6 * one:.1f} us/call")
    report["machine"]["loadavg_1min_end"] = os.getloadavg()[0]
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
