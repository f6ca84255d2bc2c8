"""Benchmark of the time-scaling optimiser: solve times versus the number of nodes (exact and
limited-memory Hessians), and the peak reduction against the paper's profile for the helix.

Run:  python benchmarks/bench_trajopt.py  [--nodes 50,100,200,400,800] [--repeat 3]
Prints a Markdown table. Times are wall-clock on the machine that runs it: the NLP build
(cached after the first solve of a size) is reported apart from the IPOPT solve.
"""

import argparse
import time

import jax
import numpy as np

import trajopt as to
import ttrs_jax as tj
from trajopt.path_dynamics import batched_path_dynamics
from trajopt.sampling import sample_paper_profile, sample_solution
from trajopt.timing import timing_nlp

jax.config.update("jax_enable_x64", True)

DURATION = 1.5 * np.pi
ACTUATORS = (1, 2, 3)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default="50,100,200,400,800")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    robot, path = tj.paper_robot(), to.HelixPath()
    paper = sample_paper_profile(robot, path, DURATION).peak(ACTUATORS)
    print(f"helix, T = 3 pi / 2 s, actuators Q1..Q3; paper's profile peak {paper:.4f} N (1 kHz)\n")
    print("| intervals | JAX m,c,g [ms] | NLP build [s] | IPOPT exact [ms] (iter) "
          "| IPOPT L-BFGS [ms] (iter) | peak, nodes [N] | peak, 1 kHz [N] | vs paper "
          "| min-time at peak [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in (int(v) for v in args.nodes.split(",")):
        s = jax.numpy.linspace(0.0, 1.0, 2 * n + 1)
        jax.block_until_ready(batched_path_dynamics(robot, path, s))  # compile
        start = time.perf_counter()
        for _ in range(args.repeat):
            jax.block_until_ready(batched_path_dynamics(robot, path, s))
        jax_ms = (time.perf_counter() - start) / args.repeat * 1e3
        start = time.perf_counter()
        timing_nlp(n, ACTUATORS, (), "peak", False, "exact", 3000)
        build = time.perf_counter() - start
        timing_nlp(n, ACTUATORS, (), "peak", False, "limited-memory", 3000)
        results = {}
        for hessian in ("exact", "limited-memory"):
            times, sol = [], None
            for _ in range(args.repeat):
                sol = to.minimize_peak(robot, path, DURATION, ACTUATORS, nodes=n, hessian=hessian)
                times.append(sol.solve_time)
            results[hessian] = (min(times) * 1e3, sol)
        sol = results["exact"][1]
        sampled = sample_solution(robot, path, sol).peak(ACTUATORS)
        fastest = to.minimize_time(robot, path, [sol.peak] * 3, ACTUATORS, nodes=n)
        print(f"| {n} | {jax_ms:.1f} | {build:.2f} | {results['exact'][0]:.1f} ({sol.iterations}) "
              f"| {results['limited-memory'][0]:.1f} ({results['limited-memory'][1].iterations}) "
              f"| {sol.peak:.4f} | {sampled:.4f} | {100 * (sampled - paper) / paper:+.2f} % "
              f"| {fastest.duration:.6f} |")


if __name__ == "__main__":
    main()
