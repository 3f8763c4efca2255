"""The onboard controller: wait, stand up, wait for go, run the policy at 50 Hz, end with the soft stop.

The sequence (one :class:`Controller`, driven one step at a time by a runner,
:mod:`eat_deploy.control.runners`):

1. **waiting**: nothing is sent until fresh ``leg_control_data`` *and* ``state_estimator`` (and, for the own
   velocity estimate, ``microstrain``) arrive
   and, through the guard (``ControllerConfig.guarded``), an ``eat_guard_status`` in mode *waiting*;
   none within ``wait_timeout`` -> refuse (exit 3).  A tilted robot is refused too (exit 3), and so
   are two publishers of the state or of the gamepad (a :class:`sim_twin.lcm_net.PublisherWatch`, udpm only);
   a second gamepad under way is the soft stop (exit 14).
2. **standing up**: a minimum-jerk interpolation from the measured pose to the default
   stand pose (``sim_twin.robot.DEFAULT_POSE``) at the stand gains, taking at least
   ``stand_min_s`` and at most ``stand_rate`` rad/s on average per joint.
3. **ready**: hold the stand until the operator's go (Enter, gamepad A/Start, or ``--yes``).
4. **policy**: every 20 ms the one policy step (:mod:`eat_deploy.control.policy_step`:
   observation, policy, action check, PD targets, clamp), sent to the guard on ``eat_run_cmd``
   (:mod:`eat_deploy.control.guard_link`) or, without a guard, on ``spi_debug_cmd``.
   ``--seconds N`` counts time in this phase only.  A command-conditioned policy sees the gamepad's
   sticks (:mod:`eat_deploy.control.steering`; no stream while waiting -> refuse) or the fixed
   ``ControllerConfig.command``.
5. **stopping** (telemetry mode 4): the soft stop, then damping for ``damping_s``, then **stopped**
   (:mod:`eat_deploy.control.endings`).  Every safety event, the end of ``--seconds``, a gamepad stop
   (B/Back) and Ctrl-C all end here.

The policy's base velocity is the controller's own contact-aided estimate (``ControllerConfig.velocity``
"own": :mod:`sim_twin.own_estimator`, updated on every ``leg_control_data`` with the latest ``microstrain``
sample and published on ``eat_estimate`` with each command), or the robot's ``state_estimator``
("robot", ``--velocity robot``).  ``distance_m`` comes from the same source.

Through phases 2-4 every step checks staleness (50 ms; the IMU's too with the own estimate), tilt and joint
speed (and the guard's status);
between steps the runner calls :meth:`Controller.watchdog` at the instant the state would become stale.

This module holds the configuration, the step (the checks of every step and the policy phase) and the
commands; the phases before the policy (set-up checks, waiting, standing up) are :mod:`.start`'s, the
ending ones :mod:`.endings`', the run's travel and heading :mod:`.progress`' (mixins of :class:`Controller`),
and the lock-step clock is :mod:`.clock`'s.
The sender never goes silent without damping (the stock robot holds the last command forever), except
through the guard on stale state, where the guard answers the silence.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass

import lcm
import numpy as np

from calibration.joints import command_offsets
from eat_deploy.control import policy_step, safety
from eat_deploy.control.clock import PERIOD_S, LockstepClock
from eat_deploy.control.endings import Endings
from eat_deploy.control.guard_link import GuardLink
from eat_deploy.control.modes import Mode
from eat_deploy.control.own_commands import WARNING as OWN_WARNING
from eat_deploy.control.own_commands import OwnCommands
from eat_deploy.control.progress import Progress
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.control.shutdown import interrupted_by
from eat_deploy.control.soft_stop import SoftStop
from eat_deploy.control.start import Start
from eat_deploy.control.state import StateStore
from eat_deploy.control.steering import STALE_S as STICKS_STALE_S
from eat_deploy.control.steering import Steering
from eat_deploy.control.summary import EventRecord, Stats, run_summary
from eat_deploy.control.telemetry import LcmRecorder, Telemetry
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import COMMAND, GAMEPAD, IMU, OWN_ESTIMATE, RUN_COMMAND
from lcm_types.fast import encode_leg_control_command, encode_state_estimator
from sim_twin import robot
from sim_twin.embodiment import Embodiment
from sim_twin.own_estimator import StreamEstimate
from sim_twin.policy_io import FORWARD_COMMAND

#: a step whose command goes out more than half a period late is a deadline miss
MISS_LATENESS_S = PERIOD_S / 2
_ZERO12 = np.zeros(robot.NUM_JOINTS)
#: where the policy's base linear velocity comes from: the controller's own estimate, or the robot's state_estimator
VELOCITY_SOURCES = ("own", "robot")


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
    #: commands go to ``eat-deploy guard`` on eat_run_cmd (False: straight to spi_debug_cmd, ``--no-guard``)
    guarded: bool = False
    #: geofence radius [m] around where the policy started (None: off)
    radius: float | None = None
    #: with a publisher watch, stay waiting at least this long watching the state's senders [s]
    watch_min_s: float = 0.1
    #: the fixed (vx, vy, yaw rate) of a command-conditioned policy (``--command``; None: the default 0.5, 0, 0)
    command: tuple[float, float, float] | None = None
    #: a command-conditioned policy is steered by the gamepad's sticks (False: ``--no-gamepad``, the fixed command)
    steer: bool = False
    #: the policy's base linear velocity and distance_m: "own" (contact-aided, from leg_control_data and
    #: microstrain) or "robot" (state_estimator, ``--velocity robot``)
    velocity: str = "own"


class Controller(Start, Progress, Endings):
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
        watch=None,
    ) -> None:
        self.lc = lc
        self.policy = policy
        self.embodiment = embodiment
        self.config = config or ControllerConfig()
        self.clock = clock
        self.recorder = recorder
        #: where the controller says what it does (one line per message)
        self.log = log or (lambda msg: None)
        if self.config.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {', '.join(VELOCITY_SOURCES)}, got {self.config.velocity!r}")
        self.own_velocity = self.config.velocity == "own"
        #: the own estimate, computed whatever the policy observes (the log keeps both)
        self.velocity = StreamEstimate(embodiment.hip_positions(), embodiment.shanks)
        self.state = StateStore(lc, clock, joint_offsets=self.config.joint_offsets, velocity=self.velocity)
        #: our own spi_debug_cmd messages come back (memq, udpm loopback); anything else is a second sender
        self.own_commands = OwnCommands(maxlen=256)
        self._cmd_sub = lc.subscribe(COMMAND, self._on_command)
        #: the guard's side (None: --no-guard); its spi_debug_cmd messages are expected, not a second sender
        self.guard = GuardLink(lc, clock) if self.config.guarded else None
        self.guard_commands = 0
        #: a ``sim_twin.lcm_net.PublisherWatch`` on the state and gamepad channels (None: memq, file, lock step):
        #: two of either refuse the start, two gamepads under way stop the run
        self.watch = watch
        self.soft_stop: SoftStop | None = None
        self._damping_since: float | None = None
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
        self._t0: float | None = None
        self._stand_q0 = robot.DEFAULT_POSE.copy()
        self._stand_t0 = 0.0
        self._stand_T = 1.0
        self._policy_t0: float | None = None
        self._policy_t_last: float | None = None
        self._go = False
        self._last_pad_go = True  # a button held at start-up is not a press
        self._last_action = np.zeros(robot.NUM_JOINTS, dtype=np.float32)
        self._last_obs: np.ndarray | None = None
        self._q_des = robot.DEFAULT_POSE.copy()
        self._kp, self._kd = safety.stand_gains()  # policy gains from the go on
        self._p0: np.ndarray | None = None
        #: heading change under the policy [rad], unwrapped step by step (turns are counted, not folded)
        self.heading_change = 0.0
        self._yaw_last: float | None = None
        self._distance_final: float | None = None
        self._displacement_final: float | None = None
        self._last_tick_wall: float | None = None
        self._interrupts = 0
        self._interrupt_reason = interrupted_by()
        self._requested_stop: tuple[ExitCode, str] | None = None
        self.obs_spec = self._read_obs_spec()
        #: the command a command-conditioned policy sees: the gamepad's sticks, else the fixed command
        self.steering = Steering() if self.config.steer and self.obs_spec.takes_command else None
        self.command = np.array(self.config.command if self.config.command is not None else FORWARD_COMMAND,
                                dtype=float)
        if not self.done:
            self._check_embodiment()
        if not self.done:
            self._warm_up()

    # --- subscriptions ------------------------------------------------------------------------------
    def close(self) -> None:
        self.state.close()
        self._close_watch()
        if self.guard is not None:
            self.guard.close()
        if self._cmd_sub is not None:
            self.lc.unsubscribe(self._cmd_sub)
            self._cmd_sub = None

    def _second_publisher(self, *channels: str) -> str | None:
        """The one-line reason when a channel has two publishers (the watch's packets), else None (no watch)."""
        if self.watch is None:
            return None
        self.watch.poll()
        return next((why for c in channels if (why := self.watch.second_publisher(c)) is not None), None)

    def _close_watch(self) -> None:
        if self.watch is not None:
            self.watch.close()
            self.watch = None

    def _on_command(self, channel: str, data: bytes) -> None:
        if self.guard is not None:  # the guard alone publishes spi_debug_cmd
            self.guard_commands += 1
            return
        if self.own_commands.heard(data):
            self.log(OWN_WARNING.format(channel=COMMAND))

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

    def interrupt(self, signum: int = signal.SIGINT) -> None:
        """Ctrl-C (or SIGTERM, SIGHUP: ``signum``): safe to call from a signal handler; acted on at the next step
        or wake-up (the soft stop; a second one during it damps at once)."""
        if not self._interrupts:
            self._interrupt_reason = interrupted_by(signum)
        self._interrupts += 1

    @property
    def interrupted(self) -> bool:
        return self._interrupts > 0

    def request_stop(self, code: ExitCode, reason: str) -> None:
        """Stop with the soft stop at the next step, ending with ``code`` and ``reason`` (from a callback)."""
        if self._requested_stop is None:
            self._requested_stop = (code, reason)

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
        if self._interrupts and self.mode not in (Mode.DAMPING, Mode.STOPPED):
            self._stop(ExitCode.INTERRUPTED, self._interrupt_reason, now)
            return
        if self._requested_stop is not None and self.mode not in (Mode.DAMPING, Mode.STOPPED):
            self._stop(*self._requested_stop, now)
            return
        if self.mode == Mode.STOPPED:
            return
        if self.mode == Mode.DAMPING:
            self._step_stopping(now)
            return
        self._update_fell()
        # the own estimate as of the leg message before the newest (the newest one's update follows the command)
        self.state.catch_up(keep=1 if self.mode == Mode.POLICY else 0)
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
        if not (imu := self._imu_fresh(now)).ok:
            return self.trip(imu, now)
        if self.guard is not None and (why := self._guard_problem(now)) is not None:
            return self._guard_ended(now, *why)
        tilt = safety.check_tilt(self.state.estimate.rpy)
        if not tilt.ok:
            return self.trip(tilt, now)
        speed = safety.check_joint_velocity(self.state.leg.qd)
        if not speed.ok:
            return self.trip(speed, now)
        if (why := self._second_publisher(GAMEPAD)) is not None:  # the sticks and buttons of two operators
            self.log(f"SAFETY: {why} -> stop")
            return self._stop(ExitCode.SECOND_GAMEPAD, why, now)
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
            return self._step_standing_up(now)
        if self.mode == Mode.READY:
            if self._go or pad_go or self.config.auto_go:
                self._start_policy(now)
            else:
                self._publish_pd(robot.DEFAULT_POSE, now)
                return
        self._step_policy(now, wall)

    def _step_policy(self, now: float, wall: float) -> None:
        if self.config.seconds is not None and now - self._policy_t0 >= self.config.seconds - 1e-9:
            self._policy_t_last = now
            self._stop(ExitCode.OK, f"completed {self.config.seconds:g} s", now)
            return
        fence = safety.check_distance(self._position(), self._p0, self.config.radius)
        if not fence.ok:
            return self.trip(fence, now)
        leg, est = self.state.leg, self.state.estimate
        self._track_heading(float(est.rpy[2]))
        if self.steering is not None:
            pad = self.state.gamepad
            self.command = self.steering.update(pad.sticks if pad else None, now, self.config.period)
        v_body = self.velocity.v_body if self.own_velocity else est.v_body
        obs = self.obs_spec.observe(v_body, est.omega_body, est.quat, leg.q, leg.qd, self._last_action, self.command)
        r = policy_step.step(self.policy, obs, self._q_des)
        if r.action is None:  # a crashing policy is a bad action, not a crash without damping
            return self.trip(r.check, now, exit_code=ExitCode.BAD_ACTION)
        inference_ms = r.inference_s * 1e3
        self._last_obs = obs
        self.stats.inference_ms.append(inference_ms)
        check = safety.check_inference_time(r.inference_s, self.config.inference_limit_s)
        if not check.ok:
            return self.trip(check, now, action=r.action)
        if not r.ok:
            return self.trip(r.check, now, action=r.action, exit_code=ExitCode.BAD_ACTION)
        self.stats.clamped_steps += int(r.clamped)
        self._last_action = r.action
        self._policy_t_last = now
        self.stats.policy_steps += 1
        self.stats.policy_wall.append(wall)
        self._publish_pd(r.q_des, now, action=r.action, obs=obs, inference_ms=inference_ms, record_latency=True)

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
        self.state.catch_up()  # the newest leg message's update, now that the command is out
        self._publish_own_estimate()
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

    def _send_command(self, q_des: np.ndarray, kp: np.ndarray, kd: np.ndarray, mode: int | None = None) -> None:
        """One command: to the guard on eat_run_cmd (with the sequence number), else on spi_debug_cmd."""
        q_wire = command_offsets(q_des, self.config.joint_offsets) if self.config.joint_offsets is not None else q_des
        if self.guard is not None:
            # through telemetry, so that --log records it when sent, in order with the telemetry
            self.telemetry.publish(RUN_COMMAND, self.guard.encode(self.mode if mode is None else mode, q_wire, kp, kd))
        else:
            data = encode_leg_control_command(_ZERO12, _ZERO12, q_wire, _ZERO12, _ZERO12, _ZERO12, _ZERO12, _ZERO12,
                                              kp, kd)
            self.own_commands.sent(data)
            self.telemetry.publish(COMMAND, data)
        self.commands_sent += 1

    def _publish_own_estimate(self) -> None:
        """The own estimate on ``eat_estimate`` (after the command: off the latency path), for logs and viewers."""
        if self.velocity.updates:
            f = self.velocity.fields()
            self.telemetry.publish(OWN_ESTIMATE, encode_state_estimator(f["p"], f["vWorld"], f["vBody"], f["rpy"],
                                                                         f["omegaBody"], f["omegaWorld"], f["quat"]))

    def _imu_fresh(self, now: float) -> safety.Check:
        """The IMU's staleness check (a STALE_IMU event); always OK with the robot's velocity."""
        if not self.own_velocity:
            return safety.OK
        check = safety.check_staleness(now, self.state.imu_received_at(), self.config.stale_timeout,
                                       what=f"IMU ({IMU})")
        return check if check.ok else safety.Check(SafetyEvent.STALE_IMU, check.detail)

    def _position(self) -> np.ndarray:
        """The body position distance_m and the geofence read: the own estimate's, or state_estimator's p."""
        return self.velocity.position if self.own_velocity else self.state.estimate.p

    def _send_damping(self, now: float, event: int = 0) -> None:
        kp, kd = safety.damping_gains()
        q = self.state.leg.q if self.state.leg is not None else self._q_des
        self._send_stop_target(q, kp, kd, now, event)

    def _send_stop_target(self, q, kp, kd, now: float, event: int = 0) -> None:
        self._q_des = np.asarray(q, dtype=np.float64).copy()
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

    def watchdog(self, now: float | None = None) -> bool:
        """Between steps: trip on stale state at once (returns True when it tripped)."""
        now = self.clock() if now is None else now
        if self._interrupts and self.mode not in (Mode.DAMPING, Mode.STOPPED):
            self._stop(ExitCode.INTERRUPTED, self._interrupt_reason, now)
            return True
        if not self.active:
            return False
        fresh = safety.check_staleness(now, self.state.state_received_at(), self.config.stale_timeout)
        if fresh.ok:
            fresh = self._imu_fresh(now)
        if not fresh.ok:
            self.trip(fresh, now)
            return True
        return False

    def stale_deadline(self) -> float | None:
        """Controller time at which the current state becomes stale (None when not active)."""
        t = self.state.state_received_at()
        if not self.active or t is None:
            return None
        if self.own_velocity and (imu := self.state.imu_received_at()) is not None:
            t = min(t, imu)
        return t + self.config.stale_timeout

    # --- the gamepad ------------------------------------------------------------------------------
    def _gamepad_fresh(self, now: float) -> bool:
        pad = self.state.gamepad
        return pad is not None and now - pad.received_at <= STICKS_STALE_S

    def _gamepad_edges(self) -> tuple[bool, bool]:
        pad = self.state.gamepad
        if pad is None:
            self._last_pad_go = False
            return False, False
        go = pad.go and not self._last_pad_go
        self._last_pad_go = pad.go
        return go, pad.stop

    def summary(self) -> dict:
        """The run's JSON summary (:func:`eat_deploy.control.summary.run_summary`)."""
        return run_summary(self, "lockstep" if isinstance(self.clock, LockstepClock) else "realtime")


__all__ = [
    "Controller",
    "ControllerConfig",
    "ExitCode",
    "LockstepClock",
    "Mode",
]
