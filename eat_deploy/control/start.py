"""How a :class:`~eat_deploy.control.controller.Controller` run starts: set-up checks, waiting, standing up.

Before anything is sent: the policy's observation layout, the embodiment against the policy's envelope,
and a few warm-up calls (a refusal ends the run at once).  Then **waiting** (fresh state, the IMU for the
own estimate, the guard ready, the gamepad when steering, one publisher of the state, the trunk level),
**standing up** (minimum jerk from the measured pose to the stand pose) and the start of the **policy**
at the operator's go.
"""

from __future__ import annotations

import numpy as np

from eat_deploy.control import safety
from eat_deploy.control.modes import Mode
from eat_deploy.control.policy_step import ObsSpec
from eat_deploy.control.soft_stop import min_jerk
from eat_deploy.policy.base import PolicyError
from lcm_types.channels import COMMAND, GAMEPAD, IMU, LEG_DATA
from sim_twin import robot


class Start:
    """The starting half of the controller (a mixin of :class:`~eat_deploy.control.controller.Controller`)."""

    def _warm_up(self, calls: int = 3) -> None:
        """A few policy calls before anything is sent: lazy set-up (ONNX sessions, torch kernels) happens
        now, not in the first 20 ms step, where it would trip the inference limit.  reset() at the go."""
        try:
            self.policy.reset([self.embodiment])
            for _ in range(calls):
                self.policy.act(self.obs_spec.zeros(1))
        except Exception as exc:  # a policy that cannot even run on zeros: refuse before moving anything
            self.refuse(f"policy {self.telemetry.policy!r} failed its warm-up call: {type(exc).__name__}: {exc}")

    def _read_obs_spec(self) -> ObsSpec:
        """What the policy observes (its config); a layout the builder cannot make is refused."""
        try:
            return ObsSpec.of(self.policy)
        except PolicyError as exc:
            self.refuse(f"policy {self.telemetry.policy!r}: {exc}")
            return ObsSpec()

    def _check_embodiment(self) -> None:
        """The shape inside the policy's envelope (else its training range) runs; one line when it is
        outside what the policy was trained on; outside the limit refused unless --allow-extrapolation."""
        training, trained, envelope = safety.embodiment_limits(self.policy)
        verdict = safety.judge_embodiment(self.embodiment, training, envelope, self.config.allow_extrapolation,
                                          trained=trained)
        if verdict.refusal is not None:
            self.refuse(verdict.refusal)
            return
        self.extrapolating = verdict.extrapolating
        if verdict.note is not None:
            seen = ""
            if training is not None and not training.contains(self.embodiment):  # an e-conditioned policy
                clamped = getattr(self.policy, "embodiment_input", "") == "clamp"
                seen = ", the policy sees " + ("the nearest trained shape" if clamped else "it as it is")
            self.log(verdict.note + seen)

    def _step_waiting(self, now: float, fresh: safety.Check) -> None:
        if self.own_commands.foreign:
            self.refuse(
                f"another process is already publishing {COMMAND} ({self.own_commands.foreign} messages); "
                "stop it first (GUI debug panel, a second eat-deploy run, a guard: then leave out --no-guard); "
                "nothing was sent",
            )
            return
        if (why := self._second_publisher(LEG_DATA, GAMEPAD)) is not None:
            return self.refuse(f"refusing to start: {why}")
        late = self.elapsed(now) > self.config.wait_timeout
        if not fresh.ok:
            if late:
                self.refuse(f"no fresh state within {self.config.wait_timeout:g} s: {fresh.detail}", now)
            else:
                self.telemetry.send(mode=Mode.WAITING)
            return
        if not (imu := self._imu_fresh(now)).ok:
            if late:
                self.refuse(f"no fresh IMU on '{IMU}' within {self.config.wait_timeout:g} s for the own velocity "
                            f"estimate ({imu.detail}); give --velocity robot to use the robot's state_estimator", now)
            else:
                self.telemetry.send(mode=Mode.WAITING)
            return
        if self.guard is not None and self.guard.not_ready() is not None:
            if late:
                self.refuse(self.guard.refusal(self.config.wait_timeout), now)
            else:
                self.telemetry.send(mode=Mode.WAITING)
            return
        if self.steering is not None and not self._gamepad_fresh(now):
            if late:
                self.refuse(f"no gamepad stream on '{GAMEPAD}' within {self.config.wait_timeout:g} s to steer the "
                            "policy: start Cheetah's GUI with the gamepad (docs/robot.md), or give --no-gamepad with "
                            "--command vx,vy,yaw", now)
            else:
                self.telemetry.send(mode=Mode.WAITING)
            return
        if self.watch is not None and self.elapsed(now) < self.config.watch_min_s - 1e-9:
            return self.telemetry.send(mode=Mode.WAITING)  # one state sender heard so far: listen a little longer
        tilt = safety.check_tilt(self.state.estimate.rpy)
        if not tilt.ok:
            self.refuse(f"refusing to start: {tilt.detail}", now)
            return
        q0 = np.clip(self.state.leg.q, safety.JOINT_LOWER, safety.JOINT_UPPER)
        self._stand_q0 = q0
        self._q_des = q0.copy()
        self._stand_t0 = now
        dist = float(np.max(np.abs(robot.DEFAULT_POSE - q0)))
        self._stand_T = max(self.config.stand_min_s, dist / self.config.stand_rate)
        self.mode = Mode.STANDING_UP
        self.log(f"fresh state; standing up over {self._stand_T:.1f} s")

    def _start_policy(self, now: float) -> None:
        self.policy.reset([self.embodiment])
        self._last_action = np.zeros(robot.NUM_JOINTS, dtype=np.float32)
        self._policy_t0 = now
        self._p0 = self._position().copy()
        self._kp, self._kd = safety.policy_gains()
        self.mode = Mode.POLICY
        self.log(
            f"policy {self.telemetry.policy!r} running"
            + (f" for {self.config.seconds:g} s" if self.config.seconds else "")
        )

    def _step_standing_up(self, now: float) -> None:
        """The minimum-jerk stand-up from the measured pose; ready (waiting for the go) at its end."""
        s = (now - self._stand_t0) / self._stand_T
        q_des = self._stand_q0 + (robot.DEFAULT_POSE - self._stand_q0) * min_jerk(s)
        self._publish_pd(q_des, now)
        if s >= 1.0 - 1e-9:
            self.mode = Mode.READY
            self.log(
                "standing; "
                + (
                    "starting the policy (--yes)"
                    if self.config.auto_go
                    else "press Enter or gamepad A/Start to start the policy, Ctrl-C to abort"
                )
            )


__all__ = ["Start"]
