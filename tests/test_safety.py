"""Unit tests of the controller's safety limits and checks (eat_deploy/control/safety.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eat_deploy.control import safety
from eat_deploy.control.morphology import load_morphology
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.errors import UserError
from sim_twin import robot
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import action_to_q_des


def test_staleness_threshold_is_50_ms():
    assert safety.STALE_TIMEOUT_S == pytest.approx(0.050)
    assert safety.check_staleness(10.0, None).event == SafetyEvent.STALE_STATE
    assert safety.check_staleness(10.0, 10.0 - 0.049).ok
    assert safety.check_staleness(0.050, 0.0).ok  # exactly at the limit is still fresh
    stale = safety.check_staleness(10.0, 10.0 - 0.051)
    assert stale.event == SafetyEvent.STALE_STATE and "51 ms" in stale.detail


def test_tilt_limit():
    assert safety.TILT_LIMIT_RAD == 0.5
    assert safety.check_tilt(np.array([0.49, -0.49, 3.0])).ok  # yaw does not count
    assert safety.check_tilt(np.array([0.5, 0.0, 0.0])).event == SafetyEvent.TILT
    assert safety.check_tilt(np.array([0.0, -0.7, 0.0])).event == SafetyEvent.TILT
    assert safety.check_tilt(np.array([np.nan, 0.0, 0.0])).event == SafetyEvent.NON_FINITE


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_rejected(bad):
    a = np.zeros(12)
    a[7] = bad
    c = safety.check_action(a)
    assert c.event == SafetyEvent.NON_FINITE and "[7]" in c.detail


def test_action_range():
    a = np.zeros(12)
    a[2] = safety.ACTION_LIMIT
    assert safety.check_action(a).ok
    a[2] = safety.ACTION_LIMIT + 0.1
    c = safety.check_action(a)
    assert not c.ok and "FR_knee" in c.detail
    assert not safety.check_action(np.zeros(11)).ok  # wrong shape


def test_q_des_clamped_to_joint_limits():
    q = action_to_q_des(np.full(12, 20.0))  # far beyond every joint
    out, changed = safety.clamp_q_des(q, None)
    assert changed
    assert np.all(out <= safety.JOINT_UPPER) and np.all(out >= safety.JOINT_LOWER)
    out, changed = safety.clamp_q_des(robot.DEFAULT_POSE, None)
    assert not changed and np.array_equal(out, robot.DEFAULT_POSE)
    # knee has no spine soft stop: a hyper-extended target is clamped here
    q = robot.DEFAULT_POSE.copy()
    q[2] = -0.5
    assert safety.clamp_q_des(q, None)[0][2] == safety.JOINT_LOWER[2]


def test_q_des_step_bound():
    prev = robot.DEFAULT_POSE.copy()
    q = prev + np.linspace(-1.0, 1.0, 12)
    out, changed = safety.clamp_q_des(q, prev)
    assert changed
    assert np.max(np.abs(out - prev)) <= safety.MAX_TARGET_STEP_RAD + 1e-12
    small = prev + 0.1
    out, changed = safety.clamp_q_des(small, prev)
    assert not changed and np.allclose(out, small)


def test_embodiment_range():
    e = Embodiment(0.30, 0.20, 0.20)
    rng = (np.array([0.2, 0.15, 0.15]), np.array([0.4, 0.3, 0.3]))
    assert safety.check_embodiment(e, rng) is None
    assert safety.check_embodiment(e, None) is None  # a policy that ignores e
    outside = Embodiment(0.30, 0.33, 0.20)
    msg = safety.check_embodiment(outside, rng)
    assert msg is not None and "front_tibia 0.330" in msg and "--allow-extrapolation" in msg
    assert safety.check_embodiment(outside, rng, allow_extrapolation=True) is None
    # the range edges are inside
    assert safety.check_embodiment(Embodiment(0.4, 0.3, 0.15), rng) is None


def test_damping_command():
    kp, kd = safety.damping_gains()
    assert np.all(kp == 0.0) and np.all(kd == safety.DAMPING_KD) and safety.DAMPING_KD > 0
    kp, kd = safety.policy_gains()
    assert np.all(kp == robot.POLICY_KP) and np.all(kd == robot.POLICY_KD)


def test_event_codes_match_the_telemetry_type():
    # lcm_types/lcm/eat_telemetry_t.lcm documents these codes
    assert SafetyEvent.STALE_STATE == 1 and SafetyEvent.TILT == 2 and SafetyEvent.NON_FINITE == 5
    assert SafetyEvent.OPERATOR_STOP == 8


def test_morphology_record(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"embodiment": [0.3, 0.25, 0.2], "parts": {"front": "tube-250"}}))
    e, record = load_morphology(p)
    assert e == Embodiment(0.3, 0.25, 0.2) and record["parts"]["front"] == "tube-250"
    for text in (
        "{}",
        "[1, 2]",
        "not json",
        json.dumps({"embodiment": [0.3, 0.2]}),
        json.dumps({"embodiment": [0.3, 0.9, 0.2]}),
        json.dumps({"embodiment": ["a", 1, 2]}),
    ):
        p.write_text(text)
        with pytest.raises(UserError):
            load_morphology(p)
    with pytest.raises(UserError):
        load_morphology(tmp_path / "missing.json")


def test_inference_time_limit():
    assert safety.check_inference_time(0.049).ok
    assert safety.check_inference_time(0.051).event == SafetyEvent.INFERENCE_OVERRUN
    assert safety.check_inference_time(10.0, None).ok  # lock-step: not checked
