"""The task v2 gate, the gait recorder and diagram, and task v2 experts end to end (tiny cases)."""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from eat_deploy.cli import app
from eat_deploy.control.batched_step import ClampedEnv
from eat_deploy.control.policy_step import ObsSpec
from eat_deploy.errors import UserError
from eat_deploy.learning.experts import gate, grid, registry, settings
from eat_deploy.learning.experts.gait import FEET, GaitRecorder
from eat_deploy.policy.base import load_policy
from sim_twin.embodiment import PAPER_STOCK, Embodiment
from sim_twin.env import Randomization, task
from sim_twin.model import FOOT_GEOMS
from sim_twin.policy_io import COMMAND_SCALE, OBS_DIM

V2_KEYS = {"distance_m", "fall_rate_clean", "fall_rate_noisy", "swing_apex_median_m", "stance_fraction",
           "vx_tracking_error_mps", "yaw_tracking_error_radps", "stand_drift_mps", "pass"}


def _stand(obs):
    return np.zeros((len(obs), 12), np.float32)


def test_env_feet_are_the_foot_geoms():
    """The foot heights the gate reads (leg kinematics from qpos) are MuJoCo's foot geom positions."""
    cfg, rand = task("v2")
    env = ClampedEnv([Embodiment.parse("0.3,0.25,0.2")] * 2, ObsSpec("v2"), cfg=cfg, rand=rand)
    for _ in range(20):
        env.step(env.random_actions(0.5))
    feet = env.base_state()["feet"]
    for i in range(2):
        m = env.models[i]
        d = mujoco.MjData(m)
        d.qpos[:] = env.qpos[i]
        mujoco.mj_kinematics(m, d)
        geoms = np.array([d.geom_xpos[m.geom(n).id] for n in FOOT_GEOMS])
        np.testing.assert_allclose(geoms, feet[i], atol=1e-9)


def test_gait_recorder_on_a_scripted_motion():
    """FR swings every 20 steps (10 up, apex 6 cm), the others stay down; robot 1 dies halfway."""
    n_steps, rec = 100, GaitRecorder(2)
    for k in range(n_steps):
        phase = k % 20
        swing = phase >= 10
        h = np.zeros((2, 4))
        h[:, 0] = 0.06 * np.sin(np.pi * (phase - 9) / 11) if swing else 0.0
        contact = np.ones((2, 4), dtype=bool)
        contact[:, 0] = not swing
        rec.add(contact, h, np.array([True, k < 50]))
    # robot 0: 5 swings, all complete but the last (no touchdown before the end); robot 1: 2 before it died
    assert len(rec.apexes) == 4 + 2
    assert rec.apex_median() == pytest.approx(0.06 * np.sin(np.pi * 6 / 11), abs=1e-12)  # the highest sample
    np.testing.assert_allclose(rec.stance_fraction(slice(0, 1)), [0.5, 1, 1, 1])
    np.testing.assert_allclose(rec.stance_fraction(slice(1, 2)), [0.6, 1, 1, 1])  # 30 of its 50 steps down
    assert GaitRecorder(1).apex_median() == 0.0


def test_clamped_env_holds_the_commanded_block():
    """ClampedEnv forwards a fixed command per robot, also over the task's command sampling and resets."""
    cfg, rand = task("v2")
    cfg = dataclasses.replace(cfg, episode_s=0.1)
    cmd = np.array([[0.5, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    env = ClampedEnv([PAPER_STOCK] * 3, ObsSpec("v2"), cfg=cfg, rand=Randomization.off(), command=cmd)
    obs = env.reset()
    for _ in range(12):  # past a time-out and its reset
        np.testing.assert_allclose(obs[:, -3:], cmd * COMMAND_SCALE, atol=1e-6)
        obs = env.step(np.zeros((3, 12)))[0]
    assert env.command.tolist() == cmd.tolist()


def test_stand_policy_fails_the_v2_gate_for_the_right_reasons():
    """The zero-action policy stands: no falls, no drift, four feet down, no swings, and it tracks nothing."""
    m = gate.evaluate_v2([_stand], [PAPER_STOCK], episodes=2, seconds=3.0, tracking_episodes=1, stand_episodes=1,
                         settle_s=1.0, window_s=1.0)[0]
    assert set(m) >= V2_KEYS and len(m["stance_fraction"]) == 4
    assert m["fall_rate_clean"] == 0.0 and m["fall_rate_noisy"] == 0.0
    assert m["stand_drift_mps"] < 0.02 and min(m["stance_fraction"]) > 0.95
    assert m["swing_apex_median_m"] == 0.0 and abs(m["distance_m"]) < 0.3
    # a robot that does not move misses each command by the command itself
    cmds = np.array(gate.V2_TRACKING_COMMANDS)
    assert m["vx_tracking_error_mps"] == pytest.approx(np.abs(cmds[:, 0]).mean(), abs=0.02)
    assert m["yaw_tracking_error_radps"] == pytest.approx(np.abs(cmds[:, 1]).mean(), abs=0.02)
    assert not m["pass"]
    failed = {r.split()[0] for r in m["fail_reasons"]}
    assert failed == {"swing_apex_median_m", "stance_fraction", "vx_tracking_error_mps", "yaw_tracking_error_radps"}


def test_each_v2_bound_fails_on_its_own():
    """A record inside every bound passes; pushing one metric past its bound fails that bound alone."""
    ok = {"fall_rate_clean": 0.0, "fall_rate_noisy": 0.05, "swing_apex_median_m": 0.05,
          "stance_fraction": [0.5, 0.5, 0.6, 0.6], "vx_tracking_error_mps": 0.05, "yaw_tracking_error_radps": 0.1,
          "stand_drift_mps": 0.01, "task": "v2"}
    assert gate.v2_failures(ok) == [] and gate.gate_passes(ok)
    bad = {"fall_rate_clean": 0.05, "fall_rate_noisy": 0.15, "swing_apex_median_m": 0.03,
           "stance_fraction": [0.5, 0.8, 0.6, 0.6], "vx_tracking_error_mps": 0.11, "yaw_tracking_error_radps": 0.25,
           "stand_drift_mps": 0.06}
    for key, value in bad.items():
        why = gate.v2_failures({**ok, key: value})
        assert len(why) == 1 and why[0].startswith(key), (key, why)
    assert not gate.gate_passes({**ok, "vx_tracking_error_mps": 0.098}, margin=1.05)  # --refine's margin
    # the screen (8 episodes) lets one clean fall through, but not a swing apex well short of the bound
    assert gate.screen_passes({**ok, "fall_rate_clean": 0.125})
    assert not gate.screen_passes({**ok, "fall_rate_clean": 0.25})
    assert not gate.screen_passes({**ok, "swing_apex_median_m": 0.035})


def test_gait_diagram_writes_a_png_with_four_foot_rows(tmp_path):
    out = tmp_path / "gait.png"
    res = CliRunner().invoke(app, ["experts", "gait", "--policy", "ppo-single", "--out", str(out), "--seconds", "1",
                                   "--json"])
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    assert rec["rows"] == list(FEET) and len(rec["stance_fraction"]) == 4 and not rec["fell"]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = CliRunner().invoke(app, ["experts", "gait", "--policy", "ppo-single", "--out", str(out), "--command", "1,2"])
    assert isinstance(bad.exception, UserError) and "--command" in str(bad.exception)


def test_v2_caps_are_settings_within_the_issues_budget():
    root, child = settings.max_steps("v2")
    assert root <= 30_000_000 and child <= 2_000_000
    assert settings.max_steps("v1") == (settings.ROOT_MAX_STEPS, settings.CHILD_MAX_STEPS)


def test_a_task_v2_expert_takes_layout_v2_loads_and_is_checked_by_the_v2_gate(tmp_path):
    """A tiny v2 root: its config records task v2 and layout v2, it loads, and `experts check` gates it."""
    reg = tmp_path / "reg"
    man = grid.train_grid([PAPER_STOCK], reg, tmp_path / "runs", workers=1,
                          job_overrides={"root_max_steps": 768, "ppo": {"num_envs": 32}, "gate_episodes": 1,
                                         "gate_seconds": 0.5, "task": "v2"})
    assert man["task"] == "v2" and man["obs_layout"] == registry.OBS_LAYOUTS["v2"]
    path = reg / man["experts"][0]["checkpoint"]
    pol = load_policy(path)
    assert ObsSpec.of(pol) == ObsSpec("v2") and pol.obs_dim == OBS_DIM
    assert pol.config["obs"]["obs_layout"][-1][0] == "command" and pol.config["obs"]["layout"] == "v2"
    assert registry.expert_task(pol.config) == "v2" and pol.config["training"]["env"]["sample_commands"]
    res = CliRunner().invoke(app, ["experts", "check", "--experts", str(reg), "--episodes", "1", "--threads", "1",
                                   "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)["experts"][0]
    assert set(m) >= V2_KEYS and m["task"] == "v2"
    with pytest.raises(UserError, match="task v2"):  # a registry holds one task
        grid.train_grid([PAPER_STOCK], reg, tmp_path / "runs", workers=1, resume=True,
                        job_overrides={"root_max_steps": 768, "task": "v1"})


def test_train_refuses_an_unknown_task(tmp_path):
    res = CliRunner().invoke(app, ["experts", "train", "--task", "v9", "--shape", "0.3,0.2,0.2",
                                   "--out", str(tmp_path / "reg"), "--runs", str(tmp_path / "runs")])
    assert isinstance(res.exception, UserError) and "v9" in str(res.exception)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
