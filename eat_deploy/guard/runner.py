"""The guard's real-time loop: one ``select`` on the LCM socket, woken at every deadline.

After each message the guard ticks (a fault in the state is answered at once); without messages it
wakes at the earliest of its deadlines (:meth:`Guard.next_wake`: the silence limit after the last
command, the state's and the gamepad's staleness, the next soft-stop or damping command), so a
``run`` that falls silent is answered just after 50 ms, not at the next period.
"""

from __future__ import annotations

import gc
import select
from collections.abc import Callable

from eat_deploy.guard.guard import Guard
from sim_twin import lcm_io


def run_guard(guard: Guard, seconds: float | None = None, on_tick: Callable[[Guard], None] | None = None) -> None:
    """Run ``guard`` on its clock until it stops: ``seconds`` (then :meth:`Guard.end`), a signal, or a refusal."""
    lc, clock = guard.lc, guard.clock
    fd = lc.fileno()
    t_end = None if seconds is None else clock() + seconds
    gc.collect()
    gc.freeze()  # what exists now is never scanned again: no long collections in the loop
    while not guard.done:
        now = clock()
        if t_end is not None and now >= t_end:
            guard.end(now)
            t_end = None
        wake = guard.next_wake(now)
        if t_end is not None:
            wake = min(wake, t_end)
        readable, _, _ = select.select([fd], [], [], max(0.0, wake - clock()))
        if readable:
            lcm_io.handle_timeout(lc, 0)
        guard.tick(clock())
        if on_tick is not None:
            on_tick(guard)


__all__ = ["run_guard"]
