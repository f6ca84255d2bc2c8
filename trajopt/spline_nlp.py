"""The rest-to-rest B-spline NLP that :mod:`trajopt.free` and :mod:`trajopt.excitation` solve.

The pose is a clamped quintic B-spline in tau = t / T with K control points [K, 6]. The first
three and the last three control points equal the start and end poses, so the motion starts and
ends at rest (zero velocity and acceleration); the K - 6 interior ones are free. Via poses are
linear equality constraints at tau = i / (n_via + 1).

A problem is a :class:`SplineProblem` (robot, poses, duration, limits, discretisation) and an
objective, :class:`PeakObjective` (the peak max |Q_j| / w_j, through an epigraph variable) or
:class:`SmoothObjective` (a smooth JAX function of the free control points, e.g. the regressor's
log condition number, with |Q_j| <= force limits); :func:`solve_spline_nlp` solves either.

At M collocation times the constraints are, from one jitted, vectorised JAX function of the free
control points (:func:`ttrs_jax.inverse_dynamics_detailed` on all samples at once):

- the objective's force rows on the chosen actuators;
- stroke limits q_min_j <= q_j <= q_max_j (actuated joints q1..q6 [m]);
- workspace validity with a margin: sin u_i >= min_rod_sine (the rods stay away from
  horizontal, which is both the reach boundary and the leg singularity);
- singularity margin: conditioning of the multiplier system >= min_conditioning;
- optional velocity limits |qdot_j| <= v_max_j [m/s] and a tilt limit.

CasADi sees this function through a ``casadi.Callback`` (:func:`jax_callback`) whose Jacobian
(``jax.jacfwd``, jitted) has the B-spline's block sparsity declared; the Hessian is
limited-memory (a Callback has none). After the solve every limit is checked on a dense
re-sampling; a limit violated between the collocation times is tightened by the excess and the
problem re-solved (warm), a few rounds at most, and a trajectory that still violates a limit
raises :class:`ttrs_jax.errors.TimingError`.

A smooth objective is taken as non-convex: the solve stops at an iteration budget, an IPOPT
intermediate callback records every iterate feasible at the collocation times
(:class:`IterateRecorder`), the best of them are re-checked densely too, and the best densely
feasible point of all rounds is returned, also when IPOPT ends infeasible.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ttrs_jax.checks import check_actuators, check_range
from ttrs_jax.dynamics import inverse_dynamics_detailed
from ttrs_jax.errors import InputError, TimingError

from .sampling import SampledTrajectory, sample_times

DEGREE = 5
"""Degree of the B-spline (quintic: continuous accelerations, rest at both ends)."""


@dataclasses.dataclass(frozen=True)
class FreeLimits:
    """Limits of a free trajectory. Arrays are [6] per actuator (None: no limit).

    stroke_min, stroke_max: actuated joint positions q1..q6 [m]. max_velocity: |qdot_j| [m/s].
    min_rod_sine: workspace margin, sin u_i >= this (default 0.1, rods >= 5.7 deg from
    horizontal). min_conditioning: singularity margin of the multiplier system (default 0.05).
    max_tilt: largest angle between the platform normal and +z [rad] (default None: no limit;
    the model allows any tilt, a real platform's spherical joints rarely more than ~0.5 rad).
    """

    stroke_min: np.ndarray | None = None
    stroke_max: np.ndarray | None = None
    max_velocity: np.ndarray | None = None
    min_rod_sine: float = 0.1
    min_conditioning: float = 0.05
    max_tilt: float | None = None


@dataclasses.dataclass(frozen=True)
class FreeSolution:
    """Result of :func:`solve_spline_nlp` (:func:`trajopt.free.optimize_free`,
    :func:`trajopt.excitation.optimize_excitation`).

    peak: max |Q_j| / w_j at the collocation times (w_j = 1 for a smooth objective).
    dense_peak: the same on ``trajectory``. control_points: [K, 6]. duration [s]. status,
    iterations (all rounds), solve_time [s].
    rounds: solves (1 + tightenings). margins: {limit: smallest slack on the dense sampling}
    (>= 0 means respected; in the limit's units). trajectory, baseline: dense
    :class:`SampledTrajectory` of the optimum and of the initial guess (straight segments
    through the poses, same B-spline and duration). best_iterate: (round, iteration) when the
    result is an iterate IPOPT passed rather than a round's final point (a smooth objective
    only), else None; note: one line saying so ("" otherwise).
    """

    peak: float
    dense_peak: float
    control_points: np.ndarray
    duration: float
    status: str
    iterations: int
    solve_time: float
    rounds: int
    margins: dict
    trajectory: SampledTrajectory
    baseline: SampledTrajectory
    best_iterate: tuple[int, int] | None = None
    note: str = ""


FEASIBILITY_TOL = 1e-6
"""Largest constraint violation at the collocation times for an IPOPT point (its final point at
the iteration limit, or a recorded iterate) to be a candidate; each candidate is then re-checked
on the dense sampling against the original limits."""


def constraint_violation(g, lbg, ubg) -> float:
    """Largest violation of lbg <= g <= ubg (0 when all hold), in the units of each row."""
    g = np.asarray(g, dtype=float).ravel()
    excess = np.r_[np.asarray(lbg) - g, g - np.asarray(ubg), 0.0]
    return float(np.max(np.where(np.isnan(excess), np.inf, excess)))


class IterateRecorder:
    """Feasible iterates of one IPOPT solve: those whose constraints hold within ``tol``
    (:func:`constraint_violation` <= tol), kept as (f, iteration, x) so that the solver can re-check them
    from the lowest objective f up. Iteration 0 is the start point.

    A non-convex solve may wander off or end infeasible after passing better points; the solver
    keeps this bookkeeping through an IPOPT intermediate callback (:func:`iteration_callback`).
    """

    def __init__(self, tol: float = FEASIBILITY_TOL):
        self.tol = tol
        self.reset(np.zeros(0), np.zeros(0))

    def reset(self, lbg, ubg) -> None:
        """Start a new solve with constraint bounds lbg, ubg [n_g]."""
        self.lbg, self.ubg = np.asarray(lbg, dtype=float), np.asarray(ubg, dtype=float)
        self.feasible, self.calls = [], 0

    def offer(self, x, f, g) -> None:
        """Record iterate number ``self.calls`` (x [n_x], objective f, constraints g [n_g])."""
        f = float(f)
        if np.isfinite(f) and constraint_violation(g, self.lbg, self.ubg) <= self.tol:
            self.feasible.append((f, self.calls, np.array(x, dtype=float).ravel()))
        self.calls += 1

    def by_objective(self, below: float = np.inf) -> list:
        """The feasible iterates with f < ``below``, lowest f first (ties: earliest first)."""
        return sorted((c for c in self.feasible if c[0] < below), key=lambda c: c[:2])

    @property
    def best(self):
        """(f, iteration, x) of the lowest-objective feasible iterate, or None."""
        ranked = self.by_objective()
        return ranked[0] if ranked else None


def iteration_callback(n_x: int, n_g: int, recorder: IterateRecorder):
    """casadi.Callback for nlpsol's ``iteration_callback`` option: hands every IPOPT iterate
    (x [n_x], f, g [n_g]) to ``recorder`` and lets the solve go on."""
    import casadi as ca

    sizes = {"x": n_x, "f": 1, "g": n_g, "lam_x": n_x, "lam_g": n_g, "lam_p": 0}

    class Iterations(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("ttrs_iterations", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            n = sizes[ca.nlpsol_out(i)]
            return ca.Sparsity.dense(n, 1) if n else ca.Sparsity(0, 0)

        def eval(self, arg):
            names = [ca.nlpsol_out(i) for i in range(ca.nlpsol_n_out())]
            v = dict(zip(names, arg, strict=True))
            recorder.offer(np.asarray(v["x"]).ravel(), float(v["f"]), np.asarray(v["g"]).ravel())
            return [0]

    return Iterations()


def knot_vector(n_control: int) -> np.ndarray:
    """Knots [n_control + DEGREE + 1] of the clamped uniform B-spline on [0, 1]."""
    inner = np.linspace(0.0, 1.0, n_control - DEGREE + 1)[1:-1]
    return np.concatenate([np.zeros(DEGREE + 1), inner, np.ones(DEGREE + 1)])


def bspline_basis(n_control: int, tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clamped uniform quintic B-spline basis on [0, 1] and its first two derivatives in tau,
    each [len(tau), n_control]."""
    from scipy.interpolate import BSpline

    tau = np.asarray(tau, dtype=float)
    knots = knot_vector(n_control)
    basis = np.zeros((3, tau.size, n_control))
    for i in range(n_control):
        coef = np.zeros(n_control)
        coef[i] = 1.0
        spline = BSpline(knots, coef, DEGREE)
        for d in range(3):
            basis[d, :, i] = spline(tau, nu=d)
    return basis[0], basis[1], basis[2]


def greville_points(n_control: int) -> np.ndarray:
    """Greville abscissae [n_control] in tau: where each control point acts most (the mean of
    its DEGREE inner knots)."""
    knots = knot_vector(n_control)
    return np.array([knots[i + 1:i + DEGREE + 1].mean() for i in range(n_control)])


def spline_motion(control_points, basis, duration):
    """(poses, pose_dots, pose_ddots) [M, 6] of control points [K, 6] at the samples of
    ``basis`` (B, dB/dtau, d2B/dtau2, [M, K] each) for a motion of ``duration`` [s]."""
    b0, b1, b2 = basis
    return (b0 @ control_points, b1 @ control_points / duration,
            b2 @ control_points / duration**2)


def spline_dynamics(robot, control_points, basis, duration):
    """Dynamics of the spline at the basis' samples: (poses, pose_dots, pose_ddots, result), the
    result of :func:`ttrs_jax.inverse_dynamics_detailed` for every sample."""
    poses, dots, ddots = spline_motion(control_points, basis, duration)
    result = jax.vmap(inverse_dynamics_detailed, (None, 0, 0, 0))(robot, poses, dots, ddots)
    return poses, dots, ddots, result


_dynamics_jit = jax.jit(spline_dynamics)


class Collocation(NamedTuple):
    """The arrays that the NLP's functions of the free control points are evaluated with (a pytree).

    robot: the :class:`ttrs_jax.Robot`. fixed_start, fixed_end: [3, 6] the first and last three
    control points (the start and end poses). basis: (B, dB/dtau, d2B/dtau2) [M, K] at the
    collocation times. duration: [] s.
    """

    robot: Any
    fixed_start: jax.Array
    fixed_end: jax.Array
    basis: tuple
    duration: jax.Array

    def control_points(self, free) -> jax.Array:
        """All control points [K, 6] from the free ones (flat [(K - 6) * 6], row-major)."""
        return jnp.concatenate([self.fixed_start, free.reshape(-1, 6), self.fixed_end])


def _constraint_vector(colloc: Collocation, free, selected, inv_w, with_tilt=False):
    """[Q_sel / w (M*na), q1..q6 (M*6), qdot (M*6), sin u (M*3), conditioning (M),
    cos tilt (M, only ``with_tilt``)]: blocks quantity by quantity, each component-major (all
    samples of component 0, then 1, ...)."""
    poses, _, _, res = spline_dynamics(colloc.robot, colloc.control_points(free), colloc.basis,
                                       colloc.duration)
    forces = res.actuator_forces[:, selected] * inv_w
    state = res.joint_state
    return jnp.concatenate([forces.T.ravel(), state.joints[:, :6].T.ravel(),
                            state.joint_velocities[:, :6].T.ravel(), state.rod_sines.T.ravel(),
                            res.conditioning] + ([_cos_tilt(poses)] if with_tilt else []))


def _cos_tilt(poses):
    """cos of the platform tilt, R[2, 2] = cos(theta) cos(phi) of Z-Y-X Euler angles [M]."""
    return jnp.cos(poses[:, 4]) * jnp.cos(poses[:, 5])


_constraint_jit = jax.jit(_constraint_vector, static_argnames="with_tilt")
_constraint_jacobian = jax.jit(jax.jacfwd(_constraint_vector, argnums=1), static_argnames="with_tilt")


def jax_callback(fun, jac, n_in, n_out, sparsity, name="ttrs_free_constraints"):
    """A casadi.Callback y = fun(x) with its Jacobian jac(x) [n_out, n_in] (both JAX, jitted)
    of declared sparsity."""
    import casadi as ca

    rows, cols = (np.asarray(v) for v in sparsity.get_triplet())

    class Jacobian(ca.Callback):
        def __init__(self, name, opts):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self):
            return 2

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(n_in if i == 0 else n_out, 1)

        def get_sparsity_out(self, i):
            return sparsity

        def eval(self, arg):
            dense = np.asarray(jac(jnp.asarray(np.asarray(arg[0]).ravel())))
            return [ca.DM(sparsity, dense[rows, cols])]

    class Function(ca.Callback):
        def __init__(self, name):
            ca.Callback.__init__(self)
            self.jacobians = []  # keep the Python objects alive as long as CasADi uses them
            self.construct(name, {"enable_fd": False})

        def get_n_in(self):
            return 1

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(n_in, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(n_out, 1)

        def eval(self, arg):
            return [ca.DM(np.asarray(fun(jnp.asarray(np.asarray(arg[0]).ravel()))))]

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            j = Jacobian(name, opts)
            self.jacobians.append(j)
            return j

    return Function(name)


def limit_vectors(limits: FreeLimits):
    """(stroke_min [6], stroke_max [6], max_velocity [6]) of ``limits`` (infinite where None),
    after checking every limit (:class:`InputError` naming the bad one)."""

    def vec(v, default):
        if v is None:
            return np.full(6, default)
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.size != 6 or not np.all(np.isfinite(v)):
            raise InputError(f"joint limits need 6 finite values, got {v.tolist()}")
        return v

    lo, hi = vec(limits.stroke_min, -np.inf), vec(limits.stroke_max, np.inf)
    vmax = vec(limits.max_velocity, np.inf)
    check_range("min_rod_sine", limits.min_rod_sine, 0.0, 1.0)
    check_range("min_conditioning", limits.min_conditioning, 0.0, 1.0)
    if limits.max_tilt is not None:
        check_range("max_tilt", limits.max_tilt, 0.0, np.pi)
    if np.any(lo >= hi):
        raise InputError(f"stroke limits: min must be < max, got {lo.tolist()} / {hi.tolist()}")
    if np.any(vmax <= 0):
        raise InputError(f"velocity limits must be > 0, got {vmax.tolist()}")
    return lo, hi, vmax


def dense_margins(poses, traj_result, lo, hi, vmax, limits: FreeLimits) -> dict:
    """{limit: (per-component smallest slack [c], sample index of each [c])} of a dense
    sampling; slack >= 0 where the limit holds (units of the limit)."""
    state = traj_result.joint_state
    q = np.asarray(state.joints)[:, :6]
    qd = np.asarray(state.joint_velocities)[:, :6]
    checks = {
        "stroke_min": q - lo, "stroke_max": hi - q, "velocity": vmax - np.abs(qd),
        "rod_sine": np.asarray(state.rod_sines) - limits.min_rod_sine,
        "conditioning": np.asarray(traj_result.conditioning)[:, None] - limits.min_conditioning,
    }
    if limits.max_tilt is not None:
        checks["tilt"] = np.asarray(_cos_tilt(jnp.asarray(poses)))[:, None] - np.cos(limits.max_tilt)
    out = {}
    for name, slack in checks.items():
        flat = np.where(np.isfinite(slack), slack, np.inf)
        out[name] = (flat.min(axis=0), flat.argmin(axis=0))
    return out


class SplineProblem(NamedTuple):
    """A rest-to-rest B-spline trajectory problem (module doc), whatever its objective.

    robot: the :class:`ttrs_jax.Robot`. start, end: poses [6] (X, Y, Z [m], Z-Y-X Euler angles
    [rad]). duration: T [s]. vias: poses [6] passed at tau = i / (n_via + 1). actuators: 1-based
    indices of the actuators the objective's force rows act on. limits: :class:`FreeLimits`
    (None: the defaults). control_points: K >= 7 + number of vias. samples: collocation times
    M >= K. rate: samples per second of the dense re-check and of the returned trajectory [Hz].
    guess_points: [K, 6] whose interior rows replace the default start (straight segments through
    the poses), or None.
    """

    robot: Any
    start: Any
    end: Any
    duration: float
    vias: Sequence = ()
    actuators: Sequence[int] = (1, 2, 3)
    limits: FreeLimits | None = None
    control_points: int = 12
    samples: int = 80
    rate: float = 1000.0
    guess_points: Any = None


class PeakObjective(NamedTuple):
    """Minimise the peak max |Q_j| / w_j over the problem's actuators at the collocation times
    (an epigraph variable z with -z <= Q_j / w_j <= z). weights: [na] w_j > 0 (None: ones)."""

    weights: Any = None
    label: str = "free trajectory"


class SmoothObjective(NamedTuple):
    """Minimise ``value(collocation, free)`` (a scalar JAX function of a :class:`Collocation` and
    the free control points [(K - 6) * 6], differentiated by ``jax.grad``) subject to
    |Q_j| <= force_limits_j [N] on the problem's actuators (None: no force limit).

    Taken as non-convex (module doc): the densely feasible point of lowest ``score`` is
    returned; ``score`` maps the dense quantities (poses, pose_dots, pose_ddots, result) of a
    candidate to a number (lower is better; None: the NLP objective ``value``). Reuse the same
    ``value`` function object across calls: its compilation is cached per function.
    """

    value: Callable
    force_limits: Any = None
    score: Callable | None = None
    label: str = "exciting trajectory"


@functools.lru_cache(maxsize=16)
def _jitted_objective(value: Callable):
    return jax.jit(value), jax.jit(jax.grad(value, argnums=1))


def objective_callback(value: Callable, colloc: Collocation, n_free: int):
    """casadi.Callback: free control points [n_free] -> ``value(colloc, free)`` [1], with its
    gradient from JAX as the (dense, 1 x n_free) Jacobian."""
    import casadi as ca

    jit_value, jit_gradient = _jitted_objective(value)
    dtype = colloc.fixed_start.dtype

    def fun(x):
        return jnp.reshape(jit_value(colloc, x.astype(dtype)), (1,))

    def gradient(x):
        return jnp.reshape(jit_gradient(colloc, x.astype(dtype)), (1, n_free))

    return jax_callback(fun, gradient, n_free, 1, ca.Sparsity.dense(1, n_free), "ttrs_objective")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A point of the NLP re-checked on the dense sampling. x: NLP variables; points [K, 6];
    out: dense quantities; margins, violated: as :func:`dense_margins` (violated: slack < 0);
    value: score (lower is better); round, iteration (None: the round's final point)."""

    x: np.ndarray
    points: np.ndarray
    out: tuple
    margins: dict
    violated: dict
    feasible: bool
    value: float
    round: int
    iteration: int | None


def selection_note(best: Candidate, statuses: Sequence[str]) -> str:
    """One line saying which point is returned when it is not the last round's final point."""
    if best.iteration is not None:
        return (f"IPOPT stopped with {statuses[best.round - 1]} (round {best.round}); returning the "
                f"best feasible iterate (round {best.round}, iteration {best.iteration})")
    if best.round < len(statuses):
        return (f"IPOPT stopped with {statuses[-1]} (round {len(statuses)}); returning the "
                f"final point of round {best.round}, the best feasible one")
    return ""



def solve_spline_nlp(problem: SplineProblem, objective: PeakObjective | SmoothObjective, *,
                     max_iter: int = 500, rounds: int = 4) -> FreeSolution:
    """Solve the B-spline NLP of ``problem`` for ``objective`` (module doc) with IPOPT:
    ``max_iter`` iterations per round, at most ``rounds`` solves (1 + tightenings).

    A :class:`PeakObjective` returns the last round's final point. A :class:`SmoothObjective`
    records every round's feasible iterates (:class:`IterateRecorder`) and returns the densely
    feasible candidate (round end points and recorded iterates) of lowest ``score``: a point
    IPOPT passed is kept when it later wanders off or ends infeasible, so a larger ``max_iter``
    does not turn a success into a failure by running past it.

    Raises :class:`ttrs_jax.errors.TimingError` when IPOPT fails or no candidate meets every
    limit on the dense sampling, :class:`ttrs_jax.errors.InputError` for bad arguments (e.g. a
    start or end pose outside the limits).
    """
    import casadi as ca

    robot, samples, rate = problem.robot, problem.samples, problem.rate
    limits = problem.limits or FreeLimits()
    peak = isinstance(objective, PeakObjective)
    label = objective.label
    duration = float(check_range("duration", problem.duration, 0.0, above=True))
    check_range("max_iter", max_iter, 0.0)
    actuators, weights = check_actuators(problem.actuators, objective.weights if peak else None,
                                         "weights")
    weights = np.ones(len(actuators)) if weights is None else weights
    if not peak:
        q_max = (np.full(len(actuators), np.inf) if objective.force_limits is None
                 else check_actuators(actuators, objective.force_limits, "force limits")[1])
    start, end = (np.asarray(v, dtype=float).reshape(6) for v in (problem.start, problem.end))
    vias = [np.asarray(v, dtype=float).reshape(6) for v in problem.vias]
    k = int(problem.control_points)
    if k < 7 + len(vias):
        raise InputError(f"control points must be >= {7 + len(vias)}, got {k}")
    check_range("samples", samples, k)  # fewer leave the spline free between them
    lo, hi, vmax = limit_vectors(limits)
    dtype = robot.dtype

    tau = np.linspace(0.0, 1.0, samples)  # the ends too: the end pose holds a static load
    basis = tuple(jnp.asarray(v, dtype=dtype) for v in bspline_basis(k, tau))
    dense_t = sample_times(duration, rate)
    dense_basis = tuple(jnp.asarray(v, dtype=dtype) for v in bspline_basis(k, dense_t / duration))

    # Initial guess: control points on straight segments through the poses (at Greville points).
    knots_tau = np.linspace(0.0, 1.0, len(vias) + 2)
    poses = np.vstack([start] + vias + [end])
    guess = np.column_stack([np.interp(greville_points(k), knots_tau, poses[:, j]) for j in range(6)])
    guess[:3], guess[-3:] = start, end
    if problem.guess_points is not None:
        guess[3:k - 3] = np.asarray(problem.guess_points, dtype=float)[3:k - 3]

    def dense(points):
        return _dynamics_jit(robot, jnp.asarray(points, dtype=dtype), dense_basis,
                             jnp.asarray(duration, dtype=dtype))

    base_out = dense(guess)
    for name, idx in (("start", 0), ("end", -1)):  # at rest: every limit but the speed's
        pose_i, _, _, res = jax.tree_util.tree_map(lambda v, i=idx: np.asarray(v)[[i]], base_out)
        slack = {n: v[0] for n, v in dense_margins(pose_i, res, lo, hi, vmax, limits).items()}
        q, sines = res.joint_state.joints[0, :6], res.joint_state.rod_sines[0]
        if not bool(res.valid[0]) or np.any(slack["rod_sine"] < 0):
            raise InputError(f"{label}: {name} pose is outside the workspace margin (sin u = "
                             f"{np.round(sines, 4).tolist()})")
        if np.any(slack["stroke_min"] < 0) or np.any(slack["stroke_max"] < 0):
            raise InputError(f"{label}: {name} pose violates the stroke limits (q = "
                             f"{np.round(q, 4).tolist()})")
        if slack["conditioning"][0] < 0:
            raise InputError(f"{label}: {name} pose is too close to a singularity (conditioning "
                             f"{float(res.conditioning[0]):.4g} < {limits.min_conditioning:g})")
        if "tilt" in slack and slack["tilt"][0] < 0:
            tilt = float(np.arccos(np.asarray(_cos_tilt(jnp.asarray(pose_i)))[0]))
            raise InputError(f"{label}: {name} pose tilts {tilt:.4g} rad, more than the tilt "
                             f"limit {limits.max_tilt:g} rad")
        static = np.abs(res.actuator_forces[0, np.asarray(actuators) - 1])
        if not peak and np.any(static > q_max):
            raise InputError(f"{label}: the static forces at the {name} pose "
                             f"{np.round(static, 4).tolist()} N exceed the force limits")

    selected = jnp.asarray(np.asarray(actuators) - 1)
    inv_w = jnp.asarray(1.0 / weights, dtype=dtype)
    colloc = Collocation(robot, jnp.asarray(guess[:3], dtype=dtype),
                         jnp.asarray(guess[-3:], dtype=dtype), basis, jnp.asarray(duration, dtype=dtype))

    with_tilt = limits.max_tilt is not None

    def fun(free):
        return _constraint_jit(colloc, free.astype(dtype), selected, inv_w, with_tilt=with_tilt)

    def jac(free):
        return _constraint_jacobian(colloc, free.astype(dtype), selected, inv_w, with_tilt=with_tilt)

    na, m = len(actuators), samples
    n_free = (k - 6) * 6
    blocks = [na, 6, 6, 3, 1] + ([1] if with_tilt else [])
    n_out = m * sum(blocks)
    support = (np.abs(np.asarray(basis[0])) + np.abs(np.asarray(basis[1]))
               + np.abs(np.asarray(basis[2])))[:, 3:k - 3] > 0  # [M, K - 6]
    sample_of_row = np.concatenate([np.tile(np.arange(m), nb) for nb in blocks])
    dep = support[sample_of_row]  # [n_out, K - 6]
    dep = np.repeat(dep, 6, axis=1)  # every coordinate of a control point
    r, c = np.nonzero(dep)
    sparsity = ca.Sparsity.triplet(n_out, n_free, r.tolist(), c.tolist())
    callback = jax_callback(fun, jac, n_free, n_out, sparsity)

    x = ca.MX.sym("x", n_free + (1 if peak else 0))
    free = x[:n_free]
    y = callback(free)
    nf = m * na
    if peak:
        z = x[n_free]
        f = z
        g_parts = [y[:nf] - z, y[:nf] + z, y[nf:]]
    else:
        value_callback = objective_callback(objective.value, colloc, n_free)  # alive for the solve
        f = value_callback(free)
        g_parts = [y]
    b0_full = bspline_basis(k, np.arange(1, len(vias) + 1) / (len(vias) + 1))[0]
    via_rows = None
    if vias:
        # pose(tau_i) = B0[tau_i] P: linear in the free points (row-major [K - 6, 6] layout).
        a_free = np.kron(b0_full[:, 3:k - 3], np.eye(6)).reshape(len(vias), 6, n_free)
        a_free = a_free.reshape(len(vias) * 6, n_free)
        rhs = (np.vstack(vias) - b0_full[:, :3] @ guess[:3] - b0_full[:, -3:] @ guess[-3:]).ravel()
        via_rows = ca.mtimes(ca.DM(a_free), free)
        g_parts.append(via_rows)
    g = ca.vertcat(*g_parts)
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
            "ipopt.hessian_approximation": "limited-memory", "ipopt.max_iter": max_iter,
            "ipopt.tol": 1e-8 if peak else 1e-6, "ipopt.bound_relax_factor": 0.0}
    recorder = None
    if not peak:  # non-convex search: remember its best feasible iterate
        recorder = IterateRecorder()
        opts["iteration_callback"] = iteration_callback(x.numel(), g.numel(), recorder)
    solver = ca.nlpsol("ttrs_free", "ipopt", {"x": x, "f": f, "g": g}, opts)

    def bounds(tighten):
        stroke_lo, stroke_hi = lo + tighten["stroke_min"], hi - tighten["stroke_max"]
        speed = vmax - tighten["velocity"]
        sine = np.full(3, limits.min_rod_sine) + tighten["rod_sine"]
        if peak:
            force_lo, force_hi = [np.full(nf, -np.inf), np.zeros(nf)], [np.zeros(nf), np.full(nf, np.inf)]
        else:
            q_eff = q_max - tighten["force"]
            force_lo, force_hi = [np.repeat(-q_eff, m)], [np.repeat(q_eff, m)]
        lbg = np.concatenate(force_lo + [np.repeat(stroke_lo, m), np.repeat(-speed, m),
                                         np.repeat(sine, m),
                                         np.full(m, limits.min_conditioning + tighten["conditioning"][0])]
                             + ([np.full(m, np.cos(limits.max_tilt) + tighten["tilt"][0])]
                                if with_tilt else []))
        ubg = np.concatenate(force_hi + [np.repeat(stroke_hi, m), np.repeat(speed, m),
                                         np.full((5 if with_tilt else 4) * m, np.inf)])
        if vias:
            lbg, ubg = np.concatenate([lbg, rhs]), np.concatenate([ubg, rhs])
        return lbg, ubg

    tighten = {"stroke_min": np.zeros(6), "stroke_max": np.zeros(6), "velocity": np.zeros(6),
               "rod_sine": np.zeros(3), "conditioning": np.zeros(1), "tilt": np.zeros(1),
               "force": np.zeros(na)}
    y0 = np.asarray(fun(jnp.asarray(guess[3:k - 3].ravel())))
    x0 = np.concatenate([guess[3:k - 3].ravel()] + ([[float(np.max(np.abs(y0[:nf])))]] if peak else []))
    lbx = np.r_[np.full(n_free, -np.inf), [0.0] if peak else []]

    def check(x_cand, f_cand, round_, iteration):
        """Dense re-check of a candidate against the original limits."""
        pts = np.vstack([guess[:3], x_cand[:n_free].reshape(-1, 6), guess[-3:]])
        o = dense(pts)
        mg = dense_margins(o[0], o[3], lo, hi, vmax, limits)
        if not peak and np.any(np.isfinite(q_max)):
            forces_dense = np.abs(np.asarray(o[3].actuator_forces))[:, np.asarray(actuators) - 1]
            slack = np.where(np.isfinite(q_max), q_max - forces_dense, np.inf)
            mg["force"] = (slack.min(axis=0), slack.argmin(axis=0))
        bad = {n: v for n, v in mg.items() if np.any(v[0] < 0)}
        ok = not bad and bool(np.all(np.asarray(o[3].valid)))
        value = f_cand if peak or objective.score is None or not ok else float(objective.score(o))
        return Candidate(x_cand, pts, o, mg, bad, ok, value, round_, iteration)

    iterations, elapsed, status, statuses, accepted = 0, 0.0, "", [], []
    for round_ in range(1, rounds + 1):
        done = round_
        lbg, ubg = bounds(tighten)
        if recorder is not None:
            recorder.reset(lbg, ubg)
        t0 = time.perf_counter()
        sol = solver(x0=x0, lbg=lbg, ubg=ubg, lbx=lbx, ubx=np.full(lbx.size, np.inf))
        elapsed += time.perf_counter() - t0
        stats = solver.stats()
        iterations += int(stats["iter_count"])
        status = str(stats["return_status"])
        statuses.append(status)
        # A non-convex excitation search may stop at its iteration limit: its final point is a
        # candidate if it is feasible (checked below on the dense sampling, like every point).
        x_end, f_end = np.asarray(sol["x"]).ravel(), float(sol["f"])
        stopped = (not peak and status == "Maximum_Iterations_Exceeded"
                   and constraint_violation(sol["g"], lbg, ubg) < FEASIBILITY_TOL)
        final_ok = bool(stats["success"]) or stopped
        checked = [check(x_end, f_end, round_, None)] if final_ok else []
        if recorder is not None:
            # From the lowest objective up: recorded iterates better than a feasible final
            # point, or (final point failed or violates the dense limits) until one passes.
            below = f_end if checked and checked[0].feasible else np.inf
            for f_it, it, x_it in recorder.by_objective(below):
                checked.append(check(x_it, f_it, round_, it))
                if checked[-1].feasible:
                    break
        if not checked:
            if accepted:
                break  # an earlier round's point stands
            raise TimingError(f"{label}: IPOPT ended with {status} after {iterations} "
                              "iterations (limits too tight for the duration, or poses too far?)")
        accepted += [c for c in checked if c.feasible]
        # Warm start and tightening: the final point when IPOPT ended well, else the
        # lowest-objective feasible iterate (the search goes on from there).
        lead = checked[0]
        x0 = lead.x
        if lead.feasible:
            break
        for name, (slack, _) in lead.violated.items():
            tighten[name] += 1.5 * np.maximum(-slack, 0.0)  # excess between the collocation times
    else:
        if not accepted and not lead.violated:
            raise TimingError(f"{label}: the motion leaves the workspace after {rounds} rounds")
        if not accepted:
            name, (slack, where) = next(iter(lead.violated.items()))
            c = int(np.argmin(slack))
            raise TimingError(f"{label}: {name} limit violated by {-slack[c]:.3g} at t = "
                              f"{dense_t[where[c]]:.4g} s (component {c + 1}) after {rounds} rounds")
    best = accepted[-1] if peak else min(accepted, key=lambda c: c.value)
    x0, points, out, margins = best.x, best.points, best.out, best.margins
    note = selection_note(best, statuses)

    def sampled(o):
        poses_, dots, ddots, res = (jax.tree_util.tree_map(np.asarray, v) for v in o)
        tt = dense_t
        return SampledTrajectory(tt, tt / duration, np.full(tt.size, 1 / duration),
                                 np.zeros(tt.size), np.asarray(poses_, float), np.asarray(dots, float),
                                 np.asarray(ddots, float), np.asarray(res.actuator_forces, float))

    traj, baseline = sampled(out), sampled(base_out)
    if peak:
        value = float(x0[-1])
    else:
        value = float(np.max(np.abs(np.asarray(fun(jnp.asarray(x0)))[:nf])))
    return FreeSolution(
        peak=value, dense_peak=traj.peak(actuators, weights), control_points=points,
        duration=duration, status=status, iterations=iterations, solve_time=elapsed,
        rounds=done, margins={n: float(v[0].min()) for n, v in margins.items()},
        trajectory=traj,
        baseline=baseline,
        best_iterate=None if best.iteration is None else (best.round, best.iteration),
        note=note,
    )
