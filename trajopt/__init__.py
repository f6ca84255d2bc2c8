"""trajopt: trajectory optimisation for the 3-TTRS (CasADi/IPOPT; dynamics from ttrs_jax).

Time scaling of a fixed path (convex: minimum peak force or minimum time), free rest-to-rest
trajectories between poses, and exciting trajectories for identification. Depends on ttrs_jax,
never the reverse.
"""

from ttrs_jax.lazy import lazy_exports

# Module -> the public names it defines, each imported on first use (ttrs_jax.lazy): `import trajopt`
# stays light, so the `ttrs` command starts without JAX. Add a name to its module's tuple.
_EXPORTS = {
    "ttrs_jax.errors": ("DurationTooShort", "TimingError"),
    ".excitation": ("optimize_excitation", "trajectory_condition_number"),
    ".free": ("FreeLimits", "FreeSolution", "optimize_free"),
    ".path_dynamics": ("PathDynamics", "batched_path_dynamics", "path_dynamics"),
    ".paths": ("HelixPath", "SplinePath", "path_derivatives", "read_waypoints", "spline_path"),
    ".sampling": (
        "SampledTrajectory",
        "sample_paper_profile",
        "sample_solution",
        "sample_times",
        "solve_within_limits",
    ),
    ".batch_timing": ("BatchPeak", "BatchTiming", "batch_minimize_peak", "batch_minimize_time"),
    ".reachability": ("PeakScaling", "Reachability", "differentiable_minimum_peak",
                      "minimum_peak_scaling", "time_optimal_scaling"),
    ".timing": ("TimingSolution", "minimize_peak", "minimize_time", "path_coefficients", "timing_nlp"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
