"""LCM waits that survive signals.

``lcm.LCM.handle_timeout`` waits in C; a signal during that wait (Ctrl-C, SIGTERM, a timer) makes it
return -1 with EINTR, which the binding raises as a bare ``OSError`` (no errno). Python's own waits
retry after a signal (PEP 475) and let a Python signal handler run or raise first; these do the same,
so Ctrl-C ends a loop through its handler (damping, exit 130) instead of through an OSError. Every
LCM wait of the twin, the controller and the tools goes through here.
"""

from __future__ import annotations

import lcm

#: retries after an interrupted wait; a failure that is not an interruption fails every time
RETRIES = 3


def handle_timeout(lc: lcm.LCM, timeout_ms: int) -> int:
    """``lc.handle_timeout(timeout_ms)``, retried when a signal interrupts it (the wait starts over)."""
    for _ in range(RETRIES):
        try:
            return lc.handle_timeout(timeout_ms)
        except OSError:
            continue  # a Python signal handler has run here; KeyboardInterrupt would have propagated
    return lc.handle_timeout(timeout_ms)


def drain(lc: lcm.LCM) -> None:
    """Dispatch every message waiting, without blocking (LCM hands out one per call)."""
    while handle_timeout(lc, 0) > 0:
        pass
