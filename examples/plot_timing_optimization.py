"""Minimum-peak time scaling of the paper's helix against the paper's own lambda(t) profile.

Same path (one turn of the helix, Z rising 0.1 m) and duration (3 pi / 2 s); the optimiser picks
s(t) to make the largest horizontal actuator force |Q1..Q3| as small as possible (convex problem,
IPOPT), then checks the forces between its nodes by inverse dynamics at 1 kHz.

Run:  python examples/plot_timing_optimization.py  [--out docs] [--nodes 200]
Writes docs/figures/timing_optimization.png.
"""

import argparse
from pathlib import Path

import jax

import trajopt as to
import ttrs_jax as tj
from trajopt.plotting import plot_timing
from trajopt.sampling import sample_paper_profile, sample_solution

jax.config.update("jax_enable_x64", True)  # an application script may choose float64


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"))
    parser.add_argument("--nodes", type=int, default=200)
    args = parser.parse_args()
    (Path(args.out) / "figures").mkdir(parents=True, exist_ok=True)

    robot, path, actuators = tj.paper_robot(), to.HelixPath(), (1, 2, 3)
    duration = float(tj.HELIX_DURATION)
    sol = to.minimize_peak(robot, path, duration, actuators, nodes=args.nodes)
    traj = sample_solution(robot, path, sol)
    base = sample_paper_profile(robot, path, duration)
    paper, sampled = base.peak(actuators), traj.peak(actuators)
    print(f"IPOPT {sol.status}: {sol.iterations} iterations, {sol.solve_time:.3f} s, "
          f"{args.nodes} intervals")
    print(f"peak |Q1..Q3|: paper's profile {paper:.4f} N, optimised {sol.peak:.4f} N at the "
          f"nodes, {sampled:.4f} N at 1 kHz ({100 * (sampled - paper) / paper:+.1f} %)")
    print(f"duration multiplier -dpeak/dT = {sol.time_multiplier:.4f} N/s")
    figure = Path(args.out) / "figures" / "timing_optimization.png"
    plot_timing(figure, traj, base, actuators,
                title=f"helix, T = 3 pi/2 s: peak |Q1..Q3| {paper:.3f} N (paper) -> "
                f"{sampled:.3f} N (optimised)")
    print(f"wrote {figure}")


if __name__ == "__main__":
    main()
