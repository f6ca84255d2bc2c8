"""Reachability-analysis time scaling (trajopt.reachability): feasibility by direct inverse
dynamics, optimality against the convex IPOPT solution and TOPP-RA, batch == loop of singles,
the dual minimum peak, friction, velocity limits, gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trajopt as to
import ttrs_jax as tj
from trajopt import reachability as reach
from trajopt.batch_timing import fast_path_dynamics
from trajopt.path_dynamics import frictionless, path_dynamics
from trajopt.sampling import sample_solution, solve_within_limits
from ttrs_jax.errors import InputError

HELIX = to.HelixPath()
LIMITS = [8.0, 8.0, 8.0]


@pytest.fixture(scope="module")
def robot():
    return tj.paper_robot()


def _waypoints(seed, n=5):
    """Random waypoints of a motion with rotations inside the paper robot's workspace."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n),
                            0.5 + rng.uniform(-0.05, 0.05, n), rng.uniform(-0.1, 0.1, n),
                            rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)])


def _paths():
    return [("helix", HELIX)] + [(f"spline {i}", to.spline_path(_waypoints(i))) for i in range(2)]


@jax.jit
def _direct_check_forces(robot, path, b, a):
    """Inverse dynamics (not the m, c, g model) of the profile at every interval's 3 checks:
    s = s_k + theta ds / 2, sdot^2 = b_k + theta ds a_k, sddot = a_k. [N, 3, 6]."""
    rigid = frictionless(robot)
    n = a.shape[0]
    theta = jnp.arange(3.0)
    s = (jnp.arange(n)[:, None] + theta / 2) / n
    bb = b[:-1, None] + theta * a[:, None] / n

    def one(s1, b1, a1):
        pose, d1, d2 = to.path_derivatives(path, s1)
        return tj.inverse_dynamics(rigid, pose, d1 * jnp.sqrt(jnp.maximum(b1, 0.0)), d1 * a1 + d2 * b1)

    return jax.vmap(jax.vmap(one))(s, bb, jnp.broadcast_to(a[:, None], bb.shape))


@pytest.mark.parametrize("name, path", _paths()[:2])
def test_minimum_time_meets_the_limits_with_one_active(robot, name, path):
    """Brute force: the forces of the output profile, recomputed by inverse dynamics at every
    check, are within the limits, and the largest is at the limit (else it could go faster)."""
    sol = to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=60)
    q = np.asarray(_direct_check_forces(robot, path, jnp.asarray(sol.b), jnp.asarray(sol.a)))
    ratio = np.abs(q[..., :3]) / np.asarray(LIMITS)
    assert ratio.max() <= 1 + 1e-9
    assert ratio.max() > 1 - 1e-9
    assert sol.b[0] == 0 and sol.b[-1] == 0 and np.all(sol.b[1:-1] > 0)
    np.testing.assert_allclose(np.diff(sol.b), 2 * sol.a / 60, atol=1e-12)
    assert sol.method == "reachability" and sol.peak == pytest.approx(8.0, rel=1e-9)


SLOW_SPLINES = [pytest.param(*p, marks=pytest.mark.slow) for p in _paths()[1:]]


@pytest.mark.parametrize("name, path", _paths()[:1] + SLOW_SPLINES)
def test_minimum_time_matches_ipopt(robot, name, path):
    """Same discretisation, same constraints: the greedy profile is TOPP-RA's, optimal where the
    stage polygons are lattices; near zero-inertia points (|c| > |m| / 2 ds) it is not, by
    O(ds^3) relative (measured 2e-7 .. 7e-6 at N = 200; benchmarks/results.md)."""
    fast = to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=200)
    ref = to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=200, method="ipopt")
    assert fast.duration >= ref.duration * (1 - 1e-9)  # IPOPT's is the global optimum
    assert fast.duration == pytest.approx(ref.duration, rel=2e-5)


def test_exact_polish_reaches_the_convex_optimum(robot):
    """At N = 30 the greedy profile is 1e-3 slower than the convex optimum (zero-inertia
    points); the barrier polish (the default below EXACT_BELOW) closes the gap to IPOPT's
    tolerance, keeps every check within the limits, and makes the dual minimum peak exact too."""
    path = to.spline_path(_waypoints(0))
    ref = to.minimize_time(robot, path, LIMITS, nodes=30, method="ipopt")
    greedy = to.minimize_time(robot, path, LIMITS, nodes=30, exact=False)
    polished = to.minimize_time(robot, path, LIMITS, nodes=30)
    assert greedy.duration > ref.duration * (1 + 1e-4)
    assert polished.duration == pytest.approx(ref.duration, rel=1e-8)
    q = np.asarray(_direct_check_forces(robot, path, jnp.asarray(polished.b), jnp.asarray(polished.a)))
    assert np.abs(q[..., :3]).max() <= 8.0 * (1 + 1e-9)
    duration = 1.2 * ref.duration
    peak = to.minimize_peak(robot, path, duration, nodes=30)
    peak_ref = to.minimize_peak(robot, path, duration, nodes=30, method="ipopt")
    assert peak.peak == pytest.approx(peak_ref.peak, rel=1e-7)


@pytest.mark.parametrize("name, path", _paths()[:1] + SLOW_SPLINES[1:])
def test_minimum_peak_matches_ipopt(robot, name, path):
    """The dual (bisection on z of minimum time) against the convex minimum-peak NLP."""
    duration = 1.2 * to.minimize_time(robot, path, LIMITS, (1, 2, 3), nodes=200).duration
    fast = to.minimize_peak(robot, path, duration, (1, 2, 3), nodes=200)
    ref = to.minimize_peak(robot, path, duration, (1, 2, 3), nodes=200, method="ipopt")
    assert fast.peak == pytest.approx(ref.peak, rel=1e-4)
    assert fast.iterations <= 6  # minimum-time solves of the secant search
    assert fast.duration == pytest.approx(duration, rel=1e-9)
    assert fast.time_multiplier == pytest.approx(ref.time_multiplier, rel=1e-2)
    # the 1 kHz motion lasts exactly T and stays within O(ds^2) of the peak
    out = sample_solution(robot, path, fast)
    assert out.t[-1] == duration
    assert out.peak((1, 2, 3)) < fast.peak * (1 + 1e-3)


def test_minimum_peak_without_gravity_is_the_scaled_minimum_time(robot):
    """Without gravity the forces scale with b, so the peak at duration T is exactly
    Q_max (T_min / T)^2 for the minimum time T_min at Q_max: the secant search needs three solves."""
    weightless = robot.replace(gravity=0.0)
    fastest = to.minimize_time(weightless, HELIX, LIMITS, nodes=80)
    for stretch in (1.1, 2.5):
        sol = to.minimize_peak(weightless, HELIX, stretch * fastest.duration, nodes=80)
        assert sol.peak == pytest.approx(8.0 / stretch**2, rel=1e-9)
        np.testing.assert_allclose(sol.b, fastest.b / stretch**2, rtol=1e-7, atol=1e-12)
        assert sol.iterations <= 3


@pytest.mark.slow
def test_minimum_peak_search_vmaps_over_durations_and_limits(robot):
    m, c, g, _ = (jnp.asarray(v[:, :3]) for v in to.path_coefficients(robot, HELIX, 40))
    durations = jnp.asarray([3.0, 4.0, 2.0])
    q_max = jnp.asarray([[np.inf] * 3, [8.0] * 3, [6.0] * 3])  # the last: 2 s is too short
    batch = jax.jit(jax.vmap(reach.minimum_peak_scaling, (None, None, None, None, 0, 0, None)))
    out = batch(m, c, g, jnp.ones(3), q_max, durations, 10.0)
    one = jax.jit(reach.minimum_peak_scaling)
    for i in range(2):
        single = one(m, c, g, jnp.ones(3), q_max[i], durations[i], 10.0)
        assert float(out.peak[i]) == pytest.approx(float(single.peak), rel=1e-12)
        assert bool(out.feasible[i]) and bool(out.converged[i])
    assert not bool(out.feasible[2]) and float(out.duration_at_limits[2]) > 2.0
    assert np.all(np.isfinite(np.asarray(out.b)))


def test_same_rows_give_toppras_profile(robot):
    """TOPP-RA 0.6 (seidel) fed the same stage rows returns the same profile."""
    n = 100
    m, c, g, _ = to.path_coefficients(robot, HELIX, n)
    m, c, g = m[:, :3], c[:, :3], g[:, :3]
    lim = np.asarray(LIMITS)
    ours = jax.jit(reach.time_optimal_scaling)(*(jnp.asarray(v) for v in (m, c, g)), -lim, lim)
    algo = reach.toppra_instance(m, c, g, -lim, lim)  # toppra: in the test extra
    _, sd, _ = algo.compute_parameterization(0, 0)  # (sddot [N], sdot [N + 1], extra)
    np.testing.assert_allclose(np.asarray(ours.b), sd**2, rtol=1e-6, atol=1e-9)


def test_batch_equals_a_loop_of_single_paths(robot):
    waypoints = [_waypoints(i) for i in range(3)]
    paths = [to.spline_path(w) for w in waypoints]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *paths)
    limits = np.array([[8.0, 8.0, 8.0], [6.0, 7.0, 8.0], [0.5, 0.5, 0.5]])
    out = to.batch_minimize_time(robot, stacked, limits, nodes=40)
    for i, path in enumerate(paths[:2]):  # coefficients by the closed-form model in the batch
        single = to.minimize_time(robot, path, limits[i], nodes=40)
        assert out.duration[i] == pytest.approx(single.duration, rel=1e-11)
        np.testing.assert_allclose(out.b[i], single.b, rtol=1e-10, atol=1e-13)
        assert out.peak[i] == pytest.approx(single.peak, rel=1e-11)
    assert out.feasible.tolist() == [True, True, False] and out.valid.all()
    assert out.duration[2] == np.inf and out.failed_stage[2] >= 0
    assert out.reasons()[:2] == ["ok", "ok"] and "controllable set is empty" in out.reasons()[2]
    with pytest.raises(to.TimingError, match=f"empty at node {out.failed_stage[2]} "):
        to.minimize_time(robot, paths[2], limits[2], nodes=40)


@pytest.mark.slow
def test_batch_minimum_peak_equals_single_paths(robot):
    """batch_minimize_peak (closed-form coefficients, per-path durations and limits) against
    minimize_peak path by path; a duration too short for its limits is reported, not raised."""
    paths = [to.spline_path(_waypoints(i)) for i in range(3)]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *paths)
    durations = np.array([3.0, 4.0, 0.5])
    limits = np.array([[np.inf] * 3, [8.0] * 3, [8.0] * 3])
    out = to.batch_minimize_peak(robot, stacked, durations, force_limits=limits, nodes=40)
    for i in range(2):
        single = to.minimize_peak(robot, paths[i], durations[i], nodes=40,
                                  force_limits=None if i == 0 else limits[i])
        assert out.peak[i] == pytest.approx(single.peak, rel=1e-10)
        assert out.duration[i] == pytest.approx(durations[i], rel=1e-12)
        np.testing.assert_allclose(out.b[i], single.b, rtol=1e-8, atol=1e-12)
    assert out.feasible.tolist() == [True, True, False] and out.valid.all()
    assert out.reasons()[:2] == ["ok", "ok"] and "too short" in out.reasons()[2]
    with pytest.raises(to.TimingError, match="too short"):
        to.minimize_peak(robot, paths[2], durations[2], force_limits=limits[2], nodes=40)


@pytest.mark.parametrize("name, path", _paths()[:2])
def test_closed_form_path_dynamics_equal_the_reference(robot, name, path):
    s = jnp.linspace(0.0, 1.0, 81)
    fast = jax.jit(fast_path_dynamics)(robot, path, s)
    ref = to.batched_path_dynamics(robot, path, s)
    for field in ("m", "c", "g", "joint_rates"):
        expected = np.asarray(getattr(ref, field))
        np.testing.assert_allclose(getattr(fast, field), expected, rtol=0,
                                   atol=1e-12 * np.abs(expected).max())
    assert np.array_equal(fast.valid, ref.valid)


def test_batch_reports_a_path_out_of_the_workspace(robot):
    good, bad = _waypoints(0), _waypoints(0)
    bad[2, 0] = 0.6
    paths = [to.spline_path(w) for w in (good, bad)]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *paths)
    out = to.batch_minimize_time(robot, stacked, LIMITS, nodes=40)
    assert out.valid.tolist() == [True, False] and out.feasible.tolist() == [True, False]
    assert "workspace" in out.reasons()[1] and np.isfinite(out.b).all()


@pytest.mark.slow
def test_minimum_time_falls_with_the_limits_and_stays_in_the_controllable_sets(robot):
    m, c, g, _ = (jnp.asarray(v[:, :3]) for v in to.path_coefficients(robot, HELIX, 50))
    scales = jnp.asarray([0.8, 1.0, 1.5, 3.0])
    lim = jnp.asarray(LIMITS)
    out = jax.vmap(lambda k: reach.time_optimal_scaling(m, c, g, -k * lim, k * lim))(scales)
    assert bool(out.feasible.all())
    assert np.all(np.diff(np.asarray(out.duration)) < 0)
    sets = np.asarray(out.controllable)
    assert np.all(np.asarray(out.b) <= sets[..., 1] + 1e-12)
    assert np.all(np.asarray(out.b) >= sets[..., 0] - 1e-12)


def test_velocity_limits_and_end_speeds(robot):
    coef = to.path_coefficients(robot, HELIX, 60)
    free = to.minimize_time(robot, HELIX, LIMITS, nodes=60)
    rates = coef[3][::2]  # dq_j/ds at the nodes
    fastest = np.max(np.abs(rates) * np.sqrt(free.b)[:, None])
    v_max = 0.6 * fastest
    slow = to.minimize_time(robot, HELIX, LIMITS, nodes=60, velocity_limits=v_max)
    qdot = np.abs(rates) * np.sqrt(slow.b)[:, None]
    assert qdot.max() <= v_max * (1 + 1e-9) and qdot.max() > v_max * (1 - 1e-6)
    assert slow.duration > free.duration
    moving = to.minimize_time(robot, HELIX, LIMITS, nodes=60, path_speeds=(0.2, 0.1))
    assert moving.b[0] == pytest.approx(0.04, rel=1e-12)
    assert moving.b[-1] == pytest.approx(0.01, rel=1e-12)
    assert moving.duration < free.duration
    with pytest.raises(InputError, match="reachability"):
        to.minimize_time(robot, HELIX, LIMITS, nodes=60, velocity_limits=1.0, method="ipopt")


@pytest.mark.slow
def test_friction_matches_the_ipopt_local_solution(robot):
    """Friction by iteration on the speed profile; IPOPT's local optimum of the non-convex NLP is
    up to 0.15 % faster at N = 200 (the greedy pass is not optimal where friction's switching
    makes stages non-lattice); both meet the limits with the friction of their own speeds."""
    rough = robot.replace(coulomb_friction=[0.5] * 6, viscous_friction=[1.0] * 6)
    fast = to.minimize_time(rough, HELIX, LIMITS, nodes=200)
    ref = to.minimize_time(rough, HELIX, LIMITS, nodes=200, method="ipopt")
    assert not fast.convex and fast.iterations > 1
    assert fast.duration == pytest.approx(ref.duration, rel=2e-3)
    assert fast.peak == pytest.approx(8.0, rel=1e-9)
    out = sample_solution(rough, HELIX, fast)
    assert out.peak((1, 2, 3)) < 8.0 * (1 + 2e-3)


def test_strong_friction_converges_and_stays_near_ipopt():
    """Coulomb 1.5-3 N and viscous 3-6 N s/m (identification's test robot): b's fixed point can
    keep a 1e-8 two-cycle at a near-degenerate stage while the friction no longer changes; the
    iteration stops on the friction's own consistency (it ran into its iteration cap, and the
    minimum peak, with a frictionless first guess of the peak, found no feasible candidate)."""
    from identification import true_test_robot

    rough = true_test_robot()
    for limit in (10.0, 12.0):
        fast = to.minimize_time(rough, HELIX, [limit] * 3, nodes=200)
        ref = to.minimize_time(rough, HELIX, [limit] * 3, nodes=200, method="ipopt")
        assert fast.iterations < 20 and fast.peak <= limit * (1 + 1e-6)
        assert ref.duration <= fast.duration <= ref.duration * 1.01
        out = sample_solution(rough, HELIX, fast)
        assert out.peak((1, 2, 3)) < limit * (1 + 1e-3)
    peak = to.minimize_peak(rough, HELIX, float(tj.HELIX_DURATION), nodes=200)
    ref = to.minimize_peak(rough, HELIX, float(tj.HELIX_DURATION), nodes=200, method="ipopt")
    assert ref.peak <= peak.peak <= ref.peak * 1.02
    assert sample_solution(rough, HELIX, peak).peak((1, 2, 3)) == pytest.approx(peak.peak, rel=1e-3)
    paths = [to.spline_path(_waypoints(i)) for i in range(2)]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *paths)
    batch = to.batch_minimize_time(rough, stacked, [[12.0] * 3, [0.3] * 3], nodes=200)
    assert batch.feasible.tolist() == [True, False] and batch.reasons()[0] == "ok"
    assert "controllable set is empty" in batch.reasons()[1]  # not the friction iteration's
    single = to.minimize_time(rough, paths[0], [12.0] * 3, nodes=200)
    assert batch.duration[0] == pytest.approx(single.duration, rel=1e-9)


def _coefficients(robot, path, nodes=40):
    s = jnp.linspace(0.0, 1.0, 2 * nodes + 1)
    dyn = jax.vmap(path_dynamics, (None, None, 0))(robot, path, s)
    return dyn.m[:, :3], dyn.c[:, :3], dyn.g[:, :3]


_coefficients_jit = jax.jit(_coefficients)
_coefficients_jvp = jax.jit(lambda robot, path, d_robot, d_path: jax.jvp(
    _coefficients, (robot, path), (d_robot, d_path))[1])


def _duration(mcg):
    lim = jnp.asarray(LIMITS)
    return reach.time_optimal_scaling(*mcg, -lim, lim).duration


@pytest.mark.slow
def test_gradients_match_finite_differences(robot):
    """d(minimum time) / d(robot mass, path radius): reverse mode through both scans to the
    coefficients m, c, g, chained with their forward-mode derivatives, against central finite
    differences of the whole computation."""
    mcg = _coefficients_jit(robot, HELIX)
    grad_mcg = jax.jit(jax.grad(_duration))(mcg)
    duration = jax.jit(_duration)
    zero_robot = jax.tree_util.tree_map(jnp.zeros_like, robot)
    zero_path = jax.tree_util.tree_map(jnp.zeros_like, HELIX)
    cases = (("payload_mass", zero_robot.replace(payload_mass=1.0), zero_path),
             ("radius", zero_robot, to.HelixPath(radius=1.0, height=0.0, rise=0.0, turns=0.0)))
    for name, d_robot, d_path in cases:
        tangent = _coefficients_jvp(robot, HELIX, d_robot, d_path)
        derivative = sum(float(jnp.vdot(gr, t)) for gr, t in zip(grad_mcg, tangent, strict=True))
        h = 1e-5

        def at(x, name=name):
            if name == "radius":
                return float(duration(_coefficients_jit(robot, to.HelixPath(radius=x))))
            return float(duration(_coefficients_jit(robot.replace(payload_mass=x), HELIX)))

        value = float(getattr(robot if name == "payload_mass" else HELIX, name))
        fd = (at(value + h * value) - at(value - h * value)) / (2 * h * value)
        assert np.isfinite(derivative) and derivative == pytest.approx(fd, rel=1e-5)
        assert abs(derivative) > 1e-3  # a real sensitivity, not a zero gradient


@pytest.mark.slow
def test_minimum_peak_gradient_matches_finite_differences(robot):
    """d(optimal peak) / d(payload mass, duration) by the implicit Newton step of
    differentiable_minimum_peak, against central differences of the search itself."""
    mcg = _coefficients_jit(robot, HELIX)
    peak = jax.jit(lambda mcg, t: reach.differentiable_minimum_peak(*mcg, jnp.ones(3), t))
    grad = jax.jit(jax.grad(lambda mcg, t: reach.differentiable_minimum_peak(*mcg, jnp.ones(3), t),
                            argnums=(0, 1)))
    duration = 3.0
    value = float(peak(mcg, duration))
    search = jax.jit(reach.minimum_peak_scaling)
    assert value == pytest.approx(float(search(*mcg, jnp.ones(3), jnp.full(3, jnp.inf),
                                               duration).peak), rel=1e-8)
    g_mcg, g_t = grad(mcg, duration)
    h = 1e-4
    fd_t = (float(peak(mcg, duration + h)) - float(peak(mcg, duration - h))) / (2 * h)
    assert float(g_t) == pytest.approx(fd_t, rel=1e-4) and float(g_t) < 0
    zero_path = jax.tree_util.tree_map(jnp.zeros_like, HELIX)
    d_robot = jax.tree_util.tree_map(jnp.zeros_like, robot).replace(payload_mass=1.0)
    tangent = _coefficients_jvp(robot, HELIX, d_robot, zero_path)
    derivative = sum(float(jnp.vdot(gr, t)) for gr, t in zip(g_mcg, tangent, strict=True))
    mass = float(robot.payload_mass)

    def at(x):
        return float(peak(_coefficients_jit(robot.replace(payload_mass=x), HELIX), duration))

    fd = (at(mass * (1 + 1e-5)) - at(mass * (1 - 1e-5))) / (2e-5 * mass)
    assert derivative == pytest.approx(fd, rel=1e-4) and abs(derivative) > 1e-3


def test_no_nan_in_gradients_when_infeasible_or_unlimited(robot):
    m, c, g, _ = (jnp.asarray(v[:, :3]) for v in to.path_coefficients(robot, HELIX, 20))

    def total(k):
        out = reach.time_optimal_scaling(m, c, g, -k, k)
        return out.b.sum() + jnp.where(out.feasible, out.duration, 0.0)

    grad = jax.jit(jax.grad(total))
    for k in (jnp.full(3, 0.01), jnp.full(3, 8.0), jnp.full(3, 1e9)):
        assert np.all(np.isfinite(np.asarray(grad(k))))


@pytest.fixture
def cli(monkeypatch):
    """ttrs_jax.cli with the optimize plugin registered (no installed entry point needed)."""
    import ttrs_jax.cli as cli
    from trajopt.cli import register

    class EntryPoint:
        name = "optimize"

        @staticmethod
        def load():
            return register

    monkeypatch.setattr(cli, "entry_points", lambda group: [EntryPoint()])
    return cli


def test_cli_time_scales_many_paths(cli, tmp_path, capsys):
    """``ttrs optimize timing --paths``: one row per path, the infeasible one with its reason, and
    the 1 kHz trajectory of each feasible path, whose duration is the row's."""
    from ttrs_jax.io import read_csv_columns

    waypoints = np.stack([_waypoints(i) for i in range(3)])
    waypoints[1, 2, 0] = 0.6  # out of reach
    npz, out, folder = tmp_path / "paths.npz", tmp_path / "rows.csv", tmp_path / "traj"
    np.savez(npz, waypoints=waypoints)
    assert cli.main(["optimize", "timing", "--paths", str(npz), "--max-force", "8,8,8", "--nodes",
                     "40", "--out", str(out), "--out-dir", str(folder)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "path,duration,feasible,reason" and len(lines) == 4
    assert lines[2].startswith("1,,0,") and "workspace" in lines[2]
    # as for one path, the limits are lowered until the 1 kHz forces between the nodes meet them
    robot, path = tj.paper_robot(), to.spline_path(waypoints[2])
    single, _, used = solve_within_limits(
        lambda lim: to.minimize_time(robot, path, lim, nodes=40), robot, path, (1, 2, 3), LIMITS)
    assert np.any(used < 8.0)  # at N = 40 the excess between nodes is real
    assert float(lines[3].split(",")[1]) == pytest.approx(single.duration, rel=1e-9)
    traj = read_csv_columns(folder / "path_00002.csv", ["t", "Q1", "Q2", "Q3"])
    assert traj["t"][-1] == pytest.approx(single.duration, rel=1e-9)
    assert max(np.abs(traj[f"Q{j}"]).max() for j in (1, 2, 3)) <= 8.0
    assert sorted(p.name for p in folder.iterdir()) == ["path_00000.csv", "path_00002.csv"]
    assert cli.main(["optimize", "timing", "--paths", str(tmp_path / "none.npz"), "--max-force",
                     "8", "--out", str(out)]) == 1
    assert "none.npz" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_minimum_peak_of_many_paths(cli, tmp_path):
    """``ttrs optimize timing --paths --duration``: batched, the same peak as one path at a time."""
    waypoints = np.stack([_waypoints(i) for i in range(3)])
    waypoints[1, 2, 0] = 0.6  # out of reach
    npz, out = tmp_path / "paths.npz", tmp_path / "rows.csv"
    np.savez(npz, waypoints=waypoints)
    assert cli.main(["optimize", "timing", "--paths", str(npz), "--duration", "3", "--nodes", "40",
                     "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "path,peak,feasible,reason" and lines[2].startswith("1,,0,")
    single = to.minimize_peak(tj.paper_robot(), to.spline_path(waypoints[2]), 3.0, nodes=40)
    assert float(lines[3].split(",")[1]) == pytest.approx(single.peak, rel=1e-9)


def test_minimum_peak_profiles_respect_the_speed_cap(robot):
    """Every profile the peak search may return (each solved z, scaled to the duration, also
    those sped up from below the root) stays under a binding speed cap."""
    m, c, g, _ = (jnp.asarray(v[:, :3]) for v in to.path_coefficients(robot, HELIX, 60))
    free = reach.time_optimal_scaling(m, c, g, -jnp.asarray(LIMITS), jnp.asarray(LIMITS))
    duration = 1.3 * float(free.duration)
    search = jax.jit(reach.minimum_peak_scaling)  # max_rounds traced: one compilation
    args = (m, c, g, jnp.ones(3), jnp.full(3, jnp.inf), duration, None)
    loose = search(*args, jnp.full(m.shape[0], reach.B_CAP), max_rounds=60)
    cap = jnp.full(m.shape[0], 0.8 * float(loose.b.max()))  # binds: the free profile is faster
    for rounds in (1, 2, 60):
        out = search(*args, cap, max_rounds=rounds)
        points = np.append(np.stack([out.b[:-1], out.b[:-1] + out.a / 60], axis=1), out.b[-1])
        assert bool(out.feasible) and points.max() <= float(cap[0]) * (1 + 1e-9)
        assert float(reach.duration_of(out.b, 1 / 60)) == pytest.approx(duration, rel=1e-12)
    assert bool(out.converged) and float(out.peak) > float(loose.peak) * (1 + 1e-3)
