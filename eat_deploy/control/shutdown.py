"""How a command's controller run ends: Ctrl-C / SIGTERM go to the controller, a crash sends damping.

``run`` and ``demo`` wrap their loop in :func:`interrupt_to`, so a signal becomes
``Controller.interrupt()`` (the loop damps and ends with exit 130) instead of an exception in the
middle of a step; :func:`emergency_damping` is the last word after an unexpected error.
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager

from eat_deploy.control.modes import Mode

#: what each stopping signal is, in the words of a stop reason
SIGNAL_WORDS = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "hang-up, SIGHUP"}


def interrupted_by(signum: int = signal.SIGINT) -> str:
    """The stop reason of a run ended by ``signum``: 'interrupted (Ctrl-C)', 'interrupted (hang-up, SIGHUP)'."""
    words = SIGNAL_WORDS.get(signum)
    if words is None:
        try:
            words = signal.Signals(signum).name
        except ValueError:
            words = f"signal {signum}"
    return f"interrupted ({words})"


@contextmanager
def interrupt_to(ctrl):
    """Ctrl-C / SIGTERM / SIGHUP (the terminal closed) -> ``ctrl.interrupt(signum)`` while inside; the previous
    handlers come back after."""
    handler = lambda signum, frame: ctrl.interrupt(signum)  # noqa: E731
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def emergency_damping(ctrl, repeats: int = 5) -> None:
    """After an unexpected error: damping, a few times, before the error is reported."""
    for _ in range(repeats):
        try:
            ctrl._send_damping(ctrl.clock(), 0)
        except Exception:  # noqa: BLE001 - best effort on the way out
            return
        time.sleep(0.01)
    ctrl.mode = Mode.STOPPED
