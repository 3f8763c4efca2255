"""Real-time scheduling for the processes that must keep their rates (controller, twin).

How an operator gets the priority without root (an rtprio limit for their group, or
``cap_sys_nice`` on the interpreter) is docs/robot.md#real-time-priority; the one line a
refused ``--rt-priority`` prints comes from :func:`refused_priority_line`.
"""

from __future__ import annotations

import os

#: where the two ways are explained (the line below names it)
HOWTO = "docs/robot.md#real-time-priority"


def set_realtime_priority(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread; None on success (or 0), else why not.

    On a loaded computer a normal-priority process can be descheduled for tens of ms, longer
    than the controller's 50 ms stale-state watchdog; a real-time priority removes that. It needs
    CAP_SYS_NICE or an RLIMIT_RTPRIO of at least ``priority`` (:data:`HOWTO`).
    """
    if priority <= 0:
        return None
    priority = min(int(priority), 99)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # AttributeError: no SCHED_FIFO on this platform
        return f"cannot get SCHED_FIFO priority {priority} ({getattr(exc, 'strerror', None) or exc})"
    return None


def refused_priority_line(problem: str) -> str:
    """What to do, in one line, after :func:`set_realtime_priority` said ``problem``."""
    return (
        f"{problem}: grant rtprio to your group (scripts/grant-rtprio) or setcap cap_sys_nice on the "
        f"interpreter, see {HOWTO}; never sudo -E"
    )
