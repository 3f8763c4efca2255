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
from sim_twin.embodiment import PAPER_STOCK, STOCK, Embodiment, EmbodimentBox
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


# --- the measured envelope: run and demo hold a shape to it (else to the training range) ------------------
TRAINED = EmbodimentBox((0.2, 0.2, 0.2), (0.4, 0.3, 0.3))
ENVELOPE = EmbodimentBox((0.25, 0.175, 0.15), (0.4, 0.3, 0.25))


def test_inside_the_envelope_but_outside_the_training_range_runs_with_one_note():
    v = safety.judge_embodiment(STOCK, TRAINED, ENVELOPE)
    assert v.refusal is None and not v.extrapolating
    assert v.note.startswith("note: 0.3,0.195,0.195 is outside the policy's training range")
    assert "inside its measured envelope (torso 0.25-0.4, front 0.175-0.3, hind 0.15-0.25)" in v.note
    assert "\n" not in v.note
    # inside both: nothing to say
    assert safety.judge_embodiment(Embodiment(0.3, 0.2, 0.2), TRAINED, ENVELOPE) == safety.EmbodimentVerdict()


def test_outside_the_envelope_is_refused_even_inside_the_training_range():
    inside_training = Embodiment(0.2, 0.3, 0.3)
    v = safety.judge_embodiment(inside_training, TRAINED, ENVELOPE)
    assert v.refusal.startswith("embodiment outside the policy's measured envelope: torso 0.200 not in [0.250, 0.400]")
    assert "hind_tibia 0.300 not in [0.150, 0.250]" in v.refusal and "--allow-extrapolation" in v.refusal
    assert safety.check_embodiment(inside_training, (TRAINED.low, TRAINED.high), envelope=ENVELOPE) == v.refusal
    forced = safety.judge_embodiment(inside_training, TRAINED, ENVELOPE, allow_extrapolation=True)
    assert forced.refusal is None and forced.extrapolating and forced.note.startswith("warning: embodiment outside")


def test_without_an_envelope_the_training_range_is_the_limit():
    v = safety.judge_embodiment(STOCK, TRAINED, None)
    assert v.refusal.startswith("embodiment outside the policy's training range: front_tibia 0.195 not in [0.200")
    assert safety.judge_embodiment(Embodiment(0.3, 0.25, 0.25), TRAINED, None) == safety.EmbodimentVerdict()
    assert safety.judge_embodiment(STOCK, None, None) == safety.EmbodimentVerdict()  # a policy that ignores e


class _Policy:
    name = "test-policy"

    def __init__(self, config: dict, rng=None):
        self.config = config
        self._rng = rng

    def embodiment_range(self):
        return self._rng


def test_the_limits_come_from_the_policy_config():
    box = [[0.25, 0.175, 0.175], [0.35, 0.25, 0.25]]
    single = _Policy({"embodiment": [0.3, 0.2, 0.2], "envelope": {"box": box}})
    training, trained, envelope = safety.embodiment_limits(single)
    assert training is None and trained == EmbodimentBox((0.3, 0.2, 0.2), (0.3, 0.2, 0.2))
    assert envelope == EmbodimentBox.of(*box) and safety.embodiment_limit(single) == envelope
    v = safety.judge_embodiment(STOCK, training, envelope, trained=trained)
    assert v.refusal is None and "training shape (torso 0.3, front 0.2, hind 0.2)" in v.note
    # a single-shape policy without an envelope is held to nothing, as before the envelope
    assert safety.embodiment_limit(_Policy({"embodiment": [0.3, 0.2, 0.2]})) is None
    ranged = _Policy({}, (np.float32([0.2, 0.2, 0.2]), np.float32([0.4, 0.3, 0.3])))
    assert safety.embodiment_limits(ranged)[2] is None
    assert safety.embodiment_limit(ranged).contains(Embodiment(0.4, 0.3, 0.2))


def test_the_default_body_is_the_stock_robot_when_the_envelope_holds_it():
    from eat_deploy.control.setup import default_embodiment, trained_shape_warning

    rng = (np.float32([0.2, 0.2, 0.2]), np.float32([0.4, 0.3, 0.3]))
    assert default_embodiment(_Policy({}, rng)) == PAPER_STOCK  # the training range excludes the 0.195 m tibia
    enveloped = _Policy({"envelope": {"box": [list(ENVELOPE.low), list(ENVELOPE.high)]}}, rng)
    assert default_embodiment(enveloped) == STOCK
    # a single-shape policy with an envelope: the controller says it once, the run's own warning stays quiet
    single = _Policy({"embodiment": [0.3, 0.2, 0.2]})
    assert trained_shape_warning(single, STOCK) is not None
    single.config["envelope"] = {"box": [[0.25, 0.15, 0.15], [0.35, 0.25, 0.25]]}
    assert trained_shape_warning(single, STOCK) is None
