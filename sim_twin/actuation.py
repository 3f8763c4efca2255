"""The joint actuation law of the Mini Cheetah: spine-board PD, clamps, soft stops, motor.

One law, two evaluators that share every piece of it:

* :func:`joint_torque`: the law in NumPy, batched ``(..., 12)``; the reference, and what a
  Python loop can call every substep;
* :class:`NativePD`: the same law programmed into MuJoCo's actuators so that MuJoCo
  evaluates the PD at *every physics step* with no Python in the loop (the twin server's
  hot path, and the training env's batched step: :meth:`NativePD.batched` programs the
  per-simulation actuators of a ``mujoco.batch.Batch``).  The velocity-dependent torque
  window (:func:`torque_window`) and the soft stops are refreshed by :meth:`NativePD.update`
  (or :meth:`NativePD.refresh`) at each controller tick.

A motor-strength factor s (the training env's randomisation of the motor torque constant)
scales the whole law's output: s * joint_torque, i.e. the gains, the feed-forward and the
torque window alike.

Joint viscous damping and dry friction are properties of the MuJoCo joints
(``sim_twin.model``), so they are never counted twice.

Per joint (Cheetah-Software ``SpineBoard::run`` then ``ActuatorModel::getTorque``):

1. tau = tau_ff + kp (q_des - q) + kd (qd_des - qd)
2. soft stop: beyond |q_abad| > 1.5 or |q_hip| > 5 rad the PD is replaced by
   100 (limit - q) - 0.4 qd + tau_ff (no knee stop)
3. spine clamp: +-17 / 17 / 26 N m when enabled, +-6 in "wimp" mode, 0 when disabled
4. motor: the current for tau plus the back-EMF 2 Kt N qd must fit the 24 V battery, and
   the rotor torque is limited to 3 N m (18 / 18 / 28 N m at the joint).  Steps 3 and 4
   together clamp tau into a window that depends on qd: :func:`torque_window`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_twin import robot

WIMP_TORQUE_LIMIT = 6.0
_FINITE_STOP = np.where(np.isfinite(robot.SOFT_STOP), robot.SOFT_STOP, 0.0)


@dataclass(frozen=True)
class ActuatorParams:
    """Actuator parameters; the gain scales are what twin identification fits."""

    torque_limit: np.ndarray = field(default_factory=lambda: robot.SPINE_TORQUE_LIMIT.copy())
    kp_scale: np.ndarray = field(default_factory=lambda: np.ones(robot.NUM_JOINTS))
    kd_scale: np.ndarray = field(default_factory=lambda: np.ones(robot.NUM_JOINTS))
    battery_v: float = robot.BATTERY_V
    back_emf: bool = True

    #: N 1.5 Kt / R: joint torque per volt across the winding
    torque_per_volt = robot.GEAR_RATIO * 1.5 * robot.MOTOR_KT / robot.MOTOR_R
    #: 2 Kt N: back-EMF volts per joint rad/s
    emf_per_speed = 2.0 * robot.MOTOR_KT * robot.GEAR_RATIO
    #: rotor torque limit at the joint
    motor_limit = robot.MOTOR_TORQUE_LIMIT


DEFAULT_PARAMS = ActuatorParams()


def torque_window(
    qd: np.ndarray,
    params: ActuatorParams = DEFAULT_PARAMS,
    enabled: bool | np.ndarray = True,
    wimp: bool | np.ndarray = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) joint torque the spine and motor let through at joint speed qd (steps 3-4).

    The motor clips v = tau / torque_per_volt + emf to +-V and returns torque_per_volt (v - emf),
    i.e. it clamps tau into [torque_per_volt (-V - emf), torque_per_volt (V - emf)]; then the
    rotor limit applies.  Composed with the spine clamp this is one window.
    """
    if enabled is True and wimp is False:
        spine = params.torque_limit
    else:
        spine = np.where(wimp, WIMP_TORQUE_LIMIT, params.torque_limit)
        spine = spine * (np.asarray(enabled, dtype=float)[..., None] if np.ndim(enabled) else float(enabled))
    mlim = params.motor_limit
    if not params.back_emf:
        lim = np.minimum(spine, mlim)
        return -lim, lim
    tpv = params.torque_per_volt
    emf_torque = (tpv * params.emf_per_speed) * qd
    stall = tpv * params.battery_v
    # motor output for tau -> +inf and -inf, each limited by the rotor torque
    top = np.maximum(np.minimum(stall - emf_torque, mlim), -mlim)
    bottom = np.maximum(np.minimum(-stall - emf_torque, mlim), -mlim)
    # motor(spine_clip(tau)): the spine window first, then the motor's monotone saturation
    return np.minimum(np.maximum(-spine, bottom), top), np.minimum(np.maximum(spine, bottom), top)


def pd_torque(q, qd, q_des, qd_des, kp, kd, tau_ff, params: ActuatorParams = DEFAULT_PARAMS) -> np.ndarray:
    """Steps 1-2: the spine board's PD, or the soft-stop spring beyond a stop."""
    tau = tau_ff + params.kp_scale * kp * (q_des - q) + params.kd_scale * kd * (qd_des - qd)
    beyond = np.abs(q) > robot.SOFT_STOP
    if beyond.any():
        soft = robot.SOFT_STOP_KP * (np.sign(q) * _FINITE_STOP - q) - robot.SOFT_STOP_KD * qd + tau_ff
        tau = np.where(beyond, soft, tau)
    return tau


def joint_torque(
    q: np.ndarray,
    qd: np.ndarray,
    q_des: np.ndarray,
    qd_des: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    tau_ff: np.ndarray,
    enabled: bool | np.ndarray = True,
    wimp: bool | np.ndarray = False,
    params: ActuatorParams = DEFAULT_PARAMS,
) -> np.ndarray:
    """Torque applied at the joints for one PD command (steps 1-4)."""
    lo, hi = torque_window(qd, params, enabled, wimp)
    return np.minimum(np.maximum(pd_torque(q, qd, q_des, qd_des, kp, kd, tau_ff, params), lo), hi)


class NativePD:
    """The law of :func:`joint_torque`, evaluated by MuJoCo at every physics step.

    The model's actuators (``sim_twin.model``) are affine: force = ctrl + b1 q + b2 qd,
    clamped to ``actuator_forcerange``.  A command sets ctrl = kp q_des + kd qd_des + tau_ff,
    b1 = -kp, b2 = -kd (steps 1); :meth:`update` sets the force range to
    :func:`torque_window` at the current speed (steps 3-4) and swaps in the soft-stop spring
    for joints beyond a stop (step 2).  Call :meth:`update` once per controller tick.

    One robot (``NativePD(model)``: arrays (12,)) or N at once (:meth:`batched`: the batch's
    per-simulation actuator fields, command arrays (N, 12)); the code is the same, broadcast.
    """

    def __init__(self, model: mujoco.MjModel | None, params: ActuatorParams = DEFAULT_PARAMS, *,
                 biasprm: np.ndarray | None = None, forcerange: np.ndarray | None = None) -> None:
        self.model = model
        self.params = params
        # live views: the model's (12, ...) fields, or a batch's (N, 12, ...) per-simulation ones
        self._bias = model.actuator_biasprm if biasprm is None else biasprm
        self._range = model.actuator_forcerange if forcerange is None else forcerange
        # below these speeds the window is the constant spine/motor clamp (no back-EMF effect)
        p = params
        lim = np.minimum(p.torque_limit, p.motor_limit)
        self._corner = (p.torque_per_volt * p.battery_v - lim) / (p.torque_per_volt * p.emf_per_speed) \
            if p.back_emf else np.full(12, np.inf)
        z = np.zeros(self._range.shape[:-1])
        self.set_command(z, z, z, z, z, enabled=False)

    @classmethod
    def batched(cls, batch, params: ActuatorParams = DEFAULT_PARAMS) -> NativePD:
        """Program the actuators of every simulation of a ``mujoco.batch.Batch`` (fields expanded)."""
        return cls(None, params, biasprm=batch.expand("actuator_biasprm"),
                   forcerange=batch.expand("actuator_forcerange"))

    def set_command(self, q_des, qd_des, kp, kd, tau_ff, enabled: bool = True, wimp: bool = False,
                    strength: float | np.ndarray = 1.0) -> None:
        """A new PD command; ``strength`` (a scalar, or per joint: broadcast like ``kp``) scales the law's output."""
        p = self.params
        s = strength
        self._strength = s
        self._kp = s * (p.kp_scale * np.asarray(kp, dtype=np.float64))
        self._kd = s * (p.kd_scale * np.asarray(kd, dtype=np.float64))
        self._q_des = np.asarray(q_des, dtype=np.float64)
        self._tau_ff = s * np.asarray(tau_ff, dtype=np.float64)
        self._ctrl = self._kp * self._q_des + self._kd * np.asarray(qd_des) + self._tau_ff
        self._rest = self._kd * np.asarray(qd_des) + self._tau_ff  # ctrl_for: kp q_des + rest
        self.enabled, self.wimp = enabled, wimp
        self._soft = np.zeros(self._ctrl.shape, dtype=bool)
        self._window_is_static = False
        self._write_gains()

    def _write_gains(self) -> None:
        s = self._strength
        if self._soft.any():
            kp = np.where(self._soft, s * robot.SOFT_STOP_KP, self._kp)
            kd = np.where(self._soft, s * robot.SOFT_STOP_KD, self._kd)
            self._soft_ctrl = s * robot.SOFT_STOP_KP * self._stop + self._tau_ff
            self._ctrl_now = np.where(self._soft, self._soft_ctrl, self._ctrl)
        else:
            kp, kd = self._kp, self._kd
            self._ctrl_now = self._ctrl
        self._bias[..., 1] = -kp
        self._bias[..., 2] = -kd

    def ctrl_for(self, q_des: np.ndarray) -> np.ndarray:
        """The ctrl of the current gains, soft stops and feed-forward for another target ``q_des``.

        ctrl is affine in q_des, so a blend of two targets' ctrl is the ctrl of the blended target
        (the training env's actuation latency mixes the previous and the new target this way).
        """
        ctrl = self._kp * q_des + self._rest
        return np.where(self._soft, self._soft_ctrl, ctrl) if self._soft.any() else ctrl

    def refresh(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Refresh the velocity-dependent torque window and the soft stops at (q, qd); return ctrl."""
        beyond = np.abs(q) > robot.SOFT_STOP
        if beyond.any() or self._soft.any():
            if not np.array_equal(beyond, self._soft):
                self._soft = beyond
                self._stop = np.sign(q) * _FINITE_STOP
                self._write_gains()
        slow = (np.abs(qd) < self._corner).all()
        if not (slow and self._window_is_static):
            # above a corner speed the battery voltage narrows the window
            lo, hi = torque_window(qd, self.params, self.enabled, self.wimp)
            s = self._strength
            if not (np.ndim(s) == 0 and s == 1.0):
                lo, hi = s * lo, s * hi
            self._range[..., 0] = lo
            self._range[..., 1] = hi
            self._window_is_static = slow
        return self._ctrl_now

    def update(self, data: mujoco.MjData) -> None:
        """Refresh the velocity-dependent torque window and the soft stops; write ctrl."""
        data.ctrl[:] = self.refresh(data.qpos[7:], data.qvel[6:])
