"""``calibrate excite`` on the robot: the identification excitation over LCM, behind ``run``'s safety layer.

The commands come from :func:`calibration.twin_id.excitation` (t, q_des, kp, kd, about 50 Hz).  One
:class:`Excitation`, stepped every 20 ms (and at each excitation command's time) by
:func:`run_excitation`, goes through

1. **waiting**: nothing is sent until fresh ``leg_control_data`` *and* ``state_estimator`` arrive
   (``run``'s wait and its ``wait_timeout``).  Refused (exit 3, nothing sent): no fresh state in time,
   a tilted trunk, two publishers of the state (a :class:`sim_twin.lcm_net.PublisherWatch`, udpm only),
   another sender of ``spi_debug_cmd`` (a guard, the GUI's debug panel, a ``run``).
2. **moving**: a minimum-jerk move from the measured pose to the excitation's first target at its
   gains, over ``run``'s stand-up time (at least ``stand_min_s``, at most ``stand_rate`` rad/s on
   average per joint): the legs are never jumped to a pose.
3. **exciting**: each command at its own time, on ``spi_debug_cmd``.
4. **stopping**: the soft stop (:class:`eat_deploy.control.soft_stop.SoftStop`) from the measured
   pose, then ``DAMPING_S`` of damping at the command rate; damping at once on tilt, stale or
   non-finite state, when nothing held the legs (a kp-0 phase), and on a second Ctrl-C.

Every step of 2-4 checks staleness (50 ms) and tilt (and a non-finite orientation), with the checks
of :mod:`eat_deploy.control.safety`; between steps the loop wakes when the state would go stale.  A
non-finite joint state never gets that far: the :class:`~eat_deploy.control.state.StateStore` drops
such a message, so a stream of them is stale state.  A trip ends in 4 with the event's exit code
(:data:`eat_deploy.control.modes.EVENT_EXIT`).  Unlike ``run``, no joint-speed trip: the stiff steps
drive the hanging legs at their no-load speed on purpose (measured in the fixed-base twin: a knee at
26 rad/s against the 25.7 rad/s limit).  Ctrl-C and SIGTERM end in 4 with exit 130.

Joint offsets as in ``run``: removed from every measured q (the ``StateStore``), added to every
target sent (:func:`calibration.joints.command_offsets`).  The log holds every message in and out.
"""

from __future__ import annotations

import bisect
import enum
import signal
import time
from pathlib import Path

import numpy as np

from calibration.joints import command_offsets
from eat_deploy.control import safety
from eat_deploy.control.controller import ControllerConfig
from eat_deploy.control.modes import EVENT_EXIT
from eat_deploy.control.own_commands import WARNING as OWN_WARNING
from eat_deploy.control.own_commands import OwnCommands
from eat_deploy.control.shutdown import interrupted_by
from eat_deploy.control.soft_stop import SoftStop, min_jerk
from eat_deploy.control.state import StateStore
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import COMMAND, LEG_DATA
from lcm_types.fast import encode_leg_control_command
from sim_twin import lcm_io, robot

#: damping sent after the soft stop (or at once) before the log closes, one command per PERIOD_S
DAMPING_S = 0.5
PERIOD_S = 0.02
#: run's waiting and stand-up settings (wait_timeout, stand_min_s, stand_rate, watch_min_s)
RUN = ControllerConfig()
_ZERO12 = np.zeros(robot.NUM_JOINTS)


class Phase(enum.Enum):
    WAITING = "waiting"
    MOVING = "moving"
    EXCITING = "exciting"
    STOPPING = "stopping"
    DONE = "done"


class Excitation:
    """The excitation as a state machine: :meth:`step` once per period, :meth:`watchdog` in between."""

    def __init__(self, lc, cmds, *, clock=time.monotonic, recorder=None, joint_offsets: np.ndarray | None = None,
                 watch=None, wait_timeout: float = RUN.wait_timeout, log=None) -> None:
        self.lc, self.cmds, self.clock, self.recorder, self.watch = lc, cmds, clock, recorder, watch
        self.times = [float(c[0]) for c in cmds]
        self.joint_offsets = joint_offsets
        self.wait_timeout = wait_timeout
        self.log = log or (lambda msg: None)
        self.state = StateStore(lc, clock, joint_offsets=joint_offsets)
        #: our own spi_debug_cmd messages come back (memq, udpm loopback); anything else is a second sender
        self.own_commands = OwnCommands(maxlen=256)
        self._cmd_sub = lc.subscribe(COMMAND, self._on_command)
        self.phase = Phase.WAITING
        self.exit_code: ExitCode | None = None
        self.stop_reason = ""
        self.safety_event: str | None = None
        self.commands = 0  # excitation commands sent
        self.sent = 0  # every spi_debug_cmd sent
        self.move_s = 0.0
        self.stop: SoftStop | None = None
        self._interrupts = 0
        self._interrupt_reason = interrupted_by()
        self._handled_interrupts = 0
        self._t0: float | None = None
        self._q0 = robot.DEFAULT_POSE.copy()
        self._move_t0 = 0.0
        self._excite_t0 = 0.0
        self._last_k = -1
        self._last_kp = _ZERO12.copy()
        self._damping_since: float | None = None

    # --- requests ---------------------------------------------------------------------------------
    def interrupt(self, signum: int = signal.SIGINT) -> None:
        """Ctrl-C / SIGTERM / SIGHUP (safe in a signal handler): the soft stop at the next step; a second one
        damps."""
        if not self._interrupts:
            self._interrupt_reason = interrupted_by(signum)
        self._interrupts += 1

    @property
    def interrupt_pending(self) -> bool:
        """A Ctrl-C / SIGTERM not yet acted on: the loop steps at once instead of waiting."""
        return self._interrupts > self._handled_interrupts

    @property
    def done(self) -> bool:
        return self.phase == Phase.DONE

    @property
    def active(self) -> bool:
        """A command the legs must not keep is in force (moving, exciting)."""
        return self.phase in (Phase.MOVING, Phase.EXCITING)

    def close(self) -> None:
        self.state.close()
        if self._cmd_sub is not None:
            self.lc.unsubscribe(self._cmd_sub)
            self._cmd_sub = None

    def _on_command(self, channel: str, data: bytes) -> None:
        if self.own_commands.heard(data) and self.phase != Phase.WAITING:
            self.log(OWN_WARNING.format(channel=COMMAND))

    # --- the step ---------------------------------------------------------------------------------
    def step(self, now: float | None = None, scheduled: float | None = None) -> None:
        """One period at ``now``; ``scheduled``: the step's place on the 50 Hz grid, which times the move and
        the excitation (a step woken late still sends the command of its period)."""
        now = self.clock() if now is None else now
        tick = now if scheduled is None else scheduled
        if self._t0 is None:
            self._t0 = now
        self._handled_interrupts = self._interrupts
        if self.phase == Phase.DONE:
            return
        if self._interrupts and self.phase != Phase.STOPPING:
            return self._end(ExitCode.INTERRUPTED, self._interrupt_reason, now)
        if self.phase == Phase.STOPPING:
            return self._step_stopping(now)
        fresh = safety.check_staleness(now, self.state.state_received_at(), RUN.stale_timeout)
        if self.phase == Phase.WAITING:
            self._step_waiting(now, tick, fresh)
            if self.phase != Phase.MOVING:
                return
        for check in (fresh, safety.check_tilt(self.state.estimate.rpy)):
            if not check.ok:
                return self.trip(check, now)
        if self.phase == Phase.MOVING:
            s = (tick - self._move_t0) / self.move_s
            if s < 1.0 - 1e-9:
                _, q1, kp, kd = self.cmds[0]
                return self._send(self._q0 + (q1 - self._q0) * min_jerk(s), kp, kd)
            self.phase, self._excite_t0 = Phase.EXCITING, tick
            self.log(f"at the first target; exciting for {self.times[-1] + PERIOD_S:.2f} s")
        self._step_exciting(now, tick)

    def watchdog(self, now: float | None = None) -> None:
        """Between steps: a trip on stale state at once."""
        now = self.clock() if now is None else now
        if self.active:
            fresh = safety.check_staleness(now, self.state.state_received_at(), RUN.stale_timeout)
            if not fresh.ok:
                self.trip(fresh, now)

    def due(self, grid: float) -> float:
        """When the next step is due: the next excitation command's own time while exciting (the excitation
        is not on the 20 ms grid: its 0.125 s stiff steps put two commands 5 ms apart), else ``grid``."""
        if self.phase != Phase.EXCITING:
            return grid
        k = self._last_k + 1
        return self._excite_t0 + (self.times[k] if k < len(self.times) else self.times[-1] + PERIOD_S)

    def stale_deadline(self) -> float | None:
        """When the current state becomes stale (None while nothing is in force)."""
        t = self.state.state_received_at()
        return None if not self.active or t is None else t + RUN.stale_timeout

    def _step_waiting(self, now: float, tick: float, fresh: safety.Check) -> None:
        if self.own_commands.foreign:
            return self.refuse(f"another process is already publishing {COMMAND} "
                               f"({self.own_commands.foreign} messages): stop it first (a guard, the GUI's debug "
                               "panel, a run)")
        if self.watch is not None:
            self.watch.poll()
            if (why := self.watch.second_publisher(LEG_DATA)) is not None:
                return self.refuse(why)
        elapsed = now - self._t0
        if not fresh.ok:
            if elapsed > self.wait_timeout:
                self.refuse(f"no fresh state within {self.wait_timeout:g} s: {fresh.detail}")
            return
        if self.watch is not None and elapsed < RUN.watch_min_s - 1e-9:
            return  # one state sender heard so far: listen a little longer
        tilt = safety.check_tilt(self.state.estimate.rpy)
        if not tilt.ok:
            return self.refuse(tilt.detail)
        if self.watch is not None:
            self.watch.close()
            self.watch = None
        self._q0 = np.clip(self.state.leg.q, safety.JOINT_LOWER, safety.JOINT_UPPER)
        dist = float(np.max(np.abs(self.cmds[0][1] - self._q0)))
        self.move_s = max(RUN.stand_min_s, dist / RUN.stand_rate)
        self._move_t0 = tick
        self.phase = Phase.MOVING
        self.log(f"fresh state; moving to the first target over {self.move_s:.1f} s")

    def _step_exciting(self, now: float, tick: float) -> None:
        elapsed = tick - self._excite_t0
        if elapsed >= self.times[-1] + PERIOD_S - 1e-6:
            return self._end(ExitCode.OK, "completed", now)
        k = max(0, bisect.bisect_right(self.times, elapsed + 1e-6) - 1)
        self.commands += int(k != self._last_k)
        self._last_k = k
        _, q, kp, kd = self.cmds[k]
        self._send(q, kp, kd)

    # --- endings ----------------------------------------------------------------------------------
    def refuse(self, reason: str) -> None:
        """Refuse to start (exit 3): nothing was sent, nothing is."""
        self.exit_code, self.stop_reason = ExitCode.REFUSED, reason
        self.phase = Phase.DONE

    def trip(self, check: safety.Check, now: float) -> None:
        """A safety event while the legs are driven: damping at once, the event's exit code."""
        self.safety_event = check.event.label
        self.log(f"SAFETY: {check.event.label}: {check.detail} -> damping")
        self._end(EVENT_EXIT.get(check.event, ExitCode.ERROR), f"{check.event.label}: {check.detail}", now,
                  damp_reason=check.detail)

    def _end(self, code: ExitCode, reason: str, now: float, damp_reason: str = "") -> None:
        if self.exit_code is None:
            self.exit_code, self.stop_reason = code, reason
        if not self.active:  # waiting: nothing was sent, nothing holds the legs
            self.phase = Phase.DONE
            return
        leg, est = self.state.leg, self.state.estimate
        q = leg.q if leg is not None else None
        if damp_reason:
            self.stop = SoftStop(q, now, damp_reason=damp_reason)
        else:
            self.stop = SoftStop.begin(q, est.rpy if est is not None else None, now,
                                       holding=bool(np.any(self._last_kp > 0)))
        self.phase = Phase.STOPPING
        self._step_stopping(now)

    def _step_stopping(self, now: float) -> None:
        fresh = safety.check_staleness(now, self.state.state_received_at(), RUN.stale_timeout)
        tilt = safety.check_tilt(self.state.estimate.rpy) if self.state.estimate is not None else safety.OK
        if not fresh.ok or not tilt.ok or self._interrupts > 1:
            self.stop.damp_now(now, fresh.detail if not fresh.ok else tilt.detail if not tilt.ok
                               else "interrupted twice")
        target = self.stop.target(now)
        if target.damping and self._damping_since is None:
            self._damping_since = now
        if self._damping_since is not None and now - self._damping_since >= DAMPING_S - 1e-9:
            self.phase = Phase.DONE
            return
        self._send(target.q_des, target.kp, target.kd)

    def damp(self, repeats: int = 5) -> None:
        """After an unexpected error: damping a few times (best effort), then done."""
        kp, kd = safety.damping_gains()
        for _ in range(repeats):
            try:
                self._send(self._q0, kp, kd)
            except Exception:  # noqa: BLE001 - on the way out
                break
            time.sleep(0.01)
        self.phase = Phase.DONE

    # --- the wire ---------------------------------------------------------------------------------
    def _send(self, q_des: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
        q = np.asarray(q_des, dtype=np.float64)
        q_wire = command_offsets(q, self.joint_offsets) if self.joint_offsets is not None else q
        data = encode_leg_control_command(_ZERO12, _ZERO12, q_wire, _ZERO12, _ZERO12, _ZERO12, _ZERO12, _ZERO12,
                                          kp, kd)
        self.own_commands.sent(data)
        self.lc.publish(COMMAND, data)
        if self.recorder is not None:
            self.recorder.write(COMMAND, data)
        self._last_kp = np.asarray(kp, dtype=np.float64)
        self.sent += 1

    def result(self) -> dict:
        return {"exit_code": int(self.exit_code if self.exit_code is not None else ExitCode.ERROR),
                "stop_reason": self.stop_reason, "safety_event": self.safety_event, "commands": self.commands,
                "sent": self.sent, "move_s": round(self.move_s, 3),
                "damped_at_once": bool(self.stop is not None and self.stop.damped_at_once),
                "joint_offsets": self.joint_offsets is not None, "foreign_commands": self.own_commands.foreign,
                "seconds": round(self.times[-1] + PERIOD_S, 3)}


def _wait_until(ex: Excitation, t: float) -> None:
    """Handle incoming messages (into the log) until monotonic time ``t``, or an interrupt."""
    while (wait := t - time.monotonic()) > 0 and not ex.interrupt_pending:
        lcm_io.handle_timeout(ex.lc, max(1, int(wait * 1000)))


def run_excitation(ex: Excitation) -> None:
    """Step ``ex`` at 50 Hz (each excitation command at its time) until done, waking in between when the state
    would go stale."""
    next_t = time.monotonic()
    while not ex.done:
        due = ex.due(next_t)
        stale_at = ex.stale_deadline()
        _wait_until(ex, due if stale_at is None else min(due, stale_at + 1e-4))
        now = time.monotonic()
        if now < due and not ex.interrupt_pending:
            ex.watchdog(now)
            continue
        ex.step(now, scheduled=due)
        next_t = due + PERIOD_S
        if next_t <= time.monotonic():  # overran: skip whole periods instead of bursting
            next_t += (int((time.monotonic() - next_t) / PERIOD_S) + 1) * PERIOD_S


def excite_live(cmds, log: Path, lc, *, joint_offsets: np.ndarray | None = None, watch=None,
                wait_timeout: float = RUN.wait_timeout, say=None) -> dict:
    """Run the excitation ``cmds`` on ``lc`` behind the safety layer (module docstring); the log and the outcome.

    ``watch``: a ``PublisherWatch`` on the state channel (closed here); ``say``: one line per message."""
    from eat_deploy.control.shutdown import interrupt_to
    from eat_deploy.control.telemetry import LcmRecorder

    rec = LcmRecorder(log, lc, own_channels=(COMMAND,))
    ex = Excitation(lc, cmds, recorder=rec, joint_offsets=joint_offsets, watch=watch, wait_timeout=wait_timeout,
                    log=say)
    try:
        with interrupt_to(ex):
            try:
                run_excitation(ex)
            except BaseException:
                ex.damp()
                raise
    finally:
        ex.close()
        if ex.watch is not None:
            ex.watch.close()
        rec.close()
    return {"log": str(log), "events": rec.events, **ex.result()}
