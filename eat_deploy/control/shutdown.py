"""How a command's controller run ends: Ctrl-C / SIGTERM go to the controller, a crash sends damping.

``run`` and ``demo`` wrap their loop in :func:`interrupt_to`, so a signal becomes
``Controller.interrupt()`` (the loop damps and ends with exit 130) instead of an exception in the
middle of a step; :func:`emergency_damping` is the last word after an unexpected error.
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager


@contextmanager
def interrupt_to(ctrl):
    """Ctrl-C / SIGTERM / SIGHUP (the terminal closed) -> ``ctrl.interrupt()`` while inside; the previous handlers
    come back after."""
    handler = lambda signum, frame: ctrl.interrupt()  # noqa: E731
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def emergency_damping(ctrl, repeats: int = 5) -> None:
    """After an unexpected error: damping, a few times, before the error is reported."""
    from eat_deploy.control.controller import Mode

    for _ in range(repeats):
        try:
            ctrl._send_damping(ctrl.clock(), 0)
        except Exception:  # noqa: BLE001 - best effort on the way out
            return
        time.sleep(0.01)
    ctrl.mode = Mode.STOPPED
