"""The actuation law against an independent, scalar transcription of Cheetah-Software."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_twin import robot
from sim_twin.actuation import ActuatorParams, NativePD, joint_torque
from sim_twin.model import build_model


def cheetah_reference(q, qd, q_des, qd_des, kp, kd, tau_ff, joint, enabled=True):
    """SpineBoard::run then ActuatorModel::getTorque (without friction), one joint, plain floats."""
    stop = [1.5, 5.0, None][joint]
    limit = [17.0, 17.0, 26.0][joint] if enabled else 0.0
    gear = [6.0, 6.0, 9.33][joint]
    if stop is not None and q > stop:
        tau = 100.0 * (stop - q) - 0.4 * qd + tau_ff
    elif stop is not None and q < -stop:
        tau = 100.0 * (-stop - q) - 0.4 * qd + tau_ff
    else:
        tau = kp * (q_des - q) + kd * (qd_des - qd) + tau_ff
    tau = max(-limit, min(limit, tau))
    kt, r, v_bat, tau_max = 0.05, 0.173, 24.0, 3.0
    current = tau / (gear * 1.5 * kt)
    emf = 2.0 * kt * gear * qd
    v = max(-v_bat, min(v_bat, current * r + emf))
    tau_motor = 1.5 * kt * (v - emf) / r
    tau_motor = max(-tau_max, min(tau_max, tau_motor))
    return gear * tau_motor


def random_case(rng):
    q = robot.DEFAULT_POSE + rng.normal(0, 1.0, 12)
    return (q, rng.normal(0, 25, 12), robot.DEFAULT_POSE + rng.normal(0, 0.5, 12), rng.normal(0, 2, 12),
            rng.uniform(0, 80, 12), rng.uniform(0, 4, 12), rng.normal(0, 3, 12))


def test_numpy_law_equals_the_scalar_reference():
    rng = np.random.default_rng(0)
    for _ in range(300):
        case = random_case(rng)
        tau = joint_torque(*case)
        ref = [cheetah_reference(*(c[i] for c in case), i % 3) for i in range(12)]
        np.testing.assert_allclose(tau, ref, atol=1e-9)


def test_batched_law_equals_row_by_row():
    rng = np.random.default_rng(1)
    cases = [random_case(rng) for _ in range(16)]
    batched = joint_torque(*(np.stack(c) for c in zip(*cases, strict=True)))
    for row, case in zip(batched, cases, strict=True):
        np.testing.assert_allclose(row, joint_torque(*case), atol=1e-12)


def test_disabled_legs_give_zero_torque_and_wimp_caps_at_6():
    rng = np.random.default_rng(2)
    case = random_case(rng)
    assert np.all(joint_torque(*case, enabled=False) == 0)
    assert np.abs(joint_torque(*case, wimp=True)).max() <= 6.0 + 1e-12


def test_back_emf_cuts_torque_above_the_corner_speed():
    kp, z = np.full(12, 500.0), np.zeros(12)
    q_des = robot.DEFAULT_POSE + 1.0
    slow = joint_torque(robot.DEFAULT_POSE, z, q_des, z, kp, z, z)
    fast = joint_torque(robot.DEFAULT_POSE, np.full(12, 35.0), q_des, z, kp, z, z)
    np.testing.assert_allclose(slow, [17, 17, 26] * 4)
    # abad/hip at 35 rad/s: 6*0.075/0.173 * (24 - 0.6*35) = 7.80 N m; knee past its no-load speed brakes
    assert fast[0] == pytest.approx(6 * 0.075 / 0.173 * (24 - 0.6 * 35))
    assert fast[2] < 0


def test_native_mujoco_pd_equals_the_law_and_gain_scales_apply():
    model = build_model()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    for params in (ActuatorParams(), ActuatorParams(kp_scale=np.array([1, 1, 2.4] * 4))):
        pd = NativePD(model, params)
        for _ in range(50):
            q, qd, q_des, qd_des, kp, kd, tau_ff = random_case(rng)
            data.qpos[7:], data.qvel[6:] = q, qd
            pd.set_command(q_des, qd_des, kp, kd, tau_ff)
            pd.update(data)
            mujoco.mj_forward(model, data)
            expected = joint_torque(q, qd, q_des, qd_des, kp, kd, tau_ff, params=params)
            np.testing.assert_allclose(data.actuator_force, expected, atol=1e-9)


def test_soft_stop_pushes_back():
    z = np.zeros(12)
    q = robot.DEFAULT_POSE.copy()
    q[0] = 1.6  # FR abad beyond +1.5
    tau = joint_torque(q, z, q, z, np.full(12, 20.0), z, z)
    assert tau[0] == pytest.approx(100 * (1.5 - 1.6)) and math.isclose(tau[1], 0.0, abs_tol=1e-12)
