"""The one policy step: every caller (controller, twin trial, check-policy, expert gate, batched eval) runs it.

Real parts throughout: the controller in-process with the twin over memq://, the evolution trial's
twin, the LCM log the controller writes, the training env.  Two behaviours are followed through
all five callers: a 48-D policy (config asks for the command block) is given the command, and one
constant action becomes the same clamped PD targets (a rate-limited ramp into the joint limits).
"""

from __future__ import annotations

import numpy as np
import pytest

from eat_deploy.control import safety
from eat_deploy.control.controller import Controller, ControllerConfig, LockstepClock, Mode
from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.policy_step import ObsSpec, StepResult, act_batch, step, valid_actions
from eat_deploy.evolve.trial import TrialSpec, run_twin_trial
from eat_deploy.exit_codes import ExitCode
from eat_deploy.learning.evaluate import rollout
from eat_deploy.learning.experts import gate as expert_gate
from eat_deploy.policy.base import PolicyError, load_policy
from eat_deploy.policy.stand import StandPolicy
from eat_deploy.replay.check_policy import check_policy
from eat_deploy.replay.reader import scan_log
from lcm_types import eat_telemetry_t
from lcm_types.channels import TELEMETRY
from sim_twin import robot
from sim_twin.embodiment import PAPER_STOCK, STOCK
from sim_twin.policy_io import (
    COMMAND_SCALE,
    FORWARD_COMMAND,
    OBS_DIM,
    action_to_q_des,
    layout_dim,
    layout_metadata,
)

#: the command block as the builder's table defines it (vx, vy, yaw rate scaled 2, 2, 0.25)
BLOCK = (FORWARD_COMMAND * COMMAND_SCALE).astype(np.float32)
#: abad out, knees folded: beyond the abad and knee limits, reached in rate-limited steps
ACTION = np.array([-10.0, 0.0, 10.0] * 4, dtype=np.float32)


class Recording:
    """Action zero; keeps every observation it is given; takes the observation ``layout``."""

    name = "recording"

    def __init__(self, layout: str = "v1+command") -> None:
        self.config = {"kind": "recording", "obs": layout_metadata(layout)}
        self.seen: list[np.ndarray] = []

    def reset(self, embodiments) -> None:
        pass

    def act(self, obs):
        self.seen.append(np.array(obs, copy=True))
        return np.zeros((len(obs), 12), np.float32)

    def embodiment_range(self):
        return None

    def stepped(self) -> np.ndarray:
        """The observations of real steps (the controller's warm-up calls on zeros left out)."""
        rows = np.concatenate(self.seen)
        return rows[np.any(rows[:, :OBS_DIM] != 0, axis=1)]


class Constant(Recording):
    name = "constant"

    def __init__(self, action=ACTION) -> None:
        super().__init__("v1")
        self.action = np.asarray(action, np.float32)

    def act(self, obs):
        super().act(obs)
        return np.tile(self.action, (len(obs), 1))


def ramp(n: int) -> np.ndarray:
    """The first ``n`` targets for ACTION from the stand: the safety clamp applied step after step."""
    out, prev = [], robot.DEFAULT_POSE.copy()
    for _ in range(n):
        prev, _ = safety.clamp_q_des(action_to_q_des(ACTION.astype(np.float64)), prev)
        out.append(prev)
    return np.array(out)


def run_controller(policy, seconds: float, log=None):
    loop, ctrl, server, rec = build_in_process(policy, STOCK, seconds=seconds, log=log)
    telemetry: list[eat_telemetry_t] = []
    ctrl.lc.subscribe(TELEMETRY, lambda c, d: telemetry.append(eat_telemetry_t.decode(d)))
    try:
        loop.run()
    finally:
        ctrl.close()
        server.close()
        if rec is not None:
            rec.close()
    return ctrl, [t for t in telemetry if t.mode == Mode.POLICY]


# --- the observation layout: one reader ---------------------------------------------------------------
def test_obs_spec_reads_the_config_and_refuses_what_the_builder_cannot_make():
    assert ObsSpec.from_config(None) == ObsSpec.from_config({}) == ObsSpec("v1")
    assert not ObsSpec.from_config({"obs": layout_metadata()}).takes_command
    spec = ObsSpec.from_config({"obs": layout_metadata("v1+command")})
    assert spec.takes_command and spec.obs_dim == OBS_DIM + 3 and np.array_equal(spec.command, FORWARD_COMMAND)
    assert ObsSpec.from_config({"architecture": {"obs_dim": 48}}).takes_command
    v2 = ObsSpec.from_config({"obs": layout_metadata("v2")})
    assert v2 == ObsSpec("v2") and v2.takes_command and not v2.senses_lin_vel and v2.obs_dim == OBS_DIM
    assert ObsSpec.of(StandPolicy()) == ObsSpec() and ObsSpec.of(object()) == ObsSpec()
    with pytest.raises(PolicyError, match="blocks"):
        ObsSpec.from_config({"obs": {"obs_layout": [["base_lin_vel", 3, 2.0], ["joint_pos", 12, 1.0]]}})
    with pytest.raises(PolicyError, match="50 observation dims"):
        ObsSpec.from_config({"obs": {"obs_dim": 50}})
    with pytest.raises(PolicyError, match="action_scale"):
        ObsSpec.from_config({"obs": {**layout_metadata(), "action_scale": [0.5] * 12}})
    with pytest.raises(PolicyError, match="default_pose"):
        ObsSpec.from_config({"obs": {**layout_metadata(), "default_pose": [0.0] * 12}})
    base = np.arange(OBS_DIM, dtype=np.float32)
    assert np.array_equal(spec.complete(base), np.concatenate([base, BLOCK]))
    assert np.array_equal(ObsSpec().complete(base), base) and np.array_equal(v2.complete(base), base)
    assert spec.zeros(2).shape == (2, 48)


# --- the step itself ----------------------------------------------------------------------------------
def test_step_checks_maps_and_clamps_like_the_safety_layer():
    prev = robot.DEFAULT_POSE.copy()
    r = step(Constant(), np.zeros(OBS_DIM, np.float32), prev)
    assert isinstance(r, StepResult) and r.ok and r.clamped
    assert np.allclose(r.q_des, ramp(1)[0]) and np.all(np.abs(r.q_des - prev) <= safety.MAX_TARGET_STEP_RAD + 1e-12)
    free = step(Constant(np.full(12, 0.5)), np.zeros(OBS_DIM, np.float32), None)
    assert free.ok and not free.clamped and np.allclose(free.q_des, action_to_q_des(np.full(12, 0.5)))
    nan = step(Constant(np.full(12, np.nan)), np.zeros(OBS_DIM, np.float32), prev)
    assert not nan.ok and nan.q_des is None and nan.check.event == safety.SafetyEvent.NON_FINITE
    big = step(Constant(np.full(12, 30.0)), np.zeros(OBS_DIM, np.float32), prev)
    assert big.check.event == safety.SafetyEvent.JOINT_POSITION_LIMIT and "out of range" in big.check.detail

    class Raises(Recording):
        def act(self, obs):
            raise RuntimeError("boom")

    r = step(Raises(), np.zeros(OBS_DIM, np.float32), prev)
    assert r.action is None and not r.ok and r.check.detail == "policy raised RuntimeError: boom"


def test_batched_check_agrees_with_the_single_robot_check():
    rng = np.random.default_rng(0)
    rows = rng.normal(0, 10, (64, 12))
    rows[3, 2], rows[7, 0], rows[9, 5] = np.nan, np.inf, -np.inf
    rows[11] = 25.0
    rows[12, 4] = 25.0001
    expected = [safety.check_action(r).ok for r in rows]
    assert valid_actions(rows).tolist() == expected and any(expected) and not all(expected)
    actions, bad = act_batch(lambda o: rows, np.zeros((64, OBS_DIM), np.float32))
    assert bad.tolist() == [not e for e in expected] and np.all(actions[bad] == 0) and actions.dtype == np.float32
    with pytest.raises(PolicyError, match="shape"):
        valid_actions(np.zeros((4, 11)))


# --- the five callers ---------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["v1+command", "v2"])
def test_a_command_policy_gets_its_layout_in_every_caller(tmp_path, layout):
    """v1+command: 48-D with the command block; v2: 45-D, no linear velocity, the command block last."""
    log = tmp_path / "run.lcmlog"
    ctrl_pol = Recording(layout)
    ctrl, policy_tm = run_controller(ctrl_pol, 0.2, log=log)
    assert ctrl.exit_code == ExitCode.OK and len(policy_tm) == 10
    seen = {"controller": ctrl_pol.stepped()}

    replay_pol = Recording(layout)
    res = check_policy(scan_log(log).events, replay_pol)
    assert res["passed"] and res["commands_compared"] == 10 and res["bad_actions"] == 0
    seen["check-policy"] = replay_pol.stepped()

    trial_pol = Recording(layout)
    out = run_twin_trial(trial_pol, PAPER_STOCK, TrialSpec(max_seconds=0.2))
    assert out.status == "done", out.reason
    seen["twin trial"] = trial_pol.stepped()

    eval_pol = Recording(layout)
    rollout(eval_pol, [PAPER_STOCK], 2, noisy=False, seconds=0.1, seed=0, nthread=1)
    seen["batched eval"] = eval_pol.stepped()

    gate_pol = Recording(layout)
    expert_gate.evaluate([gate_pol.act], [PAPER_STOCK], episodes=2, seconds=0.1, obs_spec=ObsSpec.of(gate_pol))
    seen["expert gate"] = gate_pol.stepped()

    dim = layout_dim(layout)
    for caller, obs in seen.items():
        assert len(obs) >= 5 and obs.shape[1] == dim, caller
        assert np.array_equal(obs[:, dim - 3:], np.broadcast_to(BLOCK, (len(obs), 3))), caller
    # the replay fed the logged observations back: the same numbers the controller's policy saw
    assert np.allclose(seen["check-policy"], seen["controller"], atol=1e-6)


def test_one_action_becomes_the_same_clamped_targets_in_every_caller(tmp_path, monkeypatch):
    n = 4
    expected = ramp(n)
    assert np.any(np.abs(action_to_q_des(ACTION.astype(np.float64)) - expected[-1]) > 1.0)  # the clamp matters

    log = tmp_path / "constant.lcmlog"
    ctrl, policy_tm = run_controller(Constant(), 0.2, log=log)
    assert len(policy_tm) >= n
    sent = {"controller": np.array([t.q_des for t in policy_tm[:n]])}
    res = check_policy(scan_log(log).events, Constant())
    assert res["passed"] and res["max_abs_diff"] <= 1e-6

    from sim_twin.env import LeggedEnv
    from sim_twin.twin import Twin

    # watch what reaches the actuators (the real methods still run)
    trial_cmds, env_targets = [], []
    set_command, physics = Twin.set_command, LeggedEnv.physics

    def watched_set_command(self, c):
        trial_cmds.append(c.q_des.copy())
        set_command(self, c)

    def watched_physics(self, q_des):
        env_targets.append(q_des.copy())
        physics(self, q_des)

    monkeypatch.setattr(Twin, "set_command", watched_set_command)
    monkeypatch.setattr(LeggedEnv, "physics", watched_physics)
    run_twin_trial(Constant(), PAPER_STOCK, TrialSpec(max_seconds=0.2))
    sent["twin trial"] = np.array(trial_cmds[:n])
    rollout(Constant(), [PAPER_STOCK], 2, noisy=False, seconds=0.1, seed=0, nthread=1)
    sent["batched eval"] = np.array([q[1] for q in env_targets[:n]])
    env_targets.clear()
    expert_gate.evaluate([Constant().act], [PAPER_STOCK], episodes=2, seconds=0.1)
    sent["expert gate"] = np.array([q[0] for q in env_targets[:n]])

    for caller, q in sent.items():
        assert q.shape == (n, 12) and np.allclose(q, expected, atol=1e-6), caller


def test_bad_actions_stop_the_robot_in_every_caller():
    nan = Constant(np.full(12, np.nan))
    ctrl, _ = run_controller(nan, 0.5)
    assert ctrl.exit_code == ExitCode.BAD_ACTION and ctrl.events[0].code == safety.SafetyEvent.NON_FINITE
    out = run_twin_trial(Constant(np.full(12, 30.0)), PAPER_STOCK, TrialSpec(max_seconds=0.2))
    assert out.status == "failed" and "out of range" in out.reason
    res = rollout(Constant(np.full(12, np.nan)), [PAPER_STOCK], 2, noisy=False, seconds=0.2, seed=0, nthread=1)
    assert res["fell"].all() and np.all(res["length"] == 1)
    gate = expert_gate.evaluate([Constant(np.full(12, 30.0)).act], [PAPER_STOCK], episodes=2, seconds=0.2)[0]
    assert gate["fall_rate"] == 1.0 and not gate["pass"]


def test_a_layout_the_builder_cannot_make_is_refused_before_anything_moves():
    class Wide(Recording):
        def __init__(self):
            super().__init__()
            self.config = {"kind": "wide", "obs": {"obs_dim": 50}}

    import lcm

    ctrl = Controller(lcm.LCM("memq://"), Wide(), STOCK, ControllerConfig(auto_go=True), clock=LockstepClock())
    assert ctrl.done and ctrl.exit_code == ExitCode.REFUSED and "50 observation dims" in ctrl.stop_reason
    assert ctrl.commands_sent == 0
    ctrl.close()
    out = run_twin_trial(Wide(), PAPER_STOCK, TrialSpec(max_seconds=0.2))
    assert out.status == "failed" and "50 observation dims" in out.reason


def test_stand_is_a_policy_the_loader_resolves(tmp_path):
    pol = load_policy("stand")
    assert isinstance(pol, StandPolicy) and pol.name == "stand" and ObsSpec.of(pol) == ObsSpec()
    assert np.array_equal(pol.act(np.ones((3, OBS_DIM), np.float32)), np.zeros((3, 12), np.float32))
    assert pol.embodiment_range() is None
    # a stand run's log names it; check-policy loads it back by that name
    ctrl, policy_tm = run_controller(pol, 0.2, log=tmp_path / "stand.lcmlog")
    assert ctrl.exit_code == ExitCode.OK and {t.policy for t in policy_tm} == {"stand"}
    res = check_policy(scan_log(tmp_path / "stand.lcmlog").events)
    assert res["policy"] == "stand" and res["passed"] and res["commands_compared"] == 10
