"""Time-optimal time scaling by reachability analysis (TOPP-RA's algorithm) in pure JAX.

Same discretisation as :mod:`trajopt.timing`: nodes s_k = k / N, b_k = sdot^2 at the nodes, a
constant a_k = sddot on interval k, b_{k+1} = b_k + 2 a_k ds. The forces
Q = m a + c b + g (:mod:`trajopt.path_dynamics`) are checked at the two ends and the midpoint of
every interval with that interval's a_k: at check theta = 0, 1, 2 (point 2k + theta of the 2N + 1
points) b = b_k + theta a_k ds, so every check is a row  p a_k + q b_k <= h  in the stage's own two
variables. Joint velocity limits |dq_j/ds| sdot <= v_j give rows b_k + theta ds a_k <= v_j^2 /
(dq_j/ds)^2 at the same points.

Backward pass (Pham & Pham 2018, controllable sets): K_N = {b_N}; K_k = the b_k for which some a_k
meets stage k's rows with b_k + 2 ds a_k in K_{k+1}. Each K_k is an interval, the projection on b of
a 2-variable polygon, computed exactly by Fourier-Motzkin elimination of a: every row that bounds
a from above combined with every row that bounds it from below gives one bound on b (O(rows^2)
per stage, inside ``lax.scan``).
Forward pass: from b_0, the largest a_k that meets stage k's rows and keeps b_{k+1} in K_{k+1}
(a 1-D LP, closed form). This is TOPP-RA's greedy profile. It is the optimum of
:func:`trajopt.timing.minimize_time`'s convex problem on the same constraints wherever every
stage's feasible set in (b_k, b_k+1) is closed under the componentwise maximum, which holds for
small ds except near zero-inertia points (|c_j| > |m_j| / (2 ds)); there it is slower by O(ds^3)
relative (benchmarks/results.md, time scaling).

Nothing here raises or makes NaN inside jit: an empty controllable set is reported by
``feasible = False`` and ``failed_stage`` (the largest k with K_k empty; 0 when only the start
speed is outside K_0), divisions use the double-where pattern, and b is capped at :data:`B_CAP`.
Shapes are fixed, so everything vmaps over paths and limits and differentiates through the scans.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

B_CAP = 1e12
"""Upper bound on b = sdot^2 [1/s^2] where nothing else bounds it (a stage without force rows)."""
_RELAX = 1e-12  # relative relaxation of every bound on b: round-off must not empty a set
_DEGENERATE = 1e-13  # |alpha| below this fraction of its terms: the pair does not bound b


class StageRows(NamedTuple):
    """The rows p a + q b <= h of every interval k (N intervals), split by the sign of p.

    upper_p, upper_q, upper_h: [N, U] rows with p >= 0 (they bound a from above).
    lower_p, lower_q, lower_h: [N, L] rows with p <= 0 (they bound a from below).
    b_low, b_high: [N] bounds on b_k alone (b >= 0, a velocity limit at s_k).
    """

    upper_p: jax.Array
    upper_q: jax.Array
    upper_h: jax.Array
    lower_p: jax.Array
    lower_q: jax.Array
    lower_h: jax.Array
    b_low: jax.Array
    b_high: jax.Array


class Reachability(NamedTuple):
    """Result of :func:`time_optimal_scaling` (all fields vmap with a leading batch axis).

    b: [N + 1] sdot^2 at the nodes [1/s^2]. a: [N] sddot on each interval [1/s^2].
    duration: [] sum 2 ds / (sqrt b_k + sqrt b_k+1) [s] (inf when infeasible).
    feasible: [] bool. failed_stage: [] int, the largest node k whose controllable set is empty,
    -1 when feasible. controllable: [N + 1, 2] the intervals K_k (lower, upper) of b.
    iterations: [] int, friction iterations (0 without friction). converged: [] bool, the
    friction iteration met its tolerance (True without friction).
    """

    b: jax.Array
    a: jax.Array
    duration: jax.Array
    feasible: jax.Array
    failed_stage: jax.Array
    controllable: jax.Array
    iterations: jax.Array
    converged: jax.Array


class Friction(NamedTuple):
    """Actuator friction at the checks, as :func:`trajopt.timing.minimize_time` models it.

    rates: [N, 3, n] dq_j/ds at the checks [m]. coulomb, viscous: [n] (N, N s/m). smoothing: []
    v_s [m/s] of coulomb tanh(qdot / v_s). spread: [N, 3, n] |coulomb_j| on intervals where
    dq_j/ds changes sign (there the Coulomb force enters as +-|coulomb_j| instead of its tanh), else 0.
    """

    rates: jax.Array
    coulomb: jax.Array
    viscous: jax.Array
    smoothing: jax.Array
    spread: jax.Array


def _safe_divide(num, den, ok):
    """num / den where ok, 0 elsewhere (no NaN in values or gradients)."""
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _pair_bounds(pu, qu, hu, pl, ql, hl):
    """(low, high) bounds on b from eliminating a between the rows pu a + qu b <= hu (pu >= 0)
    and pl a + ql b <= hl (pl <= 0), with multipliers -pl and pu: alpha b <= beta. Broadcasts."""
    alpha = pu * ql - pl * qu
    size = jnp.abs(pu * ql) + jnp.abs(pl * qu)
    beta = pu * hl - pl * hu
    beta = beta + _RELAX * (jnp.abs(pu * hl) + jnp.abs(pl * hu))
    pos = alpha > _DEGENERATE * size
    neg = alpha < -_DEGENERATE * size
    ratio = _safe_divide(beta, alpha, pos | neg)
    high = jnp.where(pos, ratio, jnp.where(~neg & (beta < 0), -B_CAP, B_CAP))
    low = jnp.where(neg, ratio, -B_CAP)
    return low, high


def per_check(x):
    """[2N + 1, ...] values at the points -> [N, 3, ...] at interval k's checks 2k, 2k + 1, 2k + 2."""
    return jnp.stack([x[0:-1:2], x[1::2], x[2::2]], axis=1)


def stage_rows(m, c, g, lower, upper, speed_cap, ds, extra_c=0.0) -> StageRows:
    """:class:`StageRows` of the force checks lower <= m a + c b + g <= upper and b <= speed_cap.

    m, c, g: [2N + 1, n] coefficients at the points s = 0, ds/2, ds, ... of the n limited
    actuators [N s^2, N s^2, N]. lower, upper: force bounds [N] (finite) at the 3 checks of every
    interval, broadcastable to [N, 3, n] (e.g. [n] per actuator). speed_cap: [2N + 1] bound on
    b = sdot^2 at the points (B_CAP where none). ds: 1 / N. extra_c: added to c at the checks
    (broadcastable to [N, 3, n]; a linearised speed-dependent force).
    """

    theta = jnp.asarray([0.0, 1.0, 2.0], dtype=m.dtype)[None, :, None]
    mk, ck, gk = per_check(m), per_check(c) + extra_c, per_check(g)
    p = mk + theta * ds * ck  # at check theta: b = b_k + theta ds a_k
    q = ck
    hi, lo = upper - gk, lower - gk  # lo <= p a + q b <= hi
    sign = jnp.where(p >= 0, 1.0, -1.0)
    n = p.shape[0]

    def flat(x):
        return x.reshape(n, -1)

    up_p, up_q = flat(jnp.abs(p)), flat(sign * q)
    up_h = flat(jnp.where(sign > 0, hi, -lo))
    low_p, low_q = -up_p, -up_q
    low_h = flat(jnp.where(sign > 0, -lo, hi))
    cap = per_check(speed_cap)  # [N, 3]: b_k + theta ds a_k <= cap (theta = 1, 2 are rows)
    one = jnp.ones((n, 2), dtype=m.dtype)
    up_p = jnp.concatenate([up_p, jnp.asarray([1.0, 2.0], dtype=m.dtype) * ds * one], axis=1)
    up_q = jnp.concatenate([up_q, one], axis=1)
    up_h = jnp.concatenate([up_h, cap[:, 1:]], axis=1)
    return StageRows(up_p, up_q, up_h, low_p, low_q, low_h, jnp.zeros(n, dtype=m.dtype),
                     jnp.minimum(cap[:, 0], B_CAP))


def _static_bounds(up_p, up_q, up_h, low_p, low_q, low_h, b_low, b_high):
    """(low, high) of b_k from one stage's own rows [U], [L]: all upper x lower pairs, and b alone."""
    low, high = _pair_bounds(up_p[:, None], up_q[:, None], up_h[:, None], low_p[None, :],
                             low_q[None, :], low_h[None, :])
    return jnp.maximum(low.max(), b_low), jnp.minimum(high.min(), b_high)


def controllable_sets(rows: StageRows, b_end, ds):
    """Backward pass: (K [N + 1, 2] of (low, high), failed_stage []) with K_N = {b_end}.

    failed_stage: the largest k with K_k empty (-1 when none); sets below it are not meaningful.
    """
    two_ds = 2 * ds

    def step(carry, stage):
        (nxt_low, nxt_high), failed, k = carry
        up_p, up_q, up_h, low_p, low_q, low_h, b_low, b_high = stage
        # The stage's own pairs are computed here, not for all stages at once: per stage they
        # stay in cache, which matters once the pass is vmapped over many paths.
        s_low, s_high = _static_bounds(*stage)
        # b + 2 ds a <= nxt_high (an upper row) against the stage's lower rows, and the stage's
        # upper rows against -(b + 2 ds a) <= -nxt_low (a lower row).
        lo1, hi1 = _pair_bounds(two_ds, 1.0, nxt_high, low_p, low_q, low_h)
        lo2, hi2 = _pair_bounds(up_p, up_q, up_h, -two_ds, -1.0, -nxt_low)
        low = jnp.maximum(jnp.maximum(lo1.max(), lo2.max()), s_low)
        high = jnp.minimum(jnp.minimum(hi1.min(), hi2.min()), s_high)
        empty = low > high + _RELAX * (1.0 + jnp.abs(high))
        high = jnp.maximum(high, low * 0.0)
        low = jnp.clip(low, 0.0, high)
        failed = jnp.where(empty & (failed < 0), k, failed)
        return ((low, high), failed, k - 1), jnp.stack([low, high])

    n = rows.upper_p.shape[0]
    b_end = jnp.asarray(b_end, dtype=rows.upper_p.dtype)
    init = ((b_end, b_end), jnp.asarray(-1), jnp.asarray(n - 1))
    (_, failed, _), sets = jax.lax.scan(step, init, tuple(rows), reverse=True)
    sets = jnp.concatenate([sets, jnp.stack([b_end, b_end])[None]], axis=0)
    return sets, failed


def forward_pass(rows: StageRows, sets, b_start, ds):
    """Greedy forward pass: (b [N + 1], a [N]) from b_0 = b_start (clipped into K_0), each a_k the
    largest that meets stage k's rows with b_k+1 in K_k+1."""
    two_ds = 2 * ds

    def step(b, stage):
        up_p, up_q, up_h, nxt_low, nxt_high = stage
        ok = up_p > 0
        a_rows = jnp.where(ok, _safe_divide(up_h - up_q * b, up_p, ok), jnp.inf).min()
        a_high = jnp.minimum(a_rows, (nxt_high - b) / two_ds)
        b_next = jnp.clip(b + two_ds * a_high, nxt_low, nxt_high)
        return b_next, b_next

    b0 = jnp.clip(jnp.asarray(b_start, dtype=sets.dtype), sets[0, 0], sets[0, 1])
    _, b_rest = jax.lax.scan(step, b0, (rows.upper_p, rows.upper_q, rows.upper_h,
                                        sets[1:, 0], sets[1:, 1]))
    b = jnp.concatenate([b0[None], b_rest])
    return b, (b[1:] - b[:-1]) / two_ds


def duration_of(b, ds):
    """sum 2 ds / (sqrt b_k + sqrt b_k+1) [s] (inf where an interval has b = 0 at both ends)."""
    pos = b > 0
    e = jnp.where(pos, jnp.sqrt(jnp.where(pos, b, 1.0)), 0.0)
    den = e[:-1] + e[1:]
    ok = den > 0
    return jnp.where(ok.all(), jnp.sum(_safe_divide(2 * ds, den, ok)), jnp.inf)


def time_optimal_scaling(m, c, g, lower, upper, speed_cap=None, b_start=0.0, b_end=0.0,
                         extra_c=0.0):
    """Time-optimal b, a of the force checks lower <= m a + c b + g <= upper (:class:`Reachability`).

    m, c, g, lower, upper: [2N + 1, n] at the points s = 0, ds/2, ..., 1 (see :func:`stage_rows`).
    speed_cap: optional [2N + 1] bound on b (velocity limits). b_start, b_end: sdot^2 at s = 0 and
    s = 1 [1/s^2] (0: rest to rest). extra_c: see :func:`stage_rows`.
    """
    n_points = m.shape[0]
    ds = 1.0 / ((n_points - 1) // 2)
    if speed_cap is None:
        speed_cap = jnp.full((n_points,), B_CAP, dtype=m.dtype)
    rows = stage_rows(m, c, g, lower, upper, speed_cap, ds, extra_c)
    sets, failed = controllable_sets(rows, b_end, ds)
    b_start = jnp.asarray(b_start, dtype=m.dtype)
    outside = (b_start < sets[0, 0] - _RELAX * (1 + sets[0, 0])) | (
        b_start > sets[0, 1] + _RELAX * (1 + sets[0, 1]))
    failed = jnp.where((failed < 0) & outside, 0, failed)
    b, a = forward_pass(rows, sets, b_start, ds)
    feasible = failed < 0
    duration = jnp.where(feasible, duration_of(b, ds), jnp.inf)
    return Reachability(b, a, duration, feasible & jnp.isfinite(duration), failed, sets,
                        jnp.asarray(0), jnp.asarray(True))


def check_speeds(b, a, ds):
    """[N, 3] sdot at the checks of a profile: sqrt of b_k, b_k + ds a_k, b_k+1 (safe at 0)."""
    theta = jnp.asarray([0.0, 1.0, 2.0], dtype=b.dtype)
    bb = jnp.maximum(b[:-1, None] + theta * ds * a[:, None], 0.0)
    pos = bb > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, bb, 1.0)), 0.0)


def friction_forces(friction: Friction, speeds):
    """[N, 3, n] friction force at the checks for the speeds sdot [N, 3], without the Coulomb
    term where it is replaced by the +-spread bound."""
    qd = friction.rates * speeds[..., None]
    sure = friction.spread <= 0
    return (jnp.where(sure, friction.coulomb * jnp.tanh(qd / friction.smoothing), 0.0)
            + friction.viscous * qd)


def friction_tangent(friction: Friction, speeds):
    """(force, d force / d b) [N, 3, n] of :func:`friction_forces` at the speeds [N, 3] (b = sdot^2;
    the slope is 0 at rest, where it is unbounded)."""
    moving = speeds > 0
    safe = jnp.where(moving, speeds, 1.0)

    def force(v):
        return friction_forces(friction, v)

    f, df_dv = jax.jvp(force, (safe,), (jnp.ones_like(safe),))
    f = jnp.where(moving[..., None], f, friction_forces(friction, speeds))
    slope = jnp.where(moving[..., None], df_dv / (2 * safe[..., None]), 0.0)
    return f, slope


def time_optimal_scaling_with_friction(m, c, g, lower, upper, friction: Friction, speed_cap=None,
                                       b_start=0.0, b_end=0.0, max_iterations: int = 100,
                                       tolerance: float = 1e-12) -> Reachability:
    """:func:`time_optimal_scaling` with friction, by fixed-point iteration on the speed profile.

    Friction is not affine in (a, b): at every check it is linearised in b at the previous
    profile's speed (:func:`friction_tangent`; starting from the frictionless profile), its
    slope added to c and its offset moved into the bounds, and the profile solved again, at most
    ``max_iterations`` times, until b changes by at most ``tolerance`` times its maximum
    (``converged``). At the fixed point the linearisation is exact at the profile's own speeds,
    so it meets the force limits with its own friction. Where dq_j/ds changes sign on an
    interval the Coulomb term is the bound +-spread. Gradients flow through the last solve only
    (the friction held at the converged speeds).
    """
    ds = 1.0 / ((m.shape[0] - 1) // 2)
    lower = lower + friction.spread
    upper = upper - friction.spread
    if speed_cap is None:
        speed_cap = jnp.full((m.shape[0],), B_CAP, dtype=m.dtype)

    def solve(data, b, a):
        m, c, g, lower, upper, friction, speed_cap, b_start, b_end = data
        speeds = check_speeds(b, a, ds)
        f, slope = friction_tangent(friction, speeds)
        offset = f - slope * (speeds**2)[..., None]  # f(b) ~ f(b_i) + slope (b - b_i)
        return time_optimal_scaling(m, c, g, lower - offset, upper - offset, speed_cap, b_start,
                                    b_end, slope)

    data = (m, c, g, lower, upper, friction, speed_cap, b_start, b_end)
    fixed = jax.lax.stop_gradient(data)  # the loop is not differentiated (while_loop)
    start = time_optimal_scaling(*fixed[:5], *fixed[6:])

    def cond(state):
        _, _, it, change, ok = state
        return (it < max_iterations) & (change > tolerance) & ok

    def body(state):
        b, a, it, _, _ = state
        out = solve(fixed, b, a)
        change = jnp.max(jnp.abs(out.b - b)) / jnp.maximum(jnp.max(out.b), 1e-300)
        return out.b, out.a, it + 1, change, out.feasible

    init = (start.b, start.a, jnp.asarray(0), jnp.asarray(jnp.inf, dtype=m.dtype), start.feasible)
    b, a, it, change, _ = jax.lax.while_loop(cond, body, init)
    out = solve(data, b, a)
    return out._replace(iterations=it + 1, converged=change <= tolerance)


def velocity_cap(rates, max_velocity):
    """[P] bound on b = sdot^2 from |dq_j/ds| sdot <= v_j: min_j v_j^2 / (dq_j/ds)^2 (B_CAP where
    no joint moves). rates: [P, 6] dq_j/ds [m]; max_velocity: [6] (m/s) (inf: no limit)."""
    r2 = rates**2
    v = jnp.broadcast_to(jnp.asarray(max_velocity, dtype=rates.dtype), r2.shape)
    limited = v < B_CAP
    v2 = jnp.where(limited, v, 1.0) ** 2
    ok = limited & (r2 * B_CAP > v2)
    cap = jnp.where(ok, _safe_divide(v2, r2, ok), B_CAP)
    return jnp.minimum(cap.min(axis=-1), B_CAP)


def coulomb_spread(rates, coulomb):
    """[N, 3, n] |coulomb_j| on the intervals where dq_j/ds changes sign or vanishes, else 0 (the
    rule of :func:`trajopt.timing.timing_nlp`). rates: [2N + 1, n] dq_j/ds at the points."""
    per = per_check(rates)
    scale = jnp.abs(rates).max(axis=0) + 1e-300
    switches = (per.min(axis=1) <= 1e-9 * scale) & (per.max(axis=1) >= -1e-9 * scale)
    return jnp.broadcast_to(jnp.where(switches, jnp.abs(coulomb), 0.0)[:, None, :], per.shape)


class BatchTiming(NamedTuple):
    """Result of :func:`batch_minimize_time` for n paths (NumPy arrays, leading axis n).

    duration: [n] minimum time [s] (inf where infeasible). feasible: [n] bool. failed_stage: [n]
    the node whose controllable set is empty (-1: none). valid: [n] bool, every point of the path
    in the workspace and away from singularities; first_invalid: [n] index of the first invalid
    point of the 2N + 1 (-1: none). converged: [n] the friction iteration converged (True without
    friction). iterations: [n] friction iterations. b: [n, N + 1], a: [n, N] the profiles
    [1/s^2]. peak: [n] max |Q_j| at the checks over the limited actuators, friction included [N].
    """

    duration: np.ndarray
    feasible: np.ndarray
    failed_stage: np.ndarray
    valid: np.ndarray
    first_invalid: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    b: np.ndarray
    a: np.ndarray
    peak: np.ndarray

    def reasons(self) -> list[str]:
        """One line per path: "ok", or why it has no time scaling."""
        nodes = self.a.shape[1]
        out = []
        for i in range(self.duration.shape[0]):
            if not self.valid[i]:
                point = int(self.first_invalid[i])
                out.append(f"the path leaves the workspace or meets a singularity at s = "
                           f"{point / (2 * nodes):.4g}")
            elif not self.converged[i]:
                out.append(f"the friction iteration did not converge in {int(self.iterations[i])} "
                           "iterations")
            elif not self.feasible[i]:
                k = int(self.failed_stage[i])
                out.append(f"the force limits admit no motion: the controllable set is empty at "
                           f"node {k} (s = {k / nodes:.4g})")
            else:
                out.append("ok")
        return out


class FastPathDynamics(NamedTuple):
    """m, c, g, joint_rates [P, 6] and valid [P] at P path parameters (see
    :class:`trajopt.path_dynamics.PathDynamics`)."""

    m: jax.Array
    c: jax.Array
    g: jax.Array
    joint_rates: jax.Array
    valid: jax.Array


def _coefficients_soa(robot, pose, d1, d2) -> FastPathDynamics:
    """:class:`FastPathDynamics` from pose, pose', pose'' [..., 6] (any batch shape)."""
    from ttrs_jax.fast_dynamics import inverse_dynamics_soa, stack_components

    from .path_dynamics import frictionless

    def soa(*motions):  # [6, 3, ...]: the three motions side by side, batch as the minor axes
        return jnp.moveaxis(jnp.stack(motions), -1, 0)

    zero = jnp.zeros_like(pose)
    out = inverse_dynamics_soa(frictionless(robot), soa(pose, pose, pose), soa(zero, zero, d1),
                               soa(zero, d1, d2))
    q = jnp.moveaxis(stack_components(out.actuator_forces), 0, -1)  # [3, ..., 6]
    rates = jnp.moveaxis(stack_components(out.actuated_velocities), 0, -1)[2]
    return FastPathDynamics(q[1] - q[0], q[2] - q[0], q[0], rates, out.valid[2] & out.valid[0])


def fast_path_dynamics(robot, path, s) -> FastPathDynamics:
    """:func:`trajopt.path_dynamics.path_dynamics` at the path parameters s [P] through the
    closed-form structure-of-arrays model (:mod:`ttrs_jax.fast_dynamics`, equal to the reference
    to round-off): g = Q(pose, 0, 0), m = Q(pose, 0, pose') - g (Q is affine in pose_ddot),
    c = Q(pose, pose', pose'') - g, joint rates the joint velocities at pose_dot = pose'."""
    from .paths import path_derivatives

    return _coefficients_soa(robot, *jax.vmap(path_derivatives, (None, 0))(path, s))


_BATCH: dict = {}


def _batch_chunk(treedef, nodes: int, actuators: tuple[int, ...], friction: bool):
    """The map_chunked function for one path type and problem size (cached: one compilation)."""
    key = (treedef, nodes, actuators, friction)
    if key not in _BATCH:
        from .paths import path_derivatives

        idx = jnp.asarray(actuators) - 1

        def one(robot, dyn, limits, max_velocity):
            valid = dyn.valid & jnp.all(jnp.isfinite(dyn.m) & jnp.isfinite(dyn.c)
                                        & jnp.isfinite(dyn.g), axis=1)
            clean = jax.tree_util.tree_map(lambda v: jnp.where(valid[:, None], v, 0.0),
                                           (dyn.m, dyn.c, dyn.g, dyn.joint_rates))
            m, c, g, rates = clean
            m, c, g = m[:, idx], c[:, idx], g[:, idx]
            cap = velocity_cap(rates, max_velocity)
            if friction:
                coulomb = robot.coulomb_friction[idx]
                fr = Friction(per_check(rates[:, idx]), coulomb, robot.viscous_friction[idx],
                              robot.friction_smoothing_velocity,
                              coulomb_spread(rates[:, idx], coulomb))
                out = time_optimal_scaling_with_friction(m, c, g, -limits, limits, fr, cap)
            else:
                out = time_optimal_scaling(m, c, g, -limits, limits, cap)
            theta = jnp.asarray([0.0, 1.0, 2.0], dtype=m.dtype)
            bb = out.b[:-1, None] + theta * out.a[:, None] / nodes
            q = per_check(m) * out.a[:, None, None] + per_check(c) * bb[..., None] + per_check(g)
            if friction:
                q = jnp.abs(q + friction_forces(fr, check_speeds(out.b, out.a, 1.0 / nodes))) + fr.spread
            all_valid = valid.all()
            first = jnp.where(all_valid, -1, jnp.argmin(valid))
            return BatchTiming(jnp.where(all_valid, out.duration, jnp.inf), out.feasible & all_valid,
                               out.failed_stage, all_valid, first, out.converged, out.iterations,
                               out.b, out.a, jnp.abs(q).max())

        def chunk(robot, *batched):
            *leaves, limits, max_velocity = batched
            paths = jax.tree_util.tree_unflatten(treedef, leaves)
            s = jnp.linspace(0.0, 1.0, 2 * nodes + 1, dtype=limits.dtype)
            derivatives = jax.vmap(lambda p: jax.vmap(path_derivatives, (None, 0))(p, s))(paths)
            dyn = _coefficients_soa(robot, *derivatives)  # one SoA call for the whole chunk
            return jax.vmap(one, (None, 0, 0, 0))(robot, dyn, limits, max_velocity)

        _BATCH[key] = chunk
    return _BATCH[key]


def batch_minimize_time(robot, paths, force_limits, actuators=(1, 2, 3), nodes: int = 200,
                        velocity_limits=None, *, chunk_size: int | None = None,
                        devices=None) -> BatchTiming:
    """Minimum-time, rest-to-rest time scaling of a batch of paths in one call (:class:`BatchTiming`).

    paths: one path pytree whose leaves have a leading axis n (e.g. n :class:`trajopt.SplinePath`
    with the same number of waypoints, stacked). force_limits: |Q_j| <= Q_max_j [N] on the
    1-based ``actuators``, [n_act] for all paths or [n, n_act] per path. velocity_limits: optional
    |qdot_j| <= v_j [m/s] on q1..q6, [6] or [n, 6]. The paths are streamed through every local
    device in chunks of ``chunk_size`` paths (:func:`ttrs_jax.batch.map_chunked`); each is the
    same computation as :func:`trajopt.minimize_time` with ``method="reachability"`` (the
    coefficients m, c, g computed on the device). Nothing raises for an infeasible or invalid
    path: see ``feasible``, ``valid`` and :meth:`BatchTiming.reasons`.
    """
    from ttrs_jax.batch import map_chunked
    from ttrs_jax.errors import InputError

    actuators = tuple(int(j) for j in actuators)
    if not actuators or any(j < 1 or j > 6 for j in actuators) or len(set(actuators)) != len(actuators):
        raise InputError(f"actuators must be distinct numbers 1..6, got {list(actuators)}")
    if int(nodes) < 2:
        raise InputError(f"nodes must be >= 2, got {nodes}")
    leaves, treedef = jax.tree_util.tree_flatten(paths)
    if not leaves or any(np.ndim(v) < 1 for v in leaves):
        raise InputError("paths: every leaf needs a leading batch axis")
    n = int(np.shape(leaves[0])[0])
    if n < 1 or any(int(np.shape(v)[0]) != n for v in leaves):
        raise InputError("paths: the leaves disagree on the number of paths")
    limits = np.asarray(force_limits, dtype=float)
    limits = np.broadcast_to(limits, (n, len(actuators))) if limits.ndim <= 1 else limits
    if limits.shape != (n, len(actuators)):
        raise InputError(f"force limits: expected [{len(actuators)}] or [{n}, {len(actuators)}], got "
                         f"shape {np.shape(force_limits)}")
    if not np.all(np.isfinite(limits) & (limits > 0)):
        raise InputError("force limits must be finite and > 0")
    vel = np.full(6, np.inf) if velocity_limits is None else np.asarray(velocity_limits, dtype=float)
    vel = np.broadcast_to(vel, (n, 6)) if vel.ndim <= 1 else vel
    if vel.shape != (n, 6) or not np.all(vel > 0) or np.any(np.isnan(vel)):
        raise InputError(f"velocity limits: expected [6] or [{n}, 6] values > 0, got shape "
                         f"{np.shape(velocity_limits)}")
    friction = bool(np.any(np.asarray(robot.coulomb_friction) != 0)
                    or np.any(np.asarray(robot.viscous_friction) != 0))
    fn = _batch_chunk(treedef, int(nodes), actuators, friction)
    if chunk_size is None:
        chunk_size = max(16, (1 << 16) // int(nodes))
    dtype = robot.dtype
    batched = [np.asarray(v) for v in leaves] + [limits, np.minimum(vel, 1e300)]
    return map_chunked(fn, batched, (robot,), chunk_size=chunk_size, devices=devices, dtype=dtype)


def toppra_instance(m, c, g, lower, upper):
    """A TOPP-RA 0.6 instance (``toppra.algorithm.TOPPRA``, seidel solver) whose constraint is
    exactly this module's stage rows p a + q b <= h (:func:`stage_rows` of m, c, g [2N + 1, n]
    and force bounds lower, upper [n]), stage i's rows on its own (u_i, x_i) (collocation), so
    that TOPP-RA solves the same discretised problem: ``compute_parameterization(0, 0)`` then
    returns sdot [N + 1] with sdot^2 = :func:`time_optimal_scaling`'s b. Needs the ``toppra``
    package (imported here only)."""
    import toppra
    from toppra.constraint import LinearConstraint

    n = (np.shape(m)[0] - 1) // 2
    rows = stage_rows(*(jnp.asarray(v) for v in (m, c, g)), jnp.asarray(lower), jnp.asarray(upper),
                      jnp.full(np.shape(m)[0], B_CAP), 1.0 / n)
    p = np.concatenate([rows.upper_p, rows.lower_p], axis=1)
    q = np.concatenate([rows.upper_q, rows.lower_q], axis=1)
    h = np.concatenate([rows.upper_h, rows.lower_h], axis=1)
    zero = np.zeros((1, p.shape[1]))  # TOPP-RA wants N + 1 stages: the last one unconstrained
    p, q, h = (np.concatenate([v, zero]) for v in (p, q, h))
    h[-1] = 1.0

    class StageRows(LinearConstraint):
        def __init__(self):
            super().__init__()
            self.identical = True

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            return p, q, -h, np.eye(p.shape[1]), np.zeros(p.shape[1]), None, None

    grid = np.linspace(0, 1, n + 1)
    dummy = toppra.SplineInterpolator(grid, np.zeros((n + 1, 1)))
    return toppra.algorithm.TOPPRA([StageRows()], dummy, gridpoints=grid, solver_wrapper="seidel")
