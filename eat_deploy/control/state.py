"""What the controller knows about the robot: the latest messages, when they came, what was bad.

:class:`StateStore` subscribes to the robot's state channels (and the gamepad and the twin's
status) on one LCM instance and keeps, per channel, the newest decoded message with its
receive time on the controller's monotonic clock.  Anything that does not decode (random
bytes, a wrong fingerprint such as a walk-these-ways type on ``leg_control_data``, a
truncated packet) or that decodes to non-finite numbers is **counted and ignored**: one bad
packet must never stop the controller, and a stream of them shows up as stale state.

``state_sequence`` counts accepted ``leg_control_data`` messages (the robot sends no
sequence number of its own); telemetry reports the one each command was computed from.

With a :class:`sim_twin.own_estimator.StreamEstimate` (``velocity``), every accepted
``leg_control_data`` also goes to the controller's own velocity estimate with the latest
``microstrain`` sample, in arrival order, from the message as sent (``eat-deploy replay estimate``
recomputes it from a log the same way).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import lcm
import numpy as np

from calibration.joints import apply_offsets
from eat_deploy.control.steering import Sticks
from lcm_types import eat_twin_status_t, gamepad_lcmt
from lcm_types.channels import GAMEPAD, IMU, LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS
from lcm_types.fast import decode_leg_control_data, decode_microstrain, decode_state_estimator
from sim_twin.own_estimator import StreamEstimate, imu_sample

#: the channels the store keeps (names: :mod:`lcm_types.channels`)
SUBSCRIBED = (LEG_DATA, STATE_ESTIMATOR, IMU, GAMEPAD, TWIN_STATUS)


@dataclass
class LegData:
    q: np.ndarray
    qd: np.ndarray
    tau_est: np.ndarray
    received_at: float  # controller clock
    sequence: int
    received_wall: float  # time.perf_counter(), for latency figures in every mode


@dataclass
class Estimate:
    p: np.ndarray
    v_body: np.ndarray
    rpy: np.ndarray
    omega_body: np.ndarray
    quat: np.ndarray
    received_at: float


@dataclass
class Imu:
    quat: np.ndarray  # (w, x, y, z), unit
    gyro: np.ndarray
    acc: np.ndarray
    received_at: float


@dataclass
class Gamepad:
    go: bool  # A or Start held
    stop: bool  # B or Back held
    received_at: float
    sticks: Sticks  # the analog sticks and the stand/walk toggle (eat_deploy.control.steering)


@dataclass
class TwinStatus:
    physics_step: int
    sim_time: float
    fell: bool
    embodiment: tuple[float, float, float]
    received_at: float


def _decode_gamepad(data: bytes, now: float) -> Gamepad:
    m = gamepad_lcmt.decode(data)
    left, right = tuple(float(v) for v in m.leftStickAnalog), tuple(float(v) for v in m.rightStickAnalog)
    if not np.all(np.isfinite(left + right)):
        raise ValueError("non-finite stick reading")
    return Gamepad(bool(m.a or m.start), bool(m.b or m.back), now, Sticks(left, right, bool(m.x), now))


class StateStore:
    """Latest robot state from LCM, with receive times; malformed packets counted, never fatal."""

    def __init__(
        self,
        lc: lcm.LCM,
        clock: Callable[[], float] = time.monotonic,
        on_message: Callable[[str, bytes], None] | None = None,
        joint_offsets: np.ndarray | None = None,
        velocity: StreamEstimate | None = None,
    ) -> None:
        self.lc = lc
        #: the own velocity estimate, updated on every accepted leg message (None: not computed)
        self.velocity = velocity
        #: accepted leg messages (with the IMU sample of their arrival) the estimate has not taken yet
        self._pending: list[tuple[dict, tuple | None]] = []
        #: encoder zero offsets (measured - true), removed from every q before anyone sees it
        self.joint_offsets = joint_offsets
        self.clock = clock
        self.leg: LegData | None = None
        self.estimate: Estimate | None = None
        self.imu: Imu | None = None
        self.gamepad: Gamepad | None = None
        self.status: TwinStatus | None = None
        self.received: Counter[str] = Counter()
        self.malformed: Counter[str] = Counter()
        self.leg_sequence = 0
        #: called for every accepted eat_twin_status (lock-step turn signal)
        self.on_status: Callable[[TwinStatus], None] | None = None
        self._on_message = on_message
        self._subs = [
            lc.subscribe(LEG_DATA, self._on_leg),
            lc.subscribe(STATE_ESTIMATOR, self._on_estimate),
            lc.subscribe(GAMEPAD, self._on_gamepad),
            lc.subscribe(TWIN_STATUS, self._on_status),
        ]
        if velocity is not None:  # the IMU (1 kHz) only where an estimate needs it: not in the guard
            self._subs.append(lc.subscribe(IMU, self._on_imu))

    def close(self) -> None:
        for sub in self._subs:
            self.lc.unsubscribe(sub)
        self._subs = []

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())

    # --- handlers (never raise) ---------------------------------------------------------------
    def _bad(self, channel: str) -> None:
        self.malformed[channel] += 1

    def _on_leg(self, channel: str, data: bytes) -> None:
        now, wall = self.clock(), time.perf_counter()
        if self._on_message is not None:
            self._on_message(channel, data)
        try:
            m = decode_leg_control_data(data)
        except Exception:  # any decode failure is a malformed packet
            return self._bad(channel)
        if not (np.all(np.isfinite(m["q"])) and np.all(np.isfinite(m["qd"]))):
            return self._bad(channel)
        self.received[channel] += 1
        self.leg_sequence += 1
        q = m["q"].astype(np.float64)
        if self.joint_offsets is not None:
            q = apply_offsets(q, self.joint_offsets)
        self.leg = LegData(
            q,
            m["qd"].astype(np.float64),
            m["tau_est"].astype(np.float64),
            now,
            self.leg_sequence,
            wall,
        )
        if self.velocity is not None:  # the update itself waits for catch_up(): off the path to the command
            self._pending.append((m, self.velocity.imu))

    def _on_imu(self, channel: str, data: bytes) -> None:
        now = self.clock()
        if self._on_message is not None:
            self._on_message(channel, data)
        try:
            m = decode_microstrain(data)
        except Exception:
            return self._bad(channel)
        sample = imu_sample(m)
        if sample is None:
            return self._bad(channel)
        self.received[channel] += 1
        self.imu = Imu(*sample, now)
        if self.velocity is not None:
            self.velocity.imu = sample

    def _on_estimate(self, channel: str, data: bytes) -> None:
        now = self.clock()
        if self._on_message is not None:
            self._on_message(channel, data)
        try:
            m = decode_state_estimator(data)
        except Exception:
            return self._bad(channel)
        if not all(np.all(np.isfinite(m[k])) for k in ("vBody", "rpy", "omegaBody", "quat")):
            return self._bad(channel)
        quat = m["quat"].astype(np.float64)
        norm = float(np.linalg.norm(quat))
        if not 0.5 < norm < 1.5:  # not an orientation at all
            return self._bad(channel)
        self.received[channel] += 1
        self.estimate = Estimate(
            m["p"].astype(np.float64),
            m["vBody"].astype(np.float64),
            m["rpy"].astype(np.float64),
            m["omegaBody"].astype(np.float64),
            quat / norm,
            now,
        )

    def _on_gamepad(self, channel: str, data: bytes) -> None:
        now = self.clock()
        if self._on_message is not None:
            self._on_message(channel, data)
        try:
            pad = _decode_gamepad(data, now)
        except Exception:
            return self._bad(channel)
        self.received[channel] += 1
        self.gamepad = pad

    def _on_status(self, channel: str, data: bytes) -> None:
        now = self.clock()
        if self._on_message is not None:
            self._on_message(channel, data)
        try:
            m = eat_twin_status_t.decode(data)
            status = TwinStatus(
                int(m.physics_step),
                float(m.sim_time),
                bool(m.fell),
                tuple(float(v) for v in m.embodiment),
                now,
            )
        except Exception:
            return self._bad(channel)
        self.received[channel] += 1
        self.status = status
        if self.on_status is not None:
            self.on_status(status)

    # --- queries --------------------------------------------------------------------------------
    def catch_up(self, keep: int = 0) -> None:
        """Update the own estimate with the pending leg messages, in arrival order, each with the IMU sample of its
        arrival, all but the newest ``keep``: the controller keeps the newest one's update for after its command,
        and the runner catches up in its idle time."""
        n = len(self._pending) - keep
        if n <= 0 or self.velocity is None:
            return
        latest = self.velocity.imu
        for m, imu in self._pending[:n]:
            self.velocity.imu = imu
            self.velocity.on_leg(m)
        self.velocity.imu = latest
        del self._pending[:n]

    def imu_received_at(self) -> float | None:
        return None if self.imu is None else self.imu.received_at

    def state_received_at(self) -> float | None:
        """Receive time of the *older* of the two state streams (both are needed), or None."""
        if self.leg is None or self.estimate is None:
            return None
        return min(self.leg.received_at, self.estimate.received_at)
