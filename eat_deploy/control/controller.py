"""The onboard controller: wait, stand up, wait for go, run the policy at 50 Hz, end in damping.

The sequence (one :class:`Controller`, driven one step at a time by a runner):

1. **waiting**: nothing is sent until fresh ``leg_control_data`` *and* ``state_estimator``
   arrive; no fresh state within ``wait_timeout`` -> refuse (exit 3).  A tilted robot
   (|roll| or |pitch| >= 0.5 rad) is refused too (exit 3).
2. **standing up**: a minimum-jerk interpolation from the measured pose to the default
   stand pose (``sim_twin.robot.DEFAULT_POSE``) at kp 20, kd 0.5, taking at least
   ``stand_min_s`` and at most ``stand_rate`` rad/s on average per joint.
3. **ready**: hold the stand until the operator's go (Enter, gamepad A/Start, or ``--yes``).
4. **policy**: every 20 ms: observation (``build_observation``), policy, action check,
   ``action_to_q_des``, clamp, publish on ``spi_debug_cmd``.  ``--seconds N`` counts time
   in this phase only.
5. **damping**: kp 0, kd 1.0 for ``damping_s``, then **stopped**.  Every safety event, the
   end of ``--seconds``, a gamepad stop (B/Back) and Ctrl-C all end here.

Through phases 2-4 every step checks staleness (50 ms) and tilt; between steps the runner
calls :meth:`Controller.watchdog` at the instant the state would become stale, so a dead
sender is answered with damping ~50 ms after its last message, not at the next step.  The
sender never goes silent without damping: the stock robot holds the last command forever.

Runners: :func:`run_realtime` (own monotonic 50 Hz clock, phase-locked to the state stream
with a bounded slew), :func:`run_lockstep` (one step per ``eat_twin_status`` turn signal of
a ``--lockstep`` twin) and :class:`InProcessLoop` (``eat-deploy demo`` and tests: a
``TwinServer`` on the same ``memq://`` instance, alternating ``advance(0.02)`` and a step).
"""

from __future__ import annotations

import collections
import enum
import gc
import math
import os
import select
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import lcm
import numpy as np

from calibration.joints import command_offsets
from eat_deploy.control import safety
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.control.state import COMMAND, LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS, StateStore
from eat_deploy.control.telemetry import TELEMETRY_CHANNEL, LcmRecorder, Telemetry
from eat_deploy.realtime import set_realtime_priority  # noqa: F401  (re-exported for run)
from lcm_types.fast import encode_leg_control_command
from sim_twin import lcm_io, robot
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import FORWARD_COMMAND, OBS_DIM, action_to_q_des, build_observation, projected_gravity

PERIOD_S = 0.02
#: a step whose command goes out more than half a period late is a deadline miss
MISS_LATENESS_S = PERIOD_S / 2
_ZERO12 = np.zeros(robot.NUM_JOINTS)


class Mode(enum.IntEnum):
    """``eat_telemetry_t.mode``."""

    WAITING = 0
    STANDING_UP = 1
    READY = 2
    POLICY = 3
    DAMPING = 4
    STOPPED = 5


class ExitCode(enum.IntEnum):
    """Exit codes of ``eat-deploy run`` / ``demo`` (docs/robot.md)."""

    OK = 0
    ERROR = 1
    USAGE = 2
    REFUSED = 3
    STALE = 4
    TILT = 5
    BAD_ACTION = 6
    OVERRUN = 7
    INTERRUPTED = 130


_EVENT_EXIT = {
    SafetyEvent.STALE_STATE: ExitCode.STALE,
    SafetyEvent.TILT: ExitCode.TILT,
    SafetyEvent.NON_FINITE: ExitCode.BAD_ACTION,
    SafetyEvent.JOINT_POSITION_LIMIT: ExitCode.BAD_ACTION,
    SafetyEvent.INFERENCE_OVERRUN: ExitCode.OVERRUN,
}


class StandPolicy:
    """The built-in ``stand`` policy: zero action, i.e. hold the default pose."""

    name = "stand"

    def __init__(self) -> None:
        self.config = {"kind": "stand", "obs_dim": OBS_DIM}

    def reset(self, embodiments: list[Embodiment]) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((obs.shape[0], robot.NUM_JOINTS), dtype=np.float32)

    def embodiment_range(self):
        return None


@dataclass
class ControllerConfig:
    period: float = PERIOD_S
    #: seconds under the policy before the controlled stop (None: until stopped)
    seconds: float | None = None
    #: refuse to start when no fresh state arrives within this [s]
    wait_timeout: float = 5.0
    stand_min_s: float = 1.0
    #: average joint speed limit of the stand-up interpolation [rad/s]
    stand_rate: float = 0.5
    #: start the policy without asking (``--yes``)
    auto_go: bool = False
    stale_timeout: float = safety.STALE_TIMEOUT_S
    #: damping commands are sent for this long before exiting [s]
    damping_s: float = 0.2
    allow_extrapolation: bool = False
    #: one policy call longer than this trips (None: unchecked; lock-step and in-process runs)
    inference_limit_s: float | None = safety.INFERENCE_LIMIT_S
    #: joint zero offsets [rad] from ``eat-deploy calibrate joints`` (measured - true); None: zeros
    joint_offsets: np.ndarray | None = None


@dataclass
class EventRecord:
    code: int
    name: str
    detail: str
    mode: str
    t: float  # controller time [s] since start

    def as_dict(self) -> dict:
        return {
            "code": self.code,
            "name": self.name,
            "detail": self.detail,
            "mode": self.mode,
            "t": round(self.t, 4),
        }


@dataclass
class Stats:
    policy_steps: int = 0
    steps: int = 0
    deadline_misses: int = 0
    skipped_periods: int = 0
    clamped_steps: int = 0
    inference_ms: list[float] = field(default_factory=list)
    state_to_command_ms: list[float] = field(default_factory=list)
    lateness_ms: list[float] = field(default_factory=list)
    period_ms: list[float] = field(default_factory=list)
    wake_ms: list[float] = field(default_factory=list)
    policy_wall: list[float] = field(default_factory=list)


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


def policy_obs_dim(policy) -> int:
    """45, or 48 for a policy that also takes the velocity command block."""
    cfg = getattr(policy, "config", None) or {}
    candidates = (
        getattr(policy, "obs_dim", None),
        (cfg.get("obs") or {}).get("obs_dim"),
        (cfg.get("architecture") or {}).get("obs_dim"),
        cfg.get("obs_dim"),
    )
    for value in candidates:
        if value is not None:
            return int(value)
    return OBS_DIM


def min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class Controller:
    """The controller state machine; a runner calls :meth:`step` every period."""

    def __init__(
        self,
        lc: lcm.LCM,
        policy,
        embodiment: Embodiment,
        config: ControllerConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        recorder: LcmRecorder | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.lc = lc
        self.policy = policy
        self.embodiment = embodiment
        self.config = config or ControllerConfig()
        self.clock = clock
        self.recorder = recorder
        self._log = log or (lambda msg: None)
        self.state = StateStore(lc, clock, joint_offsets=self.config.joint_offsets)
        #: our own spi_debug_cmd messages come back (memq, udpm loopback); anything else is a second sender
        self._sent: collections.deque[bytes] = collections.deque(maxlen=256)
        self.foreign_commands = 0
        self._cmd_sub = lc.subscribe(COMMAND, self._on_command)
        self.telemetry = Telemetry(lc, getattr(policy, "name", "policy"), embodiment.as_array(), recorder)
        self.mode = Mode.WAITING
        self.exit_code: ExitCode | None = None
        self.stop_reason = ""
        self.events: list[EventRecord] = []
        self.stats = Stats()
        self.extrapolating = False
        self.commands_sent = 0
        self.twin_embodiment_mismatch: list[float] | None = None
        self._shape_checked = False
        self.fell = False
        obs_dim = policy_obs_dim(policy)
        self._command = FORWARD_COMMAND if obs_dim == OBS_DIM + 3 else None
        self._t0: float | None = None
        self._stand_q0 = robot.DEFAULT_POSE.copy()
        self._stand_t0 = 0.0
        self._stand_T = 1.0
        self._policy_t0: float | None = None
        self._policy_t_last: float | None = None
        self._damp_t0 = 0.0
        self._go = False
        self._last_pad_go = True  # a button held at start-up is not a press
        self._last_action = np.zeros(robot.NUM_JOINTS, dtype=np.float32)
        self._last_obs: np.ndarray | None = None
        self._q_des = robot.DEFAULT_POSE.copy()
        self._kp, self._kd = safety.stand_gains()  # policy gains from the go on
        self._p0: np.ndarray | None = None
        self._distance_final: float | None = None
        self._last_tick_wall: float | None = None
        self._interrupt = False
        self._check_embodiment()
        if not self.done:
            self._warm_up()

    def _warm_up(self, calls: int = 3) -> None:
        """A few policy calls before anything is sent: lazy set-up (ONNX sessions, torch kernels) happens
        now, not in the first 20 ms step, where it would trip the inference limit.  reset() at the go."""
        obs_dim = OBS_DIM + (3 if self._command is not None else 0)
        try:
            self.policy.reset([self.embodiment])
            for _ in range(calls):
                self.policy.act(np.zeros((1, obs_dim), dtype=np.float32))
        except Exception as exc:  # a policy that cannot even run on zeros: refuse before moving anything
            self._refuse(f"policy {self.telemetry.policy!r} failed its warm-up call: {type(exc).__name__}: {exc}")

    # --- set-up -------------------------------------------------------------------------------------
    def _check_embodiment(self) -> None:
        rng = self.policy.embodiment_range() if hasattr(self.policy, "embodiment_range") else None
        problem = safety.check_embodiment(self.embodiment, rng, allow_extrapolation=False)
        if problem is None:
            return
        if self.config.allow_extrapolation:
            self.extrapolating = True
            clamped = getattr(self.policy, "embodiment_input", "") == "clamp"
            seen = "the policy sees the nearest trained shape" if clamped else "the policy sees it as it is"
            self._log(f"warning: {problem.split(' (pass')[0]}; running anyway (--allow-extrapolation), {seen}")
            return
        self._refuse(problem)

    def close(self) -> None:
        self.state.close()
        if self._cmd_sub is not None:
            self.lc.unsubscribe(self._cmd_sub)
            self._cmd_sub = None

    def _on_command(self, channel: str, data: bytes) -> None:
        try:
            self._sent.remove(data)  # one of ours, looped back
        except ValueError:
            self.foreign_commands += 1
            if self.foreign_commands == 1:
                self._log(f"warning: another process publishes {COMMAND} (the robot obeys whichever came last)")

    # --- external requests --------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self.mode == Mode.STOPPED

    @property
    def active(self) -> bool:
        """True while a command the robot must not hold is in force (stand-up, ready, policy)."""
        return self.mode in (Mode.STANDING_UP, Mode.READY, Mode.POLICY)

    def operator_go(self) -> None:
        """The operator's go (Enter key); honoured in the ready phase."""
        self._go = True

    def interrupt(self) -> None:
        """Ctrl-C: safe to call from a signal handler; acted on at the next step or wake-up."""
        self._interrupt = True

    def elapsed(self, now: float) -> float:
        return 0.0 if self._t0 is None else now - self._t0

    # --- the step -----------------------------------------------------------------------------------
    def step(self, now: float | None = None, scheduled: float | None = None) -> None:
        """One control period at controller time ``now`` (``scheduled``: the ideal time, realtime only)."""
        now = self.clock() if now is None else now
        wall = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        self.stats.steps += 1
        if scheduled is not None:
            late = now - scheduled
            self.stats.lateness_ms.append(late * 1e3)
            if late > MISS_LATENESS_S:
                self.stats.deadline_misses += 1
        if self._last_tick_wall is not None and self.mode == Mode.POLICY:
            self.stats.period_ms.append((wall - self._last_tick_wall) * 1e3)
        self._last_tick_wall = wall
        if self._interrupt and self.mode not in (Mode.DAMPING, Mode.STOPPED):
            self._stop(ExitCode.INTERRUPTED, "interrupted (Ctrl-C)", now)
            return
        if self.mode == Mode.STOPPED:
            return
        if self.mode == Mode.DAMPING:
            self._send_damping(now)
            if now - self._damp_t0 >= self.config.damping_s - 1e-9:
                self.mode = Mode.STOPPED
                self.telemetry.send(mode=Mode.STOPPED, q_des=self._q_des)
            return
        self._update_fell()
        fresh = safety.check_staleness(now, self.state.state_received_at(), self.config.stale_timeout)
        if self.mode == Mode.WAITING:
            self._step_waiting(now, fresh)
            if self.mode != Mode.STANDING_UP:
                return
        self._step_active(now, wall, fresh)

    def _step_active(self, now: float, wall: float, fresh: safety.Check) -> None:
        """Standing up, ready, policy: every step is checked first."""
        if not fresh.ok:
            return self.trip(fresh, now)
        tilt = safety.check_tilt(self.state.estimate.rpy)
        if not tilt.ok:
            return self.trip(tilt, now)
        pad_go, pad_stop = self._gamepad_edges()
        if pad_stop:
            self.events.append(
                EventRecord(
                    int(SafetyEvent.OPERATOR_STOP),
                    SafetyEvent.OPERATOR_STOP.label,
                    "gamepad stop (B/Back)",
                    self.mode.name.lower(),
                    self.elapsed(now),
                )
            )
            self._stop(ExitCode.OK, "operator stop (gamepad)", now, event=SafetyEvent.OPERATOR_STOP)
            return
        if self.mode == Mode.STANDING_UP:
            s = (now - self._stand_t0) / self._stand_T
            q_des = self._stand_q0 + (robot.DEFAULT_POSE - self._stand_q0) * min_jerk(s)
            self._publish_pd(q_des, now)
            if s >= 1.0 - 1e-9:
                self.mode = Mode.READY
                self._log(
                    "standing; "
                    + (
                        "starting the policy (--yes)"
                        if self.config.auto_go
                        else "press Enter or gamepad A/Start to start the policy, Ctrl-C to abort"
                    )
                )
            return
        if self.mode == Mode.READY:
            if self._go or pad_go or self.config.auto_go:
                self._start_policy(now)
            else:
                self._publish_pd(robot.DEFAULT_POSE, now)
                return
        self._step_policy(now, wall)

    def _step_waiting(self, now: float, fresh: safety.Check) -> None:
        if self.foreign_commands:
            self._refuse(
                f"another process is already publishing {COMMAND} ({self.foreign_commands} messages); "
                "stop it first (GUI debug panel, a second eat-deploy run); nothing was sent",
            )
            return
        if not fresh.ok:
            if self.elapsed(now) > self.config.wait_timeout:
                self._refuse(f"no fresh state within {self.config.wait_timeout:g} s: {fresh.detail}", now)
            else:
                self.telemetry.send(mode=Mode.WAITING)
            return
        tilt = safety.check_tilt(self.state.estimate.rpy)
        if not tilt.ok:
            self._refuse(f"refusing to start: {tilt.detail}", now)
            return
        q0 = np.clip(self.state.leg.q, safety.JOINT_LOWER, safety.JOINT_UPPER)
        self._stand_q0 = q0
        self._q_des = q0.copy()
        self._stand_t0 = now
        dist = float(np.max(np.abs(robot.DEFAULT_POSE - q0)))
        self._stand_T = max(self.config.stand_min_s, dist / self.config.stand_rate)
        self.mode = Mode.STANDING_UP
        self._log(f"fresh state; standing up over {self._stand_T:.1f} s")

    def _start_policy(self, now: float) -> None:
        self.policy.reset([self.embodiment])
        self._last_action = np.zeros(robot.NUM_JOINTS, dtype=np.float32)
        self._policy_t0 = now
        self._p0 = self.state.estimate.p.copy()
        self._kp, self._kd = safety.policy_gains()
        self.mode = Mode.POLICY
        self._log(
            f"policy {self.telemetry.policy!r} running"
            + (f" for {self.config.seconds:g} s" if self.config.seconds else "")
        )

    def _step_policy(self, now: float, wall: float) -> None:
        if self.config.seconds is not None and now - self._policy_t0 >= self.config.seconds - 1e-9:
            self._policy_t_last = now
            self._stop(ExitCode.OK, f"completed {self.config.seconds:g} s", now)
            return
        leg, est = self.state.leg, self.state.estimate
        t_inf = time.perf_counter()
        obs = build_observation(
            est.v_body,
            est.omega_body,
            projected_gravity(est.quat),
            leg.q,
            leg.qd,
            self._last_action,
            self._command,
        )
        try:
            raw = self.policy.act(obs[None, :])
            action = np.asarray(raw, dtype=np.float32).reshape(-1)
        except Exception as exc:  # a crashing policy is a bad action, not a crash without damping
            return self.trip(
                safety.Check(SafetyEvent.NON_FINITE, f"policy raised {type(exc).__name__}: {exc}"),
                now,
                exit_code=ExitCode.BAD_ACTION,
            )
        inference_ms = (time.perf_counter() - t_inf) * 1e3
        self._last_obs = obs
        self.stats.inference_ms.append(inference_ms)
        check = safety.check_inference_time(inference_ms / 1e3, self.config.inference_limit_s)
        if not check.ok:
            return self.trip(check, now, action=action)
        check = safety.check_action(action)
        if not check.ok:
            return self.trip(check, now, action=action, exit_code=ExitCode.BAD_ACTION)
        q_des = action_to_q_des(action.astype(np.float64))
        check = safety.check_finite("q_des", q_des)
        if not check.ok:
            return self.trip(check, now, action=action, exit_code=ExitCode.BAD_ACTION)
        q_des, clamped = safety.clamp_q_des(q_des, self._q_des)
        self.stats.clamped_steps += int(clamped)
        self._last_action = action
        self._policy_t_last = now
        self.stats.policy_steps += 1
        self.stats.policy_wall.append(wall)
        self._publish_pd(q_des, now, action=action, obs=obs, inference_ms=inference_ms, record_latency=True)

    # --- commands -----------------------------------------------------------------------------------
    def _publish_pd(
        self,
        q_des: np.ndarray,
        now: float,
        *,
        action=None,
        obs=None,
        inference_ms=0.0,
        record_latency: bool = False,
    ) -> None:
        self._q_des = np.asarray(q_des, dtype=np.float64).copy()
        self._send_command(self._q_des, self._kp, self._kd)
        leg = self.state.leg
        age_ms = (now - leg.received_at) * 1e3 if leg is not None else 0.0
        if record_latency and leg is not None:
            self.stats.state_to_command_ms.append((time.perf_counter() - leg.received_wall) * 1e3)
        self.telemetry.send(
            mode=self.mode,
            state_sequence=leg.sequence if leg else 0,
            state_age_ms=age_ms,
            inference_ms=inference_ms,
            action=action,
            q_des=self._q_des,
            observation=obs,
            distance_m=self.distance(),
        )

    def _send_command(self, q_des: np.ndarray, kp: np.ndarray, kd: np.ndarray) -> None:
        q_wire = command_offsets(q_des, self.config.joint_offsets) if self.config.joint_offsets is not None else q_des
        data = encode_leg_control_command(_ZERO12, _ZERO12, q_wire, _ZERO12, _ZERO12, _ZERO12, _ZERO12, _ZERO12, kp, kd)
        self._sent.append(data)
        self.telemetry.publish(COMMAND, data)
        self.commands_sent += 1

    def _send_damping(self, now: float, event: int = 0) -> None:
        kp, kd = safety.damping_gains()
        q = self.state.leg.q if self.state.leg is not None else self._q_des
        self._send_command(q, kp, kd)
        leg = self.state.leg
        self.telemetry.send(
            mode=Mode.DAMPING,
            safety_event=event,
            state_sequence=leg.sequence if leg else 0,
            state_age_ms=(now - leg.received_at) * 1e3 if leg else 0.0,
            q_des=q,
            distance_m=self.distance(),
        )

    # --- endings ------------------------------------------------------------------------------------
    def trip(
        self, check: safety.Check, now: float | None = None, *, action=None, exit_code: ExitCode | None = None
    ) -> None:
        """A safety event: record it, send damping now, end with the event's exit code."""
        now = self.clock() if now is None else now
        if self.mode in (Mode.DAMPING, Mode.STOPPED):
            return
        code = exit_code or _EVENT_EXIT.get(check.event, ExitCode.ERROR)
        if check.event == SafetyEvent.TILT:
            self.fell = True
        self.events.append(
            EventRecord(int(check.event), check.event.label, check.detail, self.mode.name.lower(), self.elapsed(now))
        )
        self._log(f"SAFETY: {check.event.label}: {check.detail} -> damping")
        if action is not None:
            self._last_action = np.asarray(action, dtype=np.float32)
        self._stop(code, f"{check.event.label}: {check.detail}", now, event=check.event)

    def _refuse(self, reason: str, now: float | None = None) -> None:
        self._log(f"refused to start: {reason}")
        self.stop_reason = reason
        self.exit_code = ExitCode.REFUSED
        if now is None:  # refused before any step (embodiment): nothing was ever sent
            self.mode = Mode.STOPPED
            return
        self._damp_t0 = now
        self.mode = Mode.DAMPING
        self._send_damping(now)

    def _stop(self, code: ExitCode, reason: str, now: float, event: SafetyEvent = SafetyEvent.NONE) -> None:
        if self.exit_code is None:
            self.exit_code = code
            self.stop_reason = reason
        if self._policy_t0 is not None:
            self._policy_t_last = self._policy_t_last if self._policy_t_last is not None else now
            self._distance_final = self.distance()
        self._damp_t0 = now
        self.mode = Mode.DAMPING
        self._send_damping(now, int(event))

    def watchdog(self, now: float | None = None) -> bool:
        """Between steps: trip on stale state at once (returns True when it tripped)."""
        now = self.clock() if now is None else now
        if self._interrupt and self.mode not in (Mode.DAMPING, Mode.STOPPED):
            self._stop(ExitCode.INTERRUPTED, "interrupted (Ctrl-C)", now)
            return True
        if not self.active:
            return False
        fresh = safety.check_staleness(now, self.state.state_received_at(), self.config.stale_timeout)
        if not fresh.ok:
            self.trip(fresh, now)
            return True
        return False

    def stale_deadline(self) -> float | None:
        """Controller time at which the current state becomes stale (None when not active)."""
        t = self.state.state_received_at()
        if not self.active or t is None:
            return None
        return t + self.config.stale_timeout

    # --- reporting ----------------------------------------------------------------------------------
    def _gamepad_edges(self) -> tuple[bool, bool]:
        pad = self.state.gamepad
        if pad is None:
            self._last_pad_go = False
            return False, False
        go = pad.go and not self._last_pad_go
        self._last_pad_go = pad.go
        return go, pad.stop

    def _update_fell(self) -> None:
        st = self.state.status
        if st is None:
            return
        if st.fell and self._policy_t0 is not None:
            self.fell = True
        if not self._shape_checked:  # a twin reports its shape: it must be the one given to the policy
            self._shape_checked = True
            if max(abs(a - b) for a, b in zip(st.embodiment, self.embodiment.to_list(), strict=True)) > 1e-3:
                self.twin_embodiment_mismatch = list(st.embodiment)
                self._log(
                    f"warning: the twin simulates embodiment {tuple(round(v, 3) for v in st.embodiment)}, "
                    f"the policy is told {self.embodiment}"
                )

    def distance(self) -> float:
        """Forward travel (state_estimator p x) under the policy; frozen when the policy phase ends."""
        if self._distance_final is not None:
            return self._distance_final
        if self._p0 is None or self.state.estimate is None:
            return 0.0
        return float(self.state.estimate.p[0] - self._p0[0])

    def policy_seconds(self) -> float:
        if self._policy_t0 is None:
            return 0.0
        end = self._policy_t_last if self._policy_t_last is not None else self._policy_t0
        return float(end - self._policy_t0)

    def summary(self) -> dict:
        s = self.stats
        secs = self.policy_seconds()
        walls = s.policy_wall
        loop_hz = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 and walls[-1] > walls[0] else 0.0
        jitter = [abs(v) for v in s.lateness_ms]
        period_jitter = [abs(v - self.config.period * 1e3) for v in s.period_ms]
        dist = self.distance()
        return {
            "exit_code": int(self.exit_code if self.exit_code is not None else ExitCode.OK),
            "stop_reason": self.stop_reason,
            "policy": self.telemetry.policy,
            "embodiment": self.embodiment.to_list(),
            "extrapolating": self.extrapolating,
            "distance_m": round(dist, 4),
            "speed_mps": round(dist / secs, 4) if secs > 0 else 0.0,
            "fell": bool(self.fell),
            "seconds": round(secs, 4),
            "policy_steps": s.policy_steps,
            "clock": "lockstep" if isinstance(self.clock, LockstepClock) else "realtime",
            "loop_hz": round(loop_hz, 3),
            "deadline_misses": s.deadline_misses,
            "skipped_periods": s.skipped_periods,
            "jitter_p99_ms": _pct(jitter, 99),
            "jitter_max_ms": round(max(jitter), 4) if jitter else None,
            "wake_lateness_p99_ms": _pct(s.wake_ms, 99),
            "period_jitter_p99_ms": _pct(period_jitter, 99),
            "inference_p50_ms": _pct(s.inference_ms, 50),
            "inference_p99_ms": _pct(s.inference_ms, 99),
            "state_to_command_p50_ms": _pct(s.state_to_command_ms, 50),
            "state_to_command_p99_ms": _pct(s.state_to_command_ms, 99),
            "state_to_command_max_ms": round(max(s.state_to_command_ms), 4) if s.state_to_command_ms else None,
            "clamped_steps": s.clamped_steps,
            "safety_events": [e.as_dict() for e in self.events],
            "malformed_packets": dict(self.state.malformed),
            "received": dict(self.state.received),
            "telemetry_messages": self.telemetry.sequence,
            "commands_sent": self.commands_sent,
            "foreign_commands": self.foreign_commands,
            "twin_embodiment_mismatch": self.twin_embodiment_mismatch,
        }


# --- runners ----------------------------------------------------------------------------------------
#: phase lock: aim to step this long after the newest state arrived, moving at most SLEW per step
PHASE_TARGET_S = 0.0003
PHASE_SLEW_S = 0.0001
PHASE_GAIN = 0.5
#: ``on_step`` (dashboard) runs only when at least this much time is left before the next step
ON_STEP_SLACK_S = 0.010


def _drain(lc: lcm.LCM, fd: int, limit: int = 200) -> None:
    for _ in range(limit):
        r, _, _ = select.select([fd], [], [], 0.0)
        if not r:
            return
        lc.handle()


def run_realtime(
    ctrl: Controller,
    keyboard: bool = False,
    on_step: Callable[[Controller], None] | None = None,
    phase_lock: bool = True,
) -> None:
    """Step ``ctrl`` at 50 Hz on its own monotonic clock until it stops.

    Waits in ``select`` on the LCM socket (and stdin for the operator's Enter when
    ``keyboard``), wakes exactly when the state would go stale (watchdog) and at each step.
    The step grid is phase-locked to the state stream: each step it moves by at most
    ``PHASE_SLEW_S`` (0.1 ms) towards ``PHASE_TARGET_S`` after the newest ``leg_control_data``,
    which keeps the state-to-command latency low without visible period jitter.  (A sender
    that publishes in bursts, like ``TwinServer.run(pacing="realtime")`` with 10 states every
    20 ms, cannot be locked onto this way; the robot's steady 500 Hz stream can.)
    """
    lc, clock, period = ctrl.lc, ctrl.clock, ctrl.config.period
    ctrl._log(f"waiting for state on {LEG_DATA} + {STATE_ESTIMATOR}")
    gc.collect()
    gc.freeze()  # everything allocated so far (torch, mujoco, the policy) is never scanned again
    fd = lc.fileno()
    stdin_fd = sys.stdin.fileno() if keyboard and _stdin_usable() else None
    next_t = clock()
    while not ctrl.done:
        now = clock()
        wake = next_t
        stale_at = ctrl.stale_deadline()
        if stale_at is not None:
            wake = min(wake, stale_at + 1e-4)
        timeout = wake - now
        if timeout > 0:
            fds = [fd] if stdin_fd is None else [fd, stdin_fd]
            r, _, _ = select.select(fds, [], [], timeout)
            if fd in r:
                lc.handle()
            if stdin_fd is not None and stdin_fd in r:
                line = os.read(stdin_fd, 1024)
                if not line:
                    stdin_fd = None  # EOF: no keyboard
                elif ctrl.mode == Mode.READY:
                    ctrl.operator_go()
            if ctrl._interrupt:
                ctrl.watchdog()
            continue
        now = clock()
        if stale_at is not None and now >= stale_at and next_t > now:
            ctrl.watchdog(now)
            continue
        ctrl.stats.wake_ms.append((now - next_t) * 1e3)
        _drain(lc, fd)
        step_now = clock()
        ctrl.step(step_now, scheduled=next_t)
        next_t += period
        if on_step is not None and next_t - clock() > ON_STEP_SLACK_S:
            on_step(ctrl)  # the dashboard: only with time to spare before the next step
        now = clock()
        if next_t <= now:  # overran: skip whole periods instead of bursting
            skipped = math.floor((now - next_t) / period) + 1
            ctrl.stats.skipped_periods += skipped
            next_t += skipped * period
        if phase_lock and ctrl.state.leg is not None:
            age = (step_now - ctrl.state.leg.received_at) % period  # newest state's age at the step
            err = age - PHASE_TARGET_S
            next_t -= max(-PHASE_SLEW_S, min(PHASE_SLEW_S, PHASE_GAIN * err))


def run_lockstep(
    ctrl: Controller, first_timeout: float | None = None, on_step: Callable[[Controller], None] | None = None
) -> None:
    """Step once per ``eat_twin_status`` turn signal of a ``--lockstep`` twin (deterministic).

    Controller time is ``k * period`` for the k-th turn; the ``ctrl.clock`` must be the
    :class:`LockstepClock` the controller was built with.  The twin's 10 Hz periodic status
    repeats a physics step already stepped on and is ignored.  Wall-clock watchdog: no turn
    signal for ``LOCKSTEP_STALE_TIMEOUT_S`` (or ``first_timeout`` before the first) -> stale.
    """
    clock = ctrl.clock
    if not isinstance(clock, LockstepClock):
        raise TypeError("run_lockstep needs a controller built with a LockstepClock")
    lc = ctrl.lc
    fd = lc.fileno()
    turns: list[int] = []
    last_step = [0]

    def on_status(st) -> None:
        if st.physics_step > last_step[0]:
            last_step[0] = st.physics_step
            turns.append(st.physics_step)

    ctrl.state.on_status = on_status
    ctrl._log(f"waiting for the lock-step twin's turn signal on {TWIN_STATUS}")
    first_timeout = ctrl.config.wait_timeout if first_timeout is None else first_timeout
    last_turn_wall = time.monotonic()
    started = False
    while not ctrl.done:
        limit = safety.LOCKSTEP_STALE_TIMEOUT_S if started else first_timeout
        remaining = last_turn_wall + limit - time.monotonic()
        if ctrl._interrupt:  # Ctrl-C: damping on the wall clock, the twin need not answer
            ctrl.step(clock.next_tick())
            clock.advance()
            time.sleep(ctrl.config.period)
            continue
        if remaining <= 0:
            if not started:
                ctrl._t0 = 0.0
                ctrl._refuse(f"no twin turn signal (eat_twin_status) within {limit:g} s", clock.next_tick())
            elif ctrl.active:
                ctrl.trip(
                    safety.Check(SafetyEvent.STALE_STATE, f"no lock-step turn signal for {limit:g} s (twin gone?)"),
                    clock.next_tick(),
                )
            # damping continues on the wall clock: the twin is not answering
            while not ctrl.done:
                ctrl.step(clock.next_tick())
                clock.advance()
                time.sleep(ctrl.config.period)
            break
        r, _, _ = select.select([fd], [], [], min(remaining, 0.05))
        if r:
            lc.handle()
        while turns and not ctrl.done:
            turns.pop(0)
            started = True
            last_turn_wall = time.monotonic()
            ctrl.step(clock.next_tick())
            clock.advance()
            if on_step is not None:
                on_step(ctrl)


class LockstepClock:
    """Controller time for lock-step and in-process runs: ``k * period`` for the k-th step.

    Messages received between step k-1 and step k are stamped with step k's time, so a state
    that arrived during the last period has age 0 and each period without one adds ``period``.
    """

    def __init__(self, period: float = PERIOD_S) -> None:
        self.period = period
        self.k = 1

    def __call__(self) -> float:
        return self.k * self.period

    def next_tick(self) -> float:
        return self.k * self.period

    def advance(self) -> None:
        self.k += 1


class InProcessLoop:
    """Twin and controller in one process on one ``memq://`` LCM instance (demo, tests).

    Each :meth:`step`: the twin simulates one period (publishing and taking commands as the
    robot does), the queued messages are handed out, then the controller steps.  Pass
    ``advance_twin=False`` to hold the twin (its messages stop: the controller sees stale
    state).  Deterministic: same inputs, same trajectory as ``run_lockstep`` over LCM.
    """

    def __init__(self, server, ctrl: Controller) -> None:
        if not isinstance(ctrl.clock, LockstepClock):
            raise TypeError("InProcessLoop needs a controller built with a LockstepClock")
        self.server = server
        self.ctrl = ctrl
        self.clock: LockstepClock = ctrl.clock

    def step(self, advance_twin: bool = True) -> None:
        if advance_twin:
            self.server.advance(self.ctrl.config.period)
        lcm_io.drain(self.ctrl.lc)
        self.ctrl.step(self.clock.next_tick())
        self.clock.advance()

    def run(self, max_steps: int | None = None, on_step: Callable[[Controller], None] | None = None) -> None:
        n = 0
        while not self.ctrl.done and (max_steps is None or n < max_steps):
            self.step()
            n += 1
            if on_step is not None:
                on_step(self.ctrl)
        # the last damping command reaches the twin
        self.server.advance(self.ctrl.config.period)


def _stdin_usable() -> bool:
    """A terminal or a pipe to read the operator's Enter from (EOF later disables it)."""
    try:
        return sys.stdin is not None and sys.stdin.fileno() >= 0
    except (ValueError, OSError):
        return False


__all__ = [
    "Controller",
    "ControllerConfig",
    "ExitCode",
    "InProcessLoop",
    "LockstepClock",
    "Mode",
    "StandPolicy",
    "TELEMETRY_CHANNEL",
    "run_lockstep",
    "run_realtime",
]
