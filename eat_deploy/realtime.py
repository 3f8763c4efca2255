"""Real-time scheduling for the processes that must keep their rates (controller, twin)."""

from __future__ import annotations

import os


def set_realtime_priority(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1-99) for this process; None on success, else why not.

    On a loaded computer a normal-priority process can be descheduled for tens of ms, longer
    than the controller's 50 ms stale-state watchdog; a real-time priority removes that (needs
    root or CAP_SYS_NICE / an rtprio limit).
    """
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(int(priority), 99)))
    except (OSError, AttributeError) as exc:
        return f"cannot set SCHED_FIFO priority {priority}: {exc}"
    return None
