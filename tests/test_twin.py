"""The twin in process (memq://): its robot semantics, latency, stand and collapse."""

from __future__ import annotations

import lcm
import numpy as np
import pytest

from lcm_types import leg_control_command_lcmt, leg_control_data_lcmt, microstrain_lcmt, state_estimator_lcmt
from lcm_types.channels import APPLIED_COMMAND, COMMAND, IMU, LEG_DATA, STATE_ESTIMATOR, TWIN_CONTROL, TWIN_STATUS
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
    twin = Twin(estimator="cheater")  # ground truth, in the frames the robot's estimate uses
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
    for channel in (LEG_DATA, STATE_ESTIMATOR, IMU, APPLIED_COMMAND):
        lc.subscribe(channel, lambda ch, data: got.setdefault(ch, []).append(data))
    cmd = leg_control_command_lcmt()
    cmd.q_des = robot.DEFAULT_POSE.tolist()
    cmd.kp_joint, cmd.kd_joint = KP.tolist(), KD.tolist()
    cmd.tau_ff = [5.0] * 12  # ignored by the stock spi_debug_cmd path
    lc.publish(COMMAND, cmd.encode())
    server.advance(1.0)
    lc.handle_timeout(0)
    assert 495 <= len(got[LEG_DATA]) <= 505 and 995 <= len(got[IMU]) <= 1005
    data = leg_control_data_lcmt.decode(got[LEG_DATA][-1])
    p = kinematics.foot_position(np.array(data.q), twin.embodiment.shanks).reshape(12)
    np.testing.assert_allclose(data.p, p, atol=1e-5)
    applied = leg_control_command_lcmt.decode(got[APPLIED_COMMAND][-1])
    assert list(applied.tau_ff) == [0.0] * 12 and list(applied.kp_joint) == KP.tolist()
    est = state_estimator_lcmt.decode(got[STATE_ESTIMATOR][-1])
    assert est.p[2] > 0.2 and abs(est.rpy[0]) < 0.1
    imu = microstrain_lcmt.decode(got[IMU][-1])
    assert imu.acc[2] == pytest.approx(9.81, abs=0.5)  # at rest the accelerometer reads +g
    assert not twin.fallen()
    lc.publish(COMMAND, b"garbage")
    server.advance(0.01)
    assert server.stats.bad_commands == 1
    server.close()


def control(code, **fields):
    from lcm_types import eat_twin_control_t

    msg = eat_twin_control_t()
    msg.command = code
    for key, value in fields.items():
        setattr(msg, key, value)
    return msg.encode()


def test_twin_control_messages_reset_pause_step_reshape_push_terrain_shutdown():
    from sim_twin.server import TwinControl

    lc = lcm.LCM("memq://")
    server = TwinServer(Twin(), lc)
    twin = server.twin
    hold(twin)
    server.advance(0.2)
    vx = twin.data.qvel[0]
    lc.publish(TWIN_CONTROL, control(TwinControl.PUSH, push_velocity=[1.0, 0.0, 0.0]))
    server.poll()
    server.advance(0.05)  # a shove is a 50 ms force on the trunk: the robot, held on the ground, gains most of it
    assert twin.data.qvel[0] - vx > 0.6
    lc.publish(TWIN_CONTROL, control(TwinControl.RESET))
    server.poll()
    assert twin.time == 0.0 and not twin.command.enabled
    lc.publish(TWIN_CONTROL, control(TwinControl.PAUSE))
    lc.publish(TWIN_CONTROL, control(TwinControl.STEP, n_steps=40))
    server.poll()
    assert server.paused and twin.physics_steps == 40
    lc.publish(TWIN_CONTROL, control(TwinControl.SET_EMBODIMENT, embodiment=[0.35, 0.2, 0.25]))
    server.poll()
    assert twin.embodiment == Embodiment(0.35, 0.2, 0.25)
    lc.publish(TWIN_CONTROL, control(TwinControl.SET_TERRAIN, terrain=1, step_height=0.1,
                                           step_distance=0.6, friction=0.9))
    server.poll()
    assert twin.terrain.kind == "step" and twin.terrain.step_distance == pytest.approx(0.6)
    lc.publish(TWIN_CONTROL, control(TwinControl.SHUTDOWN))
    server.run(seconds=10.0, pacing="free")  # returns at once on the shutdown message
    assert server.shutdown and twin.time < 1.0
    server.close()


def test_lockstep_waits_for_the_controller_each_period():
    """Lock-step: 20 ms of physics, a status message (the turn), then a wait for a command."""
    from lcm_types import eat_twin_status_t

    lc_twin = lcm.LCM("memq://")
    server = TwinServer(Twin(), lc_twin)
    turns: list[float] = []

    def on_status(channel, data):
        turns.append(eat_twin_status_t.decode(data).sim_time)
        cmd = leg_control_command_lcmt()
        cmd.q_des = robot.DEFAULT_POSE.tolist()
        cmd.kp_joint, cmd.kd_joint = KP.tolist(), KD.tolist()
        lc_twin.publish(COMMAND, cmd.encode())  # the controller's answer

    lc_twin.subscribe(TWIN_STATUS, on_status)
    server.run(seconds=0.2, pacing="lockstep", lockstep_timeout=1.0)
    assert server.stats.commands >= 10 and not server.twin.fallen()
    assert any(abs(t - 0.02 * k) < 1e-9 for t in turns for k in range(1, 10))
    server.close()


def test_invalid_twin_control_is_refused_and_the_server_keeps_running():
    from sim_twin.server import TwinControl

    lc = lcm.LCM("memq://")
    server = TwinServer(Twin(), lc)
    lc.publish(TWIN_CONTROL, control(TwinControl.SET_EMBODIMENT, embodiment=[0.9, 0.2, 0.2]))
    lc.publish(TWIN_CONTROL, b"\x00" * 10)
    server.poll()
    assert server.stats.bad_commands == 2 and "physical range" in server.last_error
    server.advance(0.01)
    server.close()


@pytest.mark.parametrize("chunk_s", [0.02, 0.0015])
def test_every_1khz_imu_sample_is_published_including_the_read_back_mid_tick_one(chunk_s):
    """The server wakes once per 2 ms tick; the 1 ms sample comes from the delayed sensors.

    A reference twin stepped 1 ms at a time and read directly must give the same samples, in order,
    whatever the server's advance() chunking (0.0015 s chunks end mid-tick: no read-back there).
    """
    lc = lcm.LCM("memq://")
    server = TwinServer(Twin(), lc)
    samples: list[np.ndarray] = []
    lc.subscribe(IMU, lambda ch, data: samples.append(np.array(microstrain_lcmt.decode(data).omega)))
    hold(server.twin)
    reference = Twin()
    hold(reference)
    expected = []
    for _ in range(60):  # 60 ms, walking the PD through a settle with motion in the gyro
        expected.append(reference.imu()[7:10].astype(np.float32))
        reference.step(round(robot.IMU_PERIOD / reference.dt))
    for _ in range(round(0.06 / chunk_s)):
        server.advance(chunk_s)
    lc.handle_timeout(0)
    while lc.handle_timeout(0) > 0:
        pass
    assert server._read_back
    assert len(samples) >= 59
    n = min(len(samples), len(expected))
    np.testing.assert_array_equal(np.array(samples[:n], dtype=np.float32), np.array(expected[:n]))
    assert np.abs(np.array(expected)).max() > 1e-3  # the rates moved: the comparison has teeth


def test_bench_twin_reports_the_rates_and_the_pieces():
    """The benchmark's plumbing (not its speed, which is the machine's): fields, counts, a standing twin."""
    from eat_deploy.bench.twin import measure, pieces

    r = measure(seconds=0.5, rounds=2)
    assert r["rtf"] > 0 and r["raw_rtf"] > 0 and r["rtf_min"] <= r["rtf"] and r["rounds"] == 2
    assert 2560 <= r["messages_per_sim_s"] <= 2580 and not r["fallen"]
    p = pieces(seconds=0.2)
    loop = p["loop_us_per_sim_ms"]
    assert set(loop) == {"full", "without_imu", "without_imu_and_state", "raw_mj_step"}
    assert all(v > 0 for v in [*loop.values(), *p["alone_us_per_call"].values()])


def test_the_realtime_pacer_keeps_the_robots_rates_after_each_reset():
    """A reset puts the twin's clock back to 0; the pacer's own clock goes on, so every reset is followed by
    500 state messages a second, not a flat-out catch-up (it ran at 1,600-2,800/s when it paced on the twin's
    clock)."""
    import time

    from lcm_types import eat_twin_control_t
    from sim_twin.server import TwinControl

    lc = lcm.LCM("memq://")
    server = TwinServer(Twin(estimator="cheater"), lc)
    stamps: list[float] = []
    lc.subscribe(STATE_ESTIMATOR, lambda c, d: stamps.append(time.perf_counter()))
    resets: list[float] = []

    def on_tick(srv, elapsed: float) -> None:
        if len(resets) < 5 and elapsed > 0.4 * (len(resets) + 1):
            msg = eat_twin_control_t()
            msg.command = TwinControl.RESET
            srv.apply_control(msg)
            resets.append(time.perf_counter())

    server.run(seconds=2.4, pacing="realtime", on_tick=on_tick)
    server.close()
    assert len(resets) == 5
    t = np.array(stamps)
    for r in resets:
        rate = ((t > r + 0.05) & (t < r + 0.35)).sum() / 0.3
        assert 400 < rate < 600, rate
