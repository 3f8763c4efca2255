"""Telemetry on ``eat_telemetry`` (one ``eat_telemetry_t`` per controller step) and the LCM log.

Every message carries a monotonic ``sequence`` (one per step, commands and telemetry share
it), the ``state_sequence`` of the ``leg_control_data`` message the command was computed
from, that state's age when the command went out, and the policy's inference time.

:class:`LcmRecorder` writes ``--log PATH``: a standard LCM event log (``lcm.EventLog``,
playable with ``lcm-logplayer``, readable with ``lcm.EventLog``) holding every message the
controller received on any channel and every message it sent, stamped in microseconds since
the Unix epoch.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import lcm
import numpy as np

from lcm_types import eat_telemetry_t
from lcm_types.channels import TELEMETRY


def now_us() -> int:
    return time.time_ns() // 1000


class LcmRecorder:
    """An LCM event log of everything in and out (``--log``)."""

    def __init__(self, path: str | Path, lc: lcm.LCM | None = None, own_channels: tuple[str, ...] = ()) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._log = lcm.EventLog(str(self.path), "w", overwrite=True)
        self._lock = threading.Lock()
        self._own = set(own_channels)
        self.events = 0
        #: the write error that stopped the log (None while it works), and who hears of it (called once)
        self.error: OSError | None = None
        self.on_error: Callable[[OSError], None] | None = None
        self._lc = lc
        self._sub = lc.subscribe(".*", self._on_any) if lc is not None else None

    def _on_any(self, channel: str, data: bytes) -> None:
        # messages this process sends are written when sent (exact send time), not when they loop back
        if channel not in self._own:
            self.write(channel, data)

    def write(self, channel: str, data: bytes, utime: int | None = None) -> None:
        with self._lock:
            if self._log is None:
                return
            try:
                self._log.write_event(utime if utime is not None else now_us(), channel, data)
            except OSError as exc:  # a full disk stops the log, never the caller (the control loop)
                return self._fail(exc)
            self.events += 1

    def _fail(self, exc: OSError) -> None:
        log, self._log = self._log, None
        try:
            log.close()
        except OSError:
            pass
        if self.error is None:
            self.error = exc
            if self.on_error is not None:
                self.on_error(exc)

    def close(self) -> None:
        if self._sub is not None and self._lc is not None:
            self._lc.unsubscribe(self._sub)
            self._sub = None
        with self._lock:
            if self._log is not None:
                try:
                    self._log.close()
                except OSError as exc:  # the last buffered events did not fit
                    self._fail(exc)
                self._log = None


class Telemetry:
    """Publishes ``eat_telemetry_t`` and the PD command, and records both when logging."""

    def __init__(self, lc: lcm.LCM, policy: str, embodiment: np.ndarray, recorder: LcmRecorder | None = None) -> None:
        self.lc = lc
        self.recorder = recorder
        self.policy = policy
        self.embodiment = [float(v) for v in np.asarray(embodiment).reshape(3)]
        self.sequence = 0
        #: observers of every message sent, called as ``tap(channel, data)`` after the publish (the live view)
        self.taps: list[Callable[[str, bytes], None]] = []

    def publish(self, channel: str, data: bytes) -> None:
        self.lc.publish(channel, data)
        if self.recorder is not None:
            self.recorder.write(channel, data)
        for tap in self.taps:
            tap(channel, data)

    def send(
        self,
        *,
        mode: int,
        safety_event: int = 0,
        state_sequence: int = 0,
        state_age_ms: float = 0.0,
        inference_ms: float = 0.0,
        action: np.ndarray | None = None,
        q_des: np.ndarray | None = None,
        observation: np.ndarray | None = None,
        distance_m: float = 0.0,
    ) -> eat_telemetry_t:
        m = eat_telemetry_t()
        m.timestamp_us = now_us()
        m.sequence = self.sequence
        m.state_sequence = int(state_sequence)
        m.state_age_ms = float(state_age_ms)
        m.inference_ms = float(inference_ms)
        m.mode = int(mode)
        m.safety_event = int(safety_event)
        if action is not None:
            m.action = _floats(action, 12)
        if q_des is not None:
            m.q_des = _floats(q_des, 12)
        if observation is not None:
            m.observation = _floats(np.asarray(observation).reshape(-1)[:45], 45)
        m.embodiment = self.embodiment
        m.policy = self.policy
        m.distance_m = float(distance_m)
        self.publish(TELEMETRY, m.encode())
        self.sequence += 1
        return m


def _floats(values, n: int) -> list[float]:
    """Finite float32-representable values for the wire (NaN kept as NaN; +-inf capped to float32)."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)[:n]
    arr = np.clip(arr, -3.0e38, 3.0e38)  # struct.pack('>f') overflows beyond float32
    out = arr.tolist()
    return out + [0.0] * (n - len(out))
