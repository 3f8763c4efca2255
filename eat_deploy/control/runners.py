"""The three runners that step a :class:`~eat_deploy.control.controller.Controller` until it stops.

* :func:`run_realtime`: its own monotonic 50 Hz clock, phase-locked to the state stream with a
  bounded slew (``eat-deploy run`` against the robot or a realtime twin);
* :func:`run_lockstep`: one step per ``eat_twin_status`` turn signal of a ``--lockstep`` twin;
* :class:`InProcessLoop`: a ``TwinServer`` on the same ``memq://`` instance, alternating
  ``advance(0.02)`` and a step (``eat-deploy demo`` and the tests).

Between steps the realtime runner calls :meth:`Controller.watchdog` at the instant the state
would become stale, so a dead sender is answered with damping ~50 ms after its last message.
"""

from __future__ import annotations

import gc
import math
import os
import select
import sys
import time
from collections.abc import Callable

import lcm

from eat_deploy.control import safety
from eat_deploy.control.controller import Controller, LockstepClock, Mode
from eat_deploy.control.safety import SafetyEvent
from lcm_types.channels import LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS
from sim_twin import lcm_io

#: phase lock: aim to step this long after the newest state arrived, moving at most SLEW per step
PHASE_TARGET_S = 0.0003
PHASE_SLEW_S = 0.0001
PHASE_GAIN = 0.5
#: ``on_step`` (dashboard) runs only when at least this much time is left before the next step
ON_STEP_SLACK_S = 0.010
#: the own estimate catches up on arrived leg data only when at least this much time is left before the step
CATCH_UP_SLACK_S = 0.001


def _drain(lc: lcm.LCM, fd: int, limit: int = 200) -> None:
    for _ in range(limit):
        r, _, _ = select.select([fd], [], [], 0.0)
        if not r:
            return
        lc.handle()


def run_realtime(
    ctrl: Controller,
    keyboard: bool = False,
    on_step: Callable[[Controller], None] | None = None,
    phase_lock: bool = True,
) -> None:
    """Step ``ctrl`` at 50 Hz on its own monotonic clock until it stops.

    Waits in ``select`` on the LCM socket (and stdin for the operator's Enter when
    ``keyboard``), wakes exactly when the state would go stale (watchdog) and at each step.
    The step grid is phase-locked to the state stream: each step it moves by at most
    ``PHASE_SLEW_S`` (0.1 ms) towards ``PHASE_TARGET_S`` after the newest ``leg_control_data``,
    which keeps the state-to-command latency low without visible period jitter.  (A sender
    that publishes in bursts, like ``TwinServer.run(pacing="realtime")`` with 10 states every
    20 ms, cannot be locked onto this way; the robot's steady 500 Hz stream can.)
    """
    lc, clock, period = ctrl.lc, ctrl.clock, ctrl.config.period
    ctrl.log(f"waiting for state on {LEG_DATA} + {STATE_ESTIMATOR}")
    gc.collect()
    gc.freeze()  # everything allocated so far (torch, mujoco, the policy) is never scanned again
    fd = lc.fileno()
    stdin_fd = sys.stdin.fileno() if keyboard and _stdin_usable() else None
    next_t = clock()
    while not ctrl.done:
        now = clock()
        wake = next_t
        stale_at = ctrl.stale_deadline()
        if stale_at is not None:
            wake = min(wake, stale_at + 1e-4)
        timeout = wake - now
        if timeout > 0:
            fds = [fd] if stdin_fd is None else [fd, stdin_fd]
            r, _, _ = select.select(fds, [], [], timeout)
            if fd in r:
                lc.handle()
                if next_t - clock() > CATCH_UP_SLACK_S:  # idle: the own estimate takes the leg data so far
                    ctrl.state.catch_up()
            if stdin_fd is not None and stdin_fd in r:
                line = os.read(stdin_fd, 1024)
                if not line:
                    stdin_fd = None  # EOF: no keyboard
                elif ctrl.mode == Mode.READY:
                    ctrl.operator_go()
            if ctrl.interrupted:
                ctrl.watchdog()
            continue
        now = clock()
        if stale_at is not None and now >= stale_at and next_t > now:
            ctrl.watchdog(now)
            continue
        ctrl.stats.wake_ms.append((now - next_t) * 1e3)
        _drain(lc, fd)
        step_now = clock()
        ctrl.step(step_now, scheduled=next_t)
        next_t += period
        if on_step is not None and next_t - clock() > ON_STEP_SLACK_S:
            on_step(ctrl)  # the dashboard: only with time to spare before the next step
        now = clock()
        if next_t <= now:  # overran: skip whole periods instead of bursting
            skipped = math.floor((now - next_t) / period) + 1
            ctrl.stats.skipped_periods += skipped
            next_t += skipped * period
        if phase_lock and ctrl.state.leg is not None:
            age = (step_now - ctrl.state.leg.received_at) % period  # newest state's age at the step
            err = age - PHASE_TARGET_S
            next_t -= max(-PHASE_SLEW_S, min(PHASE_SLEW_S, PHASE_GAIN * err))


def run_lockstep(
    ctrl: Controller, first_timeout: float | None = None, on_step: Callable[[Controller], None] | None = None
) -> None:
    """Step once per ``eat_twin_status`` turn signal of a ``--lockstep`` twin (deterministic).

    Controller time is ``k * period`` for the k-th turn; the ``ctrl.clock`` must be the
    :class:`LockstepClock` the controller was built with.  The twin's 10 Hz periodic status
    repeats a physics step already stepped on and is ignored.  Wall-clock watchdog: no turn
    signal for ``LOCKSTEP_STALE_TIMEOUT_S`` (or ``first_timeout`` before the first) -> stale.
    """
    clock = ctrl.clock
    if not isinstance(clock, LockstepClock):
        raise TypeError("run_lockstep needs a controller built with a LockstepClock")
    lc = ctrl.lc
    fd = lc.fileno()
    turns: list[int] = []
    last_step = [0]

    def on_status(st) -> None:
        if st.physics_step > last_step[0]:
            last_step[0] = st.physics_step
            turns.append(st.physics_step)

    ctrl.state.on_status = on_status
    ctrl.log(f"waiting for the lock-step twin's turn signal on {TWIN_STATUS}")
    first_timeout = ctrl.config.wait_timeout if first_timeout is None else first_timeout
    last_turn_wall = time.monotonic()
    started = False
    while not ctrl.done:
        limit = safety.LOCKSTEP_STALE_TIMEOUT_S if started else first_timeout
        remaining = last_turn_wall + limit - time.monotonic()
        if ctrl.interrupted:  # Ctrl-C: damping on the wall clock, the twin need not answer
            ctrl.step(clock.next_tick())
            clock.advance()
            time.sleep(ctrl.config.period)
            continue
        if remaining <= 0:
            if not started:
                ctrl.refuse(f"no twin turn signal (eat_twin_status) within {limit:g} s", clock.next_tick())
            elif ctrl.active:
                ctrl.trip(
                    safety.Check(SafetyEvent.STALE_STATE, f"no lock-step turn signal for {limit:g} s (twin gone?)"),
                    clock.next_tick(),
                )
            # damping continues on the wall clock: the twin is not answering
            while not ctrl.done:
                ctrl.step(clock.next_tick())
                clock.advance()
                time.sleep(ctrl.config.period)
            break
        r, _, _ = select.select([fd], [], [], min(remaining, 0.05))
        if r:
            lc.handle()
        while turns and not ctrl.done:
            turns.pop(0)
            started = True
            last_turn_wall = time.monotonic()
            ctrl.step(clock.next_tick())
            clock.advance()
            if on_step is not None:
                on_step(ctrl)


class InProcessLoop:
    """Twin and controller in one process on one ``memq://`` LCM instance (demo, tests).

    Each :meth:`step`: the twin simulates one period (publishing and taking commands as the
    robot does), the queued messages are handed out, then the controller steps.  Pass
    ``advance_twin=False`` to hold the twin (its messages stop: the controller sees stale
    state).  Deterministic: same inputs, same trajectory as ``run_lockstep`` over LCM.
    """

    def __init__(self, server, ctrl: Controller) -> None:
        if not isinstance(ctrl.clock, LockstepClock):
            raise TypeError("InProcessLoop needs a controller built with a LockstepClock")
        self.server = server
        self.ctrl = ctrl
        self.clock: LockstepClock = ctrl.clock

    def step(self, advance_twin: bool = True) -> None:
        if advance_twin:
            self.server.advance(self.ctrl.config.period)
        lcm_io.drain(self.ctrl.lc)
        self.ctrl.step(self.clock.next_tick())
        self.clock.advance()

    def run(self, max_steps: int | None = None, on_step: Callable[[Controller], None] | None = None) -> None:
        n = 0
        while not self.ctrl.done and (max_steps is None or n < max_steps):
            self.step()
            n += 1
            if on_step is not None:
                on_step(self.ctrl)
        # the last damping command reaches the twin
        self.server.advance(self.ctrl.config.period)


def _stdin_usable() -> bool:
    """A terminal or a pipe to read the operator's Enter from (EOF later disables it)."""
    try:
        return sys.stdin is not None and sys.stdin.fileno() >= 0
    except (ValueError, OSError):
        return False


__all__ = ["InProcessLoop", "run_lockstep", "run_realtime"]
