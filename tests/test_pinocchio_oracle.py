"""Oracle: the lumped-mass inverse dynamics (eq. 8-13) against Pinocchio's RNEA on the equivalent
rigid bodies (slender rods, thin triangular plate, point payload), a tree closed by nine point
constraints (tests/pinocchio_model.py). Agreement to 1e-9 N on the paper's helix, on rotating
poses, and on a robot with asymmetric masses and platform angles."""

import pytest

pytest.importorskip("pinocchio")

import dataclasses  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from pinocchio_model import PinocchioTTRS, thin_bodies  # noqa: E402

from ttrs_jax.dynamics import inverse_dynamics, inverse_dynamics_detailed  # noqa: E402
from ttrs_jax.rigid_bodies import (  # noqa: E402
    rigid_body_inverse_dynamics,
    rigid_body_inverse_dynamics_detailed,
    slender_bodies,
    thick_bodies,
)
from ttrs_jax.robot import make_robot, paper_robot  # noqa: E402
from ttrs_jax.trajectories import paper_helix, trajectory_derivatives  # noqa: E402

FORCE_TOL = 1e-9  # N
CLOSURE_TOL = 1e-12  # m, m/s, m/s^2

_REFERENCE_POSE = jnp.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
_AMPLITUDES = jnp.array([0.03, 0.02, 0.04, 0.15, 0.1, 0.2])  # m, rad
_FREQUENCIES = jnp.array([1.5, 2.0, 1.2, 1.8, 2.2, 1.3])  # Hz
_PHASES = jnp.array([0.0, 0.7, 1.9, 0.3, 2.5, 1.1])  # rad


def rotating_pose(t):
    """Smooth pose about (0, 0, 0.5, 0, 0, 0): 2-4 cm, 0.1-0.2 rad, 1.2-2.2 Hz per coordinate."""
    return _REFERENCE_POSE + _AMPLITUDES * jnp.sin(2 * jnp.pi * _FREQUENCIES * t + _PHASES)


def asymmetric_robot():
    return make_robot(
        gravity=9.81,
        base_radius=0.15,
        rod_length=0.30,
        platform_radius=0.10,
        base_angles_deg=(5.0, 118.0, 243.0),
        platform_angles_deg=(10.0, 130.0, 250.0),
        horizontal_slider_masses=(0.4, 0.7, 0.55),
        vertical_slider_masses=(0.3, 0.65, 0.45),
        rod_mass=0.27,
        platform_mass=1.3,
        payload_mass=0.6,
    )


def _strong(tree):
    """Plain float64 numpy leaves: one jit cache entry whatever built them (no weak types)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x, dtype=np.float64), tree)


_helix_jit = jax.jit(lambda t: trajectory_derivatives(paper_helix, t))
_rotating_jit = jax.jit(lambda t: trajectory_derivatives(rotating_pose, t))


def _helix(t):
    return _strong(_helix_jit(t))


def _rotating(t):
    return _strong(_rotating_jit(t))


_detailed = jax.jit(inverse_dynamics_detailed)


def pinocchio_actuator_forces(oracle, state, pose, pose_dot, pose_ddot):
    """Q [6] from Pinocchio after checking that the library's joint state (a ``JointState``)
    closes the loops: rod tips on the platform points in position, velocity (also Jc v = 0) and
    acceleration."""
    q, v, a = oracle.state(
        *(np.asarray(x) for x in (state.joints, state.joint_velocities, state.joint_accelerations)),
        pose,
        pose_dot,
        pose_ddot,
    )
    pos, vel, acc, jac = oracle.closure(q, v, a)
    np.testing.assert_allclose(pos, 0.0, atol=CLOSURE_TOL)
    np.testing.assert_allclose(vel, 0.0, atol=CLOSURE_TOL)
    np.testing.assert_allclose(jac @ v, 0.0, atol=CLOSURE_TOL)
    np.testing.assert_allclose(acc, 0.0, atol=CLOSURE_TOL)
    forces, _ = oracle.actuator_forces(q, v, a)
    return forces


def assert_matches_pinocchio(robot, oracle, pose, pose_dot, pose_ddot):
    """Lumped-model Q agrees with Pinocchio to 1e-9 N; returns the Pinocchio Q [6]."""
    result = _detailed(robot, pose, pose_dot, pose_ddot)
    assert bool(result.valid)
    expected = pinocchio_actuator_forces(oracle, result.joint_state, pose, pose_dot, pose_ddot)
    np.testing.assert_allclose(np.asarray(result.actuator_forces), expected, rtol=0, atol=FORCE_TOL)
    return expected


@pytest.fixture(scope="module")
def paper():
    robot = paper_robot()
    return robot, PinocchioTTRS(robot, thin_bodies(robot))


@pytest.fixture(scope="module")
def asymmetric():
    robot = asymmetric_robot()
    return robot, PinocchioTTRS(robot, thin_bodies(robot))


@pytest.mark.parametrize("t", [0.0, 0.4, 1.2, 2.0, 3.3, 4.5])
def test_paper_helix_matches_pinocchio(paper, t):
    robot, oracle = paper
    q = assert_matches_pinocchio(robot, oracle, *_helix(t))
    assert np.max(np.abs(q)) > 1.0  # gravity alone gives several N: the comparison is not vacuous


@pytest.mark.parametrize("t", [0.05, 0.31, 0.77, 1.42])
def test_rotating_pose_matches_pinocchio(paper, t):
    robot, oracle = paper
    pose, pose_dot, pose_ddot = _rotating(t)
    assert np.max(np.abs(np.asarray(pose_dot[3:]))) > 0.5  # rad/s: genuinely rotating
    assert_matches_pinocchio(robot, oracle, pose, pose_dot, pose_ddot)


@pytest.mark.parametrize("t", [0.0, 1.2, 3.3])
def test_asymmetric_robot_helix_matches_pinocchio(asymmetric, t):
    robot, oracle = asymmetric
    assert_matches_pinocchio(robot, oracle, *_helix(t))


@pytest.mark.parametrize("t", [0.12, 0.58, 1.05])
def test_asymmetric_robot_rotating_pose_matches_pinocchio(asymmetric, t):
    robot, oracle = asymmetric
    assert_matches_pinocchio(robot, oracle, *_rotating(t))


def test_oracle_detects_a_wrong_mass(asymmetric):
    """The oracle is sensitive: a 1 % heavier platform moves Q by far more than 1e-9 N."""
    robot, oracle = asymmetric
    pose, pose_dot, pose_ddot = _rotating(0.58)
    state = _detailed(robot, pose, pose_dot, pose_ddot).joint_state
    expected = pinocchio_actuator_forces(oracle, state, pose, pose_dot, pose_ddot)
    heavier = robot.replace(platform_mass=robot.platform_mass * 1.01)
    off = np.asarray(_detailed(heavier, pose, pose_dot, pose_ddot).actuator_forces)
    assert np.max(np.abs(off - expected)) > 1e-3


# --- Continuous-mass model (ttrs_jax.rigid_bodies) against Pinocchio on the same bodies ---------

_rigid = jax.jit(rigid_body_inverse_dynamics_detailed)


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def _full_inertia(principal, axis, angle):
    """A physical (triangle-inequality) inertia tensor with principal axes rotated off the frame."""
    rot = _rotation(axis, angle)
    return rot @ np.diag(principal) @ rot.T


def thick_bodies_with_offset_payload(robot):
    """Library thick bodies; payload with an offset COM and a full, non-diagonal inertia."""
    bodies = thick_bodies(robot, rod_radius=0.012, platform_thickness=0.008)
    return dataclasses.replace(
        bodies,
        payload_com=jnp.array([0.012, -0.021, 0.034]),
        payload_inertia=jnp.asarray(_full_inertia([2.1e-3, 3.4e-3, 4.2e-3], [1.0, -2.0, 0.5], 0.7)),
    )


def general_bodies(robot):
    """Beyond cylinders: rod COM off its midpoint and a full rod inertia, platform COM offset."""
    bodies = thick_bodies_with_offset_payload(robot)
    return dataclasses.replace(
        bodies,
        rod_com=jnp.asarray(0.13),
        rod_inertia=jnp.asarray(_full_inertia([2e-5, 1.6e-3, 1.7e-3], [0.3, 1.0, -0.4], 0.5)),
        platform_com=bodies.platform_com + jnp.array([0.004, -0.003, 0.006]),
        platform_inertia=jnp.asarray(
            _full_inertia([1.5e-3, 1.9e-3, 3.1e-3], [-1.0, 0.2, 0.9], 0.4)
        ),
    )


def test_slender_bodies_match_independent_construction():
    robot = asymmetric_robot()
    library, ours = slender_bodies(robot), thin_bodies(robot)
    for name in ours._fields:
        np.testing.assert_allclose(
            np.asarray(getattr(library, name)),
            getattr(ours, name),
            rtol=0,
            atol=1e-15,
            err_msg=name,
        )


@pytest.fixture(scope="module", params=["thick_offset_payload", "general"])
def rigid(request):
    robot = asymmetric_robot()
    builder = {"thick_offset_payload": thick_bodies_with_offset_payload, "general": general_bodies}
    bodies = _strong(builder[request.param](robot))
    return robot, bodies, PinocchioTTRS(robot, bodies)


@pytest.mark.parametrize(
    "trajectory, t", [("helix", 0.4), ("helix", 3.3), ("rotating", 0.31), ("rotating", 1.05)]
)
def test_rigid_body_inverse_dynamics_matches_pinocchio(rigid, trajectory, t):
    robot, bodies, oracle = rigid
    pose, pose_dot, pose_ddot = {"helix": _helix, "rotating": _rotating}[trajectory](t)
    result = _rigid(robot, bodies, pose, pose_dot, pose_ddot)
    assert bool(result.valid)
    expected = pinocchio_actuator_forces(oracle, result.joint_state, pose, pose_dot, pose_ddot)
    np.testing.assert_allclose(np.asarray(result.actuator_forces), expected, rtol=0, atol=FORCE_TOL)
    # Not vacuous: these bodies differ from the lumped model by far more than the tolerance.
    lumped = np.asarray(_detailed(robot, pose, pose_dot, pose_ddot).actuator_forces)
    assert np.max(np.abs(lumped - expected)) > 1e-6


def test_plain_entry_points_match_pinocchio():
    """inverse_dynamics and rigid_body_inverse_dynamics (the public one-sample entry points)."""
    robot = asymmetric_robot()
    bodies = _strong(general_bodies(robot))
    pose, pose_dot, pose_ddot = _rotating(0.77)
    state = _detailed(robot, pose, pose_dot, pose_ddot).joint_state
    for model, forces in [
        (thin_bodies(robot), jax.jit(inverse_dynamics)(robot, pose, pose_dot, pose_ddot)),
        (bodies, jax.jit(rigid_body_inverse_dynamics)(robot, bodies, pose, pose_dot, pose_ddot)),
    ]:
        expected = pinocchio_actuator_forces(
            PinocchioTTRS(robot, model), state, pose, pose_dot, pose_ddot
        )
        np.testing.assert_allclose(np.asarray(forces), expected, rtol=0, atol=FORCE_TOL)


def test_conditioning_falls_with_a_vanishing_row_as_the_forces_grow(paper):
    """Near a pose where d_0 is normal to both rods' w_i, row 0 of A_u vanishes while its rows
    stay far from parallel. The forces there are real (Pinocchio agrees, its loops closed) and grow
    as 1 / offset; the conditioning must fall with them, down to invalid."""
    from ttrs_jax.batch import batch_inverse_dynamics_detailed
    from ttrs_jax.closure import constraint_jacobian, multiplier_row_scales
    from ttrs_jax.dynamics import MIN_CONDITIONING

    robot, oracle = paper
    singular = jnp.array([0.34283984054678707, -0.0753081538689797, 0.4,
                          -0.01514129299062759, -0.36853814339019436, 0.11427690293613203])
    direction = jnp.array([1.0, 0.3, 0.0, 0.5, -0.2, 0.1])
    rest = jnp.zeros(6)
    peaks, conditionings = [], []
    for offset in (1e-2, 1e-3, 1e-4):
        pose = singular + offset * direction
        result = _detailed(robot, pose, rest, rest)
        a_u = np.asarray(constraint_jacobian(robot, result.joint_state.joints))[:, 6:]
        norms = np.linalg.norm(a_u, axis=1)
        assert abs(np.linalg.det(a_u / norms[:, None])) > 0.3  # unit rows: far from parallel
        expected = pinocchio_actuator_forces(oracle, result.joint_state, pose, rest, rest)
        np.testing.assert_allclose(np.asarray(result.actuator_forces), expected, rtol=1e-9)
        peaks.append(np.abs(expected).max())
        conditionings.append(float(result.conditioning))
    relative_rows = norms / np.asarray(multiplier_row_scales(robot))
    assert relative_rows[0] < 1e-2 * relative_rows[1:].min()  # the case: row 0 shrinks
    assert peaks[-1] > 50 * peaks[0]
    # conditioning x peak force stays within a factor 3 while both change 100-fold
    products = np.array(peaks) * np.array(conditionings)
    assert products.max() < 3 * products.min(), (peaks, conditionings)
    closer = jnp.stack([singular + offset * direction for offset in (1e-7, 0.0)])
    assert not np.any(np.asarray(jax.vmap(_detailed, (None, 0, 0, 0))(robot, closer, 0 * closer, 0 * closer).valid))
    fast = batch_inverse_dynamics_detailed(robot, np.asarray(closer), np.zeros((2, 6)), np.zeros((2, 6)))
    assert not fast.valid.any() and np.all(fast.conditioning < MIN_CONDITIONING)
