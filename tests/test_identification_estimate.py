"""The estimator on hand-made regressors: base parameters of a rank-deficient regressor, weighted
least squares against a direct solve, the constrained refinement against scipy's bounded least
squares (an independent solver)."""

import numpy as np
import pytest
import scipy.optimize
from helpers import normal_equations

from identification import PARAMETER_NAMES, base_parameters, estimate


@pytest.fixture(scope="module")
def regressor():
    return np.random.default_rng(7).standard_normal((400, 6, 21))


def test_duplicated_column_is_reported_as_a_combination(regressor):
    y = regressor.copy()
    i_plat, i_load = PARAMETER_NAMES.index("platform"), PARAMETER_NAMES.index("payload")
    y[:, :, i_load] = 2.0 * y[:, :, i_plat]  # payload column = 2 x platform column
    base = base_parameters(np.einsum("njp,njq->pq", y, y))
    assert base.rank == 20
    theta = np.linspace(0.5, 2.5, 21)
    forces = y @ theta + 0.01 * np.random.default_rng(1).standard_normal((400, 6))
    prior = np.full(21, 0.3)
    est = estimate(normal_equations(y, forces), prior)
    assert set(est.unidentifiable) == {"platform", "payload"}
    assert est.theta[i_plat] == 0.3 and est.theta[i_load] == 0.3
    (combo,) = est.combinations
    # Y_p theta_p + Y_l theta_l = Y_p (theta_p + 2 theta_l) or Y_l (theta_l + theta_p / 2)
    value = {"platform": theta[i_plat] + 2 * theta[i_load],
             "payload": theta[i_load] + theta[i_plat] / 2}[combo.names[0]]
    assert combo.value == pytest.approx(value, abs=5 * combo.std)
    assert abs(combo.coefficients[1]) == pytest.approx(2.0 if combo.names[0] == "platform" else 0.5)
    ok = est.identifiable
    assert np.all(np.abs(est.theta[ok] - theta[ok]) < 5 * est.std[ok])


def test_weighted_least_squares_matches_direct_solve(regressor):
    rng = np.random.default_rng(2)
    theta = rng.uniform(0.5, 2.0, 21)
    noise = np.array([0.1, 0.2, 0.3, 0.1, 0.5, 0.2])
    forces = regressor @ theta + noise * rng.standard_normal((400, 6))
    est = estimate(normal_equations(regressor, forces), np.zeros(21))
    np.testing.assert_allclose(est.noise_std, noise, rtol=0.15)
    w = 1.0 / est.noise_std
    a = (regressor * w[None, :, None]).reshape(-1, 21)
    b = (forces * w).reshape(-1)
    direct, *_ = np.linalg.lstsq(a, b, rcond=None)
    np.testing.assert_allclose(est.theta_linear, direct, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(est.std, np.sqrt(np.diag(np.linalg.inv(a.T @ a))), rtol=1e-8)


def test_refinement_keeps_parameters_physical(regressor):
    rng = np.random.default_rng(3)
    theta = rng.uniform(0.5, 2.0, 21)
    theta[9] = -0.05  # an impossible (negative) Coulomb friction: LS follows it, the file cannot
    forces = regressor @ theta + 0.01 * rng.standard_normal((400, 6))
    est = estimate(normal_equations(regressor, forces), np.zeros(21))
    assert est.theta_linear[9] < 0
    assert np.all(est.theta >= 0)
    assert "coulomb[1]" in est.refinement
    w = 1.0 / est.noise_std
    a = (regressor * w[None, :, None]).reshape(-1, 21)
    b = (forces * w).reshape(-1)
    bounded = scipy.optimize.lsq_linear(a, b, bounds=(0, np.inf), tol=1e-12).x
    np.testing.assert_allclose(est.theta, bounded, atol=1e-4)


def _near_duplicate(regressor, noise, seed=1):
    """platform column = payload column + 0.005 x the first slider's (a small coupling like the
    one encoder noise adds on a pure translation), forces with noise of std ``noise``."""
    y = regressor.copy()
    i_plat, i_load = PARAMETER_NAMES.index("platform"), PARAMETER_NAMES.index("payload")
    y[:, :, i_plat] = y[:, :, i_load] + 0.005 * y[:, :, 0]
    theta = np.linspace(0.5, 2.5, 21)
    forces = y @ theta + noise * np.random.default_rng(seed).standard_normal((400, 6))
    return normal_equations(y, forces), theta


@pytest.mark.parametrize("noise", [1e-5, 1e-3, 0.1])
def test_combination_membership_does_not_depend_on_the_noise(regressor, noise):
    """Regression: membership was |beta theta_prior| > 0.1 std, so a low-noise log put every
    parameter with a tiny coupling (here the slider, 0.005) into a combination."""
    normal, theta = _near_duplicate(regressor, noise)
    est = estimate(normal, theta)  # input file = truth: the held dependent value is exact
    assert set(est.unidentifiable) == {"platform", "payload"}
    (combo,) = est.combinations
    assert set(combo.names) == {"platform", "payload"}
    ok = est.identifiable
    z = (est.theta[ok] - theta[ok]) / est.std[ok]
    assert np.all(np.abs(z) < 4), z
    assert est.relative_std[0] < 100 * 20 * noise  # the slider really is determined


@pytest.mark.parametrize("zero", ["platform", "payload", "both"])
def test_combination_found_with_a_zero_input_value(regressor, zero):
    """Regression: with the dependent parameter's input value 0 (``platform = 0`` in the robot
    file) the coupling test could never fire and the payload got a confident wrong value."""
    normal, theta = _near_duplicate(regressor, 0.01)
    prior = theta.copy()
    for name in ("platform", "payload") if zero == "both" else (zero,):
        prior[PARAMETER_NAMES.index(name)] = 0.0
    est = estimate(normal, prior)
    assert set(est.unidentifiable) == {"platform", "payload"}
    (combo,) = est.combinations
    assert set(combo.names) == {"platform", "payload"} and len(combo.names) == 2
    assert abs(abs(combo.coefficients[1]) - 1.0) < 0.01
    true_value = sum(c * theta[PARAMETER_NAMES.index(n)]
                     for n, c in zip(combo.names, combo.coefficients, strict=True))
    assert abs(combo.value - true_value) < 4 * combo.std
