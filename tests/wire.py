"""An independent listener on the udpm wire, for the tests that run processes against a twin.

It hears what the robot would hear (``spi_debug_cmd``) and what it says (``leg_control_data``,
``state_estimator``), each with its arrival time, on an LCM instance of its own in a thread.
"""

from __future__ import annotations

import threading
import time

import lcm
import numpy as np

from lcm_types.channels import COMMAND, LEG_DATA, STATE_ESTIMATOR
from lcm_types.fast import decode_leg_control_command, decode_leg_control_data, decode_state_estimator

DECODERS = {COMMAND: decode_leg_control_command, LEG_DATA: decode_leg_control_data,
            STATE_ESTIMATOR: decode_state_estimator}


class Wire:
    """(arrival time, channel, decoded message) of every message on ``channels``."""

    def __init__(self, url: str, channels=(COMMAND,)) -> None:
        self.lc = lcm.LCM(url)
        self.events: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()
        for ch in channels:
            self.lc.subscribe(ch, self._on)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _on(self, channel: str, data: bytes) -> None:
        m = DECODERS[channel](data)
        with self.lock:
            self.events.append((time.monotonic(), channel, m))

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.lc.handle_timeout(20)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)

    def of(self, channel: str) -> list[tuple[float, dict]]:
        with self.lock:
            return [(t, m) for t, c, m in self.events if c == channel]

    def kp(self) -> list[float]:
        """The largest kp of each ``spi_debug_cmd`` heard, in order."""
        return [float(np.max(m["kp_joint"])) for _, m in self.of(COMMAND)]

    def wait_for(self, predicate, timeout: float, proc=None) -> None:
        """Until ``predicate()`` holds (an AssertionError after ``timeout`` s, or when ``proc`` exits first)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and (proc is None or proc.poll() is None):
            if predicate():
                return
            time.sleep(0.01)
        raise AssertionError(f"condition not reached within {timeout} s" + (f" (exit {proc.poll()})" if proc else ""))
