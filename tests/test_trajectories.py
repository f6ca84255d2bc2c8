"""The paper's helix and forward-mode trajectory derivatives."""

import jax
import numpy as np
import pytest

import ttrs_jax as tj


def test_lambda_profile_endpoints_continuity_and_speeds():
    T = float(tj.HELIX_DURATION)
    lam = lambda t: float(tj.paper_lambda(t))  # noqa: E731
    speed = lambda t: float(jax.grad(tj.paper_lambda)(t))  # noqa: E731
    assert lam(0.0) == 0.0 and abs(lam(T) - 2 * np.pi) < 1e-12
    assert speed(0.0) == 0.0 and abs(speed(T)) < 1e-12
    for knot in (np.pi / 2, np.pi):  # position and speed continuous at the knots
        assert abs(lam(knot - 1e-9) - lam(knot + 1e-9)) < 1e-8
        assert abs(speed(knot - 1e-9) - speed(knot + 1e-9)) < 1e-8
    assert abs(speed(2.0) - 2.0) < 1e-12  # cruise at 2 rad/s


@pytest.mark.parametrize("t", [0.0, 0.7, 2.0, 4.0, float(tj.HELIX_DURATION)])
def test_helix_derivatives_match_closed_form(t):
    pose, pose_dot, pose_ddot = tj.trajectory_derivatives(tj.paper_helix, t)
    lam = float(tj.paper_lambda(t))
    if t < np.pi / 2:
        ld, ldd = 4 * t / np.pi, 4 / np.pi
    elif t < np.pi:
        ld, ldd = 2.0, 0.0
    else:
        ld, ldd = -4 * (t - np.pi) / np.pi + 2, -4 / np.pi
    np.testing.assert_allclose(pose[:3], [0.15 * np.cos(lam), 0.15 * np.sin(lam), 0.5 + 0.1 * lam / (2 * np.pi)], atol=1e-15)
    np.testing.assert_allclose(pose_dot[:3], [-0.15 * np.sin(lam) * ld, 0.15 * np.cos(lam) * ld, 0.1 * ld / (2 * np.pi)], atol=1e-14)
    np.testing.assert_allclose(
        pose_ddot[:3],
        [-0.15 * (np.cos(lam) * ld**2 + np.sin(lam) * ldd), 0.15 * (np.cos(lam) * ldd - np.sin(lam) * ld**2),
         0.1 * ldd / (2 * np.pi)],
        atol=1e-14,
    )
    np.testing.assert_array_equal(pose[3:], 0.0)
