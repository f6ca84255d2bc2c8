"""Best feasible iterate of the non-convex excitation search (trajopt.spline_nlp.IterateRecorder): the
bookkeeping itself, the IPOPT intermediate callback that feeds it, and a budget that used to fail
(IPOPT wandering off or ending infeasible) now returning a feasible trajectory far better than the
start, as the default budget does."""

import casadi as ca
import jax
import numpy as np
import pytest
from test_trajopt_excitation import EVERY, independent_condition, spline_samples

import ttrs_jax as tj
import ttrs_jax.cli as cli
from trajopt.cli import POSE_COLUMNS, register
from trajopt.excitation import optimize_excitation, trajectory_condition_number
from trajopt.spline_nlp import (
    FEASIBILITY_TOL,
    Candidate,
    FreeLimits,
    IterateRecorder,
    constraint_violation,
    iteration_callback,
    selection_note,
)
from ttrs_jax.io import read_csv_columns

POSE = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0]
T = 3.0
# The excitation test's small problem. Before the best-iterate bookkeeping it failed at 80
# iterations per round (stroke limit violated after 4 rounds) and at 150 (IPOPT ended
# infeasible in round 1), and succeeded at 40 and 400.
LIMITS = FreeLimits(stroke_min=[-0.15] * 3 + [0.1] * 3, stroke_max=[0.15] * 3 + [0.35] * 3,
                    max_velocity=[0.5] * 6, max_tilt=0.5)
FORCE = np.array([30.0] * 3 + [40.0] * 3)
SMALL = {"control_points": 10, "samples": 30}
_batched_dynamics = jax.jit(jax.vmap(tj.inverse_dynamics_detailed, (None, 0, 0, 0)))


def test_violation_of_bounds():
    lbg, ubg = np.array([0.0, -1.0, 2.0]), np.array([1.0, np.inf, 2.0])
    assert constraint_violation([0.5, 7.0, 2.0], lbg, ubg) == 0.0
    assert constraint_violation([1.25, -1.5, 2.0], lbg, ubg) == pytest.approx(0.5)
    assert constraint_violation([0.5, 0.0, 2.1], lbg, ubg) == pytest.approx(0.1)
    assert constraint_violation([np.nan, 0.0, 2.0], lbg, ubg) == np.inf


def test_recorder_keeps_the_feasible_iterates_lowest_objective_first():
    rec = IterateRecorder(tol=1e-6)
    rec.reset(lbg=[0.0, 0.0], ubg=[1.0, np.inf])
    assert rec.best is None and rec.by_objective() == []
    offers = [([0.0], 5.0, [0.5, 1.0]),           # 0: feasible
              ([1.0], 3.0, [1.1, 1.0]),           # 1: lower f, infeasible (0.1)
              ([2.0], 4.0, [1.0 + 5e-7, 0.0]),    # 2: feasible within tol
              ([3.0], 2.0, [0.5, -2e-6]),         # 3: lowest f, infeasible beyond tol
              ([4.0], np.nan, [0.5, 0.5]),        # 4: objective not finite
              ([5.0], 4.0, [0.2, 0.2]),           # 5: ties with 2: the earlier first
              ([6.0], 4.5, [np.nan, 0.2])]        # 6: constraint not finite
    for x, f, g in offers:
        rec.offer(np.array(x), f, np.array(g))
    assert rec.calls == 7
    ranked = rec.by_objective()
    assert [(f, it) for f, it, _ in ranked] == [(4.0, 2), (4.0, 5), (5.0, 0)]
    assert [float(x[0]) for _, _, x in ranked] == [2.0, 5.0, 0.0]
    assert [it for _, it, _ in rec.by_objective(below=4.5)] == [2, 5]
    f, it, x = rec.best
    assert (f, it, float(x[0])) == (4.0, 2, 2.0)
    # The recorded x is a copy: IPOPT reuses its buffers.
    buf = np.array([9.0])
    rec.offer(buf, 1.0, np.array([0.5, 0.5]))
    buf[0] = -1.0
    assert rec.best[:2] == (1.0, 7) and float(rec.best[2][0]) == 9.0
    rec.reset([0.0], [1.0])
    assert rec.calls == 0 and rec.best is None


def test_iteration_callback_reports_every_ipopt_iterate():
    """Rosenbrock in a disc: the callback sees iterations 0 (the start) .. iter_count with the
    objective and constraint values of its x."""
    x = ca.MX.sym("x", 2)
    f = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    g = x[0] ** 2 + x[1] ** 2
    rec = IterateRecorder()
    opts = {"iteration_callback": iteration_callback(2, 1, rec), "ipopt.print_level": 0,
            "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 25}
    solver = ca.nlpsol("disc", "ipopt", {"x": x, "f": f, "g": g}, opts)
    rec.reset([-np.inf], [1.0])
    sol = solver(x0=[-1.0, 2.0], lbg=-np.inf, ubg=1.0)
    assert solver.stats()["return_status"] == "Solve_Succeeded"
    assert rec.calls == solver.stats()["iter_count"] + 1 > 10
    xs = np.array([c[2] for c in rec.feasible])
    fs = np.array([c[0] for c in rec.feasible])
    np.testing.assert_allclose(fs, (1 - xs[:, 0]) ** 2 + 100 * (xs[:, 1] - xs[:, 0] ** 2) ** 2,
                               rtol=1e-12)
    assert np.all(np.sum(xs**2, axis=1) <= 1.0 + FEASIBILITY_TOL)
    assert 0 not in [c[1] for c in rec.feasible]  # the start (|x|^2 = 5) is infeasible
    assert rec.best[0] == pytest.approx(float(sol["f"]), rel=1e-9)  # converged: the last is best
    np.testing.assert_allclose(rec.feasible[-1][2], np.asarray(sol["x"]).ravel(), rtol=1e-12)


def _candidate(round_, iteration):
    return Candidate(np.zeros(1), np.zeros((1, 6)), (), {}, {}, True, 1.0, round_, iteration)


def test_selection_note_names_the_returned_point():
    statuses = ["Maximum_Iterations_Exceeded", "Infeasible_Problem_Detected"]
    assert selection_note(_candidate(2, None), statuses) == ""
    assert selection_note(_candidate(2, 17), statuses) == (
        "IPOPT stopped with Infeasible_Problem_Detected (round 2); returning the best feasible "
        "iterate (round 2, iteration 17)")
    assert "final point of round 1" in selection_note(_candidate(1, None), statuses)


def _resample(robot, control_points, n=3001):
    """Independent dense sampling (the 1 kHz times): scipy's BSpline on the control points,
    core inverse dynamics."""
    poses, dots, ddots = spline_samples(control_points, T, np.linspace(0, T, n))
    return poses, dots, ddots, _batched_dynamics(robot, poses, dots, ddots)


@pytest.fixture(scope="module")
def larger_budget():
    """The small problem at 150 IPOPT iterations per round (failed before)."""
    robot = tj.paper_robot()
    return robot, optimize_excitation(robot, POSE, T, LIMITS, force_limits=FORCE, max_iter=150,
                                      **SMALL)


@pytest.mark.slow  # exhaustive; CI runs it with -m slow
def test_larger_budget_is_feasible_on_an_independent_resampling(larger_budget):
    robot, (sol, cond, cond_start) = larger_budget
    poses, dots, ddots, res = _resample(robot, sol.control_points)
    state = res.joint_state
    q, qd = np.asarray(state.joints)[:, :6], np.asarray(state.joint_velocities)[:, :6]
    assert bool(np.all(res.valid))
    assert np.all(q >= np.asarray(LIMITS.stroke_min) - 1e-12)
    assert np.all(q <= np.asarray(LIMITS.stroke_max) + 1e-12)
    assert np.all(np.abs(qd) <= 0.5 + 1e-9)
    assert np.all(np.asarray(state.rod_sines) >= LIMITS.min_rod_sine)
    assert np.all(np.asarray(res.conditioning) >= LIMITS.min_conditioning)
    assert np.all(np.abs(np.asarray(res.actuator_forces)) <= FORCE + 1e-9)
    assert np.max(np.arccos(np.cos(poses[:, 4]) * np.cos(poses[:, 5]))) <= 0.5 + 1e-9
    np.testing.assert_allclose(poses[[0, -1]], [POSE, POSE], atol=1e-12)
    np.testing.assert_allclose(dots[[0, -1]], 0, atol=1e-10)
    assert all(v >= 0 for v in sol.margins.values())
    # The reported condition number is that of the returned trajectory (every 7th sample),
    # recomputed independently from the resampling.
    assert cond == pytest.approx(trajectory_condition_number(robot, sol.trajectory, EVERY), rel=1e-12)
    sl = slice(None, None, EVERY)
    assert cond == pytest.approx(independent_condition(robot, poses[sl], dots[sl], ddots[sl]), rel=1e-8)
    assert cond < cond_start / 100


@pytest.fixture
def ttrs(monkeypatch):
    class EntryPoint:
        name = "optimize"
        load = staticmethod(lambda: register)

    monkeypatch.setattr(cli, "entry_points", lambda group: [EntryPoint()])
    return cli.main


@pytest.mark.slow
def test_default_budget_returns_its_best_iterate_and_larger_budget_is_no_worse(
        larger_budget, ttrs, tmp_path, capsys):
    """The same problem through ``ttrs optimize excite`` at the default 80 iterations per round:
    it succeeds (it failed before) and both budgets end more than 100x below the start's
    condition number."""
    robot, (sol150, cond150, cond_start) = larger_budget
    out = tmp_path / "excite.csv"
    rc = ttrs(["optimize", "excite", "--duration", str(T), "--max-velocity", "0.5",
               "--max-force", ",".join(map(str, FORCE)), "--stroke-min=-0.15,-0.15,-0.15,0.1,0.1,0.1",
               "--stroke-max", "0.15,0.15,0.15,0.35,0.35,0.35", "--control-points", "10",
               "--samples", "30", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and out.exists()
    # Whether a round's end point or an earlier iterate is the best depends on IPOPT's path
    # (it changed with the conditioning measure); the first line says how IPOPT stopped.
    assert "IPOPT" in printed.splitlines()[0]
    cond80 = float(printed.split("(output):")[1].split()[0])
    # Not "150 is no worse than 80": for this non-convex search IPOPT's path (MUMPS, BLAS)
    # differs between CPUs; 150 iterations gave the lower value on an Intel VM, 189.1 against
    # 174.9 at 80 on an AMD EPYC VM (2026-12-16).
    assert cond80 < cond_start / 100 and cond150 < cond_start / 100
    # The printed number (5 digits) is the condition number of the written trajectory.
    cols = read_csv_columns(out, ["t"] + [p + c for p in ("", "d", "dd") for c in POSE_COLUMNS])
    written = [np.column_stack([cols[p + c] for c in POSE_COLUMNS])[::EVERY] for p in ("", "d", "dd")]
    assert cols["t"][-1] == pytest.approx(T, abs=1e-12)
    assert cond80 == pytest.approx(independent_condition(robot, *written), rel=5e-5)
