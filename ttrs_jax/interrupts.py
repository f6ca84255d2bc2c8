"""Ctrl-C and SIGTERM for the ``ttrs`` command: one line, a fixed exit status, no partial file.

:func:`handle_signals` installs handlers for SIGINT and SIGTERM that raise :class:`Interrupted`
(a ``KeyboardInterrupt``, so ``except Exception`` does not swallow it), and the ``finally`` blocks
of the atomic writers remove their temporary files on the way out. A solver that catches the
exception in its own callbacks (CasADi turns it into IPOPT's ``NonIpopt_Exception_Thrown``)
cannot hide it: :func:`received` still names the signal, and the CLI reports "interrupted"
instead of the solver's failure. Inside :func:`deferred` (cleanup code) a signal is only
recorded. While the main thread runs JAX's Python code (which native code may have called, and
where an exception would abort the process), the signal is sent again every 50 ms until it lands
in plain Python; so it is when it was raised where Python cannot propagate an exception (a weakref
callback, ``__del__``), and that exception is not printed. Exit status: 130 for SIGINT, 143 for
SIGTERM (128 + the signal number).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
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


_REPEAT_SECONDS = 1.0
"""After raising, the signal is sent again this often while the handlers are installed: a library
that caught the exception (CasADi's callbacks end IPOPT with it and go on) cannot keep running."""


def _send_again(signum: int) -> None:
    if _state["active"]:
        os.kill(os.getpid(), signum)


def _send_later(signum: int, seconds: float) -> None:
    timer = threading.Timer(seconds, _send_again, (signum,))
    timer.daemon = True
    timer.start()


def _handler(signum, frame):
    _state["signal"] = signum
    if not _state["active"]:  # settled: the command is ending, only record
        return
    if _state["defer"]:
        _state["pending"] = True
    elif _inside_native_callers(frame):  # raise once the main thread is back in plain Python
        _send_later(signum, _RETRY_SECONDS)
    else:
        _send_later(signum, _REPEAT_SECONDS)
        raise Interrupted(signum)


def settle() -> None:
    """From now on a signal is only recorded (the command is reporting and ending)."""
    _state["active"] = False


def received() -> int | None:
    """The signal number of the first SIGINT/SIGTERM since :func:`handle_signals`, else None."""
    return _state["signal"]


def raise_if_interrupted() -> None:
    """Raise :class:`Interrupted` if a signal arrived (for loops whose callee swallowed it, and
    before an output is written)."""
    if _state["signal"] is not None and _state["active"]:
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


def _unraisable_hook(hook):
    """``sys.unraisablehook`` that drops our :class:`Interrupted` (Python could not propagate it:
    raised in a weakref callback or ``__del__``, e.g. importlib's module-lock clean-up) and sends
    the signal again; other exceptions go to ``hook``."""

    def quiet(info):
        if isinstance(info.exc_value, Interrupted):
            _send_later(info.exc_value.signum, _RETRY_SECONDS)
        else:
            hook(info)

    return quiet


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` inside the block (main thread only; the
    previous handlers come back afterwards). Re-entered (nested), it keeps the outer state."""
    if threading.current_thread() is not threading.main_thread() or _state["active"]:
        yield
        return
    _state.update(signal=None, pending=False, active=True)
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    hook, sys.unraisablehook = sys.unraisablehook, _unraisable_hook(sys.unraisablehook)
    try:
        yield
    finally:
        _state["active"] = False
        sys.unraisablehook = hook
        for s, h in previous.items():
            signal.signal(s, h)


class _InterruptNoticeFilter:
    """A stderr proxy that drops the lines a library prints about the interrupt it caught
    (CasADi: ``WARNING("KeyboardInterruptException")``), so Ctrl-C stays one line."""

    _MARKERS = ("KeyboardInterrupt", "Interrupted: SIGINT", "Interrupted: SIGTERM")

    def __init__(self, stream):
        self._stream, self._line = stream, ""

    def write(self, text):
        self._line += text
        *lines, self._line = self._line.split("\n")
        for line in lines:
            if not any(m in line for m in self._MARKERS):
                self._stream.write(line + "\n")
        return len(text)

    def flush(self):
        if self._line and not any(m in self._line for m in self._MARKERS):
            self._stream.write(self._line)
        self._line = ""
        self._stream.flush()

    def __getattr__(self, name):
        return getattr(self._stream, name)


@contextlib.contextmanager
def quiet_interrupt_notices() -> Iterator[None]:
    """Within the block, ``sys.stderr`` drops libraries' own notices of a caught interrupt."""
    stream = sys.stderr
    sys.stderr = proxy = _InterruptNoticeFilter(stream)
    try:
        yield
    finally:
        proxy.flush()
        sys.stderr = stream
