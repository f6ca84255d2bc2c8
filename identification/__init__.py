"""Identification of the 3-TTRS lumped-model masses and actuator friction from logs of joint
positions and actuator forces (``ttrs identify``). Depends on :mod:`ttrs_jax`, never the reverse."""

from ttrs_jax.lazy import lazy_exports

# Module -> the public names it defines, each imported on first use (ttrs_jax.lazy): `import identification`
# stays light, so the `ttrs` command starts without JAX. Add a name to its module's tuple.
_EXPORTS = {
    "ttrs_jax.errors": ("ExcitationError", "PoseMismatchError"),
    "ttrs_jax.parameters": ("PARAMETER_NAMES", "PARAMETER_UNITS", "parameter_vector", "with_parameters"),
    ".estimate": (
        "BaseParameters",
        "Combination",
        "Estimate",
        "base_parameters",
        "cramer_rao_std",
        "estimate",
    ),
    ".filtering": ("default_cutoff", "differentiate", "lowpass", "trim_samples"),
    ".log": ("MotionLog", "read_log", "validate_columns", "write_log_npz"),
    ".payload_inertia": (
        "PI_NAMES",
        "PayloadInertia",
        "body_from_pi",
        "identify_payload_inertia",
        "payload_regressor",
        "pi_from_body",
    ),
    ".multilog": ("identify_logs",),
    ".pipeline": ("Identification", "identify"),
    ".regressor": ("NormalEquations", "accumulate", "actuator_forces", "regressor"),
    ".report": (
        "identification_table",
        "payload_inertia_table",
        "summary_markdown",
        "write_report",
        "write_robot_file",
    ),
    ".synthetic": ("exciting_trajectory", "simulate_log", "true_test_robot"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
