"""The joint actuation law of the Mini Cheetah: spine-board PD, clamps, soft stops, motor.

This is the one implementation used by the twin server (every physics step, from the
latest command) and by the training environment (every substep, batched).  All arrays are
``(..., 12)`` in robot order.  Joint viscous damping and dry friction are *not* here: they
are properties of the MuJoCo joints (``sim_twin.model``), so they are never counted twice.

Per joint (Cheetah-Software ``SpineBoard::run`` then ``ActuatorModel::getTorque``):

1. tau = tau_ff + kp (q_des - q) + kd (qd_des - qd)
2. soft stop: beyond |q_abad| > 1.5 or |q_hip| > 5 rad the PD is replaced by
   100 (limit - q) - 0.4 qd + tau_ff (no knee stop)
3. spine clamp: +-17 / 17 / 26 N m when enabled, +-6 in "wimp" mode, 0 when disabled
4. motor: current for tau, plus back-EMF 2 Kt N qd, saturated at the 24 V battery, and the
   rotor torque limit 3 N m (18 / 18 / 28 N m at the joint).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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

    def __post_init__(self) -> None:
        # precomputed motor constants of step 4, per joint
        n = robot.GEAR_RATIO
        kt = 1.5 * robot.MOTOR_KT
        object.__setattr__(self, "_torque_per_volt", n * kt / robot.MOTOR_R)
        object.__setattr__(self, "_emf_per_speed", 2.0 * robot.MOTOR_KT * n)
        object.__setattr__(self, "_motor_limit", n * robot.MOTOR_TAU_MAX)


DEFAULT_PARAMS = ActuatorParams()


def _clip(x: np.ndarray, limit) -> np.ndarray:
    """Symmetric clip; np.minimum/np.maximum are ~5x faster than np.clip on 12-vectors."""
    return np.maximum(np.minimum(x, limit), -limit)


def motor_torque(tau_des: np.ndarray, qd: np.ndarray, params: ActuatorParams = DEFAULT_PARAMS) -> np.ndarray:
    """Joint torque the motor delivers for a desired torque at joint speed qd (ActuatorModel)."""
    if not params.back_emf:
        return _clip(tau_des, params._motor_limit)
    emf = params._emf_per_speed * qd
    # v = i R + e with i = tau / (N 1.5 Kt)  <=>  v = tau / torque_per_volt + e
    v = _clip(tau_des / params._torque_per_volt + emf, params.battery_v)
    return _clip(params._torque_per_volt * (v - emf), params._motor_limit)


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
    """Torque applied at the joints for one PD command (see module docstring)."""
    tau = tau_ff + params.kp_scale * kp * (q_des - q) + params.kd_scale * kd * (qd_des - qd)
    beyond = np.abs(q) > robot.SOFT_STOP
    if beyond.any():
        stop = np.sign(q) * _FINITE_STOP
        soft = robot.SOFT_STOP_KP * (stop - q) - robot.SOFT_STOP_KD * qd + tau_ff
        tau = np.where(beyond, soft, tau)
    if enabled is True and wimp is False:
        limit = params.torque_limit
    else:
        limit = np.where(wimp, WIMP_TORQUE_LIMIT, params.torque_limit)
        limit = limit * np.asarray(enabled, dtype=float)[..., None] if np.ndim(enabled) else limit * enabled
    return motor_torque(_clip(tau, limit), qd, params)
