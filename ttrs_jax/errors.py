"""Every error the library raises for bad input, in one place.

Each is a subclass of :class:`InputError`, whose message is one line that names the problem (the
file, line, column, sample or option). The ``ttrs`` command turns an :class:`InputError` into
``ttrs: error: ...`` and exit status 1; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """A malformed input file or argument; the message is one line and names the problem."""


class RobotFileError(InputError):
    """A robot file that cannot be loaded; the message names the file and the key."""


class WorkspaceError(InputError):
    """A pose outside the workspace or at a singular configuration (names sample and reason)."""


class TimingError(InputError):
    """The time-scaling problem has no acceptable solution (infeasible, or the solver failed)."""


class DurationTooShort(TimingError):
    """Minimum peak: the duration is too short for the force limits. ``reason``: the message
    without its hint on the minimum duration."""

    def __init__(self, reason: str, hint: str = ""):
        super().__init__(reason + hint)
        self.reason = reason


class ExcitationError(InputError):
    """A log that does not excite the dynamics enough to identify anything."""


class PoseMismatchError(InputError):
    """The measured pose columns of a log disagree grossly with the forward kinematics of its joints."""
