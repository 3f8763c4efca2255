"""How a :class:`~eat_deploy.control.controller.Controller` run ends: trips, refusals, the soft stop, the guard.

Every stop of ``run``'s own (end of ``--seconds``, gamepad stop, Ctrl-C, a safety event) is the soft stop
(:mod:`eat_deploy.control.soft_stop`) from the measured pose: stand, lower to a crouch, then damping for
``damping_s``.  Damping at once where standing is unsafe (tilt, a non-finite state), on stale state
(the pose is unknown) and on a refusal.  Through the guard: a refusal sends nothing (the guard is already
damping); stale state makes ``run`` fall silent, so the guard, which sees the robot's state on the robot's
side, soft-stops on the silence; a takeover in the guard's status ends ``run`` at once (the guard holds the
robot); a clean end's last command has mode 5.
"""

from __future__ import annotations

import numpy as np

from eat_deploy.control import safety
from eat_deploy.control.modes import EVENT_EXIT, Mode
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.control.soft_stop import SoftStop
from eat_deploy.control.summary import EventRecord
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import LAST_COMMAND_MODE


class Endings:
    """The ending half of the controller (a mixin of :class:`~eat_deploy.control.controller.Controller`)."""

    def trip(
        self, check: safety.Check, now: float | None = None, *, action=None, exit_code: ExitCode | None = None
    ) -> None:
        """A safety event: record it, then the soft stop (damping at once on tilt), end with the event's code.

        Stale state with a guard: nothing more is sent (the pose is unknown here); the guard, which
        sees the robot's state on the robot's side, answers the silence with its own soft stop."""
        now = self.clock() if now is None else now
        if self.mode in (Mode.DAMPING, Mode.STOPPED):
            return
        code = exit_code or EVENT_EXIT.get(check.event, ExitCode.ERROR)
        if check.event == SafetyEvent.TILT:
            self.fell = True
        self.events.append(
            EventRecord(int(check.event), check.event.label, check.detail, self.mode.name.lower(), self.elapsed(now))
        )
        stale = check.event in (SafetyEvent.STALE_STATE, SafetyEvent.STALE_IMU)
        silent = self.guard is not None and stale
        how = "silent, the guard takes over" if silent else "damping" if check.event == SafetyEvent.TILT else "stop"
        self.log(f"SAFETY: {check.event.label}: {check.detail} -> {how}")
        if action is not None:
            self._last_action = np.asarray(action, dtype=np.float32)
        if silent:
            self._record_end(code, f"{check.event.label}: {check.detail}", now)
            self.mode = Mode.STOPPED
            return
        damp = check.detail if check.event == SafetyEvent.TILT or stale else ""
        self._stop(code, f"{check.event.label}: {check.detail}", now, event=check.event, damp_reason=damp)

    def refuse(self, reason: str, now: float | None = None) -> None:
        """Refuse to start (exit 3): damping for ``damping_s`` from ``now``; nothing at all when ``now`` is None
        (before any step) or with a guard (it is already damping)."""
        self.log(f"refused to start: {reason}")
        self.stop_reason = reason
        self.exit_code = ExitCode.REFUSED
        if now is None or self.guard is not None:
            self.mode = Mode.STOPPED
            return
        self._start_stop(now, damp_reason="refused to start")

    def _record_end(self, code: ExitCode, reason: str, now: float) -> None:
        if self.exit_code is None:
            self.exit_code = code
            self.stop_reason = reason
        if self._policy_t0 is not None:
            self._policy_t_last = self._policy_t_last if self._policy_t_last is not None else now
            self._distance_final = self.distance()
            self._displacement_final = self.displacement()

    def _stop(
        self, code: ExitCode, reason: str, now: float, event: SafetyEvent = SafetyEvent.NONE, damp_reason: str = ""
    ) -> None:
        """run's own stop: the soft stop from the measured pose (damping at once if ``damp_reason``)."""
        self._record_end(code, reason, now)
        self._start_stop(now, damp_reason, int(event))

    def _start_stop(self, now: float, damp_reason: str = "", event: int = 0) -> None:
        leg, est = self.state.leg, self.state.estimate
        q = leg.q if leg is not None else None
        if damp_reason:
            self.soft_stop = SoftStop(q, now, damp_reason=damp_reason)
        else:  # the robot is held up only after something with kp > 0 was sent
            self.soft_stop = SoftStop.begin(q, est.rpy if est is not None else None, now, holding=self.active)
        self._damping_since = None
        self.mode = Mode.DAMPING
        self._step_stopping(now, event)

    def _step_stopping(self, now: float, event: int = 0) -> None:
        """One step of the stop: the soft stop's target (damping at once when standing turns unsafe), then
        ``damping_s`` of damping, then the last command."""
        stop = self.soft_stop
        if self.guard is not None and self.guard.takeover() is not None:
            return self._finish(now)  # the guard holds the robot now
        fresh = safety.check_staleness(now, self.state.state_received_at(), self.config.stale_timeout)
        if not fresh.ok and self.guard is not None and self._damping_since is None:
            self.mode = Mode.STOPPED  # the pose is unknown here: silence, the guard soft-stops from its own state
            return
        est = self.state.estimate
        tilt = safety.check_tilt(est.rpy) if est is not None else safety.OK
        if not fresh.ok or not tilt.ok or self._interrupts > 1:
            stop.damp_now(now, fresh.detail if not fresh.ok else tilt.detail if not tilt.ok else "interrupted twice")
        target = stop.target(now)
        if target.damping and self._damping_since is None:
            self._damping_since = now
        if self._damping_since is not None and now - self._damping_since >= self.config.damping_s - 1e-9:
            return self._finish(now)
        self._send_stop_target(target.q_des, target.kp, target.kd, now, event)

    def _finish(self, now: float) -> None:
        """Stopped; with a guard, the last command (mode 5, damping) tells it this was a clean end."""
        self.mode = Mode.STOPPED
        if self.guard is not None and self.guard.takeover() is None:
            kp, kd = safety.damping_gains()
            self._send_command(self._q_des, kp, kd, mode=LAST_COMMAND_MODE)
        self.telemetry.send(mode=Mode.STOPPED, q_des=self._q_des)

    def _guard_problem(self, now: float) -> tuple[ExitCode, str] | None:
        why = self.guard.takeover()
        if why is not None:
            return ExitCode.TAKEOVER, why
        if self.guard.status_stale(now):
            return ExitCode.STALE, "no guard status for 0.5 s (guard gone, or the link to the robot broke)"
        return None

    def _guard_ended(self, now: float, code: ExitCode, reason: str) -> None:
        """The guard took over (or vanished): nothing more to send, it holds the robot."""
        self.log(f"GUARD: {reason}; stopping")
        self._record_end(code, reason, now)
        self.mode = Mode.STOPPED


__all__ = ["Endings"]
