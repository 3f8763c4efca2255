"""The guard's state machine: check and forward ``run``'s commands, or take over with the soft stop.

Driven by two entry points on the guard's clock: the LCM handlers (a command is checked and
forwarded the moment it arrives) and :meth:`Guard.tick`, which the runner calls after every message
and at each deadline (:meth:`Guard.next_wake`), so a silence is answered right after its 50 ms.

Modes (``eat_guard_status_t``):

1. **starting**: listens for ``START_LISTEN_S`` and for fresh state, sending nothing.  Another
   ``spi_debug_cmd`` sender -> refused (exit 3); no fresh state within ``wait_timeout`` -> refused.
2. **waiting**: damping at 50 Hz until a first command arrives on ``eat_run_cmd``.  It is forwarded
   only if the state is fresh, the trunk level and the gamepad fresh (unless ``gamepad=False``);
   else the guard takes over at once (damping: nothing holds the robot up yet).
3. **forwarding**: each command is checked (sequence, finite, gains, joint limits) and rate-limited
   (``safety.MAX_TARGET_STEP_RAD`` from the previous target), then published.  Between commands:
   silence, stale state or gamepad, B/Back, tilt, joint speed, geofence.  A sender's last command
   (mode 5, damping) returns the guard to waiting: a clean end of run is no takeover.
4. **soft stop** (:mod:`eat_deploy.control.soft_stop`) then **damping**, for good: no command is
   forwarded again until the guard is restarted.  Tilt and a non-finite state damp at once.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

import lcm
import numpy as np

from calibration.joints import apply_offsets, command_offsets
from eat_deploy.control import safety
from eat_deploy.control.own_commands import WARNING as OWN_WARNING
from eat_deploy.control.own_commands import OwnCommands
from eat_deploy.control.shutdown import interrupted_by
from eat_deploy.control.soft_stop import SoftStop
from eat_deploy.control.state import StateStore
from eat_deploy.exit_codes import ExitCode
from eat_deploy.guard import modes
from eat_deploy.guard.modes import Mode, Reason
from lcm_types import eat_guard_status_t, eat_run_cmd_t
from lcm_types.channels import COMMAND, GAMEPAD, GUARD_STATUS, LAST_COMMAND_MODE, LEG_DATA, RUN_COMMAND, STATE_ESTIMATOR
from lcm_types.fast import decode_leg_control_data, decode_state_estimator, encode_leg_control_command
from sim_twin import robot

PERIOD_S = 0.02
#: listen this long for another spi_debug_cmd sender before sending anything (5 periods of a 50 Hz one)
START_LISTEN_S = 0.1
STATUS_PERIOD_S = 0.1
#: damping sent after an end request, once the soft stop is done, before the guard exits
END_DAMPING_S = 0.2
_ZERO12 = np.zeros(robot.NUM_JOINTS)


@dataclass
class GuardConfig:
    #: take over when the gamepad stream (``interface``) goes stale (``--no-gamepad``: False)
    gamepad: bool = True
    #: geofence radius [m] around where forwarding began (None: off)
    radius: float | None = None
    #: refuse when no fresh state arrives within this [s]
    wait_timeout: float = 5.0
    silence_timeout: float = safety.STALE_TIMEOUT_S
    stale_timeout: float = safety.STALE_TIMEOUT_S
    gamepad_timeout: float = safety.GAMEPAD_STALE_TIMEOUT_S
    #: joint zero offsets [rad] (measured - true), as ``run`` uses them; None: zeros
    joint_offsets: np.ndarray | None = None


@dataclass
class Takeover:
    reason: Reason
    detail: str
    mode: Mode  # what the guard was doing
    at: float  # guard clock [s] since start
    latency_ms: float  # from the fault to the first takeover command
    damped_at_once: bool

    def as_dict(self) -> dict:
        return {
            "reason": self.reason.label,
            "code": int(self.reason),
            "detail": self.detail,
            "mode": self.mode.label,
            "at_s": round(self.at, 4),
            "latency_ms": round(self.latency_ms, 3),
            "damped_at_once": self.damped_at_once,
        }


class Guard:
    """See the module docstring; ``clock`` is the guard's time base (monotonic, or a simulated one)."""

    def __init__(
        self,
        lc: lcm.LCM,
        config: GuardConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.lc = lc
        self.config = config or GuardConfig()
        self.clock = clock
        self.log = log or (lambda msg: None)
        self.state = StateStore(lc, clock, on_message=self._on_state_message, joint_offsets=self.config.joint_offsets)
        self._subs = [lc.subscribe(RUN_COMMAND, self._on_run_command), lc.subscribe(COMMAND, self._on_spi_command)]
        self.t_start = clock()
        self.mode = Mode.STARTING
        self.exit_code: ExitCode | None = None
        self.stop_reason = ""
        self.refused = ""
        self.takeover: Takeover | None = None
        self.escalation = ""  # a soft stop that had to damp at once (tilt, NaN during the stop)
        self.stop: SoftStop | None = None
        # counts
        self.received = 0
        self.forwarded = 0
        self.rate_limited = 0
        self.ignored = 0
        self.malformed_commands = 0
        self.published = 0
        self.senders = 0
        self.forward_ms: list[float] = []
        # the current sender
        self._sequence: int | None = None
        self.first_sequence: int | None = None
        self.last_sequence = 0
        self._last_command_at: float | None = None
        self._q_prev = np.zeros(robot.NUM_JOINTS)  # last forwarded targets, true joint angles
        self._kp_prev = np.zeros(robot.NUM_JOINTS)
        self._origin: np.ndarray | None = None
        # the first fault seen in a state message since the last tick: (reason, detail, time)
        self._state_fault: tuple[Reason, str, float] | None = None
        self.own_commands = OwnCommands(maxlen=64)
        self._next_publish = 0.0
        self._next_status = 0.0
        self._ending: Reason | None = None
        self._end_at: float | None = None
        self._interrupts = 0
        self._interrupt_reason = interrupted_by()
        self._publish_status(self.t_start)

    # --- outside requests -----------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.mode == Mode.STOPPED

    def interrupt(self, signum: int = signal.SIGINT) -> None:
        """Ctrl-C / SIGTERM / SIGHUP (safe in a signal handler): acted on at the next tick; a second one damps at
        once."""
        if not self._interrupts:
            self._interrupt_reason = interrupted_by(signum)
        self._interrupts += 1

    @property
    def interrupted(self) -> bool:
        return self._interrupts > 0

    def end(self, now: float | None = None, reason: Reason = Reason.END) -> None:
        """End the guard: a forwarded stream is taken over with the soft stop first, then damping, then exit."""
        now = self.clock() if now is None else now
        if self._ending is not None:
            return
        self._ending = reason
        if self.mode == Mode.STARTING:
            if self.state.state_received_at() is None:
                waited = now - self.t_start
                self._refuse(f"no fresh state ({LEG_DATA} + {STATE_ESTIMATOR}) in {waited:.1f} s: is the robot's "
                             "SPI controller running?")
            else:
                self._finish(modes.exit_code(reason), f"ended before anything was sent ({reason.label})")
        elif self.mode == Mode.FORWARDING:
            self._take_over(reason, "the guard is ending" if reason == Reason.END else self._interrupt_reason,
                            now, now)
        elif self.mode == Mode.WAITING:
            self._set_mode(Mode.DAMPING, now)
        if self._end_at is None and self.mode == Mode.DAMPING:
            self._end_at = now

    # --- the handlers -------------------------------------------------------------------------------
    def _on_state_message(self, channel: str, data: bytes) -> None:
        """Every state message, before the StateStore keeps the newest: NaN/Inf, tilt and joint speed are
        checked in each one (several can arrive between two ticks), and a NaN is a fault, not noise."""
        if channel not in (LEG_DATA, STATE_ESTIMATOR) or self._state_fault is not None:
            return
        try:
            m = decode_leg_control_data(data) if channel == LEG_DATA else decode_state_estimator(data)
        except ValueError:
            return  # not the type at all: the StateStore counts it as malformed
        now = self.clock()
        if not all(np.all(np.isfinite(v)) for v in m.values()):
            self._state_fault = (Reason.NONFINITE_STATE, f"non-finite values in {channel}", now)
        elif channel == LEG_DATA and not (speed := safety.check_joint_velocity(m["qd"])).ok:
            self._state_fault = (Reason.JOINT_VELOCITY, speed.detail, now)
        elif channel == STATE_ESTIMATOR and not (tilt := safety.check_tilt(m["rpy"])).ok:
            self._state_fault = (Reason.TILT, tilt.detail, now)

    def _on_spi_command(self, channel: str, data: bytes) -> None:
        if self.own_commands.heard(data) and self.mode != Mode.STARTING:
            self.log(OWN_WARNING.format(channel=COMMAND))

    def _on_run_command(self, channel: str, data: bytes) -> None:
        now, wall = self.clock(), time.perf_counter()
        self.received += 1
        if self.mode not in (Mode.WAITING, Mode.FORWARDING) or self._ending is not None:
            self.ignored += 1
            return
        try:
            m = eat_run_cmd_t.decode(data)
        except Exception:  # a wrong type or a truncated packet: counted, never forwarded
            self.malformed_commands += 1
            return
        problem = self._check_command(m, now)
        if problem is not None:
            reason, detail = problem
            return self._take_over(reason, detail, now, now)
        q_true, kp, kd = self._targets(m)
        active = kp > 0
        previous = np.where(self._kp_prev > 0, self._q_prev, self._measured_q())
        q_out, _ = safety.clamp_q_des(q_true, previous)
        q_out = np.where(active, q_out, q_true)
        if np.any(np.abs(q_out - q_true) > 1e-6):
            self.rate_limited += 1
        self._send(q_out, kp, kd)
        self.forward_ms.append((time.perf_counter() - wall) * 1e3)
        self.forwarded += 1
        if self.mode == Mode.WAITING:
            self.senders += 1
            self.first_sequence = int(m.sequence)
            self._origin = self.state.estimate.p.copy()
            self._set_mode(Mode.FORWARDING, now)
            self.log(f"forwarding {RUN_COMMAND} (sequence from {m.sequence})")
        self._q_prev, self._kp_prev = q_out, kp
        self._sequence = self.last_sequence = int(m.sequence)
        self._last_command_at = now
        if m.mode == LAST_COMMAND_MODE:  # the sender's clean end: damping continues, the next sender may start
            self._sequence, self._last_command_at = None, None
            self._set_mode(Mode.WAITING, now)
            self._next_publish = now + PERIOD_S
            self.log(f"the sender ended (sequence {m.sequence}); waiting for the next one")

    def _check_command(self, m: eat_run_cmd_t, now: float) -> tuple[Reason, str] | None:
        """Why command ``m`` must not be forwarded (and the guard takes over), or None."""
        seq = safety.check_sequence(self._sequence, int(m.sequence))
        if not seq.ok:
            return Reason.SEQUENCE, seq.detail
        for name in ("q_des", "kp_joint", "kd_joint"):
            finite = safety.check_finite(name, np.asarray(getattr(m, name)))
            if not finite.ok:
                return Reason.BAD_COMMAND, finite.detail
        q_true, kp, kd = self._targets(m)
        gains = safety.check_gains(kp, kd)
        if gains is not None:
            return Reason.BAD_COMMAND, gains
        limits = safety.check_joint_targets(q_true, active=kp > 0)
        if not limits.ok:
            return Reason.BAD_COMMAND, limits.detail
        if m.mode == LAST_COMMAND_MODE and np.any(kp > 0):
            return Reason.BAD_COMMAND, "a last command (mode 5) must be damping (kp 0)"
        if self.mode == Mode.WAITING:  # the first command: the robot must be fit to be moved
            hazard = self._hazard(now, starting=True)
            if hazard is not None:
                return hazard[0], hazard[1]
        return None

    def _targets(self, m: eat_run_cmd_t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = np.asarray(m.q_des, dtype=np.float64)
        if self.config.joint_offsets is not None:
            q = apply_offsets(q, self.config.joint_offsets)
        return q, np.asarray(m.kp_joint, dtype=np.float64), np.asarray(m.kd_joint, dtype=np.float64)

    # --- watching -----------------------------------------------------------------------------------
    def _hazard(self, now: float, starting: bool = False) -> tuple[Reason, str, float] | None:
        """(reason, detail, time of the fault) for the first thing that forbids forwarding, or None."""
        st, cfg = self.state, self.config
        if self._state_fault is not None:
            return self._state_fault
        fresh = safety.check_staleness(now, st.state_received_at(), cfg.stale_timeout)
        if not fresh.ok:
            at = st.state_received_at()
            return Reason.STALE_STATE, fresh.detail, now if at is None else at
        tilt = safety.check_tilt(st.estimate.rpy)
        if not tilt.ok:
            return Reason.TILT, tilt.detail, st.estimate.received_at
        if not starting and now - self._last_command_at > cfg.silence_timeout:
            silent = (now - self._last_command_at) * 1e3
            return Reason.SILENCE, f"no {RUN_COMMAND} for {silent:.0f} ms", self._last_command_at
        pad = st.gamepad
        if cfg.gamepad:
            pad_fresh = safety.check_staleness(now, pad.received_at if pad else None, cfg.gamepad_timeout, "gamepad")
            if not pad_fresh.ok:
                at = now if pad is None else pad.received_at
                return Reason.STALE_GAMEPAD, pad_fresh.detail + f" ({GAMEPAD})", at
        if pad is not None and pad.stop:
            return Reason.OPERATOR_STOP, "gamepad stop (B/Back)", pad.received_at
        speed = safety.check_joint_velocity(st.leg.qd)
        if not speed.ok:
            return Reason.JOINT_VELOCITY, speed.detail, st.leg.received_at
        fence = safety.check_distance(st.estimate.p, self._origin, cfg.radius)
        if not fence.ok:
            return Reason.DISTANCE, fence.detail, st.estimate.received_at
        return None

    def tick(self, now: float | None = None) -> None:
        """Act on time: deadlines while forwarding, the soft stop's targets, damping, the start and the end."""
        now = self.clock() if now is None else now
        if self.mode == Mode.STOPPED:
            return
        if self._interrupts and self._ending is None:
            self.end(now, Reason.INTERRUPTED)
        if self._interrupts > 1 and self.stop is not None and self.mode == Mode.SOFT_STOP:
            self.stop.damp_now(now, "interrupted twice")
        if self.mode == Mode.STARTING:
            self._tick_starting(now)
        elif self.mode == Mode.FORWARDING:
            hazard = self._hazard(now)
            if hazard is not None:
                self._take_over(hazard[0], hazard[1], now, hazard[2])
        elif self.mode == Mode.SOFT_STOP:
            self._watch_soft_stop(now)
        if self.mode != Mode.FORWARDING:
            self._state_fault = None
        if self.mode in (Mode.WAITING, Mode.SOFT_STOP, Mode.DAMPING) and now >= self._next_publish - 1e-9:
            self._publish_held(now)
        if self.mode == Mode.DAMPING and self._ending is not None:
            self._end_at = now if self._end_at is None else self._end_at
            if now - self._end_at >= END_DAMPING_S - 1e-9:
                self._finish(self.outcome(), self.stop_reason or self._ending.label)
        if self.mode != Mode.STOPPED and now >= self._next_status - 1e-9:
            self._publish_status(now)

    def _tick_starting(self, now: float) -> None:
        if self.own_commands.foreign:
            return self._refuse(f"another process already publishes {COMMAND} ({self.own_commands.foreign} messages): "
                                "stop it first (a run without the guard, the GUI's debug panel, a second guard)")
        fresh = safety.check_staleness(now, self.state.state_received_at(), self.config.stale_timeout)
        if fresh.ok and now - self.t_start >= START_LISTEN_S - 1e-9:
            self._set_mode(Mode.WAITING, now)
            self._next_publish = now
            self.log(f"fresh state; damping on {COMMAND}, waiting for {RUN_COMMAND}")
        elif now - self.t_start > self.config.wait_timeout:
            self._refuse(f"no fresh state within {self.config.wait_timeout:g} s: {fresh.detail} "
                         "(is the robot's SPI controller running?)")

    def _watch_soft_stop(self, now: float) -> None:
        """During the soft stop, standing can still become unsafe: tilt or a non-finite state damp at once."""
        est = self.state.estimate
        why = None
        fault = self._state_fault
        if fault is not None and modes.damps_at_once(fault[0]):
            why = fault[1]
        elif est is not None and not (tilt := safety.check_tilt(est.rpy)).ok:
            why = tilt.detail
        if why is not None and self.stop.damping_from() > now:
            self.stop.damp_now(now, why)
            self.escalation = why
            self.log(f"soft stop -> damping at once: {why}")
            self._publish_held(now)

    def next_wake(self, now: float) -> float:
        """When :meth:`tick` must run next (the earliest deadline or periodic message)."""
        wake = [self._next_status]
        cfg, st = self.config, self.state
        if self.mode == Mode.STARTING:
            wake.append(now + PERIOD_S)
        elif self.mode == Mode.FORWARDING:
            wake.append(self._last_command_at + cfg.silence_timeout)
            if (t := st.state_received_at()) is not None:
                wake.append(t + cfg.stale_timeout)
            if cfg.gamepad and st.gamepad is not None:
                wake.append(st.gamepad.received_at + cfg.gamepad_timeout)
        else:
            wake.append(self._next_publish)
        if self._ending is not None and self._end_at is not None:
            wake.append(self._end_at + END_DAMPING_S)
        return max(now, min(wake) + 1e-4)

    # --- taking over --------------------------------------------------------------------------------
    def _take_over(self, reason: Reason, detail: str, now: float, fault_at: float) -> None:
        """The soft stop (or damping at once) from now on, for good; the first command goes out at once."""
        holding = self.mode == Mode.FORWARDING and bool(np.any(self._kp_prev > 0))
        leg, est = self.state.leg, self.state.estimate
        q = leg.q if leg is not None else None
        if modes.damps_at_once(reason):
            self.stop = SoftStop(q, now, damp_reason=detail)
        else:
            self.stop = SoftStop.begin(q, est.rpy if est is not None else None, now, holding=holding)
        # the takeover first: the status that announces the soft stop already carries its reason
        self.takeover = Takeover(reason, detail, self.mode, now - self.t_start, 0.0, self.stop.damped_at_once)
        self._set_mode(Mode.SOFT_STOP, now)
        self._publish_held(now)
        self.takeover.latency_ms = (self.clock() - fault_at) * 1e3
        self.stop_reason = f"took over: {reason.label}: {detail}"
        how = f"damping at once ({self.stop.damp_reason})" if self.stop.damped_at_once else "soft stop"
        self.log(f"GUARD: {reason.label}: {detail} -> {how}")

    def _publish_held(self, now: float) -> None:
        """The command the guard holds the robot to when it is not forwarding: soft stop or damping."""
        if self.mode == Mode.SOFT_STOP:
            target = self.stop.target(now)
            self._send(target.q_des, target.kp, target.kd)
            if target.damping:
                self._set_mode(Mode.DAMPING, now)
        else:
            kp, kd = safety.damping_gains()
            self._send(self._measured_q(), kp, kd)
        self._next_publish = now + PERIOD_S

    # --- sending ------------------------------------------------------------------------------------
    def _measured_q(self) -> np.ndarray:
        return self.state.leg.q.copy() if self.state.leg is not None else robot.DEFAULT_POSE.copy()

    def _send(self, q_true: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
        q_wire = q_true if self.config.joint_offsets is None else command_offsets(q_true, self.config.joint_offsets)
        data = encode_leg_control_command(_ZERO12, _ZERO12, q_wire, _ZERO12, _ZERO12, _ZERO12, _ZERO12, _ZERO12,
                                          kp, kd)
        self.own_commands.sent(data)
        self.lc.publish(COMMAND, data)
        self.published += 1

    def _set_mode(self, mode: Mode, now: float) -> None:
        if mode != self.mode:
            self.mode = mode
            self._publish_status(now)

    def _publish_status(self, now: float) -> None:
        msg = eat_guard_status_t()
        msg.timestamp_us = time.time_ns() // 1000
        msg.mode = int(self.mode)
        msg.reason = int(self.takeover.reason) if self.takeover else 0
        msg.last_sequence = self.last_sequence
        msg.forwarded = self.forwarded
        msg.rate_limited = self.rate_limited
        self.lc.publish(GUARD_STATUS, msg.encode())
        self._next_status = now + STATUS_PERIOD_S

    # --- endings ------------------------------------------------------------------------------------
    def _refuse(self, reason: str) -> None:
        self.refused = reason
        self._finish(ExitCode.REFUSED, f"refused: {reason}")

    def _finish(self, code: ExitCode, reason: str) -> None:
        if self.exit_code is None:
            self.exit_code = code
            self.stop_reason = self.stop_reason or reason
        self.mode = Mode.STOPPED
        self._publish_status(self.clock())

    def close(self) -> None:
        self.state.close()
        for sub in self._subs:
            self.lc.unsubscribe(sub)
        self._subs = []

    # --- reporting ----------------------------------------------------------------------------------
    def outcome(self) -> ExitCode:
        """The exit code: once stopped, the one it stopped with; before, the one it would end with now."""
        if self.exit_code is not None:
            return self.exit_code
        if self.takeover is not None and modes.is_fault(self.takeover.reason):
            return modes.exit_code(self.takeover.reason)
        return modes.exit_code(self._ending) if self._ending is not None else ExitCode.OK

    def summary(self) -> dict:
        """The ``--json`` object (docs/robot.md, "The guard")."""
        ms = self.forward_ms

        def pct(q: float) -> float | None:
            return round(float(np.percentile(ms, q)), 4) if ms else None

        return {
            "exit_code": int(self.outcome()),
            "stop_reason": self.stop_reason,
            "refused": self.refused or None,
            "mode": self.mode.label,
            "seconds": round(self.clock() - self.t_start, 3),
            "takeovers": [self.takeover.as_dict()] if self.takeover else [],
            "reasons": [self.takeover.reason.label] if self.takeover else [],
            "takeover_latency_ms": round(self.takeover.latency_ms, 3) if self.takeover else None,
            "escalation": self.escalation or None,
            "received": self.received,
            "forwarded": self.forwarded,
            "rate_limited": self.rate_limited,
            "ignored": self.ignored,
            "senders": self.senders,
            "first_sequence": self.first_sequence,
            "last_sequence": self.last_sequence,
            "forward_latency_p50_ms": pct(50),
            "forward_latency_p99_ms": pct(99),
            "forward_latency_max_ms": round(max(ms), 4) if ms else None,
            "published": self.published,
            "foreign_commands": self.own_commands.foreign,
            "malformed_commands": self.malformed_commands,
            "malformed_packets": dict(self.state.malformed),
            "gamepad_checked": self.config.gamepad,
            "radius_m": self.config.radius,
        }


__all__ = ["Guard", "GuardConfig", "PERIOD_S", "Takeover"]
