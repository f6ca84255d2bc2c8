"""Simulate a log of a fast exciting motion, identify the masses and friction, compare with the truth.

    python examples/identify_synthetic.py [--seconds 10] [--report identification_report] [--figure PNG]

The log is made with the project's own lumped dynamics (1 kHz, encoders quantised to 1 um, force
noise 0.2 N) for a robot with unequal slider masses and actuator friction; the identification
starts from the paper's robot file (its masses and friction are ignored). Prints the table of true
vs identified parameters and writes the report (plots and summary.md) and identified.toml;
``--figure`` also copies the report's held-out force plot there (the README's figure).
"""

import argparse
import shutil
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import ttrs_jax as tj  # noqa: E402
from identification import (  # noqa: E402
    PARAMETER_NAMES,
    PARAMETER_UNITS,
    identify,
    parameter_vector,
    simulate_log,
    true_test_robot,
    write_report,
    write_robot_file,
)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="log length [s]")
    parser.add_argument("--report", default="identification_report", help="report folder")
    parser.add_argument("--figure", help="copy the report's forces.png here (e.g. docs/figures/identification_forces.png)")
    args = parser.parse_args()

    truth = true_test_robot()
    times = np.arange(int(args.seconds * 1000)) / 1000.0
    log = simulate_log(truth, times, encoder_quantum=1e-6, force_noise=0.2, seed=0)
    start = time.perf_counter()
    result = identify(log, tj.paper_robot())
    elapsed = time.perf_counter() - start
    est = result.estimate
    true = np.asarray(parameter_vector(truth))
    print(f"{len(log)} samples at 1 kHz identified in {elapsed:.2f} s (including compilation)")
    print(f"{'parameter':<22}{'true':>9}{'identified':>12}{'std':>10}{'z':>7}  unit")
    for i, name in enumerate(PARAMETER_NAMES):
        z = (est.theta[i] - true[i]) / est.std[i] if est.identifiable[i] else float("nan")
        print(f"{name:<22}{true[i]:>9.4f}{est.theta[i]:>12.4f}{est.std[i]:>10.4f}{z:>7.2f}"
              f"  {PARAMETER_UNITS[i]}")
    print("held-out RMS [N]:", np.round(result.validation_rms, 4))
    report = Path(args.report)
    write_report(result, report, truth=truth)
    write_robot_file(result, report / "identified.toml")
    print(f"wrote {report}/ (summary.md, forces.png, residuals.png, parameters.png, identified.toml)")
    if args.figure:
        shutil.copyfile(report / "forces.png", args.figure)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
