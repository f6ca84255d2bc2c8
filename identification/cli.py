"""``ttrs identify``: masses and friction from a log (plugged into ``ttrs`` via the entry point
group ``ttrs.commands``)."""

from __future__ import annotations

import sys


def _identify(args) -> int:
    import ttrs_jax as tj
    from ttrs_jax.parameters import PARAMETER_NAMES, PARAMETER_UNITS

    from .log import read_log
    from .pipeline import identify
    from .report import write_report, write_robot_file

    robot = tj.load_robot(args.robot)
    log = read_log(args.log)
    progress = not args.no_progress and len(log) > 100_000
    result = identify(log, robot, cutoff=args.cutoff, holdout=args.holdout,
                      decimate=args.decimate, chunk_size=args.chunk_size, progress=progress)
    if args.report:
        write_report(result, args.report)
    write_robot_file(result, args.out)
    est = result.estimate
    print(f"{result.samples_fit} samples fitted, {result.samples_validation} held out "
          f"({result.sample_rate:.6g} Hz, cut-off {result.cutoff:.4g} Hz); rank "
          f"{est.base.rank}/{len(PARAMETER_NAMES)}, condition number {est.condition_number:.4g}")
    print(f"{'parameter':<22}{'value':>12}{'std':>11}{'rel.std %':>11}  unit")
    for i, name in enumerate(PARAMETER_NAMES):
        if est.identifiable[i]:
            flag = "  poorly determined" if name in est.poorly_determined else ""
            print(f"{name:<22}{est.theta[i]:>12.5g}{est.std[i]:>11.3g}{est.relative_std[i]:>11.3g}"
                  f"  {PARAMETER_UNITS[i]}{flag}")
        else:
            print(f"{name:<22}{est.theta[i]:>12.5g}{'-':>11}{'-':>11}  {PARAMETER_UNITS[i]}"
                  "  unidentifiable (input value kept)")
    for c in est.combinations:
        print(f"identified combination: {c.text()}")
    rms = " ".join(f"{v:.3g}" for v in result.validation_rms)
    print(f"held-out force RMS per actuator [N]: {rms}")
    for path in (args.report, args.out):
        if path:
            print(f"wrote {path}")
    return 0


def register(subparsers) -> None:
    """Add the ``identify`` subcommand to a ``ttrs`` argparse subparsers object."""
    p = subparsers.add_parser(
        "identify",
        help="identify masses and friction from logged joint positions and actuator forces",
        description="Identify the lumped-model masses and the actuator friction from a log "
        "(CSV with header t,q1..q6,Q1..Q6 in s, m, N; or .npz / .parquet with those names). "
        "The robot file's geometry is taken as known; its masses and friction are replaced by "
        "the identified ones, except unidentifiable ones, which keep their values.",
    )
    p.add_argument("log", help="log file (.csv, .npz or .parquet)")
    p.add_argument("--robot", required=True, help="robot file (TOML) with the known geometry")
    p.add_argument("--out", required=True, help="identified robot file to write (TOML)")
    p.add_argument("--report", help="folder for plots and summary.md")
    p.add_argument("--cutoff", type=float, default=None,
                   help="low-pass cut-off [Hz] (default min(0.1 rate, 50 Hz))")
    p.add_argument("--holdout", type=float, default=0.2,
                   help="fraction of the log (at its end) held out for validation (default 0.2)")
    p.add_argument("--decimate", type=int, default=1,
                   help="use every D-th sample (faster; std grow about sqrt(D)) (default 1)")
    p.add_argument("--chunk-size", type=int, default=8192, help="samples per chunk (default 8192)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_identify)


def main(argv=None) -> int:
    """Run ``identify`` alone (as ``ttrs identify`` would, float64), for use without the entry point."""
    import argparse

    from ttrs_jax import cli

    parser = argparse.ArgumentParser(prog="ttrs")
    parser.add_argument("--float32", action="store_true")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    try:
        return args.func(args)
    except (cli.InputError, ValueError, FileNotFoundError) as e:
        print(f"ttrs: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
