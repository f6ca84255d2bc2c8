"""Identification of the 3-TTRS lumped-model masses and actuator friction from logs of joint
positions and actuator forces (``ttrs identify``). Depends on :mod:`ttrs_jax`, never the reverse."""

# The parameter vector is defined in the core library; re-exported here for convenience.
from ttrs_jax.errors import ExcitationError, PoseMismatchError
from ttrs_jax.parameters import PARAMETER_NAMES, PARAMETER_UNITS, parameter_vector, with_parameters

from .estimate import (
    BaseParameters,
    Combination,
    Estimate,
    base_parameters,
    cramer_rao_std,
    estimate,
)
from .filtering import default_cutoff, differentiate, lowpass, trim_samples
from .log import MotionLog, read_log, validate_columns, write_log_npz
from .payload_inertia import (
    PI_NAMES,
    PayloadInertia,
    body_from_pi,
    identify_payload_inertia,
    payload_regressor,
    pi_from_body,
)
from .pipeline import Identification, identify
from .regressor import NormalEquations, accumulate, actuator_forces, exact_regressor, regressor
from .report import (
    identification_table,
    payload_inertia_table,
    summary_markdown,
    write_report,
    write_robot_file,
)
from .synthetic import exciting_trajectory, simulate_log, true_test_robot
