"""The training environment: determinism, reward terms by hand, termination, randomisation, twin parity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_twin import robot
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.env import EnvConfig, LeggedEnv, Randomization, base_height_target
from sim_twin.policy_io import OBS_DIM, action_to_q_des
from sim_twin.twin import JointCommand, Twin

CLEAN = EnvConfig(obs_noise=0.0, nthread=1)


def test_same_seed_same_episode():
    envs = [LeggedEnv(PAPER_STOCK, 8, cfg=EnvConfig(nthread=1), seed=7) for _ in range(2)]
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.normal(0, 0.5, (8, 12))
        outs = [env.step(a) for env in envs]
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        np.testing.assert_array_equal(outs[0][1], outs[1][1])
    other = LeggedEnv(PAPER_STOCK, 8, cfg=EnvConfig(nthread=1), seed=8)
    assert not np.array_equal(other.qpos, LeggedEnv(PAPER_STOCK, 8, cfg=EnvConfig(nthread=1), seed=7).qpos)
    assert outs[0][0].shape == (8, OBS_DIM) and outs[0][0].dtype == np.float32


def _one_env() -> LeggedEnv:
    return LeggedEnv(PAPER_STOCK, 1, cfg=CLEAN, rand=Randomization.off(), seed=0)


def test_reward_terms_by_hand():
    env = _one_env()
    roll = 0.2
    env.qpos[0, :3] = [0.0, 0.0, 0.25]
    env.qpos[0, 3:7] = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
    q = robot.DEFAULT_POSE.copy()
    q[0] = 1.58  # FR abad beyond 0.9 * 1.6
    env.qpos[0, 7:] = q
    # body-frame velocity (0.3, 0.1, 0.2): world = R v_body
    c, s = math.cos(roll), math.sin(roll)
    vb = np.array([0.3, 0.1, 0.2])
    env.qvel[0, :3] = [vb[0], c * vb[1] - s * vb[2], s * vb[1] + c * vb[2]]
    env.qvel[0, 3:6] = [0.1, -0.2, 0.4]
    env.qvel[0, 6:] = 0.5
    env.last_qd[:] = 0.3
    env.torques = np.full((1, 12), 2.0)
    env.actions = np.full((1, 12), 0.4)
    env.last_actions = np.full((1, 12), 0.1)
    env.feet_air_time[:] = [0.7, 0.3, 0.0, 0.0]
    env.last_contacts[:] = False
    env.contacts = np.array([[True, False, False, True]])
    st = env.base_state()
    np.testing.assert_allclose(st["v_body"][0], vb, atol=1e-12)
    terms = env.reward_terms(st)
    dt = 0.02
    expect = {
        "tracking_lin_vel": math.exp(-(0.2**2 + 0.1**2) / 0.1),
        "tracking_ang_vel": math.exp(-(0.4**2) / 0.1),
        "lin_vel_z": 0.04,
        "ang_vel_xy": 0.01 + 0.04,
        "orientation": math.sin(roll) ** 2,
        "torques": 12 * 4.0,
        "dof_acc": 12 * (0.2 / dt) ** 2,
        "action_rate": 12 * 0.09,
        "base_height": (0.25 - base_height_target(PAPER_STOCK)) ** 2,
        "dof_pos_limits": 1.58 - 0.9 * 1.6,
        # foot 0 lands after 0.7 + 0.02 s in the air; foot 3 had no air time; 1 and 2 still airborne
        "feet_air_time": 0.7 + dt - 0.5,
        "heading": 0.0,  # a pure roll keeps the start heading
    }
    for k, v in expect.items():
        assert terms[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    # air time: landed feet reset, airborne feet accumulate
    np.testing.assert_allclose(env.feet_air_time[0], [0.0, 0.3 + dt, dt, 0.0])
    # scaled, summed and clipped at >= 0 (only_positive_rewards)
    total = sum(expect[k] * env.cfg.reward_scales[k] * dt for k in expect)
    assert total < 0
    env.feet_air_time[:] = [0.7, 0.3, 0.0, 0.0]
    env.last_contacts[:] = False
    rew, _ = env.compute_reward(st)
    assert rew[0] == 0.0
    env2 = LeggedEnv(PAPER_STOCK, 1, cfg=EnvConfig(obs_noise=0.0, nthread=1, only_positive_rewards=False),
                     rand=Randomization.off())
    for name in ("actions", "last_actions", "last_qd", "torques", "contacts"):
        setattr(env2, name, getattr(env, name).copy())
    env2.feet_air_time[:] = [0.7, 0.3, 0.0, 0.0]
    rew2, _ = env2.compute_reward(st)
    assert rew2[0] == pytest.approx(total, rel=1e-9)


def test_heading_term():
    env = _one_env()
    yaw = 0.3
    env.qpos[0, 3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    assert env.reward_terms(env.base_state())["heading"] == pytest.approx(yaw**2)
    env.qpos[0, 3:7] = [math.cos(-3.0 / 2), 0.0, 0.0, math.sin(-3.0 / 2)]
    assert env.reward_terms(env.base_state())["heading"] == pytest.approx(9.0)


def test_feet_slip_term():
    """Squared horizontal speed of the feet in contact (off in task v1, scale 0): a sliding foot counts, a
    foot in the air does not."""
    env = _one_env()
    env.step(np.zeros((1, 12)))
    env.qvel[0, :] = 0.0
    env.qvel[0, 0] = 0.5  # the base slides forward at 0.5 m/s with the legs locked
    st = env.base_state()
    env.contacts = np.array([[True, False, True, True]])
    assert env.reward_terms(st)["feet_slip"] == pytest.approx(3 * 0.25)
    assert "feet_slip" not in env.scales


def test_base_height_target_follows_the_legs():
    assert base_height_target(PAPER_STOCK) == pytest.approx(0.29)
    tall = Embodiment(0.3, 0.3, 0.3)
    assert base_height_target(tall) > base_height_target(PAPER_STOCK) + 0.05


def test_termination_on_trunk_contact_tilt_and_timeout():
    env = _one_env()
    env.step(np.zeros((1, 12)))
    # trunk lying on the ground
    env.qpos[0, 2] = 0.03
    _, _, term, to, info = env.step(np.zeros((1, 12)))
    assert term[0] and not to[0] and list(info["done_ids"]) == [0]
    assert env.episode_length[0] == 0 and env.qpos[0, 2] > 0.2  # reset in place
    # tilted 70 deg high above the ground: the tilt limit (60 deg) terminates
    for angle, expect in ((math.radians(70), True), (math.radians(40), False)):
        env = _one_env()
        env.qpos[0, 2] = 0.6
        env.qpos[0, 3:7] = [math.cos(angle / 2), math.sin(angle / 2), 0, 0]
        _, _, term, _, _ = env.step(np.zeros((1, 12)))
        assert bool(term[0]) is expect
    # time-out: flagged separately from termination (bootstrapped in PPO)
    env = _one_env()
    env.episode_length[:] = env.max_episode_length - 1
    _, _, term, to, _ = env.step(np.zeros((1, 12)))
    assert to[0] and not term[0]
    assert env.max_episode_length == 1000


def test_randomisation_ranges():
    n = 400
    r = Randomization()
    env = LeggedEnv(PAPER_STOCK, n, cfg=EnvConfig(nthread=1), rand=r, seed=3)
    assert env.friction.min() >= 0.5 and env.friction.max() <= 1.25 and np.ptp(env.friction) > 0.6
    base_mass = LeggedEnv(PAPER_STOCK, 1, cfg=CLEAN, rand=Randomization.off()).models[0].body("trunk").mass[0]
    masses = np.array([m.body("trunk").mass[0] for m in env.models])
    assert np.all(np.abs(masses - base_mass - env.added_mass) < 1e-12)
    assert env.added_mass.min() >= -1.0 and env.added_mass.max() <= 1.0
    floor = env.models[0].geom("floor").id
    np.testing.assert_allclose([m.geom_friction[floor, 0] for m in env.models], env.friction)
    ratio = env.qpos[:, 7:] / robot.DEFAULT_POSE
    assert ratio.min() >= 0.5 and ratio.max() <= 1.5 and ratio.min() < 0.55 and ratio.max() > 1.45
    v = env.qvel[:, :6]
    assert np.abs(v).max() <= 0.5 and np.abs(v).max() > 0.45
    assert np.all(env.qvel[:, 6:] == 0)
    noisy = r.noisy()
    assert noisy.friction == pytest.approx((0.125, 1.625))
    assert noisy.added_mass == pytest.approx((-2.0, 2.0)) and noisy.push_vel == 2 * r.push_vel
    # pushes: base xy velocity set inside +-push_vel every push_interval
    env = LeggedEnv(PAPER_STOCK, 4, cfg=EnvConfig(nthread=1), rand=Randomization(push_interval_s=0.04, push_vel=0.7))
    assert env.push_every == 2


def test_mixed_shapes_in_one_batch():
    shapes = [PAPER_STOCK, Embodiment(0.2, 0.3, 0.25), Embodiment(0.4, 0.2, 0.3)]
    env = LeggedEnv(shapes, 6, cfg=EnvConfig(nthread=2), seed=0)
    assert [e for e in env.embodiments] == shapes * 2
    feet = env.models[1].geom("FR_foot").id
    assert env.models[1].geom_pos[feet][2] == pytest.approx(-0.3)
    for _ in range(5):
        obs, *_ = env.step(env.random_actions(0.3))
    assert np.all(np.isfinite(obs))


def test_each_env_simulates_its_own_model():
    """The batch shares one model with per-env fields expanded: every field must equal the env's model."""
    import mujoco.batch

    e2 = Embodiment(0.4, 0.3, 0.15)
    env = LeggedEnv([PAPER_STOCK, e2, PAPER_STOCK], seed=2)
    for i, model in enumerate(env.models):
        seen = env.batch.get_model(i)
        for name in mujoco.batch.MODEL_FIELDS:
            if "." not in name:
                np.testing.assert_array_equal(getattr(seen, name), getattr(model, name), err_msg=f"env {i} {name}")
    assert env.friction[0] != env.friction[2]  # randomised per env, not per shape


def test_env_matches_the_twin():
    """Same model builder, same PD law, same commands: the same motion within a stated tolerance.

    The env evaluates :func:`joint_torque` in NumPy before every substep (the kd term is
    explicit); the twin programs the same law into MuJoCo's affine actuators (``NativePD``), so
    implicitfast integrates kd implicitly.  At dt = 5 ms that difference is visible in the
    first 20 ms after a reset and then stays small.  Tolerance after 50 policy steps (1 s) of
    random commands: base position 1 cm, joint angles 0.03 rad, base orientation 0.02.
    """
    cfg = EnvConfig(obs_noise=0.0, nthread=1)
    env = LeggedEnv(PAPER_STOCK, 1, cfg=cfg, rand=Randomization.off(), seed=5)
    twin = Twin(PAPER_STOCK, dt=cfg.dt)
    twin.reset(qpos=env.qpos[0].copy())
    twin.data.qvel[:] = env.qvel[0]
    rng = np.random.default_rng(1)
    kp, kd = np.full(12, robot.POLICY_KP), np.full(12, robot.POLICY_KD)
    for _ in range(50):
        a = rng.normal(0, 0.3, (1, 12))
        env.step(a)
        twin.set_command(JointCommand.spi_debug(action_to_q_des(a[0]), kp, kd))
        twin.step(cfg.decimation)
    np.testing.assert_allclose(env.qpos[0, :3], twin.data.qpos[:3], atol=0.01)
    np.testing.assert_allclose(env.qpos[0, 3:7], twin.data.qpos[3:7], atol=0.02)
    np.testing.assert_allclose(env.qpos[0, 7:], twin.data.qpos[7:], atol=0.03)
    assert env.qpos[0, 2] > 0.15  # it did not just fall over in both


def test_feet_and_trunk_from_qpos_match_mujoco():
    """The env's kinematic feet and trunk corner equal MuJoCo's geoms, for mixed shapes and poses."""
    import mujoco

    from sim_twin.model import FOOT_GEOMS, TRUNK_GEOM

    shapes = [PAPER_STOCK, Embodiment(0.2, 0.3, 0.15), Embodiment(0.4, 0.15, 0.3)]
    env = LeggedEnv(shapes, 6, seed=3)
    rng = np.random.default_rng(0)
    quat = rng.normal(size=(6, 4))
    env.qpos[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    env.qpos[:, :3] = rng.uniform(-0.5, 0.5, (6, 3))
    env.qpos[:, 7:] = rng.uniform(-1.0, 1.0, (6, 12))
    st = env.base_state()
    for i, m in enumerate(env.models):
        d = mujoco.MjData(m)
        d.qpos[:] = env.qpos[i]
        mujoco.mj_kinematics(m, d)
        feet = np.array([d.geom(g).xpos for g in FOOT_GEOMS])
        np.testing.assert_allclose(st["feet"][i], feet, atol=1e-12)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        g = d.geom(TRUNK_GEOM)
        low = (g.xpos + corners * m.geom(TRUNK_GEOM).size @ g.xmat.reshape(3, 3).T)[:, 2].min()
        st["pos"][i, 2] -= low - 0.001  # move the trunk so its lowest corner sits 1 mm deep
    assert env.trunk_contact(st).all()
    st["pos"][:, 2] += 0.004  # 3 mm clear of the ground
    assert not env.trunk_contact(st).any()
