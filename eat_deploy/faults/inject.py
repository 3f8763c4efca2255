"""What the faults are made of on the wire: a scripted gamepad, and bad commands in ``run``'s name.

:class:`GamepadStream` stands in for Cheetah's GUI: neutral ``gamepad_lcmt`` on ``interface`` from a
thread of its own, until :meth:`GamepadStream.stop` (the "gamepad stopped" fault).

:class:`Impersonator` puts one bad ``eat_run_cmd`` on the wire as if ``run`` had sent it: a NaN target,
a target outside the joint limits, or a skipped sequence number.  Those are the faults themselves,
not a stand-in for ``run``: the real ``run`` walks, and at the first policy command after
:meth:`Impersonator.arm` it is frozen (SIGSTOP, in the listener's thread, within a millisecond of that
command) and the bad command goes out with the sequence number that command leaves the guard
expecting (or one more, for the gap).  Frozen, ``run`` cannot race it with its own next command.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections.abc import Callable

import lcm

from eat_deploy.control import safety
from eat_deploy.faults.stack import fifo_thread
from eat_deploy.faults.wire import Wire
from lcm_types import eat_run_cmd_t, gamepad_lcmt
from lcm_types.channels import GAMEPAD, RUN_COMMAND, RunMode

#: rate of the scripted gamepad [Hz] (Cheetah's GUI sends about 60 Hz; the guard's limit is 50 ms)
GAMEPAD_HZ = 100.0


class GamepadStream:
    """Neutral sticks, no buttons (or ``message``), on ``interface`` at :data:`GAMEPAD_HZ`, from a thread, until
    stopped."""

    def __init__(self, url: str, hz: float = GAMEPAD_HZ, priority: int = 0,
                 message: gamepad_lcmt | None = None) -> None:
        self._lc = lcm.LCM(url)
        self._priority = priority
        self._period = 1.0 / hz
        self._data = (message or gamepad_lcmt()).encode()
        self._lock = threading.Lock()
        self._stopped = False
        self.sent = 0
        self.last_sent_at: float | None = None
        self._thread = threading.Thread(target=self._loop, name="gamepad", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        fifo_thread(self._priority)  # this thread only; refused: normal scheduling
        next_at = time.monotonic()
        while True:
            with self._lock:
                if self._stopped:
                    return
                self._lc.publish(GAMEPAD, self._data)
                self.last_sent_at = time.monotonic()
                self.sent += 1
            next_at += self._period
            time.sleep(max(0.0, next_at - time.monotonic()))

    def stop(self) -> float | None:
        """Stop the stream; the time of its last message (the fault: nothing comes after it)."""
        with self._lock:
            self._stopped = True
        self._thread.join(2)
        return self.last_sent_at


def nan_target(m: eat_run_cmd_t) -> eat_run_cmd_t:
    """The next command with a NaN hip target (front right)."""
    bad = _copy(m, m.sequence + 1)
    bad.q_des[1] = math.nan
    return bad


def target_out_of_limits(m: eat_run_cmd_t) -> eat_run_cmd_t:
    """The next command with the front-right knee target 0.5 rad beyond its upper limit (under the policy's kp)."""
    bad = _copy(m, m.sequence + 1)
    bad.q_des[2] = float(safety.JOINT_UPPER[2]) + 0.5
    return bad


def skipped_sequence(m: eat_run_cmd_t) -> eat_run_cmd_t:
    """A repeat of ``m``'s targets with one sequence number skipped (a lost command)."""
    return _copy(m, m.sequence + 2)


def _copy(m: eat_run_cmd_t, sequence: int) -> eat_run_cmd_t:
    out = eat_run_cmd_t()
    out.timestamp_us = time.time_ns() // 1000
    out.sequence = int(sequence)
    out.mode = m.mode
    out.q_des, out.kp_joint, out.kd_joint = list(m.q_des), list(m.kp_joint), list(m.kd_joint)
    return out


class Impersonator:
    """One bad command in ``run``'s name, sent from the listener's thread (see the module docstring)."""

    def __init__(self, wire: Wire, run_pid: int, make: Callable[[eat_run_cmd_t], eat_run_cmd_t]) -> None:
        self.wire, self.run_pid, self.make = wire, run_pid, make
        self.done = threading.Event()
        self.sent_at: float | None = None
        self.after: eat_run_cmd_t | None = None  # run's command the bad one follows
        self.sent: eat_run_cmd_t | None = None
        self.data = b""  # the injected command as sent

    def arm(self) -> None:
        self.wire.on_run_command = self._on_run_command

    def _on_run_command(self, t: float, m: eat_run_cmd_t) -> None:
        if m.mode != RunMode.POLICY or self.done.is_set():
            return
        self.wire.on_run_command = None
        os.kill(self.run_pid, signal.SIGSTOP)
        bad = self.make(m)
        data = bad.encode()
        self.sent_at = time.monotonic()
        self.wire.lc.publish(RUN_COMMAND, data)
        self.after, self.sent, self.data = m, bad, data
        self.done.set()

    def resume_run(self) -> None:
        """SIGCONT to the frozen ``run`` (it finds the guard's takeover and stops by itself)."""
        try:
            os.kill(self.run_pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


__all__ = [
    "GAMEPAD_HZ",
    "GamepadStream",
    "Impersonator",
    "nan_target",
    "skipped_sequence",
    "target_out_of_limits",
]
