"""The robot's state estimator (sim_twin.estimator): the source's filter, its behaviour, the twin and the env."""

from __future__ import annotations

from dataclasses import replace

import lcm
import numpy as np
import pytest

from lcm_types import eat_twin_control_t, state_estimator_lcmt
from lcm_types.channels import STATE_ESTIMATOR
from sim_twin import kinematics, lcm_io, robot
from sim_twin.embodiment import STOCK, Embodiment
from sim_twin.env import EnvConfig, LeggedEnv, Randomization
from sim_twin.estimator import PositionVelocityKF, StateEstimator, contact_trust, quat_mul, quat_to_rot
from sim_twin.server import TwinControl, TwinServer
from sim_twin.twin import JointCommand, SensorNoise, Twin

HIPS = STOCK.hip_positions()
FEET = HIPS + kinematics.foot_position(robot.DEFAULT_POSE, STOCK.shanks)  # default-pose feet, body frame
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
AT_REST = np.array([0.0, 0.0, 9.81])  # the accelerometer of a still body: +g


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- a literal transcription of LinearKFPositionVelocityEstimator::run (18 states, 28 rows) -------------
def literal_filter(dt: float) -> dict:
    a = np.eye(18)
    a[0:3, 3:6] = dt * np.eye(3)
    c = np.zeros((28, 18))
    for i in range(4):
        c[3 * i:3 * i + 3, 0:3] = np.eye(3)
        c[12 + 3 * i:15 + 3 * i, 3:6] = np.eye(3)
    c[0:12, 6:18] = -np.eye(12)
    c[24, 8] = c[25, 11] = c[26, 14] = c[27, 17] = 1.0
    q0 = np.diag([dt / 20] * 3 + [dt * 9.8 / 20] * 3 + [dt] * 12)
    return {"A": a, "C": c, "Q0": q0, "P": 100 * np.eye(18), "x": np.zeros(18), "dt": dt}


def literal_run(f: dict, a_world, p_f, dp_f, phase) -> None:
    q = f["Q0"].copy()
    q[0:3, 0:3] *= 0.02
    q[3:6, 3:6] *= 0.02
    q[6:18, 6:18] *= 0.002
    r = np.diag([0.001] * 12 + [0.1] * 12 + [0.001] * 4)
    x = f["x"]
    p0, v0 = x[0:3].copy(), x[3:6].copy()
    y = np.zeros(28)
    for i in range(4):
        ph = min(phase[i], 1.0)
        trust = ph / 0.2 if ph < 0.2 else (1 - ph) / 0.2 if ph > 0.8 else 1.0
        k = 1 + (1 - trust) * 100
        q[6 + 3 * i:9 + 3 * i, 6 + 3 * i:9 + 3 * i] *= k
        r[12 + 3 * i:15 + 3 * i, 12 + 3 * i:15 + 3 * i] *= k
        r[24 + i, 24 + i] *= k
        y[3 * i:3 * i + 3] = -p_f[i]
        y[12 + 3 * i:15 + 3 * i] = (1 - trust) * v0 + trust * (-dp_f[i])
        y[24 + i] = (1 - trust) * (p0[2] + p_f[i][2])
    a, c = f["A"], f["C"]
    x = a @ x
    x[3:6] += f["dt"] * a_world
    pm = a @ f["P"] @ a.T + q
    s = c @ pm @ c.T + r
    x = x + pm @ c.T @ np.linalg.solve(s, y - c @ x)
    p = (np.eye(18) - pm @ c.T @ np.linalg.solve(s, c)) @ pm
    p = (p + p.T) / 2
    if np.linalg.det(p[0:2, 0:2]) > 1e-6:
        p[0:2, 2:18] = 0
        p[2:18, 0:2] = 0
        p[0:2, 0:2] /= 10
    f["x"], f["P"] = x, p


@pytest.mark.parametrize("phase", [[0.5] * 4, [0.5, 0.1, 0.95, 0.3]])
def test_the_filter_is_the_source_filter_for_every_robot_whatever_its_age(phase):
    rng = np.random.default_rng(1)
    kf = PositionVelocityKF(3, trust=contact_trust(np.array(phase)))
    ref = [literal_filter(0.002) for _ in range(3)]
    for k in range(700):
        if k in (200, 450):  # robots 1 and 2 restart: the shared covariance serves three ages
            i = 1 if k == 200 else 2
            kf.reset(np.array([i]))
            ref[i] = literal_filter(0.002)
        a, p_f, dp_f = rng.normal(0, 1, (3, 3)), rng.normal(0, 0.2, (3, 4, 3)), rng.normal(0, 0.5, (3, 4, 3))
        kf.update(a, p_f, dp_f)
        for b in range(3):
            literal_run(ref[b], a[b], p_f[b], dp_f[b], phase)
    cov = kf.P
    for b in range(3):
        ours = np.concatenate([kf.x[b, :, 0], kf.x[b, :, 1], kf.x[b, :, 2:].T.reshape(12)])
        np.testing.assert_allclose(ours, ref[b]["x"], rtol=1e-7, atol=1e-9)
        diag = np.concatenate([cov[b, :, 0, 0], cov[b, :, 1, 1], np.diagonal(cov[b, :, 2:, 2:], axis1=1, axis2=2).T
                               .reshape(12)])
        np.testing.assert_allclose(diag, np.diag(ref[b]["P"]), rtol=1e-9)


def test_a_standing_robot_settles_at_zero_velocity_at_its_height_above_the_feet():
    rng = np.random.default_rng(0)
    roll = 0.05
    quat = np.array([np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0])
    rot = quat_to_rot(quat[None])[0]
    est = StateEstimator(HIPS, STOCK.shanks)
    est.update(quat, np.zeros(3), rot.T @ AT_REST, robot.DEFAULT_POSE, np.zeros(12))
    est.kf.x[:, :, 1] = [0.6, -0.4, 0.3]  # as if just stopped
    for _ in range(1000):  # 2 s, with the twin's sensor noise on the IMU
        e = est.update(quat + rng.normal(0, 0.003, 4), rng.normal(0, 0.005, 3),
                       rot.T @ AT_REST + rng.normal(0, 0.005, 3), robot.DEFAULT_POSE, np.zeros(12))
    assert np.all(np.abs(e.v_body) < 0.01)
    # trusted feet are on the ground (z = 0): the height is the feet's depth below the body
    assert e.position[0, 2] == pytest.approx(-np.mean((FEET @ rot.T)[:, 2]), abs=2e-3)
    assert e.rpy[0, 0] == pytest.approx(roll, abs=0.01) and abs(e.rpy[0, 2]) < 0.01


def test_a_body_moving_over_feet_fixed_in_the_world_is_tracked_in_the_start_yaw_frame():
    yaw, v = 0.3, np.array([0.4, 0.1, 0.0])
    rot = rot_z(yaw)
    feet_world = FEET @ rot.T
    est = StateEstimator(HIPS, STOCK.shanks)
    for k in range(500):  # 1 s; no acceleration, the feet stand still in the world
        body = v * k * 0.002
        p = (feet_world - body) @ rot - HIPS  # leg_control_data p: foot in the hip frame
        e = est.update_legs(yaw_quat(yaw), np.zeros(3), AT_REST, p, np.tile(-rot.T @ v, (4, 1)))
    np.testing.assert_allclose(e.v_body[0], rot.T @ v, atol=1e-4)
    np.testing.assert_allclose(e.v_world[0], rot.T @ v, atol=1e-4)  # the start yaw is zeroed: world = start frame
    assert e.rpy[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_feet_off_the_ground_but_trusted_pull_the_estimate_to_their_own_motion():
    """Contact phase 0.5 (the SPI controller's) trusts every foot: a robot carried through the air at
    0.5 m/s with its legs still is believed to stand still.  In a swing phase (trust 0) only the foot
    position rows, which the source never down-weights, still pull: the IMU's integration mostly stands."""
    v = np.array([0.5, 0.0, 0.0])
    out = {}
    for phase in (0.5, 0.0):
        est = StateEstimator(HIPS, STOCK.shanks, contact_phase=phase)
        est.update(LEVEL, np.zeros(3), AT_REST, robot.DEFAULT_POSE, np.zeros(12))
        est.kf.x[:, 0, 1] = v[0]  # the estimate starts right
        for _ in range(500):
            e = est.update(LEVEL, np.zeros(3), AT_REST, robot.DEFAULT_POSE, np.zeros(12))
        out[phase] = e.v_body[0, 0]
    assert abs(out[0.5]) < 0.02
    assert out[0.0] > 0.6 * v[0]
    # two feet on the ground, two swinging forward at 1 m/s against the body: trusted, the swing feet bias it
    est = StateEstimator(HIPS, STOCK.shanks)
    for k in range(1000):
        p = FEET - HIPS - v * k * 0.002
        p[[0, 3]] = FEET[[0, 3]] - HIPS[[0, 3]] + (1.0 - v) * (k % 100) * 0.002  # FR, HL swing
        vel = np.tile(-v, (4, 1))
        vel[[0, 3]] = 1.0 - v
        e = est.update_legs(LEVEL, np.zeros(3), AT_REST, p, vel)
    assert e.v_body[0, 0] < 0.5 * v[0]


def test_batch_and_single_robots_give_the_same_estimates():
    rng = np.random.default_rng(3)
    shapes = [STOCK, Embodiment(0.3, 0.2, 0.25), Embodiment(0.28, 0.18, 0.19)]
    batch = StateEstimator(np.stack([e.hip_positions() for e in shapes]), np.stack([e.shanks for e in shapes]))
    single = [StateEstimator(e.hip_positions(), e.shanks) for e in shapes]
    for k in range(300):
        if k == 120:
            batch.reset(np.array([1]))
            single[1].reset()
        quat = rng.normal([1, 0, 0, 0], 0.05, (3, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        gyro, acc = rng.normal(0, 0.3, (3, 3)), rng.normal(AT_REST, 1.0, (3, 3))
        q, qd = rng.normal(robot.DEFAULT_POSE, 0.1, (3, 12)), rng.normal(0, 2.0, (3, 12))
        eb = batch.update(quat, gyro, acc, q, qd)
        for i, s in enumerate(single):
            es = s.update(quat[i], gyro[i], acc[i], q[i], qd[i])
            for name in ("position", "v_world", "v_body", "rpy", "omega_body", "omega_world", "quat"):
                np.testing.assert_allclose(getattr(eb, name)[i], getattr(es, name)[0], rtol=0, atol=1e-12)


def test_a_slower_filter_keeps_the_robots_bandwidth():
    """The training env updates every 5 ms: with the measurement noise scaled by 2 ms / dt its response
    to a velocity step the IMU does not see matches the 500 Hz filter; unscaled it is visibly slower."""
    def step_response(dt, controller_dt=0.002):
        kf = PositionVelocityKF(1, dt, controller_dt=controller_dt)
        pos, out = np.zeros(3), {}
        for k in range(round(1.2 / dt)):
            t = (k + 1) * dt
            vel = np.array([0.4, 0.0, 0.0]) if t > 1.0 else np.zeros(3)
            pos = pos + vel * dt
            kf.update(np.zeros((1, 3)), (FEET - pos)[None], np.tile(-vel, (1, 4, 1)))
            out[round(t, 3)] = kf.velocity[0, 0] / 0.4
        return np.array([out[t] for t in (1.02, 1.05, 1.1, 1.2)])

    robot_rate, training, unscaled = step_response(0.002), step_response(0.005), step_response(0.005, 0.005)
    assert 0.2 < robot_rate[0] < 0.95  # a real lag, not a jump
    np.testing.assert_allclose(training, robot_rate, atol=0.01)
    assert np.max(robot_rate - unscaled) > 0.1


def test_orientation_zeroes_the_first_yaw_and_keeps_roll_and_pitch():
    est = StateEstimator(HIPS, STOCK.shanks)
    tilt = np.array([np.cos(0.05), np.sin(0.05), 0.0, 0.0])  # roll 0.1
    first = quat_mul(yaw_quat(1.2)[None], tilt[None])[0]  # yaw 1.2, then roll 0.1
    e = est.update(first, np.array([0.0, 0.0, 0.5]), AT_REST, robot.DEFAULT_POSE, np.zeros(12))
    assert e.rpy[0, 2] == pytest.approx(0.0, abs=1e-12) and e.rpy[0, 0] == pytest.approx(0.1, abs=1e-9)
    np.testing.assert_allclose(e.omega_world[0], quat_to_rot(e.quat)[0] @ [0.0, 0.0, 0.5], atol=1e-12)
    turned = est.update(yaw_quat(1.2 + 0.3), np.zeros(3), AT_REST, robot.DEFAULT_POSE, np.zeros(12))
    assert turned.rpy[0, 2] == pytest.approx(0.3, abs=1e-9)  # later yaw is relative to the first reading
    est.reset()
    again = est.update(yaw_quat(-2.0), np.zeros(3), AT_REST, robot.DEFAULT_POSE, np.zeros(12))
    assert again.rpy[0, 2] == pytest.approx(0.0, abs=1e-12)


# --- the twin -------------------------------------------------------------------------------------------
KP, KD = np.full(12, robot.POLICY_KP), np.full(12, robot.POLICY_KD)


def serve(estimator: str, noise: SensorNoise | None = None):
    lc = lcm.LCM("memq://")
    twin = Twin(noise=noise)
    server = TwinServer(twin, lc, estimator=estimator)
    got: list = []
    lc.subscribe(STATE_ESTIMATOR, lambda ch, data: got.append(state_estimator_lcmt.decode(data)))
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, KP, KD))
    return lc, twin, server, got


def test_the_twin_publishes_the_robots_estimate_on_state_estimator():
    lc, twin, server, got = serve("robot", SensorNoise())
    assert twin.estimator == "robot"
    server.advance(1.0)
    server.publish_state()  # this instant's, to compare with the twin's state
    lcm_io.drain(lc)
    assert 495 <= len(got) <= 505
    msg, s = got[-1], twin.state()
    np.testing.assert_allclose(msg.vBody, s.v_body, atol=1e-6)
    np.testing.assert_allclose(msg.p, s.position, atol=1e-6)
    # the estimate is the robot's: the feet are on the ground, so the height is the feet's centres' depth
    assert msg.p[2] == pytest.approx(twin.base_position[2] - robot.FOOT_RADIUS, abs=0.005)
    assert np.all(np.abs(msg.vBody) < 0.02)
    # a shove (a 50 ms force): ground truth follows it, and so does the robot's estimate, whose accelerometer feels
    # the force
    truth = {}
    for kind in ("cheater", "robot"):
        lc, twin, server, got = serve(kind)
        server.advance(1.0)
        push = eat_twin_control_t()
        push.command, push.push_velocity = TwinControl.PUSH, [0.5, 0.0, 0.0]
        server.apply_control(push)
        server.advance(0.06)
        lcm_io.drain(lc)
        truth[kind] = (got[-1].vWorld[0], twin.data.qvel[0])
        server.advance(0.5)
        lcm_io.drain(lc)
        truth[kind] += (got[-1].vWorld[0], twin.data.qvel[0])
    est, true, est_later, true_later = truth["cheater"]
    assert est == pytest.approx(true, abs=0.01) and est_later == pytest.approx(true_later, abs=0.01)
    est, true, est_later, true_later = truth["robot"]
    assert true > 0.3 and est == pytest.approx(true, abs=0.05) and est_later == pytest.approx(true_later, abs=0.05)


def test_an_unknown_estimator_is_refused_and_cheater_mode_stays_ground_truth():
    with pytest.raises(ValueError, match="estimator"):
        Twin(estimator="kalman")
    twin = Twin(estimator="cheater")
    twin.data.qvel[:3] = [0.3, 0.0, 0.0]
    np.testing.assert_allclose(twin.state().v_body, [0.3, 0.0, 0.0], atol=1e-12)
    assert twin.with_params(latency_s=0.01).estimator == "cheater"
    twin.set_estimator("robot")
    assert twin.with_params().estimator == "robot"


# --- the training env -----------------------------------------------------------------------------------
def test_the_env_observes_the_estimated_velocity_when_asked():
    cfg = replace(EnvConfig(), estimator="robot", obs_noise=0.0, nthread=1)
    env = LeggedEnv(STOCK, num_envs=4, cfg=cfg, rand=Randomization.off(), seed=0)
    err = []
    for _ in range(40):
        obs, *_ = env.step(np.zeros((4, 12)))
        est = env.estimator.v_body
        np.testing.assert_allclose(obs[:, 0:3], 2.0 * est, rtol=1e-6, atol=1e-6)  # the observation's scale 2
        err.append(est - env.base_state()["v_body"])
    err = np.array(err[10:])  # after the reset transient
    assert np.sqrt(np.mean(err**2)) < 0.1  # standing up from the reset pose: the feet hold
    assert np.any(np.abs(err) > 1e-4)  # but it is not ground truth
    cheater = LeggedEnv(STOCK, num_envs=4, cfg=replace(cfg, estimator="cheater"), rand=Randomization.off(), seed=0)
    obs, *_ = cheater.step(np.zeros((4, 12)))
    assert cheater.estimator is None
    np.testing.assert_allclose(obs[:, 0:3], 2.0 * cheater.base_state()["v_body"], rtol=1e-6, atol=1e-6)
