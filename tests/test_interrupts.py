"""Ctrl-C where Python cannot raise: the signal is not lost and prints no traceback."""

import os
import signal
import sys
import time
import weakref

import pytest

from ttrs_jax.interrupts import Interrupted, handle_signals


def test_signal_inside_a_weakref_callback_is_raised_again_in_plain_python(monkeypatch):
    """An exception raised in a weakref callback (as in importlib's module-lock clean-up) cannot
    propagate: Python hands it to ``sys.unraisablehook``, which prints "Exception ignored in ..."
    and a traceback. The signal must come back soon where it can be raised, and print nothing."""
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)

    class Owner:
        pass

    sent = []

    def callback(_):
        sent.append(time.monotonic())
        os.kill(os.getpid(), signal.SIGINT)  # the handler runs at the next bytecode, in here
        sum(range(1000))

    with pytest.raises(Interrupted) as caught:
        with handle_signals():
            owner = Owner()
            ref = weakref.ref(owner, callback)
            del owner
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                time.sleep(0.01)
    assert ref() is None and sent
    assert caught.value.signum == signal.SIGINT
    assert time.monotonic() - sent[0] < 0.5  # sent again at once, not at the 1 s repeat
    assert not unraisable, [u.exc_value for u in unraisable]
    assert sys.unraisablehook == unraisable.append  # put back
