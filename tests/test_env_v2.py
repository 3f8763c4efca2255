"""Task v2 of the training env: native PD, actuation latency, transfer randomisation, commands, gait terms."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_twin import kinematics, robot
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.env import (
    REWARD_SCALES_V2,
    EnvConfig,
    LeggedEnv,
    Randomization,
    clearance_reward,
    latency_weights,
    task,
)
from sim_twin.policy_io import COMMAND_SCALE, OBS_DIM, action_to_q_des, block_slice
from sim_twin.randomization import AMPLITUDES, RANGES
from sim_twin.twin import JointCommand, Twin

#: randomisation with nothing drawn but what a test sets
NONE = dataclasses.replace(Randomization.off(), enabled=True, friction=(1.0, 1.0), added_mass=(0.0, 0.0),
                           push_vel=0.0)


def _env(rand: Randomization = NONE, n: int = 1, shapes=PAPER_STOCK, seed: int = 0, **cfg) -> LeggedEnv:
    """Task v2 at the fixed command (0.5, 0, 0), deterministic observations."""
    cfg = {"obs_noise": 0.0, "nthread": 1, **cfg}
    return LeggedEnv(shapes, n, cfg=EnvConfig.v2(**cfg), rand=rand, seed=seed, command=[0.5, 0.0, 0.0])


# --- native PD ---------------------------------------------------------------------------------------
def test_native_pd_is_the_twins_law_bit_for_bit():
    """One rollout call per policy step gives exactly the twin's per-substep NativePD loop at the same dt, with
    a 10 ms latency (two substeps) in both."""
    env = _env(dataclasses.replace(NONE, latency_s=(0.01, 0.01)), seed=5)
    twin = Twin(PAPER_STOCK, dt=env.cfg.dt)
    twin.reset(qpos=env.qpos[0].copy())
    twin.data.qvel[:] = env.qvel[0]
    kp, kd = np.full(12, robot.POLICY_KP), np.full(12, robot.POLICY_KD)
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, kp, kd))  # the env's hand-over target
    twin.latency_s = 0.01
    rng = np.random.default_rng(1)
    for _ in range(25):
        a = rng.normal(0, 0.3, (1, 12))
        env.step(a)
        twin.set_command(JointCommand.spi_debug(action_to_q_des(a[0]), kp, kd))
        twin.step(env.cfg.decimation)
    np.testing.assert_allclose(env.qpos[0], twin.data.qpos, rtol=0, atol=1e-12)
    assert env.qpos[0, 2] > 0.15


def test_native_pd_matches_the_numpy_reference_loop():
    """Native (implicit kd) against joint_torque before every substep (explicit kd), the same actions and the
    same drawn latency, strength and gains.  Tolerance after 25 policy steps (0.5 s): base 3 cm, quaternion
    0.04, joints 0.1 rad (measured: 1.7 cm, 0.02, 0.053 over six seeds; the joints differ most in the
    first step after a reset, 0.05-0.07 rad)."""
    rand = dataclasses.replace(NONE, latency_s=(0.0, 0.02), motor_strength=(0.9, 1.1), kp_scale=(0.8, 1.2),
                               kd_scale=(0.7, 1.3))
    shapes = [PAPER_STOCK, Embodiment(0.4, 0.25, 0.3)]
    native, ref = (_env(rand, 4, shapes, native_pd=nat, seed=2) for nat in (True, False))
    np.testing.assert_array_equal(native.latency_s, ref.latency_s)
    rng = np.random.default_rng(2)
    for _ in range(25):
        a = rng.normal(0, 0.3, (4, 12))
        native.step(a)
        ref.step(a)
    d = native.qpos - ref.qpos
    assert np.abs(d[:, :3]).max() < 0.03 and np.abs(d[:, 3:7]).max() < 0.04 and np.abs(d[:, 7:]).max() < 0.1
    assert native.episode_length.min() == 25 and np.all(native.qpos[:, 2] > 0.15)


def test_batched_native_pd_is_the_law_with_strength_and_soft_stops():
    """NativePD over a batch: each robot's actuator force is strength x joint_torque, soft stops and fast joints
    included."""
    import mujoco
    import mujoco.batch

    from sim_twin.actuation import NativePD, joint_torque
    from sim_twin.model import build_model

    n = 6
    model = build_model(PAPER_STOCK, imu=False)
    batch = mujoco.batch.Batch(model, nsim=n, nthread=1)
    qpos, qvel, ctrl, force = (batch.bind(f) for f in ("qpos", "qvel", "ctrl", "actuator_force"))
    rng = np.random.default_rng(0)
    q = robot.DEFAULT_POSE + rng.normal(0, 0.3, (n, 12))
    q[0, 0], q[1, 4] = 1.6, -5.2  # beyond the abad and hip soft stops
    qd = rng.normal(0, 10, (n, 12))
    qd[2] = 35.0  # above the back-EMF corner speed
    q_des = robot.DEFAULT_POSE + rng.normal(0, 0.4, (n, 12))
    kp, kd = rng.uniform(5, 60, (n, 12)), rng.uniform(0, 2, (n, 12))
    tau_ff, strength = rng.normal(0, 2, (n, 12)), rng.uniform(0.8, 1.2, (n, 12))
    qpos[:, 7:], qvel[:, 6:], qpos[:, 3] = q, qd, 1.0
    pd = NativePD.batched(batch)
    pd.set_command(q_des, 0.0, kp, kd, tau_ff, strength=strength)
    ctrl[:] = pd.refresh(q, qd)
    batch.forward()
    expect = strength * joint_torque(q, qd, q_des, np.zeros((n, 12)), kp, kd, tau_ff)
    np.testing.assert_allclose(force, expect, atol=1e-9)
    assert expect[0, 0] == pytest.approx(strength[0, 0] * (100 * (1.5 - 1.6) - 0.4 * qd[0, 0] + tau_ff[0, 0]))


# --- latency ------------------------------------------------------------------------------------------
def test_latency_weights():
    w = latency_weights(np.array([0.0, 0.007, 0.02, 0.03]), 0.005, 4, 3)
    np.testing.assert_allclose(w.sum(axis=2), 1.0)
    np.testing.assert_allclose(w[0, :, 0], 1.0)  # no latency: the new target from the first substep
    np.testing.assert_allclose(w[1], [[0, 1, 0], [0.6, 0.4, 0], [1, 0, 0], [1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(w[2, :, 1], 1.0)  # 20 ms: the whole step under the previous target
    np.testing.assert_allclose(w[3], [[0, 0, 1], [0, 0, 1], [0, 1, 0], [0, 1, 0]], atol=1e-12)


@pytest.mark.parametrize("native", [True, False])
def test_latency_delays_the_response_by_the_set_amount(native):
    """A knee target step at t = 0: the knee torque moves only after the latency (5 ms substeps, one per step)."""
    def knee_torque(latency):
        env = _env(dataclasses.replace(NONE, latency_s=(latency, latency)), native_pd=native, decimation=1)
        env.qvel[:] = 0.0
        env.qpos[0, 7:] = robot.DEFAULT_POSE
        step = np.zeros((1, 12))
        step[0, 2] = 2.0  # FR knee +0.5 rad
        torque = []
        for _ in range(5):
            env.step(step)
            torque.append(env.torques[0, 2])
        return np.array(torque)

    base, late, half = knee_torque(0.0), knee_torque(0.010), knee_torque(0.0075)
    assert base[0] > 8.0  # 20 N m/rad x 0.5 rad, minus the joint's motion
    assert np.all(np.abs(late[:2]) < 1.0) and late[2] > 8.0  # two substeps late
    np.testing.assert_allclose(late[2:], base[:3], atol=0.5)  # the same response, shifted (the stand sags meanwhile)
    assert 0.3 * base[0] < half[1] < 0.7 * base[0]  # the straddling substep: half the old, half the new target


# --- randomisation ------------------------------------------------------------------------------------
def test_v2_randomisation_is_drawn_within_its_ranges():
    r = Randomization.v2()
    env = LeggedEnv(PAPER_STOCK, 300, cfg=EnvConfig.v2(nthread=1), rand=r, seed=4)

    def within(x, lo, hi, spread=0.8):
        assert x.min() >= lo - 1e-12 and x.max() <= hi + 1e-12 and np.ptp(x) > spread * (hi - lo)

    within(env.latency_s, *r.latency_s)
    within(env.strength, *r.motor_strength)
    knee = np.arange(12) % 3 == 2
    hip_kp = env.kp_env[:, ~knee] / robot.POLICY_KP
    within(hip_kp, *r.kp_scale)
    assert np.all(hip_kp == hip_kp[:, :1])  # one factor per robot
    within(env.kp_env[:, knee][:, 0] / env.kp_env[:, 0] / 1.0, *r.knee_gain)
    within(env.kd_env[:, 0] / robot.POLICY_KD, *r.kd_scale)
    np.testing.assert_allclose(env.kd_env[:, knee] / env.kd_env[:, :1], env.kp_env[:, knee] / env.kp_env[:, :1])
    within(env.joint_offset, -r.joint_offset, r.joint_offset)
    within(env.gyro_bias, -r.gyro_bias, r.gyro_bias)
    within(env.gravity_tilt, -r.gravity_tilt, r.gravity_tilt)
    within(env.friction, *r.friction)
    within(env.added_mass, *r.added_mass)
    for axis, half in enumerate(r.payload_offset):
        within(env.payload_offset[:, axis], -half, half)
    assert env.push_every == round(r.push_interval_s / env.cfg.policy_dt)
    # the payload moves the trunk's centre of mass by m p / (M + m), and its inertia stays positive
    trunk = env.models[0].body("trunk").id
    bare = LeggedEnv(PAPER_STOCK, 1, cfg=EnvConfig.v2(nthread=1), rand=Randomization.off()).models[0]
    m0 = bare.body_mass[trunk]
    for i in range(5):
        m = env.models[i]
        assert m.body_mass[trunk] == pytest.approx(m0 + env.added_mass[i])
        expect = env.added_mass[i] * env.payload_offset[i] / (m0 + env.added_mass[i])
        np.testing.assert_allclose(m.body_ipos[trunk], expect, atol=1e-12)
        assert np.all(m.body_inertia[trunk] > 0)
        np.testing.assert_allclose(env.batch.get_model(i).body_ipos[trunk], m.body_ipos[trunk])


def test_noisy_doubles_every_range():
    r = Randomization.v2()
    n = r.noisy()
    for name in RANGES:
        (lo, hi), (nlo, nhi) = getattr(r, name), getattr(n, name)
        assert nhi - (hi + lo) / 2 == pytest.approx(hi - lo)  # half-width doubled about the centre
        floor = {"latency_s": 0.0, "friction": 0.05}.get(name, -np.inf)
        assert nlo == pytest.approx(max(lo - (hi - lo) / 2, floor))
    for name in AMPLITUDES:
        assert getattr(n, name) == pytest.approx(2 * getattr(r, name))
    assert n.payload_offset == pytest.approx(tuple(2 * a for a in r.payload_offset))
    assert n.latency_s == pytest.approx((0.0, 0.03))
    env = LeggedEnv(PAPER_STOCK, 200, cfg=EnvConfig.v2(nthread=1), rand=n, seed=1)
    assert env.latency_depth == 3 and env.latency_s.max() > 0.025  # a pipeline of two ticks for 30 ms
    assert np.abs(env.joint_offset).max() > 0.05


def test_joint_offsets_and_imu_errors_reach_the_observation_only():
    r = dataclasses.replace(NONE, joint_offset=0.03, gyro_bias=0.02, gravity_tilt=0.035)
    env = _env(r, 4)
    s = env.base_state()
    obs = env.observe(s)

    def block(name):
        return obs[:, block_slice(env.cfg.obs_layout, name)]

    np.testing.assert_allclose(block("joint_pos"), (s["q"] + env.joint_offset - robot.DEFAULT_POSE), atol=1e-6)
    np.testing.assert_allclose(block("base_ang_vel"), (s["omega_body"] + env.gyro_bias) * 0.25, atol=1e-6)
    tilt = np.degrees(np.arccos(np.clip(np.sum(block("projected_gravity") * s["gravity"], axis=1), -1, 1)))
    np.testing.assert_allclose(tilt, np.degrees(np.linalg.norm(env.gravity_tilt, axis=1)), atol=1e-3)
    assert np.abs(env.joint_offset).max() > 0.01
    # the rewards see the true state
    assert env.sensed(s) is not s and env.base_state()["q"] == pytest.approx(s["q"])


# --- commands -----------------------------------------------------------------------------------------
def test_commands_are_sampled_in_their_ranges_with_the_zero_share():
    cfg = EnvConfig.v2(nthread=1, command_resample_s=0.04)
    env = LeggedEnv(PAPER_STOCK, 4, cfg=cfg, rand=Randomization.off(), seed=0)
    cmd = env.sample_commands(20000)
    zero = np.all(cmd == 0.0, axis=1)
    assert abs(zero.mean() - cfg.zero_command_share) < 0.015
    for axis, (lo, hi) in enumerate(cfg.command_ranges):
        x = cmd[~zero, axis]
        assert x.min() >= lo and x.max() <= hi and x.min() < lo + 0.02 and x.max() > hi - 0.02
    # the observation carries the command block with policy_io's scales; resampled every command_resample_s
    obs = env.observe()
    assert obs.shape == (4, OBS_DIM) and cfg.obs_layout == "v2"  # layout v2: no linear velocity, the command last
    np.testing.assert_allclose(obs[:, -3:], env.command * COMMAND_SCALE, rtol=1e-6)
    before = env.command.copy()
    env.step(np.zeros((4, 12)))
    assert np.array_equal(env.command, before)
    env.step(np.zeros((4, 12)))
    assert not np.array_equal(env.command, before)
    # a fixed command (evaluation) is never resampled
    fixed = LeggedEnv(PAPER_STOCK, 2, cfg=cfg, rand=Randomization.off(), command=[0.5, 0.0, 0.0])
    for _ in range(3):
        fixed.step(np.zeros((2, 12)))
    np.testing.assert_array_equal(fixed.command, [[0.5, 0.0, 0.0]] * 2)
    cfg_v2, rand_v2 = task("v2")
    assert cfg_v2.sample_commands and cfg_v2.native_pd and rand_v2 == Randomization.v2()


# --- rewards ------------------------------------------------------------------------------------------
def test_tracking_reward_is_maximal_at_the_commanded_velocity():
    env = _env()
    env.command[:] = [0.6, -0.2, 0.5]
    s = env.base_state()
    lin, ang = [], []
    grid = np.linspace(-1.0, 1.0, 41)
    for x in grid:
        s["v_body"] = np.array([[x, -0.2, 0.0]])
        s["omega_body"] = np.array([[0.0, 0.0, x]])
        t = env.reward_terms(s)
        lin.append(t["tracking_lin_vel"][0])
        ang.append(t["tracking_ang_vel"][0])
    assert grid[np.argmax(lin)] == pytest.approx(0.6) and max(lin) == pytest.approx(1.0)
    assert grid[np.argmax(ang)] == pytest.approx(0.5) and max(ang) == pytest.approx(1.0)
    assert lin[np.searchsorted(grid, 0.1)] == pytest.approx(math.exp(-0.25 / 0.25), rel=1e-6)  # sigma 0.25


def test_clearance_reward_peaks_at_the_apex_target_and_scales_with_the_tibia():
    apex = np.linspace(0.0, 0.15, 301)
    for tibia in (0.2, 0.3):
        target = 0.35 * tibia
        r = clearance_reward(apex, np.full_like(apex, target), 0.5)
        assert apex[np.argmax(r)] == pytest.approx(target) and r.max() == pytest.approx(1.0)
    # in the env: per foot, target = clearance_ratio (0.35) x its tibia; the swing's highest point pays at touchdown
    env = _env(shapes=Embodiment(0.3, 0.2, 0.3))
    assert env.cfg.clearance_ratio == 0.35
    np.testing.assert_allclose(env.clearance_target[0], [0.07, 0.07, 0.105, 0.105])
    s = env.base_state()
    heights = [0.02, 0.105, 0.04, 0.0]  # the HR foot's swing, then its touchdown
    for h in heights:
        env.contacts = np.array([[True, True, h == 0.0, True]])
        s["feet"][0, 2, 2] = robot.FOOT_RADIUS + h
        t = env.reward_terms(s)
    assert t["feet_clearance"][0] == pytest.approx(1.0)  # apex 10.5 cm = 0.35 x 0.3 m
    env.command[:] = 0.0
    env.feet_air_time[0, 2], env.swing_apex[0, 2], env.last_contacts[0, 2] = 0.1, 0.105, False
    assert env.reward_terms(s)["feet_clearance"][0] == 0.0  # no gait reward under the zero command


def test_foot_slip_is_zero_for_a_planted_foot():
    """The base moves at 0.4 m/s and yaws; the FR leg's joints move so that its foot stays put: no slip there,
    while the other feet in contact, legs locked, slide with the base."""
    env = _env()
    env.qvel[0, :] = 0.0
    env.qvel[0, :3] = [0.4, 0.1, 0.0]
    env.qvel[0, 5] = 0.3
    s = env.base_state()
    v = env.foot_velocities(s)
    leg_rel = -(np.linalg.inv(s["rot"][0]) @ v[0, 0])  # the leg must cancel the base's motion at the foot
    jac = kinematics.foot_jacobian(s["q"][0], env._shanks[0])[0]
    env.qvel[0, 6:9] = np.linalg.solve(jac, leg_rel)
    s = env.base_state()
    v = env.foot_velocities(s)
    np.testing.assert_allclose(v[0, 0], 0.0, atol=1e-12)
    env.contacts = np.array([[True, False, False, False]])
    assert env.reward_terms(s)["feet_slip"][0] == pytest.approx(0.0, abs=1e-20)
    env.contacts = np.array([[True, True, False, False]])
    assert env.reward_terms(s)["feet_slip"][0] == pytest.approx(np.sum(v[0, 1, :2] ** 2)) and v[0, 1, 0] > 0.3


def test_trot_and_stand_still_terms():
    env = _env()
    s = env.base_state()
    patterns = {(1, 0, 0, 1): 1.0, (1, 1, 1, 1): 2 / 3, (1, 0, 1, 0): 1 / 3, (1, 1, 0, 0): 0.0}
    for c, expect in patterns.items():
        env.contacts = np.array([c], dtype=bool)
        assert env.reward_terms(s)["trot"][0] == pytest.approx(expect), c
    s["qd"] = np.full((1, 12), 2.0)
    s["v_body"] = np.array([[0.3, 0.4, 0.0]])
    t = env.reward_terms(s)
    assert t["stand_still"][0] == 0.0 and t["stand_drift"][0] == 0.0  # walking: no stand terms
    env.command[:] = 0.0
    t = env.reward_terms(s)
    assert t["stand_still"][0] == pytest.approx(48.0) and t["stand_drift"][0] == pytest.approx(0.5)
    assert t["trot"][0] == 0.0
    assert {"feet_clearance", "feet_slip", "trot", "stand_still", "stand_drift"} <= set(env.scales)
    assert set(REWARD_SCALES_V2) == set(env.cfg.reward_scales)


# --- the env as a whole -------------------------------------------------------------------------------
def test_v2_env_steps_mixed_shapes_and_keeps_its_models():
    import mujoco.batch

    shapes = [PAPER_STOCK, Embodiment(0.2, 0.3, 0.25), Embodiment(0.4, 0.2, 0.3)]
    env = LeggedEnv(shapes, 6, cfg=EnvConfig.v2(nthread=2), rand=Randomization.v2(), seed=0)
    for _ in range(10):
        obs, rew, *_ = env.step(env.random_actions(0.3))
    assert obs.shape == (6, OBS_DIM) and np.all(np.isfinite(obs)) and np.all(rew >= 0)
    programmed = {"actuator_biasprm", "actuator_forcerange"}  # NativePD's, per tick
    for i, model in enumerate(env.models):
        seen = env.batch.get_model(i)
        for name in mujoco.batch.MODEL_FIELDS:
            if "." not in name and name not in programmed:
                np.testing.assert_array_equal(getattr(seen, name), getattr(model, name), err_msg=f"env {i} {name}")
    bias = env.batch.expanded("actuator_biasprm")
    np.testing.assert_allclose(-bias[:, :, 1], env.kp_env * env.strength)


def test_a_v1_policy_still_runs_in_the_v2_env():
    from eat_deploy.control.batched_step import ClampedEnv
    from eat_deploy.control.policy_step import ObsSpec

    env = ClampedEnv([PAPER_STOCK], ObsSpec(), cfg=EnvConfig.v2(nthread=1), rand=Randomization.v2())
    obs, *_ = env.step(np.zeros((1, 12)))
    assert obs.shape == (1, OBS_DIM) and env.obs_dim == OBS_DIM
