"""trajopt: trajectory optimisation for the 3-TTRS (CasADi/IPOPT; dynamics from ttrs_jax).

Time scaling of a fixed path (convex: minimum peak force or minimum time), free rest-to-rest
trajectories between poses, and exciting trajectories for identification. Depends on ttrs_jax,
never the reverse.
"""

from ttrs_jax.errors import DurationTooShort, TimingError

from .excitation import optimize_excitation, trajectory_condition_number
from .free import FreeLimits, FreeSolution, optimize_free
from .path_dynamics import PathDynamics, batched_path_dynamics, path_dynamics
from .paths import HelixPath, SplinePath, path_derivatives, read_waypoints, spline_path
from .sampling import (
    SampledTrajectory,
    sample_paper_profile,
    sample_solution,
    sample_times,
    solve_within_limits,
)
from .timing import TimingSolution, minimize_peak, minimize_time, timing_nlp
