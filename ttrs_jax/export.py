# ruff: noqa: E501  (the C templates keep their signatures on one line, as the header shows them)
"""C code of the closed-form model for a robot's controller: the same equations, generated as C99.

The closed-form inverse dynamics (:mod:`ttrs_jax.fast_dynamics`, :mod:`ttrs_jax.fast_joint_space`)
is traced once for one sample with the robot's numbers folded in. Its jaxpr is translated primitive
by primitive (:func:`evaluate_jaxpr`) into CasADi SX scalars, which CasADi generates as C. Every
equation whose inputs are robot constants only is evaluated by JAX itself at translation time, so
the C code does exactly the model's per-sample arithmetic. A primitive the translator does not
know raises :class:`UnsupportedPrimitiveError` naming it; it never produces code silently.

:func:`export_c` writes ``<prefix>_model.c``, ``<prefix>_model.h`` and a ``README`` (signatures
there and in :data:`C_API`): the pose form, the joint-space form (forward kinematics by a fixed
number of damped Newton steps, cold or warm-started from the caller's passive angles), and the
forward kinematics. Every function returns a :class:`ValidityCode`, 0 when the sample is valid
(the ``valid`` rule of :class:`ttrs_jax.dynamics.InverseDynamicsResult`). The generated code has no
heap allocation, no mutable static state and no globals beyond its functions: work arrays are
on the caller's stack, so it is reentrant.

CasADi is imported only by the functions that need it (``import ttrs_jax`` needs jax and numpy).
"""

from __future__ import annotations

import enum
import os
import shutil
import tempfile
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import MIN_CONDITIONING, InverseDynamicsResult
from .errors import InputError
from .fast_dynamics import chain_kinematics_soa, dynamics_from_chains_soa
from .fast_joint_space import inverse_dynamics_from_joints_soa, passive_joints_soa
from .io import atomic_outputs, check_output_folder
from .kinematics import MIN_ROD_SINE, payload_weights, platform_point_offsets
from .robot import Robot, load_robot
from .rotations import triad

DEFAULT_FK_ITERATIONS = 30
"""Newton steps of the cold-started forward kinematics (as :func:`ttrs_jax.forward_kinematics`)."""

DEFAULT_WARM_ITERATIONS = 4
"""Newton steps of the warm-started joint-space form (start: the last converged passive angles)."""


class ValidityCode(enum.IntEnum):
    """Return code of every generated C function (and of :func:`validity_code`); 0 is valid.

    Checked in this order, the first that applies is returned.
    """

    OK = 0
    NONFINITE_INPUT = 5
    NO_ASSEMBLY = 4
    UNREACHABLE = 1
    ROD_HORIZONTAL = 2
    SINGULAR = 3

    @property
    def message(self) -> str:
        return _MESSAGES[self]


_MESSAGES = {
    ValidityCode.OK: "valid",
    ValidityCode.NONFINITE_INPUT: "an input is NaN or infinite",
    ValidityCode.NO_ASSEMBLY: "forward kinematics did not converge (no assembly with rods up near the guess)",
    ValidityCode.UNREACHABLE: "unreachable: a guiding point is out of reach of its rod",
    ValidityCode.ROD_HORIZONTAL: f"a rod is within sin u < {MIN_ROD_SINE:g} of horizontal or past it",
    ValidityCode.SINGULAR: f"singular multiplier system (conditioning < {MIN_CONDITIONING:g})",
}


def _code(finite, converged, reachable, min_rod_sine, conditioning):
    """ValidityCode as an int32 array from its ingredients (first failing check wins)."""
    code = jnp.where(conditioning >= MIN_CONDITIONING, ValidityCode.OK, ValidityCode.SINGULAR)
    code = jnp.where(min_rod_sine >= MIN_ROD_SINE, code, ValidityCode.ROD_HORIZONTAL)
    code = jnp.where(reachable, code, ValidityCode.UNREACHABLE)
    code = jnp.where(converged, code, ValidityCode.NO_ASSEMBLY)
    return jnp.where(finite, code, ValidityCode.NONFINITE_INPUT).astype(jnp.int32)


def validity_code(result: InverseDynamicsResult, inputs_finite=True, converged=True) -> jax.Array:
    """The :class:`ValidityCode` [] int32 of a reference result (:func:`ttrs_jax.inverse_dynamics_detailed`
    or :func:`ttrs_jax.inverse_dynamics_from_joints`): 0 exactly where ``result.valid``.
    ``inputs_finite``: the inputs were all finite; ``converged``: the forward kinematics that gave
    the joints converged (:class:`ttrs_jax.ForwardKinematics` ``.converged``)."""
    state = result.joint_state
    return _code(inputs_finite, converged, state.reachable, jnp.min(state.rod_sines), result.conditioning)


# --- jaxpr translator ---------------------------------------------------------------------------


class UnsupportedPrimitiveError(NotImplementedError):
    """The jaxpr has a primitive (or a use of one) that the translator cannot express exactly."""


class NumpyBackend:
    """Per-sample values as NumPy arrays [N] (one vectorised NumPy operation per primitive)."""

    add, sub, mul, div = np.add, np.subtract, np.multiply, np.divide
    max, min, pow, atan2, rem = np.maximum, np.minimum, np.power, np.arctan2, np.fmod
    neg, abs, sign, floor, ceil = np.negative, np.abs, np.sign, np.floor, np.ceil
    sin, cos, tan, asin, acos, atan = np.sin, np.cos, np.tan, np.arcsin, np.arccos, np.arctan
    sinh, cosh, tanh, exp, log, log1p, expm1 = np.sinh, np.cosh, np.tanh, np.exp, np.log, np.log1p, np.expm1
    sqrt, is_finite = np.sqrt, np.isfinite
    lt, gt, ge, le, eq, ne = np.less, np.greater, np.greater_equal, np.less_equal, np.equal, np.not_equal
    logic_and, logic_or, logic_not = np.logical_and, np.logical_or, np.logical_not

    @staticmethod
    def if_else(pred, a, b):
        return np.where(pred, a, b)

    @staticmethod
    def lift(x):
        return x


class CasadiBackend:
    """Per-sample values as CasADi SX scalars (then generated as C by :func:`export_c`).

    Equal to JAX for finite values. NaN is not propagated as in JAX (``max``/``min`` are C's
    ``fmax``/``fmin``, and CasADi folds ``x == x`` to 1 and ``0 * x`` to 0): the exported functions
    test their inputs for NaN and infinity first (:attr:`ValidityCode.NONFINITE_INPUT`).
    """

    def __init__(self):
        import casadi as ca

        self.ca = ca
        self.add = lambda a, b: a + b
        self.sub = lambda a, b: a - b
        self.mul = lambda a, b: a * b
        self.div = lambda a, b: a / b
        self.pow = lambda a, b: a**b
        self.neg = lambda a: -a
        self.max, self.min, self.atan2, self.rem = ca.fmax, ca.fmin, ca.atan2, ca.fmod
        self.abs, self.sign, self.floor, self.ceil = ca.fabs, ca.sign, ca.floor, ca.ceil
        self.sin, self.cos, self.tan, self.asin, self.acos, self.atan = (
            ca.sin, ca.cos, ca.tan, ca.asin, ca.acos, ca.atan)
        self.sinh, self.cosh, self.tanh, self.exp, self.log = ca.sinh, ca.cosh, ca.tanh, ca.exp, ca.log
        self.log1p, self.expm1 = ca.log1p, ca.expm1
        self.sqrt = ca.sqrt
        self.lt = lambda a, b: a < b
        self.gt = lambda a, b: a > b
        self.ge = lambda a, b: a >= b
        self.le = lambda a, b: a <= b
        self.eq = lambda a, b: a == b
        self.ne = lambda a, b: a != b
        self.logic_and, self.logic_or, self.logic_not = ca.logic_and, ca.logic_or, ca.logic_not

    def is_finite(self, x):  # |x| < inf: false for NaN and +-inf (CasADi folds x == x to 1)
        return self.ca.fabs(x) < self.ca.inf

    def if_else(self, pred, a, b):
        return self.ca.if_else(pred, a, b)

    def lift(self, x):  # NumPy scalars must not meet SX (NumPy would build object arrays)
        if isinstance(x, (np.ndarray, np.generic)):
            if np.size(x) != 1:
                raise UnsupportedPrimitiveError(f"non-scalar constant {np.shape(x)} in a per-sample expression")
            return float(np.asarray(x).reshape(()))
        return x


class _Complex(NamedTuple):
    """A per-sample complex number as its two real parts (``lax.complex`` packs pairs)."""

    re: Any
    im: Any


_BINARY = {"add": "add", "sub": "sub", "mul": "mul", "div": "div", "max": "max", "min": "min",
           "pow": "pow", "atan2": "atan2", "rem": "rem", "lt": "lt", "gt": "gt", "ge": "ge",
           "le": "le", "eq": "eq", "ne": "ne"}
_UNARY = {"neg": "neg", "abs": "abs", "sign": "sign", "floor": "floor", "ceil": "ceil", "sin": "sin",
          "cos": "cos", "tan": "tan", "asin": "asin", "acos": "acos", "atan": "atan", "sinh": "sinh",
          "cosh": "cosh", "tanh": "tanh", "exp": "exp", "log": "log", "log1p": "log1p",
          "expm1": "expm1", "sqrt": "sqrt", "is_finite": "is_finite"}
_LOGICAL = {"and": "logic_and", "or": "logic_or"}
_PASS_THROUGH = {"stop_gradient", "squeeze", "reshape", "copy", "copy_p", "broadcast_in_dim",
                 "reduce_and", "reduce_or", "reduce_max", "reduce_min", "reduce_sum"}
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
          "remat": "jaxpr", "checkpoint": "jaxpr"}
_MAX_WHILE_STEPS = 100_000

SUPPORTED_PRIMITIVES = frozenset(
    set(_BINARY) | set(_UNARY) | set(_LOGICAL) | _PASS_THROUGH | set(_CALLS)
    | {"not", "integer_pow", "square", "rsqrt", "round", "clamp", "select_n", "convert_element_type",
       "complex", "real", "imag", "cond", "scan", "while", "optimization_barrier"}
)
"""Primitives :func:`evaluate_jaxpr` translates on per-sample values (constants: any primitive)."""


def _dtype(var):
    return np.dtype(var.aval.dtype)


def _kind(dtype) -> str:
    return "b" if dtype == np.bool_ else dtype.kind  # b, i, u, f, c


def _select(ops, index, cases):
    """cases[index] for a per-sample boolean or integer index (clamped into range, as lax.cond)."""
    if len(cases) == 1:
        return cases[0]

    def pick(a, b, pred):  # pred ? a : b, componentwise for complex pairs
        if isinstance(a, _Complex) or isinstance(b, _Complex):
            a, b = (x if isinstance(x, _Complex) else _Complex(x, 0.0) for x in (a, b))
            return _Complex(ops.if_else(pred, a.re, b.re), ops.if_else(pred, a.im, b.im))
        return ops.if_else(pred, a, b)

    out = cases[-1]
    for k in range(len(cases) - 2, -1, -1):
        out = pick(cases[k], out, ops.le(index, float(k)))
    return out


def _round(ops, x, method):
    """lax.round exactly: f = floor(x), d = x - f (exact); ties to even or away from zero."""
    f = ops.floor(x)
    d = ops.sub(x, f)
    up = ops.add(f, 1.0)
    if int(method) == 1:  # TO_NEAREST_EVEN
        even = ops.eq(ops.mul(ops.floor(ops.mul(f, 0.5)), 2.0), f)  # exact; fmod is a slow call
        tie = ops.if_else(even, f, up)
    else:  # AWAY_FROM_ZERO
        tie = ops.if_else(ops.ge(x, 0.0), up, f)
    return ops.if_else(ops.gt(d, 0.5), up, ops.if_else(ops.lt(d, 0.5), f, tie))


def _convert(ops, x, source, target, name):
    s, t = _kind(source), _kind(target)
    if source == target or (s in "biu" and t in "iuf") or (s == "f" and t == "f" and source == target):
        return x
    if s == "f" and t == "f":
        raise UnsupportedPrimitiveError(
            f"primitive {name}: {source} -> {target} on per-sample values (mixed precision)")
    if s in "iuf" and t == "b":
        return ops.ne(x, 0.0)
    if s == "f" and t in "iu":  # truncation toward zero
        return ops.if_else(ops.lt(x, 0.0), ops.ceil(x), ops.floor(x))
    raise UnsupportedPrimitiveError(f"primitive {name}: {source} -> {target} on per-sample values")


def _unsupported(eqn, why=""):
    shapes = ", ".join(str(v.aval) for v in eqn.invars)
    return UnsupportedPrimitiveError(
        f"primitive {eqn.primitive.name!r} ({shapes}) on per-sample values is not translated{why}; "
        f"supported: {', '.join(sorted(SUPPORTED_PRIMITIVES))}"
    )


def _translate_eqn(eqn, vals, flags, ops):
    """Outputs (a list) of one equation with at least one per-sample input."""
    name = eqn.primitive.name
    params = eqn.params
    if name in _CALLS:
        closed = params.get(_CALLS[name])
        if closed is None:
            raise _unsupported(eqn, " (no traced body)")
        return _evaluate(closed.jaxpr, closed.consts, vals, flags, ops)
    if name == "cond":
        branches = params["branches"]
        if not flags[0]:  # a constant predicate (e.g. a robot constant): one branch
            k = int(np.clip(np.asarray(vals[0]), 0, len(branches) - 1))
            return _evaluate(branches[k].jaxpr, branches[k].consts, vals[1:], flags[1:], ops)
        results = [_evaluate(b.jaxpr, b.consts, vals[1:], flags[1:], ops) for b in branches]
        index = ops.lift(vals[0])
        return [_select(ops, index, [_lift_any(ops, r[j]) for r in results]) for j in range(len(results[0]))]
    if name == "scan":
        return _scan(eqn, vals, flags, ops)
    if name == "while":
        return _while(eqn, vals, flags, ops)
    if name == "optimization_barrier":
        return list(vals)

    for v in eqn.outvars:
        if v.aval.shape != ():
            raise _unsupported(eqn, f" (non-scalar output {v.aval})")
    if name == "complex":
        return [_Complex(ops.lift(vals[0]), ops.lift(vals[1]))]
    if name in ("real", "imag"):
        z = vals[0]
        if not isinstance(z, _Complex):
            raise _unsupported(eqn, " (not a packed pair)")
        return [z.re if name == "real" else z.im]
    if any(isinstance(x, _Complex) for x in vals):
        if name in _PASS_THROUGH:
            return [vals[0]]
        raise _unsupported(eqn, " (complex arithmetic)")
    for v in list(eqn.invars) + list(eqn.outvars):
        if _kind(_dtype(v)) not in "biuf":
            raise _unsupported(eqn, f" (dtype {_dtype(v)})")
    x = [ops.lift(a) for a in vals]
    if name in _BINARY:
        if name in ("div", "rem") and any(_kind(_dtype(v)) in "iu" for v in eqn.invars):
            raise _unsupported(eqn, " (integer division)")
        return [getattr(ops, _BINARY[name])(*x)]
    if name in _UNARY:
        return [getattr(ops, _UNARY[name])(x[0])]
    if name in _LOGICAL or name == "not":
        if any(_dtype(v) != np.bool_ for v in eqn.invars):
            raise _unsupported(eqn, " (bitwise on integers)")
        return [ops.logic_not(x[0])] if name == "not" else [getattr(ops, _LOGICAL[name])(*x)]
    if name == "integer_pow":
        y = int(params["y"])
        power = ops.pow(x[0], float(abs(y))) if abs(y) > 1 else x[0]
        if y == 0:
            return [ops.add(ops.mul(x[0], 0.0), 1.0)]
        return [ops.div(1.0, power) if y < 0 else power]
    if name == "square":
        return [ops.mul(x[0], x[0])]
    if name == "rsqrt":
        return [ops.div(1.0, ops.sqrt(x[0]))]
    if name == "round":
        return [_round(ops, x[0], params["rounding_method"])]
    if name == "clamp":  # clamp(lo, x, hi)
        return [ops.min(ops.max(x[1], x[0]), x[2])]
    if name == "select_n":
        return [_select(ops, x[0], x[1:])]
    if name == "convert_element_type":
        return [_convert(ops, x[0], _dtype(eqn.invars[0]), _dtype(eqn.outvars[0]), name)]
    if name in _PASS_THROUGH:
        if eqn.invars[0].aval.shape != ():
            raise _unsupported(eqn, " (non-scalar input)")
        return [x[0]]
    raise _unsupported(eqn)


def _lift_any(ops, x):
    """``ops.lift`` of a value that may be a packed complex pair."""
    return _Complex(ops.lift(x.re), ops.lift(x.im)) if isinstance(x, _Complex) else ops.lift(x)


def _scan(eqn, vals, flags, ops):
    p = eqn.params
    n_consts, n_carry = p["num_consts"], p["num_carry"]
    xs_flags = flags[n_consts + n_carry:]
    body = p["jaxpr"]
    if any(xs_flags) or len(body.jaxpr.outvars) != n_carry:
        raise _unsupported(eqn, " (per-sample scanned inputs or stacked outputs)")
    consts, carry = vals[:n_consts], list(vals[n_consts:n_consts + n_carry])
    carry_flags = list(flags[n_consts:n_consts + n_carry])
    xs = vals[n_consts + n_carry:]
    steps = range(p["length"] - 1, -1, -1) if p["reverse"] else range(p["length"])
    for i in steps:
        args = consts + carry + [np.asarray(a)[i] for a in xs]
        out, out_flags = _evaluate_flags(body.jaxpr, body.consts, args,
                                         flags[:n_consts] + carry_flags + [False] * len(xs), ops)
        carry, carry_flags = out, out_flags
    return carry, carry_flags


def _while(eqn, vals, flags, ops):
    p = eqn.params
    nc, nb = p["cond_nconsts"], p["body_nconsts"]
    cond, body = p["cond_jaxpr"], p["body_jaxpr"]
    cond_consts, body_consts = vals[:nc], vals[nc:nc + nb]
    carry, carry_flags = list(vals[nc + nb:]), list(flags[nc + nb:])
    for _ in range(_MAX_WHILE_STEPS):
        (go,), (go_flag,) = _evaluate_flags(cond.jaxpr, cond.consts, cond_consts + carry,
                                            flags[:nc] + carry_flags, ops)
        if go_flag:
            raise _unsupported(eqn, " (loop condition depends on the sample)")
        if not bool(np.asarray(go)):
            return carry, carry_flags
        carry, carry_flags = _evaluate_flags(body.jaxpr, body.consts, body_consts + carry,
                                             flags[nc:nc + nb] + carry_flags, ops)
    raise _unsupported(eqn, f" (more than {_MAX_WHILE_STEPS} iterations)")


def _evaluate_flags(jaxpr, consts, args, symbolic, ops):
    from jax.extend.core import Literal

    env, sym = {}, set()

    def read(v):
        return v.val if isinstance(v, Literal) else env[v]

    def is_sym(v):
        return not isinstance(v, Literal) and v in sym

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = c
    for v, a, s in zip(jaxpr.invars, args, symbolic, strict=True):
        env[v] = a
        if s:
            sym.add(v)
    for eqn in jaxpr.eqns:
        vals = [read(v) for v in eqn.invars]
        flags = [is_sym(v) for v in eqn.invars]
        if not any(flags):  # robot constants: JAX evaluates them once
            out = eqn.primitive.bind(*vals, **eqn.params)
            outs = [np.asarray(o) for o in (out if eqn.primitive.multiple_results else [out])]
            out_flags = [False] * len(outs)
        else:
            result = _translate_eqn(eqn, vals, flags, ops)
            if isinstance(result, tuple):  # loops report which carries are per-sample
                outs, out_flags = result
            else:
                outs, out_flags = result, [True] * len(result)
        for v, o, f in zip(eqn.outvars, outs, out_flags, strict=True):
            env[v] = o
            if f:
                sym.add(v)
    return [read(v) for v in jaxpr.outvars], [is_sym(v) for v in jaxpr.outvars]


def _evaluate(jaxpr, consts, args, symbolic, ops):
    return _evaluate_flags(jaxpr, consts, args, symbolic, ops)[0]


def evaluate_jaxpr(closed_jaxpr, args: Sequence, ops, symbolic: Sequence[bool] | None = None) -> list:
    """Outputs of a closed jaxpr evaluated on backend values, primitive by primitive.

    ``args``: one value per input (backend values: NumPy arrays [N] for :class:`NumpyBackend`,
    SX scalars for :class:`CasadiBackend`); ``symbolic[k]`` says whether args[k] is a per-sample
    backend value (default: all) or a constant. Equations on constants only are evaluated by JAX
    (any primitive); those on per-sample values must be scalar and in
    :data:`SUPPORTED_PRIMITIVES`, else :class:`UnsupportedPrimitiveError` names the primitive.
    Loops with a constant trip count are unrolled; a ``cond`` on a per-sample predicate evaluates
    every branch and selects. Packed complex pairs are unpacked.
    """
    symbolic = [True] * len(args) if symbolic is None else list(symbolic)
    outs = _evaluate(closed_jaxpr.jaxpr, closed_jaxpr.consts, list(args), symbolic, ops)
    for k, o in enumerate(outs):
        if isinstance(o, _Complex):
            raise UnsupportedPrimitiveError(f"output {k} is complex")
    return outs


# --- the exported models ------------------------------------------------------------------------


def _all(values):
    out = True
    for v in values:
        out = out & v
    return out


def _pose_model(robot: Robot):
    """(pose, pose_dot, pose_ddot: 6 scalars each) -> (Q1..Q6, code)."""

    def model(*x):
        chains = chain_kinematics_soa(robot, x[0:6], x[6:12], x[12:18])
        res = dynamics_from_chains_soa(robot, chains)
        sines = res.rod_sines
        code = _code(_all(jnp.isfinite(v) for v in x), True,
                     _all(ch.cos_u ** 2 < 1.0 for ch in chains),
                     jnp.minimum(jnp.minimum(sines[0], sines[1]), sines[2]), res.conditioning)
        return tuple(res.actuator_forces) + (code.astype(jnp.result_type(x[0])),)

    return model, (6, 6, 6), (6, 1)


def _newton_model(robot: Robot):
    """(q: 6 scalars, u: 3) -> u after one damped Newton step on eq. (5) (the loop body of
    :func:`ttrs_jax.fast_joint_space.passive_joints_soa`; the C code loops over it)."""

    def model(*x):
        u, _, _ = passive_joints_soa(robot, x[0:6], x[6:9], 1)
        return tuple(u)

    return model, (6, 3), (3,)


def _converged(robot, q, u):
    """The convergence rule of :func:`ttrs_jax.fast_joint_space.passive_joints_soa` at u."""
    return passive_joints_soa(robot, q, u, 0)[2]


def _joints_model(robot: Robot):
    """(q, qd, qdd: 6 scalars each, u: 3, the Newton iterate) -> (Q1..Q6, code)."""

    def model(*x):
        q, qd, qdd, u = x[0:6], x[6:12], x[12:18], x[18:21]
        res = inverse_dynamics_from_joints_soa(robot, tuple(q) + tuple(u), qd, qdd)
        sines = res.rod_sines
        code = _code(_all(jnp.isfinite(v) for v in x[:18]), _converged(robot, q, u), True,
                     jnp.minimum(jnp.minimum(sines[0], sines[1]), sines[2]), res.conditioning)
        return tuple(res.actuator_forces) + (code.astype(jnp.result_type(x[0])),)

    return model, (6, 6, 6, 3), (6, 1)


def _normalize(v):
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    ok = sq > 0
    norm = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 1.0)
    return tuple(c / norm for c in v)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def pose_from_joints_soa(robot: Robot, joints):
    """Platform pose (6 components: X, Y, Z [m], psi, theta, phi [rad]) from the nine joints
    (components of any batch shape), as :func:`ttrs_jax.pose_from_guiding_points` of eq. (1)'s
    guiding points: o = sum_i w_i A_i, R = triad(A) triad(p)^T, Z-Y-X Euler angles of R."""
    cd, sd = jnp.cos(robot.base_angles), jnp.sin(robot.base_angles)
    r, length = robot.base_radius, robot.rod_length
    points = []
    for i in range(3):
        c, s = jnp.cos(joints[6 + i]), jnp.sin(joints[6 + i])
        radial = r - length * c
        points.append((radial * cd[i] - joints[i] * sd[i], radial * sd[i] + joints[i] * cd[i],
                       joints[3 + i] + length * s))
    weights = payload_weights(robot)
    centre = tuple(sum(weights[i] * points[i][k] for i in range(3)) for k in range(3))
    x = _normalize(tuple(points[1][k] - points[0][k] for k in range(3)))
    z = _normalize(_cross(x, tuple(points[2][k] - points[0][k] for k in range(3))))
    y = _cross(z, x)
    frame = triad(platform_point_offsets(robot))  # columns x_p, y_p, z_p (robot constant)

    def entry(row, col):  # (triad(A) @ frame.T)[row, col]
        return x[row] * frame[col, 0] + y[row] * frame[col, 1] + z[row] * frame[col, 2]

    theta = jnp.arcsin(jnp.clip(-entry(2, 0), -1.0, 1.0))
    psi = jnp.arctan2(entry(1, 0), entry(0, 0))
    phi = jnp.arctan2(entry(2, 1), entry(2, 2))
    return centre + (psi, theta, phi)


def _kinematics_model(robot: Robot):
    """(q: 6 scalars, u: 3, the Newton iterate) -> (pose 6, code)."""

    def model(*x):
        q, u = x[0:6], x[6:9]
        pose = pose_from_joints_soa(robot, tuple(q) + tuple(u))
        code = _code(_all(jnp.isfinite(v) for v in q), _converged(robot, q, u), True, 1.0, 1.0)
        return tuple(pose) + (code.astype(jnp.result_type(x[0])),)

    return model, (6, 3), (6, 1)


def model_jaxpr(model: Callable, n_inputs: int, dtype) -> jax.extend.core.ClosedJaxpr:
    """Closed jaxpr of ``model(*scalars)`` traced on ``n_inputs`` scalars of ``dtype``."""
    return jax.make_jaxpr(model)(*([np.zeros((), dtype)] * n_inputs))


def casadi_function(closed_jaxpr, name: str, input_sizes, output_sizes, input_names=None,
                    output_names=None):
    """casadi.Function ``name`` in SX of a jaxpr on scalars: inputs grouped into vectors of
    ``input_sizes``, outputs into vectors of ``output_sizes`` (the jaxpr's inputs and outputs in
    order). Raises :class:`UnsupportedPrimitiveError` for an untranslatable primitive."""
    import casadi as ca

    ins = [ca.SX.sym(input_names[k] if input_names else f"i{k}", n) for k, n in enumerate(input_sizes)]
    scalars = [v[k] for v in ins for k in range(v.shape[0])]
    outs = evaluate_jaxpr(closed_jaxpr, scalars, CasadiBackend())
    groups, start = [], 0
    for n in output_sizes:
        groups.append(ca.vertcat(*[o if isinstance(o, ca.SX) else ca.SX(float(np.asarray(o)))
                                   for o in outs[start:start + n]]))
        start += n
    if start != len(outs):
        raise ValueError(f"{len(outs)} outputs, output_sizes sum to {start}")
    if input_names and output_names:
        return ca.Function(name, ins, groups, list(input_names), list(output_names))
    return ca.Function(name, ins, groups)


def inverse_dynamics_jaxpr(robot: Robot, dtype=np.float64):
    """Closed jaxpr of the exported pose form: 18 scalars (pose, pose_dot, pose_ddot) ->
    Q1..Q6 [N] and the :class:`ValidityCode` (as a float), robot numbers folded in."""
    model, ins, _ = _pose_model(robot.astype(dtype))
    return model_jaxpr(model, sum(ins), dtype)


def inverse_dynamics_casadi(robot: Robot, name: str = "ttrs_id"):
    """casadi.Function name(pose[6], pose_dot[6], pose_ddot[6]) -> (Q[6], code) in SX: the
    closed-form inverse dynamics (friction included) and its :class:`ValidityCode`."""
    closed = inverse_dynamics_jaxpr(robot, jnp.result_type(robot.rod_length))
    return casadi_function(closed, name, (6, 6, 6), (6, 1), ["pose", "pose_dot", "pose_ddot"], ["Q", "code"])


# --- C code --------------------------------------------------------------------------------------


class ExportOptions(NamedTuple):
    """prefix: C identifier prefix of every exported name and of the file names.
    real: "double" or "float". fk_iterations: Newton steps of the cold-started forms.
    warm_iterations: Newton steps of ``<prefix>_inverse_dynamics_joints_warm``."""

    prefix: str
    real: str
    fk_iterations: int
    warm_iterations: int


def _c_api(o: ExportOptions) -> str:
    p, t = o.prefix, o.real
    return textwrap.dedent(f"""\
        int {p}_inverse_dynamics(const {t} pose[6], const {t} pose_dot[6], const {t} pose_ddot[6], {t} Q[6]);
        int {p}_inverse_dynamics_joints(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} Q[6]);
        int {p}_inverse_dynamics_joints_warm(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} u[3], {t} Q[6]);
        int {p}_forward_kinematics(const {t} q[6], const {t} u_guess[3], {t} pose[6], {t} u[3]);
        const char *{p}_code_message(int code);""")


C_API = _c_api(ExportOptions("ttrs", "double", DEFAULT_FK_ITERATIONS, DEFAULT_WARM_ITERATIONS))
"""The C declarations of the default export (``--prefix ttrs``, double)."""


def _robot_summary(robot: Robot) -> list[str]:
    def fmt(x):
        a = np.atleast_1d(np.asarray(x))  # shortest repr in the exported precision
        return ", ".join(np.format_float_positional(v, unique=True, trim="-") for v in a)

    return [
        f"g = {fmt(robot.gravity)} m/s^2; R = {fmt(robot.base_radius)} m, l = {fmt(robot.rod_length)} m, "
        f"r = {fmt(robot.platform_radius)} m",
        f"base angles = {fmt(np.rad2deg(np.asarray(robot.base_angles)))} deg; "
        f"platform angles = {fmt(np.rad2deg(np.asarray(robot.platform_angles)))} deg",
        f"m1..m3 = {fmt(robot.horizontal_slider_masses)} kg; m4..m6 = {fmt(robot.vertical_slider_masses)} kg",
        f"m_b = {fmt(robot.rod_mass)} kg, M = {fmt(robot.platform_mass)} kg, m = {fmt(robot.payload_mass)} kg",
        f"coulomb = {fmt(robot.coulomb_friction)} N",
        f"viscous = {fmt(robot.viscous_friction)} N s/m; v_s = {fmt(robot.friction_smoothing_velocity)} m/s",
    ]


def _header_comment(o: ExportOptions, source: str, version: str, robot: Robot) -> str:
    origin = f"the robot file {source}" if source else "a ttrs_jax.Robot object"
    lines = [f"Generated by ttrs_jax {version} (ttrs export c) from {origin}.",
             "Do not edit: regenerate with `ttrs export c` instead. C99, no heap, no globals, reentrant.",
             f"Arithmetic in {o.real}; forward kinematics: {o.fk_iterations} Newton steps cold, "
             f"{o.warm_iterations} warm.",
             "Robot:"] + ["  " + s for s in _robot_summary(robot)]
    return "/*\n" + "".join(f" * {s}\n" for s in lines) + " */\n"


def _codes_block(o: ExportOptions) -> str:
    p = o.prefix.upper()
    return "".join(f"#define {p}_{c.name} {int(c)}  /* {c.message} */\n"
                   for c in sorted(ValidityCode, key=int))


def _header(o: ExportOptions, comment: str) -> str:
    p, t, guard = o.prefix, o.real, o.prefix.upper() + "_MODEL_H"
    P = p.upper()
    return comment + textwrap.dedent(f"""\
        #ifndef {guard}
        #define {guard}

        #ifdef __cplusplus
        extern "C" {{
        #endif

        /* Return codes: 0 when the sample is valid (ttrs_jax's `valid`); otherwise the first of
           these that applies, in the order non-finite input, no assembly, unreachable, rod
           horizontal, singular. Outputs are finite but meaningless when the code is not 0. */
        """) + _codes_block(o) + textwrap.dedent(f"""\

        #define {P}_FK_ITERATIONS {o.fk_iterations}    /* Newton steps, cold start (rods vertical) */
        #define {P}_WARM_ITERATIONS {o.warm_iterations}   /* Newton steps of {p}_inverse_dynamics_joints_warm */

        /* Units: SI. pose = (X, Y, Z [m], psi, theta, phi [rad], R = Rz(psi) Ry(theta) Rx(phi));
           pose_dot, pose_ddot: plain time derivatives of the six numbers. q = (q1..q6) [m] actuated
           joints, qd, qdd their rates; u = (u1..u3) [rad] passive rod angles. Q = (Q1..Q6) [N]
           actuator forces, friction included (coulomb tanh(qd / v_s) + viscous qd). */

        /* Inverse dynamics from the platform motion (eq. 2-13). */
        int {p}_inverse_dynamics(const {t} pose[6], const {t} pose_dot[6], const {t} pose_ddot[6], {t} Q[6]);

        /* Inverse dynamics from the actuated joints: forward kinematics by {P}_FK_ITERATIONS damped
           Newton steps from rods vertical (u = pi/2), then the joint-space model. */
        int {p}_inverse_dynamics_joints(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} Q[6]);

        /* The same, {P}_WARM_ITERATIONS Newton steps from u (in/out: the caller's state, e.g. the
           previous control cycle's). u is overwritten with the new passive angles only when the
           forward kinematics converged (code not {P}_NO_ASSEMBLY nor {P}_NONFINITE_INPUT), so it
           always holds an assembled configuration. Initialise it with {p}_forward_kinematics. */
        int {p}_inverse_dynamics_joints_warm(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} u[3], {t} Q[6]);

        /* Direct geometric model: pose from q by {P}_FK_ITERATIONS Newton steps from u_guess (NULL:
           rods vertical). u (may be NULL, may alias u_guess) receives the passive angles, written
           only when the code is 0. Codes: 0, {P}_NO_ASSEMBLY or {P}_NONFINITE_INPUT. */
        int {p}_forward_kinematics(const {t} q[6], const {t} u_guess[3], {t} pose[6], {t} u[3]);

        /* A one-line description of a return code (a string literal). */
        const char *{p}_code_message(int code);

        #ifdef __cplusplus
        }}
        #endif

        #endif
        """)


def _wrappers(o: ExportOptions, sizes: dict) -> str:
    p, t, P = o.prefix, o.real, o.prefix.upper()

    def work(fn):
        n_arg, n_res, n_iw, n_w = sizes[fn]
        lines = [f"const {t} *arg[{n_arg}] = {{0}};", f"{t} *res[{n_res}] = {{0}};",
                 f"int iw[{n_iw + 1}];", f"{t} w[{n_w + 1}];"]
        return "  " + "\n          ".join(lines) + "\n        "

    half_pi = f"({t})1.57079632679489661923"
    messages = "\n            ".join(f"case {int(c)}: return \"{c.message}\";"
                                    for c in sorted(ValidityCode, key=int))
    return textwrap.dedent(f"""\

        /* ---- the public functions: thin wrappers of the generated ones (work arrays on the stack) */

        int {p}_inverse_dynamics(const {t} pose[6], const {t} pose_dot[6], const {t} pose_ddot[6], {t} Q[6]) {{
        {work("pose")}  {t} code = 0;
          arg[0] = pose; arg[1] = pose_dot; arg[2] = pose_ddot;
          res[0] = Q; res[1] = &code;
          {p}_casadi_pose(arg, res, iw, w, 0);
          return (int)code;
        }}

        /* Newton steps on eq. (5): u <- step(q, u), n times (the loop of passive_joints_soa). */
        static void {p}_newton(const {t} q[6], {t} u[3], int n) {{
        {work("newton")}  {t} u_next[3];
          int k;
          arg[0] = q; arg[1] = u; res[0] = u_next;
          for (k = 0; k < n; ++k) {{
            {p}_casadi_newton(arg, res, iw, w, 0);
            u[0] = u_next[0]; u[1] = u_next[1]; u[2] = u_next[2];
          }}
        }}

        static int {p}_joints(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} u[3], {t} Q[6], int n) {{
        {work("joints")}  {t} code = 0, iterate[3];
          iterate[0] = u[0]; iterate[1] = u[1]; iterate[2] = u[2];
          {p}_newton(q, iterate, n);
          arg[0] = q; arg[1] = qd; arg[2] = qdd; arg[3] = iterate;
          res[0] = Q; res[1] = &code;
          {p}_casadi_joints(arg, res, iw, w, 0);
          if ((int)code != {P}_NO_ASSEMBLY && (int)code != {P}_NONFINITE_INPUT) {{
            u[0] = iterate[0]; u[1] = iterate[1]; u[2] = iterate[2];
          }}
          return (int)code;
        }}

        int {p}_inverse_dynamics_joints(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} Q[6]) {{
          {t} u[3];
          u[0] = u[1] = u[2] = {half_pi};
          return {p}_joints(q, qd, qdd, u, Q, {P}_FK_ITERATIONS);
        }}

        int {p}_inverse_dynamics_joints_warm(const {t} q[6], const {t} qd[6], const {t} qdd[6], {t} u[3], {t} Q[6]) {{
          return {p}_joints(q, qd, qdd, u, Q, {P}_WARM_ITERATIONS);
        }}

        int {p}_forward_kinematics(const {t} q[6], const {t} u_guess[3], {t} pose[6], {t} u[3]) {{
        {work("kinematics")}  {t} code = 0, iterate[3];
          if (u_guess) {{ iterate[0] = u_guess[0]; iterate[1] = u_guess[1]; iterate[2] = u_guess[2]; }}
          else {{ iterate[0] = iterate[1] = iterate[2] = {half_pi}; }}
          {p}_newton(q, iterate, {P}_FK_ITERATIONS);
          arg[0] = q; arg[1] = iterate;
          res[0] = pose; res[1] = &code;
          {p}_casadi_kinematics(arg, res, iw, w, 0);
          if (u && (int)code == {P}_OK) {{ u[0] = iterate[0]; u[1] = iterate[1]; u[2] = iterate[2]; }}
          return (int)code;
        }}

        const char *{p}_code_message(int code) {{
          switch (code) {{
            {messages}
            default: return "unknown code";
          }}
        }}
        """)


def _readme(o: ExportOptions, source: str, version: str) -> str:
    p = o.prefix
    return textwrap.dedent(f"""\
        {p}_model: inverse dynamics of a 3-TTRS robot, generated by ttrs_jax {version} from {source or 'a Robot object'}
        (`ttrs export c`). C99, no heap allocation, no globals, reentrant (work arrays on the stack).

        Build: cc -O2 -std=c99 -c {p}_model.c   (link with -lm)

        Functions ({o.real} throughout; return 0 when valid, else a {p.upper()}_* code of {p}_model.h):

        """) + textwrap.indent(_c_api(o), "    ") + textwrap.dedent(f"""\


        - {p}_inverse_dynamics: actuator forces Q [N] from the pose and its first and second time
          derivatives (pose = X, Y, Z [m], psi, theta, phi [rad], Z-Y-X Euler).
        - {p}_inverse_dynamics_joints: Q from the actuated joints q [m] and their rates; the
          passive angles by {o.fk_iterations} damped Newton steps from rods vertical (cold start).
        - {p}_inverse_dynamics_joints_warm: the same with {o.warm_iterations} Newton steps from u [rad]
          (in/out), the state a controller keeps between cycles; u is updated only when the forward
          kinematics converged. Initialise it once with {p}_forward_kinematics(q, NULL, pose, u).
          Why an argument and not a remembered last pose: a function with hidden state would not be
          reentrant (two controllers, two threads).
        - {p}_forward_kinematics: pose and passive angles u from q ({o.fk_iterations} Newton steps
          from u_guess, or from rods vertical when u_guess is NULL).

        Return codes (the first that applies):
        """) + "".join(f"  {int(c)} {p.upper()}_{c.name}: {c.message}\n"
                       for c in sorted(ValidityCode, key=int))


def _check_prefix(prefix: str) -> None:
    if not (prefix.isascii() and prefix.replace("_", "a").isalnum() and not prefix[0].isdigit()):
        raise InputError(f"--prefix {prefix!r}: not a C identifier (letters, digits, _; not a digit first)")


def generate_c(robot: Robot, source: str | None = None, prefix: str = "ttrs", float32: bool = False,
               fk_iterations: int = DEFAULT_FK_ITERATIONS,
               warm_iterations: int = DEFAULT_WARM_ITERATIONS) -> dict[str, str]:
    """The texts of ``<prefix>_model.c``, ``<prefix>_model.h`` and ``README`` (a dict by file name)
    for ``robot`` (see :func:`export_c`)."""
    try:
        import casadi as ca
    except ImportError:
        raise InputError("C export needs CasADi: pip install casadi") from None

    from . import __version__

    _check_prefix(prefix)
    for name, n in (("fk_iterations", fk_iterations), ("warm_iterations", warm_iterations)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise InputError(f"{name} must be an integer >= 1, got {n!r}")
    dtype = np.float32 if float32 else np.float64
    if not float32 and not jax.config.jax_enable_x64:
        raise InputError("a float64 export needs jax_enable_x64 (jax.config.update('jax_enable_x64', True)) "
                         "or float32=True")
    if not float32 and any(np.asarray(leaf).dtype != np.float64 for leaf in jax.tree_util.tree_leaves(robot)):
        raise InputError("the robot has float32 numbers: load or make it with jax_enable_x64 on for a "
                         "float64 export")
    robot = robot.astype(dtype)
    o = ExportOptions(prefix, "float" if float32 else "double", int(fk_iterations), int(warm_iterations))
    functions = {
        "pose": _pose_model(robot),
        "newton": _newton_model(robot),
        "joints": _joints_model(robot),
        "kinematics": _kinematics_model(robot),
    }
    cg = ca.CodeGenerator(f"{prefix}_model", {"with_header": False, "with_mem": False,
                                              "with_export": False, "casadi_real": o.real,
                                              "casadi_int": "int"})
    sizes = {}
    for key, (model, ins, outs) in functions.items():
        closed = model_jaxpr(model, sum(ins), dtype)
        fn = casadi_function(closed, f"{prefix}_casadi_{key}", ins, outs)
        sizes[key] = (fn.sz_arg(), fn.sz_res(), fn.sz_iw(), fn.sz_w())
        cg.add(fn)
    comment = _header_comment(o, source, __version__, robot)
    c_text = (comment + f'#include "{prefix}_model.h"\n\n'
              f"#define CASADI_CODEGEN_PREFIX\n#define CODEGEN_PREFIX {prefix}_casadi_\n\n"
              + cg.dump() + _wrappers(o, sizes))
    return {f"{prefix}_model.c": c_text, f"{prefix}_model.h": _header(o, comment),
            "README": _readme(o, source, __version__)}


def export_c(robot: Robot | str | os.PathLike, folder: str | os.PathLike, prefix: str = "ttrs",
             float32: bool = False, fk_iterations: int = DEFAULT_FK_ITERATIONS,
             warm_iterations: int = DEFAULT_WARM_ITERATIONS, source: str | None = None) -> list[Path]:
    """Write C99 code of the robot's model into ``folder``: ``<prefix>_model.c``, ``<prefix>_model.h``
    and ``README``; returns their paths.

    robot: a :class:`ttrs_jax.Robot` or a robot file path (its file name goes into the header
    comment; ``source`` names the file a Robot object came from). The C functions (``C_API``; ``float`` instead of ``double`` with ``float32``)
    return a :class:`ValidityCode`, 0 where ttrs_jax's ``valid`` is true. A float64 export needs
    ``jax_enable_x64`` (the library never sets it). Written atomically: a new folder appears
    complete or not at all; in an existing folder the three files are replaced together after
    the whole generation succeeded. Bad arguments raise :class:`ttrs_jax.io.InputError`.
    """
    if isinstance(robot, (str, os.PathLike)):
        source = source or Path(robot).name
        robot = load_robot(robot)
    elif not isinstance(robot, Robot):
        raise InputError(f"robot must be a Robot or a robot file path, got {type(robot).__name__}")
    folder = Path(folder)
    base = check_output_folder(folder)
    texts = generate_c(robot, source, prefix, float32, fk_iterations, warm_iterations)
    paths = [folder / name for name in texts]
    if folder.is_dir():
        with atomic_outputs(*paths) as tmps:
            for tmp, text in zip(tmps, texts.values(), strict=True):
                tmp.write_text(text)
        return paths
    tmp_dir = Path(tempfile.mkdtemp(dir=base, prefix=f".{folder.name}."))
    try:
        for name, text in texts.items():
            (tmp_dir / name).write_text(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_dir, 0o777 & ~umask)
        for p in tmp_dir.iterdir():
            os.chmod(p, 0o666 & ~umask)
        if base != folder:
            folder.parent.mkdir(parents=True, exist_ok=True)
        os.rename(tmp_dir, folder)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    return paths
