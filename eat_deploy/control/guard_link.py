"""``run``'s side of the guard (docs/robot.md, "The guard"): commands out on ``eat_run_cmd``, status in.

With a guard on the robot's computer, ``run`` never publishes ``spi_debug_cmd``: each command goes to
the guard as an ``eat_run_cmd_t`` with the next sequence number, and the guard forwards it.  The
guard's ``eat_guard_status`` (10 Hz and at every change) tells ``run`` that a guard is there and
ready for a sender (mode *waiting*), and whether it has taken over (mode *soft stop* or later), which
ends ``run`` (exit 11): the guard then ignores every further command until it is restarted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import lcm
import numpy as np

from lcm_types import eat_guard_status_t, eat_run_cmd_t
from lcm_types.channels import GUARD_STATUS, RUN_COMMAND, GuardMode
from lcm_types.channels import GuardReason as Reason

#: the guard's status is gone after this [s] (it publishes at 10 Hz): the guard died or the link broke
STATUS_STALE_S = 0.5


@dataclass
class GuardStatus:
    mode: GuardMode
    reason: Reason
    last_sequence: int
    received_at: float


class GuardLink:
    """Publishes ``eat_run_cmd`` with consecutive sequence numbers; keeps the newest guard status."""

    def __init__(self, lc: lcm.LCM, clock: Callable[[], float] = time.monotonic) -> None:
        self.lc = lc
        self.clock = clock
        self.status: GuardStatus | None = None
        self.sequence = 0
        self.malformed = 0
        self._sub = lc.subscribe(GUARD_STATUS, self._on_status)

    def close(self) -> None:
        if self._sub is not None:
            self.lc.unsubscribe(self._sub)
            self._sub = None

    def _on_status(self, channel: str, data: bytes) -> None:
        try:
            m = eat_guard_status_t.decode(data)
            mode, reason = GuardMode(m.mode), Reason(m.reason)
        except Exception:  # a wrong type or an unknown code: counted, never acted on
            self.malformed += 1
            return
        self.status = GuardStatus(mode, reason, int(m.last_sequence), self.clock())

    def send(self, mode: int, q_wire: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
        """One command to the guard (``q_wire``: as on the wire, joint offsets applied)."""
        self.lc.publish(RUN_COMMAND, self.encode(mode, q_wire, kp, kd))

    def encode(self, mode: int, q_wire: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> bytes:
        """The next command to the guard, encoded (with the next sequence number), for the caller to publish."""
        self.sequence += 1
        msg = eat_run_cmd_t()
        msg.timestamp_us = time.time_ns() // 1000
        msg.sequence = self.sequence
        msg.mode = int(mode)
        msg.q_des = [float(v) for v in q_wire]
        msg.kp_joint = [float(v) for v in kp]
        msg.kd_joint = [float(v) for v in kd]
        return msg.encode()

    def not_ready(self) -> str | None:
        """Why ``run`` cannot start under the guard now (None: it waits for a sender)."""
        st = self.status
        if st is None:
            return f"no guard status ({GUARD_STATUS}) yet"
        if st.mode == GuardMode.STARTING:
            return "the guard is still starting"
        if st.mode == GuardMode.FORWARDING:
            return "the guard is forwarding another sender (a second eat-deploy run?)"
        if st.mode >= GuardMode.SOFT_STOP:
            return f"the guard has taken over ({st.reason.label}) and damps until it is restarted"
        return None

    def refusal(self, waited: float) -> str:
        """The one-line refusal after ``waited`` seconds without a ready guard."""
        why = self.not_ready()
        if self.status is None:
            return (f"no guard: no {GUARD_STATUS} within {waited:g} s; start `eat-deploy guard` on the robot's "
                    "computer, or pass --no-guard (twin rehearsals only)")
        return f"refusing to start: {why}"

    def takeover(self) -> str | None:
        """None while the guard forwards (or waits), else why ``run`` must stop (it took over or stopped)."""
        st = self.status
        if st is None or st.mode < GuardMode.SOFT_STOP:
            return None
        return f"the guard took over: {st.reason.label}" if st.reason != Reason.NONE else "the guard stopped"

    def status_stale(self, now: float) -> bool:
        return self.status is None or now - self.status.received_at > STATUS_STALE_S


__all__ = ["GuardLink", "GuardStatus", "STATUS_STALE_S"]
