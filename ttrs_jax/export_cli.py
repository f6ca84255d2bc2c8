"""``ttrs export c``: C99 code of a robot's model for its controller (:func:`ttrs_jax.export.export_c`).

    ttrs export c --robot identified.toml --out-dir DIR [--prefix ttrs] [--float32]

Writes ``DIR/<prefix>_model.c``, ``DIR/<prefix>_model.h`` and ``DIR/README`` (all three or none).
Bad input (a robot file, a prefix that is not a C identifier, an output folder that cannot be made)
is one line ``ttrs: error: ...`` and exit status 1. Nothing heavy is imported until the command runs.
"""

from __future__ import annotations

from .checks import add_robot_option


def _export_c(args) -> int:
    from .errors import InputError
    from .export import DEFAULT_FK_ITERATIONS, DEFAULT_WARM_ITERATIONS, export_c

    if args.float32 and not args.c_float32:
        raise InputError("ttrs --float32 runs JAX without float64: add --float32 after `export c` for "
                         "float code, or drop the global flag for double")
    fk = DEFAULT_FK_ITERATIONS if args.fk_iterations is None else args.fk_iterations
    warm = DEFAULT_WARM_ITERATIONS if args.warm_iterations is None else args.warm_iterations
    for option, n in (("--fk-iterations", fk), ("--warm-iterations", warm)):
        if n < 1:  # export_c's own check names its parameters
            raise InputError(f"{option} must be an integer >= 1, got {n}")
    paths = export_c(args.robot, args.out_dir, prefix=args.prefix, float32=args.c_float32,
                     fk_iterations=fk, warm_iterations=warm)
    for path in paths:
        print(f"wrote {path}")
    return 0


def register(subparsers) -> None:
    """Add ``ttrs export`` (target ``c``) to the ``ttrs`` command's subparsers."""
    p = subparsers.add_parser("export", help="generate code of the model for a robot's controller",
                              description="Generate code of the closed-form model for a controller.")
    targets = p.add_subparsers(dest="export_target", required=True)
    c = targets.add_parser(
        "c",
        help="C99 code: inverse dynamics (pose and joint forms) and forward kinematics",
        description="C99 code of the robot's inverse dynamics (friction included) and forward "
        "kinematics: <prefix>_model.c, <prefix>_model.h and a README with the signatures. No heap, "
        "no globals, reentrant; every function returns 0 when the sample is valid.",
    )
    add_robot_option(c, required=True)
    c.add_argument("--out-dir", required=True,
                   help="output folder (made if missing; the files are replaced together)")
    c.add_argument("--prefix", default="ttrs", help="prefix of the C names and files (default ttrs)")
    c.add_argument("--float32", dest="c_float32", action="store_true", help="float instead of double")
    # Defaults live in ttrs_jax.export (not imported here: the help must not load JAX).
    c.add_argument("--fk-iterations", type=int, help="Newton steps of the cold-started forward kinematics "
                   "(default 30, ttrs_jax.export.DEFAULT_FK_ITERATIONS)")
    c.add_argument("--warm-iterations", type=int,
                   help="Newton steps of <prefix>_inverse_dynamics_joints_warm "
                   "(default 4, ttrs_jax.export.DEFAULT_WARM_ITERATIONS)")
    c.set_defaults(func=_export_c)
