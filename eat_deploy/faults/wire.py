"""An independent listener on the wire: what reached the robot, what ``run`` sent, what the twin saw.

It is a process's own LCM instance and thread, apart from the guard and ``run``, so what it records
is what a robot's SPI controller would have received, and when.  Every message is kept as
(arrival time on this process's ``time.monotonic``, channel, decoded message); times of faults that
this process causes (a kill, an injected command) are taken on the same clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import lcm
import numpy as np

from eat_deploy.control import safety
from eat_deploy.faults.stack import fifo_thread
from lcm_types import eat_guard_status_t, eat_run_cmd_t, eat_twin_status_t
from lcm_types.channels import COMMAND, GUARD_STATUS, RUN_COMMAND, TWIN_STATUS
from lcm_types.fast import decode_leg_control_command
from sim_twin import lcm_io

CHANNELS = (COMMAND, RUN_COMMAND, TWIN_STATUS, GUARD_STATUS)


def is_stop_command(cmd: dict) -> bool:
    """A soft-stop command (the stand-up's gains, kp 40) or damping (kp 0) on ``spi_debug_cmd``;
    a policy command has the policy's kp (20)."""
    kp = np.asarray(cmd["kp_joint"])
    return bool(np.all(kp == 0) or np.allclose(kp, safety.STAND_KP))


def is_damping(cmd: dict) -> bool:
    return bool(np.all(np.asarray(cmd["kp_joint"]) == 0))


def is_policy_command(cmd: dict) -> bool:
    return bool(np.allclose(cmd["kp_joint"], safety.POLICY_KP))


class Wire:
    """Records ``spi_debug_cmd``, ``eat_run_cmd``, ``eat_twin_status`` and ``eat_guard_status`` in a thread.

    ``on_run_command(t, msg)``, when set, is called in the listener's thread for each ``eat_run_cmd``
    as it arrives (the impersonator of ``run`` acts there, within a millisecond of ``run``'s message).
    """

    def __init__(self, url: str, priority: int = 0) -> None:
        self.lc = lcm.LCM(url)
        self.events: list[tuple[float, str, object]] = []
        self.on_run_command: Callable[[float, eat_run_cmd_t], None] | None = None
        #: SCHED_FIFO priority of the listener's thread alone (0: normal), and why it was refused
        self.priority = priority
        self.priority_error: str | None = None
        for ch in CHANNELS:
            self.lc.subscribe(ch, self._on)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="wire", daemon=True)
        self._thread.start()

    def _on(self, channel: str, data: bytes) -> None:
        t = time.monotonic()
        if channel == COMMAND:
            m = decode_leg_control_command(data)
        elif channel == RUN_COMMAND:
            m = eat_run_cmd_t.decode(data)
        elif channel == GUARD_STATUS:
            m = eat_guard_status_t.decode(data)
        else:
            m = eat_twin_status_t.decode(data)
        self.events.append((t, channel, m))
        hook = self.on_run_command
        if channel == RUN_COMMAND and hook is not None:
            hook(t, m)

    def _loop(self) -> None:
        if fifo_thread(self.priority) is None and self.priority > 0:  # this thread only
            self.priority_error = f"SCHED_FIFO {self.priority} refused: the listener runs at normal priority"
        while not self._stop.is_set():
            lcm_io.handle_timeout(self.lc, 20)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)

    def mark(self) -> int:
        """An index into :attr:`events`: ``of(channel, since=mark)`` sees only what came after it."""
        return len(self.events)

    def of(self, channel: str, since: int = 0) -> list[tuple[float, object]]:
        """(time, message) of every ``channel`` message from index ``since`` on."""
        return [(t, m) for t, c, m in self.events[since:] if c == channel]

    def count(self, channel: str, since: int = 0, where: Callable[[object], bool] | None = None) -> int:
        return sum(c == channel and (where is None or where(m)) for _, c, m in self.events[since:])


__all__ = ["CHANNELS", "Wire", "is_damping", "is_policy_command", "is_stop_command"]
