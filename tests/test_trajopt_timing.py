"""Time scaling of a fixed path (trajopt.timing): the affine force model, optimality (KKT,
envelope theorem, duality), the paper's profile as a bound, the 1 kHz output, and failures."""

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajopt as to
import ttrs_jax as tj
from trajopt.path_dynamics import frictionless
from trajopt.sampling import sample_paper_profile, sample_solution, sample_times, time_scaling_at
from ttrs_jax.io import InputError
from ttrs_jax.workspace import WorkspaceError

T = 3 * np.pi / 2
NODES = 40
HELIX = to.HelixPath()


@pytest.fixture(scope="module")
def robot():
    return tj.paper_robot()


@pytest.fixture(scope="module")
def peak_solution(robot):
    return to.minimize_peak(robot, HELIX, T, (1, 2, 3), nodes=NODES, method="ipopt")


def test_helix_path_is_the_papers_helix():
    t = jnp.linspace(0.0, T, 37)
    poses = jax.vmap(lambda tt: HELIX(tj.paper_lambda(tt) / (2 * jnp.pi)))(t)
    np.testing.assert_allclose(poses, jax.vmap(tj.paper_helix)(t), rtol=0, atol=1e-15)


def _waypoints(x_end=-0.05):
    """Five waypoints of a gentle motion with rotations (a spline path with shapes [5, 6])."""
    i = np.arange(5)
    return np.column_stack([np.linspace(0.1, x_end, 5), np.linspace(0.0, 0.08, 5),
                            0.5 + 0.02 * np.sin(i), 0.05 * np.cos(i), np.linspace(0, 0.1, 5),
                            np.zeros(5)])


@jax.jit
def _direct_forces(robot, path, s, a, b):
    """Inverse dynamics of the motion s, sdot = sqrt(b), sddot = a along path (rigid robot)."""
    rigid = frictionless(robot)

    def one(s1, a1, b1):
        pose, d1, d2 = to.path_derivatives(path, s1)
        return tj.inverse_dynamics(rigid, pose, d1 * jnp.sqrt(b1), d1 * a1 + d2 * b1)

    return jax.vmap(one)(s, a, b)


@pytest.mark.parametrize("kind", ["helix", "spline"])
def test_forces_are_affine_in_the_time_scaling(robot, kind):
    """Q(pose(s), pose' sdot, pose' a + pose'' b) == m a + c b + g for any a and b = sdot^2,
    checked at random (a, b) by direct inverse dynamics (m, c, g do not depend on a, b)."""
    rng = np.random.default_rng(0)
    n = 2 * NODES + 1  # the optimiser's batch size: one compilation for both
    s = jnp.asarray(rng.uniform(0, 1, n))
    a = jnp.asarray(rng.normal(0, 3, n))
    b = jnp.asarray(rng.uniform(0, 4, n))
    path = HELIX if kind == "helix" else to.spline_path(_waypoints())
    dyn = to.batched_path_dynamics(robot, path, s)
    expected = _direct_forces(robot, path, s, a, b)
    model = dyn.m * a[:, None] + dyn.c * b[:, None] + dyn.g
    np.testing.assert_allclose(model, expected, rtol=0, atol=1e-11 * np.abs(expected).max())
    assert bool(np.all(dyn.valid))


def test_spline_path_interpolates_and_is_c2():
    waypoints = _waypoints()
    path = to.spline_path(waypoints)
    derivs = jax.jit(jax.vmap(lambda s: to.path_derivatives(path, s)))
    knots = jnp.linspace(0, 1, 5)
    np.testing.assert_allclose(derivs(knots)[0], waypoints, atol=1e-14)
    _, d1_left, d2_left = derivs(knots[1:-1] - 1e-9)
    _, d1_right, d2_right = derivs(knots[1:-1] + 1e-9)
    np.testing.assert_allclose(d1_left, d1_right, atol=1e-7)
    np.testing.assert_allclose(d2_left, d2_right, atol=1e-6 * np.abs(d2_left).max())


def test_kkt_conditions_at_the_optimum(peak_solution):
    """Stationarity, primal feasibility, dual signs and complementarity (CasADi's convention
    L = f + lam_g' g + lam_x' x): for this convex problem they certify the global optimum."""
    sol = peak_solution
    nlp = sol.nlp.nlp
    x, p = nlp["x"], nlp["p"]
    grad_f = ca.Function("gf", [x, p], [ca.gradient(nlp["f"], x)])
    jac_g = ca.Function("jg", [x, p], [ca.jacobian(nlp["g"], x)])
    g_fun = ca.Function("g", [x, p], [nlp["g"]])
    gf = np.asarray(grad_f(sol.x, sol.p)).ravel()
    jg = np.asarray(ca.densify(jac_g(sol.x, sol.p)))
    g = np.asarray(g_fun(sol.x, sol.p)).ravel()
    stationarity = gf + jg.T @ sol.lam_g + sol.lam_x
    assert np.abs(stationarity).max() < 1e-7
    assert np.all(g <= sol.ubg + 1e-8) and np.all(g >= sol.lbg - 1e-8)
    assert np.all(sol.x <= sol.ubx + 1e-8) and np.all(sol.x >= sol.lbx - 1e-8)
    equality = sol.lbg == sol.ubg
    upper = ~equality & np.isfinite(sol.ubg)
    lower = ~equality & np.isfinite(sol.lbg)
    lam = sol.lam_g
    # Dual signs: lam > 0 only on an upper bound, lam < 0 only on a lower bound.
    assert np.all(lam[~equality & ~upper] <= 1e-9) and np.all(lam[~equality & ~lower] >= -1e-9)
    slack_up = np.where(upper, sol.ubg - g, 0.0)
    slack_lo = np.where(lower, g - sol.lbg, 0.0)
    comp = np.where(lam > 0, lam * slack_up, -lam * slack_lo)
    assert np.abs(comp[~equality]).max() < 1e-8
    # The duration constraint is active with a positive multiplier (more time, lower peak).
    assert sol.time_multiplier > 0
    assert sol.duration == pytest.approx(T, rel=1e-7)
    assert sol.status == "Solve_Succeeded" and sol.convex


def test_duration_multiplier_is_the_peak_sensitivity(robot, peak_solution):
    """Envelope theorem: dz*/dT = -lambda_T (finite difference of two more solves)."""
    h = 1e-3 * T
    hi = to.minimize_peak(robot, HELIX, T + h, (1, 2, 3), nodes=NODES, method="ipopt").peak
    lo = to.minimize_peak(robot, HELIX, T - h, (1, 2, 3), nodes=NODES, method="ipopt").peak
    assert (hi - lo) / (2 * h) == pytest.approx(-peak_solution.time_multiplier, rel=1e-3)


def test_minimum_time_at_the_optimal_peak_is_the_duration(robot, peak_solution):
    fastest = to.minimize_time(robot, HELIX, [peak_solution.peak] * 3, (1, 2, 3), nodes=NODES,
                               method="ipopt")
    assert fastest.duration == pytest.approx(T, rel=1e-6)
    assert fastest.peak == pytest.approx(peak_solution.peak, rel=1e-6)
    np.testing.assert_allclose(fastest.b, peak_solution.b, atol=1e-5 * peak_solution.b.max())


def test_beats_the_papers_profile_and_respects_its_peak_between_nodes(robot, peak_solution):
    base = sample_paper_profile(robot, HELIX, T)
    out = sample_solution(robot, HELIX, peak_solution)
    paper_peak = base.peak((1, 2, 3))
    assert peak_solution.peak < 0.9 * paper_peak  # about 15 % lower for the helix
    # Independent forces (inverse dynamics of the sampled motion) between the nodes exceed the
    # optimiser's peak only by the O(ds^2) curvature of m, c, g.
    assert out.peak((1, 2, 3)) - peak_solution.peak < 1e-3 * peak_solution.peak
    assert out.peak((1, 2, 3)) < paper_peak
    # Rest to rest, exactly T, sampled every millisecond.
    assert out.t[0] == 0 and out.t[-1] == T and np.allclose(np.diff(out.t)[:-1], 1e-3)
    assert out.s[0] == 0 and out.s[-1] == pytest.approx(1, abs=1e-12)
    np.testing.assert_allclose(out.pose_dots[[0, -1]], 0, atol=1e-9)
    np.testing.assert_allclose(out.poses[-1], HELIX(1.0), atol=1e-10)


def test_sampled_time_scaling_matches_its_nodes(peak_solution):
    """s(t) of the piecewise-constant sddot passes the nodes with sdot = sqrt(b)."""
    sol = peak_solution
    e = np.sqrt(sol.b)
    t_nodes = np.concatenate([[0], np.cumsum(2 * np.diff(sol.s) / (e[:-1] + e[1:]))])
    s, sdot, _ = time_scaling_at(sol, t_nodes[1:-1] + 1e-12)
    np.testing.assert_allclose(s, sol.s[1:-1], atol=1e-10)
    np.testing.assert_allclose(sdot, e[1:-1], atol=1e-9)


def test_limited_memory_hessian_finds_the_same_optimum(robot, peak_solution):
    lbfgs = to.minimize_peak(robot, HELIX, T, (1, 2, 3), nodes=NODES, hessian="limited-memory",
                             method="ipopt")
    assert lbfgs.peak == pytest.approx(peak_solution.peak, rel=1e-6)


def test_weights_scale_the_peak(robot):
    both = to.minimize_peak(robot, HELIX, T, (4, 5, 6), weights=[2.0, 2.0, 2.0], nodes=NODES)
    plain = to.minimize_peak(robot, HELIX, T, (4, 5, 6), nodes=NODES)
    assert both.peak == pytest.approx(plain.peak / 2, rel=1e-6)
    assert plain.duration == pytest.approx(T, rel=1e-7)


def test_infeasible_limits_raise(robot):
    with pytest.raises(to.TimingError, match="admit no motion"):
        to.minimize_time(robot, HELIX, [2.0, 2.0, 2.0], (1, 2, 3), nodes=NODES)


def test_too_short_duration_raises_with_the_minimum_duration(robot):
    with pytest.raises(to.TimingError, match=r"too short.*at least 5\.\d+ s"):
        to.minimize_peak(robot, HELIX, 2.0, (1, 2, 3), force_limits=[5, 5, 5], nodes=NODES)
    ok = to.minimize_peak(robot, HELIX, 6.0, (1, 2, 3), force_limits=[5, 5, 5], nodes=NODES)
    assert ok.peak <= 5 + 1e-8


def test_not_converging_raises(robot):
    with pytest.raises(to.TimingError, match="Maximum_Iterations_Exceeded"):
        to.minimize_peak(robot, HELIX, T, (1, 2, 3), nodes=NODES, max_iter=2, method="ipopt")


def test_bad_arguments_raise(robot):
    with pytest.raises(ValueError, match="duration"):
        to.minimize_peak(robot, HELIX, -1.0)
    with pytest.raises(ValueError, match="actuators"):
        to.minimize_peak(robot, HELIX, T, (0, 7))
    with pytest.raises(ValueError, match="weights"):
        to.minimize_peak(robot, HELIX, T, (1, 2), weights=[1.0])


def test_path_out_of_the_workspace_raises(robot):
    with pytest.raises(WorkspaceError, match="s = .* out of reach"):
        to.minimize_peak(robot, to.spline_path(_waypoints(x_end=0.6)), T, nodes=NODES)


def test_friction_is_included_and_checked_on_the_output(robot):
    rough = robot.replace(coulomb_friction=[0.3] * 6, viscous_friction=[2.0] * 6)
    sol = to.minimize_peak(rough, HELIX, T, (1, 2, 3), nodes=NODES)
    assert not sol.convex
    out = sample_solution(rough, HELIX, sol)
    assert abs(out.peak((1, 2, 3)) - sol.peak) < 2e-3 * sol.peak
    base = sample_paper_profile(rough, HELIX, T)
    assert sol.peak < base.peak((1, 2, 3))


def test_minimum_time_peak_includes_friction(robot):
    """With friction the reported peak of a minimum-time solution is the force the limits see
    at the constraint points (it used to be the frictionless force, above the limit): the limit
    is active at the optimum, and the 1 kHz output agrees with it."""
    rough = robot.replace(coulomb_friction=[0.5] * 6, viscous_friction=[1.0] * 6)
    sol = to.minimize_time(rough, HELIX, [8.0, 8.0, 8.0], (1, 2, 3), nodes=NODES)
    assert not sol.convex
    assert sol.peak == pytest.approx(8.0, rel=1e-6)
    out = sample_solution(rough, HELIX, sol)
    assert abs(out.peak((1, 2, 3)) - sol.peak) < 2e-3 * sol.peak


@pytest.mark.parametrize("duration, rate", [(-1.0, 1000.0), (np.inf, 1000.0), (1.0, np.nan),
                                            (1.0, 0.0), (1e9, 1000.0)])
def test_sample_times_rejects_bad_arguments(duration, rate):
    with pytest.raises(InputError, match="duration|rate"):
        sample_times(duration, rate)


def test_sample_times_end_exactly_at_the_duration():
    t = sample_times(1.0025, 1000.0)
    assert t[-1] == 1.0025 and t[-2] == 1.002 and t.size == 1004
    t = sample_times(2.0, 1000.0)
    assert t[-1] == 2.0 and t.size == 2001


@pytest.mark.parametrize("method", ["ipopt", "reachability"])
def test_float32_robot_gives_the_same_optimum(robot, method):
    double = to.minimize_peak(robot, HELIX, T, (1, 2, 3), nodes=NODES, method=method)
    single = to.minimize_peak(robot.astype(jnp.float32), HELIX, T, (1, 2, 3), nodes=NODES,
                              method=method)
    assert single.peak == pytest.approx(double.peak, rel=1e-4)


def test_duration_is_met_when_more_time_does_not_lower_the_peak(robot):
    """Vertical actuators over a long time: the static load sets the peak, the duration
    constraint goes slack, and the second (equality) solve still makes the motion last T."""
    slow = to.minimize_peak(robot, HELIX, 200.0, (4, 5, 6), nodes=NODES)
    assert slow.duration == pytest.approx(200.0, rel=1e-9)
    static = np.abs(to.batched_path_dynamics(robot, HELIX, jnp.linspace(0, 1, 2 * NODES + 1)).g)
    assert slow.peak == pytest.approx(static[:, 3:].max(), rel=1e-3)
