# ruff: noqa: E501  (benchmark script: long table lines)
"""Wall time of whole ``ttrs`` processes, cold and warm (issue 16).

    python benchmarks/bench_cli.py [--repeats 5] [--log-minutes 60] [--log-format csv|parquet]
                                   [--commands help simulate optimize identify]

Each command runs as a fresh process (the ``ttrs`` console script beside the Python running this),
stdout discarded. *cold*: every run gets a new, empty compilation-cache folder (``TTRS_CACHE_DIR``),
so it compiles everything, as the first run after an install or an upgrade; *warm*: one untimed run
fills a folder, then every timed run reuses it. ``--help`` compiles nothing (one row). The median and
the range of ``--repeats`` runs are printed as a Markdown table, with the machine and its load.

The identification log (``--log-minutes`` at 1 kHz, columns ``t,q1..q6,Q1..Q6``) is simulated with
:func:`identification.simulate_log` on :func:`identification.true_test_robot` and written as CSV
(``--log-format parquet``: Parquet, the same values) before anything is timed; the robot file is
the paper's robot. ``--commands`` picks rows; a row's numbers go to stderr as soon as it is done.
With the defaults the script runs 11 processes per command; on 2 busy cores (load 10-17) it took
35 minutes, most of it identify and writing the 470 MB log (``--log-minutes 10`` for a quicker run).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

_SCRIPT = Path(sys.executable).with_name("ttrs")
TTRS = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "ttrs_jax.cli"]
HELIX_DURATION = "4.71238898038469"  # 3 pi / 2 s, the paper's helix


def commands(log: Path, robot: Path, out: Path) -> dict[str, list[str]]:
    return {
        "help": ["--help"],
        "simulate": ["simulate", "--trajectory", "helix"],
        "optimize": ["optimize", "timing", "--path", "helix", "--duration", HELIX_DURATION],
        "identify": ["identify", str(log), "--robot", str(robot), "--out", str(out / "identified.toml")],
    }


def run(argv, cache: Path) -> float:
    """Wall time [s] of one ``ttrs argv`` process with compilation cache folder ``cache``."""
    env = dict(os.environ, TTRS_CACHE_DIR=str(cache))
    env.pop("TTRS_NO_CACHE", None)
    start = time.perf_counter()
    done = subprocess.run([*TTRS, *argv], env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or [""])[-1]
        raise RuntimeError(f"ttrs {argv[0]} failed ({done.returncode}): {last}")
    return elapsed


def write_log(path: Path, minutes: float) -> int:
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from identification import simulate_log, true_test_robot
    from ttrs_jax.io import write_csv

    n = int(round(minutes * 60_000))
    log = simulate_log(true_test_robot(), np.arange(n) / 1000.0, seed=1)
    columns = {"t": log.times}
    columns.update({f"q{j + 1}": log.joints[:, j] for j in range(6)})
    columns.update({f"Q{j + 1}": log.forces[:, j] for j in range(6)})
    write_csv(path, columns, fmt="%.9g")
    return n


def summary(times: list[float]) -> str:
    return f"{statistics.median(times):.2f} ({min(times):.2f}-{max(times):.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per row (default 5)")
    parser.add_argument("--log-minutes", type=float, default=60.0, help="identify's log length (default 60)")
    parser.add_argument("--log-format", choices=["csv", "parquet"], default="csv",
                        help="identify's log file format (default csv)")
    parser.add_argument("--commands", nargs="+", default=["help", "simulate", "optimize", "identify"],
                        choices=["help", "simulate", "optimize", "identify"])
    args = parser.parse_args()

    from bench_common import machine_description

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log, robot = tmp / f"log.{args.log_format}", tmp / "robot.toml"
        samples = None
        if "identify" in args.commands:
            from ttrs_jax import paper_robot, save_robot

            save_robot(paper_robot(), robot)
            t0 = time.perf_counter()
            samples = write_log(log, args.log_minutes)
            print(f"log: {samples:,} samples, {log.stat().st_size / 1e6:.0f} MB {args.log_format}, "
                  f"written in {time.perf_counter() - t0:.1f} s (not timed)", file=sys.stderr)
        table = commands(log, robot, tmp)
        load_before = os.getloadavg()
        rows = []
        for name in args.commands:
            argv = table[name]
            try:
                if name == "help":
                    times = [run(argv, tmp / "help-cache") for _ in range(args.repeats)]
                    rows.append((name, argv, summary(times), "same (nothing compiled)"))
                else:
                    cold = [run(argv, tmp / f"cold-{name}-{i}") for i in range(args.repeats)]
                    warm_dir = tmp / f"warm-{name}"
                    run(argv, warm_dir)  # fills the cache, not timed
                    warm = [run(argv, warm_dir) for _ in range(args.repeats)]
                    rows.append((name, argv, summary(cold), summary(warm)))
            except RuntimeError as e:  # one failed command does not lose the other rows
                rows.append((name, argv, str(e), ""))
            print(f"{name}: cold {rows[-1][2]}, warm {rows[-1][3]} s", file=sys.stderr, flush=True)
        load_after = os.getloadavg()

    machine = machine_description()
    print(f"\n{machine['date']}; {machine['cpu']}, {machine['cores']} cores, {machine['ram_gib']} GiB; "
          f"jax {machine['jax']}; load average (1/5/15 min) {load_before[0]:.1f}/{load_before[1]:.1f}/"
          f"{load_before[2]:.1f} before, {load_after[0]:.1f}/{load_after[1]:.1f}/{load_after[2]:.1f} after; "
          f"median (min-max) of {args.repeats} whole processes [s]"
          + (f"; identify log {samples:,} samples at 1 kHz ({args.log_format})" if samples else "") + "\n")
    print("| command | cold: empty cache | warm: cache filled |")
    print("|---|---|---|")
    for name, argv, cold, warm in rows:
        shown = " ".join(argv if name != "identify" else ["identify", f"LOG.{args.log_format}", "--robot", "robot.toml", "--out", "identified.toml"])
        print(f"| `ttrs {shown}` | {cold} | {warm} |")


if __name__ == "__main__":
    main()
