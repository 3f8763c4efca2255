"""The twin's LCM face: publishes what the Mini Cheetah publishes, accepts what it accepts.

Channels (docs/protocol.md): ``leg_control_data``, ``state_estimator`` (the robot's estimate or,
in cheater mode, ground truth: :mod:`sim_twin.estimator`) and
``leg_control_command`` (the command actually applied) every 2 ms, ``microstrain`` every
1 ms, ``main_cheetah_visualization`` at ~60 Hz and ``eat_twin_status`` at 10 Hz.  It listens
on ``spi_debug_cmd`` exactly as the stock ``MiniCheetahSpi_Controller`` does: each 500 Hz
controller tick it copies only ``q_des``, ``kp_joint`` and ``kd_joint`` (``qd_des`` and
``tau_ff`` are ignored, i.e. zero), legs stay disabled until a first command arrives, and
the last command is held forever.  ``eat_twin_control`` resets, pauses, steps, reshapes,
pushes and re-terrains the twin.

In-process use (tests, ``eat-deploy demo``)::

    server = TwinServer(Twin(...), lcm.LCM("memq://"))
    server.advance(0.02)      # simulate 20 ms: publish when due, take commands each tick

:meth:`TwinServer.run` is the standalone loop with three pacings: ``realtime`` (sleeps to
the wall clock and reports the real-time factor), ``free`` (as fast as possible) and
``lockstep`` (simulate one period, publish ``eat_twin_status`` as the controller's turn
signal, then wait for its command: deterministic).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import lcm
import numpy as np

from lcm_types import (
    channels,
    cheetah_visualization_lcmt,
    eat_twin_control_t,
    eat_twin_status_t,
)
from lcm_types.fast import (
    decode_leg_control_command,
    encode_leg_control_command,
    encode_leg_control_data,
    encode_microstrain_sample,
    encode_state_estimator,
)
from sim_twin import lcm_io, robot
from sim_twin.embodiment import Embodiment
from sim_twin.terrain import Terrain
from sim_twin.twin import JointCommand, Twin

CONTROL_TICK = 0.002  # the robot's leg-controller / SPI period (500 Hz)
IMU_TICK = robot.IMU_PERIOD  # MicroStrain logger period (1 kHz)
VIS_TICK = 1 / 60
STATUS_TICK = 0.1
LOCKSTEP_PERIOD = 0.02  # one policy step
_ZERO12 = np.zeros(12)



class TwinControl:
    """Codes of ``eat_twin_control_t.command`` (see its .lcm file)."""

    NONE, RESET, PAUSE, RESUME, STEP, SET_EMBODIMENT, PUSH, SET_TERRAIN, SHUTDOWN = range(9)
    #: ``eat_twin_control_t.terrain`` codes: the message carries a step's height and distance and the friction,
    #: not the rough patch's height and seed nor the sill's, so ``rough`` and ``sill`` are start-up only
    TERRAINS = {0: "flat", 1: "step"}


def control_terrain(msg: eat_twin_control_t) -> Terrain:
    """The terrain a set-terrain message asks for; ValueError for a code it cannot carry."""
    kind = TwinControl.TERRAINS.get(int(msg.terrain))
    if kind is None:
        raise ValueError(f"set terrain: code {msg.terrain} is not one eat_twin_control carries (0 flat, 1 step); "
                         "rough and sill are set when the twin starts (eat-deploy twin --terrain)")
    return Terrain(kind, float(msg.step_height), float(msg.step_distance) or 0.5, float(msg.friction) or 1.0)


@dataclass
class ServerStats:
    commands: int = 0
    bad_commands: int = 0
    published: int = 0


def _every(period: float, dt: float) -> int:
    """Physics steps per publishing period (at least 1)."""
    return max(1, round(period / dt))


class TwinServer:
    """Runs a :class:`Twin` behind the Mini Cheetah's LCM channels."""

    def __init__(self, twin: Twin, lc: lcm.LCM, record: Path | None = None, estimator: str | None = None) -> None:
        """``estimator``: what ``state_estimator`` carries, ``"robot"`` (the robot's estimate) or
        ``"cheater"`` (ground truth); None keeps the twin's setting (:class:`sim_twin.twin.Twin`)."""
        if estimator is not None and estimator != twin.estimator:
            twin.set_estimator(estimator)
        self.twin = twin
        self.lc = lc
        self.stats = ServerStats()
        self.paused = False
        self.shutdown = False
        self.rtf = 0.0
        self.last_error = ""
        self._pending_steps = 0
        self._log = lcm.EventLog(str(record), "w", overwrite=True) if record else None
        self._good_packets = 0
        self._encoded_command: JointCommand | None = None
        self._command_bytes = b""
        self._set_rates()
        self._subs = [
            lc.subscribe(channels.COMMAND, self._on_command),
            lc.subscribe(channels.TWIN_CONTROL, self._on_control),
        ]
        self._turn_callbacks: list[Callable[[], None]] = []
        #: called as ``observer(channel, data)`` after every message the twin publishes (a live view)
        self.observers: list[Callable[[str, bytes], None]] = []
        #: channels the twin stops publishing (a fault: a dead sensor, e.g. ``microstrain`` while the legs go on)
        self.muted: set[str] = set()

    def _set_rates(self) -> None:
        dt = self.twin.dt
        self._data_every = _every(CONTROL_TICK, dt)
        self._imu_every = _every(IMU_TICK, dt)
        self._vis_every = _every(VIS_TICK, dt)
        self._status_every = _every(STATUS_TICK, dt)
        # the mid-tick IMU sample can be read back from the model's delayed IMU sensors
        late = self.twin.model.sensor("imu_quat_late").id
        self._read_back = (self._data_every == 2 * self._imu_every
                           and abs(self.twin.model.sensor_delay[late] - self._imu_every * dt) < 1e-9)

    def close(self) -> None:
        for sub in self._subs:
            self.lc.unsubscribe(sub)
        self._subs = []
        if self._log is not None:
            self._log.close()
            self._log = None

    # --- publishing -----------------------------------------------------------------
    def _publish(self, channel: str, data: bytes) -> None:
        if channel in self.muted:
            return
        self.lc.publish(channel, data)
        self.stats.published += 1
        if self._log is not None:
            self._log.write_event(time.time_ns() // 1000, channel, data)
        for observer in self.observers:
            observer(channel, data)

    def publish_state(self) -> None:
        """One controller tick's messages: joint data, state estimate, applied command."""
        s = self.twin.state()
        c = self.twin.command
        self._publish(channels.LEG_DATA, encode_leg_control_data(s.q, s.qd, s.p, s.v, s.tau_est))
        self._publish(
            channels.STATE_ESTIMATOR,
            encode_state_estimator(s.position, s.v_world, s.v_body, s.rpy, s.omega_body, s.omega_world, s.quat),
        )
        if c is not self._encoded_command:  # commands change at 50 Hz, this runs at 500 Hz
            self._encoded_command = c
            self._command_bytes = encode_leg_control_command(
                c.tau_ff, _ZERO12, c.q_des, c.qd_des, _ZERO12, _ZERO12, _ZERO12, _ZERO12, c.kp, c.kd
            )
        self._publish(channels.APPLIED_COMMAND, self._command_bytes)

    def publish_imu(self, late: bool = False) -> None:
        """One MicroStrain sample: the current one, or (``late``) the one of an IMU period ago."""
        self._good_packets += 1
        self._publish(channels.IMU,
                      encode_microstrain_sample(self.twin.imu(late), self._good_packets, 0))

    def publish_visualization(self) -> None:
        msg = cheetah_visualization_lcmt()
        d = self.twin.data
        msg.q = d.qpos[7:].tolist()
        msg.x = d.qpos[:3].tolist()
        msg.quat = d.qpos[3:7].tolist()
        msg.rgba = [0.75, 0.15, 0.12, 1.0]
        self._publish(channels.VISUALIZATION, msg.encode())

    def publish_status(self) -> None:
        msg = eat_twin_status_t()
        t = self.twin
        msg.timestamp_us = time.time_ns() // 1000
        msg.physics_step = t.physics_steps
        msg.sim_time = t.time
        msg.rtf = float(self.rtf)
        msg.paused = int(self.paused)
        msg.embodiment = t.embodiment.to_list()
        msg.base_position = t.base_position.tolist()
        msg.base_quat = t.data.qpos[3:7].tolist()
        msg.fell = int(t.fallen())
        self._publish(channels.TWIN_STATUS, msg.encode())

    # --- receiving ------------------------------------------------------------------
    def _record_in(self, channel: str, data: bytes) -> None:
        if self._log is not None:
            self._log.write_event(time.time_ns() // 1000, channel, data)

    def _on_command(self, channel: str, data: bytes) -> None:
        self._record_in(channel, data)
        try:
            cmd = decode_leg_control_command(data)
        except ValueError:
            self.stats.bad_commands += 1
            return
        values = (cmd["q_des"], cmd["kp_joint"], cmd["kd_joint"])
        if not all(np.all(np.isfinite(v)) for v in values):
            self.stats.bad_commands += 1  # the spine would receive garbage; we refuse it
            return
        self.stats.commands += 1
        self.twin.set_command(JointCommand.spi_debug(*values))

    def _on_control(self, channel: str, data: bytes) -> None:
        self._record_in(channel, data)
        try:
            msg = eat_twin_control_t.decode(data)
        except ValueError:
            self.stats.bad_commands += 1
            return
        try:
            self.apply_control(msg)
        except ValueError as exc:  # an invalid embodiment or terrain: refuse it, keep serving
            self.stats.bad_commands += 1
            self.last_error = str(exc)

    def apply_control(self, msg: eat_twin_control_t) -> None:
        """Act on one twin-control message (also used in-process)."""
        t, code = self.twin, msg.command
        if code == TwinControl.RESET:
            t.reset()
        elif code == TwinControl.PAUSE:
            self.paused = True
        elif code == TwinControl.RESUME:
            self.paused = False
        elif code == TwinControl.STEP:
            self._pending_steps += max(0, int(msg.n_steps))
        elif code == TwinControl.SET_EMBODIMENT:
            # float32 on the wire: round to the micrometre so 0.35 stays 0.35
            t.set_embodiment(Embodiment.from_sequence([round(v, 6) for v in msg.embodiment]))
        elif code == TwinControl.PUSH:
            t.push(np.array(msg.push_velocity, dtype=np.float64))
        elif code == TwinControl.SET_TERRAIN:
            t.set_terrain(control_terrain(msg))
        elif code == TwinControl.SHUTDOWN:
            self.shutdown = True

    # --- stepping -------------------------------------------------------------------
    def _tick(self, steps: int, read_back: bool = False) -> None:
        """Publish what is due at the current physics step, then simulate ``steps`` steps.

        ``read_back``: the steps cross one IMU sample and end one IMU period after it, so that
        sample is published afterwards from the delayed IMU sensors (same values, same order).
        """
        twin = self.twin
        k = twin.physics_steps
        if k % self._data_every == 0:
            lcm_io.drain(self.lc)  # the stock controller copies the latest command each tick
            self.publish_state()
        if k % self._imu_every == 0:
            self.publish_imu()
        if k % self._vis_every < steps:
            self.publish_visualization()
        if k % self._status_every < steps:
            self.publish_status()
        twin.step(steps)
        if read_back:
            self.publish_imu(late=True)

    def advance(self, seconds: float) -> None:
        """Simulate ``seconds`` (rounded to physics steps), publishing and receiving as due.

        Python runs once per controller tick (500 Hz); between ticks MuJoCo steps natively,
        and the IMU sample in the middle of a tick is read back from the delayed IMU sensors.
        """
        n = max(1, round(seconds / self.twin.dt))
        imu, data = self._imu_every, self._data_every
        while n > 0:
            k = self.twin.physics_steps
            steps = min(n, data - k % data)
            mid = k - k % imu + imu  # the next IMU sample after k
            read_back = False
            if mid < k + steps:
                if self._read_back and k + steps == mid + imu:
                    read_back = True
                else:
                    steps = mid - k
            self._tick(steps, read_back)
            n -= steps

    def poll(self) -> None:
        """Take every message waiting, without blocking (paused or in-process use)."""
        lcm_io.drain(self.lc)
        if self._pending_steps > 0:
            steps, self._pending_steps = self._pending_steps, 0
            self.advance(steps * self.twin.dt)

    # --- standalone loop ------------------------------------------------------------
    def run(
        self,
        seconds: float | None = None,
        pacing: str = "realtime",
        on_tick: Callable[[TwinServer, float], None] | None = None,
        lockstep_timeout: float = 5.0,
    ) -> None:
        """Serve until ``seconds`` of simulated time, a shutdown message or Ctrl-C.

        ``on_tick(server, wall_elapsed)`` is called about 10 times a second (dashboards).
        """
        if pacing not in ("realtime", "free", "lockstep"):
            raise ValueError(f"pacing must be realtime, free or lockstep, got {pacing!r}")
        # real time: sleep after every controller tick so state leaves evenly every 2 ms,
        # as on the robot (a 20 ms chunk would publish 10 states in a burst)
        chunk = CONTROL_TICK if pacing == "realtime" else LOCKSTEP_PERIOD
        # the pacer's own clock: simulated seconds served since the start, which a reset (the twin's time back to 0)
        # does not rewind, and wall seconds not counting the pauses
        t0_wall, sim = time.perf_counter(), 0.0
        last_report = t0_wall
        while not self.shutdown and (seconds is None or sim < seconds - 1e-9):
            if self.paused:
                paused_at = time.perf_counter()
                lcm_io.handle_timeout(self.lc, 20)
                self.poll()
                t0_wall += time.perf_counter() - paused_at
                if self.shutdown:
                    break
                self.publish_status()
                continue
            before = self.stats.commands
            self.advance(chunk)
            sim += chunk
            if pacing == "lockstep":
                self.publish_status()  # the controller's turn
                self._wait_for_command(before, lockstep_timeout)
            elapsed = time.perf_counter() - t0_wall
            if pacing == "realtime" and sim > elapsed:
                time.sleep(sim - elapsed)
                elapsed = time.perf_counter() - t0_wall
            self.rtf = sim / max(elapsed, 1e-9)
            if on_tick is not None and elapsed - (last_report - t0_wall) >= 0.1:
                last_report = time.perf_counter()
                on_tick(self, elapsed)

    def _wait_for_command(self, before: int, timeout: float) -> None:
        """Lock-step: block until a new command (or a control message) arrives."""
        deadline = time.monotonic() + timeout
        while self.stats.commands == before and not self.shutdown:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return  # no controller: keep simulating (the robot would hold its last command)
            lcm_io.handle_timeout(self.lc, max(1, int(remaining * 1000)))


def lcm_instance(url: str | None) -> lcm.LCM:
    """An LCM instance for ``url`` (None: $LCM_DEFAULT_URL, else LCM's host-only default)."""
    try:
        return lcm.LCM(url) if url else lcm.LCM()
    except RuntimeError as exc:
        raise ValueError(f"cannot open LCM URL {url!r}: {exc}") from None
