"""Eager workspace checks: turn the jit-safe validity flags into clear errors at the boundary."""

from __future__ import annotations

import numpy as np

from .dynamics import MIN_CONDITIONING, MIN_ROD_SINE, InverseDynamicsResult
from .errors import WorkspaceError


def invalid_reason(rod_cosines, rod_sines, conditioning) -> str:
    """Why one sample is invalid, in words (empty string when it is valid)."""
    rod_cosines, rod_sines = np.asarray(rod_cosines), np.asarray(rod_sines)
    for i in range(3):
        if rod_cosines[i] ** 2 >= 1.0:
            c = abs(float(rod_cosines[i]))
            value = f"|cos u{i + 1}| = {c:.4g} >= 1: " if c < 1e3 else ""
            return (f"out of reach of rod {i + 1} ({value}the guiding point is farther than the rod "
                    "length from its guide)")
    for i in range(3):
        if rod_sines[i] < MIN_ROD_SINE:
            return f"singular: rod {i + 1} is horizontal (sin u{i + 1} = {rod_sines[i]:.3g})"
    if conditioning < MIN_CONDITIONING:
        return f"singular multiplier system (conditioning {float(conditioning):.3g} < {MIN_CONDITIONING:g})"
    return ""


def check_results(result: InverseDynamicsResult, times=None, source: str = "trajectory") -> None:
    """Raise :class:`WorkspaceError` naming the first invalid sample of a batched result."""
    valid = np.asarray(result.valid)
    bad = np.flatnonzero(~valid.reshape(-1))
    if bad.size == 0:
        return
    i = int(bad[0])
    state = result.joint_state
    reason = invalid_reason(
        np.asarray(state.rod_cosines).reshape(-1, 3)[i],
        np.asarray(state.rod_sines).reshape(-1, 3)[i],
        np.asarray(result.conditioning).reshape(-1)[i],
    ) or "invalid pose"
    when = f" (t = {float(np.asarray(times).reshape(-1)[i]):.6g} s)" if times is not None else ""
    raise WorkspaceError(f"{source}: sample {i}{when} is {reason}; {bad.size} invalid sample(s) in all")
