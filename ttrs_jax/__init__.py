"""ttrs_jax: differentiable, batched kinematics and inverse dynamics of the 3-TTRS parallel robot.

Implements Itul & Pisla, "Inverse dynamics of a 3-TTRS parallel manipulator using equivalent
lumped masses" (Lagrange equations with multipliers), in pure JAX. Single-sample functions,
robot first; batch with ``jax.vmap`` or :mod:`ttrs_jax.batch`.
"""

from .lazy import lazy_exports

# Module -> the public names it defines, each imported on first use (ttrs_jax.lazy): `import ttrs_jax`
# stays light, so the `ttrs` command starts without JAX. Add a name to its module's tuple.
_EXPORTS = {
    ".batch": (
        "BatchResult",
        "batch_inverse_dynamics",
        "batch_inverse_dynamics_detailed",
        "map_chunked",
        "use_all_cpu_cores",
        "use_multi_output_fusion",
        "use_synchronous_dispatch",
    ),
    ".closure": (
        "ForwardKinematics",
        "closure_residuals",
        "constraint_jacobian",
        "forward_kinematics",
        "guiding_point_jacobians",
        "pose_from_guiding_points",
    ),
    ".dynamics": (
        "MIN_CONDITIONING",
        "MIN_ROD_SINE",
        "InverseDynamicsResult",
        "complete_inverse_dynamics",
        "forward_dynamics",
        "friction_forces",
        "inverse_dynamics",
        "inverse_dynamics_detailed",
        "inverse_dynamics_from_joints",
        "joint_forward_dynamics",
        "joint_state_from_actuated",
        "multiplier_conditioning",
        "solve_multipliers",
    ),
    ".errors": (
        "DurationTooShort",
        "ExcitationError",
        "InputError",
        "PoseMismatchError",
        "RobotFileError",
        "TimingError",
        "WorkspaceError",
    ),
    ".export": ("ValidityCode", "export_c", "validity_code"),
    ".fast_dynamics": ("FastResult", "fast_inverse_dynamics", "inverse_dynamics_soa"),
    ".kinematics": (
        "JointState",
        "chain_inverse_kinematics",
        "chain_points",
        "guiding_point_kinematics",
        "inverse_kinematics",
        "joint_kinematics",
        "payload_weights",
        "platform_point_offsets",
        "rod_vectors",
    ),
    ".lumped": ("lumped_energy", "lumped_generalized_forces", "lumped_point_masses"),
    ".parameters": (
        "N_PARAMETERS",
        "PARAMETER_NAMES",
        "parameter_regressor",
        "parameter_vector",
        "with_parameters",
    ),
    ".rigid_bodies": (
        "RigidBodyInertias",
        "rigid_body_generalized_forces",
        "rigid_body_inverse_dynamics",
        "rigid_body_inverse_dynamics_detailed",
        "slender_bodies",
        "thick_bodies",
    ),
    ".robot": ("Robot", "load_robot", "make_robot", "paper_robot", "robot_to_toml", "save_robot"),
    ".rotations": ("euler_zyx_matrix", "matrix_to_euler_zyx"),
    ".simulation": ("simulate",),
    ".trajectories": (
        "HELIX_DURATION",
        "paper_helix",
        "paper_lambda",
        "sample_trajectory",
        "trajectory_derivatives",
    ),
    ".trajectory_metrics": (
        "TrajectoryMetrics",
        "metrics_columns",
        "parametric_trajectory_metrics",
        "trajectory_metrics",
    ),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)

__version__ = "0.1.0"
