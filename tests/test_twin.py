"""The twin in process (memq://): its robot semantics, latency, stand and collapse."""

from __future__ import annotations

import lcm
import numpy as np
import pytest

from lcm_types import leg_control_command_lcmt, leg_control_data_lcmt, microstrain_lcmt, state_estimator_lcmt
from sim_twin import kinematics, robot
from sim_twin.embodiment import Embodiment
from sim_twin.server import TwinServer
from sim_twin.twin import JointCommand, Twin, quat_to_rpy

KP, KD = np.full(12, robot.POLICY_KP), np.full(12, robot.POLICY_KD)


def hold(twin, q=robot.DEFAULT_POSE, kp=KP, kd=KD):
    twin.set_command(JointCommand.spi_debug(q, kp, kd))


def test_pd_hold_stands_and_no_command_collapses():
    standing = Twin()
    hold(standing)
    standing.step(round(5.0 / standing.dt))
    assert not standing.fallen() and standing.base_position[2] > 0.2
    limp = Twin()
    limp.step(round(2.0 / limp.dt))  # legs disabled until a first command: zero torque
    assert limp.fallen() or limp.base_position[2] < 0.12


def test_latency_delays_the_command():
    fast, slow = Twin(latency_s=0.0), Twin(latency_s=0.01)
    for twin in (fast, slow):
        hold(twin)
        twin.step(round(0.008 / twin.dt))
    assert fast.command.enabled and not slow.command.enabled
    slow.step(round(0.004 / slow.dt))
    assert slow.command.enabled


def test_state_has_robot_semantics_and_start_yaw_is_removed():
    twin = Twin()
    yaw = 0.7
    qpos = twin.model.key("default").qpos.copy()
    qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    qpos[:2] = [1.0, -2.0]
    twin.reset(qpos=qpos)
    s = twin.state()
    assert s.rpy[2] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(s.position[:2], 0.0, atol=1e-9)
    twin.data.qvel[:3] = [np.cos(yaw), np.sin(yaw), 0]  # 1 m/s along the robot's heading
    s = twin.state()
    np.testing.assert_allclose(s.v_body, [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(s.v_world, [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(s.p.reshape(4, 3), kinematics.foot_position(s.q, twin.embodiment.shanks))
    assert quat_to_rpy(np.array([np.cos(0.1), np.sin(0.1), 0, 0]))[0] == pytest.approx(0.2)


def test_server_publishes_robot_messages_and_follows_spi_debug_cmd():
    lc = lcm.LCM("memq://")
    twin = Twin(Embodiment(0.3, 0.2, 0.25))
    server = TwinServer(twin, lc)
    got: dict[str, list] = {}
    for channel in ("leg_control_data", "state_estimator", "microstrain", "leg_control_command"):
        lc.subscribe(channel, lambda ch, data: got.setdefault(ch, []).append(data))
    cmd = leg_control_command_lcmt()
    cmd.q_des = robot.DEFAULT_POSE.tolist()
    cmd.kp_joint, cmd.kd_joint = KP.tolist(), KD.tolist()
    cmd.tau_ff = [5.0] * 12  # ignored by the stock spi_debug_cmd path
    lc.publish("spi_debug_cmd", cmd.encode())
    server.advance(1.0)
    lc.handle_timeout(0)
    assert 495 <= len(got["leg_control_data"]) <= 505 and 995 <= len(got["microstrain"]) <= 1005
    data = leg_control_data_lcmt.decode(got["leg_control_data"][-1])
    p = kinematics.foot_position(np.array(data.q), twin.embodiment.shanks).reshape(12)
    np.testing.assert_allclose(data.p, p, atol=1e-5)
    applied = leg_control_command_lcmt.decode(got["leg_control_command"][-1])
    assert list(applied.tau_ff) == [0.0] * 12 and list(applied.kp_joint) == KP.tolist()
    est = state_estimator_lcmt.decode(got["state_estimator"][-1])
    assert est.p[2] > 0.2 and abs(est.rpy[0]) < 0.1
    imu = microstrain_lcmt.decode(got["microstrain"][-1])
    assert imu.acc[2] == pytest.approx(9.81, abs=0.5)  # at rest the accelerometer reads +g
    assert not twin.fallen()
    lc.publish("spi_debug_cmd", b"garbage")
    server.advance(0.01)
    assert server.stats.bad_commands == 1
    server.close()
