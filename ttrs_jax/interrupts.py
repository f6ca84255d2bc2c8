"""Ctrl-C and SIGTERM for the ``ttrs`` command: one line, a fixed exit status, no partial file.

:func:`handle_signals` installs handlers for SIGINT and SIGTERM that raise :class:`Interrupted`
(a ``KeyboardInterrupt``, so ``except Exception`` does not swallow it), and the ``finally`` blocks
of the atomic writers remove their temporary files on the way out. A solver that catches the
exception in its own callbacks (CasADi turns it into IPOPT's ``NonIpopt_Exception_Thrown``)
cannot hide it: :func:`received` still names the signal, and the CLI reports "interrupted"
instead of the solver's failure. Inside :func:`deferred` (cleanup code) a signal is only
recorded. While the main thread runs JAX's Python code (which native code may have called, and
where an exception would abort the process), the signal is sent again every 50 ms until it lands
in plain Python. Exit status: 130 for SIGINT, 143 for SIGTERM (128 + the signal number).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

_state = {"signal": None, "defer": 0, "pending": False, "active": False}


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; ``signum`` is the signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        """128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + self.signum


_RETRY_SECONDS = 0.05
_NATIVE_CALLERS = (f"{os.sep}jax{os.sep}", f"{os.sep}jaxlib{os.sep}")
"""Python code that native code calls back: an exception raised there aborts the process
(``terminate called after throwing nanobind::python_error``), so the signal waits."""


def _inside_native_callers(frame) -> bool:
    while frame is not None:
        if any(part in frame.f_code.co_filename for part in _NATIVE_CALLERS):
            return True
        frame = frame.f_back
    return False


def _send_again(signum: int) -> None:
    if _state["active"]:
        os.kill(os.getpid(), signum)


def _handler(signum, frame):
    _state["signal"] = signum
    if _state["defer"]:
        _state["pending"] = True
    elif _inside_native_callers(frame):  # raise once the main thread is back in plain Python
        timer = threading.Timer(_RETRY_SECONDS, _send_again, (signum,))
        timer.daemon = True
        timer.start()
    else:
        raise Interrupted(signum)


def received() -> int | None:
    """The signal number of the first SIGINT/SIGTERM since :func:`handle_signals`, else None."""
    return _state["signal"]


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal arrived (for loops whose callee swallowed it)."""
    if _state["signal"] is not None:
        raise Interrupted(_state["signal"])


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Within the block a signal is recorded but raises nothing (cleanup must finish); it raises
    :class:`Interrupted` when the outermost such block ends normally."""
    _state["defer"] += 1
    try:
        yield
    finally:
        _state["defer"] -= 1
    if _state["defer"] == 0 and _state["pending"]:
        _state["pending"] = False
        raise Interrupted(_state["signal"])


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` inside the block (main thread only; the
    previous handlers come back afterwards)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state.update(signal=None, pending=False, active=True)
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        _state["active"] = False
        for s, h in previous.items():
            signal.signal(s, h)
