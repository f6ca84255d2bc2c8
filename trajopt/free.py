"""Free rest-to-rest trajectory between poses minimising the peak actuator force (IPOPT).

The pose is the clamped quintic B-spline of :mod:`trajopt.spline_nlp` (start and end at rest,
via poses as equality constraints); the objective is the peak max |Q_j| / w_j at the collocation
times on the chosen actuators (epigraph of the peak), subject to the stroke, velocity, workspace
margin, singularity margin and tilt limits of :class:`FreeLimits`, every limit re-checked on a
dense re-sampling (:func:`trajopt.spline_nlp.solve_spline_nlp`).
"""

from __future__ import annotations

from collections.abc import Sequence

from .spline_nlp import (
    DEGREE,
    FEASIBILITY_TOL,
    FreeLimits,
    FreeSolution,
    IterateRecorder,
    PeakObjective,
    SplineProblem,
    bspline_basis,
    solve_spline_nlp,
)

__all__ = ["DEGREE", "FEASIBILITY_TOL", "FreeLimits", "FreeSolution", "IterateRecorder",
           "bspline_basis", "optimize_free"]


def optimize_free(robot, start, end, duration: float, vias: Sequence = (),
                  actuators: Sequence[int] = (1, 2, 3), weights=None,
                  limits: FreeLimits | None = None, control_points: int = 12, samples: int = 80,
                  rate: float = 1000.0, max_iter: int = 500, rounds: int = 4) -> FreeSolution:
    """Rest-to-rest trajectory start -> (vias) -> end over ``duration`` [s] minimising the peak
    max |Q_j| / w_j on ``actuators`` (1-based; ``weights`` w_j > 0, default ones), subject to
    ``limits`` (:class:`FreeLimits`); see the module docstring.

    start, end, vias: poses [6]. control_points: K >= 7 + number of vias. samples: collocation
    times M >= K. rate: samples per second of the dense re-check [Hz]. max_iter: IPOPT iterations
    per round; rounds: at most this many solves. Raises :class:`ttrs_jax.errors.TimingError` when
    IPOPT fails or a limit cannot be met on the dense sampling, :class:`ttrs_jax.errors.InputError`
    for bad arguments (e.g. start or end outside the limits).
    """
    problem = SplineProblem(robot, start, end, duration, vias=vias, actuators=actuators,
                            limits=limits, control_points=control_points, samples=samples, rate=rate)
    return solve_spline_nlp(problem, PeakObjective(weights), max_iter=max_iter, rounds=rounds)
