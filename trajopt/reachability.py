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
                         extra_c=0.0, *, exact: bool = False):
    """Time-optimal b, a of the force checks lower <= m a + c b + g <= upper (:class:`Reachability`).

    m, c, g, lower, upper: [2N + 1, n] at the points s = 0, ds/2, ..., 1 (see :func:`stage_rows`).
    speed_cap: optional [2N + 1] bound on b (velocity limits). b_start, b_end: sdot^2 at s = 0 and
    s = 1 [1/s^2] (0: rest to rest). extra_c: see :func:`stage_rows`. exact (static): the greedy
    profile polished to the convex optimum (:func:`polish_profile`; several times the cost, and
    the polished profile carries no gradient: differentiate with exact False).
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
    if exact:
        polished, _ = polish_profile(rows, b, ds)
        b = jnp.where(feasible, polished, b)
        a = (b[1:] - b[:-1]) / (2 * ds)
    duration = jnp.where(feasible, duration_of(b, ds), jnp.inf)
    return Reachability(b, a, duration, feasible & jnp.isfinite(duration), failed, sets,
                        jnp.asarray(0), jnp.asarray(True))


def _stage_terms(u, v, ds, alpha, beta, h, t):
    """Per stage k (u = b_k, v = b_k+1; [N] each, rows [N, R]): the barrier objective's value,
    gradient (g_u, g_v) and Hessian (h_uu, h_uv, h_vv) of t 2 ds / (sqrt u + sqrt v) -
    sum_r log(h_r - alpha_r u - beta_r v), analytic (safe at u = 0 or v = 0, which only the
    fixed end speeds take)."""
    su = jnp.sqrt(jnp.maximum(u, 0.0))
    sv = jnp.sqrt(jnp.maximum(v, 0.0))
    S = su + sv
    safe_s = jnp.where(S > 0, S, 1.0)
    pu, pv = su > 0, sv > 0
    iu = jnp.where(pu, 1.0 / jnp.where(pu, su, 1.0), 0.0)
    iv = jnp.where(pv, 1.0 / jnp.where(pv, sv, 1.0), 0.0)
    f = t * 2 * ds / safe_s
    fu, fv = -t * ds * iu / safe_s**2, -t * ds * iv / safe_s**2
    fuu = t * ds * (iu**2 / safe_s**3 + 0.5 * iu**3 / safe_s**2)
    fvv = t * ds * (iv**2 / safe_s**3 + 0.5 * iv**3 / safe_s**2)
    fuv = t * ds * iu * iv / safe_s**3
    slack = h - alpha * u[:, None] - beta * v[:, None]
    ok = slack > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, slack, 1.0), 0.0)
    value = f - jnp.sum(jnp.where(ok, jnp.log(jnp.where(ok, slack, 1.0)), -jnp.inf), axis=1)
    return (value, fu + jnp.sum(alpha * inv, axis=1), fv + jnp.sum(beta * inv, axis=1),
            fuu + jnp.sum((alpha * inv) ** 2, axis=1), fuv + jnp.sum(alpha * beta * inv**2, axis=1),
            fvv + jnp.sum((beta * inv) ** 2, axis=1))


def polish_profile(rows: StageRows, b, ds, outer: int = 9, inner: int = 6):
    """The convex optimum of the minimum-time problem of ``rows``, from a feasible profile b
    [N + 1] (e.g. the greedy one of :func:`forward_pass`), ends fixed: (b [N + 1], improved []).

    Minimises sum 2 ds / (sqrt b_k + sqrt b_k+1) over b_1 .. b_N-1 subject to the stage rows
    (a_k = (b_k+1 - b_k) / (2 ds)) and the node bounds by a log-barrier method: Newton steps on
    a tridiagonal system (every row couples two neighbouring nodes), fraction-to-the-boundary
    and backtracking, the barrier weight raised 10x per outer round until the duality gap is
    1e-10 of the duration. It starts strictly inside, at 0.999 b (a convex combination with rest),
    and returns b unchanged (``improved`` False) where rest does not meet every row strictly
    (a static load at a limit). The greedy profile is already optimal except near zero-inertia
    points, where this closes its O(ds^3) gap. Not differentiated (a stop-gradient).
    """
    rows, b = jax.lax.stop_gradient((rows, b))
    n = rows.upper_p.shape[0]
    p = jnp.concatenate([rows.upper_p, rows.lower_p], axis=1)
    q = jnp.concatenate([rows.upper_q, rows.lower_q], axis=1)
    h = jnp.concatenate([rows.upper_h, rows.lower_h], axis=1)
    beta = p / (2 * ds)
    alpha = q - beta
    # node bounds b_low <= b_k <= b_high of the interior nodes as rows of the stage they start
    interior = jnp.arange(n) > 0
    one = jnp.ones(n, dtype=b.dtype)
    alpha = jnp.concatenate([alpha, jnp.stack([-one, one], axis=1) * interior[:, None]], axis=1)
    beta = jnp.concatenate([beta, jnp.zeros((n, 2), dtype=b.dtype)], axis=1)
    h = jnp.concatenate([h, jnp.stack([jnp.where(interior, -rows.b_low, 1.0),
                                       jnp.where(interior, rows.b_high, 1.0)], axis=1)], axis=1)
    n_rows = alpha.shape[1] * n
    x0 = b.at[1:-1].multiply(1 - 1e-3)
    slack0 = h - alpha * x0[:-1, None] - beta * x0[1:, None]
    start_ok = jnp.all(slack0 > 0) & (n > 1)

    def terms(x, t):
        return _stage_terms(x[:-1], x[1:], ds, alpha, beta, h, t)

    def objective(x, t):
        return jnp.sum(terms(x, t)[0])

    def newton(_, state):
        x, t = state
        _, gu, gv, huu, huv, hvv = terms(x, t)
        grad = gv[:-1] + gu[1:]  # interior nodes 1 .. N-1
        diag = hvv[:-1] + huu[1:]
        off = huv[1:-1]
        lower = jnp.concatenate([jnp.zeros(1, dtype=x.dtype), off])
        upper = jnp.concatenate([off, jnp.zeros(1, dtype=x.dtype)])
        step = jax.lax.linalg.tridiagonal_solve(lower, diag, upper, -grad[:, None])[:, 0]
        dx = jnp.concatenate([jnp.zeros(1, dtype=x.dtype), step, jnp.zeros(1, dtype=x.dtype)])
        ds_rows = -(alpha * dx[:-1, None] + beta * dx[1:, None])
        slack = h - alpha * x[:-1, None] - beta * x[1:, None]
        shrinking = ds_rows < 0
        limit = jnp.where(shrinking, slack / jnp.where(shrinking, -ds_rows, 1.0), jnp.inf).min()
        size = jnp.minimum(1.0, 0.99 * limit)
        base = objective(x, t)
        slope = jnp.dot(grad, step)

        def worse(size):
            return (objective(x + size * dx, t) > base + 1e-4 * size * slope) & (size > 1e-12)

        size = jax.lax.while_loop(worse, lambda size: 0.5 * size, size)
        finite = jnp.all(jnp.isfinite(step))
        return jnp.where(finite, x + size * dx, x), t

    def outer_round(_, state):
        x, t = jax.lax.fori_loop(0, inner, newton, state)
        return x, 10.0 * t

    duration0 = duration_of(b, ds)
    t0 = n_rows / (1e-2 * jnp.where(jnp.isfinite(duration0), duration0, 1.0))
    x, _ = jax.lax.fori_loop(0, outer, outer_round, (x0, t0))
    better = start_ok & jnp.all(jnp.isfinite(x)) & (duration_of(x, ds) < duration0)
    return jnp.where(better, x, b), better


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
                                       tolerance: float = 1e-12,
                                       force_tolerance: float = 1e-6) -> Reachability:
    """:func:`time_optimal_scaling` with friction, by fixed-point iteration on the speed profile.

    Friction is not affine in (a, b): at every check it is linearised in b at the previous
    profile's speed (:func:`friction_tangent`; starting from the frictionless profile), its
    slope added to c and its offset moved into the bounds, and the profile solved again, at most
    ``max_iterations`` times. It stops (``converged``) when b changes by at most ``tolerance``
    times its maximum, or when the linearised friction equals the friction at the new profile's
    own speeds to ``force_tolerance`` times the largest friction force: the profile then meets
    the force limits with its own friction, to that tolerance. (The second test ends the small
    cycles of b that rounding can keep up at a near-degenerate stage while the friction no longer
    changes.) Where dq_j/ds changes sign on an interval the Coulomb term is the bound +-spread.
    Gradients flow through the last solve only (the friction held at the converged speeds).
    """
    ds = 1.0 / ((m.shape[0] - 1) // 2)
    lower = lower + friction.spread
    upper = upper - friction.spread
    if speed_cap is None:
        speed_cap = jnp.full((m.shape[0],), B_CAP, dtype=m.dtype)

    def solve(data, b, a):
        """The profile linearised at (b, a), and whether its friction is the linearised one."""
        m, c, g, lower, upper, friction, speed_cap, b_start, b_end = data
        speeds = check_speeds(b, a, ds)
        f, slope = friction_tangent(friction, speeds)
        offset = f - slope * (speeds**2)[..., None]  # f(b) ~ f(b_i) + slope (b - b_i)
        out = time_optimal_scaling(m, c, g, lower - offset, upper - offset, speed_cap, b_start,
                                   b_end, slope)
        new = check_speeds(out.b, out.a, ds)
        actual = friction_forces(friction, new)
        error = jnp.max(jnp.abs(actual - (offset + slope * (new**2)[..., None])))
        exact = error <= force_tolerance * jnp.maximum(jnp.max(jnp.abs(actual)),
                                                       jnp.finfo(m.dtype).tiny)
        return out, exact & out.feasible

    data = (m, c, g, lower, upper, friction, speed_cap, b_start, b_end)
    fixed = jax.lax.stop_gradient(data)  # the loop is not differentiated (while_loop)
    start = time_optimal_scaling(*fixed[:5], *fixed[6:])

    def settled(out, b):
        """b changed by at most ``tolerance`` of its maximum."""
        return jnp.max(jnp.abs(out.b - b)) <= tolerance * jnp.maximum(jnp.max(out.b), 1e-300)

    def cond(state):
        _, _, it, done, ok = state
        return (it < max_iterations) & ~done & ok

    def body(state):
        b, a, it, _, _ = state
        out, exact = solve(fixed, b, a)
        return out.b, out.a, it + 1, settled(out, b) | exact, out.feasible

    init = (start.b, start.a, jnp.asarray(0), jnp.asarray(False), start.feasible)
    b, a, it, _, _ = jax.lax.while_loop(cond, body, init)
    out, exact = solve(data, b, a)
    return out._replace(iterations=it + 1, converged=exact | settled(out, b))


def profile_forces(m, c, g, b, a, friction: Friction | None = None):
    """[N, 3, n] |Q_j| at the checks of a profile b [N + 1], a [N] as the constraints see them
    (friction at the profile's own speeds, plus the Coulomb bound +-spread where it switches)."""
    n = a.shape[0]
    theta = jnp.asarray([0.0, 1.0, 2.0], dtype=b.dtype)
    bb = b[:-1, None] + theta * a[:, None] / n
    q = per_check(m) * a[:, None, None] + per_check(c) * bb[..., None] + per_check(g)
    if friction is None:
        return jnp.abs(q)
    return jnp.abs(q + friction_forces(friction, check_speeds(b, a, 1.0 / n))) + friction.spread


class PeakScaling(NamedTuple):
    """Result of :func:`minimum_peak_scaling` (all fields vmap with a leading batch axis).

    b: [N + 1], a: [N] the profile of exactly the requested duration [1/s^2]. peak: [] its
    max |Q_j| / w_j at the checks (friction included as the constraints have it). z: [] the
    peak level whose minimum time is the duration (the dual variable). duration_at_limits: []
    the minimum time at the force limits alone [s] (inf: no motion; only evaluated when the
    search reaches them, else inf). feasible: [] bool, a profile of the duration within the
    limits was found. converged: [] bool, z met the tolerance. rounds: [] calls of the
    minimum-time solver (the first round's candidates, solved in one vmapped call, count once).
    multiplier: [] -dz/dT at the optimum (0 where the duration is slack).
    """

    b: jax.Array
    a: jax.Array
    peak: jax.Array
    z: jax.Array
    duration_at_limits: jax.Array
    feasible: jax.Array
    converged: jax.Array
    rounds: jax.Array
    multiplier: jax.Array


PEAK_CANDIDATES = (0.2, 0.3, 0.42, 0.6)
"""Where :func:`minimum_peak_scaling` solves first, in one vmapped call: z_rest + f (z_start -
z_rest) for these f, around where the optimum lies for durations of 1 to 2x the minimum time when
z_start is the sine profile's peak (nearer f = 0 where the static load sets the peak)."""


def minimum_peak_scaling(m, c, g, weights, q_max, duration, z_start=None, speed_cap=None,
                         friction: Friction | None = None, rtol: float = 1e-7,
                         max_rounds: int = 60, *, exact: bool = False,
                         candidates: tuple = PEAK_CANDIDATES) -> PeakScaling:
    """Rest-to-rest profile of ``duration`` [s] minimising max |Q_j| / w_j by the dual
    (:class:`PeakScaling`).

    Minimum time T(z) at the limits |Q_j| <= min(z w_j, q_max_j) falls monotonically with z, so
    the optimal peak is the root of phi(z) = duration^2 / T(z)^2 - 1 (-1 where no motion exists;
    phi is linear in z without gravity, and nearly so with it). The first round solves at
    several z at once (``candidates``, one vmapped call, which costs less than as many single
    solves); later rounds solve at the inverse quadratic interpolant of phi through the three
    points nearest the root (a secant through z_rest, where phi = -1, while only one is known).
    A step outside the bracket, or one that did not halve |phi|, is replaced by bisection, which
    also handles a jump of phi (a static load sets the peak and the duration is slack). Every
    solved z gives a profile of exactly ``duration`` by scaling b and a by (T(z) / duration)^2;
    the one with the smallest peak within q_max (and the speed cap) is returned.

    m, c, g: [2N + 1, n] (see :func:`stage_rows`). weights: [n] > 0. q_max: [n] force limits
    (inf: none). duration: [] T > 0. z_start: [] > 0, an upper estimate of the peak, e.g. that
    of any profile of this duration (None: the peak of s(t) = (1 - cos(pi t / T)) / 2, friction
    included). speed_cap, friction: see :func:`time_optimal_scaling` and
    :func:`time_optimal_scaling_with_friction`. exact (static): every minimum time is the convex
    optimum (:func:`polish_profile`; without friction only). candidates (static): fractions f of
    the first round (see :data:`PEAK_CANDIDATES`; ``(1.0,)`` solves once at z_start). Stops when
    |phi| <= rtol, when the bracket is narrower than rtol z, or when a step that cut |phi| at
    least tenfold is followed by a predicted step below rtol z (the secant regime, where the
    step bounds the error); rtol is at least 50 machine epsilons.
    """
    dtype = m.dtype
    rtol = max(rtol, 50 * float(jnp.finfo(dtype).eps))  # float32: phi is known to ~1e-7
    duration = jnp.asarray(duration, dtype=dtype)
    q_max = jnp.asarray(q_max, dtype=dtype)
    limited = jnp.isfinite(q_max)
    z_cap = jnp.where(limited, q_max / weights, jnp.inf).max()  # above it the limits are q_max
    z_cap = jnp.where(limited.any(), z_cap, jnp.inf)
    n_nodes = (m.shape[0] - 1) // 2
    cap_points = None if speed_cap is None else jnp.minimum(speed_cap, B_CAP)
    inf = jnp.asarray(jnp.inf, dtype=dtype)

    def evaluate(z):
        upper = jnp.minimum(z * weights, q_max)
        if friction is None:
            out = time_optimal_scaling(m, c, g, -upper, upper, speed_cap, exact=exact)
        else:
            out = time_optimal_scaling_with_friction(m, c, g, -upper, upper, friction, speed_cap)
        ok = out.feasible & out.converged
        t = jnp.where(ok, out.duration, jnp.inf)
        phi = jnp.where(ok, (duration / jnp.where(ok, t, 1.0)) ** 2, 0.0) - 1.0
        scale = jnp.where(ok, (jnp.where(ok, t, duration) / duration) ** 2, 0.0)
        b, a = out.b * scale, out.a * scale
        forces = profile_forces(m, c, g, b, a, friction)
        within = jnp.all(forces <= q_max * (1 + 1e-9))
        if cap_points is not None:  # a profile sped up (scale > 1) may pass the speed cap
            points = jnp.stack([b[:-1], b[:-1] + a / n_nodes], axis=1).reshape(-1)
            within &= jnp.all(jnp.append(points, b[-1]) <= cap_points * (1 + 1e-9))
        peak = jnp.where(ok & within, (forces / weights).max(), jnp.inf)
        return phi, t, b, a, peak

    def next_guess(near_z, near_f, z_cur):
        """The interpolated root of phi and whether it is one (False: no usable points)."""
        valid = jnp.isfinite(near_f)
        f0, f1, f2 = near_f
        z0, z1, z2 = near_z
        distinct = (f0 != f1) & (f0 != f2) & (f1 != f2)

        def ratio(num, den):
            return num / jnp.where(den != 0, den, 1.0)

        quadratic = (z0 * ratio(f1 * f2, (f0 - f1) * (f0 - f2))
                     + z1 * ratio(f0 * f2, (f1 - f0) * (f1 - f2))
                     + z2 * ratio(f0 * f1, (f2 - f0) * (f2 - f1)))
        secant = z1 - f1 * ratio(z1 - z0, f1 - f0)
        anchor = z_rest + (z0 - z_rest) * ratio(1.0, 1.0 + f0)  # through (z_rest, -1)
        use_q = valid.all() & distinct
        use_s = valid[1] & (f0 != f1)
        guess = jnp.where(use_q, quadratic, jnp.where(use_s, secant, anchor))
        usable = valid[0] & jnp.isfinite(guess)
        return jnp.where(usable, guess, z_cur), usable

    def update(state, z, phi, t, b, a, peak):
        (z_lo, z_hi, near_z, near_f, _, f_cur, _, best, t_cap, rounds) = state
        better = peak < best[2]
        best = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old),
                                      (b, a, peak, z), best)
        z_lo = jnp.where(phi < 0, jnp.maximum(z_lo, z), z_lo)
        z_hi = jnp.where(phi >= 0, jnp.minimum(z_hi, z), z_hi)
        t_cap = jnp.where(z >= z_cap, t, t_cap)
        # keep the three solved points (phi > -1) with the smallest |phi|, nearest first
        all_z = jnp.append(near_z, z)
        all_f = jnp.append(near_f, jnp.where(phi > -1, phi, jnp.inf))
        order = jnp.argsort(jnp.abs(all_f))[:3]
        return (z_lo, z_hi, all_z[order], all_f[order], z, phi, f_cur, best, t_cap, rounds + 1)

    def stop(state):
        z_lo, z_hi, near_z, near_f, z_cur, f_cur, f_prev, *_ = state
        guess, usable = next_guess(near_z, near_f, z_cur)
        fast = jnp.abs(f_cur) <= 0.1 * jnp.abs(f_prev)
        settled = usable & fast & (jnp.abs(guess - z_cur) <= rtol * z_cur)
        narrow = jnp.isfinite(z_hi) & (z_hi - z_lo <= rtol * z_hi)  # no feasible z yet: not narrow
        return (jnp.abs(f_cur) <= rtol) | narrow | settled

    def cond(state):
        z_cur, f_cur, rounds = state[4], state[5], state[9]
        stuck = (f_cur < 0) & (z_cur >= z_cap)  # even the force limits are too slow
        return ~stop(state) & ~stuck & (rounds < max_rounds)

    def body(state):
        z_lo, z_hi, near_z, near_f, z_cur, f_cur, f_prev, *_ = state
        guess, usable = next_guess(near_z, near_f, z_cur)
        slow = jnp.abs(f_cur) > 0.5 * jnp.abs(f_prev)
        bracketed = jnp.isfinite(z_hi)
        # no feasible z yet: extrapolate upward, at least 1.25x and at most 8x per round
        top = jnp.maximum(z_cur, near_z[0])
        up = jnp.clip(jnp.where(usable, guess, 4 * top), 1.25 * top, 8 * top)
        inside = usable & (guess > z_lo) & (guess < z_hi) & ~slow
        z = jnp.where(bracketed, jnp.where(inside, guess, 0.5 * (z_lo + z_hi)),
                      jnp.minimum(up, z_cap))
        return update(state, z, *evaluate(z))

    if z_start is None:
        s = jnp.linspace(0.0, 1.0, n_nodes + 1, dtype=dtype)
        b_sine = (jnp.pi / duration) ** 2 * s * (1 - s)
        a_sine = jnp.diff(b_sine) * n_nodes / 2
        z_start = (profile_forces(m, c, g, b_sine, a_sine, friction) / weights).max()
    # Below the static peak no motion exists (phi = -1): the bracket's lower end.
    rest = jnp.abs(per_check(g)) + (0.0 if friction is None else friction.spread)
    z_rest = (rest / weights).max()
    z_top = jnp.maximum(jnp.asarray(z_start, dtype=dtype), 1.01 * z_rest)
    first = jnp.minimum(z_rest + jnp.asarray(candidates, dtype=dtype) * (z_top - z_rest), z_cap)
    first = jnp.maximum(first, 1.001 * z_rest)
    best0 = (jnp.zeros(n_nodes + 1, dtype=dtype), jnp.zeros(n_nodes, dtype=dtype), inf,
             jnp.zeros((), dtype=dtype))
    state = (z_rest, inf, jnp.full(3, z_rest, dtype=dtype), jnp.full(3, inf), z_rest,
             -jnp.ones((), dtype=dtype), inf, best0, inf, jnp.asarray(0))
    results = jax.vmap(evaluate)(first)
    for i in range(len(candidates)):
        state = update(state, first[i], *(v[i] for v in results))
    # The round counts once; it continues from the candidate nearest the root (none solved:
    # upward from the largest), and "slow" compares with the second nearest.
    z_lo, z_hi, near_z, near_f, *_, best, t_cap, _ = state
    solved = jnp.isfinite(near_f[0])
    state = (z_lo, z_hi, near_z, near_f, jnp.where(solved, near_z[0], first.max()),
             jnp.where(solved, near_f[0], -1.0), near_f[1], best, t_cap, jnp.asarray(1))
    state = jax.lax.while_loop(cond, body, state)
    z_lo, z_hi, near_z, near_f, z_cur, f_cur, f_prev, best, t_cap, rounds = state
    b, a, peak, z_best = best
    converged = stop(state)
    # -dz/dT = 2 / (T dphi/dz) at the root (phi = T^2 / T(z)^2 - 1); 0 when the root is a jump
    slope = (near_f[1] - near_f[0]) / jnp.where(near_z[1] != near_z[0], near_z[1] - near_z[0], 1.0)
    active = converged & (slope > 0) & jnp.isfinite(slope) & (near_f[0] > -1)
    multiplier = jnp.where(active, 2.0 / (duration * jnp.where(active, slope, 1.0)), 0.0)
    return PeakScaling(b, a, peak, z_best, t_cap, jnp.isfinite(peak), converged, rounds,
                       multiplier)


def differentiable_minimum_peak(m, c, g, weights, duration, speed_cap=None, **search):
    """The optimal peak z* of :func:`minimum_peak_scaling` (no force limits, no friction) as a
    differentiable function of m, c, g, weights and the duration (a [] array).

    The search's loop is not differentiated. Instead z* is returned through one Newton step on
    T(z) = duration, z* - (T(z*) - duration) / T'(z*), with T'(z*) held constant: its value is
    z* to the search's tolerance and its derivative is the implicit one,
    dz*/dtheta = -(dT/dtheta) / (dT/dz). Where the duration is slack the peak is the static
    load's, differentiated as such. It costs one more minimum-time solve and its derivative;
    call :func:`minimum_peak_scaling` when no gradient is needed.
    """
    fixed = jax.lax.stop_gradient((m, c, g, weights, duration, speed_cap))
    n = m.shape[1]
    out = minimum_peak_scaling(*fixed[:4], jnp.full(n, jnp.inf, dtype=m.dtype), fixed[4], None,
                               fixed[5], **search)
    z = jax.lax.stop_gradient(out.z)

    def time_at(z, m, c, g, weights):
        upper = z * weights
        return time_optimal_scaling(m, c, g, -upper, upper, speed_cap).duration

    _, slope = jax.jvp(lambda z: time_at(z, *fixed[:4]), (z,), (jnp.ones_like(z),))
    active = out.feasible & (out.multiplier > 0) & (slope < 0)
    safe = jnp.where(active, jax.lax.stop_gradient(slope), -1.0)
    newton = z - (time_at(z, m, c, g, weights) - duration) / safe
    static = (jnp.abs(per_check(g)) / weights).max()  # a slack duration: the static load's peak
    return jnp.where(out.feasible, jnp.where(active, newton, static), jnp.inf)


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
