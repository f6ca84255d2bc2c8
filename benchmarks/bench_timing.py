# ruff: noqa: B023, E501  (benchmark script: lambdas timed at once; long table lines)
"""Benchmark of time scaling: reachability analysis in JAX against TOPP-RA 0.6 and IPOPT.

Run:  python benchmarks/bench_timing.py [--nodes 50,100,200,400,800,1600,3200] [--ipopt-max 800]
      [--batch 1000] [--batch-nodes 400] [--repeat 5]
Needs the bench extra (``pip install ".[bench]"``: toppra). Prints Markdown tables:

1. one path (the paper's helix and a random spline), minimum time with |Q1..Q3| <= 8 N: the
   coefficients m, c, g are computed once by ``trajopt.path_coefficients`` and fed to all three
   solvers: ``trajopt.reachability.time_optimal_scaling`` (jitted; compile time apart from the
   best solve time), TOPP-RA's seidel solver given exactly the same stage rows p u + q x <= h
   (a ``toppra.constraint.LinearConstraint`` with collocation on the same N + 1 gridpoints, so
   the same LP per stage: its algorithm is timed, ``compute_parameterization``), and IPOPT on
   the convex NLP (``minimize_time(method="ipopt")``, its own ``solve_time``); durations compared;
2. minimum peak by the dual (``minimize_peak``) against one minimum-time solve and IPOPT's peak;
3. ``batch_minimize_time`` and ``batch_minimize_peak`` of many random spline paths
   (coefficients on the device included).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

LIMITS = np.array([8.0, 8.0, 8.0])


def random_waypoints(rng, n_paths: int, n_waypoints: int = 5) -> np.ndarray:
    """[n_paths, n_waypoints, 6] waypoints with rotations inside the paper robot's workspace."""
    shape = (n_paths, n_waypoints)
    return np.stack([rng.uniform(-0.1, 0.1, shape), rng.uniform(-0.1, 0.1, shape),
                     0.5 + rng.uniform(-0.05, 0.05, shape), rng.uniform(-0.1, 0.1, shape),
                     rng.uniform(-0.1, 0.1, shape), rng.uniform(-0.1, 0.1, shape)], axis=-1)


def toppra_solver(m, c, g, limits):
    """A TOPP-RA instance (seidel) whose constraint is exactly the reachability stage rows."""
    from trajopt import reachability as reach

    return reach.toppra_instance(m, c, g, -limits, limits)


def best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def single_path(robot, name, path, nodes, ipopt_max, repeat):
    import jax

    import trajopt as to
    from trajopt import reachability as reach

    print(f"\n### {name}: minimum time, |Q1..Q3| <= 8 N\n")
    print("| N | reachability compile [s] | reachability solve [ms] | TOPP-RA seidel [ms] | ratio TOPP-RA / ours "
          "| IPOPT [ms] | T reachability [s] | T TOPP-RA - ours [rel] | T ours - IPOPT [rel] |")
    print("|---|---|---|---|---|---|---|---|---|")
    solve = jax.jit(reach.time_optimal_scaling)
    for n in nodes:
        m, c, g, _ = (v[:, :3] for v in to.path_coefficients(robot, path, n))
        args = (*(jax.numpy.asarray(v) for v in (m, c, g)), -LIMITS, LIMITS)
        t0 = time.perf_counter()
        compiled = solve.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        out = compiled(*args)
        ours = best(lambda: compiled(*args).b.block_until_ready(), repeat)
        algo = toppra_solver(m, c, g, LIMITS)
        theirs = best(lambda: algo.compute_parameterization(0, 0), max(1, repeat // 2))
        _, sd, _ = algo.compute_parameterization(0, 0)
        t_toppra = float(np.sum(2.0 / n / (sd[:-1] + sd[1:])))
        t_ours = float(out.duration)
        ipopt_ms, rel_ipopt = "", ""
        if n <= ipopt_max:
            ref = to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=n, method="ipopt")
            ipopt_ms = f"{1e3 * ref.solve_time:.1f}"
            rel_ipopt = f"{t_ours / ref.duration - 1:+.1e}"
        print(f"| {n} | {compile_s:.2f} | {1e3 * ours:.2f} | {1e3 * theirs:.1f} | {theirs / ours:.1f}x | "
              f"{ipopt_ms} | {t_ours:.6f} | {t_toppra / t_ours - 1:+.1e} | {rel_ipopt} |", flush=True)


def minimum_peak(robot, name, path, nodes, repeat):
    import trajopt as to

    print(f"\n### {name}: minimum peak of Q1..Q3 at T = 1.2 x the minimum time at 8 N\n")
    print("| N | min peak (reachability) [ms] | one min-time solve [ms] | ratio | rounds | peak [N] | IPOPT peak [N] | rel. difference | IPOPT [ms] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in nodes:
        fastest = to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=n)
        duration = 1.2 * fastest.duration
        to.minimize_peak(robot, path, duration, (1, 2, 3), nodes=n)  # compile
        one = min(to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=n).solve_time for _ in range(repeat))
        sols = [to.minimize_peak(robot, path, duration, (1, 2, 3), nodes=n) for _ in range(repeat)]
        peak_s = min(s.solve_time for s in sols)
        ref = to.minimize_peak(robot, path, duration, (1, 2, 3), nodes=n, method="ipopt")
        print(f"| {n} | {1e3 * peak_s:.2f} | {1e3 * one:.2f} | {peak_s / one:.1f}x | {sols[0].iterations} | "
              f"{sols[0].peak:.7f} | {ref.peak:.7f} | {sols[0].peak / ref.peak - 1:+.1e} | {1e3 * ref.solve_time:.0f} |",
              flush=True)


def batch(robot, n_paths, nodes, repeat):
    import jax
    import jax.numpy as jnp

    import trajopt as to

    rng = np.random.default_rng(0)
    waypoints = random_waypoints(rng, n_paths)
    paths = [to.spline_path(w) for w in waypoints]
    stacked = jax.tree_util.tree_map(lambda *v: np.asarray(jnp.stack(v)), *paths)
    print(f"\n### {n_paths} random spline paths x {nodes} intervals, minimum time, |Q1..Q3| <= 8 N "
          f"({len(jax.devices())} JAX device(s))\n")
    t0 = time.perf_counter()
    out = to.batch_minimize_time(robot, stacked, LIMITS, nodes=nodes)
    first = time.perf_counter() - t0
    wall = best(lambda: to.batch_minimize_time(robot, stacked, LIMITS, nodes=nodes), repeat)
    print("| first call (compile + run) [s] | end to end, best [s] | per path [ms] | feasible |")
    print("|---|---|---|---|")
    print(f"| {first:.2f} | {wall:.3f} | {1e3 * wall / n_paths:.3f} | {int(out.feasible.sum())} / {n_paths} |")
    durations = 1.2 * np.where(out.feasible, out.duration, 1.0)
    t0 = time.perf_counter()
    peak = to.batch_minimize_peak(robot, stacked, durations, nodes=nodes)
    first_peak = time.perf_counter() - t0
    wall_peak = best(lambda: to.batch_minimize_peak(robot, stacked, durations, nodes=nodes), repeat)
    print(f"\nminimum peak of the same paths at T = 1.2 x their minimum time "
          f"(batch_minimize_peak): first call {first_peak:.2f} s, best {wall_peak:.3f} s "
          f"({wall_peak / wall:.1f}x the minimum-time batch), {int(peak.feasible.sum())} / {n_paths} "
          f"feasible, {np.median(peak.rounds):.0f} solves per path (median)")
    # the same on precomputed coefficients (the solver alone), as a loop would feed TOPP-RA
    from trajopt import reachability as reach

    coef = [to.path_coefficients(robot, p, nodes) for p in paths[:64]]
    mcg = [jnp.stack([jnp.asarray(c[i][:, :3]) for c in coef]) for i in range(3)]
    solve = jax.jit(jax.vmap(lambda m, c, g: reach.time_optimal_scaling(m, c, g, -LIMITS, LIMITS)))
    solve(*mcg).b.block_until_ready()
    alone = best(lambda: solve(*mcg).b.block_until_ready(), repeat)
    algo = toppra_solver(*(np.asarray(v[0]) for v in mcg), LIMITS)
    theirs = best(lambda: algo.compute_parameterization(0, 0), repeat)
    print(f"\nsolver alone on precomputed m, c, g (64 paths vmapped): {1e3 * alone / 64:.3f} ms per path; "
          f"TOPP-RA seidel on one of them: {1e3 * theirs:.2f} ms")
    check = to.minimize_time(robot, paths[0], LIMITS, nodes=nodes)
    print(f"path 0: batch {out.duration[0]:.9f} s, single minimize_time {check.duration:.9f} s")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", default="50,100,200,400,800,1600,3200")
    parser.add_argument("--peak-nodes", default="200,800")
    parser.add_argument("--ipopt-max", type=int, default=800)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--batch-nodes", type=int, default=400)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--skip", default="", help="comma-separated sections to skip: single,peak,batch")
    args = parser.parse_args()

    import ttrs_jax as tj

    tj.use_multi_output_fusion()
    tj.use_all_cpu_cores()
    import jax

    jax.config.update("jax_enable_x64", True)
    from bench_common import machine_description

    import trajopt as to

    print(machine_description())
    print(f"uptime: {os.popen('uptime').read().strip()}")
    robot = tj.paper_robot()
    spline = to.spline_path(random_waypoints(np.random.default_rng(1), 1)[0])
    nodes = [int(v) for v in args.nodes.split(",")]
    skip = set(args.skip.split(","))
    if "single" not in skip:
        for name, path in (("helix", to.HelixPath()), ("random spline", spline)):
            single_path(robot, name, path, nodes, args.ipopt_max, args.repeat)
    if "peak" not in skip:
        for name, path in (("helix", to.HelixPath()), ("random spline", spline)):
            minimum_peak(robot, name, path, [int(v) for v in args.peak_nodes.split(",")], args.repeat)
    if "batch" not in skip:
        batch(robot, args.batch, args.batch_nodes, max(1, args.repeat // 2))
    print(f"\nuptime: {os.popen('uptime').read().strip()}")


if __name__ == "__main__":
    main()
